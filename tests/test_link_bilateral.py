"""The bilateral loop split over a real link: the master drive, the operator and the master's
half of the law at the master node; the slave drive and the slave's half at the robot node
(``hil robot BILATERAL.yaml``).

First that the split is the loop in one process cut along its packets: the two halves
(:class:`hil.bilateral._cycles.SplitStages`), stepped in lockstep through the same delay lines,
give the in-process recording bit for bit. Then two processes over loopback UDP: bilateral5b
ends as it does in one process; a master with other terms is refused in one line; a killed
master leaves the slave drive disabled after the robot's watchdog.

No timing asserts in the two-process tests (see tests/test_link_nodes.py).
"""
from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from hil import bilateral as bl
from hil.bilateral._cycles import SplitStages
from hil.bilateral_session import open_axes, run_bilateral
from hil.link import protocol as P
from hil.node.common import bilateral_terms, split_loop
from hil.node.join import FROM_ROBOT, JoinError, _read_missed, join_rows, wall_slots
from hil.scenarios import scenario_dir

sys.path.insert(0, str(Path(__file__).parent))
from test_link_nodes import TIMEOUT, WATCHDOG, finish, kill_master_then_watchdog, start_robot

HIL = str(Path(sys.executable).with_name("hil"))
ROOT = Path(__file__).resolve().parents[1]

#: the columns the master's half computes (the rest are the slave's, as received there)
MASTER_COLUMNS = ("t", "x_h", "f_h", "x_m", "v_m", "x_s_rx", "x_s_pred", "f_hat_m",
                  "f_hat_s_rx", "f_hat_s_pred", "u_m", "rtt_true", "rtt_est", "delay_used",
                  "ke_hat")


def test_packet_widths_are_the_loops():
    assert P.BILATERAL_FWD == bl.FWD_WIDTH and P.BILATERAL_BWD == bl.BWD_WIDTH
    assert P.BCOMMAND.size == 8 * (bl.FWD_WIDTH + 1) + 4
    assert P.BFEEDBACK.size == 8 * (bl.BWD_WIDTH + 2) + 4



def test_split_stages_refuse_a_packet_of_another_width():
    loaded = bl.load_bilateral(scenario_dir() / "bilateral5b-self-correcting-sine.yaml",
                               ["duration_s=3.0"])
    dm, ds = open_axes(loaded)
    master = SplitStages(split_loop(loaded, "master", dm), "master")
    slave = SplitStages(split_loop(loaded, "slave", ds), "slave")
    with pytest.raises(ValueError, match=f"forward packet of 3 values: {bl.FWD_WIDTH} expected"):
        slave.slave_cycle(0, 0.0, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=f"backward packet of 0 values: {bl.BWD_WIDTH} expected"):
        master.master_receive(0, 0.0, [])
    with pytest.raises(ValueError, match="side 'robot': master or slave"):
        SplitStages(split_loop(loaded, "slave", ds), "robot")

def _split_lockstep(loaded: bl.LoadedBilateral):
    """The two halves stepped in one process, in the in-process cycle's order, through the
    master loop's delay lines (seeded as the in-process loop's): the master's recording and
    the slave's (x_s, v_s, f_hat_s, u_s) per cycle."""
    dm, ds = open_axes(loaded)
    for d in (dm, ds):
        d.open()
        d.enable()
    lm = split_loop(loaded, "master", dm)
    ls = split_loop(loaded, "slave", ds)
    master, slave = SplitStages(lm, "master"), SplitStages(ls, "slave")
    fwd, bwd = lm.fwd, lm.bwd
    est = lm.estimator
    ts = loaded.cfg.sample_time_s
    n = loaded.cfg.cycles
    slave_rows = np.full((n, 5), np.nan)
    try:
        for k in range(n):
            t = k * ts
            fb_m, fb_s = dm.sample(), ds.sample()
            pkt = np.array(fwd.out) if fwd.py_receive(t) else None
            f_s = slave.slave_cycle(k, fb_s.position_m, pkt)
            v_s, fh_s, u_s, _ = slave.slave_values()
            slave_rows[k] = (fb_s.position_m, v_s, fh_s, u_s, fb_s.contact_force_N)
            bwd.py_push(k, t, lm.d2[k], slave.bwd)
            pkt = np.array(bwd.out) if bwd.py_receive(t) else None
            uf, yf = master.master_receive(k, fb_m.position_m, pkt)
            raw = np.nan
            if est is not None:
                lag = est.update(uf, yf)
                raw = lag * ts if np.isfinite(lag) else np.nan
            f_m, _ = master.master_control(raw, fb_s.contact_force_N)
            fwd.py_push(k, t, lm.d1[k], master.fwd)
            dm.command(f_m)
            ds.command(f_s)
    finally:
        for d in (dm, ds):
            d.disable()
            d.close()
    return lm.rec, slave_rows


@pytest.mark.parametrize("name", [
    "bilateral5b-self-correcting-sine",    # four-channel, the adaptive Smith, its safe start
    "bilateral9b-wave-sine",               # the wave variables
    "bilateral9d-tdpa-position-force",     # TDPA, position-force
    "bilateral8-force-self-correcting",    # remote force control
    "bilateral9h-smith-tdpa-sine",         # the Smith with the energy pool
    "bilateral3-cdob-constant",            # the CDOB
])
def test_split_stages_reproduce_the_loop_in_one_process(name):
    loaded = bl.load_bilateral(scenario_dir() / f"{name}.yaml", ["duration_s=3.0"])
    ref = run_bilateral(loaded)
    assert ref.outcome == "completed"
    rec, slave = _split_lockstep(loaded)
    col = bl.COL
    for c in MASTER_COLUMNS:
        np.testing.assert_array_equal(rec[:, col[c]], ref.rec[:, col[c]], err_msg=c)
    for i, c in enumerate(("x_s", "v_s", "f_hat_s", "u_s")):
        np.testing.assert_array_equal(slave[:, i], ref.rec[:, col[c]], err_msg=c)
    # on the master's rows the slave is as received (what the master has of it)
    np.testing.assert_array_equal(rec[:, col["x_s"]], ref.rec[:, col["x_s_rx"]])
    assert np.isnan(rec[:, col["u_s"]]).all() and np.isnan(rec[:, col["x_m_rx"]]).all()


@pytest.mark.parametrize("name", ["bilateral5b-self-correcting-sine",
                                  "bilateral8-force-self-correcting"])
def test_joined_split_recording_is_the_one_process_recording(name):
    """hil join's defining property: the master's recording with the slave's own values put
    in at their slave cycles is the one-process recording, and its metrics are the
    one-process run's (on truth), bit for bit."""
    loaded = bl.load_bilateral(scenario_dir() / f"{name}.yaml", ["duration_s=3.0"])
    ref = run_bilateral(loaded)
    rec, slave = _split_lockstep(loaded)
    robot = {c: slave[:, i] for i, c in enumerate(("x_s", "v_s", "f_hat_s", "u_s", "f_env"))}
    robot["slave_cycle"] = np.arange(len(rec), dtype=float)
    joined = join_rows(loaded, rec, robot)
    assert joined.matched == len(rec) and joined.unmatched == 0
    col = bl.COL
    for c in (*FROM_ROBOT, "penetration"):
        np.testing.assert_array_equal(joined.rec[:, col[c]], ref.rec[:, col[c]], err_msg=c)
    assert joined.metrics.keys() <= ref.summary["metrics"].keys()
    for key, v in joined.metrics.items():
        assert v == ref.summary["metrics"][key], key
    # the robot's rows from cycle 100 on (an arming that ended late): the first 100 empty
    late = {c: v[100:] for c, v in robot.items()}
    part = join_rows(loaded, rec, late)
    assert part.matched == len(rec) - 100
    assert np.isnan(part.rec[:100, col["x_s"]]).all()
    np.testing.assert_array_equal(part.rec[100:, col["x_s"]], ref.rec[100:, col["x_s"]])


def test_wall_slots_put_each_master_cycle_after_the_deadlines_it_missed():
    np.testing.assert_array_equal(wall_slots(6, None), np.arange(6))
    np.testing.assert_array_equal(wall_slots(6, np.array([[2, 1], [4, 3]])), [0, 1, 3, 4, 8, 9])


def test_join_leaves_missed_cycles_empty_and_refuses_cycles_out_of_order():
    loaded = bl.load_bilateral(scenario_dir() / "bilateral5b-self-correcting-sine.yaml",
                               ["duration_s=3.0"])
    rec = np.zeros((10, len(bl.COLUMNS)))
    robot = {c: np.zeros(4) for c in FROM_ROBOT}
    robot["slave_cycle"] = np.array([-1.0, 0.0, 2.0, 3.0])  # cycle 1 missed: left empty
    gap = join_rows(loaded, rec, robot)
    assert gap.matched == 3 and np.isnan(gap.rec[1, bl.COL["x_s"]])
    assert (gap.rec[[0, 2, 3], bl.COL["x_s"]] == 0.0).all()
    robot["slave_cycle"] = np.array([-1.0, 0.0, 2.0, 1.0])
    with pytest.raises(JoinError, match="do not increase"):
        join_rows(loaded, rec, robot)
    del robot["u_s"]
    with pytest.raises(JoinError, match="no column u_s"):
        join_rows(loaded, rec, robot)


def test_a_master_that_missed_no_deadline_has_an_empty_missed_file_read_without_a_warning(
        tmp_path):
    path = tmp_path / "missed_deadlines.csv"
    path.write_text("cycle,missed\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _read_missed(path).shape == (0, 2)
    path.write_text("cycle,missed\n3,2\n7,1\n")
    np.testing.assert_array_equal(_read_missed(path), [[3, 2], [7, 1]])
    assert _read_missed(tmp_path / "absent.csv") is None


def test_terms_digest_follows_the_controller_not_the_operator():
    path = scenario_dir() / "bilateral5b-self-correcting-sine.yaml"
    base = bilateral_terms(bl.load_bilateral(path))
    assert len(base) == P.TERMS_SIZE and base != P.NO_TERMS
    assert bilateral_terms(bl.load_bilateral(path, ["operator.hold.t_s=5.5"])) == base
    assert bilateral_terms(bl.load_bilateral(path, ["bilateral.kp=100.0"])) != base
    assert bilateral_terms(bl.load_bilateral(path, ["bilateral.compensation=smith"])) != base


# --------------------------------------------------------------------------------------------
# two processes over loopback UDP
# --------------------------------------------------------------------------------------------

SCENARIO = "bilateral5b-self-correcting-sine"


def master_drive_file(tmp_path: Path) -> Path:
    """The scenario's drive file with a master-side feedback watchdog a busy machine's stalls
    do not trip (the tests not about it)."""
    import yaml

    data = yaml.safe_load((ROOT / "configs" / "drives" / "direct-thesis-motor.yaml").read_text())
    data["safety"]["watchdog_cycles"] = int(WATCHDOG)
    p = tmp_path / "master-drive.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def master_cmd(tmp_path: Path, robot: str, out: Path, *extra: str) -> list[str]:
    return [HIL, "run", SCENARIO, "--realtime", "--set", "link.transport=udp", "--set",
            f"link.robot={robot}", "--set", f"drives.master={master_drive_file(tmp_path)}",
            "--set", "realtime.arming_timeout_s=20", "--set", "realtime.arming_cycles=10",
            "--out", str(out), "--no-plots", "--quiet", *extra]


def test_bilateral5b_over_udp_ends_as_in_one_process(tmp_path):
    loaded = bl.load_bilateral(scenario_dir() / f"{SCENARIO}.yaml")
    ref = run_bilateral(loaded)
    robot, addr = start_robot(tmp_path / "robot", scenario=SCENARIO)
    m = subprocess.run(master_cmd(tmp_path, addr, tmp_path / "master"), capture_output=True,
                       text=True, timeout=TIMEOUT)
    rc, out, err = finish(robot)
    assert m.returncode == 0, m.stdout + m.stderr
    assert rc == 0, out + err
    run = json.loads((tmp_path / "master" / "run.json").read_text())
    assert run["outcome"] == ref.outcome == "completed"
    assert run["metrics"]["cycles"] == loaded.cfg.cycles
    assert run["arming"]["passed"] and run["link"]["transport"]["forged"] == 0
    assert run["link"]["link_rtt_samples"] > 0
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    assert rj["outcome"] == "completed" and rj["slave_cycles"] > 0.9 * loaded.cfg.cycles
    # the round trip the master measured (on its cycle clock, which does not skip a missed
    # deadline) is the emulated one (0.2 + 0.05 sin t s) plus the link's: never below it by
    # more than the master's missed deadlines
    data = np.genfromtxt(tmp_path / "master" / "samples.csv", delimiter=",", names=True)
    rtt = data["rtt_true"][np.isfinite(data["rtt_true"])]
    missed = run["timing"]["missed_cycles"] * loaded.cfg.sample_time_s
    assert rtt.size > 0.8 * loaded.cfg.cycles and rtt.min() >= 0.15 - missed - 1e-9
    assert run["metrics"].get("controller_dissipated_J") is None  # no energy balance here
    # the slave's own recording: its true contact with the wall
    rows = np.genfromtxt(tmp_path / "robot" / "robot.csv", delimiter=",", names=True)
    assert np.nanmax(np.abs(rows["f_env"])) > 1.0
    assert np.isfinite(rows["u_s"]).sum() == rj["slave_cycles"]
    # hil join: the slave's own values at the master's cycles, the metrics on them
    j = subprocess.run([HIL, "join", str(tmp_path / "master"), str(tmp_path / "robot")],
                       capture_output=True, text=True, timeout=TIMEOUT)
    assert j.returncode == 0, j.stdout + j.stderr
    assert "on truth" in j.stdout and "position_error_rms_m" in j.stdout
    jr = json.loads((tmp_path / "master" / "joined" / "run.json").read_text())
    assert jr["joined"]["session"] == rj["session"] == run["link"]["session"]
    # every slave cycle the robot ran is either at a master cycle or past the master's last
    # (the master's world runs behind the robot's by the deadlines the master missed)
    jj = jr["joined"]
    assert jj["matched_cycles"] + jj["robot_cycles_unpaired"] == rj["slave_cycles"]
    assert jj["paired_on"] == "wall clock"
    assert jj["matched_cycles"] > 0.5 * loaded.cfg.cycles
    assert jj["master_missed_cycles"] == run["timing"]["missed_cycles"]
    assert jr["metrics_as_received"] == run["metrics"]
    assert jr["metrics"]["position_error_rms_m"] is not None
    joined = np.genfromtxt(tmp_path / "master" / "joined" / "samples.csv", delimiter=",",
                           names=True)
    # each master cycle at its place on the wall clock (after the deadlines it missed)
    missed = _read_missed(tmp_path / "master" / "missed_deadlines.csv")  # none on a quiet host
    assert missed[:, 1].sum() == run["timing"]["missed_cycles"]
    slot = wall_slots(loaded.cfg.cycles, missed)
    by_cycle = {int(c): i for i, c in enumerate(rows["slave_cycle"]) if c >= 0}
    pairs = [(j, by_cycle[s]) for j, s in enumerate(slot) if s in by_cycle]
    assert len(pairs) == jj["matched_cycles"]
    j, i = np.array(pairs).T
    for c in ("x_s", "f_env", "u_s"):
        np.testing.assert_allclose(joined[c][j], rows[c][i], rtol=1e-8, atol=1e-12, err_msg=c)
    assert np.isnan(np.delete(joined["x_s"], j)).all()
    again = subprocess.run([HIL, "join", str(tmp_path / "master"), str(tmp_path / "robot")],
                           capture_output=True, text=True, timeout=TIMEOUT)
    assert again.returncode == 2 and "holds a recording; add --force" in again.stderr
    # another session's robot directory, a one-process run, the master's own directory
    other = tmp_path / "other-robot"
    other.mkdir()
    (other / "robot.csv").write_text((tmp_path / "robot" / "robot.csv").read_text())
    (other / "robot.json").write_text(json.dumps({**rj, "session": "0123456789abcdef"}))
    one = tmp_path / "one"
    subprocess.run([HIL, "run", SCENARIO, "--out", str(one), "--no-plots", "--quiet",
                    "--set", "duration_s=3"], capture_output=True, timeout=TIMEOUT)
    for args, why in (((tmp_path / "master", other), "session 0123456789abcdef, the master's"),
                      ((one, tmp_path / "robot"), "not the master of a split bilateral run"),
                      ((tmp_path / "master", tmp_path / "robot", "--out",
                        tmp_path / "master", "--force"), "is one of the recordings joined")):
        bad = subprocess.run([HIL, "join", *map(str, args)], capture_output=True, text=True,
                             timeout=TIMEOUT)
        assert bad.returncode == 2 and why in bad.stderr, bad.stderr


@pytest.mark.parametrize("robot_scenario, sets, why", [
    (SCENARIO, ("bilateral.kp=100.0",), "refused: the controller's terms differ"),
    ("thesis2-smith-right-delay", (),
     "refused: architecture four_channel, this robot node serves position"),
], ids=["other-gains", "single-axis-robot"])
def test_a_master_the_robot_node_cannot_serve_is_refused_in_one_line(tmp_path, robot_scenario,
                                                                     sets, why):
    robot, addr = start_robot(tmp_path / "robot", "--wait", "60", scenario=robot_scenario)
    try:
        extra = [a for kv in (*sets, "link.handshake_timeout_s=30") for a in ("--set", kv)]
        m = subprocess.run(master_cmd(tmp_path, addr, tmp_path / "master", *extra),
                           capture_output=True, text=True, timeout=TIMEOUT)
    finally:
        robot.send_signal(2)
        finish(robot)
    assert m.returncode == 1, m.stdout + m.stderr
    assert why in m.stdout + m.stderr


def test_bilateral_master_killed_the_slave_is_disabled_after_the_watchdog(tmp_path):
    robot, addr = start_robot(tmp_path / "robot", "--watchdog-cycles", "200", scenario=SCENARIO)
    rj = kill_master_then_watchdog(
        robot, master_cmd(tmp_path, addr, tmp_path / "master", "--set", "duration_s=60"),
        tmp_path / "master", tmp_path / "robot", rows=600)
    assert rj["disabled_unix"] is not None
