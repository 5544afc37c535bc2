"""The master node of a split bilateral loop (``hil run BILATERAL.yaml`` with ``link.transport:
udp`` or ``zenoh``): the master drive, the operator, the delay estimator, the compensation and
the master's half of the law, across a real link from the robot node
(:mod:`hil.node.bilateral_robot`) that runs the slave drive and the slave's half.

Lifecycle, as the single-axis master's (:mod:`hil.node.master`, the link's part in
:class:`hil.node.link_client.LinkClient`): open and enable the master drive -> handshake (the
bilateral architecture and the terms digest of the controller section must agree) -> arming
over the link (the robot holds its idle force, this node its own; the link's round trip
measured, this node's deadlines placed half a period after the feedback arrives) -> cycles
-> BYE -> run.json and the recording.

Per cycle, in the order of the in-process cycle's master side (:mod:`hil.bilateral._cycles`):
sample the master drive (non-finite positions and the soft limits stop the run); the robot's
newest authenticated packet through the impairment layer (the scenario's backward delay,
jitter and loss on top of the real link); the master's stages
(:meth:`hil.bilateral._cycles.SplitStages.master_receive`, the estimator,
:meth:`~hil.bilateral._cycles.SplitStages.master_control`); the forward packet sent with the
forward delay the robot's impairment layer is to add; the master drive's command.

The cycle index does not skip a missed deadline (as the in-process bilateral run on the wall
clock: the experiment stays the same, only later); missed deadlines are counted. The
recording's slave columns (``x_s``, ``v_s``, ``f_hat_s``, ``f_env``, the penetration) are the
slave's values as received here; the robot node's own are in its robot.csv. ``rtt_true`` is
the round trip of the echoed stamp on this node's cycle clock: the emulated part plus the
real link.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any, cast

from hil import bilateral as bl
from hil.bilateral._cycles import SplitStages
from hil.bilateral_session import (
    STREAM_CYCLES,
    AxisStop,
    BilateralRunResult,
    SampleStream,
    _failure,
    _Interrupted,
    _json_default,
    _Pacer,
    _summary,
    _Watched,
)
from hil.clock import RealtimeClock
from hil.link import protocol as P
from hil.link.impair import STAMPS, Impairment
from hil.node.common import MISSED_FILE, bilateral_terms, split_loop
from hil.node.link_client import LinkClient, LinkError
from hil.session import (
    HOST_STALL_FRACTION,
    LATENESS_CAPACITY,
    OUTCOME_EXIT,
    StaleWatchdog,
    arming_hold_force,
    open_drive,
    prepare_realtime,
    ramp_down,
)

log = logging.getLogger("hil.bilateral_master")

FWD = P.BILATERAL_FWD
BWD = P.BILATERAL_BWD
#: BFEEDBACK fields the impairment layer keeps: the packet, f_env, emulated delay, status
FEEDBACK_FIELDS = BWD + 3


def run_bilateral_split(loaded: bl.LoadedBilateral, out_dir: str | Path | None = None, *,
                        drive: Any = None, handle_signals: bool = False) -> BilateralRunResult:
    """Run the master node of a bilateral scenario over its link (``link.transport`` udp or
    zenoh, ``clock: realtime``); with ``out_dir`` the recording and run.json there.
    ``drive`` overrides the master drive the scenario names. Whatever ends the run, the
    master drive is disabled and closed and the robot node told (BYE: it ramps its force
    down and disables)."""
    cfg = loaded.cfg
    ts = cfg.sample_time_s
    dm = drive if drive is not None else open_drive(loaded.master)
    loop = split_loop(loaded, "master", dm)
    stages = SplitStages(loop, "master")
    link = cfg.link
    client = LinkClient(link, ts, P.BILATERAL_ARCHITECTURES[cfg.bilateral.architecture],
                        bilateral_terms(loaded), (0.0,) * (FWD + 1) + (P.CMD_ARMING,),
                        seed=cfg.seed, watchdog_cycles=loaded.slave.safety.watchdog_cycles,
                        cycles=cfg.cycles)
    imp = Impairment(FEEDBACK_FIELDS, ts, link.max_delay_s, link.jitter_s,
                     link.loss_probability, cfg.seed * 2 + 2)
    clock = RealtimeClock(ts, cfg.realtime.spin_margin_s,
                          capacity=min(cfg.cycles, LATENESS_CAPACITY))
    stream = None
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        from hil.recorder import SAMPLES_FILE

        fmt = cfg.recording.format
        stream = SampleStream(Path(out_dir) / SAMPLES_FILE[fmt], loop.rec, fmt,
                              {"name": loaded.name, "sample_time_s": ts})
    pacer = _Pacer(None, ts)
    watched = {"master": _Watched(dm, "master", loaded.master.safety.watchdog_cycles, pacer)}
    link_watch = StaleWatchdog()
    stop_signal: dict[str, int | None] = {"sig": None}

    def _handler(signum, _frame):
        stop_signal["sig"] = signum

    def _check_signal() -> None:
        sig = stop_signal["sig"]
        if sig is not None:
            raise _Interrupted(sig)

    old = {}
    if handle_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _handler)
    outcome, reason, failed = "completed", "", None
    arming: dict = {"skipped": "not reached"}
    rt_warnings: list[str] = []
    missed_at: list[tuple[int, int]] = []
    wall0 = time.perf_counter()
    hold = arming_hold_force(loaded.master, cfg.realtime.arming_force)

    def _hold_master() -> None:
        fb = watched["master"].sample()
        watched["master"].command(hold(fb.position_m))

    try:
        try:
            for step in ("open", "enable"):
                _check_signal()
                try:
                    getattr(dm, step)()
                except Exception as exc:
                    raise _failure("master", exc) from exc
            client.open()
            client.handshake(_check_signal)
            rt_warnings = prepare_realtime(cfg.realtime, ts, {"master": dm})
            arming = client.arm(cfg.realtime, _check_signal, _hold_master)
            if not arming["passed"]:
                outcome, reason = "safety_stop", arming["reason"]
            else:
                clock.start(arming.pop("_t0_ns"))
                wall0 = time.perf_counter()
                outcome, reason = _cycles(loaded, loop, stages, client, imp, clock,
                                          watched["master"], stream, _check_signal,
                                          link_watch, missed_at)
        except _Interrupted as exc:
            outcome, reason = "interrupted", f"signal {exc}"
        except KeyboardInterrupt:
            outcome, reason = "interrupted", "signal SIGINT"
        except LinkError as exc:
            outcome, reason = "error", f"link: {exc}"
        except AxisStop as exc:
            failed = exc.role
            outcome = "safety_stop" if exc.safety and loop.rows else "error"
            reason = str(exc)
        except Exception as exc:  # a bug: recorded in run.json, the drive stopped (logged)
            log.exception("bilateral master error")
            outcome, reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            wall = time.perf_counter() - wall0
            gc.enable()
            from hil.rtsched import restore

            restore()
            client.bye(f"master {outcome}" + (f": {reason}" if reason else ""))
            if outcome == "interrupted":
                ramp_down([(dm, watched["master"].last_force)], clock)
            for what in ("disable", "close"):
                try:
                    getattr(dm, what)()
                except Exception as exc:  # noqa: BLE001 (the session is ending)
                    log.warning("master drive: %s failed: %s", what, exc)
        stages.write_back(loop)
        rows = loop.rows
        rec = loop.rec[:rows]
        summary = _summary(loaded, loop, rec, outcome, reason, failed, wall, clock, arming,
                           rt_warnings, watched)
        summary["link"] = client.summary(
            imp.stats(),
            "x_s, v_s, f_hat_s, f_env, the penetration and the tracking metrics are the "
            "slave's values as received here (delayed by the backward path); rtt_true is the "
            "round trip of the echoed stamp (emulated part plus the real link)")
        summary["link"]["stale_feedback_cycles"] = link_watch.stale_drive_total
        summary["link"]["stale_feedback_cycles_after_host_stall"] = link_watch.stale_host_total
        summary["split"] = {"node": "master", "robot": link.robot,
                            "slave_drive": "at the robot node (its robot.json)"}
        if stream is not None:
            from hil.recorder import sanitize

            stream.close(rows, sanitize(summary))
        if out_dir is not None:
            from hil.recorder import sanitize

            _write_missed(Path(out_dir) / MISSED_FILE, missed_at)
            (Path(out_dir) / "run.json").write_text(
                json.dumps(sanitize(summary), indent=2, default=_json_default, allow_nan=False)
                + "\n")
    finally:
        if stream is not None:
            stream.close(loop.rows)
        client.close()
        for sig, h in old.items():
            signal.signal(sig, h)
    return BilateralRunResult(outcome, reason, summary, rec, OUTCOME_EXIT[outcome], failed)


def _write_missed(path: Path, missed_at: list[tuple[int, int]]) -> None:
    """:data:`MISSED_FILE`: the master's cycles that came late by whole periods, with how
    many deadlines were missed just before each (``hil join`` puts each master cycle at its
    place on the wall clock with them)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("cycle,missed\n")
        fh.writelines(f"{k},{m}\n" for k, m in missed_at)


def _cycles(loaded, loop, stages: SplitStages, client: LinkClient, imp: Impairment,
            clock: RealtimeClock, drive: _Watched, stream, check_signal,
            link_watch: StaleWatchdog, missed_at: list) -> tuple[str, str]:
    """The master's cycles over the link: (outcome, stop_reason). ``link_watch``: the
    watchdog on the robot node's feedback (``safety.watchdog_cycles`` of the master's
    drive file), as the single-axis master's; ``missed_at`` gets (cycle, deadlines missed
    just before it) for each cycle that came late by whole periods."""
    cfg = loaded.cfg
    ts, n = cfg.sample_time_s, cfg.cycles
    m = loop.m
    lo, hi = m.lo, m.hi
    d1, d2 = loop.d1, loop.d2
    est_update = loop.estimator.update if loop.estimator is not None else None
    t = client.transport
    assert t is not None
    watchdog = loaded.master.safety.watchdog_cycles
    host_slack = HOST_STALL_FRACTION * ts
    f_env = math.nan
    next_write = STREAM_CYCLES
    k = 0
    while k < n:
        check_signal()
        missed = clock.wait()
        if missed:
            missed_at.append((k, missed))
        stalled = missed > 0 or clock.last_lateness_s > host_slack
        drive.pacer.stalled = stalled
        tk = k * ts
        fb = drive.sample()
        x_m = fb.position_m
        if not math.isfinite(x_m):
            return "safety_stop", "non-finite position"
        if not lo <= x_m <= hi:
            return "safety_stop", f"position limit: x_m {x_m:.4g} m at t {tk:.3f} s"
        arr = t.take_newest()
        try:
            client.robot_control()
        except LinkError:
            return "safety_stop", f"robot node stopped: {client.robot_bye}"
        real = arr is not None and arr.datagram.kind == P.Kind.BFEEDBACK
        if real:
            assert arr is not None
            client.note_rtt(arr)
            imp.push(tk, d2[k], arr, cast(tuple, arr.datagram.payload))
            link_watch.fresh()
        else:
            stop = link_watch.stale_cycle(stalled, watchdog)
            if stop:
                return "safety_stop", stop.replace("feedback", "feedback from the robot node")
        row = imp.receive(tk)
        pkt = None
        if row is not None and not int(row[STAMPS + BWD + 2]) & P.FB_ARMING:
            pkt = row[STAMPS:STAMPS + BWD]
            f_env = float(row[STAMPS + BWD])
        uf, yf = stages.master_receive(k, x_m, pkt)
        raw = math.nan
        if est_update is not None:
            lag = est_update(uf, yf)
            raw = lag * ts if math.isfinite(lag) else math.nan
        f, first = stages.master_control(raw, f_env)
        if first:
            loop.first_valid_s = tk
        client.send_command((*stages.fwd.tolist(), float(d1[k]), 0))
        drive.command(f)
        k += 1
        loop.rows = k
        if stream is not None and k >= next_write:
            stream.write(k)
            next_write = k + STREAM_CYCLES
        if not stages.forces_finite:
            return "safety_stop", "non-finite force"
    return "completed", ""

