"""The self-correcting Smith from any start guess: outcome and tracking RMS per start guess.

For each true round trip (constant 0.05, 0.1, 0.2, 0.3 s; a step 0.1 -> 0.2 s at 8 s; the
bundled wifi-congestion trace, which starts near 0.19 s; a trace of the generated family that
starts near 0.10 s: the first ``drift`` seed whose first round trip is within 10 ms of 0.10 s)
the results matrix's self-correcting Smith (``configs/sweeps/compensation-vs-delay.yaml``:
thesis4's plant and gains, correlation estimate over a 0.12 s window, lags to 0.45 s, 0.05 N
dither, 0.02 N plant force noise, 20 s, seed 1) is started from 0.25x to 4x the profile's
first round trip, with ``controller.safe_start: none`` (the Smith from the guess at once) and
``cdob`` (the CDOB until the estimate is confirmed; the default).

Printed per start guess and mode: the outcome (``ok``, or ``stop@T`` with the time [s] of the
safety stop) and the tracking RMS [mm] (``metrics.tracking_rms_shifted_m``: the recorded
encoder position against the reference delayed by the true forward age of the command being
applied, both from the recording: truth, not an estimate), and for ``cdob`` the time of the
handover to the Smith [s]. Target: every start from 0.25x to 4x completes.

    python bench/start_guess.py [--source correlation|fused|echo] [--workers 2] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile

from _common import ROOT, table, verdict

from hil.config import load_config
from hil.session import Session

FACTORS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
MODES = ("none", "cdob")
#: the matrix's self-correcting Smith (compensation-vs-delay.yaml), history for 4 x 0.3 s
BASE = ("duration_s=20", "plant.force_noise_N=0.02", "seed=1", "recording.plots=false",
        "controller.kind=smith_adaptive", "controller.history_s=1.5",
        "estimator={window_s: 0.12, max_lag_s: 0.45, excitation_N: 0.05}")
WIFI = os.path.join(ROOT, "configs", "traces", "wifi-congestion.csv")
#: the family trace: the first drift seed whose first round trip is this near 0.10 s
TRACE_START_S, TRACE_TOL_S = 0.10, 0.01


def family_trace(folder: str) -> tuple[str, float, str]:
    """(path, first round trip [s], label) of the first drift trace starting near 0.10 s."""
    from hil.traces import generate

    for seed in range(1000):
        tr = generate("drift", seed, duration_s=21.0)
        if abs(float(tr.rtt[0]) - TRACE_START_S) <= TRACE_TOL_S:
            path = os.path.join(folder, f"drift-{seed}.csv")
            tr.write_csv(path)
            return path, float(tr.rtt[0]), f"drift seed {seed}"
    raise SystemExit("no drift seed starts near 0.10 s")


def profiles(folder: str) -> list[tuple[str, str, float]]:
    """(label, link.round_trip override, first round trip [s])."""
    from hil.config import read_trace

    out = [(f"const {d:g}", f"{{kind: constant, delay_s: {d}}}", d) for d in (0.05, 0.1, 0.2, 0.3)]
    out.append(("step 0.1->0.2", "{kind: step, delay_s: 0.1, after_s: 0.2, step_time_s: 8.0}", 0.1))
    w = read_trace(WIFI)
    out.append(("trace wifi", f"{{kind: trace, file: {WIFI}}}",
                float(w["forward"][0] + w["backward"][0])))
    path, rtt0, label = family_trace(folder)
    out.append((f"trace {label}", f"{{kind: trace, file: {path}, extend: hold}}", rtt0))
    return out


def run_one(job: tuple) -> dict:
    label, link, rtt0, factor, mode, source = job
    guess = round(factor * rtt0, 4)
    cfg = load_config(os.path.join(ROOT, "configs", "scenarios", "thesis4-cdob.yaml"),
                      [*BASE, f"link.round_trip={link}", f"controller.smith_delay_s={guess}",
                       f"controller.safe_start={mode}", f"controller.delay_source={source}"])
    res = Session(cfg, out_dir=None).run()
    m = res.summary["metrics"]
    return {"profile": label, "rtt0_s": rtt0, "factor": factor, "guess_s": guess, "mode": mode,
            "outcome": res.outcome, "stop_s": m["simulated_s"] if res.outcome != "completed"
            else None, "tracking_rms_shifted_m": m["tracking_rms_shifted_m"],
            "handover_s": res.summary["safe_start"]["handover_s"]}


def cell(r: dict) -> str:
    if r["outcome"] != "completed":
        return f"stop@{r['stop_s']:.2f}"
    return f"ok {r['tracking_rms_shifted_m'] * 1e3:.3g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", default="correlation", choices=("correlation", "fused", "echo"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        jobs = [(label, link, rtt0, f, mode, args.source)
                for label, link, rtt0 in profiles(folder) for f in FACTORS for mode in MODES]
        if args.workers > 1:
            with multiprocessing.get_context("fork").Pool(args.workers) as pool:
                results = pool.map(run_one, jobs, chunksize=1)
        else:
            results = [run_one(j) for j in jobs]
    by = {(r["profile"], r["factor"], r["mode"]): r for r in results}
    names = list(dict.fromkeys(r["profile"] for r in results))
    print(f"delay source: {args.source}; tracking RMS [mm] on the recorded truth "
          f"(tracking_rms_shifted_m); stop@T: safety stop at T [s]")
    for mode in MODES:
        rows = []
        for p in names:
            rr = [by[(p, f, mode)] for f in FACTORS]
            row = [f"{p} ({rr[0]['rtt0_s']:.3g} s)"] + [cell(r) for r in rr]
            if mode == "cdob":
                h = [r["handover_s"] for r in rr if r["handover_s"] is not None]
                row.append(f"{min(h):.2f}-{max(h):.2f}" if h else "-")
            rows.append(row)
        head = ["safe_start: " + mode] + [f"{f:g}x" for f in FACTORS] + \
            (["handover s"] if mode == "cdob" else [])
        print()
        print(table(rows, head))
    print()
    for mode in MODES:
        rr = [r for r in results if r["mode"] == mode]
        done = sum(r["outcome"] == "completed" for r in rr)
        print(f"safe_start {mode}: {done} of {len(rr)} starts (0.25x-4x) complete  "
              f"[{verdict(done == len(rr)) if mode == 'cdob' else 'baseline'}]")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"source": args.source, "results": results}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
