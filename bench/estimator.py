"""Delay estimator speed: the compiled kernel against the naive reference and the FFT method.

    .venv/bin/python bench/estimator.py [--quick]

For (window, lags) = (300, 500) and (3000, 5000) it times, in one run and on the same signals
(low-pass-filtered noise delayed by lags/3 samples plus a little noise), microseconds per sample
with the correlation evaluated at every sample (decimation 1):

* ours, ``DelayEstimator.update_many`` (the loop runs in C, GIL released);
* ours, per-call ``DelayEstimator.update`` from a Python loop (includes the call overhead);
* the naive reference (``ReferenceDelayEstimator``: Pearson per lag over explicit windows, O(W L)
  per step; only a few hundred steps for the big case, it is slow);
* the FFT normalised cross-correlation per step (``reference.fft_ncc_lag``, scipy.signal).

It also times the tracked estimator (``track_radius`` 8) and the session's consensus estimator
(the tracked one, its jumps confirmed by a second estimator over 1.5 windows fed means of
``hil.loop_params.consensus_sub`` samples: 2 for the first size, read as 1 kHz, 10 for the
second, read as 10 kHz, with the 10 ms agreement tolerance).

Every figure is the best of several repeats (``time.perf_counter``). Targets: ours <= 1 us/sample
at (300, 500) and <= 6 us/sample at (3000, 5000) with ``update_many``; FFT/ours >= 100 at (300, 500).
Exit status 0 when every target passes.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np
from scipy.signal import lfilter

from estimator_cy import DelayEstimator
from estimator_cy._delay_estimator import ConsensusEstimator
from estimator_cy.reference import ReferenceDelayEstimator, fft_ncc_lag
from hil.loop_params import consensus_sub


def signals(n, delay, seed=0):
    rng = np.random.default_rng(seed)
    u = lfilter([0.05], [1.0, -0.95], rng.standard_normal(n))
    u /= u.std()
    y = np.zeros(n)
    y[delay:] = u[:-delay]
    y += 0.02 * rng.standard_normal(n)
    return u, y


def best_of(repeats, fn):
    """Best per-sample time [s] of ``fn()``, which returns (elapsed seconds, samples)."""
    return min(t / k for t, k in (fn() for _ in range(repeats)))


def time_ours_many(w, lags, u, y, n, **kw):
    span = w + lags

    def run():
        e = DelayEstimator(w, lags, **kw)
        e.update_many(u[:span + 10], y[:span + 10])          # warm-up and the one exact rebuild
        t0 = time.perf_counter()
        out = e.update_many(u[span + 10:span + 10 + n], y[span + 10:span + 10 + n])
        t = time.perf_counter() - t0
        run.valid = float(np.isfinite(out).mean())
        return t, n

    return run


def time_consensus(w, lags, u, y, n, ts, ratio=1.5, track_radius=8, tol_s=0.01):
    """The session's consensus estimator at the period ``ts`` [s]: the tracked primary (w) and
    the secondary over ratio * w fed means of ``consensus_sub(tol_s, ts)`` samples (window,
    lags and radius in those units), agreement within ``tol_s`` [s]."""
    span = int(ratio * w) + lags
    sub = consensus_sub(tol_s, ts)

    def run():
        e = ConsensusEstimator(DelayEstimator(w, lags, track_radius=track_radius),
                               DelayEstimator(int(round(ratio * w / sub)), lags // sub,
                                              track_radius=max(1, track_radius // sub)),
                               tol_s / ts, 100, sub)
        e.update_many(u[:span + 10], y[:span + 10])
        t0 = time.perf_counter()
        e.update_many(u[span + 10:span + 10 + n], y[span + 10:span + 10 + n])
        return time.perf_counter() - t0, n

    return run


def time_ours_call(w, lags, u, y, n):
    span = w + lags
    ul = u[span + 10:span + 10 + n].tolist()
    yl = y[span + 10:span + 10 + n].tolist()

    def run():
        e = DelayEstimator(w, lags)
        e.update_many(u[:span + 10], y[:span + 10])
        upd = e.update
        t0 = time.perf_counter()
        for a, b in zip(ul, yl):
            upd(a, b)
        return time.perf_counter() - t0, n

    return run


def time_reference(w, lags, u, y, n):
    span = w + lags

    def run():
        r = ReferenceDelayEstimator(w, lags)
        r.update_many(u[:span], y[:span])
        t0 = time.perf_counter()
        for i in range(span, span + n):
            r.update(u[i], y[i])
        return time.perf_counter() - t0, n

    return run


def time_fft(w, lags, u, y, n):
    span = w + lags
    fft_ncc_lag(u[:span], y[span - w:span], 0, lags)         # import scipy.signal, plan caches

    def run():
        t0 = time.perf_counter()
        for k in range(span, span + n):
            fft_ncc_lag(u[k - span + 1:k + 1], y[k - w + 1:k + 1], 0, lags)
        return time.perf_counter() - t0, n

    return run


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer steps and repeats (noisier)")
    args = p.parse_args(argv)
    q = 0.2 if args.quick else 1.0

    # (window, lags, samples for update_many, per-call, reference steps, FFT steps, the period
    # [s] the size stands for: 0.3 s / 0.5 s at 1 kHz and at 10 kHz)
    cases = [(300, 500, 200_000, 50_000, 1000, 2000, 1e-3),
             (3000, 5000, 30_000, 10_000, 150, 300, 1e-4)]
    rows, results = [], {}
    for w, lags, n_many, n_call, n_ref, n_fft, ts in cases:
        n_many, n_call = max(1000, int(n_many * q)), max(500, int(n_call * q))
        n_ref, n_fft = max(20, int(n_ref * q)), max(50, int(n_fft * q))
        u, y = signals(w + lags + 20 + max(n_many, n_call, n_ref, n_fft), lags // 3)
        rep = 2 if args.quick else 5
        run_many = time_ours_many(w, lags, u, y, n_many)
        t_many = best_of(rep, run_many)
        t_track = best_of(rep, time_ours_many(w, lags, u, y, n_many, track_radius=8))
        t_cons = best_of(rep, time_consensus(w, lags, u, y, n_many, ts))
        t_call = best_of(rep, time_ours_call(w, lags, u, y, n_call))
        t_ref = best_of(1 if args.quick else 2, time_reference(w, lags, u, y, n_ref))
        t_fft = best_of(1 if args.quick else 3, time_fft(w, lags, u, y, n_fft))
        results[(w, lags)] = (t_many, t_fft, t_track, t_cons)
        rows.append((w, lags, t_many, t_call, t_ref, n_ref, t_fft, n_fft, run_many.valid, t_track))

    print(f"delay estimator, us/sample (evaluated every sample), {platform.processor() or platform.machine()}, "
          f"numpy {np.__version__}")
    hdr = (f"{'window':>6} {'lags':>5} | {'ours many':>9} {'ours call':>9} | {'reference':>10} {'(steps)':>7}"
           f" | {'FFT':>8} {'(steps)':>7} | {'ours/ref':>9} {'FFT/ours':>8} | valid")
    print(hdr)
    print("-" * len(hdr))
    for w, lags, t_many, t_call, t_ref, n_ref, t_fft, n_fft, valid, _t_track in rows:
        print(f"{w:>6} {lags:>5} | {t_many * 1e6:>9.3f} {t_call * 1e6:>9.3f} | {t_ref * 1e6:>10.1f} "
              f"{n_ref:>7} | {t_fft * 1e6:>8.1f} {n_fft:>7} | {t_many / t_ref:>9.2e} "
              f"{t_fft / t_many:>7.0f}x | {valid:.3f}")
    print("with peak tracking (track_radius 8): "
          + ", ".join(f"({w}, {lags}) {t_track * 1e6:.3f} us/sample, {t_track / t_many:.2f}x untracked, "
                      f"FFT/ours {t_fft / t_track:.0f}x"
                      for w, lags, t_many, _, _, _, t_fft, _, _, t_track in rows))
    print("with consensus (tracked, second window 1.5x, fed means of consensus_sub samples: "
          f"{consensus_sub(0.01, 1e-3)} at 1 kHz, {consensus_sub(0.01, 1e-4)} at 10 kHz): "
          + ", ".join(f"({w}, {lags}) {results[(w, lags)][3] * 1e6:.3f} us/sample, "
                      f"{results[(w, lags)][3] / results[(w, lags)][2]:.2f}x tracked, "
                      f"FFT/ours {results[(w, lags)][1] / results[(w, lags)][3]:.0f}x"
                      for w, lags, *_ in rows))
    print()
    targets = [
        ("ours <= 1 us/sample at (300, 500)", results[(300, 500)][0] * 1e6, "<=", 1.0),
        ("ours <= 6 us/sample at (3000, 5000)", results[(3000, 5000)][0] * 1e6, "<=", 6.0),
        ("FFT/ours >= 100 at (300, 500)", results[(300, 500)][1] / results[(300, 500)][0], ">=",
         100.0),
        ("FFT/ours (tracking) >= 100 at (300, 500)",
         results[(300, 500)][1] / results[(300, 500)][2], ">=", 100.0),
        ("FFT/ours (tracking) >= 100 at (3000, 5000)",
         results[(3000, 5000)][1] / results[(3000, 5000)][2], ">=", 100.0),
        ("tracking costs <= 2x per sample at (300, 500)",
         results[(300, 500)][2] / results[(300, 500)][0], "<=", 2.0),
        ("consensus costs <= 2x the tracked estimator per sample at (300, 500)",
         results[(300, 500)][3] / results[(300, 500)][2], "<=", 2.0),
        ("FFT/ours (consensus) >= 100 at (300, 500)",
         results[(300, 500)][1] / results[(300, 500)][3], ">=", 100.0),
        ("FFT/ours (consensus) >= 100 at (3000, 5000)",
         results[(3000, 5000)][1] / results[(3000, 5000)][3], ">=", 100.0),
    ]
    ok_all = True
    for name, value, op, limit in targets:
        ok = value <= limit if op == "<=" else value >= limit
        ok_all &= ok
        print(f"{'PASS' if ok else 'FAIL'}  {name}: {value:.3f}")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
