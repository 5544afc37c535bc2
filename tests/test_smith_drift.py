"""Smith predictor on an integrating plant: a velocity offset the model never saw."""
import numpy as np
import pytest

from estimator_cy import MasterSide

TS, MN, D = 0.001, 0.5, 200  # sample time [s], mass [kg], round trip [samples]


def run(drift_cutoff, n=20000, kick_at=2000, kick=0.02):
    """Ideal delayed double integrator under a Smith-predicted PD holding x_ref = 0; at
    ``kick_at`` the plant alone gets a velocity step ``kick`` [m/s]. Returns the plant path."""
    m = MasterSide(1, TS, MN, 900.0, 60.0, 100.0, 1.0, drift_cutoff_rad_s=drift_cutoff)
    x = v = 0.0
    xs, vs, us = np.zeros(n), np.zeros(n), np.zeros(n)
    half = D // 2
    for k in range(n):
        kb = k - half
        x_fb, v_fb = (xs[kb], vs[kb]) if kb >= 0 else (0.0, 0.0)
        us[k] = m.py_step(x_fb, v_fb, 0.0, 0.0, D * TS)
        ud = us[k - half] if k >= half else 0.0
        x += v * TS + 0.5 * ud / MN * TS * TS
        v += ud / MN * TS
        if k == kick_at:
            v += kick
        xs[k], vs[k] = x, v
    return xs


def test_plain_smith_keeps_an_offset_of_velocity_times_delay():
    xs = run(0.0)
    # the position settles, but away from the reference by about kick x delay
    assert np.ptp(xs[-3000:]) < 1e-4
    assert abs(xs[-1]) == pytest.approx(0.02 * D * TS, rel=0.3)


def test_drift_correction_removes_the_offset():
    xs = run(1.0)
    assert abs(xs[-1]) < 0.1 * 0.02 * D * TS
