"""Figures of one run, one metrics file or one sweep, drawn from what was recorded (never recomputed).

The same quantities, colours and mode shading as the report's tracking and robustness pages
(:mod:`softseg.reports.figures`); ``softseg plot FILE`` (:func:`softseg.reports.plot.plot_file`) and the
result objects' ``.plot()`` use these. matplotlib is imported when a figure is drawn; the figures are not
registered with pyplot (no window, no global state; a notebook shows the returned Figure).

Examples
--------
>>> import numpy as np
>>> t = np.linspace(0.0, 1.0, 11)
>>> trace = {"t_s": t, "theta_ref_deg": 5 * t, "theta_deg": 5 * t - 0.1, "p_1_psi": 1 + t, "p_2_psi": 1 + t,
...          "p_3_psi": 1 + 0 * t, "delta_hat": 0 * t, "mode": np.array(["tracking"] * 11)}
>>> fig = plot_trace(trace, title="demo")
>>> [ax.get_ylabel() for ax in fig.axes]
['theta [deg]', 'chamber pressure [psi]', 'Delta_hat [N.m]']
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softseg.design.style import (
    DELTA_HAT_LABEL,
    PRESSURE_COLOURS,
    PRESSURE_LABEL,
    PRESSURE_STYLES,
    THETA_LABEL,
    TIME_LABEL,
    shade_modes,
)
from softseg.errors import SoftsegError
from softseg.files import csv_rows, read_text
from softseg.realtime.columns import DRAWN_COLUMNS

__all__ = ["plot_trace", "plot_metrics", "plot_sweep", "plot_margins", "read_trace_csv", "check_metrics", "sweep_rows",
           "to_frame", "no_mathtext", "plain_figures"]

_METRICS = (("np", "NP [-]"), ("mpo_deg", "MPO [deg]"), ("rmse_deg", "RMSE [deg]"),
            ("detection_delay_s", "detect delay [s]"), ("saturation_fraction", "saturation [-]"))


@contextlib.contextmanager
def plain_figures():
    """Text made in this block is drawn as written: matplotlib's mathtext off (``text.parse_math``).

    The one way user text reaches a figure: a path, a file or scenario name with a ``$...$`` pair in it
    (``run $x^y$``, ``k$x^{y$/params.toml``) is printed, not parsed (a bad pair made savefig raise a
    ValueError after the whole report was computed).  softseg draws no mathtext of its own.  Each Text
    keeps the setting it was made with, so a figure made here can be drawn and saved anywhere later.
    """
    import matplotlib

    with matplotlib.rc_context({"text.parse_math": False}):
        yield


def no_mathtext(draw: Callable) -> Callable:
    """Decorator: ``draw`` (a function that makes a figure) runs inside :func:`plain_figures`."""
    @functools.wraps(draw)
    def wrapper(*args, **kwargs):
        with plain_figures():
            return draw(*args, **kwargs)

    return wrapper


def _pyplot():
    """matplotlib's Figure class: figures not registered with pyplot (no window, no global state)."""
    from matplotlib.figure import Figure

    return Figure


#: Columns a trace's figure draws: each must be numeric (empty cells read as NaN).
_DRAWN = DRAWN_COLUMNS


def read_trace_csv(path) -> dict[str, np.ndarray]:
    """A ``trace.csv`` (cosim, rig virtual) as column -> array (``mode`` as text, the rest as floats).

    Raises
    ------
    SoftsegError
        The file is missing, empty, not a regular file or larger than 64 MiB, has a line the csv module
        cannot read, lacks ``t_s`` / ``theta_deg``, or a column the figure draws holds text (one line naming
        the file, and the line and column).
    """
    path = Path(path)
    rows = [cells for _, cells in csv_rows(path, read_text(path, "trace file"))]
    if len(rows) < 2 or "t_s" not in rows[0] or "theta_deg" not in rows[0]:
        raise SoftsegError(f"{path}: not a softseg trace.csv (needs a header with t_s and theta_deg, and rows)")
    head = rows[0]
    out = {}
    for j, name in enumerate(head):
        col = [r[j] if j < len(r) else "" for r in rows[1:]]
        if name == "mode":
            out[name] = np.array(col, dtype=str)
            continue
        try:
            out[name] = np.array([float(x) if x != "" else math.nan for x in col])
        except ValueError:
            if name in _DRAWN:
                line, cell = next((i + 2, x) for i, x in enumerate(col) if not _is_float(x))
                raise SoftsegError(f"{path}:{line}: {name} = {cell[:40]!r} is not a number") from None
            out[name] = np.array(col, dtype=str)
    return out


def _is_float(text: str) -> bool:
    try:
        float(text or "nan")
    except ValueError:
        return False
    return True


def check_metrics(metrics: Any, where: str) -> Mapping[str, Any]:
    """``metrics`` (a metrics.json) as the figures read it: a table whose drawn quantities are numbers or null.

    Returns
    -------
    dict
        ``metrics`` with a non-finite drawn value as None ('-').

    Raises
    ------
    SoftsegError
        ``<where>: <key> = <value> is not a number`` (``{"rmse_deg": "x"}`` was a ValueError traceback).
    """
    if not isinstance(metrics, Mapping) or "rmse_deg" not in metrics:
        raise SoftsegError(f"{where}: not a softseg metrics.json (no rmse_deg)")
    out = dict(metrics)
    for key in (*(k for k, _ in _METRICS if k != "detection_delay_s"), "contact_onset_s", "contact_detected_s"):
        v = metrics.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise SoftsegError(f"{where}: {key} = {str(v)[:40]!r} is not a number")
        if v is not None and not math.isfinite(v):
            out[key] = None      # NaN, as json writes a missing value: no value
    return out


@no_mathtext
def plot_trace(trace: Mapping[str, Any], *, title: str | None = None, obstacle_deg: float | None = None,
               remove_at_s: float | None = None, p_max_psi: float | None = None, fig=None):
    """theta and its reference, the three chamber pressures and the observer's Delta_hat over time.

    Parameters
    ----------
    trace : mapping
        Columns of a trace (``t_s``, ``theta_ref_deg``, ``theta_deg``, ``p_k_psi``; ``delta_hat`` and
        ``mode`` when present).
    title : str, optional
    obstacle_deg, remove_at_s : float, optional
        The plate's angle and removal time (dotted lines).
    p_max_psi : float, optional
        The pressure limit (a solid line).
    fig : matplotlib.figure.Figure, optional
        Drawn into (default: a new Figure, not registered with pyplot).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if fig is None:
        fig = _pyplot()(figsize=(8.0, 7.0), layout="constrained")
    t = np.asarray(trace["t_s"], dtype=float)
    a0, a1, a2 = fig.subplots(3, 1, sharex=True)
    if "mode" in trace:
        shade_modes(a0, t, trace["mode"])
    a0.plot(t, trace["theta_ref_deg"], color="k", lw=0.8, ls="--", label="reference")
    a0.plot(t, trace["theta_deg"], color="C0", lw=1.0, label="theta")
    if obstacle_deg is not None:
        a0.axhline(obstacle_deg, color="0.4", lw=0.6, ls=":", label="plate")
    if remove_at_s is not None:
        a0.axvline(remove_at_s, color="0.4", lw=0.6, ls=":")
    for k, colour, ls in zip((1, 2, 3), PRESSURE_COLOURS, PRESSURE_STYLES):
        if f"p_{k}_psi" in trace:
            a1.plot(t, trace[f"p_{k}_psi"], color=colour, lw=0.9, ls=ls, label=f"p{k}")
    if p_max_psi is not None:
        a1.axhline(p_max_psi, color="k", lw=0.8, label="limit")
    if "delta_hat" in trace:
        a2.plot(t, trace["delta_hat"], color="C0", lw=0.9, label="Delta_hat")
    a0.set_ylabel(THETA_LABEL)
    a1.set_ylabel(PRESSURE_LABEL)
    a2.set_ylabel(DELTA_HAT_LABEL)
    a2.set_xlabel(TIME_LABEL)
    for a in (a0, a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def _delay(m: Mapping[str, Any]):
    onset, det = m.get("contact_onset_s"), m.get("contact_detected_s")
    return None if onset is None or det is None else det - onset


@no_mathtext
def plot_metrics(metrics: Mapping[str, Any], *, title: str | None = None, fig=None):
    """The Table 2 quantities of one run as bars ('-' when a value is None, as in the cosim table).

    Returns
    -------
    matplotlib.figure.Figure
    """
    metrics = check_metrics(metrics, "metrics")
    if fig is None:
        fig = _pyplot()(figsize=(8.0, 3.5), layout="constrained")
    ax = fig.subplots()
    vals = {**metrics, "detection_delay_s": _delay(metrics)}
    labels = [label for _, label in _METRICS]
    heights = [0.0 if vals.get(k) is None else float(vals[k]) for k, _ in _METRICS]
    bars = ax.bar(labels, heights, color="C0")
    for bar, (k, _) in zip(bars, _METRICS):
        v = vals.get(k)
        ax.annotate("-" if v is None else f"{v:.3g}", (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                    ha="center", va="bottom", fontsize=8)
    ax.tick_params(axis="x", labelsize=8)
    ax.grid(alpha=0.3, axis="y")
    status = metrics.get("status", "ok")
    ax.set_title((title or "metrics") + ("  DIVERGED" if status != "ok" else ""))
    return fig


@no_mathtext
def plot_sweep(records: Sequence[Mapping[str, Any]], *, title: str | None = None, fig=None):
    """Histograms of NP and MPO over a sweep's ok runs, the worst sample marked (the report's robustness page).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if fig is None:
        fig = _pyplot()(figsize=(9.0, 3.8), layout="constrained")
    axes = fig.subplots(1, 2)
    ok = [r for r in records if r.get("status") == "ok"]
    for a, (key, unit) in zip(axes, (("np", "NP [-]"), ("mpo_deg", "MPO [deg]"))):
        vals = np.array([r["metrics"][key] for r in ok if r["metrics"].get(key) is not None], dtype=float)
        if vals.size:
            a.hist(vals, bins=min(12, max(4, vals.size // 3)), color="C0", alpha=0.75, edgecolor="white",
                   label=f"{vals.size} plants")
            a.axvline(float(vals.max()), color="k", lw=1.5, ls="--", label=f"worst {vals.max():.3f}")
            a.legend(fontsize=8)
        a.set_xlabel(unit)
        a.set_ylabel("number of plants [-]")
        a.grid(alpha=0.3)
    fig.suptitle(title or f"sweep: {len(ok)} of {len(records)} runs ok")
    return fig


@no_mathtext
def plot_margins(checks: Sequence[Mapping[str, Any]], pm_spec_deg: float | None = None, *, fig=None):
    """Phase margin against the bend at every corner of the box (from a design's margin checks).

    Parameters
    ----------
    checks : sequence of mapping
        Rows with ``plant``, ``theta0_deg`` and ``phase_margin_deg`` (None when unstable).
    pm_spec_deg : float, optional
        The spec's phase margin (a dashed line).

    Returns
    -------
    matplotlib.figure.Figure
    """
    if fig is None:
        fig = _pyplot()(figsize=(7.0, 4.0), layout="constrained")
    ax = fig.subplots()
    for plant in dict.fromkeys(c["plant"] for c in checks):
        rows = [c for c in checks if c["plant"] == plant and c.get("phase_margin_deg") is not None]
        ax.plot([c["theta0_deg"] for c in rows], [c["phase_margin_deg"] for c in rows], "o-", ms=3, lw=0.8,
                label=plant)
    if pm_spec_deg is not None:
        ax.axhline(pm_spec_deg, color="k", ls="--", lw=1.0, label="spec")
    ax.set_xlabel("theta0 [deg]")
    ax.set_ylabel("phase margin [deg]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return fig


def sweep_rows(records: Sequence[Mapping[str, Any]]) -> list[dict]:
    """Sweep records flattened for a table: index, status, the plant (k, d, alpha) and the scalar metrics.

    >>> sweep_rows([{"index": 0, "status": "ok", "k": 0.6, "d": 1.0, "alpha": 0.02,
    ...              "metrics": {"np": 0.3, "chatter": {"amplitude_deg": 0.1}}}])
    [{'index': 0, 'status': 'ok', 'k': 0.6, 'd': 1.0, 'alpha': 0.02, 'np': 0.3}]
    """
    out = []
    for r in records:
        row = {k: r.get(k) for k in ("index", "status", "k", "d", "alpha")}
        row.update({k: v for k, v in (r.get("metrics") or {}).items() if v is None or isinstance(v, int | float | str)})
        out.append(row)
    return out


def to_frame(data):
    """A pandas DataFrame of rows (list of dicts) or columns (dict of arrays); pandas is imported here.

    Raises
    ------
    SoftsegError
        pandas is not installed (it is optional: ``pip install pandas``).
    """
    try:
        import pandas as pd
    except ImportError:
        raise SoftsegError("to_pandas() needs pandas (pip install pandas)") from None
    return pd.DataFrame(data)
