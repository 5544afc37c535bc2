"""The live view: a session published while it runs through the Foxglove SDK's WebSocket
server, so Foxglove (or any client of the Foxglove WebSocket protocol) follows it as it would
a robot.

The channels are the MCAP file's (:mod:`hil.outputs.channels`: ``/samples``, ``/estimator``,
``/status``, ``/events``), the rows decimated to ``rate_hz`` of session time (one row every
``round(1 / (rate_hz * sample_time_s))`` cycles: which rows are offered does not depend on
timing).

The loop never waits for the view: at a decimated cycle it copies the row into a bounded queue
(:data:`QUEUE_ROWS`; a full queue drops the row and counts it), wakes the view's thread and
goes on. The thread publishes at once, so that its work (encoding, the SDK's calls, all under
the interpreter lock) falls in the slack of the period the loop has just begun to wait out,
not across the loop's next wake-up; then it rests :data:`REST` of ``1 / rate_hz`` before it
takes the next wake, so it publishes at most about ``rate_hz`` times a wall-clock second. Each
time it publishes the newest :data:`ROWS_PER_WAKE` rows queued (more were queued only when
the session runs faster than real time, in lockstep: those are dropped and counted); it
encodes nothing while no client is subscribed.
The SDK sends from its own threads and drops the oldest messages for a client that does not
keep up (its per-client backlog), so a slow or vanished client never reaches the loop.
``run.json`` ``live`` keeps the counts.

Loopback by default; another address only when asked (``allow_remote``).
"""
from __future__ import annotations

import ipaddress
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.outputs.channels import EVENTS_SCHEMA, EVENTS_TOPIC, Layout, event, log_time_ns

DEFAULT_HOST = "127.0.0.1"
DEFAULT_RATE_HZ = 50.0
#: rows the queue between the loop and the publishing thread holds
QUEUE_ROWS = 256
#: rows published per wake-up at most (the newest; 2 absorbs a late wake-up in real time)
ROWS_PER_WAKE = 2
#: the share of the publishing period the thread rests after it has published
REST = 0.8


class LiveError(ValueError):
    """A live view that cannot start (bad address, port in use); a one-line message."""


@dataclass(frozen=True)
class Address:
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


def parse_address(text: str | None) -> Address:
    """``HOST[:PORT]``, ``:PORT`` or ``PORT`` (port 0 or none: a free port); None: loopback."""
    if text is None or text == "":
        return Address(DEFAULT_HOST, 0)
    s = text.strip()
    host, port = s, "0"
    if s.startswith("["):  # [v6]:port
        end = s.find("]")
        if end < 0:
            raise LiveError(f"--live {text}: unbalanced '['")
        host, rest = s[1:end], s[end + 1:]
        if rest:
            if not rest.startswith(":"):
                raise LiveError(f"--live {text}: expected [HOST]:PORT")
            port = rest[1:]
    elif s.count(":") == 1:
        host, port = s.split(":")
    elif s.isdigit():
        host, port = DEFAULT_HOST, s
    host = host or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise LiveError(f"--live {text}: port {port!r} is not a number in 0..65535")
    return Address(host, int(port))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveView:
    """The WebSocket server and its publishing thread; see the module's docstring."""

    def __init__(self, address: Address, rate_hz: float = DEFAULT_RATE_HZ, *,
                 allow_remote: bool = False, name: str = "hil") -> None:
        if not is_loopback(address.host) and not allow_remote:
            raise LiveError(f"--live {address}: {address.host} is not a loopback address; add "
                            f"--live-allow-remote to publish the session beyond this machine")
        if not (rate_hz > 0 and np.isfinite(rate_hz)) or rate_hz > 1000:
            raise LiveError(f"--live-rate {rate_hz:g}: must be in (0, 1000] Hz")
        import foxglove

        self.rate_hz = float(rate_hz)
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=address.host, port=address.port,
                                                context=self.ctx)
        except RuntimeError as exc:
            why = str(exc).split(":", 1)[-1].strip() or str(exc)
            raise LiveError(f"--live {address}: cannot listen there: {why}") from None
        self.address = Address(address.host, self.server.port)
        self._lock = threading.Lock()
        self._queue: deque[np.ndarray] = deque()
        self._layout: Layout | None = None
        self._channels: list = []
        self._events: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.every = 1
        self.name = name
        self.offered = 0
        self.dropped_queue_full = 0
        self.dropped_behind = 0
        self.published = 0
        self.unwatched = 0
        self.errors = 0
        self.last_t = 0.0

    @property
    def url(self) -> str:
        return f"ws://{self.address}"

    # -- set-up, by the session ------------------------------------------------------------
    def begin(self, layout: Layout, sample_time_s: float, detail: dict | None = None) -> None:
        """The channels of ``layout``, the decimation for ``sample_time_s`` [s], the start
        event; then the publishing thread."""
        import foxglove

        self._layout = layout
        self.every = max(1, int(round(1.0 / (self.rate_hz * sample_time_s))))
        meta = {"layout": layout.kind}
        self._channels = [foxglove.Channel(tp.topic, schema=tp.schema(), context=self.ctx,
                                           metadata=meta) for tp in layout.topics]
        self._events = foxglove.Channel(EVENTS_TOPIC, schema=EVENTS_SCHEMA, context=self.ctx,
                                        metadata=meta)
        self._event(0.0, "start", "running", "", dict(detail or {}, decimation=self.every))
        self._thread = threading.Thread(target=self._run, name="hil-live", daemon=True)
        self._thread.start()

    # -- the loop's side: never blocks -----------------------------------------------------
    def offer(self, row: np.ndarray) -> None:
        """One decimated row (the loop calls this every :attr:`every` cycles)."""
        self.offered += 1
        if len(self._queue) >= QUEUE_ROWS:
            self.dropped_queue_full += 1
            return
        self._queue.append(row.copy())
        if not self._wake.is_set():  # a flag read; set() takes a lock (lockstep offers often)
            self._wake.set()

    def offer_range(self, rec: np.ndarray, k0: int, k1: int) -> None:
        """The decimated rows among cycles ``k0:k1`` of the ring record buffer ``rec``."""
        rows = rec.shape[0]
        first = -(-k0 // self.every) * self.every
        for k in range(first, k1, self.every):
            self.offer(rec[k % rows])

    # -- the publishing thread ---------------------------------------------------------------
    def _run(self) -> None:
        rest = REST / self.rate_hz
        while True:
            self._wake.wait()  # a row offered, or the end
            self._wake.clear()
            if self._stop.is_set():
                break
            self._publish()
            if self._stop.wait(rest):
                break
        self._publish()

    def _publish(self) -> None:
        q = self._queue
        taken = []
        while q:
            taken.append(q.popleft())
        if not taken:
            return
        self.dropped_behind += max(0, len(taken) - ROWS_PER_WAKE)
        rows = np.array(taken[-ROWS_PER_WAKE:])
        self.last_t = float(rows[-1, 0]) if np.isfinite(rows[-1, 0]) else self.last_t
        with self._lock:
            if not any(ch.has_sinks() for ch in self._channels):
                self.unwatched += len(rows)
                return
            assert self._layout is not None
            try:
                times = [log_time_ns(t) for t in rows[:, 0].tolist()]
                for ch, (_, msgs) in zip(self._channels, self._layout.encode(rows, 0, len(rows))):
                    for msg, ns in zip(msgs, times):
                        ch.log(msg, log_time=ns)
                self.published += len(rows)
            except Exception:  # noqa: BLE001 (the view must never end the session; counted)
                self.errors += 1

    def _event(self, t: float, what: str, outcome: str, reason: str, detail: dict) -> None:
        if self._events is None:
            return
        with self._lock:
            try:
                self._events.log(event(t, self.name, what, outcome, reason, detail),
                                 log_time=log_time_ns(t))
            except Exception:  # noqa: BLE001 (counted; the session goes on)
                self.errors += 1

    # -- the end ---------------------------------------------------------------------------
    def finish(self, outcome: str, stop_reason: str, t: float | None = None,
               timeout_s: float = 2.0) -> dict:
        """Stop the publishing thread (what is queued is published first), send the stop
        event; returns the counts for run.json (the server stays up until :meth:`close`)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._event(self.last_t if t is None else t, "stop", outcome, stop_reason, {})
        return self.stats()

    def stats(self) -> dict:
        return {"address": str(self.address), "rate_hz": self.rate_hz,
                "decimation_cycles": self.every, "rows_offered": self.offered,
                "rows_published": self.published, "rows_without_client": self.unwatched,
                "dropped_queue_full": self.dropped_queue_full,
                "dropped_behind": self.dropped_behind, "errors": self.errors}

    def close(self) -> None:
        """Stop the server (clients see the connection close)."""
        self._stop.set()
        self._wake.set()
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 (the session is over)
            pass
        for ch in self._channels + ([self._events] if self._events is not None else []):
            try:
                ch.close()
            except Exception:  # noqa: BLE001
                pass
