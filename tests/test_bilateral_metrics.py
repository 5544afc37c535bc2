"""The bilateral metrics (docs/bilateral.md "Metrics") on synthetic recordings whose answer is
known: the best shift finds the delay, errors are relative to the force's RMS (never to a
peak), the probe fit returns the stiffness it was given, the force-control figures use the
true contact force from the ramp's end."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil.bilateral import COL, COLUMNS, best_shift, load_bilateral, metrics
from hil.scenarios import scenario_dir

PROBE = "operator.probe={amplitude_m: 0.0005, frequency_hz: 1.0}"


def loaded(name="bilateral1-no-delay", *sets):
    return load_bilateral(scenario_dir() / f"{name}.yaml", list(sets))


def recording(ld, rtt=0.2):
    n = ld.cfg.cycles
    rec = np.zeros((n, len(COLUMNS)))
    rec[:, COL["t"]] = np.arange(n) * ld.cfg.sample_time_s
    rec[:, COL["rtt_true"]] = rtt
    rec[:, COL["rtt_est"]] = np.nan
    rec[:, COL["delay_used"]] = np.nan
    return rec


def run_metrics(ld, rec, rtt=0.2):
    d = np.full(len(rec) + 1, rtt / 2)
    return metrics(ld, rec, d, d)


def test_best_shift_finds_the_delay_and_compares_the_same_samples():
    t = np.arange(3000) * 1e-3
    b = np.sin(2 * np.pi * 0.7 * t)
    a = np.roll(b, 137)
    a[:137] = b[0]
    err, sh = best_shift(a, b, 300)
    assert sh == 137 and err == pytest.approx(0.0, abs=1e-12)
    assert best_shift(a[:200], b[:200], 300) == (None, None)


def test_force_tracking_is_relative_to_the_rms_not_the_peak():
    """The felt force is the wall's, 80 ms late, plus a 0.1 N error: the shift is found, the
    rms error is 0.1 N, and it is divided by the wall force's RMS."""
    ld = loaded()
    rec = recording(ld)
    t = rec[:, COL["t"]]
    f_env = -np.clip(5.0 * np.sin(2 * np.pi * 0.25 * t), 0.0, None)
    lag = 80
    rec[:, COL["f_env"]] = f_env
    rec[lag:, COL["f_h"]] = -f_env[:-lag] + 0.1 * np.sign(np.sin(2 * np.pi * 3 * t[lag:]))
    m = run_metrics(ld, rec)
    assert m["force_tracking_shift_s"] == pytest.approx(0.08)
    assert m["force_tracking_rms_N"] == pytest.approx(0.1, rel=0.02)
    l_max = int(round(0.3 / 1e-3))
    ref = math.sqrt(np.mean(f_env[l_max:] ** 2))
    assert m["force_tracking_rel_rms"] == pytest.approx(m["force_tracking_rms_N"] / ref)
    assert "force_error_rel_peak" not in m and "transparency" not in m


def test_felt_stiffness_is_the_probe_fit():
    """f_h = K x_m + B v_m + offset at the probe's frequency gives Re Z = K, Im Z / w = B."""
    ld = loaded("bilateral1-no-delay", PROBE)
    rec = recording(ld, rtt=0.0)
    t = rec[:, COL["t"]]
    x = 0.014 + 0.0004 * np.sin(2 * np.pi * (t - 3.0)) + 1e-4 * t  # a slow drift too
    v = np.gradient(x, 1e-3)
    rec[:, COL["x_m"]] = x
    rec[:, COL["v_m"]] = v
    rec[:, COL["f_h"]] = 3000.0 * (x - 0.008) + 15.0 * v
    rec[:, COL["f_env"]] = -5.0
    m = run_metrics(ld, rec, rtt=0.0)
    ke = ld.cfg.environment.stiffness_N_per_m
    assert m["felt_stiffness_N_per_m"] == pytest.approx(3000.0, rel=0.01)
    assert m["felt_damping_Ns_per_m"] == pytest.approx(15.0, rel=0.05)
    assert m["felt_stiffness_ratio"] == pytest.approx(3000.0 / ke, rel=0.01)
    assert m["felt_stiffness_error"] == pytest.approx(abs(3000.0 / ke - 1.0), rel=0.01)


def test_no_probe_no_felt_stiffness():
    ld = loaded()
    m = run_metrics(ld, recording(ld))
    assert m["felt_stiffness_N_per_m"] is None and m["felt_stiffness_ratio"] is None


def test_free_motion_impedance_fits_the_damping_the_operator_feels():
    ld = loaded()
    rec = recording(ld, rtt=0.1)
    t = rec[:, COL["t"]]
    v = 0.01 * np.sin(2 * np.pi * 0.5 * t)
    rec[:, COL["v_m"]] = v
    rec[:, COL["f_h"]] = 12.0 * v + 0.3 * np.gradient(v, 1e-3)
    m = run_metrics(ld, rec, rtt=0.1)
    assert m["free_motion_damping_Ns_per_m"] == pytest.approx(12.0, rel=1e-3)
    assert m["free_motion_mass_kg"] == pytest.approx(0.3, rel=1e-2)


def test_force_control_metrics_use_the_true_force_from_the_ramp_end():
    """A true contact force that overshoots by 20 % and decays into the 2 % band at a known
    time; the RFOB estimate (f_hat_s) reads the set-point all along and does not enter."""
    ld = loaded("bilateral8-force-self-correcting")
    fr = ld.cfg.bilateral.force_reference
    rec = recording(ld)
    t = rec[:, COL["t"]]
    t_r = fr.ramp_start_s + fr.ramp_s
    ref = np.clip((t - fr.ramp_start_s) / fr.ramp_s, 0, 1) * fr.f_ref_N
    f_c = ref + np.where(t >= t_r, 0.2 * fr.f_ref_N * np.exp(-(t - t_r) / 0.3), 0.0)
    rec[:, COL["f_env"]] = -ld.cfg.environment.side * f_c
    rec[:, COL["f_hat_s"]] = ld.cfg.environment.side * ref
    m = run_metrics(ld, rec)
    assert m["contact_force_overshoot"] == pytest.approx(0.2, rel=1e-3)
    # exp(-s / 0.3) * 0.2 <= 0.02 from s = 0.3 ln 10
    assert m["contact_force_settling_s"] == pytest.approx(0.3 * math.log(10.0), abs=2e-3)
    after = t >= t_r
    rms = math.sqrt(np.mean((f_c[after] - ref[after]) ** 2)) / fr.f_ref_N
    assert m["contact_force_error_rel"] == pytest.approx(rms)
    assert m["force_error_rms_N"] == pytest.approx(0.0, abs=1e-12)  # the estimate is blind


def test_never_settled_is_empty():
    ld = loaded("bilateral8-force-self-correcting")
    rec = recording(ld)
    rec[:, COL["f_env"]] = -ld.cfg.environment.side * 2.0  # stuck at 2 N of 5
    m = run_metrics(ld, rec)
    assert m["contact_force_settling_s"] is None
    assert m["contact_force_error_rel"] == pytest.approx(0.6, rel=1e-6)


def test_the_probe_runs_in_the_hold_only():
    """The intention is the scenario's outside the probe's whole periods; inside, A sin."""
    from hil.bilateral import Operator

    plain = loaded()
    probed = loaded("bilateral1-no-delay", PROBE)
    a = Operator(plain.cfg.operator, 0.0, 1e-3)
    b = Operator(probed.cfg.operator, 0.0, 1e-3)
    push, hold = probed.cfg.operator.push.t_s, probed.cfg.operator.hold.t_s
    for t in np.arange(0.0, 8.0, 0.0137):
        xa, xb = a.intention(t)[0], b.intention(t)[0]
        if push <= t < push + math.floor(hold - push):
            assert xb - xa == pytest.approx(0.0005 * math.sin(2 * math.pi * (t - push)),
                                            abs=2e-8)
        else:
            assert xb == pytest.approx(xa, abs=1e-12)


def test_probe_needs_a_hold():
    from hil.config import ConfigError

    with pytest.raises(ConfigError, match=r"operator\.probe"):
        loaded("bilateral1-no-delay", PROBE, "operator.hold=null")
    with pytest.raises(ConfigError, match="fewer than 2 periods"):
        loaded("bilateral1-no-delay", "operator.probe={amplitude_m: 0.0005, frequency_hz: 0.4}")
    assert dataclasses.asdict(loaded().cfg.operator)["probe"]["amplitude_m"] == 0.0


def test_best_shift_equals_the_direct_search():
    """The shift search done as one correlation gives the shift and rms of trying each shift
    in turn (and a recording with missing values takes the direct search)."""
    rng = np.random.default_rng(4)
    a = np.cumsum(rng.normal(size=4000)) * 1e-4 + 0.01
    b = np.roll(a, -57) + rng.normal(size=4000) * 1e-6  # a[k] = b[k - 57]
    ref = a[200:]
    direct = [float(np.sqrt(np.mean((ref - b[200 - s:4000 - s]) ** 2))) for s in range(201)]
    err, sh = best_shift(a, b, 200)
    assert sh == int(np.argmin(direct)) == 57 and err == pytest.approx(min(direct), rel=1e-12)
    b[10] = np.nan
    err2, sh2 = best_shift(a, b, 200)
    assert sh2 == sh and err2 == pytest.approx(err, rel=1e-3)


def test_contact_and_free_motion_parts_of_the_tracking():
    """The force error only in contact and the position error only in free motion, each at
    the whole run's best shift: each part figure sees only its own error."""
    ld = loaded()
    rec = recording(ld, rtt=0.1)
    t = rec[:, COL["t"]]
    n = len(t)
    touching = (t > 2.0) & (t < 5.0)
    f_env = np.where(touching, -4.0, 0.0)
    rec[:, COL["f_env"]] = f_env
    rec[:, COL["f_h"]] = -f_env + np.where(touching, 0.2, 0.0)
    x_m = np.full(n, 0.002)  # at rest: every shift alike, the first (0) is taken
    rec[:, COL["x_m"]] = x_m
    rec[:, COL["x_s"]] = x_m + np.where(touching, 0.0, 1e-4)
    m = run_metrics(ld, rec, rtt=0.1)
    assert m["force_tracking_shift_s"] == 0.0 and m["position_tracking_shift_s"] == 0.0
    assert m["contact_force_tracking_rms_N"] == pytest.approx(0.2)
    assert m["free_motion_tracking_rms_m"] == pytest.approx(1e-4)
    assert m["force_tracking_rms_N"] < m["contact_force_tracking_rms_N"]
