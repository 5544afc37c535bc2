"""The split loop on a real kernel path: a robot node and a master node as two processes over
loopback UDP (and, where permitted, in two network namespaces joined by a veth pair).

No timing asserts: what is checked is what the nodes did and counted (outcomes, exit codes,
reasons, counters, the recording on disk); the timeouts are generous for a busy machine.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.link import protocol as P
from hil.link.udp import UdpTransport

HIL = str(Path(sys.executable).with_name("hil"))
ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "thesis2-smith-right-delay"
KEY = b"test-link-key-0123456789abcdef"
TIMEOUT = 120
#: watchdogs for the tests that are not about them [cycles]: a busy machine stalls for tens of
#: milliseconds now and then
WATCHDOG = "1000"


def start_robot(out: Path, *extra: str, listen: str = "udp://127.0.0.1:0",
                prefix: tuple[str, ...] = (), scenario: str = SCENARIO
                ) -> tuple[subprocess.Popen, str]:
    """A robot node of ``scenario``; returns it and the address it listens on."""
    if "--watchdog-cycles" not in extra:
        extra = (*extra, "--watchdog-cycles", WATCHDOG)
    proc = subprocess.Popen([*prefix, HIL, "robot", scenario, "--listen", listen, "--out",
                             str(out), "--wait", "90", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    m = re.search(r"listening on ((?:udp|zenoh\+tcp|zenoh\+udp)://\S+)", line)
    if m is None:
        proc.kill()
        _, err = proc.communicate(timeout=TIMEOUT)
        raise AssertionError(f"robot node did not start: {line!r} {err}")
    return proc, m.group(1)


def master_cmd(robot: str, out: Path, duration_s: float, *extra: str) -> list[str]:
    return [HIL, "run", SCENARIO, "--realtime", "--set", "link.transport=udp", "--set",
            f"link.robot={robot}", "--set", f"duration_s={duration_s}", "--out", str(out),
            "--set", "realtime.arming_timeout_s=20", "--set", "realtime.arming_cycles=10",
            "--set", f"safety.watchdog_cycles={WATCHDOG}",
            # 20 ms emulated on top, the Smith predictor told so: a loop that stays stable
            # through a busy machine's stalls, so that each test ends where it means to
            "--set", "link.round_trip.delay_s=0.02", "--set", "controller.smith_delay_s=0.02",
            "--no-plots", "--quiet", *extra]


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def wait_rows(path: Path, *procs: subprocess.Popen, rows: int = 1,
              timeout_s: float = 60.0) -> None:
    """Until ``path`` (a CSV with a header) holds ``rows`` rows; fails at once, with what it
    said, if one of ``procs`` ended meanwhile."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists() and path.read_text().count("\n") > rows:
            return
        for p in procs:
            if p.poll() is not None:
                out, err = p.communicate()
                raise AssertionError(f"{p.args[1]} ended ({p.returncode}) before {path} got "
                                     f"rows: {out} {err}")
        time.sleep(0.1)
    raise AssertionError(f"{path} got no rows within {timeout_s} s")


def test_split_run_completes_and_records_the_link(tmp_path):
    robot, addr = start_robot(tmp_path / "robot")
    m = subprocess.run(master_cmd(addr, tmp_path / "master", 1.5), capture_output=True,
                       text=True, timeout=TIMEOUT)
    rc, out, err = finish(robot)
    assert m.returncode == 0, m.stdout + m.stderr
    assert rc == 0, out + err
    run = json.loads((tmp_path / "master" / "run.json").read_text())
    assert run["outcome"] == "completed"
    assert run["arming"]["passed"] and run["arming"]["link_rtt_median_s"] > 0.0
    link = run["link"]
    assert link["link_rtt_samples"] > 0 and link["link_rtt_median_s"] > 0.0
    assert link["transport"]["forged"] == 0 and link["transport"]["delivered"] > 0
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    assert rj["outcome"] == "completed" and "master ended the session" in rj["stop_reason"]
    assert rj["disabled_unix"] is not None
    # the master's recording: the emulated 20 ms on top of the link, measured by the echo
    data = np.genfromtxt(tmp_path / "master" / "samples.csv", delimiter=",", names=True)
    rtt = data["rtt_true"][np.isfinite(data["rtt_true"])]
    assert rtt.size > 0 and np.median(rtt) >= 0.02
    rows = np.genfromtxt(tmp_path / "robot" / "robot.csv", delimiter=",", names=True)
    seq = rows["applied_seq"][rows["applied_seq"] >= 0]
    assert seq.size > 0 and np.all(np.diff(seq) >= 0)  # delivery never goes back


def kill_master_then_watchdog(robot: subprocess.Popen, cmd: list[str], master_out: Path,
                              robot_out: Path, rows: int = 1) -> dict:
    """Start the master ``cmd``, SIGKILL it once its recording holds ``rows`` rows, and
    return the robot's robot.json after it stopped on its 200-cycle watchdog (exit 3)."""
    master = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_rows(master_out / "samples.csv", master, robot, rows=rows, timeout_s=90)
    finally:
        master.kill()
        master.wait(timeout=TIMEOUT)
    rc, out, err = finish(robot)
    assert rc == 3, out + err
    rj = json.loads((robot_out / "robot.json").read_text())
    assert rj["outcome"] == "safety_stop"
    assert rj["stop_reason"].startswith("watchdog: no fresh authenticated command for 200 cycles")
    return rj


def test_master_killed_the_robot_disables_after_its_watchdog(tmp_path):
    robot, addr = start_robot(tmp_path / "robot", "--watchdog-cycles", "200")
    rj = kill_master_then_watchdog(robot, master_cmd(addr, tmp_path / "master", 60),
                                   tmp_path / "master", tmp_path / "robot")
    w = rj["watchdog"]
    assert w["command_age_s"] >= 200 * rj["sample_time_s"]
    assert w["tripped_cycle"] > w["last_command_cycle"]
    rows = np.genfromtxt(tmp_path / "robot" / "robot.csv", delimiter=",", names=True)
    # the force ramped down over the last periods of the watchdog: the last cycle recorded
    # lies inside the ramp, with at most (watchdog - its age) / ramp of the force limit
    # (ages in periods since the last command's arrival)
    from hil.config import load_config

    limit = load_config(str(ROOT / "configs" / "scenarios" / f"{SCENARIO}.yaml")
                        ).safety.force_limit_N
    n, ramp, age = rj["watchdog_cycles"], rj["ramp_cycles"], rows["command_age_cycles"][-1]
    assert n - ramp <= age < n
    assert abs(rows["f_applied"][-1]) <= limit * (n - age) / ramp + 1e-12


def test_robot_node_on_the_virtual_servo(tmp_path):
    """Any drive backend at the robot node: the virtual servo over CANopen (in-process bus),
    at 2 ms (its Python CANopen path is too slow for 1 ms on a busy machine)."""
    drive = ROOT / "configs" / "drives" / "virtual-servo-inprocess.yaml"
    robot, addr = start_robot(tmp_path / "robot", "--drive", str(drive), "--set",
                              "sample_time_s=0.002")
    m = subprocess.run(master_cmd(addr, tmp_path / "master", 1.0, "--set",
                                  "sample_time_s=0.002"),
                       capture_output=True, text=True, timeout=TIMEOUT)
    rc, out, err = finish(robot)
    assert m.returncode == 0, m.stdout + m.stderr
    assert rc == 0, out + err
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    assert rj["drive"] == "canopen" and rj["outcome"] == "completed"


def test_sample_times_that_differ_are_refused(tmp_path):
    robot, addr = start_robot(tmp_path / "robot", "--wait", "30")
    m = subprocess.run(master_cmd(addr, tmp_path / "master", 1.0, "--set",
                                  "sample_time_s=0.002"),
                       capture_output=True, text=True, timeout=TIMEOUT)
    robot.send_signal(signal.SIGINT)
    finish(robot)
    assert m.returncode == 1
    assert "refused: sample time 2 ms, this robot node runs at 1 ms" in m.stderr


def test_robot_killed_the_master_stops_on_its_feedback_watchdog(tmp_path):
    robot, addr = start_robot(tmp_path / "robot")
    master = subprocess.Popen(master_cmd(addr, tmp_path / "master", 60),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_rows(tmp_path / "master" / "samples.csv", master, robot)
    finally:
        robot.kill()
        robot.wait(timeout=TIMEOUT)
    rc, out, err = finish(master)
    assert rc == 3, out + err
    run = json.loads((tmp_path / "master" / "run.json").read_text())
    assert run["outcome"] == "safety_stop"
    assert "no fresh feedback from the robot node" in run["stop_reason"]
    assert (tmp_path / "master" / "samples.csv").stat().st_size > 0


def test_ctrl_c_at_the_master_stops_both_cleanly(tmp_path):
    robot, addr = start_robot(tmp_path / "robot")
    master = subprocess.Popen(master_cmd(addr, tmp_path / "master", 60),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_rows(tmp_path / "master" / "samples.csv", master, robot)  # the master is in its cycles
    master.send_signal(signal.SIGINT)
    mrc, mout, merr = finish(master)
    rc, out, err = finish(robot)
    assert mrc == 130, mout + merr
    assert rc == 0, out + err
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    assert "master interrupted" in rj["stop_reason"]


def test_ctrl_c_at_the_robot_stops_both(tmp_path):
    robot, addr = start_robot(tmp_path / "robot")
    master = subprocess.Popen(master_cmd(addr, tmp_path / "master", 60),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_rows(tmp_path / "master" / "samples.csv", master, robot)
    robot.send_signal(signal.SIGINT)
    rc, out, err = finish(robot)
    mrc, mout, merr = finish(master)
    assert rc == 130, out + err
    assert mrc == 3, mout + merr
    run = json.loads((tmp_path / "master" / "run.json").read_text())
    assert "robot node interrupted" in run["stop_reason"]


def test_a_second_master_is_refused_in_one_line(tmp_path):
    robot, addr = start_robot(tmp_path / "robot")
    first = subprocess.Popen(master_cmd(addr, tmp_path / "m1", 60),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_rows(tmp_path / "m1" / "samples.csv", first, robot)
        second = subprocess.run(master_cmd(addr, tmp_path / "m2", 5), capture_output=True,
                                text=True, timeout=TIMEOUT)
        first_alive = first.poll() is None
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(timeout=TIMEOUT)
        finish(robot)
    m1 = json.loads((tmp_path / "m1" / "run.json").read_text())
    assert first_alive, f"the first session ended on its own: {m1['stop_reason']}"
    assert second.returncode == 1
    lines = [ln for ln in second.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and "a master (127.0.0.1:" in lines[0] and "is attached" in lines[0]
    assert "Traceback" not in second.stderr


def test_a_master_with_the_wrong_key_gets_no_session(tmp_path):
    (tmp_path / "robot.key").write_bytes(KEY)
    (tmp_path / "wrong.key").write_bytes(KEY[::-1])
    robot, addr = start_robot(tmp_path / "robot", "--key-file", str(tmp_path / "robot.key"),
                              "--wait", "8")
    m = subprocess.run(master_cmd(addr, tmp_path / "master", 2, "--set",
                                  f"link.key_file={tmp_path / 'wrong.key'}", "--set",
                                  "link.handshake_timeout_s=1.5"),
                       capture_output=True, text=True, timeout=TIMEOUT)
    robot.send_signal(signal.SIGINT)
    rc, out, err = finish(robot)
    assert m.returncode == 1 and "no answer from the robot node" in m.stderr
    assert "robot node: " in out  # it ended without ever enabling for that master


def test_non_loopback_without_a_key_is_refused(tmp_path):
    r = subprocess.run([HIL, "robot", SCENARIO, "--listen", "udp://192.0.2.1:47000"],
                       capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 2 and "not a loopback address, and no pre-shared key" in r.stderr
    r = subprocess.run(master_cmd("udp://192.0.2.1:47000", tmp_path / "m", 1),
                       capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 2 and "link.robot" in r.stderr and "Traceback" not in r.stderr


class ScriptedMaster:
    """A master written with the transport directly, to send what a real one never would."""

    def __init__(self, robot: str) -> None:
        host, port = robot.removeprefix("udp://").rsplit(":", 1)
        self.addr = (host, int(port))
        self.t = UdpTransport(("127.0.0.1", 0), peer=self.addr)
        self.sent: list[bytes] = []
        self.nonce = b""

    def handshake(self) -> None:
        t = self.t
        nonce = self.nonce = P.new_nonce()
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:
            t.send(P.Kind.HELLO, (P.Architecture.POSITION, 0.001, nonce, 0.0, 0.0, 0, 1.0, 50, 0,
                                      P.NO_TERMS))
            t.wait(0.2)
            t.take_newest()
            while t.control:
                d = t.control.popleft().datagram
                if d.kind == P.Kind.WELCOME:
                    t.set_session(d.session, P.session_key(b"", nonce, d.payload[0], d.session),
                                  self.addr)
                    return
        raise AssertionError("no WELCOME")

    def command(self, u: float) -> None:
        self.t.send(P.Kind.COMMAND, (u, 0.0, 0))
        # keep the bytes as sent, for the replays
        self.sent.append(P.pack(self.t.key, P.Kind.COMMAND, self.t.session, self.t.seq,
                                0.0, payload=(u, 0.0, 0)))

    def raw(self, data: bytes) -> None:
        self.t.sock.sendto(data, self.addr)

    def bye(self, reason: str) -> None:
        """End the session as a master does (BYE three times: one may be lost)."""
        for _ in range(3):
            self.t.send(P.Kind.BYE, reason)


def test_flood_of_forged_replayed_and_oversized_datagrams_applies_none(tmp_path):
    robot, addr = start_robot(tmp_path / "robot", "--watchdog-cycles", "100000")
    m = ScriptedMaster(addr)
    try:
        m.handshake()
        for _ in range(30):
            m.command(0.0)
            time.sleep(0.002)
        key, session = m.t.key, m.t.session
        assert key is not None
        n_forged = n_replayed = n_oversized = n_session = 0
        t_end = time.monotonic() + 3.0  # bounded in time as in count
        for i in range(400):
            if time.monotonic() > t_end:
                break
            # forged: a command of 50 N under a key the robot does not have
            m.raw(P.pack(b"forger's key of some length!!!!", P.Kind.COMMAND, session,
                         10**6 + i, 0.0, payload=(50.0, 0.0, 0)))
            n_forged += 1
            m.raw(os.urandom(60))  # noise: not even the magic
            n_forged += 1
            m.raw(m.sent[-1 - i % 20])  # replayed (inside the window)
            n_replayed += 1
            m.raw(b"SL" + os.urandom(P.MAX_DATAGRAM + 100))
            n_oversized += 1
            m.raw(P.pack(key, P.Kind.COMMAND, session ^ 1, 10**6 + i, 0.0,
                         payload=(50.0, 0.0, 0)))
            n_session += 1
            if i % 4 == 0:
                m.command(0.0)
                time.sleep(0.001)
        m.bye("flood test done")
    finally:
        rc, out, err = finish(robot)
        m.t.close()
    assert rc == 0, out + err
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    c = rj["link"]
    counted = {"forged": c["forged"], "replayed": c["replayed"] + c["late"],
               "oversized": c["oversized"], "wrong_session": c["wrong_session"]}
    sent = {"forged": n_forged, "replayed": n_replayed, "oversized": n_oversized,
            "wrong_session": n_session}
    if c["kernel_dropped"] == 0:
        assert counted == sent  # every one read was counted under its reason
    else:  # what the kernel dropped for a full buffer was never read, and is counted apart
        assert all(counted[k] <= sent[k] for k in sent)
        assert sum(counted.values()) + c["kernel_dropped"] >= sum(sent.values())
    rows = np.genfromtxt(tmp_path / "robot" / "robot.csv", delimiter=",", names=True)
    assert np.all(rows["u_d"][np.isfinite(rows["u_d"])] == 0.0)  # no 50 N ever applied
    seq = rows["applied_seq"][rows["applied_seq"] >= 0]
    assert np.all(np.diff(seq) >= 0)


def _netns_reason() -> str:
    if os.geteuid() != 0:
        return "needs root for network namespaces"
    if shutil.which("ip") is None:
        return "no ip(8)"
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns does not work here: {r.stderr.strip()}"
    return ""


@pytest.mark.skipif(bool(_netns_reason()), reason=_netns_reason() or "ok")
def test_two_namespaces_joined_by_a_veth_pair(tmp_path):
    """The datagrams cross a real interface: the robot in one namespace, the master in
    another, a veth pair between them (created inside the namespaces, addresses only there;
    the namespaces are deleted whatever happens)."""
    tag = f"{os.getpid() % 100000}"
    a, b = f"hil-robot-{tag}", f"hil-master-{tag}"
    sh = ["ip", "netns", "exec"]
    created = []
    try:
        for ns in (a, b):
            r = subprocess.run(["ip", "netns", "add", ns], capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
            created.append(ns)
        steps = [[*sh, a, "ip", "link", "add", "veth-r", "type", "veth", "peer", "name",
                  "veth-m", "netns", b],
                 [*sh, a, "ip", "addr", "add", "10.231.0.1/30", "dev", "veth-r"],
                 [*sh, b, "ip", "addr", "add", "10.231.0.2/30", "dev", "veth-m"],
                 [*sh, a, "ip", "link", "set", "veth-r", "up"],
                 [*sh, b, "ip", "link", "set", "veth-m", "up"],
                 [*sh, a, "ip", "link", "set", "lo", "up"],
                 [*sh, b, "ip", "link", "set", "lo", "up"]]
        for cmd in steps:
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"cannot set up the veth pair: {' '.join(cmd)}: {r.stderr.strip()}")
        keyf = tmp_path / "link.key"
        keyf.write_bytes(KEY)
        robot, addr = start_robot(tmp_path / "robot", "--key-file", str(keyf),
                                  listen="udp://10.231.0.1:47000", prefix=(*sh, a))
        m = subprocess.run([*sh, b, *master_cmd(addr, tmp_path / "master", 1.5, "--set",
                                                f"link.key_file={keyf}", "--set",
                                                "link.bind=udp://10.231.0.2:0")],
                           capture_output=True, text=True, timeout=TIMEOUT)
        rc, out, err = finish(robot)
        assert m.returncode == 0, m.stdout + m.stderr
        assert rc == 0, out + err
        run = json.loads((tmp_path / "master" / "run.json").read_text())
        assert run["link"]["link_rtt_samples"] > 0
        assert run["link"]["transport"]["forged"] == 0
    finally:
        for ns in created:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_a_replayed_hello_does_not_replace_the_pending_session(tmp_path):
    """A HELLO copied off the wire and sent from elsewhere while its session waits for the
    first command (before the fix it made a new session with the copier, and the real master's
    commands were then foreign): counted as replayed, no answer, the real master attaches."""
    robot, addr = start_robot(tmp_path / "robot", "--wait", "30")
    real, copier = ScriptedMaster(addr), ScriptedMaster(addr)
    real_port = real.t.address[1]
    try:
        real.handshake()
        hello = P.pack(P.handshake_key(b""), P.Kind.HELLO, 0, 1, 0.0,
                       payload=(P.Architecture.POSITION, 0.001, real.nonce, 0.0, 0.0, 0, 1.0,
                                50, 0, P.NO_TERMS))
        for _ in range(3):
            copier.raw(hello)
        copier.t.wait(0.5)
        copier.t.take_newest()
        assert not copier.t.control  # no WELCOME for a copy
        for _ in range(30):  # the robot attaches on the first and applies them
            real.command(0.0)
            time.sleep(0.01)
        real.bye("replay test done")
    finally:
        rc, out, err = finish(robot)
        real.t.close()
        copier.t.close()
    assert rc == 0, out + err
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    assert rj["master"] == f"127.0.0.1:{real_port}", out + err
    assert rj["link"]["replayed"] >= 3
    rows = np.genfromtxt(tmp_path / "robot" / "robot.csv", delimiter=",", names=True)
    assert np.any(rows["applied_seq"] >= 0)  # the real master's commands were applied


def test_hellos_with_bad_terms_are_refused(tmp_path):
    """An authentic HELLO whose terms cannot be served (a NaN sample time, a loss probability
    above 1, an unknown architecture) gets a REFUSE with the reason, and no session."""
    robot, addr = start_robot(tmp_path / "robot", "--wait", "30")
    m = ScriptedMaster(addr)
    reasons = []
    try:
        for terms in ((P.Architecture.POSITION, float("nan"), 0.0, 1.0),
                      (P.Architecture.POSITION, 0.001, 1.5, 1.0),
                      (9, 0.001, 0.0, 1.0)):
            arch, ts, loss, max_delay = terms
            t_end = time.monotonic() + 30
            got = None
            while got is None and time.monotonic() < t_end:
                m.t.send(P.Kind.HELLO, (arch, ts, P.new_nonce(), 0.0, loss, 0, max_delay, 50, 0,
                                               P.NO_TERMS))
                m.t.wait(0.2)
                m.t.take_newest()
                while m.t.control:
                    d = m.t.control.popleft().datagram
                    got = d
            assert got is not None
            reasons.append((got.kind, got.payload))
    finally:
        robot.send_signal(signal.SIGINT)
        finish(robot)
        m.t.close()
    assert [k for k, _ in reasons] == [P.Kind.REFUSE] * 3
    assert "sample time nan ms" in reasons[0][1]
    assert "forward impairment out of range" in reasons[1][1]
    assert "architecture 9 unknown" in reasons[2][1]
