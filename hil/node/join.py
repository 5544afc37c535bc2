"""``hil join``: a split bilateral run's two recordings as one, the slave's columns on truth.

Over a real link the master's recording holds the slave as received there (delayed by the
backward path), and its run.json's metrics are computed on that copy. The robot node's
``robot.csv`` holds the slave's own values, one row per slave cycle, with the cycle of the
slave's stages (``slave_cycle``: its place on the robot's wall clock in periods from the
master's first cycle; the robot's drive skips a deadline the robot missed). The master's
cycle index does not skip a missed deadline (the experiment stays the same, only later, as
in a one-process real-time run); its ``missed_deadlines.csv`` says where it missed them, so
each master cycle has its place on the wall clock too (:func:`wall_slots`). Joining puts
the robot's ``x_s``, ``v_s``, ``f_hat_s``, ``f_env`` and ``u_s`` into the master's row of the
same place, NaN where the robot has no row (its arming, a deadline it missed, its end),
recomputes the penetration from the scenario's surface, and computes the bilateral metrics
again (:func:`hil.bilateral.metrics`) on that recorded truth, as a one-process run computes
them; fed the cycles of a lockstep split it gets that run's metrics bit for bit. What the
master received stays in ``x_s_rx`` and ``f_hat_s_rx``; the master's own metrics (as
received) are kept beside them.

The two directories must come from one session: the robot.json's session id must be the one
in the master's run.json ``link``. The two nodes' clocks start within a period of each other
(the robot's slave cycle 0 is the cycle the master's first cycle command arrives in), so a
pair lies within a period on the wall clock. The master's world runs behind the wall clock
by the deadlines it missed (its operator and its plant wait), the robot's does not: where
the master missed many, the metrics compare a slave that went on with a master that waited.
"""
from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: the columns the robot node's recording gives the joined recording (the slave's own)
FROM_ROBOT = ("x_s", "v_s", "f_hat_s", "f_env", "u_s")
#: the joined directory inside the master's, by default
JOINED = "joined"


class JoinError(ValueError):
    """Two recordings that cannot be joined; the message names the file and why."""


@dataclass
class Joined:
    """A joined recording: the master's table with the slave's own columns (``COLUMNS`` of
    :mod:`hil.bilateral`), the master's cycles given the robot's values, the robot's slave
    cycles that lay outside the master's recording, and the metrics on truth."""

    rec: np.ndarray
    matched: int
    unmatched: int
    metrics: dict = field(default_factory=dict)


def load_run(meta: dict):
    """The :class:`hil.bilateral.LoadedBilateral` a run.json was made with (its resolved
    ``config``, ``master`` and ``slave``); no drive file is read."""
    from hil import bilateral as bl
    from hil.config import ConfigError, RunConfig, build

    try:
        return bl.LoadedBilateral(build(bl.BilateralConfig, meta["config"]),
                                  build(RunConfig, meta["master"]),
                                  build(RunConfig, meta["slave"]))
    except (KeyError, TypeError, ConfigError) as exc:
        raise JoinError(f"run.json: not the resolved configuration of a bilateral run "
                        f"({exc})") from None


def wall_slots(n: int, missed_at: np.ndarray | None) -> np.ndarray:
    """The place of each of the master's ``n`` cycles on the wall clock [periods from its
    cycle 0]: its index plus the deadlines it missed up to it (``missed_at``: rows of
    (cycle, deadlines missed just before it), the master's missed_deadlines.csv)."""
    slots = np.arange(n, dtype=np.int64)
    if missed_at is not None and len(missed_at):
        late = np.zeros(n, dtype=np.int64)
        cyc = np.asarray(missed_at[:, 0], dtype=np.int64)
        ok = (cyc >= 0) & (cyc < n)
        np.add.at(late, cyc[ok], np.asarray(missed_at[ok, 1], dtype=np.int64))
        slots += np.cumsum(late)
    return slots


def join_rows(loaded, master_rec: np.ndarray, robot: dict[str, np.ndarray],
              missed_at: np.ndarray | None = None) -> Joined:
    """``master_rec`` (rows x ``hil.bilateral.COLUMNS``) with the robot's slave columns put in
    at the master's cycles of the same place on the wall clock (:func:`wall_slots`: without
    ``missed_at``, the same index), NaN at a cycle the robot has no row for; the penetration
    from them, and the metrics on that truth."""
    from hil import bilateral as bl
    from hil.link.profiles import one_way_delays
    from hil.trajectory import contact_profile

    cfg = loaded.cfg
    ts = cfg.sample_time_s
    n = len(master_rec)
    missing = [c for c in (*FROM_ROBOT, "slave_cycle") if c not in robot]
    if missing:
        raise JoinError(f"robot.csv: no column {', '.join(missing)} (a robot node of "
                        f"another version, or a single-axis one)")
    cyc = np.asarray(robot["slave_cycle"], dtype=float)
    armed = np.flatnonzero(np.isfinite(cyc) & (cyc >= 0))
    s = cyc[armed].astype(np.int64)
    if s.size and np.any(np.diff(s) <= 0):
        raise JoinError("robot.csv: its slave cycles do not increase from row to row")
    slots = wall_slots(n, missed_at)
    at = np.minimum(np.searchsorted(s, slots), max(s.size - 1, 0))
    found = (s[at] == slots) if s.size else np.zeros(n, dtype=bool)
    k = np.flatnonzero(found)  # the master's cycles the robot has a row for
    rows = armed[at[k]]
    rec = np.array(master_rec, dtype=float, copy=True)
    col = bl.COL
    for c in FROM_ROBOT:
        rec[:, col[c]] = np.nan
        rec[k, col[c]] = np.asarray(robot[c], dtype=float)[rows]
    pen = rec[:, col["penetration"]]
    pen[:] = np.nan
    if cfg.environment.enabled:
        xe = contact_profile(cfg.environment, np.arange(n) * ts)[0]
        p = cfg.environment.side * (rec[k, col["x_s"]] - xe[k])
        pen[k] = np.where(p > 0.0, p, 0.0)
    else:
        pen[k] = 0.0
    d1, d2 = one_way_delays(cfg.link, np.arange(n + 1) * ts)
    metrics = bl.metrics(loaded, rec, d1, d2)
    return Joined(rec, int(k.size), int(s.size - k.size), metrics)


def _genfromtxt(source, skip_header: int = 0) -> np.ndarray:
    """A CSV's numbers, rows cut short left out; a file of no rows (a header alone: a run that
    missed no deadline) is an empty array, without numpy's warning."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Empty input file", category=UserWarning)
        return np.genfromtxt(source, delimiter=",", skip_header=skip_header,
                             invalid_raise=False, ndmin=2)


def _read_missed(path: Path) -> np.ndarray | None:
    """The master's missed_deadlines.csv as rows of (cycle, missed); None without it."""
    if not path.is_file():
        return None
    data = _genfromtxt(path, skip_header=1)
    return data.reshape(-1, 2) if data.size else np.zeros((0, 2))


def read_robot_csv(path: Path) -> dict[str, np.ndarray]:
    """robot.csv's columns; a line cut short (a killed node) is left out."""
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline().strip().split(",")
            data = _genfromtxt(fh)
    except OSError as exc:
        raise JoinError(f"{path}: {exc.strerror or exc}") from None
    if header == [""] or data.size == 0:
        raise JoinError(f"{path}: no rows")
    if data.shape[1] != len(header):
        raise JoinError(f"{path}: {data.shape[1]} values a row, {len(header)} columns named")
    return {c: data[:, i] for i, c in enumerate(header)}


def join(master_dir: str | Path, robot_dir: str | Path, out_dir: str | Path | None = None,
         force: bool = False) -> tuple[Path, Joined, list[str]]:
    """Join the master's recording in ``master_dir`` with the robot node's in ``robot_dir``
    into ``out_dir`` (default ``master_dir/joined``): the samples in the master's format and a
    run.json whose ``metrics`` are on truth (the master's own in ``joined.metrics_as_received``).
    Returns (the directory written, the join, warnings)."""
    from hil import bilateral as bl
    from hil.node.common import MISSED_FILE
    from hil.outputs.channels import bilateral_layout
    from hil.outputs.export import source_file, write_table
    from hil.recorder import DIAGNOSTICS, RUN_JSON, SAMPLES_FILE, read_recording, sanitize

    src, rdir = Path(master_dir), Path(robot_dir)
    for d in (src, rdir):
        if not d.is_dir():
            raise JoinError(f"{d}: not a directory")
    out = Path(out_dir) if out_dir is not None else src / JOINED
    rec = read_recording(src, known=bl.COLUMNS)
    meta = rec.meta
    if meta.get("kind") != "bilateral" or meta.get("split", {}).get("node") != "master":
        raise JoinError(f"{src / RUN_JSON}: not the master of a split bilateral run "
                        f"(run.json kind {meta.get('kind')!r}, split "
                        f"{meta.get('split', {}).get('node')!r})")
    try:
        rj = json.loads((rdir / "robot.json").read_text())
    except (OSError, ValueError) as exc:
        raise JoinError(f"{rdir / 'robot.json'}: {exc}") from None
    ours, theirs = meta.get("link", {}).get("session"), rj.get("session")
    if not ours or ours != theirs:
        raise JoinError(f"{rdir / 'robot.json'}: session {theirs}, the master's run.json "
                        f"names session {ours}: not one session")
    if not math.isclose(float(rj.get("sample_time_s") or 0.0),
                        float(meta["config"]["sample_time_s"]), rel_tol=1e-9):
        raise JoinError(f"{rdir / 'robot.json'}: sample time {rj.get('sample_time_s')} s, "
                        f"the master's {meta['config']['sample_time_s']} s")
    source = source_file(src)
    fmt = source.suffix.lstrip(".") if source is not None else "csv"
    if out.resolve() in (src.resolve(), rdir.resolve()):
        raise JoinError(f"--out {out}: is one of the recordings joined")
    written = [out / f for f in (*SAMPLES_FILE.values(), DIAGNOSTICS, RUN_JSON)]
    if any(f.exists() for f in written) and not force:
        raise JoinError(f"{out}: holds a recording; add --force to replace it")
    loaded = load_run(meta)
    n = len(rec.columns.get("t", ()))
    table = np.full((n, len(bl.COLUMNS)), np.nan)
    for j, c in enumerate(bl.COLUMNS):
        if c in rec.columns:
            table[:, j] = rec.columns[c][:n]
    missed_at = _read_missed(src / MISSED_FILE)
    joined = join_rows(loaded, table, read_robot_csv(rdir / "robot.csv"), missed_at)
    warnings = list(rec.warnings)
    if rec.truncated:
        warnings.append(f"{src}: a truncated recording: joined as far as it goes")
    if joined.matched < n:
        warnings.append(f"{n - joined.matched} of the master's {n} cycles have no row of the "
                        f"robot's (its arming, its missed deadlines, its end): their slave "
                        f"columns are empty")
    missed = int(meta.get("timing", {}).get("missed_cycles") or 0)
    if missed and missed_at is None:
        warnings.append(f"the master missed {missed} deadlines and {src / MISSED_FILE} is "
                        f"not there to say where: its cycles are paired with the robot's of "
                        f"the same index, up to {missed} periods apart on the wall clock")
    summary = dict(meta)
    summary["metrics_as_received"] = meta.get("metrics", {})
    metrics = dict(meta.get("metrics", {}))
    metrics.update(joined.metrics)
    summary["metrics"] = metrics
    summary["joined"] = {
        "master": str(src), "robot": str(rdir), "session": ours,
        "columns_from_robot": [*FROM_ROBOT, "penetration"],
        "master_cycles": n, "matched_cycles": joined.matched,
        "robot_cycles_unpaired": joined.unmatched, "master_missed_cycles": missed,
        "robot_missed_cycles": int(rj.get("timing", {}).get("missed_cycles") or 0),
        "paired_on": "index" if missed_at is None else "wall clock",
        "note": "metrics on the slave's own values (robot.csv) at the master's cycle of the "
                "same place on the wall clock; metrics_as_received: the master's, on the "
                "slave as received"}
    out.mkdir(parents=True, exist_ok=True)
    for f in written:
        f.unlink(missing_ok=True)
    write_table(out, fmt, joined.rec, bilateral_layout(), sanitize(summary))
    (out / RUN_JSON).write_text(json.dumps(sanitize(summary), indent=2, allow_nan=False,
                                           default=str) + "\n")
    return out, joined, warnings
