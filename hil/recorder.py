"""Recordings: the samples written as the run goes (CSV or parquet), ``run.json``; reading back.

Rows are appended every flush interval. ``run.json`` is written at the start with
``outcome: running`` and replaced atomically at the end; a recording whose ``run.json`` still
says ``running`` was truncated.

Formats (``recording.format``):

- ``csv``: ``samples.csv`` (:data:`COLUMNS`) and ``diagnostics.csv`` (t and
  :data:`EXTRA_COLUMNS`), 9 significant digits, empty fields for NaN. A process killed with
  SIGKILL loses at most the rows of one flush interval.
- ``mcap``: one ``samples.mcap`` (:mod:`hil.outputs.mcap_file`): every column, exact, as JSON
  messages on the topics of :mod:`hil.outputs.channels`, for Foxglove and the other tools
  that open MCAP. A killed process loses the chunk being filled (a few thousand rows).
- ``parquet``: one ``samples.parquet`` with every column (:data:`ALL_COLUMNS`, float64, exact,
  byte-stream split + zstd, about 3x smaller than the CSV pair; each field's metadata holds
  its ``unit`` and ``description`` from :mod:`hil.columns`), written through
  ``pyarrow.parquet.ParquetWriter`` as the run goes, in row groups of
  :data:`PARQUET_ROW_GROUP` rows. Any stop the session handles (completion, safety stop,
  Ctrl-C, SIGTERM, an error) closes it. A process killed outright leaves the file without its
  footer, and parquet cannot be read without its footer (so row groups per flush would save
  nothing, while their metadata would grow the footer held in memory): reading it is then an
  error that says so. Record with ``csv`` where a run may be killed.

Memory does not grow with the run: rows pass through once, to the file and to the
``on_block`` observer (the session's online metrics). Only a recorder without a directory
keeps the :data:`KEEP` columns in memory (for :meth:`Recorder.columns`); with a directory
:meth:`Recorder.columns` reads them back from the file when asked.

Reading (:func:`read_recording`, :func:`read_samples`) streams the file in chunks (pyarrow's
CSV reader, parquet row groups), so a recording of many GB is never loaded whole: with
``max_rows`` it is decimated on the way in, each bucket of rows becoming two rows holding the
bucket's per-column minimum and maximum (peaks stay visible in a plot).
"""
from __future__ import annotations

import io
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil._csvfmt import format_into
from hil._cycle import ALL_COLUMNS, COLUMNS, EXTRA_COLUMNS
from hil.columns import parquet_metadata

SAMPLES = "samples.csv"
DIAGNOSTICS = "diagnostics.csv"
PARQUET = "samples.parquet"
MCAP = "samples.mcap"
RUN_JSON = "run.json"
FORMATS = ("csv", "parquet", "mcap")
#: the samples file of each format
SAMPLES_FILE = {"csv": SAMPLES, "parquet": PARQUET, "mcap": MCAP}
KEEP = ("t", "x", "x_ref", "rtt_true", "rtt_est", "rtt_corr", "f_ext", "f_ext_est", "fwd_age",
        "lateness_s")
_INDEX = {name: i for i, name in enumerate(ALL_COLUMNS)}
_DIAG_COLS = [0] + [_INDEX[c] for c in EXTRA_COLUMNS]
_SAMPLE_COLS = list(range(len(COLUMNS)))
PARQUET_ROW_GROUP = 1 << 16  # rows (12 MiB buffered)
_CHUNK_BYTES = 1 << 20  # CSV read block (memory: a few blocks in flight)
#: run.json keys a reader relies on, and their types
_META_TYPES: dict[str, type | tuple[type, ...]] = {
    "name": str, "outcome": str, "stop_reason": str, "sample_time_s": (int, float),
    "cycles": int, "columns": list, "config": dict}


class RecordingError(ValueError):
    """A recording that cannot be read; the message names the file and what is wrong."""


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


# -- writing -------------------------------------------------------------------------------
class _CsvSink:
    def __init__(self, out_dir: Path) -> None:
        self.samples = open(out_dir / SAMPLES, "wb")  # noqa: SIM115 (closed by close())
        self.samples.write((",".join(COLUMNS) + "\n").encode())
        self.diag = open(out_dir / DIAGNOSTICS, "wb")  # noqa: SIM115 (closed by close())
        self.diag.write((",".join(("t",) + EXTRA_COLUMNS) + "\n").encode())
        self.flush()
        # each file's block formatted into a buffer reused block after block, written once
        self._buf = bytearray()
        self._cols = np.array(_SAMPLE_COLS, dtype=np.intp)
        self._diag_cols = np.array(_DIAG_COLS, dtype=np.intp)

    def write(self, rec: np.ndarray, r0: int, r1: int) -> None:
        for fh, cols in ((self.samples, self._cols), (self.diag, self._diag_cols)):
            n = format_into(self._buf, rec, r0, r1, cols)
            with memoryview(self._buf) as view:
                fh.write(view[:n])

    def flush(self) -> None:
        self.samples.flush()
        self.diag.flush()

    def close(self, summary: dict | None = None) -> None:
        self.samples.close()
        self.diag.close()


class _ParquetSink:
    """samples.parquet: rows gathered into row groups of :data:`PARQUET_ROW_GROUP` rows (a row
    group per flush would make the footer, held in memory until the file is closed, grow by
    a few KiB per flush)."""

    def __init__(self, out_dir: Path, columns: Sequence[str] = ALL_COLUMNS) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.pa = pa
        # each field carries its unit and meaning (hil.columns, docs/recording.md)
        kind = "single-axis" if tuple(columns) == tuple(ALL_COLUMNS) else "bilateral"
        self.schema = pa.schema([pa.field(name, pa.float64(),
                                          metadata=parquet_metadata(name, kind))
                                 for name in columns])
        # byte-stream split + zstd: 3x smaller than the CSV files, and exact
        self.writer = pq.ParquetWriter(out_dir / PARQUET, self.schema, compression="zstd",
                                       use_dictionary=False, use_byte_stream_split=True)
        self.buf = np.empty((PARQUET_ROW_GROUP, len(columns)))
        self.n = 0

    def write(self, rec: np.ndarray, r0: int, r1: int) -> None:
        while r0 < r1:
            m = min(r1 - r0, PARQUET_ROW_GROUP - self.n)
            self.buf[self.n:self.n + m] = rec[r0:r0 + m]
            self.n += m
            r0 += m
            if self.n == PARQUET_ROW_GROUP:
                self._row_group()

    def _row_group(self) -> None:
        if not self.n:
            return
        rows = self.buf[:self.n]
        table = self.pa.Table.from_arrays([self.pa.array(rows[:, j]) for j in range(rows.shape[1])],
                                          schema=self.schema)
        self.writer.write_table(table, row_group_size=self.n)
        self.n = 0

    def flush(self) -> None:
        pass

    def close(self, summary: dict | None = None) -> None:
        self._row_group()
        self.writer.close()


def make_sink(out_dir: Path, fmt: str, header: dict, layout=None):
    """The writer of ``fmt`` into ``out_dir`` for rows of ``layout`` (a
    :class:`hil.outputs.channels.Layout`; default the single-axis one); ``header`` (run.json's
    start: name, sample time, reason codes) goes into an MCAP's start event."""
    if fmt == "csv":
        if layout is not None and layout.kind != "single_axis":
            raise ValueError(f"recording.format csv: this writer is the single-axis one, not "
                             f"{layout.kind}")
        return _CsvSink(out_dir)
    if fmt == "parquet":
        return _ParquetSink(out_dir, ALL_COLUMNS if layout is None else layout.columns)
    from hil.outputs.channels import single_axis_layout
    from hil.outputs.mcap_file import McapSink

    detail = {k: header[k] for k in ("sample_time_s", "est_reason_codes", "drive", "kind",
                                     "started_unix") if k in header}
    return McapSink(out_dir / MCAP, layout or single_axis_layout(), str(header.get("name", "")),
                    sanitize(detail))


class Recorder:
    """Streams record-buffer rows to the recording and to ``on_block(rows)``.

    ``fmt`` is ``csv``, ``parquet`` or ``mcap``; ``on_block`` gets each contiguous run of rows (columns
    :data:`ALL_COLUMNS`, a view valid during the call) in cycle order.
    """

    def __init__(self, out_dir: str | os.PathLike | None, fmt: str = "csv",
                 on_block=None) -> None:
        if fmt not in FORMATS:
            raise ValueError(f"recording.format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.fmt = fmt
        self.on_block = on_block
        self.rows_written = 0
        self._kept: dict[str, list[np.ndarray]] | None = (
            {name: [] for name in KEEP} if self.out_dir is None else None)
        self._sink: Any = None
        self.last_flush_wall = time.monotonic()

    @property
    def samples_path(self) -> Path | None:
        """The samples file of this recording (None without a directory)."""
        if self.out_dir is None:
            return None
        return self.out_dir / SAMPLES_FILE[self.fmt]

    def open(self, header: dict) -> None:
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._sink = make_sink(self.out_dir, self.fmt, header)
        write_json_atomic(self.out_dir / RUN_JSON, sanitize(dict(header, outcome="running")))

    def append(self, rec: np.ndarray, start_k: int, stop_k: int) -> None:
        """Write cycles ``start_k:stop_k`` from the ring record buffer ``rec``."""
        rows = rec.shape[0]
        k = start_k
        while k < stop_k:
            r0 = k % rows
            r1 = min(rows, r0 + (stop_k - k))
            block = rec[r0:r1]
            if self.on_block is not None:
                self.on_block(block)
            if self._kept is not None:
                for name in KEEP:
                    self._kept[name].append(block[:, _INDEX[name]].copy())
            if self._sink is not None:
                self._sink.write(rec, r0, r1)
            k += r1 - r0
        self.rows_written = stop_k
        if self._sink is not None:
            self._sink.flush()
        self.last_flush_wall = time.monotonic()

    def columns(self) -> Mapping[str, np.ndarray]:
        """The :data:`KEEP` columns of the rows recorded: from memory without a directory,
        read back from the recording (on first access) with one."""
        if self._kept is not None:
            return {name: (np.concatenate(v) if v else np.zeros(0))
                    for name, v in self._kept.items()}
        assert self.out_dir is not None  # without a directory the columns are kept in memory
        return _RecordedColumns(self.out_dir)

    def close(self, summary: dict) -> None:
        if self._sink is not None:
            self._sink.close(sanitize(summary))
        self._sink = None
        if self.out_dir is not None:
            write_json_atomic(self.out_dir / RUN_JSON, sanitize(summary))


class _RecordedColumns(Mapping):
    """The :data:`KEEP` columns of a recording, read from disk when first asked for."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self._cols: dict | None = None

    def _load(self) -> dict:
        if self._cols is None:
            cols = read_recording(self.run_dir, columns=KEEP).columns
            self._cols = {name: cols[name] for name in KEEP if name in cols}
        return self._cols

    def __getitem__(self, name):
        return self._load()[name]

    def __iter__(self):
        return iter(self._load())

    def __len__(self) -> int:
        return len(self._load())


# -- reading -------------------------------------------------------------------------------
@dataclass
class Recording:
    """A recording read back: columns (SI), run.json (or {}), whether it was truncated,
    warnings about what could not be read, rows in the file, and the decimation bucket
    (1: every row; b > 1: each b rows became a min and a max row)."""

    columns: dict[str, np.ndarray]
    meta: dict
    truncated: bool
    warnings: list[str] = field(default_factory=list)
    rows: int = 0
    bucket: int = 1


def read_samples(run_dir: str | os.PathLike, columns=None,
                 max_rows: int | None = None) -> tuple[dict[str, np.ndarray], dict, bool]:
    """Read a recording: (columns, run.json or {}, truncated?); see :func:`read_recording`.

    A recording is truncated when run.json is missing or still says ``running``, or the last
    line of samples.csv is incomplete; what was written is returned all the same.
    """
    r = read_recording(run_dir, columns=columns, max_rows=max_rows)
    return r.columns, r.meta, r.truncated


def read_recording(run_dir: str | os.PathLike, columns=None,
                   max_rows: int | None = None, known: Sequence[str] = ALL_COLUMNS) -> Recording:
    """Read ``samples.parquet``, ``samples.csv`` (+ ``diagnostics.csv``) or ``samples.mcap``
    (the first of them found) and ``run.json``.

    ``columns``: names to read (default all); ``max_rows``: decimate to at most about that
    many rows (min/max buckets); ``known``: the columns a header may hold (a bilateral
    recording's are ``hil.bilateral.COLUMNS``). Raises :class:`RecordingError` (naming the file) when no
    samples can be read; rows that cannot be read in a file that otherwise can are left out
    with a warning.
    """
    run_dir = Path(run_dir)
    meta, truncated, warnings = _read_meta(run_dir / RUN_JSON)
    want = None if columns is None else set(columns)
    if (run_dir / PARQUET).is_file():
        cols, rows, bucket, cut = _read_parquet(run_dir / PARQUET, want, max_rows, warnings)
    elif (run_dir / SAMPLES).is_file():
        cols, rows, bucket, cut = _read_csv(run_dir / SAMPLES, want, max_rows, warnings,
                                            required=True, known=known)
        diag_path = run_dir / DIAGNOSTICS
        diag_want = None if want is None else want & set(EXTRA_COLUMNS)
        if diag_path.is_file() and (diag_want is None or diag_want):
            try:
                dcols, drows, _, _ = _read_csv(diag_path, diag_want, max_rows, warnings,
                                               required=False, bucket=bucket)
            except RecordingError as exc:
                warnings.append(f"{exc} (diagnostics left out)")
                dcols = {}
            n = max((v.size for v in cols.values()), default=0)
            for name in EXTRA_COLUMNS:
                if name in dcols and (want is None or name in want):
                    out = np.full(n, np.nan)
                    m = min(n, dcols[name].size)
                    out[:m] = dcols[name][:m]
                    cols[name] = out
    elif (run_dir / MCAP).is_file():
        cols, rows, bucket, cut = _read_mcap(run_dir / MCAP, want, max_rows, warnings)
    else:
        raise RecordingError(f"{run_dir}: no {SAMPLES}, {PARQUET} or {MCAP} (not a recording "
                             f"directory)")
    if meta.get("outcome") == "running" or cut:
        truncated = True
    return Recording(cols, meta, truncated, warnings, rows, bucket)


def _read_meta(path: Path) -> tuple[dict, bool, list[str]]:
    """run.json checked for the keys a reader uses: (meta, truncated?, warnings)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}, True, []
    except (OSError, UnicodeDecodeError) as exc:
        return {}, True, [f"{path}: unreadable ({exc}): ignored"]
    try:
        meta = json.loads(text)
    except ValueError as exc:
        return {}, True, [f"{path}: not valid JSON ({exc}): ignored"]
    if not isinstance(meta, dict):
        return {}, True, [f"{path}: a JSON {type(meta).__name__}, not an object: ignored"]
    warnings = []
    for key, types in _META_TYPES.items():
        if key not in meta:
            continue
        value = meta[key]
        if isinstance(value, bool) or not isinstance(value, types):
            warnings.append(f"{path}: {key}: {type(value).__name__} "
                            f"{json.dumps(value)[:40]} is not a {_type_name(types)}: ignored")
            del meta[key]
    return meta, False, warnings


def _type_name(types) -> str:
    names = {str: "string", int: "integer", float: "number", list: "list", dict: "object"}
    return names[types] if not isinstance(types, tuple) else "number"


class _Decimator:
    """Min/max buckets of ``bucket`` rows over blocks of rows arriving in order."""

    def __init__(self, bucket: int) -> None:
        self.bucket = bucket
        self.parts: dict[str, list[np.ndarray]] = {}
        self.carry: dict[str, np.ndarray] = {}
        self.rows = 0

    def add(self, block: dict[str, np.ndarray]) -> None:
        self.rows += next(iter(block.values())).size if block else 0
        self._take(block, final=False)

    def _take(self, block: dict[str, np.ndarray], final: bool) -> None:
        for name, v in block.items():
            if self.bucket > 1:
                if name in self.carry:
                    v = np.concatenate((self.carry.pop(name), v))
                full = v.size if final else (v.size // self.bucket) * self.bucket
                if full < v.size:
                    self.carry[name] = v[full:]
                v = v[:full]
                if v.size:
                    starts = np.arange(0, v.size, self.bucket)
                    v = np.column_stack((np.fmin.reduceat(v, starts),
                                         np.fmax.reduceat(v, starts))).ravel()
            self.parts.setdefault(name, []).append(v)

    def result(self) -> dict[str, np.ndarray]:
        rest, self.carry = self.carry, {}
        if rest:
            self._take(rest, final=True)
        return {name: np.concatenate(v) if v else np.zeros(0) for name, v in self.parts.items()}


def _bucket_for(estimated_rows: int, max_rows: int | None) -> int:
    if not max_rows or estimated_rows <= max_rows:
        return 1
    return int(math.ceil(2.0 * estimated_rows / max_rows))


#: bytes a recording never holds (control characters, non-ASCII) read as "?", so a corrupt
#: line is a malformed line to the CSV parser rather than a decoding error
_PRINTABLE = bytes(c if c in b"\n\r\t" or 32 <= c < 127 else 63 for c in range(256))


class _Prefix(io.RawIOBase):
    """The first ``limit`` bytes of a binary file (the complete lines of a truncated CSV),
    control characters and non-ASCII bytes read as ``?``."""

    def __init__(self, fh, limit: int) -> None:
        self.fh, self.left = fh, limit

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        n = min(len(b), self.left)
        if n <= 0:
            return 0
        view = memoryview(b)[:n]
        got = self.fh.readinto(view)
        view[:got] = bytes(view[:got]).translate(_PRINTABLE)
        self.left -= got
        return got


def _complete_length(fh, size: int) -> int:
    """Bytes up to and including the last newline of a file of ``size`` bytes."""
    pos = size
    while pos > 0:
        step = min(pos, 1 << 16)
        fh.seek(pos - step)
        chunk = fh.read(step)
        i = chunk.rfind(b"\n")
        if i >= 0:
            return pos - step + i + 1
        pos -= step
    return 0


_NUMBER = r"^[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$|^[-+]?(inf|nan)$"


def _coerce(arr, bad: list[int]):
    """A string column as float64: values that are not numbers become NaN (counted in bad)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    ok = pc.match_substring_regex(arr, _NUMBER, ignore_case=True)
    bad[0] += len(arr) - arr.null_count - (pc.sum(ok).as_py() or 0)
    kept = pc.if_else(ok, arr, pa.scalar(None, pa.string()))
    return pc.cast(kept, pa.float64()).to_numpy(zero_copy_only=False)


def _read_csv(path: Path, want, max_rows, warnings, *, required: bool, bucket: int | None = None,
              coerce: bool = False, known: Sequence[str] = ALL_COLUMNS):
    """Stream one CSV recording file: (columns, rows, bucket, last line cut?).

    A value that is not a number stops the fast path; the file is then read again with
    such values as NaN (``coerce``), and a warning counts them.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(min(size, 1 << 16))
        end = head.find(b"\n")
        if end < 0:
            raise RecordingError(f"{path}:1: no complete header line (empty or not a recording)")
        raw = head[:end].rstrip(b"\r")
        if raw.translate(_PRINTABLE) != raw or b"\t" in raw:
            raise RecordingError(f"{path}:1: not a CSV header (binary data)")
        header = raw.decode("ascii").split(",")
        unknown = [h for h in header if h not in known]
        if "t" not in header or unknown or len(set(header)) != len(header):
            raise RecordingError(f"{path}:1: not a recording header: {head[:end][:80]!r} "
                                 f"(expected columns of {','.join(known[:4])},...)")
        complete = _complete_length(fh, size)
        cut = complete < size
        if cut and not coerce:
            warnings.append(f"{path}: last line incomplete (the run did not finish writing "
                            f"it): left out")
        if bucket is None:
            body = head[end + 1:]
            lines = body.count(b"\n")
            per_row = (len(body) / lines) if lines else 1.0
            bucket = _bucket_for(int((complete - end - 1) / max(per_row, 1.0)), max_rows)
        names = [h for h in header if want is None or h in want]
        skipped = []

        def invalid(row):
            skipped.append(1)
            return "skip"

        fh.seek(0)
        src = io.BufferedReader(_Prefix(fh, complete), buffer_size=1 << 20)
        dec = _Decimator(bucket)
        bad = [0]
        kind = pa.string() if coerce else pa.float64()
        opts = (pacsv.ReadOptions(block_size=_CHUNK_BYTES, use_threads=True),
                pacsv.ParseOptions(invalid_row_handler=invalid),
                pacsv.ConvertOptions(column_types={h: kind for h in header},
                                     include_columns=names, strings_can_be_null=True))
        try:
            reader = pacsv.open_csv(src, read_options=opts[0], parse_options=opts[1],
                                    convert_options=opts[2])
            for batch in reader:
                dec.add({name: (_coerce(batch.column(i), bad) if coerce else
                                batch.column(i).to_numpy(zero_copy_only=False))
                         for i, name in enumerate(batch.schema.names)})
        except pa.ArrowInvalid as exc:
            msg = _arrow_message(exc, header)
            if "conversion error" in msg and not coerce:
                return _read_csv(path, want, max_rows, warnings, required=required,
                                 bucket=bucket, coerce=True, known=known)
            if not dec.rows and not dec.carry:
                raise RecordingError(f"{path}: {msg}") from None
            warnings.append(f"{path}: reading stopped after {dec.rows} rows: {msg}")
            cut = True
        if bad[0]:
            warnings.append(f"{path}: {bad[0]} value(s) that are not numbers read as NaN")
        if skipped:
            warnings.append(f"{path}: {len(skipped)} malformed line(s) left out")
        cols = dec.result()
        if required and (not cols or cols.get("t", np.zeros(0)).size == 0) and skipped:
            raise RecordingError(f"{path}: no readable rows ({len(skipped)} malformed lines)")
        if not cols:
            cols = {name: np.zeros(0) for name in names}
    return cols, dec.rows, bucket, cut


def _arrow_message(exc: Exception, header: list[str]) -> str:
    """pyarrow's CSV error, first line, column number replaced by its name, at most 160
    printable characters."""
    import re

    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    m = re.search(r"column #(\d+)", msg)
    if m and int(m.group(1)) < len(header):
        msg = msg.replace(m.group(0), f"column {header[int(m.group(1))]!r}")
    msg = msg.encode("ascii", "replace").decode().translate(
        {c: "?" for c in range(32)})
    return msg if len(msg) <= 160 else msg[:157] + "..."


def _read_parquet(path: Path, want, max_rows, warnings):
    """Stream samples.parquet by row groups: (columns, rows, bucket, cut?)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as exc:
        with open(path, "rb") as fh:
            fh.seek(max(0, path.stat().st_size - 4))
            tail = fh.read(4)
        if tail != b"PAR1":
            raise RecordingError(
                f"{path}: no parquet footer: the process writing it was killed before it "
                f"closed the file, and parquet cannot be read without its footer (record "
                f"with recording.format: csv where a run may be killed)") from None
        raise RecordingError(f"{path}: not a readable parquet file ({exc})") from None
    names = [n for n in pf.schema_arrow.names if want is None or n in want]
    dec = _Decimator(_bucket_for(pf.metadata.num_rows, max_rows))
    for batch in pf.iter_batches(batch_size=1 << 16, columns=names):
        dec.add({name: batch.column(i).to_numpy(zero_copy_only=False)
                 for i, name in enumerate(batch.schema.names)})
    return dec.result(), dec.rows, dec.bucket, False


def _read_mcap(path: Path, want, max_rows, warnings):
    """samples.mcap, streamed a block of rows at a time: (columns, rows, bucket, cut?). The
    decimation bucket comes from the rows the file's statistics count (one pass)."""
    from hil.outputs.mcap_file import read_mcap

    bucket = _bucket_for(_mcap_rows(path), max_rows)
    dec = _Decimator(bucket)
    _, rows, cut, warn = read_mcap(path, want, on_block=dec.add)
    warnings.extend(warn)
    return dec.result(), rows, bucket, cut


def _mcap_rows(path: Path) -> int:
    """Rows of a finished samples.mcap from its summary (messages on /samples); 0 when the
    file has no summary (killed: read without decimation)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except (McapError, EOFError, ValueError, OSError):
        return 0
    if summary is None or summary.statistics is None:
        return 0
    for cid, ch in summary.channels.items():
        if ch.topic == "/samples":
            return int(summary.statistics.channel_message_counts.get(cid, 0))
    return 0
