"""The emulated network: delay profiles over time and the two delay lines.

Profiles are evaluated once for the whole run at each packet's send time, so a run is
deterministic and the per-cycle cost is a table look-up. Jitter and loss are seeded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil._cycle import DelayLine
from hil.config import DelayProfileConfig, LinkConfig, read_trace

FORWARD_WIDTH = 2  # u [N], sequence number
BACKWARD_WIDTH = 4  # x [m], v [m/s], f_ext_est [N], echo sequence number


def profile_values(prof: DelayProfileConfig, t: np.ndarray, part: str = "rtt",
                   table: dict | None = None) -> np.ndarray:
    """Delay [s] of ``prof`` at send times ``t`` [s].

    ``part`` selects what a trace file gives: ``rtt`` (round trip), ``forward`` or ``backward``;
    ``table`` is the trace already read (otherwise the file is read).
    """
    t = np.asarray(t, dtype=float)
    if prof.kind == "constant":
        return np.full_like(t, prof.delay_s)
    if prof.kind == "step":
        return np.where(t >= prof.step_time_s, prof.after_s, prof.delay_s)
    if prof.kind == "sine":
        return prof.offset_s + prof.amplitude_s * np.sin(2.0 * math.pi * prof.frequency_hz * t
                                                          + prof.phase_rad)
    if table is None:
        table = read_trace(prof.file)
    if part == "rtt":
        col = table["forward"] + table["backward"] if "forward" in table else table["rtt"]
    elif "forward" in table:
        col = table[part]
    else:
        col = table["rtt"] / 2.0
    return np.interp(t, table["t"], col)


@dataclass
class Link:
    """Both directions of the network and the base delays [s] per cycle's send time."""

    forward: DelayLine
    backward: DelayLine
    forward_delay: np.ndarray
    backward_delay: np.ndarray

    def stats(self) -> dict:
        out = {}
        for name, line in (("forward", self.forward), ("backward", self.backward)):
            out[name] = {"sent": line.sent, "lost": line.lost, "dropped_reordered": line.dropped,
                         "delivered": line.delivered, "overflow": line.overflow}
        return out


def one_way_delays(cfg: LinkConfig, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward base delays [s] at send times ``t``."""
    if cfg.round_trip is not None:
        rt = cfg.round_trip
        if rt.kind == "trace":
            table = read_trace(rt.file)
            return (profile_values(rt, t, "forward", table),
                    profile_values(rt, t, "backward", table))
        half = profile_values(rt, t) / 2.0
        return half, half.copy()
    if cfg.forward is not None:
        return profile_values(cfg.forward, t, "forward"), profile_values(cfg.backward, t, "backward")
    z = np.zeros_like(np.asarray(t, dtype=float))
    return z, z.copy()


def build_link(cfg: LinkConfig, sample_time_s: float, cycles: int, seed: int) -> Link:
    t = np.arange(cycles) * sample_time_s
    fwd, bwd = one_way_delays(cfg, t)
    capacity = int(math.ceil((cfg.max_delay_s + 6.0 * cfg.jitter_s) / sample_time_s)) + 8
    forward = DelayLine(capacity, FORWARD_WIDTH, cfg.jitter_s, cfg.loss_probability, seed * 2 + 1)
    backward = DelayLine(capacity, BACKWARD_WIDTH, cfg.jitter_s, cfg.loss_probability, seed * 2 + 2)
    return Link(forward, backward, np.ascontiguousarray(fwd), np.ascontiguousarray(bwd))
