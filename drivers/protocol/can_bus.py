"""What both CANopen ends need from a python-can bus beyond ``send``/``recv``: open it from a
drive file's ``bus`` section, the transport errors it raises, one write per batch of frames on
socketcand, a connection its server closed, one-line error texts, a quieter socketcand log.
"""
from __future__ import annotations

import logging
import socket
import time
from collections.abc import Iterable

import can

from drivers.protocol.drive import DriveTimeout

#: exceptions that mean "the bus (or the connection to it) failed"
TRANSPORT_ERRORS = (can.CanError, OSError)

try:  # python-can 4.x
    from can.interfaces.socketcand.socketcand import (
        SocketCanDaemonBus,
        convert_can_message_to_ascii_message,
    )
except ImportError:  # pragma: no cover - another python-can layout: no batching
    SocketCanDaemonBus = None  # type: ignore[assignment,misc]
    convert_can_message_to_ascii_message = None  # type: ignore[assignment]


def open_bus(bus_cfg) -> can.BusABC:
    """A python-can bus for a drive file's ``bus`` section (``interface``, ``channel``,
    ``bitrate``, ``options`` passed as keywords: ``host``/``port`` for socketcand, where
    ``tcp_tune`` defaults to true: TCP_NODELAY, a write never waits for the ACK of the one
    before); :class:`DriveTimeout` naming the bus when it cannot be opened."""
    opts = dict(bus_cfg.options)
    if bus_cfg.interface == "socketcand":
        opts.setdefault("tcp_tune", True)
        tame_socketcand_log()
        check_reachable(bus_cfg)
    try:
        return can.Bus(interface=bus_cfg.interface, channel=bus_cfg.channel,
                       bitrate=bus_cfg.bitrate, **opts)
    except (can.CanError, OSError, TimeoutError, ValueError, ImportError) as exc:
        raise DriveTimeout(f"cannot open CAN bus {bus_description(bus_cfg)}: "
                           f"{type(exc).__name__}: {exc}") from exc


#: how long :func:`check_reachable` waits for the TCP connection [s]
REACH_TIMEOUT_S = 2.0

#: what to do when no socketcand server answers (the usual one is the virtual servo's hub)
HUB_HINT = ("start the virtual servo and its hub first, in another terminal: "
            "`hil servo DRIVE.yaml --hub` (or a socketcand server there)")


def check_reachable(bus_cfg) -> None:
    """For a socketcand bus: one TCP connection to its ``host:port``, closed at once;
    :class:`DriveTimeout` with :data:`HUB_HINT` when nothing accepts it (python-can's own
    client would retry for 10 s, logging a warning per try). Other interfaces: nothing."""
    if bus_cfg.interface != "socketcand":
        return
    opts = dict(bus_cfg.options)
    host, port = opts.get("host"), opts.get("port")
    if host is None or port is None:
        return  # python-can says what is missing
    try:
        with socket.create_connection((str(host), int(port)), timeout=REACH_TIMEOUT_S):
            pass
    except (OSError, ValueError) as exc:
        why = ("connection refused" if isinstance(exc, ConnectionRefusedError)
               else "no answer" if isinstance(exc, TimeoutError)
               else f"{type(exc).__name__}: {exc}")
        raise DriveTimeout(f"no CAN hub at {host}:{port} ({why}) for bus "
                           f"{bus_description(bus_cfg)}; {HUB_HINT}") from None


def bus_description(bus_cfg) -> str:
    """``interface:channel`` (with host:port for socketcand) of a ``bus`` section, for
    messages."""
    opts = dict(bus_cfg.options)
    where = f"{bus_cfg.interface}:{bus_cfg.channel}"
    if "host" in opts:
        where += f" via {opts['host']}:{opts.get('port', '')}"
    return where


def batches_writes(bus: can.BusABC) -> bool:
    """True when :func:`send_batch` writes several frames at once on ``bus``."""
    return (SocketCanDaemonBus is not None and isinstance(bus, SocketCanDaemonBus)
            and hasattr(bus, "_tcp_send"))


def send_batch(bus: can.BusABC, msgs: Iterable[can.Message]) -> None:
    """Send ``msgs`` in order; one write of all of them on python-can's socketcand client."""
    if batches_writes(bus):
        ascii_frames = "".join([convert_can_message_to_ascii_message(m) for m in msgs])
        bus._tcp_send(ascii_frames)  # type: ignore[attr-defined]  # the socketcand client's
    else:
        for m in msgs:
            bus.send(m)


def _socket_of(bus: can.BusABC) -> socket.socket | None:
    return getattr(bus, "_SocketCanDaemonBus__socket", None)


def connection_closed(bus: can.BusABC) -> bool:
    """True when ``bus`` is python-can's socketcand client and the server has closed (or reset)
    the connection; False for any other bus, or while the connection is up."""
    sock = _socket_of(bus)
    if sock is None:
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True


def describe_error(exc: BaseException) -> str:
    """``TypeName: message`` of the root cause, on one line (no traceback text)."""
    root = exc
    while root.__cause__ is not None and isinstance(root, can.CanError):
        root = root.__cause__
    text = str(root).strip().splitlines()
    first = text[0].strip() if text else ""
    if isinstance(root, can.CanError) and first.endswith("Traceback (most recent call last):"):
        first = first[: -len("Traceback (most recent call last):")].strip()
    return f"{type(root).__name__}: {first}" if first else type(root).__name__


def recv_before(bus: can.BusABC, deadline: float) -> can.Message | None:
    """The next frame ``bus`` has: one already queued at once, else one arriving before
    ``deadline`` (``time.monotonic()`` [s]); None when none came in time."""
    msg = bus.recv(0.0)
    if msg is None:
        remaining = deadline - time.monotonic()
        if remaining > 0:
            msg = bus.recv(remaining)
    return msg


class _SocketcandLogFilter(logging.Filter):
    _connect_failures = 0

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.msg
        if not isinstance(msg, str):
            return True
        if msg.startswith("Got incomplete message"):
            return False
        if msg.startswith("Failed to connect to server"):
            # python-can's client retries without pause for 10 s: the first try's is told
            self._connect_failures += 1
            return self._connect_failures == 1
        cut = msg.find("Traceback (most recent call last)")
        if cut != -1:
            record.msg = msg[:cut].rstrip()
            record.args = ()
        return True


_FILTER = _SocketcandLogFilter()


def tame_socketcand_log() -> None:
    """Install the log filter on python-can's socketcand logger (idempotent)."""
    lg = logging.getLogger("can.interfaces.socketcand.socketcand")
    if _FILTER not in lg.filters:
        lg.addFilter(_FILTER)


__all__ = ["HUB_HINT", "TRANSPORT_ERRORS", "batches_writes", "bus_description", "check_reachable",
           "connection_closed", "describe_error", "open_bus", "recv_before", "send_batch", "tame_socketcand_log"]
