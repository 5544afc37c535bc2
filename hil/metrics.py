"""Summary metrics of a run (SI units), accumulated online as the rows are recorded.

:class:`RunStats` takes the record rows a block at a time (``add``) and holds only running
sums, extrema, a bounded history and two fixed-size quantile sketches, so its memory does not
depend on the length of the run. RMS values, maxima, counts and the first valid time are exact
(up to the order of summation); the percentiles (estimator error p95, lateness median/p99/p99.9)
come from :class:`QuantileSketch`, within 0.1 % relative (exact where a bucket holds one
distinct value, e.g. zero lateness). The functions ``tracking_metrics`` etc. compute the same
from whole columns (the keys of :data:`hil._cycle.ALL_COLUMNS`).
"""
from __future__ import annotations

import math

import numpy as np

from hil._cycle import ALL_COLUMNS

_I = {name: i for i, name in enumerate(ALL_COLUMNS)}
#: the columns the metrics use, and how many rows are gathered before they are processed
#: (numpy calls cost per call: a block of a flush interval alone would cost 10 % of a cycle)
USED = ("t", "x", "x_ref", "fwd_age", "rtt_true", "rtt_est", "rtt_corr", "f_ext", "f_ext_est",
        "lateness_s")
_USED_INDEX = [_I[name] for name in USED]
STATS_BLOCK = 1 << 13
#: ok rows (finite t and x) kept for the forward-delay-shifted reference: a command older than
#: this many recorded cycles is compared against the oldest reference kept
SHIFT_HISTORY = 1 << 16


def _finite(v: np.ndarray) -> np.ndarray:
    """The finite values of v (v itself when all are)."""
    ok = np.isfinite(v)
    return v if ok.all() else v[ok]


def _fin(v) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


class QuantileSketch:
    """Percentiles of non-negative values in fixed memory (log buckets, 2^-10 relative width).

    Each bucket keeps its count and sum; a percentile is interpolated between order statistics
    as ``np.percentile`` does, each order statistic taken as the mean of its bucket (the exact
    minimum and maximum at the ends). Negative values count as zero.
    """

    BITS = 10  # mantissa bits in the bucket index: 1024 buckets per power of two
    EMIN, EMAX = -60, 40  # 2^-60 .. 2^40 (values outside are clamped into the end buckets)

    def __init__(self) -> None:
        # the bucket is the top bits of the IEEE 754 pattern (monotonic for v >= 0)
        self._shift = 52 - self.BITS
        self._offset = (1023 + self.EMIN) << self.BITS
        nb = ((self.EMAX - self.EMIN) << self.BITS) + 1  # bucket 0: zero and below 2^EMIN
        self.count = np.zeros(nb, dtype=np.int64)
        self.total = np.zeros(nb)
        self.n = 0
        self.lo = math.inf
        self.hi = -math.inf

    def add(self, v: np.ndarray) -> None:
        v = _finite(np.asarray(v, dtype=float))
        if not v.size:
            return
        if v.min() < 0.0:
            v = np.maximum(v, 0.0)
        b = (v.view(np.int64) >> self._shift) - (self._offset - 1)
        np.clip(b, 0, self.count.size - 1, out=b)
        lo = int(b.min())
        b -= lo
        span = int(b.max()) + 1  # a block's values span few buckets: add over those only
        self.count[lo:lo + span] += np.bincount(b, minlength=span)
        self.total[lo:lo + span] += np.bincount(b, weights=v, minlength=span)
        self.n += v.size
        self.lo = min(self.lo, float(v.min()))
        self.hi = max(self.hi, float(v.max()))

    def _order_stat(self, i: int, cum: np.ndarray) -> float:
        if i <= 0:
            return self.lo
        if i >= self.n - 1:
            return self.hi
        b = int(np.searchsorted(cum, i, side="right"))
        return float(self.total[b] / self.count[b])

    def percentile(self, q: float) -> float:
        """The q-th percentile (q in [0, 100]); nan when empty."""
        if not self.n:
            return math.nan
        cum = np.cumsum(self.count)
        r = q / 100.0 * (self.n - 1)
        i = int(math.floor(r))
        a = self._order_stat(i, cum)
        if r == i:
            return a
        return a + (r - i) * (self._order_stat(i + 1, cum) - a)


class _Moments:
    """Count, sum of squares and maximum of |values| (finite ones)."""

    def __init__(self) -> None:
        self.n = 0
        self.sq = 0.0
        self.max = -math.inf

    def add(self, v: np.ndarray) -> None:
        v = _finite(v)
        if v.size:
            self.n += v.size
            with np.errstate(over="ignore"):
                self.sq += float(np.dot(v, v))
            self.max = max(self.max, float(v.max()), -float(v.min()))

    def rms(self) -> float | None:
        return _fin(math.sqrt(self.sq / self.n)) if self.n else None


class _Window:
    """The last ``size`` (at least) rows appended to a few parallel columns, amortised O(1)."""

    def __init__(self, size: int, ncols: int) -> None:
        self.size = size
        self.buf = np.empty((ncols, 2 * size))
        self.len = 0

    def extend(self, *cols: np.ndarray) -> np.ndarray:
        """Append the columns; returns a view of the kept rows (ncols, len), oldest first."""
        m = cols[0].size
        if self.len + m > self.buf.shape[1]:
            keep = min(self.len, self.size)
            if keep + m > self.buf.shape[1]:
                self.buf = np.empty((self.buf.shape[0], 2 * (keep + m)))
            self.buf[:, :keep] = self.buf[:, self.len - keep:self.len]
            self.len = keep
        for i, c in enumerate(cols):
            self.buf[i, self.len:self.len + m] = c
        self.len += m
        return self.buf[:, :self.len]


class RunStats:
    """Online tracking, estimator, reaction-force and lateness metrics of one run."""

    def __init__(self, sample_time_s: float, lateness: bool = True) -> None:
        """``lateness``: summarize the lateness column (only a wall-clock run has one)."""
        self.ts = sample_time_s
        self.with_lateness = lateness
        self.track = _Moments()
        self.shifted = _Moments()
        self.abs_x = -math.inf
        self.ok_rows = 0
        self._hist = _Window(SHIFT_HISTORY, 2)
        self.has_age = False
        self.first_valid_s: float | None = None
        self.after_first = 0
        self.valid_after_first = 0
        self.est_err = _Moments()
        self.est_err_q = QuantileSketch()
        self.corr_err = _Moments()
        self.contact_peak = -math.inf
        self.contact_rows = 0
        self.force_err = _Moments()
        self.lateness = QuantileSketch()
        # the used columns gathered column by column: the metrics then work on contiguous
        # columns (the same values, in the same order)
        self._cols = np.empty((len(USED), STATS_BLOCK))
        self._pending = 0

    def add(self, block: np.ndarray) -> None:
        """Rows of the record buffer (columns :data:`ALL_COLUMNS`), in cycle order (copied:
        the block may be reused once this returns)."""
        i, n = 0, block.shape[0]
        cols = self._cols
        while i < n:
            p = self._pending
            m = min(n - i, STATS_BLOCK - p)
            rows = block[i:i + m]
            for j, c in enumerate(_USED_INDEX):
                cols[j, p:p + m] = rows[:, c]
            self._pending = p + m
            i += m
            if self._pending == STATS_BLOCK:
                self._drain()

    def _drain(self) -> None:
        if self._pending:
            cols = self._cols[:, :self._pending]
            self._pending = 0
            self.add_columns({name: cols[j] for j, name in enumerate(USED)})

    def add_columns(self, c: dict) -> None:
        """The same from columns; each metric is taken where its columns are present."""
        if {"t", "x", "x_ref"} <= c.keys():
            self._tracking(c)
        if {"t", "rtt_true", "rtt_est", "rtt_corr"} <= c.keys():
            self._estimator(c)
        if {"f_ext", "f_ext_est"} <= c.keys():
            f, fe = c["f_ext"], c["f_ext_est"]
            ok = np.isfinite(f) & np.isfinite(fe)
            if ok.any():
                self.contact_peak = max(self.contact_peak, float(np.max(np.abs(f[ok]))))
                self.force_err.add(fe[ok] - f[ok])
        if self.with_lateness and "lateness_s" in c:
            self.lateness.add(c["lateness_s"])

    def _tracking(self, c: dict) -> None:
        t, x, xr = c["t"], c["x"], c["x_ref"]
        ok = np.isfinite(t) & np.isfinite(x)
        every = ok.all()
        if not every:
            t, x, xr = t[ok], x[ok], xr[ok]
        if not x.size:
            return
        self.ok_rows += x.size
        self.track.add(x - xr)
        self.abs_x = max(self.abs_x, float(x.max()), -float(x.min()))
        ht, hx = self._hist.extend(t, xr)
        age = c.get("fwd_age")
        if age is not None:
            self.has_age = True
            if not every:
                age = age[ok]
            have = np.isfinite(age)
            if not have.all():
                t, x, age = t[have], x[have], age[have]
            shifted = np.interp(t - age - self.ts, ht, hx)
            self.shifted.add(x - shifted)

    def _estimator(self, c: dict) -> None:
        t, truth, est, corr = c["t"], c["rtt_true"], c["rtt_est"], c["rtt_corr"]
        valid = np.isfinite(corr)
        if self.first_valid_s is None:
            if not valid.any():
                return
            first = int(np.argmax(valid))
            self.first_valid_s = float(t[first])
            sl = slice(first, None)
            t, truth, est, corr, valid = t[sl], truth[sl], est[sl], corr[sl], valid[sl]
        self.after_first += valid.size
        self.valid_after_first += int(np.count_nonzero(valid))
        err = _finite(np.abs(est - truth))
        self.est_err.add(err)
        self.est_err_q.add(err)
        self.corr_err.add(corr - truth)

    # -- results -------------------------------------------------------------------------
    def tracking(self) -> dict:
        """tracking_rms_m (x - x_ref), tracking_rms_shifted_m (x vs x_ref delayed by the forward
        delay of the command being applied), max_abs_x_m."""
        self._drain()
        have = self.ok_rows > 0
        return {"tracking_rms_m": self.track.rms() if have else None,
                "max_abs_x_m": _fin(self.abs_x) if have else None,
                "tracking_rms_shifted_m": self.shifted.rms() if have and self.has_age else None}

    def estimator(self) -> dict:
        """Delay-estimate quality against the recorded effective round trip (after the first
        valid estimate): rmse, p95 and max of |rtt_est - rtt_true|, first valid time."""
        self._drain()
        out: dict = {"first_valid_s": self.first_valid_s, "rtt_est_rmse_s": None,
                     "rtt_est_p95_s": None, "rtt_est_max_err_s": None, "rtt_corr_rmse_s": None,
                     "valid_fraction": None}
        if self.first_valid_s is None:
            return out
        out["valid_fraction"] = self.valid_after_first / self.after_first
        if self.est_err.n:
            out["rtt_est_rmse_s"] = self.est_err.rms()
            out["rtt_est_p95_s"] = _fin(self.est_err_q.percentile(95.0))
            out["rtt_est_max_err_s"] = _fin(self.est_err.max)
        out["rtt_corr_rmse_s"] = self.corr_err.rms()
        return out

    def reaction_force(self) -> dict:
        """Reaction-force estimate error relative to the peak true contact force."""
        self._drain()
        if not self.force_err.n or self.contact_peak <= 0.0:
            return {"contact_peak_N": None, "f_ext_rms_err_N": None, "f_ext_err_rel_peak": None}
        err = self.force_err.rms()
        return {"contact_peak_N": self.contact_peak, "f_ext_rms_err_N": err,
                "f_ext_err_rel_peak": err / self.contact_peak if err is not None else None}

    def lateness_summary(self) -> dict:
        """Wake-up lateness median, p99, p99.9 and max [s] (empty without lateness)."""
        self._drain()
        q = self.lateness
        if not q.n:
            return {}
        return {"lateness_median_s": q.percentile(50.0), "lateness_p99_s": q.percentile(99.0),
                "lateness_p999_s": q.percentile(99.9), "lateness_max_s": q.hi}


def _stats(c: dict, sample_time_s: float = 1.0) -> RunStats:
    s = RunStats(sample_time_s)
    s.add_columns(c)
    return s


def tracking_metrics(c: dict, sample_time_s: float) -> dict:
    """:meth:`RunStats.tracking` of whole columns."""
    return _stats(c, sample_time_s).tracking()


def estimator_metrics(c: dict, sample_time_s: float) -> dict:
    """:meth:`RunStats.estimator` of whole columns."""
    return _stats(c, sample_time_s).estimator()


def reaction_force_metrics(c: dict) -> dict:
    """:meth:`RunStats.reaction_force` of whole columns."""
    return _stats(c).reaction_force()


def lateness_metrics(late: np.ndarray) -> dict:
    """Lateness median/p99/p99.9/max [s] of a lateness column."""
    return _stats({"lateness_s": late}).lateness_summary()
