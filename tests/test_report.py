"""hil report: one self-contained HTML file (Bokeh, inline resources) of a run (single-axis,
bilateral) or a sweep (heatmaps whose cells link to their points' reports); opened in a real
headless browser (Debian's chromium driven by playwright): no console errors, the plots drawn,
a screenshot kept as a test artefact."""
from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

from hil.cli.main import main

pytest.importorskip("bokeh")

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent.parent / "build" / "test-artifacts"
BROWSER_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu",
                "--disable-background-networking", "--disable-dev-shm-usage",
                "--disable-extensions", "--no-first-run"]


def record(tmp_path, scenario, name, *extra):
    out = tmp_path / name
    assert main(["run", scenario, "--out", str(out), "--quiet", "--no-plots",
                 "--set", "duration_s=2", *extra]) in (0, 3)
    return out


def sweep(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(textwrap.dedent("""\
        name: tinyreport
        base: thesis4-cdob
        set: {duration_s: 0.5}
        grid:
          controller.kind: [cdob, none]
          delay:
            c0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
            c0.2: {link.round_trip: {kind: constant, delay_s: 0.2}}
        plots:
          - {metric: tracking_rms_shifted_m, x: delay, y: controller.kind}
        """))
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "0", "--quiet",
                 "--record", "--no-plots"]) == 0
    return out


def self_contained(html: str) -> None:
    assert "Bokeh" in html
    assert not re.search(r"<script[^>]+src=", html)  # BokehJS inline, nothing fetched
    assert not re.search(r"<link[^>]+href=\"http", html)


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    single = record(tmp, "thesis9b-contact-sine", "single")
    bil = record(tmp, "bilateral8-force-self-correcting", "bilateral", "--set",
                 "recording.format=mcap")
    sw = sweep(tmp)
    for d in (single, bil, sw):
        assert main(["report", str(d)]) == 0
    return {"single": single / "report.html", "bilateral": bil / "report.html",
            "sweep": sw / "report.html"}


def test_reports_written_self_contained(reports):
    for path in reports.values():
        self_contained(path.read_text(encoding="utf-8"))
    single = reports["single"].read_text(encoding="utf-8")
    for heading in ("Position", "Round-trip delay", "Reaction force", "tracking_rms_m",
                    "thesis9b-contact-sine"):
        assert heading in single
    sw = reports["sweep"].read_text(encoding="utf-8")
    links = sorted(set(re.findall(r"points/([0-9a-f]{16})/report\.html", sw)))
    assert len(links) == 4  # one per cell (one point per cell here)
    for pid in links:
        point = reports["sweep"].parent / "points" / pid / "report.html"
        self_contained(point.read_text(encoding="utf-8"))


def test_report_bad_input(tmp_path, capsys):
    assert main(["report", str(tmp_path / "none")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "not a directory" in err and "not a recording directory" in err
    assert "Traceback" not in err


def _browser():
    if not CHROMIUM.is_file():
        pytest.skip(f"no {CHROMIUM} (Debian's chromium; .ci/run installs it where it can)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed")
    return sync_playwright


CANVAS_INK = """els => els.map(c => {
    const ctx = c.getContext('2d');
    if (!ctx || !c.width || !c.height) return 0;
    const d = ctx.getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4)
        if (d[i + 3] && (d[i] < 250 || d[i + 1] < 250 || d[i + 2] < 250)) n++;
    return c.width >= 200 ? n : -1; })"""


def _open(browser, path):
    """A page showing ``path``; the console errors and the non-local requests it makes."""
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    remote: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: remote.append(r.url)
            if not r.url.startswith(("file:", "data:", "blob:")) else None)
    page.goto(path.as_uri())
    return page, errors, remote


@pytest.mark.slow
def test_reports_in_a_headless_browser(reports):
    sync_playwright = _browser()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        try:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS,
                                         headless=True)
        except Exception as exc:  # noqa: BLE001 (a browser that cannot start: said, skipped)
            pytest.skip(f"chromium does not start here: {str(exc).splitlines()[0]}")
        try:
            for name, path in reports.items():
                page, errors, remote = _open(browser, path)
                page.wait_for_function("() => window.Bokeh && Bokeh.documents.length > 0",
                                       timeout=120_000)
                page.locator("canvas").first.wait_for(timeout=120_000)
                page.wait_for_timeout(1500)
                ink = [n for n in page.locator("canvas").evaluate_all(CANVAS_INK) if n >= 0]
                shot = ARTIFACTS / f"report-{name}.png"
                page.screenshot(path=str(shot), full_page=True)
                assert errors == [], (name, errors)
                assert remote == [], (name, remote)
                want = 1 if name == "sweep" else 3
                assert sum(n > 0 for n in ink) >= want, (name, ink)
                assert shot.stat().st_size > 10_000
                page.close()
        finally:
            browser.close()
