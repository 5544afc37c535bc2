"""The bilateral methods beside the passivity ones (docs/bilateral.md), each on its defining
property: the echo-fed Smith is the self-correcting Smith fed the echoed stamp; the bilateral
cdob_tv's correction vanishes at DC (the slave as received, once at rest); the safe start
predicts nothing and identifies no wall before its first valid delay, and completes from start
guesses where the plain self-correcting Smith stops."""
from __future__ import annotations

import numpy as np
import pytest

from hil.bilateral import COL, load_bilateral
from hil.bilateral_session import run_bilateral
from hil.scenarios import scenario_dir

FOUR_CHANNEL = "bilateral5a-self-correcting-constant"


def run(name: str, *sets: str):
    res = run_bilateral(load_bilateral(scenario_dir() / f"{name}.yaml", list(sets)))
    return res, res.summary["metrics"]


def test_smith_echo_is_the_smith_fed_the_echoed_stamp():
    a, _ = run(FOUR_CHANNEL, "bilateral.compensation=smith_echo")
    # the plain self-correcting Smith (no safe start) on the echoed stamp
    b, _ = run(FOUR_CHANNEL, "bilateral.compensation=smith_adaptive",
               "bilateral.delay_source=echo", "bilateral.safe_start=false")
    # every column but the correlation estimate, which the echo-fed Smith does not run
    cols = [i for name, i in COL.items() if name != "rtt_est"]
    assert np.array_equal(a.rec[:, cols], b.rec[:, cols], equal_nan=True)
    assert np.all(np.isnan(a.rec[:, COL["rtt_est"]]))
    assert a.summary["safe_start"] is False and b.summary["safe_start"] is False


def test_cdob_tv_kernel_removes_offset_and_ramp():
    """The bilateral cdob_tv high-passes the CDOB's corrections twice, (1 - P)^2: a constant
    and a ramp of the correction leave nothing once the filter has settled, a step leaves a
    transient (the motion it predicts)."""
    from hil.bilateral._cycles import highpass2_response

    ts, g0 = 0.001, 3.0
    a = g0 * ts / (1.0 + g0 * ts)
    t = np.arange(20000) * ts
    for x in (np.full_like(t, 0.004), 0.002 * t):
        y = highpass2_response(x, a)
        assert abs(y[-1]) < 1e-6 * max(1.0, abs(x[-1]) / 0.004)
    step = highpass2_response(np.where(t > 1.0, 0.001, 0.0), a)
    assert step[1001] == pytest.approx(0.001, rel=0.01)


def test_cdob_tv_four_channel_completes():
    res, m = run("bilateral3-cdob-constant", "bilateral.compensation=cdob_tv")
    assert res.outcome == "completed"
    assert m["peak_contact_force_N"] < 2.0 * run("bilateral3-cdob-constant")[1][
        "peak_contact_force_N"]


def test_safe_start_is_passive_until_the_first_valid_delay():
    res, m = run(FOUR_CHANNEL, "bilateral.safe_start=true")
    assert res.summary["safe_start"] is True  # run.json says which start the run had
    rec = res.rec
    first = int(round(m["first_valid_s"] / 0.001))
    assert first > 100
    # no prediction: the slave as received; no wall model identified
    assert np.array_equal(rec[:first, COL["x_s_pred"]], rec[:first, COL["x_s_rx"]])
    assert np.all(rec[:first, COL["ke_hat"]] == 0.0)
    # afterwards the Smith predicts, and the wall is identified
    assert np.any(rec[first:, COL["x_s_pred"]] != rec[first:, COL["x_s_rx"]])
    assert rec[-1, COL["ke_hat"]] > 0.0


@pytest.mark.parametrize("guess_s", [0.05, 0.1, 0.8])
def test_safe_start_completes_where_the_start_guess_stops_the_plain_smith(guess_s):
    """True round trip 0.2 s; the plain self-correcting Smith started at these guesses ends in
    a safety stop (bench/start_guess_bilateral.py); with the safe start (the default, auto, and
    written out) it completes."""
    plain, _ = run(FOUR_CHANNEL, f"bilateral.smith_delay_s={guess_s}",
                   "bilateral.safe_start=false")
    assert plain.outcome == "safety_stop"
    for sets in ((), ("bilateral.safe_start=true",)):
        safe, _ = run(FOUR_CHANNEL, f"bilateral.smith_delay_s={guess_s}", *sets)
        assert safe.outcome == "completed", safe.stop_reason


def test_passive_methods_refused_for_remote_force_control(tmp_path):
    from hil.config import ConfigError

    for comp in ("wave", "tdpa", "smith_tdpa"):
        with pytest.raises(ConfigError, match="four_channel and position_force"):
            load_bilateral(scenario_dir() / "bilateral8-force-self-correcting.yaml",
                           [f"bilateral.compensation={comp}"])


def test_safe_start_auto_is_on_where_its_passive_mode_is_defined():
    """auto (the default): the safe start for smith_adaptive in four_channel and
    position_force, not in remote force control, not for the other compensations; true and
    false as written (smith_tdpa has it always); true refused in remote force control;
    anything else named."""
    from hil.bilateral import safe_start_on
    from hil.config import ConfigError

    def on(name: str, *sets: str) -> bool:
        return safe_start_on(load_bilateral(scenario_dir() / f"{name}.yaml",
                                            list(sets)).cfg.bilateral)

    assert load_bilateral(scenario_dir() / f"{FOUR_CHANNEL}.yaml").cfg.bilateral.safe_start \
        == "auto"
    assert on(FOUR_CHANNEL)
    assert on("bilateral6-position-force-smith")
    assert not on("bilateral8-force-self-correcting")
    assert not on(FOUR_CHANNEL, "bilateral.safe_start=false")
    for comp in ("smith", "smith_echo", "cdob", "none"):
        assert not on(FOUR_CHANNEL, f"bilateral.compensation={comp}")
    assert on(FOUR_CHANNEL, "bilateral.compensation=smith", "bilateral.safe_start=true")
    assert on(FOUR_CHANNEL, "bilateral.compensation=smith_tdpa", "bilateral.safe_start=false")
    with pytest.raises(ConfigError, match=r"bilateral\.safe_start.*not remote force control"):
        load_bilateral(scenario_dir() / "bilateral8-force-self-correcting.yaml",
                       ["bilateral.safe_start=true"])
    for bad in ("1", "yes_please"):
        with pytest.raises(ConfigError, match=r"bilateral\.safe_start: must be one of auto, "
                                              r"true, false"):
            load_bilateral(scenario_dir() / f"{FOUR_CHANNEL}.yaml",
                           [f"bilateral.safe_start={bad}"])
