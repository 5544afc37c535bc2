"""CanopenDrive (master) against VirtualServoNode (drive) over an in-process python-can virtual bus.

Each test uses its own channel name; a fixture fails any test that leaves a python-can virtual
bus open or a thread running.
"""
from __future__ import annotations

import math
import threading
import time
import uuid

import can
import can.interfaces.virtual as can_virtual
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drivers.canopen_drive import CanopenDrive
from drivers.protocol import cia301 as L
from drivers.protocol.cia402 import State
from drivers.protocol.drive import DriveError, DriveFault, DriveTimeout
from hil.config import load_config
from virtual_servo.canopen_node import EDS_PATH, VirtualServoNode, run_servo
from virtual_servo.direct import DirectDrive
from virtual_servo.plant import plant_from_config

PREFIX = "test-canopen-"


@pytest.fixture(autouse=True)
def no_leaks():
    """Fail a test that leaks a virtual bus (channel still registered) or a thread."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        extra = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not extra or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    with can_virtual.channels_lock:
        open_channels = [c for c in can_virtual.channels if str(c).startswith(PREFIX)]
        for c in open_channels:  # do not let one leak fail the following tests too
            del can_virtual.channels[c]
    assert not extra, f"threads leaked: {[t.name for t in extra]}"
    assert not open_channels, f"python-can virtual buses left open on {open_channels}"


@pytest.fixture
def channel():
    return PREFIX + uuid.uuid4().hex[:8]


def make_cfg(channel: str, **drive) -> object:
    plant = drive.pop("plant", {})
    safety = drive.pop("safety", {})
    ts = drive.pop("sample_time_s", 0.001)
    # lockstep-style: wait generously for feedback (a loaded 2-core VM can stall 50 ms)
    d = {"kind": "canopen", "bus": {"interface": "virtual", "channel": channel},
         "heartbeat_period_s": 0.05, "heartbeat_timeout_s": 0.3, "sdo_timeout_s": 0.3,
         "feedback_timeout_s": 0.5}
    d.update(drive)
    return load_config({"sample_time_s": ts, "drive": d, "plant": plant, "safety": safety})


class Servo:
    """A VirtualServoNode on its own bus object, closed by the fixture."""

    def __init__(self, cfg, **kw) -> None:
        self.bus = can.Bus(interface="virtual", channel=cfg.drive.bus.channel)
        self.plant = plant_from_config(cfg.plant, cfg.sample_time_s, cfg.seed)
        d = cfg.drive
        self.node = VirtualServoNode(self.bus, kw.pop("node_id", d.node_id), self.plant,
                                     cfg.sample_time_s, d.rated_force_N, d.counts_per_m,
                                     heartbeat_period_s=d.heartbeat_period_s, **kw)

    def close(self) -> None:
        self.node.close()
        self.bus.shutdown()


@pytest.fixture
def servo_factory():
    made = []

    def make(cfg, **kw):
        s = Servo(cfg, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


@pytest.fixture
def master_factory():
    """CanopenDrive on its own bus object (closed, bus shut down, by the fixture)."""
    made = []

    def make(cfg, **kw):
        bus = can.Bus(interface="virtual", channel=cfg.drive.bus.channel)
        drv = CanopenDrive.from_config(cfg, bus=bus, **kw)
        made.append((drv, bus))
        return drv

    yield make
    for drv, bus in made:
        drv.close()
        bus.shutdown()


def forces(n: int) -> list[float]:
    """A force sequence [N] that moves the plant both ways, not on the per-mille grid."""
    return [4.0 * math.sin(2 * math.pi * k / 400.0) + 0.37 * math.cos(k * 0.731) for k in range(n)]


def quantised(f: float, rated: float) -> float:
    return round(f / rated * 1000.0) * rated / 1000.0


def test_cycles_match_direct_drive(channel, servo_factory, master_factory):
    """The CAN loop moves the plant exactly as the direct backend does with the same per-mille
    forces; with the unquantised forces it stays within the torque resolution's effect."""
    cfg = make_cfg(channel, plant={"contact": {"enabled": True, "position_m": 0.004}})
    servo = servo_factory(cfg)
    drv = master_factory(cfg)
    direct_q = DirectDrive.from_config(cfg)  # fed the per-mille-quantised force
    direct = DirectDrive.from_config(cfg)  # fed the raw force
    drv.open()
    assert drv.identity["vendor_id"] == 0x534D4854
    drv.enable()
    assert servo.node.state is State.OPERATION_ENABLED
    direct_q.enable()
    direct.enable()
    n = 600
    rated = cfg.drive.rated_force_N
    max_dx = 0.0
    bound = 0.0  # sum over past periods of |force error| / m * Ts^2 * (periods since)
    err_sum = 0.0
    ts, m = cfg.sample_time_s, cfg.plant.mass_kg
    for f in forces(n):
        fb = drv.sample()
        fq = direct_q.sample()
        assert fb.fresh
        # same plant, same forces: bit-identical up to the counts -> m division
        assert fb.position_m == pytest.approx(fq.position_m, abs=1e-12)
        assert fb.velocity_m_s == pytest.approx(fq.velocity_m_s, abs=1.0 / cfg.drive.counts_per_m)
        assert fb.force_actual_N == pytest.approx(fq.force_actual_N, abs=rated / 2000 + 1e-9)
        assert fb.contact_force_N == pytest.approx(fq.contact_force_N, abs=1e-3)
        fr = direct.sample()
        max_dx = max(max_dx, abs(fb.position_m - fr.position_m))
        bound += err_sum * ts * ts / m
        err_sum += abs(quantised(f, rated) - f)
        drv.command(f)
        direct_q.command(quantised(f, rated))
        direct.command(f)
    assert servo.plant.x == direct_q.plant.x  # the very same floating-point trajectory
    assert drv.truth()["f_ext"] == pytest.approx(direct_q.plant.contact_force, abs=1e-3)
    # raw forces: the per-mille rounding (<= 0.05 N a period) integrates twice, open loop;
    # the gap stays inside that double-integral envelope (+1 count)
    assert max_dx <= bound + 1e-6, (max_dx, bound)
    print(f"open loop: max gap {max_dx * 1e6:.1f} um, envelope {bound * 1e6:.1f} um")
    assert drv.stats["missed"] == 0
    drv.disable()
    assert servo.node.state is State.SWITCH_ON_DISABLED
    drv.close()


def test_closed_loop_matches_direct_drive(channel, servo_factory, master_factory):
    """A PD position loop (Kp 900, Kv 60, 0.5 kg) to a 5 mm step: the CAN run and the direct run
    (raw forces) differ by at most the dead band that the torque resolution gives the loop."""
    cfg = make_cfg(channel)
    servo_factory(cfg)
    drv = master_factory(cfg)
    direct = DirectDrive.from_config(cfg)
    m, kp, kv, ref = cfg.plant.mass_kg, 900.0, 60.0, 0.005
    gap = 0.0
    drv.enable()
    direct.enable()
    for _ in range(1000):
        a, b = drv.sample(), direct.sample()
        gap = max(gap, abs(a.position_m - b.position_m))
        drv.command(m * (kp * (ref - a.position_m) - kv * a.velocity_m_s))
        direct.command(m * (kp * (ref - b.position_m) - kv * b.velocity_m_s))
    # PD only: it settles off the reference by (bias +- ripple) / (m Kp), 1.5 +- 0.3 N / 450 N/m
    p = cfg.plant
    assert a.position_m == pytest.approx(ref + p.bias_force_N / (m * kp), abs=p.bias_ripple_N / (m * kp))
    # the per-mille grid (0.1 N at 100 N rated) is a +-0.05 N dead band on the P term:
    # +-0.05 N / (m Kp) = +-111 um of position at rest
    assert gap <= cfg.drive.rated_force_N / 2000.0 / (m * kp) + 2e-6, gap
    print(f"closed loop: max gap {gap * 1e6:.1f} um")


def test_canopen_library_master_drives_the_node(channel, servo_factory):
    """A plain canopen master (RemoteNode / BaseNode402) reads identity and 0x6502 by SDO and
    enables the drive with ordinary controlwords over its PDOs."""
    cfg = make_cfg(channel)
    servo = servo_factory(cfg)
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel)
    try:
        node = BaseNode402(1, str(EDS_PATH))
        net.add_node(node)
        assert node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x1018][1].raw == 0x534D4854
        assert node.sdo[0x1018][2].raw == 0x402
        assert node.sdo[0x6502].raw & 0x200
        assert node.is_op_mode_supported("CYCLIC SYNCHRONOUS TORQUE")
        assert not node.is_op_mode_supported("CYCLIC SYNCHRONOUS POSITION")
        # SDO-only 402 walk
        node.sdo[0x6040].raw = 0x06
        assert node.sdo[0x6041].raw & 0x6F == 0x21
        node.sdo[0x6040].raw = 0x00
        assert servo.node.state is State.SWITCH_ON_DISABLED
        # the p402 helper over PDOs
        node.nmt.wait_for_heartbeat(1.0)
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
        net.sync.start(0.005)
        node.rpdo[1].start(0.005)
        try:
            node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            assert servo.node.mode == 10
            node.state = "OPERATION ENABLED"
            assert servo.node.state is State.OPERATION_ENABLED
            assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
            node.state = "SWITCH ON DISABLED"
            assert servo.node.state is State.SWITCH_ON_DISABLED
        finally:
            node.rpdo[1].stop()
            net.sync.stop()
    finally:
        net.disconnect()


def test_wrong_node_id_times_out(channel, servo_factory, master_factory):
    cfg = make_cfg(channel, node_id=5, sdo_timeout_s=0.2)
    servo_factory(cfg, node_id=1)
    drv = master_factory(cfg)
    t0 = time.monotonic()
    with pytest.raises(DriveTimeout) as err:
        drv.open()
    elapsed = time.monotonic() - t0
    assert "node 5" in str(err.value) and channel in str(err.value)
    # gives up after about its SDO timeout, never hangs (a generous bound: a busy host may
    # stall the wait by a few hundred ms)
    assert elapsed < 0.2 + 5.0
    assert not drv.is_open


def test_wrong_cycle_period_is_refused(channel, servo_factory, master_factory):
    servo_factory(make_cfg(channel))  # the servo runs its plant at 1 ms
    drv = master_factory(make_cfg(channel, sample_time_s=0.002))
    with pytest.raises(DriveError, match="0x1006"):
        drv.open()


def _run(drv, cycles: int, force: float = 0.0):
    fb = None
    for _ in range(cycles):
        fb = drv.sample()
        drv.command(force)
    return fb


def test_emcy_fault_then_reset_and_reenable(channel, servo_factory, master_factory):
    cfg = make_cfg(channel)
    servo = servo_factory(cfg)
    drv = master_factory(cfg)
    drv.enable()
    _run(drv, 5, 1.0)
    servo.node.inject_fault(L.EC_OVERLOAD)
    with pytest.raises(DriveFault) as err:
        _run(drv, 3)
    assert err.value.error_code == 0x2310
    assert "0x2310" in str(err.value) and "over current" in str(err.value)
    assert servo.node.state is State.FAULT
    drv.fault_reset()
    assert servo.node.state is State.SWITCH_ON_DISABLED
    drv.enable()
    fb = _run(drv, 5)
    assert fb.fresh and fb.error_code == 0
    # enable() also resets a fault by itself
    servo.node.inject_fault()
    drv.enable()
    assert servo.node.state is State.OPERATION_ENABLED
    assert _run(drv, 2).fresh


def test_overload_fault(channel, servo_factory, master_factory):
    cfg = make_cfg(channel, plant={"force_limit_N": 5.0})
    servo = servo_factory(cfg, overload_time_s=0.005)
    drv = master_factory(cfg)
    drv.enable()
    with pytest.raises(DriveFault) as err:
        _run(drv, 20, 10.0)
    assert err.value.error_code == L.EC_OVERLOAD
    assert servo.node.error_code == L.EC_OVERLOAD


def test_sync_watchdog_faults_the_drive(channel, servo_factory, master_factory):
    cfg = make_cfg(channel)
    servo = servo_factory(cfg, sync_lost_periods=10, sync_lost_min_s=0.15)
    drv = master_factory(cfg)
    drv.enable()
    _run(drv, 5)
    time.sleep(0.45)  # the master stops sending SYNC
    assert servo.node.state is State.FAULT
    assert servo.node.error_code == L.EC_SYNC_LOST
    with pytest.raises(DriveFault) as err:
        drv.sample()
    assert err.value.error_code == 0x8700


def test_heartbeat_lost(channel, servo_factory, master_factory):
    cfg = make_cfg(channel)  # heartbeat 50 ms, consumer timeout 0.3 s
    servo = servo_factory(cfg)
    drv = master_factory(cfg)
    drv.enable()
    _run(drv, 5)
    servo.node.heartbeat_enabled = False
    t0 = time.monotonic()
    with pytest.raises(DriveTimeout, match="heartbeat lost"):
        while time.monotonic() - t0 < 2.0:
            assert drv.sample().fresh  # PDOs still flow: only the heartbeat is missing
            drv.command(0.0)
            time.sleep(0.001)
    assert time.monotonic() - t0 < 0.3 + 0.05 + 0.15


def test_node_gone(channel, servo_factory, master_factory):
    cfg = make_cfg(channel, feedback_timeout_s=0.01)
    servo = servo_factory(cfg)
    drv = master_factory(cfg)
    drv.enable()
    _run(drv, 5)
    last = drv.last_feedback.position_m
    servo.node.close()
    t0 = time.monotonic()
    stale = 0
    with pytest.raises(DriveTimeout, match="heartbeat lost"):
        while time.monotonic() - t0 < 2.0:
            fb = drv.sample()
            assert not fb.fresh and fb.position_m == last  # last values, flagged stale
            stale += 1
    assert stale > 3
    assert time.monotonic() - t0 < 0.3 + 0.05 + 0.15
    t1 = time.monotonic()
    drv.close()  # the drive is gone: no SDO waits
    assert time.monotonic() - t1 < 0.1


def test_nmt_stop_is_an_error(channel, servo_factory, master_factory):
    cfg = make_cfg(channel)
    servo = servo_factory(cfg)
    drv = master_factory(cfg)
    drv.enable()
    _run(drv, 3)
    other = can.Bus(interface="virtual", channel=channel)
    try:
        other.send(can.Message(arbitration_id=0, data=[L.NMT_STOP, 1], is_extended_id=False))
        with pytest.raises(DriveError, match=r"NMT|OPERATION ENABLED"):
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:
                drv.sample()
    finally:
        other.shutdown()
    assert servo.node.nmt_state == L.HB_STOPPED
    assert servo.node.state is State.FAULT


def test_sdo_writes_remap_tpdo3_off(channel, servo_factory, master_factory):
    """drive.sdo writes are applied in order at set-up: here TPDO3 (contact force) is disabled."""
    cfg = make_cfg(channel, sdo=[{"index": 0x1802, "subindex": 1, "value": 0x80000381},
                                 {"index": 0x2002, "subindex": 0, "value": 250}])
    servo = servo_factory(cfg)
    drv = master_factory(cfg)
    drv.enable()
    fb = _run(drv, 3)
    assert fb.fresh and math.isnan(fb.contact_force_N)
    assert drv.truth() == {}
    assert len(drv.tpdos) == 2
    assert servo.node._overload_ms == 250


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_can_log(channel, servo_factory, master_factory, tmp_path, suffix):
    channel = channel + "-12345678"  # a channel name ending in a big number (BLF: 16-bit channel)
    cfg = make_cfg(channel)
    servo_factory(cfg)
    path = tmp_path / f"run{suffix}"
    drv = master_factory(cfg, can_log=path)
    drv.enable()
    _run(drv, 20, 2.0)
    drv.close()
    frames = list(can.LogReader(str(path)))
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x080) == 20
    assert ids.count(0x201) >= 21  # enable + 20 commands + disable
    assert ids.count(0x181) == 20 and ids.count(0x281) == 20 and ids.count(0x381) == 20
    assert 0x601 in ids and 0x581 in ids and 0x701 in ids and 0x000 in ids
    if suffix != ".log":  # the candump format has no direction
        assert all(not m.is_rx for m in frames if m.arbitration_id in (0x080, 0x201, 0x601))
        assert all(m.is_rx for m in frames if m.arbitration_id in (0x181, 0x581, 0x701))
    sync = next(m for m in frames if m.arbitration_id == 0x080)
    assert sync.dlc == 0
    tpdo1 = next(m for m in frames if m.arbitration_id == 0x181)
    assert bytes(tpdo1.data[:2]) == b"\x37\x02"  # statusword OPERATION ENABLED


def test_run_servo(channel, master_factory):
    cfg = make_cfg(channel)
    stop = threading.Event()
    ready = threading.Event()
    lines = []

    class Out:
        def write(self, s):
            lines.append(s)

        def flush(self):
            pass

    d = cfg.drive
    bus = can.Bus(interface="virtual", channel=d.bus.channel)
    plant = plant_from_config(cfg.plant, cfg.sample_time_s, cfg.seed)
    t = threading.Thread(target=run_servo,
                         args=(bus, d.node_id, plant, cfg.sample_time_s, d.rated_force_N,
                               d.counts_per_m),
                         kwargs=dict(heartbeat_period_s=d.heartbeat_period_s, stop_event=stop,
                                     ready_callback=lambda n: ready.set(), out=Out()))
    t.start()
    try:
        assert ready.wait(5.0)
        assert "ready" in "".join(lines)
        drv = master_factory(cfg)
        drv.enable()
        assert _run(drv, 10, 1.0).fresh
        drv.close()
    finally:
        stop.set()
        t.join(5.0)
        bus.shutdown()
    assert not t.is_alive()


def test_over_socketcand_hub():
    """Master and node on separate socketcand client buses through the loopback hub, as two
    processes would be."""
    from virtual_servo.hub import CanHub

    with CanHub() as hub:
        host, port = hub.address
        cfg = load_config({"drive": {
            "kind": "canopen", "node_id": 7, "heartbeat_period_s": 0.05, "heartbeat_timeout_s": 0.3,
            "feedback_timeout_s": 0.5,
            "bus": {"interface": "socketcand", "channel": "can0",
                    "options": {"host": host, "port": port}}}})
        nbus = can.Bus(interface="socketcand", channel="can0", host=host, port=port)
        node = VirtualServoNode(nbus, 7, plant_from_config(cfg.plant, cfg.sample_time_s),
                                cfg.sample_time_s, 100.0, 1e6, heartbeat_period_s=0.05)
        drv = CanopenDrive.from_config(cfg)  # opens its own socketcand bus
        try:
            drv.enable()
            fb = _run(drv, 200, 1.0)
            assert fb.fresh and drv.stats["missed"] == 0
            assert "socketcand:can0" in drv.where
        finally:
            drv.close()
            node.close()
            nbus.shutdown()


def test_over_the_hub_with_the_node_attached_in_process():
    """``hil servo --hub``: the node on the hub itself (frames handled in the hub's thread), the
    master a socketcand client; its RPDO and SYNC go in one write."""
    from virtual_servo.hub import CanHub

    with CanHub() as hub:
        host, port = hub.address
        cfg = load_config({"drive": {
            "kind": "canopen", "node_id": 7, "heartbeat_period_s": 0.05, "heartbeat_timeout_s": 0.3,
            "feedback_timeout_s": 0.5, "sync_counter": True,
            "bus": {"interface": "socketcand", "channel": "can0",
                    "options": {"host": host, "port": port}}}})
        nbus = hub.attach("can0")
        node = VirtualServoNode(nbus, 7, plant_from_config(cfg.plant, cfg.sample_time_s),
                                cfg.sample_time_s, 100.0, 1e6, heartbeat_period_s=0.05)
        drv = CanopenDrive.from_config(cfg)
        try:
            drv.enable()
            fb = _run(drv, 200, 1.0)
            assert fb.fresh and drv.stats["missed"] == 0 and drv.stats["partial"] == 0
            assert node.stats["syncs"] == 200 and node.stats["rpdo"] >= 199
            assert drv._batch and drv._pending_rpdo is not None  # the last command waits
            drv.disable()
            assert drv._pending_rpdo is None
            assert node.state.name == "SWITCH_ON_DISABLED"
        finally:
            drv.close()
            node.close()
            nbus.shutdown()
