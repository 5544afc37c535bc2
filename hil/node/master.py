"""The master node (``hil run`` with ``link.transport: udp`` or ``zenoh``): the controller, the estimator and
the Smith/CDOB compensation, across a real link from the robot node (:mod:`hil.node.robot`).

Lifecycle: configure (the kernels and recorder of :class:`hil.session.Session`, the link)
-> handshake (protocol version, architecture and sample time must agree; both nonces make the
session key) -> arming over the link (zero-force commands, the robot holds its own idle force,
until ``realtime.arming_cycles`` consecutive cycles brought fresh feedback; the link's round
trip measured, and this node's deadlines placed half a period after the feedback arrives)
-> cycles -> BYE (the robot ramps its force down and disables) -> run.json.

Per cycle: the newest authenticated feedback through the impairment layer (the scenario's
backward delay, jitter and loss on top of the real link), its round trip from the echo (this
node's send time of the echoed command, less the time the robot held it: no clock
synchronisation), then the compiled master stages (:meth:`hil._cycle.LoopCore.remote_cycle`),
the command sent with the forward delay the robot's impairment layer is to add.
The recording's robot-side columns (x, v, f_applied, ...) are the robot's values as received
(its own are in the robot node's robot.csv); ``rtt_true`` is the round trip measured from the
echo (emulated part plus the real link).
"""
from __future__ import annotations

import gc
import logging
import math
import time
from pathlib import Path
from typing import cast

from hil._cycle import STOP_POSITION, STOP_REASONS
from hil.clock import RealtimeClock
from hil.config import RunConfig
from hil.link import protocol as P
from hil.link.impair import STAMPS, Impairment
from hil.link.transport import Transport
from hil.node.link_client import LinkClient, LinkError
from hil.session import (
    HOST_STALL_FRACTION,
    LATENESS_CAPACITY,
    Interrupted,
    RunResult,
    Session,
    _LoopState,
    _Progress,
)

log = logging.getLogger("hil.master")

#: FEEDBACK payload fields the impairment layer keeps
FEEDBACK_FIELDS = 8
__all__ = ["LinkError", "MasterSession"]


class MasterSession(Session):
    """A session whose robot side is a robot node across a real link."""

    def __init__(self, cfg: RunConfig, *, out_dir: str | Path | None = None,
                 progress: bool = False, status: bool = False,
                 handle_signals: bool = False) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.progress, self.status, self.handle_signals = progress, status, handle_signals
        self._signal: int | None = None
        self._phase = "configure"
        self._timed = True
        self._loop = _LoopState()
        self.arming: dict = {}
        self.clock = None
        link = cfg.link
        self.client = LinkClient(link, cfg.sample_time_s, P.Architecture.POSITION, P.NO_TERMS,
                                 (0.0, 0.0, P.CMD_ARMING), seed=cfg.seed,
                                 watchdog_cycles=cfg.safety.watchdog_cycles, cycles=cfg.cycles)
        self.transport: Transport | None = None
        self._build()
        ts = cfg.sample_time_s
        self.impairment = Impairment(FEEDBACK_FIELDS, ts, link.max_delay_s, link.jitter_s,
                                     link.loss_probability, cfg.seed * 2 + 2)

    # -- what Session's pieces ask of the drive ----------------------------------------
    def _header(self) -> dict:
        from hil._cycle import ALL_COLUMNS, REASONS
        from hil.session import package_versions

        return {"name": self.cfg.name, "config": self.cfg.to_dict(),
                "versions": package_versions(), "columns": list(ALL_COLUMNS),
                "est_reason_codes": {i: r for i, r in enumerate(REASONS)},
                "started_unix": time.time(), "sample_time_s": self.cfg.sample_time_s,
                "drive": f"robot node {self.cfg.link.robot}"}

    def _drive_stats(self) -> dict:
        return {}

    # -- run ---------------------------------------------------------------------------
    def _run(self) -> RunResult:
        cfg, ts = self.cfg, self.cfg.sample_time_s
        loop = self._loop
        outcome, stop_reason, rt_warnings = "completed", "", []
        clock = RealtimeClock(ts, cfg.realtime.spin_margin_s,
                              capacity=min(cfg.cycles, LATENESS_CAPACITY))
        wall0 = time.perf_counter()
        bar = _Progress(cfg.cycles, ts, enabled=self.progress, status=self.status)
        self.recorder.open(self._header())
        try:
            self._phase = "open"
            self.transport = self.client.open()
            self.client.handshake(self._check_signal)
            from hil.rtsched import apply_realtime_settings

            rt = cfg.realtime
            rt_warnings = apply_realtime_settings(rt.priority, rt.cpu, rt.lock_memory)
            gc.collect()
            gc.disable()
            self._phase = "arming"
            self.arming = self.client.arm(cfg.realtime, self._check_signal)
            if not self.arming["passed"]:
                outcome, stop_reason = "safety_stop", self.arming["reason"]
            else:
                self._phase = "cycle"
                clock.start(self.arming.pop("_t0_ns"))
                wall0 = time.perf_counter()
                outcome, stop_reason = self._link_cycles(clock, bar)
        except (Interrupted, KeyboardInterrupt) as exc:
            outcome = "interrupted"
            stop_reason = f"signal {exc}" if isinstance(exc, Interrupted) else "signal SIGINT"
        except LinkError as exc:
            outcome, stop_reason = "error", f"link: {exc}"
        except Exception as exc:
            log.exception("master session error")
            outcome, stop_reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            self._phase = "closing"
            wall = time.perf_counter() - wall0
            gc.enable()
            from hil.rtsched import restore

            restore()
            self.client.bye(f"master {outcome}" + (f": {stop_reason}" if stop_reason else ""))
            k = self.core.k
            if k > loop.flushed:
                self.recorder.append(self.rec, loop.flushed, k)
            bar.close()
        summary = self._summary(outcome, stop_reason, k, wall, clock, rt_warnings)
        summary["link"] = self._link_summary()
        self.recorder.close(summary)
        self.client.close()
        return RunResult(outcome, stop_reason, summary, self.out_dir, self.recorder.columns())

    def _link_cycles(self, clock: RealtimeClock, bar) -> tuple[str, str]:
        """The control cycles over the link: (outcome, stop_reason)."""
        cfg, ts, n = self.cfg, self.cfg.sample_time_s, self.cfg.cycles
        core, rec, recorder, loop, t = self.core, self.rec, self.recorder, self._loop, \
            self.transport
        assert t is not None
        imp = self.impairment
        flush_every = max(1, min(rec.shape[0] // 2, int(cfg.recording.flush_interval_s / ts)))
        watchdog = cfg.safety.watchdog_cycles
        host_slack = HOST_STALL_FRACTION * ts
        fb = (math.nan,) * FEEDBACK_FIELDS
        echo_seq, rtt = -1.0, math.nan
        while core.k < n:
            if self._signal is not None:
                raise Interrupted(self._signal)
            missed = clock.wait()
            if missed:
                core.skip(missed)
                if core.k >= n:
                    break
            lateness = clock.last_lateness_s
            k = core.k
            tk = k * ts
            core.fill(k)
            _, _, fwd_delay, bwd_delay = core.input_row(k)
            arr = t.take_newest()
            try:
                self.client.robot_control()
            except LinkError:
                return "safety_stop", f"robot node stopped: {self.client.robot_bye}"
            real = arr is not None and arr.datagram.kind == P.Kind.FEEDBACK
            if real:
                assert arr is not None
                self.client.note_rtt(arr)
                imp.push(tk, bwd_delay, arr, cast(tuple, arr.datagram.payload))
            row = imp.receive(tk)
            new = row is not None
            if new:
                assert row is not None
                echo_seq = row[2]
                fb = tuple(row[STAMPS:STAMPS + FEEDBACK_FIELDS])
                rtt = t.clock() - self.client.send_time_of(int(echo_seq)) - row[3]
            if real:
                loop.watch.fresh()
            else:
                stop = loop.watch.stale_cycle(missed > 0 or lateness > host_slack, watchdog)
                if stop:
                    return "safety_stop", stop.replace("feedback", "feedback from the robot node")
            u = core.remote_cycle(new, fb[0], fb[1], fb[2], echo_seq if new else -1.0,
                                  rtt if new else math.nan, fb[3], fb[4], fb[5], real, lateness)
            self.client.send_command((u, fwd_delay, 0))
            if core.stopped:
                reason = STOP_REASONS.get(core.stop_code, "safety")
                if core.stop_code == STOP_POSITION:
                    reason += (f": x = {fb[0]:.4g} m (as received) outside "
                               f"[{cfg.safety.min_position_m}, {cfg.safety.max_position_m}] m")
                return "safety_stop", reason
            k = core.k
            if k - loop.flushed >= flush_every:
                recorder.append(rec, loop.flushed, k)
                loop.flushed = k
                bar.update(k, core, recorder, clock)
        return "completed", ""

    def _link_summary(self) -> dict:
        return self.client.summary(
            self.impairment.stats(),
            "x, v, f_applied, f_dis, f_ext_est, f_ext and the tracking metrics are the robot's "
            "values as received here (delayed by the backward path); rtt_true is the round "
            "trip measured from the echo")
