"""Runs of the self-correcting Smith predictor over the generated trace family (hil.traces).

One run: the ``trace-replay`` scenario on one trace of the family, once with the correlation
estimate and once with the oracle (the true effective round trip from the echo fed to the
Smith predictor), and the figures of each: shaped and raw estimate RMSE, the floor, error
episodes after route changes, tracking RMS against the oracle's.

Both runs use the controller's drift compensation (:data:`CONTROLLER`, the velocity offset
between plant and Smith model that commands repeated or dropped by a varying forward delay leave
behind; ``--set controller.drift_cutoff_rad_s=0`` runs without it). Where the trace has forward
loss bursts, two more figures say what no master-side estimate can reach: ``invisible_s``, the
RMS of the effective round trip's forward-loss part (the same trace without its forward bursts,
subtracted; feedback keeps arriving through those bursts, so neither the correlation nor the
feedback age sees them), and ``tracking_ratio_visible``, the tracking ratio with every forward
burst and the second after it left out of both runs.
"""
from __future__ import annotations

import math
import os
import tempfile

import numpy as np

from _common import scenario_path

from hil.config import load_config
from hil.session import Session
from hil.traces import generate

ROUTE_ERR_S = 0.040      # an error above this ...
ROUTE_AFTER_S = 3.0      # ... within this long after a route change counts as its episode
#: the controller of both runs: drift compensation at the CDOB_TV default corner (0.3 rad/s)
CONTROLLER = ("controller.drift_cutoff_rad_s=0.3",)
FWD_LOSS_AFTER_S = 1.0   # tracking_ratio_visible leaves out each forward burst and this long after


def trailing_mean(x: np.ndarray, w: int) -> np.ndarray:
    """Mean of x[k-w+1 .. k] (fewer samples at the start); nan-free input."""
    c = np.concatenate([[0.0], np.cumsum(x)])
    k = np.arange(1, x.size + 1)
    lo = np.maximum(k - w, 0)
    return (c[k] - c[lo]) / (k - lo)


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True."""
    if not mask.any():
        return 0
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return int((ends - starts).max())


def figures(cols: dict, ts: float, window: int, route_times=()) -> dict:
    """Estimate quality of one run against its effective round trip, after the first valid
    correlation estimate: RMSE [s] of the shaped and raw estimates, the floor (RMSE of the
    trailing window mean of the truth), max error, and the longest error episode above
    ROUTE_ERR_S that starts within ROUTE_AFTER_S of a route change [s]."""
    truth, est, corr = cols["rtt_true"], cols["rtt_est"], cols["rtt_corr"]
    t = cols["t"]
    have = np.isfinite(truth)
    valid = np.isfinite(corr)
    out = {"first_valid_s": None, "rmse_s": None, "raw_rmse_s": None, "floor_s": None,
           "max_err_s": None, "route_episode_s": 0.0, "valid_fraction": 0.0}
    if not valid.any():
        return out
    first = max(int(np.argmax(valid)), int(np.argmax(have)))
    tr = truth[first:]
    fill = np.where(np.isfinite(tr), tr, np.nan)
    # the truth is defined from the first echo on; hold it over any gap
    idx = np.where(np.isfinite(fill), np.arange(fill.size), 0)
    fill = fill[np.maximum.accumulate(idx)]
    full = truth.copy()
    full[first:] = fill
    ma = trailing_mean(np.where(np.isfinite(full), full, fill[0]), window)[first:]
    err = est[first:] - fill
    out["first_valid_s"] = float(t[first])
    out["valid_fraction"] = float(valid[first:].mean())
    out["rmse_s"] = float(np.sqrt(np.nanmean(err ** 2)))
    out["max_err_s"] = float(np.nanmax(np.abs(err)))
    rerr = corr[first:] - fill
    out["raw_rmse_s"] = float(np.sqrt(np.nanmean(rerr ** 2))) if np.isfinite(rerr).any() else None
    out["floor_s"] = float(np.sqrt(np.mean((ma - fill) ** 2)))
    big = np.abs(err) > ROUTE_ERR_S
    tt = t[first:]
    worst = 0
    d = np.diff(np.concatenate([[0], big.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    for tc in route_times:
        near = (tt[np.minimum(starts, tt.size - 1)] >= tc) & (tt[np.minimum(starts, tt.size - 1)]
                                                              <= tc + ROUTE_AFTER_S)
        if near.any():
            worst = max(worst, int((ends[near] - starts[near]).max()))
    out["route_episode_s"] = worst * ts
    return out


def session(path: str, duration_s: float, seed: int, overrides=()) -> tuple:
    cfg = load_config(scenario_path("trace-replay"),
                      [f"link.round_trip.file={path}", f"duration_s={duration_s}",
                       f"seed={seed}"] + list(overrides))
    res = Session(cfg, out_dir=None).run()
    return cfg, res


def invisible(truth: np.ndarray, truth_no_fwd_loss: np.ndarray, first: int) -> float:
    """RMS [s] of the forward-loss part of the effective round trip from sample ``first`` on
    (over the shorter of the two runs: one may have stopped)."""
    n = min(truth.size, truth_no_fwd_loss.size)
    d = (truth[:n] - truth_no_fwd_loss[:n])[first:]
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d ** 2))) if d.size else 0.0


def tracking_ratio_visible(est: dict, orc: dict, ts: float, bursts) -> float | None:
    """Tracking RMS ratio (x - x_ref) of the estimate's run to the oracle's, every forward loss
    burst ``(t0, t1)`` [s] and FWD_LOSS_AFTER_S after it left out of both; None without any."""
    if not bursts:
        return None
    n = min(est["t"].size, orc["t"].size)
    keep = np.ones(n, dtype=bool)
    for t0, t1 in bursts:
        keep[max(0, int(t0 / ts)):max(0, int((t1 + FWD_LOSS_AFTER_S) / ts))] = False
    e = (est["x"] - est["x_ref"])[:n][keep]
    o = (orc["x"] - orc["x_ref"])[:n][keep]
    if not e.size or not np.any(o):
        return None
    return float(np.sqrt(np.mean(e ** 2) / np.mean(o ** 2)))


def run_one(job: tuple) -> dict:
    """job = (kind, seed, duration_s, overrides): figures of the estimate and the oracle."""
    kind, seed, duration_s, overrides = job
    length = max(30.0, duration_s + 1.0)
    trace = generate(kind, seed, length)
    route = [tc for tc, _ in trace.events.get("route_changes", [])]
    bursts = [b for b in trace.events.get("loss_forward", []) if b[0] < duration_s]
    overrides = list(CONTROLLER) + list(overrides)
    with tempfile.TemporaryDirectory(prefix="hil-family-") as tmp:
        path = trace.write_csv(os.path.join(tmp, f"{kind}-{seed}.csv"))
        # the Smith predictor starts from the round trip a user would have measured beforehand
        # (to 10 ms): far off, it diverges before the first estimate (thesis case 3)
        start = [f"controller.smith_delay_s={round(float(trace.rtt[0]), 2)}"]
        cfg, est = session(str(path), duration_s, seed, start + overrides)
        _, orc = session(str(path), duration_s, seed,
                         start + overrides + ["controller.delay_source=echo"])
        clean = None
        if bursts:
            path2 = generate(kind, seed, length, forward_loss=False).write_csv(
                os.path.join(tmp, f"{kind}-{seed}-no-forward-loss.csv"))
            _, clean = session(str(path2), duration_s, seed,
                               start + overrides + ["controller.delay_source=echo"])
    ts = cfg.sample_time_s
    window = max(3, int(round(cfg.estimator.window_s / ts)))
    fig = figures(est.columns, ts, window, route)
    te, to = est.summary["metrics"]["tracking_rms_m"], orc.summary["metrics"]["tracking_rms_m"]
    first = 0 if fig["first_valid_s"] is None else int(round(fig["first_valid_s"] / ts))
    fig.update({"kind": kind, "seed": seed, "outcome": est.outcome, "stop_reason": est.stop_reason,
                "oracle_outcome": orc.outcome, "tracking_rms_m": te, "oracle_tracking_rms_m": to,
                "tracking_ratio": (te / to) if te is not None and to else math.inf,
                "invisible_s": invisible(est.columns["rtt_true"], clean.columns["rtt_true"], first)
                if clean is not None else 0.0,
                "tracking_ratio_visible": tracking_ratio_visible(est.columns, orc.columns, ts,
                                                                 bursts)})
    return fig
