"""Recordings: ``samples.csv`` and ``diagnostics.csv`` written as the run goes, ``run.json``.

Rows are appended every flush interval, so a process killed with SIGKILL loses at most the rows
of one interval. ``run.json`` is written at the start with ``outcome: running`` and replaced
atomically at the end; a recording whose ``run.json`` still says ``running`` was truncated.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np

from hil._csvfmt import format_rows
from hil._cycle import ALL_COLUMNS, COLUMNS, EXTRA_COLUMNS

SAMPLES = "samples.csv"
DIAGNOSTICS = "diagnostics.csv"
RUN_JSON = "run.json"
KEEP = ("t", "x", "x_ref", "rtt_true", "rtt_est", "rtt_corr", "f_ext", "f_ext_est", "fwd_age",
        "lateness_s")
_INDEX = {name: i for i, name in enumerate(ALL_COLUMNS)}
_DIAG_COLS = [0] + [_INDEX[c] for c in EXTRA_COLUMNS]


def write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=2, default=_json_default, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)


def _json_default(obj):
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    return str(obj)


def sanitize(obj):
    """NaN/inf -> None, recursively, so run.json is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    return obj


class Recorder:
    """Streams record-buffer rows to CSV and keeps the columns the summary needs."""

    def __init__(self, out_dir: str | os.PathLike | None) -> None:
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.rows_written = 0
        self._kept: dict[str, list[np.ndarray]] = {name: [] for name in KEEP}
        self._samples = None
        self._diag = None
        self.last_flush_wall = time.monotonic()

    def open(self, header: dict) -> None:
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._samples = open(self.out_dir / SAMPLES, "wb")
        self._samples.write((",".join(COLUMNS) + "\n").encode())
        self._diag = open(self.out_dir / DIAGNOSTICS, "wb")
        self._diag.write((",".join(("t",) + EXTRA_COLUMNS) + "\n").encode())
        self._samples.flush()
        self._diag.flush()
        write_json_atomic(self.out_dir / RUN_JSON, sanitize(dict(header, outcome="running")))

    def append(self, rec: np.ndarray, start_k: int, stop_k: int) -> None:
        """Write cycles ``start_k:stop_k`` from the ring record buffer ``rec``."""
        rows = rec.shape[0]
        k = start_k
        while k < stop_k:
            r0 = k % rows
            r1 = min(rows, r0 + (stop_k - k))
            block = rec[r0:r1]
            for name in KEEP:
                self._kept[name].append(block[:, _INDEX[name]].copy())
            if self._samples is not None:
                self._samples.write(format_rows(rec, r0, r1, len(COLUMNS)))
                diag = np.ascontiguousarray(block[:, _DIAG_COLS])
                self._diag.write(format_rows(diag, 0, diag.shape[0], diag.shape[1]))
            k += r1 - r0
        self.rows_written = stop_k
        if self._samples is not None:
            self._samples.flush()
            self._diag.flush()
        self.last_flush_wall = time.monotonic()

    def columns(self) -> dict[str, np.ndarray]:
        return {name: (np.concatenate(v) if v else np.zeros(0)) for name, v in self._kept.items()}

    def close(self, summary: dict) -> None:
        for fh in (self._samples, self._diag):
            if fh is not None:
                fh.close()
        self._samples = self._diag = None
        if self.out_dir is not None:
            write_json_atomic(self.out_dir / RUN_JSON, sanitize(summary))


def read_samples(run_dir: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict, bool]:
    """Read a recording: (columns, run.json or {}, truncated?).

    A recording is truncated when run.json is missing or still says ``running``, or the last
    line of samples.csv is incomplete; what was written is returned all the same.
    """
    run_dir = Path(run_dir)
    meta: dict = {}
    truncated = False
    try:
        meta = json.loads((run_dir / RUN_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        truncated = True
    if meta.get("outcome") == "running":
        truncated = True
    text = (run_dir / SAMPLES).read_text(encoding="utf-8")
    lines = text.split("\n")
    header = lines[0].split(",")
    body = [ln for ln in lines[1:] if ln]
    if text and not text.endswith("\n"):
        truncated = True
        body = body[:-1]
    body = [ln for ln in body if ln.count(",") == len(header) - 1]
    data = np.full((len(body), len(header)), np.nan)
    for i, ln in enumerate(body):
        for j, field in enumerate(ln.split(",")):
            if field:
                data[i, j] = float(field)
    cols = {name: data[:, j] for j, name in enumerate(header)}
    diag_path = run_dir / DIAGNOSTICS
    if diag_path.exists():
        dlines = [ln for ln in diag_path.read_text(encoding="utf-8").split("\n")[1:] if ln]
        n = min(len(dlines), len(body))
        for j, name in enumerate(EXTRA_COLUMNS):
            cols[name] = np.full(len(body), np.nan)
        for i in range(n):
            parts = dlines[i].split(",")
            if len(parts) != len(EXTRA_COLUMNS) + 1:
                continue
            for j, name in enumerate(EXTRA_COLUMNS):
                if parts[j + 1]:
                    cols[name][i] = float(parts[j + 1])
    return cols, meta, truncated
