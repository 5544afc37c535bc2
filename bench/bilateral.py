"""Bilateral teleoperation and remote force control: the targets of docs/bilateral.md, as ratios
measured in this run (direct backend, lockstep, 1 kHz).

- self-correcting Smith (correlation estimate) within 1.3x of the oracle (the same compensation
  fed the true effective round trip, ``delay_source: echo``) on position and force error, under
  a constant, a sinusoidal and a trace delay; first valid estimate within 1 s;
- at the same gains, no compensation unstable or >= 3x worse on force error in stiff contact
  (four-channel, position-force and remote force control; the four-channel row is not met, see
  docs/bilateral.md "What this says, honestly");
- remote force control: the self-correcting Smith within 5 % of the reference after settling
  under 0.2 + 0.05 sin t s, where the uncompensated loop oscillates or stops;
- speed: a bilateral lockstep run at least 100x real time.

    python bench/bilateral.py
"""
from __future__ import annotations

import sys

import numpy as np

from _common import scenario_path, table, verdict

from hil.bilateral import COL, load_bilateral
from hil.bilateral_session import run_bilateral


def run(name: str, *sets: str) -> tuple[str, dict]:
    res = run_bilateral(load_bilateral(scenario_path(name), list(sets)))
    return res.outcome, res.summary["metrics"]


def ratio(a: float | None, b: float | None) -> float:
    if a is None or b is None or b == 0:
        return float("nan")
    return a / b


def main() -> int:
    ok_all = True
    rows = []
    cases = [("constant 0.2 s", "bilateral5a-self-correcting-constant", ()),
             ("0.2 + 0.05 sin t s", "bilateral5b-self-correcting-sine", ()),
             ("trace (wifi-congestion)", "bilateral5d-self-correcting-trace", ()),
             ("sine, environment known", "bilateral5c-self-correcting-sine-known-environment", ())]
    for label, name, extra in cases:
        o1, adaptive = run(name, *extra)
        o2, oracle = run(name, *extra, "bilateral.delay_source=echo")
        rp = ratio(adaptive["position_error_rms_m"], oracle["position_error_rms_m"])
        rf = ratio(adaptive["force_error_rms_N"], oracle["force_error_rms_N"])
        fv = adaptive["first_valid_s"]
        ok = o1 == o2 == "completed" and rp <= 1.3 and rf <= 1.3 and fv is not None and fv <= 1.0
        ok_all &= ok
        rows.append([label, o1, f"{rp:.3f}", f"{rf:.3f}", "-" if fv is None else f"{fv:.3f}",
                     verdict(ok)])
    print("self-correcting Smith / oracle (4-channel, stiff wall 5000 N/m)")
    print(table(rows, ["delay", "outcome", "pos err ratio", "force err ratio", "first valid s",
                       "target <= 1.3"]))
    print()
    rows = []
    metrics = {}
    for label, uncompensated, compensated in (
            ("4-channel, 0.2 s", "bilateral2-none-constant",
             "bilateral5a-self-correcting-constant"),
            ("position-force, 0.2 s", "bilateral6b-position-force-none",
             "bilateral6-position-force-smith"),
            ("remote force, 0.2 + 0.05 sin t s", "bilateral7-force-none",
             "bilateral8-force-self-correcting")):
        o_none, none = metrics[uncompensated] = run(uncompensated)
        o_comp, comp = metrics[compensated] = run(compensated)
        r = ratio(none["force_error_rms_N"], comp["force_error_rms_N"])
        ok = o_comp == "completed" and (o_none != "completed" or r >= 3.0)
        ok_all &= ok
        rows.append([label, o_none, "unstable" if o_none != "completed" else f"{r:.2f}",
                     verdict(ok)])
    none = metrics["bilateral2-none-constant"][1]
    o_fc, fc = metrics["bilateral8-force-self-correcting"]
    print("no compensation vs self-correcting Smith at the same gains (stiff contact)")
    print(table(rows, ["case", "uncompensated outcome", "force err ratio", "target >= 3 or unstable"]))
    # why the four-channel row cannot pass: with the environment model right the slave
    # reproduces the master's force a T1 later, and the error is the operator's own force
    # change over one round trip (docs/bilateral.md)
    known = run_bilateral(load_bilateral(scenario_path(
        "bilateral5c-self-correcting-sine-known-environment"),
        ["link.round_trip={kind: constant, delay_s: 0.2}"]))
    f_m = known.rec[:, COL["f_hat_m"]]
    floor = float(np.sqrt(np.mean((f_m[1200:] - f_m[1000:-200]) ** 2)))
    print(f"four-channel, environment known, 0.2 s: force error "
          f"{known.summary['metrics']['force_error_rms_N']:.2f} N, the operator's force change "
          f"over one round trip {floor:.2f} N, uncompensated {none['force_error_rms_N']:.2f} N")
    print()
    rel = fc["force_error_rel_peak"]
    ok = o_fc == "completed" and rel is not None and rel <= 0.05
    ok_all &= ok
    print(f"remote force control, self-correcting Smith: force error rms / reference "
          f"{rel:.3f} (target <= 0.05): {verdict(ok)}")
    speeds = []
    for _ in range(5):  # the best of five: the host is shared
        _, m = run("bilateral5b-self-correcting-sine")
        speeds.append(m["speed_x_realtime"])
    best = max(speeds)
    ok = best >= 100.0
    ok_all &= ok
    print(f"speed, bilateral lockstep on the direct backend at 1 kHz (self-correcting Smith): "
          f"best {best:.0f}x real time of {len(speeds)} (target >= 100x): {verdict(ok)}")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
