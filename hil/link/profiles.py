"""Delay profiles: the one-way delays [s] of a link config at packet send times [s].

Trace files are read once (into the ``tables`` a caller keeps).
"""
from __future__ import annotations

import math

import numpy as np

from hil.config import DelayProfileConfig, LinkConfig, read_trace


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


def _table(prof: DelayProfileConfig, tables: dict | None) -> dict | None:
    """The trace of a trace profile, read once into ``tables`` (None for other kinds)."""
    if prof.kind != "trace":
        return None
    if tables is None:
        return read_trace(prof.file)
    if prof.file not in tables:
        tables[prof.file] = read_trace(prof.file)
    return tables[prof.file]


def one_way_delays(cfg: LinkConfig, t: np.ndarray,
                   tables: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward base delays [s] at send times ``t``; ``tables`` caches the trace
    files read (path -> table)."""
    if cfg.round_trip is not None:
        rt = cfg.round_trip
        if rt.kind == "trace":
            table = _table(rt, tables)
            return (profile_values(rt, t, "forward", table),
                    profile_values(rt, t, "backward", table))
        half = profile_values(rt, t) / 2.0
        return half, half.copy()
    if cfg.forward is not None:
        assert cfg.backward is not None  # the config check requires both directions
        return (profile_values(cfg.forward, t, "forward", _table(cfg.forward, tables)),
                profile_values(cfg.backward, t, "backward", _table(cfg.backward, tables)))
    z = np.zeros_like(np.asarray(t, dtype=float))
    return z, z.copy()
