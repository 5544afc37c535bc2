"""The lockstep fast path (LoopCore.run_block on the direct backend) against the per-cycle path:
the same recording byte for byte, the same stops, the same drive state afterwards."""
from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest

from hil.config import load_config
from hil.session import Session
from virtual_servo.direct import DirectDrive

SCENARIOS = Path(__file__).resolve().parents[1] / "configs" / "scenarios"


class PerCycleSession(Session):
    """A session that never takes the fast path."""

    def _block_cycles(self) -> bool:
        return False


def _files(d):
    return {name: (d / name).read_bytes() for name in ("samples.csv", "diagnostics.csv")}


def _run(cls, cfg, out):
    s = cls(cfg, out_dir=out)
    res = s.run()
    return s, res, _files(out)


CASES = [
    ("thesis4-cdob", ("duration_s=2.5",)),
    ("thesis7-self-correcting-sine", ("duration_s=2.5",)),
    ("thesis9b-contact-sine", ("duration_s=3",)),
    ("thesis7-self-correcting-sine",
     ("duration_s=2.5", "link.jitter_s=0.001", "link.loss_probability=0.02", "seed=3")),
    ("thesis9a-contact-constant",
     ("duration_s=3", "link.jitter_s=0.001", "link.loss_probability=0.05", "seed=4",
      "recording.flush_interval_s=0.037")),
    ("thesis1-no-compensation", ("duration_s=6",)),  # ends in a safety stop
]


@pytest.mark.parametrize("name,overrides", CASES)
def test_fast_path_records_what_the_per_cycle_path_records(tmp_path, name, overrides):
    cfg = load_config(SCENARIOS / f"{name}.yaml", list(overrides))
    fast, res_fast, files_fast = _run(Session, cfg, tmp_path / "fast")
    assert fast._block_cycles(), "the direct lockstep session should take the fast path"
    slow, res_slow, files_slow = _run(PerCycleSession, cfg, tmp_path / "slow")
    assert not slow._block_cycles()
    assert files_fast == files_slow
    assert (res_fast.outcome, res_fast.stop_reason) == (res_slow.outcome, res_slow.stop_reason)
    assert fast.core.k == slow.core.k
    assert fast.drive.cycles == slow.drive.cycles
    assert fast._loop.last_f == slow._loop.last_f
    assert fast.drive.plant.x == slow.drive.plant.x
    for key in ("tracking_rms_m", "max_abs_x_m"):
        assert res_fast.summary[key] == res_slow.summary[key]


def test_a_stop_in_the_fast_path_is_the_per_cycle_stop(tmp_path):
    cfg = load_config(SCENARIOS / "thesis1-no-compensation.yaml", ["duration_s=6"])
    _, res, _ = _run(Session, cfg, tmp_path / "fast")
    assert res.outcome == "safety_stop"
    assert res.stop_reason.startswith("soft_position_limit: x = ")


def test_a_changed_drive_takes_the_per_cycle_path():
    class Shifted(DirectDrive):
        def _sample(self):
            fb = super()._sample()
            fb.position_m += 1e-6
            return fb

    cfg = load_config(SCENARIOS / "thesis4-cdob.yaml", ["duration_s=0.2"])
    assert DirectDrive.from_config(cfg).block_cycles_supported
    d = Shifted.from_config(cfg)
    assert not d.block_cycles_supported
    s = Session(cfg, drive=d)
    assert not s._block_cycles()
    assert s.run().outcome == "completed"
    patched = DirectDrive.from_config(cfg)
    patched.sample = patched.sample
    assert not patched.block_cycles_supported


def _interrupt_after_first_flush(session):
    """A SIGINT arriving while the first block of rows is being recorded."""
    add = session.recorder.on_block

    def on_block(block):
        add(block)
        session._signal = signal.SIGINT

    session.recorder.on_block = on_block


def test_a_signal_between_blocks_stops_both_paths_alike(tmp_path):
    cfg = load_config(SCENARIOS / "thesis9b-contact-sine.yaml", ["duration_s=3"])
    ends = {}
    for cls in (Session, PerCycleSession):
        out = tmp_path / cls.__name__
        s = cls(cfg, out_dir=out)
        _interrupt_after_first_flush(s)
        res = s.run()
        assert res.outcome == "interrupted" and "SIGINT" in res.stop_reason
        assert 0 < s.core.k < cfg.cycles
        ends[cls] = (s.core.k, s.drive.cycles, s.drive.plant.x, s._loop.last_f, _files(out))
    assert ends[Session] == ends[PerCycleSession]


def _thesis_plant(**kw):
    from virtual_servo._plant import Plant

    args = dict(viscous=2.0, bias_force=1.5, ripple_force=0.3, ripple_period=0.02,
                force_limit=100.0, encoder_resolution=1e-6, substeps=4)
    args.update(kw)
    return Plant(1e-3, 0.5, **args)


def test_plant_step_many_is_step_per_force():
    # the compiled replay the breakdown bench times is step() force by force
    forces = 5.0 * np.sin(np.arange(3000) * 0.01) + np.where(np.arange(3000) % 97 == 0, 300, 0)
    forces[1234] = np.nan  # non-finite: 0 N, as step() takes it
    a, b = _thesis_plant(), _thesis_plant()
    for f in forces.tolist():
        a.step(f)
    b.step_many(np.ascontiguousarray(forces))
    assert (a.x, a.v, a.t, a.applied_force, a.bias_now) == (b.x, b.v, b.t, b.applied_force,
                                                             b.bias_now)


def test_plant_kept_sine_and_decay_follow_changed_attributes():
    # the plant keeps its last ripple sine and sub-step decay factor keyed on their arguments:
    # attributes changed from Python between periods are taken at once, as by a fresh plant
    a = _thesis_plant()
    for _ in range(200):
        a.step(3.0)
    a.ripple_phase, a.viscous, a.mass = 0.4, 3.0, 0.6
    a.x = a.x + 1e-4
    b = _thesis_plant(ripple_phase=0.4, viscous=3.0, x0=a.x, v0=a.v)
    b.mass = 0.6
    unchanged = _thesis_plant(x0=a.x, v0=a.v)  # the old attributes from the same state
    for _ in range(300):
        a.step(-2.0)
        b.step(-2.0)
        unchanged.step(-2.0)
    assert (a.x, a.v) == (b.x, b.v)
    assert unchanged.x != a.x  # the changed attributes did change the motion
