"""A bilateral session on a real SocketCAN vcan0: master and slave as CiA 402 nodes 5 and 6 of
one servo process, the session's two drives on ONE socket (drivers/canopen_network.py), one SYNC
per cycle (runs inside the vcan guest here). Bounds as tests/test_bilateral_canopen.py."""
import dataclasses
import json
import time

import can
import numpy as np
import pytest

from drivers.canopen_network import SharedCanopenBus
from drivers.protocol.cia402 import State
from hil.bilateral import COL, load_bilateral
from hil.bilateral_session import run_bilateral
from hil.scenarios import scenario_dir
from hil.session import open_drive
from virtual_servo.testing import ROOT, servo_process

MASTER = "configs/drives/virtual-servo-vcan-master.yaml"
SLAVE = "configs/drives/virtual-servo-vcan-slave.yaml"
SCENARIO = scenario_dir() / "bilateral1-no-delay.yaml"
DURATION = 2.0


def on_channel(loaded, channel):
    def fix(axis):
        bus = dataclasses.replace(axis.drive.bus, channel=channel)
        return dataclasses.replace(axis, drive=dataclasses.replace(axis.drive, bus=bus))
    return dataclasses.replace(loaded, master=fix(loaded.master), slave=fix(loaded.slave))


def test_two_nodes_on_one_vcan_socket_match_the_direct_backend(vcan_channel, tmp_path):
    sets = [f"duration_s={DURATION}"]
    loaded = on_channel(load_bilateral(SCENARIO, [*sets, f"drives.master=../../{MASTER}",
                                                  f"drives.slave=../../{SLAVE}"]), vcan_channel)
    assert loaded.master.drive.bus == loaded.slave.drive.bus
    logs = {role: tmp_path / f"{role}.asc" for role in ("master", "slave")}
    with servo_process(MASTER, str(ROOT / SLAVE), "--set", f"drive.bus.channel={vcan_channel}",
                       timeout=60.0) as servo:
        deadline = time.monotonic() + 30.0  # both nodes are up before the first ready line
        while "servo node 6 ready" not in servo.output:
            assert time.monotonic() < deadline, servo.output
            time.sleep(0.01)
        shared = SharedCanopenBus(loaded.master.drive.bus)
        dm = open_drive(loaded.master, network=shared, can_log=str(logs["master"]))
        ds = open_drive(loaded.slave, network=shared, can_log=str(logs["slave"]))
        res = run_bilateral(loaded, tmp_path / "run", drives=(dm, ds))
    direct = run_bilateral(load_bilateral(SCENARIO, sets))
    assert res.outcome == direct.outcome == "completed", res.stop_reason
    n = len(res.rec)
    assert n == len(direct.rec) == loaded.cfg.cycles
    for col in ("x_m", "x_s"):
        assert np.max(np.abs(res.rec[:, COL[col]] - direct.rec[:, COL[col]])) < 0.1e-3, col
    m, d = res.summary["metrics"], direct.summary["metrics"]
    assert m["position_error_rms_m"] == pytest.approx(d["position_error_rms_m"], abs=1e-6)
    assert m["force_error_rms_N"] == pytest.approx(d["force_error_rms_N"], abs=0.015)
    # one SYNC per cycle on the wire, every node answered each one once (nothing late, nothing
    # from another SYNC), each drive got its own node's TPDOs only
    assert shared.stats["syncs"] == n
    for drive in (dm, ds):
        s = drive.stats
        assert s["cycles"] == n and s["missed"] == s["late_tpdo"] == s["mismatched"] == 0, s
    frames = {role: list(can.LogReader(str(p))) for role, p in logs.items()}
    ids = {role: {f.arbitration_id for f in fs} for role, fs in frames.items()}
    assert {0x080, 0x185, 0x285, 0x205, 0x705} <= ids["master"]
    assert {0x080, 0x186, 0x286, 0x206, 0x706} <= ids["slave"]
    assert not ids["master"] & {0x186, 0x286, 0x386, 0x206}
    assert not ids["slave"] & {0x185, 0x285, 0x385, 0x205}
    assert sum(f.arbitration_id == 0x080 for f in frames["master"]) == n
    assert json.loads((tmp_path / "run" / "run.json").read_text())["outcome"] == "completed"
    assert not (dm.is_open or ds.is_open)


def test_disable_reaches_both_nodes_over_vcan(vcan_channel, vcan_bus):
    """After a short session both nodes report SWITCH ON DISABLED (read by SDO)."""
    import canopen

    from drivers.protocol.cia402 import state_from_statusword

    loaded = on_channel(load_bilateral(SCENARIO, ["duration_s=0.5", f"drives.master=../../{MASTER}",
                                                  f"drives.slave=../../{SLAVE}"]), vcan_channel)
    with servo_process(MASTER, str(ROOT / SLAVE), "--set", f"drive.bus.channel={vcan_channel}",
                       timeout=60.0):
        res = run_bilateral(loaded)
        assert res.outcome == "completed", res.stop_reason
        net = canopen.Network(vcan_bus())
        net.notifier = can.Notifier(net.bus, net.listeners, 0.05)
        try:
            states = {}
            for node_id in (5, 6):
                node = net.add_node(node_id, canopen.objectdictionary.ObjectDictionary())
                node.sdo.RESPONSE_TIMEOUT = 2.0
                raw = node.sdo.upload(0x6041, 0)
                states[node_id] = state_from_statusword(int.from_bytes(raw[:2], "little"))
        finally:
            net.notifier.stop(1.0)
    assert states == {5: State.SWITCH_ON_DISABLED, 6: State.SWITCH_ON_DISABLED}
