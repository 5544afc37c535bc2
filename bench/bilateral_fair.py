"""Bilateral and remote force control judged fairly: every method tuned the same way on a
tuning grid, then scored on a different evaluation grid (docs/bilateral.md "Judged fairly").

For each architecture (four_channel, position_force, force) and each method (every value of
``hil.bilateral.COMPENSATIONS``, so methods added later join by themselves, plus
``smith_echo``: the self-correcting Smith fed by the echoed time stamp), the same candidate
gains (the design rule below) run on the TUNING grid; each method keeps the candidate with the
best score there; then it runs on the EVALUATION grid (other walls, round trips, a varying
delay, other operators), and the undelayed run of the same cell for the peak-force and
penetration ratios. Every point is a session of the sweep engine (direct backend, lockstep,
the process pool). Scores are on recorded truth (docs/bilateral.md "Metrics").

Output in DIR: ``bilateral_fair.md`` (the rule, the grids, the gains each method chose, per
architecture the best method per cell and each method's ratio to the best on force tracking
and felt stiffness, stability; beside them, not ranked, the force tracking relative to the
force's RMS), ``bilateral_fair_<architecture>.png`` (the same as heatmaps),
``bilateral_fair.json`` (every figure) and the sweeps' specs and tables under ``sweeps/``
(``--tables``: elsewhere).

    .venv/bin/python bench/bilateral_fair.py --out DIR [--workers N] [--tables DIR]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import yaml

from _common import ROOT

from hil.bilateral import COMPENSATIONS, PASSIVE_COMPENSATIONS
from hil.sweep.engines import ProcessPool, default_workers
from hil.sweep.runner import run_sweep
from hil.sweep.spec import load_spec
from hil.sweep.table import read_columns

ARCHITECTURES = ("four_channel", "position_force", "force")
SCENARIOS = Path(ROOT) / "configs" / "scenarios"
#: each architecture's base scenario (drives, wall position, estimator; gains from the rule)
BASE = {"four_channel": "bilateral5a-self-correcting-constant",
        "position_force": "bilateral6-position-force-smith",
        "force": "bilateral8-force-self-correcting"}

# ---- the gain rule (docs/bilateral.md "Judged fairly": written before measuring) ----------
#: lowest observer cut-off of the loop [rad/s]: the CDOB's 100 (the DOB and the velocity
#: filter are at 300); the coupling's natural frequency stays a factor MARGIN below it
LOWEST_CUTOFF_RAD_S = 100.0
MARGIN = 3.0
#: bilateral coupling: Kp = wn^2, Kv = 2 zeta wn (the differential mode x_m - x_s of
#: four-channel, the slave's tracking loop of position-force), wn <= 100 / 3 rad/s
WN_RAD_S = (10.0, 20.0, 30.0)
ZETA = (0.5, 0.7, 1.0)
#: force gain of the bilateral architectures: 1 (action = reaction in four-channel; the master
#: a free mass with the reflected force in position-force), position-force master damping =
#: the slave's Kv (the same damping rule on both sides)
KF_BILATERAL = 1.0
#: remote force control: a_s = Kf (f_ref - f) / Mn - Kd v. Kd limits the approach speed; an
#: uncompensated velocity loop under a round trip T is stable only for Kd T < pi/2, so the
#: smallest Kd (4 1/s: Kd T = 1.2 at T = 0.3 s) satisfies it on every evaluation delay, 15
#: only up to 0.1 s, 60 on none (a predictor's gains). Every method picks from the same nine.
KD_1_S = (4.0, 15.0, 60.0)
KF_FORCE = (0.01, 0.1, 0.5)

# ---- grids ------------------------------------------------------------------------------
HAND_DAMPING_NS_PER_M = 20.0
TUNING = {"walls": (2000.0, 10000.0), "delays": {"const-0.15": {"kind": "constant",
                                                                "delay_s": 0.15},
                                                 "const-0.25": {"kind": "constant",
                                                                "delay_s": 0.25}},
          "hands": (600.0,)}
SINE = {"kind": "sine", "offset_s": 0.2, "amplitude_s": 0.05, "frequency_hz": 1 / (2 * math.pi)}
EVALUATION = {"walls": (1000.0, 5000.0, 20000.0),
              "delays": {"const-0.1": {"kind": "constant", "delay_s": 0.1},
                         "const-0.2": {"kind": "constant", "delay_s": 0.2},
                         "const-0.3": {"kind": "constant", "delay_s": 0.3},
                         "sine-0.2+-0.05": SINE},
              "hands": (300.0, 1000.0)}
#: the undelayed run of every evaluation cell (peak force and penetration ratios)
UNDELAYED = "const-0"
#: the operator: approach, contact, push 6 mm past the wall at 8 mm, a 3 s hold with the
#: probe (0.5 mm at 1 Hz: the felt stiffness fitted over its last two periods), release
OPERATOR = {"approach": {"t_s": 1.0, "x_m": 0.005}, "contact": {"t_s": 2.0, "x_m": 0.008},
            "push": {"t_s": 3.0, "x_m": 0.014}, "hold": {"t_s": 6.0, "x_m": 0.014},
            "release": {"t_s": 7.0, "x_m": 0.0},
            "probe": {"amplitude_m": 0.0005, "frequency_hz": 1.0}}
DURATION_S = {"four_channel": 8.0, "position_force": 8.0, "force": 6.0}
#: smith (fixed): set to the middle of the evaluation's round trips
FIXED_SMITH_S = 0.2
#: felt-stiffness errors below this share of Ke are not told apart (ratio floor)
STIFFNESS_FLOOR = 0.02
#: "within" a method's best: ratio to the best of the cell at most this
WITHIN = 1.2


def methods() -> dict[str, dict]:
    """Method name -> its overrides: every compensation of the code, and smith_echo (the
    self-correcting Smith on the echo) where the code has no such compensation."""
    out: dict[str, dict] = {}
    for comp in COMPENSATIONS:
        o: dict = {"bilateral.compensation": comp}
        if comp == "smith":
            o["bilateral.smith_delay_s"] = FIXED_SMITH_S
        if comp == "smith_adaptive":
            o["bilateral.delay_source"] = "correlation"
        out[comp] = o
    if "smith_echo" not in out and "smith_adaptive" in COMPENSATIONS:
        out["smith_echo"] = {"bilateral.compensation": "smith_adaptive",
                             "bilateral.delay_source": "echo"}
    return out


def candidates(arch: str) -> dict[str, dict]:
    """Label -> gain overrides, the same set for every method of an architecture."""
    out = {}
    if arch == "force":
        for kd in KD_1_S:
            for kf in KF_FORCE:
                out[f"kf{kf:g}-kd{kd:g}"] = {"bilateral.kf": kf,
                                             "bilateral.force_damping_1_s": kd}
        return out
    assert max(WN_RAD_S) <= LOWEST_CUTOFF_RAD_S / MARGIN
    for wn in WN_RAD_S:
        for z in ZETA:
            o = {"bilateral.kp": round(wn * wn, 6), "bilateral.kv": round(2 * z * wn, 6),
                 "bilateral.kf": KF_BILATERAL}
            if arch == "position_force":
                o["bilateral.master_damping_1_s"] = round(2 * z * wn, 6)
            out[f"wn{wn:g}-z{z:g}"] = o
    return out


def common_set(arch: str, quick: bool) -> dict:
    s: dict = {"duration_s": DURATION_S[arch] * (0.75 if quick and arch == "force" else 1.0)}
    if arch != "force":
        s["operator"] = dict(OPERATOR, kind="scripted",
                             hand_damping_Ns_per_m=HAND_DAMPING_NS_PER_M)
    return s


def spec_file(path: Path, name: str, arch: str, method_axis: dict, grid: dict, quick: bool,
              gains: dict | None = None) -> Path:
    g: dict = {"method": method_axis}
    if gains is not None:
        g["gains"] = gains
    g["environment.stiffness_N_per_m"] = list(grid["walls"])
    g["delay"] = {k: {"link.round_trip": v} for k, v in grid["delays"].items()}
    if arch != "force":
        g["operator.hand_stiffness_N_per_m"] = list(grid["hands"])
    spec = {"name": name, "base": str(SCENARIOS / f"{BASE[arch]}.yaml"),
            "set": common_set(arch, quick), "grid": g}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


COLS_BILATERAL = ("metrics.force_tracking_rms_N", "metrics.force_tracking_rel_rms",
                  "metrics.felt_stiffness_error",
                  "metrics.felt_stiffness_ratio", "metrics.peak_contact_force_N",
                  "metrics.max_penetration_m", "metrics.position_tracking_rms_m")
COLS_FORCE = ("metrics.contact_force_error_rel", "metrics.contact_force_overshoot",
              "metrics.contact_force_settling_s", "metrics.peak_contact_force_N",
              "metrics.max_penetration_m")


def read(out: Path, arch: str) -> list[dict]:
    import pyarrow.parquet as pq

    path = out / "results.parquet"
    names = pq.read_schema(path).names
    want = [c for c in ("method", "gains", "environment.stiffness_N_per_m", "delay",
                        "operator.hand_stiffness_N_per_m", "outcome")
            + (COLS_FORCE if arch == "force" else COLS_BILATERAL) if c in names]
    data = read_columns(path, want)
    return [dict(zip(want, vals)) for vals in zip(*(data[c] for c in want))]


def cell_of(r: dict) -> tuple:
    return (r["environment.stiffness_N_per_m"], r.get("operator.hand_stiffness_N_per_m"),
            r["delay"])


def _ln(v: float | None, floor: float = 1e-9) -> float:
    return math.log(max(v, floor)) if v is not None and math.isfinite(v) else math.inf


def score(r: dict, arch: str) -> float:
    """A run's tuning score (lower is better), infinite for a run that did not complete.
    Bilateral: ln(force tracking rms [N]) + ln(max(felt stiffness error, floor)): force
    fidelity and the rendered stiffness weighted alike, scale-free. Force control:
    ln(contact force rms error / set-point)."""
    if r["outcome"] != "completed":
        return math.inf
    if arch == "force":
        return _ln(r["metrics.contact_force_error_rel"])
    return (_ln(r["metrics.force_tracking_rms_N"])
            + _ln(r["metrics.felt_stiffness_error"], STIFFNESS_FLOOR))


def pick(rows: list[dict], arch: str) -> dict[str, dict]:
    """Per method: the candidate that completes the most tuning cells, then has the lowest
    sum of scores over the cells it completes."""
    by: dict = {}
    for r in rows:
        by.setdefault(r["method"], {}).setdefault(r["gains"], []).append(r)
    chosen = {}
    for method, per in by.items():
        ranked = []
        for gains, rs in per.items():
            s = [score(r, arch) for r in rs]
            done = [v for v in s if math.isfinite(v)]
            ranked.append((-len(done), sum(done) if done else math.inf, gains, len(rs)))
        ranked.sort()
        best = ranked[0]
        chosen[method] = {"gains": best[2], "completed": -best[0], "cells": best[3],
                          "score": best[1],
                          "table": {g: {"completed": -a, "score": b} for a, b, g, _ in ranked}}
    return chosen


def evaluate(rows: list[dict], arch: str) -> dict:
    """Per cell and method: outcome, force figure, stiffness figure, ratios to the cell's
    best, peak force and penetration against the undelayed run."""
    ref = {}
    for r in rows:
        if r["delay"] == UNDELAYED:
            ref[(r["method"],) + cell_of(r)[:2]] = r
    cells: dict = {}
    for r in rows:
        if r["delay"] == UNDELAYED:
            continue
        ok = r["outcome"] == "completed"
        if arch == "force":
            f = r["metrics.contact_force_error_rel"]
            k = rel = None
        else:
            f = r["metrics.force_tracking_rms_N"]
            rel = r.get("metrics.force_tracking_rel_rms")
            k = r["metrics.felt_stiffness_error"]
            k = max(k, STIFFNESS_FLOOR) if k is not None else None
        u = ref.get((r["method"],) + cell_of(r)[:2])
        peak = pen = None
        if ok and u is not None and u["outcome"] == "completed":
            if u["metrics.peak_contact_force_N"]:
                peak = r["metrics.peak_contact_force_N"] / u["metrics.peak_contact_force_N"]
            if u["metrics.max_penetration_m"]:
                pen = r["metrics.max_penetration_m"] / u["metrics.max_penetration_m"]
        cells.setdefault(cell_of(r), {})[r["method"]] = {
            "completed": ok, "force": f if ok else None, "stiffness": k if ok else None,
            "force_rel": rel if ok else None,
            "peak_ratio": peak, "penetration_ratio": pen,
            "felt_stiffness_ratio": r.get("metrics.felt_stiffness_ratio") if ok else None,
            "overshoot": r.get("metrics.contact_force_overshoot") if ok else None,
            "settling_s": r.get("metrics.contact_force_settling_s") if ok else None}
    for per in cells.values():
        for what in ("force", "stiffness", "force_rel"):
            vals = [m[what] for m in per.values() if m[what] is not None]
            best = min(vals) if vals else None
            for m in per.values():
                m[f"{what}_ratio"] = (m[what] / best if m[what] is not None and best
                                      else None)
        done = [(m["force"], name) for name, m in per.items() if m["force"] is not None]
        per["_best"] = min(done)[1] if done else None
        rel = [(m["force_rel"], name) for name, m in per.items()
               if isinstance(m, dict) and m.get("force_rel") is not None]
        per["_best_rel"] = min(rel)[1] if rel else None
    return cells


def _fmt(v: float | None) -> str:
    if v is None:
        return "✕"
    return f"{v:.2f}" if v < 100 else f"{v:.0f}"


def cell_order(grid: dict, arch: str) -> tuple[list, list]:
    rows = [(w, h) for w in grid["walls"] for h in (grid["hands"] if arch != "force"
                                                    else (None,))]
    return rows, list(grid["delays"])


def row_label(w, h) -> str:
    return f"{w:g} N/m" + (f", hand {h:g}" if h is not None else "")


def summary(cells: dict, names: list[str], arch: str) -> list[list]:
    out = []
    n = len(cells)
    for name in names:
        ms = [c[name] for c in cells.values() if name in c]
        done = sum(m["completed"] for m in ms)
        fw = sum(1 for m in ms if m["force_ratio"] is not None and m["force_ratio"] <= WITHIN)
        best = sum(1 for c in cells.values() if c["_best"] == name)
        row = [name, f"{done}/{n}", f"{best}/{n}", f"{fw}/{n}"]
        if arch != "force":
            kw = sum(1 for m in ms if m["stiffness_ratio"] is not None
                     and m["stiffness_ratio"] <= WITHIN)
            both = sum(1 for m in ms if m["force_ratio"] is not None and m["force_ratio"]
                       <= WITHIN and m["stiffness_ratio"] is not None
                       and m["stiffness_ratio"] <= WITHIN)
            row += [f"{kw}/{n}", f"{both}/{n}"]
        peaks = sorted(m["peak_ratio"] for m in ms if m["peak_ratio"] is not None)
        pens = sorted(m["penetration_ratio"] for m in ms if m["penetration_ratio"] is not None)
        row += [_fmt(peaks[len(peaks) // 2]) if peaks else "-",
                _fmt(pens[len(pens) // 2]) if pens else "-"]
        out.append(row)
    return out


def md_table(header: list[str], rows: list[list]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def report(arch: str, chosen: dict, cells: dict, names: list[str]) -> list[str]:
    grid_rows, delays = cell_order(EVALUATION, arch)
    force_name = ("true contact force rms error / set-point" if arch == "force"
                  else "force tracking rms (felt f_h against the wall's true force, best shift)")
    md = [f"### {arch}", "", "Gains chosen on the tuning grid (the same candidates for every "
          "method; completed tuning cells, score):", ""]
    md += md_table(["method", "gains", "tuning cells completed", "score"],
                   [[m, c["gains"], f"{c['completed']}/{c['cells']}",
                     f"{c['score']:.2f}" if math.isfinite(c["score"]) else "-"]
                    for m, c in chosen.items()])
    head = ["method", "completed", "best on force", f"force within {WITHIN}x"]
    if arch != "force":
        head += [f"stiffness within {WITHIN}x", "both within"]
    head += ["peak force / undelayed (median)", "penetration / undelayed (median)"]
    md += ["", f"Evaluation ({len(cells)} cells):", ""] + md_table(head,
                                                                   summary(cells, names, arch))
    md += ["", f"Best method per cell ({force_name}; ✕: no method completed):", ""]
    unit = "" if arch == "force" else " N"

    def best_cell(c: dict) -> str:
        b = c["_best"]
        if b is None:
            return "✕"
        v = c[b]["force"]
        return f"{b} ({v * 100:.2g} %)" if arch == "force" else f"{b} ({v:.2g}{unit})"

    md += md_table(["wall \\ round trip"] + delays,
                   [[row_label(*gr)] + [best_cell(cells[gr + (d,)]) for d in delays]
                    for gr in grid_rows])
    figures = [("force_ratio", f"ratio to the cell's best on {force_name}")]
    if arch != "force":
        figures.append(("stiffness_ratio", "ratio to the cell's best on the felt-stiffness "
                        f"error |K_felt/Ke - 1| (floored at {STIFFNESS_FLOOR})"))
    for key, title in figures:
        md += ["", f"Each method's {title}; ✕ = safety stop:", ""]
        header = ["method", "wall"] + delays
        rows = []
        for name in names:
            for gr in grid_rows:
                rows.append([name, row_label(*gr)] + [_fmt(cells[gr + (d,)][name][key])
                                                      for d in delays])
        md += md_table(header, rows)
    if arch != "force":
        md += relative_report(cells, names, grid_rows, delays)
    return md


def relative_report(cells: dict, names: list[str], grid_rows: list, delays: list) -> list[str]:
    """The force tracking relative to the force's RMS (``force_tracking_rel_rms``, truth):
    shown beside the ranking, not a ranking (that stays on the absolute error, as stated
    before measuring). A loop that transmits little force has a small absolute error and a
    small denominator alike; this figure and the felt stiffness tell such a loop apart."""
    md = ["", "Force tracking relative to the force's RMS (`force_tracking_rel_rms` = "
          "force tracking rms / rms of the wall's true force, recorded truth; shown beside "
          "the ranking, which stays on the absolute error): the lowest per cell, then each "
          "method's figure [%]; ✕ = safety stop:", ""]

    def best_rel(c: dict) -> str:
        b = c["_best_rel"]
        return "✕" if b is None else f"{b} ({c[b]['force_rel'] * 100:.2g} %)"

    md += md_table(["wall \\ round trip"] + delays,
                   [[row_label(*gr)] + [best_rel(cells[gr + (d,)]) for d in delays]
                    for gr in grid_rows])
    md += ["", "Each method's `force_tracking_rel_rms` [%] (recorded truth):", ""]
    rows = []
    for name in names:
        for gr in grid_rows:
            v = [cells[gr + (d,)][name]["force_rel"] for d in delays]
            rows.append([name, row_label(*gr)] + [_fmt(None if x is None else 100 * x)
                                                  for x in v])
    md += md_table(["method", "wall"] + delays, rows)
    n = len(cells)
    md += ["", f"Relative force tracking per method (of {n} cells): lowest, within {WITHIN}x "
           "of the lowest, median [%]:", ""]
    srows = []
    for name in names:
        ms = [c[name] for c in cells.values() if name in c]
        vals = sorted(m["force_rel"] for m in ms if m["force_rel"] is not None)
        best = sum(1 for c in cells.values() if c["_best_rel"] == name)
        fw = sum(1 for m in ms if m["force_rel_ratio"] is not None
                 and m["force_rel_ratio"] <= WITHIN)
        srows.append([name, f"{best}/{n}", f"{fw}/{n}",
                      _fmt(100 * vals[len(vals) // 2]) if vals else "-"])
    md += md_table(["method", "lowest", f"within {WITHIN}x", "median [%]"], srows)
    return md


def heatmaps(arch: str, cells: dict, names: list[str], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm

    grid_rows, delays = cell_order(EVALUATION, arch)
    keys = ["force_ratio"] + (["stiffness_ratio"] if arch != "force" else [])
    fig, axes = plt.subplots(len(names), len(keys), figsize=(4.2 * len(keys) + 1.5,
                                                            1.1 + 0.42 * len(grid_rows)
                                                            * len(names)), squeeze=False)
    norm = LogNorm(1.0, 10.0)
    im = None
    for i, name in enumerate(names):
        for j, key in enumerate(keys):
            ax = axes[i][j]
            a = np.full((len(grid_rows), len(delays)), np.nan)
            for y, gr in enumerate(grid_rows):
                for x, d in enumerate(delays):
                    v = cells[gr + (d,)][name][key]
                    if v is not None:
                        a[y, x] = min(v, 10.0)
                    ax.text(x, y, "✕" if v is None else f"{v:.2g}", ha="center",
                            va="center", fontsize=7, color="red" if v is None else "black")
            im = ax.imshow(a, cmap="RdYlGn_r", norm=norm, aspect="auto")
            ax.set_xticks(range(len(delays)))
            ax.set_xticklabels(delays if i == len(names) - 1 else [], fontsize=7)
            ax.set_yticks(range(len(grid_rows)))
            ax.set_yticklabels([row_label(*gr) for gr in grid_rows] if j == 0 else [],
                               fontsize=7)
            ax.set_title(f"{name}: {'force' if key == 'force_ratio' else 'felt stiffness'}"
                         " / best", fontsize=8)
    fig.subplots_adjust(left=0.2, right=0.84, top=0.92, bottom=0.04, hspace=0.35, wspace=0.1)
    if im is not None:
        fig.colorbar(im, ax=axes, shrink=0.5, label="ratio to the cell's best (capped at 10)")
    fig.suptitle(f"{arch}: each method against the best of the cell (1 = best; ✕ = safety stop)",
                 fontsize=9, y=0.99)
    path = out / f"bilateral_fair_{arch}.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def sweep(spec_path: Path, out: Path, engine, fresh: bool) -> float:
    t0 = time.perf_counter()
    res = run_sweep(load_spec(spec_path), out, engine, fresh=fresh, progress=False,
                    plots=False)
    if res.errors:
        raise RuntimeError(f"{spec_path}: {res.errors} points ended in an error "
                           f"(see {out / 'results.csv'})")
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--tables", metavar="DIR",
                    help="where the sweeps' tables go (default OUT/sweeps)")
    ap.add_argument("--resume", action="store_true",
                    help="keep the sweeps' tables already in --out (else they are rerun)")
    ap.add_argument("--architectures", default=",".join(ARCHITECTURES))
    ap.add_argument("--quick", action="store_true",
                    help="remote force control 4.5 s instead of 6 s (a smoke run)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    archs = [a for a in args.architectures.split(",") if a]
    bad = [a for a in archs if a not in ARCHITECTURES]
    if bad:
        print(f"--architectures: unknown {bad[0]!r} (valid: {', '.join(ARCHITECTURES)})",
              file=sys.stderr)
        return 2
    meth = methods()
    names = list(meth)
    t_all = time.perf_counter()
    engine = ProcessPool(args.workers)
    results: dict = {"methods": names, "architectures": {}}
    md = ["# Bilateral and remote force control, each method tuned alike", "",
          "Generated by `bench/bilateral_fair.py` (direct backend, lockstep, 1 kHz; "
          f"{args.workers} workers). Figures on recorded truth (docs/bilateral.md "
          "\"Metrics\"). Rule, grids and scores: docs/bilateral.md \"Judged fairly\".", ""]
    timing = {}
    try:
        for arch in archs:
            t_arch = time.perf_counter()
            # the passivity methods are four-channel and position-force methods only
            arch_meth = {m: o for m, o in meth.items() if not (
                arch == "force" and o["bilateral.compensation"] in PASSIVE_COMPENSATIONS)}
            arch_names = list(arch_meth)
            sw = Path(args.tables) if args.tables else out / "sweeps"
            tune_spec = spec_file(sw / f"tune-{arch}.yaml", f"tune-{arch}", arch, arch_meth,
                                  TUNING, args.quick, candidates(arch))
            sweep(tune_spec, sw / f"tune-{arch}", engine, not args.resume)
            chosen = pick(read(sw / f"tune-{arch}", arch), arch)
            cand = candidates(arch)
            axis = {m: {**arch_meth[m], **cand[chosen[m]["gains"]]} for m in arch_names}
            grid = dict(EVALUATION, delays={UNDELAYED: {"kind": "constant", "delay_s": 0.0},
                                            **EVALUATION["delays"]})
            eval_spec = spec_file(sw / f"eval-{arch}.yaml", f"eval-{arch}", arch, axis, grid,
                                  args.quick)
            sweep(eval_spec, sw / f"eval-{arch}", engine, not args.resume)
            cells = evaluate(read(sw / f"eval-{arch}", arch), arch)
            md += report(arch, chosen, cells, arch_names) + [""]
            png = heatmaps(arch, cells, arch_names, out)
            md += [f"![{arch}]({png.name})", ""]
            results["architectures"][arch] = {
                "chosen": chosen,
                "cells": {" | ".join(str(c) for c in k): v for k, v in cells.items()}}
            timing[arch] = time.perf_counter() - t_arch
            print(f"{arch}: {timing[arch]:.0f} s", file=sys.stderr)
    finally:
        engine.close()
    total = time.perf_counter() - t_all
    md += [f"Wall time: {total:.0f} s on {args.workers} workers "
           f"({', '.join(f'{a} {t:.0f} s' for a, t in timing.items())}); load average at the "
           f"end {os.getloadavg()[0]:.1f}.", ""]
    results["wall_s"] = total
    (out / "bilateral_fair.md").write_text("\n".join(md) + "\n")
    (out / "bilateral_fair.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    print(f"wrote {out / 'bilateral_fair.md'} ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
