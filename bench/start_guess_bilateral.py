"""The self-correcting Smith's start guess, bilateral (issue 19, item 5): the Smith predictor's
delay before the first valid estimate, from 0.25x to 4x of the true round trip (0.2 s,
constant), for the four-channel (bilateral5a) and position-force (bilateral6) scenarios, with
the correlation estimate:

- ``smith_adaptive`` with ``safe_start: false``: the Smith at the start guess until the
  estimator's first valid estimate;
- ``smith_adaptive`` with the defaults (``safe_start: auto``, on in these two architectures):
  passive (no prediction, the time-domain passivity controller on) until the first valid
  estimate, the environment RLS gated while the delay is not valid and reset after a
  wrong-delay transient, the passive mode back when the estimate's confidence drops;
- ``smith_tdpa``: the same safe start, the passivity controller on throughout.

Printed per start: the outcome, the force error rms [N] and peak contact force [N] (the
recorded truth: the environment's true force; the force error is the recording's
``force_error_rms_N``, ``f̂_m(t) + f̂_s(t - T2)``, on the RFOB estimates), the identified wall
stiffness at the end [N/m] (an estimate, against the true 5000 N/m), and the force error's ratio
to the echo-fed Smith at the right start (the same compensation fed the echoed stamp, started
at the true round trip). Target: with the defaults every start completes (the plain start is
printed beside it, not judged).

    python bench/start_guess_bilateral.py
"""
from __future__ import annotations

import sys
import time

from _common import scenario_path, table, verdict

from hil.bilateral import COL, load_bilateral
from hil.bilateral_session import run_bilateral

TRUE_RTT_S = 0.2
RATIOS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
SCENARIOS = (("four-channel", "bilateral5a-self-correcting-constant"),
             ("position-force", "bilateral6-position-force-smith"))
#: label, overrides, judged (the target: every start completes)
METHODS = (("smith_adaptive, safe_start false", ("bilateral.compensation=smith_adaptive",
                                                 "bilateral.safe_start=false"), False),
           ("smith_adaptive (defaults: safe start)", ("bilateral.compensation=smith_adaptive",),
            True),
           ("smith_tdpa", ("bilateral.compensation=smith_tdpa",), True))


def run(name: str, *sets: str):
    res = run_bilateral(load_bilateral(scenario_path(name), list(sets)))
    return res, res.summary["metrics"]


def main() -> int:
    ok_all = True
    sim = wall = 0.0
    for label, name in SCENARIOS:
        _, ref = run(name, "bilateral.compensation=smith_echo",
                     f"bilateral.smith_delay_s={TRUE_RTT_S}")
        rows = []
        for method, sets, judged in METHODS:
            for ratio in RATIOS:
                t0 = time.perf_counter()
                res, m = run(name, *sets, f"bilateral.smith_delay_s={ratio * TRUE_RTT_S}")
                wall += time.perf_counter() - t0
                sim += m["simulated_s"]
                ok = res.outcome == "completed"
                if judged:
                    ok_all &= ok
                fe = m["force_error_rms_N"]
                ke = res.rec[-1, COL["ke_hat"]] if len(res.rec) else float("nan")
                rows.append([method, f"{ratio:g}x ({ratio * TRUE_RTT_S:.3g} s)", res.outcome,
                             "-" if fe is None else f"{fe:.3f}",
                             f"{m['peak_contact_force_N']:.1f}", f"{ke:.0f}",
                             "-" if fe is None else f"{fe / ref['force_error_rms_N']:.2f}",
                             "-" if m["first_valid_s"] is None else f"{m['first_valid_s']:.2f}"])
        print(f"{label} ({name}), true round trip {TRUE_RTT_S} s; reference: echo-fed Smith "
              f"{ref['force_error_rms_N']:.3f} N")
        print(table(rows, ["method", "start guess", "outcome", "force err rms N",
                           "peak contact N", "Ke end N/m", "/ echo-fed", "first valid s"]))
        print()
    print(f"with the defaults, smith_adaptive and smith_tdpa complete every start from 0.25x "
          f"to 4x: {verdict(ok_all)}")
    print(f"speed: {sim / wall:.0f}x real time over these runs (simulated / wall time)")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
