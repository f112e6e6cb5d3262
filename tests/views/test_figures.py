"""User text in figures is printed as written: no mathtext anywhere softseg draws.

A ``$...$`` pair in a path, a file name or a scenario name went to matplotlib's mathtext: ``softseg plot`` and the
report's title page raised a ValueError at ``savefig`` (the report after its whole 43 s pipeline).  The
reference is matplotlib itself: the same text in a plain Figure, mathtext on, raises; in softseg's figures it is
drawn, and every Text they hold has mathtext off and shows the string unchanged.
"""

from __future__ import annotations

import ast
import io
from pathlib import Path

import numpy as np
import pytest

from softseg import cli

ROOT = Path(__file__).resolve().parents[2]
#: Not valid mathtext (an unclosed group), valid mathtext, a dollar alone.
HOSTILE = ("run $x^{y$", "k$x^y$/params.toml", "$\\notacommand$", "cost $5")


def _texts(fig):
    import matplotlib.text

    return [t for t in fig.findobj(matplotlib.text.Text) if t.get_text()]


def _drawn_as_written(fig, text: str) -> None:
    fig.savefig(io.BytesIO(), format="png", dpi=30)            # the draw that raised
    shown = _texts(fig)
    assert any(text in t.get_text() for t in shown), [t.get_text() for t in shown]
    assert all(t.get_parse_math() is False for t in shown if "$" in t.get_text())


def test_the_reference_matplotlib_parses_mathtext_where_it_is_on():
    """What the test guards against: the first hostile name breaks a default matplotlib figure."""
    from matplotlib.figure import Figure

    fig = Figure()
    fig.text(0.1, 0.5, HOSTILE[0])
    with pytest.raises(ValueError):
        fig.savefig(io.BytesIO(), format="png")


@pytest.mark.parametrize("text", HOSTILE)
def test_every_figure_function_draws_user_text_as_written(text):
    from softseg.design.plotting import plot_margins, plot_metrics, plot_sweep, plot_trace
    from softseg.reports import figures

    t = np.linspace(0.0, 1.0, 11)
    trace = {"t_s": t, "theta_ref_deg": 5 * t, "theta_deg": 5 * t, "p_1_psi": t, "p_2_psi": t, "p_3_psi": t,
             "delta_hat": 0 * t, "mode": np.array(["normal"] * 11)}
    _drawn_as_written(plot_trace(trace, title=text), text)
    _drawn_as_written(plot_metrics({"rmse_deg": 0.1}, title=text), text)
    _drawn_as_written(plot_sweep([{"status": "ok", "metrics": {"np": 0.5, "mpo_deg": 0.1}}], title=text), text)
    _drawn_as_written(plot_margins([{"plant": text, "theta0_deg": 5.0, "phase_margin_deg": 50.0}]), text)
    _drawn_as_written(figures.title_page([("params", text), (text, "value")], "softseg design report", text), text)


def test_softseg_plot_of_a_run_with_a_mathtext_name_and_path_writes_its_png(tmp_path, capsys, monkeypatch, fmu2):
    """The probe end to end: a scenario named "run $x^{y$", its run in a folder named with a $...$ pair."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mt.toml").write_text('name = "run $x^{y$"\nduration_s = 1.0\n')
    run = tmp_path / "k$x^{y$"
    assert cli.main(["cosim", "--controller", "smc", "--scenario", "mt.toml", "--fmu", str(fmu2), "--out", str(run),
                     "--no-workspace"]) == 0
    for name in ("trace.csv", "metrics.json"):
        assert cli.main(["plot", str(run / name)]) == 0, capsys.readouterr().err
        png = (run / name).with_suffix(".png")
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Traceback" not in capsys.readouterr().err


def _makes_a_figure(fn: ast.FunctionDef) -> bool:
    for node in ast.walk(fn):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            inner = f.func.id if isinstance(f, ast.Call) and isinstance(f.func, ast.Name) else ""
            if name == "Figure" or inner == "_pyplot":
                return True
    return False


def test_every_function_that_makes_a_figure_has_mathtext_off():
    """The one safe way, by construction: a new figure function without @no_mathtext fails here.

    Exempt: helpers that return an empty page to a decorated caller (figures._page), and report.plot, which
    shows a PNG the report wrote (no text of its own).
    """
    exempt = {("reports/figures.py", "_page"), ("reports/report.py", "plot"), ("design/plotting.py", "_pyplot")}
    found = []
    for path in sorted((ROOT / "src" / "softseg").rglob("*.py")):
        rel = str(path.relative_to(ROOT / "src" / "softseg"))
        if not rel.startswith(("design/", "reports/")):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and _makes_a_figure(node):
                decorated = any(isinstance(d, ast.Name) and d.id == "no_mathtext" for d in node.decorator_list)
                found.append((rel, node.name))
                assert decorated or (rel, node.name) in exempt, (rel, node.name)
    assert ("design/plotting.py", "plot_trace") in found and ("reports/figures.py", "title_page") in found
