"""The recording's columns are described once (``hil.columns``): every recorded column of a
single-axis and a bilateral run has a unit and a meaning, docs/recording.md is those
descriptions, and a Parquet recording carries each field's unit in its metadata."""
from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from hil import bilateral
from hil import columns as colmod
from hil._cycle import ALL_COLUMNS, COLUMNS, EXTRA_COLUMNS
from hil.config import load_config
from hil.session import Session

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "recording.md"
UNITS = {"s", "m", "m/s", "N", "N/m", "-"}


def _header(path: Path) -> list[str]:
    return path.read_text().splitlines()[0].split(",")


def test_every_column_of_the_record_buffer_and_the_bilateral_header_is_described():
    assert [c.name for c in colmod.SINGLE_AXIS] == list(ALL_COLUMNS)
    assert [c.name for c in colmod.BILATERAL] == list(bilateral.COLUMNS)
    for table in colmod.TABLES.values():
        for c in table:
            assert c.unit in UNITS, c
            assert len(c.meaning) > 10 and c.source in (colmod.TRUTH, colmod.MEASURED,
                                                        colmod.COMPUTED, colmod.INPUT), c


def test_the_docs_page_is_the_code_s_tables():
    text = PAGE.read_text(encoding="utf-8")
    assert colmod.update_page(text) == text, (
        "docs/recording.md differs from hil/columns.py: python -m hil.columns --write "
        "docs/recording.md")
    for table in colmod.TABLES.values():
        for c in table:
            assert f"| `{c.name}` | {c.unit} |" in text


def test_check_command_reports_a_stale_page(tmp_path, capsys):
    page = tmp_path / "recording.md"
    page.write_text(PAGE.read_text(encoding="utf-8").replace("| `x_fb` | m |", "| `x_fb` | mm |"),
                    encoding="utf-8")
    assert colmod.main(["--check", str(page)]) == 1
    assert "differ" in capsys.readouterr().err
    assert colmod.main(["--write", str(page)]) == 0
    assert colmod.main(["--check", str(page)]) == 0
    assert page.read_text(encoding="utf-8") == PAGE.read_text(encoding="utf-8")


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_every_recorded_column_is_documented_with_its_unit(tmp_path, scenario, fmt):
    cfg = load_config(scenario(4), ["duration_s=0.2", f"recording.format={fmt}"])
    Session(cfg, out_dir=tmp_path).run()
    text = PAGE.read_text(encoding="utf-8")
    if fmt == "csv":
        recorded = _header(tmp_path / "samples.csv") + _header(tmp_path / "diagnostics.csv")[1:]
        assert _header(tmp_path / "samples.csv") == list(COLUMNS)
        assert _header(tmp_path / "diagnostics.csv") == ["t", *EXTRA_COLUMNS]
    else:
        schema = pq.read_schema(tmp_path / "samples.parquet")
        recorded = schema.names
        for name in recorded:
            meta = schema.field(name).metadata
            c = colmod.column(name)
            assert meta[b"unit"].decode() == c.unit, name
            assert meta[b"description"].decode() == c.meaning, name
    assert recorded == list(ALL_COLUMNS)
    section = text[text.index("<!-- columns:single-axis"):text.index("<!-- /columns:single-axis")]
    for name in recorded:
        c = colmod.column(name)
        assert f"| `{name}` | {c.unit} | {c.file} |" in section, name


def test_a_bilateral_recording_s_columns_are_documented(tmp_path):
    from hil.bilateral_session import run_bilateral
    from hil.scenarios import scenario_dir

    loaded = bilateral.load_bilateral(scenario_dir() / "bilateral1-no-delay.yaml",
                                      ["duration_s=0.1"])
    run_bilateral(loaded, tmp_path)
    text = PAGE.read_text(encoding="utf-8")
    section = text[text.index("<!-- columns:bilateral"):]
    for name in _header(tmp_path / "samples.csv"):
        c = colmod.column(name, "bilateral")
        assert f"| `{name}` | {c.unit} |" in section, name


def test_the_headers_quoted_in_the_readme_and_bilateral_md_are_the_recorded_ones():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert f"`{','.join(COLUMNS)}`" in readme
    text = (ROOT / "docs" / "bilateral.md").read_text(encoding="utf-8")
    quoted = text[text.index("    t,x_h,"):].split("\n\n")[0]
    assert "".join(quoted.split()) == ",".join(bilateral.COLUMNS)
