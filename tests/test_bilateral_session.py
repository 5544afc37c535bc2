"""The bilateral session's stops, real time and serial drives (docs/bilateral.md, "Real time,
serial drives and safety").

Safety first: whatever ends a bilateral run (completed, a drive error or fault on either axis,
its watchdog, an exception in open/enable of either drive, a signal), both drives are disabled
and closed, the rows so far are on disk and the reason names the drive. The drives are the
direct plant behind small scripted wrappers that log what was asked of them and fail on cue;
the serial tests run two in-process virtual servos on loopback TCP. Nothing here asserts a
real-time figure: the host can pause 100+ ms, so deadlines missed are counted, not forbidden.
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

import hil.bilateral_session as bs
from drivers.protocol.cia402 import State
from drivers.protocol.drive import DriveFault, DriveTimeout, Feedback
from drivers.serial_drive import SerialDrive
from hil.bilateral import COLUMNS, load_bilateral
from hil.bilateral_session import run_bilateral
from hil.cli.main import main
from hil.scenarios import scenario_dir
from hil.session import HOST_STALL_FACTOR, RAMP_CYCLES
from virtual_servo.direct import DirectDrive
from virtual_servo.plant import plant_from_config
from virtual_servo.serial_endpoint import SerialServo, TcpTransport

DRIVES = scenario_dir().parent / "drives"
SCENARIO = scenario_dir() / "bilateral1-no-delay.yaml"
SERIAL = ["drives.master=../drives/virtual-servo-tcp-master.yaml",
          "drives.slave=../drives/virtual-servo-tcp-slave.yaml"]


def loaded_of(*sets: str, duration: float = 1.0):
    return load_bilateral(SCENARIO, [f"duration_s={duration}", *sets])


def rows_on_disk(out: Path) -> int:
    lines = (out / "samples.csv").read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    return len(lines) - 1


def run_json(out: Path) -> dict:
    return json.loads((out / "run.json").read_text())


class Logged(DirectDrive):
    """The direct plant of one axis that logs (role, event) for every public call and fails on
    cue: ``fail`` in open/enable/sample/command raises ``exc`` there (sample, command: on the
    ``at``-th call, counting from 0); ``stale_from`` returns stale feedback from that sample on
    (``stale_at``: only at those samples); ``hooks[n]()`` runs before sample n, ``on_enable``
    inside enable; ``kind`` is what the drive calls itself."""

    def __init__(self, axis, role: str, log: list, *, fail: str = "", at: int = 0, exc=None,
                 stale_from: int | None = None, stale_at=(), kind: str = "direct",
                 exchange_s: float = 0.0) -> None:
        d = DirectDrive.from_config(axis)
        super().__init__(d.plant, axis.sample_time_s, axis.safety.force_limit_N)
        self.kind = kind
        self.role, self.log = role, log
        self.fail, self.at = fail, at
        self.exc = exc if exc is not None else DriveFault(f"{role}: overcurrent", 0x2310)
        self.stale_from, self.stale_at = stale_from, set(stale_at)
        self.exchange_s = exchange_s
        self.hooks: dict = {}
        self.on_enable = None
        self.samples = self.commands = 0
        self.forces: list[float] = []

    def _event(self, what: str) -> None:
        self.log.append((self.role, what))

    def open(self):
        self._event("open")
        if self.fail == "open":
            raise self.exc
        super().open()

    def enable(self):
        self._event("enable")
        if self.on_enable is not None:
            self.on_enable()
        if self.fail == "enable":
            raise self.exc
        super().enable()

    def disable(self):
        self._event("disable")
        super().disable()

    def close(self):
        self._event("close")
        super().close()

    def _sample(self):
        n = self.samples
        self.samples += 1
        h = self.hooks.pop(n, None)
        if h is not None:
            h()
        if self.exchange_s:
            time.sleep(self.exchange_s)
        if self.fail == "sample" and n >= self.at:
            raise self.exc
        fb = super()._sample()
        if (self.stale_from is not None and n >= self.stale_from) or n in self.stale_at:
            fb = Feedback(**{k: getattr(fb, k) for k in Feedback.__slots__})
            fb.fresh = False
        return fb

    def _command(self, force_N):
        n = self.commands
        self.commands += 1
        if self.fail == "command" and n >= self.at:
            raise self.exc
        self.forces.append(force_N)
        super()._command(force_N)


def pair(loaded, log, master: dict | None = None, slave: dict | None = None):
    return (Logged(loaded.master, "master", log, **(master or {})),
            Logged(loaded.slave, "slave", log, **(slave or {})))


def assert_both_stopped(dm, ds, log) -> None:
    for d in (dm, ds):
        assert (d.role, "disable") in log and (d.role, "close") in log
        assert not d.enabled and not d.is_open


# --------------------------------------------------------------------------------------------
# every stop: both drives disabled and closed, the recording kept, the drive named
# --------------------------------------------------------------------------------------------


def test_completed_run_disables_and_closes_both(tmp_path):
    log: list = []
    loaded = loaded_of(duration=0.5)
    dm, ds = pair(loaded, log)
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "completed" and res.exit_code == 0 and res.failed_drive is None
    assert log[:4] == [("master", "open"), ("slave", "open"), ("master", "enable"),
                       ("slave", "enable")]
    assert_both_stopped(dm, ds, log)
    assert rows_on_disk(tmp_path) == 500
    meta = run_json(tmp_path)
    assert meta["outcome"] == "completed" and meta["failed_drive"] is None
    assert meta["timing"]["clock"] == "lockstep" and meta["timing"]["missed_cycles"] == 0
    assert meta["drives"] == {"master": "direct", "slave": "direct"}


def test_recording_is_on_disk_while_the_run_goes(tmp_path):
    """samples.csv grows as the run goes (every STREAM_CYCLES cycles): a process killed
    outright loses at most the last block. Seen from inside the run, before sample 900."""
    log: list = []
    loaded = loaded_of(duration=1.0)
    dm, ds = pair(loaded, log)
    seen = {}
    dm.hooks[900] = lambda: seen.setdefault("rows", rows_on_disk(tmp_path))
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "completed"
    assert 900 - bs.STREAM_CYCLES <= seen["rows"] <= 900
    assert rows_on_disk(tmp_path) == 1000
    # the streamed file is the whole recording, row for row (9 significant digits)
    on_disk = np.genfromtxt(tmp_path / "samples.csv", delimiter=",", skip_header=1)
    assert on_disk.shape == res.rec.shape
    assert np.allclose(on_disk, res.rec, rtol=1e-8, atol=0, equal_nan=True)


@pytest.mark.parametrize("role", ["master", "slave"])
@pytest.mark.parametrize("where", ["sample", "command"])
def test_a_drive_error_in_the_cycles_stops_both_and_keeps_the_rows(tmp_path, role, where):
    log: list = []
    loaded = loaded_of()
    spec = {"fail": where, "at": 300}
    dm, ds = pair(loaded, log, **{role: spec})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "safety_stop" and res.exit_code == 3
    assert res.failed_drive == role
    assert res.stop_reason.startswith(f"{role} drive: drive_fault") and "overcurrent" in \
        res.stop_reason
    assert_both_stopped(dm, ds, log)
    assert rows_on_disk(tmp_path) == 300  # the cycles before the failing one
    meta = run_json(tmp_path)
    assert meta["outcome"] == "safety_stop" and meta["failed_drive"] == role
    assert role in meta["stop_reason"] and meta["metrics"]["cycles"] == 300


def test_a_bug_in_a_drive_is_an_error_naming_it(tmp_path):
    log: list = []
    loaded = loaded_of()
    dm, ds = pair(loaded, log, slave={"fail": "sample", "at": 120,
                                      "exc": ZeroDivisionError("division by zero")})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "error" and res.exit_code == 1 and res.failed_drive == "slave"
    assert res.stop_reason == "slave drive: ZeroDivisionError: division by zero"
    assert_both_stopped(dm, ds, log)
    assert rows_on_disk(tmp_path) == 120


def test_slave_failing_to_open_after_the_master_opened(tmp_path):
    log: list = []
    loaded = loaded_of()
    dm, ds = pair(loaded, log, slave={"fail": "open",
                                      "exc": DriveTimeout("no drive answers on the port")})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "error" and res.exit_code == 1 and res.failed_drive == "slave"
    assert res.stop_reason == ("slave drive: drive_timeout: no drive answers on the port "
                               "(during open)")
    assert ("master", "open") in log and ("master", "enable") not in log
    assert_both_stopped(dm, ds, log)
    assert dm.forces == [] and ds.forces == []
    assert rows_on_disk(tmp_path) == 0 and run_json(tmp_path)["failed_drive"] == "slave"


def test_master_failing_to_open_never_opens_the_slave(tmp_path):
    log: list = []
    loaded = loaded_of()
    dm, ds = pair(loaded, log, master={"fail": "open", "exc": OSError("port busy")})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "error" and res.failed_drive == "master"
    assert "master drive: OSError: port busy" in res.stop_reason
    assert ("slave", "open") not in log
    assert ("master", "disable") in log and ("slave", "disable") in log


def test_slave_failing_to_enable_disables_the_enabled_master(tmp_path):
    log: list = []
    loaded = loaded_of()
    dm, ds = pair(loaded, log, slave={"fail": "enable",
                                      "exc": DriveFault("stays in FAULT", 0x5530)})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "error" and res.failed_drive == "slave"
    assert res.stop_reason.endswith("(during enable)") and "stays in FAULT" in res.stop_reason
    # the master was enabled: it is disabled again, and no force reached either drive
    assert log.index(("master", "enable")) < log.index(("master", "disable"))
    assert_both_stopped(dm, ds, log)
    assert dm.forces == [] and ds.forces == []


def test_watchdog_stops_on_a_drive_that_stops_answering(tmp_path):
    log: list = []
    loaded = loaded_of()
    watchdog = loaded.slave.safety.watchdog_cycles
    dm, ds = pair(loaded, log, slave={"stale_from": 200})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "safety_stop" and res.failed_drive == "slave"
    assert res.stop_reason == f"slave drive: watchdog: no fresh feedback for {watchdog} cycles"
    assert_both_stopped(dm, ds, log)
    assert rows_on_disk(tmp_path) == 200 + watchdog - 1
    assert run_json(tmp_path)["timing"]["stale_cycles"] == {"master": 0, "slave": watchdog}


def test_sigint_during_the_cycles_interrupts_ramps_down_and_disables_both(tmp_path):
    log: list = []
    loaded = loaded_of(duration=2.0)
    dm, ds = pair(loaded, log)
    dm.hooks[400] = lambda: os.kill(os.getpid(), signal.SIGINT)
    before = signal.getsignal(signal.SIGINT)
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds), handle_signals=True)
    assert signal.getsignal(signal.SIGINT) is before  # restored
    assert res.outcome == "interrupted" and res.exit_code == 130
    assert res.stop_reason == "signal SIGINT" and res.failed_drive is None
    assert_both_stopped(dm, ds, log)
    # the cycle the signal came in completes; the next one does not start
    assert rows_on_disk(tmp_path) == 401
    # both forces ramped to zero before the disable (RAMP_CYCLES cycles after the last row)
    for d in (dm, ds):
        assert len(d.forces) == 401 + RAMP_CYCLES and d.forces[-1] == 0.0
    assert run_json(tmp_path)["outcome"] == "interrupted"


def test_sigterm_while_the_slave_enables_aborts_before_any_force(tmp_path):
    log: list = []
    loaded = loaded_of()
    dm, ds = pair(loaded, log)
    ds.on_enable = lambda: os.kill(os.getpid(), signal.SIGTERM)
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds), handle_signals=True)
    assert res.outcome == "interrupted" and res.stop_reason == "signal SIGTERM"
    assert res.exit_code == 130
    assert not ds.enabled and dm.forces == [] and ds.forces == []
    assert_both_stopped(dm, ds, log)
    assert rows_on_disk(tmp_path) == 0


def test_hil_run_exits_130_on_a_signal(tmp_path, monkeypatch, capsys):
    """Through the CLI: the session's drives replaced by logged ones, SIGTERM mid-run."""
    log: list = []
    made: list = []

    def fake_open_drive(axis, **_):
        role = "master" if axis.name.endswith("-master") else "slave"
        d = Logged(axis, role, log)
        if role == "slave":
            d.hooks[250] = lambda: os.kill(os.getpid(), signal.SIGTERM)
        made.append(d)
        return d

    monkeypatch.setattr(bs, "open_drive", fake_open_drive)
    out = tmp_path / "rec"
    code = main(["run", str(SCENARIO), "--set", "duration_s=2", "--out", str(out), "--quiet",
                 "--no-plots"])
    capsys.readouterr()
    assert code == 130
    assert len(made) == 2 and all(not d.enabled and not d.is_open for d in made)
    assert {r for r, e in log if e == "disable"} == {"master", "slave"}
    meta = run_json(out)
    assert meta["outcome"] == "interrupted" and meta["stop_reason"] == "signal SIGTERM"
    assert rows_on_disk(out) == 251


# --------------------------------------------------------------------------------------------
# real time
# --------------------------------------------------------------------------------------------


class ScriptedClock:
    """A clock whose ``wait()`` returns the scripted missed deadlines at given waits (never
    sleeping); lateness is a whole period after a miss, else 0."""

    def __init__(self, ts: float, missed: dict) -> None:
        self.ts, self.script = ts, dict(missed)
        self.waits = 0
        self.missed_cycles = 0
        self.last_lateness_s = 0.0
        self.started = False

    def start(self) -> None:
        self.started = True

    def wait(self) -> int:
        n = self.script.get(self.waits, 0)
        self.waits += 1
        self.missed_cycles += n
        self.last_lateness_s = self.ts if n else 0.0
        return n

    def summary(self) -> dict:
        return {"lateness_max_s": self.ts if self.missed_cycles else 0.0,
                "missed_cycles": self.missed_cycles, "cycles": self.waits}


def test_missed_deadlines_counted_and_stale_feedback_after_a_stall_counted_apart(tmp_path):
    log: list = []
    loaded = loaded_of()
    missed = {100: 3, 500: 2}
    clock = ScriptedClock(loaded.cfg.sample_time_s, missed)
    # the slave's feedback is late exactly after the host's own stalls: not the drive's fault
    dm, ds = pair(loaded, log, slave={"stale_at": tuple(missed)})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds), clock=clock)
    assert res.outcome == "completed", res.stop_reason
    assert clock.started and clock.waits == loaded.cfg.cycles  # once per cycle
    t = run_json(tmp_path)["timing"]
    assert t["missed_cycles"] == sum(missed.values())
    assert t["stale_cycles"] == {"master": 0, "slave": 0}
    assert t["stale_cycles_after_host_stall"] == {"master": 0, "slave": len(missed)}


def test_stale_feedback_after_host_stalls_stops_only_after_four_watchdogs(tmp_path):
    log: list = []
    loaded = loaded_of()
    watchdog = loaded.slave.safety.watchdog_cycles
    # from cycle 200 on this process stalls every cycle and the slave's feedback is stale
    clock = ScriptedClock(loaded.cfg.sample_time_s, dict.fromkeys(range(200, 1000), 1))
    dm, ds = pair(loaded, log, slave={"stale_from": 200})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds), clock=clock)
    assert res.outcome == "safety_stop" and res.failed_drive == "slave"
    n = HOST_STALL_FACTOR * watchdog
    assert res.stop_reason == (f"slave drive: watchdog: no fresh feedback for {n} cycles ({n} "
                               f"of them right after stalls of this process)")
    assert rows_on_disk(tmp_path) == 200 + n - 1
    assert_both_stopped(dm, ds, log)


def test_realtime_run_is_paced_by_the_wall_clock(tmp_path):
    loaded = loaded_of("clock=realtime", duration=0.3)
    res = run_bilateral(loaded, tmp_path)
    assert res.outcome == "completed", res.stop_reason
    meta = run_json(tmp_path)
    t, m = meta["timing"], meta["metrics"]
    assert t["clock"] == "realtime" and t["cycles"] == 300
    for key in ("lateness_median_s", "lateness_p99_s", "lateness_max_s"):
        assert t[key] >= 0.0
    assert isinstance(t["missed_cycles"], int) and t["missed_cycles"] >= 0
    # one cycle per period: never faster than the wall clock (slower when deadlines are missed)
    assert m["wall_s"] >= 0.299 * 0.999
    assert meta["arming"] == {"skipped": "direct backend"}


def test_arming_refuses_drives_that_cannot_keep_the_period(tmp_path):
    log: list = []
    loaded = loaded_of("clock=realtime", "realtime.arming_cycles=20",
                       "realtime.arming_timeout_s=0.2")
    # each exchange takes 3 ms against a 1 ms period: never in time
    dm, ds = pair(loaded, log, master={"kind": "scripted"},
                  slave={"kind": "scripted", "exchange_s": 0.003})
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "safety_stop" and res.exit_code == 3
    assert res.stop_reason.startswith("arming: both drives answered in time in at most 0")
    assert_both_stopped(dm, ds, log)
    meta = run_json(tmp_path)
    assert meta["arming"]["passed"] is False and meta["arming"]["fastest_period_s"] >= 0.0037
    assert meta["metrics"]["cycles"] == 0 and rows_on_disk(tmp_path) == 0
    # no cycle ran on the wall clock: no lateness figures (issue 21 nit: they read 0 us)
    assert meta["timing"]["cycles"] == 0
    for key in ("lateness_median_s", "lateness_p99_s", "lateness_max_s"):
        assert meta["timing"][key] is None


def test_sigint_while_arming_interrupts_without_control(tmp_path):
    log: list = []
    loaded = loaded_of("clock=realtime", "realtime.arming_cycles=1000",
                       "realtime.arming_timeout_s=10", "realtime.arming_force=zero")
    dm, ds = pair(loaded, log, master={"kind": "scripted"}, slave={"kind": "scripted"})
    ds.hooks[5] = lambda: os.kill(os.getpid(), signal.SIGINT)
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds), handle_signals=True)
    assert res.outcome == "interrupted" and res.stop_reason == "signal SIGINT"
    assert res.exit_code == 130 and res.failed_drive is None
    assert_both_stopped(dm, ds, log)
    # the arming held both at zero force; the loop never ran
    assert set(dm.forces) == set(ds.forces) == {0.0} and rows_on_disk(tmp_path) == 0


# --------------------------------------------------------------------------------------------
# two serial drives (two in-process virtual servos on loopback TCP)
# --------------------------------------------------------------------------------------------

#: time-outs for tests that do not test them: the host can pause 100+ ms (threads, one GIL)
ROBUST = {"feedback_timeout_s": 1.0, "heartbeat_timeout_s": 2.0}


def robust(loaded, **drive):
    """``loaded`` with both drive sections' time-outs (or those of ``drive``) replaced."""
    axes = {r: getattr(loaded, r) for r in ("master", "slave")}
    for r, a in axes.items():
        axes[r] = dataclasses.replace(a, drive=dataclasses.replace(a.drive, **{**ROBUST,
                                                                               **drive}))
    return dataclasses.replace(loaded, **axes)


class HookedSerial(SerialDrive):
    """A SerialDrive running ``hooks[n]()`` before sample n."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.hooks: dict = {}
        self.samples = 0

    def _sample(self):
        h = self.hooks.pop(self.samples, None)
        self.samples += 1
        if h is not None:
            h()
        return super()._sample()


@pytest.fixture
def serial_pair():
    """``make(loaded)`` -> (servos, drives): one virtual servo per axis on its own loopback TCP
    port, built from the axis's plant (the slave's with the scenario's wall)."""
    made: list = []

    def make(loaded):
        servos, drives = [], []
        for axis in (loaded.master, loaded.slave):
            d = axis.drive
            s = SerialServo(TcpTransport("127.0.0.1", 0),
                            plant_from_config(axis.plant, axis.sample_time_s, axis.seed),
                            axis.sample_time_s, d.rated_force_N, d.counts_per_m,
                            heartbeat_period_s=d.heartbeat_period_s)
            made.append(s)
            servos.append(s.start())
            drives.append(HookedSerial.from_config(axis, port=s.url))
        return servos, drives

    yield make
    for s in made:
        s.close()
        assert s.exception is None, s.exception


def test_serial_drive_files_load_as_two_ports():
    loaded = loaded_of(*SERIAL)
    assert loaded.master.drive.kind == loaded.slave.drive.kind == "serial"
    assert loaded.master.drive.port != loaded.slave.drive.port
    # the slave's servo plant holds the scenario's wall (the environment section)
    assert loaded.slave.plant.contact.enabled and loaded.slave.plant.contact.position_m == 0.008
    assert not loaded.master.plant.contact.enabled


@pytest.mark.slow
def test_bilateral_over_two_serial_servos_matches_direct(tmp_path, serial_pair):
    loaded = robust(loaded_of(*SERIAL, duration=4.5))
    servos, (dm, ds) = serial_pair(loaded)
    res = run_bilateral(loaded, tmp_path / "serial", drives=(dm, ds))
    direct = run_bilateral(loaded_of(duration=4.5), tmp_path / "direct")
    assert res.outcome == direct.outcome == "completed", res.stop_reason
    meta = run_json(tmp_path / "serial")
    assert meta["drives"] == {"master": "serial", "slave": "serial"}
    for role in ("master", "slave"):
        st = meta["drive_stats"][role]
        assert st["cycles"] == 4500 and st["feedback_timeouts"] == 0 and st["crc_errors"] == 0
    m, d = res.summary["metrics"], direct.summary["metrics"]
    # the same experiment up to the serial link's force resolution (0.1 N, per mille of 100 N)
    assert d["peak_contact_force_N"] > 4.0  # the operator did push into the wall
    assert abs(m["peak_contact_force_N"] - d["peak_contact_force_N"]) < 0.2
    assert abs(m["position_error_rms_m"] - d["position_error_rms_m"]) < 0.02e-3
    assert abs(m["max_penetration_m"] - d["max_penetration_m"]) < 0.05e-3
    assert m["force_error_rms_N"] < d["force_error_rms_N"] + 0.05
    assert abs(m["force_tracking_rms_N"] - d["force_tracking_rms_N"]) < 0.1
    for s in servos:
        assert s.state is State.SWITCH_ON_DISABLED  # both disabled at the end


@pytest.mark.slow
def test_a_serial_slave_fault_stops_both_servos(tmp_path, serial_pair):
    loaded = robust(loaded_of(*SERIAL))
    servos, (dm, ds) = serial_pair(loaded)
    ds.hooks[300] = servos[1].inject_fault
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "safety_stop" and res.failed_drive == "slave"
    assert res.stop_reason.startswith("slave drive: drive_fault")
    rows = rows_on_disk(tmp_path)
    assert 300 <= rows < 310  # the fault shows within a few cycles of its injection
    assert servos[0].state is State.SWITCH_ON_DISABLED  # the master's drive was disabled
    assert servos[1].state is State.FAULT
    assert not dm.is_open and not ds.is_open
    assert run_json(tmp_path)["failed_drive"] == "slave"


@pytest.mark.slow
def test_a_serial_master_that_falls_silent_stops_both(tmp_path, serial_pair):
    """The master's servo stops sending anything (no feedback, no heartbeat): its heartbeat
    consumer ends the run with a safety stop naming it; the slave is disabled."""
    loaded = robust(loaded_of(*SERIAL, duration=3.0), feedback_timeout_s=0.2,
                    heartbeat_timeout_s=1.0)
    servos, (dm, ds) = serial_pair(loaded)

    def silence():
        servos[0].silent = True

    dm.hooks[400] = silence
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "safety_stop" and res.failed_drive == "master", res.stop_reason
    assert res.stop_reason.startswith("master drive: drive_timeout") and "heartbeat lost" in \
        res.stop_reason
    assert 400 <= rows_on_disk(tmp_path) < 400 + 50  # 1 s of 0.2 s waits: about 5 cycles
    assert servos[1].state is State.SWITCH_ON_DISABLED
    assert not dm.is_open and not ds.is_open


@pytest.mark.slow
def test_serial_realtime_arms_and_the_watchdog_stops_a_silent_slave(tmp_path, serial_pair):
    """On the wall clock at 5 ms (the exchanges take well under 1 ms): arming passes, then the
    slave servo stops sending feedback and its watchdog ends the run."""
    loaded = loaded_of(*SERIAL, "clock=realtime", "sample_time_s=0.005",
                       "realtime.arming_cycles=5", "realtime.arming_timeout_s=10",
                       duration=3.0)
    loaded = robust(loaded)
    loaded = dataclasses.replace(loaded, slave=dataclasses.replace(
        loaded.slave, safety=dataclasses.replace(loaded.slave.safety, watchdog_cycles=10)))
    servos, (dm, ds) = serial_pair(loaded)

    def mute():
        servos[1].feedback_muted = True

    ds.hooks[200] = mute
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    meta = run_json(tmp_path)
    assert meta["arming"]["passed"] is True, meta["arming"]
    assert res.outcome == "safety_stop" and res.failed_drive == "slave", res.stop_reason
    assert "watchdog: no fresh feedback" in res.stop_reason
    # the feedback wait was capped for real time (40 % of the period per drive)
    assert any("capped" in w for w in meta["realtime_warnings"])
    assert meta["timing"]["clock"] == "realtime" and meta["timing"]["missed_cycles"] >= 0
    # the drive's samples 0..199 were the arming's and then the loop's; the watchdog trips on
    # the 10th stale cycle (up to 4x later when this process stalled meanwhile)
    first_muted = 200 - meta["arming"]["cycles"]
    assert first_muted + 9 <= rows_on_disk(tmp_path) <= first_muted + 4 * 10
    assert servos[0].state is State.SWITCH_ON_DISABLED
    assert not dm.is_open and not ds.is_open


# --------------------------------------------------------------------------------------------
# bad configs: exit 2, the key named (hil run and hil check)
# --------------------------------------------------------------------------------------------


def cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def scen(tmp_path, text: str) -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(text.replace("DIRECT", str(DRIVES / "direct-thesis-motor.yaml"))
                 .replace("TCPM", str(DRIVES / "virtual-servo-tcp-master.yaml"))
                 .replace("TCPS", str(DRIVES / "virtual-servo-tcp-slave.yaml")))
    return p


@pytest.mark.parametrize("verb", ["run", "check"])
def test_the_same_port_twice_exits_2_naming_the_slave(capsys, tmp_path, verb):
    p = scen(tmp_path, "drives: {master: TCPM, slave: TCPM}\noperator: {kind: none}\n")
    extra = ["--out", tmp_path / "o"] if verb == "run" else []
    code, _, err = cli(capsys, verb, p, *extra)
    assert code == 2 and "drives.slave" in err and "s.yaml:1" in err
    assert "socket://127.0.0.1:29541" in err and "own port" in err and "Traceback" not in err
    assert not (tmp_path / "o" / "run.json").exists()


def test_the_same_can_node_twice_exits_2_naming_the_slave(capsys):
    master = DRIVES / "virtual-servo-inprocess-master.yaml"  # CANopen node 5
    code, _, err = cli(capsys, "check", scenario_dir() / "bilateral1-no-delay.yaml", "--set",
                       f"drives.master={master}", "--set", f"drives.slave={master}")
    assert code == 2 and "drives.slave" in err and "own node" in err


def test_mixed_drive_kinds_exit_2_naming_the_slave(capsys, tmp_path):
    p = scen(tmp_path, "drives: {master: TCPM, slave: DIRECT}\noperator: {kind: none}\n")
    code, _, err = cli(capsys, "check", p)
    assert code == 2 and "drives.slave" in err and "'serial'" in err and "'direct'" in err


@pytest.mark.parametrize("verb", ["run", "check"])
def test_one_drive_missing_exits_2(capsys, tmp_path, verb):
    p = scen(tmp_path, "drives: {slave: DIRECT}\noperator: {kind: none}\n")
    code, _, err = cli(capsys, verb, p, *(["--out", tmp_path / "o"] if verb == "run" else []))
    assert code == 2 and "drives.master" in err and "missing" in err


def test_operator_on_single_axis_scenario_check_exits_2(capsys, tmp_path):
    p = scen(tmp_path, "include: DIRECT\noperator: {kind: none}\n")
    code, _, err = cli(capsys, "check", p)
    assert code == 2 and "operator" in err and "drives: {master: FILE, slave: FILE}" in err


@pytest.mark.parametrize("verb", ["run", "check"])
def test_bilateral_scenario_with_drive_option_exits_2(capsys, tmp_path, verb):
    code, _, err = cli(capsys, verb, SCENARIO, "--drive", DRIVES / "direct-thesis-motor.yaml",
                       *(["--out", tmp_path / "o"] if verb == "run" else []))
    assert code == 2 and "--drive" in err and "drives: {master: FILE, slave: FILE}" in err


@pytest.mark.parametrize("setting, key", [
    ("clock=wallclock", "clock"),
    ("realtime.arming_cycles=-1", "realtime.arming_cycles"),
    ("realtime.spin_margin=0.001", "realtime.spin_margin"),
    ("realtime.arming_force=full", "realtime.arming_force"),
])
def test_bad_realtime_settings_exit_2_naming_the_key(capsys, setting, key):
    code, _, err = cli(capsys, "check", SCENARIO, "--set", setting)
    assert code == 2 and key in err and "Traceback" not in err


def test_check_and_run_realtime_accepted(capsys, tmp_path):
    code, out, err = cli(capsys, "check", SCENARIO, "--set", "clock=realtime")
    assert code == 0 and "realtime" in out, err
    code, out, err = cli(capsys, "run", SCENARIO, "--realtime", "--set", "duration_s=0.2",
                         "--out", tmp_path / "o", "--quiet", "--no-plots")
    assert code == 0, err
    assert "missed cycles" in out
    assert run_json(tmp_path / "o")["timing"]["clock"] == "realtime"


def test_hil_plot_of_a_bilateral_recording(tmp_path, capsys):
    """`hil plot DIR` knows the bilateral header; a damaged last line (a process killed while
    writing) is left out and the rest plotted."""
    run_bilateral(loaded_of(duration=0.5), tmp_path)
    (tmp_path / "bilateral.png").unlink(missing_ok=True)
    assert main(["plot", str(tmp_path)]) == 0
    assert (tmp_path / "bilateral.png").stat().st_size > 0
    with open(tmp_path / "samples.csv", "ab") as fh:
        fh.write(b"0.5,0.01,3")  # cut mid-line
    (tmp_path / "bilateral.png").unlink()
    assert main(["plot", str(tmp_path)]) == 0
    assert (tmp_path / "bilateral.png").is_file()
    assert "bilateral.png" in capsys.readouterr().out


def _signal_swallowed() -> None:
    """SIGINT whose exception a library swallowed (an ``except BaseException`` around a
    socket call): the session's handler has seen the signal, nothing propagates."""
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # delivered by now
    except BaseException:  # noqa: BLE001 (the point of the test)
        pass


def test_signal_seen_inside_an_arming_sample_sends_no_further_hold_force(tmp_path):
    """Issue 21 E9: the signal is checked after each sample, before its hold force is
    commanded (or batched with the next SYNC): the slave sampled 6 times, commanded 5."""
    log: list = []
    loaded = loaded_of("clock=realtime", "realtime.arming_cycles=1000",
                       "realtime.arming_timeout_s=10", "realtime.arming_force=zero")
    dm, ds = pair(loaded, log, master={"kind": "scripted"}, slave={"kind": "scripted"})
    ds.hooks[5] = _signal_swallowed
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds), handle_signals=True)
    assert res.outcome == "interrupted" and res.stop_reason == "signal SIGINT"
    assert ds.samples == 6 and ds.commands == 5, (ds.samples, ds.commands)
    assert dm.commands == 6  # its sixth hold force went out before the signal came
    assert_both_stopped(dm, ds, log)


class _FarAway(Logged):
    """A drive whose position reads 1e300 m from its fourth sample on."""

    def _sample(self):
        fb = super()._sample()
        if self.samples > 3:
            fb = Feedback(**{k: getattr(fb, k) for k in Feedback.__slots__})
            fb.position_m = 1e300
        return fb


def test_position_stop_reason_prints_numbers_briefly(tmp_path):
    """Issue 21 nit: a stop reason with a 300-digit position; numbers in messages as %g."""
    log: list = []
    loaded = loaded_of()
    dm = Logged(loaded.master, "master", log)
    ds = _FarAway(loaded.slave, "slave", log)
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    assert res.outcome == "safety_stop" and "position limit" in res.stop_reason
    assert "x_s 1e+300 m" in res.stop_reason and len(res.stop_reason) < 120, res.stop_reason
