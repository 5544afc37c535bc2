"""PNG plots of a recording, in the thesis's style (one quantity per figure, time on x)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.recorder import read_samples

FIGURES = (
    ("position.png", "Position", "position [mm]", 1e3,
     (("x_ref", "reference"), ("x", "response"), ("x_fb", "feedback (delayed)"))),
    ("cdob_signals.png", "C(s) and CDOB: estimator inputs", "force [N]", 1.0,
     (("u_f", "u_f (controller, filtered)"), ("y_f", "y_f (CDOB reconstruction)"))),
    ("round_trip.png", "Round-trip delay", "delay [ms]", 1e3,
     (("rtt_true", "true (effective)"), ("rtt_est", "used by the Smith predictor"),
      ("rtt_corr", "correlation estimate"))),
    ("reaction_force.png", "Reaction force", "force [N]", 1.0,
     (("f_ext", "true"), ("f_ext_est", "estimated (RFOB)"))),
)


def plot_run(run_dir: str | Path) -> tuple[list[Path], bool, int]:
    """Write the PNGs into ``run_dir``; returns (files, truncated?, rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    cols, meta, truncated = read_samples(run_dir)
    t = cols.get("t", np.zeros(0))
    title = meta.get("name", run_dir.name)
    if truncated:
        title += " (truncated recording)"
    outcome = meta.get("outcome")
    files = []
    for fname, heading, ylabel, scale, series in FIGURES:
        fig, ax = plt.subplots(figsize=(8, 3.6), dpi=110)
        drawn = 0
        for col, label in series:
            y = cols.get(col)
            if y is None or not np.isfinite(y).any():
                continue
            ax.plot(t, y * scale, label=label, linewidth=1.1)
            drawn += 1
        if not drawn:
            ax.text(0.5, 0.5, "not recorded in this run", ha="center", va="center",
                    transform=ax.transAxes, color="gray")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        sub = f" — {outcome}" if outcome and outcome != "running" else ""
        ax.set_title(f"{heading}: {title}{sub}", fontsize=10)
        ax.grid(True, alpha=0.3)
        if drawn:
            ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        path = run_dir / fname
        fig.savefig(path)
        plt.close(fig)
        files.append(path)
    return files, truncated, int(t.size)
