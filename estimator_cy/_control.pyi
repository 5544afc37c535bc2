"""Type stub for the compiled controller kernels (SI units: m, s, N, kg, rad/s)."""
import enum

import numpy as np
import numpy.typing as npt
from typing_extensions import disjoint_base

class ControllerKind(enum.IntEnum):
    """MasterSide.kind (``cpdef enum`` of the .pxd)."""
    KIND_NONE = 0
    KIND_SMITH = 1
    KIND_CDOB = 2
    KIND_SMITH_ADAPTIVE = 3
    KIND_CDOB_TV = 4

KIND_NONE: int
KIND_SMITH: int
KIND_CDOB: int
KIND_SMITH_ADAPTIVE: int
KIND_CDOB_TV: int
CDOB_TV_CUTOFF_RAD_S: float
KINDS: dict[str, int]

def lpf_coefficient(cutoff_rad_s: float, ts: float) -> float:
    """a = g Ts / (1 + g Ts) of the first-order low-pass y_k = y_{k-1} + a (x_k - y_{k-1})."""

@disjoint_base
class LowPass:
    a: float
    y: float
    def __init__(self, cutoff_rad_s: float, ts: float, y0: float = ...) -> None: ...
    def step(self, x: float) -> float: ...

@disjoint_base
class RobotSide:
    """Pseudo-derivative velocity v [m/s], DOB output f_dis [N], RFOB estimate f_ext_est [N]."""
    ts: float
    mn: float
    gv: float
    gd: float
    dob_enabled: bool
    v: float
    z: float
    f_prev: float
    f_dis: float
    f_ext_est: float
    gap: int  # missed cycles before the next measurement
    rfob_bias: float  # identified idle disturbance: constant bias [N]
    rfob_ripple: float  # position ripple amplitude [N]
    rfob_period: float  # ripple period [m]
    rfob_viscous: float  # [N s/m]
    av: float  # velocity low-pass coefficient
    ad: float  # DOB low-pass coefficient
    x_prev: float  # last measured position [m]
    def __init__(self, ts: float, mass_kg: float, velocity_cutoff_rad_s: float,
                 dob_cutoff_rad_s: float, dob_enabled: bool = ..., rfob_bias_N: float = ...,
                 rfob_ripple_N: float = ..., rfob_ripple_period_m: float = ...,
                 rfob_viscous_Ns_per_m: float = ...) -> None: ...
    def reset(self) -> None: ...
    def py_measure(self, x: float) -> None: ...
    def py_actuate(self, u_d: float, force_limit: float = ...) -> float: ...
    def py_step(self, x: float, u_d: float, force_limit: float = ...) -> float:
        """measure(x [m]) then actuate(u_d [N]); returns the applied force [N]."""

@disjoint_base
class MasterSide:
    """PD on a delay-compensated prediction; kind 0 none, 1 smith, 2 cdob, 3 smith_adaptive."""
    kind: int
    x_pred: float
    v_pred: float
    d_cdob: float
    u: float  # [N], 0 when the computed output was non-finite
    u_finite: bool  # False when this step's output was nan/inf (and replaced by 0)
    u_f: float
    y_f: float
    dither: float
    dv_est: float
    hp_a: float  # cdob_tv: low-pass coefficient of the high-pass on the compensation
    ts: float  # [s]
    mn: float  # nominal mass [kg]
    kp: float
    kv: float
    gc: float  # CDOB cutoff [rad/s]
    gv: float  # velocity filter cutoff [rad/s]
    match_velocity_filter: bool
    ac: float  # CDOB low-pass coefficient
    av: float  # velocity low-pass coefficient
    x_m: float  # Smith model position [m]
    v_m: float  # Smith model velocity [m/s]
    zc: float
    ufp: float
    um: float
    uf: float
    x_d: float  # [m]
    v_d: float  # [m/s]
    u_prev: float  # [N]
    u_prev2: float  # [N]
    dither_std: float  # [N]
    drift_a: float  # drift low-pass coefficient (0: off)
    hx1: float  # cdob_tv high-pass states
    hx2: float
    hv1: float
    hv2: float
    hold_stale_feedback: bool  # y_f keeps its last fresh value while the feedback is held
    feedback_stale: bool  # this step's x_fb, v_fb were exactly the last step's (held)
    ho_a: float  # handover offset decay coefficient (0: a kind switch is a step)
    ho_x: float  # handover offset on the position prediction [m]
    ho_v: float  # handover offset on the velocity prediction [m/s]
    last_kind: int  # the kind of the last step
    ho_active: bool  # a handover offset has been set
    def __init__(self, kind: int, ts: float, mass_kg: float, kp: float, kv: float,
                 cdob_cutoff_rad_s: float, history_s: float, velocity_cutoff_rad_s: float = ...,
                 match_velocity_filter: bool = ..., dither_N: float = ...,
                 seed: int = ...,
                 drift_cutoff_rad_s: float = ...,
                 hold_stale_feedback: bool = ..., handover_s: float = ...) -> None: ...
    def reset(self) -> None: ...
    def model_history(self, delay_s: float) -> tuple[float, float]:
        """(x_m [m], v_m [m/s]) of the Smith model ``delay_s`` ago, interpolated."""
    def py_step(self, x_fb: float, v_fb: float, x_ref: float, v_ref: float,
                delay_s: float) -> float:
        """One step; returns u [N]."""
    def py_hold(self, cycles: int) -> None:
        """Advance the models over missed cycles with u held."""

@disjoint_base
class DelayShaper:
    """Hold and rate-limit a raw delay estimate [s]; optionally add the feedback's age [s]."""
    value: float  # shaped arrival-time round trip [s]
    target: float
    output: float  # last returned delay: value + current feedback age [s]
    confidence: float  # share of recent cycles with an accepted estimate [0, 1]
    age_window: int
    ts: float  # [s]
    max_step: float  # largest change of the value per cycle [s]
    lo: float  # [s]
    hi: float  # [s]
    age_head: int
    age_sum: float  # sum of the feedback ages in the window [s]
    conf_a: float  # confidence low-pass coefficient
    initial_confidence: float
    hold_after: int  # cycles without an accepted estimate after which the target is dropped (0: never)
    idle: int  # cycles since the last accepted estimate
    def __init__(self, initial_s: float, max_rate_s_per_s: float, ts: float, lo: float = ...,
                 hi: float = ..., age_window: int = ..., confidence_tau_s: float = ...,
                 initial_confidence: float = ..., hold_after_s: float = ...) -> None: ...
    def reset(self) -> None: ...
    def py_update(self, raw: float, accept: bool = ..., age_s: float = ...) -> float: ...
    def update_many(self, raw: npt.ArrayLike, accept: npt.ArrayLike | None = ...,
                    age_s: npt.ArrayLike | None = ...) -> npt.NDArray[np.float64]: ...
