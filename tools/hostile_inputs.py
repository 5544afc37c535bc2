#!/usr/bin/env python3
"""Replay hostile inputs against the ``hil`` CLI and check each is refused or handled cleanly.

    .venv/bin/python tools/hostile_inputs.py [--hil PATH] [--keep]

Every attack runs in a scratch directory and must end with one of its allowed exit codes and
no Python traceback on stderr; some also check that nothing was written where it must not be.
Prints one line per attack and exits 1 if any misbehaved. The attacks are the reproductions of
defects found by hand (alias bombs, unbounded sizes, path escapes, URL handlers that write
files, non-UTF-8 and binary files, overwritten recordings, ...); the transport attacks
(servo killed mid-run, garbage on the hub) live in the test suite.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = "thesis2-smith-right-delay"
TIMEOUT_S = 120


def alias_bomb(levels: int = 9, width: int = 9, under: str = "") -> str:
    lines = [f'a0: &a0 [{", ".join(["lol"] * width)}]']
    for i in range(1, levels):
        lines.append(f'a{i}: &a{i} [{", ".join([f"*a{i - 1}"] * width)}]')
    body = "\n".join(lines)
    if under:
        return f"include: {ROOT}/configs/scenarios/{SCENARIO}.yaml\n{under}\n" + "\n".join(
            "      " + ln for ln in body.splitlines())
    return body + f"\ninclude: {ROOT}/configs/scenarios/{SCENARIO}.yaml\n"


def attacks(tmp: Path) -> list[tuple[str, list[str], set[int], callable]]:
    """(name, argv after `hil`, allowed exit codes, extra check -> error text or '')."""
    outside = tmp / "elsewhere"
    victim = tmp / "victim.txt"
    victim.write_text("precious\n")
    (tmp / "latin1.yaml").write_bytes(b"name: caf\xe9\nduration_s: 1\n")
    (tmp / "bomb.yaml").write_text(alias_bomb())
    (tmp / "bomb-options.yaml").write_text(alias_bomb(under="drive:\n  bus:\n    options:"))
    (tmp / "trace-latin1.csv").write_bytes(b"t,rtt\n0,0.1\n1,0.1\xff\n")
    (tmp / "trace-underscore.csv").write_text("t,rtt\n0,0.1\n1_0,0.1\n")
    (tmp / "trace-short.csv").write_text("t,rtt\n0,0.1\n0.5,0.1\n")
    for name in ("trace-latin1", "trace-underscore", "trace-short"):
        (tmp / f"{name}.yaml").write_text(
            f"include: {ROOT}/configs/scenarios/{SCENARIO}.yaml\nduration_s: 2\n"
            f"link: {{round_trip: {{kind: trace, file: {name}.csv}}}}\n")
    for name, drive in (("on-inprocess", "virtual-servo-inprocess.yaml"),
                        ("on-hub", "virtual-servo-hub.yaml")):
        (tmp / f"{name}.yaml").write_text(
            f"include: [{ROOT}/configs/scenarios/{SCENARIO}.yaml, {ROOT}/configs/drives/{drive}]\n")
    rec = tmp / "rec"
    (tmp / "not-a-dir").write_text("x")
    run = ["run", SCENARIO, "--quiet", "--no-plots", "--set", "duration_s=0.3"]

    def untouched() -> str:
        return "" if victim.read_bytes() == b"precious\n" else f"{victim} was modified"

    def nothing_outside() -> str:
        return f"{outside}* was written" if list(tmp.glob("elsewhere*")) else ""

    def no_giant_run_json() -> str:
        big = [p for p in tmp.rglob("run.json") if p.stat().st_size > 10_000_000]
        return f"{big[0]} is {big[0].stat().st_size} bytes" if big else ""

    ok = lambda: ""  # noqa: E731
    bad = {2}
    return [*_round3(tmp, victim, untouched), *[
        ("D3 reference outside the soft limits", [*run, "--set", "trajectory.amplitude_m=1e308"], bad, ok),
        ("D3 reference frequency 1e308", [*run, "--set", "trajectory.frequency_hz=1e308"], bad, ok),
        ("D4 name escaping runs/", ["run", SCENARIO, "--quiet", "--no-plots", "--set",
                                    "duration_s=0.3", "--set", f"name=../../{outside.name}"],
         bad, nothing_outside),
        ("D4 absolute name", ["run", SCENARIO, "--quiet", "--no-plots", "--set", "duration_s=0.3",
                              "--set", f"name={outside}"], bad, nothing_outside),
        ("D5 spy:// URL writing a file", [*run, "--drive", str(ROOT / "configs/drives/virtual-servo-tcp.yaml"),
                                          "--set", f"drive.port=spy://loop://?file={victim}"], bad, untouched),
        ("D6 alias bomb (check)", ["check", str(tmp / "bomb.yaml")], bad, ok),
        ("D6 alias bomb under drive.bus.options", ["run", str(tmp / "bomb-options.yaml"), "--quiet",
                                                   "--no-plots", "--out", str(tmp / "bomb-run")],
         bad, no_giant_run_json),
        ("D8 --out is a file", [*run, "--out", str(tmp / "not-a-dir")], bad, ok),
        ("D8 non-UTF-8 YAML", ["check", str(tmp / "latin1.yaml")], bad, ok),
        ("D8 non-UTF-8 trace CSV", ["check", str(tmp / "trace-latin1.yaml")], bad, ok),
        ("D8 a directory as config", ["check", str(tmp)], bad, ok),
        ("D8 empty config path", ["check", ""], bad, ok),
        ("D8 /dev/zero as config", ["check", "/dev/zero"], bad, ok),
        ("D8 bad --can-log suffix", [*run, "--drive", str(ROOT / "configs/drives/virtual-servo-inprocess.yaml"),
                                     "--can-log", str(tmp / "x.nope"), "--out", str(tmp / "canlog")],
         bad, lambda: f"{tmp / 'canlog'} was created" if (tmp / "canlog").exists() else ""),
        ("D9 duration_s=1e308", ["check", SCENARIO, "--set", "duration_s=1e308"], bad, ok),
        ("D9 duration_s=1e300", ["check", SCENARIO, "--set", "duration_s=1e300"], bad, ok),
        ("D9 sample_time_s=1e-320", ["check", SCENARIO, "--set", "sample_time_s=1e-320"], bad, ok),
        ("D9 sample_time_s=1e-9", [*run, "--set", "sample_time_s=1e-9"], bad, ok),
        ("D9 controller.history_s=1e7", [*run, "--set", "controller.history_s=1e7"], bad, ok),
        ("D9 link.max_delay_s=1e7", [*run, "--set", "link.max_delay_s=1e7"], bad, ok),
        ("D9 estimator.window_s=1e308", [*run, "--set", "estimator.window_s=1e308"], bad, ok),
        ("D9 estimator.window_s=1e6", ["check", SCENARIO, "--set", "estimator.window_s=1e6"], bad, ok),
        ("D9 seed above 2^63", [*run, "--set", f"seed={2 ** 64}"], bad, ok),
        ("D16 trace number with underscore", ["check", str(tmp / "trace-underscore.yaml")], bad, ok),
        ("D16 trace shorter than the run", ["check", str(tmp / "trace-short.yaml")], {0, 2}, ok),
        ("D17 unknown bus interface", ["check", str(tmp / "on-inprocess.yaml"),
                                       "--set", "drive.bus.interface=nosuch"], bad, ok),
        ("D17 typo in drive.bus.options", ["check", str(tmp / "on-hub.yaml"),
                                           "--set", "drive.bus.options.prot=1"], bad, ok),
        ("D17 missing eds file", ["check", str(tmp / "on-inprocess.yaml"),
                                  "--set", "drive.eds=/nonexistent.eds"], bad, ok),
        ("D7 first run into --out", [*run, "--out", str(rec)], {0}, ok),
        ("D7 second run into the same --out", [*run, "--out", str(rec)], bad,
         lambda: "" if (rec / "samples.csv").exists() else "the first recording is gone"),
        ("D11 hil plot on a binary samples.csv", ["plot", str(_binary_recording(tmp))], {0, 2}, ok),
        ("D11 hil plot on a malformed run.json", ["plot", str(_bad_json_recording(tmp))], {0, 2}, ok),
    ]]


def _mute_listener(greeting: bytes = b"") -> int:
    """A loopback port that accepts every connection and then says nothing (after
    ``greeting``), served by a daemon thread for the rest of the script."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    held = []

    def serve() -> None:
        while True:
            conn, _ = srv.accept()
            if greeting:
                conn.sendall(greeting)
            held.append(conn)

    threading.Thread(target=serve, daemon=True).start()
    return srv.getsockname()[1]


def _round3(tmp: Path, victim: Path, untouched) -> list:
    """The attacks of issue 21 (E1-E8, E10 and the nits): bus and port names, damaged sweep
    journals, schedulers that are not, identify's arguments and --out, the sweep's --set."""
    drives = ROOT / "configs/drives"
    scen = (ROOT / "configs/scenarios/bilateral1-no-delay.yaml").read_text()
    line = next(ln for ln in scen.splitlines() if ln.startswith("drives:"))

    def pair(name: str, master: Path, slave_text: str) -> str:
        (tmp / f"{name}-slave.yaml").write_text(slave_text)
        (tmp / f"{name}.yaml").write_text(scen.replace(
            line, f"drives: {{master: {master}, slave: {tmp / f'{name}-slave.yaml'}}}"))
        return str(tmp / f"{name}.yaml")

    hub = pair("hub-two-names", drives / "virtual-servo-hub-master.yaml",
               f"include: {drives / 'virtual-servo-hub-slave.yaml'}\n"
               "drive: {bus: {options: {host: localhost}}}\n")
    tcp_port = next(ln.split("socket://127.0.0.1:")[1].split('"')[0] for ln in
                    (drives / "virtual-servo-tcp-master.yaml").read_text().splitlines()
                    if "socket://127.0.0.1:" in ln and not ln.lstrip().startswith("#"))
    serial = pair("serial-two-names", drives / "virtual-servo-tcp-master.yaml",
                  f"include: {drives / 'virtual-servo-tcp-slave.yaml'}\n"
                  f"drive: {{port: 'socket://localhost:{tcp_port}'}}\n")
    spec = tmp / "sweep.yaml"
    spec.write_text("name: hostile\nbase: thesis4-cdob\nset: {duration_s: 0.2}\n"
                    "grid: {seed: [0]}\n")
    sweep = ["sweep", str(spec), "--workers", "0", "--quiet", "--no-plots"]

    def out_with(name: str, files: dict) -> str:
        d = tmp / name
        d.mkdir(exist_ok=True)
        for f, data in files.items():
            (d / f).write_bytes(data)
        return str(d)

    header = b"point,point_id,key\n0,abc,k\n"
    foreign = b"name,value\nalice,1\nbob,2"
    sweeps = {
        "e2": out_with("sweep-e2", {"results.csv": header + bytes(range(128, 256)) + b"\n"}),
        "e3a": out_with("sweep-e3a", {"results.csv": foreign}),
        "e3b": out_with("sweep-e3b", {"results.csv": header + bytes(1_100_000)}),
        "e3c": out_with("sweep-e3c", {"results.csv": bytes(4096)}),
        "parquet": out_with("sweep-parquet", {"results.parquet": b"PAR1"}),
    }
    link_out = tmp / "sweep-link"
    link_out.mkdir(exist_ok=True)
    (link_out / "results.parquet.tmp").symlink_to(victim)
    sweep_dir = out_with("a-sweep", {"sweep.json": b"{}\n"})
    ident = ["identify", str(drives / "direct-thesis-motor.yaml")]
    id_out = tmp / "ident"
    e10 = tmp / "sweep-e10"

    def same(d: str, data: bytes):
        return lambda: "" if (Path(d) / "results.csv").read_bytes() == data \
            else f"{d}/results.csv was changed"

    def e10_duration() -> str:
        runs = [json.loads(p.read_text()) for p in e10.glob("points/*/run.json")]
        got = {r["config"]["duration_s"] for r in runs}
        return "" if got == {0.3} else f"ran with duration_s {sorted(got)}, not 0.3"

    def id_kept() -> str:
        return "" if (id_out / "identify.yaml").exists() and \
            (id_out / "identify.yaml").read_bytes() == _first_identification[0] \
            else "the first identification was overwritten"

    def id_first() -> str:
        _first_identification[:] = [(id_out / "identify.yaml").read_bytes()]
        return ""

    ok = lambda: ""  # noqa: E731
    bad = {2}
    mute = _mute_listener()
    hubby = _mute_listener(b"< hi >")
    return [
        ("E1 one hub named 127.0.0.1 and localhost", ["check", hub], bad, ok),
        ("E1 one serial socket named two ways", ["check", serial], bad, ok),
        ("E2 non-UTF-8 bytes in a sweep journal", [*sweep, "--out", sweeps["e2"]], bad,
         same(sweeps["e2"], header + bytes(range(128, 256)) + b"\n")),
        ("E3 foreign results.csv, no final newline", [*sweep, "--out", sweeps["e3a"]], bad,
         same(sweeps["e3a"], foreign)),
        ("E3 1.1 MiB of NUL after the last row", [*sweep, "--out", sweeps["e3b"]], bad,
         same(sweeps["e3b"], header)),
        ("E3 an all-NUL results.csv", [*sweep, "--out", sweeps["e3c"]], bad,
         same(sweeps["e3c"], bytes(4096))),
        ("E4 --scheduler tcp://127.0.0.1:abc", [*sweep[:2], "--scheduler", "tcp://127.0.0.1:abc",
                                                "--out", str(tmp / "s-e4a")], bad, ok),
        ("E4 --scheduler inproc://x", [*sweep[:2], "--scheduler", "inproc://x",
                                       "--out", str(tmp / "s-e4b")], bad, ok),
        ("E5 --scheduler at a mute socket", [*sweep[:2], "--scheduler", f"tcp://127.0.0.1:{mute}",
                                             "--out", str(tmp / "s-e5a")], bad, ok),
        ("E5 --scheduler at a hub-like greeter", [*sweep[:2], "--scheduler",
                                                  f"tcp://127.0.0.1:{hubby}",
                                                  "--out", str(tmp / "s-e5b")], bad, ok),
        ("E7 identify --excitation-time 1e9", [*ident, "--excitation-time", "1e9",
                                               "--out", str(tmp / "i1")], bad, ok),
        ("E7 identify --excitation-time inf", [*ident, "--excitation-time", "inf",
                                               "--out", str(tmp / "i2")], bad, ok),
        ("E7 identify --speeds 1e308", [*ident, "--speeds", "1e308", "--out", str(tmp / "i3")],
         bad, ok),
        ("E7 identify --stroke 1e-300", [*ident, "--stroke", "1e-300", "--out", str(tmp / "i4")],
         bad, ok),
        ("E7 identify --center nan", [*ident, "--center", "nan", "--out", str(tmp / "i5")],
         bad, ok),
        ("E8 first identification into --out", [*ident, "--out", str(id_out)], {0}, id_first),
        ("E8 second identification, same --out", [*ident, "--out", str(id_out)], bad, id_kept),
        ("E10 sweep --set over the spec's set:", [*sweep, "--record", "--set", "duration_s=0.3",
                                                   "--out", str(e10)], {0}, e10_duration),
        ("sweep: results.csv gone, parquet there", [*sweep, "--out", sweeps["parquet"]], bad, ok),
        ("sweep --workers 1000", [*sweep[:2], "--workers", "1000", "--out", str(tmp / "s-w")],
         bad, ok),
        ("sweep: symlinked results.parquet.tmp", [*sweep, "--out", str(link_out)], {0},
         untouched),
        ("run --out into a sweep's directory", ["run", SCENARIO, "--quiet", "--no-plots", "--set",
                                                "duration_s=0.3", "--out", sweep_dir, "--force"],
         bad, lambda: "a recording was written" if (Path(sweep_dir) / "samples.csv").exists()
         else ""),
        ("probe on a bilateral scenario", ["probe", "bilateral1-no-delay-canopen"], bad, ok),
        ("identify on a bilateral scenario", ["identify", "bilateral1-no-delay", "--out",
                                              str(tmp / "i-bilateral")], bad, ok),
    ]


#: the first identification's identify.yaml (E8: the second must leave it)
_first_identification: list = []


# -- issue 21 (CLI, packaging, bilateral ranges): E11, E14 and the nits ----------------------
def attacks_issue21_cli(tmp: Path) -> list[tuple[str, list[str], set[int], callable]]:
    """The CLI attacks of issue 21's round: no servo on the hub, a CAN log format python-can
    cannot write here, absurd bilateral values, a lag range longer than the Smith history."""
    import importlib.util
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    hub = str(ROOT / "configs/drives/virtual-servo-hub.yaml")
    inprocess = str(ROOT / "configs/drives/virtual-servo-inprocess.yaml")
    bil = ["check", "bilateral5b-self-correcting-sine", "--set"]
    run = ["run", SCENARIO, "--quiet", "--no-plots", "--set", "duration_s=0.3"]

    def absent(name: str):
        return lambda: f"{tmp / name} was created" if (tmp / name).exists() else ""

    out = [
        ("E11 no servo on the hub (run)", [*run, "--drive", hub, "--set",
                                           f"drive.bus.options.port={port}", "--out", "nohub"],
         {2}, absent("nohub")),
        ("E11 no servo on the hub (probe)", ["probe", hub, "--set",
                                             f"drive.bus.options.port={port}"], {3}, lambda: ""),
        ("nit --can-log on two direct drives", ["run", "bilateral1-no-delay", "--no-plots",
                                                "--can-log", "f.asc", "--out", "bilog"],
         {2}, absent("bilog")),
        ("nit bilateral max_lag_s beyond history_s", [*bil, "estimator.max_lag_s=1.5"], {2},
         lambda: ""),
    ]
    if importlib.util.find_spec("asammdf") is None:
        out.append(("E14 --can-log .mf4 without asammdf",
                    [*run, "--drive", inprocess, "--can-log", "x.mf4", "--out", "mf4"],
                    {2}, absent("mf4")))
    for key in ("operator.hand_stiffness_N_per_m", "bilateral.kf",
                "environment.stiffness_N_per_m", "bilateral.cdob_cutoff_rad_s"):
        out.append((f"nit {key}=1e308", [*bil, f"{key}=1e308"], {2}, lambda: ""))
    return out


def _binary_recording(tmp: Path) -> Path:
    d = tmp / "binary-rec"
    d.mkdir(exist_ok=True)
    (d / "samples.csv").write_bytes(os.urandom(4096))
    return d


def _bad_json_recording(tmp: Path) -> Path:
    d = tmp / "badjson-rec"
    d.mkdir(exist_ok=True)
    (d / "samples.csv").write_text("t,x\n0,1\n")
    (d / "run.json").write_text("[1, 2, 3]")
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hil", default=str(Path(sys.executable).with_name("hil")))
    ap.add_argument("--keep", action="store_true", help="keep the scratch directory")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hil-hostile-"))
    failures = 0
    try:
        for name, argv, allowed, check in [*attacks(tmp), *attacks_issue21_cli(tmp)]:
            t0 = time.monotonic()
            try:
                r = subprocess.run([args.hil, *argv], capture_output=True, text=True,
                                   errors="replace", cwd=tmp, timeout=TIMEOUT_S)
                rc, err = r.returncode, r.stderr
            except subprocess.TimeoutExpired:
                rc, err = None, f"no answer within {TIMEOUT_S} s"
            problems = []
            if rc not in allowed:
                problems.append(f"exit {rc}, expected {sorted(allowed)}")
            if "Traceback" in err:
                problems.append("traceback on stderr")
            extra = check()
            if extra:
                problems.append(extra)
            failures += bool(problems)
            first = next((ln for ln in err.splitlines() if ln.strip()), "")
            print(f"{'ok ' if not problems else 'BAD'} {name:<42} exit {rc} "
                  f"{time.monotonic() - t0:5.1f} s  {'; '.join(problems) or first[:110]}")
    finally:
        if args.keep:
            print(f"scratch directory kept: {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"{failures} attack(s) misbehaved")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
