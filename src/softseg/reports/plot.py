"""``softseg plot FILE``: the figure of a trace.csv, a metrics.json or a sweep file, drawn from the file.

Examples
--------
>>> from softseg.reports.plot import plot_file
>>> plot_file("notes.txt")
Traceback (most recent call last):
    ...
softseg.errors.SoftsegError: notes.txt: softseg plot draws a trace.csv, a metrics.json or a sweep .jsonl file
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from softseg.design.plotting import plot_metrics, plot_sweep, plot_trace, read_text, read_trace_csv
from softseg.design.sweep import read_sweep
from softseg.errors import SoftsegError

__all__ = ["plot_file"]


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
        sf = read_sweep(path)
        return plot_sweep(sf.records, title=f"{path}: {len(sf.records)} runs", fig=fig)
    raise SoftsegError(f"{path}: softseg plot draws a trace.csv, a metrics.json or a sweep .jsonl file")
