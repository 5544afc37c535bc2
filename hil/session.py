"""A HIL session: build the loop from a :class:`RunConfig`, run it, record it, stop safely.

Lifecycle: configure (build kernels, link, recorder; open the drive) -> activate (enable the
drive) -> cycles -> deactivate (ramp force to zero, disable the drive) -> close (flush the
recording, write run.json). Whatever ends the run — completion, a safety stop, a drive that
stops answering, Ctrl-C/SIGTERM, a bug — the drive is left disabled and the rows recorded so far
are on disk.
"""
from __future__ import annotations

import gc
import logging
import math
import platform
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import drivers
from drivers.base import Drive, DriveError
from estimator_cy._control import KINDS, DelayShaper, MasterSide, RobotSide
from hil import metrics
from hil._cycle import ALL_COLUMNS, REASONS, STOP_REASONS, LoopCore
from hil.clock import LockstepClock, RealtimeClock
from hil.config import RunConfig
from hil.link import build_link
from hil.recorder import Recorder
from hil.trajectory import reference

log = logging.getLogger("hil.session")

OUTCOME_EXIT = {"completed": 0, "safety_stop": 3, "interrupted": 130, "error": 1}
SOURCES = {"correlation": 0, "echo": 1, "fused": 2}
LOW_CONFIDENCE = {"hold": 0, "cdob": 1, "stop": 2}
RECORD_ROWS = 1 << 15
RAMP_CYCLES = 20


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived during the run."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@dataclass
class RunResult:
    outcome: str
    stop_reason: str
    summary: dict
    out_dir: Path | None
    columns: dict = field(repr=False, default_factory=dict)

    @property
    def exit_code(self) -> int:
        return OUTCOME_EXIT.get(self.outcome, 1)


def needs_estimator(cfg: RunConfig) -> bool:
    c = cfg.controller
    if c.kind == "smith_adaptive" and c.delay_source in ("correlation", "fused"):
        return True
    return cfg.estimator.observe


def make_estimator(cfg: RunConfig):
    """The compiled DelayEstimator for the run's estimator settings (lags in samples)."""
    from estimator_cy import DelayEstimator

    e, ts = cfg.estimator, cfg.sample_time_s
    return DelayEstimator(
        window=max(3, int(round(e.window_s / ts))),
        max_lag=int(round(e.max_lag_s / ts)),
        min_lag=int(round(e.min_lag_s / ts)),
        decimation=e.decimation,
        min_variance=e.min_variance,
        min_peak=e.min_peak,
        ambiguity=e.ambiguity,
    )


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("smith-hil", "numpy", "python-can", "canopen", "pyserial", "PyYAML", "Cython"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


class Session:
    """One run of the loop against one drive."""

    def __init__(self, cfg: RunConfig, *, out_dir: str | Path | None = None,
                 drive: Drive | None = None, progress: bool = False, status: bool = False,
                 handle_signals: bool = False, drive_kwargs: dict | None = None,
                 clock=None) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.drive = drive if drive is not None else drivers.open_drive(cfg, **(drive_kwargs or {}))
        self.progress = progress
        self.status = status
        self.handle_signals = handle_signals
        self._signal: int | None = None
        #: a clock to use instead of the configured one (tests: scripted missed cycles)
        self.clock = clock
        self._build()

    # -- configure ---------------------------------------------------------------------
    def _build(self) -> None:
        cfg, ts, n = self.cfg, self.cfg.sample_time_s, self.cfg.cycles
        t = np.arange(n) * ts
        x_ref, v_ref = reference(cfg.trajectory, t)
        self.x_ref = np.ascontiguousarray(x_ref)
        self.v_ref = np.ascontiguousarray(v_ref)
        self.link = build_link(cfg.link, ts, n, cfg.seed)
        r = cfg.robot
        self.robot = RobotSide(ts, r.mass_kg, r.velocity_cutoff_rad_s, r.dob_cutoff_rad_s, r.dob,
                               r.rfob.bias_force_N, r.rfob.bias_ripple_N,
                               r.rfob.bias_ripple_period_m, r.rfob.viscous_Ns_per_m)
        c, e = cfg.controller, cfg.estimator
        estimating = needs_estimator(cfg)
        self.master = MasterSide(KINDS[c.kind], ts, c.mass_kg, c.kp, c.kv, c.cdob_cutoff_rad_s,
                                 c.history_s, r.velocity_cutoff_rad_s, e.match_velocity_filter,
                                 e.excitation_N if estimating else 0.0, cfg.seed,
                                 c.drift_cutoff_rad_s)
        self.shaper = DelayShaper(c.smith_delay_s, e.max_rate_s_per_s, ts, e.min_lag_s,
                                  min(e.max_lag_s, c.history_s))
        self.estimator = make_estimator(cfg) if estimating else None
        self.rec = np.full((min(n, RECORD_ROWS), len(ALL_COLUMNS)), np.nan)
        s = cfg.safety
        adaptive = c.kind == "smith_adaptive"
        self.core = LoopCore(
            self.robot, self.master, self.shaper, self.link.forward, self.link.backward,
            self.estimator, ts, self.x_ref, self.v_ref, self.link.forward_delay,
            self.link.backward_delay, self.rec, force_limit=s.force_limit_N,
            min_pos=s.min_position_m, max_pos=s.max_position_m,
            following_limit=s.following_error_m, force_limit_cycles=s.force_limit_cycles,
            delay_source=SOURCES[c.delay_source], adaptive=adaptive,
            fixed_delay=c.smith_delay_s, contact_threshold=e.contact_threshold_N,
            # contact corrupts y_f only: once the y-window has refilled the estimate is clean
            contact_hold=int(round(e.window_s / ts)) + 20,
            low_conf_policy=LOW_CONFIDENCE[s.low_confidence],
            low_conf_cycles=int(round(s.low_confidence_after_s / ts)) if adaptive else 0,
            x_init=cfg.plant.initial_position_m,
            accept_delay=int(round(e.accept_delay_s / ts)),
            contact_filter_rad_s=e.contact_filter_rad_s, max_jump_s=e.max_jump_s,
            window=int(round(e.window_s / ts)))
        self.recorder = Recorder(self.out_dir)

    def _header(self) -> dict:
        return {"name": self.cfg.name, "config": self.cfg.to_dict(), "versions": package_versions(),
                "columns": list(ALL_COLUMNS),
                "est_reason_codes": {i: r for i, r in enumerate(REASONS)},
                "started_unix": time.time(),
                "sample_time_s": self.cfg.sample_time_s, "drive": self.drive.kind}

    # -- signals -----------------------------------------------------------------------
    def _on_signal(self, signum, _frame) -> None:
        self._signal = signum

    def _install_signals(self):
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return None
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, self._on_signal)
        return old

    # -- run ---------------------------------------------------------------------------
    def run(self) -> RunResult:
        cfg = self.cfg
        n = cfg.cycles
        ts = cfg.sample_time_s
        core, drive, rec, recorder = self.core, self.drive, self.rec, self.recorder
        realtime = cfg.clock == "realtime"
        clock = RealtimeClock(ts, cfg.realtime.spin_margin_s, capacity=n) if realtime \
            else LockstepClock(ts)
        if self.clock is not None:
            clock = self.clock
        timed = realtime or self.clock is not None
        rt_warnings: list[str] = []
        flush_every = max(1, min(rec.shape[0] // 2, int(cfg.recording.flush_interval_s / ts)))
        outcome, stop_reason = "completed", ""
        stale = 0
        watchdog = cfg.safety.watchdog_cycles
        flushed = 0
        k = 0
        old_handlers = self._install_signals()
        recorder.open(self._header())
        wall0 = time.perf_counter()
        last_f = 0.0
        bar = _Progress(n, ts, enabled=self.progress, status=self.status)
        phase = "open"
        try:
            drive.open()
            phase = "enable"
            drive.enable()
            phase = "cycle"
            if realtime:
                from hil.rtsched import apply_realtime_settings

                rt_warnings = apply_realtime_settings(cfg.realtime.priority, cfg.realtime.cpu,
                                                      cfg.realtime.lock_memory)
                limit = 0.8 * ts
                if getattr(drive, "feedback_timeout_s", 0.0) > limit:
                    # a lockstep-sized wait would stretch a cycle with a lost frame
                    rt_warnings.append(f"drive.feedback_timeout_s {drive.feedback_timeout_s:g} s "
                                       f"capped at {limit:g} s (80 % of the cycle) in real time")
                    log.warning(rt_warnings[-1])
                    drive.feedback_timeout_s = limit
                # a collection in the middle of the loop costs milliseconds: collect now, then
                # keep the collector off until the run ends
                gc.collect()
                gc.disable()
            clock.start()
            wall0 = time.perf_counter()
            sample, command, cycle = drive.sample, drive.command, core.cycle
            lateness = 0.0
            while core.k < n:
                if timed:
                    missed = clock.wait()
                    if missed:
                        core.skip(missed)
                        drive.skip(missed)
                        if core.k >= n:
                            break
                    lateness = clock.last_lateness_s
                fb = sample()
                if fb.fresh:
                    stale = 0
                else:
                    stale += 1
                    if stale >= watchdog:
                        outcome, stop_reason = "safety_stop", (
                            f"watchdog: no fresh feedback for {stale} cycles")
                        break
                last_f = cycle(fb.position_m, fb.contact_force_N, fb.fresh, lateness)
                command(last_f)
                k = core.k
                if core.stopped:
                    outcome = "safety_stop"
                    stop_reason = STOP_REASONS.get(core.stop_code, "safety")
                    if core.stop_code == 1:
                        stop_reason += f": x = {fb.position_m:.4g} m outside [" \
                                       f"{cfg.safety.min_position_m}, {cfg.safety.max_position_m}] m"
                    break
                if k - flushed >= flush_every or ((k & 255) == 0 and (
                        time.monotonic() - recorder.last_flush_wall) > cfg.recording.flush_interval_s):
                    recorder.append(rec, flushed, k)
                    flushed = k
                    if self._signal is not None:
                        raise Interrupted(self._signal)
                    bar.update(k, core, self.recorder, clock)
                elif self._signal is not None:
                    raise Interrupted(self._signal)
        except Interrupted as exc:
            outcome, stop_reason = "interrupted", f"signal {exc}"
        except KeyboardInterrupt:
            outcome, stop_reason = "interrupted", "signal SIGINT"
        except DriveError as exc:
            # a drive that cannot be set up is an error; one that fails while running stops
            # the session safely
            outcome = "safety_stop" if phase == "cycle" else "error"
            stop_reason = f"{exc.reason}: {exc}" if phase == "cycle" else (
                f"{exc.reason} during {phase}: {exc}")
        except Exception as exc:  # noqa: BLE001 - recorded in run.json, drive disabled
            log.exception("session error")
            outcome, stop_reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            wall = time.perf_counter() - wall0
            if realtime:
                gc.enable()
                from hil.rtsched import restore

                restore()
            self._shutdown(last_f, outcome, clock if timed else None)
            if old_handlers:
                for s, h in old_handlers.items():
                    signal.signal(s, h)
            k = core.k
            if k > flushed:
                recorder.append(rec, flushed, k)
            bar.close()
        summary = self._summary(outcome, stop_reason, k, wall, clock, rt_warnings)
        recorder.close(summary)
        return RunResult(outcome, stop_reason, summary, self.out_dir, recorder.columns())

    def _shutdown(self, last_f: float, outcome: str, clock=None) -> None:
        """Ramp the force to zero over RAMP_CYCLES cycles (on the clock, when interrupted and
        the drive still answers), then disable and close."""
        drive = self.drive
        try:
            if drive.enabled and outcome == "interrupted" and last_f != 0.0:
                for i in range(RAMP_CYCLES, 0, -1):
                    if clock is not None:
                        clock.wait()
                    drive.sample()
                    drive.command(last_f * (i - 1) / RAMP_CYCLES)
        except Exception as exc:  # noqa: BLE001
            log.warning("force ramp-down failed: %s", exc)
        try:
            drive.disable()
        finally:
            try:
                drive.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("drive close failed: %s", exc)

    def _summary(self, outcome, stop_reason, cycles, wall, clock, rt_warnings) -> dict:
        cfg, ts = self.cfg, self.cfg.sample_time_s
        cols = self.recorder.columns()
        m = {"cycles": int(cycles), "sample_time_s": ts, "wall_s": wall,
             "simulated_s": cycles * ts, "realtime_factor": (cycles * ts / wall) if wall > 0 else None}
        m.update(metrics.tracking_metrics(cols, ts))
        est = metrics.estimator_metrics(cols, ts)
        rfob = metrics.reaction_force_metrics(cols)
        timing = {"missed_cycles": int(getattr(clock, "missed_cycles", 0))}
        if cfg.clock == "realtime":
            timing.update(metrics.lateness_metrics(cols["lateness_s"]))
        summary = self._header()
        summary.update({"outcome": outcome, "stop_reason": stop_reason, "metrics": m,
                        "estimator": est, "reaction_force": rfob, "timing": timing,
                        "link": self.link.stats(), "realtime_warnings": rt_warnings,
                        "fallback_to_cdob": bool(self.core.fallback_active),
                        "drive_stats": self._drive_stats(),
                        "finished_unix": time.time()})
        summary.update({k: m[k] for k in ("tracking_rms_m", "tracking_rms_shifted_m",
                                          "max_abs_x_m", "cycles", "sample_time_s", "wall_s")})
        return summary


    def _drive_stats(self) -> dict:
        """The backend's own counters (CAN cycles/late TPDOs, serial CRC errors, ...)."""
        d = self.drive
        if hasattr(d, "link_stats"):
            return dict(d.link_stats())
        stats = getattr(d, "stats", None)
        return dict(stats) if isinstance(stats, dict) else {}


class _Progress:
    """A progress bar (and live status line in real time) on stderr, for runs over a second."""

    def __init__(self, n: int, ts: float, enabled: bool, status: bool) -> None:
        self.n, self.ts = n, ts
        self.enabled = enabled and sys.stderr.isatty() or status
        self.t0 = time.monotonic()
        self.shown = False
        self.last = 0.0
        self.last_line = 0.0
        self.tty = sys.stderr.isatty()

    def update(self, k: int, core, recorder, clock) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < 1.0 or now - self.last < 0.2:
            return
        self.last = now
        frac = k / self.n
        bar = "#" * int(30 * frac)
        rec = core.rec[(k - 1) % core.rec.shape[0]]
        rtt = rec[12]
        err = rec[3] - rec[1]
        extra = ""
        if isinstance(clock, RealtimeClock):
            recent = clock.lateness_s[-2000:]
            p99 = float(np.percentile(recent, 99)) if recent.size else math.nan
            extra = f" late p99 {p99 * 1e6:6.0f}us missed {clock.missed_cycles}"
        line = (f"[{bar:<30}] {k * self.ts:7.2f}s rtt_est {rtt * 1e3:6.1f}ms "
                f"err {err * 1e3:+7.3f}mm{extra}")
        if self.tty:
            sys.stderr.write("\r" + line)
        elif now - self.last_line >= 1.0:
            sys.stderr.write(line + "\n")
            self.last_line = now
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
