"""Robustness sweeps: one scenario on many plants drawn from the uncertainty box, on Dask.

The draft's bounds (eq 8) make a box of plants around the nominal one,
k0 +- dk, d0 +- dd, alpha0 +- dalpha (:class:`softseg.realtime.gains.Bounds`,
or the bounds a ``params.toml`` from ``softseg identify`` holds).  A sweep
runs one controller on one scenario at plants drawn uniformly from that box
(and, on request, at its eight corners) and writes one JSON line per plant.

Sampling
    Random sample ``i`` (id ``"random:<i>"``) is row ``i`` of
    ``numpy.random.default_rng(seed).uniform(-1, 1, size=(n, 3))``, scaled
    into the box: ``k = k0 + dk u[i, 0]``, ``d = d0 + dd u[i, 1]``,
    ``alpha = alpha0 + dalpha u[i, 2]``.  The draws fill the array row by
    row, so sample ``i`` is the same for every ``n > i``: a sweep can be
    extended with a larger ``n`` and a resumed sweep redraws exactly the
    plants it skipped.  The corners (ids ``"corner:soft-light-weak"`` ...,
    the names of :func:`softseg.design.loop.uncertainty_corners`) follow.
    Each sample's k, d and alpha replace the scenario's own (the rest of its
    ``[plant]`` table, the unmodelled fabric effects, stays: a sweep on
    ``examples/lab_fabric.toml`` samples the box on the lab fabric); the
    controller keeps the nominal model.

Execution
    With ``workers=0`` the runs go one after the other in this process.
    Otherwise they go to Dask: a :class:`distributed.LocalCluster` of
    ``workers`` single-threaded processes on this machine (default: one per
    core), an existing cluster's scheduler (``scheduler="tcp://host:8786"``)
    or a :class:`distributed.Client` you pass.  The FMU is built here and
    its bytes go once to every worker, which loads the file from the same
    path if it is there with the same SHA-256 (this machine, a shared file
    system) and else writes it into its Dask local directory.  Each
    worker thread loads and instantiates the FMU once
    (:class:`~softseg.design.cosim.CoSimulation`) and resets it between runs.
    Samples travel in batches of up to 16 runs, shrinking towards the end so
    the workers finish together; only the metrics come back, never traces.

The file (JSON lines)
    Line 1 is the header: what defines the sweep (controller, observer input,
    scenario, gains hash, nominal plant, box, seed, FMU hash) and, for
    information, the softseg version and the creation time.  Every further
    line is one finished sample, in the order they finished: ``id``,
    ``index`` (None for a corner), ``k``, ``d``, ``alpha``, ``status``,
    ``metrics`` (:data:`METRICS`; None unless ``status`` is "ok"),
    ``error`` (None when ok), ``wall_time_s`` and ``worker``.  Lines are
    appended and flushed as the results arrive (and fsynced about once a
    second), so a kill loses at most the runs in flight.

Statuses (:data:`STATUSES`)
    ``"ok"``; ``"diverged"`` -- the run broke the divergence rule of
    :func:`softseg.design.metrics.divergence` (non-finite values, |theta| or the
    tracking error beyond their bounds; docs/design.md), the FMU refused a step
    or refused to initialise on that plant; ``error`` holds the reason;
    ``"error"`` -- any other exception,
    recorded as ``"Type: message"``, or a Dask worker that died running that
    sample alone; ``"infeasible"`` -- a corner at which the task cannot be done
    at all (the chambers at p_max hold the arm short of the reference's peak or
    of the plate: :func:`softseg.design.box.infeasible_reason`), not run,
    ``error`` holding the reason; it is counted apart and is neither a pass nor
    a failure (docs/design.md).  A failing sample never stops the sweep.

Resume
    Running the same sweep again on the same file skips the samples already
    in it.  The header must match (else a one-line error names the file and
    the first differing key); only newline-terminated lines count, so a line
    cut short by a kill is dropped and its sample run again.  ``n`` and
    ``corners`` may change between runs: the file then holds the union.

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
)
from softseg.design.sweep.store import RepairResult, SweepFile, read_sweep, record_problem, repair_sweep
from softseg.design.sweep.summary import MetricSummary, SweepSummary, summarize

__all__ = ["FORMAT_VERSION", "METRICS", "SUMMARY_METRICS", "STATUSES", "IDENTITY_KEYS", "Sample", "SweepSpec",
           "SweepResult", "SweepFile", "MetricSummary", "SweepSummary", "box_samples", "run_sweep", "read_sweep",
           "summarize", "default_sweep_path", "record_problem", "repair_sweep", "RepairResult", "infeasible_corners"]
