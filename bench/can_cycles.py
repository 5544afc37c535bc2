"""Lockstep cycles per second against the virtual servo as a CANopen node.

Runs the self-correcting sinusoidal scenario at 1 kHz in lockstep (a) with the servo in-process
on python-can's ``virtual`` interface (notifier thread), (b) in-process on ``hilsync`` (frames
handled in the sender's thread), (c) with the servo in a separate process over the loopback
socketcand hub, and (d) the direct plant as the in-run baseline, through the per-cycle path
(Python calls the drive and the cycle every sample, as a bus session does; the compiled fast
path a direct lockstep run takes now did not exist when the baseline ratio was measured).
Prints the ratio of simulated to wall time, and the hub's rate as a fraction of the direct
plant's measured in the same run (host speed cancels out of most of that one). Targets:
in-process >= 10x real time, across processes >= 2x, and a hub/direct ratio of at least twice
the one measured before the hub path batched its frames and served the servo in the hub's
thread: ``--baseline-ratio`` (default 1/36, measured so on a slow host). The ratio still
depends on the host (the direct plant is bound by compute, the hub by wake-ups and system
calls) and on the direct path's own speed, which has grown since (the compiled cycle, the
formatter: 250-420x real time here now): the ratio target reads against a baseline of older
code, so measure the baseline with this script at the commit before that change, on the host
that judges.

The direct and hub cases run ``--repeat`` times, alternating, and the best of each is kept: on
a shared machine the slowest runs measure the neighbours.

    python bench/can_cycles.py [--seconds 5] [--repeat 3] [--hub-only] [--baseline-ratio 1/36]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from _common import ROOT, scenario_path, table, verdict

from hil.config import load_config
from hil.session import Session
from virtual_servo.testing import servo_process

#: hub cycles/s over direct cycles/s before the batching, on a slow host
BASELINE_RATIO = "1/36"


def parse_ratio(text: str) -> float:
    """``1/36`` or ``0.028`` -> float."""
    num, _, den = str(text).partition("/")
    return float(num) / float(den) if den else float(num)


class PerCycleSession(Session):
    """A session without the compiled lockstep fast path (the cycle structure of a bus
    session, and of every direct session when the baseline ratio was measured)."""

    def _block_cycles(self) -> bool:
        return False


def ratio(cfg) -> tuple[float, str]:
    t0 = time.perf_counter()
    res = PerCycleSession(cfg).run()
    wall = time.perf_counter() - t0
    return res.summary["metrics"]["simulated_s"] / wall, res.outcome


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=3, help="runs of the direct and hub cases")
    ap.add_argument("--hub-only", action="store_true", help="only the direct and hub cases")
    ap.add_argument("--baseline-ratio", default=BASELINE_RATIO,
                    help="hub/direct ratio before the batching, on this host (e.g. 1/85); "
                         "the target is twice it")
    args = ap.parse_args(argv)
    target = 2.0 * parse_ratio(args.baseline_ratio)
    base = load_config(scenario_path("thesis7-self-correcting-sine"), [f"duration_s={args.seconds}"])

    def drive(name, *ov):
        d = load_config(f"{ROOT}/configs/drives/{name}", list(ov))
        return dataclasses.replace(base, drive=d.drive, plant=d.plant)

    rows, ok_all = [], True
    direct, hub_runs, hub_outcomes = [], [], []
    ratio(base)  # warm-up: imports, first allocations
    with servo_process("configs/drives/virtual-servo-hub.yaml", hub=True) as hub:
        hub_cfg = drive("virtual-servo-hub.yaml", f"drive.bus.options.port={hub.hub_port}")
        for _ in range(max(1, args.repeat)):
            direct.append(ratio(base)[0])
            r, out = ratio(hub_cfg)
            hub_runs.append(r)
            hub_outcomes.append(out)
    d_best, h_best = max(direct), max(hub_runs)
    rows.append(["direct plant, per-cycle path (baseline)", "completed", f"{d_best:.1f}x", "-", ""])
    if not args.hub_only:
        r, out = ratio(drive("virtual-servo-inprocess.yaml", "drive.bus.interface=virtual"))
        rows.append(["in-process, python-can virtual bus", out, f"{r:.1f}x", "(info)", ""])
        r, out = ratio(drive("virtual-servo-inprocess.yaml", "drive.bus.interface=hilsync"))
        ok = r >= 10 and out == "completed"
        ok_all &= ok
        rows.append(["in-process, hilsync bus", out, f"{r:.1f}x", ">= 10x", verdict(ok)])
    out = "completed" if all(o == "completed" for o in hub_outcomes) else ",".join(hub_outcomes)
    ok = h_best >= 2 and out == "completed"
    ok_all &= ok
    rows.append(["servo process over the loopback hub", out, f"{h_best:.1f}x", ">= 2x",
                 verdict(ok)])
    rel = h_best / d_best
    ok = rel >= target
    ok_all &= ok
    rows.append(["hub / direct (same run)", "", f"1/{1 / rel:.1f}",
                 f">= 1/{1 / target:.0f}", verdict(ok)])
    print(table(rows, ["case", "outcome", "sim/wall", "target", ""]))
    print(f"(best of {len(direct)}: direct {', '.join(f'{x:.1f}' for x in direct)}; "
          f"hub {', '.join(f'{x:.2f}' for x in hub_runs)}; ratio target: 2 x the baseline "
          f"{args.baseline_ratio})")
    if not args.hub_only:
        print("(in-process target: met by the hilsync bus; python-can's virtual bus pays two\n"
              " thread hand-offs per cycle, which cost about 100 us each on this VM)")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
