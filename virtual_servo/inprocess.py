"""The virtual servo as a companion of a drive in the same process (``drive.virtual_servo:
inprocess``): the CANopen node on its own bus object of the drive's channel (``hilsync``,
python-can's ``virtual``, or a hub), started before the drive opens and closed after it.
"""
from __future__ import annotations

from typing import Any

from drivers.protocol.can_bus import open_bus
from virtual_servo.canopen_node import VirtualServoNode


class InProcessCanServo:
    """A :class:`VirtualServoNode` on its own bus object.

    bus_cfg: the drive file's ``bus`` section; the rest as :class:`VirtualServoNode` (the node
    is made by :meth:`start`, around ``plant``).
    """

    def __init__(self, bus_cfg, node_id: int, plant, sample_time_s: float, rated_force_N: float,
                 counts_per_m: float, *, heartbeat_period_s: float = 0.1) -> None:
        self.bus_cfg = bus_cfg
        self.plant = plant
        self._node_args = (node_id, plant, sample_time_s, rated_force_N, counts_per_m)
        self._heartbeat_period_s = heartbeat_period_s
        #: the node while started; after :meth:`close` the closed node (its last state)
        self.node: VirtualServoNode | None = None
        self.bus: Any = None  # the python-can bus while started

    def start(self) -> None:
        self.bus = open_bus(self.bus_cfg)
        try:
            self.node = VirtualServoNode(self.bus, *self._node_args,
                                         heartbeat_period_s=self._heartbeat_period_s)
        except BaseException:
            self.bus.shutdown()
            self.bus = None
            raise

    def truth(self) -> dict:
        p = self.plant
        return {"x": p.x, "v": p.v, "f_ext": p.contact_force}

    def close(self) -> None:
        """Close the node (kept in :attr:`node`, closed, for its final state) and its bus."""
        try:
            if self.node is not None:
                self.node.close()
        finally:
            if self.bus is not None:
                self.bus.shutdown()
                self.bus = None
