"""PNG plots of a recording, in the thesis's style (one quantity per figure, time on x).

A long recording is read decimated (:data:`PLOT_ROWS`, min/max buckets: see
:mod:`hil.recorder`), so plotting a run of any length takes bounded memory and time.

What a reader must be able to tell apart is drawn apart: a true value (the emulated world's,
:data:`TRUE`) is a thin dark line on top, an estimate of it (:data:`ESTIMATE`) a wide
translucent band beneath, so the truth shows inside the band where they agree and beside it
where they do not; the legend says which is which. The round trip is not measured before the
first feedback arrives, nor estimated before the estimator has filled its windows: those
times are shaded and named in the legend (:func:`mark_warmup`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.recorder import Recording, read_recording

#: at most about this many rows are read for plotting (far more than a figure's pixels)
PLOT_ROWS = 200_000

#: line styles: the truth on top, thin and dark; an estimate beneath, wide and translucent
TRUE: dict[str, Any] = {"color": "black", "linewidth": 0.9, "zorder": 3}
REFERENCE: dict[str, Any] = {"color": "black", "linewidth": 0.9, "linestyle": "--",
                             "zorder": 3}
ESTIMATE: dict[str, Any] = {"linewidth": 2.8, "alpha": 0.45, "zorder": 2,
                            "solid_capstyle": "butt"}
PLAIN: dict[str, Any] = {"linewidth": 1.1, "zorder": 2}

FIGURES: tuple[tuple[str, str, str, float, tuple[tuple[str, str, dict], ...]], ...] = (
    ("position.png", "Position", "position [mm]", 1e3,
     (("x", "response (at the robot)", {"color": "C0", "linewidth": 1.6, "zorder": 2}),
      ("x_fb", "feedback as the master received it (delayed)",
       {"color": "C2", "linewidth": 1.0, "alpha": 0.9, "zorder": 2}),
      ("x_ref", "reference", REFERENCE))),
    ("cdob_signals.png", "C(s) and CDOB: estimator inputs", "force [N]", 1.0,
     (("u_f", "u_f (controller, filtered)", {**PLAIN, "color": "C0"}),
      ("y_f", "y_f (CDOB reconstruction)", {**PLAIN, "color": "C1", "alpha": 0.85}))),
    ("round_trip.png", "Round-trip delay", "delay [ms]", 1e3,
     (("rtt_est", "used by the Smith predictor", {**ESTIMATE, "color": "C0"}),
      ("rtt_corr", "correlation estimate (raw)", {"color": "C1", "linewidth": 1.0,
                                                  "zorder": 2.5}),
      ("rtt_true", "true (effective, from the emulated link)", TRUE))),
    ("reaction_force.png", "Reaction force", "force [N]", 1.0,
     (("f_ext_est", "estimated (RFOB)", {**ESTIMATE, "color": "C1"}),
      ("f_ext", "true (the plant's contact force)", TRUE))),
)
PLOTTED = ("t", "est_reason") + tuple(col for fig in FIGURES for col, _, _ in fig[4])


def first_finite(t: np.ndarray, y: np.ndarray | None) -> float | None:
    """The first time [s] at which ``y`` is finite (None if never, or not recorded)."""
    if y is None or y.size != t.size:
        return None
    hit = np.flatnonzero(np.isfinite(y))
    return float(t[hit[0]]) if hit.size else None


def mark_warmup(ax, t: np.ndarray, true: np.ndarray | None,
                estimate: np.ndarray | None, reason: np.ndarray | None = None,
                reason_names: dict[int, str] | None = None) -> list:
    """Shade the time before the first feedback (``true`` finite: a round trip to measure)
    and, after it, before the first estimate (``estimate`` finite); each span is labelled
    with its times for the legend, the estimate's with the estimator's gate reasons in it
    (``reason``: the ``est_reason`` codes, ``reason_names``: code -> name). Returns the
    spans drawn."""
    if not t.size:
        return []
    t0 = float(t[0])
    t_fb = first_finite(t, true)
    t_est = first_finite(t, estimate)
    spans = []
    start = t0
    if t_fb is not None and t_fb > t0:
        spans.append(ax.axvspan(t0, t_fb, color="0.80", alpha=0.5, linewidth=0, zorder=0,
                                label=f"no feedback yet ({t0:.2g}-{t_fb:.2f} s): no round "
                                      f"trip to measure"))
        start = t_fb
    if t_est is not None and t_est > start:
        why = _reasons(t, start, t_est, reason, reason_names)
        spans.append(ax.axvspan(start, t_est, facecolor="0.92", linewidth=0, zorder=0,
                                hatch="//", edgecolor="0.75",
                                label=f"no estimate yet ({start:.2f}-{t_est:.2f} s"
                                      + (f": {why}" if why else "") + ")"))
    # the spans' ends as lines: a fraction of a second stays visible on a long run
    for end in (t_fb, t_est):
        if end is not None and end > t0:
            ax.axvline(end, color="0.45", linewidth=0.8, linestyle=":", zorder=1)
    return spans


def _reasons(t: np.ndarray, t0: float, t1: float, reason: np.ndarray | None,
             names: dict[int, str] | None) -> str:
    """The gate reasons recorded in ``t0 <= t < t1``, in order of first appearance."""
    if reason is None or reason.size != t.size or not names:
        return ""
    codes = reason[(t >= t0) & (t < t1)]
    codes = codes[(codes >= 0) & (codes <= max(names))].astype(int)  # NaN, damage: left out
    seen = dict.fromkeys(int(c) for c in codes)
    return ", ".join(names[c] for c in seen if c in names and names[c] != "ok")


def reason_names(meta: dict) -> dict[int, str]:
    """run.json's ``est_reason_codes`` as code -> name (the compiled cycle's where absent)."""
    codes = meta.get("est_reason_codes")
    if isinstance(codes, dict):
        try:
            return {int(k): str(v) for k, v in codes.items()}
        except (TypeError, ValueError):
            pass
    from hil._cycle import REASONS

    return dict(enumerate(REASONS))


def _title(rec: Recording, run_dir: Path) -> str:
    meta = rec.meta
    title = str(meta.get("name", run_dir.name))
    if rec.truncated:
        title += " (truncated recording)"
    if rec.bucket > 1:
        title += f" (min/max of every {rec.bucket} samples)"
    outcome = meta.get("outcome")
    return title + (f" — {outcome}" if outcome and outcome != "running" else "")


def _draw(ax, t: np.ndarray, cols: dict, series, scale: float) -> int:
    """Plot ``series`` (column, label, style) of ``cols`` on ``ax``; returns how many were
    drawn (a column not recorded, or never finite, is left out)."""
    drawn = 0
    for col, label, style in series:
        y = cols.get(col)
        if y is None or y.size != t.size:
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            y = y * scale
        y = np.where(np.isfinite(y), y, np.nan)
        if not np.isfinite(y).any():
            continue
        ax.plot(t, y, label=label, **style)
        drawn += 1
    return drawn


def _warmup_end(t: np.ndarray, cols: dict) -> float | None:
    ends = [e for e in (first_finite(t, cols.get("rtt_true")), first_finite(t, cols.get("rtt_corr")))
            if e is not None]
    return max(ends) if ends else None


def figures(rec: Recording, title: str) -> list[tuple[str, Any]]:
    """(file name, matplotlib figure) of each of :data:`FIGURES` for ``rec``; the caller
    saves and closes them. The round trip gets a second panel on its first moments (twice
    the time to the first estimate) when they are a small part of the run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = rec.columns
    t = cols.get("t", np.zeros(0))
    names = reason_names(rec.meta)
    out = []
    for fname, heading, ylabel, scale, series in FIGURES:
        warm = _warmup_end(t, cols) if fname == "round_trip.png" else None
        zoom = (warm is not None and t.size > 0
                and 2 * warm < 0.25 * (float(t[-1]) - float(t[0])))
        if zoom and warm is not None:
            fig, (ax0, ax) = plt.subplots(1, 2, figsize=(8, 4.4), dpi=110, sharey=True,
                                          gridspec_kw={"width_ratios": (1, 3)})
            for a in (ax0, ax):
                _draw(a, t, cols, series, scale)
                mark_warmup(a, t, cols.get("rtt_true"), cols.get("rtt_corr"),
                            cols.get("est_reason"), names)
            ax0.set_xlim(float(t[0]), float(t[0]) + 2 * warm)
            ax0.set_title("the start", fontsize=9)
            ax0.set_xlabel("time [s]")
            ax0.set_ylabel(ylabel)
            ax0.grid(True, alpha=0.3)
            drawn = 1
        else:
            fig, ax = plt.subplots(figsize=(8, 4.4), dpi=110)
            drawn = _draw(ax, t, cols, series, scale)
            if fname == "round_trip.png" and drawn:
                mark_warmup(ax, t, cols.get("rtt_true"), cols.get("rtt_corr"),
                            cols.get("est_reason"), names)
            ax.set_ylabel(ylabel)
        if not drawn:
            ax.text(0.5, 0.5, "not recorded in this run", ha="center", va="center",
                    transform=ax.transAxes, color="gray")
        ax.set_xlabel("time [s]")
        ax.grid(True, alpha=0.3)
        if zoom:
            fig.suptitle(f"{heading}: {title}", fontsize=10)
        else:
            ax.set_title(f"{heading}: {title}", fontsize=10)
        if zoom:
            # below both panels: a legend never hides the data
            handles, labels = ax.get_legend_handles_labels()
            fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
            fig.subplots_adjust(left=0.09, right=0.98, bottom=0.27, top=0.86, wspace=0.08)
        else:
            if drawn:
                ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=7,
                          frameon=False)
            fig.tight_layout()
        out.append((fname, fig))
    return out


def bilateral_figure(rec: Recording, run_dir: Path):
    """The figure of bilateral.png for a bilateral recording ``rec`` (the caller saves and
    closes it): positions [mm]; the operator's and the environment's true forces over the
    RFOB estimates of them [N]; the round trip and the delays [ms]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = rec.columns
    t = data.get("t", np.zeros(0))
    nan = np.full(t.size, np.nan)

    def col(name: str, scale: float = 1.0) -> np.ndarray:
        y = data.get(name)
        if y is None or y.size != t.size:
            return nan
        with np.errstate(over="ignore", invalid="ignore"):
            return np.where(np.isfinite(y * scale), y * scale, np.nan)

    fig, ax = plt.subplots(3, 1, figsize=(10, 8.5), dpi=110, sharex=True)
    ax[0].plot(t, col("x_h", 1e3), label="operator intention $x_h$ (scripted)", **REFERENCE)
    ax[0].plot(t, col("x_m", 1e3), color="C0", linewidth=1.4, label="master $x_m$")
    ax[0].plot(t, col("x_s", 1e3), color="C1", linewidth=1.4, label="slave $x_s$")
    ax[0].set_ylabel("position [mm]")
    ax[1].plot(t, -col("f_hat_m"), color="C0", label=r"felt $-\hat f_m$ (master RFOB)",
               **ESTIMATE)
    ax[1].plot(t, col("f_h"), color="#08306b", linewidth=0.9, linestyle="--", zorder=3,
               label="operator $f_h$ (true)")
    ax[1].plot(t, col("f_hat_s"), color="C1", label=r"environment $\hat f_s$ (slave RFOB)",
               **ESTIMATE)
    ax[1].plot(t, -col("f_env"), color="#7f2704", linewidth=0.9, zorder=3,
               label="environment $-f_{env}$ (true)")
    ax[1].set_ylabel("force [N]")
    ax[2].plot(t, col("delay_used", 1e3), color="C0", label="used by the predictor",
               **ESTIMATE)
    ax[2].plot(t, col("rtt_est", 1e3), ".", color="C1", markersize=1.3, alpha=0.8, zorder=2.5,
               label="estimate (raw)")
    ax[2].plot(t, col("rtt_true", 1e3), label="round trip (true, effective)", **TRUE)
    mark_warmup(ax[2], t, data.get("rtt_true"), data.get("rtt_est"))
    ax[2].set_ylabel("delay [ms]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        # beside the axes: a legend never hides the data
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    ax[0].set_title(f"Bilateral: {_title(rec, run_dir)}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_run(run_dir: str | Path, warnings: list[str] | None = None,
             max_rows: int = PLOT_ROWS) -> tuple[list[Path], bool, int]:
    """Write the PNGs into ``run_dir``; returns (files, truncated?, rows in the recording).

    What could not be read (malformed lines, a bad run.json) is appended to ``warnings``;
    a recording with no readable samples raises :class:`hil.recorder.RecordingError`.
    """
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    rec = read_recording(run_dir, columns=PLOTTED, max_rows=max_rows)
    if warnings is not None:
        warnings.extend(rec.warnings)
    files = []
    for fname, fig in figures(rec, _title(rec, run_dir)):
        path = run_dir / fname
        try:
            fig.savefig(path)
        finally:
            plt.close(fig)
        files.append(path)
    return files, rec.truncated, rec.rows
