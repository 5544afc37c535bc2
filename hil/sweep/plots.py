"""Plots and a markdown summary of a sweep's results table.

A heatmap shows one metric over two axes (the cell: the median, or another aggregate, over
the points that share the two labels, such as seeds); a line plot shows it along a numeric
axis, one line per value of the second axis. Cells and points where a session did not
complete (a safety stop: unstable; or an error) are marked with a red cross and the count
(a heatmap frames every such cell in red).
Metrics in metres are shown in mm, in seconds in ms.
"""
from __future__ import annotations

import math
import os
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.sweep.spec import PlotSpec, SweepSpec
from hil.sweep.table import PARQUET_NAME, read_columns

DEFAULT_METRIC = "metrics.tracking_rms_shifted_m"
#: the default of a bilateral sweep (force felt against the wall's true force, best shift)
BILATERAL_DEFAULT_METRIC = "metrics.force_tracking_rms_N"
SUMMARY_NAME = "summary.md"


def default_plots(spec: SweepSpec, names: list[str] | None = None) -> list[PlotSpec]:
    """A heatmap of the shifted tracking RMS (a bilateral table: the force tracking RMS) over
    the first two axes (a line plot for one)."""
    cols = list(spec.columns)
    metric = DEFAULT_METRIC
    if names is not None and metric not in names and BILATERAL_DEFAULT_METRIC in names:
        metric = BILATERAL_DEFAULT_METRIC
    if len(cols) >= 2:
        return [PlotSpec(metric, cols[1], cols[0], "heatmap")]
    return [PlotSpec(metric, cols[0], "", "line")]


def metric_column(names: list[str], metric: str) -> str:
    """The table column for ``metric``: its exact name or the one column ending in it."""
    if metric in names:
        return metric
    hits = [n for n in names if n.endswith("." + metric)]
    if len(hits) == 1:
        return hits[0]
    raise ValueError(f"metric {metric!r} is not a column of the table"
                     + (f" (ambiguous: {', '.join(hits)})" if hits else ""))


def scale(metric: str) -> tuple[float, str]:
    """Display factor and unit for a metric column."""
    if metric.endswith("_m"):
        return 1e3, "mm"
    if metric.endswith("_s"):
        return 1e3, "ms"
    if metric.endswith("_N"):
        return 1.0, "N"
    return 1.0, ""


def _order(spec: SweepSpec, axis: str, seen: list) -> list:
    for a in spec.grid:
        if a.name == axis:
            return [v.label for v in a.values]
    uniq = list(dict.fromkeys(v for v in seen if v is not None))
    try:
        return sorted(uniq)
    except TypeError:
        return uniq


AGG: dict[str, Callable[..., Any]] = {"median": statistics.median, "mean": statistics.fmean, "max": max, "min": min}


def cells(data: dict, p: PlotSpec, metric: str) -> dict:
    """(x label, y label) -> (aggregate or None, points, points that did not complete)."""
    groups: dict = {}
    ys = data[p.y] if p.y else [None] * len(data[p.x])
    for x, y, v, outcome in zip(data[p.x], ys, data[metric], data["outcome"]):
        g = groups.setdefault((x, y), ([], [0, 0]))
        g[1][0] += 1
        if outcome != "completed":
            g[1][1] += 1
        elif v is not None and math.isfinite(v):
            g[0].append(v)
    return {k: (AGG[p.aggregate](vals) if vals else None, n, bad)
            for k, (vals, (n, bad)) in groups.items()}


def _fmt(v: float | None, factor: float) -> str:
    if v is None:
        return "-"
    v *= factor
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def plot_sweep(out_dir: str | os.PathLike, spec: SweepSpec) -> list[Path]:
    """Write the spec's plots (or :func:`default_plots`) to ``out_dir/plots`` and
    ``summary.md``; returns the files written."""
    import pyarrow.parquet as pq

    out = Path(out_dir)
    path = out / PARQUET_NAME
    names = pq.read_schema(path).names
    plots = list(spec.plots) or default_plots(spec, names)
    files: list[Path] = []
    md = [f"# {spec.name}", ""]
    for p in plots:
        metric = metric_column(names, p.metric)
        need = list(dict.fromkeys([p.x] + ([p.y] if p.y else []) + [w for w, _ in p.where]
                                  + [metric, "outcome"]))
        data = _where(read_columns(path, need), p.where)
        agg = cells(data, p, metric)
        xs = _order(spec, p.x, data[p.x])
        ys = _order(spec, p.y, data[p.y]) if p.y else [None]
        factor, unit = scale(metric)
        parts = [metric.split(".")[-1], p.x, p.y] + [f"{_safe(w)}-{_safe(v)}" for w, v in p.where]
        stem = "-".join(_safe(s) for s in parts if s)
        target = out / "plots" / f"{stem}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        if p.kind == "heatmap":
            _heatmap(target, agg, xs, ys, p, metric, factor, unit)
            md += _markdown(agg, xs, ys, p, metric, factor, unit)
        else:
            _lines(target, agg, xs, ys, p, metric, factor, unit)
        files.append(target)
    (out / SUMMARY_NAME).write_text("\n".join(md) + "\n", encoding="utf-8")
    files.append(out / SUMMARY_NAME)
    return files


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "+-" else "_" for c in str(text))


def _where(data: dict, where: tuple) -> dict:
    """The rows whose columns have the values in ``where``."""
    keep = [i for i in range(len(data["outcome"]))
            if all(data[w][i] == v or str(data[w][i]) == str(v) for w, v in where)]
    return {k: [col[i] for i in keep] for k, col in data.items()}


def _subtitle(p: PlotSpec) -> str:
    return ", ".join(f"{w} = {v}" for w, v in p.where)


def _markdown(agg, xs, ys, p, metric, factor, unit) -> list[str]:
    title = f"{p.aggregate} {metric}" + (f" [{unit}]" if unit else "")
    if p.where:
        title += f" ({_subtitle(p)})"
    lines = [f"{title}; ✕k/n: k of the n points did not complete (safety stop or error)", "",
             "| " + " | ".join([f"{p.y} \\ {p.x}"] + [str(x) for x in xs]) + " |",
             "|" + "---|" * (len(xs) + 1)]
    for y in ys:
        row = [str(y)]
        for x in xs:
            v, n, bad = agg.get((x, y), (None, 0, 0))
            cell = _fmt(v, factor) if n else ""
            if bad:
                cell = (cell + " " if v is not None else "") + f"✕{bad}/{n}"
            row.append(cell)
        lines.append("| " + " | ".join(row) + " |")
    return lines + [""]


def _figure(width: float, height: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, plt.subplots(figsize=(width, height), dpi=110)


#: the gid of the patch that marks a cell with points that did not complete
STOPPED_GID = "stopped"


def _heatmap(target, agg, xs, ys, p, metric, factor, unit) -> None:
    plt, fig = _heatmap_figure(agg, xs, ys, p, metric, factor, unit)
    fig.savefig(target)
    plt.close(fig)


def _text_colour(rgba) -> str:
    """Black or white, whichever reads better on ``rgba`` (relative luminance)."""
    r, g, b = rgba[:3]
    return "black" if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else "white"


def _heatmap_figure(agg, xs, ys, p, metric, factor, unit):
    """(pyplot, figure) of one heatmap: each cell's aggregate in colour and as text; a cell
    with points that did not complete framed in red (gid :data:`STOPPED_GID`) with ✕k/n,
    filled grey when none completed; a completed cell whose metric has no value shows -."""
    import numpy as np
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.ticker import FuncFormatter, LogLocator

    grid = np.full((len(ys), len(xs)), np.nan)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            v = agg.get((x, y), (None, 0, 0))[0]
            if v is not None:
                grid[i, j] = v * factor
    plt, (fig, ax) = _figure(max(6.5, 1.0 * len(xs) + 3.0), max(3.2, 0.62 * len(ys) + 2.0))
    finite = grid[np.isfinite(grid)]
    positive = finite[finite > 0]
    # no value: white (a cell that did not complete is filled grey below)
    cmap = plt.get_cmap("viridis").with_extremes(bad="white")
    log = bool(p.log and positive.size and positive.min() < positive.max())
    if log:
        norm: Normalize = LogNorm(vmin=positive.min(), vmax=positive.max())
        shown = np.where(grid > 0, grid, np.nan)
    else:
        norm = Normalize(vmin=finite.min() if finite.size else 0, vmax=finite.max()
                         if finite.size else 1)
        shown = grid
    im = ax.imshow(shown, aspect="auto", cmap=cmap, norm=norm)
    ax.set_xticks(range(len(xs)), [str(x) for x in xs], rotation=30, ha="right",
                  rotation_mode="anchor", fontsize=9)
    ax.set_yticks(range(len(ys)), [str(y) for y in ys], fontsize=9)
    ax.set_xlabel(p.x, fontsize=10)
    ax.set_ylabel(p.y, fontsize=10)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            v, n, bad = agg.get((x, y), (None, 0, 0))
            text = _fmt(v, factor) if v is not None else ""
            colour = _text_colour(cmap(norm(shown[i, j]))) if np.isfinite(shown[i, j]) \
                else "black"
            if n and not bad and v is None:
                text, colour = "-", "0.5"  # completed, but the metric has no value
            if bad:
                text += ("\n" if text else "") + f"✕{bad}/{n}"
                ax.add_patch(plt.Rectangle((j - 0.46, i - 0.46), 0.92, 0.92,
                                           fill=v is None, fc="0.85", ec="red", lw=2.0,
                                           gid=STOPPED_GID, zorder=3))
                if v is None:
                    colour = "#b00000"
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color=colour,
                    fontweight="bold" if bad and v is None else "normal", zorder=4)
    cb = fig.colorbar(im, ax=ax)
    if log:
        # labelled 1-2-5 ticks: a log colour bar with two decades labelled is unreadable
        cb.locator = LogLocator(subs=(1.0, 2.0, 5.0))
        cb.formatter = FuncFormatter(lambda val, _pos: f"{val:g}")
        cb.update_ticks()
    cb.set_label(f"{p.aggregate} {metric.split('.')[-1]}" + (f" [{unit}]" if unit else ""))
    ax.set_title(f"{metric} ({p.aggregate}" + (f"; {_subtitle(p)}" if p.where else "")
                 + "); red frame ✕k/n: k of n runs did not complete", fontsize=9)
    fig.tight_layout()
    return plt, fig


def _lines(target, agg, xs, ys, p, metric, factor, unit) -> None:
    plt, (fig, ax) = _figure(7.0, 4.2)
    numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)
    pos = {x: (x if numeric else i) for i, x in enumerate(xs)}
    for y in ys:
        pts = [(pos[x], agg[(x, y)]) for x in xs if (x, y) in agg]
        good = [(px, v * factor) for px, (v, _, _) in pts if v is not None]
        line = ax.plot([g[0] for g in good], [g[1] for g in good], "o-", ms=3,
                       label=str(y) if p.y else None)[0]
        bad = [px for px, (_, _, b) in pts if b]
        if bad:
            # along the top edge, in the line's colour: these points have no value to plot
            ax.plot(bad, [0.96] * len(bad), "x", color=line.get_color(), ms=9, mew=2.5,
                    transform=ax.get_xaxis_transform(), clip_on=False)
    if not numeric:
        ax.set_xticks(range(len(xs)), [str(x) for x in xs], rotation=35, ha="right", fontsize=8)
    if p.log and ax.get_lines() and any(len(ln.get_ydata()) for ln in ax.get_lines()):
        ax.set_yscale("log")
    ax.set_xlabel(p.x)
    ax.set_ylabel(f"{p.aggregate} {metric.split('.')[-1]}" + (f" [{unit}]" if unit else ""))
    ax.set_title(f"{metric} ({p.aggregate}" + (f"; {_subtitle(p)}" if p.where else "")
                 + "); ✕ along the top: did not complete", fontsize=9)
    if p.y:
        ax.legend(fontsize=7, title=p.y, title_fontsize=7)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(target)
    plt.close(fig)
