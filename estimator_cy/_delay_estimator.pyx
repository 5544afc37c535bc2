# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Round-trip delay estimator: lag of maximum Pearson correlation, O(L) per sample (compiled kernel).

``u`` is the master's filtered force ``u_f[k]``, ``y`` the reconstruction ``y_f[k] ~ u_f[k - D]``.
For ``n = min_lag .. max_lag`` (samples)::

    r(n) = Pearson(u[k-n-W+1 .. k-n], y[k-W+1 .. k])

and the estimate is ``argmax r`` plus a parabolic sub-sample offset. The gates and conventions are
those of :mod:`estimator_cy.reference` (the naive O(W L) oracle), which documents them in full.

How it stays O(L) per sample and accurate
-----------------------------------------
* Ring buffers (stored twice, back to back, so that any run of consecutive samples is contiguous and
  lag ``n`` is simply ``base + n``): u of length ``W + max_lag + 1``, y of length ``W + 1``.
* The u-window of lag ``n`` at step ``k`` is the lag-0 u-window of step ``k - n``, so the lag-0
  window's running sums are turned, once per step, into two per-step coefficients
  ``A = W / sqrt(W Suu - Su^2)`` and ``B = Su / sqrt(W Suu - Su^2)`` kept in a ring of length
  ``max_lag + 1`` (nan when that window is flat). Then
  ``r(n) = (A[k-n] C[n] - B[k-n] Sy) / sqrt(W Syy - Sy^2)``, no square root per lag.
* Cross sums ``C[n] = sum_i u[k-n-i] y[k-i]`` (i < W): per step add ``u[k-n] y[k]`` and remove
  ``u[k-n-W] y[k-W]``; the add/remove, the Pearson numerator and the running maximum are one fused
  SIMD pass (SSE2, the x86-64 baseline; plain C elsewhere).
* Offset removal: samples are stored minus a reference offset per channel (initially the first
  finite sample). Every ``W`` samples the window sums are recomputed exactly and, if a channel's
  window mean has wandered beyond one standard deviation, the offset is moved to that mean: the
  buffers are shifted and every sum re-expressed analytically (``C' = C - b Su - a Sy + W a b``,
  ``B' = B - a A``, ...), O(W + L). The cancellation in ``W C - Su Sy`` then costs about
  ``eps (1 + mean^2/var)``, so a DC offset of 1e6 costs no precision.
* Drift control: every ``recompute_every`` samples one lag's ``C[n]`` is recomputed exactly from the
  buffers (cycling through the lags), and the window sums exactly every ``W`` samples.
* Non-finite input is stored as the channel's offset (0 in the buffer) and the sums run on: they
  stay exactly consistent with the stored history and are never poisoned, and once the bad sample
  has left every window nothing of it remains (reason ``"non_finite"`` until then). No O(W L)
  rebuild is ever needed, so there is no latency spike at the end of warm-up or after a dropout;
  warm-up likewise starts from zero-filled windows.
"""
import numpy as np

from cpython.mem cimport PyMem_Malloc, PyMem_Free
from libc.math cimport sqrt, isfinite, isnan, fabs, NAN, INFINITY
from libc.string cimport memset

from estimator_cy.reference import (
    DEFAULT_AMBIGUITY_MIN_SEPARATION as _DEFAULT_SEP,
    REASONS as _REASONS,
    validate_params as _validate_params,
)

cdef extern from "_simd.h":
    int SHE_BLOCK
    double SHE_NUM_FLAT
    double she_dot(const double* a, const double* b, Py_ssize_t n) noexcept nogil
    void she_sums(const double* a, Py_ssize_t n, double* s, double* ss) noexcept nogil
    void she_update(double* C, const double* un, const double* uo, double yk, double yo,
                    Py_ssize_t L) noexcept nogil
    Py_ssize_t she_update_eval(double* C, const double* un, const double* uo, double yk,
                               double yo, const double* A, const double* B, double Sy,
                               double* raw, double* bmax, Py_ssize_t L,
                               double* best) noexcept nogil


# gate reason codes (R_OK ... R_NON_FINITE): the EstimatorReason enum of the .pxd
assert len(_REASONS) == R_COUNT


cdef double* _alloc(Py_ssize_t n) except NULL:
    cdef double* p = <double*> PyMem_Malloc(<size_t> (n if n > 0 else 1) * sizeof(double))
    if p == NULL:
        raise MemoryError()
    return p


def _sample_pairs(u, y):
    """``u``, ``y`` as C-contiguous float64 1-D arrays of one length, and an output array."""
    ua = np.ascontiguousarray(u, dtype=np.float64)
    ya = np.ascontiguousarray(y, dtype=np.float64)
    if ua.ndim != 1 or ya.ndim != 1 or ua.shape[0] != ya.shape[0]:
        raise ValueError("u and y must be 1-D arrays of the same length")
    return ua, ya, np.empty(ua.shape[0], dtype=np.float64)


ctypedef fused _Estimator:
    DelayEstimator
    ConsensusEstimator


cdef _step_many(_Estimator est, u, y):
    """``est._step`` over arrays of samples, without the GIL; the per-sample outputs."""
    ua, ya, out = _sample_pairs(u, y)
    cdef const double[::1] uv = ua
    cdef const double[::1] yv = ya
    cdef double[::1] ov = out
    cdef Py_ssize_t i, n = ua.shape[0]
    with nogil:
        for i in range(n):
            ov[i] = est._step(uv[i], yv[i])
    return out


cdef inline void _put2(double* buf, Py_ssize_t i, Py_ssize_t n, double v) noexcept nogil:
    """Store ``v`` at ``i`` in both copies of a ring of length ``n`` stored twice."""
    buf[i] = v
    buf[i + n] = v


cdef inline Py_ssize_t _back(Py_ssize_t p, Py_ssize_t n) noexcept nogil:
    """Ring head ``p`` of a ring of length ``n`` moved back one sample."""
    return (p - 1) if p > 0 else (n - 1)


cdef inline double _offset_sample(double x, double* off, bint* off_set, long long* last_bad,
                                  long long k) noexcept nogil:
    """``x`` minus the channel's offset (set by its first finite sample); a non-finite ``x``
    is stored as the offset (0 returned) and recorded in ``last_bad`` as sample ``k``."""
    if isfinite(x):
        if not off_set[0]:
            off[0] = x          # first finite sample: initial reference offset
            off_set[0] = True
        return x - off[0]
    last_bad[0] = k
    return 0.0


cdef class DelayEstimator:
    """Incremental delay estimator: lag (samples) of maximum Pearson correlation of ``y`` with ``u``.

    All lags and windows are in samples.

    Parameters
    ----------
    window : int >= 2
        ``W``, the correlation window.
    max_lag, min_lag : int, ``0 <= min_lag <= max_lag``
        The lag range searched.
    decimation : int >= 1
        Evaluate the correlation on every ``decimation``-th sample only (the sums are still updated
        every sample); between evaluations every output is held.
    min_variance : float >= 0
        Population variance per sample (input units^2) below which a window is flat: reason
        ``"flat"`` when the y-window (or every lag's u-window) is flat; a flat u-window gives ``r = nan``
        for its lag.
    min_peak : float in [-1, 1]
        ``r_max`` below it: reason ``"weak"``.
    ambiguity : float >= 0
        A second local maximum with ``r >= r_max - ambiguity`` more than
        ``ambiguity_min_separation`` lags from the peak: reason ``"ambiguous"``.
    ambiguity_min_separation : int >= 0 (default 5)
        Local maxima this close to the peak are ripple on the main lobe and ignored.
    recompute_every : int >= 0
        Recompute one lag's cross sum exactly every that many samples, cycling through the lags
        (drift control; 0 disables it).
    track_radius, track_margin, track_min_peak, track_switch, track_ratio
        Peak tracking near the last accepted lag (radius in lags, 0 = off; switch in
        evaluations; ratio in [0, 1], default 0.5: the track also gives way to a far peak whose
        ``1 - r`` is under ``track_ratio`` times the local peak's, 0 = off), see
        ``estimator_cy.reference.PeakTracker``.

    The estimate returned at sample ``k`` is based on ``y[k-W+1 .. k]``: it describes the delay
    averaged over the last ``W`` samples, i.e. centred about ``(W - 1) / 2`` samples ago.
    Not thread-safe: one instance per thread (``update_many`` releases the GIL).
    """
    # attributes and C methods: declared in _delay_estimator.pxd

    def __cinit__(self, *args, **kwargs):
        self.ubuf = self.ybuf = self.ringA = self.ringB = self.ringS = NULL
        self.C = self.raw = self.bmax = NULL
        self._reason = R_WARMING
        self._lag = self._rmax = self._isdy = NAN
        self._peak = -1

    def __init__(self, window, max_lag, min_lag=0, decimation=1, *, min_variance=1e-12,
                 min_peak=0.5, ambiguity=0.02, ambiguity_min_separation=_DEFAULT_SEP,
                 recompute_every=1, track_radius=0, track_margin=0.1, track_min_peak=0.4,
                 track_switch=1, track_ratio=0.5):
        p = _validate_params(window, max_lag, min_lag, decimation, min_variance, min_peak,
                             ambiguity, ambiguity_min_separation, recompute_every, track_radius,
                             track_margin, track_min_peak, track_switch, track_ratio)
        if self.ubuf != NULL:
            raise RuntimeError("DelayEstimator.__init__ called twice")
        self.window = p["window"]
        self.max_lag = p["max_lag"]
        self.min_lag = p["min_lag"]
        self.decimation = p["decimation"]
        self.min_variance = p["min_variance"]
        self.min_peak = p["min_peak"]
        self.ambiguity = p["ambiguity"]
        self.ambiguity_min_separation = p["ambiguity_min_separation"]
        self.recompute_every = p["recompute_every"]
        self.track_radius = p["track_radius"]
        self.track_margin = p["track_margin"]
        self.track_min_peak = p["track_min_peak"]
        self.track_switch = p["track_switch"]
        self.track_ratio = p["track_ratio"]
        self._expire = max(1, self.window // self.decimation)
        self.L = self.max_lag - self.min_lag + 1
        self.NU = self.window + self.max_lag + 1
        self.NY = self.window + 1
        self.M = self.max_lag + 1
        self.nblk = (self.L + SHE_BLOCK - 1) // SHE_BLOCK
        self.var_thr = self.min_variance * <double> self.window * <double> self.window
        self.ubuf = _alloc(2 * self.NU)
        self.ybuf = _alloc(2 * self.NY)
        self.ringA = _alloc(2 * self.M)
        self.ringB = _alloc(2 * self.M)
        self.ringS = _alloc(2 * self.M)
        self.C = _alloc(self.L)
        self.raw = _alloc(self.L)
        self.bmax = _alloc(self.nblk)
        self.reset()

    def __dealloc__(self):
        PyMem_Free(self.ubuf)
        PyMem_Free(self.ybuf)
        PyMem_Free(self.ringA)
        PyMem_Free(self.ringB)
        PyMem_Free(self.ringS)
        PyMem_Free(self.C)
        PyMem_Free(self.raw)
        PyMem_Free(self.bmax)

    def reset(self):
        """Forget all samples; the next ``W + max_lag`` samples are warm-up again."""
        if self.ubuf == NULL:
            raise RuntimeError("DelayEstimator not initialised")
        memset(self.ubuf, 0, 2 * self.NU * sizeof(double))
        memset(self.ybuf, 0, 2 * self.NY * sizeof(double))
        memset(self.ringA, 0, 2 * self.M * sizeof(double))
        memset(self.ringB, 0, 2 * self.M * sizeof(double))
        memset(self.ringS, 0, 2 * self.M * sizeof(double))
        memset(self.C, 0, self.L * sizeof(double))
        memset(self.raw, 0, self.L * sizeof(double))
        memset(self.bmax, 0, self.nblk * sizeof(double))
        self.pu = self.py = self.pr = 0
        self.k = 0
        self.last_bad_u = self.last_bad_y = -(1LL << 62)
        self.off_u_set = self.off_y_set = False
        self.off_u = self.off_y = 0.0
        self.Su0 = self.Suu0 = self.Sy = self.Syy = 0.0
        self.ccount = self.jc = self.wcount = 0
        self._lag = NAN
        self._rmax = NAN
        self._isdy = NAN
        self._reason = R_WARMING
        self._peak = -1
        self._corr_ok = False
        self._trk = -1
        self._far = 0
        self._far_at = -1
        self._idle = 0

    # ------------------------------------------------------------------ per-sample kernel
    cdef inline void _ring_set(self, Py_ssize_t depth, double s, double ss) noexcept nogil:
        """Per-step coefficients of the lag-0 u-window with sums (s, ss), at ring depth ``depth``."""
        cdef Py_ssize_t i = self.pr + depth
        cdef double w = <double> self.window
        cdef double du = w * ss - s * s
        cdef double a, b, isd
        if i >= self.M:
            i -= self.M
        if du < self.var_thr or not du > SHE_NUM_FLAT * w * ss:
            a = NAN
            b = NAN
        else:
            isd = 1.0 / sqrt(du)
            a = w * isd
            b = s * isd
        _put2(self.ringA, i, self.M, a)
        _put2(self.ringB, i, self.M, b)
        _put2(self.ringS, i, self.M, s)

    cdef void _shift(self, double a, double b) noexcept nogil:
        """Move the offsets by (a, b): shift buffers, re-express every sum. O(W + L)."""
        cdef Py_ssize_t i, j
        cdef double w = <double> self.window
        cdef double* C = self.C
        cdef const double* S = self.ringS + self.pr + self.min_lag
        cdef double corr = a * self.Sy - w * a * b
        if a == 0.0 and b == 0.0:
            return
        for j in range(self.L):
            C[j] = C[j] - (b * S[j] + corr)
        for i in range(2 * self.M):
            self.ringS[i] -= w * a
            self.ringB[i] -= a * self.ringA[i]
        for i in range(2 * self.NU):
            self.ubuf[i] -= a
        for i in range(2 * self.NY):
            self.ybuf[i] -= b
        self.off_u += a
        self.off_y += b
        # exact window sums in the new basis
        she_sums(self.ubuf + self.pu, self.window, &self.Su0, &self.Suu0)
        she_sums(self.ybuf + self.py, self.window, &self.Sy, &self.Syy)
        self._ring_set(0, self.Su0, self.Suu0)

    cdef void _maintain(self) noexcept nogil:
        """Drift control after an incremental step."""
        cdef Py_ssize_t W = self.window
        cdef double w = <double> W
        cdef double a = 0.0, b = 0.0, du, dy
        if self.recompute_every > 0:
            self.ccount += 1
            if self.ccount >= self.recompute_every:
                self.ccount = 0
                self.C[self.jc] = she_dot(self.ubuf + self.pu + self.min_lag + self.jc,
                                          self.ybuf + self.py, W)
                self.jc += 1
                if self.jc == self.L:
                    self.jc = 0
        self.wcount += 1
        if self.wcount >= W:
            self.wcount = 0
            she_sums(self.ubuf + self.pu, W, &self.Su0, &self.Suu0)
            she_sums(self.ybuf + self.py, W, &self.Sy, &self.Syy)
            self._ring_set(0, self.Su0, self.Suu0)
            # re-centre a channel whose window mean exceeds one standard deviation
            du = w * self.Suu0 - self.Su0 * self.Su0
            dy = w * self.Syy - self.Sy * self.Sy
            if self.Su0 * self.Su0 > (du if du > self.var_thr else self.var_thr):
                a = self.Su0 / w
            if self.Sy * self.Sy > (dy if dy > self.var_thr else self.var_thr):
                b = self.Sy / w
            self._shift(a, b)

    cdef void _finish(self, Py_ssize_t jb, double best) noexcept nogil:
        """Gates, sub-sample refinement and outputs of an evaluation (raw[] filled)."""
        cdef double w = <double> self.window
        cdef double dy = w * self.Syy - self.Sy * self.Sy
        cdef double isdy, rmax
        cdef Py_ssize_t j
        if dy < self.var_thr or not dy > SHE_NUM_FLAT * w * self.Syy:
            self._set(R_FLAT, NAN, NAN, -1)
            self._corr_ok = False
            return
        isdy = 1.0 / sqrt(dy)
        self._isdy = isdy
        self._corr_ok = True
        if jb < 0:
            self._set(R_FLAT, NAN, NAN, -1)
            return
        rmax = best * isdy
        if self.track_radius > 0 and self._trk >= 0:
            # see estimator_cy.reference.PeakTracker
            j = self._local_peak(rmax, isdy)
            if j >= 0:
                self._accept_track(j)
                self._set(R_OK, <double> (self.min_lag + j) + self._offset(j, isdy),
                          self.raw[j] * isdy, j)
                return
            self._idle += 1
            if self._idle > self._expire:
                self._trk = -1
            elif not rmax >= self.min_peak:
                self._set(R_WEAK, NAN, rmax, jb)
                return
            else:
                if self._far > 0 and jb - self._far_at <= self.track_radius \
                        and self._far_at - jb <= self.track_radius:
                    self._far += 1
                else:
                    self._far = 1
                self._far_at = jb
                if self._far < self.track_switch:
                    self._set(R_AMBIGUOUS, NAN, rmax, jb)
                    return
                self._trk = -1      # the far peak has won long enough: search globally
        if rmax < self.min_peak:
            self._set(R_WEAK, NAN, rmax, jb)
            return
        if self._ambiguous(jb, rmax, isdy):
            self._set(R_AMBIGUOUS, NAN, rmax, jb)
            return
        self._accept_track(jb)
        self._set(R_OK, <double> (self.min_lag + jb) + self._offset(jb, isdy), rmax, jb)

    cdef inline void _accept_track(self, Py_ssize_t j) noexcept nogil:
        self._trk = j
        self._far = 0
        self._idle = 0

    cdef double _offset(self, Py_ssize_t j, double isdy) noexcept nogil:
        """Parabolic sub-sample offset of the peak at index j, in [-0.5, 0.5]."""
        cdef double r0, rm, rp, den, delta = 0.0
        if j > 0 and j < self.L - 1:
            r0 = self.raw[j] * isdy
            rm = self.raw[j - 1] * isdy
            rp = self.raw[j + 1] * isdy
            if not isnan(rm) and not isnan(rp):
                den = rm - 2.0 * r0 + rp
                if den < 0.0:
                    delta = 0.5 * (rm - rp) / den
                    if delta > 0.5:
                        delta = 0.5
                    elif delta < -0.5:
                        delta = -0.5
        return delta

    cdef Py_ssize_t _local_peak(self, double rmax, double isdy) noexcept nogil:
        """Index of the peak within track_radius of the track, or -1 when it has collapsed
        (edge of the search range, below track_min_peak, more than track_margin under rmax, or
        1 - rmax under track_ratio times its own 1 - r); see estimator_cy.reference.PeakTracker."""
        cdef Py_ssize_t lo = self._trk - self.track_radius, hi = self._trk + self.track_radius
        cdef Py_ssize_t j, jl = -1
        cdef double rl = -INFINITY, v
        if lo < 0:
            lo = 0
        if hi > self.L - 1:
            hi = self.L - 1
        for j in range(lo, hi + 1):
            v = self.raw[j]
            if v * isdy > rl:           # nan never wins
                rl = v * isdy
                jl = j
        if jl < 0:
            return -1
        if jl == lo and lo > 0 and self.raw[lo - 1] * isdy > rl:
            return -1
        if jl == hi and hi < self.L - 1 and self.raw[hi + 1] * isdy > rl:
            return -1
        if rl < self.track_min_peak or rl < rmax - self.track_margin:
            return -1
        if self.track_ratio > 0.0 and 1.0 - rmax < self.track_ratio * (1.0 - rl):
            return -1           # the far peak explains the window far better
        return jl

    cdef inline void _set(self, int reason, double lag, double rmax, Py_ssize_t peak) noexcept nogil:
        self._reason = reason
        self._lag = lag
        self._rmax = rmax
        self._peak = peak

    cdef bint _ambiguous(self, Py_ssize_t jb, double rmax, double isdy) noexcept nogil:
        cdef double thr = rmax - self.ambiguity
        cdef double rj, rn
        cdef Py_ssize_t b, j, j1, sep = self.ambiguity_min_separation
        cdef Py_ssize_t L = self.L
        cdef const double* raw = self.raw
        for b in range(self.nblk):
            if not (self.bmax[b] * isdy >= thr):
                continue
            j1 = (b + 1) * SHE_BLOCK
            if j1 > L:
                j1 = L
            for j in range(b * SHE_BLOCK, j1):
                if j - jb <= sep and jb - j <= sep:
                    continue
                rj = raw[j] * isdy
                if not (rj >= thr):
                    continue
                if j > 0:
                    rn = raw[j - 1] * isdy
                    if not isnan(rn) and not (rj > rn):
                        continue
                if j < L - 1:
                    rn = raw[j + 1] * isdy
                    if not isnan(rn) and not (rj >= rn):
                        continue
                return True
        return False

    cdef double _step(self, double u, double y) noexcept nogil:
        cdef Py_ssize_t W = self.window
        cdef bint ev
        cdef double ub, yb, uo, yo, best
        cdef Py_ssize_t jb
        self.k += 1
        # a non-finite sample is stored as the channel's offset (0 here): harmless for the sums,
        # which stay exactly consistent with the stored history; the gate reports "non_finite"
        # until it has left every window, after which nothing of it remains
        ub = _offset_sample(u, &self.off_u, &self.off_u_set, &self.last_bad_u, self.k)
        yb = _offset_sample(y, &self.off_y, &self.off_y_set, &self.last_bad_y, self.k)
        # advance the three ring heads (newest sample at the head, older ones at higher indices)
        self.pu = _back(self.pu, self.NU)
        self.py = _back(self.py, self.NY)
        self.pr = _back(self.pr, self.M)
        _put2(self.ubuf, self.pu, self.NU, ub)
        _put2(self.ybuf, self.py, self.NY, yb)

        # incremental window sums and this step's ring coefficients
        uo = self.ubuf[self.pu + W]
        yo = self.ybuf[self.py + W]
        self.Su0 += ub - uo
        self.Suu0 += ub * ub - uo * uo
        self.Sy += yb - yo
        self.Syy += yb * yb - yo * yo
        self._ring_set(0, self.Su0, self.Suu0)
        ev = (self.k % self.decimation) == 0
        if ev and self.k < W + self.max_lag:
            self._set(R_WARMING, NAN, NAN, -1)
            self._corr_ok = False
            ev = False
        elif ev and (self.k - self.last_bad_u < W + self.max_lag
                     or self.k - self.last_bad_y < W):
            self._set(R_NON_FINITE, NAN, NAN, -1)
            self._corr_ok = False
            ev = False
        if ev:
            jb = she_update_eval(self.C, self.ubuf + self.pu + self.min_lag,
                                 self.ubuf + self.pu + self.min_lag + W, yb, yo,
                                 self.ringA + self.pr + self.min_lag,
                                 self.ringB + self.pr + self.min_lag,
                                 self.Sy, self.raw, self.bmax, self.L, &best)
            self._finish(jb, best)
        else:
            she_update(self.C, self.ubuf + self.pu + self.min_lag,
                       self.ubuf + self.pu + self.min_lag + W, yb, yo, self.L)
        self._maintain()
        return self._lag

    # ------------------------------------------------------------------ Python API
    def release_track(self):
        """Drop the peak track (the next accepted peak is searched globally): for a caller that
        knows the windows are corrupted, e.g. during contact."""
        self._release_track()

    cdef void _release_track(self) noexcept nogil:
        self._trk = -1
        self._far = 0

    def update(self, double u, double y):
        """Feed one sample pair; return the lag estimate [samples, sub-sample refined] or nan."""
        if self.ubuf == NULL:
            raise RuntimeError("DelayEstimator not initialised")
        return self._step(u, y)

    def update_many(self, u, y):
        """Feed arrays of samples; return the per-sample outputs of :meth:`update` (float64)."""
        if self.ubuf == NULL:
            raise RuntimeError("DelayEstimator not initialised")
        return _step_many(self, u, y)

    @property
    def lag(self):
        """Last estimate [samples], nan unless ``reason == "ok"``."""
        return self._lag

    @property
    def r_max(self):
        """Peak Pearson r of the last evaluation; nan when undefined (warm-up, flat, non-finite)."""
        return self._rmax

    @property
    def valid(self):
        """True when the last evaluation passed every gate."""
        return self._reason == R_OK

    @property
    def reason(self):
        """``"ok"``, ``"warming_up"``, ``"flat"``, ``"weak"``, ``"ambiguous"`` or ``"non_finite"``."""
        return _REASONS[self._reason]

    @property
    def reason_code(self):
        """Index of :attr:`reason` in ``estimator_cy.reference.REASONS`` (cheap per sample)."""
        return self._reason

    @property
    def peak_lag(self):
        """Integer lag [samples] of the maximum of r in the last evaluation, -1 if undefined."""
        return self.min_lag + self._peak if self._peak >= 0 else -1

    @property
    def samples_seen(self):
        """Samples fed since construction or :meth:`reset`."""
        return self.k

    @property
    def correlation(self):
        """Copy of r(n), n = min_lag..max_lag, of the last evaluation (nan where undefined)."""
        out = np.full(self.L, np.nan)
        cdef double[::1] ov = out
        cdef Py_ssize_t j
        if self._corr_ok and self.raw != NULL:
            for j in range(self.L):
                ov[j] = self.raw[j] * self._isdy
        return out

    def __repr__(self):
        return (f"DelayEstimator(window={self.window}, max_lag={self.max_lag}, "
                f"min_lag={self.min_lag}, decimation={self.decimation}, reason={self.reason!r}, "
                f"lag={self._lag!r})")


cdef class ConsensusEstimator:
    """A :class:`DelayEstimator` whose jumps a second one, over a longer window, confirms.

    ``primary`` sees every sample; ``secondary`` sees the mean of every ``sub`` samples (its
    lags and window in those units: ``sub`` = 2 costs it a quarter of the primary's work).
    The primary's estimate is the output. It is valid when it is within ``tol`` samples of
    the last valid output; a jump further than that is valid only when the secondary's
    current estimate agrees within ``tol``, or once the primary has stayed within ``tol`` of
    the new lag for ``persist`` evaluations (0: never). Otherwise reason ``"ambiguous"``.
    Same Python API as DelayEstimator (``lag``, ``r_max`` and ``samples_seen`` are the
    primary's).
    """
    # attributes and C methods: declared in _delay_estimator.pxd

    def __init__(self, DelayEstimator primary, DelayEstimator secondary, double tol,
                 Py_ssize_t persist=0, Py_ssize_t sub=1):
        if sub < 1:
            raise ValueError(f"sub must be >= 1, got {sub}")
        if not tol > 0:
            raise ValueError(f"tol must be > 0, got {tol}")
        self.primary = primary
        self.secondary = secondary
        self.tol = tol
        self.persist = persist if persist > 0 else 0
        self.sub = sub
        self._clear()

    cdef void _clear(self) noexcept:
        self._lag = self._last = self._cand = self._b = NAN
        self._su = self._sy = 0.0
        self._count = self._n = 0
        self._reason = R_WARMING

    cdef double _step(self, double u, double y) noexcept nogil:
        cdef double a = self.primary._step(u, y)
        self._su += u
        self._sy += y
        self._n += 1
        if self._n == self.sub:
            self._b = self.secondary._step(self._su / self.sub, self._sy / self.sub) * self.sub
            self._su = self._sy = 0.0
            self._n = 0
        self._reason = self.primary._reason
        self._lag = a
        if self._reason != R_OK:
            return self._lag
        if isfinite(self._last) and not fabs(a - self._last) <= self.tol \
                and not fabs(a - self._b) <= self.tol:
            # a jump the secondary does not confirm: valid once it has persisted
            if fabs(a - self._cand) <= self.tol:
                self._count += 1
            else:
                self._cand = a
                self._count = 1
            if self.persist == 0 or self._count < self.persist:
                self._reason = R_AMBIGUOUS
                self._lag = NAN
                return self._lag
        self._last = a
        self._count = 0
        self._cand = NAN
        return self._lag

    def release_track(self):
        """Drop both tracks and the last valid output (the next estimate is no jump)."""
        self._release_track()

    cdef void _release_track(self) noexcept nogil:
        self.primary._release_track()
        self.secondary._release_track()
        self._last = NAN

    def reset(self):
        self.primary.reset()
        self.secondary.reset()
        self._clear()

    def update(self, double u, double y):
        """Feed one sample pair; return the lag estimate [samples] or nan."""
        return self._step(u, y)

    def update_many(self, u, y):
        """Feed arrays of samples; return the per-sample outputs of :meth:`update`."""
        return _step_many(self, u, y)

    @property
    def lag(self):
        return self._lag

    @property
    def r_max(self):
        return self.primary._rmax

    @property
    def valid(self):
        return self._reason == R_OK

    @property
    def reason(self):
        return _REASONS[self._reason]

    @property
    def reason_code(self):
        return self._reason

    @property
    def window(self):
        return self.primary.window

    @property
    def samples_seen(self):
        return self.primary.k
