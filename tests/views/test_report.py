"""softseg report: the pipeline into a 9-page PDF with PNGs, CSVs and metrics.json."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time

import pytest

from softseg import __version__
from softseg.cli import main
from softseg.reports.report import build_report

N_PAGES = 9
TABLE2_PAGE = 7


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not on PATH (install poppler-utils)")
    return path


def _count_pages(pdf_bytes: bytes) -> int:
    """Page objects, without a PDF library: '/Type /Page' not followed by 's' (the /Pages tree)."""
    return len(re.findall(rb"/Type\s*/Page(?![a-zA-Z])", pdf_bytes))


@pytest.fixture(scope="module")
def report(tmp_path_factory, fmu2):
    out = tmp_path_factory.mktemp("report") / "report.pdf"
    t0 = time.perf_counter()
    lines = []
    import importlib.util

    html = importlib.util.find_spec("bokeh") is not None     # the interactive version too
    r = build_report(out, quick=True, fmu=fmu2, progress=lines.append, html=html)
    return r, time.perf_counter() - t0, lines


@pytest.mark.slow
def test_quick_report_pages_and_files(report):
    r, elapsed, lines = report
    print(f"quick report: {elapsed:.1f} s (the time target is in benchmarks/report.py)")
    assert r.pdf.is_file()
    assert r.n_pages == N_PAGES
    # over the identified box the designed gains pass (what lets `softseg report` exit 0)
    assert r.verified and "every criterion met" in r.verification, r.verification
    assert _count_pages(r.pdf.read_bytes()) == N_PAGES
    assert len(r.pngs) == N_PAGES and all(p.is_file() and p.stat().st_size > 10_000 for p in r.pngs)
    assert all(p.parent == r.pdf.parent for p in r.pngs + r.csvs)
    assert len(r.csvs) >= 5
    for p in r.csvs:
        text = p.read_text().splitlines()
        assert len(text) >= 2, p  # header and at least one row
    assert r.metrics_json.is_file() and r.params_toml.is_file() and r.controller_toml.is_file()
    assert any("wrote 9 pages" in line for line in lines)
    table2 = (r.pdf.parent / "report_table2.csv").read_text().splitlines()
    assert len(table2) == 1 + 8  # four controllers on two scenarios


@pytest.mark.slow
def test_the_report_verifies_what_design_verifies(report):
    """The report's design is softseg design's: the same spec (its samples from the box), the lab fabric and the
    operating envelope; its title page says the verdict."""
    from softseg.design.pipeline import REPORT_SPEC
    from softseg.design.tuning.gains import Spec

    r, _, _ = report
    assert REPORT_SPEC == Spec()
    m = json.loads(r.metrics_json.read_text())
    plants = {row["plant"] for row in m["verification"]}
    assert {"nominal", "lab-fabric"} <= plants
    assert len({p for p in plants if p.startswith("random:")}) == Spec().n_samples
    assert "the envelope's 200 runs" in r.verification
    pdftotext = shutil.which("pdftotext")
    if pdftotext:
        title = subprocess.run([pdftotext, "-layout", "-f", "1", "-l", "1", str(r.pdf), "-"], capture_output=True,
                               text=True, check=True).stdout
        assert "VERIFIED: every criterion met" in title and "NOT VERIFIED" not in title
        assert "SMCWNDOS thresholds" in title and "x speed" in title


@pytest.mark.slow
def test_metadata_and_pdfinfo(report):
    r, _, _ = report
    m = json.loads(r.metrics_json.read_text())
    pdfinfo = _need("pdfinfo")
    info = subprocess.run([pdfinfo, str(r.pdf)], capture_output=True, text=True, check=True).stdout
    assert re.search(rf"^Pages:\s+{N_PAGES}$", info, re.M)
    assert f"softseg {__version__}" in info
    keywords = next(line for line in info.splitlines() if line.startswith("Keywords:"))
    assert m["fmu_sha256"] in keywords


@pytest.mark.slow
def test_table2_page_has_the_metrics_json_values(report):
    r, _, _ = report
    pdftotext = _need("pdftotext")
    text = subprocess.run([pdftotext, "-layout", "-f", str(TABLE2_PAGE), "-l", str(TABLE2_PAGE), str(r.pdf), "-"],
                          capture_output=True, text=True, check=True).stdout
    assert "Table 2" in text
    rows = json.loads(r.metrics_json.read_text())["table2"]
    assert len(rows) == 8
    for row in rows:
        for key in ("np", "mpo_deg", "rmse_deg"):
            if row[key] is not None:
                assert format(row[key], ".3f") in text, (row["controller"], row["scenario"], key)
    assert any(row["np"] is not None for row in rows)


@pytest.mark.slow
def test_every_page_renders(report, tmp_path):
    r, _, _ = report
    pdftoppm = _need("pdftoppm")
    subprocess.run([pdftoppm, "-png", "-r", "20", str(r.pdf), str(tmp_path / "pg")], check=True,
                   capture_output=True)
    pngs = sorted(tmp_path.glob("pg*.png"))
    assert len(pngs) == N_PAGES
    assert all(p.stat().st_size > 0 for p in pngs)


@pytest.mark.slow
def test_same_seed_same_metrics(report, tmp_path, fmu2):
    r, _, _ = report
    again = build_report(tmp_path / "again.pdf", quick=True, fmu=fmu2, progress=None)
    assert again.metrics_json.read_bytes() == r.metrics_json.read_bytes()


# --------------------------------------------------------------------------- bad inputs: fast, one line, nothing
@pytest.fixture
def no_work(monkeypatch):
    """Any attempt to build the FMU (the first step of the work) fails the test."""
    import softseg.plant_fmu.build as build

    def boom(*a, **k):
        raise AssertionError("the report started working on bad input")

    monkeypatch.setattr(build, "build_fmu", boom)


@pytest.mark.parametrize("case", ["missing-params", "bad-params", "missing-data", "data-is-file", "empty-data",
                                  "not-pdf"])
def test_bad_inputs_fail_fast(case, tmp_path, capsys, no_work):
    out = tmp_path / "out" / "report.pdf"
    argv = ["report", "--quick", "--out-file", str(out)]
    if case == "missing-params":
        argv += ["--params", str(tmp_path / "nope.toml")]
    elif case == "bad-params":
        (tmp_path / "bad.toml").write_text("k = 'soft'\n")
        argv += ["--params", str(tmp_path / "bad.toml")]
    elif case == "missing-data":
        argv += ["--data", str(tmp_path / "no-such-dir")]
    elif case == "data-is-file":
        (tmp_path / "file.csv").write_text("t_s\n")
        argv += ["--data", str(tmp_path / "file.csv")]
    elif case == "empty-data":
        (tmp_path / "empty").mkdir()
        argv += ["--data", str(tmp_path / "empty")]
    elif case == "not-pdf":
        argv[argv.index("--out-file") + 1] = str(tmp_path / "out" / "report.png")
    assert main(argv) == 2              # refused before any work (no output folder below)
    err = capsys.readouterr().err
    assert err.startswith("softseg: error: ") and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_html_report_in_the_browser(report):
    """report.html opens from disk in headless Chromium with no console error and shows metrics.json's Table 2."""
    from tests.support.browser import SHOW_TAB, TABLE2_PROBE, Chromium, find_chromium

    r, _, _ = report
    if r.html is None:
        pytest.skip("no Bokeh: report --html needs it (the test extra has it)")
    if find_chromium() is None:
        pytest.skip("no chromium on PATH: apt-get install chromium (.ci/run installs it)")
    text = r.html.read_text()
    assert "<script" in text and "cdn.bokeh.org" not in text          # self-contained: Bokeh's JS inlined
    rows = json.loads(r.metrics_json.read_text())["table2"]
    with Chromium() as browser:
        browser.navigate(r.html.as_uri())
        assert browser.wait_for("typeof Bokeh !== 'undefined' && Bokeh.documents.length > 0", timeout_s=20)
        browser.evaluate(SHOW_TAB.format("Table 2"))     # the DOM of an inactive tab is not rendered
        shown = browser.wait_for(TABLE2_PROBE, timeout_s=15)
        assert browser.evaluate("Bokeh.documents[0].get_model_by_name('trace_object_smcwndos').data.t.length") > 100
        assert browser.console_errors() == []
    assert shown is not None and len(shown) == len(rows) == 8
    for row, page in zip(rows, shown):
        assert (page["c"], page["s"]) == (row["controller"], row["scenario"])
        for key in ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "contact_onset_s"):
            value, text_shown = page["cells"][key]
            if row[key] is None:
                assert value is None and text_shown == "–"
            else:
                assert value == pytest.approx(row[key], rel=1e-11), (row["controller"], row["scenario"], key)
                assert text_shown == format(row[key], ".4g")
