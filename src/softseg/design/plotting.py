"""Figures of one run, one metrics file or one sweep, drawn from what was recorded (never recomputed).

The same quantities, colours and mode shading as the report's tracking and robustness pages
(:mod:`softseg.reports.figures`); ``softseg plot FILE`` and the result objects' ``.plot()`` use these.
matplotlib is imported when a figure is drawn (the Agg backend unless one is chosen already).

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

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softseg.errors import SoftsegError
from softseg.files import decode_utf8, read_bytes

__all__ = ["plot_trace", "plot_metrics", "plot_sweep", "plot_file", "read_trace_csv", "MODE_COLOURS"]

#: Background of the SMCWNDOS modes (as on the report's tracking pages).
MODE_COLOURS = {"compliant": "#ffd8b0", "recovery": "#c8e6c9"}
_METRICS = (("np", "NP [-]"), ("mpo_deg", "MPO [deg]"), ("rmse_deg", "RMSE [deg]"),
            ("detection_delay_s", "detect delay [s]"), ("saturation_fraction", "saturation [-]"))


def _pyplot():
    """matplotlib's Figure class: figures not registered with pyplot (no window, no global state)."""
    from matplotlib.figure import Figure

    return Figure


def read_text(path) -> str:
    path = Path(path)
    return decode_utf8(path, read_bytes(path))


def read_trace_csv(path) -> dict[str, np.ndarray]:
    """A ``trace.csv`` (cosim, rig virtual) as column -> array (``mode`` as text, the rest as floats).

    Raises
    ------
    SoftsegError
        The file is missing, empty, or lacks ``t_s`` / ``theta_deg`` (one line naming it).
    """
    path = Path(path)
    rows = list(csv.reader(read_text(path).splitlines()))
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
            out[name] = np.array(col, dtype=str)
    return out


def _shade_modes(ax, t, mode) -> None:
    mode = np.asarray(mode)
    if mode.size < 2:
        return
    changes = np.nonzero(mode[1:] != mode[:-1])[0] + 1
    for s, e in zip(np.concatenate([[0], changes]), np.concatenate([changes, [len(mode) - 1]])):
        colour = MODE_COLOURS.get(str(mode[s]))
        if colour:
            ax.axvspan(t[s], t[e], color=colour, alpha=0.5, lw=0)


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
        _shade_modes(a0, t, trace["mode"])
    a0.plot(t, trace["theta_ref_deg"], color="k", lw=0.8, ls="--", label="reference")
    a0.plot(t, trace["theta_deg"], color="C0", lw=1.0, label="theta")
    if obstacle_deg is not None:
        a0.axhline(obstacle_deg, color="0.4", lw=0.6, ls=":", label="plate")
    if remove_at_s is not None:
        a0.axvline(remove_at_s, color="0.4", lw=0.6, ls=":")
    for k, ls in zip((1, 2, 3), ("-", "--", ":")):
        if f"p_{k}_psi" in trace:
            a1.plot(t, trace[f"p_{k}_psi"], color="C0", lw=0.9, ls=ls, label=f"p{k}")
    if p_max_psi is not None:
        a1.axhline(p_max_psi, color="k", lw=0.8, label="limit")
    if "delta_hat" in trace:
        a2.plot(t, trace["delta_hat"], color="C0", lw=0.9, label="Delta_hat")
    a0.set_ylabel("theta [deg]")
    a1.set_ylabel("chamber pressure [psi]")
    a2.set_ylabel("Delta_hat [N.m]")
    a2.set_xlabel("t [s]")
    for a in (a0, a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def _delay(m: Mapping[str, Any]):
    onset, det = m.get("contact_onset_s"), m.get("contact_detected_s")
    return None if onset is None or det is None else det - onset


def plot_metrics(metrics: Mapping[str, Any], *, title: str | None = None, fig=None):
    """The Table 2 quantities of one run as bars ('-' when a value is None, as in the cosim table).

    Returns
    -------
    matplotlib.figure.Figure
    """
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


def plot_file(path, fig=None):
    """The figure of a ``trace.csv`` (with its ``metrics.json`` beside it, if any), ``metrics.json`` or
    sweep ``.jsonl`` file.

    Raises
    ------
    SoftsegError
        Another kind of file, or one that cannot be read (one line naming it).
    """
    path = Path(path)
    kind = path.suffix.lower()
    if kind == ".csv":
        trace = read_trace_csv(path)
        meta = path.with_name("metrics.json")
        kw: dict[str, Any] = {"title": str(path)}
        if meta.is_file():
            m = json.loads(read_text(meta))
            sc = (m.get("provenance") or {}).get("scenario") or {}
            ob = sc.get("obstacle") or {}
            kw.update(obstacle_deg=ob.get("angle_deg"), remove_at_s=ob.get("remove_at_s"),
                      p_max_psi=((m.get("provenance") or {}).get("plant") or {}).get("p_max_psi"))
        return plot_trace(trace, fig=fig, **kw)
    if kind == ".json":
        try:
            m = json.loads(read_text(path))
        except ValueError as exc:
            raise SoftsegError(f"{path}: not JSON ({exc})") from None
        if not isinstance(m, dict) or "rmse_deg" not in m:
            raise SoftsegError(f"{path}: not a softseg metrics.json (no rmse_deg)")
        return plot_metrics(m, title=str(path), fig=fig)
    if kind == ".jsonl":
        from softseg.design.sweep import read_sweep

        sf = read_sweep(path)
        return plot_sweep(sf.records, title=f"{path}: {len(sf.records)} runs", fig=fig)
    raise SoftsegError(f"{path}: softseg plot draws a trace.csv, a metrics.json or a sweep .jsonl file")
