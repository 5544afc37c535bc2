"""A HIL session: build the loop from a :class:`RunConfig`, run it, record it, stop safely.

Lifecycle: configure (build kernels, link, recorder; open the drive) -> activate (enable the
drive) -> cycles -> deactivate (ramp force to zero, disable the drive) -> close (flush the
recording, write run.json). Whatever ends the run — completion, a safety stop, a drive that
stops answering, Ctrl-C/SIGTERM, a bug — the drive is left disabled and the rows recorded so far
are on disk.
"""
from __future__ import annotations

import functools
import gc
import logging
import math
import os
import platform
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import drivers
from drivers.protocol.drive import Drive, DriveError
from estimator_cy._control import KINDS, DelayShaper, MasterSide, RobotSide
from hil import metrics
from hil._cycle import ALL_COLUMNS, REASONS, STOP_POSITION, STOP_REASONS, LoopCore
from hil.clock import LockstepClock, RealtimeClock
from hil.config import RunConfig
from hil.inputs import CycleInputs
from hil.link import build_link
from hil.loop_params import consensus_sub, estimator_cycles, loop_params
from hil.recorder import Recorder

log = logging.getLogger("hil.session")

OUTCOME_EXIT = {"completed": 0, "safety_stop": 3, "interrupted": 130, "error": 1}
RECORD_ROWS = 1 << 15
RAMP_CYCLES = 20
#: set-up phases in which a signal aborts at once (later phases stop at a cycle boundary)
SETUP_PHASES = ("open", "enable")
#: a cycle's exchange with the drive is in time within this fraction of the period
IN_TIME_FRACTION = 0.8
#: woken this fraction of a period late (or later): the cycle's stale feedback is the host's
HOST_STALL_FRACTION = 0.5
#: a run of stale cycles this many times the watchdog stops even when the host stalled
HOST_STALL_FACTOR = 4
#: lateness samples kept by the real-time clock (a ring: about 17 minutes at 1 kHz)
LATENESS_CAPACITY = 1 << 20
#: writing one MCAP row (three messages) costs about this much of the loop's thread [s]
MCAP_ROW_COST_S = 8e-6
#: in real time an MCAP flush takes at most this fraction of a period (rows written a few at a
#: time instead of a burst of flush_interval_s of rows, which would miss cycles)
MCAP_FLUSH_SHARE = 0.2
#: ... but never fewer rows a flush than this (a flush has a fixed cost of its own)
MCAP_FLUSH_MIN_ROWS = 8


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
    columns: Mapping[str, np.ndarray] = field(repr=False, default_factory=dict)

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

    e, n = cfg.estimator, estimator_cycles(cfg)
    return DelayEstimator(
        window=n.window_cycles,
        max_lag=n.max_lag_cycles,
        min_lag=n.min_lag_cycles,
        decimation=e.decimation,
        min_variance=e.min_variance,
        min_peak=e.min_peak,
        ambiguity=e.ambiguity,
        track_radius=n.track_radius_cycles,
        track_margin=e.track_margin,
        track_min_peak=e.track_min_peak,
        track_switch=n.track_switch_evaluations,
    )


def make_delay_estimator(cfg: RunConfig):
    """The run's delay estimator: :func:`make_estimator`, and with ``estimator.
    consensus_window`` its jumps confirmed by a second estimator over that many windows, fed
    means of :func:`hil.loop_params.consensus_sub` cycles."""
    primary = make_estimator(cfg)
    e, ts = cfg.estimator, cfg.sample_time_s
    if e.consensus_window <= 0:
        return primary
    from dataclasses import replace

    from estimator_cy._delay_estimator import ConsensusEstimator

    sub = consensus_sub(e.consensus_tol_s, ts)
    second = make_estimator(replace(cfg, sample_time_s=sub * ts, estimator=replace(
        e, window_s=e.consensus_window * e.window_s)))
    return ConsensusEstimator(primary, second, e.consensus_tol_s / ts,
                              max(1, int(round(e.consensus_persist_s / (ts * e.decimation)))), sub)


def package_versions() -> dict:
    return dict(_package_versions())


@functools.lru_cache(maxsize=1)
def _package_versions() -> dict:
    # read once per process: each lookup parses package metadata (ms; a sweep runs many)
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("smith-hil", "numpy", "python-can", "canopen", "pyserial", "PyYAML", "Cython"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def open_drive(cfg: RunConfig, **kwargs) -> Drive:
    """The drive backend ``cfg`` asks for (not yet open); with ``drive.virtual_servo:
    inprocess`` the virtual servo node comes with it, on its own bus object of the drive's
    channel, started before the drive opens and closed after it."""
    drive = drivers.open_drive(cfg, **kwargs)
    d = cfg.drive
    if d.kind == "canopen" and d.virtual_servo == "inprocess":
        from virtual_servo.inprocess import InProcessCanServo
        from virtual_servo.plant import plant_from_config

        plant = plant_from_config(cfg.plant, cfg.sample_time_s, cfg.seed)
        drive.companions.append(InProcessCanServo(
            d.bus, d.node_id, plant, cfg.sample_time_s, d.rated_force_N, d.counts_per_m,
            heartbeat_period_s=d.heartbeat_period_s))
    return drive


def prepare_realtime(rt: Any, ts: float, drives: Mapping[str, Drive]) -> list[str]:
    """Before arming: the scheduling settings of ``rt`` (the realtime section), each drive's
    feedback wait capped so that the drives' exchanges together fit within 80 % of the period
    ``ts`` [s] (a lockstep-sized wait would stretch a cycle with a lost frame), and the
    collector run once, then kept off until the run ends (a collection in the middle of the
    loop costs milliseconds). ``drives`` by role ("" for the single drive); the warnings are
    run.json's."""
    from hil.rtsched import apply_realtime_settings

    warnings = apply_realtime_settings(rt.priority, rt.cpu, rt.lock_memory)
    limit = IN_TIME_FRACTION * ts / len(drives)
    share = "80 % of the cycle" if len(drives) == 1 else \
        f"{100 * IN_TIME_FRACTION / len(drives):.0f} % of the cycle, {len(drives)} drives"
    for role, drive in drives.items():
        if drive.feedback_timeout_s > limit:
            where = f"drives.{role}: " if role else ""
            warnings.append(f"{where}drive.feedback_timeout_s {drive.feedback_timeout_s:g} s "
                            f"capped at {limit:g} s ({share}) in real time")
            log.warning(warnings[-1])
            drive.feedback_timeout_s = limit
    gc.collect()
    gc.disable()
    return warnings


def arming_hold_force(axis_cfg: Any, mode: str):
    """The force [N] commanded while arming, a function of the measured position [m]: zero,
    or (``mode`` ``"bias"``, ``realtime.arming_force``) the identified idle disturbance of
    ``axis_cfg`` cancelled (robot.rfob bias and ripple, as the DOB starts from), so that a motor
    with a magnet bias does not drift off while the transport is tested; zero where nothing is
    identified."""
    r = axis_cfg.robot.rfob
    if mode == "zero" or (r.bias_force_N == 0.0 and r.bias_ripple_N == 0.0):
        return lambda x: 0.0
    bias, ripple, period = r.bias_force_N, r.bias_ripple_N, r.bias_ripple_period_m
    return lambda x: -(bias + ripple * math.sin(2.0 * math.pi * x / period))


def arm(drives: Mapping[str, tuple[Drive, Callable[[float], float]]], rt: Any, ts: float,
        check_signal: Callable[[], None], *, skip_missed: bool,
        failure: Callable[[str, BaseException], BaseException] | None = None) -> dict[str, Any]:
    """Arming on the wall clock: every cycle each enabled drive (by role) is sampled and given
    its hold force (a function of its position [m]), until all of them have answered
    ``rt.arming_cycles`` consecutive cycles in time (fresh feedback from each, the exchanges
    together within 80 % of the period ``ts`` [s]) or ``rt.arming_timeout_s`` has passed.
    ``check_signal`` (raising when a stop was asked for) runs before each wait, after it, and
    between each drive's sample and its command, so no hold force follows a signal.
    A deadline this process missed counts neither for nor against the drives; with
    ``skip_missed`` the drives are told of the gap (``drive.skip``). ``failure(role, exc)``
    turns an exception of one drive into the one raised.

    Returns the figures (``passed``, ``cycles``, ..., ``stale_cycles`` by role, exchange
    median/p99/max [s]); ``fastest_period_s`` and ``reason`` are the caller's to add."""
    needed = rt.arming_cycles
    budget = max(2 * needed, int(math.ceil(rt.arming_timeout_s / ts)))
    limit = IN_TIME_FRACTION * ts
    exchange = np.full(budget, np.nan)
    stale = dict.fromkeys(drives, 0)
    clock = RealtimeClock(ts, rt.spin_margin_s, capacity=budget)
    consecutive = best = late = host_missed = 0
    i = 0
    clock.start()
    while i < budget and consecutive < needed:
        check_signal()
        missed = clock.wait()
        # a signal that came during the wait: before the sample, which sends the last hold
        # force batched with its SYNC
        check_signal()
        if missed:
            host_missed += missed
            if skip_missed:
                for d, _ in drives.values():
                    d.skip(missed)
        t0 = time.perf_counter()
        fresh = True
        for role, (d, hold) in drives.items():
            try:
                fb = d.sample()
            except Exception as exc:
                if failure is None:
                    raise
                raise failure(role, exc) from exc
            # a signal seen during the exchange (its exception perhaps taken by the transport's
            # library): no further hold force, not even one batched with the next SYNC
            check_signal()
            try:
                d.command(hold(fb.position_m))
            except Exception as exc:
                if failure is None:
                    raise
                raise failure(role, exc) from exc
            if not fb.fresh:
                stale[role] += 1
                fresh = False
        dt = time.perf_counter() - t0
        exchange[i] = dt
        i += 1
        if not fresh or dt > limit:
            late += fresh
            consecutive = 0
        else:
            consecutive += 1
            best = max(best, consecutive)
    ex = exchange[:i]
    return {"passed": consecutive >= needed, "cycles": i, "needed_consecutive": needed,
            "best_consecutive": best, "late_cycles": late, "stale_cycles": stale,
            "host_missed_cycles": host_missed,
            "exchange_median_s": float(np.median(ex)) if i else None,
            "exchange_p99_s": float(np.percentile(ex, 99)) if i else math.nan,
            "exchange_max_s": float(ex.max()) if i else None}


class Session:
    """One run of the loop against one drive."""

    def __init__(self, cfg: RunConfig, *, out_dir: str | Path | None = None,
                 drive: Drive | None = None, progress: bool = False, status: bool = False,
                 handle_signals: bool = False, drive_kwargs: dict | None = None,
                 clock=None, live=None) -> None:
        if cfg.link.transport != "emulated":
            raise ValueError(f"link.transport {cfg.link.transport}: this session runs the robot "
                             f"side in this process; a real link runs as two nodes "
                             f"(hil run as the master, hil robot at the drive)")
        self.cfg = cfg
        #: a :class:`hil.outputs.live.LiveView` to publish the session on (None: none)
        self.live = live
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.drive = drive if drive is not None else open_drive(cfg, **(drive_kwargs or {}))
        self.progress = progress
        self.status = status
        self.handle_signals = handle_signals
        self._signal: int | None = None
        self._phase = "configure"
        self._timed = False
        self._loop = _LoopState()
        #: figures of the real-time arming phase (run.json "arming")
        self.arming: dict = {}
        #: a clock to use instead of the configured one (tests: scripted missed cycles)
        self.clock = clock
        self._build()

    # -- configure ---------------------------------------------------------------------
    def _build(self) -> None:
        cfg, ts, n = self.cfg, self.cfg.sample_time_s, self.cfg.cycles
        self.link = build_link(cfg.link, ts, n, cfg.seed)
        # reference and base delays, evaluated a block at a time as the loop reaches them
        self.inputs = CycleInputs(cfg.trajectory, self.link, ts)
        r = cfg.robot
        self.robot = RobotSide(ts, r.mass_kg, r.velocity_cutoff_rad_s, r.dob_cutoff_rad_s, r.dob,
                               r.rfob.bias_force_N, r.rfob.bias_ripple_N,
                               r.rfob.bias_ripple_period_m, r.rfob.viscous_Ns_per_m)
        c, e = cfg.controller, cfg.estimator
        estimating = needs_estimator(cfg)
        self.master = MasterSide(KINDS[c.kind], ts, c.mass_kg, c.kp, c.kv, c.cdob_cutoff_rad_s,
                                 c.history_s, r.velocity_cutoff_rad_s, e.match_velocity_filter,
                                 e.excitation_N if estimating else 0.0, cfg.seed,
                                 c.drift_cutoff_rad_s, handover_s=c.handover_s)
        self.shaper = DelayShaper(c.smith_delay_s, e.max_rate_s_per_s, ts, e.min_lag_s,
                                  min(e.max_lag_s, c.history_s),
                                  age_window=estimator_cycles(cfg).window_cycles
                                  if e.feedback_age else 0)
        self.estimator = make_delay_estimator(cfg) if estimating else None
        self.rec = np.full((min(n, RECORD_ROWS), len(ALL_COLUMNS)), np.nan)
        self.params = loop_params(cfg)
        self.core = LoopCore(self.robot, self.master, self.shaper, self.link.forward,
                             self.link.backward, self.estimator, self.inputs, self.rec, self.params)
        # run.json's metrics, accumulated as the rows are recorded
        self.stats = metrics.RunStats(ts, lateness=cfg.clock == "realtime")
        self.recorder = Recorder(self.out_dir, cfg.recording.format, on_block=self.stats.add)

    def _header(self) -> dict:
        return {"name": self.cfg.name, "config": self.cfg.to_dict(), "versions": package_versions(),
                "columns": list(ALL_COLUMNS),
                "est_reason_codes": {i: r for i, r in enumerate(REASONS)},
                "started_unix": time.time(),
                "sample_time_s": self.cfg.sample_time_s, "drive": self.drive.kind}

    # -- signals -----------------------------------------------------------------------
    def _on_signal(self, signum, _frame) -> None:
        self._signal = signum
        if self._phase in SETUP_PHASES:
            # abort the set-up where it is: the drive must never reach Operation Enabled (or
            # get a force) after a stop was asked for; the shutdown disables what was armed
            raise Interrupted(signum)

    def _install_signals(self):
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return None
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, self._on_signal)
        return old

    @staticmethod
    def _restore_signals(old) -> None:
        for s, h in (old or {}).items():
            signal.signal(s, h)

    def _check_signal(self) -> None:
        if self._signal is not None:
            raise Interrupted(self._signal)

    # -- run ---------------------------------------------------------------------------
    def run(self) -> RunResult:
        """Run the session to its end; the signal handlers stay installed until run.json is
        final, so a signal at any moment still leaves a complete recording."""
        self._phase = "open"
        old_handlers = self._install_signals()
        try:
            return self._run()
        finally:
            self._phase = "done"
            self._restore_signals(old_handlers)

    def _make_clock(self):
        cfg, ts = self.cfg, self.cfg.sample_time_s
        if self.clock is not None:
            return self.clock
        if cfg.clock == "realtime":
            return RealtimeClock(ts, cfg.realtime.spin_margin_s,
                                 capacity=min(cfg.cycles, LATENESS_CAPACITY))
        return LockstepClock(ts)

    def _run(self) -> RunResult:
        cfg = self.cfg
        ts = cfg.sample_time_s
        realtime = cfg.clock == "realtime"
        clock = self._make_clock()
        self._timed = realtime or self.clock is not None
        self._loop = _LoopState()
        loop = self._loop
        rt_warnings: list[str] = []
        outcome, stop_reason = "completed", ""
        wall0 = time.perf_counter()
        bar = _Progress(cfg.cycles, ts, enabled=self.progress, status=self.status)
        self.recorder.open(self._header())
        if self.live is not None:
            from hil.outputs.channels import single_axis_layout

            self.live.begin(single_axis_layout(), ts, {
                "sample_time_s": ts, "est_reason_codes": dict(enumerate(REASONS)),
                "drive": self.drive.kind, "clock": cfg.clock})
        try:
            self._phase = "open"
            self.drive.open()
            self._phase = "enable"
            self.drive.enable()
            if realtime:
                rt_warnings = self._prepare_realtime()
            self._phase = "arming"
            self.arming = self._arm() if realtime else {"skipped": "lockstep clock"}
            if not self.arming.get("passed", True):
                outcome, stop_reason = "safety_stop", self.arming["reason"]
            else:
                self._phase = "cycle"
                clock.start()
                wall0 = time.perf_counter()
                outcome, stop_reason = self._cycles(clock, bar)
        except Interrupted as exc:
            outcome, stop_reason = "interrupted", f"signal {exc}"
        except KeyboardInterrupt:
            outcome, stop_reason = "interrupted", "signal SIGINT"
        except DriveError as exc:
            # a drive that cannot be set up is an error; one that fails while running (or
            # while arming) stops the session safely
            running = self._phase in ("cycle", "arming")
            outcome = "safety_stop" if running else "error"
            stop_reason = f"{exc.reason}: {exc}" if self._phase == "cycle" else (
                f"{exc.reason} during {self._phase}: {exc}")
        except Exception as exc:  # recorded in run.json, drive disabled
            log.exception("session error")
            outcome, stop_reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            self._phase = "closing"
            wall = time.perf_counter() - wall0
            if realtime:
                gc.enable()
                from hil.rtsched import restore

                restore()
            self._shutdown(loop.last_f, outcome, clock if self._timed else None)
            k = self.core.k
            if k > loop.flushed:
                self.recorder.append(self.rec, loop.flushed, k)
            bar.close()
        summary = self._summary(outcome, stop_reason, k, wall, clock, rt_warnings)
        if self.live is not None:
            summary["live"] = self.live.finish(outcome, stop_reason, k * ts)
        self.recorder.close(summary)
        return RunResult(outcome, stop_reason, summary, self.out_dir, self.recorder.columns())

    def _prepare_realtime(self) -> list[str]:
        """Scheduling settings, the feedback-timeout cap and the collector, before arming."""
        return prepare_realtime(self.cfg.realtime, self.cfg.sample_time_s, {"": self.drive})

    def _arm(self) -> dict:
        """Arming: cycle the enabled drive without control (zero force, or the identified idle
        disturbance cancelled: see :func:`arming_hold_force`) on the wall clock until it has
        answered ``realtime.arming_cycles`` consecutive cycles in time (fresh feedback, the
        exchange within 80 % of the period), measuring the transport's round trip [s].

        Returns the arming figures; ``passed`` False (with ``reason``) when the drive could not
        keep the period within ``realtime.arming_timeout_s``.
        """
        cfg, drive, ts = self.cfg, self.drive, self.cfg.sample_time_s
        needed = cfg.realtime.arming_cycles
        if needed == 0 or drive.kind == "direct":
            return {"skipped": "arming_cycles = 0" if needed == 0 else "direct backend"}
        figures = arm({"": (drive, arming_hold_force(cfg, cfg.realtime.arming_force))},
                      cfg.realtime, ts, self._check_signal, skip_missed=True)
        figures["stale_cycles"] = stale = figures["stale_cycles"][""]
        i, best, late = figures["cycles"], figures["best_consecutive"], figures["late_cycles"]
        p99 = figures["exchange_p99_s"]
        fastest = math.ceil(p99 / IN_TIME_FRACTION * 1e4) / 1e4 if i else math.nan
        figures["fastest_period_s"] = fastest
        if not figures["passed"]:
            figures["reason"] = (
                f"arming: the drive answered in time in at most {best} consecutive cycles of "
                f"{i} (needed {needed}; {stale} without fresh feedback, {late} late): round trip "
                f"median {figures['exchange_median_s'] * 1e3:.3g} ms, p99 {p99 * 1e3:.3g} ms; "
                f"the fastest period this drive and transport support is about "
                f"{fastest * 1e3:.3g} ms, sample_time_s is {ts * 1e3:.3g} ms")
            log.error(figures["reason"])
        return figures

    def _cycles(self, clock, bar) -> tuple[str, str]:
        """The control cycles until the end of the run or a stop: (outcome, stop_reason)."""
        cfg, ts, n = self.cfg, self.cfg.sample_time_s, self.cfg.cycles
        core, drive, rec, recorder, loop = self.core, self.drive, self.rec, self.recorder, self._loop
        flush_every = max(1, min(rec.shape[0] // 2, int(cfg.recording.flush_interval_s / ts)))
        if self._timed and cfg.recording.format == "mcap" and self.out_dir is not None:
            flush_every = min(flush_every, max(MCAP_FLUSH_MIN_ROWS, int(
                MCAP_FLUSH_SHARE * ts / MCAP_ROW_COST_S)))
        watchdog = cfg.safety.watchdog_cycles
        host_slack = HOST_STALL_FRACTION * ts
        sample, command, cycle = drive.sample, drive.command, core.cycle
        timed = self._timed
        if self._block_cycles():
            return self._cycles_in_blocks(bar, flush_every)
        lateness = 0.0
        missed = 0
        live = self.live
        live_every = live.every if live is not None else 0
        live_next = 0 if live is not None else n + 1  # the next cycle index to offer
        rows = rec.shape[0]
        while core.k < n:
            if self._signal is not None:
                raise Interrupted(self._signal)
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
                loop.watch.fresh()
            else:
                stop = loop.watch.stale_cycle(missed > 0 or lateness > host_slack, watchdog)
                if stop:
                    return "safety_stop", stop
            loop.last_f = cycle(fb.position_m, fb.contact_force_N, fb.fresh, lateness)
            command(loop.last_f)
            k = core.k
            if k > live_next:  # the row of cycle k - 1 to the live view (never waits)
                live.offer(rec[(k - 1) % rows])
                live_next = ((k - 1) // live_every + 1) * live_every
            if core.stopped:
                reason = STOP_REASONS.get(core.stop_code, "safety")
                if core.stop_code == STOP_POSITION:
                    reason += (f": x = {fb.position_m:.4g} m outside [{cfg.safety.min_position_m:g}, "
                               f"{cfg.safety.max_position_m:g}] m")
                return "safety_stop", reason
            if k - loop.flushed >= flush_every or ((k & 255) == 0 and (
                    time.monotonic() - recorder.last_flush_wall) > cfg.recording.flush_interval_s):
                recorder.append(rec, loop.flushed, k)
                loop.flushed = k
                bar.update(k, core, recorder, clock)
        return "completed", ""

    def _block_cycles(self) -> bool:
        """The lockstep fast path: the direct backend, the lockstep clock, no clock injected,
        the compiled plant driven as is (see DirectDrive.block_cycles_supported)."""
        return (self.cfg.clock == "lockstep" and self.clock is None
                and self.drive.kind == "direct"
                and getattr(self.drive, "block_cycles_supported", False))

    def _cycles_in_blocks(self, bar, flush_every: int) -> tuple[str, str]:
        """The cycles as :meth:`_cycles` runs them, a block between flushes at a time in
        compiled code (the same recording; signals are seen between blocks)."""
        cfg, core, drive, rec, recorder, loop = (self.cfg, self.core, self.drive, self.rec,
                                                 self.recorder, self._loop)
        n = cfg.cycles
        if self.out_dir is None:
            # nothing to write: the metrics take half the record ring at a time
            flush_every = max(flush_every, rec.shape[0] // 2)
        while core.k < n:
            if self._signal is not None:
                raise Interrupted(self._signal)
            k0 = core.k
            f = drive.run_block(core, min(n, loop.flushed + flush_every))  # type: ignore[attr-defined]  # DirectDrive
            if self.live is not None:
                self.live.offer_range(rec, k0, core.k)
            if core.k > k0:
                loop.last_f = f
                loop.watch.fresh()
            k = core.k
            if core.stopped:
                reason = STOP_REASONS.get(core.stop_code, "safety")
                if core.stop_code == STOP_POSITION:
                    x = drive.last_feedback.position_m
                    reason += (f": x = {x:.4g} m outside [{cfg.safety.min_position_m:g}, "
                               f"{cfg.safety.max_position_m:g}] m")
                return "safety_stop", reason
            recorder.append(rec, loop.flushed, k)
            loop.flushed = k
            bar.update(k, core, recorder, None)
        return "completed", ""

    def _shutdown(self, last_f: float, outcome: str, clock=None) -> None:
        """Ramp the force to zero over RAMP_CYCLES cycles (on the clock, when interrupted and
        the drive still answers), then disable and close."""
        drive = self.drive
        if outcome == "interrupted":
            ramp_down([(drive, last_f)], clock)
        try:
            drive.disable()
        finally:
            try:
                drive.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("drive close failed: %s", exc)

    def _summary(self, outcome, stop_reason, cycles, wall, clock, rt_warnings) -> dict:
        cfg, ts, stats = self.cfg, self.cfg.sample_time_s, self.stats
        m = {"cycles": int(cycles), "sample_time_s": ts, "wall_s": wall,
             "simulated_s": cycles * ts, "realtime_factor": (cycles * ts / wall) if wall > 0 else None}
        m.update(stats.tracking())
        est = stats.estimator()
        rfob = stats.reaction_force()
        timing = {"missed_cycles": int(getattr(clock, "missed_cycles", 0)),
                  "stale_cycles_drive": self._loop.watch.stale_drive_total,
                  "stale_cycles_after_host_stall": self._loop.watch.stale_host_total}
        if cfg.clock == "realtime":
            timing.update(stats.lateness_summary())
        summary = self._header()
        summary.update({"outcome": outcome, "stop_reason": stop_reason, "metrics": m,
                        "estimator": est, "reaction_force": rfob, "timing": timing,
                        "link": self.link.stats(), "realtime_warnings": rt_warnings,
                        "arming": self.arming,
                        "fallback_to_cdob": bool(self.core.fallback_active),
                        "safe_start": self._safe_start_summary(),
                        "drive_stats": self._drive_stats(),
                        "finished_unix": time.time()})
        summary.update({k: m[k] for k in ("tracking_rms_m", "tracking_rms_shifted_m",
                                          "max_abs_x_m", "cycles", "sample_time_s", "wall_s")})
        return summary


    def _safe_start_summary(self) -> dict:
        """The self-correcting Smith's safe start: the mode (None when the controller is not
        smith_adaptive), when the Smith first took over [s] (None: never), how often, how
        long the CDOB stood in for it [s] (start and fallbacks), and how often the
        low-confidence policy fell back to the CDOB."""
        core, ts, c = self.core, self.cfg.sample_time_s, self.cfg.controller
        return {"mode": c.safe_start if c.kind == "smith_adaptive" else None,
                "handover_s": core.handover_k * ts if core.handover_k >= 0 else None,
                "handovers": int(core.handovers), "cdob_s": core.cdob_cycles * ts,
                "fallbacks": int(core.fallbacks)}

    def _drive_stats(self) -> dict:
        """The backend's own counters (CAN cycles/late TPDOs, serial CRC errors, ...)."""
        return dict(self.drive.link_stats())


def ramp_down(drives: list[tuple[Drive, float]], clock: Any = None) -> None:
    """Interrupted with every drive still enabled: each drive's last force [N] ramped to zero
    over RAMP_CYCLES cycles (on ``clock`` in real time), all drives in each cycle; nothing when
    a drive is no longer enabled or every force is already zero. A failure ends the ramp (the
    drives are disabled next)."""
    if not all(d.enabled for d, _ in drives) or all(f == 0.0 for _, f in drives):
        return
    try:
        for i in range(RAMP_CYCLES, 0, -1):
            if clock is not None:
                clock.wait()
            for d, f in drives:
                d.sample()
                d.command(f * (i - 1) / RAMP_CYCLES)
    except Exception as exc:  # noqa: BLE001 (the session is ending)
        log.warning("force ramp-down failed: %s", exc)


class StaleWatchdog:
    """The watchdog on stale feedback of one drive: ``stale_cycle`` for every cycle without
    fresh feedback, ``fresh`` for one with. Feedback missing right after this process itself
    stalled (a missed deadline, or woken later than half a period) is the host's fault, not
    the drive's: such cycles count apart, and only a run of them HOST_STALL_FACTOR times the
    watchdog stops the session."""

    def __init__(self) -> None:
        self.stale = 0  # consecutive cycles without fresh feedback, the drive's fault
        self.stale_host = 0  # ... right after stalls of this process
        self.stale_drive_total = 0
        self.stale_host_total = 0

    def fresh(self) -> None:
        self.stale = self.stale_host = 0

    def stale_cycle(self, host_stalled: bool, watchdog: int) -> str:
        """Count a cycle without fresh feedback; the stop reason once the watchdog of
        ``watchdog`` cycles trips, else ""."""
        if host_stalled:
            self.stale_host += 1
            self.stale_host_total += 1
        else:
            self.stale += 1
            self.stale_drive_total += 1
        if self.stale >= watchdog:
            return f"watchdog: no fresh feedback for {self.stale} cycles"
        if self.stale + self.stale_host >= HOST_STALL_FACTOR * watchdog:
            return (f"watchdog: no fresh feedback for {self.stale + self.stale_host} cycles "
                    f"({self.stale_host} of them right after stalls of this process)")
        return ""


class _LoopState:
    """What the cycle loop carries between cycles and hands to the shutdown."""

    def __init__(self) -> None:
        self.last_f = 0.0  # last force commanded [N]
        self.flushed = 0  # cycles written to the recording
        self.watch = StaleWatchdog()


class _Progress:
    """A progress bar (and live status in real time) on stderr, for runs over a second.

    On a terminal: tqdm's bar, sized to the terminal at each refresh (the status trimmed at its
    right end on a narrow one), at most 5 refreshes a second; elsewhere (a log file, a pipe) one
    plain line a second. ``ncols``: a fixed width instead of the terminal's (tests)."""

    def __init__(self, n: int, ts: float, enabled: bool, status: bool,
                 ncols: int | None = None, stream=None) -> None:
        self.n, self.ts = n, ts
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.enabled = (enabled and self.tty) or status
        self.t0 = time.monotonic()
        self.shown = False
        self.last = 0.0
        self.last_line = 0.0
        self.ncols = ncols
        self._bar: Any = None  # the tqdm bar once shown
        if self.enabled and self.tty:
            import tqdm  # noqa: F401 (imported now, not inside the first cycle it shows)

    def status_text(self, k: int, core, clock) -> str:
        """Run time [s], position error [mm], round-trip estimate [ms]; on the wall clock the
        recent lateness p99 [us] and the missed cycles."""
        rec = core.rec[(k - 1) % core.rec.shape[0]]
        rtt = rec[12]
        err = rec[3] - rec[1]
        text = f"{k * self.ts:7.2f}s err {err * 1e3:+.3f}mm rtt {rtt * 1e3:.1f}ms"
        if isinstance(clock, RealtimeClock):
            recent = clock.recent_lateness_s(2000)
            p99 = f"{float(np.percentile(recent, 99)) * 1e6:.0f}us" if recent.size else "-"
            text += f" late p99 {p99} missed {clock.missed_cycles}"
        return text

    def update(self, k: int, core, recorder, clock) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < 1.0 or now - self.last < 0.2:
            return
        self.last = now
        text = self.status_text(k, core, clock)
        if self.tty:
            bar = self._tqdm()
            # the terminal's width now (80 when it says none), one column spare: no wrap
            bar.ncols = self.ncols or max(20, self._size().columns - 1)
            bar.n = k
            bar.set_description_str(text, refresh=False)
            bar.refresh()
        elif now - self.last_line >= 1.0:
            bar_text = "#" * int(30 * k / self.n)
            self.stream.write(f"[{bar_text:<30}] {text}\n")
            self.stream.flush()
            self.last_line = now
        self.shown = True

    def _tqdm(self):
        if self._bar is None:
            from tqdm import tqdm

            # the size from shutil (80 x 24 when the terminal says 0 x 0, as a bare pty does;
            # tqdm would then show nothing)
            size = self._size()
            self._bar = tqdm(total=self.n, file=self.stream, ncols=self.ncols or size.columns - 1,
                             nrows=max(2, size.lines), mininterval=0.0, miniters=1,
                             bar_format="{bar:12}| {desc}", leave=True)
        return self._bar

    def _size(self) -> os.terminal_size:
        """The size of the terminal the line goes to (stderr, whatever stdout is), 80 x 24
        when it says none."""
        try:
            size = os.get_terminal_size(self.stream.fileno())
        except (OSError, ValueError, AttributeError):
            return shutil.get_terminal_size((80, 24))
        return os.terminal_size((size.columns or 80, size.lines or 24))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
