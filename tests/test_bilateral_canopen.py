"""Bilateral sessions over CANopen: master and slave as CiA 402 nodes 5 and 6 on ONE bus
(drivers/canopen_network.py), against the in-process virtual servo and a servo process on the
loopback hub; faults on one node stop both axes; bad configs exit 2 naming the key.

How close a CANopen run is to the direct run of the same seeds: the force command travels as
an int16 in per mille of the rated force (50 N in the bilateral drive files: steps of 0.05 N,
rounding error at most 0.025 N a cycle) and positions as whole encoder counts (1 um), which
the direct backend quantises the same way. Under the four-channel loop each axis sees about
Mn Kp / 2 = 2025 N/m, so the rounding acts as a dead band of 0.025 N / 2025 N/m = 12 um at
worst; it is a zero-mean dither, not a bias, so the metrics move little: measured on
bilateral1-no-delay, positions within 24 um, position error rms 0.07 um apart (of 8.8 um),
force error rms 0.6 mN apart (of 45 mN), transparency (a metric since removed) 0.001 apart, peak contact force 3 mN.
The bounds below are four to twenty times those, and hold whatever the
host's speed (lockstep: time passes only with SYNC).
"""
from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.protocol import cia301 as L
from drivers.protocol.cia402 import State
from hil.bilateral import COL, load_bilateral
from hil.bilateral_session import open_axes, run_bilateral
from hil.cli.main import main
from hil.scenarios import scenario_dir
from virtual_servo.testing import ROOT, servo_process, state_by_sdo

SCENARIO = "bilateral1-no-delay"
INPROC = ("../drives/virtual-servo-inprocess-master.yaml",
          "../drives/virtual-servo-inprocess-slave.yaml")
HUB = ("configs/drives/virtual-servo-hub-master.yaml", "configs/drives/virtual-servo-hub-slave.yaml")
#: the direct-vs-CANopen bounds (module docstring)
POSITION_M = 0.1e-3
POS_RMS_M = 1e-6
FORCE_RMS_N = 0.015
FORCE_TRACKING_N = 0.015
PEAK_N = 0.05
FAULT_AT_CYCLE = 300
DRIVES = scenario_dir().parent / "drives"


def load(*sets: str, drives=INPROC):
    extra = [f"drives.master={drives[0]}", f"drives.slave={drives[1]}"] if drives else []
    return load_bilateral(scenario_dir() / f"{SCENARIO}.yaml", [*sets, *extra])


def hub_drives() -> tuple[str, str]:
    return tuple(f"../../{p}" for p in HUB)  # relative to the scenario folder


def on_port(loaded, port: int):
    """The loaded scenario with both drives' socketcand port set to the hub's."""
    def fix(axis):
        bus = dataclasses.replace(axis.drive.bus, options=dict(axis.drive.bus.options, port=port))
        return dataclasses.replace(axis, drive=dataclasses.replace(axis.drive, bus=bus))
    return dataclasses.replace(loaded, master=fix(loaded.master), slave=fix(loaded.slave))


def nodes(dm, ds):
    """The in-process virtual servo nodes of both drives (kept after close)."""
    return dm.companions[0].node, ds.companions[0].node


def assert_matches_direct(res, direct) -> None:
    m, d = res.summary["metrics"], direct.summary["metrics"]
    assert res.outcome == direct.outcome == "completed", res.stop_reason
    assert len(res.rec) == len(direct.rec)
    for col in ("x_m", "x_s"):
        assert np.max(np.abs(res.rec[:, COL[col]] - direct.rec[:, COL[col]])) < POSITION_M, col
    assert m["position_error_rms_m"] == pytest.approx(d["position_error_rms_m"], abs=POS_RMS_M)
    assert m["force_error_rms_N"] == pytest.approx(d["force_error_rms_N"], abs=FORCE_RMS_N)
    assert m["force_tracking_rms_N"] == pytest.approx(d["force_tracking_rms_N"],
                                                      abs=FORCE_TRACKING_N)
    assert m["peak_contact_force_N"] == pytest.approx(d["peak_contact_force_N"], abs=PEAK_N)
    # the run did touch the wall: the comparison covers the contact
    assert d["peak_contact_force_N"] > 2.0


# --------------------------------------------------------------------------------------------
# one bus, two nodes, one SYNC per cycle
# --------------------------------------------------------------------------------------------


def on_interface(loaded, interface: str):
    """The loaded scenario with both drives' bus (and so their in-process nodes') on
    python-can interface ``interface``."""
    def fix(axis):
        bus = dataclasses.replace(axis.drive.bus, interface=interface)
        return dataclasses.replace(axis, drive=dataclasses.replace(axis.drive, bus=bus))
    return dataclasses.replace(loaded, master=fix(loaded.master), slave=fix(loaded.slave))


@pytest.mark.parametrize("interface", ["hilsync", "virtual"])
def test_two_nodes_in_process_match_the_direct_backend(interface, tmp_path):
    """hilsync hands frames over synchronously; python-can's virtual bus has the nodes read
    in notifier threads, so the TPDOs of both nodes arrive in any order."""
    sets = () if interface == "hilsync" else ("duration_s=3.0",)
    loaded = on_interface(load(*sets), interface)
    dm, ds = open_axes(loaded)
    assert dm._shared is ds._shared is not None  # equal drive.bus sections: one bus
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    direct = run_bilateral(load(*sets, drives=None))
    assert_matches_direct(res, direct)
    # each node saw exactly one SYNC per cycle, and the session sent no other
    n = len(res.rec)
    nm, ns = nodes(dm, ds)
    assert nm.stats["syncs"] == ns.stats["syncs"] == n == dm._shared.stats["syncs"]
    assert nm.stats["rpdo"] >= n and ns.stats["rpdo"] >= n
    for d in (dm, ds):  # every cycle's TPDOs came to their own drive, fresh
        assert d.stats["cycles"] == n and d.stats["missed"] == 0
        assert d.stats["late_tpdo"] == 0 and d.stats["other_frames"] == 0
    assert nm.state is ns.state is State.SWITCH_ON_DISABLED
    assert not (dm.is_open or ds.is_open)
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["outcome"] == "completed"


def test_canopen_scenario_runs_from_the_cli(capsys, tmp_path):
    code = main(["check", "bilateral1-no-delay-canopen"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "canopen/canopen drives" in out
    code = main(["run", "bilateral1-no-delay-canopen", "--set", "duration_s=1.0", "--out",
                 str(tmp_path / "r"), "--quiet", "--no-plots"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "completed" in out
    assert len((tmp_path / "r" / "samples.csv").read_text().splitlines()) == 1 + 1000


def test_two_nodes_over_the_hub_from_one_servo_process(tmp_path):
    with servo_process(HUB[0], str(ROOT / HUB[1]), hub=True, timeout=60.0) as servo:
        wait_for_line(servo, "servo node 6 ready")  # both nodes are up before the first line
        assert "servo node 5 ready" in servo.output
        loaded = on_port(load("duration_s=3.0", drives=hub_drives()), servo.hub_port)
        dm, ds = open_axes(loaded)
        res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
        states = {n: state_by_sdo(servo.hub_port, n) for n in (5, 6)}
    direct = run_bilateral(load("duration_s=3.0", drives=None))
    assert_matches_direct(res, direct)
    assert dm.stats["missed"] == ds.stats["missed"] == 0
    # the disable reached both nodes
    assert states == {5: State.SWITCH_ON_DISABLED, 6: State.SWITCH_ON_DISABLED}


def wait_for_line(servo, text: str, timeout: float = 30.0) -> None:
    """Until the servo process has printed ``text`` (its output is drained in a thread)."""
    deadline = time.monotonic() + timeout
    while text not in servo.output:
        assert time.monotonic() < deadline, servo.output
        time.sleep(0.01)


# --------------------------------------------------------------------------------------------
# a fault on one node stops both
# --------------------------------------------------------------------------------------------


def _at_cycle(drive, cycle: int, action) -> None:
    """Run ``action()`` just before ``drive``'s ``cycle``-th sample."""
    inner = drive._sample
    calls = {"n": 0}

    def sample():
        calls["n"] += 1
        if calls["n"] == cycle:
            action()
        return inner()

    drive._sample = sample


def _assert_stopped_with_recording(res, out: Path, dm, ds, at_least: int) -> None:
    assert res.outcome in ("safety_stop", "error"), res.outcome
    assert not (dm.enabled or ds.enabled or dm.is_open or ds.is_open)
    rows = len((out / "samples.csv").read_text().splitlines()) - 1
    assert rows == len(res.rec) >= at_least
    meta = json.loads((out / "run.json").read_text())
    assert meta["outcome"] == res.outcome and meta["stop_reason"] == res.stop_reason


def test_emcy_fault_on_the_slave_node_stops_both_axes(tmp_path):
    loaded = load()
    dm, ds = open_axes(loaded)
    # the fault comes between cycles: the master's exchange routes the EMCY to the slave drive
    _at_cycle(dm, FAULT_AT_CYCLE, lambda: ds.companions[0].node.inject_fault(L.EC_OVERLOAD))
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    _assert_stopped_with_recording(res, tmp_path, dm, ds, FAULT_AT_CYCLE - 1)
    assert res.outcome == "safety_stop"
    assert res.summary["failed_drive"] == "slave"
    assert "node 6" in res.stop_reason and "0x2310" in res.stop_reason
    assert len(res.rec) == FAULT_AT_CYCLE - 1  # stopped in the cycle the fault was seen
    nm, ns = nodes(dm, ds)
    assert nm.state is State.SWITCH_ON_DISABLED  # the master was disabled
    assert ns.state is State.FAULT and ns.error_code == L.EC_OVERLOAD
    assert ns._core.target == 0  # the slave's disable (zero torque) reached its node


def test_slave_node_going_silent_stops_both_axes_and_disables_both(tmp_path):
    loaded = load("duration_s=30.0")
    dm, ds = open_axes(loaded)

    def silence():
        ds.companions[0].node.heartbeat_enabled = False

    _at_cycle(dm, FAULT_AT_CYCLE, silence)
    t0 = time.monotonic()
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert time.monotonic() - t0 < 60.0
    _assert_stopped_with_recording(res, tmp_path, dm, ds, FAULT_AT_CYCLE)
    assert res.summary["failed_drive"] == "slave"
    assert "heartbeat" in res.stop_reason and "node 6" in res.stop_reason
    assert len(res.rec) < loaded.cfg.cycles
    nm, ns = nodes(dm, ds)
    # both nodes got the disable: the silent one by the RPDO sent at once on leaving the cycle
    assert nm.state is ns.state is State.SWITCH_ON_DISABLED


def test_slave_that_never_answers_in_open_leaves_the_master_disabled_and_closed(tmp_path):
    """Node 9 is not on the bus: the slave's open times out; the master, opened already on the
    shared bus, is disabled and closed, and the bus is shut down."""
    slave = tmp_path / "slave.yaml"
    slave.write_text(f"include: {DRIVES / 'virtual-servo-inprocess-slave.yaml'}\n"
                     "drive: {node_id: 9, virtual_servo: none, sdo_timeout_s: 0.2}\n")
    loaded = load_bilateral(scenario_with(tmp_path, DRIVES / "virtual-servo-inprocess-master.yaml",
                                          slave), [])
    dm, ds = open_axes(loaded)
    shared = dm._shared
    res = run_bilateral(loaded, tmp_path / "o", drives=(dm, ds))
    assert res.outcome == "error" and res.summary["failed_drive"] == "slave"
    assert "node 9" in res.stop_reason
    assert not (dm.enabled or dm.is_open or ds.is_open)
    assert shared.bus is None and shared.network is None
    assert dm.companions[0].node.state is State.SWITCH_ON_DISABLED


def test_hub_servo_killed_mid_run_stops_both_axes(tmp_path):
    with servo_process(HUB[0], str(ROOT / HUB[1]), hub=True, timeout=60.0) as servo:
        loaded = on_port(load("duration_s=60.0", drives=hub_drives()), servo.hub_port)
        dm, ds = open_axes(loaded)
        give_up = time.monotonic() + 120

        def kill_later():
            while dm.cycles < FAULT_AT_CYCLE and time.monotonic() < give_up:
                time.sleep(0.005)
            servo.proc.kill()

        threading.Thread(target=kill_later, daemon=True).start()
        res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    _assert_stopped_with_recording(res, tmp_path, dm, ds, FAULT_AT_CYCLE)
    assert res.outcome == "safety_stop"
    assert len(res.rec) < loaded.cfg.cycles


# --------------------------------------------------------------------------------------------
# bad configs
# --------------------------------------------------------------------------------------------


def cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def scenario_with(tmp_path, master, slave) -> Path:
    """The scenario with the drive files ``master`` and ``slave`` (paths)."""
    text = (scenario_dir() / f"{SCENARIO}.yaml").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("drives:"))
    p = tmp_path / "s.yaml"
    p.write_text(text.replace(line, f"drives: {{master: {master}, slave: {slave}}}"))
    return p


def test_mixed_kinds_exit_2_naming_the_key(capsys, tmp_path):
    p = scenario_with(tmp_path, DRIVES / "virtual-servo-inprocess-master.yaml",
                      DRIVES / "direct-thesis-motor.yaml")
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "drives.slave" in err and "canopen" in err and "direct" in err
    assert "Traceback" not in err


def test_same_node_id_twice_on_one_bus_exits_2(capsys, tmp_path):
    master = DRIVES / "virtual-servo-inprocess-master.yaml"
    p = scenario_with(tmp_path, master, master)
    for verb in ("check", "run"):
        code, _, err = cli(capsys, verb, str(p), "--out", str(tmp_path / "o")) \
            if verb == "run" else cli(capsys, verb, str(p))
        assert code == 2 and "drives.slave" in err and "node 5" in err, err
    assert not (tmp_path / "o").exists()


def test_one_bus_with_two_settings_exits_2(capsys, tmp_path):
    slave = tmp_path / "slave.yaml"
    inc = DRIVES / "virtual-servo-inprocess-slave.yaml"
    slave.write_text(f"include: {inc}\ndrive:\n  bus: {{bitrate: 500000}}\n")
    p = scenario_with(tmp_path, DRIVES / "virtual-servo-inprocess-master.yaml", slave)
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "drives.slave" in err and "drive.bus" in err


def test_one_hub_named_two_ways_is_one_bus_exits_2(capsys, tmp_path):
    """127.0.0.1 for the master and localhost for the slave name one socketcand server: one bus
    with two drive.bus sections (issue 21 E1: it ran as two buses, two SYNCs per cycle)."""
    slave = tmp_path / "slave.yaml"
    slave.write_text(f"include: {ROOT / HUB[1]}\ndrive:\n  bus:\n    options: {{host: localhost}}\n")
    p = scenario_with(tmp_path, ROOT / HUB[0], slave)
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "drives.slave" in err and "drive.bus" in err, err
    # the same node on that hub named two ways: one node twice
    same = tmp_path / "same.yaml"
    same.write_text(f"include: {ROOT / HUB[0]}\ndrive:\n  bus:\n    options: {{host: localhost}}\n")
    code, _, err = cli(capsys, "check", str(scenario_with(tmp_path, ROOT / HUB[0], same)))
    assert code == 2 and "drives.slave" in err and "node 5" in err, err


def test_one_node_id_on_two_hubs_is_two_buses(capsys, tmp_path):
    """Node 5 on two socketcand servers (other ports) is two nodes on two buses."""
    other = tmp_path / "other.yaml"
    other.write_text(f"include: {ROOT / HUB[0]}\ndrive:\n  bus:\n    options: {{port: 29538}}\n")
    code, _, err = cli(capsys, "check", str(scenario_with(tmp_path, ROOT / HUB[0], other)))
    assert code == 0, err


def test_one_serial_socket_named_two_ways_exits_2(capsys, tmp_path):
    """socket://localhost:P and socket://127.0.0.1:P are one port (issue 21 E1)."""
    slave = tmp_path / "slave.yaml"
    master = DRIVES / "virtual-servo-tcp-master.yaml"
    port = next(ln.split("socket://")[1].split('"')[0] for ln in master.read_text().splitlines()
                if "socket://" in ln and not ln.lstrip().startswith("#"))
    slave.write_text(f"include: {DRIVES / 'virtual-servo-tcp-slave.yaml'}\n"
                     f"drive: {{port: 'socket://localhost:{port.split(':')[1]}'}}\n")
    p = scenario_with(tmp_path, master, slave)
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "drives.slave" in err and "port" in err, err


def test_hil_servo_two_files_refuses_one_node_id_twice_and_two_buses(capsys, tmp_path):
    master = str(ROOT / HUB[0])
    code, _, err = cli(capsys, "servo", master, master)
    assert code == 2 and "drive.node_id 5" in err
    other = tmp_path / "other.yaml"
    other.write_text(f"include: {ROOT / HUB[1]}\ndrive:\n  bus: {{channel: can1}}\n")
    code, _, err = cli(capsys, "servo", master, str(other))
    assert code == 2 and "drive.bus" in err and "other.yaml" in err
    direct = str(ROOT / "configs/drives/direct-thesis-motor.yaml")
    code, _, err = cli(capsys, "servo", master, direct)
    assert code == 2 and "drive.kind" in err


def test_real_two_drive_example_and_its_slave_file_check(capsys, tmp_path):
    """The commented slave file of configs/drives/real-cia402-two-drives.example.yaml, as
    written there, makes a valid pair with it; the example alone as both drives is refused."""
    import shutil

    example = ROOT / "configs/drives/real-cia402-two-drives.example.yaml"
    shutil.copy(example, tmp_path / example.name)
    shutil.copy(ROOT / "virtual_servo/virtual_servo.eds", tmp_path / "my-drive.eds")
    lines = example.read_text().splitlines()
    start = lines.index("#   my-slave-drive.yaml:") + 1
    block = []
    for ln in lines[start:]:
        if not ln.startswith("#     "):
            break
        block.append(ln[len("#     "):])
    (tmp_path / "my-slave-drive.yaml").write_text("\n".join(block) + "\n")
    p = scenario_with(tmp_path, tmp_path / example.name, tmp_path / "my-slave-drive.yaml")
    code, out, err = cli(capsys, "check", str(p))
    assert code == 0, err
    assert "canopen/canopen drives" in out
    p = scenario_with(tmp_path, tmp_path / example.name, tmp_path / example.name)
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "drives.slave" in err and "node 1" in err
