"""Self-correcting Smith predictor scenarios (thesis 5-9, trace replay) on the direct plant."""
import math

import pytest

from hil.config import load_config
from hil.scenarios import resolve
from hil.session import Session


def run(name, *overrides):
    cfg = load_config(resolve(name), list(overrides))
    return Session(cfg, out_dir=None).run()


@pytest.mark.parametrize("name", [
    "thesis6-self-correcting-constant", "thesis7-self-correcting-sine",
    "thesis8-position-reaching", "thesis9a-contact-constant", "thesis9b-contact-sine",
    "trace-replay"])
def test_self_correcting_scenarios_stay_inside_limits_and_track(name):
    res = run(name)
    assert res.outcome == "completed", res.stop_reason
    m = res.summary["metrics"]
    assert m["max_abs_x_m"] < 0.02
    # tracking against the reference delayed by the forward delay: sub-millimetre
    assert m["tracking_rms_shifted_m"] < 1.0e-3


@pytest.mark.parametrize("start", [0.1, 0.15, 0.25, 0.4])
def test_starting_delays_recover_to_the_true_round_trip(start):
    res = run("thesis6-self-correcting-constant", f"controller.smith_delay_s={start}")
    assert res.outcome == "completed", res.stop_reason
    est = res.columns["rtt_est"]
    tail = est[-5000:]
    assert abs(float(tail.mean()) - 0.2) < 2e-3
    assert float(abs(tail - 0.2).max()) < 5e-3


def test_fixed_smith_with_the_same_wrong_start_diverges():
    """Control experiment: without the estimator the 0.18 s start is thesis case 3."""
    res = run("thesis6-self-correcting-constant", "controller.kind=smith")
    assert res.outcome == "safety_stop"
    assert res.stop_reason.startswith("soft_position_limit")


def test_estimation_only_observes_without_using_the_estimate():
    res = run("thesis5-estimation-only")
    assert res.outcome == "completed"
    c = res.columns
    corr = c["rtt_corr"]
    valid = corr[~(corr != corr)]
    assert valid.size > 1000
    assert abs(float(valid.mean()) - 0.2) < 0.01
    # the Smith predictor kept its fixed delay
    assert res.summary["estimator"]["rtt_est_rmse_s"] == 0.0


@pytest.mark.parametrize("source", ["echo", "fused"])
def test_echo_and_fused_delay_sources_track_the_sine(source):
    res = run("thesis7-self-correcting-sine", f"controller.delay_source={source}")
    assert res.outcome == "completed"
    est = res.summary["estimator"]
    c = res.columns
    err = abs(c["rtt_est"][2000:] - c["rtt_true"][2000:])
    err = err[err == err]
    # the echo measures the round trip of the feedback in use: exact up to rate limiting
    assert float(err.max()) < 2e-3
    assert est["rtt_corr_rmse_s"] is None or est["rtt_corr_rmse_s"] < 0.01


def test_contact_gate_holds_the_estimate_during_contact():
    res = run("thesis9a-contact-constant")
    c = res.columns
    contact = (abs(c["f_ext"]) > 0.5) & (c["t"] > 2.0)  # after the first estimate converged
    assert contact.sum() > 500
    est = c["rtt_est"]
    assert float(abs(est[contact] - 0.2).max()) < 5e-3
    assert res.summary["reaction_force"]["f_ext_err_rel_peak"] < 0.05


def test_low_confidence_policy_falls_back_to_cdob():
    # an estimator that never validates (impossible peak threshold) -> CDOB fallback
    res = run("thesis7-self-correcting-sine", "estimator.min_peak=0.9999999",
              "safety.low_confidence=cdob", "safety.low_confidence_after_s=1.0",
              "duration_s=6")
    assert res.summary["fallback_to_cdob"] is True
    assert res.outcome == "completed"


def test_low_confidence_policy_stop():
    res = run("thesis7-self-correcting-sine", "estimator.min_peak=0.9999999",
              "safety.low_confidence=stop", "safety.low_confidence_after_s=1.0", "duration_s=6")
    assert res.outcome == "safety_stop"
    assert res.stop_reason == "low_estimator_confidence"
    assert math.isclose(res.summary["metrics"]["cycles"], 1000, abs_tol=2)
