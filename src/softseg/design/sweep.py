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

from __future__ import annotations

import asyncio
import atexit
import contextlib
import dataclasses
import datetime
import hashlib
import json
import math
import os
import re
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from softseg.design.scenario import PlantOverride, Scenario, scenario_to_dict
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Bounds, Gains, gains_hash
from softseg.realtime.status import file_sha256

__all__ = ["FORMAT_VERSION", "METRICS", "SUMMARY_METRICS", "STATUSES", "IDENTITY_KEYS", "Sample", "SweepSpec",
           "SweepResult", "SweepFile", "MetricSummary", "SweepSummary", "box_samples", "run_sweep", "read_sweep",
           "summarize", "default_sweep_path", "record_problem", "repair_sweep", "RepairResult", "infeasible_corners"]

#: Version of the file layout (the header's ``softseg_sweep``).
FORMAT_VERSION = 1
#: The metrics of an "ok" line, from :func:`softseg.design.metrics.compute_metrics`
#: (``detection_delay_s`` = contact_detected_s - contact_onset_s, ``chatter_*`` from its ``chatter``).
METRICS = ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "saturation_fraction", "contact_onset_s",
           "contact_detected_s", "detection_delay_s", "recovered_s", "chatter_deg", "chatter_hz")
#: The metrics :func:`summarize` reports, larger being worse for each (``wall_time_s`` from the line itself).
SUMMARY_METRICS = ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "saturation_fraction", "contact_detected_s",
                   "detection_delay_s", "recovered_s", "chatter_deg", "wall_time_s")
#: What a sample's ``status`` can be.
STATUSES = ("ok", "diverged", "error", "infeasible")
#: Header keys that must match for a file to be resumed.
IDENTITY_KEYS = ("softseg_sweep", "controller", "observer_input", "scenario", "gains_sha256", "nominal", "box",
                 "seed", "fmu_sha256")

_CORNERS = tuple(f"{kn}-{dn}-{an}" for kn in ("soft", "stiff") for dn in ("light", "damped")
                 for an in ("weak", "strong"))
_MAX_BATCH = 16          # runs per task: ~1.6 s of object-scenario work, small against Dask's ~1 ms per task
_NEEDS = "every Dask worker needs this softseg version and its dependencies installed (docs/sweeps.md)"
_FSYNC_EVERY_S = 1.0     # flush every line (a kill loses nothing written); fsync (power loss) at most this often


# --------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class Sample:
    """One plant of the box.

    Attributes
    ----------
    id : str
        ``"random:<index>"`` or ``"corner:<name>"`` (stable across runs).
    index : int or None
        Row of the seeded draw; None for a corner.
    k, d, alpha : float
        The true plant's stiffness [N.m/rad], damping [N.m.s/rad] and actuation gain [N.m/psi].
    """

    id: str
    index: int | None
    k: float
    d: float
    alpha: float

    def plant(self) -> PlantOverride:
        """The scenario's ``[plant]`` table for this sample."""
        return PlantOverride(k=self.k, d=self.d, alpha=self.alpha)

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "index": self.index, "k": self.k, "d": self.d, "alpha": self.alpha}


def _check_int(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise SoftsegError(f"{name} = {value!r} must be an integer")
    if value < minimum:
        raise SoftsegError(f"{name} = {value!r} must be >= {minimum}")
    return int(value)


def box_samples(n: int, seed: int = 0, nominal: Parameters | None = None, bounds: Bounds | None = None,
                corners: bool = False) -> list[Sample]:
    """The plants of a sweep: ``n`` drawn uniformly from the box, then (optionally) its 8 corners.

    Parameters
    ----------
    n : int
        Number of random plants, >= 0.
    seed : int
        Seed of ``numpy.random.default_rng``, >= 0.
    nominal : Parameters, optional
        Centre of the box (default: the documented plant).
    bounds : Bounds, optional
        Half-widths of the box (default: the draft's bounds).
    corners : bool
        Also the eight corners (k0 -+ dk, d0 -+ dd, alpha0 -+ dalpha).

    Returns
    -------
    list of Sample
        Random samples by index, then the corners in the order of
        :func:`softseg.design.loop.uncertainty_corners`.

    Examples
    --------
    >>> from softseg.design.sweep import box_samples
    >>> s = box_samples(3, seed=0, corners=True)
    >>> [x.id for x in s][:4], len(s)
    (['random:0', 'random:1', 'random:2', 'corner:soft-light-weak'], 11)
    >>> box_samples(5)[:3] == box_samples(3)   # sample i does not depend on n
    True
    """
    n = _check_int(n, "samples", 0)
    seed = _check_int(seed, "seed", 0)
    P, B = nominal or Parameters(), bounds or Bounds()
    # one array, drawn row by row: row i is the same whatever n is (and as the report's historical loop)
    u = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3))
    out = [Sample(f"random:{i}", i, P.k + B.delta_k * a, P.d + B.delta_d * b, P.alpha + B.delta_alpha * c)
           for i, (a, b, c) in enumerate(u.tolist())]
    if corners:
        for name in _CORNERS:
            kn, dn, an = name.split("-")
            sk, sd, sa = (-1 if kn == "soft" else 1), (-1 if dn == "light" else 1), (-1 if an == "weak" else 1)
            out.append(Sample(f"corner:{name}", None, P.k + sk * B.delta_k, P.d + sd * B.delta_d,
                              P.alpha + sa * B.delta_alpha))
    return out


# --------------------------------------------------------------------------- what defines a sweep
@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs: controller, scenario, gains, the box (nominal plant and bounds) and the seed.

    Build it with :meth:`create`, which loads names and files and checks every value.
    """

    controller: str
    scenario: Scenario
    gains: Gains
    nominal: Parameters
    bounds: Bounds
    seed: int = 0
    observer_input: str | None = None
    box_source: str | None = None   # Box.describe() of a declared box, for the header (not its identity)

    @classmethod
    def create(cls, controller: str, scenario: str | os.PathLike | Scenario, *,
               gains: str | os.PathLike | Gains | None = None, params: str | os.PathLike | None = None,
               nominal: Parameters | None = None, bounds: Bounds | None = None, seed: int = 0,
               observer_input: str | None = None, box=None) -> SweepSpec:
        """Load and check a sweep's definition.

        Parameters
        ----------
        controller : {"smc", "smcndo", "smcwndos"}
        scenario : "free", "object", a scenario TOML path or a Scenario
        gains : controller.toml path or Gains, optional
            Default: the documented gains.
        params : params.toml path, optional
            ``softseg identify``'s output: the nominal plant and the bounds.
        nominal, bounds : Parameters, Bounds, optional
            Override the centre and half-widths (default: from `params`, else
            the documented plant and the draft's bounds, as ``softseg design``).
        seed : int
        observer_input : {"commanded", "applied"}, optional
        box : softseg.design.box.Box, optional
            The declared box (``--box``): its nominal and half-widths unless
            `nominal` / `bounds` are given; its description goes into the header.

        Raises
        ------
        SoftsegError
            Unknown controller, unreadable or invalid file, a negative seed, a
            box reaching non-physical plants (k or d < 0, alpha <= 0).
        """
        from softseg.design.scenario import load_scenario
        from softseg.realtime.controllers import CONTROLLERS
        from softseg.realtime.gains import load_gains

        if controller not in CONTROLLERS:
            raise SoftsegError(f"unknown controller {controller!r}; choose one of {', '.join(CONTROLLERS)}")
        if observer_input not in (None, "commanded", "applied"):
            raise SoftsegError(f"observer input must be 'commanded' or 'applied', not {observer_input!r}")
        seed = _check_int(seed, "seed", 0)
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        g = gains if isinstance(gains, Gains) else load_gains(gains)
        if box is not None:
            nominal, bounds = nominal or box.nominal, bounds or box.bounds
        if params is not None:
            from softseg.design.identification import load_params

            p_nominal, b = load_params(params)
            nominal = nominal or p_nominal
            bounds = bounds or Bounds(**b)
        spec = cls(controller, sc, g, nominal or Parameters(), bounds or Bounds(), seed, observer_input,
                   None if box is None else box.describe())
        spec._check_box()
        return spec

    def _check_box(self) -> None:
        P, B = self.nominal, self.bounds
        for key, centre, delta, low in (("k", P.k, B.delta_k, 0.0), ("d", P.d, B.delta_d, 0.0),
                                        ("alpha", P.alpha, B.delta_alpha, None)):
            if not (math.isfinite(delta) and delta >= 0):
                raise SoftsegError(f"box: delta_{key} = {delta!r} must be a finite number >= 0")
            lo = centre - delta
            if (low is not None and lo < low) or (low is None and lo <= 0):
                rule = "< 0" if low is not None else "<= 0"
                raise SoftsegError(f"box: {key} - delta_{key} = {centre:.6g} - {delta:.6g} = {lo:.6g} {rule}: the "
                                   f"box holds non-physical plants (narrow the bounds)")

    def box(self) -> dict[str, float]:
        """Centre and half-widths: ``k, d, alpha, delta_k, delta_d, delta_alpha``."""
        P, B = self.nominal, self.bounds
        return {"k": P.k, "d": P.d, "alpha": P.alpha, "delta_k": B.delta_k, "delta_d": B.delta_d,
                "delta_alpha": B.delta_alpha}

    def samples(self, n: int, corners: bool = False) -> list[Sample]:
        """:func:`box_samples` of this box and seed."""
        return box_samples(n, self.seed, self.nominal, self.bounds, corners)

    def header(self, fmu_sha256: str | None) -> dict[str, Any]:
        """The file's first line (the :data:`IDENTITY_KEYS` and provenance)."""
        from softseg import __version__

        return {"softseg_sweep": FORMAT_VERSION, "controller": self.controller, "observer_input": self.observer_input,
                "scenario": scenario_to_dict(self.scenario), "gains_sha256": gains_hash(self.gains),
                "nominal": self.nominal.as_dict(), "box": self.box(), "seed": self.seed, "fmu_sha256": fmu_sha256,
                "sampling": "random:i = row i of numpy default_rng(seed).uniform(-1, 1, (n, 3)) scaled into the box",
                "box_source": self.box_source or "the draft's bounds around the documented plant, or params.toml's",
                "feasibility": "corners at which the task cannot be done are recorded as infeasible, not run "
                               "(softseg.design.box.infeasible_reason)",
                "softseg_version": __version__,
                "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}


def default_sweep_path(spec: SweepSpec) -> Path:
    """``./softseg-out/sweep/<controller>_<scenario>.jsonl``."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", spec.scenario.name).strip("-") or "scenario"
    return Path.cwd() / "softseg-out" / "sweep" / f"{spec.controller}_{name}.jsonl"


# --------------------------------------------------------------------------- one run (worker side too)
@dataclass(frozen=True)
class _Job:
    """What every run of a sweep shares; scattered once to the workers."""

    controller: str
    scenario: Scenario
    gains: Gains
    nominal: Parameters
    observer_input: str | None

    @classmethod
    def of(cls, spec: SweepSpec) -> _Job:
        return cls(spec.controller, spec.scenario, spec.gains, spec.nominal, spec.observer_input)


@dataclass(frozen=True)
class _FmuBlob:
    """The FMU as the workers get it: where it is here, its hash and its bytes (for workers without it)."""

    path: str
    sha256: str
    data: bytes = field(repr=False)


def _reduce(m: Mapping[str, Any]) -> dict[str, Any]:
    """The line's metrics from a CosimResult's: scalars only (no mode switches, no trace)."""
    onset, detected = m.get("contact_onset_s"), m.get("contact_detected_s")
    chatter = m.get("chatter") or {}
    return {"np": m.get("np"), "mpo_deg": m.get("mpo_deg"), "rmse_deg": m.get("rmse_deg"),
            "max_pressure_psi": m.get("max_pressure_psi"), "saturation_fraction": m.get("saturation_fraction"),
            "contact_onset_s": onset, "contact_detected_s": detected,
            "detection_delay_s": None if onset is None or detected is None else detected - onset,
            "recovered_s": m.get("recovered_s"), "chatter_deg": chatter.get("amplitude_deg"),
            "chatter_hz": chatter.get("frequency_hz")}


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _record(sample: Sample, status: str, metrics: dict | None, error: str | None, wall_s: float,
            worker: str) -> dict[str, Any]:
    return {**sample.as_dict(), "status": status, "metrics": metrics, "error": error, "wall_time_s": wall_s,
            "worker": worker}


def sample_scenario(scenario: Scenario, sample: Sample) -> Scenario:
    """The scenario on one sample's plant: its k, d, alpha replace the scenario's; the rest of the
    scenario's ``[plant]`` table (the unmodelled fabric effects, docs/model.md) stays."""
    return dataclasses.replace(scenario, plant=dataclasses.replace(scenario.plant, **sample.plant().as_dict()))


def infeasible_corners(spec: SweepSpec, samples: Sequence[Sample]) -> dict[str, str]:
    """The corner samples whose true plant cannot do the scenario's task, with the reason (id -> reason).

    The true plant is the nominal with the scenario's ``[plant]`` table and the sample's k, d, alpha (as the
    run would have it); the rule is :func:`softseg.design.box.infeasible_reason` (static reach at p_max)."""
    from softseg.design.box import infeasible_reason
    from softseg.design.cosim import plant_parameters

    out = {}
    for s in samples:
        if s.index is None:
            why = infeasible_reason(plant_parameters(spec.nominal, sample_scenario(spec.scenario, s)), spec.scenario)
            if why:
                out[s.id] = why
    return out


def _run_one(job: _Job, sample: Sample, sim, worker: str) -> dict[str, Any]:
    """Run one sample; every failure becomes the record's status, never an exception."""
    t0 = time.perf_counter()
    try:
        sc = sample_scenario(job.scenario, sample)
        m = sim.run(job.controller, sc, job.gains, nominal=job.nominal, observer_input=job.observer_input).metrics
        if m.get("status", "ok") == "ok":
            status, metrics, error = "ok", _reduce(m), None
        else:  # the divergence rule (softseg.design.metrics.divergence) or the FMU refused a step
            status, metrics, error = "diverged", None, _one_line(m.get("diverged_reason") or "diverged")
    except SoftsegError as exc:  # the FMU refused to initialise on this plant
        status, metrics, error = "diverged", None, _one_line(exc)
    except Exception as exc:  # a sweep records every failure and goes on
        status, metrics, error = "error", None, _one_line(f"{type(exc).__name__}: {exc}")
    # fmi2Reset is allowed from any state (the FMU's glue), so the instance stays usable after a failure
    return _record(sample, status, metrics, error, time.perf_counter() - t0, worker)


_LOCAL = threading.local()   # per worker thread: {fmu sha256: CoSimulation}
_OPENED: list = []           # every CoSimulation this process opened, for the exit clean-up



def _worker_dir() -> Path:
    try:
        from distributed import get_worker

        return Path(get_worker().local_directory)
    except (ImportError, ValueError):  # not on a Dask worker
        return Path(tempfile.gettempdir())


def _local_fmu(blob: _FmuBlob) -> Path:
    """The FMU on this machine: the client's path if it holds the same file, else a copy from the bytes."""
    path = Path(blob.path)
    if path.is_file() and file_sha256(path) == blob.sha256:
        return path
    target = _worker_dir() / "softseg-fmu" / f"{blob.sha256[:16]}_{path.name}"
    if not (target.is_file() and file_sha256(target) == blob.sha256):
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}")
        tmp.write_bytes(blob.data)
        os.replace(tmp, target)  # atomic: other threads or processes see the whole file or none
    return target


def _dispose(sim) -> None:
    """Free the FMU instance and delete its extracted folder (CoSimulation.close does both)."""
    with contextlib.suppress(Exception):
        sim.close()


def _close_all() -> None:
    for sim in _OPENED:
        _dispose(sim)
    _OPENED.clear()


def _simulation(blob: _FmuBlob):
    """This thread's CoSimulation of the FMU: loaded and instantiated on first use, then reused (reset per run)."""
    from softseg.design.cosim import CoSimulation

    sims = getattr(_LOCAL, "sims", None)
    if sims is None:
        sims = _LOCAL.sims = {}
    sim = sims.get(blob.sha256)
    if sim is None:
        sim = sims[blob.sha256] = CoSimulation(_local_fmu(blob))
        if not _OPENED:
            atexit.register(_close_all)
        _OPENED.append(sim)
    return sim


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


def _given(obj):
    """Dask task: `obj` itself (what every batch depends on, recomputable from the graph)."""
    return obj


def _prepare_worker(job: _Job, blob: _FmuBlob) -> dict[str, str]:
    """Dask task, once per worker before the runs: load the FMU, report the versions.

    `job` is unused: receiving it checks that the worker can unpickle it (softseg installed).
    """
    import platform

    from softseg import __version__

    sim = _simulation(blob)
    return {"softseg": __version__, "python": platform.python_version(), "machine": platform.machine(),
            "fmu": str(sim.fmu_path)}


def _run_batch(job: _Job, blob: _FmuBlob, batch: Sequence[Sample]) -> list[dict[str, Any]]:
    """Dask task: run a batch of samples on this worker thread's CoSimulation; the records only."""
    sim, worker = _simulation(blob), _worker_name()
    return [_run_one(job, s, sim, worker) for s in batch]


# --------------------------------------------------------------------------- the file
def _order(rec: Mapping[str, Any]) -> tuple:
    """Canonical order of samples: random by index, then the corners, then anything else by id."""
    rid = str(rec.get("id"))
    if rid.startswith("random:") and isinstance(rec.get("index"), int):
        return (0, rec["index"], rid)
    if rid.startswith("corner:") and rid[7:] in _CORNERS:
        return (1, _CORNERS.index(rid[7:]), rid)
    return (2, 0, rid)


@dataclass
class SweepFile:
    """A sweep file read back (:func:`read_sweep`).

    Attributes
    ----------
    path : Path
    header : dict or None
        None for an empty file (or one holding only a cut-short first line).
    records : list of dict
        The finished samples, first occurrence of each id, in canonical order
        (random by index, then the corners).
    n_cut : int
        1 if the last line was cut short (by a kill) and ignored, else 0.
    end_offset : int
        Byte offset just after the last complete line.
    """

    path: Path
    header: dict | None
    records: list[dict]
    n_cut: int = 0
    end_offset: int = 0

    @property
    def ids(self) -> set[str]:
        return {r["id"] for r in self.records}


def read_sweep(path: str | os.PathLike) -> SweepFile:
    """Read a sweep file: the header and one record per finished sample.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    SweepFile

    Raises
    ------
    SoftsegError
        The file cannot be read, its first line is not a sweep header, or a
        complete line other than the last is not a sample record (one line
        naming the file and the line number).

    Examples
    --------
    >>> f = read_sweep("sweep.jsonl")                   # doctest: +SKIP
    >>> len(f.records), f.header["controller"]          # doctest: +SKIP
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SoftsegError(f"{path}: no such sweep file") from None
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the sweep file ({exc.strerror or exc})") from None
    end = data.rfind(b"\n") + 1  # only newline-terminated lines count: a kill can cut the last one short
    n_cut = 1 if data[end:].strip() else 0
    header, records, seen = None, [], set()
    for lineno, raw in enumerate(data[:end].split(b"\n")[:-1], start=1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SoftsegError(f"{path}: line {lineno} is not valid JSON ({exc}); only the last line may be cut "
                               f"short by a kill (softseg sweep --repair {path} moves such lines to "
                               f"{_rejected_path(path).name})") from None
        if header is None:
            if not isinstance(obj, dict) or obj.get("softseg_sweep") is None:
                raise SoftsegError(f"{path}: not a softseg sweep file (line {lineno} is not a sweep header)")
            if obj["softseg_sweep"] != FORMAT_VERSION:
                raise SoftsegError(f"{path}: sweep file format {obj['softseg_sweep']!r}, this softseg reads "
                                   f"{FORMAT_VERSION}")
            header = obj
            continue
        problem = record_problem(obj)
        if problem:
            raise SoftsegError(f"{path}: line {lineno} is not a sample record ({problem}); "
                               f"softseg sweep --repair {path} keeps the valid records and moves the rest to "
                               f"{_rejected_path(path).name}")
        if obj["id"] not in seen:  # never written twice by run_sweep; keep the first should someone append
            seen.add(obj["id"])
            records.append(obj)
    records.sort(key=_order)
    return SweepFile(path, header, records, n_cut, end)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def record_problem(obj: Any) -> str | None:
    """Why a parsed line is not a sample record that the summary and resume can use (None: it is one).

    The fields written by :func:`run_sweep`: ``id`` (str), ``status`` (one of :data:`STATUSES`),
    ``index`` (int or null), ``k``, ``d``, ``alpha`` (finite numbers), ``metrics`` (null or a table of
    numbers / nulls), ``wall_time_s`` (number or null), ``error`` (string or null).
    """
    if not isinstance(obj, dict):
        return f"a JSON {type(obj).__name__}, not an object"
    if not isinstance(obj.get("id"), str):
        return f"id = {_short(obj.get('id'))} is not a string"
    if obj.get("status") not in STATUSES:
        return f"status = {_short(obj.get('status'))} is not one of {', '.join(STATUSES)}"
    if obj.get("index") is not None and not (isinstance(obj["index"], int) and not isinstance(obj["index"], bool)):
        return f"index = {_short(obj['index'])} is not an integer"
    for key in ("k", "d", "alpha"):
        if not (_is_number(obj.get(key)) and math.isfinite(obj[key])):
            return f"{key} = {_short(obj.get(key))} is not a finite number"
    metrics = obj.get("metrics")
    if metrics is not None:
        if not isinstance(metrics, dict):
            return f"metrics = {_short(metrics)} is not a table"
        for name, v in metrics.items():
            if v is not None and not _is_number(v):
                return f"metrics.{name} = {_short(v)} is not a number"
    if obj.get("wall_time_s") is not None and not _is_number(obj["wall_time_s"]):
        return f"wall_time_s = {_short(obj['wall_time_s'])} is not a number"
    if obj.get("error") is not None and not isinstance(obj["error"], str):
        return f"error = {_short(obj['error'])} is not a string"
    return None


def _rejected_path(path: Path) -> Path:
    return path.with_name(path.name + ".rejected")


@dataclass
class RepairResult:
    """What :func:`repair_sweep` did: records kept, lines moved to ``rejected_path`` with their reasons."""

    path: Path
    rejected_path: Path
    kept: int
    rejected: list[tuple[int, str]]

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``format()`` is the old name)."""
        return self.format()

    def __str__(self) -> str:
        return self.to_text()

    def format(self, max_lines: int = 20) -> str:
        if not self.rejected:
            return f"{self.path}: {self.kept} valid records, nothing to repair"
        lines = [f"{self.path}: kept the header and {self.kept} records; moved {len(self.rejected)} line(s) to "
                 f"{self.rejected_path} (appended, as they were):"]
        lines += [f"  line {n}: {why}" for n, why in self.rejected[:max_lines]]
        if len(self.rejected) > max_lines:
            lines.append(f"  ... and {len(self.rejected) - max_lines} more")
        return "\n".join(lines)


def repair_sweep(path: str | os.PathLike) -> RepairResult:
    """Keep the header and the valid records of a sweep file; move every other line to ``FILE.rejected``.

    Nothing is deleted: the bad lines (invalid JSON, records :func:`record_problem` refuses, a last line
    cut short by a kill) are appended as they were to ``FILE.rejected`` (written and synced first), then
    the file is replaced, in one rename, by its header and valid lines in their order.  Refused while a
    sweep is writing the file (its lock), and when the first line is not a sweep header (not a sweep file).
    """
    path = Path(path)
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise SoftsegError(f"{path}: no such sweep file") from None
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the sweep file ({exc.strerror or exc})") from None
    with fh:
        try:
            import fcntl

            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:
            pass
        except OSError:
            raise SoftsegError(f"{path}: a sweep is writing this file; repair it when the sweep has stopped") from None
        data = fh.read()
        kept_lines, bad_lines, rejected, header_seen = [], [], [], False
        lines = data.split(b"\n")
        for lineno, raw in enumerate(lines, start=1):
            last = lineno == len(lines)
            if not raw.strip():
                continue
            obj = None
            if last:   # after the final newline: a line a kill cut short, whatever it parses as
                why = "cut short (no newline at the end: a kill)"
            else:
                try:
                    obj = json.loads(raw)
                    why = record_problem(obj) if header_seen else None
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    why = f"not valid JSON ({exc})"
            if not header_seen:
                if why is not None or not (isinstance(obj, dict) and obj.get("softseg_sweep") == FORMAT_VERSION):
                    raise SoftsegError(f"{path}: line {lineno} is not a sweep header of format {FORMAT_VERSION}: "
                                       "not a sweep file softseg can repair")
                header_seen = True
                kept_lines.append(raw)
                continue
            if why is None:
                kept_lines.append(raw)
            else:
                bad_lines.append(raw)
                rejected.append((lineno, why))
        rej_path = _rejected_path(path)
        if rejected:
            try:
                with open(rej_path, "ab") as rf:
                    rf.write(b"".join(line + b"\n" for line in bad_lines))
                    rf.flush()
                    os.fsync(rf.fileno())
                tmp = path.with_name(path.name + ".repair-tmp")
                with open(tmp, "wb") as tf:
                    tf.write(b"".join(line + b"\n" for line in kept_lines))
                    tf.flush()
                    os.fsync(tf.fileno())
                os.replace(tmp, path)
            except OSError as exc:
                raise SoftsegError(f"{path}: cannot write the repaired file or {rej_path.name} "
                                   f"({exc.strerror or exc}); the sweep file is unchanged") from None
    return RepairResult(path, rej_path, len(kept_lines) - (1 if header_seen else 0), rejected)


def _first_difference(old: Any, new: Any, key: str) -> tuple[str, Any, Any] | None:
    """The first leaf at which two JSON values differ: (dotted key, old, new)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in dict.fromkeys([*old, *new]):
            diff = _first_difference(old.get(k), new.get(k), f"{key}.{k}")
            if diff:
                return diff
        return None
    return None if old == new else (key, old, new)


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


class _Sink:
    """The sweep file, open for appending under an exclusive lock."""

    def __init__(self, path: Path, overwrite: bool):
        self.path, self.fh = path, None
        if path.is_dir():
            raise SoftsegError(f"{path}: is a folder, not a sweep file")
        self.created = not path.exists()
        if not self.created:
            self._open()
            if overwrite:
                os.ftruncate(self.fh.fileno(), 0)
        try:
            self._read()
        except SoftsegError:
            if self.fh is not None:
                self.fh.close()
            raise
        self.n_written = 0
        self.last_sync = time.monotonic()

    def _open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.fh = open(self.path, "ab")
        except OSError as exc:
            raise SoftsegError(f"{self.path}: cannot write the sweep file ({exc.strerror or exc})") from None
        try:
            import fcntl

            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # not POSIX: no lock, the rest works
            pass
        except OSError:
            self.fh.close()
            self.fh = None
            raise SoftsegError(f"{self.path}: another sweep is writing this file") from None

    def _read(self) -> None:
        self.existing = read_sweep(self.path) if self.fh is not None else SweepFile(self.path, None, [])
        self.done = self.existing.ids
        self.header_written = self.existing.header is not None

    def check(self, header: Mapping[str, Any], keys: Iterable[str] = IDENTITY_KEYS) -> None:
        """Refuse to add to a file made by a different sweep."""
        old = self.existing.header
        if old is None:
            return
        for key in keys:
            diff = _first_difference(old.get(key), header.get(key), key)
            if diff:
                where, was, now = diff
                raise SoftsegError(f"{self.path}: made by a different sweep ({where} = {_short(was)} there, "
                                   f"{_short(now)} now); choose another --out or delete the file")

    def begin(self, header: Mapping[str, Any]) -> None:
        if self.fh is None:  # a new file: created only now, after every check passed
            self._open()
            self._read()  # another sweep may have started it in the meantime
            self.check(header)
        # drop a line cut short by a kill (its sample is run again) and an unfinished header
        os.ftruncate(self.fh.fileno(), self.existing.end_offset if self.header_written else 0)
        if not self.header_written:
            self._write(header)
            self.sync()
            self.header_written = True

    def _write(self, obj: Mapping[str, Any]) -> None:
        # one write call per line: a kill leaves whole lines, or a cut-short last one that resume drops
        self.fh.write((json.dumps(obj) + "\n").encode())
        self.fh.flush()

    def write(self, record: Mapping[str, Any]) -> None:
        self._write(record)
        self.n_written += 1
        self.done.add(record["id"])
        if time.monotonic() - self.last_sync >= _FSYNC_EVERY_S:
            self.sync()

    def sync(self) -> None:
        with contextlib.suppress(OSError):
            os.fsync(self.fh.fileno())
        self.last_sync = time.monotonic()

    def close(self, failed: bool) -> None:
        if self.fh is None:
            return
        if self.header_written:
            self.sync()
        self.fh.close()  # releases the lock
        if failed and self.created and not self.n_written:
            with contextlib.suppress(OSError):
                self.path.unlink()  # failed before any result (e.g. no scheduler): leave nothing behind


# --------------------------------------------------------------------------- progress
def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class _Progress:
    """A text progress line on a stream: in place (``\\r``) on a terminal, else a line every 10 s."""

    def __init__(self, stream: TextIO | None, total: int, done: int):
        self.stream, self.total, self.done, self.failed, self.new = stream, total, done, 0, 0
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.interval = 0.2 if self.tty else 10.0
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.width = 0

    def text(self) -> str:
        elapsed = time.perf_counter() - self.t0
        rate = self.new / elapsed * 60.0 if self.new and elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate * 60.0 if rate > 0 else math.inf
        failed = f", {self.failed} failed" if self.failed else ""
        return (f"sweep: {self.done}/{self.total} runs{failed}, {rate:.0f} runs/min, elapsed {_clock(elapsed)}, "
                f"remaining {_clock(eta) if self.done < self.total else '0:00'}")

    def show(self, force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if not force and now - self.last < self.interval:
            return
        self.last = now
        line = self.text()
        if self.tty:
            self.stream.write("\r" + line.ljust(self.width))
            self.width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def update(self, record: Mapping[str, Any]) -> None:
        self.done += 1
        self.new += 1
        self.failed += record["status"] != "ok"
        self.show(force=self.done == self.total)

    def close(self) -> None:
        if self.stream is not None and self.tty and self.width:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------------- running
@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    path : Path
        The sweep file.
    n_samples : int
        Samples asked for (random and corners).
    n_skipped : int
        Of those, already in the file (resumed).
    counts : dict
        This run's samples by status.
    elapsed_s : float
        Wall time of the call, cluster start-up included.
    run_s : float
        From the first run submitted to the last result (start-up, FMU
        loading and the workers' warm-up excluded).
    workers : int
        Worker threads used (0: in this process).
    where : str
        "in-process", "LocalCluster" or the scheduler's address.
    """

    path: Path
    n_samples: int
    n_skipped: int
    counts: dict[str, int]
    elapsed_s: float
    run_s: float
    workers: int
    where: str

    @property
    def n_run(self) -> int:
        """Samples run by this call."""
        return sum(self.counts.values())

    @property
    def runs_per_min(self) -> float:
        """This call's throughput over :attr:`run_s`."""
        return self.n_run / self.run_s * 60.0 if self.run_s > 0 else 0.0

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``format()`` is the old name)."""
        return self.format()

    def __str__(self) -> str:
        return self.to_text()

    def to_pandas(self):
        """The sweep file's records (plant and metrics flattened) as a pandas DataFrame (pandas optional)."""
        from softseg.design.plotting import sweep_rows, to_frame

        return to_frame(sweep_rows(read_sweep(self.path).records))

    def plot(self, fig=None):
        """NP and MPO over the file's ok runs (:func:`softseg.design.plotting.plot_sweep`)."""
        from softseg.design.plotting import plot_sweep

        return plot_sweep(read_sweep(self.path).records, fig=fig)

    def format(self) -> str:
        """One line for the command line."""
        counts = ", ".join(f"{self.counts.get(s, 0)} {s}" for s in STATUSES)
        skipped = f"; {self.n_skipped} already in the file" if self.n_skipped else ""
        where = self.where if not self.workers else f"{self.where}, {self.workers} workers"
        return (f"{self.path}: ran {self.n_run} of {self.n_samples} samples ({counts}){skipped} in "
                f"{self.elapsed_s:.1f} s ({where}; {self.runs_per_min:.0f} runs/min once started)")


def _default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _fmu_blob(fmu: str | os.PathLike | None, sim) -> _FmuBlob:
    from softseg.plant_fmu.build import resolve_fmu

    path = Path(sim.fmu_path) if sim is not None else resolve_fmu(fmu)
    data = path.read_bytes()
    return _FmuBlob(str(path.resolve()), hashlib.sha256(data).hexdigest(), data)


def _run_serial(job: _Job, pending: Sequence[Sample], blob: _FmuBlob, sim, on_record: Callable) -> None:
    from softseg.design.cosim import CoSimulation

    own = sim is None
    sim = sim if sim is not None else CoSimulation(blob.path)
    try:
        for s in pending:
            on_record(_run_one(job, s, sim, "in-process"))
    finally:
        if own:
            _dispose(sim)


def _batches(items: Sequence[Sample], threads: int, size: int | None) -> list[list[Sample]]:
    """Fixed `size`, or guided: remaining / (2 threads), at most _MAX_BATCH, so the last tasks are short."""
    out, i = [], 0
    while i < len(items):
        n = size or max(1, min(_MAX_BATCH, math.ceil((len(items) - i) / (2 * threads))))
        out.append(list(items[i:i + n]))
        i += n
    return out


@contextlib.contextmanager
def _dask_client(workers: int | None, scheduler: str | None, client, dashboard: Callable | None = None):
    """The client to use: the caller's, one connected to `scheduler`, or a LocalCluster's (closed afterwards).

    ``dashboard``: the LocalCluster serves Dask's dashboard on 127.0.0.1 (a free port) and its URL is passed to
    this callable (a given scheduler's or client's dashboard, if it has one, likewise).
    """
    if client is not None:
        if dashboard is not None:
            dashboard(getattr(client, "dashboard_link", None) or "no dashboard")
        yield client, str(getattr(getattr(client, "scheduler", None), "address", None) or "client")
        return
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            c = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise SoftsegError(f"{scheduler}: cannot reach the Dask scheduler ({_one_line(exc)})") from None
        with c:
            if dashboard is not None:
                dashboard(c.dashboard_link or "no dashboard")
            yield c, scheduler
        return
    import dask

    # processes, one thread each: the runs are pure Python holding the GIL.  Dask's statistical profiler
    # samples every worker thread's stack each 10 ms, which costs these Python-bound runs 10-15 %: off.
    # Ctrl-C reaches the whole process group: the workers ignore it and this process closes the cluster
    # (otherwise every worker prints its own KeyboardInterrupt traceback).
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address="127.0.0.1:0" if dashboard is not None else None,
                               preload=["import signal; signal.signal(signal.SIGINT, signal.SIG_IGN)"])
    with cluster, Client(cluster) as c:
        if dashboard is not None:
            dashboard(c.dashboard_link)
        yield c, "LocalCluster"


def _preflight(client, job, blob) -> None:
    """Load the FMU on every worker before any run: a worker that cannot fails the sweep in one line."""
    from softseg import __version__

    nthreads = client.nthreads()
    futures = {addr: client.submit(_prepare_worker, job, blob, workers=[addr], allow_other_workers=False, pure=False)
               for addr in nthreads}
    for addr, fut in futures.items():
        try:
            info = fut.result(timeout=300)
        except Exception as exc:  # whatever it is, the user needs it on one line
            raise SoftsegError(f"Dask worker {addr} cannot run the sweep ({_one_line(f'{type(exc).__name__}: {exc}')})"
                               f"; {_NEEDS}") from None
        if info["softseg"] != __version__:
            raise SoftsegError(f"Dask worker {addr} runs softseg {info['softseg']}, this client {__version__}: "
                               f"install the same version on every worker")


def _run_dask(job: _Job, pending: Sequence[Sample], blob: _FmuBlob, on_record: Callable, *, workers: int | None,
              scheduler: str | None, client, batch_size: int | None, started: Callable,
              dashboard: Callable | None = None) -> tuple[int, str]:
    from distributed import KilledWorker, as_completed

    with _dask_client(workers, scheduler, client, dashboard) as (c, where):
        try:
            c.wait_for_workers(1, timeout=120)
        except TimeoutError:
            raise SoftsegError(f"{where}: no Dask worker joined within 120 s (start some with "
                               f"`dask worker {where}`)") from None
        threads = sum(c.nthreads().values())
        # shared by every task, sent once and fetched by each worker once, not once per batch.  As tasks, not
        # scattered data: the scheduler can recompute them if the workers holding them die.
        try:
            job_f = c.submit(_given, job, pure=False)
            blob_f = c.submit(_given, blob, pure=False)
        except Exception as exc:  # e.g. an object that does not pickle
            raise SoftsegError(f"{where}: cannot send the sweep to the Dask workers ({_one_line(exc)}); "
                               f"{_NEEDS}") from None
        _preflight(c, job_f, blob_f)
        started()
        futures: dict = {}       # future -> its samples
        alone: set = set()       # futures of samples run one at a time after a worker died
        suspects: deque[Sample] = deque()

        def submit(batch: list[Sample], isolated: bool = False):
            fut = c.submit(_run_batch, job_f, blob_f, batch, pure=False)
            futures[fut] = batch
            if isolated:
                alone.add(fut)
            return fut

        queue = as_completed([submit(b) for b in _batches(pending, threads, batch_size)])

        def next_suspect() -> None:
            # one at a time: a worker that dies then died of that sample, not of a neighbour in its queue
            if suspects and not alone:
                queue.add(submit([suspects.popleft()], isolated=True))

        try:
            for fut in queue:
                batch = futures.pop(fut)
                was_alone = fut in alone
                alone.discard(fut)
                try:
                    records = fut.result()
                except KilledWorker as exc:
                    if not was_alone:  # which sample of the batch kills workers? rerun them one by one
                        suspects.extend(batch)
                        next_suspect()
                        continue
                    records = [_record(batch[0], "error", None, _one_line(f"the Dask worker running this sample "
                                                                          f"alone died ({type(exc).__name__}: "
                                                                          f"{exc})"), None, "")]
                except (Exception, asyncio.CancelledError) as exc:
                    # lost scheduler, cancelled tasks ...: not the sample's fault, so not recorded as done
                    raise SoftsegError(f"the sweep stopped after {type(exc).__name__}: {_one_line(exc)}; the "
                                       f"finished samples are in the file: run the same command to continue"
                                       ) from None
                for r in records:
                    on_record(r)
                next_suspect()
        finally:
            if futures:
                c.cancel(list(futures))
    return threads, where


def run_sweep(controller: str, scenario: str | os.PathLike | Scenario, out: str | os.PathLike | None = None, *,
              samples: int = 100, corners: bool = False, seed: int = 0,
              gains: str | os.PathLike | Gains | None = None, params: str | os.PathLike | None = None,
              nominal: Parameters | None = None, bounds: Bounds | None = None, observer_input: str | None = None,
              box=None, workers: int | None = None, scheduler: str | None = None, client=None,
              fmu: str | os.PathLike | None = None, batch_size: int | None = None,
              progress: bool | TextIO | None = True, sim=None, overwrite: bool = False,
              dashboard: Callable[[str], None] | None = None) -> SweepResult:
    """Run a scenario on plants drawn from the uncertainty box and stream the results to a JSON-lines file.

    Samples already in `out` (same sweep) are skipped: run the same call again
    to continue an interrupted sweep.

    Parameters
    ----------
    controller : {"smc", "smcndo", "smcwndos"}
    scenario : "free", "object", a scenario TOML path or a Scenario
    out : path, optional
        The JSON-lines file (default :func:`default_sweep_path`).
    samples : int
        Random plants, >= 0 (module docstring: how they are drawn).
    corners : bool
        Also the box's eight corners.
    seed : int
        Seed of the draw, >= 0.
    gains : controller.toml path or Gains, optional
    params : params.toml path, optional
        Nominal plant and bounds from ``softseg identify`` (default: the
        documented plant and the draft's bounds).
    nominal, bounds : Parameters, Bounds, optional
        Override the box's centre and half-widths.
    observer_input : {"commanded", "applied"}, optional
    box : softseg.design.box.Box, optional
        The declared box (:func:`softseg.design.box.load_box`): its centre and half-widths.
    workers : int, optional
        0: in this process, no Dask.  N >= 1: a LocalCluster of N
        single-threaded worker processes.  Default: one per core (or, with
        `scheduler` / `client`, the cluster's workers).
    scheduler : str, optional
        Address of an existing Dask scheduler, e.g. ``"tcp://host:8786"``.
    client : distributed.Client, optional
        An existing client to submit to.
    fmu : path, optional
        The segment FMU (default: built, cached, in the user cache folder).
    batch_size : int, optional
        Runs per Dask task (default: guided, up to 16).
    progress : bool or text stream
        Progress line on stderr (True), on the given stream, or none.
    sim : CoSimulation, optional
        With ``workers=0``: run on this co-simulation master (its FMU).
    overwrite : bool
        Start the file afresh instead of resuming it.
    dashboard : callable, optional
        Serve Dask's dashboard (the LocalCluster's on 127.0.0.1, a free port; needs Bokeh) and call this
        with its URL once the cluster is up.  Refused with ``workers=0`` (no Dask).

    Returns
    -------
    SweepResult

    Raises
    ------
    SoftsegError
        Bad input, before any run: unknown controller, unreadable or invalid
        scenario, gains or params file, negative samples, seed or workers,
        `workers` with `scheduler`, nothing to run, an existing file from a
        different sweep or a folder as `out`, an unreachable scheduler or a
        worker that cannot load the FMU.  Runs that fail do not raise: they are
        recorded (module docstring).

    Examples
    --------
    >>> r = run_sweep("smcwndos", "object", "sweep.jsonl", samples=50, corners=True, workers=2)  # doctest: +SKIP
    >>> r.counts, round(r.runs_per_min)                                                       # doctest: +SKIP
    """
    t_start = time.perf_counter()
    spec = SweepSpec.create(controller, scenario, gains=gains, params=params, nominal=nominal, bounds=bounds,
                            seed=seed, observer_input=observer_input, box=box)
    todo = spec.samples(samples, corners)
    if not todo:
        raise SoftsegError("nothing to run: samples = 0 and no corners")
    if scheduler is not None and client is not None:
        raise SoftsegError("give a scheduler address or a client, not both")
    if workers is not None:
        workers = _check_int(workers, "workers", 0)
        if scheduler is not None or client is not None:
            raise SoftsegError("--workers is for this machine (a LocalCluster, or 0 for in-process): drop it with "
                               "--scheduler, the cluster has its own workers")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise SoftsegError(f"scheduler = {scheduler!r} must be an address such as tcp://host:8786")
    if batch_size is not None:
        batch_size = _check_int(batch_size, "batch size", 1)
    use_dask = scheduler is not None or client is not None or workers != 0
    if sim is not None and use_dask:
        raise SoftsegError("a CoSimulation (sim=) runs in this process: use workers=0 with it")
    if dashboard is not None:
        if not use_dask:
            raise SoftsegError("--dashboard is Dask's: drop --serial / --workers 0")
        import importlib.util

        if importlib.util.find_spec("bokeh") is None:   # Dask would start without a dashboard and say nothing
            raise SoftsegError("the Dask dashboard (--dashboard) needs Bokeh: pip install 'softseg[live]'")
    if workers is None and not (scheduler is not None or client is not None):
        workers = _default_workers()
    path = Path(out) if out is not None else default_sweep_path(spec)
    stream = sys.stderr if progress is True else (progress or None)

    sink = _Sink(path, overwrite)
    failed = True
    try:
        header = spec.header(None)
        sink.check(header, [k for k in IDENTITY_KEYS if k != "fmu_sha256"])  # before building anything
        blob = _fmu_blob(fmu, sim)
        header["fmu_sha256"] = blob.sha256
        sink.check(header)
        sink.begin(header)
        pending = [s for s in todo if s.id not in sink.done]
        counts = dict.fromkeys(STATUSES, 0)
        n_skipped = len(todo) - len(pending)
        bar = _Progress(stream, len(todo), n_skipped)
        # corners that cannot do the task: recorded with the reason, not run, counted apart (never silently)
        infeasible = infeasible_corners(spec, pending)
        for s in pending:
            if s.id in infeasible:
                rec = _record(s, "infeasible", None, infeasible[s.id], 0.0, "not run")
                sink.write(rec)
                counts["infeasible"] += 1
        pending = [s for s in pending if s.id not in infeasible]
        bar.done += len(infeasible)
        marks = {"start": time.perf_counter(), "end": None}

        def on_record(rec: dict) -> None:
            sink.write(rec)
            counts[rec["status"]] += 1
            marks["end"] = time.perf_counter()
            bar.update(rec)

        def started() -> None:
            marks["start"] = time.perf_counter()
            bar.t0 = marks["start"]  # the rate shown is the runs', not the cluster start-up's

        threads, where = 0, "in-process"
        if pending:
            bar.show(force=True)
            job = _Job.of(spec)
            try:
                if not use_dask:
                    _run_serial(job, pending, blob, sim, on_record)
                else:
                    threads, where = _run_dask(job, pending, blob, on_record, workers=workers, scheduler=scheduler,
                                               client=client, batch_size=batch_size, started=started,
                                               dashboard=dashboard)
            finally:
                bar.close()
        failed = False
    finally:
        sink.close(failed)
    run_s = (marks["end"] - marks["start"]) if marks["end"] is not None else 0.0
    return SweepResult(path, len(todo), n_skipped, counts, time.perf_counter() - t_start, run_s,
                       threads, where)


# --------------------------------------------------------------------------- summary
@dataclass(frozen=True)
class MetricSummary:
    """Percentiles and worst case of one metric over the "ok" samples.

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
        Over the "ok" samples; failed samples are counted and listed.

    Examples
    --------
    >>> s = summarize("sweep.jsonl")                   # doctest: +SKIP
    >>> s.metrics["mpo_deg"].p95, s.metrics["mpo_deg"].worst_id   # doctest: +SKIP
    >>> print(s.format())                              # doctest: +SKIP
    """
    if isinstance(source, str | os.PathLike):
        source = read_sweep(source)
    if isinstance(source, SweepFile):
        path, header, records, n_cut = source.path, source.header, source.records, source.n_cut
    else:
        path, header, records, n_cut = None, None, sorted(source, key=_order), 0
    counts = dict.fromkeys(STATUSES, 0)
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    ok = [r for r in records if r["status"] == "ok"]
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
