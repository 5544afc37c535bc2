"""The committed results matrix stays the code's: README's table is the one
``tools/results_matrix.py`` makes from docs/results/compensation-vs-delay.md, the two agree
cell by cell, and (slow) a few cells of the spec rerun now give the committed values (within
one unit of the last printed digit; the same counts of runs that did not complete).

When a change moves the matrix, ``make matrix`` regenerates both files; these tests fail
until it has been run, whatever the new numbers are."""
from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_SPEC = importlib.util.spec_from_file_location("results_matrix", ROOT / "tools" / "results_matrix.py")
assert _SPEC and _SPEC.loader
rm = importlib.util.module_from_spec(_SPEC)
sys.modules["results_matrix"] = rm
_SPEC.loader.exec_module(rm)


def _readme_block() -> list[list[str]]:
    text = rm.README.read_text(encoding="utf-8")
    block = text[text.index("<!-- results-matrix:"):text.index(rm.END)]
    rows = [rm._cells(line) for line in block.splitlines() if line.startswith("|")]
    return [r for r in rows if not set("".join(r)) <= set("-")]


def test_readme_table_is_the_one_made_from_the_committed_summary():
    readme = rm.README.read_text(encoding="utf-8")
    summary = rm.SUMMARY.read_text(encoding="utf-8")
    assert rm.readme_with_table(readme, summary) == readme, (
        "README's results table differs from docs/results/compensation-vs-delay.md: "
        "run python tools/results_matrix.py readme (or make matrix)")
    assert rm.main(["check"]) == 0


def test_readme_and_summary_agree_cell_by_cell():
    """Read independently of the generator: every README cell is its summary cell to two
    significant digits, with the same count of runs stopped."""
    summary = rm.parse_summary(rm.SUMMARY.read_text(encoding="utf-8"))
    table = next(t for t in summary if t.title.startswith(rm.README_TABLE))
    header, *rows = _readme_block()
    assert len(header) == len(table.columns) + 1 and len(rows) == len(table.rows)
    for readme_row, (label, cells) in zip(rows, table.rows.items()):
        assert label in readme_row[0] or rm.COMPENSATIONS.get(label) == readme_row[0]
        for shown, cell in zip(readme_row[1:], cells):
            c = rm.parse_cell(cell)
            m = re.fullmatch(r"(?P<v>[0-9.]+)?\s*(?:✕(?P<k>\d+))?|-", shown)
            assert m, shown
            assert int(m.group("k") or 0) == c.bad, (label, shown, cell)
            if c.value is None:
                assert m.group("v") is None
            else:
                v = m.group("v")
                digits = len(v.split(".")[1]) if "." in v else 0
                assert abs(float(v) - c.value) <= 0.5 * 10 ** -digits + 1e-12, (label, v, cell)


def test_a_drifted_readme_table_is_found(tmp_path):
    readme = rm.README.read_text(encoding="utf-8")
    summary = rm.SUMMARY.read_text(encoding="utf-8")
    block = readme[readme.index("<!-- results-matrix:"):readme.index(rm.END)]
    edited = readme.replace(block, block.replace("| `cdob` | ", "| `cdob` | 9.9 ✕1 | ", 1), 1)
    assert edited != readme
    assert rm.readme_with_table(edited, summary) == readme


@pytest.mark.parametrize("text,shown", [("0.293", "0.29"), ("0.503", "0.50"), ("18.9", "19"),
                                        ("0.295", "0.30"), ("9.96", "10"), ("123.4", "123")])
def test_two_significant_digits_half_up(text, shown):
    assert rm.two_digits(text) == shown


def test_cells_and_labels_parse():
    assert rm.parse_cell("4.3 ✕1/3") == rm.Cell(4.3, "4.3", 1, 3)
    assert rm.parse_cell("✕3/3") == rm.Cell(None, "", 3, 3)
    assert rm.parse_cell("-").value is None and rm.parse_cell("0.2").text == "0.2"
    assert [rm.delay_label(x) for x in ("const-0.05", "sine-0.2+-0.02", "step-0.1-0.2",
                                        "trace-wifi")] == ["0.05", "0.2±0.02", "0.1→0.2",
                                                           "wifi"]
    assert rm.readme_cell("4.3 ✕1/3") == "4.3 ✕1" and rm.readme_cell("✕3/3") == "✕3"


@pytest.mark.slow
def test_rerun_cells_give_the_committed_matrix():
    """12 cells (every delay once, every compensation without and with jitter; all three
    seeds of each), 36 sessions of 20 s, through the sweep's own code."""
    from hil.sweep.spec import load_spec

    spec = load_spec(rm.SPEC)
    chosen = rm.chosen_cells(spec, 12)
    assert {c["delay"] for c in chosen} == {v.label for v in spec.grid[1].values}
    data = rm.rerun(spec, chosen)
    assert len(data["outcome"]) == 36
    summary = rm.SUMMARY.read_text(encoding="utf-8")
    assert rm.compare(summary, spec, chosen, data) == []
    # and the comparison does see a drift: one committed value moved by two units
    cell = chosen[4]  # adaptive-corr at const-0.4 without jitter
    table = rm.parse_summary(summary)[0]
    text = table.rows[cell["compensation"]][table.columns.index(cell["delay"])]
    value = rm.parse_cell(text)
    assert value.value is not None, text
    digits = len(text.split(".")[1]) if "." in text else 0
    moved = f"{value.value + 2 * 10.0 ** -digits:.{digits}f}"
    row = "| " + " | ".join([cell["compensation"], *table.rows[cell["compensation"]]]) + " |"
    assert row in summary
    drifted = summary.replace(row, row.replace(f"| {text} |", f"| {moved} |", 1), 1)
    problems = rm.compare(drifted, spec, chosen, data)
    assert len(problems) == 1 and cell["delay"] in problems[0], problems


def test_the_gains_maps_are_the_ones_made_from_their_summary():
    """docs/results/compensation-vs-gains.md: the sweep's summary, then the maps
    tools/gains_map.py makes from it (best per cell, each method's ratio to the best); a map
    edited by hand, or a summary regenerated without its maps, fails."""
    spec = importlib.util.spec_from_file_location("gains_map", ROOT / "tools" / "gains_map.py")
    assert spec and spec.loader
    gm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gm)
    text = (ROOT / "docs" / "results" / "compensation-vs-gains.md").read_text(encoding="utf-8")
    summary = text[:text.index("## Best compensation per cell")]
    assert summary.count("(gains = ") == 9  # one table per gain pair of the spec
    assert text == summary.rstrip("\n") + "\n\n" + gm.maps(summary) + "\n"
