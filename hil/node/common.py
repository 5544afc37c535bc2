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


#: the split bilateral master's missed deadlines, by cycle (beside its run.json)
MISSED_FILE = "missed_deadlines.csv"

def bilateral_terms(loaded) -> bytes:
    """The terms digest of a bilateral scenario (``hil.bilateral.LoadedBilateral``): what the
    slave's half of the law on the robot node and the master's half must share (the
    controller section, the sample time, the environment's side, the slave's sensing and the
    seed its noise is drawn with); the HELLO carries it, the robot node refuses another."""
    from dataclasses import asdict

    from hil.link.protocol import terms_digest

    cfg = loaded.cfg
    return terms_digest({"bilateral": asdict(cfg.bilateral), "sample_time_s": cfg.sample_time_s,
                         "environment_side": cfg.environment.side,
                         "slave_sensing": asdict(cfg.slave_sensing), "seed": cfg.seed})


def split_loop(loaded, side: str, drive):
    """A :class:`hil.bilateral.BilateralLoop` for one node of a split bilateral loop:
    ``drive`` on the ``side`` axis (``"master"`` or ``"slave"``), None on the other; the
    delay estimator on the master only."""
    from hil.bilateral_session import build_loop

    drives = (drive, None) if side == "master" else (None, drive)
    loop, _ = build_loop(loaded, drives)
    if side == "slave":
        loop.estimator = None
    # each node holds one port: the passivity methods' energy balances are not recorded
    loop.energy = loop.energy[:1]
    return loop
