"""Type stub for the compiled delay estimator (lags and windows in samples)."""
import numpy as np
import numpy.typing as npt
from typing_extensions import disjoint_base

@disjoint_base
class DelayEstimator:
    """Lag of maximum Pearson correlation between ``u`` (master's filtered force) and ``y``
    (its reconstruction, ``y[k] ~ u[k - D]``), O(max_lag - min_lag) work per sample.

    The estimate at sample ``k`` uses ``y[k-W+1 .. k]``: the delay averaged over the last ``W``
    samples, centred about ``(W - 1) / 2`` samples ago. Outputs change only at evaluations
    (every ``decimation``-th sample) and are held in between.
    """

    @property
    def window(self) -> int:
        """W, correlation window [samples]."""
    @property
    def min_lag(self) -> int:
        """Smallest lag searched [samples]."""
    @property
    def max_lag(self) -> int:
        """Largest lag searched [samples]."""
    @property
    def decimation(self) -> int:
        """Evaluate every this many samples."""
    @property
    def min_variance(self) -> float:
        """Flat threshold, population variance per sample [input units^2]."""
    @property
    def min_peak(self) -> float:
        """``r_max`` below it -> "weak" [-]."""
    @property
    def ambiguity(self) -> float:
        """Second local maximum within this of r_max -> "ambiguous" [-]."""
    @property
    def ambiguity_min_separation(self) -> int:
        """Local maxima at most this far from the peak are ignored [samples]."""
    @property
    def recompute_every(self) -> int:
        """One lag's cross sum recomputed exactly every this many samples (0: never)."""
    @property
    def track_radius(self) -> int:
        """Peak tracking: search within this many lags of the last accepted one (0: off)."""
    @property
    def track_margin(self) -> float:
        """Peak tracking: the track collapses when its peak is more than this under r_max [-]."""
    @property
    def track_min_peak(self) -> float:
        """Peak tracking: the track collapses when its peak is below this [-]."""
    @property
    def track_switch(self) -> int:
        """Peak tracking: evaluations a far peak must win in a row before it takes over."""
    @property
    def track_ratio(self) -> float:
        """Peak tracking: the track collapses when 1 - r_max is under this times its 1 - r."""

    def __init__(
        self,
        window: int,
        max_lag: int,
        min_lag: int = 0,
        decimation: int = 1,
        *,
        min_variance: float = 1e-12,
        min_peak: float = 0.5,
        ambiguity: float = 0.02,
        ambiguity_min_separation: int = 5,
        recompute_every: int = 1,
        track_radius: int = 0,
        track_margin: float = 0.1,
        track_min_peak: float = 0.4,
        track_switch: int = 1,
        track_ratio: float = 0.5,
    ) -> None:
        """Raise ``ValueError`` naming the argument when one is out of range. ``track_*``: peak
        tracking near the last accepted lag (radius in lags, 0 = off; switch in evaluations),
        see ``estimator_cy.reference.PeakTracker``."""
    def release_track(self) -> None:
        """Drop the peak track; the next accepted peak is searched globally."""
    def update(self, u: float, y: float) -> float:
        """Feed one sample pair; return the lag estimate [samples, sub-sample refined] or nan."""
    def update_many(self, u: npt.ArrayLike, y: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Feed equal-length 1-D arrays; return the per-sample :meth:`update` outputs (GIL released)."""
    def reset(self) -> None:
        """Forget all samples; warm-up starts again."""
    @property
    def lag(self) -> float:
        """Last estimate [samples]; nan unless ``reason == "ok"``."""
    @property
    def r_max(self) -> float:
        """Peak Pearson r of the last evaluation [-]; nan when undefined."""
    @property
    def valid(self) -> bool:
        """``reason == "ok"``."""
    @property
    def reason(self) -> str:
        """One of "ok", "warming_up", "flat", "weak", "ambiguous", "non_finite"."""
    @property
    def reason_code(self) -> int:
        """Index of :attr:`reason` in ``estimator_cy.reference.REASONS``."""
    @property
    def peak_lag(self) -> int:
        """Integer lag of the maximum of r [samples]; -1 when undefined."""
    @property
    def samples_seen(self) -> int:
        """Samples fed since construction or reset."""
    @property
    def correlation(self) -> npt.NDArray[np.float64]:
        """Copy of r(n) for n = min_lag..max_lag from the last evaluation (nan where undefined)."""

@disjoint_base
class ConsensusEstimator:
    """A DelayEstimator (``primary``, every sample) whose jumps farther than ``tol`` samples
    from its last valid output are valid only when ``secondary`` (a longer window, fed the mean
    of every ``sub`` samples; its lags in those units) agrees within ``tol``, or once the jump
    has persisted ``persist`` evaluations (0: never); otherwise reason "ambiguous"."""
    @property
    def primary(self) -> DelayEstimator: ...
    @property
    def secondary(self) -> DelayEstimator: ...
    @property
    def tol(self) -> float:
        """[samples]"""
    @property
    def persist(self) -> int:
        """[evaluations]"""
    @property
    def sub(self) -> int: ...
    def __init__(self, primary: DelayEstimator, secondary: DelayEstimator, tol: float,
                 persist: int = 0, sub: int = 1) -> None: ...
    def release_track(self) -> None: ...
    def reset(self) -> None: ...
    def update(self, u: float, y: float) -> float: ...
    def update_many(self, u: npt.ArrayLike, y: npt.ArrayLike) -> npt.NDArray[np.float64]: ...
    @property
    def lag(self) -> float: ...
    @property
    def r_max(self) -> float: ...
    @property
    def valid(self) -> bool: ...
    @property
    def reason(self) -> str: ...
    @property
    def reason_code(self) -> int: ...
    @property
    def window(self) -> int: ...
    @property
    def samples_seen(self) -> int: ...
