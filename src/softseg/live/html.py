"""The interactive, self-contained HTML version of the report's tracking, Table 2 and robustness pages.

``softseg report --html`` writes it with Bokeh's standalone output (the JavaScript inlined: it opens from disk with
no network and no server), one tab per page, the traces thinned to :data:`MAX_POINTS` points per line.  The tabs,
the Table 2 markup and the thinning: docs/rig.md, "The report's HTML".
"""

from __future__ import annotations

import html
import math
import numbers
from pathlib import Path

from softseg.design.style import MODE_COLOURS, mode_spans
from softseg.live import require_bokeh

__all__ = ["MAX_POINTS", "TABLE2_COLUMNS", "write_report_html"]

MAX_POINTS = 2500
TABLE2_COLUMNS = (("controller", "controller"), ("scenario", "scenario"), ("np", "NP"), ("mpo_deg", "MPO [deg]"),
                  ("rmse_deg", "RMSE [deg]"), ("contact_onset_s", "contact [s]"),
                  ("contact_detected_s", "detected [s]"), ("detection_delay_s", "delay [s]"),
                  ("max_pressure_psi", "max p [psi]"), ("saturation_fraction", "saturated"),
                  ("chatter_deg", "chatter [deg]"), ("recovered_s", "recovered [s]"), ("status", "status"))


def _thin(a, n: int):
    step = max(1, math.ceil(len(a) / n))
    return list(a[::step])


def _finite_or_none(v):
    """A finite number as a Python float (numpy scalars too), else None."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _mode_strips(t, mode) -> dict:
    spans = mode_spans(t, mode)
    return {"x0": [float(a) for a, _, _ in spans], "x1": [float(b) for _, b, _ in spans],
            "mode": [m for _, _, m in spans], "color": [MODE_COLOURS[m] for _, _, m in spans]}


def _tracking(scenario: str, runs: list, labels: dict, colours: dict, p_max_psi: float, thresholds):
    from bokeh.layouts import column
    from bokeh.models import ColumnDataSource, HoverTool, Range1d, Span
    from bokeh.plotting import figure

    kw = {"width": 1000, "height": 280, "tools": "pan,wheel_zoom,box_zoom,reset,save"}
    f_th = figure(title=f"tracking, '{scenario}' scenario: θ [deg] (SMCWNDOS modes shaded)", **kw)
    f_p = figure(title="chamber pressures p1 (solid), p2 (dashed), p3 (dotted) [psi]; p_max (red)",
                 x_range=f_th.x_range, y_range=Range1d(0, 1.08 * p_max_psi), **kw)
    f_d = figure(title="Δ̂ [N·m]; SMCWNDOS's contact evidence D (black) against Δ_th1 (dashed), Δ_th2 (dotted)",
                 x_range=f_th.x_range, **kw)
    first = True
    for label, res in runs:
        tr = res.trace
        t = _thin(tr["t_s"], MAX_POINTS)
        colour, name = colours.get(label, "#333333"), labels.get(label, label)
        if label == "smcwndos":
            f_th.vstrip(x0="x0", x1="x1", fill_color="color", fill_alpha=0.35, line_alpha=0.0,
                        source=ColumnDataSource(_mode_strips(tr["t_s"], tr["mode"])), legend_field="mode")
        src = ColumnDataSource({"t": t, "theta": _thin(tr["theta_deg"], MAX_POINTS),
                                "ref": _thin(tr["theta_ref_deg"], MAX_POINTS),
                                "dh": _thin(tr["delta_hat"], MAX_POINTS),
                                "ev": _thin(tr["evidence_nm"], MAX_POINTS),
                                **{f"p{k}": _thin(tr[f"p_{k}_psi"], MAX_POINTS) for k in (1, 2, 3)}},
                               name=f"trace_{scenario}_{label}")
        if first:
            f_th.line("t", "ref", source=src, color="black", line_dash="dashed", legend_label="reference")
            first = False
        f_th.line("t", "theta", source=src, color=colour, line_width=1.5, legend_label=name)
        for k, dash in zip((1, 2, 3), ("solid", "dashed", "dotted")):
            f_p.line("t", f"p{k}", source=src, color=colour, line_dash=dash, legend_label=name)
        f_d.line("t", "dh", source=src, color=colour, legend_label=name)
        if label == "smcwndos":
            f_d.line("t", "ev", source=src, color="black", line_width=1.5, legend_label="SMCWNDOS: evidence D")
    f_p.add_layout(Span(location=p_max_psi, dimension="width", line_color="red", line_width=2))
    for v, dash in zip(thresholds, ("dashed", "dotted")):
        f_d.add_layout(Span(location=v, dimension="width", line_color="black", line_dash=dash))
    for f in (f_th, f_p, f_d):
        f.add_tools(HoverTool(tooltips=[("t", "@t{0.00} s"), ("value", "$y{0.000}")]))
        f.legend.click_policy = "hide"
        f.legend.location = "top_left"
    f_d.xaxis.axis_label = "t [s]"
    return column(f_th, f_p, f_d)


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, numbers.Real) and not isinstance(v, bool | int):
        return f"{float(v):.4g}" if math.isfinite(v) else str(float(v))
    return str(v)


def table2_html(rows: list[dict], labels: dict) -> str:
    """Table 2 as an HTML table; each numeric cell carries its full-precision value in ``data-value``."""
    head = "".join(f"<th style='padding:2px 8px'>{html.escape(h)}</th>" for _, h in TABLE2_COLUMNS)
    body = []
    for r in rows:
        cells = []
        for key, _ in TABLE2_COLUMNS:
            v = r.get(key)
            shown = labels.get(v, v) if key == "controller" else v
            num = _finite_or_none(v)
            attr = f" data-value='{num!r}'" if num is not None else ""
            cells.append(f"<td data-key='{key}'{attr} style='padding:2px 8px'>{html.escape(_fmt(shown))}</td>")
        body.append(f"<tr data-controller='{html.escape(str(r['controller']))}' "
                    f"data-scenario='{html.escape(str(r['scenario']))}'>{''.join(cells)}</tr>")
    return (f"<h3>Table 2 (the same rows as metrics.json)</h3><table id='table2' border='1' "
            f"style='border-collapse:collapse'><tr>{head}</tr>{''.join(body)}</table>")


def _table2(rows: list[dict], labels: dict):
    from bokeh.layouts import column
    from bokeh.models import ColumnDataSource, DataTable, Div, NumberFormatter, TableColumn

    data = {key: [_finite_or_none(r.get(key)) if key not in ("controller", "scenario", "status")
                  else str(labels.get(r.get(key), r.get(key)) if key == "controller" else r.get(key))
                  for r in rows] for key, _ in TABLE2_COLUMNS}
    table = DataTable(source=ColumnDataSource(data, name="table2"), width=1200, height=40 + 28 * len(rows),
                      columns=[TableColumn(field=k, title=h, **({} if k in ("controller", "scenario", "status") else
                                           {"formatter": NumberFormatter(format="0.0000", nan_format="–",
                                                                         null_format="–")}))
                               for k, h in TABLE2_COLUMNS], index_position=None)
    return column(Div(text=table2_html(rows, labels), width=1200), Div(text="<h4>sortable</h4>"), table)


def _robustness(samples: list[dict]):
    from bokeh.layouts import gridplot
    from bokeh.models import ColumnDataSource, HoverTool
    from bokeh.plotting import figure

    ok = [s for s in samples if s.get("status") == "ok"]
    src = ColumnDataSource({key: [s.get(key) for s in ok] for key in ("index", "k", "d", "alpha", "np", "mpo_deg",
                                                                      "rmse_deg")}, name="robustness")
    figs = []
    for x in ("k", "d", "alpha"):
        for y, title in (("np", "NP"), ("mpo_deg", "MPO [deg]")):
            f = figure(width=380, height=280, title=f"{title} against {x}", x_axis_label=x, y_axis_label=title,
                       tools="pan,wheel_zoom,box_zoom,reset,save")
            f.scatter(x, y, source=src, size=7, alpha=0.7)
            f.add_tools(HoverTool(tooltips=[("sample", "@index"), ("k", "@k{0.000}"), ("d", "@d{0.000}"),
                                            ("alpha", "@alpha{0.0000}"), ("NP", "@np{0.000}"),
                                            ("MPO", "@mpo_deg{0.000} deg")]))
            figs.append(f)
    return gridplot(figs, ncols=3)


def write_report_html(path, *, runs: dict, table2: list[dict], samples: list[dict], p_max_psi: float,
                      thresholds: tuple[float, float], labels: dict | None = None, colours: dict | None = None,
                      title: str = "softseg design report") -> Path:
    """Write the self-contained interactive HTML (JavaScript inlined) to ``path``; returns it.

    ``runs``: {scenario: [(label, CosimResult)]}; ``table2``/``samples``: the report's rows;
    ``thresholds``: (Δ_th1, Δ_th2) [N.m].
    """
    require_bokeh("softseg report --html")
    from bokeh.embed import file_html
    from bokeh.models import TabPanel, Tabs
    from bokeh.resources import INLINE

    labels, colours = labels or {}, colours or {}
    tabs = [TabPanel(child=_tracking(name, rs, labels, colours, p_max_psi, thresholds), title=f"tracking: {name}")
            for name, rs in runs.items()]
    tabs.append(TabPanel(child=_table2(table2, labels), title="Table 2"))
    tabs.append(TabPanel(child=_robustness(samples), title="robustness"))
    text = file_html(Tabs(tabs=tabs), INLINE, title)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path
