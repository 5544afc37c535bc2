"""Verbs pointed at the wrong thing (issue 21): ``hil run --out`` into a sweep's results
directory, ``hil probe`` on a bilateral scenario; each a one-line error, exit 2."""
from __future__ import annotations

import pytest

from hil.cli.main import main


def cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "internal error" not in err, err
    return code, out, err


@pytest.mark.parametrize("marker", ["sweep.json", "results.csv", "results.parquet"])
@pytest.mark.parametrize("force", [[], ["--force"]])
def test_run_into_a_sweeps_directory_is_refused(capsys, tmp_path, marker, force):
    (tmp_path / marker).write_text("x\n")
    code, _, err = cli(capsys, "run", "thesis2-smith-right-delay", "--quiet", "--no-plots",
                       "--set", "duration_s=0.2", "--out", str(tmp_path), *force)
    assert code == 2 and "sweep" in err and marker in err, err
    assert not (tmp_path / "samples.csv").exists()
    assert (tmp_path / marker).read_text() == "x\n"


def test_bilateral_run_into_a_sweeps_directory_is_refused(capsys, tmp_path):
    (tmp_path / "sweep.json").write_text("{}\n")
    code, _, err = cli(capsys, "run", "bilateral1-no-delay", "--quiet", "--no-plots",
                       "--set", "duration_s=0.2", "--out", str(tmp_path))
    assert code == 2 and "sweep" in err, err


def test_probe_on_a_bilateral_scenario_names_its_drive_files(capsys):
    code, _, err = cli(capsys, "probe", "bilateral1-no-delay-canopen")
    assert code == 2, err
    assert "bilateral" in err and "hil probe" in err and "unknown key" not in err, err
    assert err.count(".yaml") >= 2 and len(err.strip().splitlines()) == 1, err


def test_identify_on_a_bilateral_scenario_names_its_drive_files(capsys, tmp_path):
    code, _, err = cli(capsys, "identify", "bilateral1-no-delay", "--out", str(tmp_path / "i"))
    assert code == 2 and "bilateral" in err and "hil identify" in err, err
    assert "unknown key" not in err and not (tmp_path / "i").exists()


@pytest.mark.parametrize("verb", ["probe", "identify"])
@pytest.mark.parametrize("what", ["", "nosuch-scenario", "."])
def test_probe_and_identify_on_no_file_still_say_so(capsys, verb, what):
    code, _, err = cli(capsys, verb, what)
    assert code == 2 and "bilateral" not in err, err
