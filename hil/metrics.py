"""Summary metrics of a run, from its recorded columns (SI units)."""
from __future__ import annotations

import math

import numpy as np


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def _fin(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def tracking_metrics(c: dict, sample_time_s: float) -> dict:
    """tracking_rms_m (x - x_ref), tracking_rms_shifted_m (x vs x_ref delayed by the forward
    delay of the command being applied), max_abs_x_m."""
    t, x, xr = c["t"], c["x"], c["x_ref"]
    ok = np.isfinite(t) & np.isfinite(x)
    t, x, xr = t[ok], x[ok], xr[ok]
    out = {"tracking_rms_m": _fin(_rms(x - xr)) if x.size else None,
           "max_abs_x_m": _fin(float(np.max(np.abs(x)))) if x.size else None}
    age = c.get("fwd_age")
    if age is not None and x.size:
        age = age[ok]
        have = np.isfinite(age)
        shifted = np.interp(t[have] - age[have] - sample_time_s, t, xr)
        out["tracking_rms_shifted_m"] = _fin(_rms(x[have] - shifted))
    else:
        out["tracking_rms_shifted_m"] = None
    return out


def estimator_metrics(c: dict, sample_time_s: float) -> dict:
    """Delay-estimate quality against the recorded effective round trip (after the first valid
    estimate): rmse, p95 and max of |rtt_est - rtt_true|, time of the first valid estimate."""
    t, truth, est, corr = c["t"], c["rtt_true"], c["rtt_est"], c["rtt_corr"]
    out: dict = {"first_valid_s": None, "rtt_est_rmse_s": None, "rtt_est_p95_s": None,
                 "rtt_est_max_err_s": None, "rtt_corr_rmse_s": None, "valid_fraction": None}
    valid = np.isfinite(corr)
    if not valid.any():
        return out
    first = int(np.argmax(valid))
    out["first_valid_s"] = float(t[first])
    out["valid_fraction"] = float(valid[first:].mean())
    sl = slice(first, None)
    err = est[sl] - truth[sl]
    err = np.abs(err[np.isfinite(err)])
    if err.size:
        out["rtt_est_rmse_s"] = float(np.sqrt(np.mean(err ** 2)))
        out["rtt_est_p95_s"] = float(np.percentile(err, 95))
        out["rtt_est_max_err_s"] = float(err.max())
    cerr = corr[sl] - truth[sl]
    cerr = cerr[np.isfinite(cerr)]
    if cerr.size:
        out["rtt_corr_rmse_s"] = float(np.sqrt(np.mean(cerr ** 2)))
    return out


def reaction_force_metrics(c: dict) -> dict:
    """Reaction-force estimate error relative to the peak true contact force."""
    f, fe = c["f_ext"], c["f_ext_est"]
    ok = np.isfinite(f) & np.isfinite(fe)
    if not ok.any() or np.max(np.abs(f[ok])) <= 0.0:
        return {"contact_peak_N": None, "f_ext_rms_err_N": None, "f_ext_err_rel_peak": None}
    peak = float(np.max(np.abs(f[ok])))
    err = _rms(fe[ok] - f[ok])
    return {"contact_peak_N": peak, "f_ext_rms_err_N": err, "f_ext_err_rel_peak": err / peak}


def lateness_metrics(late: np.ndarray) -> dict:
    late = late[np.isfinite(late)]
    if not late.size:
        return {}
    return {"lateness_median_s": float(np.median(late)),
            "lateness_p99_s": float(np.percentile(late, 99)),
            "lateness_p999_s": float(np.percentile(late, 99.9)),
            "lateness_max_s": float(late.max())}
