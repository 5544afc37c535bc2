"""Tests of the compiled delay estimator against the naive numpy reference (the oracle).

Signals: low-pass-filtered white noise (first-order, pole 0.95, scaled to unit variance) as u; y is
u delayed by D(k) samples (linear interpolation at k - D(k)) plus a little white noise. All seeds
are fixed.
"""
import math

import numpy as np
import pytest

from estimator_cy import DelayEstimator
from estimator_cy.reference import (
    ReferenceDelayEstimator,
    fft_ncc_lag,
    pearson_lags,
)


def lp_noise(n, seed, pole=0.95):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n)
    out = np.empty(n)
    acc = 0.0
    a = 1.0 - pole
    # first-order low pass, written out so the test needs only numpy
    for i in range(n):
        acc += a * (x[i] - acc)
        out[i] = acc
    return out / out.std()


def delayed(u, delay, noise=0.01, seed=1):
    """y[k] = u(k - D(k)) (linear interpolation; 0 before the start) + white noise."""
    n = u.shape[0]
    k = np.arange(n, dtype=np.float64)
    d = np.broadcast_to(np.asarray(delay, dtype=np.float64), (n,))
    y = np.interp(k - d, k, u, left=0.0)
    if noise:
        y = y + noise * np.random.default_rng(seed).standard_normal(n)
    return y


def run_pair(est, ref, u, y):
    """Feed both sample by sample; return per-step (reason, r_max, peak, lag) arrays for both."""
    n = u.shape[0]
    rec = {name: dict(reason=[], r_max=np.empty(n), peak=np.empty(n, dtype=int), lag=np.empty(n))
           for name in ("est", "ref")}
    for i in range(n):
        for name, e in (("est", est), ("ref", ref)):
            lag = e.update(u[i], y[i])
            r = rec[name]
            r["reason"].append(e.reason)
            r["r_max"][i] = e.r_max
            r["peak"][i] = e.peak_lag
            r["lag"][i] = lag
            assert (lag == e.lag) or (math.isnan(lag) and math.isnan(e.lag))
    return rec["est"], rec["ref"]


def compare(a, b):
    assert a["reason"] == b["reason"]
    reasons = np.array(a["reason"])
    defined = np.isin(reasons, ["ok", "weak", "ambiguous"])
    np.testing.assert_array_equal(a["peak"], b["peak"])
    np.testing.assert_allclose(a["r_max"][defined], b["r_max"][defined], rtol=0, atol=1e-9)
    assert np.isnan(a["r_max"][~defined]).all() and np.isnan(b["r_max"][~defined]).all()
    ok = reasons == "ok"
    np.testing.assert_allclose(a["lag"][ok], b["lag"][ok], rtol=0, atol=1e-7)
    assert np.isnan(a["lag"][~ok]).all() and np.isnan(b["lag"][~ok]).all()
    return reasons


# (window, min_lag, max_lag, decimation, true delay)
ORACLE_SETS = [
    (64, 0, 40, 1, 17.3),
    (100, 5, 60, 3, 33.0),
    (50, 10, 30, 1, 10.0),   # the peak sits on the lower edge: no sub-sample refinement there
    (37, 2, 70, 5, 55.6),
]


@pytest.mark.parametrize("window,min_lag,max_lag,decimation,delay", ORACLE_SETS)
def test_matches_reference_every_step(window, min_lag, max_lag, decimation, delay):
    n = 10_000
    u = lp_noise(n, seed=window)
    y = delayed(u, delay, noise=0.05, seed=window + 1)
    kw = dict(window=window, min_lag=min_lag, max_lag=max_lag, decimation=decimation)
    est, ref = DelayEstimator(**kw), ReferenceDelayEstimator(**kw)
    a, b = run_pair(est, ref, u, y)
    reasons = compare(a, b)
    assert (reasons == "ok").mean() > 0.9
    np.testing.assert_allclose(est.correlation, ref.correlation, rtol=0, atol=1e-9)


def test_matches_reference_through_every_gate():
    """Flat, non-finite, weak, ambiguous and DC segments: reasons and values agree every step."""
    n = 14_000
    rng = np.random.default_rng(7)
    u = lp_noise(n, seed=3)
    y = delayed(u, 20.0, noise=0.02, seed=4)
    u[3000:4200] = 0.3                              # flat (both)
    y[3000:4200] = 0.3
    u[6500] = np.nan                                 # non-finite in u
    y[7000] = np.inf                                 # non-finite in y
    y[8000:9000] = rng.standard_normal(1000)         # uncorrelated: weak
    t = np.arange(9000, 10600)
    u[t] = np.sin(2 * np.pi * t / 23.0) + 0.01 * rng.standard_normal(t.size)  # ambiguous
    y[t] = np.sin(2 * np.pi * (t - 20) / 23.0) + 0.01 * rng.standard_normal(t.size)
    u[11000:] += 500.0                                # DC offset appearing mid-run
    y[11000:] -= 250.0
    kw = dict(window=80, min_lag=0, max_lag=50, decimation=2)
    est, ref = DelayEstimator(**kw), ReferenceDelayEstimator(**kw)
    a, b = run_pair(est, ref, u, y)
    reasons = set(compare(a, b))
    assert reasons == {"ok", "warming_up", "flat", "weak", "ambiguous", "non_finite"}
    np.testing.assert_allclose(est.correlation, ref.correlation, rtol=0, atol=1e-9)


def test_update_many_equals_update():
    u = lp_noise(5000, seed=11)
    y = delayed(u, 12.5, seed=12)
    y[2500] = np.nan
    e1, e2 = DelayEstimator(120, 30, 2, 3), DelayEstimator(120, 30, 2, 3)
    out1 = e1.update_many(u, y)
    out2 = np.array([e2.update(a, b) for a, b in zip(u, y)])
    np.testing.assert_array_equal(out1, out2)
    assert e1.reason == e2.reason and e1.r_max == e2.r_max


def test_warm_up_and_decimation_hold():
    w, lmax, dec = 50, 20, 4
    u = lp_noise(2000, seed=5)
    y = delayed(u, 7.0, seed=6)
    e = DelayEstimator(w, lmax, decimation=dec)
    reasons = []
    out = np.empty(u.size)
    for i in range(u.size):
        out[i] = e.update(u[i], y[i])
        reasons.append(e.reason)
    assert e.samples_seen == u.size
    first = next(i for i, r in enumerate(reasons) if r != "warming_up")
    # the first evaluation at or after W + max_lag samples (k counted from 1, k % dec == 0)
    k0 = -(-(w + lmax) // dec) * dec
    assert first == k0 - 1
    for k in range(k0 + 1, u.size + 1):          # held between evaluations
        if k % dec:
            assert out[k - 1] == out[k - 2] or (np.isnan(out[k - 1]) and np.isnan(out[k - 2]))
    assert abs(out[-1] - 7.0) < 0.3


def test_reset_equals_fresh():
    u = lp_noise(3000, seed=8)
    y = delayed(u, 9.0, seed=9)
    e = DelayEstimator(100, 25)
    e.update_many(u[::-1] * 1e3 + 7.0, y)
    e.reset()
    assert e.reason == "warming_up" and math.isnan(e.lag) and e.samples_seen == 0
    np.testing.assert_array_equal(e.update_many(u, y), DelayEstimator(100, 25).update_many(u, y))


# ----------------------------------------------------------------- recovery of known delays
def _errors(est, u, y, truth, skip):
    out = est.update_many(u, y)
    ok = ~np.isnan(out)
    ok[:skip] = False
    return out, np.abs(out[ok] - truth[ok]), ok


def test_constant_delay_recovered():
    """Constant fractional delay 23.4 samples: every valid estimate within 0.2 samples (the
    parabolic refinement is biased by about 0.07 samples towards the integer at 0.4)."""
    n = 20_000
    u = lp_noise(n, seed=21)
    y = delayed(u, 23.4, noise=0.01, seed=22)
    out, err, ok = _errors(DelayEstimator(300, 60), u, y, np.full(n, 23.4), 360)
    assert ok.mean() > 0.95
    assert err.max() < 0.2 and np.median(err) < 0.1


def test_step_delay_recovered():
    """Delay jumps 20 -> 45 samples at k = 10000: within 0.25 samples outside the transition."""
    n, w = 20_000, 300
    d = np.where(np.arange(n) < 10_000, 20.0, 45.0)
    u = lp_noise(n, seed=23)
    y = delayed(u, d, noise=0.01, seed=24)
    est = DelayEstimator(w, 80)
    out = est.update_many(u, y)
    before = out[w + 80:10_000]
    after = out[10_000 + w + 50:]      # window entirely after the jump (plus the delay)
    assert np.isfinite(before).mean() > 0.95 and np.isfinite(after).mean() > 0.95
    assert np.nanmax(np.abs(before - 20.0)) < 0.25
    assert np.nanmax(np.abs(after - 45.0)) < 0.25


def test_sine_delay_tracked():
    """D(k) = 30 + 8 sin(2 pi k / 6000): the estimate tracks the delay averaged over the y-window
    (y[k-W+1..k]) within 0.5 samples."""
    n, w = 30_000, 200
    k = np.arange(n)
    d = 30.0 + 8.0 * np.sin(2 * np.pi * k / 6000.0)
    u = lp_noise(n, seed=25)
    y = delayed(u, d, noise=0.01, seed=26)
    c = np.concatenate(([0.0], np.cumsum(d)))
    truth = np.full(n, np.nan)
    truth[w - 1:] = (c[w:] - c[:-w]) / w             # mean of D over the window ending at k
    out, err, ok = _errors(DelayEstimator(w, 60, 10), u, y, truth, w + 60)
    assert ok.mean() > 0.95
    assert err.max() < 0.5 and np.median(err) < 0.15


# ----------------------------------------------------------------- gates
def test_flat_input_gives_flat():
    e = DelayEstimator(50, 20)
    out = e.update_many(np.zeros(500), np.zeros(500))
    assert np.isnan(out).all() and e.reason == "flat" and math.isnan(e.r_max)
    assert not e.valid and np.isnan(e.correlation).all()
    e = DelayEstimator(50, 20)
    e.update_many(np.full(500, 5.0), lp_noise(500, seed=1))    # u flat at every lag
    assert e.reason == "flat" and np.isnan(e.correlation).all()
    e = DelayEstimator(50, 20)
    e.update_many(lp_noise(500, seed=1), np.full(500, -3.0))   # y flat
    assert e.reason == "flat"


def test_weak_and_ambiguous():
    n = 3000
    rng = np.random.default_rng(31)
    e = DelayEstimator(300, 50)
    e.update_many(rng.standard_normal(n), rng.standard_normal(n))
    assert e.reason == "weak" and e.r_max < 0.5 and math.isnan(e.lag)
    t = np.arange(n)
    e = DelayEstimator(300, 50)
    e.update_many(np.sin(2 * np.pi * t / 20.0), np.sin(2 * np.pi * (t - 7) / 20.0))
    assert e.reason == "ambiguous" and e.r_max > 0.99 and math.isnan(e.lag)
    assert e.peak_lag in (7, 27, 47)


@pytest.mark.parametrize("bad,channel,decimation", [(np.nan, "u", 1), (np.inf, "y", 1),
                                                     (-np.inf, "u", 2)])
def test_non_finite_recovers_completely(bad, channel, decimation):
    n, w, lmax, j = 8000, 150, 40, 3001
    u = lp_noise(n, seed=41)
    y = delayed(u, 14.2, seed=42)
    (u if channel == "u" else y)[j:j + 5] = bad
    e = DelayEstimator(w, lmax, decimation=decimation)
    out = e.update_many(u[:j + 5], y[:j + 5])
    assert e.reason == "non_finite" or (decimation > 1 and np.isnan(out[-decimation:]).any())
    out = np.concatenate((out, e.update_many(u[j + 5:], y[j + 5:])))
    # while the bad samples are inside the history the windows span: non-finite
    span = w + lmax if channel == "u" else w
    assert np.isnan(out[j + decimation:j + 5 + span - 1]).all()
    # after the windows refill: identical to a fresh estimator fed only the clean tail
    tail = slice(j + 5, n)
    fresh = DelayEstimator(w, lmax, decimation=decimation)
    ref_out = fresh.update_many(u[tail], y[tail])
    start = j + 5 + w + lmax
    np.testing.assert_allclose(out[start:], ref_out[w + lmax:], rtol=0, atol=1e-9)
    assert np.isfinite(out[start:]).mean() > 0.95
    assert abs(e.r_max - fresh.r_max) < 1e-9 and e.reason == fresh.reason
    np.testing.assert_allclose(e.correlation, fresh.correlation, rtol=0, atol=1e-9)


def test_large_dc_offset():
    n = 12_000
    u = lp_noise(n, seed=51)
    y = delayed(u, 18.6, seed=52)
    e0, e1 = DelayEstimator(200, 40), DelayEstimator(200, 40)
    out0, out1 = [], []
    r0, r1 = np.empty(n), np.empty(n)
    for i in range(n):
        out0.append(e0.update(u[i], y[i]))
        out1.append(e1.update(u[i] + 1e6, y[i] - 3e5))
        r0[i], r1[i] = e0.r_max, e1.r_max
    out0, out1 = np.array(out0), np.array(out1)
    valid = ~np.isnan(out0)
    assert valid.mean() > 0.95
    np.testing.assert_array_equal(valid, ~np.isnan(out1))
    np.testing.assert_allclose(out1[valid], out0[valid], rtol=0, atol=1e-5)
    np.testing.assert_allclose(r1[valid], r0[valid], rtol=0, atol=1e-8)
    assert np.abs(out1[valid] - 18.6).max() < 0.2


def test_dc_offset_appearing_mid_run_is_removed():
    """A 1e6 offset switched on after the start: once it fills the windows, precision is back."""
    n, w, lmax = 12_000, 200, 40
    u = lp_noise(n, seed=53)
    y = delayed(u, 11.0, seed=54)
    du, dy = u.copy(), y.copy()
    du[4000:] += 1e6
    dy[4000 + 11:] += 1e6
    a = DelayEstimator(w, lmax).update_many(u, y)
    e = DelayEstimator(w, lmax)
    b = e.update_many(du, dy)
    settle = 4000 + 11 + w + lmax + w      # windows past the offset step, then one re-centring
    np.testing.assert_allclose(b[settle:], a[settle:], rtol=0, atol=1e-5)
    ref = ReferenceDelayEstimator(w, lmax)
    ref.update_many(du[-(w + lmax):], dy[-(w + lmax):])
    assert abs(e.r_max - ref.r_max) < 1e-9


@pytest.mark.parametrize("dc", [0.0, 1e4])
def test_no_drift_after_a_million_samples(dc):
    """10^6 samples: the incremental r equals an exact recomputation to 1e-9 (also while a large,
    slowly wandering DC level forces repeated re-centring)."""
    n, w, lmin, lmax = 1_000_000, 100, 5, 60
    rng = np.random.default_rng(61)
    x = rng.standard_normal(n)
    # cheap smooth signal: moving sum of white noise (no Python loop over 1e6 samples)
    c = np.concatenate(([0.0], np.cumsum(x)))
    u = (c[16:] - c[:-16])[:n - 15] / 4.0
    m = u.size
    k = np.arange(m)
    u = u + dc * np.sin(2 * np.pi * k / 1e7)        # up to ~6e3, 0.6 per window
    y = np.empty(m)
    y[:23] = 0.0
    y[23:] = u[:-23]
    y += 0.05 * rng.standard_normal(m) + 0.5 * dc
    e = DelayEstimator(w, lmax, lmin)
    out = e.update_many(u, y)
    assert np.isfinite(out[-1000:]).all()
    r_exact = pearson_lags(u[-(w + lmax):], y[-w:], lmin, lmax)
    np.testing.assert_allclose(e.correlation, r_exact, rtol=0, atol=1e-9)
    assert abs(e.r_max - np.nanmax(r_exact)) < 1e-9
    assert e.peak_lag == 23


def test_fft_baseline_agrees_with_reference():
    u = lp_noise(800, seed=71)
    y = delayed(u, 31.3, seed=72)
    lag, r_max, r = fft_ncc_lag(u, y[-300:], 3, 120)
    r_ref = pearson_lags(u, y[-300:], 3, 120)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-9)
    ref = ReferenceDelayEstimator(300, 120, 3)
    ref.update_many(u[-420:], y[-420:])
    assert abs(lag - ref.lag) < 1e-6 and abs(r_max - ref.r_max) < 1e-9


# ----------------------------------------------------------------- API
@pytest.mark.parametrize("kwargs,name", [
    (dict(window=1, max_lag=10), "window"),
    (dict(window=10.5, max_lag=10), "window"),
    (dict(window=True, max_lag=10), "window"),
    (dict(window=10, max_lag=-1), "max_lag"),
    (dict(window=10, max_lag=5, min_lag=6), "max_lag"),
    (dict(window=10, max_lag=5, min_lag=-1), "min_lag"),
    (dict(window=10, max_lag=5, decimation=0), "decimation"),
    (dict(window=10, max_lag=5, min_variance=-1.0), "min_variance"),
    (dict(window=10, max_lag=5, min_variance=float("nan")), "min_variance"),
    (dict(window=10, max_lag=5, min_peak=1.5), "min_peak"),
    (dict(window=10, max_lag=5, ambiguity=-0.1), "ambiguity"),
    (dict(window=10, max_lag=5, ambiguity_min_separation=-1), "ambiguity_min_separation"),
    (dict(window=10, max_lag=5, recompute_every=-2), "recompute_every"),
])
@pytest.mark.parametrize("cls", [DelayEstimator, ReferenceDelayEstimator])
def test_argument_validation(cls, kwargs, name):
    with pytest.raises(ValueError, match=name):
        cls(**kwargs)


def test_attributes_and_shapes():
    e = DelayEstimator(40, 25, 5, 2)
    assert (e.window, e.min_lag, e.max_lag, e.decimation) == (40, 5, 25, 2)
    assert e.reason == "warming_up" and not e.valid and math.isnan(e.r_max)
    assert e.correlation.shape == (21,) and e.correlation.dtype == np.float64
    with pytest.raises(AttributeError):
        e.window = 3
    with pytest.raises(AttributeError):
        e.lag = 1.0
    with pytest.raises(ValueError):
        e.update_many(np.zeros(3), np.zeros(4))
    out = e.update_many([0.0, 1.0], np.array([1, 2], dtype=np.int32))
    assert out.dtype == np.float64 and out.shape == (2,)
    assert isinstance(e.update(0.5, 0.5), float)


# ---------------------------------------------------------------------------- peak tracking

def _jittered_step(seed, n=3000, before=40, after=70, step_at=1500, noise=0.4):
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    u = lfilter([0.1], [1, -0.9], rng.standard_normal(n))
    d = np.where(np.arange(n) < step_at, before, after)
    d = d + np.round(rng.standard_normal(n) * 2).astype(int) * (rng.random(n) < 0.3)
    y = np.array([u[k - d[k]] if k >= d[k] else 0.0 for k in range(n)])
    return u, y + noise * rng.standard_normal(n)


@pytest.mark.parametrize("seed", range(4))
def test_tracking_kernel_matches_the_numpy_reference(seed):
    u, y = _jittered_step(seed)
    kw = dict(window=80, max_lag=120, min_peak=0.5, track_radius=6, track_margin=0.1,
              track_min_peak=0.3, track_switch=15, decimation=1 + seed % 2)
    est, ref = DelayEstimator(**kw), ReferenceDelayEstimator(**kw)
    a, b = est.update_many(u, y), ref.update_many(u, y)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.nanmax(np.abs(a - b)) < 1e-9
    assert est.reason == ref.reason


def test_tracking_follows_a_persistent_step_and_has_no_far_outliers():
    u, y = _jittered_step(7, noise=0.15)
    est = DelayEstimator(80, 120, min_peak=0.5, track_radius=6, track_min_peak=0.3,
                         track_switch=15)
    lag = est.update_many(u, y)
    before, after = lag[600:1500], lag[1500 + 80 + 30:]
    assert np.nanmax(np.abs(before - 40)) < 6 and np.nanmax(np.abs(after - 70)) < 6
    # the new lag is taken within a window plus the switch time of the step
    first_new = 1500 + int(np.argmax(np.abs(lag[1500:] - 70) < 3))
    assert first_new <= 1500 + 80 + 15 + 5


def _periodic_step(noise=0.2, period=30, before=40, after=70, n=3000, at=1500):
    """u: a sine of ``period`` samples plus low-pass noise; y: u delayed ``before`` samples up to
    ``at``, ``after`` from there on (after - before = one period: the old lag stays a strong
    peak of r, a little under the new one)."""
    k = np.arange(n)
    u = np.sin(2 * np.pi * k / period) + noise * lp_noise(n, 4)
    d = np.where(k < at, before, after)
    y = np.array([u[i - d[i]] if i >= d[i] else 0.0 for i in range(n)])
    return u, y + 0.02 * np.random.default_rng(6).standard_normal(n)


@pytest.mark.parametrize("ratio", [0.0, 0.5])
def test_track_gives_way_to_a_far_peak_that_fits_far_better(ratio):
    u, y = _periodic_step()
    kw = dict(window=90, max_lag=100, min_peak=0.5, track_radius=6, track_margin=0.1,
              track_min_peak=0.3, track_switch=15, track_ratio=ratio)
    est, ref = DelayEstimator(**kw), ReferenceDelayEstimator(**kw)
    a, b = est.update_many(u, y), ref.update_many(u, y)
    assert est.track_ratio == ratio
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.nanmax(np.abs(a - b)) < 1e-9
    r = est.correlation
    # the old lag is still within the margin of the new peak at the end ...
    assert r[70] - 0.1 < r[40] < r[70] and 1.0 - r[70] < 0.5 * (1.0 - r[40])
    # ... so only the ratio lets the track move to it
    assert np.nanmedian(a[-500:]) == pytest.approx(70 if ratio else 40, abs=1)


def test_release_track_makes_the_next_peak_global():
    u, y = _jittered_step(3)
    est = DelayEstimator(80, 120, min_peak=0.5, track_radius=6, track_switch=1000)
    est.update_many(u[:1500], y[:1500])
    est.release_track()
    out = est.update_many(u[1500:], y[1500:])
    # without the track a switch of 1000 evaluations would hold the old lag to the end
    assert np.nanmedian(out[-500:]) == pytest.approx(70, abs=2)


def test_tracking_arguments_are_checked():
    with pytest.raises(ValueError, match="track_switch"):
        DelayEstimator(10, 5, track_switch=0)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="track_ratio"):
            DelayEstimator(10, 5, track_ratio=bad)
    with pytest.raises(ValueError, match="track_radius"):
        DelayEstimator(10, 5, track_radius=-1)


# ---------------------------------------------------------------------------- shaper: age, confidence

def test_shaper_adds_the_feedback_age_and_removes_its_window_mean():
    from estimator_cy import DelayShaper

    sh = DelayShaper(0.2, 1e6, 0.001, age_window=10)
    # the raw estimate (window mean of the effective round trip) includes the mean age 0.002 s
    ages = np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 0.004, 0.004, 0.004, 0.004, 0.004], 5)
    out = sh.update_many(np.full(ages.size, 0.202), None, ages)
    assert out[-1] == pytest.approx(0.200 + 0.004)
    assert out[-6] == pytest.approx(0.200)
    assert sh.value == pytest.approx(0.200)


def test_shaper_confidence_falls_without_estimates_and_recovers():
    from estimator_cy import DelayShaper

    sh = DelayShaper(0.2, 0.5, 0.001, confidence_tau_s=0.1)
    sh.update_many(np.full(1000, 0.2))
    assert sh.confidence > 0.99
    sh.update_many(np.full(500, np.nan))
    assert sh.confidence < 0.01
    sh.update_many(np.full(100, 0.2))
    assert 0.5 < sh.confidence < 0.7          # 1 - exp(-1) after one time constant


def _shaper_reference(raw, accept, initial, rate, ts, hold_after):
    """Plain-Python DelayShaper without ages: target from accepted finite raws, dropped (set to
    the value) after more than ``hold_after`` cycles without one, value rate-limited."""
    value = target = initial
    idle = 0
    out = []
    step_max = rate * ts
    for r, a in zip(raw, accept):
        ok = bool(a) and math.isfinite(r)
        if ok:
            target, idle = r, 0
        else:
            idle += 1
            if hold_after > 0 and idle > hold_after:
                target = value
        value += min(step_max, max(-step_max, target - value))
        out.append(value)
    return np.array(out)


@pytest.mark.parametrize("hold_s", [0.0, 0.005, 0.02])
def test_shaper_hold_matches_the_python_reference(hold_s):
    from estimator_cy import DelayShaper

    rng = np.random.default_rng(11)
    n = 3000
    raw = 0.2 + 0.08 * rng.standard_normal(n).cumsum() / np.sqrt(n)
    raw[rng.random(n) < 0.05] = np.nan
    accept = (rng.random(n) < 0.3).repeat(1)            # long runs of rejections ...
    accept[::7] = True                                   # ... broken now and then
    accept[rng.random(n) < 0.2] = False
    sh = DelayShaper(0.2, 0.5, 0.001, hold_after_s=hold_s)
    out = sh.update_many(raw, accept.astype(np.uint8))
    ref = _shaper_reference(raw, accept, 0.2, 0.5, 0.001, int(hold_s / 0.001 + 0.5))
    assert sh.hold_after == int(hold_s / 0.001 + 0.5)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-15)


def test_shaper_stops_pursuing_a_target_that_is_no_longer_accepted():
    from estimator_cy import DelayShaper

    # a false peak 150 ms off, accepted for 3 cycles, then 300 cycles of rejections
    raw = np.r_[np.full(3, 0.05), np.full(300, np.nan)]
    acc = np.r_[np.ones(3), np.zeros(300)].astype(np.uint8)
    held = DelayShaper(0.2, 0.5, 0.001, hold_after_s=0.02).update_many(raw, acc)
    old = DelayShaper(0.2, 0.5, 0.001, hold_after_s=0.0).update_many(raw, acc)
    # moves for the 3 accepted cycles and the 20 of the hold, then stays: 23 x 0.5 ms
    assert held[-1] == pytest.approx(0.2 - 23 * 0.0005, abs=1e-12)
    assert np.all(held[23:] == held[-1])
    # without the hold it slews on toward the rejected target for the whole 0.3 s
    assert old[-1] == pytest.approx(0.05, abs=1e-12)


def test_master_side_holds_the_reconstruction_while_the_feedback_is_held():
    from estimator_cy._control import KIND_SMITH_ADAPTIVE, MasterSide

    def run(hold, fb):
        m = MasterSide(KIND_SMITH_ADAPTIVE, 0.001, 0.5, 900.0, 60.0, 100.0, 1.0,
                       dither_N=0.05, seed=3, hold_stale_feedback=hold)
        y, stale = [], []
        for k, (x, v) in enumerate(fb):
            m.py_step(x, v, 0.01 * math.sin(k * 0.003), 0.0, 0.2)
            y.append(m.y_f)
            stale.append(m.feedback_stale)
        return np.array(y), np.array(stale)

    rng = np.random.default_rng(2)
    fb = [(1e-6 * k, 1e-3 * rng.standard_normal()) for k in range(300)]
    for k in range(120, 180):                            # 60 cycles without a packet
        fb[k] = fb[119]
    y_hold, stale = run(True, fb)
    y_free, stale_free = run(False, fb)
    assert np.array_equal(stale, stale_free)
    assert not stale[:120].any() and stale[120:180].all() and not stale[180:].any()
    # fresh steps: identical; held steps: y_f keeps its last fresh value
    assert np.array_equal(y_hold[:120], y_free[:120])
    assert np.all(y_hold[120:180] == y_hold[119])
    assert np.ptp(y_free[120:180]) > 0                   # the CDOB's own y_f moves on
    assert y_hold[180] == y_free[180]                    # the CDOB itself was never held


# ---------------------------------------------------------------------------- in the loop

def test_self_correcting_smith_recovers_from_a_route_change_within_the_bound(tmp_path):
    """A synthetic route change (+60 ms, persistent) with AR(1) jitter: the shaped estimate is
    more than 40 ms off for at most 0.5 s, and the run completes."""
    from hil.config import load_config
    from hil.scenarios import resolve
    from hil.session import Session
    from hil.traces import ar1

    rng = np.random.default_rng(5)
    t = np.arange(12001) * 0.001
    rtt = 0.15 + 0.06 * (t >= 6.0) + ar1(rng, t.size, 0.002, 0.03, 0.001)
    path = tmp_path / "route.csv"
    with open(path, "w") as fh:
        fh.write("t,forward,backward\n")
        for row in zip(t, rtt / 2, rtt / 2):
            fh.write("%.3f,%.6f,%.6f\n" % row)
    cfg = load_config(resolve("trace-replay"), [f"link.round_trip.file={path}",
                                                "duration_s=11", "controller.smith_delay_s=0.15"])
    res = Session(cfg, out_dir=None).run()
    assert res.outcome == "completed", res.stop_reason
    c = res.columns
    err = np.abs(c["rtt_est"] - c["rtt_true"])
    after = err[6000:]
    big = np.concatenate([[0], (after > 0.040).astype(int), [0]])
    runs = np.flatnonzero(np.diff(big) == -1) - np.flatnonzero(np.diff(big) == 1)
    assert runs.max(initial=0) * 0.001 <= 0.5
    assert np.nanmedian(err[8000:]) < 0.005


# ---------------------------------------------------------------------------- confidence in the loop

def _run(name, *overrides, out_dir=None):
    from hil.config import load_config
    from hil.scenarios import resolve
    from hil.session import Session

    s = Session(load_config(resolve(name), list(overrides)), out_dir=out_dir)
    return s, s.run()


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_confidence_is_recorded_per_sample(tmp_path, fmt):
    from hil._cycle import COLUMNS
    from hil.recorder import read_samples

    _run("thesis7-self-correcting-sine", "duration_s=2", f"recording.format={fmt}",
         out_dir=tmp_path)
    if fmt == "csv":
        # samples.csv keeps its 18 columns; the confidence is a diagnostics column
        assert (tmp_path / "samples.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
        assert "confidence" in (tmp_path / "diagnostics.csv").read_text().splitlines()[0]
    c = read_samples(tmp_path)[0]
    conf, t = np.asarray(c["confidence"]), np.asarray(c["t"])
    assert conf.size == 2000 and np.all((conf >= 0.0) & (conf <= 1.0))
    # no accepted estimate in warm-up (0.57 s): it falls; accepted estimates bring it back
    assert conf[(t > 0.5) & (t < 0.57)].max() < 0.2
    assert conf[t > 1.8].min() > 0.9


def test_low_confidence_below_a_threshold_stops_but_not_in_warm_up():
    # thesis9a: contact (no accepted estimate) from 0.5 s, in warm-up, and again from 2.4 s
    _, base = _run("thesis9a-contact-constant", "safety.low_confidence=stop", "duration_s=4")
    assert base.outcome == "completed"
    s, res = _run("thesis9a-contact-constant", "safety.low_confidence=stop", "duration_s=4",
                  "safety.low_confidence_below=0.5", "safety.low_confidence_after_s=100")
    assert res.outcome == "safety_stop" and res.stop_reason == "low_estimator_confidence"
    cycles = res.summary["metrics"]["cycles"]
    assert 2400 < cycles < 3000
    assert s.shaper.confidence < 0.5


def test_low_confidence_below_a_threshold_falls_back_to_cdob_and_returns():
    from hil._cycle import ALL_COLUMNS

    s, res = _run("thesis9a-contact-constant", "safety.low_confidence=cdob", "duration_s=12",
                  "safety.low_confidence_below=0.5", "safety.low_confidence_after_s=100")
    assert res.outcome == "completed"
    # the contact phases bring the confidence down: the CDOB stood in, more than once
    assert res.summary["safe_start"]["fallbacks"] >= 2
    assert res.summary["fallback_to_cdob"] == s.core.fallback_active
    conf = s.rec[:, ALL_COLUMNS.index("confidence")]
    # back to the Smith predictor once the confidence is 0.1 above the threshold (and, with
    # the default safe start, the delay confirmed again: a handover after each fallback)
    assert conf.max() > 0.6 and s.core.fallback_active == (conf[-1] < 0.6)
    assert res.summary["safe_start"]["handovers"] >= res.summary["safe_start"]["fallbacks"]


# ---------------------------------------------------------------------------- consensus of two windows

KW = dict(min_peak=0.5, track_min_peak=0.3)


def _consensus(w2, persist, sub=1, tol=3.0):
    from estimator_cy._delay_estimator import ConsensusEstimator

    second = DelayEstimator(w2 // sub, 120 // sub, track_radius=6 // sub,
                            track_switch=15 // sub, **KW)
    return ConsensusEstimator(DelayEstimator(80, 120, track_radius=6, track_switch=15, **KW),
                              second, tol, persist, sub), second


def _first_at(lag, value, start=1500):
    return start + int(np.argmax(np.abs(lag[start:] - value) < 3))


def test_consensus_of_equal_windows_is_the_single_estimator():
    u, y = _jittered_step(2)
    cons, _ = _consensus(80, 0)
    single = DelayEstimator(80, 120, track_radius=6, track_switch=15, **KW)
    a, b = cons.update_many(u, y), single.update_many(u, y)
    assert np.array_equal(np.isnan(a), np.isnan(b)) and np.nanmax(np.abs(a - b)) == 0.0
    assert cons.reason == single.reason and cons.r_max == single.r_max


@pytest.mark.parametrize("sub", [1, 2])
def test_consensus_jump_waits_for_the_longer_window_or_persists(sub):
    u, y = _jittered_step(2)
    one = DelayEstimator(80, 120, track_radius=6, track_switch=15, **KW).update_many(u, y)
    cons, second = _consensus(240, 0, sub)
    held = cons.update_many(u, y)
    two = second.update_many(u[:u.size // sub * sub].reshape(-1, sub).mean(axis=1),
                             y[:y.size // sub * sub].reshape(-1, sub).mean(axis=1)) * sub
    # the jump to the new lag is taken when the longer window has it too ...
    first_two = sub * _first_at(two, 70, 1500 // sub) + sub - 1
    assert first_two - sub <= _first_at(held, 70) <= first_two + sub
    assert _first_at(held, 70) > _first_at(one, 70) + 50
    # ... which keeps the jitter's outliers out: near the lag before the step
    assert np.nanmax(np.abs(held[600:1500] - 40)) <= 3.5
    assert np.nanmax(np.abs(one[600:1500] - 40)) > 5.0
    # or once it has persisted at one place for `persist` evaluations
    quick = _consensus(240, 20, sub)[0].update_many(u, y)
    assert _first_at(one, 70) < _first_at(quick, 70) <= _first_at(one, 70) + 20 + 10


def test_consensus_arguments_are_checked():
    from estimator_cy._delay_estimator import ConsensusEstimator

    with pytest.raises(ValueError, match="sub"):
        ConsensusEstimator(DelayEstimator(10, 5), DelayEstimator(10, 5), 1.0, 0, 0)
    with pytest.raises(ValueError, match="tol"):
        ConsensusEstimator(DelayEstimator(10, 5), DelayEstimator(10, 5), 0.0)


def test_session_builds_the_consensus_estimator():
    from estimator_cy._delay_estimator import ConsensusEstimator

    s, res = _run("thesis7-self-correcting-sine", "duration_s=2")
    assert isinstance(s.estimator, ConsensusEstimator)
    # thesis7: window 0.12 s at 1 ms; the secondary sees pairs over 1.5 windows
    assert s.estimator.primary.window == 120 and s.estimator.secondary.window == 90
    assert s.estimator.sub == 2 and s.estimator.secondary.max_lag == s.estimator.primary.max_lag // 2
    assert res.outcome == "completed"
    s, _ = _run("thesis7-self-correcting-sine", "duration_s=0.1", "estimator.consensus_window=0")
    assert isinstance(s.estimator, DelayEstimator)


def test_consensus_second_estimator_resolution_follows_the_tolerance():
    """The second estimator is fed means of consensus_sub cycles: pair means at 1 kHz (the
    10 ms tolerance is 10 cycles), ten at 10 kHz (a 1 ms lag step against 10 ms), so its cost
    per cycle does not grow with the sampling rate; the session builds it so."""
    from hil.config import load_config
    from hil.loop_params import consensus_sub
    from hil.scenarios import scenario_dir
    from hil.session import Session

    assert consensus_sub(0.01, 1e-3) == 2
    assert consensus_sub(0.01, 1e-4) == 10
    assert consensus_sub(0.01, 1e-5) == 100
    assert consensus_sub(0.002, 1e-3) == 2  # never below pair means
    path = scenario_dir() / "thesis7-self-correcting-sine.yaml"
    for ts, sub in ((1e-3, 2), (1e-4, 10)):
        cfg = load_config(path, [f"sample_time_s={ts}", "duration_s=1"])
        est = Session(cfg).estimator
        e = cfg.estimator
        assert est.sub == sub
        assert est.window == int(round(e.window_s / ts))
        assert est.secondary.window == int(round(e.consensus_window * e.window_s / (sub * ts)))
        assert est.tol == pytest.approx(e.consensus_tol_s / ts)
