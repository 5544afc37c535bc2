"""hil sweep: spec parsing and checks, the engines (inline, process pool, Dask), the
streamed and resumable table, errors that never abort a sweep, plots."""
from __future__ import annotations

import json
import os

import pytest
from _sweep_files import rows, run_on_pool, write

from hil.cli.main import main
from hil.config import ConfigError
from hil.sweep import point as pointmod
from hil.sweep.engines import Inline, ProcessPool
from hil.sweep.runner import SWEEP_JSON, run_sweep
from hil.sweep.spec import load_spec
from hil.sweep.table import read_columns

TINY = """\
name: tiny
base: thesis4-cdob
set: {duration_s: 0.5}
grid:
  controller.kind: [cdob, none]
  delay:
    c0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
    c0.2: {link.round_trip: {kind: constant, delay_s: 0.2}}
  seed: [0, 1]
plots:
  - {metric: tracking_rms_shifted_m, x: delay, y: controller.kind}
  - {metric: max_abs_x_m, x: seed, y: controller.kind, kind: line, where: {delay: c0.1}}
"""


def comparable(out):
    """The table without the columns that differ from run to run (wall clock, worker)."""
    import pyarrow.parquet as pq

    names = [n for n in pq.read_schema(out / "results.parquet").names
             if n not in pointmod.NONDETERMINISTIC]
    data = read_columns(out / "results.parquet", names)
    order = sorted(range(len(data["point"])), key=lambda i: data["point"][i])
    return {n: [data[n][i] for i in order] for n in names}


# -- spec -----------------------------------------------------------------------------------

def test_spec_grid_range_points_and_random_samples(tmp_path):
    p = write(tmp_path, """\
        base: thesis4-cdob
        grid:
          controller.kp: {start: 400, stop: 800, num: 3}
          seed: {start: 0, stop: 2, step: 1}
        points:
          - {controller.kind: cdob}
          - {controller.kind: smith, controller.smith_delay_s: 0.2}
        random:
          samples: 2
          seed: 7
          axes:
            controller.cdob_cutoff_rad_s: {log_uniform: [30, 300]}
        """)
    spec = load_spec(p)
    pts = list(spec.iter_points())
    assert spec.n_points == len(pts) == 3 * 3 * 2 * 2
    assert spec.columns == ("controller.kp", "seed", "controller.kind",
                            "controller.smith_delay_s", "controller.cdob_cutoff_rad_s")
    assert [pt.labels["controller.kp"] for pt in pts[::12]] == [400.0, 600.0, 800.0]
    assert pts[0].labels["seed"] == 0 and isinstance(pts[0].labels["seed"], int)
    assert pts[0].labels["controller.smith_delay_s"] is None
    assert pts[2].labels["controller.smith_delay_s"] == 0.2
    cutoffs = [pt.labels["controller.cdob_cutoff_rad_s"] for pt in pts[:2]]
    assert all(30 <= c <= 300 for c in cutoffs) and cutoffs[0] != cutoffs[1]
    # seeded: the same samples every time
    assert cutoffs == [pt.labels["controller.cdob_cutoff_rad_s"]
                       for pt in list(load_spec(p).iter_points())[:2]]


def test_unknown_axis_key_names_the_spec_line_before_anything_runs(tmp_path, capsys):
    p = write(tmp_path, """\
        base: thesis4-cdob
        grid:
          controller.kind: [cdob]
          controller.kpp: [1, 2]
        """)
    with pytest.raises(ConfigError) as info:
        from hil.sweep.spec import check_axes

        check_axes(load_spec(p))
    assert str(info.value).startswith(f"{p}:4: controller.kpp: unknown key; did you mean 'kp'")
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert f"{p}:4: controller.kpp" in err and "Traceback" not in err
    assert not (out / "results.csv").exists()


def test_bad_spec_structure_is_a_clear_error(tmp_path, capsys):
    p = write(tmp_path, """\
        base: thesis4-cdob
        gird:
          seed: [0]
        """)
    assert main(["sweep", str(p), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert f"{p}:2: gird: unknown key; did you mean 'grid'?" in err and "Traceback" not in err


@pytest.mark.parametrize("body, line, text", [
    ("grid:\n  controller.kp: [.nan, 3]\n", 3, "cannot be used"),
    ("grid:\n  controller.kp: {start: 0, stop: 1, num: 1000000000000}\n", 3, "range num"),
    ("grid:\n  when: {a: {controller.kp: 2024-01-01}}\n", 3, "cannot be used"),
    ("grid: [1, 2]\n", 2, "must map axis names"),
    ("grid:\n  seed: [0]\nrandom: {samples: 3, axes: {controller.kp: {uniform: [1, .inf]}}}\n",
     4, "finite bounds"),
    ("grid:\n  seed: [0]\n  drive.kind: [canopen]\n", 4, "direct backend"),
    ("grid:\n  seed: [0]\nplots:\n  - {metric: nope, x: seed, kind: line}\n", 5,
     "metric 'nope' is not a column"),
    ("set: {controller.kind: nope}\ngrid:\n  seed: [0]\n", 2, "must be one of"),
])
def test_bad_specs_are_exit_2_naming_the_line(tmp_path, capsys, body, line, text):
    p = write(tmp_path, "base: thesis4-cdob\n" + body)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{p}:{line}:" in err and text in err and "Traceback" not in err
    assert not (out / "results.csv").exists()


def test_a_combination_that_does_not_resolve_fails_before_any_point_runs(tmp_path):
    # each value is fine alone; forward without backward is not
    p = write(tmp_path, """\
        base: thesis4-cdob
        set: {duration_s: 0.5}
        grid:
          fwd:
            none: {controller.kind: cdob}
            split: {link.round_trip: null, link.forward: {kind: constant, delay_s: 0.1}}
        """)
    out = tmp_path / "out"
    with pytest.raises(ConfigError) as info:
        run_sweep(load_spec(p), out, Inline(), progress=False, plots=False)
    assert f"{p}:6:" in str(info.value) and "link.forward" in str(info.value)
    assert "(point 1: {'fwd': 'split'})" in str(info.value)
    assert not (out / "results.csv").exists()
    # the same through worker processes (the plan phase runs on the engine)
    pool = ProcessPool(1)
    try:
        with pytest.raises(ConfigError) as info:
            run_sweep(load_spec(p), out, pool, progress=False, plots=False)
    finally:
        pool.close()
    assert f"{p}:6:" in str(info.value) and "link.forward" in str(info.value)


# -- sweeps -------------------------------------------------------------------------------

def test_pool_sweep_streams_the_table_resumes_and_plots(tmp_path):
    spec_path = write(tmp_path, TINY)
    out = tmp_path / "out"
    res = run_on_pool(spec_path, out)
    assert (res.total, res.ran, res.skipped, res.errors) == (8, 8, 0, 0)
    table = rows(out)
    assert len(table) == 8 and len({r["point_id"] for r in table}) == 8
    by_kind = {}
    for r in table:
        by_kind.setdefault(r["controller.kind"], set()).add(r["outcome"])
    assert by_kind == {"cdob": {"completed"}, "none": {"safety_stop"}}
    assert all(float(r["metrics.tracking_rms_shifted_m"]) < 2e-3 for r in table
               if r["controller.kind"] == "cdob")
    parquet = read_columns(out / "results.parquet", ["point", "outcome", "seed"])
    assert sorted(parquet["point"]) == list(range(8))
    info = json.loads((out / SWEEP_JSON).read_text())
    assert info["status"] == "finished" and info["points"]["ran"] == 8
    assert info["versions"]["pyarrow"] and info["engine"]["workers"] == 2
    assert (out / "plots" / "tracking_rms_shifted_m-delay-controller_kind.png").stat().st_size
    assert (out / "plots" / "max_abs_x_m-seed-controller_kind-delay-c0_1.png").stat().st_size
    summary = (out / "summary.md").read_text()
    assert "| controller.kind \\ delay | c0.1 | c0.2 |" in summary and "✕2/2" in summary
    # rerun: nothing to do; one more seed: only the new points run
    res = run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    assert (res.ran, res.skipped) == (0, 8)
    spec_path.write_text(TINY.replace("seed: [0, 1]", "seed: [0, 1, 2]"))
    res = run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    assert (res.total, res.ran, res.skipped) == (12, 4, 8)
    assert len(rows(out)) == 12
    info = json.loads((out / SWEEP_JSON).read_text())
    assert [r["points"]["ran"] for r in info["earlier_runs"]] == [8, 0]
    assert len(read_columns(out / "results.parquet", ["point"])["point"]) == 12


def test_an_erroring_point_is_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch):
    import hil.session

    real = hil.session.Session

    def flaky(cfg, **kw):
        if cfg.seed == 1 and cfg.controller.kind == "cdob":
            raise RuntimeError("boom")
        return real(cfg, **kw)

    monkeypatch.setattr(hil.session, "Session", flaky)
    res = run_sweep(load_spec(write(tmp_path, TINY)), tmp_path / "out", Inline(),
                    progress=False, plots=False)
    assert (res.ran, res.errors) == (8, 2)
    errs = [r for r in rows(tmp_path / "out") if r["outcome"] == "error"]
    assert len(errs) == 2 and all(r["error"].startswith("RuntimeError: boom") for r in errs)


def test_run_point_turns_an_exception_into_an_error_row(monkeypatch):
    from hil.config import load_config
    from hil.scenarios import resolve

    cfg = load_config(resolve("thesis4-cdob"), ["duration_s=0.1"])

    class Broken:
        def __init__(self, *a, **k):
            raise OSError("disk full")

    monkeypatch.setattr("hil.session.Session", Broken)
    row = pointmod.run_point(cfg)
    assert row["outcome"] == "error" and row["error"].startswith("OSError: disk full")
    assert row["point_wall_s"] >= 0.0


def test_interrupted_sweep_keeps_its_rows_and_resumes(tmp_path, monkeypatch):
    spec_path = write(tmp_path, TINY)
    out = tmp_path / "out"
    real = pointmod.run_task
    calls = []

    def interrupting(t):
        calls.append(t[0])
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(t)

    monkeypatch.setattr(pointmod, "run_task", interrupting)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    assert len(rows(out)) == 3
    assert json.loads((out / SWEEP_JSON).read_text())["status"] == "interrupted"
    assert len(read_columns(out / "results.parquet", ["point"])["point"]) == 3
    # a half-written last line (a killed process) is cut off and its point runs again
    with open(out / "results.csv", "a") as fh:
        fh.write("99,deadbeef,abc,cdob")
    monkeypatch.setattr(pointmod, "run_task", real)
    res = run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    assert (res.ran, res.skipped) == (5, 3)
    assert sorted(int(r["point"]) for r in rows(out)) == list(range(8))


def crash_on_two(task):
    """A task function whose worker dies on task 2 (module level: workers import it)."""
    if task == 2:
        os._exit(3)
    return task * 10


def raise_on_three(task):
    if task == 3:
        raise ValueError("bad task")
    return task * 10


def test_process_pool_survives_a_dying_worker_and_a_raising_task():
    pool = ProcessPool(2)
    try:
        got = sorted(pool.run(crash_on_two, range(6), lambda t, why: ("lost", t, why)),
                     key=str)
        assert [g for g in got if not isinstance(g, tuple)] == [0, 10, 30, 40, 50]
        lost = [g for g in got if isinstance(g, tuple)]
        assert len(lost) == 1 and lost[0][1] == 2 and "died" in lost[0][2]
        got = list(pool.run(raise_on_three, range(5), lambda t, why: ("lost", t, why)))
        assert sorted(g for g in got if not isinstance(g, tuple)) == [0, 10, 20, 40]
        assert [g[1:] for g in got if isinstance(g, tuple)] == [(3, "ValueError: bad task")]
    finally:
        pool.close()


def times_ten(task):
    return task * 10


class _BreaksAtSubmit:
    """A process pool executor whose ``submit`` raises BrokenProcessPool at its ``at``-th call,
    as a real one does when it has noticed a dead worker between a wait and the next submit
    (a race a busy host makes likely)."""

    def __init__(self, real, at: int) -> None:
        self.real, self.at, self.calls = real, at, 0

    def submit(self, *args, **kwargs):
        from concurrent.futures.process import BrokenProcessPool

        self.calls += 1
        if self.calls == self.at:
            raise BrokenProcessPool("a child process terminated abruptly")
        return self.real.submit(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.real, name)


@pytest.mark.parametrize("at", [2, 5, 8])
def test_process_pool_takes_a_pool_broken_at_submit(at):
    """A pool found broken by submit() (first parts or a refill): the tasks not yet run go
    through the fresh-pool isolation like those of a pool found broken by a result; none is
    lost or run twice."""

    class Flaky(ProcessPool):
        made = 0

        def _fresh(self):
            real = super()._fresh()
            Flaky.made += 1
            if Flaky.made == 1:
                self._pool = _BreaksAtSubmit(real, at)
            return self._pool

    pool = Flaky(2)
    try:
        got = list(pool.run(times_ten, range(12), lambda t, why: ("lost", t, why)))
        assert sorted(got) == [10 * t for t in range(12)]
        assert Flaky.made >= 2  # the broken pool was replaced
    finally:
        pool.close()


def test_dask_cluster_gives_the_same_table_as_the_process_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    from hil.sweep.engines import DaskCluster

    spec = load_spec(write(tmp_path, TINY))
    pool = ProcessPool(2)
    try:
        run_sweep(spec, tmp_path / "pool", pool, progress=False, plots=False)
    finally:
        pool.close()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        engine = DaskCluster(cluster.scheduler_address, inflight=3)
        try:
            res = run_sweep(spec, tmp_path / "dask", engine, progress=False, plots=False)
        finally:
            engine.close()
    assert res.ran == 8 and res.errors == 0
    assert comparable(tmp_path / "dask") == comparable(tmp_path / "pool")


def _echo_task(task):
    return task


def test_dask_keys_never_repeat_between_the_plan_and_the_points():
    """A sweep calls engine.run() twice (the plan, then the points). Each call counted its task
    keys from 0, and a key the scheduler still held from the plan handed the points its old
    result: once in about eight loaded runs, ``ValueError: too many values to unpack`` (a
    plan result read as a point's row). Keys are the engine's now, every one new."""
    distributed = pytest.importorskip("distributed")
    from hil.sweep.engines import DaskCluster

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        engine = DaskCluster(cluster.scheduler_address, inflight=2)
        keys: list[str] = []
        submit = engine.client.submit

        def recording_submit(*args, **kwargs):
            keys.append(kwargs["key"])
            return submit(*args, **kwargs)

        engine.client.submit = recording_submit  # type: ignore[method-assign]
        try:
            first = sorted(engine.run(_echo_task, [("plan", i) for i in range(5)], None))
            second = sorted(engine.run(_echo_task, [("point", i) for i in range(5)], None))
        finally:
            engine.close()
    assert first == [("plan", i) for i in range(5)]
    assert second == [("point", i) for i in range(5)]  # its own results, none of the plan's
    assert len(keys) == 10 and len(set(keys)) == 10, keys


def test_cli_sweep_end_to_end(tmp_path, capsys):
    p = write(tmp_path, TINY.replace("seed: [0, 1]", "seed: [0]"))
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "1", "--quiet",
                 "--set", "controller.kp=800", "--record"]) == 0
    text = capsys.readouterr().out
    assert "tiny: 4 points, 4 run, 0 done before, 2 safety stops, 0 errors" in text
    assert len(list((out / "points").glob("*/run.json"))) == 4
    info = json.loads((out / SWEEP_JSON).read_text())
    assert 'controller.kp=800' in info["extra_overrides"]
    assert main(["sweep", str(p), "--out", str(out), "--workers", "-1"]) == 2
    # other axes into the same table: refused, the table untouched
    capsys.readouterr()
    other = write(tmp_path, TINY.split("plots:")[0].replace("seed: [0, 1]", "controller.kp: [800]"),
                  "other.yaml")
    assert main(["sweep", str(other), "--out", str(out), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "was written with other columns" in err and "--fresh" in err
    assert len(rows(out)) == 4
