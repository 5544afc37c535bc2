"""The passivity methods of docs/bilateral.md, each on its defining property, at constant and
varying delays (direct backend):

* wave variables: the energy stored in the channel, computed from the wave variables (the
  energy of the waves sent less the energy of the waves delivered, each direction), never
  goes below zero, and equals the energy that entered at the master's port less what left at
  the slave's (the port powers F v summed);
* time-domain passivity: each side's observed energy after its passivity controller (the input
  energy the other side sent, as received, less this side's output energy) never goes below
  zero; the observers' energies are those of the forces applied; what is received is never
  more than what was sent.
"""
from __future__ import annotations

import numpy as np
import pytest

from hil.bilateral import COL, COMPENSATIONS, ENERGY_COLUMNS, load_bilateral
from hil.bilateral_session import build_loop
from hil.scenarios import scenario_dir

#: the delays (overrides of the scenario's link): constant short, the scenario's 0.2 s,
#: constant long, sinusoidal, sinusoidal with jitter and loss, the Wi-Fi trace
DELAYS = {
    "constant-0.05": ("link.round_trip.delay_s=0.05",),
    "constant-0.2": (),
    "constant-0.5": ("link.round_trip.delay_s=0.5", "link.max_delay_s=1.0"),
    "sine": ("link.round_trip={kind: sine, offset_s: 0.2, amplitude_s: 0.1, "
             "frequency_hz: 0.3}",),
    "sine-jitter-loss": ("link.round_trip={kind: sine, offset_s: 0.2, amplitude_s: 0.05, "
                         "frequency_hz: 0.16}", "link.jitter_s=0.003",
                         "link.loss_probability=0.2", "seed=4"),
}
#: the architectures: four-channel on the stiff coupling, position-force, a stiff wall
CASES = {
    "four_channel": ("bilateral2-none-constant", ()),
    "position_force": ("bilateral6b-position-force-none", ()),
    "stiff-wall": ("bilateral2-none-constant", ("environment.stiffness_N_per_m=20000",)),
}
TOL_J = 1e-9


def run_loop(case: str, delay: str, comp: str, *extra: str):
    name, sets = CASES[case]
    loaded = load_bilateral(scenario_dir() / f"{name}.yaml",
                            [f"bilateral.compensation={comp}", *sets, *DELAYS[delay], *extra])
    loop, drives = build_loop(loaded)
    for d in drives:
        d.open()
        d.enable()
    try:
        res = loop.run()
    finally:
        for d in drives:
            d.disable()
            d.close()
    return loaded, res, loop.energy[:res.rows]


def energy(e: np.ndarray, kind: str, name: str) -> np.ndarray:
    return e[:, ENERGY_COLUMNS[kind].index(name)]


def test_every_method_is_registered():
    assert {"wave", "tdpa", "smith_tdpa", "cdob_tv", "smith_echo"} <= set(COMPENSATIONS)


@pytest.mark.parametrize("case", ["four_channel", "position_force", "stiff-wall"])
@pytest.mark.parametrize("delay", list(DELAYS))
def test_wave_channel_energy_never_negative(case, delay):
    loaded, res, e = run_loop(case, delay, "wave")
    assert res.outcome == "completed", res.stop_reason
    ts = loaded.cfg.sample_time_s
    fwd = energy(e, "wave", "e_u_sent") - energy(e, "wave", "e_u_out")
    bwd = energy(e, "wave", "e_w_sent") - energy(e, "wave", "e_w_out")
    assert fwd.min() >= -TOL_J and bwd.min() >= -TOL_J
    # the channel's energy, from the ports: F_m v_m in at the master, F_s xd_sd out at the slave
    power = (energy(e, "wave", "f_port_m") * res.rec[:, COL["v_m"]]
             - energy(e, "wave", "f_port_s") * energy(e, "wave", "xd_sd"))
    stored = np.cumsum(power) * ts
    assert np.allclose(stored, fwd + bwd, rtol=1e-6, atol=1e-9)
    # the operator's push went through the channel (not a run without energy)
    assert energy(e, "wave", "e_u_sent")[-1] > 1e-3


def check_observers(e: np.ndarray, kind: str, rec: np.ndarray, ts: float) -> None:
    """Each port's input and output energy are those of the force applied at its axis."""
    for side, v in (("m", "v_m"), ("s", "v_s")):
        p = energy(e, kind, f"f_port_{side}") * rec[:, COL[v]] * ts
        assert np.allclose(energy(e, kind, f"e_out_{side}"), np.cumsum(np.where(p > 0, p, 0.0)),
                           rtol=1e-9, atol=1e-12)
        assert np.allclose(energy(e, kind, f"e_in_{side}"), np.cumsum(np.where(p < 0, -p, 0.0)),
                           rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("case", ["four_channel", "position_force", "stiff-wall"])
@pytest.mark.parametrize("delay", list(DELAYS))
def test_smith_tdpa_network_energy_never_negative(case, delay):
    """smith_tdpa's reservoir: each pool never below zero, the credit received never more than
    the credit sent, and the network's energy (both ports' input less their output) is the
    pools plus the credit in flight, never below zero."""
    loaded, res, e = run_loop(case, delay, "smith_tdpa")
    assert res.outcome == "completed", res.stop_reason
    check_observers(e, "pool", res.rec, loaded.cfg.sample_time_s)

    def col(name):
        return energy(e, "pool", name)

    assert col("pool_m").min() >= -TOL_J and col("pool_s").min() >= -TOL_J
    assert np.all(col("got_s") <= col("sent_m") + TOL_J)
    assert np.all(col("got_m") <= col("sent_s") + TOL_J)
    net = col("e_in_m") + col("e_in_s") - col("e_out_m") - col("e_out_s")
    held = col("pool_m") + col("pool_s") + (col("sent_m") - col("got_s")) + (
        col("sent_s") - col("got_m"))
    assert np.allclose(net, held, rtol=1e-9, atol=1e-9)
    assert net.min() >= -TOL_J
    assert col("e_out_s")[-1] > 1e-4


@pytest.mark.parametrize("comp", ["tdpa", "safe_start"])
@pytest.mark.parametrize("case", ["four_channel", "position_force", "stiff-wall"])
@pytest.mark.parametrize("delay", list(DELAYS))
def test_tdpa_observed_energy_never_negative(comp, case, delay):
    """The time-delay power network (tdpa; the safe start's passive mode): the observed
    energy after each side's controller never below zero (the safe start: while it is on)."""
    if comp == "safe_start":
        # the Smith after the safe start is as stable as its delay estimate is right (under
        # the fast sine the correlation estimate lags): the property holds while the
        # controller is on, over the rows recorded
        loaded, res, e = run_loop(case, delay, "smith_adaptive", "bilateral.safe_start=true")
    else:
        loaded, res, e = run_loop(case, delay, comp)
        assert res.outcome == "completed", res.stop_reason
    ts = loaded.cfg.sample_time_s
    for side, peer, v in (("m", "s", "v_m"), ("s", "m", "v_s")):
        e_out = energy(e, "tdpa", f"e_out_{side}")
        e_in = energy(e, "tdpa", f"e_in_{side}")
        received = energy(e, "tdpa", f"e_peer_{side}")
        # the observer sums the power of the force applied at the axis
        p = energy(e, "tdpa", f"f_port_{side}") * res.rec[:, COL[v]] * ts
        assert np.allclose(e_in, np.cumsum(np.where(p < 0, -p, 0.0)), rtol=1e-9, atol=1e-12)
        if comp == "safe_start":
            # the observer restarts from a zero balance when the controller comes on: its
            # output energy is lowered then, and only then
            step = np.diff(e_out) - np.where(p > 0, p, 0.0)[1:]
            assert step.max() <= 1e-12 and np.mean(np.abs(step) > 1e-12) < 0.01
        else:
            assert np.allclose(e_out, np.cumsum(np.where(p > 0, p, 0.0)), rtol=1e-9,
                               atol=1e-12)
        # what arrives of the other side's input energy is never more than it has sent
        sent = energy(e, "tdpa", f"e_in_{peer}")
        assert np.all(received <= sent + TOL_J)
        assert np.all(np.diff(received) >= -TOL_J)
        # the observed energy after the controller (the safe start: while it is on)
        on = energy(e, "tdpa", f"pc_on_{side}") > 0.5
        assert (received - e_out)[on].min() >= -TOL_J
    # the ports exchanged energy in these runs (the property is not vacuous)
    assert energy(e, "tdpa", "e_out_s")[-1] > 1e-4


def test_tdpa_controller_acts_where_the_delayed_loop_would_oscillate():
    """Four-channel at the stiff coupling under 0.2 s: uncompensated it oscillates into the
    wall; the passivity controller takes energy out, and the peak contact force is a fraction
    of the uncompensated loop's."""
    _, res, e = run_loop("four_channel", "constant-0.2", "tdpa")
    _, none, _ = run_loop("four_channel", "constant-0.2", "none")
    assert energy(e, "tdpa", "e_pc_s")[-1] + energy(e, "tdpa", "e_pc_m")[-1] > 1e-3
    peak = np.nanmax(np.abs(res.rec[:, COL["f_env"]]))
    assert peak < 0.5 * np.nanmax(np.abs(none.rec[:, COL["f_env"]]))


@pytest.mark.parametrize("comp", ["tdpa", "smith_tdpa"])
def test_no_persistent_drift_after_the_release(comp):
    """The passivity controllers act on the force, not on the position reference: once the
    operator has released and holds still, master and slave come back together (four-channel,
    0.2 s, the run extended to 14 s)."""
    _, res, _ = run_loop("four_channel", "constant-0.2", comp, "duration_s=14")
    assert res.outcome == "completed"
    gap = np.abs(res.rec[-1000:, COL["x_s"]] - res.rec[-1000:, COL["x_m"]])
    assert gap.max() < 1e-4  # [m]
