"""The CAN byte-trace harness of test_canopen_bytes.py and test_pdo_auto.py.

The master side runs against :class:`ScriptedDrive`, a python-can bus whose far end is a
scripted drive: it records every frame the master sends and answers SDO from a table and SYNC
from a script. The drive side (:class:`VirtualServoNode`) is driven with raw frames from a
:class:`Peer` bus on a virtual channel.
"""
from __future__ import annotations

import queue
import struct
import time
import uuid
from contextlib import contextmanager

import can

from drivers.canopen_drive import CanopenDrive
from drivers.protocol.cia402 import Cia402StateMachine
from hil.config import load_config
from virtual_servo.canopen_node import VirtualServoNode


def frames(text: str) -> list[tuple[int, bytes]]:
    """'601 40 00 10 00 00 00 00 00' lines -> [(0x601, b'...')]."""
    out = []
    for line in text.strip().splitlines():
        line = line.split("#")[0].strip()
        if line:
            cob, *data = line.split()
            out.append((int(cob, 16), bytes(int(b, 16) for b in data)))
    return out


# -- a scripted drive at the far end of a bus -----------------------------------------------
U8, U16, U32, I8, I16, I32 = "<B", "<H", "<I", "<b", "<h", "<i"


def default_table() -> dict:
    return {
        (0x1000, 0): (U32, 0x00020192),
        (0x1018, 1): (U32, 0x534D4854), (0x1018, 2): (U32, 0x402),
        (0x1018, 3): (U32, 0x00010000), (0x1018, 4): (U32, 7),
        (0x2002, 0): (U16, 0),
        (0x6502, 0): (U32, 0x200), (0x6076, 0): (U32, 100000), (0x6072, 0): (U16, 1000),
        (0x1400, 1): (U32, 0x201), (0x1400, 2): (U8, 1), (0x1600, 0): (U8, 3),
        (0x1600, 1): (U32, 0x60400010), (0x1600, 2): (U32, 0x60710010), (0x1600, 3): (U32, 0x60B20010),
        (0x1800, 1): (U32, 0x181), (0x1800, 2): (U8, 1), (0x1A00, 0): (U8, 3),
        (0x1A00, 1): (U32, 0x60410010), (0x1A00, 2): (U32, 0x60640020), (0x1A00, 3): (U32, 0x60770010),
        (0x1801, 1): (U32, 0x281), (0x1801, 2): (U8, 254), (0x1A01, 0): (U8, 3),
        (0x1A01, 1): (U32, 0x606C0020), (0x1A01, 2): (U32, 0x603F0010), (0x1A01, 3): (U32, 0x60610008),
        (0x1802, 1): (U32, 0x381), (0x1802, 2): (U8, 1), (0x1A02, 0): (U8, 1),
        (0x1A02, 1): (U32, 0x20010020),
        (0x1803, 1): (U32, 0x80000481),
        (0x1006, 0): (U32, 0), (0x1017, 0): (U16, 0),
        (0x6060, 0): (I8, 0), (0x6061, 0): (I8, 0), (0x6071, 0): (I16, 0), (0x60B2, 0): (I16, 0),
        (0x603F, 0): (U16, 0), (0x6040, 0): (U16, 0),
    }


class ScriptedDrive(can.BusABC):
    """A bus whose far end is a scripted CANopen drive (node 1)."""

    def __init__(self, table: dict | None = None) -> None:
        super().__init__(channel="scripted")
        self.channel_info = "scripted bus"
        self.sent: list[tuple[int, bytes]] = []
        self.rx: queue.Queue = queue.Queue()
        self.table = table if table is not None else default_table()
        self.sm = Cia402StateMachine()
        self.sm.initialised()
        self.on_sync = None  # () -> [(cob, bytes)] answered to each SYNC

    def put(self, cob: int, data: bytes) -> None:
        self.rx.put(can.Message(arbitration_id=cob, data=data, is_extended_id=False,
                                timestamp=time.time()))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        cob, data = msg.arbitration_id, bytes(msg.data)
        self.sent.append((cob, data))
        if cob == 0x601:
            self._sdo(data)
        elif cob == 0x080 and self.on_sync is not None:
            for c, d in self.on_sync():
                self.put(c, d)

    def _sdo(self, req: bytes) -> None:
        ccs = req[0] & 0xE0
        index, sub = struct.unpack_from("<HB", req, 1)
        head = req[1:4]
        entry = self.table.get((index, sub))
        if (index, sub) == (0x6041, 0):
            entry = (U16, self.sm.statusword)
        if entry is None:
            self.put(0x581, b"\x80" + head + struct.pack("<I", 0x06020000))
            return
        fmt, value = entry
        size = struct.calcsize(fmt)
        if ccs == 0x40:  # initiate upload -> expedited answer
            self.put(0x581, bytes([0x43 | (4 - size) << 2]) + head
                     + struct.pack(fmt, value).ljust(4, b"\0"))
        elif ccs == 0x20:  # expedited download
            n = 4 - (req[0] >> 2 & 3)
            value = struct.unpack(fmt, req[4:4 + n].ljust(size, b"\0")[:size])[0]
            self.table[(index, sub)] = (fmt, value)
            if index == 0x6040:
                self.sm.apply_controlword(value)
            if index == 0x6060:
                self.table[(0x6061, 0)] = (I8, value)
            self.put(0x581, b"\x60" + head + b"\0\0\0\0")

    def _recv_internal(self, timeout):
        try:
            return self.rx.get(timeout=timeout), False
        except queue.Empty:
            return None, False


def make_cfg(**drive):
    d = {"kind": "canopen", "sdo_timeout_s": 0.2}
    d.update(drive)
    return load_config({"drive": d})


@contextmanager
def scripted_drives():
    """``make(cfg=None, table=None, **kw)`` -> (drive, bus): a CanopenDrive (config ``cfg``,
    default ``make_cfg()``; ``kw`` to ``from_config``) on a new ScriptedDrive with ``table``.
    Every drive made is closed and every bus shut down when the block ends."""
    made = []

    def make(cfg=None, table=None, **kw):
        bus = ScriptedDrive(table)
        drv = CanopenDrive.from_config(cfg or make_cfg(), bus=bus, **kw)
        made.append((drv, bus))
        return drv, bus

    yield make
    for drv, bus in made:
        drv.close()
        bus.shutdown()


class Peer:
    """A raw python-can peer on a fresh virtual channel."""

    def __init__(self) -> None:
        self.channel = "bytes-" + uuid.uuid4().hex[:8]
        self.bus = can.Bus(interface="virtual", channel=self.channel)

    def send(self, text: str) -> None:
        for cob, data in frames(text):
            self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def expect(self, text: str, timeout: float = 1.0, skip=(0x701,)) -> None:
        """The next frames (heartbeats skipped) are exactly ``text``."""
        want = frames(text)
        got = []
        end = time.monotonic() + timeout
        while len(got) < len(want) and time.monotonic() < end:
            msg = self.bus.recv(max(end - time.monotonic(), 0.0))
            if msg is not None and msg.arbitration_id not in skip:
                got.append((msg.arbitration_id, bytes(msg.data)))
        assert got == want


@contextmanager
def node_peers(plant):
    """``make(**kw)`` -> (node, peer): a VirtualServoNode (node 1, on ``plant()``, ``kw`` to it)
    and a Peer on its virtual channel. Every node made is closed and every bus shut down when
    the block ends."""
    made = []

    def make(**kw):
        peer = Peer()
        nbus = can.Bus(interface="virtual", channel=peer.channel)
        node = VirtualServoNode(nbus, 1, plant(), 0.001, 100.0, 1e6, **kw)
        made.append((node, nbus, peer))
        return node, peer

    yield make
    for node, nbus, peer in made:
        node.close()
        nbus.shutdown()
        peer.bus.shutdown()
