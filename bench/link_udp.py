"""The split loop over loopback UDP: a robot node and a master node as two processes.

In one run:

1. link at 1 kHz: thesis2 with no emulated delay on top (``link.round_trip`` 0), both nodes in
   real time: the share of master cycles with fresh feedback (a new authenticated datagram
   from the robot; target >= 99 %), the link's own round trip from the echo (kernel receive
   stamps; median target <= 0.3 ms), missed deadlines of both nodes;
2. thesis7-self-correcting-sine over the split (its 0.2 + 0.05 sin t s emulated on top at each
   receiver) against the same scenario in one process, in real time and in lockstep: the
   round-trip estimate RMSE ratio (target <= 1.3x). The RMSE is against each run's own
   rtt_true: in one process the emulated delay lines' exact round trip, over the split the
   round trip the echo measured (emulated part plus the real link);
3. the master killed (SIGKILL) mid-run: the time from the kill to the robot's drive disabled
   (wall clocks of one host), against the robot's watchdog plus one period.

    python bench/link_udp.py [--seconds 10] [--priority 0]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, load_line, table, verdict

HIL = str(Path(sys.executable).with_name("hil"))


def robot(out: Path, scenario: str, *extra: str,
          listen: str = "udp://127.0.0.1:0") -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen([HIL, "robot", scenario, "--listen", listen, "--out",
                          str(out), "--wait", "60", *extra], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout is not None
    m = re.search(r"listening on ((?:udp|zenoh\+tcp)://\S+)", p.stdout.readline())
    if m is None:
        p.kill()
        raise SystemExit(f"robot node did not start: {p.communicate()}")
    return p, m.group(1)


def master(addr: str, out: Path, scenario: str, *sets: str) -> list[str]:
    transport = addr.split("+")[0].split(":")[0]  # udp://..., zenoh+tcp://...
    cmd = [HIL, "run", scenario, "--realtime", "--out", str(out), "--force", "--no-plots",
           "--quiet", "--set", f"link.transport={transport}", "--set", f"link.robot={addr}",
           "--set", "realtime.arming_timeout_s=20"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def split(tmp: Path, name: str, scenario: str, sets: list[str], robot_sets: list[str],
          listen: str = "udp://127.0.0.1:0", robot_args: tuple[str, ...] = ()) -> tuple[dict, dict]:
    """The robot node (``robot_sets`` as ``--set``, then ``robot_args``) and the master
    (``sets``) as two processes; returns the master's run.json and the robot's robot.json."""
    r_args = [a for s in robot_sets for a in ("--set", s)]
    rp, addr = robot(tmp / f"{name}-robot", scenario, *r_args, *robot_args, listen=listen)
    m = subprocess.run(master(addr, tmp / f"{name}-master", scenario, *sets),
                       capture_output=True, text=True, cwd=ROOT)
    rp.communicate(timeout=120)
    if m.returncode not in (0, 3):
        print(m.stdout, m.stderr)
    run = json.loads((tmp / f"{name}-master" / "run.json").read_text())
    rj = json.loads((tmp / f"{name}-robot" / "robot.json").read_text())
    return run, rj


def fresh_share(out: Path) -> tuple[float, int]:
    """Share of the master's cycles (missed ones included) with fresh feedback, and cycles."""
    d = np.genfromtxt(out / "diagnostics.csv", delimiter=",", names=True)
    fresh = d["fresh"]
    return float(np.nansum(fresh == 1.0) / fresh.size), int(fresh.size)


def one_process(tmp: Path, scenario: str, realtime: bool, sets: list[str]) -> dict:
    out = tmp / f"one-{scenario}-{'rt' if realtime else 'ls'}"
    cmd = [HIL, "run", scenario, "--out", str(out), "--force", "--no-plots", "--quiet"]
    if realtime:
        cmd += ["--realtime"] + [a for s in sets for a in ("--set", s)]
    subprocess.run(cmd, capture_output=True, cwd=ROOT)
    return json.loads((out / "run.json").read_text())


def killed(tmp: Path, watchdog: int, sets: list[str], robot_sets: list[str]) -> dict:
    r_args = [a for s in robot_sets for a in ("--set", s)]
    rp, addr = robot(tmp / "kill-robot", "thesis2-smith-right-delay", "--watchdog-cycles",
                     str(watchdog), *r_args)
    mp = subprocess.Popen(master(addr, tmp / "kill-master", "thesis2-smith-right-delay",
                                 "duration_s=60", *sets),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    samples = tmp / "kill-master" / "samples.csv"
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        if samples.exists() and samples.read_text().count("\n") > 1000:
            break
        time.sleep(0.05)
    t_kill = time.time()
    mp.send_signal(signal.SIGKILL)
    mp.wait()
    rp.communicate(timeout=120)
    rj = json.loads((tmp / "kill-robot" / "robot.json").read_text())
    rj["t_kill"] = t_kill
    return rj


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the link run [s]")
    root = os.geteuid() == 0
    ap.add_argument("--priority", type=int, default=80 if root else 0,
                    help="SCHED_FIFO priority of both nodes (default 80 as root, else 0); the "
                         "robot node pinned to CPU 0, the master to CPU 1 with it")
    ap.add_argument("--watchdog", type=int, default=50, help="robot watchdog [cycles]")
    args = ap.parse_args(argv)
    rt_m = [f"realtime.priority={args.priority}", "realtime.cpu=1"] if args.priority else []
    rt_r = [f"realtime.priority={args.priority}", "realtime.cpu=0"] if args.priority else []
    print(load_line("before"))
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        # 1. the link itself
        run, rj = split(tmp, "link", "thesis2-smith-right-delay",
                        [f"duration_s={args.seconds}", "link.round_trip.delay_s=0",
                         "controller.kind=cdob", *rt_m], rt_r)
        share, cycles = fresh_share(tmp / "link-master")
        print(f"link run: {run['outcome']} {run['stop_reason']}")
        link = run["link"]
        rows = [["fresh feedback, master cycles", f"{share * 100:.2f} %", ">= 99 %",
                 verdict(share >= 0.99)],
                ["link round trip median (echo)", f"{link['link_rtt_median_s'] * 1e3:.3f} ms",
                 "<= 0.3 ms", verdict(link["link_rtt_median_s"] <= 3e-4)],
                ["link round trip p99", f"{link['link_rtt_p99_s'] * 1e3:.3f} ms", "", ""],
                ["master missed deadlines", f"{run['timing']['missed_cycles']} of {cycles}",
                 "counted", ""],
                ["robot missed deadlines", f"{rj['timing']['missed_cycles']} of "
                 f"{rj['timing']['cycles'] + rj['timing']['missed_cycles']}", "counted", ""],
                ["master lateness p99", f"{run['timing']['lateness_p99_s'] * 1e6:.0f} us", "",
                 ""],
                ["datagrams superseded / reordered / late (master)",
                 f"{link['transport']['superseded']} / {link['transport']['reordered']} / "
                 f"{link['transport']['late']}", "", ""],
                ["arming round trip median (link)",
                 f"{run['arming']['link_rtt_median_s'] * 1e3:.3f} ms", "", ""]]
        # 2. thesis7 over the split against one process
        t7 = "thesis7-self-correcting-sine"
        run7, _ = split(tmp, "t7", t7, rt_m, rt_r)
        rmse_split = run7["estimator"]["rtt_est_rmse_s"]
        one_rt = one_process(tmp, t7, True, rt_m)["estimator"]["rtt_est_rmse_s"]
        one_ls = one_process(tmp, t7, False, [])["estimator"]["rtt_est_rmse_s"]
        for label, ref in (("real time", one_rt), ("lockstep", one_ls)):
            if rmse_split is None or not ref:
                # a run that ended before its estimator had a figure: reported, not a ratio
                rows.append([f"thesis7 estimate RMSE split / one process ({label})",
                             f"{rmse_split} / {ref} (a run without an estimate)", "<= 1.3x",
                             verdict(False)])
                continue
            ratio = rmse_split / ref
            rows.append([f"thesis7 estimate RMSE split / one process ({label})",
                         f"{rmse_split * 1e3:.2f} / {ref * 1e3:.2f} ms = {ratio:.2f}x",
                         "<= 1.3x", verdict(ratio <= 1.3)])
        rows.append(["thesis7 over the split: outcome",
                     run7["outcome"] + (f" ({run7['stop_reason']})" if run7["stop_reason"] else ""),
                     "completed",
                     verdict(run7["outcome"] == "completed")])
        # 3. the master killed
        k = killed(tmp, args.watchdog, rt_m, rt_r)
        ts = k["sample_time_s"]
        bound = (args.watchdog + 1) * ts
        dt = k["disabled_unix"] - k["t_kill"]
        rows.append(["robot disabled after the master's SIGKILL", f"{dt * 1e3:.1f} ms",
                     f"<= {bound * 1e3:.0f} ms (watchdog + 1 period)", verdict(dt <= bound)])
        rows.append(["  its stop reason", k["stop_reason"], "", ""])
    print(table(rows, ["measure", "measured", "target", ""]))
    print(load_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
