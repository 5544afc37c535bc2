"""The loop core's parameters from a :class:`RunConfig`: every seconds-to-cycles conversion in
one place (counts of cycles end in ``_cycles``, the margins are named).

:class:`hil._cycle.LoopCore` takes one :class:`LoopParams`; the enums' Python name tables
(delay sources, low-confidence policies) come from the compiled cycle.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hil._cycle import DELAY_SOURCES, LOW_CONFIDENCE_POLICIES

#: cycles of reference and link delays evaluated at a time (lockstep)
INPUT_BLOCK_CYCLES = 1 << 12
#: on the wall clock the refill happens inside one cycle: small blocks keep it at ~20 us
REALTIME_INPUT_BLOCK_CYCLES = 1 << 8
#: the input table keeps the longest link delay behind the current cycle, plus this
HISTORY_MARGIN_CYCLES = 1
#: after contact the estimate waits for the y-window to refill, plus this
CONTACT_HOLD_MARGIN_CYCLES = 20
#: after missed cycles the estimate waits for its windows to refill at the lag in use, plus this
GAP_MARGIN_CYCLES = 20
#: fused delay source: an echo is used while no older than this
ECHO_FRESH_CYCLES = 50
#: the CDOB fallback is left this much confidence above ``safety.low_confidence_below``
CONFIDENCE_HYSTERESIS = 0.1
#: the delay estimator's window is at least this long (a Pearson r needs 3 samples)
MIN_ESTIMATOR_WINDOW_CYCLES = 3
#: a far correlation peak takes over the track after at least this many evaluations
MIN_TRACK_SWITCH_EVALUATIONS = 1
#: the consensus's second estimator resolves lags this finely within its agreement tolerance
CONSENSUS_STEPS_PER_TOLERANCE = 10


@dataclass(frozen=True, slots=True)
class LoopParams:
    """What :class:`hil._cycle.LoopCore` needs of the configuration (SI; counts in cycles)."""

    sample_time_s: float
    cycles: int  # cycles of the run
    block_cycles: int  # cycles per refill of the input table
    history_cycles: int  # cycles kept in the input table behind the current one
    force_limit_N: float
    min_position_m: float
    max_position_m: float
    following_error_m: float  # 0: off
    force_limit_cycles: int  # saturated this long: stop (0: off)
    delay_source: int  # a DELAY_SOURCES value
    adaptive: bool  # smith_adaptive: the shaped estimate feeds the Smith predictor
    fixed_delay_s: float  # the Smith predictor's delay when not adaptive
    contact_threshold_N: float
    contact_filter_rad_s: float
    contact_hold_cycles: int  # no estimate for this long after contact
    accept_delay_cycles: int  # an estimate waits this long before the shaper takes it
    max_jump_s: float  # consistency gate on consecutive raw estimates
    window_cycles: int  # estimator window
    gap_margin_cycles: int
    echo_fresh_cycles: int
    low_conf_policy: int  # a LOW_CONFIDENCE_POLICIES value
    low_conf_cycles: int  # no accepted estimate for this long: low confidence (0: off)
    low_conf_below: float  # shaper confidence below this: low confidence (0: off)
    confidence_hysteresis: float
    x_init_m: float  # position assumed before the first feedback arrives
    safe_start: bool  # smith_adaptive: the CDOB until the delay source is confirmed
    safe_start_confirm_cycles: int  # consecutive accepted delays that confirm it


@dataclass(frozen=True, slots=True)
class EstimatorCycles:
    """The delay estimator's sizes in cycles of the sample time (``estimator.*_s``)."""

    window_cycles: int
    max_lag_cycles: int
    min_lag_cycles: int
    track_radius_cycles: int
    track_switch_evaluations: int  # evaluations: one every ``estimator.decimation`` cycles


def cycles_of(seconds: float, ts: float) -> int:
    """``seconds`` as the nearest whole number of cycles of ``ts`` [s]."""
    return int(round(seconds / ts))


def loop_params(cfg) -> LoopParams:
    """The :class:`LoopParams` of a :class:`hil.config.RunConfig`."""
    ts, c, e, s = cfg.sample_time_s, cfg.controller, cfg.estimator, cfg.safety
    adaptive = c.kind == "smith_adaptive"
    window_cycles = cycles_of(e.window_s, ts)
    return LoopParams(
        sample_time_s=ts,
        cycles=cfg.cycles,
        block_cycles=(REALTIME_INPUT_BLOCK_CYCLES if cfg.clock == "realtime"
                      else INPUT_BLOCK_CYCLES),
        history_cycles=int(math.ceil(cfg.link.max_delay_s / ts)) + HISTORY_MARGIN_CYCLES,
        force_limit_N=s.force_limit_N,
        min_position_m=s.min_position_m,
        max_position_m=s.max_position_m,
        following_error_m=s.following_error_m,
        force_limit_cycles=s.force_limit_cycles,
        delay_source=DELAY_SOURCES[c.delay_source],
        adaptive=adaptive,
        fixed_delay_s=c.smith_delay_s,
        contact_threshold_N=e.contact_threshold_N,
        contact_filter_rad_s=e.contact_filter_rad_s,
        # contact corrupts y_f only: once the y-window has refilled the estimate is clean
        contact_hold_cycles=window_cycles + CONTACT_HOLD_MARGIN_CYCLES,
        accept_delay_cycles=cycles_of(e.accept_delay_s, ts),
        max_jump_s=e.max_jump_s,
        window_cycles=window_cycles,
        gap_margin_cycles=GAP_MARGIN_CYCLES,
        echo_fresh_cycles=ECHO_FRESH_CYCLES,
        low_conf_policy=LOW_CONFIDENCE_POLICIES[s.low_confidence],
        low_conf_cycles=cycles_of(s.low_confidence_after_s, ts) if adaptive else 0,
        low_conf_below=s.low_confidence_below if adaptive else 0.0,
        confidence_hysteresis=CONFIDENCE_HYSTERESIS,
        x_init_m=cfg.plant.initial_position_m,
        safe_start=adaptive and c.safe_start == "cdob",
        safe_start_confirm_cycles=max(1, cycles_of(c.safe_start_confirm_s, ts)),
    )


def estimator_cycles(cfg) -> EstimatorCycles:
    """The :class:`EstimatorCycles` of a :class:`hil.config.RunConfig`."""
    e, ts = cfg.estimator, cfg.sample_time_s
    return EstimatorCycles(
        window_cycles=max(MIN_ESTIMATOR_WINDOW_CYCLES, cycles_of(e.window_s, ts)),
        max_lag_cycles=cycles_of(e.max_lag_s, ts),
        min_lag_cycles=cycles_of(e.min_lag_s, ts),
        track_radius_cycles=cycles_of(e.track_radius_s, ts),
        track_switch_evaluations=max(MIN_TRACK_SWITCH_EVALUATIONS,
                                     cycles_of(e.track_switch_s, ts * e.decimation)),
    )


def consensus_sub(tol_s: float, ts: float) -> int:
    """Cycles averaged into one sample of the consensus's second estimator: at least 2 (pair
    means), and as many as keep its lag step [cycles] a :data:`CONSENSUS_STEPS_PER_TOLERANCE`th
    of the agreement tolerance ``tol_s`` [s] at the period ``ts`` [s]. At 1 kHz with the 10 ms
    default that is 2 (pair means: a quarter of the first estimator's work per cycle); at
    10 kHz, 10: its lags and its samples both 10x fewer, 1/100 of the work, at a lag step of
    1 ms against the 10 ms it must agree within."""
    return max(2, int(round(tol_s / ts)) // CONSENSUS_STEPS_PER_TOLERANCE)
