"""Per-sample controller kernels (estimator_cy._control): LowPass, RobotSide DOB/RFOB,
MasterSide (none / smith / cdob, model history), DelayShaper.

Closed forms used as oracles are written next to each test. SI units throughout.
"""
import math

import numpy as np
import pytest

from estimator_cy._control import (
    KINDS,
    DelayShaper,
    LowPass,
    MasterSide,
    RobotSide,
    lpf_coefficient,
)
from virtual_servo._plant import Plant

TS = 1e-3


# --------------------------------------------------------------------------------------------
# LowPass
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("g, ts", [(100.0, 1e-3), (300.0, 1e-3), (1000.0, 1e-4), (50.0, 0.01)])
def test_lowpass_step_response_matches_closed_form(g, ts):
    # y_k = y_{k-1} + a (1 - y_{k-1}), y_0 = 0  =>  y_k = 1 - (1 - a)^k, a = g Ts / (1 + g Ts)
    a = g * ts / (1.0 + g * ts)
    assert lpf_coefficient(g, ts) == pytest.approx(a, rel=1e-15)
    lp = LowPass(g, ts)
    assert lp.a == pytest.approx(a, rel=1e-15)
    for k in range(1, 2001):
        y = lp.step(1.0)
        assert y == pytest.approx(1.0 - (1.0 - a) ** k, abs=1e-12)
    assert lp.y == y


def test_lowpass_starts_from_y0_and_is_linear():
    a = lpf_coefficient(200.0, TS)
    lp = LowPass(200.0, TS, y0=2.0)
    # from y0 toward a step of 5: y_k = 5 + (2 - 5)(1 - a)^k
    for k in range(1, 200):
        assert lp.step(5.0) == pytest.approx(5.0 - 3.0 * (1.0 - a) ** k, abs=1e-12)


# --------------------------------------------------------------------------------------------
# RobotSide: DOB and RFOB on the compiled Plant
# --------------------------------------------------------------------------------------------


def _settle_dob(gd, gv, bias, steps, dob=True):
    """Plant (M = Mn = 0.5 kg, bias force, ideal encoder) driven by the robot side with u_d = 0."""
    plant = Plant(TS, 0.5, bias_force=bias)
    robot = RobotSide(TS, 0.5, gv, gd, dob)  # rfob bias 0: the DOB starts from nothing
    v, f = np.empty(steps), np.empty(steps)
    for k in range(steps):
        f[k] = robot.py_step(plant.measured_position(), 0.0)
        plant.step(f[k])
        v[k] = plant.v
    return v, f, robot


def test_dob_cancels_constant_bias_within_settling_time():
    # M = Mn = 0.5 kg, bias d = 1.5 N, u_d = 0, gd = 300 rad/s, gv = 1000 rad/s.
    # The DOB loop is the two first-order lags gd and gv in series: settling time to 1 %
    # t_s = 5/gd + 5/gv = 21.7 ms. Once the bias is cancelled the motor looks like the nominal
    # 1/(Mn s^2) with no input, so it stops accelerating and keeps the velocity it gathered
    # while the observer converged: v_inf = d/M (1/gd + Ts) (continuous part d/(M gd), plus one
    # sample of computation delay with no force applied) = 0.013 m/s.
    gd, gv, d, m = 300.0, 1000.0, 1.5, 0.5
    t_s = 5.0 / gd + 5.0 / gv
    ks = int(math.ceil(t_s / TS))
    v, f, robot = _settle_dob(gd, gv, d, 1000)
    assert np.all(np.abs(f[ks:] + d) < 0.01 * d), "applied force is not -bias after t_s"
    assert robot.f_dis == pytest.approx(-d, abs=1e-9)
    v_inf = d / m * (1.0 / gd + TS)
    assert np.all(np.abs(v[ks:] - v_inf) < 0.01 * v_inf)
    accel = np.abs(np.diff(v[ks:])) / TS
    assert accel.max() < 0.01 * d / m  # uncancelled the bias would give d/M = 3 m/s^2
    # Without the DOB the same plant is at d t / M after one second.
    v_off, _, _ = _settle_dob(gd, gv, d, 1000, dob=False)
    assert v_off[-1] == pytest.approx(d / m * 1.0, rel=1e-9)


def test_dob_cancels_ripple_and_friction_of_the_thesis_motor():
    # Bias 1.5 N + ripple 0.3 N sin(2 pi x / 0.02 m), viscous 2 N s/m, encoder 1 um, 4 sub-steps.
    # Local PD on the robot side to a 5 mm target; with the DOB the steady state is the nominal
    # PD's: no offset from the bias (a plain PD would sit at d / (Mn Kp) = 3.3 mm off).
    plant = Plant(TS, 0.5, bias_force=1.5, ripple_force=0.3, ripple_period=0.02, viscous=2.0,
                  encoder_resolution=1e-6, substeps=4)
    robot = RobotSide(TS, 0.5, 1000.0, 500.0, True)
    for _ in range(3000):
        x = plant.measured_position()
        ud = 0.5 * (900.0 * (0.005 - x) - 60.0 * robot.v)
        plant.step(robot.py_step(x, ud))
    assert plant.x == pytest.approx(0.005, abs=2e-6)  # within two encoder counts
    total = plant.bias_now + plant.friction_now
    assert robot.f_dis == pytest.approx(-total, abs=0.01)


def _contact_run(dob):
    plant = Plant(TS, 0.5, bias_force=1.5, viscous=2.0, ripple_force=0.3, ripple_period=0.02,
                  encoder_resolution=1e-6, substeps=4, contact_enabled=True,
                  contact_position=0.002, contact_stiffness=2000.0, contact_damping=20.0)
    # identified disturbance model = the plant's bias, ripple and viscous friction
    robot = RobotSide(TS, 0.5, 1000.0, 500.0, dob, 1.5, 0.3, 0.02, 2.0)
    est, true = np.empty(2000), np.empty(2000)
    for k in range(2000):
        x = plant.measured_position()
        if dob:  # PD to 5 mm (3 mm into the object), target ramped over 0.5 s
            ud = 0.5 * (900.0 * (0.005 * min(1.0, k * TS / 0.5) - x) - 60.0 * robot.v)
        else:  # open loop push
            ud = 3.0
        f = robot.py_step(x, ud)
        est[k], true[k] = robot.f_ext_est, plant.contact_force
        plant.step(f)
    return est, true


def test_rfob_estimates_contact_force_with_dob():
    # Steady contact: 3 mm into a 2000 N/m object = -6 N. Tolerances: 0.25 N (4 %) while the
    # contact builds up (after 50 ms of contact), 1e-3 N at rest, 0.1 N before the contact (free
    # motion: there the estimate is only the 1 um encoder quantisation seen through Mn gd).
    est, true = _contact_run(dob=True)
    first = int(np.argmax(true < -1e-3))
    assert 100 < first < 500
    assert true[-1] == pytest.approx(-6.0, abs=0.01)
    assert est[-1] == pytest.approx(true[-1], abs=1e-3)
    assert np.abs(est[first + 50:] - true[first + 50:]).max() < 0.25
    assert np.abs(est[20:first - 20]).max() < 0.1


def test_rfob_estimates_contact_force_without_dob():
    # Open-loop push 3 N + bias 1.5 N (+ ripple at the resting point) into the object; the DOB
    # is off, the observer still runs on the force actually applied.
    est, true = _contact_run(dob=False)
    assert true[-1] < -4.0
    assert est[-1] == pytest.approx(true[-1], abs=1e-3)
    assert np.abs(est[1000:] - true[1000:]).max() < 0.01


def test_actuate_clamps_and_ignores_non_finite():
    robot = RobotSide(TS, 0.5, 1000.0, 500.0, False)
    assert robot.py_step(0.0, 80.0, 50.0) == 50.0
    assert robot.py_step(0.0, -80.0, 50.0) == -50.0
    assert robot.py_step(0.0, math.nan, 50.0) == 0.0
    assert robot.py_step(0.0, 3.0, 50.0) == 3.0


def test_robot_starts_from_identified_bias():
    # The first measurement seeds the DOB with the identified idle disturbance (rfob bias),
    # so the first applied force already cancels it.
    robot = RobotSide(TS, 0.5, 1000.0, 500.0, True, 1.5)
    assert robot.py_step(0.0, 0.0) == pytest.approx(-1.5, abs=1e-12)


# --------------------------------------------------------------------------------------------
# MasterSide
# --------------------------------------------------------------------------------------------


def _delayed_loop(kind, d_fwd, d_bwd, steps=3000, mn=0.5):
    """MasterSide (PD kp 900, kv 60) on an ideal delayed double integrator (the nominal model).

    The command computed at cycle k is applied over [k + d_fwd, k + d_fwd + 1]; the feedback
    sampled at cycle j reaches the master at j + d_bwd (integer sample delays).
    Returns the master and per-step arrays.
    """
    ms = MasterSide(KINDS[kind], TS, mn, 900.0, 60.0, 100.0, 1.0)
    plant = Plant(TS, mn)  # free, ideal encoder, 1 sub-step: the same ZOH integration
    t = np.arange(steps) * TS
    x_ref = 0.01 * np.sin(2 * math.pi * 0.5 * t)
    v_ref = 0.01 * 2 * math.pi * 0.5 * np.cos(2 * math.pi * 0.5 * t)
    u = np.zeros(steps)
    xs, vs = np.zeros(steps), np.zeros(steps)
    out = {name: np.zeros(steps) for name in ("x_pred", "v_pred", "x_m", "v_m", "x_fb", "d")}
    for k in range(steps):
        xs[k], vs[k] = plant.x, plant.v
        j = k - d_bwd
        x_fb, v_fb = (xs[j], vs[j]) if j >= 0 else (0.0, 0.0)
        u[k] = ms.py_step(x_fb, v_fb, x_ref[k], v_ref[k], (d_fwd + d_bwd) * TS)
        for name, val in (("x_pred", ms.x_pred), ("v_pred", ms.v_pred), ("x_m", ms.x_m),
                          ("v_m", ms.v_m), ("x_fb", x_fb), ("d", ms.d_cdob)):
            out[name][k] = val
        i = k - d_fwd
        plant.step(u[i] if i >= 0 else 0.0)
    out["u"], out["x"], out["x_ref"] = u, xs, x_ref
    return ms, out


@pytest.mark.parametrize("d_fwd, d_bwd", [(0, 0), (100, 100), (37, 120), (0, 5)])
def test_smith_with_exact_delay_predicts_the_undelayed_model(d_fwd, d_bwd):
    _, o = _delayed_loop("smith", d_fwd, d_bwd)
    # independent undelayed double integrator driven by u_{k-1} (ZOH): the model at cycle k
    free = Plant(TS, 0.5)
    x_free = np.empty_like(o["u"])
    for k in range(len(o["u"])):
        x_free[k] = free.x
        free.step(o["u"][k])
    assert np.abs(o["x_pred"] - o["x_m"]).max() < 1e-12
    assert np.abs(o["x_pred"] - x_free).max() < 1e-12
    assert np.abs(o["v_pred"] - o["v_m"]).max() < 1e-12
    # and the loop tracks: the plant is the undelayed loop shifted by the forward delay
    assert np.abs(o["x"][d_fwd:] - x_free[:len(x_free) - d_fwd]).max() < 1e-12
    assert np.abs(o["x"][-1000:] - o["x_ref"][-1000 - d_fwd:len(o["x"]) - d_fwd]).max() < 5e-4


def test_none_uses_feedback_directly():
    ms, o = _delayed_loop("none", 0, 0, steps=500)
    assert np.array_equal(o["x_pred"], o["x_fb"])
    ms2 = MasterSide(KINDS["none"], TS, 0.5, 900.0, 60.0, 100.0, 1.0)
    u = ms2.py_step(0.001, 0.02, 0.004, 0.01, 0.2)
    assert u == pytest.approx(0.5 * (900.0 * 0.003 + 60.0 * (0.01 - 0.02)), rel=1e-14)
    assert ms2.x_pred == 0.001 and ms2.v_pred == 0.02


def test_none_under_delay_is_unstable_and_smith_is_not():
    _, none = _delayed_loop("none", 100, 100, steps=3000)
    _, smith = _delayed_loop("smith", 100, 100, steps=3000)
    assert np.abs(none["x"]).max() > 1.0
    assert np.abs(smith["x"]).max() < 0.011


def test_cdob_reconstructs_the_communication_disturbance():
    # On the ideal delayed plant M dv_fb/Ts = u_{k-1-D}, so exactly (linearity of the filter)
    # d_k = LPF_gc(u_{k-1} - u_{k-1-D}); and x_pred = x_fb + Pn d (ZOH double integration of d).
    d_fwd, d_bwd = 60, 40
    D = d_fwd + d_bwd
    _, o = _delayed_loop("cdob", d_fwd, d_bwd)
    u, n = o["u"], len(o["u"])
    lp = LowPass(100.0, TS)
    x_d = v_d = 0.0
    for k in range(n):
        u1 = u[k - 1] if k >= 1 else 0.0
        u2 = u[k - 1 - D] if k - 1 - D >= 0 else 0.0
        d = lp.step(u1 - u2)
        assert o["d"][k] == pytest.approx(d, abs=1e-9)
        x_d += v_d * TS + 0.5 * o["d"][k] / 0.5 * TS * TS
        v_d += o["d"][k] / 0.5 * TS
        assert o["x_pred"][k] == pytest.approx(o["x_fb"][k] + x_d, abs=1e-12)
    # and the CDOB loop tracks without knowing D
    assert np.abs(o["x"][-1000:] - o["x_ref"][-1000 - d_fwd:n - d_fwd]).max() < 1e-3


def test_cdob_is_zero_without_delay():
    _, o = _delayed_loop("cdob", 0, 0, steps=1000)
    assert np.abs(o["d"]).max() < 1e-9


def test_model_history_interpolates_linearly():
    ms = MasterSide(KINDS["smith"], TS, 0.5, 900.0, 60.0, 100.0, 0.1)
    rng = np.random.default_rng(3)
    xm, vm = [], []
    for _ in range(400):  # more than the 0.1 s history: the ring buffer has wrapped
        ms.py_step(0.0, 0.0, rng.normal(0, 0.01), 0.0, 0.0)
        xm.append(ms.x_m)
        vm.append(ms.v_m)
    xm, vm = np.array(xm), np.array(vm)
    assert ms.model_history(0.0) == (xm[-1], vm[-1])
    for j in (0, 1, 7, 50, 99):
        for frac in (0.0, 0.25, 0.5, 0.9):
            x_h, v_h = ms.model_history((j + frac) * TS)
            assert x_h == pytest.approx(xm[-1 - j] + frac * (xm[-2 - j] - xm[-1 - j]), abs=1e-12)
            assert v_h == pytest.approx(vm[-1 - j] + frac * (vm[-2 - j] - vm[-1 - j]), abs=1e-12)
    # outside the history: clamped to the newest / oldest stored sample
    assert ms.model_history(-1.0) == (xm[-1], vm[-1])
    oldest = ms.model_history(10.0)
    assert oldest == ms.model_history(0.101)
    assert oldest[0] in xm[-103:-99]


def test_model_history_before_history_fills_returns_initial_state():
    ms = MasterSide(KINDS["smith"], TS, 0.5, 900.0, 60.0, 100.0, 1.0)
    for _ in range(5):
        ms.py_step(0.0, 0.0, 0.01, 0.0, 0.0)
    assert ms.model_history(0.5) == (0.0, 0.0)


def test_mastersides_kind_validation_and_reset():
    with pytest.raises(ValueError):
        MasterSide(7, TS, 0.5, 900.0, 60.0, 100.0, 1.0)
    ms = MasterSide(KINDS["smith"], TS, 0.5, 900.0, 60.0, 100.0, 1.0)
    first = [ms.py_step(0.0, 0.0, 0.01, 0.0, 0.1) for _ in range(50)]
    ms.reset()
    again = [ms.py_step(0.0, 0.0, 0.01, 0.0, 0.1) for _ in range(50)]
    assert first == again


# --------------------------------------------------------------------------------------------
# DelayShaper
# --------------------------------------------------------------------------------------------


def test_delay_shaper_rate_limits_toward_target():
    sh = DelayShaper(0.18, 0.5, TS)  # at most 0.5 ms per 1 ms step
    out = [sh.py_update(0.2, True) for _ in range(60)]
    assert np.allclose(np.diff([0.18] + out[:40]), 0.5 * TS, atol=1e-15)
    assert out[39] == pytest.approx(0.2, abs=1e-12)
    assert all(v == pytest.approx(0.2, abs=1e-12) for v in out[40:])
    down = [sh.py_update(0.1, True) for _ in range(10)]
    assert np.allclose(np.diff([out[-1]] + down), -0.5 * TS, atol=1e-15)


def test_delay_shaper_holds_when_rejected_or_nan():
    sh = DelayShaper(0.2, 1.0, TS)
    assert sh.py_update(0.3, False) == 0.2
    assert sh.py_update(math.nan, True) == 0.2
    assert sh.target == 0.2
    sh.py_update(0.2005, True)
    assert sh.py_update(0.5, False) == pytest.approx(0.2005, abs=1e-15)  # holds the last target


def test_delay_shaper_clamps_to_range():
    sh = DelayShaper(0.2, 1e6, TS, lo=0.05, hi=0.5)
    assert sh.py_update(2.0, True) == pytest.approx(0.5, abs=1e-15)
    assert sh.py_update(-1.0, True) == pytest.approx(0.05, abs=1e-15)
    assert sh.target == 0.05
