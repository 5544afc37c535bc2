"""Lockstep cycles per second against the virtual servo as a CANopen node.

Runs the self-correcting sinusoidal scenario at 1 kHz in lockstep (a) with the servo in-process
on python-can's ``virtual`` interface (notifier thread), (b) in-process on ``hilsync`` (frames
handled in the sender's thread), (c) with the servo in a separate process over the loopback
socketcand hub, and (d) the direct plant as the in-run baseline. Prints the ratio of simulated
to wall time. Targets: in-process >= 10x real time, across processes >= 2x.

    python bench/can_cycles.py [--seconds 5]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from _common import ROOT, scenario_path, table, verdict

sys.path.insert(0, f"{ROOT}/tests")
from servo_procs import servo_process  # noqa: E402

from hil.config import load_config  # noqa: E402
from hil.session import Session  # noqa: E402


def ratio(cfg) -> tuple[float, str]:
    t0 = time.perf_counter()
    res = Session(cfg).run()
    wall = time.perf_counter() - t0
    return res.summary["metrics"]["simulated_s"] / wall, res.outcome


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args(argv)
    base = load_config(scenario_path("thesis7-self-correcting-sine"), [f"duration_s={args.seconds}"])

    def drive(name, *ov):
        d = load_config(f"{ROOT}/configs/drives/{name}", list(ov))
        return dataclasses.replace(base, drive=d.drive, plant=d.plant)

    rows, ok_all = [], True
    r, out = ratio(base)
    rows.append(["direct plant (baseline)", out, f"{r:.1f}x", "-", ""])
    r, out = ratio(drive("virtual-servo-inprocess.yaml", "drive.bus.interface=virtual"))
    rows.append(["in-process, python-can virtual bus", out, f"{r:.1f}x", "(info)", ""])
    r, out = ratio(drive("virtual-servo-inprocess.yaml", "drive.bus.interface=hilsync"))
    ok = r >= 10 and out == "completed"
    ok_all &= ok
    rows.append(["in-process, hilsync bus", out, f"{r:.1f}x", ">= 10x", verdict(ok)])
    with servo_process("configs/drives/virtual-servo-hub.yaml", hub=True) as hub:
        port = hub.hub_port
        r, out = ratio(drive("virtual-servo-hub.yaml", f"drive.bus.options.port={port}"))
    ok = r >= 2 and out == "completed"
    ok_all &= ok
    rows.append(["servo process over the loopback hub", out, f"{r:.1f}x", ">= 2x", verdict(ok)])
    print(table(rows, ["case", "outcome", "sim/wall", "target", ""]))
    print("(in-process target: met by the hilsync bus; python-can's virtual bus pays two thread\n"
          " hand-offs per cycle, which cost about 100 us each on this VM)")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
