"""softseg.api, the Python face of the tool: its doctests, the script of docs/python.md, the example notebook,
and the promise that library calls write nothing into the working directory."""

from __future__ import annotations

import doctest
import os
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def empty_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SOFTSEG_FMU_DIR", str(tmp_path.parent / f"{tmp_path.name}-cache"))
    yield tmp_path
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "a library call wrote into the working directory"


@pytest.mark.parametrize("module", ["softseg.api", "softseg.design.plotting", "softseg.reports.plot",
                                    "softseg.plant_fmu.build"])
def test_doctests(module, empty_cwd):
    import importlib

    failures, tried = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert tried > 0 and failures == 0


def test_the_script_of_docs_python_md_runs(empty_cwd):
    text = (ROOT / "docs" / "python.md").read_text()
    script = re.search(r"## A script.*?```python\n(.*?)```", text, re.S).group(1)
    assert len(script.strip().splitlines()) <= 16
    exec(compile(script, "docs/python.md", "exec"), {"__name__": "__docs__"})


def test_results_share_one_text_name_and_plot_from_their_data(empty_cwd, fmu2):
    from softseg import api

    run = api.cosimulate("smcndo", "free", fmu=fmu2)
    assert str(run) == run.to_text() and "smcndo" in run.to_text() and "RMSE" in run.to_text()
    fig = run.plot()
    theta = fig.axes[0].lines[1].get_ydata()   # drawn from the trace itself
    assert list(theta) == list(run.trace["theta_deg"])
    df = run.to_pandas()
    assert list(df["t_s"]) == list(run.trace["t_s"])
    built = api.build_fmu(empty_cwd.parent / f"{empty_cwd.name}-x.fmu")
    assert str(built).startswith(str(built.path)) and built.sha256 in built.to_text()


def test_the_library_builds_its_fmu_in_the_user_cache_not_in_cwd(tmp_path, monkeypatch):
    from softseg.plant_fmu import build

    monkeypatch.delenv("SOFTSEG_FMU_DIR", raising=False)
    monkeypatch.chdir(tmp_path)
    assert not build.default_fmu_path().is_relative_to(tmp_path)
    import platformdirs

    assert build.fmu_cache_dir().is_relative_to(Path(platformdirs.user_cache_dir("softseg", appauthor=False)))


def test_the_example_notebook_runs():
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(ROOT / "examples" / "quickstart.ipynb", as_version=4)
    env_path = os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])
    os.environ.setdefault("PYTHONPATH", env_path)
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT)}})
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = env_path   # the kernel imports this tree's softseg
    try:
        client.execute()
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "run.plot() showed no figure"
    assert sys.executable
