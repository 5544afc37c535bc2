"""``hil run --drive``: the drive file replaces the scenario's include; its own keys still apply."""
import json

from hil.cli.main import main
from hil.config import load_config
from hil.scenarios import resolve


def test_drive_file_replaces_the_include_and_keeps_scenario_keys():
    cfg = load_config(resolve("thesis9a-contact-constant"), ["drive.node_id=7"],
                      drive_file="configs/drives/virtual-servo-inprocess.yaml")
    assert cfg.drive.kind == "canopen" and cfg.drive.node_id == 7
    assert cfg.plant.contact.enabled  # from the scenario itself
    assert cfg.robot.dob_cutoff_rad_s == 300.0  # from the drive file's own include


def test_run_with_a_can_drive_file(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "thesis6-self-correcting-constant", "--drive",
               "configs/drives/virtual-servo-inprocess.yaml", "--set", "duration_s=1.5",
               "--set", "drive.bus.channel=cli-drive-test", "--no-plots", "--quiet",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    meta = json.loads((out / "run.json").read_text())
    assert meta["drive"] == "canopen" and meta["outcome"] == "completed"
    assert meta["drive_stats"]["cycles"] == 1500


def test_missing_drive_file_is_bad_input(capsys):
    rc = main(["run", "thesis6-self-correcting-constant", "--drive", "nope.yaml"])
    assert rc == 2
    assert "--drive: file not found: nope.yaml" in capsys.readouterr().err
