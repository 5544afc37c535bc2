"""Bilateral teleoperation and remote force control: the targets of docs/bilateral.md, as ratios
measured in this run (direct backend, lockstep, 1 kHz).

- self-correcting Smith (correlation estimate, the scenarios' settings: the safe start on,
  ``bilateral.safe_start: auto``) within 1.3x of the echo-fed Smith (``smith_echo``: the same
  Smith fed the round trip measured from the echoed stamp from the start, no safe start: a
  practical method wherever packets carry stamps) on position and force error, under
  a constant, a sinusoidal and a trace delay; first valid estimate within 1 s;
- at the scenarios' own gains (one hand-picked pair per architecture: information, not a
  comparison; docs/bilateral.md "Each method tuned alike" and bench/bilateral_fair.py compare
  methods tuned alike), no compensation unstable or >= 3x worse on the RFOB force error (an
  estimate);
- remote force control: the self-correcting Smith's true contact force within 5 % rms of the
  set-point from the ramp's end under 0.2 + 0.05 sin t s (the overshoot and the 2 % settling
  time printed beside it);
- speed: a bilateral lockstep run at least 100x real time.

    python bench/bilateral.py
"""
from __future__ import annotations

import sys

from _common import scenario_path, table, verdict

from hil.bilateral import load_bilateral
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
    # the target's three delays (judged), and the sine with the environment known from the
    # start (information: the position error, 0.02 mm rms, is then small enough that the
    # estimate's lag under the sine is most of it)
    cases = [("constant 0.2 s", "bilateral5a-self-correcting-constant", True),
             ("0.2 + 0.05 sin t s", "bilateral5b-self-correcting-sine", True),
             ("trace (wifi-congestion)", "bilateral5d-self-correcting-trace", True),
             ("sine, environment known", "bilateral5c-self-correcting-sine-known-environment",
              False)]
    for label, name, judged in cases:
        o1, adaptive = run(name)
        o2, echo = run(name, "bilateral.compensation=smith_echo")
        rp = ratio(adaptive["position_error_rms_m"], echo["position_error_rms_m"])
        rf = ratio(adaptive["force_error_rms_N"], echo["force_error_rms_N"])
        fv = adaptive["first_valid_s"]
        ok = o1 == o2 == "completed" and rp <= 1.3 and rf <= 1.3 and fv is not None and fv <= 1.0
        if judged:
            ok_all &= ok
        rows.append([label, o1, f"{rp:.3f}", f"{rf:.3f}", "-" if fv is None else f"{fv:.3f}",
                     f"{adaptive['position_error_rms_m'] * 1e3:.3f} / "
                     f"{echo['position_error_rms_m'] * 1e3:.3f}",
                     verdict(ok) if judged else f"(info: {verdict(ok)})"])
    print("self-correcting Smith / echo-fed Smith (4-channel, stiff wall 5000 N/m)")
    print(table(rows, ["delay", "outcome", "pos err ratio", "force err ratio", "first valid s",
                       "pos err mm (correlation / echo)", "target <= 1.3"]))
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
    o_fc, fc = metrics["bilateral8-force-self-correcting"]
    print("no compensation vs self-correcting Smith at the scenarios' gains (one pair each: "
          "information, not a comparison; see bench/bilateral_fair.py)")
    print(table(rows, ["case", "uncompensated outcome", "force err ratio", "target >= 3 or unstable"]))
    print()
    rel = fc["contact_force_error_rel"]
    ok = o_fc == "completed" and rel is not None and rel <= 0.05
    ok_all &= ok
    print(f"remote force control, self-correcting Smith: true contact force error rms from the "
          f"ramp's end / set-point {rel:.3f} (target <= 0.05; overshoot "
          f"{fc['contact_force_overshoot']:.3f}, settling {fc['contact_force_settling_s']} s): "
          f"{verdict(ok)}")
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
