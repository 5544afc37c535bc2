"""The contact object over time (``plant.contact`` / a bilateral ``environment``): a moving
surface (path, sine) and a stiffness that changes, in the plant kernel and in the profile the
recordings take as truth (``hil.trajectory.contact_profile``)."""
import math

import numpy as np
import pytest

from hil.config import ConfigError, ContactConfig, WallPoint, load_config
from hil.scenarios import resolve
from hil.session import Session
from hil.trajectory import contact_profile
from virtual_servo.plant import Plant


def test_the_plant_kernel_and_the_profile_agree():
    c = ContactConfig(enabled=True, position_m=0.005, path=(WallPoint(0.5, 0.006),
                                                            WallPoint(0.5, 0.004),
                                                            WallPoint(1.0, 0.007)),
                      motion_amplitude_m=0.0005, motion_frequency_hz=2.0,
                      stiffness_after_N_per_m=8000.0, stiffness_change_s=0.8,
                      stiffness_ramp_s=0.4)
    ts = 1e-3
    p = Plant(ts, 0.5, contact_enabled=True, contact_position=c.position_m,
              contact_stiffness=c.stiffness_N_per_m, contact_path=[(q.t_s, q.position_m)
                                                                  for q in c.path],
              motion_amplitude=c.motion_amplitude_m, motion_frequency=c.motion_frequency_hz,
              stiffness_after=c.stiffness_after_N_per_m, stiffness_change_t=c.stiffness_change_s,
              stiffness_ramp=c.stiffness_ramp_s)
    xs, ks = [], []
    for _ in range(1500):
        xs.append(p.contact_position)
        ks.append(p.contact_stiffness)
        p.step(0.0)
    x, k = contact_profile(c, np.arange(1500) * ts)
    assert np.allclose(xs, x, rtol=0, atol=1e-12) and np.allclose(ks, k, rtol=1e-12)
    assert ks[0] == 2000.0 and ks[-1] == 8000.0
    # after the last point: held there, the sine on top
    assert xs[1499] - 0.0005 * math.sin(2 * math.pi * 2.0 * 1.499) == pytest.approx(0.007)
    # piecewise linear from (0, 5 mm); two points at 0.5 s: a jump to the later one
    for k, x in ((499, 0.005 + 0.002 * 0.499), (500, 0.004), (750, 0.0055)):
        sine = 0.0005 * math.sin(2 * math.pi * 2.0 * k * ts)
        assert xs[k] - sine == pytest.approx(x, abs=1e-12), k


def test_the_damper_acts_on_the_velocity_relative_to_a_moving_surface():
    # an object below a surface at 1 mm (side -1) around a motor resting at 0; the surface
    # moves up at 10 mm/s, into the motor: the damper pushes it up as if the motor moved down
    # at 10 mm/s into a still object, 100 N s/m x 0.01 m/s
    p = Plant(1e-3, 0.5, contact_enabled=True, contact_position=0.001, contact_stiffness=0.0,
              contact_damping=100.0, contact_side=-1, contact_path=[(1.0, 0.011)])
    assert p.contact_velocity == pytest.approx(0.01)
    assert p.contact_force == pytest.approx(1.0)
    still = Plant(1e-3, 0.5, contact_enabled=True, contact_position=0.001, contact_damping=100.0)
    assert still.contact_velocity == 0.0 and not still.contact_profile


def test_a_single_axis_contact_object_moves_too():
    base = load_config(resolve("thesis9a-contact-constant"), ["duration_s=4"])
    moved = load_config(resolve("thesis9a-contact-constant"), [
        "duration_s=4", "plant.contact.motion_amplitude_m=0.002",
        "plant.contact.motion_frequency_hz=1.0"])
    a, b = Session(base).run(), Session(moved).run()
    assert a.outcome == b.outcome == "completed"
    fa, fb = a.columns["f_ext"], b.columns["f_ext"]
    assert not np.array_equal(fa, fb) and np.abs(fb).max() > 0.5


def test_single_axis_wall_profile_error_names_the_key():
    with pytest.raises(ConfigError, match=r"plant\.contact\.path\[1\]\.t_s: must not be earlier"):
        load_config(resolve("thesis9a-contact-constant"), [
            "plant.contact.path=[{t_s: 2, position_m: 0.01}, {t_s: 1, position_m: 0.01}]"])
