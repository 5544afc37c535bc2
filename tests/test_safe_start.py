"""The self-correcting Smith's safe start (``controller.safe_start``): the CDOB until the delay
source is confirmed, a bumpless handover (``controller.handover_s``), direct plant, lockstep."""
import numpy as np
import pytest

from estimator_cy._control import KIND_CDOB, KIND_SMITH_ADAPTIVE, MasterSide
from hil._cycle import ALL_COLUMNS
from hil.config import ConfigError, load_config
from hil.scenarios import resolve
from hil.session import Session

#: the results matrix's self-correcting Smith (configs/sweeps/compensation-vs-delay.yaml)
ADAPTIVE = ("controller.kind=smith_adaptive", "estimator.window_s=0.12",
            "estimator.max_lag_s=0.45", "estimator.excitation_N=0.05", "duration_s=6")


def run(*overrides, name="thesis4-cdob"):
    s = Session(load_config(resolve(name), list(overrides)), out_dir=None)
    return s, s.run()


def col(s, name):
    return s.rec[:s.core.k, ALL_COLUMNS.index(name)]


@pytest.mark.parametrize("delay", ["{kind: constant, delay_s: 0.05}",
                                   "{kind: step, delay_s: 0.1, after_s: 0.2, step_time_s: 3.0}"])
def test_safe_start_completes_where_the_start_guess_diverges(delay):
    # started from 0.2 s against 0.05 s (or 0.1 s) the Smith diverges before its first estimate
    _, off = run(*ADAPTIVE, f"link.round_trip={delay}", "controller.safe_start=none")
    assert off.outcome == "safety_stop" and off.stop_reason.startswith("soft_position_limit")
    assert off.summary["safe_start"]["handover_s"] is None
    s, on = run(*ADAPTIVE, f"link.round_trip={delay}")
    assert on.outcome == "completed", on.stop_reason
    ss = on.summary["safe_start"]
    assert ss["mode"] == "cdob" and ss["handovers"] == 1
    # the CDOB stood in until the first estimates (window + lags: 0.57 s) were confirmed
    assert 0.5 < ss["handover_s"] == ss["cdob_s"] < 2.0
    assert s.master.kind == KIND_SMITH_ADAPTIVE
    assert on.summary["metrics"]["tracking_rms_shifted_m"] < 2e-3


def test_the_start_guess_never_reaches_the_control():
    a, ra = run(*ADAPTIVE, "controller.smith_delay_s=0.05", name="thesis6-self-correcting-constant")
    b, rb = run(*ADAPTIVE, "controller.smith_delay_s=0.8", name="thesis6-self-correcting-constant")
    assert ra.outcome == rb.outcome == "completed"
    for name in ("x", "u", "x_pred", "f_applied"):
        assert np.array_equal(col(a, name), col(b, name)), name
    # only the recorded delay differs, and only before the first accepted estimate
    k = a.core.handover_k
    assert k == b.core.handover_k > 0
    assert np.array_equal(col(a, "rtt_est")[k:], col(b, "rtt_est")[k:])


def test_echo_source_hands_over_after_one_round_trip_and_the_confirmation():
    _, res = run(*ADAPTIVE, "controller.delay_source=echo",
                 "link.round_trip={kind: constant, delay_s: 0.1}")
    assert res.outcome == "completed"
    # the first echo comes back after about a round trip, then 50 ms of confirmation
    assert 0.1 < res.summary["safe_start"]["handover_s"] < 0.2


def test_a_safe_start_that_never_confirms_stays_on_the_cdob():
    s, res = run(*ADAPTIVE, "estimator.min_peak=0.9999999")
    assert res.outcome == "completed"
    assert res.summary["safe_start"]["handover_s"] is None
    assert res.summary["safe_start"]["cdob_s"] == pytest.approx(6.0)
    assert s.master.kind == KIND_CDOB


def test_safe_start_is_validated():
    with pytest.raises(ConfigError, match=r"controller\.safe_start: must be one of cdob, none"):
        load_config(resolve("thesis6-self-correcting-constant"), ["controller.safe_start=smith"])
    with pytest.raises(ConfigError, match=r"controller\.handover_s: must be >= 0"):
        load_config(resolve("thesis6-self-correcting-constant"), ["controller.handover_s=-1"])


def _drive(m, steps, k0=0):
    """A smooth reference and a delayed 'plant' feedback: what a MasterSide sees."""
    out = []
    for k in range(k0, k0 + steps):
        t = k * 1e-3
        x_ref, v_ref = 0.01 * np.sin(np.pi * t), 0.01 * np.pi * np.cos(np.pi * t)
        tf = max(0.0, t - 0.1)
        m.py_step(0.009 * np.sin(np.pi * tf), 0.009 * np.pi * np.cos(np.pi * tf), x_ref, v_ref, 0.1)
        out.append((m.x_pred, m.v_pred, m.u))
    return np.array(out)


def test_the_handover_carries_the_old_prediction_and_decays():
    args = (KIND_CDOB, 1e-3, 0.5, 900.0, 60.0, 100.0, 1.0)
    stay, step, bumpless = (MasterSide(*args, handover_s=h) for h in (0.1, 0.0, 0.1))
    for m in (stay, step, bumpless):
        _drive(m, 700)
    before = _drive(stay, 1, 700)[0]
    step.kind = bumpless.kind = KIND_SMITH_ADAPTIVE
    after_step, after = _drive(step, 1, 700), _drive(bumpless, 1, 700)
    # at the switch the bumpless one predicts exactly what the old kind would have
    assert after[0, 0] == pytest.approx(before[0], abs=1e-15)
    assert after[0, 1] == pytest.approx(before[1], abs=1e-15)
    jump = after_step[0, 0] - before[0]
    assert abs(jump) > 1e-4  # the two predictions differ here: a plain switch is a step
    # the offset carried is the difference, then decays with the 0.1 s time constant
    decay = 1.0 - bumpless.ho_a
    assert bumpless.ho_x == pytest.approx(-jump * decay, rel=1e-9)
    _drive(bumpless, 100, 701)
    assert bumpless.ho_x == pytest.approx(-jump * decay ** 101, rel=1e-9)
    assert decay ** 100 == pytest.approx(np.exp(-1.0), rel=0.01)


def test_no_switch_no_offset():
    args = (KIND_SMITH_ADAPTIVE, 1e-3, 0.5, 900.0, 60.0, 100.0, 1.0)
    a, b = MasterSide(*args, handover_s=0.1), MasterSide(*args)
    assert np.array_equal(_drive(a, 500), _drive(b, 500))
    assert not a.ho_active


def test_the_start_guess_sweep_spec_covers_a_quarter_to_four_times_each_round_trip():
    from pathlib import Path

    from hil.sweep.spec import load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "configs/sweeps/start-guess.yaml")
    assert spec.n_points == 2 * 6 * 12
    guesses = next(a for a in spec.grid if a.name == "controller.smith_delay_s")
    values = [v.overrides[0][1] for v in guesses.values]
    for rtt in (0.05, 0.1, 0.2, 0.3):
        assert 0.25 * rtt in values and 4 * rtt in values


def test_trace_replay_on_a_trace_starting_near_a_tenth_of_a_second(tmp_path):
    # trace-replay's start guess is 0.19 s; this family trace starts at 0.106 s
    from hil.traces import generate

    trace = generate("drift", 1, duration_s=7.0)
    assert abs(float(trace.rtt[0]) - 0.10) < 0.01
    path = trace.write_csv(tmp_path / "drift-1.csv")
    link = f"link.round_trip={{kind: trace, file: {path}}}"
    _, off = run(link, "duration_s=6", "controller.safe_start=none", name="trace-replay")
    assert off.outcome == "safety_stop" and off.stop_reason.startswith("soft_position_limit")
    _, on = run(link, "duration_s=6", name="trace-replay")
    assert on.outcome == "completed", on.stop_reason
    assert on.summary["metrics"]["tracking_rms_shifted_m"] < 1e-3


def test_an_unquoted_off_is_explained():
    with pytest.raises(ConfigError, match=r"got False \(YAML reads yes/no/on/off unquoted"):
        load_config(resolve("thesis6-self-correcting-constant"), ["controller.safe_start=off"])
