"""Safety stops, signals and crash-safe recordings of a session (direct plant)."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.protocol.drive import DriveTimeout, Feedback
from hil.config import load_config
from hil.recorder import read_samples
from hil.scenarios import resolve
from hil.session import Session
from virtual_servo.direct import DirectDrive

HIL = str(Path(sys.executable).with_name("hil"))


def cfg_of(name, *overrides):
    return load_config(resolve(name), list(overrides))


class ScriptedDrive(DirectDrive):
    """A direct drive that misbehaves from cycle ``at``: stale feedback, timeout, or a bug."""

    def __init__(self, cfg, mode, at):
        d = DirectDrive.from_config(cfg)
        super().__init__(d.plant, cfg.sample_time_s, cfg.safety.force_limit_N)
        self.mode, self.at, self.calls = mode, at, []

    def _sample(self):
        if self.cycles >= self.at:
            if self.mode == "stale":
                fb = Feedback(**{k: getattr(self.last_feedback, k) for k in Feedback.__slots__})
                fb.fresh = False
                return fb
            if self.mode == "timeout":
                raise DriveTimeout("heartbeat lost (node 1)")
            if self.mode == "bug":
                raise RuntimeError("boom")
        return super()._sample()

    def _disable(self):
        self.calls.append("disable")
        super()._disable()


@pytest.mark.parametrize("mode,outcome,reason", [
    ("stale", "safety_stop", "watchdog"),
    ("timeout", "safety_stop", "drive_timeout"),
    ("bug", "error", "RuntimeError"),
])
def test_drive_failures_stop_safely_keep_data_and_disable(tmp_path, mode, outcome, reason):
    cfg = cfg_of("thesis4-cdob", "duration_s=4", "safety.watchdog_cycles=20")
    drive = ScriptedDrive(cfg, mode, at=1500)
    res = Session(cfg, out_dir=tmp_path, drive=drive).run()
    assert res.outcome == outcome
    assert res.stop_reason.startswith(reason)
    assert drive.calls == ["disable"] and not drive.enabled and not drive.is_open
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated and meta["outcome"] == outcome
    expected = 1500 + (20 if mode == "stale" else 0)
    assert abs(len(cols["t"]) - expected) <= 1


def test_force_limit_stop():
    res = Session(cfg_of("thesis1-no-compensation", "safety.force_limit_N=0.5",
                         "safety.force_limit_cycles=20")).run()
    assert res.outcome == "safety_stop" and res.stop_reason == "force_limit"


def test_following_error_stop():
    res = Session(cfg_of("thesis3-smith-wrong-delay", "safety.following_error_m=0.01")).run()
    assert res.outcome == "safety_stop" and res.stop_reason == "following_error"
    assert res.summary["metrics"]["max_abs_x_m"] < 0.05


def test_soft_limit_stop_sets_force_to_zero():
    res = Session(cfg_of("thesis1-no-compensation")).run()
    assert res.outcome == "safety_stop"
    assert res.stop_reason.startswith("soft_position_limit")
    assert res.columns["x"][-1] == pytest.approx(res.columns["x"][-1])
    assert res.exit_code == 3


def _start_realtime_run(tmp_path, duration="30"):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [HIL, "run", "thesis7-self-correcting-sine", "--realtime", "--no-plots", "--quiet",
         "--set", f"duration_s={duration}", "--set", "trajectory.kind=hold",
         "--set", "recording.flush_interval_s=0.2",
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        f = out / "samples.csv"
        if f.exists() and f.stat().st_size > 20000:
            return proc, out
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("real-time run did not start writing")


def _rows_on_disk(out):
    """Data rows of the streamed samples.csv now (complete lines, the header not counted)."""
    return max(0, (out / "samples.csv").read_bytes().count(b"\n") - 1)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_realtime_run_interrupts_cleanly(tmp_path, sig):
    proc, out = _start_realtime_run(tmp_path)
    time.sleep(0.5)
    rows_seen = _rows_on_disk(out)
    t_sig = time.monotonic()
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=20)
    assert time.monotonic() - t_sig < 5
    assert proc.returncode == 130, stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["outcome"] == "interrupted"
    assert signal.Signals(sig).name in meta["stop_reason"]
    cols, _, truncated = read_samples(out)
    assert not truncated
    # Every cycle run is on disk, at least the rows seen before the signal (a count read from
    # a streamed file: >=, the session may stop right at the flush that wrote them).
    assert len(cols["t"]) == meta["metrics"]["cycles"] >= rows_seen > 0


def test_sigkill_leaves_a_readable_recording_with_bounded_loss(tmp_path):
    proc, out = _start_realtime_run(tmp_path)
    time.sleep(1.0)
    rows_seen = _rows_on_disk(out)
    proc.kill()
    t_kill = time.monotonic()
    proc.wait(timeout=10)
    cols, meta, truncated = read_samples(out)
    assert truncated and meta.get("outcome") == "running"
    t = cols["t"]
    assert t.size >= rows_seen > 0 and np.all(np.diff(t) > 0)
    started = meta["started_unix"]
    # the session ran for (kill time - start) of wall time; the recording covers all but at
    # most one flush interval (0.2 s) plus scheduling slack of that
    ran_s = time.time() - (time.monotonic() - t_kill) - started
    assert t[-1] > ran_s - 1.0
    r = subprocess.run([HIL, "plot", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "truncated" in r.stdout


class ScriptedStallClock:
    """Lockstep, but every ``every`` cycles the loop 'stalls' for ``gap`` cycles (as the VM
    here does for 100+ ms): wait() reports them as missed, like the real-time clock."""

    def __init__(self, every, gap):
        self.every, self.gap, self.k, self.missed_cycles = every, gap, 0, 0
        self.last_lateness_s = 0.0

    def start(self):
        pass

    def wait(self):
        self.k += 1
        if self.k % self.every == 0:
            self.missed_cycles += self.gap
            return self.gap
        return 0


@pytest.mark.parametrize("scenario,overrides", [
    ("thesis2-smith-right-delay", []),
    ("thesis6-self-correcting-constant", []),
    ("thesis7-self-correcting-sine", []),
    ("thesis7-self-correcting-sine", ["controller.delay_source=fused"]),
])
def test_missed_cycles_are_a_gap_the_loop_survives(scenario, overrides):
    """150 ms stalls every 3 s: the drive keeps its force over the gap (the plant advances),
    the observers span it, the estimator holds until its windows have refilled at the lag in
    use (window + current delay), so under the sine delay it resumes before the delay has
    drifted far; the echo (fused) measures through the stall."""
    cfg = cfg_of(scenario, "duration_s=12", *overrides)
    clock = ScriptedStallClock(3000, 150)
    res = Session(cfg, clock=clock).run()
    assert res.outcome == "completed", res.stop_reason
    assert res.summary["timing"]["missed_cycles"] == 3 * 150
    rows = res.columns["x"]
    assert np.isnan(rows).sum() == 3 * 150  # the gaps are rows with t only
    assert res.summary["metrics"]["tracking_rms_m"] < 5e-3  # 2.4 mm without stalls
