"""Recordings: samples.csv / diagnostics.csv / run.json written by the Recorder and a Session."""
import json
import math

import numpy as np
import pytest

from drivers.protocol.drive import DriveTimeout
from hil._cycle import ALL_COLUMNS, COLUMNS, EXTRA_COLUMNS
from hil.config import load_config
from hil.recorder import Recorder, read_samples, sanitize, write_json_atomic
from hil.session import RECORD_ROWS, Session
from virtual_servo.direct import DirectDrive

HEADER = ("t,x_ref,v_ref,x,v,x_fb,x_pred,u,u_f,y_f,d_cdob,rtt_true,rtt_est,est_r,f_applied,"
          "f_dis,f_ext,f_ext_est")


def strict_json(path):
    def no_constant(name):
        raise AssertionError(f"non-strict JSON constant {name} in {path}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=no_constant)


def _rec(n, seed=0):
    rng = np.random.default_rng(seed)
    shape = (n, len(ALL_COLUMNS))
    rec = rng.normal(0, 1, shape) * 10.0 ** rng.integers(-7, 3, shape)
    rec[:, 0] = np.arange(n) * 1e-3
    rec[::7, 11] = np.nan  # missing values are empty fields
    return rec


def test_recorder_round_trip(tmp_path):
    rec = _rec(300)
    r = Recorder(tmp_path)
    r.open({"name": "unit", "x": math.nan})
    meta = strict_json(tmp_path / "run.json")
    assert meta["outcome"] == "running" and meta["x"] is None
    r.append(rec, 0, 120)
    r.append(rec, 120, 300)
    r.close({"name": "unit", "outcome": "completed", "bad": [math.inf, 1.0]})
    assert (tmp_path / "samples.csv").read_text().split("\n")[0] == HEADER
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated and meta["outcome"] == "completed" and meta["bad"] == [None, 1.0]
    for j, name in enumerate(ALL_COLUMNS):
        got, want = cols[name], rec[:, j]
        assert np.array_equal(np.isnan(got), np.isnan(want)), name
        ok = ~np.isnan(want)
        assert np.allclose(got[ok], want[ok], rtol=5e-9, atol=0), name  # 9 significant digits
    kept = r.columns()  # read back from the recording: nothing is kept in memory
    assert np.allclose(kept["x"], rec[:, ALL_COLUMNS.index("x")], rtol=5e-9, atol=0)
    diag_header = (tmp_path / "diagnostics.csv").read_text().split("\n")[0]
    assert diag_header == ",".join(("t",) + EXTRA_COLUMNS)


def test_recorder_ring_buffer_wraps(tmp_path):
    rec = _rec(64)
    r = Recorder(tmp_path)
    r.open({})
    # cycles 50..140 of a 64-row ring: rows 50..63, 0..63, 0..12
    r.append(rec, 50, 141)
    r.close({"outcome": "completed"})
    cols, _, _ = read_samples(tmp_path)
    rows = np.arange(50, 141) % 64
    assert np.allclose(cols["t"], rec[rows, 0], rtol=5e-9)


def test_recorder_without_directory_keeps_columns():
    r = Recorder(None)
    r.open({})
    r.append(_rec(10), 0, 10)
    r.close({})
    assert r.columns()["t"].size == 10


def test_sanitize_and_atomic_json(tmp_path):
    data = {"a": math.nan, "b": {"c": [1.0, -math.inf, (2.0, math.nan)]}, "d": "x"}
    assert sanitize(data) == {"a": None, "b": {"c": [1.0, None, [2.0, None]]}, "d": "x"}
    write_json_atomic(tmp_path / "run.json",
                      sanitize(data) | {"n": np.int64(3), "f": np.float64(0.5)})
    got = strict_json(tmp_path / "run.json")
    assert got["n"] == 3 and got["f"] == 0.5
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "x.json", {"a": math.nan})


def _complete_recording(tmp_path, scenario, n=2, extra=()):
    cfg = load_config(scenario(n), ["duration_s=0.3", *extra])
    res = Session(cfg, out_dir=tmp_path).run()
    return cfg, res


@pytest.mark.parametrize("how", ["running", "no_json", "cut_line"])
def test_truncated_recording_detected(tmp_path, scenario, how):
    _complete_recording(tmp_path, scenario)
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated and cols["t"].size == 300
    samples = tmp_path / "samples.csv"
    if how == "running":
        meta["outcome"] = "running"
        (tmp_path / "run.json").write_text(json.dumps(meta))
        rows = 300
    elif how == "no_json":
        (tmp_path / "run.json").unlink()
        rows = 300
    else:
        text = samples.read_text()
        samples.write_text(text[: len(text) - 25])  # cut mid-line
        rows = 299
    cols, _, truncated = read_samples(tmp_path)
    assert truncated
    assert cols["t"].size == rows and np.all(np.isfinite(cols["t"]))
    assert np.allclose(cols["t"], np.arange(rows) * 1e-3, atol=1e-12)


def test_session_recording_contents(tmp_path, scenario):
    cfg, res = _complete_recording(tmp_path, scenario)
    assert res.outcome == "completed" and res.exit_code == 0
    lines = (tmp_path / "samples.csv").read_text().splitlines()
    assert lines[0] == HEADER and len(lines) == 301
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated
    meta = strict_json(tmp_path / "run.json")
    assert meta["outcome"] == "completed" and meta["stop_reason"] == ""
    assert meta["cycles"] == 300 and meta["sample_time_s"] == 0.001
    assert meta["config"]["controller"]["kind"] == "smith"
    assert meta["columns"] == list(ALL_COLUMNS)
    assert meta["versions"]["numpy"] == np.__version__
    assert np.allclose(cols["t"], np.arange(300) * 1e-3, atol=1e-12)
    # x_ref is the configured sine; the first echo arrives after the 0.2 s round trip
    assert np.allclose(cols["x_ref"], 0.01 * np.sin(np.pi * cols["t"]), atol=1e-10)
    rtt = cols["rtt_true"]
    assert np.isnan(rtt[:200]).all()
    assert np.allclose(rtt[201:], 0.2, atol=1e-12)
    assert res.columns["x"].size == 300


def test_session_longer_than_record_buffer(tmp_path, scenario):
    # more cycles than the in-memory ring (RECORD_ROWS): every row reaches the disk once, in order
    n = RECORD_ROWS + 2500
    cfg = load_config(scenario(4), [f"duration_s={n * 1e-3}", "recording.flush_interval_s=1.0"])
    res = Session(cfg, out_dir=tmp_path).run()
    assert res.outcome == "completed" and res.summary["cycles"] == n
    cols, _, truncated = read_samples(tmp_path)
    assert not truncated and cols["t"].size == n
    assert np.allclose(np.diff(cols["t"]), 1e-3, atol=1e-9)
    assert np.allclose(cols["x"], res.columns["x"], rtol=5e-9, atol=1e-15)


def test_safety_stop_recording(tmp_path, scenario):
    cfg = load_config(scenario(1), ["duration_s=2"])
    res = Session(cfg, out_dir=tmp_path).run()
    assert res.outcome == "safety_stop" and res.exit_code == 3
    assert res.stop_reason.startswith("soft_position_limit")
    meta = strict_json(tmp_path / "run.json")
    cols, _, truncated = read_samples(tmp_path)
    assert not truncated
    assert cols["t"].size == meta["cycles"] < 2000
    assert abs(cols["x"][-1]) > 0.05  # the row that tripped the limit is recorded
    assert cols["f_applied"][-1] == 0.0  # and its force was set to zero


class _DyingDrive(DirectDrive):
    """Direct drive that stops answering after ``after`` samples."""

    def __init__(self, *a, after, **kw):
        super().__init__(*a, **kw)
        self.after = after

    def _sample(self):
        if self.cycles >= self.after:
            raise DriveTimeout("no feedback")
        return super()._sample()


def test_drive_error_ends_run_safely(tmp_path, scenario):
    cfg = load_config(scenario(2), ["duration_s=1"])
    base = DirectDrive.from_config(cfg)
    drive = _DyingDrive(base.plant, cfg.sample_time_s, cfg.safety.force_limit_N, after=123)
    res = Session(cfg, out_dir=tmp_path, drive=drive).run()
    assert res.outcome == "safety_stop" and res.stop_reason.startswith("drive_timeout")
    assert not drive.enabled and not drive.is_open
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated and meta["outcome"] == "safety_stop"
    assert cols["t"].size == 123


def test_deterministic_runs(scenario):
    cfg = load_config(scenario(4), ["duration_s=1", "link.jitter_s=0.002",
                                    "link.loss_probability=0.05", "plant.force_noise_N=0.1",
                                    "seed=5"])
    a = Session(cfg).run().columns
    b = Session(cfg).run().columns
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    c = Session(load_config(scenario(4), ["duration_s=1", "link.jitter_s=0.002",
                                          "plant.force_noise_N=0.1", "seed=6"])).run().columns
    assert not np.array_equal(a["x"], c["x"])


def test_columns_constant():
    assert ",".join(COLUMNS) == HEADER


# -- flat memory: block tables, online metrics ---------------------------------------------
def _samples_bytes(d):
    return (d / "samples.csv").read_bytes() + (d / "diagnostics.csv").read_bytes()


@pytest.mark.parametrize("extra", [
    ("controller.kind=smith_adaptive", "link.round_trip.kind=sine", "link.round_trip.offset_s=0.2",
     "link.round_trip.amplitude_s=0.05", "link.round_trip.frequency_hz=0.3"),
    ("link.jitter_s=0.001", "link.loss_probability=0.05", "seed=4"),
])
def test_block_size_does_not_change_the_run(tmp_path, scenario, monkeypatch, extra):
    # the reference and delays come from a ring table refilled a block at a time, and the
    # record ring is flushed in pieces: a run in many small blocks (sizes that do not divide
    # the run nor each other) is byte for byte the run evaluated as one block
    import hil.loop_params as params_mod
    import hil.session as session_mod

    overrides = ["duration_s=3.3", "recording.flush_interval_s=0.05", *extra]
    runs = {}
    for name, block, rows in (("one", 10 ** 6, 1 << 15), ("many", 257, 1000)):
        monkeypatch.setattr(params_mod, "INPUT_BLOCK_CYCLES", block)
        monkeypatch.setattr(session_mod, "RECORD_ROWS", rows)
        out = tmp_path / name
        res = Session(load_config(scenario(2), overrides), out_dir=out).run()
        assert res.outcome == "completed", res.stop_reason
        runs[name] = (res, _samples_bytes(out))
    assert runs["one"][1] == runs["many"][1]
    for key in ("tracking_rms_m", "tracking_rms_shifted_m", "max_abs_x_m"):
        assert runs["one"][0].summary[key] == pytest.approx(runs["many"][0].summary[key],
                                                            rel=1e-12)


def test_input_table_keeps_history(scenario):
    s = Session(load_config(scenario(2), ["duration_s=2"]))
    core = s.core
    assert core.history >= 200  # the 0.2 s round trip, in cycles
    for _ in range(1500):
        core.cycle(0.0, 0.0, True, 0.0)
    for k in (1499, 1499 - core.history):
        xr, vr, fwd, bwd = core.input_row(k)
        assert xr == pytest.approx(0.01 * math.sin(math.pi * k * 1e-3), abs=1e-15)
        assert fwd == bwd == 0.1
    with pytest.raises(IndexError):
        core.input_row(core.filled)


def test_online_metrics_equal_whole_run_metrics(tmp_path, scenario):
    from hil import metrics

    cfg = load_config(scenario(4), ["duration_s=2", "recording.flush_interval_s=0.01"])
    res = Session(cfg, out_dir=tmp_path).run()
    cols, _, _ = read_samples(tmp_path)
    whole = metrics.tracking_metrics(cols, cfg.sample_time_s)
    for key, v in whole.items():
        assert res.summary["metrics"][key] == pytest.approx(v, rel=1e-7), key  # 9 digits on disk
    est = metrics.estimator_metrics(cols, cfg.sample_time_s)
    assert res.summary["estimator"]["first_valid_s"] == est["first_valid_s"]


def test_quantile_sketch_close_to_numpy():
    from hil.metrics import QuantileSketch

    rng = np.random.default_rng(1)
    v = np.concatenate([rng.exponential(2e-4, 100_000), np.zeros(5000), [0.3]])
    q = QuantileSketch()
    for part in np.array_split(v, 17):
        q.add(part)
    for p in (0.0, 50.0, 95.0, 99.0, 99.9, 100.0):
        assert q.percentile(p) == pytest.approx(np.percentile(v, p), rel=2e-3, abs=1e-12), p
    z = QuantileSketch()
    z.add(np.zeros(10))
    assert z.percentile(99.0) == 0.0 and math.isnan(QuantileSketch().percentile(50.0))


# -- parquet ---------------------------------------------------------------------------------
def test_parquet_recorder_round_trip_exact(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    import hil.recorder

    monkeypatch.setattr(hil.recorder, "PARQUET_ROW_GROUP", 128)
    rec = _rec(300)
    r = Recorder(tmp_path, "parquet")
    r.open({"name": "unit"})
    r.append(rec, 0, 120)
    r.append(rec, 120, 300)
    r.close({"name": "unit", "outcome": "completed"})
    assert not (tmp_path / "samples.csv").exists()
    assert pq.ParquetFile(tmp_path / "samples.parquet").num_row_groups == 3  # 128, 128, 44
    cols, meta, truncated = read_samples(tmp_path)
    assert not truncated and meta["outcome"] == "completed"
    for j, name in enumerate(ALL_COLUMNS):
        assert np.array_equal(cols[name], rec[:, j], equal_nan=True), name


def test_parquet_session_matches_csv_session(tmp_path, scenario):
    cfg = load_config(scenario(4), ["duration_s=1.2", "recording.flush_interval_s=0.1"])
    csv = Session(cfg, out_dir=tmp_path / "csv").run()
    cfg_p = load_config(scenario(4), ["duration_s=1.2", "recording.flush_interval_s=0.1",
                                      "recording.format=parquet"])
    par = Session(cfg_p, out_dir=tmp_path / "pq").run()
    a, _, _ = read_samples(tmp_path / "csv")
    b, meta, truncated = read_samples(tmp_path / "pq")
    assert not truncated and meta["config"]["recording"]["format"] == "parquet"
    for name in ALL_COLUMNS:
        assert np.allclose(a[name], b[name], rtol=5e-9, atol=1e-300, equal_nan=True), name
    assert np.array_equal(par.columns["x"], b["x"])
    assert csv.summary["tracking_rms_m"] == pytest.approx(par.summary["tracking_rms_m"],
                                                          rel=1e-14)


def test_parquet_killed_before_footer_is_a_clear_error(tmp_path, monkeypatch):
    import hil.recorder
    from hil.recorder import RecordingError

    monkeypatch.setattr(hil.recorder, "PARQUET_ROW_GROUP", 32)
    r = Recorder(tmp_path, "parquet")
    r.open({"name": "unit"})
    r.append(_rec(100), 0, 100)
    # as a SIGKILL leaves it: row groups written, no footer (the writer is never closed)
    data = (tmp_path / "samples.parquet").read_bytes()
    (tmp_path / "copy").mkdir()
    (tmp_path / "copy" / "samples.parquet").write_bytes(data)
    with pytest.raises(RecordingError, match="no parquet footer"):
        read_samples(tmp_path / "copy")
    r.close({"outcome": "completed"})


def test_read_samples_decimates_with_min_max(tmp_path):
    rec = _rec(10_000)
    rec[:, ALL_COLUMNS.index("x")] = 0.0
    rec[4321, ALL_COLUMNS.index("x")] = 7.0  # a one-sample spike survives decimation
    r = Recorder(tmp_path)
    r.open({})
    r.append(rec, 0, 10_000)
    r.close({"outcome": "completed"})
    from hil.recorder import read_recording

    got = read_recording(tmp_path, max_rows=500)
    assert got.rows == 10_000 and got.bucket > 1
    assert got.columns["x"].size <= 520 and got.columns["x"].max() == 7.0
    assert got.columns["t"][0] == 0.0 and got.columns["t"][-1] == pytest.approx(9.999)
    assert got.columns["rtt_corr"].size == got.columns["t"].size  # diagnostics alike


# -- the CSV number format ------------------------------------------------------------------
_POW10 = [10.0 ** (i - 20) for i in range(40)]


def _p10_as_written(n):
    """10^n as the formatter has always taken it: a table for n in [-20, 20), 1.0 multiplied or
    divided by 10.0 |n| times beyond."""
    if -20 <= n < 20:
        return _POW10[n + 20]
    r = 1.0
    for _ in range(abs(n)):
        r = r * 10.0 if n > 0 else r / 10.0
    return r


_P10_REF = {n: _p10_as_written(n) for n in range(-320, 340)}


def _format_as_written(v):
    """The formatter as it was first written, in Python's doubles (the same IEEE operations
    and libm's log10): the reference the compiled formatter must match byte for byte."""
    if not math.isfinite(v):
        return ""
    if v == 0.0:
        return "0"
    sign = "-" if v < 0.0 else ""
    v = abs(v)
    e = math.floor(math.log10(v))
    m = int(v * _P10_REF[8 - e] + 0.5)
    if m >= 1000000000:
        e += 1
        m = int(v * _P10_REF[8 - e] + 0.5)
    elif m < 100000000:
        e -= 1
        m = int(v * _P10_REF[8 - e] + 0.5)
    d = str(m)
    assert len(d) == 9
    nd = len(d.rstrip("0")) or 1
    if -5 <= e < 9:
        if e >= 0:
            out = d[:e + 1] + ("." + d[e + 1:nd] if nd > e + 1 else "")
        else:
            out = "0." + "0" * (-e - 1) + d[:nd]
    else:
        out = d[0] + ("." + d[1:nd] if nd > 1 else "") + f"e{e}"
    return sign + out


def _formatter_cases(n, seed=1):
    """Doubles the formatter meets in recordings and at its edges: random bit patterns,
    log-uniform magnitudes, powers of ten and their neighbours, near powers of ten (within ulps
    and within 1e-9), rounding ties
    and carries (9.999999995), the plain/scientific bounds 1e-5 and 1e9, integers,
    milliseconds; each with its negative."""
    rng = np.random.default_rng(seed)
    p = 10.0 ** rng.integers(-300, 309, n).astype(float)
    ties = np.array([float(f"{a}5e{b}") for a, b in zip(rng.integers(10 ** 8, 10 ** 9, n // 20),
                                                         rng.integers(-14, 14, n // 20))])
    bounds = np.array([1e-5, 1e9, 1e-4, 1e8, 1.0, 10.0])[:, None] * (
        1.0 + rng.uniform(-1e-8, 1e-8, (6, n // 20)))
    exact = np.array([float(f"1e{k}") for k in range(-300, 309)])  # 1.0, 0.1, 1e-6, ...
    v = np.concatenate([
        exact, np.nextafter(exact, 0.0), np.nextafter(exact, np.inf),
        rng.integers(0, 2 ** 64, n, dtype=np.uint64).view(np.float64),
        10.0 ** rng.uniform(-300, 308.25, n),
        10.0 ** rng.uniform(-12, 12, n),
        p + rng.integers(-64, 65, n) * np.spacing(p),
        p * (1.0 + rng.uniform(-1e-9, 1e-9, n)),
        ties, bounds.ravel(),
        10.0 ** rng.integers(-8, 12, n) * rng.integers(1, 10, n) * (1 - rng.uniform(0, 1e-8, n)),
        rng.integers(-10 ** 12, 10 ** 12, n // 4).astype(float),
        rng.integers(0, 10 ** 7, n // 4) * 1e-3,
        [9.999999995, 9.9999999949999, 99999999.95, 999999999.5, 999999999.4999, 1e-5,
         9.9999999999e-6, 1e9, 1e22, 1e23, 1.7976931348623157e308, 1e-300, 0.1, 1e-7],
    ])
    v = v[np.isfinite(v) & ~(np.abs(v) < 1e-300)]  # those: test_tiny_values_...
    return np.concatenate([v, -v])


def test_formatter_writes_what_it_always_wrote():
    from hil._csvfmt import format_rows

    v = _formatter_cases(130_000)
    assert v.size > 1_500_000
    got = format_rows(np.ascontiguousarray(v[:, None]), 0, v.size, 1).decode().split("\n")
    assert got.pop() == ""
    want = [_format_as_written(x) for x in v.tolist()]
    bad = [(x, g, w) for x, g, w in zip(v.tolist(), got, want) if g != w]
    assert not bad, f"{len(bad)} values written differently, e.g. {bad[:5]}"
    back = np.array([float(g) for g in got])
    assert np.all(np.abs(back - v) <= 5e-9 * np.abs(v))  # 9 significant digits


def test_formatter_edge_values():
    from hil._csvfmt import format_value

    assert [format_value(x) for x in (0.0, -0.0, math.nan, math.inf, -math.inf)] == \
        ["0", "0", "", "", ""]
    assert [format_value(x) for x in (1.5, -2.25e-7, 1e-5, 9.9999999999e-6, 1e9, 999999999.4999,
                                      9.999999995, 123456789012.0, 0.001, 1e22)] == \
        ["1.5", "-2.25e-7", "0.00001", "0.00001", "1e9", "999999999", "10", "1.23456789e11",
         "0.001", "1e22"]


def test_tiny_values_take_correctly_rounded_digits():
    # below about 1e-300 the written power of ten overflows: glibc's digits ("%.8e") instead
    from hil._csvfmt import format_value

    rng = np.random.default_rng(3)
    v = np.concatenate([10.0 ** rng.uniform(-323.5, -300, 20_000),
                        rng.integers(1, 2 ** 52, 20_000, dtype=np.uint64).view(np.float64),
                        [5e-324, 2.2250738585072014e-308, 1e-301, 1e-310]])
    v = np.concatenate([v, -v])
    for x in v.tolist():
        mant, exp = f"{x:.8e}".split("e")
        mant = mant.rstrip("0").rstrip(".")
        assert format_value(x) == f"{mant}e{int(exp)}", x


def test_format_rows_and_columns_are_the_joined_values():
    from hil._csvfmt import format_columns, format_into, format_rows, format_value

    rec = _rec(500, seed=5)
    rec[3, 4] = np.inf
    rec[7, 2] = -0.0
    rows = [",".join(format_value(x) for x in row[:18]) + "\n" for row in rec.tolist()]
    assert format_rows(rec, 0, 500, 18).decode() == "".join(rows)
    assert format_rows(rec, 100, 137, 18).decode() == "".join(rows[100:137])
    assert format_rows(rec, 5, 5, 18) == b""
    cols = [0, 20, 19, 24]
    gathered = np.ascontiguousarray(rec[:, cols])
    assert format_columns(rec, 10, 400, cols) == format_rows(gathered, 10, 400, len(cols))
    buf, idx = bytearray(), np.array(cols, dtype=np.intp)
    n = format_into(buf, rec, 0, 500, idx)
    m = format_into(buf, rec, 0, 3, idx)  # the buffer is reused: only its start is written
    assert bytes(buf[:m]) == format_rows(gathered, 0, 3, len(cols)) and n > m
    with pytest.raises(IndexError):
        format_columns(rec, 0, 10, [len(ALL_COLUMNS)])
    with pytest.raises(IndexError):
        format_rows(rec, 0, 501, 18)
