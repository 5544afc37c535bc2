"""Lockstep loop speed on the direct plant: simulated time / wall time.

Runs a 10 s scenario at 1 kHz (default thesis4-cdob) with its recording written, several
times, and prints the best and median ratio of simulated to wall time. Target: >= 200x.
Also runs the self-correcting sinusoidal case at a 0.1 ms cycle (window 0.3 s = 3000 samples,
lags up to 0.5 s): target at least real-time speed (ratio >= 1).

    python bench/loop_speed.py [--repeat 5]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile

from _common import scenario_path, table, verdict

from hil.config import load_config
from hil.session import Session


def ratios(path: str, overrides: list[str], repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        cfg = load_config(path, overrides)
        with tempfile.TemporaryDirectory() as d:
            res = Session(cfg, out_dir=d).run()
        if res.outcome != "completed":
            raise SystemExit(f"{path}: run ended {res.outcome}: {res.stop_reason}")
        out.append(res.summary["metrics"]["simulated_s"] / res.summary["wall_s"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scenario", default="thesis4-cdob")
    args = ap.parse_args(argv)
    rows, ok_all = [], True
    r1 = ratios(scenario_path(args.scenario), ["duration_s=10", "sample_time_s=0.001"], args.repeat)
    ok = max(r1) >= 200
    ok_all &= ok
    rows.append([f"{args.scenario} 10 s @ 1 kHz", f"{max(r1):.0f}x", f"{statistics.median(r1):.0f}x",
                 ">= 200x", verdict(ok)])
    r2 = ratios(scenario_path("thesis7-self-correcting-sine"),
                ["duration_s=3", "sample_time_s=0.0001", "estimator.window_s=0.3",
                 "estimator.max_lag_s=0.5"], max(1, args.repeat // 2))
    ok = max(r2) >= 1.0
    ok_all &= ok
    rows.append(["thesis7 3 s @ 10 kHz (W 3000, 5000 lags)", f"{max(r2):.1f}x",
                 f"{statistics.median(r2):.1f}x", ">= 1x", verdict(ok)])
    print(table(rows, ["case", "best sim/wall", "median", "target", ""]))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
