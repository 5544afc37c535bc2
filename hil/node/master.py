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

import numpy as np

from hil._cycle import STOP_POSITION, STOP_REASONS
from hil.clock import RealtimeClock
from hil.config import RunConfig
from hil.link import protocol as P
from hil.link.endpoints import check_link_address, master_transport
from hil.link.impair import STAMPS, Impairment
from hil.link.transport import Transport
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

#: send times kept for the echo [datagrams]; an echo older than this is not measured
SEND_RING = 1 << 12
#: HELLO repeated this often until the robot node answers [s]
HELLO_EVERY_S = 0.2
BYE_COPIES = 3
#: FEEDBACK payload fields the impairment layer keeps
FEEDBACK_FIELDS = 8
#: feedback arrivals the arming phase aligns this node's deadlines on
ALIGN_SAMPLES = 20
#: link round-trip samples kept for run.json (a ring)
RTT_CAPACITY = 1 << 20


class LinkError(Exception):
    """The link could not be set up (no answer, refused): one line."""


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
        self.psk = P.read_key_file(link.key_file) if link.key_file else b""
        check_link_address(link.robot, self.psk, "link.robot", link.transport)
        if link.transport == "udp":
            check_link_address(link.bind, self.psk, "link.bind", "udp")
        self.transport: Transport | None = None
        self._send_seq = np.full(SEND_RING, -1, dtype=np.int64)
        self._send_time = np.full(SEND_RING, np.nan)
        self._rtt = np.full(min(RTT_CAPACITY, max(cfg.cycles, 1)), np.nan)
        self._nrtt = 0
        self.robot_bye = ""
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

    # -- the echo ----------------------------------------------------------------------
    def _sent(self, seq: int, t: float) -> None:
        i = seq & (SEND_RING - 1)
        self._send_seq[i] = seq
        self._send_time[i] = t

    def _send_time_of(self, seq: int) -> float:
        i = seq & (SEND_RING - 1)
        return float(self._send_time[i]) if seq >= 0 and self._send_seq[i] == seq else math.nan

    def _link_rtt(self, arrival) -> float:
        """The real link's round trip [s] of one feedback datagram: its arrival less this
        node's send time of the command it echoes, less what the robot held the command
        (its emulated forward delay included)."""
        d = arrival.datagram
        t_send = self._send_time_of(d.echo_seq)
        return arrival.arrival_s - t_send - d.echo_held_s - float(d.payload[6])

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
            self.transport = master_transport(cfg.link.robot, cfg.link.bind, self.psk)
            self._handshake()
            from hil.rtsched import apply_realtime_settings

            rt = cfg.realtime
            rt_warnings = apply_realtime_settings(rt.priority, rt.cpu, rt.lock_memory)
            gc.collect()
            gc.disable()
            self._phase = "arming"
            self.arming = self._arm_link()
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
            self._bye(f"master {outcome}" + (f": {stop_reason}" if stop_reason else ""))
            k = self.core.k
            if k > loop.flushed:
                self.recorder.append(self.rec, loop.flushed, k)
            bar.close()
        summary = self._summary(outcome, stop_reason, k, wall, clock, rt_warnings)
        summary["link"] = self._link_summary()
        self.recorder.close(summary)
        if self.transport is not None:
            self.transport.close()
        return RunResult(outcome, stop_reason, summary, self.out_dir, self.recorder.columns())

    def _handshake(self) -> None:
        """HELLO (repeated) until WELCOME or REFUSE; the session key from both nonces."""
        cfg, t = self.cfg, self.transport
        assert t is not None
        link = cfg.link
        nonce = P.new_nonce()
        hello = (P.Architecture.POSITION, cfg.sample_time_s, nonce, link.jitter_s,
                 link.loss_probability, cfg.seed, link.max_delay_s, cfg.safety.watchdog_cycles,
                 cfg.cycles)
        deadline = time.monotonic() + link.handshake_timeout_s
        next_hello = 0.0
        while True:
            self._check_signal()
            now = time.monotonic()
            if now > deadline:
                raise LinkError(f"no answer from the robot node at {link.robot} within "
                                f"{link.handshake_timeout_s:g} s (is `hil robot` running there, "
                                f"with the same key?)")
            if now >= next_hello:
                t.send(P.Kind.HELLO, hello)
                next_hello = now + HELLO_EVERY_S
            t.wait(0.05)
            t.take_newest()
            while t.control:
                arr = t.control.popleft()
                d = arr.datagram
                if d.kind == P.Kind.REFUSE:
                    raise LinkError(f"the robot node at {link.robot} {d.payload}")
                if d.kind == P.Kind.WELCOME:
                    robot_nonce, watchdog = cast(tuple, d.payload)
                    key = P.session_key(self.psk, nonce, robot_nonce, d.session)
                    t.set_session(d.session, key, arr.source)
                    self.robot_watchdog = int(watchdog)
                    log.info("attached to robot node %s (session %016x)", link.robot, d.session)
                    return

    def _arm_link(self) -> dict:
        """Zero-force commands (the robot holds its idle force) on the wall clock until
        ``realtime.arming_cycles`` consecutive cycles brought fresh feedback, or
        ``realtime.arming_timeout_s``. Measures the link's round trip and the phase of the
        feedback's arrival on this node's clock; returns the figures (run.json "arming")."""
        cfg, ts, t = self.cfg, self.cfg.sample_time_s, self.transport
        assert t is not None
        rt = cfg.realtime
        needed = max(rt.arming_cycles, 1)
        budget = max(2 * needed, int(math.ceil(rt.arming_timeout_s / ts)))
        clock = RealtimeClock(ts, rt.spin_margin_s, capacity=budget)
        rtts, phases = [], []
        consecutive = best = stale = host_stalls = 0
        aligned = False
        i = 0
        clock.start()
        while i < budget and consecutive < needed:
            self._check_signal()
            missed = clock.wait()
            # a deadline this process missed (or woke late for) counts neither for nor
            # against the link
            stalled = missed > 0 or clock.last_lateness_s > HOST_STALL_FRACTION * ts
            host_stalls += stalled
            arr = t.take_newest()
            self._robot_control()
            i += 1
            if arr is None and stalled:
                pass
            elif arr is not None and arr.datagram.kind == P.Kind.FEEDBACK:
                consecutive += 1
                best = max(best, consecutive)
                rtt = self._link_rtt(arr)
                if math.isfinite(rtt):
                    rtts.append(rtt)
                phases.append(arr.arrival_s)
            else:
                consecutive = 0
                stale += 1
            seq = t.send(P.Kind.COMMAND, (0.0, 0.0, P.CMD_ARMING))
            self._sent(seq, t.clock())
            if len(phases) == ALIGN_SAMPLES and not aligned:
                # from here on, deadlines half a period after the feedback's arrival
                clock.start(self._aligned_t0_ns(phases))
                aligned, consecutive = True, 0
        r = np.asarray(rtts)
        figures = {"passed": consecutive >= needed, "cycles": i, "needed_consecutive": needed,
                   "best_consecutive": best, "stale_cycles": stale, "over": "link",
                   "link_rtt_samples": int(r.size),
                   "link_rtt_median_s": float(np.median(r)) if r.size else None,
                   "link_rtt_p99_s": float(np.percentile(r, 99)) if r.size else None,
                   "link_rtt_max_s": float(r.max()) if r.size else None,
                   "missed_cycles": int(clock.missed_cycles), "host_stalls": host_stalls}
        if not figures["passed"]:
            figures["reason"] = (f"arming over the link: fresh feedback in at most {best} "
                                 f"consecutive cycles of {i} (needed {needed})")
            return figures
        figures["_t0_ns"] = self._aligned_t0_ns(phases[-ALIGN_SAMPLES:])
        return figures

    def _aligned_t0_ns(self, arrivals: list[float]) -> int:
        """A clock start [ns, perf_counter] whose deadlines fall half a period after the
        feedback's median arrival phase (``arrivals`` [s] on this node's clock), the first
        one in the future."""
        ts = self.cfg.sample_time_s
        a = np.asarray(arrivals)
        ref = a[-1]
        off = float(np.median(np.mod(a - ref + ts / 2.0, ts) - ts / 2.0))
        t0 = ref + off + ts / 2.0
        t0 += math.ceil((time.perf_counter() - t0) / ts + 1) * ts
        return int(round((t0 - ts) * 1e9))

    def _robot_control(self) -> None:
        """A BYE from the robot node ends the session (its reason kept)."""
        t = self.transport
        assert t is not None
        while t.control:
            arr = t.control.popleft()
            if arr.datagram.kind == P.Kind.BYE and arr.source == t.peer:
                self.robot_bye = str(arr.datagram.payload)
                raise LinkError(f"the robot node ended the session: {self.robot_bye}")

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
                self._robot_control()
            except LinkError:
                return "safety_stop", f"robot node stopped: {self.robot_bye}"
            real = arr is not None and arr.datagram.kind == P.Kind.FEEDBACK
            if real:
                assert arr is not None
                r = self._link_rtt(arr)
                if math.isfinite(r):
                    self._rtt[self._nrtt % self._rtt.size] = r
                    self._nrtt += 1
                imp.push(tk, bwd_delay, arr, cast(tuple, arr.datagram.payload))
            row = imp.receive(tk)
            new = row is not None
            if new:
                assert row is not None
                echo_seq = row[2]
                fb = tuple(row[STAMPS:STAMPS + FEEDBACK_FIELDS])
                rtt = t.clock() - self._send_time_of(int(echo_seq)) - row[3]
            if real:
                loop.watch.fresh()
            else:
                stop = loop.watch.stale_cycle(missed > 0 or lateness > host_slack, watchdog)
                if stop:
                    return "safety_stop", stop.replace("feedback", "feedback from the robot node")
            u = core.remote_cycle(new, fb[0], fb[1], fb[2], echo_seq if new else -1.0,
                                  rtt if new else math.nan, fb[3], fb[4], fb[5], real, lateness)
            seq = t.send(P.Kind.COMMAND, (u, fwd_delay, 0))
            self._sent(seq, t.clock())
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

    def _bye(self, reason: str) -> None:
        t = self.transport
        if t is None or t.key is None:
            return
        for _ in range(BYE_COPIES):
            t.send(P.Kind.BYE, reason)

    def _link_summary(self) -> dict:
        """run.json "link": the transport's counters, the impairment's, the link's own
        measured round trip [s] (real part only, from the echo)."""
        r = self._rtt[:min(self._nrtt, self._rtt.size)]
        r = r[np.isfinite(r)]
        out = {"transport": self.transport.stats() if self.transport else {},
               "impairment": self.impairment.stats(), "robot": self.cfg.link.robot,
               "robot_bye": self.robot_bye,
               "note": "x, v, f_applied, f_dis, f_ext_est, f_ext and the tracking metrics are "
                       "the robot's values as received here (delayed by the backward path); "
                       "rtt_true is the round trip measured from the echo",
               "link_rtt_samples": int(r.size)}
        if r.size:
            med, p99 = np.percentile(r, [50, 99])
            out.update({"link_rtt_median_s": float(med), "link_rtt_p99_s": float(p99),
                        "link_rtt_max_s": float(r.max())})
        return out
