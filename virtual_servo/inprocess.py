"""The virtual servo as a companion of a drive in the same process.

For ``drive.virtual_servo: inprocess``: the CANopen node gets its own python-can bus object on
the drive's channel (python-can's ``virtual`` interface, or a hub), is started before the
drive opens and closed after it.
"""
from __future__ import annotations


class InProcessCanServo:
    """A :class:`virtual_servo.canopen_node.VirtualServoNode` on its own bus object."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.node = None
        self.bus = None

    def start(self) -> None:
        from drivers.canopen_drive import open_bus
        from virtual_servo.canopen_node import node_from_config

        self.bus = open_bus(self.cfg.drive.bus)
        self.node = node_from_config(self.cfg, self.bus)
        self.plant = self.node.plant

    def truth(self) -> dict:
        p = self.plant
        return {"x": p.x, "v": p.v, "f_ext": p.contact_force}

    def close(self) -> None:
        try:
            if self.node is not None:
                self.node.close()
        finally:
            self.node = None
            if self.bus is not None:
                self.bus.shutdown()
                self.bus = None
