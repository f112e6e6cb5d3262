"""The one style module (softseg.design.style): stdlib only at import, one shading of the modes for matplotlib and
Bokeh, and the palette's duplicates gone from the figure modules."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

from softseg.design import style

SRC = Path(__file__).resolve().parents[2] / "src" / "softseg"


def test_the_style_imports_the_standard_library_only():
    tree = ast.parse(Path(style.__file__).read_text())
    tops = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    tops |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert all(t in sys.stdlib_module_names or t == "__future__" for t in tops), tops


def test_mode_spans_by_hand():
    t = [0, 1, 2, 3, 4, 5, 6]
    mode = ["normal", "compliant", "compliant", "recovery", None, "compliant", "compliant"]
    assert style.mode_spans(t, mode) == [(1, 3, "compliant"), (3, 4, "recovery"), (5, 6, "compliant")]
    assert style.mode_spans([], []) == [] and style.mode_spans([0], ["recovery"]) == [(0, 0, "recovery")]


def test_shade_modes_draws_the_spans_in_the_mode_colours():
    class Ax:
        def __init__(self):
            self.spans = []

        def axvspan(self, x0, x1, **kw):
            self.spans.append((x0, x1, kw["color"]))

    ax = Ax()
    style.shade_modes(ax, [0.0, 0.5, 1.0], ["normal", "recovery", "normal"])
    assert ax.spans == [(0.5, 1.0, style.MODE_COLOURS["recovery"])]
    style.shade_modes(ax, [0.0], ["recovery"])    # one row: nothing to shade
    assert len(ax.spans) == 1


def test_no_figure_module_defines_its_own_palette():
    for path in [SRC / "design" / "plotting.py", SRC / "reports" / "figures.py", *sorted((SRC / "live").glob("*.py"))]:
        text = path.read_text()
        for name in ("MODE_COLOURS =", "MODE_COLORS =", "_MODE_FILL", "def _shade_modes", '"compliant": "#'):
            assert name not in text, (path.name, name)
