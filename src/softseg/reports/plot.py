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

from pathlib import Path
from typing import Any

from softseg.design.plotting import check_metrics, plot_metrics, plot_sweep, plot_trace, read_trace_csv
from softseg.design.sweep import read_sweep
from softseg.errors import SoftsegError
from softseg.files import read_json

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
            m = check_metrics(read_json(meta, "metrics.json", allow_nan=True), str(meta))
            provenance = _table(m.get("provenance"))
            ob = _table(_table(provenance.get("scenario")).get("obstacle"))
            kw.update(obstacle_deg=_number(meta, "obstacle angle_deg", ob.get("angle_deg")),
                      remove_at_s=_number(meta, "obstacle remove_at_s", ob.get("remove_at_s")),
                      p_max_psi=_number(meta, "plant p_max_psi", _table(provenance.get("plant")).get("p_max_psi")))
        return plot_trace(trace, fig=fig, **kw)
    if kind == ".json":
        m = check_metrics(read_json(path, "metrics.json", allow_nan=True), str(path))
        return plot_metrics(m, title=str(path), fig=fig)
    if kind == ".jsonl":
        sf = read_sweep(path, finished=True)
        return plot_sweep(sf.records, title=f"{path}: {len(sf.records)} runs", fig=fig)
    raise SoftsegError(f"{path}: softseg plot draws a trace.csv, a metrics.json or a sweep .jsonl file")


def _table(value: Any) -> dict:
    """A JSON object, or {} for anything else (a metrics.json whose provenance is not a table draws without it)."""
    return value if isinstance(value, dict) else {}


def _number(path: Path, key: str, value: Any) -> float | None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
        raise SoftsegError(f"{path}: {key} = {str(value)[:40]!r} is not a number")
    return value
