"""UDP transport: one non-blocking datagram socket per node.

Addresses are written ``udp://HOST:PORT`` (IPv4 or ``[IPv6]``). A node binds or talks to a
loopback address unless a pre-shared key is given (:func:`check_address`).
"""
from __future__ import annotations

import ipaddress
import select
import socket
import struct
import sys
import time
from typing import Any
from urllib.parse import SplitResult, urlsplit

from hil.link import protocol as P
from hil.link.transport import Transport

#: kernel buffer asked for each direction [bytes]: a few hundred datagrams, no more (an old
#: command queued behind newer ones is useless)
SOCKET_BUFFER = 64 * 1024
#: Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS): the kernel's receive time of each datagram
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux")
                         else None)
_TIMESPEC = struct.Struct("@qq")
#: Linux's SO_RXQ_OVFL: the count of datagrams the kernel dropped for a full buffer
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_U32 = struct.Struct("@I")


class AddressError(ValueError):
    """A link address that cannot be used (one line, names the address)."""


def parse_address(text: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` -> (host, port)."""
    u = urlsplit(text)
    if u.scheme != "udp" or not u.hostname or u.path not in ("", "/"):
        raise AddressError(f"link address {text!r}: expected udp://HOST:PORT")
    return host_port(u, text, "udp://HOST:PORT")


def host_port(u: SplitResult, text: str, form: str) -> tuple[str, int]:
    """The (host, port) of an address already split (``text`` as written, ``form`` the form
    to name when the port is missing); one-line errors."""
    try:
        port = u.port
    except ValueError:
        raise AddressError(f"link address {text!r}: the port is not a number 0-65535") from None
    if port is None or not u.hostname:
        raise AddressError(f"link address {text!r}: no port ({form})")
    return u.hostname, port


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a literal or a name) is a loopback address."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def check_address(text: str, psk: bytes, role: str) -> tuple[str, int]:
    """The (host, port) of ``text``; a non-loopback address is refused without a key."""
    host, port = parse_address(text)
    if not psk and not is_loopback(host):
        raise AddressError(
            f"{role} {text}: not a loopback address, and no pre-shared key (key_file) is "
            f"given; a robot node that accepts force commands from the network needs one")
    return host, port


class UdpTransport(Transport):
    """A UDP socket bound to ``bind`` (host, port; port 0: any) and, for a master, talking
    to ``peer`` (host, port)."""

    kind = "udp"

    def __init__(self, bind: tuple[str, int], psk: bytes = b"",
                 peer: tuple[str, int] | None = None) -> None:
        super().__init__(psk)
        family = socket.AF_INET6 if ":" in bind[0] else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise AddressError(f"cannot bind udp://{bind[0]}:{bind[1]}: "
                               f"{exc.strerror or exc}") from None
        self.sock.setblocking(False)
        #: whether arrivals carry the kernel's receive time (else the time they are read)
        self.kernel_stamps = False
        if SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass
        if SO_RXQ_OVFL is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            except OSError:
                pass
        self._anc = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size)
        self.default_to = None
        if peer is not None:
            info = socket.getaddrinfo(peer[0], peer[1], family, socket.SOCK_DGRAM)
            self.default_to = info[0][4]
        self._buf = bytearray(P.MAX_DATAGRAM * 4)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()[:2]

    @property
    def url(self) -> str:
        """The bound address, ``udp://HOST:PORT``."""
        host, port = self.address
        return f"udp://[{host}]:{port}" if ":" in host else f"udp://{host}:{port}"

    def _send_bytes(self, data: bytes, to: Any = None) -> None:
        self.sock.sendto(data, to if to is not None else (self.peer or self.default_to))  # type: ignore[arg-type]

    def _recv_bytes(self) -> tuple[bytes, Any] | None:
        for _ in range(8):
            try:
                n, anc, _flags, addr = self.sock.recvmsg_into([self._buf], self._anc)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                # ICMP port unreachable of an earlier send: the peer is not (yet) there
                continue
            self.last_stamp = None
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS \
                        and len(data) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(data)
                    # the kernel's wall-clock stamp moved onto this node's monotonic clock
                    self.last_stamp = self.clock() - (time.time() - (sec + nsec * 1e-9))
                elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL \
                        and len(data) >= _U32.size:
                    self.counts["kernel_dropped"] = _U32.unpack_from(data)[0]
            return bytes(self._buf[:n]), addr
        return None

    def _wait_readable(self, timeout_s: float) -> bool:
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        return bool(r)

    def _close(self) -> None:
        self.sock.close()
