"""Plain-numpy reference of the delay estimator: the thesis's naive method.

This module is the test oracle and the benchmark baseline for the compiled
:class:`estimator_cy.DelayEstimator`. It implements *the same* arguments, gates and return
conventions, but computes everything from scratch at every evaluation: for each lag the Pearson
coefficient over the explicit windows with means removed first (two-pass, like ``np.corrcoef``),
i.e. O(W L) work per evaluation instead of the kernel's O(L) per sample.

Conventions shared with the kernel (all lags and windows in samples):

* ``u`` is the master's filtered force ``u_f[k]``, ``y`` the reconstruction ``y_f[k] ~ u_f[k - D]``.
* ``r(n) = Pearson(u[k-n-W+1 .. k-n], y[k-W+1 .. k])`` for ``n = min_lag .. max_lag``; ``r(n)`` is nan
  where the u-window of lag ``n`` is flat (population variance below ``min_variance``).
* An evaluation happens at the ``k``-th sample (``k`` counted from 1 since construction/reset) when
  ``k % decimation == 0``; between evaluations every output is held.
* Gates, checked in this order at an evaluation:
  ``warming_up`` (fewer than ``W + max_lag`` samples seen), ``non_finite`` (a NaN/inf in the last
  ``W`` samples of ``y`` or the last ``W + max_lag`` samples of ``u``, the history the lag windows
  span), ``flat`` (the y-window's variance below ``min_variance``, or every lag's u-window flat),
  ``weak`` (``r_max < min_peak``), ``ambiguous`` (a second local maximum of ``r`` more than
  ``ambiguity_min_separation`` lags from the peak with ``r >= r_max - ambiguity``; a range edge counts
  as a local maximum when ``r`` rises towards it, a nan neighbour does not block one), else ``ok``.
* Estimate = ``min_lag + argmax`` (first index on ties) ``+`` the parabolic vertex offset through
  ``r`` at the peak and its two neighbours (none at a range edge or next to a nan), clipped to
  +-0.5. ``lag`` is nan unless the reason is ``ok``; ``r_max`` is defined for ``ok``, ``weak`` and
  ``ambiguous``.
* Peak tracking (``track_radius > 0``, see :class:`PeakTracker`): once an estimate has been
  accepted, the peak is looked for within ``track_radius`` lags of the last accepted one first;
  a strong peak elsewhere takes over only after it has beaten the local one (by more than
  ``track_margin``, or the local one has collapsed below ``track_min_peak``, or the far one's
  ``1 - r`` is under ``track_ratio`` times the local one's) at ``track_switch`` evaluations,
  staying put meanwhile (those evaluations are ``ambiguous``).
"""
from __future__ import annotations

import math
import numbers

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = [
    "REASONS",
    "DEFAULT_AMBIGUITY_MIN_SEPARATION",
    "validate_params",
    "pearson_lags",
    "pick_peak",
    "parabolic_offset",
    "fft_ncc_lag",
    "PeakTracker",
    "ReferenceDelayEstimator",
]

#: Reason strings, indexed by the kernel's internal reason code.
REASONS = ("ok", "warming_up", "flat", "weak", "ambiguous", "non_finite")
_OK, _WARMING, _FLAT, _WEAK, _AMBIGUOUS, _NON_FINITE = range(6)

#: Local maxima of r(n) at most this many lags from the peak are ripple on the main lobe, not a
#: second peak. Five samples keeps ripple out while still catching a real second lobe (the thesis's
#: forces are low-passed at 50-500 rad/s, so a genuine second lobe lies tens of samples away).
DEFAULT_AMBIGUITY_MIN_SEPARATION = 5


def _int_arg(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _float_arg(name, value, lo=None, hi=None):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if lo is not None and value < lo:
        raise ValueError(f"{name} must be >= {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ValueError(f"{name} must be <= {hi}, got {value!r}")
    return value


def validate_params(window, max_lag, min_lag=0, decimation=1, min_variance=1e-12, min_peak=0.5,
                    ambiguity=0.02, ambiguity_min_separation=DEFAULT_AMBIGUITY_MIN_SEPARATION,
                    recompute_every=1, track_radius=0, track_margin=0.1, track_min_peak=0.4,
                    track_switch=1, track_ratio=0.5):
    """Check and normalise the estimator arguments; raise ``ValueError`` naming the bad one.

    Returns a dict with the same keys, ints as ``int`` and reals as ``float``.
    """
    window = _int_arg("window", window, 2)
    min_lag = _int_arg("min_lag", min_lag, 0)
    max_lag = _int_arg("max_lag", max_lag, 0)
    if max_lag < min_lag:
        raise ValueError(f"max_lag must be >= min_lag ({min_lag}), got {max_lag}")
    if window + max_lag > 1 << 28:
        raise ValueError(f"window + max_lag must be <= {1 << 28}, got {window + max_lag}")
    return dict(
        window=window,
        max_lag=max_lag,
        min_lag=min_lag,
        decimation=_int_arg("decimation", decimation, 1),
        min_variance=_float_arg("min_variance", min_variance, lo=0.0),
        min_peak=_float_arg("min_peak", min_peak, lo=-1.0, hi=1.0),
        ambiguity=_float_arg("ambiguity", ambiguity, lo=0.0),
        ambiguity_min_separation=_int_arg("ambiguity_min_separation", ambiguity_min_separation, 0),
        recompute_every=_int_arg("recompute_every", recompute_every, 0),
        track_radius=_int_arg("track_radius", track_radius, 0),
        track_margin=_float_arg("track_margin", track_margin, lo=0.0),
        track_min_peak=_float_arg("track_min_peak", track_min_peak, lo=-1.0, hi=1.0),
        track_switch=_int_arg("track_switch", track_switch, 1),
        track_ratio=_float_arg("track_ratio", track_ratio, lo=0.0, hi=1.0),
    )


def pearson_lags(u_hist, y_win, min_lag, max_lag, min_variance=0.0):
    """Pearson r(n), n = min_lag..max_lag, over the explicit windows (two-pass, O(W L)).

    ``u_hist`` holds at least the last ``W + max_lag`` samples of u (newest last), ``y_win`` the last
    ``W`` samples of y. Returns the array of r (nan where the u-window of a lag has variance below
    ``min_variance``), or ``None`` when the y-window itself is flat.
    """
    y_win = np.asarray(y_win, dtype=np.float64)
    w = y_win.shape[0]
    u_hist = np.asarray(u_hist, dtype=np.float64)[-(w + max_lag):]
    yc = y_win - y_win.mean()
    syy = float(yc @ yc)
    if syy / w < min_variance:
        return None
    m = u_hist.shape[0]
    windows = sliding_window_view(u_hist, w)          # windows[i] = u_hist[i : i + W]
    idx = m - w - np.arange(min_lag, max_lag + 1)     # lag n -> u[k-n-W+1 .. k-n]
    uw = windows[idx]
    uc = uw - uw.mean(axis=1, keepdims=True)
    suu = np.einsum("ij,ij->i", uc, uc)
    cov = uc @ yc
    with np.errstate(invalid="ignore", divide="ignore"):
        r = cov / np.sqrt(suu * syy)
    r[suu / w < min_variance] = np.nan
    return r


def parabolic_offset(r, j):
    """Sub-sample vertex offset in [-0.5, 0.5] of the parabola through r[j-1], r[j], r[j+1]."""
    if j <= 0 or j >= len(r) - 1:
        return 0.0
    rm, r0, rp = float(r[j - 1]), float(r[j]), float(r[j + 1])
    if math.isnan(rm) or math.isnan(rp):
        return 0.0
    den = rm - 2.0 * r0 + rp
    if not den < 0.0:
        return 0.0
    d = 0.5 * (rm - rp) / den
    return min(0.5, max(-0.5, d))


def pick_peak(r, min_lag, min_peak, ambiguity, ambiguity_min_separation):
    """Apply the gates to r(n). Returns ``(reason_code, lag, r_max, peak_index)``."""
    if r is None or not np.any(r == r):
        return _FLAT, math.nan, math.nan, -1
    j = int(np.nanargmax(r))
    r_max = float(r[j])
    if r_max < min_peak:
        return _WEAK, math.nan, r_max, j
    thr = r_max - ambiguity
    n = len(r)
    for c_at in np.flatnonzero(r >= thr):
        c = int(c_at)
        if abs(c - j) <= ambiguity_min_separation:
            continue
        rc = r[c]
        if c > 0 and not math.isnan(r[c - 1]) and not rc > r[c - 1]:
            continue
        if c < n - 1 and not math.isnan(r[c + 1]) and not rc >= r[c + 1]:
            continue
        return _AMBIGUOUS, math.nan, r_max, j
    return _OK, min_lag + j + parabolic_offset(r, j), r_max, j


class PeakTracker:
    """Prefer the correlation peak near the last accepted lag (state between evaluations).

    ``choose(r, j)``, with ``r`` this evaluation's correlation and ``j`` its global argmax,
    returns ``(mode, index)``:

    * ``"global"``: no track (none yet, or it expired or gave way): the usual gates apply to ``j``;
    * ``"local"``: accept ``index``, the local peak, without the ``weak`` and ``ambiguous`` gates.
      The local peak is the maximum of ``r`` within ``radius`` indices of the track; it must be a
      local maximum (not a search-range edge that ``r`` still rises across), at least
      ``min_peak`` (the tracker's own), within ``margin`` of ``r[j]``, and, with ``ratio`` > 0,
      ``1 - r[j]`` must be at least ``ratio`` times its own ``1 - r`` (a far peak that leaves
      less than that share of the local one's misfit explains the window far better: with r
      0.98 against 0.90, 0.02 < 0.5 x 0.10, the track gives way although the margin holds);
    * ``"disputed"`` (reason ``ambiguous``): the local peak failed and the global one is strong
      (``r[j] >= strong``, the estimator's ``min_peak``). Disputed evaluations whose global peaks
      stay within ``radius`` of each other count up; at ``switch`` of them the track gives way
      (``"global"``);
    * ``"weak"``: the local peak failed and there is no strong peak elsewhere either.

    ``accepted(i)`` after an ``ok`` evaluation moves the track to ``i``; ``expire`` evaluations
    without one drop it.
    """

    def __init__(self, radius, margin, min_peak, switch, strong, expire, ratio=0.0):
        self.radius, self.margin, self.min_peak, self.switch = radius, margin, min_peak, switch
        self.strong, self.expire, self.ratio = strong, expire, ratio
        self.reset()

    def reset(self):
        self.track = -1
        self.far = 0
        self.far_at = -1
        self.idle = 0

    def choose(self, r, j):
        if self.radius <= 0 or self.track < 0:
            return "global", j
        n = len(r)
        lo, hi = max(0, self.track - self.radius), min(n - 1, self.track + self.radius)
        seg = r[lo:hi + 1]
        if np.any(seg == seg):
            jl = lo + int(np.nanargmax(seg))
            rl = float(r[jl])
            edge = (jl == lo and lo > 0 and r[lo - 1] > rl) or \
                (jl == hi and hi < n - 1 and r[hi + 1] > rl)
            far_better = self.ratio > 0 and 1.0 - float(r[j]) < self.ratio * (1.0 - rl)
            if not edge and rl >= self.min_peak and rl >= float(r[j]) - self.margin \
                    and not far_better:
                self.far = 0
                return "local", jl
        self.idle += 1
        if self.idle > self.expire:
            self.reset()
            return "global", j
        if not float(r[j]) >= self.strong:
            return "weak", j
        self.far = self.far + 1 if self.far > 0 and abs(j - self.far_at) <= self.radius else 1
        self.far_at = j
        if self.far >= self.switch:
            self.reset()
            return "global", j
        return "disputed", j

    def accepted(self, i):
        self.track = i
        self.far = 0
        self.idle = 0


def fft_ncc_lag(u_hist, y_win, min_lag, max_lag):
    """FFT normalised cross-correlation (scipy.signal) for one step: the FFT baseline.

    Same windows and lag convention as :func:`pearson_lags`; the sliding dot products come from one
    ``scipy.signal.correlate(..., method="fft")`` and the u-window variances from cumulative sums.
    Returns ``(lag, r_max, r)``: argmax plus parabolic refinement, no gates (nan if undefined).
    """
    from scipy import signal

    y_win = np.asarray(y_win, dtype=np.float64)
    w = y_win.shape[0]
    u = np.asarray(u_hist, dtype=np.float64)[-(w + max_lag):]
    u = u - u.mean()
    yc = y_win - y_win.mean()
    syy = float(yc @ yc)
    xc = signal.correlate(u, yc, mode="valid", method="fft")    # xc[i] = sum_t u[i+t] yc[t]
    c1 = np.concatenate(([0.0], np.cumsum(u)))
    c2 = np.concatenate(([0.0], np.cumsum(u * u)))
    s1 = c1[w:] - c1[:-w]
    suu = (c2[w:] - c2[:-w]) - s1 * s1 / w
    with np.errstate(invalid="ignore", divide="ignore"):
        r_i = xc / np.sqrt(suu * syy)
    # window start i <-> lag n = max_lag - i
    r = r_i[max_lag - np.arange(min_lag, max_lag + 1)]
    if syy <= 0.0 or not np.any(r == r):
        return math.nan, math.nan, r
    j = int(np.nanargmax(r))
    return min_lag + j + parabolic_offset(r, j), float(r[j]), r


class ReferenceDelayEstimator:
    """Naive O(W L)-per-evaluation delay estimator with the kernel's API and gates (test oracle).

    See the module docstring for the conventions; all lags and windows are in samples, variances
    per sample in input units squared. ``recompute_every`` is accepted and ignored (nothing here is
    incremental).
    """

    def __init__(self, window, max_lag, min_lag=0, decimation=1, *, min_variance=1e-12,
                 min_peak=0.5, ambiguity=0.02,
                 ambiguity_min_separation=DEFAULT_AMBIGUITY_MIN_SEPARATION, recompute_every=1,
                 track_radius=0, track_margin=0.1, track_min_peak=0.4, track_switch=1,
                 track_ratio=0.5):
        p = validate_params(window, max_lag, min_lag, decimation, min_variance, min_peak,
                            ambiguity, ambiguity_min_separation, recompute_every, track_radius,
                            track_margin, track_min_peak, track_switch, track_ratio)
        self._tracker = PeakTracker(p["track_radius"], p["track_margin"], p["track_min_peak"],
                                    p["track_switch"], p["min_peak"],
                                    max(1, p["window"] // p["decimation"]), p["track_ratio"])
        self._window = p["window"]
        self._max_lag = p["max_lag"]
        self._min_lag = p["min_lag"]
        self._decimation = p["decimation"]
        self._min_variance = p["min_variance"]
        self._min_peak = p["min_peak"]
        self._ambiguity = p["ambiguity"]
        self._sep = p["ambiguity_min_separation"]
        self._span = self._window + self._max_lag
        self._cap = max(4 * self._span, 4096)
        self.reset()

    def reset(self):
        self._u = np.zeros(self._cap)
        self._y = np.zeros(self._cap)
        self._n = 0
        self._k = 0
        self._reason = _WARMING
        self._lag = math.nan
        self._r_max = math.nan
        self._peak = -1
        self._corr = np.full(self._max_lag - self._min_lag + 1, np.nan)
        self._tracker.reset()

    def update(self, u, y):
        if self._n == self._cap:
            s = self._span
            self._u[:s] = self._u[self._n - s:self._n]
            self._y[:s] = self._y[self._n - s:self._n]
            self._n = s
        self._u[self._n] = u
        self._y[self._n] = y
        self._n += 1
        self._k += 1
        if self._k % self._decimation == 0:
            self._evaluate()
        return self._lag

    def update_many(self, u, y):
        u = np.asarray(u, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if u.ndim != 1 or u.shape != y.shape:
            raise ValueError("u and y must be 1-D arrays of the same length")
        out = np.empty(u.shape[0])
        for i in range(u.shape[0]):
            out[i] = self.update(u[i], y[i])
        return out

    def _evaluate(self):
        nl = self._max_lag - self._min_lag + 1
        if self._k < self._span:
            self._set(_WARMING, math.nan, math.nan, -1, np.full(nl, np.nan))
            return
        uh = self._u[self._n - self._span:self._n]
        yw = self._y[self._n - self._window:self._n]
        if not (np.isfinite(uh).all() and np.isfinite(yw).all()):
            self._set(_NON_FINITE, math.nan, math.nan, -1, np.full(nl, np.nan))
            return
        r = pearson_lags(uh, yw, self._min_lag, self._max_lag, self._min_variance)
        if r is None or not np.any(r == r):
            self._set(_FLAT, math.nan, math.nan, -1, np.full(nl, np.nan) if r is None else r)
            return
        mode, j = self._tracker.choose(r, int(np.nanargmax(r)))
        if mode == "global":
            reason, lag, r_max, j = pick_peak(r, self._min_lag, self._min_peak, self._ambiguity,
                                              self._sep)
        elif mode == "local":
            r_max = float(r[j])
            reason, lag = _OK, self._min_lag + j + parabolic_offset(r, j)
        else:
            reason = _AMBIGUOUS if mode == "disputed" else _WEAK
            lag, r_max = math.nan, float(np.nanmax(r))
        if reason == _OK:
            self._tracker.accepted(j)
        self._set(reason, lag, r_max, j, r)

    def _set(self, reason, lag, r_max, j, r):
        self._reason, self._lag, self._r_max, self._peak, self._corr = reason, lag, r_max, j, r

    # read-only attributes, same as the kernel's
    lag = property(lambda self: self._lag, doc="last estimate [samples], nan if invalid")
    r_max = property(lambda self: self._r_max, doc="peak Pearson r, nan if undefined")
    valid = property(lambda self: self._reason == _OK)
    reason = property(lambda self: REASONS[self._reason])
    peak_lag = property(lambda self: self._min_lag + self._peak if self._peak >= 0 else -1,
                        doc="integer lag of the maximum of r [samples], -1 if undefined")
    correlation = property(lambda self: self._corr.copy(), doc="r(n), n = min_lag..max_lag")
    window = property(lambda self: self._window)
    min_lag = property(lambda self: self._min_lag)
    max_lag = property(lambda self: self._max_lag)
    decimation = property(lambda self: self._decimation)
    samples_seen = property(lambda self: self._k)
