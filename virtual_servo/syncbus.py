"""``hilsync``: an in-process python-can bus that can deliver frames synchronously.

Like python-can's ``virtual`` interface, every bus object on a channel receives the frames the
others send. A bus object with a *handler* (:meth:`SyncBus.set_handler`) has each frame
handed to that callable at once, in the sender's thread; the others queue frames for
``recv()``. The virtual servo registers its frame handler this way, so a lockstep session
against it needs no thread hand-off per cycle: SYNC in, plant step, TPDOs queued, all before
``send()`` returns. Deterministic, and several times faster than the ``virtual`` interface,
whose notifier thread costs two context switches per cycle.

Registered as python-can interface ``hilsync`` (``can.Bus(interface="hilsync", channel=...)``).
"""
from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Any

import can

#: channel -> its bus objects (a tuple, replaced on attach/detach: a send reads it unlocked)
_channels: dict[str, tuple[SyncBus, ...]] = {}
_channels_lock = threading.Lock()


class SyncBus(can.BusABC):
    """One attachment to an in-process channel (see the module docstring)."""

    def __init__(self, channel: str = "hilsync0", receive_own_messages: bool = False,
                 **kwargs: Any) -> None:
        self._accept: frozenset[int] | None = None  # exact ids of the filters (set by them)
        super().__init__(channel=channel, **kwargs)
        self.channel = str(channel)
        self.channel_info = f"hilsync channel {self.channel}"
        self.receive_own_messages = receive_own_messages
        self._queue: collections.deque[can.Message] = collections.deque()
        self._cond = threading.Condition()
        self._handler: Callable[[can.Message], object] | None = None
        self._open = True
        with _channels_lock:
            _channels[self.channel] = (*_channels.get(self.channel, ()), self)

    def set_handler(self, handler: Callable[[can.Message], object] | None) -> None:
        """Deliver frames to ``handler(msg)`` synchronously instead of queueing them."""
        self._handler = handler

    def _apply_filters(self, filters) -> None:
        """python-can's filters, applied to handed frames too (as a kernel filter would): a
        set of exact standard ids is checked with one lookup."""
        self._accept = None
        if filters and all(f.get("can_mask") == 0x7FF and f.get("extended") is False
                           for f in filters):
            self._accept = frozenset(f["can_id"] for f in filters)

    def _deliver(self, msg: can.Message) -> None:
        handler = self._handler
        if handler is not None:
            acc = self._accept
            if acc is not None:
                if msg.arbitration_id not in acc or msg.is_extended_id:
                    return
            elif self._filters is not None and not self._matches_filters(msg):
                return
            handler(msg)
            return
        with self._cond:
            self._queue.append(msg)
            self._cond.notify()

    def _copy(self, msg: can.Message, now: float, is_rx: bool) -> can.Message:
        return can.Message(timestamp=now, arbitration_id=msg.arbitration_id,
                           is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                           is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=msg.data,
                           is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                           channel=self.channel, is_rx=is_rx)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to every other bus object on the channel (one received copy for all of
        them, as one frame on a wire), and to this one with ``receive_own_messages``."""
        if not self._open:
            raise can.CanOperationError("hilsync bus is shut down")
        now = time.time()
        peers = _channels.get(self.channel, ())
        copy = None
        for peer in peers:
            if peer is self:
                if self.receive_own_messages:
                    peer._deliver(self._copy(msg, now, False))
                continue
            if copy is None:
                copy = self._copy(msg, now, True)
            peer._deliver(copy)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv``; a frame already queued is returned at once when no filters
        are set (the lockstep cycle reads its TPDOs this way)."""
        q = self._queue
        if q and self._filters is None:
            return q.popleft()
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None):
        q = self._queue
        if q:
            return q.popleft(), False
        if timeout == 0:
            return None, False
        with self._cond:
            if not q:
                self._cond.wait(timeout)
            if q:
                return q.popleft(), False
        return None, False

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        self._handler = None
        with _channels_lock:
            peers = tuple(b for b in _channels.get(self.channel, ()) if b is not self)
            if peers:
                _channels[self.channel] = peers
            else:
                _channels.pop(self.channel, None)
        with self._cond:
            self._cond.notify_all()
        super().shutdown()
