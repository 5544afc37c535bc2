"""Bilateral teleoperation and remote force control on the direct backend (docs/bilateral.md):
the signs first, then the operator model, the environment identification, every architecture
and compensation, the recording, and bad configs."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.bilateral import (
    COL,
    COLUMNS,
    EnvironmentRLS,
    ForceReferenceConfig,
    History,
    Operator,
    OperatorConfig,
    OperatorPoint,
    force_reference,
    load_bilateral,
)
from hil.bilateral_session import run_bilateral
from hil.cli.main import main
from hil.scenarios import scenario_dir


def scenario(name: str):
    return scenario_dir() / f"{name}.yaml"


def run(name: str, *sets: str):
    res = run_bilateral(load_bilateral(scenario(name), list(sets)))
    return res, res.summary["metrics"]


def at(rec: np.ndarray, col: str, t: float) -> float:
    return float(rec[int(round(t / 0.001)), COL[col]])


# --------------------------------------------------------------------------------------------
# signs, before anything else
# --------------------------------------------------------------------------------------------


def test_signs_operator_pushing_into_wall_feels_opposing_force():
    """The operator pushes the master forward (+x) and the slave into the wall ahead: the
    master pushes back on the hand (f̂_m < 0, opposing f_h > 0), the slave presses the wall
    (f̂_s > 0), the wall pushes the slave back (f_env < 0), and action = reaction."""
    res, _ = run("bilateral1-no-delay", "duration_s=4.5")
    rec = res.rec
    t = 4.0  # holding the push
    f_h, f_m, f_s, f_env = (at(rec, c, t) for c in ("f_h", "f_hat_m", "f_hat_s", "f_env"))
    assert f_h > 2.0
    assert f_m < -2.0  # the felt force opposes the push
    assert f_s > 2.0 and f_env < -2.0
    assert f_m == pytest.approx(-f_h, rel=0.05)
    assert f_s == pytest.approx(-f_env, rel=0.05)
    assert f_m + f_s == pytest.approx(0.0, abs=0.1)
    assert at(rec, "x_s", t) > 0.008  # the slave is in the wall


def test_signs_free_space_push_moves_both_axes_forward():
    res, _ = run("bilateral1-no-delay", "duration_s=1.0")
    rec = res.rec
    assert at(rec, "f_h", 0.5) >= 0.0
    assert at(rec, "x_m", 0.9) > 0.003 and at(rec, "x_s", 0.9) > 0.003
    assert abs(at(rec, "f_hat_s", 0.9)) < 0.1  # nothing touches the slave


# --------------------------------------------------------------------------------------------
# parts
# --------------------------------------------------------------------------------------------


def test_operator_intention_and_hand_impedance():
    op = Operator(OperatorConfig(approach=OperatorPoint(1.0, 0.01), hold=OperatorPoint(2.0, 0.01),
                                 release=OperatorPoint(3.0, 0.0), hand_stiffness_N_per_m=100.0,
                                 hand_damping_Ns_per_m=2.0), 0.0)
    assert op.intention(0.5) == pytest.approx((0.005, 0.01))
    assert op.intention(1.5) == pytest.approx((0.01, 0.0))
    assert op.intention(2.5) == pytest.approx((0.005, -0.01))
    assert op.intention(10.0) == pytest.approx((0.0, 0.0))
    xh, f = op.force(0.5, 0.004, 0.0)
    assert xh == pytest.approx(0.005) and f == pytest.approx(100.0 * 0.001 + 2.0 * 0.01)
    none = Operator(OperatorConfig(kind="none"), 0.0)
    x, f = none.force(1.0, 0.0, 0.0)
    assert math.isnan(x) and f == 0.0


def test_force_reference_ramp():
    fr = ForceReferenceConfig(f_ref_N=4.0, ramp_start_s=1.0, ramp_s=2.0)
    assert [force_reference(fr, t) for t in (0.5, 1.0, 2.0, 3.0, 9.0)] == \
        pytest.approx([0.0, 0.0, 2.0, 4.0, 4.0])


def test_environment_rls_identifies_wall():
    rls = EnvironmentRLS(0.999)
    rng = np.random.default_rng(0)
    for _ in range(400):
        x = 0.008 + rng.uniform(0, 0.002)
        v = rng.uniform(-0.05, 0.05)
        rls.update(x, v, 5000.0 * (x - 0.008) + 20.0 * v)
    ke, be, xe = rls.params()
    assert ke == pytest.approx(5000.0, rel=1e-3)
    assert be == pytest.approx(20.0, rel=1e-2)
    assert xe == pytest.approx(0.008, abs=1e-6)


def test_history_reads_past_interpolated():
    h = History(100, 0.001, 0.0)
    for k in range(50):
        h.push(k * 1e-3, 1.0)
    assert h.at(0.0) == pytest.approx((0.049, 1.0))
    assert h.at(0.0105)[0] == pytest.approx(0.049 - 0.0105)


# --------------------------------------------------------------------------------------------
# architectures and compensations (bounds from the measured runs, with margin)
# --------------------------------------------------------------------------------------------


# force_rel: force tracking on the truth (f_h against -f_env, best shift, / rms f_env)
@pytest.mark.parametrize("name, pos_rms, force_rel, peak, pen", [
    ("bilateral1-no-delay", 0.0003, 0.05, 15.0, 0.003),
    ("bilateral3-cdob-constant", 0.002, 0.3, 15.0, 0.003),
    ("bilateral4-smith-right", 0.001, 0.4, 10.0, 0.003),
    ("bilateral4b-smith-wrong", 0.001, 0.5, 10.0, 0.003),
    ("bilateral5a-self-correcting-constant", 0.001, 0.45, 10.0, 0.003),
    ("bilateral5b-self-correcting-sine", 0.001, 0.45, 10.0, 0.003),
    ("bilateral5c-self-correcting-sine-known-environment", 0.0003, 0.25, 8.0, 0.003),
    ("bilateral5d-self-correcting-trace", 0.001, 0.45, 10.0, 0.003),
    ("bilateral6-position-force-smith", 0.0005, 0.45, 10.0, 0.003),
    ("bilateral6b-position-force-none", 0.003, 0.3, 50.0, 0.01),  # the contact bounces
])
def test_bilateral_scenarios_complete_within_bounds(name, pos_rms, force_rel, peak, pen):
    res, m = run(name)
    assert res.outcome == "completed", res.stop_reason
    assert m["position_error_rms_m"] < pos_rms
    assert m["force_tracking_rel_rms"] < force_rel
    assert 4.0 < m["peak_contact_force_N"] < peak  # the operator did push into the wall
    assert m["max_penetration_m"] < pen


PROBE = "operator.probe={amplitude_m: 0.0005, frequency_hz: 1.0}"


def test_no_delay_is_transparent():
    """Without delay the operator feels the wall's stiffness (the probe in the hold, fitted at
    its frequency) and the wall's force (force tracking on the truth)."""
    _, m = run("bilateral1-no-delay", PROBE)
    assert 0.8 < m["felt_stiffness_ratio"] < 1.2
    assert m["force_tracking_rel_rms"] < 0.05 and m["force_tracking_shift_s"] < 0.01


def test_self_correcting_estimate_finds_round_trip():
    res, m = run("bilateral5a-self-correcting-constant")
    assert m["first_valid_s"] is not None and m["first_valid_s"] < 1.0
    used = res.rec[3000:, COL["delay_used"]]
    assert np.allclose(used, 0.2, atol=0.005)


def test_remote_force_control_uncompensated_fails_self_correcting_holds():
    """Under 0.2 + 0.05 sin t s the uncompensated force loop runs away; the self-correcting
    Smith on the slave model with its DOB against the identified wall holds 5 N within 5 %
    (after settling: from 1 s after the ramp) and no more than 1 s after the ramp ends."""
    res, _ = run("bilateral7-force-none")
    assert res.outcome == "safety_stop" and "position limit" in res.stop_reason
    res, m = run("bilateral8-force-self-correcting")
    assert res.outcome == "completed", res.stop_reason
    assert m["contact_force_error_rel"] < 0.05  # the true force, from the ramp's end
    assert m["contact_force_settling_s"] is not None and m["contact_force_settling_s"] < 1.0
    f = res.rec[2000:, COL["f_hat_s"]]
    assert np.all(np.abs(f - 5.0) < 0.25)
    assert abs(float(np.mean(res.rec[2000:, COL["f_env"]])) + 5.0) < 0.1  # the true force


@pytest.mark.parametrize("sets", [
    ("environment.stiffness_N_per_m=2000",),
    ("environment.stiffness_N_per_m=20000", "link.jitter_s=0.003"),
    ("link.round_trip={kind: trace, file: %s}" % (scenario_dir().parent / "traces" /
                                                   "wifi-congestion.csv"),),
])
def test_remote_force_control_holds_other_walls_and_delays(sets):
    res, m = run("bilateral8-force-self-correcting", *sets)
    assert res.outcome == "completed", res.stop_reason
    assert m["contact_force_error_rel"] < 0.07


# every architecture with every compensation, on the scenario of its self-correcting Smith
# (fixed Smith at the 0.2 s mean round trip): (outcome, position error rms bound [m] or None,
# force bound or None: force tracking relative rms, for force control the true contact force
# error relative to the set-point)
MATRIX_BASE = {"four_channel": "bilateral5a-self-correcting-constant",
               "position_force": "bilateral6-position-force-smith",
               "force": "bilateral8-force-self-correcting"}


@pytest.mark.parametrize("arch, comp, outcome, pos_rms, force_rel", [
    ("four_channel", "none", "completed", None, None),  # oscillates: see the test below
    ("four_channel", "cdob", "completed", 0.001, 0.3),
    ("four_channel", "smith", "completed", 0.001, 0.4),
    ("four_channel", "smith_adaptive", "completed", 0.001, 0.45),
    ("position_force", "none", "completed", 0.003, 0.3),
    ("position_force", "cdob", "completed", 0.002, 0.6),
    ("position_force", "smith", "completed", 0.0005, 0.45),
    ("position_force", "smith_adaptive", "completed", 0.0005, 0.45),
    ("force", "none", "safety_stop", None, None),
    ("force", "cdob", "completed", None, None),
    # a fixed Smith at the mean of 0.2 + 0.05 sin t s runs away; the self-correcting one holds
    ("force", "smith", "safety_stop", None, None),
    ("force", "smith_adaptive", "completed", None, 0.05),
])
def test_every_architecture_and_compensation(arch, comp, outcome, pos_rms, force_rel):
    res, m = run(MATRIX_BASE[arch], f"bilateral.compensation={comp}", "bilateral.smith_delay_s=0.2")
    assert res.summary["config"]["bilateral"]["architecture"] == arch
    assert res.outcome == outcome, res.stop_reason
    if outcome != "completed":
        assert "position limit" in res.stop_reason
        return
    assert all(math.isfinite(res.rec[-1, COL[c]]) for c in ("x_m", "x_s", "f_hat_s", "u_s"))
    if pos_rms is not None:
        assert m["position_error_rms_m"] < pos_rms
    if force_rel is not None:
        key = "contact_force_error_rel" if arch == "force" else "force_tracking_rel_rms"
        assert m[key] < force_rel


def test_remote_force_control_cdob_stable_but_does_not_hold_the_force():
    """The CDOB predicts motion only: in remote force control it keeps the loop out of the
    soft limits where no compensation runs into them, but the force it holds swings far from
    the 5 N reference (docs/bilateral.md, bilateral 7b)."""
    res, m = run("bilateral7b-force-cdob")
    assert res.outcome == "completed", res.stop_reason
    assert m["contact_force_error_rel"] > 0.2
    _, smith = run("bilateral8-force-self-correcting")
    assert m["force_error_rms_N"] > 100 * smith["force_error_rms_N"]


def test_remote_force_control_needs_the_contact_model():
    """The slave model as a free mass (the wall and the DOB's leak of it left out) is the
    naive Smith model: stable with its correction term, but far from the reference."""
    _, contact = run("bilateral8-force-self-correcting")
    _, mass = run("bilateral8-force-self-correcting", "bilateral.slave_model=mass")
    assert mass["force_error_rms_N"] > 10 * contact["force_error_rms_N"]
    assert mass["contact_force_error_rel"] > 0.1


def test_remote_force_control_fixed_smith_wrong_delay_fails():
    """A fixed Smith predictor 50 ms short of the 0.2 s round trip runs away (the thesis's
    scenario 3, in force control); the same predictor set right holds the force."""
    res, _ = run("bilateral8b-force-smith-wrong")
    assert res.outcome == "safety_stop"
    res, m = run("bilateral8b-force-smith-wrong", "bilateral.smith_delay_s=0.2")
    assert res.outcome == "completed", res.stop_reason
    assert m["contact_force_error_rel"] < 0.05


def test_position_force_uncompensated_is_three_times_worse():
    """Position-force at the gains of bilateral 6: stable and transparent-ish without delay;
    under 0.2 s the reflected force arrives a round trip late and the contact bounces, while
    the self-correcting Smith keeps the force error at least 3x lower."""
    _, nodelay = run("bilateral6b-position-force-none",
                     "link.round_trip={kind: constant, delay_s: 0.0}")
    res_n, none = run("bilateral6b-position-force-none")
    res_c, comp = run("bilateral6-position-force-smith")
    assert res_c.outcome == "completed", res_c.stop_reason
    assert nodelay["force_tracking_rel_rms"] < 0.1
    assert none["force_error_rms_N"] > 3 * comp["force_error_rms_N"]
    assert none["peak_contact_force_N"] > 3 * comp["peak_contact_force_N"]


def test_four_channel_uncompensated_oscillates_where_the_smith_holds():
    """At the four-channel gains (Kp 8100, Kv 40, Kf 1: force tracking within 2 % without delay) the
    uncompensated loop under 0.2 s oscillates in contact and after the release (the slave hits
    the wall at many times the hand's force and swings tens of mm); the self-correcting Smith
    at the same gains holds the contact: force error at least 3x lower (the bench's T2)."""
    res_n, none = run("bilateral2-none-constant")
    res_c, comp = run("bilateral5a-self-correcting-constant")
    assert res_c.outcome == "completed", res_c.stop_reason
    assert none["force_error_rms_N"] > 3 * comp["force_error_rms_N"]
    assert none["peak_contact_force_N"] > 5 * comp["peak_contact_force_N"]
    assert none["max_penetration_m"] > 5 * comp["max_penetration_m"]
    x_s = res_n.rec[6500:, COL["x_s"]]  # released, back to 0: free-space swing
    assert float(np.ptp(x_s)) > 0.01
    _, nodelay = run("bilateral1-no-delay")
    assert nodelay["force_tracking_rel_rms"] < 0.03


def test_four_channel_force_error_floor_is_the_operators_force_change():
    """With the environment model right the slave reproduces the master's force a T1 later,
    so the force error f̂_m(t) + f̂_s(t - T2) is the operator's own force change over one round
    trip (docs/bilateral.md): the floor of any compensation on this metric."""
    res, m = run("bilateral5c-self-correcting-sine-known-environment",
                 "link.round_trip={kind: constant, delay_s: 0.2}")
    rec = res.rec
    f_m, f_s = rec[:, COL["f_hat_m"]], rec[:, COL["f_hat_s"]]
    follow = f_s[1100:] + f_m[1000:-100]  # f̂_s(t) + f̂_m(t - T1)
    change = f_m[1200:] - f_m[1000:-200]  # f̂_m(t) - f̂_m(t - T)
    assert float(np.sqrt(np.mean(follow ** 2))) < 0.2 * m["force_error_rms_N"]
    assert float(np.sqrt(np.mean(change ** 2))) == pytest.approx(m["force_error_rms_N"], rel=0.1)


def test_fused_delay_source_uses_fresh_echo():
    res, m = run("bilateral5b-self-correcting-sine", "bilateral.delay_source=fused")
    assert res.outcome == "completed", res.stop_reason
    assert m["first_valid_s"] is not None and m["first_valid_s"] < 0.5
    assert m["delay_used_rmse_s"] < 0.005
    _, echo = run("bilateral5b-self-correcting-sine", "bilateral.delay_source=echo")
    assert m["force_error_rms_N"] == pytest.approx(echo["force_error_rms_N"], rel=0.05)


def test_compiled_loop_matches_the_reference_parts():
    """The compiled cycles keep the operator, the RLS and the history of hil.bilateral: the
    recorded hand force is Operator.force, and the RLS fed the recorded contact samples ends
    where the loop's (written back) did."""
    loaded = load_bilateral(scenario("bilateral5a-self-correcting-constant"))
    res = run_bilateral(loaded)
    rec = res.rec
    op = Operator(loaded.cfg.operator, loaded.master.plant.initial_position_m)
    for k in range(0, len(rec), 97):
        xh, fh = op.force(rec[k, COL["t"]], rec[k, COL["x_m"]], rec[k, COL["v_m"]])
        assert (xh, fh) == (rec[k, COL["x_h"]], rec[k, COL["f_h"]])
    from hil.bilateral_session import build_loop

    loop, drives = build_loop(loaded)
    for d in drives:
        d.open()
        d.enable()
    out = loop.run()
    assert np.array_equal(out.rec, rec, equal_nan=True)  # deterministic
    c = loaded.cfg.bilateral
    ref = EnvironmentRLS(c.rls_forgetting, (c.prior_stiffness_N_per_m, 0.0, c.prior_position_m))
    side = loaded.cfg.environment.side
    for x, v, f in rec[:, [COL["x_s"], COL["v_s"], COL["f_hat_s"]]]:
        if side * f > c.contact_threshold_N:
            ref.update(x, v, side * f)
    assert ref.samples == loop.rls.samples > 100
    assert ref.theta == loop.rls.theta
    assert loop.hist.head == len(rec) % loop.hist.n


# --------------------------------------------------------------------------------------------
# CLI, recording, bad configs
# --------------------------------------------------------------------------------------------


def cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_hil_run_bilateral_writes_recording(capsys, tmp_path):
    out = tmp_path / "rec"
    code, stdout, err = cli(capsys, "run", "bilateral2-none-constant", "--set", "duration_s=1.5",
                            "--out", str(out), "--quiet", "--no-plots")
    assert code == 0, err
    assert "bilateral2-none-constant: completed" in stdout
    lines = (out / "samples.csv").read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    assert len(lines) == 1501
    meta = json.loads((out / "run.json").read_text())
    assert meta["kind"] == "bilateral" and meta["outcome"] == "completed"
    for key in ("position_error_rms_m", "position_error_max_m", "force_error_rms_N",
                "force_error_max_N", "max_penetration_m", "force_tracking_rms_N",
                "force_tracking_rel_rms", "position_tracking_rms_m", "felt_stiffness_N_per_m",
                "free_motion_damping_Ns_per_m", "contact_force_error_rel", "outcome"):
        assert key in meta["metrics"]


def test_hil_run_bilateral_plot(capsys, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "rec"
    code, stdout, err = cli(capsys, "run", "bilateral1-no-delay", "--set", "duration_s=0.5",
                            "--out", str(out), "--quiet")
    assert code == 0, err
    assert (out / "bilateral.png").stat().st_size > 1000


def test_hil_check_bilateral(capsys):
    code, out, err = cli(capsys, "check", "bilateral5b-self-correcting-sine")
    assert code == 0, err
    assert "bilateral four_channel" in out and "smith_adaptive" in out


def write(tmp_path, text: str):
    p = tmp_path / "s.yaml"
    drive = scenario_dir().parent / "drives" / "direct-thesis-motor.yaml"
    p.write_text(text.replace("DRIVE", str(drive)))
    return p


def test_one_drive_missing_exits_2_naming_key(capsys, tmp_path):
    p = write(tmp_path, "drives: {master: DRIVE}\noperator: {kind: none}\n")
    code, _, err = cli(capsys, "run", str(p), "--out", str(tmp_path / "o"))
    assert code == 2 and "drives.slave" in err and "Traceback" not in err


def test_operator_on_single_axis_scenario_exits_2(capsys, tmp_path):
    p = write(tmp_path, "include: DRIVE\noperator: {kind: none}\n")
    code, _, err = cli(capsys, "run", str(p), "--out", str(tmp_path / "o"))
    assert code == 2 and "operator" in err and "drives" in err


def test_unknown_bilateral_key_is_suggested(capsys, tmp_path):
    p = write(tmp_path, "drives: {master: DRIVE, slave: DRIVE}\noperator: {kind: none}\n"
                        "bilateral: {compensaton: smith}\n")
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "bilateral.compensaton" in err and "compensation" in err
    assert "s.yaml:3" in err


def test_bad_choice_and_missing_drive_file(capsys, tmp_path):
    p = write(tmp_path, "drives: {master: DRIVE, slave: DRIVE}\noperator: {kind: none}\n"
                        "bilateral: {architecture: three_channel}\n")
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "bilateral.architecture" in err
    p = write(tmp_path, "drives: {master: DRIVE, slave: nowhere.yaml}\noperator: {kind: none}\n")
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "drives.slave" in err and "not found" in err


def test_bad_drive_file_key_names_the_drive_file(capsys, tmp_path):
    d = tmp_path / "d.yaml"
    d.write_text("plant: {mass_kgg: 1.0}\n")
    p = write(tmp_path, f"drives: {{master: DRIVE, slave: {d}}}\noperator: {{kind: none}}\n")
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "d.yaml:1" in err and "plant.mass_kgg" in err


def test_smith_with_known_environment_beats_uncompensated_on_position():
    """With the environment model right from the start the self-correcting Smith tracks the
    master almost as without delay; the uncompensated loop lags by far more."""
    _, known = run("bilateral5c-self-correcting-sine-known-environment", PROBE)
    _, none = run("bilateral2-none-constant", PROBE)
    assert known["position_error_rms_m"] * 3 < none["position_error_rms_m"]
    assert known["felt_stiffness_error"] < 0.1 < none["felt_stiffness_error"]


def test_link_checked_as_single_axis(capsys, tmp_path):
    p = write(tmp_path, "drives: {master: DRIVE, slave: DRIVE}\noperator: {kind: none}\n"
                        "link:\n  round_trip: {kind: sine, offset_s: 0.01, amplitude_s: 0.05}\n")
    code, _, err = cli(capsys, "check", str(p))
    assert code == 2 and "link.round_trip" in err and "s.yaml" in err


def test_a_drive_fault_stops_both_drives(tmp_path):
    from drivers.protocol.drive import DriveFault
    from hil.session import open_drive

    loaded = load_bilateral(scenario("bilateral1-no-delay"), ["duration_s=1.0"])
    dm, ds = open_drive(loaded.master), open_drive(loaded.slave)
    inner = ds._sample
    calls = {"n": 0}

    def failing():
        calls["n"] += 1
        if calls["n"] > 300:
            raise DriveFault("overcurrent", 0x2310)
        return inner()

    ds._sample = failing
    res = run_bilateral(loaded, tmp_path, drives=(dm, ds))
    # a drive failing while running stops the session safely, as a single-axis one
    assert res.outcome == "safety_stop" and "overcurrent" in res.stop_reason
    assert res.stop_reason.startswith("slave drive") and res.failed_drive == "slave"
    assert not dm.enabled and not ds.enabled and not dm.is_open and not ds.is_open
    assert len((tmp_path / "samples.csv").read_text().splitlines()) == 1 + 300
    assert json.loads((tmp_path / "run.json").read_text())["outcome"] == "safety_stop"


def test_forces_as_received_are_the_other_sides_delayed():
    """f_hat_m_rx is the master's f̂_m as the slave received it (T1 late), f_hat_s_rx the
    slave's f̂_s as the master received it (T2 late): under a constant round trip without
    jitter or loss, each is the other column shifted by a whole number of cycles, exactly."""
    res, _ = run("bilateral2-none-constant")
    rec = res.rec
    assert rec.shape[1] == len(COLUMNS)

    def best_shift(sent: str, received: str) -> tuple[int, float]:
        a, b = rec[:, COL[sent]], rec[:, COL[received]]
        errs = [(float(np.max(np.abs(b[1000 + s:] - a[1000:len(a) - s]))), s)
                for s in range(1, 400)]
        err, s = min(errs)
        return s, err

    s1, e1 = best_shift("f_hat_m", "f_hat_m_rx")
    s2, e2 = best_shift("f_hat_s", "f_hat_s_rx")
    assert e1 == 0.0 and e2 == 0.0
    assert s1 + s2 == pytest.approx(200, abs=2)  # the 0.2 s round trip at 1 kHz
