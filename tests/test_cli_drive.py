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


# -- the servo and hub verbs: bad input is one line and exit 2, a lost bus a clean stop ----------
import os  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

from virtual_servo.testing import HIL, ROOT, servo_process  # noqa: E402

HUB_DRIVE = "configs/drives/virtual-servo-hub.yaml"
TCP_DRIVE = "configs/drives/virtual-servo-tcp.yaml"


@pytest.fixture
def busy_port():
    """A loopback port with a listener on it."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    yield s.getsockname()[1]
    s.close()


def one_error_line(err: str, *words: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], err


def test_hub_on_a_port_in_use_is_bad_input(busy_port, capsys):
    assert main(["hub", "--port", str(busy_port)]) == 2
    one_error_line(capsys.readouterr().err, "hil hub: error:", f"127.0.0.1:{busy_port}",
                   "port already in use")


def test_servo_hub_on_a_port_in_use_is_bad_input(busy_port, capsys):
    assert main(["servo", HUB_DRIVE, "--hub", "--hub-port", str(busy_port)]) == 2
    one_error_line(capsys.readouterr().err, "hil servo: error: --hub:", "port already in use")


def test_serial_servo_on_a_non_loopback_host_is_bad_input(capsys):
    assert main(["servo", TCP_DRIVE, "--set", "drive.port=socket://192.0.2.7:5000"]) == 2
    one_error_line(capsys.readouterr().err, "hil servo: error: drive.port", "loopback only")


def test_serial_servo_on_a_port_in_use_is_bad_input(busy_port, capsys):
    assert main(["servo", TCP_DRIVE, "--set", f"drive.port=socket://127.0.0.1:{busy_port}"]) == 2
    one_error_line(capsys.readouterr().err, "hil servo: error: drive.port", "in use")


def test_servo_help_names_a_drive_file(capsys):
    with pytest.raises(SystemExit):
        main(["servo", "--help"])
    out = capsys.readouterr().out
    assert "DRIVE.yaml" in out and "drive file" in out and "scenario" not in out


@pytest.mark.slow
def test_servo_stops_cleanly_when_its_hub_goes_away():
    hub = subprocess.Popen([HIL, "hub", "--port", "0"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        line = hub.stdout.readline()
        assert line.startswith("hub listening on 127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1])
        with servo_process(HUB_DRIVE, "--set", f"drive.bus.options.port={port}") as servo:
            hub.kill()
            hub.wait(10)
            rc = servo.proc.wait(20)  # it notices within a few of its 0.2 s checks
    finally:
        if hub.poll() is None:
            hub.kill()
        hub.wait(10)
        hub.stdout.close()
    assert rc == 3, servo.output
    assert "lost" in servo.output and "Traceback" not in servo.output


@pytest.mark.slow
@pytest.mark.parametrize("kill_after_rows", [200, 1500])
def test_session_ends_in_a_safety_stop_when_the_hub_servo_is_killed(tmp_path, kill_after_rows):
    """The servo runs the hub: SIGKILL takes both away, the session sees a reset or closed
    connection (or a failed write) wherever it is in its cycle."""
    out = tmp_path / "run"
    with servo_process(HUB_DRIVE, hub=True) as servo:
        proc = subprocess.Popen(
            [HIL, "run", "thesis7-self-correcting-sine", "--quiet", "--no-plots",
             "--drive", str(ROOT / HUB_DRIVE), "--set", f"drive.bus.options.port={servo.hub_port}",
             "--set", "duration_s=120", "--set", "recording.flush_interval_s=0.1",
             "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            samples = out / "samples.csv"
            rows_seen = 0  # data rows on disk when the kill is sent (the header not counted)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and proc.poll() is None:
                if samples.exists():
                    rows_seen = max(0, samples.read_bytes().count(b"\n") - 1)
                    if rows_seen >= kill_after_rows:
                        break
                time.sleep(0.02)
            servo.proc.send_signal(signal.SIGKILL)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 3, stderr
    assert "Traceback" not in stderr
    meta = json.loads((out / "run.json").read_text())
    assert meta["outcome"] == "safety_stop"
    reason = meta["stop_reason"]
    assert "Traceback" not in reason and "\n" not in reason
    assert reason.startswith(("bus_error", "drive_timeout", "watchdog")), reason
    from hil.recorder import read_samples

    # The contract: the kill came after kill_after_rows rows were on disk, and every cycle the
    # session ran is on disk, nothing truncated. The session may stop right at the flush that
    # wrote the rows seen, so the rows on disk may equal the rows seen: >=, never >.
    assert rows_seen >= kill_after_rows
    cols, meta2, truncated = read_samples(out)
    assert not truncated
    assert len(cols["t"]) == meta2["metrics"]["cycles"] >= rows_seen
