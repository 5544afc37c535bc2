"""Plots a reader can use: the truth drawn over its estimate, the round trip's first moments
explained, the bilateral plot titled and in ms, identification points over the fits, sweep
heatmaps with a mark on every cell that did not complete; ``hil plot`` on a damaged bilateral
recording names the bilateral header."""
from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest

from hil import plots
from hil.bilateral import COLUMNS as BILATERAL_COLUMNS
from hil.bilateral import load_bilateral
from hil.bilateral_session import run_bilateral
from hil.cli.main import main
from hil.config import load_config
from hil.identify import fit_figures
from hil.recorder import read_recording
from hil.scenarios import scenario_dir
from hil.session import Session
from hil.sweep import plots as sweep_plots
from hil.sweep.spec import PlotSpec

SCENARIOS = scenario_dir()


def _lines(ax) -> dict:
    return {ln.get_label(): ln for ln in ax.get_lines()}


def _single(tmp_path, name: str, *sets: str):
    cfg = load_config(SCENARIOS / f"{name}.yaml", list(sets))
    Session(cfg, out_dir=tmp_path).run()
    rec = read_recording(tmp_path, columns=plots.PLOTTED)
    figs = dict(plots.figures(rec, name))
    return rec, figs


def _truth_over_estimate(true, est) -> None:
    """The true line is drawn above its estimate, thinner, opaque; the estimate wide and
    translucent (so both stay visible where they agree)."""
    assert true.get_zorder() > est.get_zorder()
    assert true.get_linewidth() < est.get_linewidth()
    assert (true.get_alpha() or 1.0) == 1.0 and est.get_alpha() < 1.0


def test_true_reaction_force_is_drawn_over_its_estimate(tmp_path):
    rec, figs = _single(tmp_path, "thesis9a-contact-constant", "duration_s=1.5")
    try:
        ax = figs["reaction_force.png"].axes[0]
        lines = _lines(ax)
        true = next(ln for label, ln in lines.items() if label.startswith("true"))
        est = next(ln for label, ln in lines.items() if label.startswith("estimated"))
        _truth_over_estimate(true, est)
        legend = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any("true" in t for t in legend) and any("RFOB" in t for t in legend)
        # the contact happened: both carry a force the reader can see
        assert np.nanmin(true.get_ydata()) < -0.1 and np.nanmin(est.get_ydata()) < -0.1
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_round_trip_plot_names_the_time_before_feedback_and_before_the_first_estimate(tmp_path):
    rec, figs = _single(tmp_path, "thesis7-self-correcting-sine", "duration_s=5")
    try:
        t = rec.columns["t"]
        t_fb = plots.first_finite(t, rec.columns["rtt_true"])
        t_est = plots.first_finite(t, rec.columns["rtt_corr"])
        assert 0 < t_fb < t_est < 2.5
        fig = figs["round_trip.png"]
        assert len(fig.axes) == 2  # the start, and the whole run
        start, whole = fig.axes
        assert start.get_xlim()[1] == pytest.approx(2 * t_est)
        for ax in (start, whole):
            spans = [p for p in ax.patches if p.get_label().startswith("no ")]
            labels = [p.get_label() for p in spans]
            assert len(spans) == 2, labels
            assert f"{t_fb:.2f} s" in labels[0] and "no feedback yet" in labels[0]
            assert f"{t_est:.2f} s" in labels[1] and "warming_up" in labels[1]
        legend = [t.get_text() for t in fig.legends[0].get_texts()]
        assert any("no feedback yet" in t for t in legend)
        assert any("no estimate yet" in t for t in legend)
        lines = _lines(whole)
        _truth_over_estimate(lines["true (effective, from the emulated link)"],
                             lines["used by the Smith predictor"])
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_a_short_run_gets_one_round_trip_panel_with_its_spans(tmp_path):
    rec, figs = _single(tmp_path, "thesis7-self-correcting-sine", "duration_s=1")
    try:
        fig = figs["round_trip.png"]
        assert len(fig.axes) == 1
        assert len([p for p in fig.axes[0].patches if p.get_label().startswith("no ")]) == 2
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_bilateral_plot_has_a_title_ms_and_the_true_forces_over_their_estimates(tmp_path):
    from hil.plots import bilateral_figure

    loaded = load_bilateral(SCENARIOS / "bilateral5b-self-correcting-sine.yaml",
                            ["duration_s=3"])
    run_bilateral(loaded, tmp_path)
    rec = read_recording(tmp_path, known=BILATERAL_COLUMNS)
    fig = bilateral_figure(rec, tmp_path)
    try:
        pos, force, delay = fig.axes[:3]
        assert "bilateral5b-self-correcting-sine" in pos.get_title()
        assert "completed" in pos.get_title()
        assert delay.get_ylabel() == "delay [ms]"
        true_rtt = _lines(delay)["round trip (true, effective)"].get_ydata()
        assert 100 < np.nanmedian(true_rtt) < 300  # ms, not s
        lines = _lines(force)
        _truth_over_estimate(lines["environment $-f_{env}$ (true)"],
                             lines[r"environment $\hat f_s$ (slave RFOB)"])
        assert any(p.get_label().startswith("no estimate yet") for p in delay.patches)
    finally:
        plt.close(fig)
    assert main(["plot", str(tmp_path)]) == 0
    assert (tmp_path / "bilateral.png").read_bytes()[:4] == b"\x89PNG"


def _fits() -> dict:
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.03, 0.03, 4000)
    v = np.where(rng.uniform(size=x.size) > 0.5, 0.05, -0.05)
    th = np.array([-1.5, -0.3, 0.0, 2.0, 0.3])
    bias = -(th[0] + th[1] * np.sin(2 * math.pi * x / 0.02))
    a = rng.uniform(-2, 2, 3000)
    return {"x": x, "v": v, "f_bias": -(bias + rng.normal(0, 0.01, x.size)), "period": 0.02,
            "theta_s": th, "segments": [(s, 2.0 * s + 0.3 * np.sign(s)) for s in
                                        (-0.2, -0.1, -0.05, 0.05, 0.1, 0.2)],
            "a_exc": a, "y_exc": 0.5 * a + rng.normal(0, 0.01, a.size), "mass": 0.5}


def test_identification_points_are_drawn_over_the_fits():
    figs = dict(fit_figures(_fits()))
    try:
        assert set(figs) == {"bias.png", "friction.png", "mass.png"}
        for name, fig in figs.items():
            ax = fig.axes[0]
            fit = [ln for ln in ax.get_lines() if ln.get_label().startswith("fit")]
            data = [ln for ln in ax.get_lines() if ln.get_label().startswith("measured")]
            assert fit and data, name
            for d in data:
                assert d.get_marker() not in (",", "None", None, "") and d.get_markersize() >= 2
                assert d.get_zorder() > max(f.get_zorder() for f in fit), name
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_heatmap_marks_every_cell_that_did_not_complete():
    xs, ys = ["a", "b", "c", "d"], ["p", "q", "r"]
    # (aggregate, points, not completed): fully stopped, partly stopped, fine, no value
    agg = {}
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            k = (i * len(xs) + j) % 4
            agg[(x, y)] = [(None, 3, 3), (0.002, 3, 1), (0.001 * (1 + j), 3, 0), (None, 3, 0)][k]
    stopped = sum(1 for v in agg.values() if v[2])
    spec = PlotSpec("metrics.tracking_rms_shifted_m", "delay", "compensation")
    plt_, fig = sweep_plots._heatmap_figure(agg, xs, ys, spec, spec.metric, 1e3, "mm")
    try:
        ax = fig.axes[0]
        marks = [p for p in ax.patches if p.get_gid() == sweep_plots.STOPPED_GID]
        assert len(marks) == stopped == 6
        texts = [t.get_text() for t in ax.texts]
        assert sum("✕" in t for t in texts) == stopped
        assert texts.count("-") == sum(1 for v in agg.values() if v[0] is None and not v[2])
        assert min(t.get_fontsize() for t in ax.get_xticklabels()) >= 9
        # a log colour bar with more than its decades labelled
        cbar = fig.axes[1]
        labelled = [t.get_text() for t in cbar.get_yticklabels() if t.get_text()]
        assert len(labelled) >= 2, labelled
    finally:
        plt_.close(fig)


def test_heatmap_text_contrasts_with_its_cell():
    assert sweep_plots._text_colour((0.27, 0.0, 0.33, 1.0)) == "white"  # viridis' dark end
    assert sweep_plots._text_colour((0.99, 0.91, 0.14, 1.0)) == "black"  # its bright end


@pytest.mark.parametrize("run_json", ["keep", "damaged"])
def test_hil_plot_on_a_damaged_bilateral_recording_names_the_bilateral_header(
        tmp_path, capsys, run_json):
    loaded = load_bilateral(SCENARIOS / "bilateral1-no-delay.yaml", ["duration_s=0.2"])
    run_bilateral(loaded, tmp_path)
    samples = tmp_path / "samples.csv"
    lines = samples.read_text().splitlines(keepends=True)
    lines[0] = lines[0].replace("f_h,", "f?h,").replace("u_m", "u#m")
    samples.write_text("".join(lines))
    if run_json == "damaged":
        (tmp_path / "run.json").write_text("{not json")
    code = main(["plot", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "t,x_h,f_h,x_m" in err and "bilateral" in err, err
    assert "x_ref" not in err and "Traceback" not in err, err
