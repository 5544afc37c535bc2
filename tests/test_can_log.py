"""``hil run --can-log FILE``: a log python-can cannot write is refused before any session opens
(issue 21 E14), and a bilateral scenario with CANopen drives logs each drive's frames."""
import importlib.util
import sys
from pathlib import Path

import pytest

from hil.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
INPROCESS = str(ROOT / "configs/drives/virtual-servo-inprocess.yaml")


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is not None,
                    reason="asammdf installed: python-can writes .mf4 here")
def test_mf4_without_asammdf_is_refused_before_the_session(capsys, tmp_path):
    out = tmp_path / "rec"
    code, _, err = run_cli(capsys, "run", "thesis2-smith-right-delay", "--quiet", "--no-plots",
                           "--set", "duration_s=0.3", "--drive", INPROCESS,
                           "--can-log", str(tmp_path / "frames.mf4"), "--out", str(out))
    assert code == 2, err
    assert "--can-log" in err and ".mf4" in err and "Traceback" not in err
    assert not out.exists(), "a refused run left a recording directory behind"
    assert not (tmp_path / "frames.mf4").exists()


def test_help_offers_only_formats_that_can_be_written(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = capsys.readouterr().out
    assert ".asc" in text
    if importlib.util.find_spec("asammdf") is None:
        assert ".mf4" not in text


def test_gz_log_checked_as_its_format(capsys, tmp_path):
    out = tmp_path / "rec"
    code, _, err = run_cli(capsys, "run", "thesis2-smith-right-delay", "--quiet", "--no-plots",
                           "--set", "duration_s=0.05", "--drive", INPROCESS,
                           "--can-log", str(tmp_path / "frames.asc.gz"), "--out", str(out))
    assert code == 0, err
    assert (tmp_path / "frames.asc.gz").stat().st_size > 0


@pytest.mark.slow
def test_bilateral_can_log_one_file_per_canopen_drive(capsys, tmp_path):
    out = tmp_path / "rec"
    log = tmp_path / "frames.asc"
    code, stdout, err = run_cli(capsys, "run", "bilateral1-no-delay-canopen", "--no-plots",
                                "--set", "duration_s=0.2", "--can-log", str(log),
                                "--out", str(out))
    assert code == 0, err
    for role, node in (("master", 5), ("slave", 6)):
        f = tmp_path / f"frames.{role}.asc"
        text = f.read_text()
        # the node's own TPDO1 (0x180 + node id) is in its log
        assert f"{0x180 + node:X}" in text.upper(), f"{f} lacks node {node}'s TPDO1"
        assert str(f) in stdout


def test_bilateral_can_log_without_canopen_drives_is_refused(capsys, tmp_path):
    code, _, err = run_cli(capsys, "run", "bilateral1-no-delay", "--no-plots",
                           "--set", "duration_s=0.2", "--can-log", str(tmp_path / "f.asc"),
                           "--out", str(tmp_path / "rec"))
    assert code == 2
    assert "--can-log" in err and "master" in err and "slave" in err
    assert not (tmp_path / "rec").exists()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
