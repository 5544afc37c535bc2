"""Bilateral teleoperation and remote force control under delay: configuration, loop, metrics.

Two axes (master ``m`` with the operator, slave ``s`` with the environment), each a drive with
its own DOB and RFOB (``estimator_cy`` ``RobotSide``), the emulated link both ways
(``hil._cycle.DelayLine``), the controllers of ``docs/bilateral.md`` and the self-correcting
Smith predictor fed by the existing delay estimator and ``DelayShaper``. The loop talks to its
axes through the :class:`drivers.protocol.drive.Drive` API only (``sample``/``command``), so
the drives may be of any backend; the wiring lives in :mod:`hil.bilateral_session`.

Signs: ``f̂ = -RobotSide.f_ext_est`` is the force an axis exerts on what touches it, + along
+x. Units are SI throughout. The cycles run compiled (:mod:`hil._bilateral`, a few us per
cycle); the operator, the RLS and the history classes here are its state and its reference.
"""
from __future__ import annotations

import bisect
import itertools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np

from estimator_cy import RobotSide
from hil._bilateral import run_cycles
from hil._cycle import DelayLine
from hil.config import (
    ConfigError,
    ContactConfig,
    EstimatorConfig,
    LinkConfig,
    RealtimeConfig,
    RecordingConfig,
    RunConfig,
    _apply_override,
    _deep_merge,
    _origin_for,
    _read_with_includes,
    build,
    num,
    parse_override,
    validate,
)
from hil.link import one_way_delays
from hil.yamlsource import Origin, SourceMap

ARCHITECTURES = ("four_channel", "position_force", "force")
COMPENSATIONS = ("none", "cdob", "smith", "smith_adaptive")
#: the keys that make a scenario bilateral
BILATERAL_KEYS = ("drives", "operator", "bilateral")

#: samples.csv header of a bilateral run (documented in docs/bilateral.md)
COLUMNS = ("t", "x_h", "f_h", "x_m", "v_m", "x_s", "v_s", "x_m_rx", "x_s_rx", "x_s_pred",
           "f_hat_m", "f_hat_s", "f_hat_s_rx", "f_hat_s_pred", "f_env", "u_m", "u_s",
           "rtt_true", "rtt_est", "delay_used", "ke_hat", "penetration", "f_hat_m_rx")
COL = {name: i for i, name in enumerate(COLUMNS)}

# forward packet: x_m, v_m, f̂_m, u_s (force control), send time
FWD_WIDTH = 5
# backward packet: x_s, v_s, f̂_s, echoed signal, echoed send time, Ke, Be, x_e
BWD_WIDTH = 8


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


@dataclass(frozen=True)
class ForceReferenceConfig:
    """Remote force control: ramp to ``f_ref_N`` (+ toward the wall) from ``ramp_start_s``."""

    f_ref_N: float = num(5.0, unit="N")
    ramp_start_s: float = num(0.5, 0.0, unit="s")
    ramp_s: float = num(0.5, 0.0, unit="s")


@dataclass(frozen=True)
class BilateralControllerConfig:
    """Architecture, compensation and gains (docs/bilateral.md)."""

    architecture: Literal["four_channel", "position_force", "force"] = "four_channel"
    compensation: Literal["none", "cdob", "smith", "smith_adaptive"] = "none"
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
    data = _read_with_includes(path)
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
    _check_bilateral(cfg, data)
    # the link and the estimator are checked as a single-axis run's (on the master's axis,
    # whose Smith history is the scenario's bilateral.history_s)
    shared = {k: data[k] for k in ("link", "estimator") if k in data}
    shared["controller"] = {"history_s": cfg.bilateral.history_s}
    axes = [_axis_config(cfg, role, path.parent, _origin_for(data, f"drives.{role}"),
                         shared if role == "master" else {})
            for role in ("master", "slave")]
    _check_pair(axes[0], axes[1], _origin_for(data, "drives.slave"))
    _check_can_bus(axes[0], axes[1], _origin_for(data, "drives.slave"))
    if cfg.bilateral.compensation == "smith_adaptive" and cfg.bilateral.delay_source == \
            "correlation" and cfg.estimator.window_s > cfg.duration_s:
        raise ConfigError("longer than the run", "estimator.window_s",
                          _origin_for(data, "estimator"))
    return LoadedBilateral(cfg, axes[0], axes[1], str(path))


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
        env["contact"] = SourceMap({f: getattr(cfg.environment, f) for f in
                                    ("enabled", "position_m", "stiffness_N_per_m",
                                     "damping_Ns_per_m", "side")}, origin=own.origin)
        plant = SourceMap(origin=own.origin)
        plant["plant"] = env
        merged = _deep_merge(merged, plant)
    axis: RunConfig = build(RunConfig, merged)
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
            (dm.bus.interface, dm.bus.channel) == (ds.bus.interface, ds.bus.channel):
        raise ConfigError(f"the slave drive is node {ds.node_id} on {ds.bus.interface} "
                          f"{ds.bus.channel!r}, as the master: each drive needs its own node",
                          "drives.slave", origin)


def _can_bus_key(bus) -> tuple:
    """What makes two ``drive.bus`` sections one physical bus: interface and channel (and the
    server's host and port for socketcand)."""
    opts = dict(bus.options)
    extra = (str(opts.get("host", "")), str(opts.get("port", ""))) \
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
    """A serial port or URL compared case-insensitively for its scheme and host."""
    p = port.strip().rstrip("/")
    return p.lower() if "://" in p else os.path.normpath(p)


# --------------------------------------------------------------------------------------------
# Operator, force reference, environment model
# --------------------------------------------------------------------------------------------


def _operator_points(op: OperatorConfig) -> list[tuple[float, float]]:
    pts = [getattr(op, name) for name in ("approach", "contact", "push", "hold", "release")]
    return [(p.t_s, p.x_m) for p in pts if p is not None]


class Operator:
    """Scripted intention x_h(t) (piecewise linear from (0, x0), held after the last point)
    behind a hand impedance f_h = Kh (x_h - x_m) + Bh (v_h - v_m) [N] on the master."""

    def __init__(self, op: OperatorConfig, x0: float) -> None:
        self.kind = op.kind
        pts = [(0.0, x0), *_operator_points(op)]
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
    """f_ref(t) [N]: 0, a linear ramp from ramp_start_s over ramp_s, then f_ref_N."""
    if t < fr.ramp_start_s:
        return 0.0
    if fr.ramp_s <= 0 or t >= fr.ramp_start_s + fr.ramp_s:
        return fr.f_ref_N
    return fr.f_ref_N * (t - fr.ramp_start_s) / fr.ramp_s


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
        self.op = Operator(cfg.operator, self.x_m0)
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
        if c.slave_model == "contact" and c.compensation in ("smith", "smith_adaptive"):
            r = loaded.slave.robot
            self.model_robot = RobotSide(ts, r.mass_kg, r.velocity_cutoff_rad_s,
                                         r.dob_cutoff_rad_s, r.dob)
        self.rec = np.full((self.n, len(COLUMNS)), np.nan)
        self.first_valid_s = math.nan
        self.rows = 0

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> BilateralResult:
        """Step both axes, the link and the controllers to the end or a stop (the cycles in
        the compiled :func:`hil._bilateral.run_cycles`); the rows recorded so far stay in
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


def metrics(loaded: LoadedBilateral, rec: np.ndarray, d1: np.ndarray, d2: np.ndarray,
            settle_s: float = 1.0) -> dict:
    """run.json metrics of a bilateral recording (docs/bilateral.md)."""
    cfg = loaded.cfg
    ts = cfg.sample_time_s
    n = len(rec)
    out: dict = {"cycles": n, "simulated_s": n * ts}
    if n == 0:
        return out
    col = {name: rec[:, i] for name, i in COL.items()}
    k = np.arange(n)
    skip = int(settle_s / ts)
    sel = k >= skip
    # position error x_s(t) - x_m(t - T1(t))
    lag1 = np.clip(np.round(d1[:n] / ts).astype(int), 0, None)
    src = k - lag1
    ok = sel & (src >= 0)
    e_pos = np.full(n, np.nan)
    e_pos[ok] = col["x_s"][ok] - col["x_m"][src[ok]]
    force_control = cfg.bilateral.architecture == "force"  # the master holds: no tracking
    out["position_error_rms_m"] = None if force_control else _rms(e_pos)
    out["position_error_max_m"] = None if force_control else _max_abs(e_pos)
    f_env = col["f_env"]
    peak = _max_abs(f_env) or 0.0
    out["peak_contact_force_N"] = peak
    if cfg.bilateral.architecture == "force":
        fr = np.array([force_reference(cfg.bilateral.force_reference, t) for t in col["t"]])
        fr_end = cfg.bilateral.force_reference.ramp_start_s + cfg.bilateral.force_reference.ramp_s
        e_f = np.where(col["t"] >= fr_end + 1.0,
                       fr - cfg.environment.side * col["f_hat_s"], np.nan)
        peak = max(peak, abs(cfg.bilateral.force_reference.f_ref_N))
    else:
        lag2 = np.clip(np.round(d2[:n] / ts).astype(int), 0, None)
        src2 = k - lag2
        ok2 = sel & (src2 >= 0)
        e_f = np.full(n, np.nan)
        e_f[ok2] = col["f_hat_m"][ok2] + col["f_hat_s"][src2[ok2]]
    out["force_error_rms_N"] = _rms(e_f)
    out["force_error_max_N"] = _max_abs(e_f)
    rms_f = out["force_error_rms_N"]
    out["force_error_rel_peak"] = (rms_f / peak) if (rms_f is not None and peak > 0) else None
    out["max_penetration_m"] = float(np.nanmax(col["penetration"]))
    out["transparency"] = None
    env = cfg.environment
    if env.enabled and env.stiffness_N_per_m > 0 and cfg.bilateral.architecture != "force":
        contact = sel & (col["penetration"] > 0.0005)
        if contact.sum() > 50:
            xm, felt = col["x_m"][contact], -env.side * col["f_hat_m"][contact]
            a = np.vstack([xm, np.ones_like(xm)]).T
            slope = float(np.linalg.lstsq(a, felt, rcond=None)[0][0]) * env.side
            out["transparency"] = slope / env.stiffness_N_per_m
    est = col["rtt_est"]
    true = col["rtt_true"]
    both = np.isfinite(est) & np.isfinite(true)
    out["rtt_est_rmse_s"] = _rms(est[both] - true[both]) if both.any() else None
    both = np.isfinite(col["delay_used"]) & np.isfinite(true) & sel
    out["delay_used_rmse_s"] = _rms(col["delay_used"][both] - true[both]) if both.any() else None
    return out
