"""Nonlinear verification of a gain set over a declared box: the acceptance criteria of `softseg design`.

:func:`verify_gains` co-simulates the gains on the nominal plant, the box's feasible corners, ``n_samples``
plants drawn from the box and the lab-fabric plant, on the ``free`` and ``object`` scenarios, and judges every
run against the :class:`Criteria` (:func:`judge_plant`; the NP baselines: :func:`np_baselines`).  The plants,
the runs and every criterion with its default: docs/design.md, "Verification: the acceptance criteria".

Examples
--------
>>> from softseg.design.tuning.verify import Criteria, judge_plant
>>> runs = {("object", "smc"): {"status": "ok", "np": 0.99}, ("object", "smcndo"): {"status": "ok", "np": 0.97},
...         ("object", "smcwndos"): {"status": "ok", "np": 0.30, "mpo_deg": 0.04, "detection_delay_s": 0.4,
...                                  "recovered_s": 24.0}, ("free", "smcwndos"): {"status": "ok", "rmse_deg": 0.1,
...                                  "contact_detected_s": None}}
>>> [f["criterion"] for f in judge_plant("nominal", runs, Criteria(), remove_at_s=22.0)]
[]
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softseg.design.simulation.cosim import CoSimulation
from softseg.design.simulation.scenario import (
    LAB_FABRIC_FILE,
    PlantOverride,
    Scenario,
    lab_fabric,
    load_plant_file,
    load_scenario,
)
from softseg.design.sweep import named_plants, read_sweep, run_sweep
from softseg.design.sweep.envelope import DEFAULT as DEFAULT_ENVELOPE
from softseg.design.sweep.envelope import Envelope
from softseg.design.sweep.envelope_run import EnvelopeResult, run_envelope
from softseg.design.tuning.box import Box, infeasible_reason
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Gains

__all__ = ["Criteria", "Verification", "verify_gains", "judge_plant", "np_baselines", "diverged_baselines",
           "failed_baselines",
           "command_noise",
           "lab_fabric_plant", "VERIFY_RUNS", "LAB_FABRIC"]

#: The statuses of a run that ended with a finite trace, whose metrics the criteria can read.
_RAN = ("ok", "failed")
#: The runs every verified plant gets: (scenario, label, controller, observer input).
VERIFY_RUNS = (("free", "smcwndos", "smcwndos", None), ("object", "smc", "smc", None),
               ("object", "smcndo", "smcndo", "commanded"), ("object", "smcwndos", "smcwndos", None))
#: The lab-fabric plant file, shipped with the package (a copy of examples/lab_fabric.toml; docs/model.md
#: "Unmodelled fabric effects").
LAB_FABRIC = LAB_FABRIC_FILE


@dataclass(frozen=True)
class Criteria:
    """The acceptance criteria (the spec file's keys of the same names; docs/design.md)."""

    free_rmse_deg: float = 0.5       # free motion: RMS tracking error, SMCWNDOS
    detect_s: float = 1.0            # plate: contact detected within this of the touch
    np_ratio: float = 0.5            # plate: NP(SMCWNDOS) <= this x NP of each baseline that presses the plate
    presses_np: float = 0.8          # plate: SMC is a baseline where it presses, NP(SMC) >= this (SMCNDO always)
    mpo_deg: float = 0.5             # plate: overshoot after the removal
    recover_s: float = 10.0          # plate: back within 0.5 deg of the path within this of the removal
    command_noise_psi: float = 0.5   # RMS of the command's noise per chamber at the scenario's sensor noise


def lab_fabric_plant(path: str | os.PathLike | None = None) -> PlantOverride | None:
    """The lab-fabric plant: the ``[plant]`` table of the package's lab fabric (:data:`LAB_FABRIC`) or of
    the plant file ``path``."""
    return lab_fabric() if path is None else load_plant_file(path)


@dataclass
class Verification:
    """What the co-simulated verification ran and found.

    Attributes
    ----------
    runs : list of dict
        One per (plant, scenario, controller): ``plant``, ``scenario``, ``controller``, ``k``, ``d``,
        ``alpha``, ``status`` and the sweep's metrics (:data:`softseg.design.sweep.METRICS`).
    failures : list of dict
        One per failed criterion: ``plant``, ``scenario``, ``controller``, ``criterion``, ``value``,
        ``limit``, ``status`` ("failed" or "diverged") and ``error`` (one line).
    baseline_divergences : list of dict
        The baseline runs (SMC, SMCNDO) that diverged, shaped like ``failures``: reported, not criteria.
    excluded : dict of str to str
        Plants left out because the task is infeasible there, with the reason.
    command_noise_psi : list of float
        The nominal plant's command noise per chamber [psi RMS].
    n_plants : int
        Plants verified (excluded ones not counted).
    lab_fabric : bool
        Whether the lab-fabric plant was among them.
    """

    runs: list[dict] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)
    baseline_divergences: list[dict] = field(default_factory=list)
    baseline_failures: list[dict] = field(default_factory=list)
    excluded: dict[str, str] = field(default_factory=dict)
    command_noise_psi: list[float] = field(default_factory=list)
    n_plants: int = 0
    lab_fabric: bool = False
    envelope: EnvelopeResult | None = None

    @property
    def ok(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        """One line: plants, runs, exclusions, the envelope and failures."""
        parts = [f"{self.n_plants} plants x {len(VERIFY_RUNS)} runs ({len(self.runs)} runs)"]
        if self.excluded:
            parts.append(f"{len(self.excluded)} excluded as infeasible")
        if self.envelope is not None:
            n = self.envelope.counts
            judged = sum(v for k, v in n.items() if k != "infeasible")
            parts.append(f"the envelope's {judged} runs" + (f" ({n['infeasible']} infeasible apart)"
                                                              if n.get("infeasible") else ""))
        parts.append(f"{len(self.failures)} failed criteria" if self.failures else "every criterion met")
        for what, items in (("diverged", self.baseline_divergences), ("failed the task", self.baseline_failures)):
            if items:
                b = items[0]
                parts.append(f"{len(items)} baseline run(s) {what}, not a criterion (e.g. "
                             f"{b['controller']} at {b['plant']} on {b['scenario']})")
        return ", ".join(parts)


def _fail(plant, scenario, controller, criterion, value, limit, status="failed", error=None) -> dict:
    if error is None:
        v = "none" if value is None else f"{value:.4g}"
        error = f"{criterion}: {v} against {limit}"
    return {"plant": plant, "scenario": scenario, "controller": controller, "criterion": criterion,
            "value": value, "limit": limit, "status": status, "error": error}


def judge_plant(plant: str, runs: dict, criteria: Criteria, remove_at_s: float,
                free_ok: bool = True, object_ok: bool = True) -> list[dict]:
    """The failed criteria of one plant's runs ``{(scenario, label): metrics with status}`` (see module)."""
    out = []
    for (sc, label), m in runs.items():
        # the gains designed are SMCWNDOS's: its runs must do their task and not diverge; a baseline's
        # divergence or failed task (SMC with the draft's eq 14 gain, SMCNDO winding up against the plate) is
        # the baseline's, reported by diverged_baselines, not a criterion (docs/design.md, "The NP baselines")
        if label != "smcwndos":
            continue
        if m.get("status") == "diverged":
            out.append(_fail(plant, sc, label, "no divergence", None, "ok", "diverged",
                             f"{label} on {sc} diverged ({m.get('error') or m.get('diverged_reason')})"))
        elif m.get("status") == "failed":
            out.append(_fail(plant, sc, label, "task done", None, "ok", "failed",
                             f"{label} on {sc} did not do its task ({m.get('error')})"))
    c = criteria
    f = runs.get(("free", "smcwndos"))
    if free_ok and f is not None and f.get("status") in _RAN:
        if not f["rmse_deg"] <= c.free_rmse_deg:
            out.append(_fail(plant, "free", "smcwndos", "free RMSE [deg]", f["rmse_deg"], f"<= {c.free_rmse_deg:g}"))
        if f.get("contact_detected_s") is not None:
            out.append(_fail(plant, "free", "smcwndos", "no false contact", f["contact_detected_s"], "never",
                             error=f"no false contact: SMCWNDOS left Normal at t = {f['contact_detected_s']:.3g} s "
                                   "in free motion"))
    w = runs.get(("object", "smcwndos"))
    if object_ok and w is not None and w.get("status") in _RAN:
        delay = w.get("detection_delay_s")
        if delay is None or not delay <= c.detect_s:
            out.append(_fail(plant, "object", "smcwndos", "detection delay [s]", delay, f"<= {c.detect_s:g}"))
        baselines = np_baselines(runs, c.presses_np)
        if w.get("np") is not None and not baselines:
            out.append(_fail(plant, "object", "smcwndos", "NP ratio", w["np"], "a baseline that ended ok",
                             error="NP ratio: no baseline (SMCNDO, or SMC where it presses) ended ok on this plant "
                                   "to compare NP(SMCWNDOS) with"))
        elif w.get("np") is not None:
            limit = c.np_ratio * min(baselines.values())
            if not w["np"] <= limit:
                names = ", ".join(f"NP({k.upper()})" for k in baselines)
                out.append(_fail(plant, "object", "smcwndos", "NP ratio", w["np"],
                                 f"<= {c.np_ratio:g} x min({names}) = {limit:.3g}"))
        if not (w.get("mpo_deg") is not None and w["mpo_deg"] <= c.mpo_deg):
            out.append(_fail(plant, "object", "smcwndos", "MPO [deg]", w.get("mpo_deg"), f"<= {c.mpo_deg:g}"))
        rec = w.get("recovered_s")
        back = None if rec is None else rec - remove_at_s
        if back is None or not back <= c.recover_s:
            out.append(_fail(plant, "object", "smcwndos", "back within 0.5 deg after removal [s]", back,
                             f"<= {c.recover_s:g}"))
    return out


def np_baselines(runs: dict, presses_np: float = 0.8) -> dict[str, float]:
    """The NPs SMCWNDOS's push is compared with on one plant: SMCNDO's, and SMC's where SMC presses the plate.

    The draft's claim is a significant reduction against controllers that push the plate near the limit.
    SMCNDO does everywhere (its observer winds up against the plate); SMC pushes by its switching gain eta,
    which eq 14 takes from the declared box, so over a narrow (identified) box SMC no longer presses
    (NP ~ 0.4) and is not a baseline there: NP(SMC) >= ``presses_np`` decides (docs/design.md, "Verification").
    Only runs that ended ok count (a diverged baseline is reported by :func:`diverged_baselines`); empty when
    none does, and then the NP ratio fails for want of a comparison.
    """
    def np_of(name):
        r = runs.get(("object", name))
        return r["np"] if r is not None and r.get("status") in _RAN and r.get("np") is not None else None

    ndo, smc = np_of("smcndo"), np_of("smc")
    out = {} if smc is None or smc < presses_np else {"smc": smc}
    if ndo is not None:
        out["smcndo"] = ndo
    return out


def diverged_baselines(plant: str, runs: dict) -> list[dict]:
    """The baseline runs (SMC, SMCNDO) of one plant that diverged, in the shape of a failure, with criterion
    ``"baseline diverged (reported, not a criterion)"``: what the draft's comparison controllers do there."""
    return [_fail(plant, sc, label, "baseline diverged (reported, not a criterion)", None, "ok", "diverged",
                  f"{label} on {sc} diverged ({m.get('error') or m.get('diverged_reason')})")
            for (sc, label), m in runs.items() if label != "smcwndos" and m.get("status") == "diverged"]


def failed_baselines(plant: str, runs: dict) -> list[dict]:
    """The baseline runs (SMC, SMCNDO) of one plant that ran to the end without doing their task (SMCNDO's
    overshoot after the plate, the draft's own result), shaped like a failure: reported, not a criterion."""
    return [_fail(plant, sc, label, "baseline task failed (reported, not a criterion)", None, "ok", "failed",
                  f"{label} on {sc} did not do its task ({m.get('error')})")
            for (sc, label), m in runs.items() if label != "smcwndos" and m.get("status") == "failed"]


#: The command noise is measured over the first this many seconds of the scenario: the rise and most of the
#: hold, where the law sits inside its boundary layer and the noise passes linearly (a longer run changes it
#: by the noise's sampling scatter only).
NOISE_WINDOW_S = 20.0


def command_noise(gains: Gains, nominal: Parameters, sim, scenario: Scenario | None = None,
                  controller: str = "smcwndos", settle_s: float = 1.0) -> list[float]:
    """RMS [psi] per chamber of the pressure command's noise: the run with the scenario's sensor noise minus
    the same run with a noise-free sensor (same latency), from ``settle_s`` to :data:`NOISE_WINDOW_S`."""
    sc = scenario or load_scenario("free")
    sc = dataclasses.replace(sc, duration_s=min(sc.duration_s, NOISE_WINDOW_S))
    quiet = dataclasses.replace(sc, sensor=dataclasses.replace(sc.sensor, noise_deg=0.0))
    noisy_t = sim.run(controller, sc, gains, nominal=nominal).trace
    quiet_t = sim.run(controller, quiet, gains, nominal=nominal).trace
    n = min(len(noisy_t["t_s"]), len(quiet_t["t_s"]))
    sel = noisy_t["t_s"][:n] >= settle_s
    return [float(np.sqrt(np.mean((noisy_t[f"p_cmd_{i}_psi"][:n][sel] - quiet_t[f"p_cmd_{i}_psi"][:n][sel]) ** 2)))
            for i in (1, 2, 3)]


def _flat(rec_metrics: dict | None) -> dict:
    return dict(rec_metrics or {})


def _run_here(sim, gains, nominal, scenario, plant: PlantOverride, label, controller, observer) -> dict:
    sc = dataclasses.replace(scenario, plant=plant)
    try:
        res = sim.run(controller, sc, gains, nominal=nominal, observer_input=observer)
    except SoftsegError as exc:   # the FMU refused to initialise on this plant
        return {"status": "diverged", "error": " ".join(str(exc).split())}
    m = res.metrics
    onset, det = m["contact_onset_s"], m["contact_detected_s"]
    return {"status": res.status, "error": res.diverged_reason or ("; ".join(res.failures) or None),
            "np": m["np"], "mpo_deg": m["mpo_deg"],
            "rmse_deg": m["rmse_deg"], "max_pressure_psi": m["max_pressure_psi"],
            "saturation_fraction": m["saturation_fraction"], "contact_onset_s": onset, "contact_detected_s": det,
            "detection_delay_s": None if onset is None or det is None else det - onset,
            "recovered_s": m["recovered_s"], "chatter_deg": m["chatter"]["amplitude_deg"],
            "chatter_hz": m["chatter"]["frequency_hz"]}


def _sweeps(gains, box, scenarios, named, n_samples, seed, client, sim, tmp: Path) -> dict[str, dict]:
    """Every run of :data:`VERIFY_RUNS` on the named plants, the box's corners and ``n_samples`` samples, through
    the sweep library (several at once on ``client``): ``{plant id: {"k", "d", "alpha", "runs": {(sc, label):
    metrics with status}}}``, infeasible runs as ``status = "infeasible"`` with the reason in ``error``."""
    def one(run):
        sc_name, label, controller, observer = run
        kw = dict(samples=n_samples, corners=True, seed=seed, gains=gains, box=box, plants=named,
                  observer_input=observer, progress=False, overwrite=True)
        kw.update(client=client) if client is not None else kw.update(workers=0, sim=sim)
        r = run_sweep(controller, scenarios[sc_name], tmp / f"{sc_name}_{label}.jsonl", **kw)
        return run, read_sweep(r.path).records

    if client is None:
        results = [one(run) for run in VERIFY_RUNS]
    else:
        with concurrent.futures.ThreadPoolExecutor(max_workers=len(VERIFY_RUNS)) as pool:
            results = list(pool.map(one, VERIFY_RUNS))
    plants: dict[str, dict] = {}
    for (sc_name, label, _, _), records in results:
        for rec in records:
            p = plants.setdefault(rec["id"], {"k": rec["k"], "d": rec["d"], "alpha": rec["alpha"], "runs": {}})
            p["runs"][sc_name, label] = {"status": rec["status"], "error": rec["error"], **_flat(rec["metrics"])}
    return plants


def verify_gains(gains: Gains, box: Box, criteria: Criteria | None = None, *, n_samples: int = 32, seed: int = 0,
                 fmu=None, sim=None, client=None, workers: int = 0, lab_fabric: PlantOverride | None | bool = True,
                 envelope: Envelope | None | bool = True, progress=None, stop_early: bool = False) -> Verification:
    """Co-simulate ``gains`` over ``box`` and judge every run against ``criteria`` and the task (module docstring).

    The draft's experiments (:data:`VERIFY_RUNS`) on the nominal plant, the lab fabric, the box's corners and
    ``n_samples`` plants drawn from it, judged against the :class:`Criteria`; then the operating envelope
    (:func:`softseg.design.sweep.envelope_run.run_envelope`) on the nominal, the lab fabric and the corners, where every
    SMCWNDOS run must do its task.  With ``stop_early`` (the search's cheap rejection) the nominal plant's runs
    go first, in this process, and a failure there ends the verification.

    Parameters
    ----------
    gains : Gains
        Every controller's gains (SMC's eta comes from ``gains.bounds``, eq 14).
    box : Box
        The declared box: its nominal is the controller's model and the centre of the draw.
    criteria : Criteria, optional
    n_samples : int
        Plants drawn uniformly from the box (:func:`softseg.design.sweep.box_samples`, ``seed``).
    fmu : path, optional
        The FMU (or ``sim``, a CoSimulation, for the in-process runs).
    client : distributed.Client, optional
        Run the sweeps on this Dask client; else ``workers`` (0: in this process).
    lab_fabric : PlantOverride, True or False
        The lab-fabric plant (True: :func:`lab_fabric_plant`; False: skip it).
    envelope : Envelope, True or False
        The operating envelope (True: the built-in :data:`softseg.design.sweep.envelope.DEFAULT`; False: skip it).
    progress : callable, optional
        One line at the end.
    stop_early : bool
        Stop at the nominal plant when it fails a criterion.
    """

    criteria = criteria or Criteria()
    scenarios = {"free": load_scenario("free"), "object": load_scenario("object")}
    remove_at = scenarios["object"].obstacle.remove_at_s
    nominal = box.nominal
    own = sim is None
    sim = sim or CoSimulation(fmu)
    out = Verification()
    fabric = lab_fabric_plant() if lab_fabric is True else (lab_fabric or None)
    out.lab_fabric = fabric is not None
    env = DEFAULT_ENVELOPE if envelope is True else (envelope or None)
    if progress and fabric is None and lab_fabric is True:
        progress(f"lab fabric skipped: {LAB_FABRIC} not found")

    def judge(name: str, P: Parameters, runs: dict) -> bool:
        why = [m.get("error") for m in runs.values() if m.get("status") == "infeasible"]
        if not runs or why:
            out.excluded[name] = (why[0] if why else infeasible_reason(P, scenarios["object"])
                                  or infeasible_reason(P, scenarios["free"]) or "infeasible")
            return True
        out.n_plants += 1
        for (sc_name, label), m in runs.items():
            out.runs.append({"plant": name, "scenario": sc_name, "controller": label, "k": P.k, "d": P.d,
                             "alpha": P.alpha, **m})
        failed = judge_plant(name, runs, criteria, remove_at)
        out.failures += failed
        out.baseline_divergences += diverged_baselines(name, runs)
        out.baseline_failures += failed_baselines(name, runs)
        return not failed

    try:
        out.command_noise_psi = command_noise(gains, nominal, sim, scenarios["free"])
        worst = max(out.command_noise_psi)
        if not worst <= criteria.command_noise_psi:
            out.failures.append(_fail("nominal", "free", "smcwndos", "command noise [psi RMS]", worst,
                                      f"<= {criteria.command_noise_psi:g} per chamber"))
            if stop_early:
                return out
        if stop_early:
            # the search's cheap rejection: the nominal plant's runs here first
            runs = {(sc_name, label): _run_here(sim, gains, nominal, scenarios[sc_name], PlantOverride(), label,
                                                controller, observer)
                    for sc_name, label, controller, observer in VERIFY_RUNS}
            if judge_plant("nominal", runs, criteria, remove_at):
                judge("nominal", nominal, runs)
                return out
        if env is not None:
            # the envelope first: it is where a detector fails, and (with stop_early) it stops at its first failure
            out.envelope = run_envelope(gains, box, env, fabric=fabric if fabric is not None else False,
                                        client=client, workers=0 if client is None else None,
                                        sim=sim if client is None else None, stop_early=stop_early,
                                        fmu=sim.fmu_path if sim is not None else fmu)
            for r in out.envelope.failures:
                out.failures.append(_fail(r["id"], r["klass"] + "/" + r["case"], "smcwndos", "envelope: task done",
                                          None, "ok", r["status"],
                                          f"the envelope's {r['klass']}/{r['case']}: {r['status']}: {r.get('error')}"))
            if stop_early and out.failures:
                return out
        named = named_plants(nominal, fabric)
        with tempfile.TemporaryDirectory(prefix="softseg-verify-") as tmp:
            plants = _sweeps(gains, box, scenarios, named, n_samples, seed, client, sim, Path(tmp))
        for name, p in plants.items():
            judge(name, nominal.replace(k=p["k"], d=p["d"], alpha=p["alpha"]), p["runs"])
    finally:
        if own:
            sim.close()
        if progress:
            progress("verification: " + out.summary() + (f"; excluded: {', '.join(out.excluded)}"
                                                           if out.excluded else ""))
    return out
