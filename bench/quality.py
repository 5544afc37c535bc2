"""Delay-estimate and tracking quality per scenario, beside an oracle run.

For each scenario: the round-trip estimate error (RMSE, p95 of |rtt_est - rtt_true| after the
first valid estimate), time to the first valid estimate, tracking RMS (x - x_ref and the
forward-delay-shifted variant) beside an oracle run of the same scenario and seed whose Smith
predictor is given the true, time-varying round trip (``delay_source: echo``), and the
reaction-force estimate error relative to the peak contact force.

Targets: constant 0.2 s from 0.18 s: RMSE <= 1 ms and first valid <= 0.6 s; 0.2 + 0.05 sin t:
RMSE <= 4 ms; tracking RMS <= 1.2x the oracle's (constant, sine, reaching); reaction force
error <= 5 % of the peak contact force.

    python bench/quality.py [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys

from _common import scenario_path, table, verdict

from hil.config import load_config
from hil.session import Session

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
    args = ap.parse_args(argv)
    rows, checks, out = [], [], {}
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
    for text, ok in checks:
        print(f"{verdict(ok)}  {text}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0 if all(ok for _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
