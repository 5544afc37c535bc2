"""The results matrix over gain pairs, as maps: which compensation is best in each cell, and
each one's ratio to the best, from the summary of ``configs/sweeps/compensation-vs-gains.yaml``.

    make gains-map    # the sweep, then this script into docs/results/compensation-vs-gains.md
    python tools/gains_map.py runs/sweeps/compensation-vs-gains/summary.md

A cell is one gain pair and one round trip; its value for a compensation is the median over
the seeds of the shifted tracking RMS (recorded truth: the drive's position against the
reference, shifted by the true forward delay). A compensation is a candidate in a cell only
when every seed completed (no safety stop). The best is the smallest candidate value; a ratio
is the value over the best (``✕k`` where k seeds stopped). Written out: the summary's tables,
then the maps.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from results_matrix import delay_label, parse_cell, parse_summary

SHORT = {"smith-0.2": "smith", "adaptive-corr": "corr", "adaptive-echo": "echo"}


def maps(summary: str) -> str:
    """The markdown of the two maps (best method; ratio to the best, one table per method)."""
    tables = [t for t in parse_summary(summary) if "(gains = " in t.title]
    if not tables:
        raise ValueError("no table per gain pair (titles '... (gains = LABEL) ...')")
    gains = [t.title.split("(gains = ")[1].split(")")[0] for t in tables]
    columns = tables[0].columns
    methods = list(tables[0].rows)
    best: dict[tuple[str, str], tuple[str, float]] = {}
    for g, t in zip(gains, tables):
        for j, x in enumerate(columns):
            cands = []
            for m, cells in t.rows.items():
                c = parse_cell(cells[j])
                if c.value is not None and c.bad == 0:
                    cands.append((c.value, m))
            if cands:
                v, m = min(cands)
                best[g, x] = (m, v)
    head = "| gains \\ round trip | " + " | ".join(delay_label(x) for x in columns) + " |"
    rule = "|" + "---|" * (len(columns) + 1)
    out = ["## Best compensation per cell", "",
           "The compensation with the smallest median shifted tracking RMS among those whose "
           "every seed completed (`-`: none completed).", "", head, rule]
    for g in gains:
        out.append(f"| {g} | " + " | ".join(SHORT.get(best[g, x][0], best[g, x][0])
                                             if (g, x) in best else "-" for x in columns) + " |")
    wins = {m: sum(1 for b in best.values() if b[0] == m) for m in methods}
    out += ["", "Cells won (of " + str(len(gains) * len(columns)) + "): " + ", ".join(
        f"{SHORT.get(m, m)} {n}" for m, n in wins.items()) + ".", ""]
    for m in methods:
        within = 0
        rows = []
        for g, t in zip(gains, tables):
            cells = []
            for j, x in enumerate(columns):
                c = parse_cell(t.rows[m][j])
                if c.bad:
                    cells.append(f"✕{c.bad}")
                elif c.value is None or (g, x) not in best:
                    cells.append("-")
                else:
                    r = c.value / best[g, x][1]
                    within += r <= 1.2
                    cells.append(f"{r:.2f}")
            rows.append(f"| {g} | " + " | ".join(cells) + " |")
        out += [f"## `{m}`: ratio to the best", "",
                f"Within 1.2x of the best in {within} of {len(gains) * len(columns)} cells.",
                "", head, rule, *rows, ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    summary = Path(args[0]).read_text(encoding="utf-8")
    sys.stdout.write(summary.rstrip("\n") + "\n\n" + maps(summary) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
