"""One sweep point: a resolved config in, one results-table row out.

:func:`run_point` is the only place a sweep runs a session (direct backend, lockstep), so a
faster way to run one (a compiled lockstep path) changes this function and nothing else.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle
import socket
import time
import traceback
from pathlib import Path
from typing import Any

from hil.config import RunConfig

#: run.json sections flattened into the table (``metrics.tracking_rms_m``, ``link.forward.sent``)
SECTIONS = ("metrics", "estimator", "reaction_force", "timing", "link", "safe_start")
#: run.json top-level values copied as they are
SCALARS = ("fallback_to_cdob",)
#: config sections that do not change what a lockstep session computes (left out of the key)
UNHASHED = ("name", "description", "recording", "realtime")
#: columns that differ between two runs of the same point (wall-clock figures, where it ran)
NONDETERMINISTIC = ("point_wall_s", "worker", "metrics.wall_s", "metrics.realtime_factor",
                    "metrics.speed_x_realtime")
#: the row columns run_point always fills, before the flattened metrics
ROW_BASE = ("outcome", "stop_reason", "error", "point_wall_s", "worker")


def config_dict(cfg: Any) -> dict:
    """The resolved config as a mapping: a RunConfig's own; a bilateral scenario's with the
    run configurations of its two axes under ``master`` and ``slave``."""
    from hil.bilateral import LoadedBilateral

    if isinstance(cfg, LoadedBilateral):
        d = dataclasses.asdict(cfg.cfg)
        d["master"] = {k: v for k, v in cfg.master.to_dict().items() if k not in UNHASHED}
        d["slave"] = {k: v for k, v in cfg.slave.to_dict().items() if k not in UNHASHED}
        return d
    return cfg.to_dict()


def config_key(cfg: Any) -> str:
    """16 hex digits of SHA-256 over the resolved config (canonical JSON, sorted keys),
    without the sections in :data:`UNHASHED`: equal keys, equal sessions."""
    d = {k: v for k, v in config_dict(cfg).items() if k not in UNHASHED}
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def flatten(summary: dict) -> dict:
    """The run.json figures the table keeps, as ``section.key[.sub]`` -> scalar."""
    out: dict = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}", v)
        elif value is None or isinstance(value, (bool, int, float, str)):
            out[prefix] = value
        else:
            out[prefix] = json.dumps(value, default=str)

    for section in SECTIONS:
        walk(section, summary.get(section) or {})
    for key in SCALARS:
        if key in summary:
            out[key] = summary[key]
    return out


def _session(cfg: Any, out_dir: str | Path | None) -> Any:
    """Run the session of a RunConfig or of a bilateral scenario (both direct, lockstep)."""
    from hil.bilateral import LoadedBilateral

    if isinstance(cfg, LoadedBilateral):
        from hil.bilateral_session import run_bilateral

        kinds = (cfg.master.drive.kind, cfg.slave.drive.kind)
        if kinds != ("direct", "direct") or cfg.cfg.clock != "lockstep":
            raise ValueError("a sweep point runs on the direct backend in lockstep, got "
                             f"drives {kinds[0]}/{kinds[1]}, clock={cfg.cfg.clock}")
        return run_bilateral(cfg, out_dir)
    from hil.session import Session

    if cfg.drive.kind != "direct" or cfg.clock != "lockstep":
        raise ValueError("a sweep point runs on the direct backend in lockstep, got "
                         f"drive.kind={cfg.drive.kind}, clock={cfg.clock}")
    return Session(cfg, out_dir=out_dir).run()


def run_point(cfg: RunConfig, out_dir: str | Path | None = None) -> dict:
    """Run one lockstep session of ``cfg`` (a RunConfig, or a bilateral scenario's
    :class:`hil.bilateral.LoadedBilateral`) on the direct backend; the table row (outcome,
    stop_reason, error, point_wall_s [s], worker, and the flattened run.json metrics).

    Never raises for a failing session: an exception is the row's ``error`` (outcome
    ``error``). ``out_dir`` keeps the session's recording there.
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = {"outcome": "error", "stop_reason": None, "error": None, "point_wall_s": None,
           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    try:
        if out_dir is not None:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
        result = _session(cfg, out_dir)
        row["outcome"] = result.outcome
        row["stop_reason"] = result.stop_reason or None
        if result.outcome == "error":
            row["error"] = result.stop_reason
        row.update(flatten(result.summary))
        del result  # the session's buffers are freed here, inside the point's time
    except Exception as exc:  # noqa: BLE001 - recorded in the row; the sweep goes on
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        row["error"] = f"{type(exc).__name__}: {exc}{where}"
    row["point_wall_s"] = time.perf_counter() - t0
    return row


def _decode(blob: bytes):
    """The pickled RunConfig, or the error row when it cannot be read."""
    try:
        return pickle.loads(blob), None
    except Exception as exc:  # noqa: BLE001
        return None, {"outcome": "error", "stop_reason": None, "point_wall_s": 0.0,
                      "error": f"cannot read the point's config: {exc}",
                      "worker": f"{socket.gethostname()}:{os.getpid()}"}


def run_task(task: tuple) -> tuple:
    """Engine entry: ``(index, key, pickled RunConfig, out_dir or None)`` ->
    ``(index, key, row)``."""
    index, key, blob, out_dir = task
    cfg, failed = _decode(blob)
    return index, key, failed or run_point(cfg, out_dir)


def _run_tasks(tasks: list) -> list:
    # decode a chunk's configs together, before any session runs: one after another they
    # decode in a fraction of the time each takes after a session has cooled the caches
    decoded = [_decode(t[2]) for t in tasks]
    return [(t[0], t[1], failed or run_point(cfg, t[3]))
            for t, (cfg, failed) in zip(tasks, decoded)]


run_task.batch = _run_tasks  # type: ignore[attr-defined]  # the engines look for it
