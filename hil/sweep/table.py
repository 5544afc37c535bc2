"""The results table: one row per point, streamed to ``results.csv`` and ``results.parquet``.

``results.csv`` is the journal: a row is appended and flushed as each point completes, so a
sweep killed at any moment keeps every finished point (a half-written last line is cut off
when the sweep resumes). ``results.parquet`` is written beside it as the sweep goes (a row
group every :data:`GROUP_ROWS` rows or :data:`GROUP_SECONDS` seconds, into a temporary file
renamed when the sweep ends); a resumed sweep first copies the journal's rows into the new
Parquet file, batch by batch. No more than one row group is ever held in memory.
"""
from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

CSV_NAME = "results.csv"
PARQUET_NAME = "results.parquet"
GROUP_ROWS = 64
GROUP_SECONDS = 10.0
TYPES = ("string", "float64", "int64", "bool")


class TableMismatch(ValueError):
    """An existing results.csv was written with other columns (another sweep, other code)."""


def infer_type(values: Iterable[Any]) -> str:
    """The column type for these cell values (None ignored): bool, int64, float64 or string."""
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return "bool"
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return "int64"
    if vals and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return "float64"
    return "string" if vals else "float64"


def coerce(value: Any, kind: str) -> Any:
    """A cell of type ``kind``: None for missing, empty or non-finite values."""
    if value is None:
        return None
    if kind == "string":
        text = value if isinstance(value, str) else str(value)
        return text or None
    if kind == "bool":
        return bool(value) if isinstance(value, (bool, int)) else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if kind == "int64":
        return int(value) if float(value).is_integer() else None
    value = float(value)
    return value if math.isfinite(value) else None


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


class ResultsTable:
    """The table in ``out_dir`` with ``columns``: a list of (name, type) pairs."""

    def __init__(self, out_dir: str | os.PathLike, columns: list[tuple[str, str]],
                 id_column: str = "point_id") -> None:
        self.dir = Path(out_dir)
        self.columns = list(columns)
        self.names = [n for n, _ in self.columns]
        self.types = dict(self.columns)
        self.id_column = id_column
        self.csv_path = self.dir / CSV_NAME
        self.parquet_path = self.dir / PARQUET_NAME
        self._tmp = self.dir / (PARQUET_NAME + ".tmp")
        self._csv: Any = None  # the CSV file, open while appending
        self._writer: Any = None  # pyarrow's ParquetWriter
        self._group: list[dict] = []
        self._group_t0 = time.monotonic()
        self.rows_written = 0

    # -- writing ---------------------------------------------------------------------
    def open(self) -> None:
        """Open the journal for appending and start the Parquet file with the rows already
        in the journal."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.dir.mkdir(parents=True, exist_ok=True)
        fresh = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
        self._csv = open(self.csv_path, "a", newline="", encoding="utf-8")  # noqa: SIM115 (closed by close())
        self._csv_writer = csv.writer(self._csv, lineterminator="\n")
        if fresh:
            self._csv_writer.writerow(self.names)
            self._csv.flush()
        self._tmp.unlink(missing_ok=True)  # never written through: it may be a planted link
        self._writer = pq.ParquetWriter(self._tmp, self.schema())
        if not fresh:
            try:
                self._copy_journal()
            except (pa.ArrowInvalid, UnicodeDecodeError) as exc:
                self._refuse(exc)

    def schema(self):
        import pyarrow as pa

        kinds = {"string": pa.string(), "float64": pa.float64(), "int64": pa.int64(),
                 "bool": pa.bool_()}
        return pa.schema([(n, kinds[t]) for n, t in self.columns])

    def _copy_journal(self) -> None:
        from pyarrow import csv as pacsv

        schema = self.schema()
        self._csv.flush()
        reader = pacsv.open_csv(
            self.csv_path, read_options=pacsv.ReadOptions(block_size=1 << 20),
            convert_options=pacsv.ConvertOptions(
                column_types=schema, null_values=[""], strings_can_be_null=True,
                true_values=["true"], false_values=["false"]))
        for batch in reader:
            if batch.num_rows:
                self._writer.write_batch(batch.select(self.names))

    def _refuse(self, exc: Exception) -> None:
        """Close what :meth:`open` opened and raise :class:`TableMismatch` for a journal
        that its Parquet copy refuses (a cell of the wrong type)."""
        self._writer.close()
        self._writer = None
        self._tmp.unlink(missing_ok=True)
        self._csv.close()
        self._csv = None
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TableMismatch(f"{self.csv_path}: {first}: a damaged journal") from None

    def append(self, row: dict) -> None:
        """Write one row (missing columns empty, values coerced to the column types)."""
        cells = {n: coerce(row.get(n), t) for n, t in self.columns}
        self._csv_writer.writerow([_cell(cells[n]) for n in self.names])
        self._csv.flush()
        self._group.append(cells)
        self.rows_written += 1
        if len(self._group) >= GROUP_ROWS or time.monotonic() - self._group_t0 >= GROUP_SECONDS:
            self._flush_group()

    def _flush_group(self) -> None:
        import pyarrow as pa

        if self._group:
            cols = {n: [r[n] for r in self._group] for n in self.names}
            self._writer.write_table(pa.table(cols, schema=self.schema()))
            self._group = []
        self._group_t0 = time.monotonic()

    def close(self) -> None:
        """Flush everything; results.parquet then holds every row of the journal."""
        if self._writer is not None:
            self._flush_group()
            self._writer.close()
            self._writer = None
            os.replace(self._tmp, self.parquet_path)
        if self._csv is not None:
            self._csv.close()
            self._csv = None


def read_journal(path: str | os.PathLike, id_column: str = "point_id") -> tuple:
    """(header, point ids) of a results.csv journal, after cutting a half-written last line
    (a sweep killed mid-write); (None, empty set) when there is none yet.

    Raises :class:`TableMismatch` (the file untouched) for a file that is not a sweep's table
    (no ``id_column`` in its first line) and for a damaged one: bytes that are not UTF-8, a
    row with another number of fields than the header."""
    path = Path(path)
    if not path.exists() or path.stat().st_size == 0:
        return None, set()
    _check_header(path, id_column)
    _repair(path)
    with open(path, "rb") as fh:
        reader = csv.reader(_decoded(fh, path))
        header = next(reader, None)
        if header is None:
            return None, set()
        i = header.index(id_column)
        done = set()
        for row in reader:
            if not row:  # a blank line (the Parquet copy skips it too)
                continue
            if len(row) != len(header):
                raise TableMismatch(f"{path} line {reader.line_num}: {len(row)} fields, the "
                                    f"header has {len(header)}: a damaged journal")
            done.add(row[i])
        return header, done


def _decoded(fh, path: Path):
    """The lines of a binary file as text; :class:`TableMismatch` naming the line that is
    not UTF-8."""
    for n, raw in enumerate(fh, 1):
        try:
            yield raw.decode("utf-8")
        except UnicodeDecodeError:
            raise TableMismatch(f"{path} line {n}: not UTF-8 text: a damaged journal, not "
                                f"one a sweep wrote") from None


def _check_header(path: Path, id_column: str) -> None:
    """Refuse a file whose first line (the first MiB) is not a header with ``id_column``."""
    with open(path, "rb") as fh:
        first = fh.read(1 << 20).partition(b"\n")[0]
    try:
        header = next(csv.reader([first.decode("utf-8")]), [])
    except UnicodeDecodeError:
        header = []
    if id_column not in header:
        raise TableMismatch(f"{path} has no {id_column} column: not a sweep's table")


def mismatch_message(path, header: list[str], names: list[str]) -> str:
    extra = [c for c in header if c not in names]
    missing = [c for c in names if c not in header]
    return (f"{path} was written with other columns (only there: {', '.join(extra[:5]) or '-'}"
            f"; only here: {', '.join(missing[:5]) or '-'})")


def _repair(path: Path) -> None:
    """Cut a last line that a killed sweep left half-written: everything after the last
    newline, however far back it is (a crash can leave a long tail of NUL bytes)."""
    size = path.stat().st_size
    with open(path, "rb+") as fh:
        end = size
        while end > 0:
            start = max(0, end - (1 << 20))
            fh.seek(start)
            cut = fh.read(end - start).rfind(b"\n")
            if cut >= 0:
                if start + cut + 1 < size:
                    fh.truncate(start + cut + 1)
                return
            end = start
        fh.truncate(0)


def read_columns(path: str | os.PathLike, columns: list[str]) -> dict[str, list]:
    """Some columns of a results.parquet file, as lists."""
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=columns)
    return {c: table.column(c).to_pylist() for c in columns}
