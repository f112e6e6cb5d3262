"""``softseg sweep --dashboard``: Dask's dashboard on 127.0.0.1 while the sweep runs, its URL given."""

from __future__ import annotations

import urllib.request

import pytest

from softseg.cli import main
from softseg.design.sweep import run_sweep

pytest.importorskip("bokeh", reason="Dask's dashboard needs Bokeh (pip install 'softseg[live]'; the test extra has it)")


def test_the_dashboard_answers_while_the_sweep_runs(tmp_path, fmu2):
    seen = {}

    def on_dashboard(url: str) -> None:
        seen["url"] = url
        # called once the cluster is up, before the runs: the page must answer now
        with urllib.request.urlopen(url, timeout=20) as r:
            seen["status"] = r.status
            seen["body"] = r.read(4000).decode(errors="replace")

    r = run_sweep("smcwndos", "free", tmp_path / "s.jsonl", samples=1, workers=1, fmu=fmu2, progress=False,
                  dashboard=on_dashboard)
    assert r.n_run == 1
    assert seen["url"].startswith("http://127.0.0.1:") and seen["status"] == 200
    assert "Dask" in seen["body"] or "dask" in seen["body"]


def test_the_dashboard_needs_dask(tmp_path, capsys, fmu2):
    rc = main(["sweep", "--controller", "smcwndos", "--scenario", "free", "--samples", "1", "--workers", "0",
               "--dashboard", "--out-file", str(tmp_path / "s.jsonl"), "--fmu", str(fmu2)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--dashboard is Dask's" in err[0]
    assert not (tmp_path / "s.jsonl").exists()
