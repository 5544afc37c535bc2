"""bench/bilateral_fair.py's scoring on made-up rows (no sessions run): the ranking stays on
the absolute force tracking error, the relative error is reported beside it."""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _bench():
    if str(BENCH) not in sys.path:
        sys.path.insert(0, str(BENCH))
    return importlib.import_module("bilateral_fair")


def _rows(bf, per_method: dict) -> list[dict]:
    """One completed row per method and evaluation cell (undelayed runs included)."""
    rows = []
    delays = [bf.UNDELAYED] + list(bf.EVALUATION["delays"])
    for w in bf.EVALUATION["walls"]:
        for h in bf.EVALUATION["hands"]:
            for d in delays:
                for m, (f_abs, f_rel, k_err) in per_method.items():
                    rows.append({"method": m, "environment.stiffness_N_per_m": w,
                                 "operator.hand_stiffness_N_per_m": h, "delay": d,
                                 "outcome": "completed",
                                 "metrics.force_tracking_rms_N": f_abs,
                                 "metrics.force_tracking_rel_rms": f_rel,
                                 "metrics.felt_stiffness_error": k_err,
                                 "metrics.felt_stiffness_ratio": 1.0 - k_err,
                                 "metrics.peak_contact_force_N": 5.0,
                                 "metrics.max_penetration_m": 0.001,
                                 "metrics.position_tracking_rms_m": 0.0001})
    return rows


def test_ranking_on_absolute_error_relative_error_reported_beside_it():
    bf = _bench()
    # "quiet" transmits little force: the lowest absolute error, a high relative one, a soft
    # wall; "faithful" presses the wall: a higher absolute error, a lower relative one.
    per = {"quiet": (0.04, 0.30, 0.99), "faithful": (0.40, 0.10, 0.05)}
    cells = bf.evaluate(_rows(bf, per), "four_channel")
    n = len(bf.EVALUATION["walls"]) * len(bf.EVALUATION["hands"]) * len(bf.EVALUATION["delays"])
    assert len(cells) == n
    for c in cells.values():
        assert c["_best"] == "quiet"
        assert c["_best_rel"] == "faithful"
        assert abs(c["faithful"]["force_ratio"] - 10.0) < 1e-9
        assert abs(c["quiet"]["force_rel_ratio"] - 3.0) < 1e-9
    md = "\n".join(bf.report("four_channel", {m: {"gains": "g", "completed": 4, "cells": 4,
                                                  "score": 0.0} for m in per},
                             cells, list(per)))
    assert "`force_tracking_rel_rms`" in md and "recorded truth" in md
    assert f"| faithful | {n}/{n} | {n}/{n} | 10.00 |" in md
    assert f"| quiet | 0/{n} | 0/{n} | 30.00 |" in md


def test_force_control_has_no_relative_table():
    bf = _bench()
    rows = []
    for w in bf.EVALUATION["walls"]:
        for d in [bf.UNDELAYED] + list(bf.EVALUATION["delays"]):
            rows.append({"method": "smith", "environment.stiffness_N_per_m": w, "delay": d,
                         "outcome": "completed", "metrics.contact_force_error_rel": 0.02,
                         "metrics.contact_force_overshoot": 0.1,
                         "metrics.contact_force_settling_s": 0.5,
                         "metrics.peak_contact_force_N": 5.0,
                         "metrics.max_penetration_m": 0.001})
    cells = bf.evaluate(rows, "force")
    assert all(c["_best"] == "smith" and c["_best_rel"] is None for c in cells.values())
    md = "\n".join(bf.report("force", {"smith": {"gains": "g", "completed": 4, "cells": 4,
                                                 "score": 0.0}}, cells, ["smith"]))
    assert "force_tracking_rel_rms" not in md
