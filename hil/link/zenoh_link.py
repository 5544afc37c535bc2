"""zenoh transport: the link's datagrams carried as zenoh samples (``eclipse-zenoh``, an
optional extra: ``pip install 'smith-hil[zenoh]'``).

Both nodes are zenoh *peers* that know each other only by the robot's endpoint: the robot node
listens on it, the master connects to it and listens nowhere; scouting (multicast and gossip)
is off, so nothing is announced or discovered. Addresses are written
``zenoh+tcp://HOST:PORT[/PREFIX]`` (or ``zenoh+udp://``): the zenoh endpoint ``tcp/HOST:PORT``
and the key prefix (default ``smith-hil``).

Key expressions: every master publishes on ``PREFIX/to-robot`` with its own reply key
``PREFIX/to-master/<32 hex>`` as the sample's attachment; the robot node answers each master
on its reply key, so a refused second master is told why and the attached one hears nothing of
it. The datagrams are :mod:`hil.link.protocol`'s, signed and checked by
:class:`hil.link.transport.Transport` exactly as over UDP; zenoh only moves bytes.

Samples are taken in zenoh's threads into a bounded queue (the oldest dropped when it is full,
counted as ``kernel_dropped``) and stamped on arrival with this node's clock
(:func:`time.perf_counter`). Publishers are declared ``express`` (no batching) with congestion
control ``drop`` (the cycle never waits for the network: a newer packet follows).
"""
from __future__ import annotations

import re
import socket
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from hil.link import protocol as P
from hil.link.transport import Transport
from hil.link.udp import AddressError, host_port, is_loopback

SCHEMES = {"zenoh+tcp": "tcp", "zenoh+udp": "udp"}
DEFAULT_PREFIX = "smith-hil"
#: samples waiting for the node at most (older ones are dropped: newest-only delivery)
QUEUE = 256
_KEY_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")
_INSTALL = "link.transport zenoh needs eclipse-zenoh: pip install 'smith-hil[zenoh]'"


@dataclass(frozen=True)
class ZenohAddress:
    """A parsed ``zenoh+PROTO://HOST:PORT[/PREFIX]``."""

    proto: str  # zenoh's link protocol: tcp | udp
    host: str
    port: int
    prefix: str

    @property
    def endpoint(self) -> str:
        """The zenoh endpoint, ``tcp/HOST:PORT`` (IPv6 in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.proto}/{host}:{self.port}"

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"zenoh+{self.proto}://{host}:{self.port}/{self.prefix}"

    def with_port(self, port: int) -> ZenohAddress:
        return ZenohAddress(self.proto, self.host, port, self.prefix)


def is_zenoh_address(text: str) -> bool:
    return urlsplit(text).scheme in SCHEMES


def parse_zenoh_address(text: str) -> ZenohAddress:
    """``zenoh+tcp://HOST:PORT[/PREFIX]`` -> :class:`ZenohAddress`; one-line errors."""
    u = urlsplit(text)
    if u.scheme not in SCHEMES or not u.hostname:
        raise AddressError(f"link address {text!r}: expected zenoh+tcp://HOST:PORT[/PREFIX] "
                           f"(or zenoh+udp://)")
    host, port = host_port(u, text, "zenoh+tcp://HOST:PORT")
    prefix = u.path.strip("/") or DEFAULT_PREFIX
    if u.query or u.fragment or not all(_KEY_CHUNK.fullmatch(c) for c in prefix.split("/")):
        raise AddressError(f"link address {text!r}: the key prefix {prefix!r} must be "
                           f"chunks of letters, digits, '_', '-' and '.' joined by '/'")
    return ZenohAddress(SCHEMES[u.scheme], host, port, prefix)


def check_zenoh_address(text: str, psk: bytes, role: str) -> ZenohAddress:
    """The parsed address; a non-loopback one is refused without a key."""
    a = parse_zenoh_address(text)
    if not psk and not is_loopback(a.host):
        raise AddressError(
            f"{role} {text}: not a loopback address, and no pre-shared key (key_file) is "
            f"given; a robot node that accepts force commands from the network needs one")
    return a


def _free_port(a: ZenohAddress) -> int:
    """A port the kernel calls free on ``a.host`` (for port 0: zenoh does not say which port
    it bound)."""
    family = socket.AF_INET6 if ":" in a.host else socket.AF_INET
    kind = socket.SOCK_STREAM if a.proto == "tcp" else socket.SOCK_DGRAM
    with socket.socket(family, kind) as s:
        s.bind((a.host, 0))
        return int(s.getsockname()[1])


def _zenoh():
    try:
        import zenoh
    except ImportError:
        raise AddressError(_INSTALL) from None
    return zenoh


def _config(zenoh: Any, listen: list[str], connect: list[str]) -> Any:
    import json

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


class ZenohTransport(Transport):
    """One end of a zenoh link: ``role`` "robot" listens on ``address``, "master" connects
    to it (see the module's docstring)."""

    kind = "zenoh"

    def __init__(self, address: ZenohAddress, psk: bytes = b"", role: str = "robot") -> None:
        super().__init__(psk)
        zenoh = _zenoh()
        zenoh.init_log_from_env_or("error")
        if role == "robot" and address.port == 0:
            address = address.with_port(_free_port(address))
        self.address_ = address
        self.role = role
        self.robot_key = f"{address.prefix}/to-robot"
        self._reply_re = re.compile(re.escape(f"{address.prefix}/to-master/") + r"[0-9a-f]{32}")
        self.reply_key = f"{address.prefix}/to-master/{P.new_nonce().hex()}"
        self._queue: deque[tuple[bytes, str, float]] = deque()
        self._ready = threading.Event()
        self._lock = threading.Lock()
        self._zenoh = zenoh
        try:
            if role == "robot":
                conf = _config(zenoh, [address.endpoint], [])
            else:
                conf = _config(zenoh, [], [address.endpoint])
            self.z = zenoh.open(conf)
        except zenoh.ZError as exc:  # an endpoint it cannot use (in use, unknown host)
            why = re.sub(r" at /\S+", "", str(exc))  # the Rust source paths zenoh appends
            raise AddressError(f"cannot {'listen on' if role == 'robot' else 'connect to'} "
                               f"{address.url}: {why}") from None
        listen_key = self.robot_key if role == "robot" else self.reply_key
        self._sub = self.z.declare_subscriber(listen_key, self._on_sample)
        self._pubs: dict[str, Any] = {}
        #: the key a send with no ``to`` goes to before a session is set (the master's HELLO)
        self.default_to = self.robot_key if role == "master" else None

    @property
    def address(self) -> tuple[str, int]:
        return self.address_.host, self.address_.port

    @property
    def url(self) -> str:
        return self.address_.url

    # -- zenoh's threads ----------------------------------------------------------------
    def _on_sample(self, sample: Any) -> None:
        now = self.clock()
        data = sample.payload.to_bytes()
        if len(data) > P.MAX_DATAGRAM:
            data = data[:P.MAX_DATAGRAM + 1]  # counted as oversized, not copied around
        if self.role == "robot":
            att = sample.attachment
            source = att.to_bytes()[:80].decode("ascii", "replace") if att is not None else ""
        else:
            source = self.robot_key
        with self._lock:
            if len(self._queue) >= QUEUE:
                self._queue.popleft()
                self.counts["kernel_dropped"] += 1
            self._queue.append((data, source, now))
        self._ready.set()

    # -- hooks --------------------------------------------------------------------------
    def _publisher(self, key: str) -> Any:
        pub = self._pubs.get(key)
        if pub is None:
            if len(self._pubs) >= 4:  # a robot that has answered many HELLOs keeps a few:
                # the oldest goes, never the attached master's
                oldest = next(k for k in self._pubs if k != self.peer)
                self._pubs.pop(oldest).undeclare()
            zenoh = self._zenoh
            pub = self.z.declare_publisher(key, express=True,
                                           congestion_control=zenoh.CongestionControl.DROP)
            self._pubs[key] = pub
        return pub

    def _send_bytes(self, data: bytes, to: Any = None) -> None:
        key = to if to is not None else (self.peer or self.default_to)
        if not key:
            raise OSError("no destination")
        try:
            if self.role == "master":
                self._publisher(key).put(data, attachment=self.reply_key.encode())
            else:
                self._publisher(key).put(data)
        except Exception as exc:  # noqa: BLE001 (a zenoh send error is a failed send)
            raise OSError(str(exc)) from None

    def _recv_bytes(self) -> tuple[bytes, Any] | None:
        while True:
            with self._lock:
                if not self._queue:
                    self._ready.clear()
                    return None
                data, source, stamp = self._queue.popleft()
            if self.role == "robot" and not self._reply_re.fullmatch(source):
                # no reply key a master could be answered on: nothing to check it against
                self.counts["received"] += 1
                self.counts["foreign"] += 1
                continue
            self.last_stamp = stamp
            return data, source

    def _wait_readable(self, timeout_s: float) -> bool:
        if self._queue:
            return True
        return self._ready.wait(max(0.0, timeout_s))

    def _close(self) -> None:
        try:
            self._sub.undeclare()
            for pub in self._pubs.values():
                pub.undeclare()
        finally:
            self._pubs.clear()
            self.z.close()

