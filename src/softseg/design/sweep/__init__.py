"""Robustness sweeps: one scenario on many plants drawn from the uncertainty box, on Dask.

A sweep runs one controller on one scenario at plants drawn uniformly from the box (and, on request, at its
eight corners), serially or on Dask, and writes one JSON line per plant as it finishes, so a killed sweep
resumes where it stopped.  How samples are drawn, how workers get the FMU, the file's lines, the statuses
(:data:`STATUSES`) and resuming are in docs/sweeps.md.

Examples
--------
>>> from softseg.design.sweep import run_sweep, summarize
>>> r = run_sweep("smcwndos", "object", "sweep.jsonl", samples=200, corners=True)   # doctest: +SKIP
>>> print(r.format())                                                               # doctest: +SKIP
>>> print(summarize("sweep.jsonl").format())                                        # doctest: +SKIP
"""

from softseg.design.sweep.execute import SweepResult, infeasible_corners, run_sweep
from softseg.design.sweep.execute import sample_scenario as sample_scenario
from softseg.design.sweep.sampling import (
    FORMAT_VERSION,
    IDENTITY_KEYS,
    METRICS,
    STATUSES,
    SUMMARY_METRICS,
    Sample,
    SweepSpec,
    box_samples,
    default_sweep_path,
    named_plants,
)
from softseg.design.sweep.store import RepairResult, SweepFile, read_sweep, record_problem, repair_sweep
from softseg.design.sweep.summary import MetricSummary, SweepSummary, summarize

__all__ = ["FORMAT_VERSION", "METRICS", "SUMMARY_METRICS", "STATUSES", "IDENTITY_KEYS", "Sample", "SweepSpec",
           "SweepResult", "SweepFile", "MetricSummary", "SweepSummary", "box_samples", "named_plants", "run_sweep",
           "read_sweep",
           "summarize", "default_sweep_path", "record_problem", "repair_sweep", "RepairResult", "infeasible_corners"]
