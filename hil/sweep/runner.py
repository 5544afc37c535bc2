"""Run a sweep: check every point, run the ones not done yet, stream the table, plot.

Order: the spec's axis values are checked against the config schema; every point is resolved
and checked (nothing has run yet, so a bad spec costs nothing; the resolved configs go to a
plan file on disk, not to memory); the points whose id is already in the table are skipped;
the rest go to the engine, and each row is written as its point completes. ``sweep.json``
records the spec, the versions, the engine and the timing; the plots come last.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import itertools
import json
import os
import pickle
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.config import ConfigError, parse_override
from hil.sweep import point as pointmod
from hil.sweep.spec import SweepSpec, _plain, blame, check_axes, resolve
from hil.sweep.table import (
    CSV_NAME,
    PARQUET_NAME,
    ResultsTable,
    TableMismatch,
    infer_type,
    mismatch_message,
    read_journal,
)
from hil.yamlsource import Origin

SWEEP_JSON = "sweep.json"
PLAN_NAME = ".plan.tmp"
#: the table columns before the axes
ID_COLUMNS = (("point", "int64"), ("point_id", "string"), ("key", "string"))
ROW_TYPES = {"outcome": "string", "stop_reason": "string", "error": "string",
             "point_wall_s": "float64", "worker": "string"}
PROBE_CYCLES = 20
#: the plan phase splits the points into about this many tasks per worker (equal tasks end
#: together), each of PLAN_CHUNK_MIN to PLAN_CHUNK_MAX points
PLAN_TASKS_PER_WORKER = 6
PLAN_CHUNK_MIN, PLAN_CHUNK_MAX = 4, 64
#: a chunk of points sent to a worker at once holds about this much work [s]
CHUNK_TARGET_S = 0.4
MAX_CHUNK = 32


@dataclass
class SweepResult:
    """What a sweep did: counts over all points (``skipped`` were done before), timing [s]."""

    out_dir: Path
    total: int = 0
    ran: int = 0
    skipped: int = 0
    errors: int = 0
    outcomes: dict = field(default_factory=dict)
    validate_s: float = 0.0
    startup_s: float = 0.0
    plan_s: float = 0.0
    plan_busy_s: float = 0.0
    run_s: float = 0.0
    busy_s: float = 0.0
    wall_s: float = 0.0
    interrupted: bool = False
    plots: list = field(default_factory=list)
    #: share of the workers' time (plan and run phases) spent neither resolving points nor
    #: inside run_point: dispatch, messages, idle
    overhead_fraction: float | None = None


def point_id(key: str, labels: dict) -> str:
    """A point's identity in the table: its config key and its axis labels (a relabelled
    axis runs again; the same point twice runs once)."""
    text = key + json.dumps(labels, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


VERSIONED = ("smith-hil", "numpy", "python-can", "canopen", "pyserial", "PyYAML", "Cython",
             "pyarrow", "matplotlib", "dask", "distributed")


def package_versions() -> dict:
    """Versions of Python and the packages a sweep's results depend on."""
    import platform
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def probe_config(base: dict):
    """The base config cut to PROBE_CYCLES cycles: its row names and types the metric columns."""
    from hil.config import load_config
    from hil.sweep.spec import is_bilateral_base

    if is_bilateral_base(base):
        from hil.bilateral import load_bilateral_data

        loaded = load_bilateral_data(copy.deepcopy(base), ".")
        d = PROBE_CYCLES * loaded.cfg.sample_time_s
        return dataclasses.replace(
            loaded, cfg=dataclasses.replace(loaded.cfg, duration_s=d),
            master=dataclasses.replace(loaded.master, duration_s=d),
            slave=dataclasses.replace(loaded.slave, duration_s=d))
    cfg = load_config(copy.deepcopy(base))
    return dataclasses.replace(cfg, duration_s=PROBE_CYCLES * cfg.sample_time_s)


def table_columns(spec: SweepSpec, probe_row: dict) -> list[tuple[str, str]]:
    """The results table's columns: ids, axes (typed from their values), the row basics and
    the run.json metrics (named and typed from the row of a short probe session)."""
    axis_values: dict[str, list] = {}
    for axis in spec.grid:
        axis_values[axis.name] = [v.label for v in axis.values]
    for col in spec.point_columns:
        axis_values[col] = [dict(p.overrides).get(col) for p in spec.points]
        axis_values[col] = [v if isinstance(v, (bool, int, float, str)) or v is None
                            else json.dumps(v) for v in axis_values[col]]
    for ax in spec.random:
        axis_values[ax.key] = ([1.5] if ax.dist in ("uniform", "log_uniform")
                               else [1] if ax.dist == "int_uniform" else list(ax.args))
    cols = list(ID_COLUMNS)
    cols += [(name, infer_type(axis_values[name])) for name in spec.columns]
    cols += list(ROW_TYPES.items())
    taken = {n for n, _ in cols}
    for name, value in probe_row.items():
        if name not in taken:
            cols.append((name, "float64" if isinstance(value, float) else infer_type([value])))
    return cols


def check_plots(spec: SweepSpec, names: list[str]) -> None:
    """Every plot's metric names a column of the table (before any point runs)."""
    from hil.sweep.plots import metric_column

    for p in spec.plots:
        try:
            metric_column(names, p.metric)
        except ValueError as exc:
            raise ConfigError(str(exc), "plots", p.origin) from None


def _write_json(path: Path, data: dict) -> None:
    """Write ``data`` as strict JSON (non-finite floats as null), atomically."""
    def clean(v):
        if isinstance(v, float):
            return v if v == v and v not in (float("inf"), float("-inf")) else None
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(clean(data), indent=1, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _history(path: Path) -> list:
    """The earlier runs recorded in an existing sweep.json (status, points, timing each)."""
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    runs = list(old.get("earlier_runs") or [])
    if old.get("timing"):
        runs.append({k: old.get(k) for k in ("status", "engine", "points", "timing")})
    return runs


class Progress:
    """``done/total, failed, stopped, rate, ETA`` on stderr: rewritten in place on a terminal
    (at most every 0.5 s), a line every 10 s otherwise."""

    def __init__(self, name: str, total: int, skipped: int, enabled: bool) -> None:
        self.name, self.total, self.skipped = name, total, skipped
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.last = 0.0
        self.done = self.errors = self.stopped = 0
        self._plan_shown = False

    def update(self, outcome: str) -> None:
        self.done += 1
        self.errors += outcome == "error"
        self.stopped += outcome == "safety_stop"
        self.show()

    def line(self) -> str:
        elapsed = time.monotonic() - self.t0
        todo = self.total - self.skipped
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (todo - self.done) / rate if rate > 0 else float("nan")
        eta_txt = f"{int(eta // 60)}:{int(eta % 60):02d}" if eta == eta else "?"
        skip = f" ({self.skipped} done before)" if self.skipped else ""
        return (f"sweep {self.name}: {self.done + self.skipped}/{self.total} done{skip}, "
                f"{self.errors} failed, {self.stopped} safety stops, {rate:.2f} points/s, "
                f"ETA {eta_txt}")

    def planned(self, checked: int, final: bool = False) -> None:
        """``checked/total points`` of the plan phase, at the same pace as :meth:`show`; the
        final line only where one was shown before (a plan that takes a while)."""
        if not self.enabled or (final and not self._plan_shown):
            return
        now = time.monotonic()
        if not final and now - self.last < (0.5 if self.tty else 10.0):
            return
        self.last, self._plan_shown = now, True
        text = f"sweep {self.name}: checked {checked}/{self.total} points"
        sys.stderr.write("\r" + text + ("\n" if final else "") if self.tty else text + "\n")
        sys.stderr.flush()

    def show(self, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not final and now - self.last < (0.5 if self.tty else 10.0):
            return
        self.last = now
        if self.tty:
            sys.stderr.write("\r" + self.line() + ("\n" if final else ""))
        else:
            sys.stderr.write(self.line() + "\n")
        sys.stderr.flush()


class ChunkSizer:
    """How many points the next chunk takes: about CHUNK_TARGET_S of work from the mean point
    time seen so far (one point until the first has come back), never more than a fair
    share of what is left, so that the last chunks do not leave workers idle."""

    def __init__(self, todo: int, workers: int) -> None:
        self.left = todo
        self.workers = max(1, workers)
        self.seen = 0
        self.mean_s = 0.0

    def observe(self, point_s: float | None) -> None:
        if point_s is not None and point_s >= 0.0:
            self.seen += 1
            self.mean_s += (point_s - self.mean_s) / self.seen

    def __call__(self) -> int:
        n = 1
        if self.seen and self.mean_s > 0:
            n = int(CHUNK_TARGET_S / self.mean_s)
        fair = -(-self.left // (2 * self.workers))
        n = max(1, min(n, MAX_CHUNK, fair))
        self.left = max(0, self.left - n)
        return n


def plan_task(task: tuple) -> tuple:
    """Worker side of :func:`plan`. ``("probe", pickled config)``: run the probe session,
    ``("probe", row, seconds)``. ``("range", spec, base, a, b)``: resolve the points
    ``a <= index < b``, ``("range", entries, errors, seconds)`` where an entry is (index,
    point id, key, labels, pickled config) and an error (index, message, key, origin,
    labels)."""
    t0 = time.perf_counter()
    if task[0] == "probe":
        row = pointmod.run_point(pickle.loads(task[1]))
        return "probe", row, time.perf_counter() - t0
    _, spec, base, a, b = task
    entries, errors = [], []
    for pt in spec.iter_points(a, b):
        try:
            cfg = resolve(base, pt)
        except ConfigError as exc:
            errors.append((pt.index, exc.message, exc.key, exc.origin, pt.labels))
            continue
        bad = _not_direct(cfg)
        if bad:
            errors.append((pt.index, f"a sweep runs on the direct backend, got "
                           f"{bad[1]!r}", bad[0], blame(pt, bad[0]), pt.labels))
            continue
        key = pointmod.config_key(cfg)
        entries.append((pt.index, point_id(key, pt.labels), key, pt.labels,
                        pickle.dumps(cfg, protocol=pickle.HIGHEST_PROTOCOL)))
    return "range", entries, errors, time.perf_counter() - t0


def _not_direct(cfg) -> tuple[str, str] | None:
    """(key, kind) of a drive that is not on the direct backend, None when all are."""
    from hil.bilateral import LoadedBilateral

    if isinstance(cfg, LoadedBilateral):
        for role in ("master", "slave"):
            kind = getattr(cfg, role).drive.kind
            if kind != "direct":
                return f"drives.{role}", kind
        return None
    return None if cfg.drive.kind == "direct" else ("drive.kind", cfg.drive.kind)


def _plan_lost(task: tuple, reason: str) -> tuple:
    if task[0] == "probe":
        return "probe", {"outcome": "error", "error": reason}, 0.0
    return "range", [], [(task[3], f"could not be checked: {reason}", "", None, {})], 0.0


def plan(spec: SweepSpec, base: dict, done: set[str], plan_path: Path,
         engine, progress: Progress | None = None) -> tuple[int, int, float, dict]:
    """Resolve and check every point on ``engine`` (in tasks of equal size, beside a probe
    session of the base), writing the ones to run to ``plan_path``: (points to run,
    points skipped, worker seconds spent, the probe's row); ``progress`` tells how many
    points are checked.

    Raises :class:`ConfigError` for the lowest-numbered point that does not resolve (naming
    the spec line), saying how many others fail too; nothing has run then.
    """
    n = spec.n_points
    workers = engine.describe().get("workers", 1)
    size = max(PLAN_CHUNK_MIN, min(PLAN_CHUNK_MAX, -(-n // (PLAN_TASKS_PER_WORKER * workers))))
    probe = ("probe", pickle.dumps(probe_config(base), protocol=pickle.HIGHEST_PROTOCOL))
    tasks = itertools.chain([probe], (("range", spec, base, a, min(n, a + size))
                                      for a in range(0, n, size)))
    first, failures, todo, skipped, busy, probe_row = None, 0, 0, 0, 0.0, {}
    seen: set[str] = set()
    checked = 0
    stream = engine.run(plan_task, tasks, _plan_lost)
    with open(plan_path, "wb") as fh, contextlib.closing(stream):
        for result in stream:
            busy += result[-1]
            if result[0] == "probe":
                probe_row = result[1]
                continue
            _, entries, errors, _ = result
            checked += len(entries) + len(errors)
            if progress is not None:
                progress.planned(checked)
            for err in errors:
                failures += 1
                if first is None or err[0] < first[0]:
                    first = err
            if first is not None:
                continue
            for entry in entries:
                pid = entry[1]
                if pid in done or pid in seen:
                    skipped += 1
                    continue
                seen.add(pid)
                pickle.dump(entry, fh, protocol=pickle.HIGHEST_PROTOCOL)
                todo += 1
    if progress is not None:
        progress.planned(checked, final=True)
    if first is not None:
        index, message, key, origin, labels = first
        more = f" (point {index}: {labels}" + (
            f"; {failures - 1} more points fail)" if failures > 1 else ")")
        raise ConfigError(message + more, key, origin)
    if probe_row.get("outcome") == "error":
        raise RuntimeError(f"the probe session of the base failed: {probe_row.get('error')}")
    return todo, skipped, busy, probe_row


def _plan_tasks(plan_path: Path, meta: dict, record_root: Path | None):
    with open(plan_path, "rb") as fh:
        while True:
            try:
                index, pid, key, labels, blob = pickle.load(fh)
            except EOFError:
                return
            meta[index] = (pid, labels)
            out = str(record_root / pid) if record_root is not None else None
            yield index, key, blob, out


def _lost(task: tuple, reason: str) -> tuple:
    index, key = task[0], task[1]
    return index, key, {"outcome": "error", "error": reason}


def _command_line_last(spec: SweepSpec, extra: tuple[str, ...]) -> SweepSpec:
    """``spec`` with the command-line overrides that touch a key of its ``set:`` (the same
    key, one above or below it) appended to ``set:``: the command line comes after ``set:``
    (docs/sweeps.md). The base has every command-line override already."""
    keys = [k for k, _ in spec.set_overrides]
    more = []
    for text in extra:
        parts, value = parse_override(text)
        key = ".".join(parts)
        if any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in keys):
            more.append((key, _plain(value)))
    return dataclasses.replace(spec, set_overrides=spec.set_overrides + tuple(more)) \
        if more else spec


def run_sweep(spec: SweepSpec, out_dir: str | os.PathLike, engine, *,
              extra: tuple[str, ...] = (), record: bool = False, fresh: bool = False,
              progress: bool = True, plots: bool = True) -> SweepResult:
    """Run ``spec`` into ``out_dir`` on ``engine`` (see :mod:`hil.sweep.engines`).

    ``extra`` overrides apply to every point after the spec's ``set:``; ``record`` keeps each
    point's recording under ``points/POINT_ID/``; ``fresh`` starts the table anew (else the
    points already in it are skipped). Raises :class:`ConfigError` before anything runs for a
    spec that does not resolve; KeyboardInterrupt stops dispatching, keeps every finished row
    and marks sweep.json interrupted.
    """
    out = Path(out_dir)
    t_start = time.time()
    t0 = time.perf_counter()
    extra = tuple(extra) + ('clock="lockstep"',)
    res = SweepResult(out, total=spec.n_points)
    base = check_axes(spec, extra)
    spec = _command_line_last(spec, extra)
    if "drive" in base and base["drive"]["kind"] != "direct":
        raise ConfigError(f"a sweep runs on the direct backend; the base uses "
                          f"{base['drive']['kind']!r}", "drive.kind", Origin(spec.base))
    out.mkdir(parents=True, exist_ok=True)
    if fresh:
        for name in (CSV_NAME, PARQUET_NAME, SWEEP_JSON):
            if (out / name).exists():
                (out / name).unlink()
    csv_path = out / CSV_NAME
    if (not csv_path.exists() or csv_path.stat().st_size == 0) and (out / PARQUET_NAME).exists():
        raise TableMismatch(f"{csv_path} is gone or empty but {out / PARQUET_NAME} is there: a "
                            f"resume reads the journal results.csv, and would run every point "
                            f"again")
    header, done = read_journal(out / CSV_NAME)
    t_start_engine = time.perf_counter()
    engine.start()
    res.startup_s = time.perf_counter() - t_start_engine
    plan_path = out / PLAN_NAME
    t_plan = time.perf_counter()
    planning = Progress(spec.name, res.total, 0, progress)
    planning.last = time.monotonic()  # a line once the plan has taken a while
    try:
        todo, res.skipped, plan_busy, probe_row = plan(spec, base, done, plan_path, engine,
                                                       planning)
    except BaseException:
        plan_path.unlink(missing_ok=True)
        raise
    res.plan_s = time.perf_counter() - t_plan
    res.plan_busy_s = plan_busy
    res.validate_s = time.perf_counter() - t0
    columns = table_columns(spec, probe_row)
    check_plots(spec, [n for n, _ in columns])
    table = ResultsTable(out, columns)
    if header is not None and header != table.names:
        plan_path.unlink(missing_ok=True)
        raise TableMismatch(mismatch_message(out / CSV_NAME, header, table.names))
    meta: dict = {}
    history = _history(out / SWEEP_JSON)
    info = {"name": spec.name, "description": spec.description, "spec_file": spec.path,
            "spec": spec.raw, "base": spec.base, "extra_overrides": list(extra),
            "engine": engine.describe(), "versions": package_versions(),
            "columns": [n for n, _ in columns], "status": "running",
            "points": {"total": res.total, "to_run": todo, "skipped": res.skipped},
            "timing": {"started_unix": t_start}, "earlier_runs": history}
    try:
        table.open()  # before sweep.json: a journal its Parquet copy refuses changes nothing
        _write_json(out / SWEEP_JSON, info)
    except BaseException:
        table.close()
        plan_path.unlink(missing_ok=True)
        raise
    bar = Progress(spec.name, res.total, res.skipped, progress)
    t_run = time.perf_counter()
    record_root = out / "points" if record else None
    results = None
    try:
        sizer = ChunkSizer(todo, engine.describe().get("workers", 1))
        results = engine.run(pointmod.run_task, _plan_tasks(plan_path, meta, record_root),
                             _lost, chunk=sizer)
        for index, key, row in results:
            sizer.observe(row.get("point_wall_s"))
            pid, labels = meta.pop(index)
            full = {"point": index, "point_id": pid, "key": key, **labels, **row}
            table.append(full)
            res.ran += 1
            outcome = row.get("outcome") or "error"
            res.outcomes[outcome] = res.outcomes.get(outcome, 0) + 1
            res.errors += outcome == "error"
            res.busy_s += row.get("point_wall_s") or 0.0
            bar.update(outcome)
    except KeyboardInterrupt:
        res.interrupted = True
    finally:
        if results is not None:
            results.close()  # the engine's own clean-up now: cancel, end the workers
        res.run_s = time.perf_counter() - t_run
        table.close()
        plan_path.unlink(missing_ok=True)
        bar.show(final=True)
        workers = engine.describe().get("workers", 1)
        span = res.plan_s + res.run_s
        if res.ran and span > 0:
            res.overhead_fraction = max(0.0, 1.0 - (res.busy_s + res.plan_busy_s)
                                        / (workers * span))
        res.wall_s = time.perf_counter() - t0
        info.update({"status": "interrupted" if res.interrupted else "finished",
                     "points": {"total": res.total, "to_run": todo, "ran": res.ran,
                                "skipped": res.skipped, "errors": res.errors,
                                "outcomes": res.outcomes},
                     "timing": {"started_unix": t_start, "finished_unix": time.time(),
                                "wall_s": res.wall_s, "check_and_plan_s": res.validate_s,
                                "engine_startup_s": res.startup_s,
                                "plan_s": res.plan_s, "plan_busy_s": res.plan_busy_s,
                                "run_s": res.run_s, "points_busy_s": res.busy_s,
                                "points_per_s": res.ran / res.run_s if res.run_s > 0 else None,
                                "overhead_fraction": res.overhead_fraction}})
        _write_json(out / SWEEP_JSON, info)
    if res.interrupted:
        raise KeyboardInterrupt
    if plots:
        from hil.sweep.plots import plot_sweep

        res.plots = plot_sweep(out, spec)
    return res
