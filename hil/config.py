"""Run configuration: YAML files into one frozen, typed, validated :class:`RunConfig`.

One loader (:func:`load_config`) for every entry point. Every key is checked for its type and unit
range; unknown keys are rejected with the nearest valid key suggested; every error names the file,
line and dotted key path. A file may ``include:`` other files (paths relative to itself, later
files and the including file override earlier ones), and ``--set key.path=value`` overrides any key.

Units are in the key names (``_s``, ``_m``, ``_N``, ``_kg``, ``_rad_s``, ...) and are SI.
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import io
import math
import os
import re
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NoReturn, Optional, Union

from hil.yamlsource import (
    Origin,
    SourceError,
    SourceMap,
    decode_utf8,
    load_yaml_file,
    load_yaml_text,
    read_bytes,
)

#: largest seed: the link derives seeds 2 seed + 1 and 2 seed + 2, which must fit 64 bits
SEED_MAX = 2**63 - 2
#: longest run [cycles]
MAX_CYCLES = 2**40
#: fastest control period [s]
MIN_SAMPLE_TIME_S = 1e-6
#: longest span of any buffer-sizing key (history, delays, windows) [s]
MAX_SPAN_S = 3600.0
#: largest delay trace file [B] (1e6 rows of t,forward,backward are about 25 MB)
MAX_TRACE_BYTES = 256 * 1024 * 1024
INT32_MAX = 2**31 - 1


class ConfigError(ValueError):
    """A configuration problem; ``str()`` reads ``FILE:LINE: key.path: what is wrong``."""

    def __init__(self, message: str, key: str = "", origin: Origin | None = None) -> None:
        self.key = key
        self.origin = origin
        self.message = message
        parts = [str(origin)] if origin is not None else []
        super().__init__(": ".join(parts + ([key] if key else []) + [message]))


def _rng(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False, unit: str = "", doc: str = "") -> dict:
    return {"lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open, "unit": unit, "doc": doc}


def num(default: Any, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
        hi_open: bool = False, unit: str = "", doc: str = "") -> Any:
    """A numeric field with a default and an allowed range (closed unless ``*_open``)."""
    return field(default=default, metadata=_rng(lo, hi, lo_open=lo_open, hi_open=hi_open,
                                                 unit=unit, doc=doc))


def sub(factory: Any) -> Any:
    return field(default_factory=factory)


# --------------------------------------------------------------------------------------------
# Schema
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WallPoint:
    """One point of a moving contact surface: at ``t_s`` the surface is at ``position_m``."""

    t_s: float = num(0.0, 0.0, unit="s")
    position_m: float = num(0.0, unit="m")


@dataclass(frozen=True)
class ContactConfig:
    """One-sided spring-damper object the motor can touch; it may move and change stiffness
    during the run (evaluated once per period, :class:`virtual_servo.Plant`)."""

    enabled: bool = False
    position_m: float = num(0.008, unit="m", doc="surface position (at t = 0)")
    # stiffer than a steel block at the motor's scale (1e8-1e9 N/m) is not a physical object
    stiffness_N_per_m: float = num(2000.0, 0.0, 1e9, unit="N/m")
    damping_Ns_per_m: float = num(20.0, 0.0, 1e6, unit="N s/m",
                                  doc="on the velocity relative to the surface")
    side: int = num(1, -1, 1, doc="+1: resists motion beyond the surface in +x; -1: in -x")
    path: tuple = field(default=(), metadata={
        "item": WallPoint, "doc": "moving surface: piecewise linear from (0, position_m) through "
                                  "these points, held after the last"})
    motion_amplitude_m: float = num(0.0, 0.0, unit="m", doc="moving surface: a sine on the path")
    motion_frequency_hz: float = num(0.0, 0.0, unit="Hz")
    motion_phase_rad: float = num(0.0, unit="rad")
    stiffness_after_N_per_m: Optional[float] = field(
        default=None, metadata=_rng(0.0, unit="N/m", doc="the stiffness from stiffness_change_s "
                                                          "on (none: constant)"))
    stiffness_change_s: float = num(0.0, 0.0, unit="s")
    stiffness_ramp_s: float = num(0.0, 0.0, unit="s",
                                  doc="the change is linear over this long (0: a step)")


@dataclass(frozen=True)
class PlantConfig:
    """The emulated linear motor (virtual servo and direct backend)."""

    mass_kg: float = num(0.5, 0.0, lo_open=True, unit="kg")
    viscous_Ns_per_m: float = num(2.0, 0.0, unit="N s/m")
    coulomb_N: float = num(0.0, 0.0, unit="N")
    bias_force_N: float = num(1.5, unit="N", doc="permanent-magnet bias force, present at idle")
    bias_ripple_N: float = num(0.3, 0.0, unit="N", doc="amplitude of the position ripple")
    bias_ripple_period_m: float = num(0.02, 0.0, lo_open=True, unit="m")
    force_limit_N: float = num(100.0, 0.0, lo_open=True, unit="N", doc="motor force saturation")
    encoder_resolution_m: float = num(1e-6, 0.0, unit="m/count", doc="0 = ideal encoder")
    substeps: int = num(4, 1, 1000, doc="integration sub-steps per control period")
    force_noise_N: float = num(0.0, 0.0, unit="N", doc="std of a seeded white force noise")
    initial_position_m: float = num(0.0, unit="m")
    contact: ContactConfig = sub(ContactConfig)


@dataclass(frozen=True)
class TrajectoryConfig:
    """Position reference x_ref(t)."""

    kind: Literal["sine", "hold", "step", "sine_then_hold"] = "sine"
    amplitude_m: float = num(0.01, unit="m")
    frequency_hz: float = num(0.5, 0.0, unit="Hz")
    offset_m: float = num(0.0, unit="m")
    phase_rad: float = num(0.0, unit="rad")
    hold_after_s: float = num(3.0, 0.0, unit="s", doc="sine_then_hold: hold from this time")
    step_time_s: float = num(0.5, 0.0, unit="s", doc="step: time of the step")


@dataclass(frozen=True)
class DelayProfileConfig:
    """A one-way or round-trip delay over time (seconds)."""

    kind: Literal["constant", "step", "sine", "trace"] = "constant"
    delay_s: float = num(0.1, 0.0, unit="s", doc="constant delay; step: delay before the step")
    after_s: float = num(0.1, 0.0, unit="s", doc="step: delay after the step")
    step_time_s: float = num(1.0, 0.0, unit="s")
    offset_s: float = num(0.2, unit="s", doc="sine: mean delay")
    amplitude_s: float = num(0.05, 0.0, unit="s")
    frequency_hz: float = num(1.0 / (2.0 * math.pi), 0.0, unit="Hz")
    phase_rad: float = num(0.0, unit="rad")
    file: str = field(default="", metadata={"doc": "trace: CSV t,rtt or t,forward,backward [s]"})
    extend: Literal["error", "hold"] = "error"  # trace shorter than the run: refuse, or hold ends


@dataclass(frozen=True)
class LinkConfig:
    """The emulated network between master and robot side.

    Give either ``round_trip`` (split evenly between the directions) or ``forward`` and
    ``backward``. A ``trace`` round trip with columns ``t,forward,backward`` sets both directions.
    """

    round_trip: Optional[DelayProfileConfig] = None
    forward: Optional[DelayProfileConfig] = None
    backward: Optional[DelayProfileConfig] = None
    jitter_s: float = num(0.0, 0.0, unit="s", doc="std of seeded Gaussian jitter, per packet")
    loss_probability: float = num(0.0, 0.0, 1.0, hi_open=True)
    max_delay_s: float = num(1.0, 0.0, MAX_SPAN_S, lo_open=True, unit="s",
                             doc="one-way buffer capacity")
    #: emulated: the two delay lines inside the cycle (lockstep); udp, zenoh: a robot node
    #: (``hil robot``) at ``robot``, the delays above emulated on top at each receiver
    transport: Literal["emulated", "udp", "zenoh"] = "emulated"
    robot: str = field(default="", metadata={"doc": "udp/zenoh: the robot node, udp://HOST:PORT "
                                                    "or zenoh+tcp://HOST:PORT[/PREFIX]"})
    bind: str = field(default="udp://127.0.0.1:0",
                      metadata={"doc": "udp: this node's address (port 0: any); "
                                           "a zenoh master listens nowhere"})
    key_file: str = field(default="", metadata={"doc": "udp/zenoh: pre-shared key (needed off "
                                                       "loopback)"})
    handshake_timeout_s: float = num(5.0, 0.0, 600.0, lo_open=True, unit="s",
                                     doc="udp/zenoh: wait for the robot node's answer")


@dataclass(frozen=True)
class ControllerConfig:
    """Master side: PD position controller plus delay compensation."""

    kind: Literal["none", "smith", "cdob", "smith_adaptive", "cdob_tv"] = "cdob"
    mass_kg: float = num(0.5, 0.0, lo_open=True, unit="kg", doc="nominal mass Mn")
    kp: float = num(900.0, 0.0, unit="1/s^2")
    kv: float = num(60.0, 0.0, unit="1/s")
    smith_delay_s: float = num(0.2, 0.0, unit="s", doc="smith: fixed delay; adaptive: initial")
    cdob_cutoff_rad_s: float = num(100.0, 0.0, lo_open=True, unit="rad/s", doc="gc")
    history_s: float = num(1.0, 0.0, MAX_SPAN_S, lo_open=True, unit="s",
                           doc="Smith model history length")
    delay_source: Literal["correlation", "echo", "fused"] = "correlation"
    drift_cutoff_rad_s: float = num(0.0, 0.0, unit="rad/s",
                                    doc="Smith: correct a plant/model velocity offset, 0 = off; "
                                        "cdob_tv: its high-pass corner, 0 = 0.3 rad/s")
    # smith_adaptive: cdob runs the CDOB (it needs no delay) until the delay source is
    # confirmed, and again after a CDOB fallback; none: the Smith from smith_delay_s at once
    safe_start: Literal["cdob", "none"] = "cdob"
    safe_start_confirm_s: float = num(0.05, 0.0, MAX_SPAN_S, unit="s",
                                      doc="safe start: the Smith takes over after this long "
                                          "of consecutive accepted delays")
    handover_s: float = num(0.1, 0.0, MAX_SPAN_S, unit="s",
                            doc="time constant of the bumpless CDOB/Smith switch, 0 = a step")


@dataclass(frozen=True)
class RfobConfig:
    """Identified disturbance model removed from the DOB estimate to get the reaction force."""

    bias_force_N: float = num(0.0, unit="N")
    bias_ripple_N: float = num(0.0, 0.0, unit="N")
    bias_ripple_period_m: float = num(0.02, 0.0, lo_open=True, unit="m")
    viscous_Ns_per_m: float = num(0.0, 0.0, unit="N s/m")


@dataclass(frozen=True)
class RobotConfig:
    """Robot side: velocity estimate, disturbance observer, reaction force observer."""

    mass_kg: float = num(0.5, 0.0, lo_open=True, unit="kg", doc="nominal mass Mn for the DOB")
    velocity_cutoff_rad_s: float = num(1000.0, 0.0, lo_open=True, unit="rad/s", doc="gv")
    dob: bool = True
    dob_cutoff_rad_s: float = num(500.0, 0.0, lo_open=True, unit="rad/s", doc="gd")
    rfob: RfobConfig = sub(RfobConfig)


@dataclass(frozen=True)
class EstimatorConfig:
    """Round-trip delay estimation by correlation of u_f and y_f, gates and output shaping."""

    window_s: float = num(0.3, 0.0, MAX_SPAN_S, lo_open=True, unit="s")
    min_lag_s: float = num(0.0, 0.0, MAX_SPAN_S, unit="s")
    max_lag_s: float = num(0.5, 0.0, MAX_SPAN_S, lo_open=True, unit="s")
    decimation: int = num(1, 1, 10000, doc="evaluate the correlation every N samples")
    min_variance: float = num(1e-10, 0.0, unit="N^2", doc="flat-window gate")
    min_peak: float = num(0.6, -1.0, 1.0, doc="weak-peak gate on r_max")
    ambiguity: float = num(0.02, 0.0, 2.0, doc="second peak within this of r_max: ambiguous")
    contact_threshold_N: float = num(0.25, 0.0, unit="N",
                                     doc="no estimate while the low-passed |f_ext_est| is above")
    contact_filter_rad_s: float = num(50.0, 0.0, lo_open=True, unit="rad/s",
                                      doc="low-pass of the reaction force for the contact gate")
    max_jump_s: float = num(0.005, 0.0, lo_open=True, unit="s",
                            doc="ignore an estimate this far from the previous one")
    accept_delay_s: float = num(0.0, 0.0, MAX_SPAN_S, unit="s",
                                doc="estimates wait this long; contact meanwhile discards them")
    max_rate_s_per_s: float = num(0.5, 0.0, lo_open=True, unit="s/s",
                                  doc="rate limit of the delay fed to the Smith predictor")
    match_velocity_filter: bool = True
    excitation_N: float = num(0.0, 0.0, unit="N", doc="std of a seeded white dither added to u")
    observe: bool = False  # run the estimator (recorded) even when the controller does not use it
    feedback_age: bool = True  # add the age of the feedback since its arrival to the estimate
    track_radius_s: float = num(0.008, 0.0, unit="s",
                                doc="look for the peak this near the last accepted lag, 0 = off")
    track_margin: float = num(0.1, 0.0, 2.0, doc="a far peak must beat the tracked one by this")
    track_min_peak: float = num(0.4, -1.0, 1.0, doc="the tracked peak collapses below this r")
    track_switch_s: float = num(0.06, 0.0, unit="s",
                                doc="a far peak winning this long takes over the track")
    consensus_window: float = num(1.5, 0.0, 100.0,
                                  doc="a jump of the estimate needs a second estimator over this "
                                      "times the window to agree (0 = off)")
    consensus_tol_s: float = num(0.01, 0.0, lo_open=True, unit="s",
                                 doc="farther than this from the last estimate is a jump")
    consensus_persist_s: float = num(0.1, 0.0, MAX_SPAN_S, unit="s",
                                     doc="an unconfirmed jump that persists this long is taken")


@dataclass(frozen=True)
class SafetyConfig:
    """Stops that end a run safely (force to zero, drive disabled)."""

    min_position_m: float = num(-0.05, unit="m", doc="soft limit")
    max_position_m: float = num(0.05, unit="m", doc="soft limit")
    force_limit_N: float = num(50.0, 0.0, lo_open=True, unit="N",
                               doc="commands are clamped here; sustained saturation stops")
    force_limit_cycles: int = num(0, 0, INT32_MAX,
                                  doc="stop after this many saturated cycles (0: never)")
    following_error_m: float = num(0.0, 0.0, unit="m", doc="|x_fb - x_ref| limit, 0 = off")
    watchdog_cycles: int = num(50, 1, INT32_MAX,
                               doc="stop after this many cycles without fresh feedback")
    low_confidence: Literal["hold", "cdob", "stop"] = "hold"
    low_confidence_after_s: float = num(2.0, 0.0, 1e6, lo_open=True, unit="s")
    low_confidence_below: float = num(0.0, 0.0, 1.0,
                                      doc="also act while the estimate's confidence is below "
                                          "this (0 = off)")


@dataclass(frozen=True)
class BusConfig:
    """A python-can bus: ``interface``, ``channel``, ``bitrate`` and any further keyword."""

    interface: str = "virtual"
    channel: str = "hil0"
    bitrate: int = num(1000000, 1, 10_000_000, unit="bit/s")
    options: dict = field(default_factory=dict, metadata={"doc": "further python-can kwargs"})


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download done at set-up."""

    index: int = num(0, 0, 0xFFFF)
    subindex: int = num(0, 0, 0xFF)
    value: int = num(0, -(2**31), 2**32 - 1)
    size: int = num(0, 0, 4, doc="bytes; 0 = from the object dictionary")


@dataclass(frozen=True)
class DriveConfig:
    """How the session reaches the drive."""

    kind: Literal["direct", "canopen", "serial"] = "direct"
    rated_force_N: float = num(100.0, 0.0, lo_open=True, unit="N", doc="0x6076, per-mille base")
    counts_per_m: float = num(1e6, 0.0, lo_open=True, unit="counts/m", doc="encoder scaling")
    # CANopen
    bus: BusConfig = sub(BusConfig)
    node_id: int = num(1, 1, 127)
    eds: str = ""  # the drive's EDS; none named: the virtual servo's
    virtual_servo: Literal["none", "inprocess"] = "none"  # inprocess: start the node here too
    sdo: tuple = field(default=(), metadata={"item": SdoWrite})
    heartbeat_period_s: float = num(0.1, 0.0, unit="s", doc="0x1017 producer time on the drive")
    heartbeat_timeout_s: float = num(0.35, 0.0, lo_open=True, unit="s")
    sdo_timeout_s: float = num(0.5, 0.0, lo_open=True, unit="s")
    feedback_timeout_s: float = num(0.05, 0.0, lo_open=True, unit="s", doc="per-cycle wait")
    sync_counter: bool = False  # CANopen SYNC with the CiA 301 counter byte (0x1019)
    # keep: use the drive's PDO mapping; auto: write the session's (drivers/pdo_auto.py)
    pdo: Literal["keep", "auto"] = "keep"
    restore_pdo: bool = False  # pdo auto: put the drive's own mapping back on exit
    # serial
    port: str = "loop://"
    baudrate: int = num(1000000, 1, 100_000_000, unit="baud")
    allow_url_handlers: tuple = field(default=(), metadata={
        "item": str, "doc": "pyserial URL handlers allowed beyond socket, rfc2217, loop, hwgrep"})

    def __post_init__(self) -> None:
        if self.kind == "canopen" and not self.eds:  # the drive file names none
            object.__setattr__(self, "eds", virtual_servo_eds())


@dataclass(frozen=True)
class RealtimeConfig:
    """Wall-clock cycle settings (``clock: realtime``)."""

    spin_margin_s: float = num(0.0002, 0.0, unit="s", doc="sleep until this before, then spin")
    priority: int = num(0, 0, 99, doc="SCHED_FIFO priority, 0 = leave as is")
    cpu: int = num(-1, -1, 4095, doc="pin to this CPU, -1 = any")
    lock_memory: bool = False
    arming_cycles: int = num(50, 0, 100000, doc="consecutive in-time zero-force cycles before "
                             "control starts (0 = no arming)")
    arming_timeout_s: float = num(1.0, 0.0, 60.0, lo_open=True, unit="s",
                                  doc="refuse to start when arming has not passed by then")
    arming_force: Literal["bias", "zero"] = "bias"  # bias: cancel the identified robot.rfob bias


@dataclass(frozen=True)
class RecordingConfig:
    flush_interval_s: float = num(0.5, 0.0, lo_open=True, hi=1.0, unit="s")
    plots: bool = True
    #: samples.csv + diagnostics.csv, one compact samples.parquet (all columns), or one
    #: samples.mcap (all columns, for Foxglove and the tools that open MCAP)
    format: Literal["csv", "parquet", "mcap"] = "csv"


@dataclass(frozen=True)
class RunConfig:
    """A whole HIL session."""

    name: str = "unnamed"
    description: str = ""
    duration_s: float = num(10.0, 0.0, lo_open=True, unit="s")
    sample_time_s: float = num(0.001, MIN_SAMPLE_TIME_S, 1.0, unit="s")
    seed: int = num(0, 0, SEED_MAX)
    clock: Literal["lockstep", "realtime"] = "lockstep"
    trajectory: TrajectoryConfig = sub(TrajectoryConfig)
    link: LinkConfig = sub(LinkConfig)
    controller: ControllerConfig = sub(ControllerConfig)
    estimator: EstimatorConfig = sub(EstimatorConfig)
    robot: RobotConfig = sub(RobotConfig)
    plant: PlantConfig = sub(PlantConfig)
    drive: DriveConfig = sub(DriveConfig)
    safety: SafetyConfig = sub(SafetyConfig)
    realtime: RealtimeConfig = sub(RealtimeConfig)
    recording: RecordingConfig = sub(RecordingConfig)

    @property
    def cycles(self) -> int:
        """Number of control cycles in the run."""
        return int(round(self.duration_s / self.sample_time_s))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------------------------
# Building dataclasses from mappings, with checks
# --------------------------------------------------------------------------------------------

_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _describe(value: Any) -> str:
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if value is None:
        return "nothing (null)"
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _coerce(hint: Any, meta: dict, value: Any, key: str, origin: Origin | None) -> Any:
    origin_t = typing.get_origin(hint)
    if origin_t is Union:  # Optional[X]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], meta, value, key, origin)
    if origin_t is Literal:
        choices = typing.get_args(hint)
        # a choice matches by value and type (1 is not true; a bool choice is YAML's true/false)
        if not any(value == c and type(value) is type(c) for c in choices):
            names = [str(c).lower() if isinstance(c, bool) else str(c) for c in choices]
            near = difflib.get_close_matches(str(value), names, n=1)
            hint_txt = f"; did you mean {near[0]!r}?" if near else ""
            if isinstance(value, bool) and not any(isinstance(c, bool) for c in choices):
                hint_txt += " (YAML reads yes/no/on/off unquoted as true/false)"
            raise ConfigError(f"must be one of {', '.join(names)}, got {value!r}{hint_txt}",
                              key, origin)
        return value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"must be a mapping of {getattr(hint, '__name__', hint)} keys, "
                              f"got {_describe(value)}",
                              key, origin)
        return build(hint, value, key)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"must be true or false, got {_describe(value)}", key, origin)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(value, float) and not value.is_integer()):
            raise ConfigError(f"must be an integer, got {_describe(value)}", key, origin)
        value = int(value)
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"must be a number, got {_describe(value)}", key, origin)
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"must be finite, got {value}", key, origin)
    elif hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"must be a string, got {_describe(value)}", key, origin)
        return value
    elif hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"must be a mapping, got {_describe(value)}", key, origin)
        return dict(value)
    elif hint is tuple:
        item_cls = meta.get("item")
        if not isinstance(value, list):
            raise ConfigError(f"must be a list, got {_describe(value)}", key, origin)
        items = []
        for i, item in enumerate(value):
            ikey = _join(key, i)
            if item_cls is str:
                if not isinstance(item, str):
                    raise ConfigError(f"must be a string, got {_describe(item)}", ikey, origin)
                items.append(item)
                continue
            if not isinstance(item, dict):
                raise ConfigError(f"must be a mapping, got {_describe(item)}", ikey, origin)
            items.append(build(item_cls, item, ikey))
        return tuple(items)
    if hint in (int, float):
        _check_range(meta, value, key, origin)
        return value
    raise TypeError(f"unsupported schema type {hint!r} at {key}")


def _check_range(meta: dict, value: float, key: str, origin: Origin | None) -> None:
    lo, hi, unit = meta.get("lo"), meta.get("hi"), meta.get("unit", "")
    u = f" {unit}" if unit else ""
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(f"must be {op} {lo}{u}, got {value}", key, origin)
    if hi is not None and (value > hi or (meta.get("hi_open") and value == hi)):
        op = "<" if meta.get("hi_open") else "<="
        raise ConfigError(f"must be {op} {hi}{u}, got {value}", key, origin)


def build(cls: Any, data: dict, path: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from ``data``, checking every key."""
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    origins = data.origins if isinstance(data, SourceMap) else {}
    base_origin = data.origin if isinstance(data, SourceMap) else None
    kwargs = {}
    for key, value in data.items():
        key_path = _join(path, key)
        origin = origins.get(key, base_origin)
        if key not in fields:
            near = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)
            hint_txt = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"unknown key{hint_txt} (valid: {', '.join(fields)})", key_path, origin)
        kwargs[key] = _coerce(hints[key], dict(fields[key].metadata), value, key_path, origin)
    return cls(**kwargs)


# --------------------------------------------------------------------------------------------
# Loading: includes, overrides, cross-field checks
# --------------------------------------------------------------------------------------------


def _deep_merge(base: SourceMap, over: SourceMap) -> SourceMap:
    out = SourceMap(base, origin=over.origin or base.origin)
    out.origins = dict(base.origins)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)  # type: ignore[arg-type]  # a SourceMap
        else:
            out[key] = value
        out.origins[key] = over.origin_of(key)
    return out


def _as_sourcemap(value: Any, origin: Origin) -> SourceMap:
    if isinstance(value, SourceMap):
        return value
    out = SourceMap(origin=origin)
    for k, v in value.items():
        out[k] = _as_sourcemap(v, origin) if isinstance(v, dict) else v
        out.origins[k] = origin
    return out


def _read_with_includes(path: Path, chain: tuple[Path, ...] = (),
                        replace_includes: str | os.PathLike | None = None) -> SourceMap:
    path = path.resolve()
    try:
        data = load_yaml_file(path)
    except SourceError as exc:  # not found, a directory, too large, not UTF-8, bad YAML
        raise ConfigError(exc.message, origin=exc.origin) from None
    if data is None:
        data = SourceMap(origin=Origin(str(path), 1))
    if not isinstance(data, SourceMap):
        raise ConfigError(f"top level must be a mapping, got {type(data).__name__}",
                          origin=Origin(str(path), 1))
    _resolve_file_keys(data, path.parent)
    includes = data.pop("include", [])
    inc_origin = data.origins.pop("include", data.origin)
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError("must be a path or a list of paths", "include", inc_origin)
    if replace_includes is not None:
        includes = [str(Path(replace_includes).resolve())]
        inc_origin = Origin("--drive")
    merged = SourceMap(origin=data.origin)
    for inc in includes:
        inc_path = (path.parent / inc)
        if not inc_path.exists():
            raise ConfigError(f"included file not found: {inc_path}", "include", inc_origin)
        if inc_path.is_dir():
            raise ConfigError(f"included path is a directory, not a file: {inc_path}",
                              "include", inc_origin)
        if not inc_path.is_file():
            raise ConfigError(f"included path is not a regular file: {inc_path}",
                              "include", inc_origin)
        if inc_path.resolve() in chain + (path,):
            cycle = " -> ".join(str(p) for p in chain + (path, inc_path.resolve()))
            raise ConfigError(f"include cycle: {cycle}", "include", inc_origin)
        merged = _deep_merge(merged, _read_with_includes(inc_path, chain + (path,)))
    return _deep_merge(merged, data)


def _resolve_file_keys(data: Any, base: Path) -> None:
    """Make ``file:`` and ``eds:`` paths absolute relative to the file that wrote them."""
    if isinstance(data, dict):
        for key, value in data.items():
            if key in ("file", "eds") and isinstance(value, str) and value:
                data[key] = str((base / value).resolve()) if not os.path.isabs(value) else value
            else:
                _resolve_file_keys(value, base)
    elif isinstance(data, list):
        for item in data:
            _resolve_file_keys(item, base)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``'controller.kp=400'`` -> (['controller', 'kp'], 400); the value is read as YAML."""
    if "=" not in text:
        raise ConfigError(f"--set needs key.path=value, got {text!r}", origin=Origin("--set"))
    key, _, raw = text.partition("=")
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set needs a key before '=', got {text!r}", origin=Origin("--set"))
    try:
        # The same loader as the files, so "1e-4" is a float here too.
        value = load_yaml_text(raw, "--set") if raw.strip() else ""
    except SourceError as exc:
        raise ConfigError(f"value {raw!r} is not valid YAML: {exc}", key, Origin("--set")) from None
    return parts, value


def _apply_override(data: SourceMap, parts: list[str], value: Any) -> None:
    origin = Origin("--set")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = SourceMap(origin=origin)
            node[part] = child
            node.origins[part] = origin
        elif not isinstance(child, dict):
            raise ConfigError("is not a mapping, cannot set a key below it",
                              ".".join(parts[: i + 1]), origin)
        else:  # a YAML alias shares the mapping with another key: change a copy
            child = _copy_map(child)
            node[part] = child
        node = child
    if isinstance(value, dict):
        value = _as_sourcemap(value, origin)
    node[parts[-1]] = value
    if isinstance(node, SourceMap):
        node.origins[parts[-1]] = origin


def _copy_map(m: dict) -> SourceMap:
    out = SourceMap(m, origin=getattr(m, "origin", None))
    out.origins = dict(getattr(m, "origins", {}))
    return out


def _origin_for(data: SourceMap, dotted: str) -> Origin | None:
    node: Any = data
    origin = data.origin
    for part in dotted.split("."):
        if not isinstance(node, SourceMap) or part not in node:
            return origin
        origin = node.origin_of(part)
        node = node[part]
    return origin


def load_config(source: str | os.PathLike | dict, overrides: list[str] | tuple[str, ...] = (),
                drive_file: str | os.PathLike | None = None) -> RunConfig:
    """Load a scenario/drive YAML file (or a mapping) with includes and ``--set`` overrides.

    ``drive_file`` (``hil run --drive``) replaces the scenario's own ``include:`` list: the
    drive, plant, robot and safety sections come from that file, and the scenario's own keys
    (a contact object, say) still apply on top.
    """
    if isinstance(source, dict):
        data = _as_sourcemap(source, Origin("<dict>"))
    elif isinstance(source, str) and not source.strip():
        raise ConfigError("no config file given (empty path)", origin=Origin("''"))
    else:
        data = _read_with_includes(Path(source), replace_includes=drive_file)
    overridden = []
    for text in overrides:
        parts, value = parse_override(text)
        _apply_override(data, parts, value)
        overridden.append(".".join(parts))
    cfg = build(RunConfig, data)

    def origin_of(key: str) -> Origin | None:
        # a check on a section that a --set changed below it points at --set
        if any(o == key or o.startswith(key + ".") for o in overridden):
            return Origin("--set")
        return _origin_for(data, key)

    validate(cfg, origin_of)
    return cfg


def validate(cfg: RunConfig, origin_of=lambda key: None) -> None:
    """Checks that span several keys: the name, run length, Nyquist, the reference inside the
    soft limits, delays never negative, buffer sizes, traces, the drive, memory.

    A check on a combination of keys blames the one a ``--set`` changed, else the first.
    """
    ts = cfg.sample_time_s
    nyquist = math.pi / ts

    def fail(key: str, msg: str) -> None:
        raise ConfigError(msg, key, origin_of(key))

    def blame(*keys: str) -> str:
        for k in keys:
            o = origin_of(k)
            if o is not None and o.file == "--set":
                return k
        return keys[0]

    _check_name(cfg.name, fail)
    if cfg.duration_s < ts:
        fail(blame("duration_s", "sample_time_s"), f"must be at least one sample time ({ts} s)")
    if cfg.duration_s / ts > MAX_CYCLES:
        fail(blame("duration_s", "sample_time_s"),
             f"{cfg.duration_s:g} s at {ts:g} s per cycle is {cfg.duration_s / ts:.3g} cycles, "
             f"more than 2^40")
    for key, value in (("controller.cdob_cutoff_rad_s", cfg.controller.cdob_cutoff_rad_s),
                       ("robot.velocity_cutoff_rad_s", cfg.robot.velocity_cutoff_rad_s),
                       ("robot.dob_cutoff_rad_s", cfg.robot.dob_cutoff_rad_s)):
        if value >= nyquist:
            fail(blame(key, "sample_time_s"), f"cutoff {value} rad/s is at or above the Nyquist "
                                              f"rate pi/Ts = {nyquist:.1f} rad/s")
    t_end = (cfg.cycles - 1) * ts  # the last cycle's send time
    link = cfg.link
    if link.round_trip is not None and (link.forward is not None or link.backward is not None):
        fail("link.round_trip", "give either round_trip or forward/backward, not both")
    if link.round_trip is None and (link.forward is None) != (link.backward is None):
        fail("link.forward", "forward and backward must be given together")
    one_way_max = 0.0
    for name in ("round_trip", "forward", "backward"):
        prof = getattr(link, name)
        if prof is None:
            continue
        key = f"link.{name}"
        if prof.kind == "sine" and prof.frequency_hz >= 0.5 / ts:
            fail(blame(f"{key}.frequency_hz", "sample_time_s"), _above_nyquist(prof.frequency_hz, ts))
        lo, hi = profile_bounds(prof, key, origin_of)
        if lo < 0.0:
            fail(key, f"delay goes below zero (minimum {lo:.4g} s); a delay must be >= 0 at all times")
        one_way = hi / 2.0 if name == "round_trip" else hi
        if one_way > link.max_delay_s:
            fail(blame("link.max_delay_s", key), f"one-way delay reaches {one_way:.4g} s, above "
                                                 f"max_delay_s = {link.max_delay_s} s")
        one_way_max = max(one_way_max, one_way)
        if prof.kind == "trace" and prof.extend != "hold":
            _check_trace_covers(prof, key, t_end, fail, blame, origin_of)
    if one_way_max + 4.0 * link.jitter_s > link.max_delay_s:
        fail(blame("link.jitter_s", "link.max_delay_s"),
             f"one-way delay {one_way_max:.4g} s + 4 x jitter_s = "
             f"{one_way_max + 4.0 * link.jitter_s:.4g} s, above max_delay_s = {link.max_delay_s} s")
    _check_transport(cfg, fail)
    est = cfg.estimator
    if est.max_lag_s <= est.min_lag_s:
        fail(blame("estimator.max_lag_s", "estimator.min_lag_s"),
             f"must be above min_lag_s ({est.min_lag_s} s)")
    if est.window_s < 3 * ts:
        fail(blame("estimator.window_s", "sample_time_s"), f"must cover at least 3 samples ({3 * ts} s)")
    c = cfg.controller
    if c.smith_delay_s > c.history_s:
        fail(blame("controller.smith_delay_s", "controller.history_s"),
             f"exceeds controller.history_s ({c.history_s} s)")
    if est.max_lag_s > c.history_s:
        fail(blame("estimator.max_lag_s", "controller.history_s"),
             f"exceeds controller.history_s ({c.history_s} s)")
    s = cfg.safety
    if s.min_position_m >= s.max_position_m:
        fail(blame("safety.max_position_m", "safety.min_position_m"),
             f"must be above safety.min_position_m ({s.min_position_m} m)")
    x0 = cfg.plant.initial_position_m
    if not s.min_position_m < x0 < s.max_position_m:
        fail(blame("plant.initial_position_m", "safety.min_position_m", "safety.max_position_m"),
             "starts outside the soft position limits")
    _check_reference(cfg, t_end, fail, blame)
    check_contact(cfg.plant.contact, "plant.contact", ts, fail)
    _check_drive(cfg, fail, blame)
    _check_memory(cfg, fail, blame)


def check_contact(c: ContactConfig, key: str, ts: float, fail) -> None:
    """The contact profile: path times not decreasing, the motion below the Nyquist
    frequency of the period ``ts`` [s]; ``fail(key, message)`` for the first problem."""
    times = [p.t_s for p in c.path]
    for i in range(1, len(times)):
        if times[i] < times[i - 1]:
            fail(f"{key}.path[{i}].t_s", f"must not be earlier than the point before it "
                                         f"({times[i - 1]:g} s)")
    if c.motion_amplitude_m > 0.0 and c.motion_frequency_hz >= 0.5 / ts:
        fail(f"{key}.motion_frequency_hz", _above_nyquist(c.motion_frequency_hz, ts))


def _check_transport(cfg: RunConfig, fail) -> None:
    """A real link: a robot address, the wall clock, a key off loopback."""
    link = cfg.link
    if link.transport == "emulated":
        return
    from hil.link.endpoints import check_link_address
    from hil.link.protocol import KeyError_, read_key_file
    from hil.link.udp import AddressError

    form = "udp://HOST:PORT" if link.transport == "udp" else "zenoh+tcp://HOST:PORT[/PREFIX]"
    if not link.robot:
        fail("link.robot", f"link.transport {link.transport} needs the robot node's address, "
                           f"{form} (hil robot ROBOT.yaml --listen {form})")
    if cfg.clock != "realtime":
        fail("clock", f"link.transport {link.transport} runs on the wall clock: set clock: "
                      f"realtime (or hil run --realtime)")
    if link.transport == "zenoh":
        import importlib.util

        if importlib.util.find_spec("zenoh") is None:
            fail("link.transport", "zenoh needs eclipse-zenoh: pip install 'smith-hil[zenoh]'")
    psk = b""
    try:
        psk = read_key_file(link.key_file) if link.key_file else b""
    except KeyError_ as exc:
        fail("link.key_file", str(exc))
    for key in ("robot", "bind") if link.transport == "udp" else ("robot",):
        try:
            check_link_address(getattr(link, key), psk, f"link.{key}", link.transport)
        except AddressError as exc:
            fail(f"link.{key}", str(exc))


def _above_nyquist(frequency_hz: float, ts: float) -> str:
    return (f"{frequency_hz:g} Hz is at or above the Nyquist frequency 1/(2 Ts) = "
            f"{0.5 / ts:g} Hz")


# A plain file-name component: the default recording path is runs/NAME-TIME.
_NAME_RE = re.compile(r"[A-Za-z0-9._+-]{1,100}")


def _check_name(name: str, fail) -> None:
    if not _NAME_RE.fullmatch(name) or ".." in name:
        fail("name", f"must be a plain file name of 1-100 letters, digits and . _ - + "
                     f"(no '/', no '..'), got {_describe(name)}")


# --------------------------------------------------------------------------------------------
# The reference trajectory
# --------------------------------------------------------------------------------------------


def _sin_range(a0: float, a1: float) -> tuple[float, float]:
    """Lowest and highest sin(a) for a in [a0, a1]."""
    if a1 - a0 >= 2.0 * math.pi:
        return -1.0, 1.0
    vals = [math.sin(a0), math.sin(a1)]
    two_pi = 2.0 * math.pi
    if math.floor((a1 - math.pi / 2) / two_pi) >= math.ceil((a0 - math.pi / 2) / two_pi):
        vals.append(1.0)
    if math.floor((a1 + math.pi / 2) / two_pi) >= math.ceil((a0 + math.pi / 2) / two_pi):
        vals.append(-1.0)
    return min(vals), max(vals)


def reference_bounds(traj: TrajectoryConfig, t_end: float) -> tuple[float, float]:
    """Lowest and highest x_ref [m] of :func:`hil.trajectory.reference` over t in [0, t_end] s."""
    off, amp = traj.offset_m, traj.amplitude_m
    if traj.kind == "hold":
        return off, off
    if traj.kind == "step":
        vals = ([off] if traj.step_time_s > 0.0 else []) + \
            ([off + amp] if traj.step_time_s <= t_end else [])
        return min(vals), max(vals)
    end = min(t_end, traj.hold_after_s) if traj.kind == "sine_then_hold" else t_end
    w = 2.0 * math.pi * traj.frequency_hz
    lo, hi = _sin_range(traj.phase_rad, w * end + traj.phase_rad)
    a, b = off + amp * lo, off + amp * hi
    return min(a, b), max(a, b)


def _check_reference(cfg: RunConfig, t_end: float, fail, blame) -> None:
    tr, s = cfg.trajectory, cfg.safety
    if tr.kind in ("sine", "sine_then_hold") and tr.frequency_hz >= 0.5 / cfg.sample_time_s:
        fail(blame("trajectory.frequency_hz", "sample_time_s"),
             _above_nyquist(tr.frequency_hz, cfg.sample_time_s))
    lo, hi = reference_bounds(tr, t_end)
    if lo >= s.min_position_m and hi <= s.max_position_m:
        return
    x, limit_key = (lo, "safety.min_position_m") if lo < s.min_position_m \
        else (hi, "safety.max_position_m")
    inside = s.min_position_m <= tr.offset_m <= s.max_position_m
    key = "trajectory.amplitude_m" if inside and tr.kind != "hold" else "trajectory.offset_m"
    fail(blame(key, limit_key), f"the reference reaches {x:.6g} m, outside the soft limits "
                                f"[{s.min_position_m:g}, {s.max_position_m:g}] m (safety)")


# --------------------------------------------------------------------------------------------
# The drive
# --------------------------------------------------------------------------------------------

#: pyserial URL handlers that open a port and write no file (plain device paths are allowed too)
SAFE_URL_HANDLERS = ("socket", "rfc2217", "loop", "hwgrep")
#: python-can interfaces whose channel is a pyserial port or URL
SERIAL_BUS_INTERFACES = ("slcan", "serial", "robotell")
#: the project's own python-can interface (an entry point; listed even when not installed)
OWN_BUS_INTERFACES = {"hilsync": ("virtual_servo.syncbus", "SyncBus")}


def virtual_servo_eds() -> str:
    """The virtual servo's EDS (package data of ``virtual_servo``): a canopen drive's
    ``drive.eds`` when its file names none."""
    spec = importlib.util.find_spec("virtual_servo")
    assert spec is not None and spec.submodule_search_locations  # a package of this project
    return os.path.join(spec.submodule_search_locations[0], "virtual_servo.eds")
#: bus keywords an interface reads from ``**kwargs`` in a way its source scan cannot see
EXTRA_BUS_OPTIONS = {"pcan": {"f_clock_mhz"}}


def check_port(port: str, allowed: tuple = ()) -> None:
    """Raise ValueError unless ``port`` is a device path or a pyserial URL that writes no file.

    ``allowed`` names further URL handlers (``spy``, ``alt``, ...) the user opted in to.
    """
    if not port.strip():
        raise ValueError("is empty; give a device path or a URL such as socket://HOST:PORT")
    if "://" not in port:
        if os.path.isfile(port):
            raise ValueError(f"{port!r} is a regular file, not a serial device")
        return
    scheme, _, rest = port.partition("://")
    if scheme in allowed:
        return
    if scheme not in SAFE_URL_HANDLERS:
        raise ValueError(f"URL handler {scheme}:// is not allowed by default (it may write files "
                         f"or open arbitrary devices); allowed: plain device paths, "
                         f"{', '.join(h + '://' for h in SAFE_URL_HANDLERS)}; opt in with "
                         f"drive.allow_url_handlers: [{scheme}]")
    if re.search(r"[?&]file=", rest):
        raise ValueError(f"a file= option in a {scheme}:// URL is not allowed")


def bus_interfaces() -> list[str]:
    """The python-can interface names a bus may use (python-can's and this project's)."""
    import can

    return sorted(set(can.VALID_INTERFACES) | set(OWN_BUS_INTERFACES))


def bus_option_names(interface: str) -> set[str] | None:
    """Keywords the bus class of a python-can ``interface`` accepts, or None where it cannot be
    inspected (a class that fails to import or has no Python source).

    The class's ``__init__`` parameters up to ``can.BusABC``, keys its source reads from
    ``**kwargs``, and the keywords ``can.Bus`` itself understands (bit timing, fd, state).
    """
    import importlib
    import inspect

    import can
    import can.typechecking as tc
    from can.interfaces import BACKENDS

    entry = BACKENDS.get(interface) or OWN_BUS_INTERFACES.get(interface)
    if entry is None:
        return None
    try:
        cls = getattr(importlib.import_module(entry[0]), entry[1])
    except Exception:  # noqa: BLE001 (a vendor library missing: opening the bus will say so)
        return None
    names = {"config_context", "state", "fd", "timing", "data_bitrate", "receive_own_messages",
             "can_filters"} | set(tc.BitTimingDict.__annotations__) \
        | set(tc.BitTimingFdDict.__annotations__) | EXTRA_BUS_OPTIONS.get(interface, set())
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None or klass is object:
            continue
        try:
            params = list(inspect.signature(init).parameters.values())[1:]
        except (TypeError, ValueError):
            return None
        var_kw = None
        for prm in params:
            if prm.kind in (prm.POSITIONAL_OR_KEYWORD, prm.KEYWORD_ONLY):
                names.add(prm.name)
            elif prm.kind is prm.VAR_KEYWORD:
                var_kw = prm.name
        if var_kw and klass is not can.BusABC:
            try:
                src = inspect.getsource(init)
            except (OSError, TypeError):
                return None
            kw = re.escape(var_kw)
            for m in re.finditer(rf"""\b{kw}\s*(?:\.(?:get|pop|setdefault)\(|\[)\s*["'](\w+)["']"""
                                 rf"""|["'](\w+)["']\s+(?:not\s+)?in\s+{kw}\b""", src):
                names.add(m.group(1) or m.group(2))
        if klass is can.BusABC:
            break
    return names


def _check_drive(cfg: RunConfig, fail, blame) -> None:
    d = cfg.drive
    for i, handler in enumerate(d.allow_url_handlers):
        if not re.fullmatch(r"[a-z][a-z0-9_]*", handler):
            fail(f"drive.allow_url_handlers[{i}]",
                 f"must be a pyserial URL handler name such as spy, got {_describe(handler)}")
    if d.kind == "serial":
        try:
            check_port(d.port, d.allow_url_handlers)
        except ValueError as exc:
            fail("drive.port", str(exc))
    if d.kind == "canopen":
        _check_bus(d.bus, d.allow_url_handlers, fail)
        if d.eds:
            if not os.path.exists(d.eds):
                fail("drive.eds", f"EDS file not found: {d.eds}")
            if not os.path.isfile(d.eds):
                fail("drive.eds", f"not a regular file: {d.eds}")
    if d.kind in ("canopen", "serial"):
        from drivers.protocol.drive import check_heartbeat_times

        try:
            check_heartbeat_times(d.heartbeat_period_s, d.heartbeat_timeout_s)
        except ValueError as exc:
            fail(blame("drive.heartbeat_timeout_s", "drive.heartbeat_period_s"), str(exc))
        s = cfg.safety
        counts = max(abs(s.min_position_m), abs(s.max_position_m)) * d.counts_per_m
        if counts > INT32_MAX:
            fail(blame("drive.counts_per_m", "safety.max_position_m", "safety.min_position_m"),
                 f"the soft limits are {counts:.3g} counts, beyond the drive's 32-bit position")


def _check_bus(bus: BusConfig, allowed: tuple, fail) -> None:
    if not bus.interface:
        fail("drive.bus.interface", "a canopen drive needs a python-can interface")
    known = bus_interfaces()
    if bus.interface not in known:
        near = difflib.get_close_matches(bus.interface, known, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        fail("drive.bus.interface", f"unknown python-can interface {bus.interface!r}{hint} "
                                    f"(known: {', '.join(known)})")
    if bus.interface in SERIAL_BUS_INTERFACES:
        try:
            check_port(bus.channel, allowed)
        except ValueError as exc:
            fail("drive.bus.channel", str(exc))
    for name in ("interface", "channel", "bitrate"):
        if name in bus.options:
            fail(f"drive.bus.options.{name}", f"set drive.bus.{name}, not an option")
    if not bus.options:
        return
    valid = bus_option_names(bus.interface)
    if valid is None:
        return
    for name in bus.options:
        if name not in valid:
            near = difflib.get_close_matches(str(name), sorted(valid), n=1, cutoff=0.6)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            fail(f"drive.bus.options.{name}",
                 f"not an option of the python-can {bus.interface!r} bus{hint} "
                 f"(valid: {', '.join(sorted(valid))})")


# --------------------------------------------------------------------------------------------
# Memory
# --------------------------------------------------------------------------------------------


def memory_budget() -> int:
    """Bytes [B] a run may allocate: min(4 GiB, half the physical memory)."""
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        phys = 8 * 2**30
    return int(min(4 * 2**30, phys // 2))


def memory_estimate(cfg: RunConfig) -> dict[str, float]:
    """Bytes [B] of the buffers a run allocates, by the key that sizes them (approximate).

    Counts what the spans of history, delays, estimator window and lags fix at the sample
    time; what grows with ``duration_s`` is streamed by the run and not counted.
    """
    ts = cfg.sample_time_s
    c, e, link = cfg.controller, cfg.estimator, cfg.link
    out: dict[str, float] = {}

    def add(key: str, nbytes: float) -> None:
        out[key] = out.get(key, 0.0) + nbytes

    add("controller.history_s", 16.0 * (c.history_s / ts + 2))  # x and v model history
    # two delay lines (payload 2 + 4 columns, arrival time, sequence number per slot) and the
    # loop's input ring (4 columns, room for a block and max_delay_s of history, doubled)
    slots = (link.max_delay_s + 6.0 * link.jitter_s) / ts + 8
    add("link.jitter_s" if 6.0 * link.jitter_s > link.max_delay_s else "link.max_delay_s",
        80.0 * slots)
    add("link.max_delay_s", 64.0 * (link.max_delay_s / ts + 4097))
    # mirrors hil.session.needs_estimator
    if (c.kind == "smith_adaptive" and c.delay_source in ("correlation", "fused")) or e.observe:
        window = e.window_s / ts
        lags = e.max_lag_s / ts
        n_lags = lags - e.min_lag_s / ts + 1
        add("estimator.window_s", 8.0 * 4.0 * (window + 1))  # u and y windows, doubled rings
        add("estimator.max_lag_s", 8.0 * (8.0 * (lags + 1) + 2.0 * n_lags + n_lags / 32))
    add("estimator.accept_delay_s", 8.0 * (e.accept_delay_s / ts + 1))
    median_s = getattr(e, "median_s", 0.0)
    if median_s:
        add("estimator.median_s", 16.0 * (median_s / ts + 1))
    return out


def _check_memory(cfg: RunConfig, fail, blame) -> None:
    parts = memory_estimate(cfg)
    total = sum(parts.values())
    budget = memory_budget()
    if total <= budget:
        return
    key = max(parts, key=parts.__getitem__)
    fail(blame(key, "sample_time_s"),
         f"the run would allocate about {total / 2**30:.3g} GiB, above the budget of "
         f"{budget / 2**30:.3g} GiB (min(4 GiB, half the RAM)); {key} = {_span_of(cfg, key):g} s "
         f"at sample_time_s = {cfg.sample_time_s:g} s takes {parts[key] / 2**30:.3g} GiB of it")


def _span_of(cfg: RunConfig, key: str) -> float:
    section, _, name = key.partition(".")
    return getattr(getattr(cfg, section), name)


# --------------------------------------------------------------------------------------------
# Delay profiles and trace files
# --------------------------------------------------------------------------------------------


def profile_bounds(prof: DelayProfileConfig, key: str = "",
                   origin_of=lambda key: None) -> tuple[float, float]:
    """Lowest and highest delay [s] the profile ever takes (round trip for trace files)."""
    if prof.kind == "constant":
        return prof.delay_s, prof.delay_s
    if prof.kind == "step":
        return min(prof.delay_s, prof.after_s), max(prof.delay_s, prof.after_s)
    if prof.kind == "sine":
        return prof.offset_s - prof.amplitude_s, prof.offset_s + prof.amplitude_s
    table = read_trace(prof.file, f"{key}.file", origin_of(f"{key}.file"))
    rtt = table["forward"] + table["backward"] if "forward" in table else table["rtt"]
    lo = min(min(table.get("forward", rtt)), min(table.get("backward", rtt)), min(rtt))
    return float(lo), float(max(rtt))


def _check_trace_covers(prof: DelayProfileConfig, key: str, t_end: float, fail, blame,
                        origin_of) -> None:
    t = read_trace(prof.file, f"{key}.file", origin_of(f"{key}.file"))["t"]
    t0, t1 = float(t[0]), float(t[-1])
    if t0 <= 0.0 and t1 + 1e-9 * max(1.0, t_end) >= t_end:
        return
    fail(blame(f"{key}.file", "duration_s"),
         f"the trace covers t = {t0:g}..{t1:g} s, the run sends from t = 0 to {t_end:g} s; give a "
         f"trace that covers the run, or set {key}.extend: hold to hold its first and last values")


_TRACE_HEADERS = (["t", "rtt"], ["t", "forward", "backward"])
_TRACE_CACHE: dict[tuple, dict] = {}
_TRACE_CACHE_SIZE = 4
_STRICT_NUMBER = re.compile(r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


def read_trace(path: str, key: str = "link.round_trip.file", origin: Origin | None = None) -> dict:
    """Read a delay trace CSV: columns ``t,rtt`` or ``t,forward,backward`` [s], t increasing.

    Lines starting with ``#`` and blank lines are skipped; errors name the file's real line.
    Returns ``{column: read-only float array}``. A file is parsed once: the table is cached by
    (resolved path, size, mtime, inode), so the check and the run share one read.
    """
    if not path:
        raise ConfigError("a trace profile needs file: PATH", key, origin)
    try:
        st = os.stat(path)
        ident = (os.path.realpath(path), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    except OSError:
        ident = None
    if ident is not None and ident in _TRACE_CACHE:
        return dict(_TRACE_CACHE[ident])
    try:
        raw = read_bytes(path, MAX_TRACE_BYTES, what="trace file")
        text = decode_utf8(raw, path, what="trace file")
    except SourceError as exc:
        raise ConfigError(f"trace file {exc}", key, origin) from None
    table = _parse_trace(raw, text, path, key, origin)
    for col in table.values():
        col.setflags(write=False)
    if ident is not None:
        while len(_TRACE_CACHE) >= _TRACE_CACHE_SIZE:
            _TRACE_CACHE.pop(next(iter(_TRACE_CACHE)))
        _TRACE_CACHE[ident] = table
    return dict(table)


def _parse_trace(raw: bytes, text: str, path: str, key: str, origin: Origin | None) -> dict:
    """The columns of a trace: numpy parses ``raw`` once; ``text`` (the same, decoded) finds
    the header and, on an error only, the file line to name."""
    import numpy as np

    def bad(msg: str, line: int | None = None) -> ConfigError:
        where = f"trace file {path}" + (f" line {line}" if line is not None else "")
        return ConfigError(f"{where}: {msg}", key, origin)

    text = text.lstrip("\ufeff")
    header_at = None  # 0-based line of the header
    for i, line in enumerate(_head_lines(text)):
        if line.strip() and not line.lstrip().startswith("#"):
            header_at = i
            break
    if header_at is None:
        raise bad("is empty")
    header = [h.strip() for h in line.split(",")]
    if header not in _TRACE_HEADERS:
        raise bad(f"header must be 't,rtt' or 't,forward,backward', got {','.join(header)!r}",
                  header_at + 1)
    data = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "input contained no data": comments only
        try:
            data = np.loadtxt(io.BytesIO(raw), delimiter=",", comments="#", ndmin=2,
                              dtype=float, skiprows=header_at + 1, encoding="utf-8")
        except ValueError:
            _find_bad_trace_line(text, header_at, len(header), bad)  # raises
    if data.shape[0] == 0:
        raise bad("has no data rows")
    if data.shape[1] != len(header):
        _find_bad_trace_line(text, header_at, len(header), bad)
    finite = np.isfinite(data).all(axis=1)
    if not finite.all():
        raise bad("non-finite value", _data_line(text, header_at, int(np.argmin(finite))))
    t = data[:, 0]
    if t.size > 1:
        step = np.diff(t)
        if (step <= 0).any():
            row = int(np.argmax(step <= 0)) + 1
            raise bad("column t must be strictly increasing (unsorted)",
                      _data_line(text, header_at, row))
    return {h: np.ascontiguousarray(data[:, i]) for i, h in enumerate(header)}


def _head_lines(text: str):
    """The lines of ``text`` one by one, without splitting all of it."""
    pos = 0
    while pos <= len(text):
        end = text.find("\n", pos)
        if end < 0:
            yield text[pos:]
            return
        yield text[pos:end]
        pos = end + 1


def _data_rows(text: str, header_at: int):
    """(1-based file line, text without a trailing comment) of each data row."""
    for i, line in enumerate(_head_lines(text)):
        content = line.split("#", 1)[0].strip()
        if i > header_at and content:
            yield i + 1, content


def _data_line(text: str, header_at: int, row: int) -> int:
    """The 1-based file line of data row ``row`` (0-based)."""
    for n, (line, _) in enumerate(_data_rows(text, header_at)):
        if n == row:
            return line
    return 0


def _find_bad_trace_line(text: str, header_at: int, ncols: int, bad) -> NoReturn:
    """Raise for the first data row that is not ``ncols`` strict numbers (no '_', no hex)."""
    for line, content in _data_rows(text, header_at):
        fields = [f.strip() for f in content.split(",")]
        if len(fields) != ncols:
            raise bad(f"expected {ncols} columns, got {len(fields)}", line)
        for f in fields:
            if not _STRICT_NUMBER.fullmatch(f) and f.lower().lstrip("+-") not in (
                    "inf", "infinity", "nan"):
                raise bad(f"not a number: {f!r}", line)
    raise bad("cannot be read as numbers")
