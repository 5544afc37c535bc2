"""Sessions against the virtual servo as a CANopen node: in-process buses and across processes.

How close a CAN run is to the direct run of the same seed: the target force travels as an
int16 in per mille of the rated force (20 N in the virtual-servo configs, so steps of 0.02 N,
rounding error at most 0.01 N per cycle). Under the PD loop (Mn Kp = 450 N/m) that rounding
acts as a dead band of 0.01 N / 450 N/m = 22 um; the encoder adds up to 1 um. The rounding
also nudges the delay estimate, which the Smith predictor feeds back, so we allow twice the
dead band: positions agree within 50 um (measured: 24-32 um), tracking metrics within 3 %.
"""
import dataclasses
import signal
import socket
import time

import can
import numpy as np
import pytest

from hil.config import load_config
from hil.recorder import read_samples
from hil.scenarios import resolve
from hil.session import Session
from virtual_servo.testing import servo_process, state_by_sdo

DEAD_BAND_M = 2 * 0.01 / (0.5 * 900.0) + 2e-6
KILL_AFTER_CYCLES = 200
#: the real-time tests over the hub run at 5 ms: three processes and TCP hops per cycle keep
#: that on a slow, busy host, where 1 ms is refused by the arming phase
HUB_REALTIME_PERIOD_S = 0.005


def with_drive(drive_yaml, *overrides, scenario="thesis7-self-correcting-sine", duration=4):
    base = load_config(resolve(scenario), [f"duration_s={duration}"])
    d = load_config(f"configs/drives/{drive_yaml}", list(overrides))
    return base, dataclasses.replace(base, drive=d.drive, plant=d.plant)


@pytest.mark.parametrize("interface", ["virtual", "hilsync"])
def test_inprocess_bus_matches_direct_run(interface, tmp_path):
    base, cfg = with_drive("virtual-servo-inprocess.yaml", f"drive.bus.interface={interface}",
                           f"drive.bus.channel=t-{interface}")
    log = tmp_path / "frames.asc"
    can_run = Session(cfg, out_dir=tmp_path / "can", drive_kwargs={"can_log": str(log)}).run()
    direct = Session(base).run()
    assert can_run.outcome == "completed", can_run.stop_reason
    dx = np.abs(can_run.columns["x"] - direct.columns["x"])
    assert dx.max() <= DEAD_BAND_M
    assert can_run.summary["tracking_rms_m"] == pytest.approx(direct.summary["tracking_rms_m"],
                                                              rel=0.03)
    # the frame log is python-can's: SYNC, RPDO1 and TPDO1..3 of node 5 are in it
    ids = {m.arbitration_id for m in can.LogReader(str(log))}
    assert {0x080, 0x205, 0x185, 0x285, 0x385} <= ids
    cols, meta, truncated = read_samples(tmp_path / "can")
    assert not truncated and meta["drive"] == "canopen"
    # the contact force column comes through TPDO3 (0x2001); no contact here: zeros
    assert np.all(np.isfinite(cols["f_ext"])) and np.all(cols["f_ext"] == 0.0)


def test_wrong_node_id_gives_a_clear_error_within_the_sdo_timeout():
    _, cfg = with_drive("virtual-servo-inprocess.yaml", "drive.bus.channel=t-wrong-id",
                        "drive.sdo_timeout_s=0.3")
    # the in-process servo is node 5; ask for node 9 on the same bus
    cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, node_id=9))
    from drivers.canopen_drive import CanopenDrive
    from virtual_servo.inprocess import InProcessCanServo
    from virtual_servo.plant import plant_from_config

    drive = CanopenDrive.from_config(cfg)
    d = cfg.drive
    drive.companions.append(InProcessCanServo(
        d.bus, 5, plant_from_config(cfg.plant, cfg.sample_time_s), cfg.sample_time_s,
        d.rated_force_N, d.counts_per_m, heartbeat_period_s=d.heartbeat_period_s))
    t0 = time.monotonic()
    res = Session(cfg, drive=drive).run()
    assert time.monotonic() - t0 < 3.0
    assert res.outcome == "error"
    assert "node 9" in res.stop_reason and "drive_timeout during open" in res.stop_reason


@pytest.mark.slow
def test_servo_in_a_separate_process_over_the_loopback_hub(tmp_path):
    with servo_process("configs/drives/virtual-servo-hub.yaml", hub=True) as hub:
        base, cfg = with_drive("virtual-servo-hub.yaml", f"drive.bus.options.port={hub.hub_port}",
                               duration=3)
        res = Session(cfg, out_dir=tmp_path).run()
    direct = Session(base).run()
    assert res.outcome == "completed", res.stop_reason
    dx = np.abs(res.columns["x"] - direct.columns["x"])
    assert dx.max() <= DEAD_BAND_M
    assert res.summary["estimator"]["rtt_est_rmse_s"] < 0.006


@pytest.mark.slow
def test_servo_killed_mid_run_stops_safely_with_recording_intact(tmp_path):
    with servo_process("configs/drives/virtual-servo-hub.yaml", hub=True) as hub:
        port = hub.hub_port
        # the servo process also runs the hub: kill a separate servo instead, keep the hub
        with servo_process("configs/drives/virtual-servo-hub.yaml", "--set", "drive.node_id=6",
                           "--set", f"drive.bus.options.port={port}") as second:
            servo = second.proc
            _, cfg = with_drive("virtual-servo-hub.yaml", f"drive.bus.options.port={port}",
                                "drive.node_id=6", duration=30)
            session = Session(cfg, out_dir=tmp_path)
            killed = {}

            def kill_later():
                # in cycles, not seconds: a slow host runs the lockstep loop at ~1x real time
                while session.core.k < KILL_AFTER_CYCLES and time.monotonic() < give_up:
                    time.sleep(0.01)
                servo.send_signal(signal.SIGKILL)
                killed["t"] = time.monotonic()

            give_up = time.monotonic() + 120

            import threading

            threading.Thread(target=kill_later, daemon=True).start()
            res = session.run()
            stopped = time.monotonic()
    assert res.outcome == "safety_stop"
    assert "heartbeat" in res.stop_reason or "watchdog" in res.stop_reason
    # heartbeat timeout 0.5 s + one feedback timeout 0.5 s; the rest is slack for a busy host
    assert stopped - killed["t"] < 10.0
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated and meta["outcome"] == "safety_stop"
    assert len(cols["t"]) == meta["metrics"]["cycles"] >= KILL_AFTER_CYCLES


@pytest.mark.slow
def test_garbage_on_the_hub_does_not_disturb_a_session(tmp_path):
    with servo_process("configs/drives/virtual-servo-hub.yaml", hub=True) as hub:
        port = hub.hub_port
        _, cfg = with_drive("virtual-servo-hub.yaml", f"drive.bus.options.port={port}",
                            duration=2)
        junk = socket.create_connection(("127.0.0.1", port))
        junk.sendall(b"< hi >\x00\xff garbage < send zz 9 qq > " + b"A" * 70000)
        res = Session(cfg, out_dir=tmp_path).run()
        junk.close()
    assert res.outcome == "completed", res.stop_reason


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_realtime_run_against_servo_process_disables_the_drive(tmp_path, sig):
    import json
    import subprocess

    from drivers.protocol.cia402 import State
    from virtual_servo.testing import HIL, ROOT

    with servo_process("configs/drives/virtual-servo-hub.yaml", "--set",
                       f"sample_time_s={HUB_REALTIME_PERIOD_S}", hub=True) as hub:
        port = hub.hub_port
        out = tmp_path / "run"
        proc = subprocess.Popen(
            [HIL, "run", "thesis7-self-correcting-sine", "--realtime", "--quiet", "--no-plots",
             "--drive", str(ROOT / "configs/drives/virtual-servo-hub.yaml"),
             "--set", f"drive.bus.options.port={port}", "--set", "duration_s=600",
             "--set", f"sample_time_s={HUB_REALTIME_PERIOD_S}",
             "--set", "realtime.arming_timeout_s=10",
             "--set", "trajectory.kind=hold",  # VM stalls must not end the run first
             "--set", "recording.flush_interval_s=0.2", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            f = out / "samples.csv"
            if f.exists() and f.stat().st_size > 20000:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"session ended before the signal: {proc.communicate()}"
        time.sleep(0.5)
        rows_seen = max(0, (out / "samples.csv").read_bytes().count(b"\n") - 1)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=20)
        state = state_by_sdo(port)
    assert proc.returncode == 130, stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["outcome"] == "interrupted"
    cols, _, truncated = read_samples(out)
    # Every cycle run is on disk, at least the rows seen before the signal (>=: the session
    # may stop right at the flush that wrote them).
    assert not truncated and len(cols["t"]) == meta["metrics"]["cycles"] >= rows_seen > 0
    assert meta["arming"]["passed"] is True
    assert state is State.SWITCH_ON_DISABLED
