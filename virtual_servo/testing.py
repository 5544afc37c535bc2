"""Run the virtual servo (``hil servo``, and the loopback hub) as a separate process.

Shared by the tests and the benchmarks. The servo's output is read until its ready line, then
drained in a thread (so a chatty servo never blocks on a full pipe) and kept for messages.
"""
from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

HIL = str(Path(sys.executable).with_name("hil"))
ROOT = Path(__file__).resolve().parent.parent

_HUB = re.compile(r"hub listening on [\d.]+:(\d+)")
_CAN_READY = re.compile(r"servo node \d+ ready on ")
_SERIAL_PTY = re.compile(r"^servo pty (\S+)")
_SERIAL_TCP = re.compile(r"^servo listening on (\S+)")


#: how long a servo gets to stop cleanly after SIGTERM before it is killed [s]
STOP_GRACE_S = 30.0


@dataclass
class Servo:
    """A running servo process: ``hub_port`` when it runs the hub, ``url`` the serial port a
    master opens (pty path or ``socket://HOST:PORT``); ``returncode`` once it has stopped."""

    proc: subprocess.Popen
    hub_port: int | None = None
    url: str | None = None
    lines: list = field(default_factory=list)
    returncode: int | None = None

    @property
    def output(self) -> str:
        return "".join(self.lines)


@contextlib.contextmanager
def servo_process(drive_yaml, *args: str, hub: bool = False, timeout: float = 20.0):
    """Start ``hil servo DRIVE.yaml [ARGS] [--hub]`` and yield a :class:`Servo` once ready;
    SIGTERM (then SIGKILL) on exit."""
    cmd = [HIL, "servo", str(ROOT / drive_yaml), *args]
    if hub:
        cmd += ["--hub", "--hub-port", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    servo = Servo(proc)
    drain = None
    try:
        deadline = time.monotonic() + timeout
        while True:
            if time.monotonic() > deadline:
                raise RuntimeError("servo did not get ready:\n" + servo.output)
            line = proc.stdout.readline()
            if not line:
                if proc.poll() is not None:
                    raise RuntimeError("servo exited early:\n" + servo.output)
                continue
            servo.lines.append(line)
            if m := _HUB.search(line):
                servo.hub_port = int(m.group(1))
            if m := _SERIAL_PTY.search(line):
                servo.url = m.group(1)
            elif m := _SERIAL_TCP.search(line):
                servo.url = "socket://" + m.group(1)
            if servo.url or _CAN_READY.search(line):
                break
        drain = threading.Thread(target=lambda: servo.lines.extend(proc.stdout), daemon=True)
        drain.start()
        yield servo
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                # a clean stop takes well under a second; a busy 2-core host may need far more
                proc.wait(STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        servo.returncode = proc.returncode
        if drain is not None:
            drain.join(5)
        proc.stdout.close()


def state_by_sdo(port: int, node_id: int = 5, timeout_s: float = 2.0):
    """A servo node's CiA 402 state (``drivers.protocol.cia402.State``, None if the statusword
    maps to none), its statusword read by SDO through the hub on 127.0.0.1:``port`` with
    canopen's own master classes; ``timeout_s`` the SDO response timeout [s]."""
    import canopen

    from drivers.protocol.cia402 import state_from_statusword

    net = canopen.Network()
    net.connect(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
    try:
        node = net.add_node(node_id, canopen.objectdictionary.ObjectDictionary())
        node.sdo.RESPONSE_TIMEOUT = timeout_s
        raw = node.sdo.upload(0x6041, 0)
        return state_from_statusword(int.from_bytes(raw[:2], "little"))
    finally:
        net.disconnect()
