"""Scenario knobs for the bilateral benchmark (docs/bilateral.md "Scenario knobs"): force
references as steps and sines, a moving wall, a wall whose stiffness changes, force-sensor
noise on the slave, an error in the slave RFOB's bias model. Direct backend, lockstep; every
figure here is read from the recorded truth (f_env, the plant's contact force) unless named."""
import math

import numpy as np
import pytest

from hil.bilateral import (
    COL,
    ForceReferenceConfig,
    ForceStep,
    force_reference,
    force_reference_array,
    load_bilateral,
)
from hil.bilateral_session import build_loop, run_bilateral
from hil.config import ConfigError
from hil.scenarios import scenario_dir
from hil.trajectory import contact_profile

FORCE = "bilateral8-force-self-correcting"  # 5 N on a 5000 N/m wall at 8 mm


def run(name, *sets):
    return run_bilateral(load_bilateral(scenario_dir() / f"{name}.yaml", list(sets)))


def mean(res, col, t0, t1):
    t = res.rec[:, COL["t"]]
    return float(np.mean(res.rec[(t >= t0) & (t < t1), COL[col]]))


# ------------------------------------------------------------------ force references


def test_the_ramp_reference_is_as_before():
    fr = ForceReferenceConfig(f_ref_N=4.0, ramp_start_s=1.0, ramp_s=2.0)
    t = np.arange(5000) * 1e-3
    ref = force_reference_array(fr, t)
    # the loop's former inline formula, cycle by cycle, to the bit
    old = [0.0 if x < 1.0 else (4.0 if x >= 3.0 else 4.0 * (x - 1.0) / 2.0) for x in t]
    assert np.array_equal(ref, old)


def test_steps_and_sine_references():
    steps = ForceReferenceConfig(kind="steps", steps=(ForceStep(1.0, 2.0), ForceStep(3.0, -1.0)))
    assert [force_reference(steps, t) for t in (0.5, 1.0, 2.9, 3.0, 9.0)] == [0, 2, 2, -1, -1]
    sine = ForceReferenceConfig(kind="sine", f_ref_N=5.0, ramp_start_s=0.5, ramp_s=0.5,
                                amplitude_N=2.0, frequency_hz=0.25)
    assert force_reference(sine, 0.75) == pytest.approx(2.5)  # the ramp first
    assert force_reference(sine, 1.0) == pytest.approx(5.0)
    assert force_reference(sine, 2.0) == pytest.approx(7.0)  # a quarter period after the ramp
    assert force_reference(sine, 3.0) == pytest.approx(5.0)


def test_the_loop_follows_a_stepped_reference():
    res = run(FORCE, "bilateral.force_reference={kind: steps, steps: [{t_s: 1.0, f_N: 2.0}, "
                     "{t_s: 4.0, f_N: 6.0}, {t_s: 7.0, f_N: 1.0}]}")
    assert res.outcome == "completed"
    for (t0, t1), f in (((3, 4), 2.0), ((6, 7), 6.0), ((9, 10), 1.0)):
        assert -mean(res, "f_env", t0, t1) == pytest.approx(f, abs=0.05)


def test_the_loop_follows_a_sine_reference():
    res = run(FORCE, "bilateral.force_reference={kind: sine, f_ref_N: 5.0, amplitude_N: 2.0, "
                     "frequency_hz: 0.5}")
    assert res.outcome == "completed"
    t, f = res.rec[:, COL["t"]], -res.rec[:, COL["f_env"]]
    late = t > 3.0
    assert f[late].max() == pytest.approx(7.0, abs=0.3)
    assert f[late].min() == pytest.approx(3.0, abs=0.3)


@pytest.mark.parametrize("value, key, message", [
    ("{kind: steps}", "bilateral.force_reference.steps", "needs at least one step"),
    ("{kind: steps, steps: [{t_s: 2, f_N: 1}, {t_s: 1, f_N: 2}]}",
     r"bilateral.force_reference.steps\[1\].t_s", "must not be earlier"),
    ("{kind: sine, amplitude_N: 1, frequency_hz: 600}", "bilateral.force_reference.frequency_hz",
     "Nyquist"),
    ("{kind: square}", "bilateral.force_reference.kind", "must be one of ramp, sine, steps"),
    ("{steps: [{t_s: 1, f: 2}]}", r"bilateral.force_reference.steps\[0\].f", "unknown key"),
])
def test_force_reference_errors_name_the_key(value, key, message):
    with pytest.raises(ConfigError, match=f"{key}: .*{message}"):
        load_bilateral(scenario_dir() / f"{FORCE}.yaml", [f"bilateral.force_reference={value}"])


# ------------------------------------------------------------------ the wall over time


def test_penetration_is_against_the_moving_wall():
    res = run(FORCE, "environment.path=[{t_s: 4.0, position_m: 0.008}, "
                     "{t_s: 6.0, position_m: 0.010}]")
    assert res.outcome == "completed"
    # the force is held while the wall recedes 2 mm: the slave follows it
    assert mean(res, "x_s", 8, 10) - mean(res, "x_s", 3, 4) == pytest.approx(0.002, abs=1e-4)
    assert -mean(res, "f_env", 8, 10) == pytest.approx(5.0, abs=0.05)
    t, x_s = res.rec[:, COL["t"]], res.rec[:, COL["x_s"]]
    xe = contact_profile(load_bilateral(scenario_dir() / f"{FORCE}.yaml", [
        "environment.path=[{t_s: 4.0, position_m: 0.008}, {t_s: 6.0, position_m: 0.010}]"]
    ).cfg.environment, t)[0]
    assert np.array_equal(res.rec[:, COL["penetration"]], np.maximum(x_s - xe, 0.0))


def test_a_wall_that_stiffens_during_the_run():
    res = run(FORCE, "environment.stiffness_after_N_per_m=20000", "environment.stiffness_change_s=5")
    assert res.outcome == "completed"
    for (t0, t1), k in (((4, 5), 5000.0), ((8, 10), 20000.0)):
        felt = -mean(res, "f_env", t0, t1) / mean(res, "penetration", t0, t1)
        assert felt == pytest.approx(k, rel=0.01)


@pytest.mark.parametrize("sets, key", [
    (("environment.path=[{t_s: 2, position_m: 0.01}, {t_s: 1, position_m: 0.01}]",),
     r"environment.path\[1\].t_s"),
    (("environment.motion_amplitude_m=0.001", "environment.motion_frequency_hz=900"),
     "environment.motion_frequency_hz"),
    (("environment.stiffness_after_N_per_m=-5",), "environment.stiffness_after_N_per_m"),
])
def test_wall_profile_errors_name_the_key(sets, key):
    with pytest.raises(ConfigError, match=f"{key}: "):
        load_bilateral(scenario_dir() / f"{FORCE}.yaml", list(sets))


# ------------------------------------------------------------------ the slave's sensing


def test_force_sensor_noise_is_seeded_and_on_the_measured_force():
    sets = ("slave_sensing.force_noise_N=0.2",)
    loaded = load_bilateral(scenario_dir() / f"{FORCE}.yaml", list(sets))
    loop, _ = build_loop(loaded)
    noise = loop.fs_noise
    assert noise.shape == (loaded.cfg.cycles,) and np.std(noise) == pytest.approx(0.2, rel=0.05)
    clean, noisy, again = run(FORCE), run(FORCE, *sets), run(FORCE, *sets)
    assert noisy.outcome == "completed"
    # the first cycle's measured force is the clean one plus the first noise sample
    assert noisy.rec[0, COL["f_hat_s"]] - clean.rec[0, COL["f_hat_s"]] == pytest.approx(
        noise[0], abs=1e-12)
    assert np.array_equal(noisy.rec, again.rec, equal_nan=True)
    other = run(FORCE, *sets, "seed=10")
    assert not np.array_equal(other.rec[:, COL["f_hat_s"]], noisy.rec[:, COL["f_hat_s"]])
    # noise on the sensor, not on the wall: the true force stays near the set-point
    assert -mean(noisy, "f_env", 8, 10) == pytest.approx(5.0, abs=0.05)
    assert noisy.summary["metrics"]["force_error_rms_N"] > 10 * \
        clean.summary["metrics"]["force_error_rms_N"]


def test_bias_model_error_shows_in_the_true_force_not_in_the_estimate():
    loaded = load_bilateral(scenario_dir() / f"{FORCE}.yaml",
                            ["slave_sensing.bias_model_error=0.2"])
    loop, _ = build_loop(loaded)
    plant = loaded.slave.plant
    assert loop.s.robot.rfob_bias == pytest.approx(plant.bias_force_N * 1.2)
    assert loop.s.robot.rfob_ripple == pytest.approx(plant.bias_ripple_N * 1.2)
    assert loop.m.robot.rfob_bias == loaded.master.robot.rfob.bias_force_N  # the master as is
    res = run_bilateral(loaded)
    assert res.outcome == "completed"
    felt, true = mean(res, "f_hat_s", 8, 10), -mean(res, "f_env", 8, 10)
    assert felt == pytest.approx(5.0, abs=0.01)
    # the RFOB subtracts 0.3 N too much bias (and 20 % too much ripple): the wall gets less
    error = true - felt
    assert -0.45 < error < -0.15
    assert math.isclose(mean(run(FORCE), "f_hat_s", 8, 10), 5.0, abs_tol=0.01)


def test_sensing_keys_are_validated():
    with pytest.raises(ConfigError, match=r"slave_sensing\.force_noise_N: must be >= 0"):
        load_bilateral(scenario_dir() / f"{FORCE}.yaml", ["slave_sensing.force_noise_N=-1"])
    with pytest.raises(ConfigError, match=r"slave_sensing\.bias_model_eror: unknown key"):
        load_bilateral(scenario_dir() / f"{FORCE}.yaml", ["slave_sensing.bias_model_eror=1"])
