"""``hil export``: a recording made before, written again in another format (csv, parquet,
mcap) beside it or into another directory.

The recording is read as ``hil plot`` reads it (:func:`hil.recorder.read_recording`: every
row, damaged lines left out with a warning) and written by the session's own writers, so an
exported file is the file the session would have written in that format: the single-axis or
bilateral columns (from run.json's ``kind`` or the header), run.json's outcome and metrics in
an MCAP's stop event and metadata. CSV holds 9 significant digits: parquet or MCAP made from a
CSV recording hold the CSV's values; parquet made from parquet is exact.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from hil.outputs.channels import Layout, bilateral_layout, single_axis_layout
from hil.recorder import (
    DIAGNOSTICS,
    FORMATS,
    RUN_JSON,
    SAMPLES_FILE,
    RecordingError,
    make_sink,
    read_recording,
    sanitize,
)

#: rows written per block
BLOCK = 1 << 16


class ExportError(ValueError):
    """An export that cannot be done; the message names the file and why."""


def _layout(meta: dict, columns: set[str]) -> Layout:
    bil = bilateral_layout()
    if meta.get("kind") == "bilateral" or (columns and columns <= set(bil.columns)
                                           and "x_m" in columns):
        return bil
    return single_axis_layout()


def export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None,
           force: bool = False) -> tuple[Path, list[str]]:
    """Write the recording in ``run_dir`` as ``fmt`` into ``out_dir`` (default ``run_dir``);
    returns (the samples file written, warnings). Refuses a target that exists (unless
    ``force``) or that is the recording's own file."""
    if fmt not in FORMATS:
        raise ExportError(f"--to {fmt}: must be one of {', '.join(FORMATS)}")
    src = Path(run_dir)
    if not src.is_dir():
        raise ExportError(f"{src}: not a directory")
    out = Path(out_dir) if out_dir is not None else src
    target = out / SAMPLES_FILE[fmt]
    from hil.bilateral import COLUMNS as BIL
    from hil.recorder import ALL_COLUMNS

    known = tuple(dict.fromkeys(ALL_COLUMNS + BIL))
    rec = read_recording(src, known=known)
    source = source_file(src)
    if source is not None and target.resolve() == source.resolve():
        raise ExportError(f"{target}: is the recording itself (already {fmt})")
    if target.exists() and not force:
        raise ExportError(f"{target}: exists; add --force to replace it")
    layout = _layout(rec.meta, set(rec.columns))
    n = rec.rows if rec.bucket == 1 else len(rec.columns.get("t", ()))
    table = np.full((n, len(layout.columns)), np.nan)
    for j, c in enumerate(layout.columns):
        if c in rec.columns:
            v = rec.columns[c]
            table[:len(v), j] = v[:n]
    out.mkdir(parents=True, exist_ok=True)
    header = dict(rec.meta)
    write_table(out, fmt, table, layout, header)
    if out.resolve() != src.resolve() and (src / RUN_JSON).is_file() and (
            force or not (out / RUN_JSON).exists()):
        shutil.copyfile(src / RUN_JSON, out / RUN_JSON)
    warnings = list(rec.warnings)
    if rec.truncated:
        warnings.append(f"{src}: a truncated recording (run.json missing or still running, or "
                        f"the samples cut short): exported as far as it goes")
    return target, warnings


def source_file(src: Path) -> Path | None:
    """The samples file read_recording reads (the first of parquet, csv, mcap)."""
    for fmt in ("parquet", "csv", "mcap"):
        if (src / SAMPLES_FILE[fmt]).is_file():
            return src / SAMPLES_FILE[fmt]
    return None


def write_table(out: Path, fmt: str, table: np.ndarray, layout: Layout, header: dict) -> None:
    """``table`` (rows x ``layout.columns``) as the samples file of ``fmt`` in ``out``, by the
    session's own writers; ``header`` (run.json) goes into an MCAP's stop event."""
    if fmt == "csv" and layout.kind == "bilateral":
        from hil.bilateral_session import write_samples

        write_samples(out / SAMPLES_FILE["csv"], table)
        return
    if fmt == "csv":
        (out / DIAGNOSTICS).unlink(missing_ok=True)
    sink = make_sink(out, fmt, header, layout=layout)
    try:
        for r0 in range(0, table.shape[0], BLOCK):
            sink.write(table, r0, min(table.shape[0], r0 + BLOCK))
    finally:
        sink.close(sanitize(header) if header else None)


__all__ = ["ExportError", "RecordingError", "export"]
