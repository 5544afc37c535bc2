"""Helpers to run the virtual servo (and the loopback hub) as a separate process in tests."""
from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import time
from pathlib import Path

HIL = str(Path(sys.executable).with_name("hil"))
ROOT = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def servo_process(drive_yaml: str, *args: str, hub: bool = False, timeout: float = 20.0):
    """Start ``hil servo DRIVE.yaml [--hub]``; yields (proc, hub_port or None) once ready."""
    cmd = [HIL, "servo", str(ROOT / drive_yaml), *args]
    if hub:
        cmd += ["--hub", "--hub-port", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    port = None
    lines = []
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                if proc.poll() is not None:
                    raise RuntimeError("servo exited early:\n" + "".join(lines))
                continue
            lines.append(line)
            m = re.search(r"hub listening on [\d.]+:(\d+)", line)
            if m:
                port = int(m.group(1))
            if "ready on" in line:
                break
        else:
            raise RuntimeError("servo did not get ready:\n" + "".join(lines))
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        if proc.stdout:
            proc.stdout.close()
