"""hil sweep over bilateral scenarios: every bilateral key an axis, the same engines, the
bilateral metrics as columns, resume, errors naming the key (docs/sweeps.md)."""
from __future__ import annotations

import json
import textwrap

import pytest
from _sweep_files import rows, run_on_pool, write

from hil.cli.main import main
from hil.config import ConfigError
from hil.scenarios import scenario_dir
from hil.sweep.engines import Inline, ProcessPool
from hil.sweep.runner import SWEEP_JSON, run_sweep
from hil.sweep.spec import check_axes, load_spec

SPEC = """\
name: tiny-bilateral
base: bilateral5a-self-correcting-constant
set: {duration_s: 5.2, operator.probe: {amplitude_m: 0.0005, frequency_hz: 2.0}}
grid:
  bilateral.compensation: [cdob, smith]
  delay:
    c0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
    c0.2: {link.round_trip: {kind: constant, delay_s: 0.2}}
  operator.hand_stiffness_N_per_m: [1000.0]
plots:
  - {metric: force_tracking_rms_N, x: delay, y: bilateral.compensation}
"""

#: columns a bilateral table must hold (the bilateral metrics of run.json)
BILATERAL_COLUMNS = ("metrics.force_tracking_rms_N", "metrics.force_tracking_rel_rms",
                     "metrics.position_tracking_rms_m", "metrics.felt_stiffness_N_per_m",
                     "metrics.felt_stiffness_error", "metrics.free_motion_damping_Ns_per_m",
                     "metrics.peak_contact_force_N", "metrics.max_penetration_m",
                     "metrics.contact_force_error_rel", "metrics.first_valid_s")


def test_bilateral_sweep_on_the_pool_has_the_bilateral_columns_and_resumes(tmp_path):
    spec_path = write(tmp_path, SPEC)
    out = tmp_path / "out"
    res = run_on_pool(spec_path, out)
    assert (res.total, res.ran, res.skipped, res.errors) == (4, 4, 0, 0)
    table = rows(out)
    assert len(table) == 4
    for name in BILATERAL_COLUMNS:
        assert name in table[0], name
    for r in table:
        assert r["outcome"] in ("completed", "safety_stop")
        assert float(r["metrics.simulated_s"]) > 0
    done = [r for r in table if r["outcome"] == "completed"]
    assert done, "no bilateral point completed"
    for r in done:  # the operator pushed into the wall and the probe was fitted
        assert float(r["metrics.peak_contact_force_N"]) > 1.0
        assert r["metrics.felt_stiffness_N_per_m"] != ""
        assert float(r["metrics.force_tracking_rms_N"]) >= 0.0
    info = json.loads((out / SWEEP_JSON).read_text())
    assert info["status"] == "finished" and info["engine"]["workers"] == 2
    assert (out / "plots" / "force_tracking_rms_N-delay-bilateral_compensation.png").stat().st_size
    assert "| bilateral.compensation \\ delay | c0.1 | c0.2 |" in (out / "summary.md").read_text()
    # resume: nothing to do; one more hand stiffness: only its points run
    res = run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    assert (res.ran, res.skipped) == (0, 4)
    spec_path.write_text(textwrap.dedent(SPEC).replace("[1000.0]", "[1000.0, 300.0]"))
    res = run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    assert (res.total, res.ran, res.skipped) == (8, 4, 4)
    assert len(rows(out)) == 8


def test_bilateral_points_equal_hil_run(tmp_path):
    """A sweep point is the session `hil run` runs: the same metrics."""
    from hil.bilateral import load_bilateral
    from hil.bilateral_session import run_bilateral

    spec_path = write(tmp_path, SPEC)
    out = tmp_path / "out"
    run_sweep(load_spec(spec_path), out, Inline(), progress=False, plots=False)
    row = next(r for r in rows(out) if r["bilateral.compensation"] == "cdob"
               and r["delay"] == "c0.2")
    direct = run_bilateral(load_bilateral(
        scenario_dir() / "bilateral5a-self-correcting-constant.yaml",
        ["duration_s=5.2", "operator.probe={amplitude_m: 0.0005, frequency_hz: 2.0}",
         "bilateral.compensation=cdob", "link.round_trip={kind: constant, delay_s: 0.2}"]))
    m = direct.summary["metrics"]
    assert row["outcome"] == direct.outcome
    assert float(row["metrics.force_tracking_rms_N"]) == pytest.approx(m["force_tracking_rms_N"])
    assert float(row["metrics.felt_stiffness_N_per_m"]) == pytest.approx(
        m["felt_stiffness_N_per_m"])


@pytest.mark.parametrize("axis, key", [
    ("bilateral.kpp: [1, 2]", "bilateral.kpp"),
    ("operator.hand_stifness_N_per_m: [300.0]", "operator.hand_stifness_N_per_m"),
    ("controller.kp: [900]", "controller"),
])
def test_a_wrong_bilateral_key_names_the_key_and_the_line(tmp_path, capsys, axis, key):
    p = write(tmp_path, f"""\
        base: bilateral5a-self-correcting-constant
        grid:
          bilateral.compensation: [cdob]
          {axis}
        """)
    with pytest.raises(ConfigError) as info:
        check_axes(load_spec(p))
    assert str(info.value).startswith(f"{p}:4: {key}: unknown key")
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{p}:4: {key}" in err and "Traceback" not in err
    assert not (out / "results.csv").exists()


def test_a_bad_bilateral_value_names_the_key(tmp_path, capsys):
    p = write(tmp_path, """\
        base: bilateral5a-self-correcting-constant
        grid:
          bilateral.compensation: [cdob, smith_magic]
        """)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{p}:3: bilateral.compensation" in err and "Traceback" not in err


def test_drive_files_of_a_sweep_axis_are_relative_to_the_spec(tmp_path):
    drive = (scenario_dir().parent / "drives" / "direct-thesis-motor.yaml").read_text()
    (tmp_path / "drives").mkdir()
    (tmp_path / "drives" / "heavy.yaml").write_text(drive.replace("mass_kg: 0.5", "mass_kg: 0.6"))
    p = write(tmp_path, """\
        base: bilateral1-no-delay
        set: {duration_s: 1.0}
        grid:
          drives.slave: [drives/heavy.yaml]
        """)
    out = tmp_path / "out"
    res = run_sweep(load_spec(p), out, Inline(), progress=False, plots=False)
    assert res.ran == 1 and res.errors == 0, rows(out)[0]["error"]


def test_bilateral_sweep_on_dask_gives_the_pool_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    import pyarrow.parquet as pq

    from hil.sweep import point as pointmod
    from hil.sweep.engines import DaskCluster
    from hil.sweep.table import read_columns

    def comparable(out):
        names = [n for n in pq.read_schema(out / "results.parquet").names
                 if n not in pointmod.NONDETERMINISTIC]
        data = read_columns(out / "results.parquet", names)
        order = sorted(range(len(data["point"])), key=lambda i: data["point"][i])
        return {n: [data[n][i] for i in order] for n in names}

    spec = load_spec(write(tmp_path, SPEC.replace("duration_s: 5.2", "duration_s: 2.0")))
    pool = ProcessPool(2)
    try:
        run_sweep(spec, tmp_path / "pool", pool, progress=False, plots=False)
    finally:
        pool.close()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        engine = DaskCluster(cluster.scheduler_address, inflight=3)
        try:
            res = run_sweep(spec, tmp_path / "dask", engine, progress=False, plots=False)
        finally:
            engine.close()
    assert res.ran == 4 and res.errors == 0
    assert comparable(tmp_path / "dask") == comparable(tmp_path / "pool")


def test_set_drive_files_are_relative_to_the_scenario_as_in_hil_run(tmp_path, capsys):
    p = write(tmp_path, """\
        base: bilateral1-no-delay
        set: {duration_s: 0.5}
        grid:
          bilateral.kp: [900.0]
        """)
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "0", "--quiet", "--no-plots",
                 "--set", "drives.slave=../drives/direct-thesis-motor.yaml"]) == 0, \
        capsys.readouterr().err
    assert rows(out)[0]["outcome"] == "completed"
