"""A bilateral session: two drives (master, slave) through the Drive API, the loop of
:mod:`hil.bilateral`, the recording (samples.csv with the bilateral header, run.json) and the plot.

Lockstep or on the wall clock (``clock: realtime``: one cycle per ``sample_time_s``, paced by
:class:`hil.clock.RealtimeClock` in the loop's per-cycle ``should_stop`` callback, after an
arming phase for bus drives). Both drives are disabled and closed on every ending (completed,
safety stop, a drive error, fault or watchdog on either axis, an error in the set-up of either,
a signal); the reason names the drive that ended it (docs/bilateral.md).
"""
from __future__ import annotations

import gc
import json
import logging
import math
import signal
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from drivers.protocol.drive import DriveError
from estimator_cy import DelayShaper, LowPass, RobotSide
from hil import bilateral as bl
from hil._csvfmt import format_into
from hil.clock import RealtimeClock
from hil.loop_params import estimator_cycles
from hil.session import (
    HOST_STALL_FRACTION,
    IN_TIME_FRACTION,
    LATENESS_CAPACITY,
    OUTCOME_EXIT,
    StaleWatchdog,
    arm,
    arming_hold_force,
    make_delay_estimator,
    open_drive,
    package_versions,
    prepare_realtime,
    ramp_down,
)

log = logging.getLogger("hil.bilateral_session")

#: the two axes, in the order they are opened, enabled and stopped
ROLES = ("master", "slave")


@dataclass
class BilateralRunResult:
    outcome: str
    stop_reason: str
    summary: dict
    rec: np.ndarray
    exit_code: int = 0
    #: the drive whose failure ended the run ("master", "slave"), None otherwise
    failed_drive: str | None = None


def _robot(cfg, bias_model_error: float = 0.0) -> RobotSide:
    """The axis's DOB/RFOB. ``bias_model_error`` (``slave_sensing.bias_model_error``) != 0:
    the identified bias and ripple the RFOB subtracts are the plant's true ones times
    (1 + error), instead of the drive file's ``robot.rfob``."""
    r = cfg.robot
    bias, ripple, period = r.rfob.bias_force_N, r.rfob.bias_ripple_N, r.rfob.bias_ripple_period_m
    if bias_model_error != 0.0:
        p = cfg.plant
        bias, ripple, period = (p.bias_force_N * (1.0 + bias_model_error),
                                p.bias_ripple_N * (1.0 + bias_model_error), p.bias_ripple_period_m)
    return RobotSide(cfg.sample_time_s, r.mass_kg, r.velocity_cutoff_rad_s, r.dob_cutoff_rad_s,
                     r.dob, bias, ripple, period, r.rfob.viscous_Ns_per_m)


def _estimator(loaded: bl.LoadedBilateral):
    """The delay estimator as the single-axis session builds it (consensus when configured)."""
    cfg = loaded.cfg
    c = cfg.bilateral
    if not (c.compensation in ("smith_adaptive", "smith_tdpa") or cfg.estimator.observe):
        return None
    return make_delay_estimator(replace(loaded.master, estimator=cfg.estimator))


def open_axes(loaded: bl.LoadedBilateral, can_logs: dict[str, str] | None = None) -> tuple:
    """The (master, slave) drives the two files name, not yet open. Two CANopen drives whose
    ``drive.bus`` sections are equal share one bus (:class:`drivers.canopen_network.
    SharedCanopenBus`: one python-can bus, one canopen Network, one SYNC per cycle).
    ``can_logs``: a CAN log file per role (CANopen drives only; on a shared bus each drive's
    log holds its own frames and every SYNC)."""
    bm, bs = loaded.master.drive, loaded.slave.drive
    logs = can_logs or {}
    kw = {role: ({"can_log": logs[role]} if role in logs else {}) for role in ROLES}
    if bm.kind == bs.kind == "canopen" and bm.bus == bs.bus:
        from drivers.canopen_network import SharedCanopenBus

        shared = SharedCanopenBus(bm.bus)
        return (open_drive(loaded.master, network=shared, **kw["master"]),
                open_drive(loaded.slave, network=shared, **kw["slave"]))
    return open_drive(loaded.master, **kw["master"]), open_drive(loaded.slave, **kw["slave"])


def build_loop(loaded: bl.LoadedBilateral, drives: tuple | None = None) -> tuple:
    """(loop, (master drive, slave drive)); ``drives`` overrides the ones the files name."""
    cfg = loaded.cfg
    ts = cfg.sample_time_s
    dm, ds = drives if drives is not None else open_axes(loaded)
    axes = []
    for axis_cfg, drive, bias_error in ((loaded.master, dm, 0.0),
                                        (loaded.slave, ds, cfg.slave_sensing.bias_model_error)):
        s = axis_cfg.safety
        axes.append(bl.Axis(drive, _robot(axis_cfg, bias_error), s.min_position_m,
                            s.max_position_m, s.force_limit_N))
    e = cfg.estimator
    shaper = DelayShaper(cfg.bilateral.smith_delay_s, e.max_rate_s_per_s, ts, e.min_lag_s,
                         min(e.max_lag_s, cfg.bilateral.history_s), age_window=0)
    gc = cfg.bilateral.cdob_cutoff_rad_s
    lpf = (LowPass(gc, ts), LowPass(gc, ts))
    # the window in cycles, checked as the single-axis session does
    estimator_cycles(replace(loaded.master, estimator=e))
    loop = bl.BilateralLoop(loaded, axes[0], axes[1], _estimator(loaded), shaper, lpf)
    return loop, (dm, ds)


#: cycles between two writes of the recording while the run goes on (0.25 s at 1 kHz)
STREAM_CYCLES = 250


class SampleStream:
    """The recording written as the run goes: the rows recorded so far every
    :data:`STREAM_CYCLES` cycles and the rest at the end, so a process killed outright loses
    at most the last block. ``fmt`` (``recording.format``): ``csv``, ``samples.csv`` with its
    header at once (formatted by :mod:`hil._csvfmt`, as the single-axis recorder writes: 9
    significant digits, NaN/inf as empty fields); ``parquet``, one ``samples.parquet`` (exact,
    the single-axis recorder's writer over the bilateral columns); ``mcap``, one
    ``samples.mcap`` (the topics of :func:`hil.outputs.channels.bilateral_layout`). ``header``
    (name, sample time) goes into an MCAP's start event."""

    def __init__(self, path: Path, rec: np.ndarray, fmt: str = "csv",
                 header: dict | None = None) -> None:
        self.path = path
        self.rec = rec
        self.written = 0
        self._cols = np.arange(rec.shape[1], dtype=np.intp)
        self._buf = bytearray()
        self._fh: BinaryIO | None = None
        self._sink: Any = None
        if fmt == "csv":
            self._fh = open(path, "wb")  # noqa: SIM115 (closed by close())
            self._fh.write((",".join(bl.COLUMNS) + "\n").encode())
            self._fh.flush()
        else:
            from hil.outputs.channels import bilateral_layout
            from hil.recorder import make_sink

            self._sink = make_sink(path.parent, fmt, dict(header or {}, kind="bilateral"),
                                   layout=bilateral_layout())

    def write(self, rows: int) -> None:
        """Append rows ``written:rows`` of the recording and hand them to the OS."""
        if rows <= self.written:
            return
        if self._sink is not None:
            self._sink.write(self.rec, self.written, rows)
            self._sink.flush()
        elif self._fh is not None:
            n = format_into(self._buf, self.rec, self.written, rows, self._cols)
            self._fh.write(memoryview(self._buf)[:n])
            self._fh.flush()
        else:
            return
        self.written = rows

    def close(self, rows: int, summary: dict | None = None) -> None:
        if self._fh is None and self._sink is None:
            return
        try:
            self.write(rows)
        finally:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
            if self._sink is not None:
                sink, self._sink = self._sink, None
                sink.close(summary)


def write_samples(path: Path, rec: np.ndarray) -> None:
    """A whole bilateral recording as ``samples.csv`` (the format of :class:`SampleStream`)."""
    stream = SampleStream(path, rec)
    stream.close(len(rec))


# --------------------------------------------------------------------------------------------
# Two drives: their failures named, the watchdog, the wall clock, the arming, the stop
# --------------------------------------------------------------------------------------------


class AxisStop(Exception):
    """One drive failed (its DriveError or any other exception in sample/command/open/enable,
    or its watchdog tripped): ``role`` names it, ``cause`` is the exception (None: watchdog)."""

    def __init__(self, role: str, reason: str, cause: BaseException | None = None) -> None:
        super().__init__(f"{role} drive: {reason}")
        self.role = role
        self.reason = reason
        self.cause = cause

    @property
    def safety(self) -> bool:
        """A drive problem (a DriveError, the watchdog): a safety stop, not an error."""
        return self.cause is None or isinstance(self.cause, DriveError)


def _failure(role: str, exc: BaseException) -> AxisStop:
    if isinstance(exc, AxisStop):
        return exc
    if isinstance(exc, DriveError):
        return AxisStop(role, f"{exc.reason}: {exc}", exc)
    return AxisStop(role, f"{type(exc).__name__}: {exc}", exc)


class _Pacer:
    """The loop's ``should_stop``, called once at the start of every cycle: True once a signal
    came; on the wall clock it first waits for the cycle's deadline (``clock.wait()``) and
    notes whether this process itself stalled (a missed deadline, or woken later than half a
    period), for the watchdog."""

    def __init__(self, clock: Any, ts: float, loop: Any = None,
                 stream: SampleStream | None = None, live: Any = None) -> None:
        self.clock = clock
        self.host_slack = HOST_STALL_FRACTION * ts
        self.signal: int | None = None
        self.stalled = False
        self.loop = loop
        self.stream = stream
        self._next_write = STREAM_CYCLES
        # the live view (hil.outputs.live.LiveView): the last row every live.every cycles
        self.live = live
        self._next_live = 1 if live is not None else 1 << 62

    def __call__(self) -> bool:
        if self.signal is not None:
            return True
        clock = self.clock
        if clock is not None:
            missed = clock.wait()
            self.stalled = missed > 0 or clock.last_lateness_s > self.host_slack
        if self.stream is not None and self.loop.rows >= self._next_write:
            self.stream.write(self.loop.rows)
            self._next_write = self.loop.rows + STREAM_CYCLES
        rows = self.loop.rows if self.loop is not None else 0
        if rows >= self._next_live:  # never waits: a copy into the view's bounded queue
            self.live.offer(self.loop.rec[rows - 1])
            every = self.live.every
            self._next_live = ((rows - 1) // every + 1) * every + 1
        return False


class _Watched:
    """What the loop sees of one drive (``sample``/``command``): the drive's own calls, its
    failures raised as :class:`AxisStop` naming it, and the single-axis session's watchdog on
    stale feedback (``watchdog_cycles`` consecutive cycles without fresh feedback stop the
    run; cycles right after a stall of this process count apart, and only a run of
    ``HOST_STALL_FACTOR`` times as many stops it)."""

    def __init__(self, drive: Any, role: str, watchdog_cycles: int, pacer: _Pacer) -> None:
        self.drive = drive
        self.role = role
        self.watchdog = watchdog_cycles
        self.pacer = pacer
        self.watch = StaleWatchdog()
        self.last_force = 0.0  # last force commanded [N], for the ramp-down

    def __getattr__(self, name: str) -> Any:
        # anything else (kind, enabled, last_feedback, ...) is the drive's own
        if name == "drive":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.drive, name)

    def sample(self) -> Any:
        try:
            fb = self.drive.sample()
        except Exception as exc:  # named by role; the session stops both drives
            raise _failure(self.role, exc) from exc
        if fb.fresh:
            self.watch.fresh()
            return fb
        stop = self.watch.stale_cycle(self.pacer.stalled, self.watchdog)
        if stop:
            raise AxisStop(self.role, stop)
        return fb

    def command(self, force_N: float) -> float:
        try:
            f = self.drive.command(force_N)
        except Exception as exc:  # named by role; the session stops both drives
            raise _failure(self.role, exc) from exc
        self.last_force = f
        return f


class _Interrupted(BaseException):
    """SIGINT or SIGTERM during the set-up (open, enable, arming); a BaseException, as
    KeyboardInterrupt, so that no drive's failure handling takes it for the drive's error."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _arm(loaded: bl.LoadedBilateral, drives: dict, check_signal) -> dict:
    """Arming on the wall clock, both drives enabled and without control (zero force or the
    bias cancelled, ``realtime.arming_force``): passed once both answered
    ``realtime.arming_cycles`` consecutive cycles in time (fresh feedback from each, the two
    exchanges together within 80 % of the period); ``passed`` False with ``reason`` when that
    did not happen within ``realtime.arming_timeout_s``. Skipped for the direct backend."""
    cfg = loaded.cfg
    rt, ts = cfg.realtime, cfg.sample_time_s
    needed = rt.arming_cycles
    if needed == 0 or all(d.kind == "direct" for d in drives.values()):
        return {"skipped": "arming_cycles = 0" if needed == 0 else "direct backend"}
    # a missed deadline is not told to the drives: the experiment stays the same, only later
    figures = arm({role: (drives[role], arming_hold_force(axis, rt.arming_force))
                   for role, axis in (("master", loaded.master), ("slave", loaded.slave))},
                  rt, ts, check_signal, skip_missed=False, failure=_failure)
    i, best, late = figures["cycles"], figures["best_consecutive"], figures["late_cycles"]
    stale = figures["stale_cycles"]
    p99 = figures["exchange_p99_s"]
    figures["fastest_period_s"] = math.ceil(p99 / IN_TIME_FRACTION * 1e4) / 1e4 if i else None
    if not figures["passed"]:
        figures["reason"] = (
            f"arming: both drives answered in time in at most {best} consecutive cycles of {i} "
            f"(needed {needed}; without fresh feedback: master {stale['master']}, slave "
            f"{stale['slave']}; {late} late): both exchanges median "
            f"{figures['exchange_median_s'] * 1e3:.3g} ms, p99 {p99 * 1e3:.3g} ms; the fastest "
            f"period these drives support is about {figures['fastest_period_s'] * 1e3:.3g} ms, "
            f"sample_time_s is {ts * 1e3:.3g} ms")
        log.error(figures["reason"])
    return figures


def _prepare_realtime(loaded: bl.LoadedBilateral, drives: dict) -> list[str]:
    """Scheduling settings, each drive's feedback wait capped at 40 % of the period (the two
    exchanges of a cycle within 80 %), the collector off; warnings for run.json."""
    return prepare_realtime(loaded.cfg.realtime, loaded.cfg.sample_time_s,
                            {role: drives[role] for role in ROLES})


def _stop_drives(drives: dict) -> None:
    """Disable both drives, then close both; a failure of one never skips the other."""
    for what in ("disable", "close"):
        for role in ROLES:
            try:
                getattr(drives[role], what)()
            except Exception as exc:  # noqa: BLE001 (the session is ending; the other goes on)
                log.warning("%s drive: %s failed: %s", role, what, exc)


def run_bilateral(loaded: bl.LoadedBilateral, out_dir: str | Path | None = None, *,
                  drives: tuple | None = None, handle_signals: bool = False,
                  clock: Any = None, live: Any = None) -> BilateralRunResult:
    """Run a bilateral scenario; with ``out_dir`` write the samples (``recording.format``: see
    :class:`SampleStream`) and run.json there.

    ``drives`` overrides the (master, slave) drives the files name; ``clock`` a clock to pace
    the cycles with instead of the configured one (tests); ``live`` a
    :class:`hil.outputs.live.LiveView` to publish the run on. Whatever ends the run (completed,
    a safety stop, a drive error or fault on either axis, its watchdog, a signal, an exception
    in open/enable of either drive) both drives are disabled and closed and the rows recorded
    so far are written; the reason names the drive that stopped it.
    """
    cfg = loaded.cfg
    ts = cfg.sample_time_s
    loop, (dm, ds) = build_loop(loaded, drives)
    raw = {"master": dm, "slave": ds}
    realtime = cfg.clock == "realtime"
    if clock is None and realtime:
        clock = RealtimeClock(ts, cfg.realtime.spin_margin_s,
                              capacity=min(cfg.cycles, LATENESS_CAPACITY))
    stream = None
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        try:
            from hil.recorder import SAMPLES_FILE

            fmt = cfg.recording.format
            stream = SampleStream(Path(out_dir) / SAMPLES_FILE[fmt], loop.rec, fmt,
                                  {"name": loaded.name, "sample_time_s": ts})
        except BaseException:
            _stop_drives(raw)  # built, not opened: their buses let go
            raise
    if live is not None:
        from hil.outputs.channels import bilateral_layout

        live.begin(bilateral_layout(), ts, {"sample_time_s": ts, "clock": cfg.clock,
                                            "kind": "bilateral"})
    pacer = _Pacer(clock, ts, loop, stream, live)
    watched = {role: _Watched(raw[role], role, axis.safety.watchdog_cycles, pacer)
               for role, axis in (("master", loaded.master), ("slave", loaded.slave))}
    loop.m.drive, loop.s.drive = watched["master"], watched["slave"]
    phase = {"now": "configure"}

    def _handler(signum, frame):
        pacer.signal = signum
        if phase["now"] in ("open", "enable", "arming"):
            # abort the set-up where it is: no drive gets a force after a stop was asked for
            raise _Interrupted(signum)

    def _check_signal() -> None:
        if pacer.signal is not None:
            raise _Interrupted(pacer.signal)

    old = {}
    if handle_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _handler)
    wall0 = time.perf_counter()
    res = None
    outcome, reason, failed = "completed", "", None
    arming: dict = {"skipped": "not reached" if realtime else "lockstep clock"}
    rt_warnings: list[str] = []
    try:
        try:
            for step in ("open", "enable"):
                phase["now"] = step
                for role in ROLES:
                    _check_signal()  # one that came before this phase
                    try:
                        getattr(raw[role], step)()
                    except Exception as exc:  # named by role
                        raise _failure(role, exc) from exc
            if realtime:
                rt_warnings = _prepare_realtime(loaded, raw)
                phase["now"] = "arming"
                arming = _arm(loaded, raw, _check_signal)
            if arming.get("passed", True):
                phase["now"] = "cycle"
                if clock is not None:
                    clock.start()
                wall0 = time.perf_counter()
                res = loop.run(pacer)
                outcome, reason = res.outcome, res.stop_reason
                if outcome == "interrupted" and pacer.signal is not None:
                    reason = f"signal {signal.Signals(pacer.signal).name}"
            else:
                outcome, reason = "safety_stop", arming["reason"]
        except _Interrupted as exc:
            outcome, reason = "interrupted", f"signal {exc}"
        except KeyboardInterrupt:
            outcome, reason = "interrupted", "signal SIGINT"
        except AxisStop as exc:
            failed = exc.role
            running = phase["now"] in ("cycle", "arming")
            outcome = "safety_stop" if running and exc.safety else "error"
            reason = str(exc) if phase["now"] == "cycle" else f"{exc} (during {phase['now']})"
        except Exception as exc:  # a bug: recorded in run.json, drives stopped (logged)
            log.exception("bilateral session error")
            outcome, reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            phase["now"] = "closing"
            wall = time.perf_counter() - wall0
            if realtime:
                gc.enable()
                from hil.rtsched import restore

                restore()
            if outcome == "interrupted":
                # both forces to zero over RAMP_CYCLES cycles, as the single-axis session does
                ramp_down([(w.drive, w.last_force) for w in watched.values()], clock)
            _stop_drives(raw)
        if res is None:
            res = bl.BilateralResult(outcome, reason, loop.rows, loop.rec[:loop.rows])
        summary = _summary(loaded, loop, res.rec, outcome, reason, failed, wall, clock, arming,
                           rt_warnings, watched)
        if live is not None:
            summary["live"] = live.finish(outcome, reason, len(res.rec) * ts)
        if stream is not None:
            from hil.recorder import sanitize

            stream.close(len(res.rec), sanitize(summary))
        if out_dir is not None:
            out = Path(out_dir)
            (out / "run.json").write_text(json.dumps(summary, indent=2, default=_json_default,
                                                     allow_nan=False) + "\n")
    finally:
        if stream is not None:
            stream.close(loop.rows)  # after an error in the summary: the rows so far
        for sig, h in old.items():
            signal.signal(sig, h)
    return BilateralRunResult(outcome, reason, summary, res.rec, OUTCOME_EXIT[outcome], failed)


def _summary(loaded: bl.LoadedBilateral, loop: Any, rec: np.ndarray, outcome: str, reason: str,
             failed: str | None, wall: float, clock: Any, arming: dict, rt_warnings: list,
             watched: dict) -> dict:
    """run.json of a bilateral run (docs/bilateral.md)."""
    m = bl.metrics(loaded, rec, loop.d1, loop.d2)
    m["wall_s"] = wall
    m["speed_x_realtime"] = m["simulated_s"] / wall if wall > 0 else None
    m["first_valid_s"] = loop.first_valid_s if math.isfinite(loop.first_valid_s) else None
    m.update(bl.energy_metrics(loaded, loop.energy[:len(rec)] if len(loop.energy) > 1 else None))
    m["outcome"] = outcome
    timing: dict[str, Any] = {"clock": loaded.cfg.clock,
                              "missed_cycles": int(getattr(clock, "missed_cycles", 0)),
                              "stale_cycles": {r: w.watch.stale_drive_total
                                               for r, w in watched.items()},
                              "stale_cycles_after_host_stall":
                                  {r: w.watch.stale_host_total for r, w in watched.items()}}
    if clock is not None and hasattr(clock, "summary"):
        cs = clock.summary()
        if not cs.get("cycles"):  # no cycle on the wall clock (refused in arming): no lateness
            cs.update({k: None for k in cs if k.startswith("lateness_")})
        timing.update({k: v for k, v in cs.items() if k != "missed_cycles"})
    stats = {}
    for role, w in watched.items():
        try:
            stats[role] = dict(w.drive.link_stats())
        except Exception as exc:  # noqa: BLE001 (a counter read must not lose the recording)
            stats[role] = {"error": str(exc)}
    return {"name": loaded.name, "kind": "bilateral", "outcome": outcome, "stop_reason": reason,
            "failed_drive": failed,
            # bilateral.safe_start resolved (auto: on or off by hil.bilateral.safe_start_on)
            "safe_start": bl.safe_start_on(loaded.cfg.bilateral), "metrics": m, "timing": timing, "arming": arming,
            "realtime_warnings": rt_warnings,
            "drives": {r: w.drive.kind for r, w in watched.items()}, "drive_stats": stats,
            "config": asdict(loaded.cfg), "master": loaded.master.to_dict(),
            "slave": loaded.slave.to_dict(), "versions": package_versions()}


def _json_default(o: object) -> object:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


#: the columns bilateral.png draws
PLOTTED = ("t", "x_h", "x_m", "x_s", "f_h", "f_hat_m", "f_env", "f_hat_s", "rtt_true", "rtt_est",
           "delay_used")


def plot_bilateral(out_dir: str | Path, warnings: list[str] | None = None) -> list[Path]:
    """bilateral.png: master/slave positions, operator/felt/environment forces, the delay [ms].

    The recording is read as the single-axis plots read theirs (:func:`hil.recorder.
    read_recording`: streamed, decimated to min/max buckets when long, damaged lines left out);
    what could not be read is appended to ``warnings``; a recording with no readable rows
    raises :class:`hil.recorder.RecordingError`. Drawn as the single-axis plots are
    (:mod:`hil.plots`): each true force a thin line over the wide translucent band of its
    estimate, the time before the first feedback and the first estimate shaded."""
    import matplotlib.pyplot as plt

    from hil.plots import PLOT_ROWS, bilateral_figure
    from hil.recorder import read_recording

    out = Path(out_dir)
    rec = read_recording(out, columns=PLOTTED, max_rows=PLOT_ROWS, known=bl.COLUMNS)
    if warnings is not None:
        warnings.extend(rec.warnings)
    fig = bilateral_figure(rec, out)
    path = out / "bilateral.png"
    try:
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
    return [path]
