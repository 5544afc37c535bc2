"""recording.format: mcap (single-axis, bilateral, sweep points), parquet for bilateral runs,
and hil export: MCAP files read back with the mcap library, every channel and every message
checked against the CSV recording of the same session."""
from __future__ import annotations

import csv
import json
import textwrap

import numpy as np
import pytest

from hil.bilateral import COLUMNS as BIL_COLUMNS
from hil.cli.main import main
from hil.recorder import read_recording

mcap_reader = pytest.importorskip("mcap.reader")

SINGLE = "thesis9b-contact-sine"  # contact: every column of the recording moves
BILATERAL = "bilateral8-force-self-correcting"


def run(tmp_path, scenario, fmt, name, *extra):
    out = tmp_path / name
    code = main(["run", scenario, "--out", str(out), "--quiet", "--no-plots",
                 "--set", "duration_s=1.5", "--set", f"recording.format={fmt}", *extra])
    assert code in (0, 3)
    return out


def read_csv(path):
    """A CSV recording file: column -> list of float (NaN where empty), as written."""
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        cols = {h: [] for h in header}
        for row in r:
            for h, v in zip(header, row):
                cols[h].append(float(v) if v else np.nan)
    return cols


def read_mcap_file(path):
    """(channel topic -> (schema, channel, [(log_time, decoded message)]), metadata)."""
    with open(path, "rb") as fh:
        reader = mcap_reader.make_reader(fh)
        summary = reader.get_summary()
        topics: dict = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = topics.setdefault(channel.topic, (schema, channel, []))
            entry[2].append((message.log_time, json.loads(message.data)))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return topics, meta, summary


def check_against_csv(mcap_path, csv_cols, run_json):
    """Every sample channel holds one message per CSV row whose values equal the CSV's
    (null where the CSV is empty), logged at t in ns; /events starts and stops."""
    topics, meta, summary = read_mcap_file(mcap_path)
    n = len(csv_cols["t"])
    assert n > 100
    seen = set()
    sample_topics = [t for t in topics if t != "/events"]
    assert "/samples" in sample_topics and "/estimator" in sample_topics
    for topic in sample_topics:
        schema, channel, msgs = topics[topic]
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        props = json.loads(schema.data)["properties"]
        assert len(msgs) == n, topic
        keys = list(msgs[0][1])
        assert keys[0] == "t" and set(keys) == set(props)
        for name in keys:
            assert "[" in props[name]["description"]  # the unit
        for i, (log_time, m) in enumerate(msgs):
            assert log_time == int(round(csv_cols["t"][i] * 1e9))
            for name in keys:
                want = csv_cols[name][i]
                got = m[name]
                if np.isnan(want):
                    assert got is None, (topic, name, i)
                else:
                    assert got == want, (topic, name, i, got, want)
        seen.update(keys)
    assert seen == set(csv_cols)  # every column of the recording on some channel
    events = [m for _, m in topics["/events"][2]]
    assert [e["event"] for e in events] == ["start", "stop"]
    assert events[-1]["outcome"] == run_json["outcome"]
    assert events[-1]["stop_reason"] == run_json["stop_reason"]
    assert json.loads(meta["run"]["run.json"])["outcome"] == run_json["outcome"]
    assert summary is not None and summary.statistics.message_count == n * len(sample_topics) + 2


def test_single_axis_mcap_equals_csv(tmp_path):
    a = run(tmp_path, SINGLE, "csv", "csv")
    b = run(tmp_path, SINGLE, "mcap", "mcap")
    cols = read_csv(a / "samples.csv")
    diag = read_csv(a / "diagnostics.csv")
    cols.update({k: v for k, v in diag.items() if k != "t"})
    assert {p.name for p in b.iterdir()} == {"samples.mcap", "run.json"}
    run_json = json.loads((b / "run.json").read_text())
    check_against_csv(b / "samples.mcap", cols, run_json)
    topics, _, _ = read_mcap_file(b / "samples.mcap")
    assert set(topics) == {"/samples", "/estimator", "/status", "/events"}
    # read back by the recorder (hil plot, hil report) equal to the CSV
    rec = read_recording(b)
    assert not rec.truncated and rec.rows == len(cols["t"])
    for name, v in cols.items():
        np.testing.assert_array_equal(rec.columns[name], np.array(v), err_msg=name)


def test_bilateral_mcap_and_parquet_equal_csv(tmp_path):
    a = run(tmp_path, BILATERAL, "csv", "csv")
    b = run(tmp_path, BILATERAL, "mcap", "mcap")
    c = run(tmp_path, BILATERAL, "parquet", "parquet")
    cols = read_csv(a / "samples.csv")
    check_against_csv(b / "samples.mcap", cols, json.loads((b / "run.json").read_text()))
    topics, _, _ = read_mcap_file(b / "samples.mcap")
    assert set(topics) == {"/samples", "/estimator", "/events"}
    assert (c / "samples.parquet").is_file() and not (c / "samples.csv").exists()
    rec = read_recording(c, known=BIL_COLUMNS)
    assert rec.rows == len(cols["t"])
    for name, v in cols.items():  # parquet exact, the CSV 9 significant digits
        np.testing.assert_allclose(rec.columns[name], np.array(v), rtol=5e-9, atol=1e-300,
                                   err_msg=name)
    # the plot reads the parquet and the MCAP recordings
    from hil.bilateral_session import plot_bilateral

    assert plot_bilateral(c)[0].is_file() and plot_bilateral(b)[0].is_file()


def test_export_round_trips(tmp_path, capsys):
    a = run(tmp_path, SINGLE, "csv", "csv")
    original = {f: (a / f).read_bytes() for f in ("samples.csv", "diagnostics.csv")}
    assert main(["export", str(a), "--to", "mcap"]) == 0
    assert "exported:" in capsys.readouterr().out
    cols = read_csv(a / "samples.csv")
    cols.update({k: v for k, v in read_csv(a / "diagnostics.csv").items() if k != "t"})
    check_against_csv(a / "samples.mcap", cols, json.loads((a / "run.json").read_text()))
    # mcap -> csv elsewhere gives the same CSV bytes; mcap -> parquet the same values
    m = tmp_path / "only-mcap"
    m.mkdir()
    (m / "samples.mcap").write_bytes((a / "samples.mcap").read_bytes())
    (m / "run.json").write_bytes((a / "run.json").read_bytes())
    assert main(["export", str(m), "--to", "csv", "--out", str(tmp_path / "back")]) == 0
    for f, data in original.items():
        assert (tmp_path / "back" / f).read_bytes() == data, f
    assert main(["export", str(m), "--to", "parquet"]) == 0
    rec = read_recording(m)  # parquet first now
    for name, v in cols.items():
        np.testing.assert_array_equal(rec.columns[name], np.array(v), err_msg=name)


def test_export_bad_input(tmp_path, capsys):
    a = run(tmp_path, SINGLE, "csv", "csv")
    capsys.readouterr()
    assert main(["export", str(a), "--to", "csv"]) == 2
    assert "is the recording itself" in capsys.readouterr().err
    assert main(["export", str(a), "--to", "mcap"]) == 0
    assert main(["export", str(a), "--to", "mcap"]) == 2
    err = capsys.readouterr().err
    assert "exists; add --force" in err and len(err.strip().splitlines()) == 1
    assert main(["export", str(a), "--to", "mcap", "--force"]) == 0
    assert main(["export", str(tmp_path / "nothing"), "--to", "mcap"]) == 2
    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert main(["export", str(tmp_path / "empty"), "--to", "mcap"]) == 2
    err = capsys.readouterr().err
    assert "not a recording directory" in err and "Traceback" not in err


def test_truncated_mcap_reads_what_is_complete(tmp_path):
    b = run(tmp_path, SINGLE, "mcap", "mcap", "--set", "duration_s=6")
    data = (b / "samples.mcap").read_bytes()
    (b / "samples.mcap").write_bytes(data[:len(data) * 2 // 3])  # a killed writer's file
    rec = read_recording(b)
    full = json.loads((b / "run.json").read_text())["cycles"]
    assert rec.truncated and rec.warnings
    assert 0 < rec.rows < full
    t = rec.columns["t"]
    np.testing.assert_allclose(t, np.arange(t.size) * 1e-3, atol=1e-9)
    (b / "samples.mcap").write_bytes(data[:40])
    with pytest.raises(ValueError, match="no readable MCAP messages"):
        read_recording(b)


def test_sweep_points_recorded_as_mcap(tmp_path, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text(textwrap.dedent("""\
        name: tinymcap
        base: thesis4-cdob
        set: {duration_s: 0.3, recording.format: mcap}
        grid:
          seed: [0, 1]
        """))
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet",
                 "--record", "--no-plots"]) == 0
    files = sorted((out / "points").glob("*/samples.mcap"))
    assert len(files) == 2
    for f in files:
        topics, _, _ = read_mcap_file(f)
        assert len(topics["/samples"][2]) == json.loads((f.parent / "run.json").read_text())[
            "cycles"]


def test_realtime_mcap_has_every_cycle(tmp_path):
    """In real time the MCAP rows are written a few at a time (hil.session.MCAP_FLUSH_*): the
    file still holds one message per cycle and topic, in order."""
    b = run(tmp_path, SINGLE, "mcap", "rt", "--realtime", "--set", "duration_s=1")
    meta = json.loads((b / "run.json").read_text())
    topics, _, _ = read_mcap_file(b / "samples.mcap")
    for topic in ("/samples", "/estimator", "/status"):
        msgs = topics[topic][2]
        assert len(msgs) == meta["cycles"]
        times = [ns for ns, _ in msgs]
        assert times == sorted(times)
        assert all(ns == int(round(m["t"] * 1e9)) for ns, m in msgs)
