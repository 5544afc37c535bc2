"""Every bilateral compensation on a quick evaluation grid, scored on the recorded truth (issue
19, item 6: is smith_tdpa stable wherever the passivity methods are, and within 1.2x of the
best method on force tracking and felt stiffness in at least 75 % of the cells?).

Grid: walls 1000 / 5000 / 20000 N/m x round trips constant 0.1 / 0.2 / 0.3 s, 0.2 + 0.05 sin t
s, 0.2 + 0.1 sin(2 pi 0.3 t) s, the Wi-Fi trace x the four-channel stiff coupling
(bilateral2: Kp 8100, Kv 40) and position-force (bilateral6b); every method at its defaults
(the rules of docs/bilateral.md; nothing tuned on this grid), the delay estimate from the
correlation where a method needs one, the Smith started at 0.15 s.

Scores (recorded truth: the operator model's hand force f_h on the master, the plant's
contact force f_env on the slave, the measured positions):
- force tracking: rms(f_h(t) + f_env(t - tau)) / rms(f_env) over the run, tau in [0, 0.6] s
  the shift that minimises it (the felt force against the wall's true force, delay-aligned);
- felt stiffness: the slope of f_h against x_m over the cycles in contact (the wall's true
  force above 0.5 N; least squares), against the wall's Ke: max(k/Ke, Ke/k) (1 is
  transparent; a run that never presses the wall scores infinity);
- completed: no safety stop; stable: completed, and the peak contact force at most 3x the
  undelayed run's (the same wall, compensation none, no delay).
A method is within 1.2x of the best in a cell when its score is at most 1.2x the best stable
method's. Printed: per method the share of cells where it is stable, within 1.2x on force,
on stiffness and on both; and the speed (simulated / wall time) of each method, best of
``--speed-runs`` runs of bilateral5b on the direct backend.

    python bench/bilateral_methods.py [--speed-runs 3] [--speed-only]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from _common import ROOT, scenario_path, table

from hil.bilateral import COL, COMPENSATIONS, load_bilateral
from hil.bilateral_session import run_bilateral

WALLS = (1000.0, 5000.0, 20000.0)
DELAYS = {
    "0.1 s": ("link.round_trip={kind: constant, delay_s: 0.1}",),
    "0.2 s": ("link.round_trip={kind: constant, delay_s: 0.2}",),
    "0.3 s": ("link.round_trip={kind: constant, delay_s: 0.3}",),
    "sine": ("link.round_trip={kind: sine, offset_s: 0.2, amplitude_s: 0.05, "
             "frequency_hz: 0.15915494309189535}",),
    "fast sine": ("link.round_trip={kind: sine, offset_s: 0.2, amplitude_s: 0.1, "
                  "frequency_hz: 0.3}",),
    "trace": (f"link.round_trip={{kind: trace, file: {ROOT}/configs/traces/wifi-congestion.csv}}",),
}
ARCHS = {"four-channel": "bilateral2-none-constant",
         "position-force": "bilateral6b-position-force-none"}
METHODS = tuple(c for c in COMPENSATIONS if c != "smith")  # the fixed Smith needs the delay
CONTACT_N = 0.5  # [N]: in contact (the environment's true force), as the RLS's threshold
COMMON = ("bilateral.smith_delay_s=0.15", "estimator.window_s=0.3", "estimator.max_lag_s=0.5",
          "estimator.min_variance=1e-12", "link.max_delay_s=1.0")


def run(name: str, *sets: str):
    res = run_bilateral(load_bilateral(scenario_path(name), list(sets)))
    return res


def force_score(rec: np.ndarray, ts: float) -> float:
    fh, fe = rec[:, COL["f_h"]], rec[:, COL["f_env"]]
    ref = np.sqrt(np.mean(fe * fe))
    if not ref > 0:
        return float("nan")
    best = np.inf
    for lag in range(0, int(0.6 / ts) + 1, 5):
        e = fh[lag:] + fe[:len(fe) - lag]
        best = min(best, float(np.sqrt(np.mean(e * e))))
    return best / ref


def stiffness_score(rec: np.ndarray, ke: float) -> float:
    sel = np.abs(rec[:, COL["f_env"]]) > CONTACT_N
    if sel.sum() < 50:
        return float("inf")  # never pressed the wall: no stiffness felt
    xm, fh = rec[sel, COL["x_m"]], rec[sel, COL["f_h"]]
    k = np.polyfit(xm, fh, 1)[0]
    return max(k / ke, ke / k) if k > 0 else float("inf")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed-runs", type=int, default=3)
    ap.add_argument("--speed-only", action="store_true", help="only the speed of each method")
    args = ap.parse_args()
    if args.speed_only:
        return speed(args.speed_runs)
    delays = DELAYS
    cells = []
    for arch, name in ARCHS.items():
        for ke in WALLS:
            wall = (f"environment.stiffness_N_per_m={ke}",)
            undelayed = run(name, *COMMON, *wall, "bilateral.compensation=none",
                            "link.round_trip={kind: constant, delay_s: 0.0}")
            peak0 = float(np.nanmax(np.abs(undelayed.rec[:, COL["f_env"]])))
            for dname, dsets in delays.items():
                scores = {}
                for comp in METHODS:
                    res = run(name, *COMMON, *wall, *dsets, f"bilateral.compensation={comp}")
                    loaded = load_bilateral(scenario_path(name), list(wall))
                    ts = loaded.cfg.sample_time_s
                    peak = float(np.nanmax(np.abs(res.rec[:, COL["f_env"]])))
                    stable = res.outcome == "completed" and peak <= 3.0 * peak0
                    scores[comp] = (stable, force_score(res.rec, ts),
                                    stiffness_score(res.rec, ke), res.outcome == "completed")
                cells.append((arch, ke, dname, scores))
    rows = []
    n = len(cells)
    for comp in METHODS:
        st = fo = sf = both = done = 0
        stable_where_passive = True
        for _, _, _, sc in cells:
            stable, f, k, completed = sc[comp]
            done += completed
            best_f = min((v[1] for v in sc.values() if v[0]), default=np.inf)
            best_k = min((v[2] for v in sc.values() if v[0]), default=np.inf)
            ok_f = stable and f <= 1.2 * best_f
            ok_k = stable and k <= 1.2 * best_k
            st += stable
            fo += ok_f
            sf += ok_k
            both += ok_f and ok_k
            if (sc["wave"][0] or sc["tdpa"][0]) and not stable:
                stable_where_passive = False
        rows.append([comp, f"{done / n:.0%}", f"{st / n:.0%}", f"{fo / n:.0%}", f"{sf / n:.0%}", f"{both / n:.0%}",
                     "yes" if stable_where_passive else "no"])
    print(f"{n} cells ({len(ARCHS)} architectures x {len(WALLS)} walls x {len(delays)} delays);"
          f" scores on the recorded truth")
    print(table(rows, ["method", "completed", "stable", "force <= 1.2x best", "stiffness <= 1.2x best",
                       "both", "stable wherever wave or tdpa is"]))
    print()
    print("per cell: the best force score / the best stiffness score, and smith_tdpa's")
    crow = []
    for arch, ke, dname, sc in cells:
        stable = {c: v for c, v in sc.items() if v[0]}
        bf = min(stable, key=lambda c: stable[c][1]) if stable else "-"
        bk = min(stable, key=lambda c: stable[c][2]) if stable else "-"
        me = sc["smith_tdpa"]
        crow.append([arch, f"{ke:.0f}", dname,
                     f"{bf} {stable[bf][1]:.2f}" if stable else "-",
                     f"{bk} {stable[bk][2]:.2f}" if stable else "-",
                     f"{'stable' if me[0] else 'UNSTABLE'} {me[1]:.2f} / {me[2]:.2f}"])
    print(table(crow, ["architecture", "Ke N/m", "delay", "best force", "best stiffness",
                       "smith_tdpa force / stiffness"]))
    print()
    return speed(args.speed_runs)


def speed(runs: int) -> int:
    """Each method's simulated / wall time on bilateral5b, the best of ``runs``."""
    srows = []
    for comp in METHODS:
        best = best_cpu = 0.0
        for _ in range(runs):
            t0, c0 = time.perf_counter(), time.process_time()
            res = run("bilateral5b-self-correcting-sine", f"bilateral.compensation={comp}")
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            sim = res.summary["metrics"]["simulated_s"]
            best = max(best, sim / wall)
            best_cpu = max(best_cpu, sim / cpu) if cpu > 0 else best_cpu
        srows.append([comp, f"{best:.0f}x", f"{best_cpu:.0f}x",
                      "PASS" if best >= 100 else "FAIL"])
    print("speed, bilateral5b (8 s at 1 kHz), direct backend, lockstep, best of "
          f"{runs} (whole run_bilateral, target >= 100x on the wall clock; the CPU time of "
          f"this process beside it, less sensitive to a busy host)")
    print(table(srows, ["method", "simulated / wall", "simulated / CPU", "target"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
