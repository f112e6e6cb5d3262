"""softseg.api, the Python face of the tool: its doctests, the script of docs/python.md, the example notebook,
and the promise that library calls write nothing into the working directory."""

from __future__ import annotations

import doctest
import os
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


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


def _failed_design():
    from types import SimpleNamespace

    class Failed:   # a design whose verification failed at one criterion (what design_gains returns then)
        failures = [{"criterion": "np", "plant": "corner 1", "controller": "smcwndos", "scenario": "object",
                     "error": "overshoot"}]
        gains = SimpleNamespace(smcwndos=SimpleNamespace(lambda_s=1.0, k_sf=1.0, eta=1.0, mu=1.0, k_w=1.0))
        grid_edges, verify, elapsed_s, command_noise_psi = [], None, 1.0, (0.1, 0.1, 0.1)
        eta_check = {"eta": 1.0, "eq14_bound_max": 1.0, "covers_bound": True}

        def table(self):
            return "margins"

        def thresholds_line(self):
            return "thresholds"

        def binding(self):
            return ["binding: np at corner 1"]

    return Failed()


def test_design_writes_nothing_after_a_failed_verification_unless_allow_partial(tmp_path, monkeypatch):
    # the command's policy (softseg design --allow-partial), the library's too
    from softseg import api
    from softseg.design.tuning import gains

    written = []
    monkeypatch.setattr(gains, "design_gains", lambda *a, **kw: _failed_design())
    monkeypatch.setattr(gains, "write_controller", lambda path, result, params: written.append(path))
    r = api.design(out_file=tmp_path / "controller.toml")
    assert r.failures and written == []
    r = api.design(out_file=tmp_path / "controller.toml", allow_partial=True)
    assert [Path(p) for p in written] == [tmp_path / "controller.toml"]
    from softseg.workflows.design import design

    lines = []
    out = design(out_file=str(tmp_path / "c2.toml"), no_workspace=True, say=lines.append)
    assert out.exit_code == 1 and out.status == "failed" and out.failures and len(written) == 1
    assert lines[:2] == ["plant: the documented plant (docs/model.md)",
                         "box: the draft's bounds around the plant (docs/model.md)"]


def test_the_commands_are_calls_with_the_same_lines_and_exit_status(tmp_path, fmu2, monkeypatch):
    from softseg import api

    monkeypatch.chdir(tmp_path)
    lines = []
    out = api.cosim(controller="smc", scenario="free", fmu=str(fmu2), out=str(tmp_path / "run"), say=lines.append)
    assert out.exit_code == 0 and out.ok and out.metrics["status"] == "ok"
    assert lines[0] == "plant: the documented plant (docs/model.md)" and lines[1].startswith("gains: the documented")
    assert (tmp_path / "run" / "trace.csv").is_file() and out.paths["trace"] == tmp_path / "run" / "trace.csv"
    from softseg import SoftsegError

    with pytest.raises(SoftsegError, match="--controller"):
        api.cosim(say=None)
