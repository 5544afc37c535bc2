"""``hil report``: one self-contained, interactive HTML file of a run or a sweep (Bokeh).

A run's report (``report.html`` in the run directory): the figures of ``hil plot`` (the
single-axis set of :data:`hil.plots.FIGURES`, or the bilateral panels) as Bokeh plots on one
shared time axis (pan or zoom one, all follow; hover shows the values), the outcome, the
metrics and the resolved config beside them. The recording is read decimated to
:data:`REPORT_ROWS` rows (min/max buckets, so peaks stay: see :mod:`hil.recorder`).

A sweep's report (``report.html`` in the sweep directory): its heatmaps (the spec's plots, or
the default one) over the results table, each cell's aggregate, point count and failures on
hover; a click on a cell opens the report of the cell's first recorded point
(``points/POINT_ID/report.html``, written with it; a sweep run without ``--record`` has no
point figures to link).

BokehJS is inlined (``bokeh.resources.INLINE``): the file opens without a network.
"""
from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

REPORT = "report.html"
#: rows of a recording drawn at most (min/max buckets beyond)
REPORT_ROWS = 20_000
#: point reports a sweep's report writes at most (one per heatmap cell)
MAX_POINT_REPORTS = 400
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")

BILATERAL_FIGURES = (
    ("Positions", "position [mm]", 1e3,
     (("x_h", "operator intention x_h", 1), ("x_m", "master x_m", 1), ("x_s", "slave x_s", 1))),
    ("Forces", "force [N]", 1.0,
     (("f_h", "operator f_h", 1), ("f_hat_m", "felt -f̂_m", -1),
      ("f_env", "environment -f_env (true)", -1), ("f_hat_s", "environment f̂_s (RFOB)", 1))),
    ("Delay", "delay [ms]", 1e3,
     (("rtt_true", "round trip (true)", 1), ("rtt_est", "estimate", 1),
      ("delay_used", "used by the predictor", 1))),
)


class ReportError(ValueError):
    """A directory that is neither a recording nor a sweep, or cannot be drawn."""


def _bokeh():
    try:
        import bokeh  # noqa: F401
    except ImportError:
        raise ReportError("hil report needs bokeh (pip install 'smith-hil[report]')") from None


def write_report(path: str | Path, out: str | Path | None = None) -> Path:
    """The report of the run or sweep in ``path``, written to ``out`` (default
    ``path/report.html``); returns the file written."""
    _bokeh()
    d = Path(path)
    if not d.is_dir():
        raise ReportError(f"{d}: not a directory")
    target = Path(out) if out is not None else d / REPORT
    if (d / "sweep.json").is_file() and (d / "results.parquet").is_file():
        return _sweep_report(d, target)
    return _run_report(d, target)


# -- a run ---------------------------------------------------------------------------------
def _run_layout(d: Path, link_back: str = ""):
    from bokeh.layouts import column, row
    from bokeh.models import HoverTool
    from bokeh.models.widgets.markups import Div
    from bokeh.plotting import figure

    from hil.bilateral import COLUMNS as BIL
    from hil.plots import FIGURES
    from hil.recorder import ALL_COLUMNS, read_recording

    known = tuple(dict.fromkeys(ALL_COLUMNS + BIL))
    rec = read_recording(d, max_rows=REPORT_ROWS, known=known)
    cols, meta = rec.columns, rec.meta
    bilateral = meta.get("kind") == "bilateral" or "x_m" in cols
    figures: tuple
    if bilateral:
        figures = BILATERAL_FIGURES
    else:
        figures = tuple((heading, ylabel, scale, tuple((c, label, 1) for c, label, _ in series))
                        for _, heading, ylabel, scale, series in FIGURES)
    t = cols.get("t", np.zeros(0))
    plots = []
    shared = None
    for heading, ylabel, scale, series in figures:
        kw: dict[str, Any] = {"x_range": shared} if shared is not None else {}
        p = figure(title=heading, height=240, sizing_mode="stretch_width",
                   tools="pan,wheel_zoom,box_zoom,reset,save", active_scroll="wheel_zoom",
                   x_axis_label="time [s]", y_axis_label=ylabel, **kw)
        shared = p.x_range
        drawn = 0
        for i, (col, label, sign) in enumerate(series):
            y = cols.get(col)
            if y is None or y.size != t.size:
                continue
            with np.errstate(over="ignore", invalid="ignore"):
                y = y * (scale * sign)
            y = np.where(np.isfinite(y), y, np.nan)
            if not np.isfinite(y).any():
                continue
            p.line(t, y, legend_label=label, color=PALETTE[i % len(PALETTE)], line_width=1.2)
            drawn += 1
        if drawn:
            p.legend.location = "top_left"
            p.legend.click_policy = "hide"
            p.legend.label_text_font_size = "8pt"
        else:
            title: Any = p.title
            title.text = f"{heading}: not recorded in this run"
        p.add_tools(HoverTool(tooltips=[("t", "$x{0.000} s"), ("value", "$y{0.000000}")]))
        plots.append(p)
    side = Div(text=_run_text(d, meta, rec, link_back), width=420,
               styles={"overflow-y": "auto", "max-height": "960px", "font-size": "12px"})
    return row(column(*plots, sizing_mode="stretch_width"), side, sizing_mode="stretch_width")


def _run_text(d: Path, meta: dict, rec, link_back: str) -> str:
    esc = html.escape
    name = str(meta.get("name", d.name))
    parts = []
    if link_back:
        parts.append(f'<p><a href="{esc(link_back)}">back to the sweep</a></p>')
    parts.append(f"<h2>{esc(name)}</h2>")
    outcome = meta.get("outcome", "unknown")
    reason = meta.get("stop_reason") or ""
    parts.append(f"<p><b>outcome</b>: {esc(str(outcome))}"
                 + (f" ({esc(str(reason))})" if reason else "") + "</p>")
    notes = []
    if rec.truncated:
        notes.append("truncated recording")
    if rec.bucket > 1:
        notes.append(f"min/max of every {rec.bucket} samples")
    notes.extend(rec.warnings)
    if notes:
        parts.append("<p><i>" + esc("; ".join(notes)) + "</i></p>")
    parts.append("<p>Figures from the recorded truth (true delay, true forces) beside the "
                 "estimates, as labelled.</p>")
    for section in ("metrics", "estimator", "reaction_force", "timing", "live"):
        values = meta.get(section)
        if not isinstance(values, dict) or not values:
            continue
        rows = "".join(f"<tr><td>{esc(k)}</td><td>{esc(_fmt(v))}</td></tr>"
                       for k, v in _flat(values))
        parts.append(f"<h3>{esc(section)}</h3><table>{rows}</table>")
    config = meta.get("config")
    if isinstance(config, dict):
        text = json.dumps(config, indent=1, default=str)
        parts.append(f"<h3>config</h3><pre style='white-space: pre-wrap'>{esc(text)}</pre>")
    return "".join(parts)


def _flat(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return json.dumps(v, default=str)[:120]
    return str(v)


def _save(layout, target: Path, title: str) -> Path:
    from bokeh.embed import file_html
    from bokeh.resources import INLINE

    text = file_html(layout, resources=INLINE, title=title)
    tmp = target.with_suffix(".html.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(target)
    return target


def _run_report(d: Path, target: Path, link_back: str = "") -> Path:
    layout = _run_layout(d, link_back)
    return _save(layout, target, f"hil report: {d.name}")


# -- a sweep -------------------------------------------------------------------------------
class _Plot:
    """A plot of the sweep spec (as sweep.json keeps it)."""

    def __init__(self, item: dict) -> None:
        self.metric = str(item["metric"])
        self.x = str(item["x"])
        self.y = str(item.get("y") or "")
        self.kind = str(item.get("kind") or ("heatmap" if self.y else "line"))
        self.aggregate = str(item.get("aggregate") or "median")
        where = item.get("where") or {}
        self.where = tuple((str(k), str(v)) for k, v in where.items())


def _sweep_report(d: Path, target: Path) -> Path:
    from bokeh.layouts import column
    from bokeh.models.widgets.markups import Div

    info = json.loads((d / "sweep.json").read_text(encoding="utf-8"))
    spec = info.get("spec") if isinstance(info.get("spec"), dict) else {}
    plots = [_Plot(p) for p in spec.get("plots") or []]
    axes = [a for a in (spec.get("grid") or {})]
    if not plots:
        from hil.sweep.plots import DEFAULT_METRIC

        if len(axes) >= 2:
            plots = [_Plot({"metric": DEFAULT_METRIC, "x": axes[1], "y": axes[0]})]
        elif axes:
            plots = [_Plot({"metric": DEFAULT_METRIC, "x": axes[0]})]
    items: list = [Div(text=_sweep_text(d, info))]
    written: dict[str, str] = {}
    for p in plots:
        items.append(_sweep_figure(d, p, spec, written))
    if not plots:
        items.append(Div(text="<p>No plots: the spec has no grid axes to draw.</p>"))
    return _save(column(*items, sizing_mode="stretch_width"), target,
                 f"hil report: sweep {info.get('name', d.name)}")


def _sweep_text(d: Path, info: dict) -> str:
    esc = html.escape
    pts = info.get("points") or {}
    text = (f"<h2>sweep {esc(str(info.get('name', d.name)))}</h2><p>{esc(str(info.get('description', '')))}"
            f"</p><p>base {esc(str(info.get('base', '')))}; points {esc(json.dumps(pts))}; "
            f"status {esc(str(info.get('status', '')))}</p>"
            "<p>Each cell: the aggregate of the metric over its points (recorded truth where the "
            "metric says so, e.g. tracking error against the true position); a red cross counts "
            "points that did not complete. Click a cell to open its first recorded point's "
            "figures.</p>")
    return text


def _order(spec: dict, axis: str, seen: list) -> list:
    grid = spec.get("grid") or {}
    if axis in grid:
        values = grid[axis]
        labels = list(values) if isinstance(values, dict) else [_label(v) for v in values]
        have = {str(s) for s in seen}
        ordered = [v for v in labels if str(v) in have]
        if ordered:
            return ordered
    uniq = list(dict.fromkeys(str(v) for v in seen if v is not None))
    return sorted(uniq)


def _label(v) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _sweep_figure(d: Path, p: _Plot, spec: dict, written: dict):
    from bokeh.models import (
        ColumnDataSource,
        CustomJS,
        FactorRange,
        HoverTool,
        LinearColorMapper,
        TapTool,
    )
    from bokeh.models.annotations import ColorBar
    from bokeh.models.widgets.markups import Div
    from bokeh.palettes import Viridis256
    from bokeh.plotting import figure

    from hil.sweep.plots import cells, metric_column, scale
    from hil.sweep.table import PARQUET_NAME, read_columns

    path = d / PARQUET_NAME
    import pyarrow.parquet as pq

    names = pq.read_schema(path).names
    try:
        metric = metric_column(names, p.metric)
    except ValueError as exc:
        return Div(text=f"<p>{html.escape(str(exc))}</p>")
    need = list(dict.fromkeys([p.x] + ([p.y] if p.y else []) + [w for w, _ in p.where]
                              + [metric, "outcome", "point_id"]))
    missing = [n for n in need if n not in names]
    if missing:
        return Div(text=f"<p>{html.escape(', '.join(missing))}: not columns of the table</p>")
    data = read_columns(path, need)
    keep = [i for i in range(len(data[p.x]))
            if all(str(data[w][i]) == v for w, v in p.where)]
    data = {k: [v[i] for i in keep] for k, v in data.items()}
    for axis in (p.x, p.y):
        if axis:
            data[axis] = [str(v) for v in data[axis]]
    agg = cells(data, p, metric)  # type: ignore[arg-type]  # duck-typed PlotSpec
    xs = _order(spec, p.x, data[p.x])
    ys = _order(spec, p.y, data[p.y]) if p.y else ["all"]
    factor, unit = scale(metric)
    # each cell's first point with a recording: its report, linked
    first: dict = {}
    ycol = data[p.y] if p.y else ["all"] * len(data[p.x])
    for x, y, pid in zip(data[p.x], ycol, data["point_id"]):
        rec_dir = d / "points" / str(pid)
        if (x, y) not in first and (rec_dir / "run.json").is_file():
            first[(x, y)] = pid
    src: dict[str, list] = {"x": [], "y": [], "v": [], "label": [], "n": [], "bad": [],
                            "url": [], "point": []}
    for (x, y), (v, n, bad) in agg.items():
        y = y if p.y else "all"
        pid = first.get((x, y))
        url = ""
        if pid is not None and (str(pid) in written or len(written) < MAX_POINT_REPORTS):
            if str(pid) not in written:
                _run_report(d / "points" / str(pid), d / "points" / str(pid) / REPORT,
                            link_back="../../" + REPORT)
                written[str(pid)] = f"points/{pid}/{REPORT}"
            url = written[str(pid)]
        shown = None if v is None or not math.isfinite(v) else v * factor
        src["x"].append(str(x))
        src["y"].append(str(y))
        src["v"].append(float("nan") if shown is None else shown)
        src["label"].append("-" if shown is None else f"{shown:.3g}")
        src["n"].append(n)
        src["bad"].append(bad)
        src["url"].append(url)
        src["point"].append("" if pid is None else str(pid))
    source = ColumnDataSource(src)
    finite = [v for v in src["v"] if math.isfinite(v)]
    mapper = LinearColorMapper(palette=Viridis256, low=min(finite) if finite else 0.0,
                               high=max(finite) if finite else 1.0, nan_color="#dddddd")
    title = f"{metric} [{unit}]" if unit else metric
    hover = HoverTool(tooltips=[(p.x, "@x"), (p.y or "", "@y"), ("value", "@label"),
                                ("points", "@n"), ("not completed", "@bad"),
                                ("figures", "@point")])
    tap = TapTool(callback=CustomJS(args={"src": source}, code=(
        "const i = src.selected.indices[0];"
        "if (i !== undefined && src.data.url[i]) { window.open(src.data.url[i], '_self'); }")))
    fig = figure(title=f"{title}: {p.aggregate} over the points of each cell"
                 + ("".join(f", {w} = {v}" for w, v in p.where)),
                 x_range=FactorRange(factors=[str(x) for x in xs]),
                 y_range=FactorRange(factors=[str(y) for y in ys]), height=360,
                 sizing_mode="stretch_width", tools=[tap, hover, "save", "reset"],
                 x_axis_label=p.x, y_axis_label=p.y or "")
    fig.rect("x", "y", 1, 1, source=source, fill_color={"field": "v", "transform": mapper},
             line_color="white")
    fig.text("x", "y", text="label", source=source, text_align="center",
             text_baseline="middle", text_font_size="10pt", text_color="white")
    bad = {k: [v for v, b in zip(src[k], src["bad"]) if b] for k in ("x", "y")}
    if bad["x"]:
        fig.scatter(bad["x"], bad["y"], marker="x", size=18, color="red", line_width=2)
    fig.add_layout(ColorBar(color_mapper=mapper, title=unit), "right")
    return fig
