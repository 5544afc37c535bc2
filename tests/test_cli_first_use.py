"""What users of Python command lines expect of ``hil`` (issue 21, first use): ``--version``,
``python -m hil``, ``-v``/``-q`` before or after the verb, shell completion."""
import logging
import os
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from hil.cli.main import _log_level, build_parser, main

HIL = str(Path(sys.executable).with_name("hil"))


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"hil {version('smith-hil')}"


def test_python_dash_m_hil():
    r = subprocess.run([sys.executable, "-m", "hil", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"hil {version('smith-hil')}", r.stderr
    r = subprocess.run([sys.executable, "-m", "hil", "check", "thesis2-smith-right-delay"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("ok: thesis2"), r.stderr


@pytest.mark.parametrize(("argv", "level"), [
    (["check", "x"], logging.WARNING),
    (["-v", "check", "x"], logging.INFO),
    (["check", "x", "-v"], logging.INFO),
    (["-v", "check", "x", "-v"], logging.DEBUG),
    (["check", "x", "-vv"], logging.DEBUG),
    (["-q", "check", "x"], logging.ERROR),
    (["check", "x", "-q"], logging.ERROR),
    (["run", "x", "-q"], logging.ERROR),
    (["run", "x", "--quiet"], logging.ERROR),
    (["sweep", "x", "-q"], logging.ERROR),
])
def test_verbosity_before_or_after_the_verb(argv, level):
    args = build_parser().parse_args(argv)
    args.quiet = bool(getattr(args, "quiet", False) or args.quiet_top)
    assert _log_level(args) == level


def test_quiet_before_the_verb_turns_the_progress_line_off(capsys, tmp_path):
    code = main(["-q", "run", "thesis2-smith-right-delay", "--set", "duration_s=0.05",
                 "--no-plots", "--out", str(tmp_path / "r")])
    assert code == 0
    assert capsys.readouterr().err == ""


def test_shell_completion(tmp_path):
    out = tmp_path / "completions"
    env = dict(os.environ, _ARGCOMPLETE="1", _ARGCOMPLETE_IFS="\n", COMP_LINE="hil sc",
               COMP_POINT="6", COMP_TYPE="9", _ARGCOMPLETE_STDOUT_FILENAME=str(out))
    r = subprocess.run([HIL], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_text().split() == ["scenarios"], out.read_text()
    env["COMP_LINE"] = "hil run --can"
    env["COMP_POINT"] = str(len(env["COMP_LINE"]))
    subprocess.run([HIL], env=env, capture_output=True, text=True, timeout=120)
    assert "--can-log" in out.read_text()


ROOT = Path(__file__).resolve().parent.parent


def test_check_names_a_drive_file_as_a_drive_file(capsys):
    code = main(["check", str(ROOT / "configs/drives/virtual-servo-hub.yaml")])
    out = capsys.readouterr().out
    assert code == 0
    assert out.startswith("ok: drive file ") and "CANopen node 5 on socketcand:can0" in out
    assert "controller" not in out  # not a scenario with defaults filled in


def test_check_refuses_a_bad_drive_file(capsys, tmp_path):
    bad = tmp_path / "drive.yaml"
    bad.write_text(f"include: {ROOT}/configs/drives/virtual-servo-tcp.yaml\n"
                   "drive: {baudrate: -5}\n")
    code = main(["check", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and "drive.baudrate" in err and str(bad) in err, err


def test_check_of_a_scenario_is_unchanged(capsys):
    assert main(["check", "thesis4-cdob"]) == 0
    assert capsys.readouterr().out.startswith("ok: thesis4-cdob: cdob controller")


def test_run_summary_gives_the_shifted_tracking_figure_first_labelled(capsys, tmp_path):
    """The headline figure is the one run.json, docs/results and the README tables call
    tracking_rms_shifted_m; the unshifted one beside it, labelled."""
    import json

    out = tmp_path / "r"
    assert main(["run", "thesis7-self-correcting-sine", "-q", "--no-plots", "--set",
                 "duration_s=2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    m = json.loads((out / "run.json").read_text())
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith("tracking rms")]
    assert lines == [
        f"tracking rms {m['tracking_rms_shifted_m'] * 1e3:.3f} mm, shifted by the "
        f"forward delay (as in the tables)",
        f"tracking rms {m['tracking_rms_m'] * 1e3:.3f} mm, unshifted (x - x_ref)"]


def test_one_rule_for_paths_on_the_command_line(capsys, monkeypatch):
    """--drive FILE and --set drives.master=FILE are both relative to the working directory
    (a YAML file's own paths: to its folder)."""
    monkeypatch.chdir(ROOT)
    rel = "configs/drives/direct-thesis-motor.yaml"
    assert main(["check", "thesis2-smith-right-delay", "--drive", rel]) == 0
    assert main(["check", "bilateral1-no-delay", "--set", f"drives.master={rel}"]) == 0
    assert main(["check", "bilateral1-no-delay", "--set",
                 f"drives={{master: {rel}, slave: {rel}}}"]) == 0
    monkeypatch.chdir(ROOT / "configs")
    code = main(["check", "bilateral1-no-delay", "--set", f"drives.master={rel}"])
    err = capsys.readouterr().err
    assert code == 2 and str(ROOT / "configs" / rel) in err, err  # from here, not the scenario


@pytest.mark.parametrize("verb", ["run", "check", "probe", "identify"])
def test_help_says_the_paths_rule(capsys, verb):
    with pytest.raises(SystemExit):
        main([verb, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "relative to the working directory" in text
    if verb in ("probe", "identify"):
        assert "drive YAML file" in text and "scenario name" not in text
