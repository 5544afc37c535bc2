"""Type stub for the compiled cycle: delay lines and the loop core (SI units)."""
import enum

import numpy as np
from typing_extensions import disjoint_base

from estimator_cy._control import DelayShaper, MasterSide, RobotSide
from hil.loop_params import LoopParams

COLUMNS: tuple[str, ...]  # the samples.csv header
EXTRA_COLUMNS: tuple[str, ...]  # diagnostics.csv columns
ALL_COLUMNS: tuple[str, ...]
REASONS: tuple[str, ...]  # estimator gate reasons, by code
ESTIMATOR_REASONS: tuple[str, ...]  # the estimator's own reason names, by code
STOP_REASONS: dict[int, str]
DELAY_SOURCES: dict[str, int]  # controller.delay_source -> LoopParams.delay_source
LOW_CONFIDENCE_POLICIES: dict[str, int]  # safety.low_confidence -> LoopParams.low_conf_policy

class StopCode(enum.IntEnum):
    """LoopCore.stop_code (``cpdef enum`` of the .pyx)."""
    STOP_NONE = 0
    STOP_POSITION = 1
    STOP_FOLLOWING = 2
    STOP_FORCE = 3
    STOP_CONFIDENCE = 4
    STOP_NONFINITE_POSITION = 5
    STOP_NONFINITE_REFERENCE = 6
    STOP_NONFINITE_FORCE = 7

STOP_NONE: int
STOP_POSITION: int
STOP_FOLLOWING: int
STOP_FORCE: int
STOP_CONFIDENCE: int
STOP_NONFINITE_POSITION: int  # nan/inf position from the drive
STOP_NONFINITE_REFERENCE: int  # nan/inf x_ref or v_ref
STOP_NONFINITE_FORCE: int  # nan/inf controller output (never applied as 0 N)

@disjoint_base
class DelayLine:
    """One direction of the emulated network; delivery never reorders."""
    @property
    def width(self) -> int: ...
    @property
    def jitter(self) -> float:
        """[s]"""
    @property
    def loss(self) -> float: ...
    @property
    def out(self) -> np.ndarray:
        """last delivered payload"""
    @property
    def out_seq(self) -> int: ...
    @property
    def sent(self) -> int: ...
    @property
    def lost(self) -> int: ...
    @property
    def dropped(self) -> int: ...
    @property
    def delivered(self) -> int: ...
    @property
    def overflow(self) -> int: ...
    def __init__(self, capacity: int, width: int, jitter_s: float = ...,
                 loss_probability: float = ..., seed: int = ...) -> None: ...
    def py_push(self, seq: int, t: float, delay: float, values) -> None:
        """Send a packet at t [s] that arrives at t + delay [s] (+ jitter)."""
    def py_receive(self, t: float) -> bool:
        """True when a new packet was delivered by t [s]."""
    @property
    def in_flight(self) -> int: ...

@disjoint_base
class LoopCore:
    """Robot side + network + master; ``cycle`` is the one definition of a cycle's order."""
    @property
    def robot(self) -> RobotSide: ...
    @property
    def master(self) -> MasterSide: ...
    @property
    def shaper(self) -> DelayShaper: ...
    @property
    def forward(self) -> DelayLine: ...
    @property
    def backward(self) -> DelayLine: ...
    @property
    def estimator(self) -> object: ...
    @property
    def params(self) -> LoopParams: ...
    @property
    def ts(self) -> float:
        """[s]"""
    source: object  # source(k0, k1) -> (k1 - k0, 4): x_ref [m], v_ref [m/s], fwd, bwd [s]
    @property
    def block(self) -> int:
        """cycles per refill of the input table"""
    @property
    def history(self) -> int:
        """cycles kept in the input table behind the current one"""
    @property
    def filled(self) -> int:
        """cycles [0, filled) have been taken from the source"""
    @property
    def rec(self) -> np.ndarray: ...
    @property
    def n(self) -> int: ...
    @property
    def k(self) -> int: ...
    @property
    def force_limit(self) -> float: ...
    @property
    def min_pos(self) -> float: ...
    @property
    def max_pos(self) -> float: ...
    @property
    def following_limit(self) -> float: ...
    @property
    def force_limit_cycles(self) -> int: ...
    @property
    def saturated_cycles(self) -> int: ...
    @property
    def stopped(self) -> bool: ...
    @property
    def stop_code(self) -> int: ...
    @property
    def delay_source(self) -> int: ...
    @property
    def adaptive(self) -> bool: ...
    @property
    def estimate(self) -> bool: ...
    @property
    def fixed_delay(self) -> float: ...
    @property
    def echo_fresh_cycles(self) -> int: ...
    @property
    def contact_threshold(self) -> float: ...
    @property
    def contact_a(self) -> float: ...
    @property
    def fext_filtered(self) -> float: ...
    @property
    def max_jump(self) -> float: ...
    @property
    def last_raw(self) -> float: ...
    @property
    def contact_hold(self) -> int: ...
    @property
    def contact_left(self) -> int: ...
    @property
    def window(self) -> int:
        """estimator window [cycles]"""
    @property
    def gap_margin(self) -> int: ...
    @property
    def low_conf_policy(self) -> int: ...
    @property
    def low_conf_cycles(self) -> int: ...
    @property
    def low_conf_count(self) -> int: ...
    @property
    def fallback_active(self) -> bool: ...
    @property
    def conf_armed(self) -> bool: ...
    @property
    def low_conf_below(self) -> float: ...
    @property
    def conf_hysteresis(self) -> float: ...
    @property
    def safe_start(self) -> bool:
        """smith_adaptive: the CDOB until the delay source is confirmed"""
    @property
    def start_active(self) -> bool:
        """the CDOB stands in for the Smith now (safe start or re-confirmation)"""
    @property
    def confirm_cycles(self) -> int: ...
    @property
    def confirm_count(self) -> int: ...
    @property
    def handover_k(self) -> int:
        """cycle of the first handover to the Smith, -1 before"""
    @property
    def handovers(self) -> int: ...
    @property
    def cdob_cycles(self) -> int:
        """cycles the CDOB stood in for the Smith (safe start and fallback)"""
    @property
    def fallbacks(self) -> int:
        """times the low-confidence policy fell back to the CDOB"""
    @property
    def u_d(self) -> float: ...
    @property
    def x_init(self) -> float: ...
    @property
    def applied_seq(self) -> int: ...
    @property
    def echo_seq(self) -> int: ...
    @property
    def echo_age(self) -> int: ...
    def __init__(self, robot, master, shaper, forward: DelayLine, backward: DelayLine,
                 estimator, source, rec: np.ndarray, params: LoopParams) -> None: ...
    def input_row(self, k: int) -> tuple[float, float, float, float]:
        """x_ref, v_ref, forward and backward delay of cycle k while it is in the table."""
    def cycle(self, x: float, f_ext_true: float, fresh: bool, lateness_s: float) -> float:
        """One cycle for sampled position x [m]; returns the force [N] for the next period."""
    def fill(self, k: int) -> None:
        """Make sure cycle k is in the input table."""
    def remote_cycle(self, new: bool, fb_x: float, fb_v: float, fb_fext: float,
                     echo_seq: float, rtt_s: float, f_applied: float, f_dis: float,
                     f_ext_true: float, fresh: bool, lateness_s: float) -> float:
        """The master node's cycle over a real link; returns the command u [N]."""
    @property
    def remote_rtt(self) -> float: ...
    def run_block(self, plant, k_stop: int, latched: float, first: bool,
                  force_limit: float) -> tuple[float, float]:
        """Lockstep cycles against the plant kernel until k_stop or a stop: (last force [N],
        latched force [N])."""
    def skip(self, cycles: int) -> None:
        """Missed real-time cycles: a gap the observers and models span."""
    def ncols(self) -> int: ...
