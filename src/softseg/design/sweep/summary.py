"""What a sweep found: per metric the distribution over the box, and the worst samples.

Part of :mod:`softseg.design.sweep`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softseg.design.sweep.sampling import STATUSES, SUMMARY_METRICS
from softseg.design.sweep.store import SweepFile, read_sweep, record_order

__all__ = ["MetricSummary", "SweepSummary", "summarize"]


# --------------------------------------------------------------------------- summary
@dataclass(frozen=True)
class MetricSummary:
    """Percentiles and worst case of one metric over the samples that ran to the end (``ok`` and ``failed``).

    Attributes
    ----------
    name : str
    n : int
        Ok samples with a value.
    n_none : int
        Ok samples without one (no contact, never recovered, ...).
    p5, p50, p95 : float or None
        ``numpy.percentile`` (linear interpolation) of the values.
    worst : float or None
        The largest value (larger is worse for every :data:`SUMMARY_METRICS`).
    worst_id : str or None
        Its sample (the first in canonical order on a tie).
    worst_plant : dict or None
        Its ``k``, ``d``, ``alpha``.
    """

    name: str
    n: int
    n_none: int
    p5: float | None
    p50: float | None
    p95: float | None
    worst: float | None
    worst_id: str | None
    worst_plant: dict | None


@dataclass
class SweepSummary:
    """Counts per status and, per metric, percentiles and the worst case (:func:`summarize`)."""

    path: Path | None
    header: dict | None
    n_samples: int
    counts: dict[str, int]
    metrics: dict[str, MetricSummary]
    failures: list[dict]
    n_cut: int = 0
    infeasible: list[dict] = field(default_factory=list)   # not run, neither pass nor failure

    def as_dict(self) -> dict[str, Any]:
        return {"path": None if self.path is None else str(self.path), "n_samples": self.n_samples,
                "counts": self.counts, "metrics": {k: dataclasses.asdict(v) for k, v in self.metrics.items()},
                "failures": self.failures, "n_cut": self.n_cut, "infeasible": self.infeasible}

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``format()`` is the old name)."""
        return self.format()

    def __str__(self) -> str:
        return self.to_text()

    def format(self, max_failures: int = 10) -> str:
        """The summary as text: one line per metric, then the failed samples."""
        h = self.header or {}
        sc = (h.get("scenario") or {}).get("name", "?")
        counts = ", ".join(f"{self.counts.get(s, 0)} {s}" for s in STATUSES)
        n_judged = self.n_samples - len(self.infeasible)
        lines = [f"{self.path}: {h.get('controller', '?')} on {sc!r}, seed {h.get('seed', '?')}: "
                 f"{self.n_samples} samples ({counts}); {n_judged} judged, {len(self.infeasible)} infeasible "
                 "left out"]
        if h.get("box_source"):
            lines.append(f"box from: {h['box_source']}")
        box = h.get("box")
        if box:
            lines.append(f"box: k = {box['k']:.4g} +/- {box['delta_k']:.4g} N.m/rad, d = {box['d']:.4g} +/- "
                         f"{box['delta_d']:.4g} N.m.s/rad, alpha = {box['alpha']:.4g} +/- {box['delta_alpha']:.4g} "
                         f"N.m/psi")
        if self.n_cut:
            lines.append("(the last line was cut short and is not counted: resume the sweep to run it again)")

        def cell(x):
            return "-" if x is None else f"{x:.4g}"

        head = ("metric", "n", "none", "p5", "p50", "p95", "worst", "worst sample", "k", "d", "alpha")
        rows = []
        for m in self.metrics.values():
            wp = m.worst_plant or {}
            rows.append((m.name, str(m.n), str(m.n_none), cell(m.p5), cell(m.p50), cell(m.p95), cell(m.worst),
                         m.worst_id or "-", cell(wp.get("k")), cell(wp.get("d")), cell(wp.get("alpha"))))
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        for r in [head, *rows]:  # names left-aligned, numbers right-aligned
            lines.append("  ".join(c.ljust(w) if i in (0, 7) else c.rjust(w)
                                   for i, (c, w) in enumerate(zip(r, widths))))
        if self.infeasible:
            lines.append(f"infeasible corners ({len(self.infeasible)}, not run: the task cannot be done there, "
                         "so neither a pass nor a failure):")
            for f in self.infeasible:
                lines.append(f"  {f['id']} (k = {f['k']:.4g}, d = {f['d']:.4g}, alpha = {f['alpha']:.4g}): "
                             f"{f['error']}")
        if self.failures:
            lines.append(f"failed samples ({len(self.failures)}):")
            for f in self.failures[:max_failures]:
                lines.append(f"  {f['id']} (k = {f['k']:.4g}, d = {f['d']:.4g}, alpha = {f['alpha']:.4g}): "
                             f"{f['status']}: {f['error']}")
            if len(self.failures) > max_failures:
                lines.append(f"  ... and {len(self.failures) - max_failures} more (status != \"ok\" in the file)")
        return "\n".join(lines)


def _metric(rec: Mapping[str, Any], name: str):
    if name == "wall_time_s":
        v = rec.get("wall_time_s")
    else:
        v = (rec.get("metrics") or {}).get(name)
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)


def summarize(source: str | os.PathLike | SweepFile | Sequence[Mapping[str, Any]],
              metrics: Sequence[str] = SUMMARY_METRICS) -> SweepSummary:
    """Percentiles (p5, p50, p95) and the worst case per metric, and the counts per status.

    Parameters
    ----------
    source : path, SweepFile or list of records
        A sweep file (read with :func:`read_sweep`) or its records.
    metrics : sequence of str
        Which metrics (default :data:`SUMMARY_METRICS`; larger is worse).

    Returns
    -------
    SweepSummary
        Over the samples that ran to the end (``ok`` and ``failed``, whose metrics are kept); the samples not
        ok are counted per status and listed.

    Examples
    --------
    >>> s = summarize("sweep.jsonl")                   # doctest: +SKIP
    >>> s.metrics["mpo_deg"].p95, s.metrics["mpo_deg"].worst_id   # doctest: +SKIP
    >>> print(s.format())                              # doctest: +SKIP
    """
    if isinstance(source, str | os.PathLike):
        source = read_sweep(source, finished=True)
    if isinstance(source, SweepFile):
        path, header, records, n_cut = source.path, source.header, source.records, source.n_cut
    else:
        path, header, records, n_cut = None, None, sorted(source, key=record_order), 0
    counts = dict.fromkeys(STATUSES, 0)
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    # the runs that ended with a finite trace: done (ok) or not (failed), both with their metrics; a failed run's
    # numbers are part of the worst case, not hidden (the statuses are counted apart)
    ok = [r for r in records if r["status"] in ("ok", "failed")]
    out = {}
    for name in metrics:
        have = [(r, v) for r in ok if (v := _metric(r, name)) is not None]
        if not have:
            out[name] = MetricSummary(name, 0, len(ok), None, None, None, None, None, None)
            continue
        vals = np.array([v for _, v in have])
        p5, p50, p95 = (float(x) for x in np.percentile(vals, [5.0, 50.0, 95.0]))
        worst_rec, worst = have[int(np.argmax(vals))]  # argmax: the first maximum in canonical order
        out[name] = MetricSummary(name, len(have), len(ok) - len(have), p5, p50, p95, worst, worst_rec["id"],
                                  {k: worst_rec.get(k) for k in ("k", "d", "alpha")})
    failures = [{k: r.get(k) for k in ("id", "status", "error", "k", "d", "alpha")} for r in records
                if r["status"] not in ("ok", "infeasible")]
    infeasible = [{k: r.get(k) for k in ("id", "status", "error", "k", "d", "alpha")} for r in records
                  if r["status"] == "infeasible"]
    return SweepSummary(path, header, len(records), counts, out, failures, n_cut, infeasible)
