"""Plant identification on any drive backend (``hil identify``): a guarded run, then least squares.

The axis is modelled as the virtual servo's plant is built (``virtual_servo/_plant.pyx``)::

    f_cmd = M a - bias(x) + b v + c sgn(v),   bias(x) = B + R sin(2 pi x / P + phi)

(``f_cmd`` the commanded force, ``bias`` the magnet's force along +x, ``b`` viscous and ``c``
Coulomb friction). The run, under a local PD + velocity loop:

1. **sweeps**: at each speed of ``speeds_m_s``, one pass across the stroke in each direction
   (trapezoidal reference; only the constant-velocity part is used). Their force against the
   position gives the bias (mean, ripple amplitude, period, phase), its dependence on the
   velocity the friction (``b`` the slope, ``c`` the step at v = 0);
2. **excitation**: a band-limited multisine force (``band_hz``) about a soft position hold;
   least squares of the force left after the bias and friction models against the
   acceleration gives the moving mass ``M``.

The fits alternate twice (the sweeps' small accelerations use ``M``). Signals are smoothed with
one zero-phase Gaussian kernel (positions, and the force with the same kernel, so the two sides
of the regression see the same filter); velocity and acceleration are central differences of
the smoothed position; the command is aligned to the position by the lag (in half cycles) that
fits the excitation best. Uncertainties: least-squares standard errors, widened by the square
root of the kernel's correlation length (the smoothed samples are not independent).

Guards, every cycle: soft limits (``safety.min/max_position_m``), a following-error limit, the
force clamped at ``force_limit_N`` (sustained saturation stops), a watchdog on fresh feedback
(``safety.watchdog_cycles``); on every ending the force goes to zero and the drive is disabled
and closed (as a session's safe stop).
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.protocol.drive import Drive, DriveError

#: phases of a cycle in the plan
SETTLE, MOVE, SWEEP, EXCITE = 0, 1, 2, 3
#: cycles in a row at the force limit that stop the run
SATURATION_CYCLES = 200


@dataclass(frozen=True)
class IdentifyOptions:
    """What the identification run does (SI units)."""

    force_limit_N: float = 10.0  # clamp (and the stop on sustained saturation)
    speeds_m_s: tuple[float, ...] = (0.02, 0.05, 0.1, 0.15, 0.2)
    stroke_m: float = 0.06  # the sweeps cover center +- stroke/2
    center_m: float = 0.0
    accel_m_s2: float = 2.0  # of the trapezoidal sweeps
    excitation_N: float = 2.0  # peak of the multisine
    excitation_s: float = 4.0
    band_hz: tuple[float, float] = (2.0, 20.0)
    bandwidth_rad_s: float = 60.0  # of the local PD loop during the sweeps
    hold_bandwidth_rad_s: float = 30.0  # during the excitation
    following_error_m: float = 0.01
    settle_s: float = 0.3
    smooth_s: float = 0.002  # sigma of the zero-phase Gaussian kernel
    min_speed_m_s: float = 0.02  # excitation samples slower than this are left out (Coulomb)
    seed: int = 0


@dataclass
class Estimate:
    value: float
    std: float


@dataclass
class IdentifyResult:
    """``outcome``: completed, safety_stop, interrupted or error; ``params``: name ->
    Estimate (mass_kg, bias_force_N, bias_ripple_N, bias_ripple_period_m, bias_ripple_phase_rad,
    viscous_Ns_per_m, coulomb_N); ``plots``: written files."""

    outcome: str
    reason: str = ""
    params: dict[str, Estimate] = field(default_factory=dict)
    cycles: int = 0
    plots: list[Path] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict, repr=False)


#: bounds of the options (:func:`check_options`): fastest sweep [m/s], shortest stroke [m]
#: (two of the shortest ripple period the fit searches, 2 mm), shortest excitation [s] (two
#: periods of the lowest tone, 2 Hz, and the 0.2 s ramps), longest plan [s] and [cycles] (the
#: plan and the recording are held in memory)
MAX_SPEED_M_S = 10.0
MIN_STROKE_M = 0.004
MIN_EXCITATION_S = 1.0
MAX_PLAN_S = 600.0
MAX_PLAN_CYCLES = 10_000_000


def _move_seconds(dist: float, vmax: float, acc: float) -> float:
    """Length of a trapezoidal (or triangular) move of ``dist`` [m] as :func:`_move` plans it."""
    if dist <= 0.0:
        return 0.0
    if vmax * vmax / acc > dist:
        return 2.0 * math.sqrt(dist / acc)
    return dist / vmax + vmax / acc


def plan_seconds(opts: IdentifyOptions) -> float:
    """The plan's length [s] (the move from the start position to the stroke aside)."""
    slow = min(opts.speeds_m_s)
    total = 3 * opts.settle_s + opts.excitation_s + 0.2
    total += 2 * _move_seconds(opts.stroke_m / 2, slow, opts.accel_m_s2)
    for v in opts.speeds_m_s:
        total += 2 * (_move_seconds(opts.stroke_m, v, opts.accel_m_s2) + 0.15)
    return total


def check_options(opts: IdentifyOptions, ts: float, max_force_N: float) -> None:
    """ValueError, naming the command-line option, for options out of their bounds (the
    constants above): every number finite, speeds in (0, MAX_SPEED_M_S], the excitation's
    peak at most ``max_force_N`` (safety.force_limit_N), the plan at most MAX_PLAN_S and
    MAX_PLAN_CYCLES."""
    def finite(flag: str, value: float, lo: float = 0.0, hi: float = math.inf) -> None:
        if not (math.isfinite(value) and lo < value <= hi):
            bounds = f"in ({lo:g}, {hi:g}]" if math.isfinite(hi) else f"a number > {lo:g}"
            raise ValueError(f"{flag} {value:g}: must be {bounds}")

    finite("--force-limit", opts.force_limit_N)
    if not opts.speeds_m_s:
        raise ValueError("--speeds: give at least one speed [m/s]")
    for v in opts.speeds_m_s:
        finite("--speeds", v, hi=MAX_SPEED_M_S)
    if not (math.isfinite(opts.stroke_m) and opts.stroke_m >= MIN_STROKE_M):
        raise ValueError(f"--stroke {opts.stroke_m:g}: must be at least {MIN_STROKE_M:g} m "
                         f"(two of the shortest bias ripple period the fit looks for)")
    if not math.isfinite(opts.center_m):
        raise ValueError(f"--center {opts.center_m:g}: must be a finite position [m]")
    finite("--excitation", opts.excitation_N, hi=max_force_N)
    if not (math.isfinite(opts.excitation_s) and opts.excitation_s >= MIN_EXCITATION_S):
        raise ValueError(f"--excitation-time {opts.excitation_s:g}: must be at least "
                         f"{MIN_EXCITATION_S:g} s (two periods of the lowest tone)")
    seconds = plan_seconds(opts)
    if seconds > MAX_PLAN_S:
        raise ValueError(f"the run would last {seconds:.4g} s, more than {MAX_PLAN_S:g} s: "
                         f"shorten --excitation-time or --stroke, or use fewer or faster "
                         f"--speeds")
    if seconds / ts > MAX_PLAN_CYCLES:
        raise ValueError(f"the run would take {seconds / ts:.3g} cycles at {ts:g} s, more "
                         f"than {MAX_PLAN_CYCLES:.0e} (held in memory)")


# -- the plan ------------------------------------------------------------------------------
def _move(x0: float, x1: float, vmax: float, acc: float, ts: float):
    """Trapezoidal move: positions, velocities, accelerations, constant-velocity mask."""
    d = x1 - x0
    dist = abs(d)
    sgn = 1.0 if d >= 0 else -1.0
    if dist == 0.0:
        return np.array([x0]), np.zeros(1), np.zeros(1), np.zeros(1, bool)
    t_acc = vmax / acc
    if acc * t_acc**2 > dist:  # triangular
        t_acc = math.sqrt(dist / acc)
        vmax = acc * t_acc
    t_flat = (dist - acc * t_acc**2) / vmax
    total = 2 * t_acc + t_flat
    t = np.arange(0.0, total + ts, ts)
    s = np.where(t < t_acc, 0.5 * acc * t**2,
                 np.where(t < t_acc + t_flat, 0.5 * acc * t_acc**2 + vmax * (t - t_acc),
                          dist - 0.5 * acc * np.clip(total - t, 0, None)**2))
    v = np.where(t < t_acc, acc * t, np.where(t < t_acc + t_flat, vmax,
                                              acc * np.clip(total - t, 0, None)))
    a = np.where(t < t_acc, acc, np.where(t < t_acc + t_flat, 0.0, -acc))
    flat = (t >= t_acc + 0.05) & (t < t_acc + t_flat)
    return x0 + sgn * s, sgn * v, sgn * a, flat


def _multisine(n: int, ts: float, band: tuple[float, float], peak: float, seed: int):
    """A multisine of ~20 tones in ``band`` with random phases, scaled to ``peak``."""
    rng = np.random.default_rng(seed)
    freqs = np.linspace(band[0], band[1], 20)
    t = np.arange(n) * ts
    u = np.zeros(n)
    for f in freqs:
        u += np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
    ramp = np.clip(np.minimum(t, t[-1] - t) / 0.2, 0, 1) if n > 1 else np.ones(n)
    return peak * u / max(np.max(np.abs(u)), 1e-12) * ramp


def build_plan(x_start: float, opts: IdentifyOptions, ts: float) -> dict[str, np.ndarray]:
    """Per-cycle x_ref, v_ref, a_ref, f_exc, phase, segment index (sweeps: 2 per speed)."""
    parts: list[tuple] = []
    lo, hi = opts.center_m - opts.stroke_m / 2, opts.center_m + opts.stroke_m / 2
    slow = min(opts.speeds_m_s)

    def hold(x: float, seconds: float, phase: int = SETTLE) -> None:
        n = max(1, round(seconds / ts))
        parts.append((np.full(n, x), np.zeros(n), np.zeros(n), np.zeros(n),
                      np.full(n, phase), np.full(n, -1)))

    def move(x0: float, x1: float, v: float, seg: int) -> None:
        x, vv, a, flat = _move(x0, x1, v, opts.accel_m_s2, ts)
        ph = np.where(flat, SWEEP, MOVE) if seg >= 0 else np.full(len(x), MOVE)
        parts.append((x, vv, a, np.zeros(len(x)), ph, np.where(flat, seg, -1)))

    hold(x_start, opts.settle_s)
    move(x_start, lo, slow, -1)
    hold(lo, opts.settle_s)
    seg = 0
    for v in opts.speeds_m_s:
        move(lo, hi, v, seg)
        hold(hi, 0.15)
        move(hi, lo, v, seg + 1)
        hold(lo, 0.15)
        seg += 2
    move(lo, opts.center_m, slow, -1)
    hold(opts.center_m, opts.settle_s)
    n = round(opts.excitation_s / ts)
    parts.append((np.full(n, opts.center_m), np.zeros(n), np.zeros(n),
                  _multisine(n, ts, opts.band_hz, opts.excitation_N, opts.seed),
                  np.full(n, EXCITE), np.full(n, -1)))
    hold(opts.center_m, 0.2)
    cols = [np.concatenate([p[i] for p in parts]) for i in range(6)]
    return {"x_ref": cols[0], "v_ref": cols[1], "a_ref": cols[2], "f_exc": cols[3],
            "phase": cols[4].astype(int), "segment": cols[5].astype(int)}


# -- the guarded run ----------------------------------------------------------------------
class _Stop(Exception):
    pass


def run_identification(drive: Drive, *, sample_time_s: float, mass_guess_kg: float,
                       min_position_m: float, max_position_m: float, watchdog_cycles: int,
                       opts: IdentifyOptions, wait: Callable[[], object] | None = None,
                       out_dir: str | Path | None = None) -> IdentifyResult:
    """Run the plan on ``drive`` (not yet open), fit, write plots into ``out_dir``.

    ``wait``: called before each cycle (a real-time clock's ``wait``; None: lockstep).
    The drive is disabled and closed on every ending; KeyboardInterrupt is re-raised after.
    """
    ts = sample_time_s
    check_options(opts, ts, drive.force_limit_N)
    lo, hi = opts.center_m - opts.stroke_m / 2, opts.center_m + opts.stroke_m / 2
    margin = 0.002
    if lo < min_position_m + margin or hi > max_position_m - margin:
        raise ValueError(f"the sweeps ({lo:g} .. {hi:g} m) leave the soft limits "
                         f"safety.min/max_position_m ({min_position_m:g} .. {max_position_m:g}"
                         " m) with 2 mm to spare: reduce the stroke or move the center")
    if opts.force_limit_N > drive.force_limit_N:
        raise ValueError(f"force limit {opts.force_limit_N:g} N is above safety.force_limit_N "
                         f"{drive.force_limit_N:g} N")
    m = mass_guess_kg
    w, wh = opts.bandwidth_rad_s, opts.hold_bandwidth_rad_s
    outcome, reason = "completed", ""
    xs: list[float] = []
    fs: list[float] = []
    plan: dict[str, np.ndarray] = {}
    interrupted = False
    try:
        drive.open()
        drive.enable()
        fb = drive.sample()
        x0 = fb.position_m
        if not (min_position_m <= x0 <= max_position_m):
            raise _Stop(f"soft limit: the axis is at {x0:g} m, outside the soft limits")
        plan = build_plan(x0, opts, ts)
        n = len(plan["x_ref"])
        x_prev, v_est = x0, 0.0
        alpha = 1.0 - math.exp(-500.0 * ts)
        stale = saturated = 0
        f = 0.0
        for k in range(n):
            if k:
                if wait is not None:
                    wait()
                fb = drive.sample()
            x = fb.position_m
            stale = 0 if fb.fresh else stale + 1
            if stale >= watchdog_cycles:
                raise _Stop(f"watchdog: no fresh feedback for {stale} cycles")
            if not (min_position_m <= x <= max_position_m):
                raise _Stop(f"soft limit: position {x:.6g} m outside [{min_position_m:g}, "
                            f"{max_position_m:g}] m")
            xr = plan["x_ref"][k]
            if abs(xr - x) > opts.following_error_m:
                raise _Stop(f"following error {abs(xr - x):.4g} m above "
                            f"{opts.following_error_m:g} m")
            v_est += alpha * ((x - x_prev) / ts - v_est)
            x_prev = x
            bw = wh if plan["phase"][k] == EXCITE else w
            f = (m * bw * bw * (xr - x) + 2 * m * bw * (plan["v_ref"][k] - v_est)
                 + m * plan["a_ref"][k] + plan["f_exc"][k])
            lim = opts.force_limit_N
            if abs(f) >= lim:
                f = math.copysign(lim, f)
                saturated += 1
                if saturated >= SATURATION_CYCLES:
                    raise _Stop(f"force limit: {SATURATION_CYCLES} cycles at {lim:g} N")
            else:
                saturated = 0
            f = drive.command(f)
            xs.append(x)
            fs.append(f)
    except _Stop as exc:
        outcome, reason = "safety_stop", str(exc)
    except DriveError as exc:
        outcome, reason = "safety_stop", f"drive: {exc}"
    except KeyboardInterrupt:
        outcome, reason, interrupted = "interrupted", "interrupted", True
    finally:
        _safe_stop(drive)
    result = IdentifyResult(outcome, reason, cycles=len(xs))
    if interrupted:
        raise KeyboardInterrupt
    if outcome != "completed":
        return result
    k_n = len(xs)
    data = {key: v[:k_n] for key, v in plan.items()}
    data["x"], data["f"] = np.array(xs), np.array(fs)
    result.data = data
    result.params, fits = fit(data, ts, opts)
    if out_dir is not None:
        result.plots = plot_fits(fits, Path(out_dir))
    return result


def _safe_stop(drive: Drive) -> None:
    try:
        if drive.enabled:
            drive.command(0.0)
    except Exception:  # noqa: BLE001 - the drive is going; disable anyway
        pass
    try:
        drive.disable()
    finally:
        drive.close()


# -- the fits -------------------------------------------------------------------------------
def _smooth(y: np.ndarray, sigma_samples: float) -> np.ndarray:
    half = max(1, math.ceil(4 * sigma_samples))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_samples) ** 2)
    k /= k.sum()
    pad = np.pad(y, half, mode="edge")
    return np.convolve(pad, k, mode="valid")


def _lstsq(X: np.ndarray, y: np.ndarray, inflate: float):
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ theta
    dof = max(1, len(y) - X.shape[1])
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(X.T @ X) * inflate
    return theta, np.sqrt(np.maximum(np.diag(cov), 0.0)), r


def _sweep_design(x, v, period):
    th = 2 * math.pi * x / period
    return np.column_stack([np.ones_like(x), np.sin(th), np.cos(th), v, np.sign(v)])


def _fit_sweeps(x, v, y, stroke: float, inflate: float, near: float | None = None):
    """Grid search of the ripple period (``near``: only within 2 % of it), refined by a
    parabola through the best three."""
    periods = (np.geomspace(0.002, max(stroke, 0.004), 300) if near is None
               else np.linspace(0.98 * near, 1.02 * near, 9))

    def rss(p: float) -> float:
        X = _sweep_design(x, v, p)
        theta, *_ = np.linalg.lstsq(X, y, rcond=None)
        r = y - X @ theta
        return float(r @ r)

    vals = np.array([rss(p) for p in periods])
    i = int(np.clip(np.argmin(vals), 1, len(periods) - 2))
    # refine on a fine linear grid around the best, then a parabola
    fine = np.linspace(periods[i - 1], periods[i + 1], 41)
    fv = np.array([rss(p) for p in fine])
    j = int(np.clip(np.argmin(fv), 1, len(fine) - 2))
    p0, p1, _ = fine[j - 1:j + 2]
    r0, r1, r2 = fv[j - 1:j + 2]
    h = p1 - p0
    denom = r0 - 2 * r1 + r2
    period = p1 + (0.5 * h * (r0 - r2) / denom if denom > 0 else 0.0)
    X = _sweep_design(x, v, period)
    theta, std, r = _lstsq(X, y, inflate)
    s2 = float(r @ r) / max(1, len(y) - 6)
    curv = denom / h**2 if denom > 0 else 0.0
    p_std = math.sqrt(2 * s2 / curv * inflate) if curv > 0 else math.nan
    return period, p_std, theta, std, r


def fit(data: dict[str, np.ndarray], ts: float, opts: IdentifyOptions):
    """The parameters (name -> Estimate) and what the plots need."""
    sig = max(opts.smooth_s / ts, 1.0)
    inflate = 2.0 * math.sqrt(math.pi) * sig  # correlation length of the smoothed samples
    xs = _smooth(data["x"], sig)
    v = np.gradient(xs, ts)
    a = np.gradient(v, ts)
    f_raw = data["f"]
    phase, seg = data["phase"], data["segment"]
    sweep = seg >= 0
    exc = phase == EXCITE
    edge = int(4 * sig) + 4
    valid = np.zeros(len(xs), bool)
    valid[edge:len(xs) - edge] = True
    exc_idx = exc & valid & (np.abs(v) > opts.min_speed_m_s)

    def aligned(half: int) -> np.ndarray:
        """The command moved later by ``half`` half cycles (x[k] reflects f up to k-1)."""
        s, odd = divmod(half, 2)
        g = np.roll(f_raw, s)
        if odd:
            g = 0.5 * (g + np.roll(f_raw, s + 1))
        g[:s + 1] = f_raw[0]
        return _smooth(g, sig)

    near: float | None = None
    idx = sweep & valid
    Xe1 = np.ones(int(exc_idx.sum()))

    def one_pass(f: np.ndarray, mass: float, near: float | None):
        ys = f[idx] - mass * a[idx]
        period, p_std, *_ = _fit_sweeps(xs[idx], v[idx], ys, opts.stroke_m, inflate, near)
        # the regressors through the same kernel as the force (the sgn(v) step smeared as the
        # force's is), then the final sweep fit on them
        Xs = np.column_stack([_smooth(c, sig) for c in _sweep_design(xs, v, period).T])
        th_s, sd_s, _ = _lstsq(Xs[idx], ys, inflate)
        dist = Xs @ th_s  # -bias(x) + b v + c sgn v
        th_e, sd_e, r_e = _lstsq(np.column_stack([a[exc_idx], Xe1]),
                                 f[exc_idx] - dist[exc_idx], inflate)
        return float(r_e @ r_e), period, p_std, th_s, sd_s, th_e, sd_e, dist

    best = None
    for half in range(1, 7):  # lags 0.5 .. 3 cycles
        f = aligned(half)
        first = one_pass(f, 0.0, near)
        near = first[1]
        fitted = one_pass(f, float(first[5][0]), near)
        if best is None or fitted[0] < best[0][0]:
            best = (fitted, half, f)
    assert best is not None
    (_, period, p_std, th_s, sd_s, th_e, sd_e, dist), half, f = best
    mass = float(th_e[0])
    rs, rc = -th_s[1], -th_s[2]
    amp = math.hypot(rs, rc)
    amp_std = math.hypot(rs * sd_s[1], rc * sd_s[2]) / amp if amp > 0 else float(sd_s[1])
    params = {
        "mass_kg": Estimate(mass, float(sd_e[0])),
        "bias_force_N": Estimate(float(-th_s[0]), float(sd_s[0])),
        "bias_ripple_N": Estimate(amp, amp_std),
        "bias_ripple_period_m": Estimate(float(period), float(p_std)),
        "bias_ripple_phase_rad": Estimate(math.atan2(rc, rs), float(sd_s[2] / amp)
                                          if amp > 0 else math.nan),
        "viscous_Ns_per_m": Estimate(float(th_s[3]), float(sd_s[3])),
        "coulomb_N": Estimate(float(th_s[4]), float(sd_s[4])),
    }
    segs = []
    ripple = -(th_s[1] * np.sin(2 * math.pi * xs / period) + th_s[2]
               * np.cos(2 * math.pi * xs / period))
    for s in np.unique(seg[idx]):
        m_ = idx & (seg == s)
        segs.append((float(np.mean(v[m_])), float(np.mean(f[m_] - mass * a[m_] + ripple[m_]
                                                          - th_s[0]))))
    fits = {"x": xs[idx], "v": v[idx], "f_bias": f[idx] - mass * a[idx] - th_s[3] * v[idx]
            - th_s[4] * np.sign(v[idx]), "period": period, "theta_s": th_s, "segments": segs,
            "a_exc": a[exc_idx], "y_exc": f[exc_idx] - dist[exc_idx] - th_e[1], "mass": mass,
            "lag_cycles": half / 2}
    return params, fits


# -- output -----------------------------------------------------------------------------------
#: identification plots: the data (measured, with the identified other terms removed) on top,
#: in small translucent points, the fitted model beneath as a line
DATA_STYLE: dict[str, Any] = {"marker": ".", "linestyle": "none", "markersize": 2.5,
                              "alpha": 0.25, "zorder": 3, "rasterized": True}
FIT_STYLE: dict[str, Any] = {"color": "black", "linewidth": 1.6, "zorder": 2}


def fit_figures(fits: dict) -> list[tuple[str, object]]:
    """(file name, matplotlib figure) of bias.png, friction.png and mass.png: the measured
    points over the fitted model; the caller saves and closes them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: list[tuple[str, object]] = []

    def done(fig, ax, name: str, markerscale: float = 4.0) -> None:
        ax.grid(True, alpha=0.3)
        # below the axes: a legend never hides the data
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=8,
                  markerscale=markerscale, frameon=False)
        fig.tight_layout()
        out.append((name, fig))

    th = fits["theta_s"]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    x, fb, v = fits["x"], fits["f_bias"], fits["v"]
    xx = np.linspace(x.min(), x.max(), 500)
    p = fits["period"]
    model = -(th[0] + th[1] * np.sin(2 * math.pi * xx / p) + th[2] * np.cos(2 * math.pi * xx / p))
    ax.plot(xx * 1e3, model, label="fit: bias(x)", **FIT_STYLE)
    ax.plot(x[v > 0] * 1e3, -fb[v > 0], color="C0", label="measured, sweeps at +v "
            "(mass and friction removed)", **DATA_STYLE)
    ax.plot(x[v < 0] * 1e3, -fb[v < 0], color="C1", label="measured, sweeps at -v "
            "(mass and friction removed)", **DATA_STYLE)
    ax.set(xlabel="position [mm]", ylabel="bias force [N]", title="Magnet bias force")
    done(fig, ax, "bias.png")

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    segs = np.array(fits["segments"])
    sign = "-" if th[4] < 0 else "+"
    label = f"fit: {th[3]:.3g} N s/m * v {sign} {abs(th[4]):.3g} N * sgn(v)"
    for side, lo, hi in ((-1.0, segs[:, 0].min(), 0.0), (1.0, 0.0, segs[:, 0].max())):
        if lo < hi:  # each sign of v on its own: the step at v = 0 is no data
            vv = np.linspace(lo, hi, 100)
            ax.plot(vv, th[3] * vv + th[4] * side, label=label, **FIT_STYLE)
            label = "_"
    ax.plot(segs[:, 0], segs[:, 1], "o", color="C0", markersize=6, markeredgecolor="white",
            zorder=3, label="measured: mean of each sweep (mass and bias removed)")
    ax.set(xlabel="velocity [m/s]", ylabel="friction force [N]", title="Friction")
    done(fig, ax, "friction.png", markerscale=1.0)

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    a, y = fits["a_exc"], fits["y_exc"]
    aa = np.linspace(a.min(), a.max(), 10)
    ax.plot(aa, fits["mass"] * aa, label=f"fit: M = {fits['mass']:.4g} kg", **FIT_STYLE)
    ax.plot(a, y, color="C0", label="measured, excitation (bias and friction removed)",
            **DATA_STYLE)
    ax.set(xlabel="acceleration [m/s^2]", ylabel="force [N]", title="Moving mass")
    done(fig, ax, "mass.png")
    return out


def plot_fits(fits: dict, out_dir: Path) -> list[Path]:
    """bias.png, friction.png, mass.png in ``out_dir``."""
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for name, fig in fit_figures(fits):
        files.append(out_dir / name)
        try:
            fig.savefig(files[-1])  # type: ignore[attr-defined]
        finally:
            plt.close(fig)  # type: ignore[arg-type]
    return files


def _fmt(e: Estimate) -> str:
    return f"{e.value:.6g}"


def yaml_sections(params: dict[str, Estimate], *, virtual: bool) -> str:
    """The ``robot:`` (and with ``virtual`` the ``plant:``) section, uncertainties as comments."""
    p = params

    def line(key: str, name: str, indent: int) -> str:
        e = p[name]
        return f"{' ' * indent}{key}: {_fmt(e)}   # +- {e.std:.2g}"

    out = ["# identified by hil identify (+- one standard error)",
           "robot:", line("mass_kg", "mass_kg", 2), "  rfob:",
           line("bias_force_N", "bias_force_N", 4), line("bias_ripple_N", "bias_ripple_N", 4),
           line("bias_ripple_period_m", "bias_ripple_period_m", 4),
           line("viscous_Ns_per_m", "viscous_Ns_per_m", 4),
           f"    # Coulomb friction {_fmt(p['coulomb_N'])} N +- {p['coulomb_N'].std:.2g}, "
           f"ripple phase {_fmt(p['bias_ripple_phase_rad'])} rad (not in the RFOB model)"]
    if virtual:
        out += ["plant:", line("mass_kg", "mass_kg", 2),
                line("viscous_Ns_per_m", "viscous_Ns_per_m", 2),
                line("coulomb_N", "coulomb_N", 2), line("bias_force_N", "bias_force_N", 2),
                line("bias_ripple_N", "bias_ripple_N", 2),
                line("bias_ripple_period_m", "bias_ripple_period_m", 2)]
    return "\n".join(out) + "\n"


#: what an identification writes into its directory (``hil identify --force`` replaces these)
OUTPUT_FILES = ("identify.yaml", "identify.json", "bias.png", "friction.png", "mass.png")


def write_outputs(result: IdentifyResult, out_dir: Path, *, virtual: bool) -> Path:
    """identify.yaml and identify.json in ``out_dir``; returns the YAML's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "identify.yaml"
    path.write_text(yaml_sections(result.params, virtual=virtual))
    (out_dir / "identify.json").write_text(json.dumps({
        "outcome": result.outcome, "cycles": result.cycles, "written": time.strftime("%FT%T"),
        "params": {k: asdict(v) for k, v in result.params.items()},
        "plots": [str(p) for p in result.plots]}, indent=2))
    return path


__all__ = ["OUTPUT_FILES", "Estimate", "IdentifyOptions", "IdentifyResult", "build_plan", "check_options",
           "fit", "plan_seconds", "run_identification", "write_outputs", "yaml_sections"]
