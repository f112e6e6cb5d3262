"""Running the operating envelope: every case of :mod:`.envelope` on a box's plants, judged by the task
verdict, through the sweep library (Dask).

:func:`run_envelope` runs each case as one sweep (:func:`softseg.design.sweep.run_sweep`: its plants are the box's
nominal, the lab fabric, the box's corners and, if asked, random samples; a plant on which the case cannot be done
at all is recorded ``infeasible`` with the reason, not run), several cases at a time on one Dask client, and
returns an :class:`EnvelopeResult`: the runs, a pass/fail table per class with the worst case of each, and the
verdict (every run ``ok``, the infeasible counted apart).  docs/design.md, "The operating envelope".

Examples
--------
>>> from softseg.design.sweep.envelope_run import run_envelope
>>> from softseg.design.tuning.box import load_box
>>> result = run_envelope(None, load_box("draft"), workers=2)      # doctest: +SKIP
>>> print(result.table())                                          # doctest: +SKIP
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import json
import math
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softseg.design.simulation.scenario import PlantOverride, lab_fabric
from softseg.design.sweep import named_plants, read_sweep, run_sweep
from softseg.design.sweep.envelope import CLASSES, DEFAULT, Envelope
from softseg.design.tuning.box import Box
from softseg.errors import SoftsegError
from softseg.files import default_out
from softseg.realtime.gains import Gains, gains_hash, load_gains

__all__ = ["EnvelopeResult", "ClassSummary", "run_envelope", "default_envelope_dir", "local_client", "NOT_DONE"]

#: The statuses of a run that did not do its task (the envelope fails on any of them).
NOT_DONE = ("failed", "diverged", "error")
#: Cases run at once on one Dask client: enough to keep the workers busy past each case's last, short batch.
_CONCURRENT_CASES = 4


def default_envelope_dir() -> Path:
    """``./softseg-out/envelope``."""
    return default_out("envelope")


@dataclass
class ClassSummary:
    """One class of the envelope: its runs by status and its worst case."""

    klass: str
    what: str
    n_cases: int
    counts: dict[str, int]
    worst: dict[str, Any] | None          # the run that came nearest to failing (or the first that did)
    failures: list[dict] = field(default_factory=list)
    infeasible: list[dict] = field(default_factory=list)

    @property
    def n_judged(self) -> int:
        return sum(v for k, v in self.counts.items() if k != "infeasible")

    @property
    def ok(self) -> bool:
        return not any(self.counts.get(s, 0) for s in NOT_DONE)


def _worst(records: list[dict]) -> dict[str, Any] | None:
    """The run of a class to show: its first failure, else the one with the largest RMSE."""
    bad = [r for r in records if r["status"] in NOT_DONE]
    if bad:
        return bad[0]
    done = [r for r in records if r["status"] == "ok" and (r.get("metrics") or {}).get("rmse_deg") is not None]
    return max(done, key=lambda r: r["metrics"]["rmse_deg"]) if done else None


@dataclass
class EnvelopeResult:
    """What :func:`run_envelope` ran and found.

    Attributes
    ----------
    records : list of dict
        One per (case, plant): the sweep's record (``id`` the plant, ``status``, ``error``, ``metrics``, ``k``,
        ``d``, ``alpha``) with ``klass`` and ``case``.
    classes : list of ClassSummary
        In the order of :data:`softseg.design.sweep.envelope.CLASSES`.
    envelope : Envelope
    box : Box
    gains_sha256 : str
    elapsed_s : float
    out_dir : Path or None
        Where the per-case sweep files are (None: a temporary folder, gone).
    """

    records: list[dict]
    classes: list[ClassSummary]
    envelope: Envelope
    box: Box
    gains_sha256: str
    elapsed_s: float
    out_dir: Path | None = None

    @property
    def ok(self) -> bool:
        """Every judged run did its task (infeasible cases are counted apart, neither pass nor failure)."""
        return all(c.ok for c in self.classes)

    @property
    def failures(self) -> list[dict]:
        """The runs that did not do their task, in class order."""
        return [f for c in self.classes for f in c.failures]

    @property
    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for c in self.classes:
            for k, v in c.counts.items():
                out[k] = out.get(k, 0) + v
        return out

    def summary(self) -> str:
        """One line: runs, what failed, what was infeasible, the verdict."""
        n = self.counts
        judged = sum(v for k, v in n.items() if k != "infeasible")
        bad = sum(n.get(s, 0) for s in NOT_DONE)
        verdict = "every run did its task" if not bad else f"{bad} of {judged} runs did not do their task"
        infeasible = f", {n.get('infeasible', 0)} infeasible (not run, counted apart)" if n.get("infeasible") else ""
        return (f"envelope: {len(self.classes)} classes, {sum(c.n_cases for c in self.classes)} cases, {judged} runs"
                f"{infeasible}: {verdict}")

    def table(self) -> str:
        """The pass/fail table per class with its worst case, then the failures."""
        head = ("class", "cases", "runs", "ok", "failed", "diverged", "infeasible", "verdict", "worst case")
        rows = []
        for c in self.classes:
            w = c.worst
            if w is None:
                worst = "-"
            elif w["status"] in NOT_DONE:
                worst = f"{w['case']} at {w['id']}: {w['status']}: {w.get('error') or ''}"
            else:
                worst = f"RMSE {w['metrics']['rmse_deg']:.3g} deg: {w['case']} at {w['id']}"
            rows.append((c.klass, str(c.n_cases), str(c.n_judged), str(c.counts.get("ok", 0)),
                         str(c.counts.get("failed", 0)), str(c.counts.get("diverged", 0) + c.counts.get("error", 0)),
                         str(c.counts.get("infeasible", 0)), "pass" if c.ok else "FAIL", worst[:110]))
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        lines = ["  ".join(x.ljust(w) if i in (0, 7, 8) else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths)))
                 for r in [head, *rows]]
        lines.insert(1, "  ".join("-" * w for w in widths))
        for f in self.failures[:20]:
            lines.append(f"  {f['status'].upper()}: {f['klass']}/{f['case']} at {f['id']} (k = {f['k']:.4g}, "
                         f"d = {f['d']:.4g}, alpha = {f['alpha']:.4g}): {f.get('error')}")
        if len(self.failures) > 20:
            lines.append(f"  ... and {len(self.failures) - 20} more (envelope.json)")
        for c in self.classes:
            for f in c.infeasible[:3]:
                lines.append(f"  infeasible: {c.klass}/{f['case']} at {f['id']}: {f.get('error')}")
        lines.append(self.summary())
        return "\n".join(lines)

    def to_text(self) -> str:
        """``str(result)``: :meth:`table`."""
        return self.table()

    def __str__(self) -> str:
        return self.table()

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the verdict, the classes and every run."""
        return {"ok": self.ok, "summary": self.summary(), "source": self.envelope.source,
                "box": self.box.as_dict(), "gains_sha256": self.gains_sha256, "elapsed_s": self.elapsed_s,
                "classes": [dataclasses.asdict(c) | {"ok": c.ok} for c in self.classes],
                "runs": self.records}

    def write(self, path: str | Path) -> Path:
        """Write :meth:`as_dict` as JSON (``envelope.json``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.as_dict(), indent=1, allow_nan=False, default=_json) + "\n")
        return path


def _json(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


def _summaries(envelope: Envelope, records: list[dict], cases) -> list[ClassSummary]:
    out = []
    for klass, what in CLASSES.items():
        names = [c.name for c in cases if c.klass == klass]
        if not names:
            continue
        recs = [r for r in records if r["klass"] == klass]
        counts: dict[str, int] = {}
        for r in recs:
            counts[r["status"]] = counts.get(r["status"], 0) + 1
        out.append(ClassSummary(klass, what, len(names), counts, _worst(recs),
                                [r for r in recs if r["status"] in NOT_DONE],
                                [r for r in recs if r["status"] == "infeasible"]))
    return out


@contextlib.contextmanager
def local_client(workers: int | None, client=None):
    """The Dask client to run on: the caller's, a LocalCluster's of ``workers`` single-threaded processes (None:
    one per core), or none (``workers = 0``: the runs go in this process).  The envelope's and the design's."""
    if client is not None or workers == 0:
        yield client
        return
    import os

    import dask
    from distributed import Client, LocalCluster

    n = workers or len(os.sched_getaffinity(0))
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster, Client(cluster) as c:
        yield c


def run_envelope(gains: Gains | str | Path | None, box: Box, envelope: Envelope | None = None, *,
                 controller: str = "smcwndos", fabric: PlantOverride | None | bool = True,
                 workers: int | None = None, client=None, sim=None, out_dir: str | Path | None = None,
                 progress: Callable[[str], None] | None = None, free_only: bool = False,
                 stop_early: bool = False, fmu: str | Path | None = None) -> EnvelopeResult:
    """Run every case of ``envelope`` on ``box``'s plants with ``gains`` and judge each run's task.

    Parameters
    ----------
    gains : Gains, controller.toml path or None
        None: the documented gains.
    box : Box
        Its nominal is the controller's model and a true plant; its corners (and ``envelope.plants.samples``
        random plants) the others.
    envelope : Envelope, optional
        Default :data:`softseg.design.sweep.envelope.DEFAULT`.
    controller : str
        The controller judged (the envelope is SMCWNDOS's; the others run without the mode rules).
    fabric : PlantOverride, True or False
        The lab fabric's ``[plant]`` table (True: the package's, ``examples/lab_fabric.toml``); False: none.
    workers, client, sim
        Dask: a client, or a LocalCluster of ``workers`` processes (None: one per core); ``workers = 0`` runs in
        this process (on ``sim``, a CoSimulation, when given).
    out_dir : path, optional
        Where the per-case sweep files go (``<class>/<scenario name>.jsonl``, the case's scenario name); default
        a temporary folder.
    progress : callable, optional
        Called with one line per finished case.
    free_only : bool
        Only the cases without a plate (what the thresholds are set from).
    stop_early : bool
        Start no further case once a run did not do its task (the design's cheap rejection; the cases with a plate
        first, where a detector fails first): the result then holds the cases run.
    fmu : path, optional
        The segment FMU (default: built and cached as ``softseg cosim`` does); with ``sim`` the simulation's own.

    Returns
    -------
    EnvelopeResult

    Raises
    ------
    SoftsegError
        Bad input (gains, box, envelope), before any run.  Runs that fail are recorded, never raised.
    """
    t0 = time.perf_counter()
    env = envelope or DEFAULT
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    fab = lab_fabric() if fabric is True else (fabric or None)
    cases = [c for c in env.cases() if not free_only or c.scenario.obstacle is None]
    if stop_early:
        cases.sort(key=lambda c: c.scenario.obstacle is None)     # stable: the plates first, in class order
    failed = threading.Event()
    named = named_plants(box.nominal, fab if env.plants.lab_fabric else None)
    if not env.plants.nominal:
        named = [s for s in named if s.id != "nominal"]
    if not (named or env.plants.corners or env.plants.samples):
        raise SoftsegError(f"{env.source}: [plants] leaves no plant to run on")
    with contextlib.ExitStack() as stack:
        root = Path(out_dir) if out_dir is not None else Path(stack.enter_context(
            tempfile.TemporaryDirectory(prefix="softseg-envelope-")))
        c = stack.enter_context(local_client(workers, client))

        def one(case):
            if failed.is_set():
                return []
            path = root / case.klass / f"{case.scenario.name}.jsonl"
            path.parent.mkdir(parents=True, exist_ok=True)
            kw: dict[str, Any] = dict(samples=env.plants.samples, corners=env.plants.corners, seed=env.plants.seed,
                                      gains=g, box=box, plants=named, progress=False, overwrite=True, fmu=fmu)
            if c is not None:
                kw["client"] = c
            else:
                kw.update(workers=0, sim=sim)
            run_sweep(controller, case.scenario, path, **kw)
            recs = [{**r, "klass": case.klass, "case": case.name} for r in read_sweep(path).records]
            if stop_early and any(r["status"] in NOT_DONE for r in recs):
                failed.set()
            if progress:
                bad = sum(r["status"] in NOT_DONE for r in recs)
                progress(f"{case.id}: {len(recs)} plants, " + (f"{bad} not done" if bad else "all done"))
            return recs

        if c is None:
            results = [one(case) for case in cases]
        else:
            with concurrent.futures.ThreadPoolExecutor(max_workers=_CONCURRENT_CASES) as pool:
                results = list(pool.map(one, cases))
    records = [r for recs in results for r in recs]
    cases = [c for c, recs in zip(cases, results) if recs]
    return EnvelopeResult(records, _summaries(env, records, cases), env, box, gains_hash(g),
                          time.perf_counter() - t0, None if out_dir is None else Path(out_dir))
