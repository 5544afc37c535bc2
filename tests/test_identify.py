"""``hil identify``: the identification recovers the virtual servo's configured mass, bias force
(mean, ripple amplitude and period) and friction (viscous, Coulomb) within 5 %, on several
parameter sets; its guards stop the run with the drive disabled; bad input exits 2."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from hil.cli.main import main
from hil.config import load_config
from hil.identify import IdentifyOptions, run_identification
from hil.session import open_drive

ROOT = Path(__file__).resolve().parent.parent
DIRECT = str(ROOT / "configs/drives/direct-thesis-motor.yaml")
CAN = str(ROOT / "configs/drives/virtual-servo-inprocess.yaml")

#: name -> plant overrides (the configured truth)
PARAMETER_SETS = {
    "thesis-motor": {"mass_kg": 0.5, "bias_force_N": 1.5, "bias_ripple_N": 0.3,
                     "bias_ripple_period_m": 0.02, "viscous_Ns_per_m": 2.0, "coulomb_N": 0.4},
    "heavy-negative-bias": {"mass_kg": 1.2, "bias_force_N": -2.0, "bias_ripple_N": 0.5,
                            "bias_ripple_period_m": 0.015, "viscous_Ns_per_m": 5.0,
                            "coulomb_N": 0.8},
    "light-noisy": {"mass_kg": 0.3, "bias_force_N": 0.8, "bias_ripple_N": 0.2,
                    "bias_ripple_period_m": 0.03, "viscous_Ns_per_m": 1.0, "coulomb_N": 0.2,
                    "force_noise_N": 0.02},
}
CHECKED = ("mass_kg", "bias_force_N", "bias_ripple_N", "bias_ripple_period_m",
           "viscous_Ns_per_m", "coulomb_N")


def identify(cfg, **opts):
    return run_identification(
        open_drive(cfg), sample_time_s=cfg.sample_time_s, mass_guess_kg=cfg.robot.mass_kg,
        min_position_m=cfg.safety.min_position_m, max_position_m=cfg.safety.max_position_m,
        watchdog_cycles=cfg.safety.watchdog_cycles, opts=IdentifyOptions(**opts))


@pytest.mark.parametrize("name", sorted(PARAMETER_SETS))
def test_recovers_the_configured_plant_within_5_percent(name):
    truth = PARAMETER_SETS[name]
    cfg = load_config(DIRECT, [f"plant.{k}={v}" for k, v in truth.items()])
    res = identify(cfg)
    assert res.outcome == "completed", res.reason
    for key in CHECKED:
        got = res.params[key].value
        assert got == pytest.approx(truth[key], rel=0.05), (key, got, truth[key])
        assert res.params[key].std > 0


def test_cli_writes_yaml_json_and_plots(tmp_path, capsys):
    out = tmp_path / "id"
    rc = main(["identify", DIRECT, "--set", "plant.coulomb_N=0.3", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    for f in ("identify.yaml", "identify.json", "bias.png", "friction.png", "mass.png"):
        assert (out / f).stat().st_size > 0
    doc = yaml.safe_load((out / "identify.yaml").read_text())
    assert doc["robot"]["mass_kg"] == pytest.approx(0.5, rel=0.05)
    assert doc["robot"]["rfob"]["bias_force_N"] == pytest.approx(1.5, rel=0.05)
    assert doc["plant"]["coulomb_N"] == pytest.approx(0.3, rel=0.05)
    # the written sections are a valid config: a session can include them
    cfg = load_config(str(out / "identify.yaml"))
    assert cfg.robot.rfob.viscous_Ns_per_m == pytest.approx(2.0, rel=0.05)
    assert "against the configured plant" in text


def test_force_limit_stop_disables_the_drive():
    cfg = load_config(DIRECT)
    drive = open_drive(cfg)
    res = run_identification(
        drive, sample_time_s=cfg.sample_time_s, mass_guess_kg=cfg.robot.mass_kg,
        min_position_m=cfg.safety.min_position_m, max_position_m=cfg.safety.max_position_m,
        watchdog_cycles=cfg.safety.watchdog_cycles,
        opts=IdentifyOptions(force_limit_N=0.5))  # below the 1.5 N bias: saturates
    assert res.outcome == "safety_stop"
    assert "force limit" in res.reason or "following error" in res.reason
    assert not drive.enabled and not drive.is_open
    assert not res.params


def test_cli_safety_stop_exit_3(tmp_path, capsys):
    rc = main(["identify", DIRECT, "--force-limit", "0.5", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 3, out
    assert "safety stop" in out and "drive disabled" in out
    assert not (tmp_path / "identify.yaml").exists()


@pytest.mark.parametrize("args, named", [
    (["--stroke", "0.2"], "soft limits"),
    (["--force-limit", "80"], "safety.force_limit_N"),
    (["--speeds", "0.1,x"], "--speeds"),
    (["--set", "plant.mass_kg=-1"], "plant.mass_kg"),
])
def test_bad_input_exit_2(tmp_path, capsys, args, named):
    rc = main(["identify", DIRECT, "--out", str(tmp_path), *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert named in err


def test_recovers_the_plant_over_canopen(request):
    """The same run through the CiA 402 master and the virtual servo node (in-process bus):
    per-mille force steps and the SYNC/PDO cycle do not move the estimates past 5 %."""
    truth = PARAMETER_SETS["heavy-negative-bias"]
    cfg = load_config(CAN, [f"plant.{k}={v}" for k, v in truth.items()]
                      + [f"drive.bus.channel=id-{request.node.name}"])
    res = identify(cfg)
    assert res.outcome == "completed", res.reason
    for key in CHECKED:
        assert res.params[key].value == pytest.approx(truth[key], rel=0.05), key


class _Wrapped:
    """A drive whose cycles go stale or are interrupted after ``after`` samples."""

    def __init__(self, drive, after: int, what: str) -> None:
        self._d, self._after, self._what, self._n = drive, after, what, 0

    def __getattr__(self, name):
        return getattr(self._d, name)

    def sample(self):
        fb = self._d.sample()
        self._n += 1
        if self._n > self._after:
            if self._what == "interrupt":
                raise KeyboardInterrupt
            fb.fresh = False
        return fb


def _run(drive, cfg):
    return run_identification(
        drive, sample_time_s=cfg.sample_time_s, mass_guess_kg=cfg.robot.mass_kg,
        min_position_m=cfg.safety.min_position_m, max_position_m=cfg.safety.max_position_m,
        watchdog_cycles=cfg.safety.watchdog_cycles, opts=IdentifyOptions())


def test_watchdog_stop_disables_the_drive():
    cfg = load_config(DIRECT)
    inner = open_drive(cfg)
    res = _run(_Wrapped(inner, 500, "stale"), cfg)
    assert res.outcome == "safety_stop"
    assert res.reason == f"watchdog: no fresh feedback for {cfg.safety.watchdog_cycles} cycles"
    assert not inner.enabled and not inner.is_open


def test_interrupt_disables_the_drive_and_propagates():
    cfg = load_config(DIRECT)
    inner = open_drive(cfg)
    with pytest.raises(KeyboardInterrupt):
        _run(_Wrapped(inner, 300, "interrupt"), cfg)
    assert not inner.enabled and not inner.is_open


@pytest.mark.parametrize("args, named", [
    (["--excitation-time", "1e9"], "--excitation-time"),
    (["--excitation-time", "inf"], "--excitation-time"),
    (["--excitation-time", "nan"], "--excitation-time"),
    (["--excitation-time", "0.01"], "--excitation-time"),
    (["--speeds", "1e308"], "--speeds"),
    (["--speeds", "inf"], "--speeds"),
    (["--speeds", "nan"], "--speeds"),
    (["--speeds", "1e-9"], "--speeds"),
    (["--speeds", ",".join(["0.1"] * 5000)], "--speeds"),
    (["--stroke", "1e-300"], "--stroke"),
    (["--stroke", "nan"], "--stroke"),
    (["--center", "nan"], "--center"),
    (["--center=-inf"], "--center"),
    (["--excitation", "1e308"], "--excitation"),
    (["--excitation", "nan"], "--excitation"),
    (["--force-limit", "nan"], "--force-limit"),
    (["--force-limit", "inf"], "--force-limit"),
    (["--set", "sample_time_s=1e-6"], "cycles"),
])
def test_every_argument_is_bounded_one_line_exit_2(tmp_path, capsys, args, named):
    """E7: an argument out of its bounds is a one-line error naming it (exit 2), before the
    drive is opened (no ArrayMemoryError, OverflowError or numpy message)."""
    rc = main(["identify", DIRECT, "--out", str(tmp_path / "id"), *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert named in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "id").exists()


def test_out_holding_an_identification_is_refused_without_force(tmp_path, capsys):
    """E8: a second identification into one --out is refused (exit 2, the first kept), and
    replaces it with --force; a file of the user's of another name is kept."""
    out = tmp_path / "id"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    (out / "identify.yaml").write_text("robot: {mass_kg: 1.0}\n")
    rc = main(["identify", DIRECT, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "identify.yaml" in err and "--force" in err, err
    assert (out / "identify.yaml").read_text() == "robot: {mass_kg: 1.0}\n"
    (out / "mass.png").write_bytes(b"old plot")
    (out / "identify.yaml").unlink()
    assert main(["identify", DIRECT, "--out", str(out)]) == 2  # a plot alone is one too
    capsys.readouterr()
    assert main(["identify", DIRECT, "--out", str(out), "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine\n"
    assert yaml.safe_load((out / "identify.yaml").read_text())["robot"]["mass_kg"] > 0
    assert (out / "mass.png").read_bytes() != b"old plot"
