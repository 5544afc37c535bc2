"""``hil run`` / ``hil probe`` on the hub's drive file with no servo (no hub) listening: one
clear error with the hint to start ``hil servo``, no flood of python-can warnings, and no
recording left behind that would block the same ``--out`` (issue 21 E11)."""
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HIL = str(Path(sys.executable).with_name("hil"))
HUB = str(ROOT / "configs/drives/virtual-servo-hub.yaml")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hil(*argv, cwd):
    return subprocess.run([HIL, *argv], capture_output=True, text=True, cwd=cwd, timeout=120)


def assert_one_clear_error(r, verb):
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) <= 3, f"{len(lines)} lines on stderr: {lines[:5]}"
    assert "hil servo" in r.stderr and "--hub" in r.stderr, r.stderr
    assert f"hil {verb}: error:" in r.stderr


@pytest.mark.slow
def test_run_without_a_servo_on_the_hub(tmp_path):
    port = str(free_port())
    argv = ["run", "thesis7-self-correcting-sine", "--drive", HUB, "--quiet", "--set",
            f"drive.bus.options.port={port}", "--out", "o"]
    r = hil(*argv, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert_one_clear_error(r, "run")
    assert port in r.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
    again = hil(*argv, cwd=tmp_path)  # the same --out: the same error, not "already holds"
    assert again.returncode == 2 and "already holds" not in again.stderr, again.stderr


@pytest.mark.slow
def test_bilateral_run_without_a_servo_on_the_hub(tmp_path):
    port = free_port()
    for role in ("master", "slave"):
        (tmp_path / f"{role}.yaml").write_text(
            f"include: {ROOT}/configs/drives/virtual-servo-hub-{role}.yaml\n"
            f"drive: {{bus: {{options: {{host: 127.0.0.1, port: {port}}}}}}}\n")
    pair = tmp_path / "pair.yaml"
    pair.write_text(f"include: {ROOT}/configs/scenarios/bilateral1-no-delay.yaml\n"
                    f"drives: {{master: master.yaml, slave: slave.yaml}}\n")
    r = hil("run", str(pair), "--no-plots", "--out", "o", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert_one_clear_error(r, "run")
    assert "master.yaml --hub" in r.stderr, r.stderr  # the hint names the scenario's drive file
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.mark.slow
def test_probe_without_a_servo_on_the_hub(tmp_path):
    """probe's own convention: exit 3, the reason in its report on stdout."""
    port = str(free_port())
    r = hil("probe", HUB, "--set", f"drive.bus.options.port={port}", cwd=tmp_path)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) <= 1, r.stderr
    assert f"hil servo {HUB} --hub" in r.stdout, r.stdout


@pytest.mark.slow
def test_run_with_a_hub_but_no_servo_on_it(tmp_path):
    """A hub is up (``hil hub``) but no servo node answers: the drive's error with the hint,
    no blank plots, and the same --out takes the next run without --force (what is there
    is the record of a run that never ran a cycle)."""
    from virtual_servo.hub import CanHub

    hub = CanHub("127.0.0.1", 0).start()
    try:
        port = str(hub.address[1])
        argv = ["run", "thesis7-self-correcting-sine", "--drive", HUB, "--quiet", "--set",
                f"drive.bus.options.port={port}", "--out", "o"]
        r = hil(*argv, cwd=tmp_path)
        assert r.returncode == 1, r.stderr
        assert "Traceback" not in r.stderr and "no answer" in r.stderr
        assert f"hil servo {HUB} --hub" in r.stderr, r.stderr
        assert not list((tmp_path / "o").glob("*.png")), "blank plots of no cycle"
        again = hil(*argv, cwd=tmp_path)
        assert again.returncode == 1 and "already holds" not in again.stderr, again.stderr
    finally:
        hub.stop()


@pytest.mark.slow
def test_run_without_a_servo_on_the_tcp_port(tmp_path):
    tcp = str(ROOT / "configs/drives/virtual-servo-tcp.yaml")
    argv = ["run", "thesis2-smith-right-delay", "--drive", tcp, "--quiet", "--set",
            f"drive.port=socket://127.0.0.1:{free_port()}", "--out", "o"]
    r = hil(*argv, cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"hil servo {tcp}`" in r.stderr, r.stderr
    assert not list((tmp_path / "o").glob("*.png"))
    again = hil(*argv, cwd=tmp_path)
    assert again.returncode == 1 and "already holds" not in again.stderr, again.stderr
