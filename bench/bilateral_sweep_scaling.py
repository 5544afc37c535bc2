"""Bilateral sweeps on the process pool: throughput on 2 workers against 1 worker, in one run.

The same bilateral sweep (four-channel, 4 compensations x 3 round trips x SEEDS seeds, 8 s
sessions at 1 kHz, the probe on) runs on 1 and on 2 local worker processes, each sweep in a
fresh process (start-up, checks, table included), alternated over the rounds; the best round
of each is kept (the least disturbed by other work on the machine). Beside it, the ratio two
plain busy loops get from the machine at that moment. Target: 2 workers >= 1.7x of 1 worker.

    .venv/bin/python bench/bilateral_sweep_scaling.py [--rounds 3] [--seeds 10]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from sweep import spin_ratio
from sweep import sweep as run_sweep_process

from _common import ROOT, table, verdict

SPEC = """\
name: bilateral-scaling
base: {base}
set:
  operator.probe: {{amplitude_m: 0.0005, frequency_hz: 1.0}}
grid:
  method:
    none: {{bilateral.compensation: none}}
    cdob: {{bilateral.compensation: cdob}}
    smith-correlation: {{bilateral.compensation: smith_adaptive}}
    smith-echo: {{bilateral.compensation: smith_adaptive, bilateral.delay_source: echo}}
  delay:
    const-0.1: {{link.round_trip: {{kind: constant, delay_s: 0.1}}}}
    const-0.2: {{link.round_trip: {{kind: constant, delay_s: 0.2}}}}
    sine: {{link.round_trip: {{kind: sine, offset_s: 0.2, amplitude_s: 0.05,
            frequency_hz: 0.1591549430918953}}}}
  seed: {seeds}
"""
BASE = os.path.join(ROOT, "configs", "scenarios", "bilateral5a-self-correcting-constant.yaml")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="alternated rounds (best of each)")
    ap.add_argument("--seeds", type=int, default=10, help="seeds per cell (12 cells)")
    args = ap.parse_args()
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "spec.yaml"
        spec.write_text(SPEC.format(base=BASE, seeds=list(range(1, args.seeds + 1))))
        runs: dict[int, list] = {1: [], 2: []}
        spins = []
        for rnd in range(args.rounds):
            spins.append(spin_ratio())
            for w in (1, 2):
                runs[w].append(run_sweep_process(spec, Path(tmp) / f"w{w}-{rnd}", w))
    best = {w: min(runs[w], key=lambda r: r["outer_wall_s"]) for w in runs}
    n = best[1]["ran"]
    tp = {w: n / best[w]["outer_wall_s"] for w in best}
    ratio = tp[2] / tp[1]
    run_tp = {w: n / min(r["run_s"] for r in runs[w]) for w in runs}
    rows = [[f"bilateral sweep, {n} sessions of 8 s, whole sweeps",
             f"1 worker {tp[1]:.2f}/s, 2 workers {tp[2]:.2f}/s", f"{ratio:.2f}x", ">= 1.7x",
             verdict(ratio >= 1.7)],
            ["  each round, 2 workers / 1",
             ", ".join(f"{runs[1][i]['outer_wall_s'] / runs[2][i]['outer_wall_s']:.2f}x"
                       for i in range(args.rounds)), "", "", ""],
            ["  run phase only", f"1 worker {run_tp[1]:.2f}/s, 2 workers {run_tp[2]:.2f}/s",
             f"{run_tp[2] / run_tp[1]:.2f}x", "", ""],
            ["  the machine then: 2 busy loops / 1",
             "rounds " + ", ".join(f"{x:.2f}x" for x in spins), f"{max(spins):.2f}x",
             "(2.0 idle)", ""]]
    load1 = os.getloadavg()
    print(table(rows, ["figure", "measured", "result", "target", "verdict"]))
    print(f"\nload average (1 min) before {load0[0]:.2f}, after {load1[0]:.2f} on "
          f"{os.cpu_count()} CPUs (other work on the machine lowers the ratios)")
    return 0 if ratio >= 1.7 else 1


if __name__ == "__main__":
    sys.exit(main())
