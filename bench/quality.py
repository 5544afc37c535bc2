"""Delay-estimate and tracking quality per scenario, beside an oracle run.

For each scenario: the round-trip estimate error (RMSE, p95 of |rtt_est - rtt_true| after the
first valid estimate), time to the first valid estimate, tracking RMS (x - x_ref and the
forward-delay-shifted variant) beside an oracle run of the same scenario and seed whose Smith
predictor is given the true, time-varying round trip (``delay_source: echo``), and the
reaction-force estimate error relative to the peak contact force.

Targets: constant 0.2 s from 0.18 s: RMSE <= 1 ms and first valid <= 0.6 s; 0.2 + 0.05 sin t:
RMSE <= 4 ms; tracking RMS <= 1.2x the oracle's (constant, sine, reaching); reaction force
error <= 5 % of the peak contact force.

Then the generated trace family (``hil.traces``, every kind x ``--seeds`` seeds, 20 s sessions,
2 worker processes; see ``bench/_family.py``): per kind and over the whole family, median and
worst seed of the shaped estimate RMSE, its ratio to the floor (RMSE of the trailing window
mean of the true round trip), the raw estimate RMSE, the longest error above 40 ms after a route
change, tracking RMS / oracle's (also with forward loss bursts left out), and the worst RMS of
the round trip's forward-loss part, which no estimate without an echo can follow. Targets
(family): shaped RMSE <= 2x floor and <= 6 ms (median seed), <= 12 ms (worst seed); no error
above 40 ms for longer than 0.5 s after a route change; tracking within 1.3x of the oracle on
every seed; no safety stop.

    python bench/quality.py [--json out.json] [--seeds 20] [--no-family] [--no-thesis]
                            [--set key=value ...]   (overrides for every family session)
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time

import numpy as np

from _common import scenario_path, table, verdict
from _family import run_one

from hil.config import load_config
from hil.session import Session
from hil.traces import KINDS

SCENARIOS = ["thesis6-self-correcting-constant", "thesis7-self-correcting-sine",
             "thesis8-position-reaching", "thesis9a-contact-constant", "thesis9b-contact-sine",
             "trace-replay"]


def run(name: str, overrides=()) -> dict:
    res = Session(load_config(scenario_path(name), list(overrides)), out_dir=None).run()
    s = res.summary
    return {"outcome": res.outcome, **s["estimator"], **s["reaction_force"],
            "tracking_rms_m": s["metrics"]["tracking_rms_m"],
            "tracking_rms_shifted_m": s["metrics"]["tracking_rms_shifted_m"]}


def ms(v):
    return "-" if v is None else f"{v * 1e3:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--seeds", type=int, default=20, help="seeds per trace kind")
    ap.add_argument("--duration-s", type=float, default=20.0, help="family session length")
    ap.add_argument("--no-family", action="store_true")
    ap.add_argument("--no-thesis", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every family session (repeatable)")
    args = ap.parse_args(argv)
    checks, out = [], {}
    if not args.no_thesis:
        thesis(checks, out)
    if not args.no_family:
        family(checks, out, args.seeds, args.duration_s, tuple(args.set))
    for text, ok in checks:
        print(f"{verdict(ok)}  {text}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0 if all(ok for _, ok in checks) else 1


def family(checks, out, seeds, duration_s, overrides=()) -> None:
    t0 = time.perf_counter()
    jobs = [(kind, seed, duration_s, overrides) for kind in KINDS for seed in range(seeds)]
    with multiprocessing.Pool(2) as pool:
        res = pool.map(run_one, jobs, chunksize=2)
    wall = time.perf_counter() - t0
    rows = []
    for kind in KINDS + ("family",):
        r = [x for x in res if kind in (x["kind"], "family")]

        def col(key, scale=1.0, r=r):
            return np.array([np.nan if x[key] is None else x[key] * scale for x in r])

        rmse, floor, raw = col("rmse_s", 1e3), col("floor_s", 1e3), col("raw_rmse_s", 1e3)
        ratio, track, ep = rmse / floor, col("tracking_ratio"), col("route_episode_s")
        inv = col("invisible_s", 1e3)
        # tracking ratio outside forward loss bursts (the ratio itself where a trace has none)
        vis = np.array([x["tracking_ratio"] if x.get("tracking_ratio_visible") is None
                        else x["tracking_ratio_visible"] for x in r])
        stops = sum(x["outcome"] != "completed" for x in r)
        rows.append([kind, len(r), f"{np.median(rmse):.2f}", f"{np.max(rmse):.2f}",
                     f"{np.median(floor):.2f}", f"{np.median(ratio):.2f}", f"{np.max(ratio):.2f}",
                     f"{np.nanmedian(raw):.2f}", f"{np.max(col('max_err_s', 1e3)):.0f}",
                     f"{np.max(ep):.3f}", f"{np.median(track):.3f}", f"{np.max(track):.3f}",
                     f"{np.max(vis):.3f}", f"{np.max(inv):.2f}", stops])
        if kind == "family":
            checks += [
                ("family: shaped RMSE <= 2x floor (median seed)", np.median(ratio) <= 2.0),
                ("family: shaped RMSE <= 6 ms (median seed)", np.median(rmse) <= 6.0),
                ("family: shaped RMSE <= 12 ms (worst seed)", np.max(rmse) <= 12.0),
                ("family: error > 40 ms for <= 0.5 s after a route change", np.max(ep) <= 0.5),
                ("family: tracking <= 1.3x oracle on every seed", np.max(track) <= 1.3),
                ("family: no safety stop", stops == 0)]
    print(table(rows, ["kind", "runs", "rmse ms med", "worst", "floor med", "ratio med",
                       "ratio worst", "raw med", "max err ms", "route ep s", "track med",
                       "track worst", "no fwd loss", "invisible ms", "stops"]))
    print("no fwd loss: worst tracking ratio with every forward loss burst and 1 s after it "
          "left out; invisible ms: worst RMS of the effective round trip's forward-loss part "
          "(no estimate without an echo sees it)")
    print(f"family: {len(jobs)} traces x 2 sessions of {duration_s:g} s in {wall:.0f} s "
          f"(2 workers)\n")
    out["family"] = res


def thesis(checks, out) -> None:
    rows = []
    for name in SCENARIOS:
        est = run(name)
        oracle = run(name, ["controller.delay_source=echo"])
        ratio = est["tracking_rms_m"] / oracle["tracking_rms_m"]
        ratio_s = est["tracking_rms_shifted_m"] / oracle["tracking_rms_shifted_m"]
        out[name] = {"estimator": est, "oracle": oracle, "tracking_ratio": ratio,
                     "tracking_ratio_shifted": ratio_s}
        rel = est.get("f_ext_err_rel_peak")
        rows.append([name, est["outcome"], ms(est["rtt_est_rmse_s"]), ms(est["rtt_est_p95_s"]),
                     "-" if est["first_valid_s"] is None else f"{est['first_valid_s']:.3f}",
                     f"{est['tracking_rms_m'] * 1e3:.3f}", f"{oracle['tracking_rms_m'] * 1e3:.3f}",
                     f"{ratio:.3f}", f"{ratio_s:.3f}", "-" if rel is None else f"{rel * 100:.1f}%"])
        if name == "thesis6-self-correcting-constant":
            checks.append((f"{name}: RMSE <= 1 ms", est["rtt_est_rmse_s"] <= 1e-3))
            checks.append((f"{name}: first valid <= 0.6 s", est["first_valid_s"] <= 0.6))
        if name == "thesis7-self-correcting-sine":
            checks.append((f"{name}: RMSE <= 4 ms", est["rtt_est_rmse_s"] <= 4e-3))
        if name in ("thesis6-self-correcting-constant", "thesis7-self-correcting-sine",
                    "thesis8-position-reaching"):
            checks.append((f"{name}: tracking RMS <= 1.2x oracle", ratio <= 1.2))
        if rel is not None:
            checks.append((f"{name}: reaction force error <= 5% of peak", rel <= 0.05))
    print(table(rows, ["scenario", "outcome", "rmse ms", "p95 ms", "first s", "track mm",
                       "oracle mm", "ratio", "ratio(shift)", "f_ext err"]))
    print()


if __name__ == "__main__":
    sys.exit(main())
