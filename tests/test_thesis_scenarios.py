"""The thesis's scenarios 1-4 with their defaults (0.2 s round trip, Kp 900, Kv 60, Mn 0.5 kg).

Outcomes: 1 (PD, no compensation) and 3 (Smith set to 0.18 s) end in a safety stop at the soft
position limit; 2 (Smith with the right 0.2 s) and 4 (CDOB) run the full 20 s and track.
Tracking bound asserted on ``tracking_rms_shifted_m`` (x against x_ref delayed by the forward
delay of the applied command): below 1 mm for 2 and 4 (they give about 0.3 mm and 0.5 mm).
"""
import numpy as np
import pytest

from hil.config import load_config
from hil.session import Session

TRACK_BOUND_M = 1e-3


def run(scenario, n, *overrides):
    cfg = load_config(scenario(n), list(overrides))
    return cfg, Session(cfg).run()


@pytest.mark.parametrize("n", [2, 4])
def test_compensated_scenarios_complete_and_track(scenario, n):
    cfg, res = run(scenario, n)
    s = res.summary
    assert res.outcome == "completed" and res.stop_reason == ""
    assert s["cycles"] == cfg.cycles == 20000
    assert s["tracking_rms_shifted_m"] < TRACK_BOUND_M
    # amplitude 10 mm: no overshoot beyond a quarter of it
    assert s["max_abs_x_m"] < 0.0125
    # the unshifted error is dominated by the 0.1 s forward delay on a 10 mm, 0.5 Hz sine:
    # |x_ref(t) - x_ref(t - 0.1)| has rms 10 mm * 2 sin(pi 0.5 0.1 / 1) / sqrt 2 = 2.2 mm
    assert 1.5e-3 < s["tracking_rms_m"] < 3e-3
    # in the last 5 s the response is the reference delayed by the forward delay, within 1 mm
    x, t = res.columns["x"], res.columns["t"]
    late = t > 15.0
    shifted = 0.01 * np.sin(np.pi * (t[late] - 0.1 - cfg.sample_time_s))
    assert np.abs(x[late] - shifted).max() < TRACK_BOUND_M


def test_thesis1_no_compensation_is_unstable(scenario):
    _, res = run(scenario, 1)
    assert res.outcome == "safety_stop" and res.exit_code == 3
    assert res.stop_reason.startswith("soft_position_limit")
    assert res.summary["max_abs_x_m"] > 0.05
    assert res.summary["cycles"] < 2000  # within the first two seconds


def test_thesis3_wrong_smith_delay_diverges(scenario):
    _, res = run(scenario, 3)
    assert res.outcome == "safety_stop" and res.exit_code == 3
    assert res.stop_reason.startswith("soft_position_limit")
    # a growing oscillation, not a start-up transient: it tracks at first (error against the
    # reference delayed by the 0.1 s forward delay), then the error grows to the stroke limit
    x, t = res.columns["x"], res.columns["t"]
    err = np.abs(x - 0.01 * np.sin(np.pi * (t - 0.1 - 0.001)))
    early = err[(t > 1.0) & (t < 3.0)].max()
    late = err[t > t[-1] - 2.0].max()
    assert early < 2e-3
    assert late > 10 * early
    assert res.summary["cycles"] > 3000


def test_smith_with_right_delay_beats_wrong_delay_on_the_same_span(scenario):
    # same 3 s, same everything but smith_delay_s: the wrong one's error is already larger
    _, right = run(scenario, 2, "duration_s=3")
    _, wrong = run(scenario, 3, "duration_s=3")
    assert right.summary["tracking_rms_shifted_m"] < wrong.summary["tracking_rms_shifted_m"]
