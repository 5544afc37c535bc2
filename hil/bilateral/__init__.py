"""Bilateral teleoperation and remote force control under delay: configuration, loop, metrics.

Two axes (master ``m`` with the operator, slave ``s`` with the environment), each a drive with
its own DOB and RFOB (``estimator_cy`` ``RobotSide``), the emulated link both ways
(``hil._cycle.DelayLine``), the controllers of ``docs/bilateral.md`` and the self-correcting
Smith predictor fed by the existing delay estimator and ``DelayShaper``. The loop talks to its
axes through the :class:`drivers.protocol.drive.Drive` API only (``sample``/``command``), so
the drives may be of any backend; the wiring lives in :mod:`hil.bilateral_session`.

Signs: ``f̂ = -RobotSide.f_ext_est`` is the force an axis exerts on what touches it, + along
+x. Units are SI throughout. The cycles run compiled (:mod:`hil.bilateral._cycles`, a few us per
cycle); the operator, the RLS and the history classes here are its state and its reference.
"""
from __future__ import annotations

import bisect
import ipaddress
import itertools
import math
import os
import socket
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np

from estimator_cy import RobotSide
from hil._cycle import DelayLine
from hil.bilateral._cycles import run_cycles
from hil.config import (
    ConfigError,
    ContactConfig,
    EstimatorConfig,
    LinkConfig,
    RealtimeConfig,
    RecordingConfig,
    RunConfig,
    _apply_override,
    _as_sourcemap,
    _deep_merge,
    _origin_for,
    _read_with_includes,
    build,
    check_contact,
    num,
    parse_override,
    validate,
)
from hil.link import one_way_delays
from hil.trajectory import contact_profile
from hil.yamlsource import Origin, SourceMap

ARCHITECTURES = ("four_channel", "position_force", "force")
#: every compensation (docs/bilateral.md "Compensations"): the thesis's, the field's
#: (wave variables, time-domain passivity, the time-varying CDOB, the echo-fed Smith) and the
#: self-correcting Smith inside a passivity layer
COMPENSATIONS = ("none", "cdob", "smith", "smith_adaptive", "cdob_tv", "smith_echo", "wave",
                 "tdpa", "smith_tdpa")
#: the compensations that are a passivity method or run inside one (four_channel and
#: position_force only)
PASSIVE_COMPENSATIONS = ("wave", "tdpa", "smith_tdpa")
#: the compensations fed a delay estimate every cycle
ADAPTIVE_COMPENSATIONS = ("smith_adaptive", "smith_echo", "smith_tdpa")
#: the keys that make a scenario bilateral
BILATERAL_KEYS = ("drives", "operator", "bilateral")

#: samples.csv header of a bilateral run (documented in docs/bilateral.md)
COLUMNS = ("t", "x_h", "f_h", "x_m", "v_m", "x_s", "v_s", "x_m_rx", "x_s_rx", "x_s_pred",
           "f_hat_m", "f_hat_s", "f_hat_s_rx", "f_hat_s_pred", "f_env", "u_m", "u_s",
           "rtt_true", "rtt_est", "delay_used", "ke_hat", "penetration", "f_hat_m_rx")
COL = {name: i for i, name in enumerate(COLUMNS)}

# forward packet: x_m, v_m, f̂_m, u_s (force control), send time, wave u, energy (wave: sent
# so far; TDPA: the master port's input energy; smith_tdpa: the credit sent so far), delay
# valid, RLS reset count, passive, the delay in use
FWD_WIDTH = 11
# backward packet: x_s, v_s, f̂_s, echoed signal, echoed send time, Ke, Be, x_e, wave w,
# energy (as forward), the slave's send time
BWD_WIDTH = 11
#: columns of BilateralLoop.energy (wave: the channel's energies; tdpa and the safe start:
#: the ports'; smith_tdpa: the ports' and their pools), [J], [N], [m/s]
ENERGY_COLUMNS = {
    "wave": ("e_u_sent", "e_u_out", "e_w_sent", "e_w_out", "f_port_m", "f_port_s", "xd_sd"),
    "tdpa": ("e_in_m", "e_out_m", "e_in_s", "e_out_s", "e_peer_m", "e_peer_s", "f_port_m",
             "f_port_s", "e_pc_m", "e_pc_s", "pc_on_m", "pc_on_s"),
    "pool": ("e_in_m", "e_out_m", "e_in_s", "e_out_s", "pool_m", "pool_s", "f_port_m",
             "f_port_s", "sent_m", "sent_s", "got_m", "got_s", "passive"),
}
ENERGY_WIDTH = 13
#: the seed stream of the slave's force-sensor noise (numpy SeedSequence [seed, this])
FORCE_NOISE_STREAM = 0x5E45


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DrivesConfig:
    """The two drive files (drive, plant, robot and safety sections, as a single-axis one)."""

    master: str = ""
    slave: str = ""


@dataclass(frozen=True)
class OperatorPoint:
    """One point of the operator's intention: reach ``x_m`` at ``t_s``."""

    t_s: float = num(0.0, 0.0, unit="s")
    x_m: float = num(0.0, unit="m")


@dataclass(frozen=True)
class ProbeConfig:
    """A probing motion added to the operator's intention during the hold (from ``push.t_s``
    to ``hold.t_s``, whole periods only): ``x_h += A sin(2 pi f (t - t_push))``; the felt
    contact stiffness is fitted on it (docs/bilateral.md "Metrics"). ``amplitude_m`` 0: off."""

    amplitude_m: float = num(0.0, 0.0, 0.01, unit="m", doc="A, 0 = no probe")
    frequency_hz: float = num(1.0, 0.0, 50.0, lo_open=True, unit="Hz", doc="f")


@dataclass(frozen=True)
class OperatorConfig:
    """Scripted intention behind a hand impedance, or ``none`` (a person on a real device)."""

    kind: Literal["scripted", "none"] = "scripted"
    approach: Optional[OperatorPoint] = None  # noqa: UP045 (the loader reads typing.Union)
    contact: Optional[OperatorPoint] = None  # noqa: UP045 (the loader reads typing.Union)
    push: Optional[OperatorPoint] = None  # noqa: UP045 (the loader reads typing.Union)
    hold: Optional[OperatorPoint] = None  # noqa: UP045 (the loader reads typing.Union)
    release: Optional[OperatorPoint] = None  # noqa: UP045 (the loader reads typing.Union)
    # a human arm's endpoint stiffness is at most a few kN/m: 1e5 leaves two decades
    hand_stiffness_N_per_m: float = num(300.0, 0.0, 1e5, unit="N/m", doc="Kh")
    hand_damping_Ns_per_m: float = num(10.0, 0.0, 1e4, unit="N s/m", doc="Bh")
    probe: ProbeConfig = field(default_factory=ProbeConfig)


@dataclass(frozen=True)
class ForceStep:
    """One step of a stepped force reference: from ``t_s`` on the reference is ``f_N``."""

    t_s: float = num(0.0, 0.0, unit="s")
    f_N: float = num(0.0, unit="N")


@dataclass(frozen=True)
class ForceReferenceConfig:
    """Remote force control's reference (+ toward the wall), per cycle
    (:func:`force_reference_array`): ``ramp``, 0 then a linear ramp from ``ramp_start_s`` over
    ``ramp_s`` to ``f_ref_N``; ``sine``, that ramp, then ``amplitude_N`` sin(2 pi
    ``frequency_hz`` (t - ramp end) + ``phase_rad``) added; ``steps``, 0 before the first step,
    then each step's ``f_N`` from its ``t_s`` on."""

    kind: Literal["ramp", "sine", "steps"] = "ramp"
    f_ref_N: float = num(5.0, unit="N")
    ramp_start_s: float = num(0.5, 0.0, unit="s")
    ramp_s: float = num(0.5, 0.0, unit="s")
    amplitude_N: float = num(0.0, 0.0, unit="N", doc="sine: amplitude about f_ref_N")
    frequency_hz: float = num(0.5, 0.0, unit="Hz", doc="sine")
    phase_rad: float = num(0.0, unit="rad", doc="sine: phase at the ramp's end")
    steps: tuple = field(default=(), metadata={"item": ForceStep, "doc": "steps: (t_s, f_N)"})


@dataclass(frozen=True)
class SlaveSensingConfig:
    """What the slave measures, impaired on purpose (benchmark scenarios)."""

    force_noise_N: float = num(0.0, 0.0, unit="N",
                               doc="std of a seeded white noise on the slave's measured force "
                                   "(the RFOB output f̂_s: control, packets, RLS)")
    bias_model_error: float = num(0.0, -1.0, 10.0,
                                  doc="the slave RFOB's identified bias and ripple are the "
                                      "plant's true ones times (1 + this); 0: the drive "
                                      "file's robot.rfob as it is")


@dataclass(frozen=True)
class BilateralControllerConfig:
    """Architecture, compensation and gains (docs/bilateral.md)."""

    architecture: Literal["four_channel", "position_force", "force"] = "four_channel"
    compensation: Literal["none", "cdob", "smith", "smith_adaptive", "cdob_tv", "smith_echo",
                          "wave", "tdpa", "smith_tdpa"] = "none"
    delay_source: Literal["correlation", "echo", "fused"] = "correlation"
    fused_max_age_s: float = num(0.05, 0.0, unit="s",
                                 doc="fused: the echo while the last feedback is this fresh")
    smith_delay_s: float = num(0.0, 0.0, 10.0, unit="s", doc="fixed Smith / adaptive start")
    mass_kg: float = num(0.5, 0.0, lo_open=True, unit="kg", doc="nominal mass Mn")
    kp: float = num(900.0, 0.0, unit="1/s^2")
    kv: float = num(60.0, 0.0, unit="1/s")
    kf: float = num(1.0, 0.0, 1e3, doc="force gain (dimensionless)")
    master_damping_1_s: float = num(0.0, 0.0, unit="1/s", doc="position_force: local damping")
    force_damping_1_s: float = num(40.0, 0.0, unit="1/s", doc="force control: Kd")
    cdob_cutoff_rad_s: float = num(100.0, 0.0, lo_open=True, unit="rad/s")
    history_s: float = num(1.0, 0.0, 100.0, lo_open=True, unit="s", doc="Smith model history")
    contact_threshold_N: float = num(0.5, 0.0, unit="N", doc="RLS and penetration: in contact")
    rls_forgetting: float = num(0.999, 0.9, 1.0, doc="RLS forgetting factor lambda")
    model_correction_rad_s: float = num(5.0, 0.0, unit="rad/s",
                                        doc="Smith on slave_model mass: pull the slave model "
                                            "toward the slave as received a round trip "
                                            "later, 0 = off")
    prior_stiffness_N_per_m: float = num(0.0, 0.0, unit="N/m",
                                         doc="environment model before the RLS has one, 0 = none")
    prior_position_m: float = num(0.0, unit="m", doc="the prior's surface position")
    # the Smith predictor's slave model: the nominal slave with its DOB/RFOB against the
    # identified environment (contact), or the free nominal mass (mass; docs/bilateral.md)
    slave_model: Literal["contact", "mass"] = "contact"
    force_reference: ForceReferenceConfig = field(default_factory=ForceReferenceConfig)
    # the field's methods and the safe start (docs/bilateral.md, a section each)
    cdob_tv_cutoff_rad_s: float = num(0.3, 0.0, lo_open=True, unit="rad/s",
                                      doc="cdob_tv: corner of the double high-pass on the "
                                          "CDOB's correction")
    wave_impedance_Ns_per_m: float = num(0.0, 0.0, unit="N s/m",
                                         doc="wave: b; 0 = the slave's PD damping Mn Kv "
                                             "(impedance matching)")
    wave_drift_correction_rad_s: float = num(1.0, 0.0, unit="rad/s",
                                             doc="wave: the slave's desired position pulled "
                                                 "toward the master's as received")
    wave_rate_cutoff_rad_s: float = num(20.0, 0.0, lo_open=True, unit="rad/s",
                                        doc="wave: low-pass on the delay rate from the stamps")
    # the safe start (docs/bilateral.md): true, false, or auto (see safe_start_on)
    safe_start: Literal["auto", True, False] = "auto"
    rls_reset_delay_change: float = num(0.2, 0.0, lo_open=True,
                                        doc="safe start: the delay in use this fraction away "
                                            "from the estimate is a wrong-delay transient "
                                            "(RLS gated, reset when it ends)")
    fallback_confidence: float = num(0.5, 0.0, 1.0,
                                     doc="safe start: below this evidence for the delay "
                                         "estimate the passive mode returns")


def safe_start_on(c: BilateralControllerConfig) -> bool:
    """Whether the run has the safe start (docs/bilateral.md): ``smith_tdpa`` always;
    otherwise ``true`` or ``false`` as written, and ``auto`` (the default) on for
    ``smith_adaptive`` in the ``four_channel`` and ``position_force`` architectures, off
    everywhere else (remote force control ``force``: the passive mode is a TDPA port, which has
    no meaning there; ``smith_echo``: the echo from the start; the rest: no start guess)."""
    if c.compensation == "smith_tdpa":
        return True
    if c.safe_start == "auto":
        return c.compensation == "smith_adaptive" and c.architecture != "force"
    return c.safe_start is True


@dataclass(frozen=True)
class BilateralConfig:
    """A bilateral (two-axis) scenario."""

    name: str = "unnamed"
    description: str = ""
    duration_s: float = num(10.0, 0.0, 3600.0, lo_open=True, unit="s")
    sample_time_s: float = num(0.001, 1e-5, 0.1, unit="s")
    seed: int = num(0, 0, 2**31 - 1)
    #: lockstep: as fast as possible; realtime: one cycle per sample_time_s on the wall clock
    clock: Literal["lockstep", "realtime"] = "lockstep"
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    bilateral: BilateralControllerConfig = field(default_factory=BilateralControllerConfig)
    environment: ContactConfig = field(default_factory=ContactConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    #: wall-clock settings (``clock: realtime``), as a single-axis run's
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    slave_sensing: SlaveSensingConfig = field(default_factory=SlaveSensingConfig)

    @property
    def cycles(self) -> int:
        return int(round(self.duration_s / self.sample_time_s))


@dataclass(frozen=True)
class LoadedBilateral:
    """The scenario and the single-axis run configurations of its two axes."""

    cfg: BilateralConfig
    master: RunConfig
    slave: RunConfig
    source: str = ""

    @property
    def name(self) -> str:
        return self.cfg.name


def is_bilateral(data: Any) -> bool:
    """True when a scenario mapping has a bilateral key (drives, operator, bilateral)."""
    return isinstance(data, dict) and any(k in data for k in BILATERAL_KEYS)


def scenario_is_bilateral(path: str | os.PathLike) -> bool:
    """Whether the scenario file (after includes) is a bilateral one; False if unreadable."""
    try:
        return is_bilateral(_read_with_includes(Path(path)))
    except ConfigError:
        return False


def load_bilateral(path: str | os.PathLike, overrides: list[str] | tuple[str, ...] = ()
                   ) -> LoadedBilateral:
    """Load a bilateral scenario and both drive files; :class:`ConfigError` names file, line, key."""
    path = Path(path)
    return load_bilateral_data(_read_with_includes(path), path.parent, overrides, str(path))


def bilateral_data(path: str | os.PathLike) -> dict:
    """A bilateral scenario file (includes read, ``file:`` paths and the drive files made
    absolute) as a plain mapping that :func:`load_bilateral_data` takes again (a sweep's
    base: every point resolves from it without reading the scenario file)."""
    path = Path(path)
    data = _read_with_includes(path)
    drives = data.get("drives")
    if isinstance(drives, dict):
        for role in ("master", "slave"):
            raw = drives.get(role)
            if isinstance(raw, str) and raw and not os.path.isabs(raw):
                drives[role] = str((path.parent / raw).resolve())
    return _plain(data)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def load_bilateral_data(data: dict, folder: str | os.PathLike,
                        overrides: list[str] | tuple[str, ...] = (), source: str = ""
                        ) -> LoadedBilateral:
    """:func:`load_bilateral` of a mapping (relative drive files relative to ``folder``)."""
    path = Path(source or "<dict>")
    base = Path(folder)
    if not isinstance(data, SourceMap):
        data = _as_sourcemap(data, Origin(source or "<dict>"))
    for text in overrides:
        parts, value = parse_override(text)
        _apply_override(data, parts, value)
    if "drives" not in data:
        key = "operator" if "operator" in data else "drives"
        msg = ("only a bilateral scenario has an operator; it names two drive files in "
               "drives: {master: FILE, slave: FILE}" if key == "operator" else
               "missing: a bilateral scenario names drives: {master: FILE, slave: FILE}")
        raise ConfigError(msg, key, _origin_for(data, key))
    cfg: BilateralConfig = build(BilateralConfig, data)
    for role in ("master", "slave"):
        if not getattr(cfg.drives, role):
            raise ConfigError(f"missing: the {role} drive file (drives: {{master: FILE, "
                              f"slave: FILE}})", f"drives.{role}", _origin_for(data, "drives"))
    if cfg.operator.kind == "scripted" and not _operator_points(cfg.operator):
        raise ConfigError("a scripted operator needs at least one of approach, contact, push, "
                          "hold, release", "operator", _origin_for(data, "operator"))
    times = [p[0] for p in _operator_points(cfg.operator)]
    if any(b < a for a, b in itertools.pairwise(times)):
        raise ConfigError("the phases' t_s must not decrease (approach, contact, push, hold, "
                          "release)", "operator", _origin_for(data, "operator"))
    if cfg.operator.probe.amplitude_m > 0:
        op = cfg.operator
        if op.kind != "scripted" or op.push is None or op.hold is None:
            raise ConfigError("a probe runs in the hold: it needs a scripted operator with "
                              "push and hold", "operator.probe", _origin_for(data, "operator"))
        if probe_periods(op) < 2:
            raise ConfigError(f"the hold ({op.push.t_s:g} to {op.hold.t_s:g} s) holds fewer "
                              f"than 2 periods at {op.probe.frequency_hz:g} Hz",
                              "operator.probe.frequency_hz", _origin_for(data, "operator"))
    _check_knobs(cfg, data)
    _check_bilateral(cfg, data)
    # the link and the estimator are checked as a single-axis run's (on the master's axis,
    # whose Smith history is the scenario's bilateral.history_s)
    shared = {k: data[k] for k in ("link", "estimator") if k in data}
    shared["controller"] = {"history_s": cfg.bilateral.history_s}
    axes = [_axis_config(cfg, role, base, _origin_for(data, f"drives.{role}"),
                         shared if role == "master" else {})
            for role in ("master", "slave")]
    _check_pair(axes[0], axes[1], _origin_for(data, "drives.slave"))
    _check_can_bus(axes[0], axes[1], _origin_for(data, "drives.slave"))
    comp = cfg.bilateral.compensation
    if comp in PASSIVE_COMPENSATIONS and cfg.bilateral.architecture == "force":
        raise ConfigError(f"{comp} is for the four_channel and position_force architectures, "
                          f"not remote force control", "bilateral.compensation",
                          _origin_for(data, "bilateral"))
    if cfg.bilateral.safe_start is True and cfg.bilateral.architecture == "force":
        raise ConfigError("the safe start's passive mode is for the four_channel and "
                          "position_force architectures, not remote force control",
                          "bilateral.safe_start", _origin_for(data, "bilateral.safe_start"))
    if comp in ADAPTIVE_COMPENSATIONS and cfg.bilateral.delay_source == \
            "correlation" and comp != "smith_echo" and cfg.estimator.window_s > cfg.duration_s:
        raise ConfigError("longer than the run", "estimator.window_s",
                          _origin_for(data, "estimator"))
    return LoadedBilateral(cfg, axes[0], axes[1], str(path))


def _check_knobs(cfg: BilateralConfig, data: SourceMap) -> None:
    """The environment's profile and the force reference: times not decreasing, sines
    below the Nyquist frequency; the error names the key and its line."""
    def fail(key: str, msg: str) -> None:
        raise ConfigError(msg, key, _origin_for(data, key))

    ts = cfg.sample_time_s
    check_contact(cfg.environment, "environment", ts, fail)
    fr = cfg.bilateral.force_reference
    key = "bilateral.force_reference"
    if fr.kind == "steps" and not fr.steps:
        fail(f"{key}.steps", "a steps reference needs at least one step {t_s, f_N}")
    for i in range(1, len(fr.steps)):
        if fr.steps[i].t_s < fr.steps[i - 1].t_s:
            fail(f"{key}.steps[{i}].t_s", f"must not be earlier than the step before it "
                                          f"({fr.steps[i - 1].t_s:g} s)")
    if fr.kind == "sine" and fr.amplitude_N > 0 and fr.frequency_hz >= 0.5 / ts:
        fail(f"{key}.frequency_hz", f"{fr.frequency_hz:g} Hz is at or above the Nyquist "
                                    f"frequency 1/(2 Ts) = {0.5 / ts:g} Hz")


def _check_bilateral(cfg: BilateralConfig, data: SourceMap) -> None:
    """What the ranges of single keys cannot say: the cut-off below the Nyquist rate, the
    estimator's lag range within the Smith history (both named by their own keys)."""
    b, ts = cfg.bilateral, cfg.sample_time_s
    nyquist = math.pi / ts
    if b.cdob_cutoff_rad_s >= nyquist:
        raise ConfigError(f"cutoff {b.cdob_cutoff_rad_s:g} rad/s is at or above the Nyquist "
                          f"rate pi/Ts = {nyquist:.1f} rad/s", "bilateral.cdob_cutoff_rad_s",
                          _origin_for(data, "bilateral.cdob_cutoff_rad_s"))
    if cfg.estimator.max_lag_s > b.history_s:
        raise ConfigError(f"exceeds bilateral.history_s ({b.history_s:g} s), the Smith "
                          f"model history the estimate is read from", "estimator.max_lag_s",
                          _origin_for(data, "estimator.max_lag_s"))


#: the environment's keys a slave drive file's plant.contact takes from the scenario
ENVIRONMENT_KEYS = ("enabled", "position_m", "stiffness_N_per_m", "damping_Ns_per_m", "side",
                    "motion_amplitude_m", "motion_frequency_hz", "motion_phase_rad",
                    "stiffness_after_N_per_m", "stiffness_change_s", "stiffness_ramp_s")


def _axis_config(cfg: BilateralConfig, role: str, base: Path, origin: Origin | None,
                 shared: dict) -> RunConfig:
    """The single-axis RunConfig of one drive file at the scenario's period (the slave gets the
    environment as its contact object); its errors name the drive file."""
    raw = getattr(cfg.drives, role)
    p = Path(raw) if os.path.isabs(raw) else base / raw
    if not p.is_file():
        raise ConfigError(f"drive file not found: {p}", f"drives.{role}", origin)
    data = _read_with_includes(p)
    bad = [k for k in data if k not in ("drive", "plant", "robot", "safety", "description",
                                        "name")]
    if bad:
        raise ConfigError(f"a drive file of a bilateral scenario holds drive, plant, robot and "
                          f"safety only, not {bad[0]!r}", bad[0], _origin_for(data, bad[0]))
    own = SourceMap(origin=Origin(str(p), 1))
    for key, value in (("name", f"{cfg.name}-{role}"), ("duration_s", cfg.duration_s),
                       ("sample_time_s", cfg.sample_time_s), ("seed", cfg.seed + (role == "slave"))):
        own[key] = value
        own.origins[key] = own.origin
    for key, value in shared.items():  # the scenario's own sections, with their origins
        own[key] = value
        own.origins[key] = getattr(value, "origin", None) or own.origin
    merged = _deep_merge(data, own)
    if role == "slave":
        env = SourceMap(origin=own.origin)
        # a SourceMap, so that it merges over a contact the drive file holds (a servo's wall)
        contact = {f: getattr(cfg.environment, f) for f in ENVIRONMENT_KEYS}
        contact["path"] = [{"t_s": p.t_s, "position_m": p.position_m}
                           for p in cfg.environment.path]
        env["contact"] = SourceMap(contact, origin=own.origin)
        plant = SourceMap(origin=own.origin)
        plant["plant"] = env
        merged = _deep_merge(merged, plant)
    axis: RunConfig = build(RunConfig, merged)
    if axis.link.transport != "emulated":
        # a split loop (hil.node.bilateral_master): the scenario's clock is the wall clock's
        if cfg.clock != "realtime":
            raise ConfigError(f"link.transport {axis.link.transport} runs on the wall clock: "
                              f"set clock: realtime (or hil run --realtime)", "clock", origin)
        axis = replace(axis, clock="realtime")
    validate(axis, lambda key: _origin_for(merged, key))
    if axis.drive.kind not in ("direct", "serial", "canopen"):
        raise ConfigError(f"the {role} drive is {axis.drive.kind!r}: bilateral sessions run on "
                          f"the direct, serial and canopen backends", f"drives.{role}", origin)
    return axis


def _check_pair(master: RunConfig, slave: RunConfig, origin: Origin | None) -> None:
    """Both drives of one kind, on two distinct links (a serial port, a CAN node); the error
    names ``drives.slave``."""
    dm, ds = master.drive, slave.drive
    if dm.kind != ds.kind:
        raise ConfigError(f"the master drive is {dm.kind!r}, the slave {ds.kind!r}: both drives "
                          f"of a bilateral scenario must be of one kind", "drives.slave", origin)
    if dm.kind == "serial" and _port_key(dm.port) == _port_key(ds.port):
        raise ConfigError(f"the slave drive's port {ds.port!r} is the master's: each drive needs "
                          f"its own port", "drives.slave", origin)
    if dm.kind == "canopen" and dm.node_id == ds.node_id and \
            _can_bus_key(dm.bus) == _can_bus_key(ds.bus):
        raise ConfigError(f"the slave drive is node {ds.node_id} on {ds.bus.interface} "
                          f"{ds.bus.channel!r}, as the master: each drive needs its own node",
                          "drives.slave", origin)


def _can_bus_key(bus) -> tuple:
    """What makes two ``drive.bus`` sections one physical bus: interface and channel (and the
    server's host and port for socketcand)."""
    opts = dict(bus.options)
    extra = (_host_key(str(opts.get("host", ""))), str(opts.get("port", ""))) \
        if bus.interface == "socketcand" else ()
    return (bus.interface, str(bus.channel), *extra)


def _check_can_bus(master: RunConfig, slave: RunConfig, origin: Origin | None) -> None:
    """Two CANopen drives on one bus share it (one bus object, one SYNC per cycle), so their
    ``drive.bus`` sections must be equal, not merely name the same interface and channel (two
    bus objects on one bus would each send a SYNC); the error names ``drives.slave``."""
    dm, ds = master.drive, slave.drive
    if dm.kind == ds.kind == "canopen" and _can_bus_key(dm.bus) == _can_bus_key(ds.bus) \
            and dm.bus != ds.bus:
        raise ConfigError(f"the slave drive's drive.bus is the master's bus ({ds.bus.interface} "
                          f"{ds.bus.channel!r}) with other settings ({ds.bus} against "
                          f"{dm.bus}): two nodes on one bus share one drive.bus section; make "
                          f"them equal", "drives.slave", origin)


def _port_key(port: str) -> str:
    """A serial port or URL compared case-insensitively for its scheme, its host by address
    (``socket://localhost:P`` is ``socket://127.0.0.1:P``) and its port."""
    p = port.strip().rstrip("/")
    if "://" not in p:
        return os.path.normpath(p)
    url = urllib.parse.urlsplit(p.lower())
    try:
        netloc = f"{_host_key(url.hostname or '')}:{url.port}"
    except ValueError:  # not a number after the colon: left to the drive to refuse
        netloc = url.netloc
    return urllib.parse.urlunsplit((url.scheme, netloc, url.path, url.query, url.fragment))


def _host_key(host: str) -> str:
    """A network host as the address it names (a loopback name is 127.0.0.1, so that two
    names for one server compare equal); the name itself, lower-cased, where it does not
    resolve."""
    name = host.strip().strip("[]").lower()
    try:
        addr = ipaddress.ip_address(name)
    except ValueError:
        try:
            infos = socket.getaddrinfo(name, None, type=socket.SOCK_STREAM)
        except (OSError, UnicodeError):
            return name
        addrs = sorted({ipaddress.ip_address(str(i[4][0]).split("%")[0]) for i in infos},
                       key=lambda a: (a.version, a))
        if not addrs:
            return name
        addr = addrs[0]
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return "127.0.0.1" if addr.is_loopback else str(addr)


# --------------------------------------------------------------------------------------------
# Operator, force reference, environment model
# --------------------------------------------------------------------------------------------


def _operator_points(op: OperatorConfig) -> list[tuple[float, float]]:
    pts = [getattr(op, name) for name in ("approach", "contact", "push", "hold", "release")]
    return [(p.t_s, p.x_m) for p in pts if p is not None]


def probe_periods(op: OperatorConfig) -> int:
    """Whole periods of the probe between ``push.t_s`` and ``hold.t_s`` (0: no probe)."""
    p = op.probe
    if p.amplitude_m <= 0 or op.push is None or op.hold is None:
        return 0
    return int(math.floor((op.hold.t_s - op.push.t_s) * p.frequency_hz + 1e-9))


def probe_window(op: OperatorConfig) -> tuple[float, float] | None:
    """(start, end) [s] of the probe's whole periods, or None without a probe."""
    n = probe_periods(op)
    if n == 0 or op.push is None:
        return None
    return op.push.t_s, op.push.t_s + n / op.probe.frequency_hz


class Operator:
    """Scripted intention x_h(t) (piecewise linear from (0, x0), held after the last point)
    behind a hand impedance f_h = Kh (x_h - x_m) + Bh (v_h - v_m) [N] on the master."""

    def __init__(self, op: OperatorConfig, x0: float, ts: float = 0.001) -> None:
        self.kind = op.kind
        pts = [(0.0, x0), *_operator_points(op)]
        window = probe_window(op)
        if window is not None:
            # the probe as the intention sampled every period ts [s] (its points exact at the
            # cycles; the loop interpolates linearly between points)
            t0, t1 = window
            x_hold = op.push.x_m if op.push is not None else x0
            n = int(round((t1 - t0) / ts))
            w = 2.0 * math.pi * op.probe.frequency_hz
            i = max(j for j, p in enumerate(pts) if p[0] == t0 and p[1] == x_hold)
            probe = [(t0 + j * ts, x_hold + op.probe.amplitude_m * math.sin(w * j * ts))
                     for j in range(1, n + 1)]
            probe[-1] = (t1, x_hold)
            pts = pts[: i + 1] + probe + pts[i + 1:]
        self.t = [p[0] for p in pts]
        self.x = [p[1] for p in pts]
        self.kh = op.hand_stiffness_N_per_m
        self.bh = op.hand_damping_Ns_per_m

    def intention(self, t: float) -> tuple[float, float]:
        """x_h [m], v_h [m/s] at t [s]."""
        if self.kind == "none":
            return math.nan, 0.0
        i = bisect.bisect_right(self.t, t)
        if i >= len(self.t):
            return float(self.x[-1]), 0.0
        t0, t1, x0, x1 = self.t[i - 1], self.t[i], self.x[i - 1], self.x[i]
        if t1 <= t0:
            return float(x1), 0.0
        v = (x1 - x0) / (t1 - t0)
        return float(x0 + v * (t - t0)), float(v)

    def force(self, t: float, x_m: float, v_m: float) -> tuple[float, float]:
        """(x_h [m], f_h [N]) at t [s] for the master at x_m [m], v_m [m/s]."""
        if self.kind == "none":
            return math.nan, 0.0
        xh, vh = self.intention(t)
        return xh, self.kh * (xh - x_m) + self.bh * (vh - v_m)


def force_reference(fr: ForceReferenceConfig, t: float) -> float:
    """f_ref(t) [N] at one time t [s] (:func:`force_reference_array`)."""
    return float(force_reference_array(fr, np.array([t]))[0])


def force_reference_array(fr: ForceReferenceConfig, t: np.ndarray) -> np.ndarray:
    """f_ref [N] at the times ``t`` [s] (the loop's cycles k ts): see
    :class:`ForceReferenceConfig`."""
    t = np.asarray(t, dtype=float)
    if fr.kind == "steps":
        st = np.array([s.t_s for s in fr.steps])
        sf = np.array([s.f_N for s in fr.steps])
        i = np.searchsorted(st, t, side="right")
        return np.where(i > 0, sf[np.maximum(i - 1, 0)], 0.0)
    t0, ramp, f = fr.ramp_start_s, fr.ramp_s, fr.f_ref_N
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(t < t0, 0.0, np.where((ramp <= 0) | (t >= t0 + ramp), f,
                                             f * (t - t0) / ramp))
    if fr.kind == "sine" and fr.amplitude_N != 0.0:
        end = t0 + ramp
        out = np.where(t >= end, out + fr.amplitude_N * np.sin(
            2.0 * np.pi * fr.frequency_hz * (t - end) + fr.phase_rad), out)
    return out


def force_reference_settled_s(fr: ForceReferenceConfig) -> float:
    """When the reference has reached its set-point [s]: the ramp's end, or the first step."""
    if fr.kind == "steps":
        return fr.steps[0].t_s
    return fr.ramp_start_s + fr.ramp_s


class EnvironmentRLS:
    """Recursive least squares on f = Ke (x - x_e) + Be v, theta = [Ke, Be, -Ke x_e]
    (plain floats: three parameters, per cycle in contact)."""

    def __init__(self, forgetting: float, prior: tuple = (0.0, 0.0, 0.0)) -> None:
        self.prior = prior
        self.lam = forgetting
        self.theta = [0.0, 0.0, 0.0]
        # x is ~1e-2 m: Ke needs a wide prior
        self.P = [[1e9 if i == j else 0.0 for j in range(3)] for i in range(3)]
        self.samples = 0

    def update(self, x: float, v: float, f: float) -> None:
        phi = (x, v, 1.0)
        P, th, lam = self.P, self.theta, self.lam
        Pphi = [P[i][0] * phi[0] + P[i][1] * phi[1] + P[i][2] for i in range(3)]
        den = lam + phi[0] * Pphi[0] + phi[1] * Pphi[1] + Pphi[2]
        g = [pp / den for pp in Pphi]
        err = f - (th[0] * phi[0] + th[1] * phi[1] + th[2])
        self.theta = [th[i] + g[i] * err for i in range(3)]
        # P is symmetric: phi^T P = Pphi^T
        self.P = [[(P[i][j] - g[i] * Pphi[j]) / lam for j in range(3)] for i in range(3)]
        self.samples += 1

    def params(self) -> tuple[float, float, float]:
        """(Ke [N/m], Be [N s/m], x_e [m]); the prior before enough contact samples."""
        ke, be, c = self.theta
        if self.samples < 50 or not ke > 1.0:
            return self.prior
        return float(ke), float(max(be, 0.0)), float(-c / ke)


class History:
    """Ring of (x, v) model samples, read at an arbitrary past delay (linear interpolation)."""

    def __init__(self, length: int, ts: float, x0: float) -> None:
        self.n = max(4, length)
        self.ts = ts
        self.x = [x0] * self.n
        self.v = [0.0] * self.n
        self.f = [0.0] * self.n
        self.head = 0

    def push(self, x: float, v: float, f: float = 0.0) -> None:
        self.head = (self.head + 1) % self.n
        self.x[self.head] = x
        self.v[self.head] = v
        self.f[self.head] = f

    def at(self, delay_s: float) -> tuple[float, float]:
        d = min(max(delay_s / self.ts, 0.0), self.n - 2.0)
        i = int(d)
        frac = d - i
        a, b = (self.head - i) % self.n, (self.head - i - 1) % self.n
        xs, vs = self.x, self.v
        return (xs[a] + frac * (xs[b] - xs[a]), vs[a] + frac * (vs[b] - vs[a]))

    def force_at(self, delay_s: float) -> float:
        """The force channel [N] ``delay_s`` [s] ago (linear interpolation)."""
        d = min(max(delay_s / self.ts, 0.0), self.n - 2.0)
        i = int(d)
        fs = self.f
        a, b = (self.head - i) % self.n, (self.head - i - 1) % self.n
        return fs[a] + (d - i) * (fs[b] - fs[a])


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


@dataclass
class Axis:
    """One side: its drive (Drive API), its RobotSide (DOB + RFOB) and its soft limits."""

    drive: Any
    robot: Any
    lo: float
    hi: float
    force_limit: float


@dataclass
class BilateralResult:
    outcome: str
    stop_reason: str
    rows: int
    rec: np.ndarray = field(repr=False)


class BilateralLoop:
    """One bilateral run: ``run()`` steps both axes, the link and the controllers."""

    def __init__(self, loaded: LoadedBilateral, master: Axis, slave: Axis, estimator: Any,
                 shaper: Any, lpf: Any) -> None:
        self.loaded = loaded
        cfg = loaded.cfg
        c = cfg.bilateral
        self.cfg = cfg
        self.c = c
        self.m = master
        self.s = slave
        self.ts = ts = cfg.sample_time_s
        self.n = cfg.cycles
        self.mn = c.mass_kg
        self.x_m0 = loaded.master.plant.initial_position_m
        self.x_s0 = loaded.slave.plant.initial_position_m
        self.op = Operator(cfg.operator, self.x_m0, ts)
        cap = int(math.ceil((cfg.link.max_delay_s + 6.0 * cfg.link.jitter_s) / ts)) + 8
        self.fwd = DelayLine(cap, FWD_WIDTH, cfg.link.jitter_s, cfg.link.loss_probability,
                             cfg.seed * 2 + 1)
        self.bwd = DelayLine(cap, BWD_WIDTH, cfg.link.jitter_s, cfg.link.loss_probability,
                             cfg.seed * 2 + 2)
        t = np.arange(self.n + 1) * ts
        self.d1, self.d2 = one_way_delays(cfg.link, t)
        self.estimator = estimator
        self.shaper = shaper
        self.lpf_u, self.lpf_y = lpf
        self.rls = EnvironmentRLS(c.rls_forgetting, (c.prior_stiffness_N_per_m, 0.0,
                                                            c.prior_position_m))
        self.hist = History(int(c.history_s / ts) + 2, ts, self.x_s0)
        # slave_model contact: the slave model is the nominal slave (its DOB and RFOB, no bias)
        # against the environment model, simulated on the master (docs/bilateral.md)
        self.model_robot: Any = None
        if c.slave_model == "contact" and c.compensation in ("smith", "smith_adaptive",
                                                             "smith_echo", "smith_tdpa"):
            r = loaded.slave.robot
            self.model_robot = RobotSide(ts, r.mass_kg, r.velocity_cutoff_rad_s,
                                         r.dob_cutoff_rad_s, r.dob)
        # per cycle, computed here and read by the loop: the force reference [N], the true
        # surface position [m] (penetration), the slave's force-sensor noise [N] (or None)
        tk = np.arange(self.n) * ts
        self.f_ref = np.ascontiguousarray(force_reference_array(c.force_reference, tk))
        self.xe_true = np.ascontiguousarray(contact_profile(cfg.environment, tk)[0])
        noise = cfg.slave_sensing.force_noise_N
        self.fs_noise = None if noise <= 0.0 else np.ascontiguousarray(
            np.random.default_rng([cfg.seed, FORCE_NOISE_STREAM]).normal(0.0, noise, self.n))
        self.rec = np.full((self.n, len(COLUMNS)), np.nan)
        #: per cycle, the passivity methods' energies (ENERGY_COLUMNS; one row otherwise)
        #: the safe start, resolved (``safe_start_on``; read by the compiled loop)
        self.safe_start = safe_start_on(c)
        passive = c.compensation in PASSIVE_COMPENSATIONS or (
            self.safe_start and c.compensation == "smith_adaptive")
        self.energy = np.full((self.n if passive else 1, ENERGY_WIDTH), np.nan)
        self.first_valid_s = math.nan
        self.rows = 0

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> BilateralResult:
        """Step both axes, the link and the controllers to the end or a stop (the cycles in
        the compiled :func:`hil.bilateral._cycles.run_cycles`); the rows recorded so far stay in
        ``rec`` (and ``rows``) when a drive raises."""
        outcome, reason, k = run_cycles(self, should_stop)
        return BilateralResult(outcome, reason, k, self.rec[:k])


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def _rms(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else None


def _max_abs(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.max(np.abs(a))) if a.size else None


def best_shift(a: np.ndarray, b: np.ndarray, max_shift: int) -> tuple[float | None, int | None]:
    """(rms of ``a[k] - b[k - s]`` [unit of a], s) for the shift ``s`` in ``0..max_shift``
    [samples] that minimises it, over the same samples ``max_shift <= k < n`` for every
    shift (so the shifts compare); (None, None) when the run is shorter than the shift."""
    n = len(a)
    if n <= max_shift + 1:
        return None, None
    ref = a[max_shift:]
    if not (np.all(np.isfinite(ref)) and np.all(np.isfinite(b))):
        best, arg = math.inf, 0
        for sh in range(max_shift + 1):
            d = ref - b[max_shift - sh:n - sh]
            with np.errstate(all="ignore"):
                e = float(np.nanmean(d * d)) if np.isfinite(d).any() else math.nan
            if e < best:
                best, arg = e, sh
        return (math.sqrt(best), arg) if math.isfinite(best) else (None, None)
    # sum (a - b_s)^2 = sum a^2 - 2 sum a b_s + sum b_s^2 for every shift at once (the cross
    # sums as one correlation), then the chosen shift's rms computed directly
    m = len(ref)
    cross = np.correlate(b, ref, mode="valid")[::-1]  # cross[s] = sum ref[i] b[L - s + i]
    b2 = np.concatenate(([0.0], np.cumsum(b * b)))
    starts = max_shift - np.arange(max_shift + 1)
    sq_b = b2[starts + m] - b2[starts]
    cost = float(np.dot(ref, ref)) - 2.0 * cross + sq_b
    arg = int(np.argmin(cost))
    d = ref - b[max_shift - arg:n - arg]
    return math.sqrt(float(np.mean(d * d))), arg


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """``mask`` widened by ``radius`` samples on both sides."""
    n = len(mask)
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return mask.copy()
    edge = np.zeros(n + 1, dtype=np.int64)
    np.add.at(edge, np.clip(idx - radius, 0, n), 1)
    np.add.at(edge, np.clip(idx + radius + 1, 0, n), -1)
    return np.cumsum(edge[:n]) > 0


#: the metrics of every bilateral run.json (None where a run has no value for one)
METRIC_KEYS = (
    "position_error_rms_m", "position_error_max_m", "force_error_rms_N", "force_error_max_N",
    "peak_contact_force_N", "max_penetration_m",
    "force_tracking_rms_N", "force_tracking_rel_rms", "force_tracking_shift_s",
    "position_tracking_rms_m", "position_tracking_shift_s", "free_motion_tracking_rms_m",
    "contact_force_tracking_rms_N", "free_motion_damping_Ns_per_m", "free_motion_mass_kg", "free_motion_force_rms_N",
    "felt_stiffness_N_per_m", "felt_damping_Ns_per_m", "felt_stiffness_ratio",
    "felt_stiffness_error",
    "contact_force_error_rel", "contact_force_overshoot", "contact_force_settling_s",
    "rtt_est_rmse_s", "delay_used_rmse_s")

#: the tolerance band of the settling time, as a share of the set-point
SETTLING_BAND = 0.02


def metrics(loaded: LoadedBilateral, rec: np.ndarray, d1: np.ndarray, d2: np.ndarray,
            settle_s: float = 1.0) -> dict:
    """run.json metrics of a bilateral recording (definitions in docs/bilateral.md "Metrics").

    On recorded truth: the operator's force ``f_h``, the wall's force ``f_env``, the positions,
    the true round trip (for the alignment range). On estimates (the RFOB's ``f̂``):
    ``force_error_rms_N``, ``force_error_max_N`` only."""
    cfg = loaded.cfg
    ts = cfg.sample_time_s
    n = len(rec)
    out: dict = {"cycles": n, "simulated_s": n * ts}
    out.update(dict.fromkeys(METRIC_KEYS))
    if n == 0:
        return out
    col = {name: rec[:, i] for name, i in COL.items()}
    k = np.arange(n)
    skip = int(settle_s / ts)
    sel = k >= skip
    arch = cfg.bilateral.architecture
    force_control = arch == "force"  # the master holds: no tracking
    # position error x_s(t) - x_m(t - T1(t)), with the true T1 (truth)
    lag1 = np.clip(np.round(d1[:n] / ts).astype(int), 0, None)
    src = k - lag1
    ok = sel & (src >= 0)
    e_pos = np.full(n, np.nan)
    e_pos[ok] = col["x_s"][ok] - col["x_m"][src[ok]]
    if not force_control:
        out["position_error_rms_m"] = _rms(e_pos)
        out["position_error_max_m"] = _max_abs(e_pos)
    f_env = col["f_env"]
    out["peak_contact_force_N"] = _max_abs(f_env) or 0.0
    out["max_penetration_m"] = float(np.nanmax(col["penetration"]))
    env = cfg.environment
    fr_cfg = cfg.bilateral.force_reference
    # the RFOB-based force error (an estimate; docs/bilateral.md)
    fr = np.zeros(n)
    if force_control:
        fr = force_reference_array(fr_cfg, col["t"])
        fr_end = force_reference_settled_s(fr_cfg)
        e_f = np.where(col["t"] >= fr_end + 1.0, fr - env.side * col["f_hat_s"], np.nan)
    else:
        lag2 = np.clip(np.round(d2[:n] / ts).astype(int), 0, None)
        src2 = k - lag2
        ok2 = sel & (src2 >= 0)
        e_f = np.full(n, np.nan)
        e_f[ok2] = col["f_hat_m"][ok2] + col["f_hat_s"][src2[ok2]]
    out["force_error_rms_N"] = _rms(e_f)
    out["force_error_max_N"] = _max_abs(e_f)
    if force_control:
        out.update(_force_control_metrics(loaded, col, fr))
    else:
        out.update(_bilateral_metrics(loaded, col))
    est = col["rtt_est"]
    true = col["rtt_true"]
    both = np.isfinite(est) & np.isfinite(true)
    out["rtt_est_rmse_s"] = _rms(est[both] - true[both]) if both.any() else None
    both = np.isfinite(col["delay_used"]) & np.isfinite(true) & sel
    out["delay_used_rmse_s"] = _rms(col["delay_used"][both] - true[both]) if both.any() else None
    return out


def alignment_samples(loaded: LoadedBilateral, rtt_true: np.ndarray) -> int:
    """The largest shift [samples] the tracking metrics try: the largest true round trip of
    the run plus 0.1 s."""
    fin = rtt_true[np.isfinite(rtt_true)]
    top = float(fin.max()) if fin.size else 0.0
    return int(round((top + 0.1) / loaded.cfg.sample_time_s))


def _bilateral_metrics(loaded: LoadedBilateral, col: dict) -> dict:
    """Four-channel and position-force: tracking, free-motion impedance, felt stiffness
    (all on recorded truth)."""
    cfg = loaded.cfg
    ts = cfg.sample_time_s
    out: dict = {}
    f_env, f_h, t = col["f_env"], col["f_h"], col["t"]
    n = len(t)
    lmax = alignment_samples(loaded, col["rtt_true"])
    # force tracking: f_h(t) against -f_env(t - tau), the best tau in [0, lmax]
    err, sh = best_shift(f_h, -f_env, lmax)
    ref = _rms(f_env[lmax:]) if n > lmax else None
    if err is not None and sh is not None:
        out["force_tracking_rms_N"] = err
        out["force_tracking_shift_s"] = sh * ts
        out["force_tracking_rel_rms"] = err / ref if ref else None
    contact = np.abs(f_env) > cfg.bilateral.contact_threshold_N
    if err is not None and sh is not None and n > lmax:
        # hard-contact force tracking: the same shift, over the cycles in contact
        k = np.arange(lmax, n)
        sel = contact[lmax:]
        if sel.any():
            d = f_h[k[sel]] + f_env[k[sel] - sh]
            out["contact_force_tracking_rms_N"] = _rms(d)
    p_err, p_sh = best_shift(col["x_s"], col["x_m"], lmax)
    if p_err is not None and p_sh is not None:
        out["position_tracking_rms_m"] = p_err
        out["position_tracking_shift_s"] = p_sh * ts
    # free motion: no contact within the alignment range either side, the probe left out
    free = ~_dilate(contact, lmax)
    window = probe_window(cfg.operator)
    if window is not None:
        free &= ~((t >= window[0]) & (t < window[1]))
    free[0] = False
    if p_sh is not None and n > lmax:
        # free-motion tracking: the position error at that shift, over the free cycles
        k = np.flatnonzero(free[lmax:]) + lmax
        if k.size:
            out["free_motion_tracking_rms_m"] = _rms(col["x_s"][k] - col["x_m"][k - p_sh])
    v_m = col["v_m"]
    a_m = np.gradient(v_m, ts) if n > 2 else np.zeros(n)
    free &= np.isfinite(f_h) & np.isfinite(v_m)
    if free.sum() >= 200 and float(np.std(v_m[free])) > 1e-6:
        a = np.vstack([v_m[free], a_m[free], np.ones(int(free.sum()))]).T
        coef = np.linalg.lstsq(a, f_h[free], rcond=None)[0]
        out["free_motion_damping_Ns_per_m"] = float(coef[0])
        out["free_motion_mass_kg"] = float(coef[1])
        out["free_motion_force_rms_N"] = _rms(f_h[free])
    # felt stiffness: the probe's fundamental, Re(F_h / X_m), after its first period
    env = cfg.environment
    if window is not None and env.enabled and env.stiffness_N_per_m > 0:
        f = cfg.operator.probe.frequency_hz
        t0, t1 = window[0] + 1.0 / f, window[1]
        i0, i1 = int(round(t0 / ts)), int(round(t1 / ts))
        if i1 <= n and i1 - i0 > 10:
            tt = t[i0:i1]
            w = 2.0 * math.pi * f
            # least squares on [1, t, cos wt, sin wt]: the probe's phasor, an offset and a
            # drift apart (a linear detrend first would take part of the sine with it)
            a = np.vstack([np.ones_like(tt), tt - tt.mean(), np.cos(w * tt), np.sin(w * tt)]).T
            cx = np.linalg.lstsq(a, col["x_m"][i0:i1], rcond=None)[0]
            cf = np.linalg.lstsq(a, f_h[i0:i1], rcond=None)[0]
            x_w = complex(cx[2], -cx[3])
            if abs(x_w) > 0:
                z = complex(cf[2], -cf[3]) / x_w
                out["felt_stiffness_N_per_m"] = z.real
                out["felt_damping_Ns_per_m"] = z.imag / w
                out["felt_stiffness_ratio"] = z.real / env.stiffness_N_per_m
                out["felt_stiffness_error"] = abs(z.real / env.stiffness_N_per_m - 1.0)
    return out


def _force_control_metrics(loaded: LoadedBilateral, col: dict, fr: np.ndarray) -> dict:
    """Remote force control, on the true contact force ``-side f_env`` from the time the
    reference has reached its set-point (:func:`force_reference_settled_s`): rms error
    relative to the reference's rms over that span (for a ramp, the set-point); for a ramp,
    also the overshoot relative to the set-point and the settling time into 2 %."""
    cfg = loaded.cfg
    frc = cfg.bilateral.force_reference
    t = col["t"]
    out: dict = {}
    f_true = -cfg.environment.side * col["f_env"]
    after = t >= force_reference_settled_s(frc)
    if not after.any():
        return out
    target = _rms(fr[after]) or 0.0
    if target <= 0:
        return out
    e = f_true[after] - fr[after]
    out["contact_force_error_rel"] = (_rms(e) or 0.0) / target
    if frc.kind != "ramp":
        return out
    sign = 1.0 if frc.f_ref_N > 0 else -1.0
    pushed = sign * f_true[t >= frc.ramp_start_s]
    out["contact_force_overshoot"] = max(0.0, float(np.max(pushed)) - target) / target
    bad = np.flatnonzero(~(np.abs(e) <= SETTLING_BAND * target))
    t_after = t[after]
    if bad.size == 0:
        out["contact_force_settling_s"] = 0.0
    elif bad[-1] + 1 < len(t_after):
        out["contact_force_settling_s"] = float(t_after[bad[-1] + 1] - t_after[0])
    return out


def energy_metrics(loaded: LoadedBilateral, energy: np.ndarray | None) -> dict:
    """run.json metrics of the passivity methods' energies [J] (none for the others): wave
    ``channel_energy_min_J`` (the waves' energy in the channel, both directions); tdpa and the
    safe start ``observed_energy_min_J`` (each side's observed energy after its controller,
    while the controller is on) and ``controller_dissipated_J``; smith_tdpa
    ``network_energy_min_J`` (both ports' input less their output)."""
    if energy is None or not len(energy):
        return {}
    comp = loaded.cfg.bilateral.compensation
    kind = "wave" if comp == "wave" else "pool" if comp == "smith_tdpa" else "tdpa"
    col = {name: energy[:, i] for i, name in enumerate(ENERGY_COLUMNS[kind])}
    if kind == "wave":
        stored = (col["e_u_sent"] - col["e_u_out"]) + (col["e_w_sent"] - col["e_w_out"])
        return {"channel_energy_min_J": float(np.min(stored)),
                "channel_energy_end_J": float(stored[-1])}
    if kind == "pool":
        net = col["e_in_m"] + col["e_in_s"] - col["e_out_m"] - col["e_out_s"]
        return {"network_energy_min_J": float(np.min(net)),
                "network_energy_end_J": float(net[-1])}
    observed = []
    for side in ("m", "s"):
        on = col[f"pc_on_{side}"] > 0.5
        if on.any():
            observed.append(float(np.min((col[f"e_peer_{side}"] - col[f"e_out_{side}"])[on])))
    return {"observed_energy_min_J": min(observed) if observed else None,
            "controller_dissipated_J": float(col["e_pc_m"][-1] + col["e_pc_s"][-1])}

