"""The robot node (``hil robot``): the drive, the robot-side observers and the robot's safety,
next to the drive, serving one master over a real link.

Lifecycle (ros2_control's): configure (bind the link, open the drive) -> wait for a master's
HELLO (the terms must agree) -> activate on the first authenticated command (enable the drive)
-> cycles on this node's own real-time clock -> deactivate (ramp the force to zero, disable)
-> cleanup (BYE to the master, robot.json). Every ending leaves the drive disabled.

Per cycle, in the in-process cycle's order (:mod:`hil._cycle`): sample the drive and measure
(velocity, DOB, RFOB); send the feedback with the echo of the command applied over the period
that just ended; take the newest authenticated command (through the impairment layer); the
force for the next period (u_d + f_dis, clamped); the safety checks; the drive command.

The watchdog: no fresh authenticated command for ``watchdog_cycles`` periods (counted from the
newest command's arrival, the kernel's receive stamp) and the session ends. The force holds
the last command, then ramps to zero over the last RAMP periods of the watchdog (a command
arriving during the ramp resumes), and the drive is disabled in the first cycle past it, so
within the watchdog time and one period of the last command's arrival: exit 3 with the
reason.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, cast

import numpy as np

from drivers.protocol.drive import Drive, DriveError
from estimator_cy._control import RobotSide
from hil.clock import RealtimeClock
from hil.config import MAX_SPAN_S, RunConfig
from hil.link import protocol as P
from hil.link.endpoints import robot_transport
from hil.link.impair import STAMPS, Impairment
from hil.node.common import SAMPLE_TIME_TOLERANCE, NodeInterrupted, terms_text
from hil.session import RAMP_CYCLES, arming_hold_force, open_drive, prepare_realtime, ramp_down

log = logging.getLogger("hil.robot")

EXIT = {"completed": 0, "safety_stop": 3, "interrupted": 130, "error": 1}
#: robot.csv columns
ROBOT_COLUMNS = ("t", "x", "v", "f_applied", "f_dis", "f_ext_est", "f_ext", "u_d",
                 "applied_seq", "command_age_cycles", "fresh")
FLUSH_ROWS = 1024
#: BYE datagrams sent at the end (one may be lost)
BYE_COPIES = 3
#: HELLO nonces remembered against replays (one per session made; a node serves one session)
NONCES_KEPT = 256


@dataclass
class RobotResult:
    outcome: str
    stop_reason: str
    summary: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return EXIT.get(self.outcome, 1)


@dataclass
class _Attached:
    """The master a session belongs to."""

    session: int
    key: bytes
    peer: tuple
    master_nonce: bytes
    robot_nonce: bytes
    hello: tuple  # the HELLO's payload
    active: bool = False  # an authenticated command has come


class RobotNode:
    """One robot node of the single-axis architecture (``POSITION``; the bilateral slave's,
    :class:`hil.node.bilateral_robot.BilateralRobotNode`, keeps all but the cycles): ``cfg``
    (its sample_time_s, drive, plant, robot, safety, realtime and seed sections are used),
    listening on ``listen`` (``udp://HOST:PORT`` or
    ``zenoh+tcp://HOST:PORT[/PREFIX]``: :mod:`hil.link.endpoints`), ``psk`` the
    pre-shared key (b"": loopback only). ``watchdog_cycles``: cycles without a fresh command
    before the drive is disabled (default ``safety.watchdog_cycles``). ``wait_s``: how long to
    wait for a master (None: until a signal)."""

    #: the architecture this node serves and the terms digest a HELLO must carry
    architecture = P.Architecture.POSITION
    terms = P.NO_TERMS
    #: robot.csv's columns
    columns: tuple[str, ...] = ROBOT_COLUMNS

    def __init__(self, cfg: RunConfig, listen: str, psk: bytes = b"", *,
                 out_dir: str | Path | None = None, watchdog_cycles: int | None = None,
                 wait_s: float | None = None, drive: Drive | None = None,
                 handle_signals: bool = False) -> None:
        self.cfg = cfg
        self.ts = cfg.sample_time_s
        self.psk = psk
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.watchdog = int(watchdog_cycles or cfg.safety.watchdog_cycles)
        self.ramp = max(1, min(RAMP_CYCLES, self.watchdog // 2))
        self.wait_s = wait_s
        self.handle_signals = handle_signals
        self.transport = robot_transport(listen, psk)
        self.drive = drive if drive is not None else open_drive(cfg)
        self.robot = self._robot_side()
        self.hold = arming_hold_force(cfg, cfg.realtime.arming_force)
        self.attached: _Attached | None = None
        self.refused = 0
        #: the nonces of the HELLOs this node has made a session for (a copy is a replay)
        self._nonces: deque[bytes] = deque(maxlen=NONCES_KEPT)
        self.signal: int | None = None
        self.figures: dict = {}
        self._rows = np.full((FLUSH_ROWS, len(self.columns)), np.nan)
        self._nrows = 0
        self._csv: TextIO | None = None

    def _robot_side(self) -> RobotSide:
        """The drive's DOB/RFOB (the drive file's ``robot`` section)."""
        r = self.cfg.robot
        return RobotSide(self.ts, r.mass_kg, r.velocity_cutoff_rad_s, r.dob_cutoff_rad_s,
                         r.dob, r.rfob.bias_force_N, r.rfob.bias_ripple_N,
                         r.rfob.bias_ripple_period_m, r.rfob.viscous_Ns_per_m)

    @property
    def address(self) -> str:
        return self.transport.url

    # -- signals -----------------------------------------------------------------------
    def _on_signal(self, signum, _frame) -> None:
        self.signal = signum

    def _check_signal(self) -> None:
        if self.signal is not None:
            raise NodeInterrupted(self.signal)

    # -- run ---------------------------------------------------------------------------
    def run(self) -> RobotResult:
        """Serve one master session to its end; the drive is disabled whatever happens."""
        old = {}
        if self.handle_signals and threading.current_thread() is threading.main_thread():
            old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
            for s in old:
                signal.signal(s, self._on_signal)
        outcome, reason, last_f, clock = "completed", "", 0.0, None
        started = time.time()
        try:
            self.drive.open()
            self._wait_for_master()
            self.drive.enable()
            # scheduling, the drive's feedback wait capped to the period, the collector off
            self.figures["realtime_warnings"] = prepare_realtime(
                self.cfg.realtime, self.ts, {"": self.drive})
            clock = RealtimeClock(self.ts, self.cfg.realtime.spin_margin_s, capacity=1 << 16)
            outcome, reason, last_f = self._cycles(clock)
        except _MasterBye as bye:
            outcome, reason = "completed", f"the master ended the session ({bye})"
        except _NoMaster as exc:
            outcome, reason = "error", str(exc)
        except NodeInterrupted as exc:
            outcome, reason = "interrupted", f"signal {exc}"
        except KeyboardInterrupt:
            outcome, reason = "interrupted", "signal SIGINT"
        except DriveError as exc:
            outcome = "safety_stop" if self.drive.enabled else "error"
            reason = f"{exc.reason}: {exc}"
        except Exception as exc:
            log.exception("robot node error")
            outcome, reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            disabled_at = self._shutdown(outcome, last_f, clock)
            gc.enable()
            from hil.rtsched import restore

            restore()
            self._bye(f"robot node {outcome}" + (f": {reason}" if reason else ""))
            try:
                # robot.json before the handlers go back: a signal now is only noted
                summary = self._summary(outcome, reason, started, disabled_at, clock)
            finally:
                for s, h in old.items():
                    signal.signal(s, h)
        self.transport.close()
        return RobotResult(outcome, reason, summary)

    # -- handshake ---------------------------------------------------------------------
    def _wait_for_master(self) -> None:
        """Until a master's first authenticated command (answering HELLOs meanwhile)."""
        t_end = None if self.wait_s is None else time.monotonic() + self.wait_s
        while True:
            self._check_signal()
            if t_end is not None and time.monotonic() > t_end:
                raise _NoMaster(f"no master within {self.wait_s:g} s")
            self.transport.wait(0.1)
            arrival = self.transport.take_newest()
            self._control()
            a = self.attached
            if arrival is not None and a is not None and \
                    arrival.datagram.kind == P.DATA_KINDS[self.architecture][0]:
                a.active = True
                log.info("master %s attached (session %016x)", a.peer, a.session)
                self.first_command = arrival
                return

    def _control(self) -> None:
        """HELLOs (accept, repeat the answer, or refuse) and BYEs waiting in the transport."""
        while self.transport.control:
            arr = self.transport.control.popleft()
            d = arr.datagram
            if d.kind == P.Kind.HELLO:
                self._hello(arr)
            elif d.kind == P.Kind.BYE and self.attached is not None \
                    and arr.source == self.attached.peer:
                raise _MasterBye(str(d.payload))

    def _hello(self, arr) -> None:
        d, a = arr.datagram, self.attached
        hello = d.payload
        arch, ts, nonce = hello[0], hello[1], hello[2]
        if a is not None and a.peer == arr.source and a.master_nonce == nonce:
            self._welcome(a)  # the master repeats a HELLO whose answer it missed
            return
        if nonce in self._nonces:
            # a copy of a HELLO a session was made for, from elsewhere or after its session:
            # a replay, which must not replace the pending session (nor earn an answer)
            self.transport.counts["replayed"] += 1
            return
        why = ""
        if a is not None and a.active:
            why = (f"refused: a master ({_peer_text(a.peer)}) is attached to this robot "
                   f"node; one master at a time")
        elif arch not in tuple(P.Architecture):
            why = f"refused: architecture {arch} unknown (this node: {terms_text(self.ts)})"
        elif arch != self.architecture:
            why = (f"refused: architecture {P.Architecture(arch).name.lower()}, this robot node "
                   f"serves {self.architecture.name.lower()}")
        elif not abs(ts - self.ts) <= SAMPLE_TIME_TOLERANCE * self.ts:
            why = (f"refused: sample time {ts * 1e3:g} ms, this robot node runs at "
                   f"{self.ts * 1e3:g} ms")
        elif hello[9] != self.terms:
            why = ("refused: the controller's terms differ from this robot node's (run both "
                   "nodes with the same scenario's bilateral section)")
        else:
            why = _impairment_terms(hello)
        if why:
            self.refused += 1
            log.warning("%s (from %s)", why, arr.source)
            self.transport.send(P.Kind.REFUSE, why, to=arr.source)
            return
        session, rn = P.new_session_id(), P.new_nonce()
        self._nonces.append(nonce)
        key = P.session_key(self.psk, nonce, rn, session)
        self.attached = _Attached(session, key, arr.source, nonce, rn, hello)
        self.transport.set_session(session, key, arr.source)
        self._welcome(self.attached)

    def _welcome(self, a: _Attached) -> None:
        t = self.transport
        t.session = a.session
        t.send(P.Kind.WELCOME, (a.robot_nonce, self.watchdog), to=a.peer)

    # -- cycles ------------------------------------------------------------------------
    def _start_cycles(self) -> None:
        """The watchdog's state at the first authenticated command; robot.csv opened."""
        self._last_cmd_k = 0
        self._last_cmd_t = self.first_command.arrival_s
        self._stale_max = 0
        self._open_csv()

    def _impairment(self, width: int) -> Impairment:
        """The forward impairment the HELLO asked for, over ``width`` command fields."""
        hello = self.attached.hello if self.attached is not None else ()
        return Impairment(width, self.ts, hello[6], hello[3], hello[4],
                          (hello[5] * 2 + 1) % (1 << 64))

    def _take_commands(self, t: float, k: int, imp: Impairment, pending: list, kind: P.Kind,
                       delay_at: int) -> np.ndarray | None:
        """The newest authenticated command (``kind``) into the impairment layer at cycle
        ``k`` (``t`` [s]), with the emulated delay its payload carries at ``delay_at``
        (bounded by the HELLO's max delay); control datagrams handled; returns the newest
        command the impairment has delivered by ``t`` (stamps then payload), or None."""
        transport = self.transport
        arrival = transport.take_newest()
        self._control()
        if arrival is not None:
            pending.append(arrival)
        max_delay = self.attached.hello[6] if self.attached is not None else 0.0
        for arr in pending:
            if arr.datagram.kind == kind:
                self._last_cmd_k = k
                self._last_cmd_t = max(self._last_cmd_t, arr.arrival_s)
                pay = cast(tuple, arr.datagram.payload)
                self._on_command(pay)
                d = float(pay[delay_at])
                delay = min(max(d, 0.0), max_delay) if math.isfinite(d) else 0.0
                imp.push(t, delay, arr, pay)
        pending.clear()
        return imp.receive(t)

    def _on_command(self, payload: tuple) -> None:
        """Each authenticated command as it arrives, before the impairment layer delays it
        (the bilateral node starts its stages on the first one after the arming)."""

    def _command_age(self, k: int) -> tuple[float, str]:
        """The newest command's age [s] from its arrival (the kernel's stamp), so that the
        drive is disabled within the watchdog time and one period of the last command's
        arrival; and the watchdog's stop reason once it is too old ("" before)."""
        age = self.transport.clock() - self._last_cmd_t
        self._stale_max = max(self._stale_max, k - self._last_cmd_k)
        watchdog_s = self.watchdog * self.ts
        if age < watchdog_s:
            return age, ""
        self.figures["watchdog"] = {"command_age_s": age, "last_command_cycle": self._last_cmd_k,
                                    "tripped_cycle": k}
        return age, (f"watchdog: no fresh authenticated command for {self.watchdog} cycles "
                     f"({watchdog_s * 1e3:.0f} ms)")

    def _ramp_scale(self, age: float) -> float:
        """The force's share (1 down to 0) over the last ``ramp`` periods of the watchdog."""
        return min(1.0, (self.watchdog * self.ts - age) / (self.ramp * self.ts))

    def _next_cycle(self, clock: RealtimeClock, observing: bool) -> int:
        """A signal checked, the next deadline waited for; deadlines missed are told to the
        drive and, while the observers run, to the DOB's velocity filter. The cycle index."""
        self._check_signal()
        missed = clock.wait()
        if missed:
            self.drive.skip(missed)
            if observing:
                self.robot.gap += missed
        return clock.cycle

    def _end_cycles(self, k: int) -> None:
        self.figures.setdefault("stale_command_cycles_max", self._stale_max)
        self.figures["cycles"] = k
        self._flush()

    def _cycles(self, clock: RealtimeClock) -> tuple[str, str, float]:
        """The cycles until the master's BYE, the watchdog, a safety stop or a signal:
        (outcome, reason, the last force [N])."""
        ts, s, robot, drive, transport = self.ts, self.cfg.safety, self.robot, self.drive, \
            self.transport
        imp = self._impairment(COMMAND_FIELDS)
        force_limit = s.force_limit_N
        u_d, applied_seq, flags = 0.0, -1, P.CMD_ARMING
        delivered_at, applied_emulated = math.nan, 0.0
        f = 0.0
        k = 0
        self._start_cycles()
        pending = [self.first_command]
        clock.start()
        try:
            while True:
                # the observers run once the arming is over (they start as in one process)
                armed = not (flags & P.CMD_ARMING)
                k = self._next_cycle(clock, armed)
                t = k * ts
                fb = drive.sample()
                if fb.fresh and armed:
                    robot.py_measure(fb.position_m)
                elif armed:
                    robot.gap += 1
                now = transport.clock()
                status = (P.FB_ENABLED if drive.enabled else 0) | \
                    (P.FB_FRESH if fb.fresh else 0) | (0 if armed else P.FB_ARMING)
                held = now - delivered_at if applied_seq >= 0 else 0.0
                transport.send(P.Kind.FEEDBACK, (
                    fb.position_m, robot.v, robot.f_ext_est, f, robot.f_dis, fb.contact_force_N,
                    applied_emulated, status), echo_seq=applied_seq, echo_held_s=held)
                row = self._take_commands(t, k, imp, pending, P.Kind.COMMAND, 1)
                if row is not None:
                    u_d, flags = float(row[STAMPS]), int(row[STAMPS + 2])
                    applied_seq = int(row[0])
                    delivered_at = transport.clock()
                    applied_emulated = delivered_at - float(row[4])
                age, stop = self._command_age(k)
                if stop:
                    drive.command(0.0)
                    return "safety_stop", stop, 0.0
                scale = self._ramp_scale(age)
                if not armed:
                    f = self.hold(fb.position_m)
                    robot.f_prev = f
                else:
                    f = robot.py_actuate(u_d if math.isfinite(u_d) else 0.0, force_limit)
                if scale < 1.0:
                    f *= scale
                    robot.f_prev = f  # the DOB sees the force applied
                stop = self._safety(fb.position_m)
                self._record(t, fb, f, u_d, applied_seq, age / ts)
                if stop:
                    drive.command(0.0)
                    return "safety_stop", stop, 0.0
                drive.command(f)
        except _MasterBye as bye:
            self.figures["stale_command_cycles_max"] = self._stale_max
            return "completed", f"the master ended the session ({bye})", f
        finally:
            self._end_cycles(k)

    def _safety(self, x: float) -> str:
        s = self.cfg.safety
        if not math.isfinite(x):
            return "non-finite position (nan/inf from the drive)"
        if x < s.min_position_m or x > s.max_position_m:
            return (f"soft_position_limit: x = {x:.4g} m outside [{s.min_position_m}, "
                    f"{s.max_position_m}] m")
        if not math.isfinite(self.robot.f_dis):
            return "non-finite force (DOB output nan/inf)"
        return ""

    # -- ending ------------------------------------------------------------------------
    def _shutdown(self, outcome: str, last_f: float, clock) -> float | None:
        """Ramp (interrupted or ended by the master, the drive still enabled), disable,
        close; returns the wall time [s, time.time] the drive was disabled."""
        drive = self.drive
        try:
            if outcome in ("interrupted", "completed") and clock is not None:
                ramp_down([(drive, last_f)], clock)
        finally:
            try:
                drive.disable()
            finally:
                disabled = time.time()
                try:
                    drive.close()
                except Exception as exc:  # noqa: BLE001
                    log.warning("drive close failed: %s", exc)
        return disabled

    def _bye(self, reason: str) -> None:
        a = self.attached
        if a is None:
            return
        for _ in range(BYE_COPIES):
            self.transport.send(P.Kind.BYE, reason, to=a.peer)

    def _summary(self, outcome, reason, started, disabled_at, clock) -> dict:
        a = self.attached
        summary = {
            "node": "robot", "outcome": outcome, "stop_reason": reason,
            "address": self.address, "sample_time_s": self.ts, "drive": self.drive.kind,
            "watchdog_cycles": self.watchdog, "ramp_cycles": self.ramp,
            "session": f"{a.session:016x}" if a else None,
            "master": _peer_text(a.peer) if a else None,
            "refused_masters": self.refused, "link": self.transport.stats(),
            "started_unix": started, "disabled_unix": disabled_at,
            "timing": clock.summary() if clock is not None else {}, **self.figures}
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / "robot.json").write_text(json.dumps(summary, indent=1, default=str))
        return summary

    # -- recording ---------------------------------------------------------------------
    def _open_csv(self) -> None:
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._csv = open(self.out_dir / "robot.csv", "w")  # noqa: SIM115 (closed in _flush)
        self._csv.write(",".join(self.columns) + "\n")

    def _record(self, t, fb, f, u_d, applied_seq, stale) -> None:
        r = self._rows[self._nrows]
        robot = self.robot
        r[:] = (t, fb.position_m, robot.v, f, robot.f_dis, robot.f_ext_est, fb.contact_force_N,
                u_d, applied_seq, stale, 1.0 if fb.fresh else 0.0)
        self._nrows += 1
        if self._nrows == FLUSH_ROWS:
            self._flush(keep_open=True)

    def _flush(self, keep_open: bool = False) -> None:
        if self._csv is not None and self._nrows:
            np.savetxt(self._csv, self._rows[:self._nrows], delimiter=",", fmt="%.10g")
            self._csv.flush()
        self._nrows = 0
        if not keep_open and self._csv is not None:
            self._csv.close()
            self._csv = None


#: COMMAND payload fields kept by the impairment layer (u, emulated delay, flags)
COMMAND_FIELDS = 3


def _impairment_terms(hello: tuple) -> str:
    """Why the forward impairment a HELLO asks for cannot be served ("" when it can): jitter
    [s] and max delay [s] finite and within MAX_SPAN_S, loss in [0, 1)."""
    jitter, loss, max_delay = hello[3], hello[4], hello[6]
    if not (0.0 <= jitter <= MAX_SPAN_S and 0.0 < max_delay <= MAX_SPAN_S
            and 0.0 <= loss < 1.0):
        return (f"refused: forward impairment out of range (jitter {jitter:g} s, loss "
                f"{loss:g}, max delay {max_delay:g} s)")
    return ""


def _peer_text(peer) -> str:
    """A master's address for a message: HOST:PORT (udp) or its reply key (zenoh)."""
    return f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)


class _MasterBye(Exception):
    """The attached master sent BYE."""


class _NoMaster(Exception):
    """No master came within the wait."""
