"""The master's end of a link to a robot node, whatever the architecture: the handshake, the
arming over the link, the echo's round trip, the robot's BYE, the link's figures for run.json.

Used by the single-axis master (:mod:`hil.node.master`) and the bilateral one
(:mod:`hil.node.bilateral_master`); each owns its cycles and its recording.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from hil.clock import RealtimeClock
from hil.config import LinkConfig
from hil.link import protocol as P
from hil.link.endpoints import check_link_address, master_transport
from hil.link.transport import Arrival, Transport
from hil.session import HOST_STALL_FRACTION

log = logging.getLogger("hil.master")

#: send times kept for the echo [datagrams]; an echo older than this is not measured
SEND_RING = 1 << 12
#: HELLO repeated this often until the robot node answers [s]
HELLO_EVERY_S = 0.2
BYE_COPIES = 3
#: feedback arrivals the arming phase aligns this node's deadlines on
ALIGN_SAMPLES = 20
#: link round-trip samples kept for run.json (a ring)
RTT_CAPACITY = 1 << 20


class LinkError(Exception):
    """The link could not be set up (no answer, refused), or the robot node ended it: one
    line."""


class LinkClient:
    """One master's link: ``link`` its config, ``ts`` the sample time [s], ``architecture``
    and ``terms`` (:data:`hil.link.protocol.NO_TERMS` for the single axis) what the HELLO
    asks for, ``arming_payload`` the command sent while arming (the robot holds its own
    force), ``hello_extra`` (seed, watchdog cycles, cycles of the run) the rest of the
    HELLO. The data kinds follow the architecture (:data:`hil.link.protocol.DATA_KINDS`)."""

    def __init__(self, link: LinkConfig, ts: float, architecture: P.Architecture,
                 terms: bytes, arming_payload: tuple, *, seed: int, watchdog_cycles: int,
                 cycles: int) -> None:
        self.link = link
        self.ts = ts
        self.architecture = architecture
        self.terms = terms
        self.command_kind, self.feedback_kind = P.DATA_KINDS[architecture]
        fb = P.PAYLOADS[self.feedback_kind]
        #: the FEEDBACK field holding the emulated forward delay the echoed command had
        self.emulated_at = len(fb.unpack(bytes(fb.size))) - 2
        self.arming_payload = arming_payload
        self.seed, self.watchdog_cycles, self.cycles = seed, watchdog_cycles, cycles
        self.psk = P.read_key_file(link.key_file) if link.key_file else b""
        check_link_address(link.robot, self.psk, "link.robot", link.transport)
        if link.transport == "udp":
            check_link_address(link.bind, self.psk, "link.bind", "udp")
        self.transport: Transport | None = None
        self._send_seq = np.full(SEND_RING, -1, dtype=np.int64)
        self._send_time = np.full(SEND_RING, np.nan)
        self._rtt = np.full(min(RTT_CAPACITY, max(cycles, 1)), np.nan)
        self._nrtt = 0
        self.robot_bye = ""
        self.robot_watchdog = 0
        #: the session id the robot node gave (None before the handshake)
        self.session: int | None = None

    def open(self) -> Transport:
        self.transport = master_transport(self.link.robot, self.link.bind, self.psk)
        return self.transport

    # -- the echo ----------------------------------------------------------------------
    def send_command(self, payload: tuple) -> int:
        """Send one command (the architecture's kind); its send time kept for the echo."""
        t = self.transport
        assert t is not None
        seq = t.send(self.command_kind, payload)
        i = seq & (SEND_RING - 1)
        self._send_seq[i] = seq
        self._send_time[i] = t.clock()
        return seq

    def send_time_of(self, seq: int) -> float:
        """This node's send time [s] of command ``seq`` (nan when no longer kept)."""
        i = seq & (SEND_RING - 1)
        return float(self._send_time[i]) if seq >= 0 and self._send_seq[i] == seq else math.nan

    def link_rtt(self, arrival: Arrival) -> float:
        """The real link's round trip [s] of one feedback datagram: its arrival less this
        node's send time of the command it echoes, less what the robot held the command
        (its emulated forward delay included)."""
        d = arrival.datagram
        t_send = self.send_time_of(d.echo_seq)
        return arrival.arrival_s - t_send - d.echo_held_s - \
            float(cast(tuple, d.payload)[self.emulated_at])

    def note_rtt(self, arrival: Arrival) -> None:
        """A feedback datagram's link round trip into run.json's figures."""
        r = self.link_rtt(arrival)
        if math.isfinite(r):
            self._rtt[self._nrtt % self._rtt.size] = r
            self._nrtt += 1

    # -- handshake and arming ----------------------------------------------------------
    def handshake(self, check_signal: Callable[[], None]) -> None:
        """HELLO (repeated) until WELCOME or REFUSE; the session key from both nonces."""
        link, t = self.link, self.transport
        assert t is not None
        nonce = P.new_nonce()
        hello = (self.architecture, self.ts, nonce, link.jitter_s, link.loss_probability,
                 self.seed, link.max_delay_s, self.watchdog_cycles, self.cycles, self.terms)
        deadline = time.monotonic() + link.handshake_timeout_s
        next_hello = 0.0
        while True:
            check_signal()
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
                    self.session = d.session
                    log.info("attached to robot node %s (session %016x)", link.robot, d.session)
                    return

    def arm(self, rt: Any, check_signal: Callable[[], None],
            each_cycle: Callable[[], None] | None = None) -> dict:
        """Arming commands (the robot holds its idle force) on the wall clock until
        ``rt.arming_cycles`` consecutive cycles brought fresh feedback, or
        ``rt.arming_timeout_s``. Measures the link's round trip and the phase of the
        feedback's arrival on this node's clock; returns the figures (run.json "arming",
        ``_t0_ns`` the aligned clock start when passed). ``each_cycle``: what this node does
        with its own drive in each arming cycle (the bilateral master holds its own)."""
        ts, t = self.ts, self.transport
        assert t is not None
        needed = max(rt.arming_cycles, 1)
        budget = max(2 * needed, int(math.ceil(rt.arming_timeout_s / ts)))
        clock = RealtimeClock(ts, rt.spin_margin_s, capacity=budget)
        rtts, phases = [], []
        consecutive = best = stale = host_stalls = 0
        aligned = False
        i = 0
        clock.start()
        while i < budget and consecutive < needed:
            check_signal()
            missed = clock.wait()
            # a deadline this process missed (or woke late for) counts neither for nor
            # against the link
            stalled = missed > 0 or clock.last_lateness_s > HOST_STALL_FRACTION * ts
            host_stalls += stalled
            arr = t.take_newest()
            self.robot_control()
            i += 1
            if arr is None and stalled:
                pass
            elif arr is not None and arr.datagram.kind == self.feedback_kind:
                consecutive += 1
                best = max(best, consecutive)
                rtt = self.link_rtt(arr)
                if math.isfinite(rtt):
                    rtts.append(rtt)
                phases.append(arr.arrival_s)
            else:
                consecutive = 0
                stale += 1
            self.send_command(self.arming_payload)
            if each_cycle is not None:
                each_cycle()
            if len(phases) == ALIGN_SAMPLES and not aligned:
                # from here on, deadlines half a period after the feedback's arrival
                clock.start(self.aligned_t0_ns(phases))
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
        figures["_t0_ns"] = self.aligned_t0_ns(phases[-ALIGN_SAMPLES:])
        return figures

    def aligned_t0_ns(self, arrivals: list[float]) -> int:
        """A clock start [ns, perf_counter] whose deadlines fall half a period after the
        feedback's median arrival phase (``arrivals`` [s] on this node's clock), the first
        one in the future."""
        ts = self.ts
        a = np.asarray(arrivals)
        ref = a[-1]
        off = float(np.median(np.mod(a - ref + ts / 2.0, ts) - ts / 2.0))
        t0 = ref + off + ts / 2.0
        t0 += math.ceil((time.perf_counter() - t0) / ts + 1) * ts
        return int(round((t0 - ts) * 1e9))

    # -- the end -----------------------------------------------------------------------
    def robot_control(self) -> None:
        """A BYE from the robot node ends the session (its reason kept): LinkError."""
        t = self.transport
        assert t is not None
        while t.control:
            arr = t.control.popleft()
            if arr.datagram.kind == P.Kind.BYE and arr.source == t.peer:
                self.robot_bye = str(arr.datagram.payload)
                raise LinkError(f"the robot node ended the session: {self.robot_bye}")

    def bye(self, reason: str) -> None:
        t = self.transport
        if t is None or t.key is None:
            return
        for _ in range(BYE_COPIES):
            t.send(P.Kind.BYE, reason)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    def summary(self, impairment: dict, note: str) -> dict:
        """run.json "link": the transport's counters, the impairment's, the link's own
        measured round trip [s] (real part only, from the echo)."""
        r = self._rtt[:min(self._nrtt, self._rtt.size)]
        r = r[np.isfinite(r)]
        out = {"transport": self.transport.stats() if self.transport else {},
               "impairment": impairment, "robot": self.link.robot, "robot_bye": self.robot_bye,
               "note": note, "link_rtt_samples": int(r.size),
               "session": f"{self.session:016x}" if self.session is not None else None}
        if r.size:
            med, p99 = np.percentile(r, [50, 99])
            out.update({"link_rtt_median_s": float(med), "link_rtt_p99_s": float(p99),
                        "link_rtt_max_s": float(r.max())})
        return out
