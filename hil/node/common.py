"""What the master and the robot node share: the terms of a session, the signal stop."""
from __future__ import annotations

import signal

#: sample times agree when they differ by less than this fraction
SAMPLE_TIME_TOLERANCE = 1e-9


class NodeInterrupted(Exception):
    """SIGINT or SIGTERM arrived at a node."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def terms_text(ts: float) -> str:
    """A node's terms, for a refusal: protocol version, architectures, sample time."""
    from hil.link.protocol import VERSION, Architecture

    archs = ", ".join(a.name.lower() for a in Architecture)
    return f"protocol {VERSION}, architecture {archs}, sample time {ts * 1e3:g} ms"
