"""A sweep's journal (results.csv) under hostile damage, and the sweep CLI's bounds (issue 21):
a damaged journal is refused in one line and never cut beyond its half-written last line; a
foreign file is refused before anything is written to it."""
from __future__ import annotations

import textwrap

import pytest

from hil.cli.main import main
from hil.sweep.engines import Inline
from hil.sweep.runner import run_sweep
from hil.sweep.spec import load_spec
from hil.sweep.table import TableMismatch, read_journal

TINY = """\
name: tiny
base: thesis4-cdob
set: {duration_s: 0.2}
grid:
  controller.kind: [cdob, none]
  seed: [0, 1]
"""


def spec_file(tmp_path, text=TINY):
    p = tmp_path / "spec.yaml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture(scope="module")
def journal(tmp_path_factory):
    """The bytes of a finished 4-point sweep's results.csv."""
    tmp = tmp_path_factory.mktemp("journal")
    run_sweep(load_spec(spec_file(tmp)), tmp / "out", Inline(), progress=False, plots=False)
    return (tmp / "out" / "results.csv").read_bytes()


def sweep_cli(capsys, tmp_path, *extra):
    code = main(["sweep", str(spec_file(tmp_path)), "--out", str(tmp_path / "out"),
                 "--workers", "0", "--quiet", "--no-plots", *extra])
    out, err = capsys.readouterr()
    return code, err + out


def test_non_utf8_bytes_mid_journal_are_refused_in_one_line(tmp_path, capsys, journal):
    """E2: 300 random bytes in the middle of the journal: exit 2 naming the file and line,
    no traceback, the journal untouched."""
    lines = journal.splitlines(keepends=True)
    damaged = b"".join(lines[:2]) + bytes(range(128, 256)) * 2 + bytes(44) + b"".join(lines[2:])
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(damaged)
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "results.csv" in err and "line 3" in err and "UTF-8" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "out" / "results.csv").read_bytes() == damaged


def test_a_row_with_the_wrong_field_count_is_refused(tmp_path, capsys, journal):
    lines = journal.splitlines(keepends=True)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(b"".join(lines[:2]) + b"1,2,3\n"
                                                   + b"".join(lines[2:]))
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "line 3" in err and "fields" in err and "Traceback" not in err, err


def test_a_cell_of_the_wrong_type_is_refused(tmp_path, capsys, journal):
    """A row whose point number is not a number: the Parquet copy refuses it (exit 2)."""
    lines = journal.splitlines(keepends=True)
    bad = b"x" + lines[1][lines[1].index(b","):]
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(lines[0] + bad + b"".join(lines[2:]))
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "results.csv" in err and "Traceback" not in err, err
    assert not (tmp_path / "out" / ".plan.tmp").exists()


def test_foreign_csv_without_final_newline_is_refused_untouched(tmp_path, capsys):
    """E3: a results.csv that is not a sweep's keeps its last line when refused."""
    (tmp_path / "out").mkdir()
    foreign = b"name,value\nalice,1\nbob,2"
    (tmp_path / "out" / "results.csv").write_bytes(foreign)
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "not a sweep's table" in err, err
    assert (tmp_path / "out" / "results.csv").read_bytes() == foreign


def test_all_nul_file_is_refused_untouched(tmp_path):
    """E3: an all-NUL results.csv is not a sweep's table; it is not wiped."""
    p = tmp_path / "results.csv"
    p.write_bytes(bytes(4096))
    with pytest.raises(TableMismatch):
        read_journal(p)
    assert p.read_bytes() == bytes(4096)


def test_a_long_nul_tail_is_cut_at_the_last_newline_only(tmp_path, journal):
    """E3: 1.1 MiB of NUL after the last row (a crash mid-write) is cut, every finished row
    kept (it was truncated to 0 bytes when the last 1 MiB held no newline)."""
    p = tmp_path / "results.csv"
    p.write_bytes(journal + bytes(1_100_000))
    header, done = read_journal(p)
    assert p.read_bytes() == journal
    assert header is not None and len(done) == journal.count(b"\n") - 1


def test_a_resume_after_a_nul_tail_runs_nothing_again(tmp_path, capsys, journal):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(journal + bytes(1_100_000))
    code, text = sweep_cli(capsys, tmp_path)
    assert code == 0 and "0 run, 4 done before" in text, text
    assert (tmp_path / "out" / "results.csv").read_bytes() == journal


def test_header_without_newline_is_a_journal_with_no_rows(tmp_path, journal):
    p = tmp_path / "results.csv"
    p.write_bytes(journal.splitlines()[0])
    header, done = read_journal(p)
    assert (header, done) == (None, set()) and p.read_bytes() == b""
