"""Byte traces of the CANopen CST drive, both ends, as lists of (COB-ID, bytes).

The master side runs against :class:`ScriptedDrive`, a python-can bus whose far end is a
scripted drive (as canopen's own ``test_sdo.py`` scripts its frames): it records every frame the
master sends and answers SDO from a table and SYNC from a script. The drive side
(:class:`VirtualServoNode`) is driven with raw frames from a peer bus on a virtual channel.
Both are in ``_can_trace.py``, shared with test_pdo_auto.py.
"""
from __future__ import annotations

import math
import struct
import threading
import time

import can
import can.interfaces.virtual as can_virtual
import pytest
from _can_trace import (
    U8,
    U16,
    U32,
    ScriptedDrive,
    default_table,
    frames,
    make_cfg,
    node_peers,
    scripted_drives,
)

from drivers.canopen_drive import CanopenDrive
from drivers.protocol import cia301 as L
from drivers.protocol.cia402 import State
from drivers.protocol.drive import DriveError, DriveFault, DriveTimeout
from virtual_servo._plant import Plant


@pytest.fixture(autouse=True)
def no_leaks():
    """Fail a test that leaks a thread or a virtual bus."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while (extra := [t for t in threading.enumerate() if t not in before and t.is_alive()]) \
            and time.monotonic() < deadline:
        time.sleep(0.01)
    with can_virtual.channels_lock:
        left = [c for c in can_virtual.channels if str(c).startswith("bytes-")]
        for c in left:
            del can_virtual.channels[c]
    assert not extra, f"threads leaked: {[t.name for t in extra]}"
    assert not left, f"virtual buses left open: {left}"


SETUP_TRACE = """
601 40 00 10 00 00 00 00 00   # device type
601 40 18 10 01 00 00 00 00   # identity
601 40 18 10 02 00 00 00 00
601 40 18 10 03 00 00 00 00
601 40 18 10 04 00 00 00 00
000 80 01                     # NMT enter pre-operational
601 2B 02 20 00 F4 01 00 00   # drive.sdo: 0x2002 = 500 (u16 from the EDS)
601 40 02 65 00 00 00 00 00   # supported drive modes
601 40 76 60 00 00 00 00 00   # rated torque
601 40 72 60 00 00 00 00 00   # max torque
601 40 00 14 01 00 00 00 00   # RPDO1 COB-ID, transmission type, mapping
601 40 00 14 02 00 00 00 00
601 40 00 16 00 00 00 00 00
601 40 00 16 01 00 00 00 00
601 40 00 16 02 00 00 00 00
601 40 00 16 03 00 00 00 00
601 40 00 18 01 00 00 00 00   # TPDO1
601 40 00 18 02 00 00 00 00
601 40 00 1A 00 00 00 00 00
601 40 00 1A 01 00 00 00 00
601 40 00 1A 02 00 00 00 00
601 40 00 1A 03 00 00 00 00
601 40 01 18 01 00 00 00 00   # TPDO2
601 40 01 18 02 00 00 00 00
601 40 01 1A 00 00 00 00 00
601 40 01 1A 01 00 00 00 00
601 40 01 1A 02 00 00 00 00
601 40 01 1A 03 00 00 00 00
601 2F 01 18 02 01 00 00 00   # TPDO2 was 254: transmission type 1
601 40 02 18 01 00 00 00 00   # TPDO3
601 40 02 18 02 00 00 00 00
601 40 02 1A 00 00 00 00 00
601 40 02 1A 01 00 00 00 00
601 40 03 18 01 00 00 00 00   # TPDO4: not valid
601 23 06 10 00 E8 03 00 00   # cycle period 1000 us
601 2B 17 10 00 64 00 00 00   # heartbeat 100 ms
601 2F 60 60 00 0A 00 00 00   # mode CST
601 40 61 60 00 00 00 00 00   # mode display
000 01 01                     # NMT start
"""

ENABLE_TRACE = """
601 2B 71 60 00 00 00 00 00   # target torque 0
601 2B B2 60 00 00 00 00 00   # torque offset 0
601 40 41 60 00 00 00 00 00   # SWITCH ON DISABLED
601 2B 40 60 00 06 00 00 00   # shutdown
601 40 41 60 00 00 00 00 00
601 2B 40 60 00 07 00 00 00   # switch on
601 40 41 60 00 00 00 00 00
601 2B 40 60 00 0F 00 00 00   # enable operation
601 40 41 60 00 00 00 00 00   # OPERATION ENABLED
201 0F 00 00 00 00 00         # RPDO1: enable, zero torque
"""

#: one cycle's TPDOs: statusword 0x0237, 123456 counts, 123 per mille; -1000 counts/s, no
#: error, mode 10; contact 1500 mN
TPDOS = frames("""
181 37 02 40 E2 01 00 7B 00
281 18 FC FF FF 00 00 0A 00
381 DC 05 00 00
701 05
""")


@pytest.fixture
def scripted():
    with scripted_drives() as make:
        yield make


def test_setup_and_enable_trace(scripted):
    drv, bus = scripted(make_cfg(sdo=[{"index": 0x2002, "subindex": 0, "value": 500}]))
    drv.open()
    assert bus.sent == frames(SETUP_TRACE)
    assert bus.table[(0x1801, 2)] == (U8, 1)
    assert drv.identity == {"vendor_id": 0x534D4854, "product_code": 0x402,
                            "revision": 0x10000, "serial": 7}
    del bus.sent[:]
    drv.enable()
    assert bus.sent == frames(ENABLE_TRACE)
    assert bus.sm.state is State.OPERATION_ENABLED


def test_enable_from_fault_resets_with_an_edge(scripted):
    drv, bus = scripted()
    drv.open()
    bus.sm.state = State.FAULT
    del bus.sent[:]
    drv.enable()
    cws = [d[4] for c, d in bus.sent if c == 0x601 and d[:4] == b"\x2b\x40\x60\x00"]
    assert cws == [0x00, 0x80, 0x06, 0x07, 0x0F]


@pytest.mark.parametrize("force, data", [
    (0.0, "0F 00 00 00 00 00"),
    (12.34, "0F 00 7B 00 00 00"),  # 123.4 per mille -> 123
    (-5.0, "0F 00 CE FF 00 00"),  # -50
    (-12.36, "0F 00 84 FF 00 00"),  # -123.6 -> -124
    (80.0, "0F 00 F4 01 00 00"),  # clamped by safety.force_limit_N = 50 N -> 500
    (-80.0, "0F 00 0C FE 00 00"),
    (math.nan, "0F 00 00 00 00 00"),
])
def test_rpdo_packing(scripted, force, data):
    drv, bus = scripted()
    bus.on_sync = lambda: TPDOS
    drv.enable()
    drv.sample()
    drv.command(force)
    assert bus.sent[-1] == (0x201, bytes.fromhex(data))


def test_rpdo_clamped_to_max_torque_and_int16(scripted):
    table = default_table()
    table[(0x6072, 0)] = (U16, 300)
    drv, bus = scripted(table=table)
    bus.on_sync = lambda: TPDOS
    drv.enable()
    drv.sample()
    drv.command(40.0)  # 400 per mille > 0x6072 = 300
    assert bus.sent[-1] == (0x201, bytes.fromhex("0F 00 2C 01 00 00"))
    # rated 1 N: 50 N would be 50000 per mille, beyond int16
    table = default_table()
    table[(0x6072, 0)] = (U16, 0xFFFF)
    table[(0x6076, 0)] = (U32, 1000)
    drv, bus = scripted(make_cfg(rated_force_N=1.0), table=table)
    bus.on_sync = lambda: TPDOS
    drv.enable()
    drv.sample()
    drv.command(50.0)
    assert bus.sent[-1] == (0x201, bytes.fromhex("0F 00 FF 7F 00 00"))
    drv.command(-50.0)
    assert bus.sent[-1] == (0x201, bytes.fromhex("0F 00 01 80 00 00"))


def test_sync_frame_and_tpdo_scaling(scripted):
    drv, bus = scripted(make_cfg(counts_per_m=1e6, rated_force_N=100.0))
    bus.on_sync = lambda: TPDOS
    drv.enable()
    del bus.sent[:]
    fb = drv.sample()
    assert bus.sent == [(0x080, b"")]
    assert fb.fresh
    assert fb.statusword == 0x0237
    assert fb.position_m == pytest.approx(0.123456, abs=1e-15)
    assert fb.force_actual_N == pytest.approx(12.3, abs=1e-12)
    assert fb.velocity_m_s == pytest.approx(-0.001, abs=1e-15)
    assert fb.error_code == 0
    assert fb.contact_force_N == pytest.approx(1.5)
    assert drv.truth() == {"f_ext": pytest.approx(1.5)}


def test_missing_and_late_tpdo(scripted):
    drv, bus = scripted(make_cfg(feedback_timeout_s=0.01))
    bus.on_sync = lambda: TPDOS
    drv.enable()
    first = drv.sample()
    bus.on_sync = lambda: TPDOS[:1] + TPDOS[3:]  # TPDO2 and TPDO3 lost
    t0 = time.monotonic()
    fb = drv.sample()
    assert time.monotonic() - t0 >= 0.01
    assert not fb.fresh and fb.position_m == first.position_m
    assert fb.velocity_m_s == first.velocity_m_s  # the last value, flagged stale
    bus.on_sync = lambda: []
    fb = drv.sample()
    assert not fb.fresh
    for c, d in TPDOS:  # arrive after the cycle: dropped as late at the next sample
        bus.put(c, d)
    bus.on_sync = lambda: TPDOS
    # TPDOs carry no SYNC counter here: after a backlog of late ones, the next set could be
    # late too, so that cycle is not trusted as fresh; the one after is
    assert not drv.sample().fresh
    assert drv.stats["late_tpdo"] == 3 and drv.stats["backlog"] == 1
    assert drv.sample().fresh
    assert drv.stats["missed"] == 3


def test_partial_tpdo_set_keeps_the_last_statusword(scripted):
    """A cycle that gets TPDO2/3 but not TPDO1 (statusword, position) is not fresh and is no
    state change: the statusword is the last one received (before any TPDO: the one read by
    SDO at enable), never 0."""
    drv, bus = scripted(make_cfg(feedback_timeout_s=0.01))
    drv.enable()
    bus.on_sync = lambda: TPDOS[1:]  # the very first cycle: no TPDO1
    fb = drv.sample()
    assert not fb.fresh
    assert fb.statusword == bus.sm.statusword != 0
    assert drv.stats["partial"] == 1 and drv.stats["missed"] == 1
    bus.on_sync = lambda: TPDOS
    fb = drv.sample()
    assert fb.fresh and fb.statusword == 0x0237
    bus.on_sync = lambda: TPDOS[1:]
    fb = drv.sample()
    assert not fb.fresh and fb.statusword == 0x0237
    assert fb.position_m == pytest.approx(0.123456)  # held, flagged stale
    bus.on_sync = lambda: []  # nothing at all: missed, not partial
    assert not drv.sample().fresh
    assert drv.stats["partial"] == 2 and drv.stats["missed"] == 3


class FailingBus(ScriptedDrive):
    """A scripted drive whose transport fails on demand: ``fail_send``/``fail_recv`` is the
    exception the next ``send``/``recv`` raises (and every one after it)."""

    def __init__(self) -> None:
        super().__init__()
        self.fail_send: BaseException | None = None
        self.fail_recv: BaseException | None = None

    def send(self, msg, timeout=None):
        if self.fail_send is not None:
            raise self.fail_send
        super().send(msg, timeout)

    def _recv_internal(self, timeout):
        if self.fail_recv is not None:
            raise self.fail_recv
        return super()._recv_internal(timeout)


def _can_error_with_traceback():
    """What python-can's socketcand client raises on a reset connection."""
    try:
        raise ConnectionResetError(104, "Connection reset by peer")
    except OSError as exc:
        err = can.CanOperationError("Failed to receive: [Errno 104] Connection reset by peer  "
                                    "Traceback (most recent call last):\n  File ...")
        err.__cause__ = exc
        return err


@pytest.mark.parametrize("where", ["send", "recv"])
@pytest.mark.parametrize("make_exc", [
    lambda: ConnectionResetError(104, "Connection reset by peer"),
    lambda: BrokenPipeError(32, "Broken pipe"),
    lambda: OSError(9, "Bad file descriptor"),
    _can_error_with_traceback,
], ids=["ECONNRESET", "EPIPE", "EBADF", "CanOperationError"])
def test_transport_failure_in_the_cycle_is_a_bus_error(where, make_exc, caplog):
    bus = FailingBus()
    drv = CanopenDrive.from_config(make_cfg(), bus=bus)
    try:
        bus.on_sync = lambda: TPDOS
        drv.enable()
        drv.sample()
        drv.command(1.0)
        setattr(bus, f"fail_{where}", make_exc())
        with pytest.raises(DriveError) as err:
            drv.sample()
            drv.command(1.0)
            drv.sample()
        assert err.value.reason == "bus_error"
        msg = str(err.value)
        assert "scripted bus" in msg and "bus error while" in msg
        assert "Traceback" not in msg and "\n" not in msg
        drv.disable()  # a dead bus: logged, never raised
        drv.close()
    finally:
        bus.fail_send = bus.fail_recv = None
        drv.close()
        bus.shutdown()


def test_transport_failure_during_enable_is_a_bus_error():
    bus = FailingBus()
    drv = CanopenDrive.from_config(make_cfg(), bus=bus)
    try:
        drv.open()
        bus.fail_send = BrokenPipeError(32, "Broken pipe")
        with pytest.raises(DriveError) as err:
            drv.enable()
        assert err.value.reason == "bus_error" and "BrokenPipeError" in str(err.value)
        drv.close()
    finally:
        bus.fail_send = None
        drv.close()
        bus.shutdown()


def test_receive_failure_in_the_sdo_phase_is_a_bus_error(caplog):
    """The notifier thread of the SDO phase keeps the error (no thread traceback); the SDO
    call that then times out reports the bus error."""
    bus = FailingBus()
    drv = CanopenDrive.from_config(make_cfg(sdo_timeout_s=0.05), bus=bus)
    bus.fail_recv = _can_error_with_traceback()
    try:
        with pytest.raises(DriveError) as err:
            drv.open()
        assert err.value.reason == "bus_error"
        assert "ConnectionResetError" in str(err.value) and "Traceback" not in str(err.value)
    finally:
        bus.fail_recv = None
        drv.close()
        bus.shutdown()


def test_emcy_pack_unpack():
    data = L.pack_emcy(0x8611, 0x21, b"\x01\x02")
    assert data == bytes.fromhex("11 86 21 01 02 00 00 00")
    assert L.unpack_emcy(data) == (0x8611, 0x21, b"\x01\x02\x00\x00\x00")
    assert L.unpack_emcy(b"\x00\x87\x11") == (0x8700, 0x11, b"\0" * 5)
    assert L.emcy_meaning(0x8611) == "following error"
    assert L.emcy_meaning(0x8700).startswith("sync controller")
    assert L.emcy_meaning(0x4210) == "temperature"  # class fallback
    assert L.heartbeat_payload(L.HB_OPERATIONAL) == b"\x05"
    assert L.heartbeat_payload(L.HB_PRE_OPERATIONAL) == b"\x7f"


def test_emcy_raises_drive_fault(scripted):
    drv, bus = scripted()
    bus.on_sync = lambda: TPDOS
    drv.enable()
    drv.sample()
    bus.on_sync = lambda: [(0x081, L.pack_emcy(0x8611, 0x21))] + TPDOS
    with pytest.raises(DriveFault, match="following error") as err:
        drv.sample()
    assert err.value.error_code == 0x8611


def test_fault_statusword_raises_drive_fault(scripted):
    drv, bus = scripted()
    bus.on_sync = lambda: TPDOS
    drv.enable()
    drv.sample()
    fault = frames("""
    181 08 02 40 E2 01 00 00 00
    281 00 00 00 00 10 23 0A 00
    381 00 00 00 00
    """)
    bus.on_sync = lambda: fault
    with pytest.raises(DriveFault, match="FAULT") as err:
        drv.sample()
    assert err.value.error_code == 0x2310


def test_heartbeat_consumer(scripted):
    drv, bus = scripted(make_cfg(heartbeat_period_s=0.02, heartbeat_timeout_s=0.05))
    bus.on_sync = lambda: TPDOS[:3]  # no heartbeat
    drv.enable()
    t0 = time.monotonic()
    with pytest.raises(DriveTimeout, match="heartbeat lost"):
        while time.monotonic() - t0 < 1.0:
            assert drv.sample().fresh
            time.sleep(0.002)
    assert 0.05 <= time.monotonic() - t0 < 0.05 + 0.15


def test_heartbeat_state_not_operational(scripted):
    drv, bus = scripted()
    bus.on_sync = lambda: TPDOS[:3] + [(0x701, b"\x7f")]
    drv.enable()
    with pytest.raises(DriveError, match="PRE-OPERATIONAL"):
        drv.sample()  # the heartbeat comes after the TPDOs: seen at the next cycle's drain
        drv.sample()


# -- the drive side, fed raw frames -----------------------------------------------------------
def ref_plant(**kw) -> Plant:
    return Plant(0.001, 1.0, encoder_resolution=1e-6, x0=0.001234, force_limit=100.0, **kw)


@pytest.fixture
def node_peer():
    with node_peers(ref_plant) as make:
        yield make


def test_node_boot_heartbeat_and_sdo(node_peer):
    node, peer = node_peer(heartbeat_period_s=0.02)
    peer.expect("701 00", skip=())  # boot-up
    peer.expect("701 7F", skip=())  # heartbeat, PRE-OPERATIONAL
    peer.send("601 40 00 10 00 00 00 00 00")
    peer.expect("581 43 00 10 00 92 01 02 00")
    peer.send("601 40 02 65 00 00 00 00 00")
    peer.expect("581 43 02 65 00 00 02 00 00")
    peer.send("601 40 76 60 00 00 00 00 00")  # rated force 100 N = 100000 mN
    peer.expect("581 43 76 60 00 A0 86 01 00")
    peer.send("601 2F 60 60 00 08 00 00 00")  # CSP: not supported
    peer.expect("581 80 60 60 00 30 00 09 06")
    peer.send("601 23 06 10 00 D0 07 00 00")  # 2 ms: not the plant's period
    peer.expect("581 80 06 10 00 30 00 09 06")
    peer.send("601 40 41 60 00 00 00 00 00")  # SWITCH ON DISABLED, remote
    peer.expect("581 4B 41 60 00 40 02 00 00")


def test_node_cycle_bytes(node_peer):
    node, peer = node_peer()
    ref = ref_plant()
    peer.send("""
    601 2F 60 60 00 0A 00 00 00
    000 01 01
    201 06 00 00 00 00 00
    201 07 00 00 00 00 00
    201 0F 00 00 00 00 00
    """)
    peer.expect("581 60 60 60 00 00 00 00 00")
    time.sleep(0.05)
    assert node.state is State.OPERATION_ENABLED and node.nmt_state == L.HB_OPERATIONAL
    peer.send("080")  # first SYNC in Operation Enabled: sample only
    peer.expect("""
    181 37 02 D2 04 00 00 00 00
    281 00 00 00 00 00 00 0A 00
    381 00 00 00 00
    """)
    peer.send("201 0F 00 E8 03 00 00\n080")  # 1000 per mille = 100 N for one period
    ref.step(100.0)
    tpdo1 = struct.pack("<Hih", 0x0237, round(ref.measured_position() * 1e6), 1000)
    tpdo2 = struct.pack("<ihbB", round(ref.v * 1e6), 0, 10, 0)  # SYNC without counter: echo 0
    peer.expect(f"181 {tpdo1.hex(' ')}\n281 {tpdo2.hex(' ')}\n381 00 00 00 00")
    assert node.plant.x == ref.x
    peer.send("201 0F 00 C4 FF 06 00\n080")  # -60 + 6 per mille offset = -5.4 N
    ref.step(-5.4)
    peer.expect(f"181 {struct.pack('<Hih', 0x0237, round(ref.measured_position() * 1e6), -54).hex(' ')}",
                skip=(0x701, 0x281, 0x381))
    assert node.plant.x == pytest.approx(ref.x, abs=1e-15)


def test_node_emcy_bytes(node_peer):
    node, peer = node_peer()
    peer.send("000 01 01\n201 06 00 00 00 00 00\n201 07 00 00 00 00 00\n201 0F 00 00 00 00 00")
    time.sleep(0.05)
    node.inject_fault(L.EC_OVERLOAD)
    peer.expect("081 10 23 03 00 00 00 00 00")  # 0x2310, register: generic + current
    peer.send("080")
    peer.expect("181 08 02 D2 04 00 00 00 00\n281 00 00 00 00 10 23 00 00\n381 00 00 00 00")
    peer.send("201 80 00 00 00 00 00")  # fault reset
    peer.expect("081 00 00 00 00 00 00 00 00")  # EMCY error reset
    assert node.state is State.SWITCH_ON_DISABLED


def test_node_sync_lost_emcy(node_peer):
    node, peer = node_peer(sync_lost_periods=5, sync_lost_min_s=0.02)
    peer.send("601 2F 60 60 00 0A 00 00 00\n000 01 01\n201 06 00 00 00 00 00\n"
              "201 07 00 00 00 00 00\n201 0F 00 00 00 00 00\n080")
    peer.expect("581 60 60 60 00 00 00 00 00")
    peer.expect("081 00 87 11 00 00 00 00 00", skip=(0x701, 0x181, 0x281, 0x381))
    assert node.state is State.FAULT and node.error_code == 0x8700


def test_node_remap_tpdo(node_peer):
    """CiA 301 remap by SDO: TPDO3 to contact force + statusword."""
    node, peer = node_peer()
    peer.send("601 2F 02 1A 00 00 00 00 00")  # sub 0 while valid: refused
    peer.expect("581 80 02 1A 00 22 00 00 08")
    peer.send("""
    601 23 02 18 01 81 03 00 80
    601 2F 02 1A 00 00 00 00 00
    601 23 02 1A 02 10 00 41 60
    601 2F 02 1A 00 02 00 00 00
    601 23 02 18 01 81 03 00 00
    601 23 02 1A 03 08 00 00 10
    """)
    peer.expect("""
    581 60 02 18 01 00 00 00 00
    581 60 02 1A 00 00 00 00 00
    581 60 02 1A 02 00 00 00 00
    581 60 02 1A 00 00 00 00 00
    581 60 02 18 01 00 00 00 00
    581 80 02 1A 03 22 00 00 08
    """)
    peer.send("000 01 01\n080")
    peer.expect("181 40 02 D2 04 00 00 00 00\n281 00 00 00 00 00 00 00 00\n381 00 00 00 00 40 02")


def test_eds_matches_the_shared_layout():
    import canopen

    from virtual_servo.canopen_node import EDS_PATH

    od = canopen.import_od(str(EDS_PATH), 3)
    assert od[0x1000].default == 0x00020192
    assert od[0x6502].default == 0x200
    for n, entries in L.DEFAULT_RPDO.items():
        com, mp = od[0x1400 + n - 1], od[0x1600 + n - 1]
        assert com[1].default == L.COB_RPDO[n - 1] + 3 and com[2].default == 1
        assert tuple(mp[i].default for i in range(1, mp[0].default + 1)) == entries
    for n, entries in L.DEFAULT_TPDO.items():
        com, mp = od[0x1800 + n - 1], od[0x1A00 + n - 1]
        assert com[1].default == L.COB_TPDO[n - 1] + 3 and com[2].default == 1
        assert tuple(mp[i].default for i in range(1, mp[0].default + 1)) == entries
        assert all(od[i].pdo_mappable for i, _ in L.compile_map(entries)[1])
    assert od[0x1803][1].default & L.COB_ID_INVALID
    assert [L.compile_map(e)[0].size for e in L.DEFAULT_TPDO.values()] == [8, 8, 4]
    assert L.compile_map(L.DEFAULT_RPDO[1])[0].size == 6
    with pytest.raises(ValueError, match="cannot be mapped"):
        L.compile_map([0x60FF0020])
    with pytest.raises(ValueError, match="exceeds"):
        L.compile_map([0x60640020, 0x606C0020, 0x60410010])
    assert L.compile_map([0x60410010, 0x00050008, 0x60640020])[0].format == "<H1xi"
