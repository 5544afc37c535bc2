"""The transport interface between two nodes: send the newest packet, take the newest arrived.

The shape of :mod:`drivers.cia402_drive`: the public methods here own the protocol (signing,
checking, the replay window, newest-only delivery) and every counter; a transport
(:mod:`hil.link.udp`) fills small hooks that move bytes:

* ``_send_bytes(data, to)``: send one datagram (``to``: an address, None for the peer);
* ``_recv_bytes()``: one datagram waiting, as ``(data, address)``, or None (never blocks);
* ``_wait_readable(timeout_s)``: block until a datagram waits or the timeout [s] passes;
* ``_close()``.

Stamps are on this node's own clock (:func:`time.perf_counter`, s).
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from hil.link import protocol as P

#: datagrams read per call of :meth:`Transport.take_newest` at most (a flood waits for the
#: next cycle instead of stretching this one: 64 checked tags cost well under a period; what
#: the kernel then drops for a full buffer is counted as kernel_dropped)
MAX_DRAIN = 64
#: control datagrams (HELLO, BYE, ...) kept for the node, newest last
CONTROL_KEEP = 8

COUNTERS = ("sent", "send_errors", "received", "delivered", "superseded", "reordered", "late",
            "replayed", "forged", "oversized", "version", "wrong_session", "foreign",
            "kernel_dropped")


@dataclass(frozen=True)
class Arrival:
    """A datagram taken from the transport, with its arrival time [s] on this node's clock
    and the address it came from."""

    datagram: P.Datagram
    arrival_s: float
    source: Any


class Transport:
    """One end of a link. ``psk``: the pre-shared key (b"" where none is used: loopback).

    Before a session is set (:meth:`set_session`) only handshake datagrams (signed with the
    key derived from ``psk``) are accepted; after it, data datagrams of that session from
    the peer's address, signed with the session key."""

    kind = "?"

    def __init__(self, psk: bytes = b"") -> None:
        self.psk = psk
        self.handshake_key = P.handshake_key(psk)
        self.key: bytes | None = None
        self.session = 0
        self.peer: Any = None
        self.seq = 0
        self.window = P.ReplayWindow()
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.control: deque[Arrival] = deque(maxlen=CONTROL_KEEP)
        self.clock = time.perf_counter
        #: the receive time [s, this node's clock] of the datagram just read, where the
        #: transport knows it (a kernel stamp); else it is stamped when read
        self.last_stamp: float | None = None

    # -- hooks ------------------------------------------------------------------------
    def _send_bytes(self, data: bytes, to: Any = None) -> None:
        raise NotImplementedError

    def _recv_bytes(self) -> tuple[bytes, Any] | None:
        raise NotImplementedError

    def _wait_readable(self, timeout_s: float) -> bool:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    # -- public -----------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The address this end serves or talks through, as a link address."""
        raise NotImplementedError

    def set_session(self, session: int, key: bytes, peer: Any) -> None:
        """Attach: data datagrams of ``session`` from ``peer``, signed with ``key``."""
        self.session, self.key, self.peer = session, key, peer
        self.window = P.ReplayWindow()

    def send(self, kind: P.Kind, payload: tuple | str = (), echo_seq: int = -1,
             echo_held_s: float = 0.0, to: Any = None) -> int:
        """Sign and send one datagram (handshake kinds with the handshake key, the others
        with the session key); returns its sequence number. A send the kernel refuses
        (buffer full, peer gone) is counted, not raised: the next cycle sends a newer one."""
        hs = kind in (P.Kind.HELLO, P.Kind.WELCOME, P.Kind.REFUSE) or self.key is None
        key = self.handshake_key if hs else self.key
        assert key is not None
        self.seq += 1
        data = P.pack(key, kind, self.session, self.seq, self.clock(), echo_seq, echo_held_s,
                      payload)
        try:
            self._send_bytes(data, to)
            self.counts["sent"] += 1
        except OSError:
            self.counts["send_errors"] += 1
        return self.seq

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram waits (True) or ``timeout_s`` [s] passes (False)."""
        return self._wait_readable(timeout_s)

    def take_newest(self) -> Arrival | None:
        """Read what has arrived (up to :data:`MAX_DRAIN` datagrams) and return the newest
        authentic data datagram of the session, or None. Every other datagram is counted
        under one reason: superseded (authentic, but a newer one came in the same read),
        reordered or late (older than one already delivered), replayed, forged (bad tag or
        layout), oversized, version, wrong_session, foreign (another address). Authentic
        control datagrams (HELLO, BYE, ...) go to :attr:`control`."""
        best: Arrival | None = None
        c = self.counts
        for _ in range(MAX_DRAIN):
            got = self._recv_bytes()
            if got is None:
                break
            data, source = got
            now = self.last_stamp if self.last_stamp is not None else self.clock()
            c["received"] += 1
            arrival = self._check(data, source, now)
            if arrival is None:
                continue
            if best is not None:
                c["superseded"] += 1
            best = arrival
        if best is not None:
            c["delivered"] += 1
        return best

    def _check(self, data: bytes, source: Any, now: float) -> Arrival | None:
        """One datagram through the checks: a data Arrival to deliver, or None (counted, or
        kept in :attr:`control`)."""
        c = self.counts
        kind = P.peek_kind(data)
        handshake = kind in (P.Kind.HELLO, P.Kind.WELCOME, P.Kind.REFUSE)
        key = self.handshake_key if handshake or self.key is None else self.key
        try:
            d = P.unpack(key, data)
        except P.ProtocolError as exc:
            c[exc.counter] += 1
            return None
        if handshake:
            self.control.append(Arrival(d, now, source))
            return None
        if self.peer is not None and source != self.peer:
            c["foreign"] += 1
            return None
        if d.session != self.session:
            c["wrong_session"] += 1
            return None
        verdict = self.window.check(d.seq)
        if verdict != "new":
            c[verdict] += 1
            return None
        if d.kind == P.Kind.BYE:
            self.control.append(Arrival(d, now, source))
            return None
        return Arrival(d, now, source)

    def stats(self) -> dict:
        """The counters (run.json's ``link.transport``)."""
        return {"transport": self.kind, **self.counts}

    def close(self) -> None:
        """Idempotent."""
        try:
            self._close()
        except OSError:
            pass
