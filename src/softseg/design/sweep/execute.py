"""Running a sweep: one run on a worker (its FMU cached per thread), serial or on Dask, with progress.

Why one module of this size: the worker's side (the job, the per-thread FMU cache) and the driver's (serial,
Dask, progress, the result) exchange the same job records; one file keeps their format in one place.

Part of :mod:`softseg.design.sweep` (docs/sweeps.md says how workers get the FMU and what a killed worker leaves).
"""

from __future__ import annotations

import asyncio
import atexit
import contextlib
import dataclasses
import hashlib
import importlib.util
import math
import os
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from softseg import __version__
from softseg.design.localweb import LOCAL_HOSTS, free_tcp_port, guard_application
from softseg.design.plotting import plot_sweep, sweep_rows, to_frame
from softseg.design.simulation.cosim import CoSimulation, plant_parameters
from softseg.design.simulation.metrics import speed_bin_metrics
from softseg.design.simulation.scenario import Scenario
from softseg.design.sweep.sampling import IDENTITY_KEYS, STATUSES, Sample, SweepSpec, check_int, default_sweep_path
from softseg.design.sweep.store import Sink, read_sweep
from softseg.design.tuning.box import infeasible_reason
from softseg.errors import SoftsegError
from softseg.files import file_sha256
from softseg.plant_fmu import Parameters
from softseg.plant_fmu.build import resolve_fmu
from softseg.plant_fmu.limits import RANGES as PLANT_RANGES
from softseg.realtime.gains import Bounds, Gains

__all__ = ["SweepResult", "run_sweep", "sample_scenario", "infeasible_corners"]

_MAX_BATCH = 16          # runs per task: ~1.6 s of object-scenario work, small against Dask's ~1 ms per task
_NEEDS = "every Dask worker needs this softseg version and its dependencies installed (docs/sweeps.md)"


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
            "chatter_hz": chatter.get("frequency_hz"), "evidence_max_nm": m.get("evidence_max_nm"),
            "evidence_off_path_max_nm": m.get("evidence_off_path_max_nm"), "mismatch_excess": m.get("mismatch_excess"),
            **speed_bin_metrics(m.get("evidence_by_speed"))}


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
    run would have it); the rule is :func:`softseg.design.tuning.box.infeasible_reason` (static reach at p_max)."""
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
        elif m["status"] == "failed":  # the task verdict (simulation.verdict): the metrics stay, as evidence
            status, metrics, error = "failed", _reduce(m), _one_line("; ".join(m.get("failures") or ["failed"]))
        else:  # the divergence rule (softseg.design.simulation.metrics.divergence) or the FMU refused a step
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

    sim = _simulation(blob)
    return {"softseg": __version__, "python": platform.python_version(), "machine": platform.machine(),
            "fmu": str(sim.fmu_path)}


def _run_batch(job: _Job, blob: _FmuBlob, batch: Sequence[Sample]) -> list[dict[str, Any]]:
    """Dask task: run a batch of samples on this worker thread's CoSimulation; the records only."""
    sim, worker = _simulation(blob), _worker_name()
    return [_run_one(job, s, sim, worker) for s in batch]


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
        return to_frame(sweep_rows(read_sweep(self.path).records))

    def plot(self, fig=None):
        """NP and MPO over the file's ok runs (:func:`softseg.design.plotting.plot_sweep`)."""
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
    path = Path(sim.fmu_path) if sim is not None else resolve_fmu(fmu)
    data = path.read_bytes()
    return _FmuBlob(str(path.resolve()), hashlib.sha256(data).hexdigest(), data)


def _run_serial(job: _Job, pending: Sequence[Sample], blob: _FmuBlob, sim, on_record: Callable) -> None:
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
    settings: dict[str, Any] = {"distributed.worker.profile.enabled": False}
    address = None
    if dashboard is not None:   # its websocket takes these origins only (Dask's default is any: "*")
        port = free_tcp_port()
        address = f"127.0.0.1:{port}"
        settings["distributed.scheduler.dashboard.bokeh-application.allow_websocket_origin"] = [
            f"{h}:{port}" for h in LOCAL_HOSTS]
    with dask.config.set(settings):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=address,
                               preload=["import signal; signal.signal(signal.SIGINT, signal.SIG_IGN)"])
    if dashboard is not None:   # and its pages answer to local names only (DNS rebinding: softseg.design.localweb)
        guard_application(cluster.scheduler.http_application, LOCAL_HOSTS)
    with cluster, Client(cluster) as c:
        if dashboard is not None:
            dashboard(c.dashboard_link)
        yield c, "LocalCluster"


def _preflight(client, job, blob) -> None:
    """Load the FMU on every worker before any run: a worker that cannot fails the sweep in one line."""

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
              dashboard: Callable[[str], None] | None = None, plants: Sequence[Sample] = ()) -> SweepResult:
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
    box : softseg.design.tuning.box.Box, optional
        The declared box (:func:`softseg.design.tuning.box.load_box`): its centre and half-widths.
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
    plants : sequence of Sample, optional
        Named plants to run before the box's corners and samples (:func:`softseg.design.sweep.named_plants`:
        the nominal, the lab fabric), judged for feasibility as the corners are.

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
    todo = spec.samples(samples, corners, plants)
    if not todo:
        raise SoftsegError("nothing to run: samples = 0, no corners and no named plants")
    if scheduler is not None and client is not None:
        raise SoftsegError("give a scheduler address or a client, not both")
    for s in todo:   # before any run: a box that reached alpha > 10 made every sample an error, and exit 0
        for key in ("k", "d", "alpha"):
            PLANT_RANGES[key].check(getattr(s, key), f"box: sample {s.id}: {key}")
    if workers is not None:
        workers = check_int(workers, "workers", 0)
        if scheduler is not None or client is not None:
            raise SoftsegError("--workers is for this machine (a LocalCluster, or 0 for in-process): drop it with "
                               "--scheduler, the cluster has its own workers")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise SoftsegError(f"scheduler = {scheduler!r} must be an address such as tcp://host:8786")
    if batch_size is not None:
        batch_size = check_int(batch_size, "batch size", 1)
    use_dask = scheduler is not None or client is not None or workers != 0
    if sim is not None and use_dask:
        raise SoftsegError("a CoSimulation (sim=) runs in this process: use workers=0 with it")
    if dashboard is not None:
        if not use_dask:
            raise SoftsegError("--dashboard is Dask's: drop --serial / --workers 0")
        if importlib.util.find_spec("bokeh") is None:   # Dask would start without a dashboard and say nothing
            raise SoftsegError("the Dask dashboard (--dashboard) needs Bokeh: pip install 'softseg[live]'")
    if workers is None and not (scheduler is not None or client is not None):
        workers = _default_workers()
    path = Path(out) if out is not None else default_sweep_path(spec)
    stream = sys.stderr if progress is True else (progress or None)

    sink = Sink(path, overwrite)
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
