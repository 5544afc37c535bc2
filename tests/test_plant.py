"""The compiled linear-motor plant (virtual_servo._plant.Plant) against closed-form solutions."""
import math

import numpy as np
import pytest

from hil.config import PlantConfig, load_config
from virtual_servo._plant import Plant
from virtual_servo.plant import plant_from_config

TS = 1e-3


@pytest.mark.parametrize("substeps", [1, 4, 10])
def test_free_plant_under_constant_force_is_exact(substeps):
    # no bias, no friction: x = x0 + v0 t + F t^2 / (2 m), v = v0 + F t / m
    m, f, x0, v0 = 0.5, 1.25, 0.003, -0.02
    p = Plant(TS, m, x0=x0, v0=v0, substeps=substeps)
    for k in range(1, 1001):
        p.step(f)
        t = k * TS
        assert p.x == pytest.approx(x0 + v0 * t + f * t * t / (2 * m), abs=1e-12)
        assert p.v == pytest.approx(v0 + f * t / m, abs=1e-12)
    assert p.t == pytest.approx(1.0, abs=1e-12)
    assert p.applied_force == f and not p.saturated


@pytest.mark.parametrize("substeps", [1, 7])
def test_viscous_plant_matches_exponential_solution(substeps):
    # m x'' = F - b x': v = F/b + (v0 - F/b) e^{-b t/m},
    # x = x0 + F t / b + (v0 - F/b)(m/b)(1 - e^{-b t/m})
    m, b, f, x0, v0 = 0.5, 2.0, 3.0, -0.01, 0.4
    p = Plant(TS, m, viscous=b, x0=x0, v0=v0, substeps=substeps)
    vinf = f / b
    for k in range(1, 2001):
        p.step(f)
        t = k * TS
        e = math.exp(-b * t / m)
        assert p.v == pytest.approx(vinf + (v0 - vinf) * e, abs=1e-12)
        assert p.x == pytest.approx(x0 + vinf * t + (v0 - vinf) * (m / b) * (1 - e), abs=1e-12)
    assert p.friction_now == pytest.approx(-b * p.v, rel=1e-15)


def test_constant_bias_acts_like_a_force():
    a = Plant(TS, 0.5, bias_force=1.5)
    b = Plant(TS, 0.5)
    for _ in range(100):
        a.step(0.5)
        b.step(2.0)
    assert a.x == pytest.approx(b.x, abs=1e-15)
    assert a.bias_now == 1.5


def test_bias_ripple_depends_on_position():
    p = Plant(TS, 0.5, bias_force=1.5, ripple_force=0.3, ripple_period=0.02, ripple_phase=0.1,
              x0=0.007)
    assert p.bias_now == pytest.approx(1.5 + 0.3 * math.sin(2 * math.pi * 0.007 / 0.02 + 0.1))


def test_force_saturation():
    p = Plant(TS, 0.5, force_limit=100.0)
    p.step(250.0)
    assert p.saturated and p.applied_force == 100.0
    assert p.v == pytest.approx(100.0 / 0.5 * TS, rel=1e-12)
    p.step(-1e9)
    assert p.saturated and p.applied_force == -100.0
    assert p.v == pytest.approx(0.0, abs=1e-12)
    p.step(99.0)
    assert not p.saturated and p.applied_force == 99.0
    p.step(math.nan)
    assert p.applied_force == 0.0


def _contact_plant(side, **kw):
    return Plant(TS, 0.5, contact_enabled=True, contact_position=0.01, contact_stiffness=2000.0,
                 contact_damping=20.0, contact_side=side, **kw)


@pytest.mark.parametrize("side", [1, -1])
def test_contact_spring_damper_pushes_only(side):
    # surface at +0.01 m; for side -1 the object lies below it (resists motion in -x)
    outside = 0.009 if side == 1 else 0.011
    inside = 0.012 if side == 1 else 0.008
    p = _contact_plant(side, x0=outside, v0=0.0)
    assert p.contact_force == 0.0
    # 2 mm into the object, at rest: spring only, pointing out of the object
    p = _contact_plant(side, x0=inside, v0=0.0)
    assert p.contact_force == pytest.approx(-side * 2000.0 * 0.002, rel=1e-12)
    # moving further in: the damper adds
    p = _contact_plant(side, x0=inside, v0=0.1 * side)
    assert p.contact_force == pytest.approx(-side * (2000.0 * 0.002 + 20.0 * 0.1), rel=1e-12)
    # leaving fast: k pen + c v < 0 would pull; the object only pushes, so 0
    p = _contact_plant(side, x0=inside, v0=-1.0 * side)
    assert p.contact_force == 0.0
    # the contact force acts on the motion: a plant pushed into the object comes to rest at the
    # spring equilibrium F / k beyond the surface
    p = _contact_plant(side, x0=outside, viscous=5.0)
    for _ in range(5000):
        p.step(6.0 * side)
    assert p.x == pytest.approx(0.01 + side * 6.0 / 2000.0, abs=1e-9)
    assert p.contact_force == pytest.approx(-6.0 * side, abs=1e-6)


def test_contact_disabled_by_default():
    p = Plant(TS, 0.5, contact_position=0.0, contact_stiffness=1e4, x0=0.5)
    assert p.contact_force == 0.0


@pytest.mark.parametrize("res", [1e-6, 5e-6, 2.5e-7])
def test_encoder_quantisation(res):
    p = Plant(TS, 0.5, encoder_resolution=res, v0=0.0123, x0=-0.0031)
    rng = np.random.default_rng(0)
    for _ in range(500):
        p.step(float(rng.normal(0, 5)))
        xm = p.measured_position()
        counts = xm / res
        assert counts == pytest.approx(round(counts), abs=1e-6)
        assert p.encoder_counts == round(counts)
        assert abs(xm - p.x) <= res / 2 + 1e-15
    ideal = Plant(TS, 0.5, x0=0.0012345678)
    assert ideal.measured_position() == 0.0012345678 and ideal.encoder_counts == 0


def _noisy_run(seed, n=300):
    p = Plant(TS, 0.5, force_noise_std=0.5, seed=seed)
    out = []
    for _ in range(n):
        p.step(0.0)
        out.append(p.x)
    return np.array(out), p


def test_seeded_force_noise_is_deterministic_per_seed():
    a, pa = _noisy_run(7)
    b, _ = _noisy_run(7)
    c, _ = _noisy_run(8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.abs(a).max() > 0.0
    # reset re-seeds: the same sequence again
    pa.reset()
    again = []
    for _ in range(300):
        pa.step(0.0)
        again.append(pa.x)
    assert np.array_equal(a, again)


def test_noise_statistics():
    # white force noise held over each period: per-period velocity increments of std sigma Ts/m
    p = Plant(TS, 0.5, force_noise_std=0.5, seed=1)
    dv = []
    for _ in range(20000):
        v0 = p.v
        p.step(0.0)
        dv.append(p.v - v0)
    dv = np.array(dv) * 0.5 / TS
    assert abs(dv.mean()) < 0.02
    assert dv.std() == pytest.approx(0.5, rel=0.03)


def test_substeps_converge_on_nonlinear_forces():
    # Nonlinear forces (ripple, Coulomb) are held over a sub-step: more sub-steps, smaller error
    # against a fine reference; the linear part is exact for any count.
    def run(sub):
        p = Plant(TS, 0.5, bias_force=0.2, ripple_force=2.0, ripple_period=0.002, coulomb=0.5,
                  coulomb_velocity=1e-3, viscous=1.0, substeps=sub, v0=0.05)
        for _ in range(300):
            p.step(0.3)
        return p.x

    ref = run(1000)
    errs = [abs(run(s) - ref) for s in (1, 4, 32)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.05 * errs[0]


def test_coulomb_friction_opposes_motion():
    p = Plant(TS, 0.5, coulomb=1.0, coulomb_velocity=1e-4, v0=0.1)
    p.step(0.0)
    assert p.friction_now < 0.0 and p.v < 0.1
    q = Plant(TS, 0.5, coulomb=1.0, coulomb_velocity=1e-4, v0=-0.1)
    q.step(0.0)
    assert q.friction_now > 0.0 and q.v > -0.1


@pytest.mark.parametrize("kwargs", [dict(ts=0.0, mass=1.0), dict(ts=1e-3, mass=0.0),
                                    dict(ts=1e-3, mass=1.0, substeps=0),
                                    dict(ts=1e-3, mass=1.0, contact_side=0),
                                    dict(ts=1e-3, mass=1.0, ripple_period=0.0)])
def test_invalid_parameters_rejected(kwargs):
    ts, mass = kwargs.pop("ts"), kwargs.pop("mass")
    with pytest.raises(ValueError):
        Plant(ts, mass, **kwargs)


def test_plant_from_config(scenario):
    cfg = load_config(scenario(2))
    p = plant_from_config(cfg.plant, cfg.sample_time_s, seed=3)
    assert (p.mass, p.viscous, p.bias_force, p.ripple_force, p.encoder_resolution, p.substeps) == (
        0.5, 2.0, 1.5, 0.3, 1e-6, 4)
    assert p.force_limit == cfg.plant.force_limit_N and p.ts == cfg.sample_time_s
    d = plant_from_config(PlantConfig(), 1e-3)
    assert d.contact_enabled is False and d.x == 0.0
