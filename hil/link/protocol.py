"""The link protocol between a master node and a robot node (docs/link-protocol.md).

A datagram is a fixed header, a payload whose layout the datagram's type fixes, and an
HMAC-SHA256 tag over both. Every size is bounded (:data:`MAX_DATAGRAM`). Times are on the
sender's own clock [s]; no field compares two clocks. This module only packs, unpacks,
signs and checks: it owns no socket and no state but the replay window.
"""
from __future__ import annotations

import enum
import hashlib
import hmac
import json
import math
import os
import struct
from dataclasses import dataclass

MAGIC = b"SL"
VERSION = 2
#: magic, version, type, session id, sequence, send time [s], echo sequence, echo held [s]
HEADER = struct.Struct("<2sBBQQdqd")
TAG_SIZE = 32
#: the largest datagram either node sends or accepts [bytes]
MAX_DATAGRAM = 512
#: the longest reason text a REFUSE or BYE carries [bytes of UTF-8]
MAX_REASON = 200
NONCE_SIZE = 16
#: sequences older than the newest by this many or more are too old to judge (late)
REPLAY_WINDOW = 64


class Kind(enum.IntEnum):
    """Datagram types."""

    HELLO = 1  # master -> robot: the session's terms and the master's nonce
    WELCOME = 2  # robot -> master: the robot's nonce; the session id in the header
    REFUSE = 3  # robot -> master: why not, one line
    COMMAND = 4  # master -> robot, every cycle
    FEEDBACK = 5  # robot -> master, every cycle
    BYE = 6  # either way: the session ends, and why
    BCOMMAND = 7  # master -> robot, every cycle: a bilateral architecture's forward packet
    BFEEDBACK = 8  # robot -> master, every cycle: its backward packet


class Architecture(enum.IntEnum):
    """What the data datagrams carry: POSITION the single axis's COMMAND and FEEDBACK; the
    bilateral architectures (:mod:`hil.bilateral`) BCOMMAND and BFEEDBACK, the slave's side
    of the architecture running on the robot node."""

    POSITION = 1  # single axis: the master's force command, the robot's measurements
    FOUR_CHANNEL = 2  # bilateral: the slave's law and passivity port on the robot node
    POSITION_FORCE = 3
    FORCE = 4


#: the bilateral architectures by their config names
BILATERAL_ARCHITECTURES = {"four_channel": Architecture.FOUR_CHANNEL,
                           "position_force": Architecture.POSITION_FORCE,
                           "force": Architecture.FORCE}


#: command flags
CMD_ARMING = 1  # hold force (the robot's own), the command's force is not applied

#: feedback status bits
FB_ENABLED = 1  # the drive is enabled
FB_FRESH = 2  # this cycle's sample was fresh
FB_ARMING = 4  # the robot applied its hold force (arming)

#: the digest of the terms both nodes' laws must share (bilateral: :func:`terms_digest`)
TERMS_SIZE = 16
#: HELLO: architecture, sample time [s], master nonce, jitter [s], loss probability, seed,
#: max one-way delay [s] of the forward impairment, watchdog [cycles], cycles of the run,
#: terms digest (zeros for POSITION)
HELLO = struct.Struct(f"<Bd{NONCE_SIZE}sddQdIQ{TERMS_SIZE}s")
NO_TERMS = bytes(TERMS_SIZE)
#: WELCOME: robot nonce, the robot's watchdog [cycles]
WELCOME = struct.Struct(f"<{NONCE_SIZE}sI")
#: COMMAND (POSITION): force u [N], emulated forward delay for this packet [s], flags
COMMAND = struct.Struct("<ddI")
#: FEEDBACK (POSITION): x [m], v [m/s], f_ext_est [N], f_applied [N], f_dis [N],
#: f_ext true [N] (a simulated plant's; nan otherwise), emulated forward delay the echoed
#: command had [s], status bits
FEEDBACK = struct.Struct("<7dI")
#: values of the bilateral packets (hil.bilateral FWD_WIDTH, BWD_WIDTH)
BILATERAL_FWD = 11
BILATERAL_BWD = 11
#: BCOMMAND: the forward packet, emulated forward delay for this packet [s], flags
BCOMMAND = struct.Struct(f"<{BILATERAL_FWD + 1}dI")
#: BFEEDBACK: the backward packet, the slave's true environment force [N] (a simulated
#: plant's; nan otherwise), emulated forward delay the echoed command had [s], status bits
BFEEDBACK = struct.Struct(f"<{BILATERAL_BWD + 2}dI")

PAYLOADS = {Kind.HELLO: HELLO, Kind.WELCOME: WELCOME, Kind.COMMAND: COMMAND,
            Kind.FEEDBACK: FEEDBACK, Kind.BCOMMAND: BCOMMAND, Kind.BFEEDBACK: BFEEDBACK}
#: the data kinds of each architecture: (master -> robot, robot -> master)
DATA_KINDS = {Architecture.POSITION: (Kind.COMMAND, Kind.FEEDBACK)}
DATA_KINDS.update({a: (Kind.BCOMMAND, Kind.BFEEDBACK) for a in BILATERAL_ARCHITECTURES.values()})
#: kinds whose payload is a UTF-8 reason
TEXT_KINDS = (Kind.REFUSE, Kind.BYE)

HANDSHAKE_LABEL = b"smith-hil link handshake v1"
SESSION_LABEL = b"smith-hil link session v1"


class ProtocolError(ValueError):
    """A datagram that is not one of this protocol's (malformed, wrong version, bad tag)."""

    def __init__(self, what: str, counter: str) -> None:
        super().__init__(what)
        #: the transport counter it falls under: forged, oversized, version
        self.counter = counter


@dataclass(frozen=True)
class Datagram:
    """One datagram, unpacked. ``payload`` is a tuple of the kind's fields (a str for REFUSE
    and BYE)."""

    kind: Kind
    session: int
    seq: int
    send_time_s: float
    echo_seq: int
    echo_held_s: float
    payload: tuple | str


def handshake_key(psk: bytes) -> bytes:
    """The key HELLO, WELCOME and REFUSE are signed with (the pre-shared key's)."""
    return hmac.new(psk, HANDSHAKE_LABEL, hashlib.sha256).digest()


def session_key(psk: bytes, master_nonce: bytes, robot_nonce: bytes, session: int) -> bytes:
    """The key of one session: both nonces and the session id under the pre-shared key, so
    that a datagram of another session fails its tag."""
    return hmac.new(psk, SESSION_LABEL + master_nonce + robot_nonce + struct.pack("<Q", session),
                    hashlib.sha256).digest()


#: the shortest pre-shared key accepted [bytes]
MIN_KEY = 16


class KeyError_(ValueError):
    """A key file that cannot be used (one line, names the file)."""


def read_key_file(path: str) -> bytes:
    """The pre-shared key in ``path``: its bytes, trailing whitespace removed, at least
    :data:`MIN_KEY` of them (``head -c 32 /dev/urandom | base64 > link.key`` makes one)."""
    try:
        with open(path, "rb") as f:
            key = f.read(4096).rstrip()
    except OSError as exc:
        raise KeyError_(f"key file {path}: {exc.strerror or exc}") from None
    if len(key) < MIN_KEY:
        raise KeyError_(f"key file {path}: {len(key)} bytes, need at least {MIN_KEY}")
    return key


def terms_digest(terms: dict) -> bytes:
    """:data:`TERMS_SIZE` bytes that two nodes compare in the handshake: BLAKE2b of the
    terms as canonical JSON (sorted keys; floats as Python writes them)."""
    text = json.dumps(terms, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.blake2b(text.encode(), digest_size=TERMS_SIZE).digest()


def new_nonce() -> bytes:
    return os.urandom(NONCE_SIZE)


def new_session_id() -> int:
    """A random non-zero 64-bit session id (0 is HELLO's)."""
    return int.from_bytes(os.urandom(8), "little") or 1


def pack(key: bytes, kind: Kind, session: int, seq: int, send_time_s: float,
         echo_seq: int = -1, echo_held_s: float = 0.0, payload: tuple | str = ()) -> bytes:
    """One signed datagram."""
    head = HEADER.pack(MAGIC, VERSION, kind, session, seq, send_time_s, echo_seq, echo_held_s)
    if kind in TEXT_KINDS:
        body = str(payload).encode("utf-8", "replace")[:MAX_REASON]
    else:
        body = PAYLOADS[kind].pack(*payload)
    data = head + body
    return data + hmac.new(key, data, hashlib.sha256).digest()


def peek_kind(data: bytes) -> Kind | None:
    """The type of a datagram before its tag is checked (to pick the key), or None."""
    if len(data) < HEADER.size or data[:2] != MAGIC:
        return None
    try:
        return Kind(data[3])
    except ValueError:
        return None


def unpack(key: bytes, data: bytes) -> Datagram:
    """Check and unpack a datagram: size, magic, version, tag, then the payload's layout.
    Raises :class:`ProtocolError` naming what failed."""
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError(f"datagram of {len(data)} bytes > {MAX_DATAGRAM}", "oversized")
    if len(data) < HEADER.size + TAG_SIZE or data[:2] != MAGIC:
        raise ProtocolError("not a link datagram (size or magic)", "forged")
    body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
    if not hmac.compare_digest(hmac.new(key, body, hashlib.sha256).digest(), tag):
        raise ProtocolError("authentication tag does not match", "forged")
    magic, version, kind, session, seq, t, echo, held = HEADER.unpack_from(body)
    if version != VERSION:
        raise ProtocolError(f"protocol version {version}, this node speaks {VERSION}", "version")
    try:
        k = Kind(kind)
    except ValueError:
        raise ProtocolError(f"unknown datagram type {kind}", "forged") from None
    rest = body[HEADER.size:]
    payload: tuple | str
    if k in TEXT_KINDS:
        payload = rest.decode("utf-8", "replace")
    else:
        layout = PAYLOADS[k]
        if len(rest) != layout.size:
            raise ProtocolError(f"{k.name} payload of {len(rest)} bytes, expected {layout.size}",
                                "forged")
        payload = layout.unpack(rest)
    if not (math.isfinite(t) and math.isfinite(held)):
        raise ProtocolError("non-finite time stamp", "forged")
    return Datagram(k, session, seq, t, echo, held, payload)


class ReplayWindow:
    """Which sequence numbers of one sender were seen (the newest and a window of
    :data:`REPLAY_WINDOW` below it). :meth:`check` classifies a sequence number:
    ``"new"`` (newer than all seen: taken), ``"replayed"`` (seen before), ``"reordered"``
    (older than the newest, not seen, inside the window), ``"late"`` (older than the window).
    Only ``"new"`` is delivered (newest-only delivery)."""

    def __init__(self) -> None:
        self.newest = -1
        self.bits = 0  # bit i: newest - i was seen

    def check(self, seq: int) -> str:
        if seq > self.newest:
            shift = seq - self.newest
            self.bits = ((self.bits << shift) | 1) & ((1 << REPLAY_WINDOW) - 1) \
                if shift < REPLAY_WINDOW else 1
            self.newest = seq
            return "new"
        back = self.newest - seq
        if back >= REPLAY_WINDOW:
            return "late"
        if self.bits >> back & 1:
            return "replayed"
        self.bits |= 1 << back
        return "reordered"
