"""The report's pipeline, computed apart from its drawing: FMU, identification, box, design, Table 2, sweeps, margins.

:func:`run_pipeline` does everything ``softseg report`` computes and returns a :class:`PipelineResult`, from
which :mod:`softseg.reports.report` only renders (pages, CSVs, ``metrics.json``); a notebook can call it and
read the numbers without drawing a page.  The steps and the choices behind them are in docs/design.md.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softseg import __version__
from softseg.design.identification import (
    CONFIDENCE_METHOD,
    PLANT_BOX_METHOD,
    IdentificationResult,
    Trial,
    identify,
    synthetic_trials,
    write_params,
)
from softseg.design.identification.excitation import make_plan
from softseg.design.simulation.cosim import TABLE_RUNS, CoSimulation
from softseg.design.simulation.scenario import LAB_FABRIC_NAME, OPTITRACK, Scenario, Sensor, lab_fabric, load_scenario
from softseg.design.sweep import read_sweep, run_sweep
from softseg.design.tuning.box import Box, corner_feasibility, load_box
from softseg.design.tuning.describing import describing_function_chatter, sampled_relay_chatter
from softseg.design.tuning.gains import DesignResult, Spec, design_gains, eta_bound_along, write_controller
from softseg.design.tuning.loop import MarginTable, margin_table, uncertainty_corners
from softseg.errors import SoftsegError
from softseg.files import file_sha256
from softseg.plant_fmu import Parameters, segment_math
from softseg.plant_fmu.build import build_fmu
from softseg.realtime.gains import gains_hash

__all__ = ["PipelineResult", "run_pipeline", "N_ROBUSTNESS", "N_ROBUSTNESS_QUICK", "NOISE_DEG", "REPORT_SPEC",
           "TASK_INFEASIBLE", "CHATTER_NONE_BELOW_HZ", "table2_claims", "mpo_floor", "chatter_frequency_label",
           "corner_rows"]

N_ROBUSTNESS = 200       # plants of the robustness sample (and the box's corners, and the lab fabric)
N_ROBUSTNESS_QUICK = 16
ROBUSTNESS_WORKERS = None  # Dask worker processes for the robustness sweeps (None: one per core)
#: The synthetic identification's motion-capture noise on theta [deg]: the one sensor model, the built-in
#: scenarios' (softseg.design.simulation.scenario.OPTITRACK, docs/design.md "Sensor model").
NOISE_DEG = OPTITRACK.noise_deg
#: The report's design: ``softseg design``'s, the spec's defaults (its samples from the box, every candidate it
#: verifies, the operating envelope), so that the report's verdict is the design's on the same plants: a report
#: never says "met" where ``softseg design`` refuses (docs/design.md).
REPORT_SPEC = Spec()
#: Below this [deg] a chatter spectrum's peak is the analysis floor's slow wander, not a limit cycle.
CHATTER_NONE_BELOW_HZ = 1.0
#: The status of a corner that cannot do the task (tuning.box.infeasible_reason): left out of the worst corner.
TASK_INFEASIBLE = "task infeasible"
PLAN_FULL = (9, 60.0)   # synthetic trials: number, length [s] (the draft's)
PLAN_QUICK = (3, 30.0)


def clean(x):
    """JSON-ready and reproducible: floats rounded to 12 significant digits, numpy scalars unwrapped."""
    if isinstance(x, dict):
        return {k: clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if not math.isfinite(x) else float(f"{x:.12g}")
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def corner_rows(mt: MarginTable, feasibility: dict[str, str | None] | None = None) -> list[dict]:
    """Per plant, the smallest margins over the operating points (unstable if any point is).

    A plant ``feasibility`` gives a reason for has the status :data:`TASK_INFEASIBLE` and the reason in
    ``infeasible_reason`` (its margins are kept, for information)."""
    out = []
    feasibility = feasibility or {}
    for plant in dict.fromkeys(r["plant"] for r in mt.rows):
        rows = [r for r in mt.rows if r["plant"] == plant]
        stable = [r for r in rows if r["status"] == "stable"]
        status = "stable" if len(stable) == len(rows) else ("unstable" if any(r["status"] == "unstable"
                                                                              for r in rows) else "infeasible")
        row = {"plant": plant, "status": status}
        for key in ("phase_margin_deg", "gain_margin_db", "delay_margin_s", "crossover_hz", "stability_margin",
                    "disk_margin", "disk_gain_margin_db", "disk_phase_margin_deg"):
            vals = [r[key] for r in stable if r[key] is not None]
            row[key] = min(vals) if vals and key != "crossover_hz" else (max(vals) if vals else None)
        worst_pm = min(stable, key=lambda r: r["phase_margin_deg"]) if stable else rows[0]
        row["worst_theta0_deg"] = worst_pm["theta0_deg"]
        row["infeasible_reason"] = feasibility.get(plant)
        if row["infeasible_reason"]:
            row["status"] = TASK_INFEASIBLE
        out.append(row)
    return out


def robustness_row(rec: dict) -> dict:
    """A sweep record as the report's robustness row (the columns of metrics.json and the CSV)."""
    row = {"index": rec["index"], "k": rec["k"], "d": rec["d"], "alpha": rec["alpha"], "status": rec["status"]}
    if rec["status"] == "ok":
        m = rec["metrics"]
        row.update(np=m["np"], mpo_deg=m["mpo_deg"], rmse_deg=m["rmse_deg"],
                   contact_detected_s=m["contact_detected_s"], contact_onset_s=m["contact_onset_s"],
                   detection_delay_s=m.get("detection_delay_s"), recovered_s=m.get("recovered_s"),
                   saturation_fraction=m.get("saturation_fraction"))
    else:
        row.update(np=None, mpo_deg=None, rmse_deg=None, error=rec["error"])
    return row


def mpo_floor(free_rows: list[dict]) -> float:
    """The MPO resolution floor [deg]: the largest MPO of the free runs, where nothing pushes the arm past
    the path but the sensor noise (and chatter); at least 0.01 deg.  Differences below it are ties."""
    vals = [r["mpo_deg"] for r in free_rows if r.get("status", "ok") == "ok" and r.get("mpo_deg") is not None]
    return max([0.01, *vals])


def table2_claims(runs: dict[str, dict], floor_deg: float, np_ratio: float = 0.5) -> dict:
    """The draft's Table 2 claims on one plant's object runs ``{"smc": m, "smcndo": m, "smcwndos": m}``.

    Returns ``{claim: True | False | None}`` (None: not decidable, a run diverged or has no value; a run that
    failed its task still measured its NP and MPO: a baseline that overshoots is what the claims compare with):
    ``NP(SMC) >= 0.8`` and ``NP(SMCNDO) >= 0.8`` (both push near the limit), ``NP(SMCWNDOS) <= np_ratio x
    both`` (the significant reduction), ``MPO(SMCNDO) largest`` (its wind-up) and ``MPO(SMCWNDOS)
    smallest`` (within ``floor_deg``: a tie).

    Examples
    --------
    >>> m = {"smc": {"np": 0.99, "mpo_deg": 0.0}, "smcndo": {"np": 0.97, "mpo_deg": 30.0},
    ...      "smcwndos": {"np": 0.30, "mpo_deg": 0.04}}
    >>> sorted(k for k, v in table2_claims(m, 0.05).items() if v)[:2]
    ['MPO(SMCNDO) largest', 'MPO(SMCWNDOS) smallest (ties within the floor)']
    """
    ok = {k: v for k, v in runs.items() if v is not None and v.get("status", "ok") in ("ok", "failed")}

    def val(c, key):
        return (ok.get(c) or {}).get(key)

    out = {}
    for c in ("smc", "smcndo"):
        v = val(c, "np")
        out[f"NP({c.upper()}) >= 0.8"] = None if v is None else v >= 0.8
    nw, ns, nn = val("smcwndos", "np"), val("smc", "np"), val("smcndo", "np")
    out[f"NP(SMCWNDOS) <= {np_ratio:g} x both"] = None if None in (nw, ns, nn) else nw <= np_ratio * min(ns, nn)
    mpo = {c: val(c, "mpo_deg") for c in ("smc", "smcndo", "smcwndos")}
    if None in mpo.values():
        out["MPO(SMCNDO) largest"] = out["MPO(SMCWNDOS) smallest (ties within the floor)"] = None
    else:
        out["MPO(SMCNDO) largest"] = mpo["smcndo"] >= max(mpo.values())
        out["MPO(SMCWNDOS) smallest (ties within the floor)"] = mpo["smcwndos"] <= min(mpo.values()) + floor_deg
    return out


def chatter_frequency_label(frequency_hz: float | None) -> str:
    """The chatter frequency as the page shows it: "none" without a peak or with the peak at the analysis
    floor (below :data:`CHATTER_NONE_BELOW_HZ`: the slow wander of the noise, not a limit cycle)."""
    if frequency_hz is None or frequency_hz < CHATTER_NONE_BELOW_HZ:
        return "none"
    return f"{frequency_hz:.3g} Hz"


def steady_error(trace, scenario: Scenario) -> float | None:
    """Mean |theta - theta_ref| [deg] over the last 5 s of the hold after the plate's removal."""
    r, ob = scenario.reference, scenario.obstacle
    if ob is None:
        return None
    t = trace["t_s"]
    sel = (t >= max(ob.remove_at_s, r.t_hold_end_s - 5.0)) & (t <= r.t_hold_end_s)
    if not sel.any():
        return None
    return float(np.mean(np.abs(trace["theta_deg"][sel] - trace["theta_ref_deg"][sel])))


@dataclass
class PipelineResult:
    """Everything the report shows, computed (:func:`run_pipeline`); the files it wrote are named here too.

    ``chatter_rows`` carry ``source``, ``noise``, ``amplitude_deg``, ``frequency_hz`` and ``frequency`` (the
    label); ``table2`` one row per run; ``samples`` one row per robustness plant.
    """

    quick: bool
    seed: int
    spec: Spec
    fmu_path: Path
    fmu_sha256: str
    from_rig_data: bool                  # identified from rig data (else synthetic trials)
    source: str                          # where the trials came from, for the title page
    trials: list[Trial]
    ident: IdentificationResult
    params_toml: Path
    box: Box
    design: DesignResult
    controller_toml: Path
    scenarios: dict[str, Scenario]
    runs: dict[str, list]                # scenario -> [(label, CosimResult)]
    table2: list[dict]
    robustness_jsonl: Path
    n_robustness: int
    samples: list[dict]
    corners: dict[str, Parameters]
    infeasible: dict[str, str]
    margins: MarginTable
    corner_rows: list[dict]
    worst_corner: str
    worst_theta0_deg: float
    hold_deg: float
    df_pred: Any
    relay_pred: Any
    chatter_rows: list[dict]
    mpo_floor_deg: float
    claims: list[dict]
    excluded: dict
    smc_eta: dict
    steps_s: dict[str, float] = field(default_factory=dict)

    @property
    def nominal(self) -> Parameters:
        return self.box.nominal

    @property
    def gains(self):
        return self.design.gains

    def _metrics_source(self) -> str:
        """Where the trials came from, without the data folder's path (metrics.json is reproducible)."""
        return f"rig data: {len(self.trials)} trials" if self.from_rig_data else self.source

    def metrics(self) -> dict:
        """The numbers of ``metrics.json``: JSON-ready, without wall times, paths or dates (reproducible)."""
        ident, bd, conf = self.ident, self.ident.bounds, self.ident.confidence
        samples = self.samples
        ok = [s for s in samples if s["status"] == "ok"]

        def worst_of(key):
            have = [s for s in ok if s[key] is not None]
            return max(have, key=lambda s: s[key]) if have else None

        return clean({
            "softseg_version": __version__, "quick": self.quick, "seed": self.seed, "fmu_sha256": self.fmu_sha256,
            "gains_sha256": gains_hash(self.gains),
            "identification": {"source": self._metrics_source(), "nominal": ident.nominal, "bounds": bd,
                               "plant_box": bd, "plant_box_pct": ident.relative_pct(bd, "delta_"),
                               "plant_box_method": PLANT_BOX_METHOD,
                               "confidence": conf, "confidence_pct": ident.relative_pct(conf, "conf_"),
                               "confidence_method": CONFIDENCE_METHOD,
                               "trials": [{"name": t.name, "sha256": t.sha256, "nrmse": float(q)}
                                          for t, q in zip(self.trials, ident.nrmse)]},
            "box": {k: v for k, v in self.box.as_dict().items() if k not in ("source", "nominal_source")},
            "infeasible_corners": self.infeasible,
            "table2": self.table2,
            "table2_claims": {"mpo_floor_deg": self.mpo_floor_deg, "plants": self.claims, "excluded": self.excluded,
                              "smc_eta": self.smc_eta},
            "verification": self.design.verification, "verification_failures": self.design.failures,
            "verification_baseline_divergences": self.design.baseline_divergences,
            "margins": self.corner_rows, "worst_corner": self.worst_corner,
            "chatter": {"theta0_deg": self.hold_deg,
                        "describing_function": {"amplitude_deg": self.df_pred.amplitude_deg,
                                                "frequency_hz": self.df_pred.frequency_hz},
                        "sampled_relay": {"amplitude_deg": self.relay_pred.amplitude_deg,
                                          "frequency_hz": self.relay_pred.frequency_hz},
                        "rows": self.chatter_rows},
            "robustness": {"n": len(samples), "seed": self.seed, "controller": "smcwndos", "scenario": "object",
                           "n_ok": len(ok), "n_diverged": sum(s["status"] != "ok" for s in samples),
                           "n_false_detections": sum(s["false_detection"] for s in samples),
                           "worst_np": worst_of("np"), "worst_mpo": worst_of("mpo_deg"),
                           "samples": samples},
        })


def _fmu(fmu, say) -> tuple[Path, str]:
    if fmu is None:
        built = build_fmu(None, fmi_version=2)
        say(f"[1/7] FMU {built.path} ({'built' if built.rebuilt else 'cached'}), sha256 {built.sha256[:16]}")
        return built.path, built.sha256
    path = Path(fmu)
    if not path.is_file():
        raise SoftsegError(f"{fmu}: no such FMU")
    sha = file_sha256(path)
    say(f"[1/7] FMU {path} (given), sha256 {sha[:16]}")
    return path, sha


def run_pipeline(folder: str | Path, *, trials: list[Trial] | None = None, data_source: str | None = None,
                 known: Parameters | None = None, truth_plant=None, truth_source: str = "",
                 quick: bool = False, fmu=None, seed: int = 0, box="identified", robustness_stem: str = "report",
                 progress: Callable[[str], Any] | None = print) -> PipelineResult:
    """Compute everything the report shows; write params.toml, controller.toml and the sweeps' JSON lines.

    Parameters
    ----------
    folder : path
        Where ``params.toml``, ``controller.toml`` and ``<robustness_stem>_robustness[_free].jsonl`` go.
    trials : list of Trial, optional
        Rig data (:func:`~softseg.design.identification.load_trials`); default: synthetic trials of the
        draft's excitation on ``truth_plant`` (the known plant's geometry and its effects).
    data_source : str, optional
        Where ``trials`` came from (the title page's "identified from").
    known : Parameters, optional
        The known plant (geometry, masses); default the documented one.
    truth_plant : PlantOverride, optional
        The fabric effects of the synthetic trials (:func:`softseg.design.simulation.scenario.lab_fabric` by default).
    quick : bool
        3 synthetic trials of 30 s and :data:`N_ROBUSTNESS_QUICK` robustness plants, in this process.
    box : {"identified", "draft"}, path or Box
        :func:`softseg.design.tuning.box.load_box` around the identified nominal.
    progress : callable or None
        Called with one line per step ("[2/7] identified from ...").

    Returns
    -------
    PipelineResult
    """
    say = progress or (lambda _msg: None)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    steps: dict[str, float] = {}
    t0 = time.perf_counter()
    fmu_path, fmu_sha = _fmu(fmu, say)

    known_plant = known or Parameters()
    n_trials, duration = PLAN_QUICK if quick else PLAN_FULL
    from_rig_data = trials is not None
    if trials is None:
        if truth_plant is None:
            truth_plant, truth_source = lab_fabric(), truth_source or LAB_FABRIC_NAME
        defaults = Parameters().as_dict()
        # the known plant's geometry, and the fabric effects of the lab fabric (or `plant`): the trials see a
        # plant the reduced model leaves things out of, as a real arm's do (docs/model.md)
        truth = {k: v for k, v in known_plant.as_dict().items() if v != defaults[k]}
        truth.update(truth_plant.as_dict())
        plan = make_plan("draft", n_trials=n_trials, duration_s=duration, seed=seed, params=known_plant)
        trials = synthetic_trials(plan, truth, noise_deg=NOISE_DEG, seed=seed, fmu=fmu_path, truth_source=truth_source)
        source = (f"synthetic on {truth_source}: draft excitation (eq 21), {n_trials} trials x {duration:g} s, "
                  f"noise {NOISE_DEG:g} deg, seed {seed}")
    else:
        source = f"rig data: {len(trials)} trials from {data_source}"
    ident = identify(trials, known_plant)
    params_toml = write_params(folder / "params.toml", ident)
    say(f"[2/7] identified from {source} ({time.perf_counter() - t0:.1f} s)")
    for line in (*ident.box_lines(), ident.nrmse_line()):
        say(f"      {line}")
    steps["identification"] = time.perf_counter() - t0

    # the box: the identified plant box, the draft's or a file's, around the identified nominal
    box = box if isinstance(box, Box) else load_box(str(box), params=params_toml)
    nominal, bounds = box.nominal, box.bounds
    say(f"      {box.describe()}")

    t0 = time.perf_counter()
    spec = REPORT_SPEC
    # the same verification as softseg design's: the same spec, envelope, lab fabric and workers (one per core)
    design = design_gains(spec, box=box, fmu=fmu_path, verify=True, workers=ROBUSTNESS_WORKERS)
    gains = design.gains
    controller_toml = write_controller(folder / "controller.toml", design, params_toml)
    g = gains.smcwndos
    say(f"[3/7] designed lambda = {g.lambda_s:g}, k_sf = {g.k_sf:g}, eta = {g.eta:g}, k_w = {g.k_w:g}; "
        f"verification: {design.verify.summary()} ({time.perf_counter() - t0:.1f} s)")
    steps["design"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    sim = CoSimulation(fmu_path)
    scenarios = {name: load_scenario(name) for name in ("free", "object")}
    try:
        runs, table2 = _table2_runs(sim, scenarios, gains, nominal)
        say(f"[4/7] co-simulated {len(table2)} runs (4 controllers x 2 scenarios) in {time.perf_counter() - t0:.1f} s")
        steps["table2"] = time.perf_counter() - t0

        # robustness: the sweep library over the declared box and its corners, on Dask (in this process for
        # quick); 'object' for NP, MPO, detection and recovery, 'free' at the same plants for false detections
        t0 = time.perf_counter()
        n_rob = N_ROBUSTNESS_QUICK if quick else N_ROBUSTNESS
        rob_kw: dict[str, Any] = dict(samples=n_rob, corners=True, seed=seed, gains=gains, nominal=nominal,
                                      bounds=bounds, progress=False, overwrite=True)
        rob_kw.update(workers=0, sim=sim) if quick else rob_kw.update(workers=ROBUSTNESS_WORKERS)
        sweep = run_sweep("smcwndos", scenarios["object"], folder / f"{robustness_stem}_robustness.jsonl", **rob_kw)
        sweep_free = run_sweep("smcwndos", scenarios["free"], folder / f"{robustness_stem}_robustness_free.jsonl",
                               **rob_kw)
        samples = _robustness_samples(sweep.path, sweep_free.path)
        say(f"[5/7] robustness: {n_rob} plants from the box and its 8 corners, SMCWNDOS on 'object' and 'free' "
            f"({time.perf_counter() - t0:.1f} s)")
        steps["robustness"] = time.perf_counter() - t0
    finally:
        sim.close()

    t0 = time.perf_counter()
    corners = uncertainty_corners(nominal, bounds)
    # a corner that cannot do the object task at all (the peak or the plate out of the chambers' reach) is
    # flagged and left out of the worst corner, with its reason on the title page (docs/design.md)
    feasibility = corner_feasibility(corners, scenarios["object"])
    infeasible = {name: why for name, why in feasibility.items() if why}
    mt = margin_table(spec.angles_deg, corners, nominal=nominal, gains=gains, controller="smcwndos")
    rows = corner_rows(mt, feasibility)
    unstable = [r for r in rows if r["status"] == "unstable"]
    cands = unstable or [r for r in rows if r["status"] == "stable" and r["plant"] != "nominal"]
    worst_row = (unstable[0] if unstable else min(cands, key=lambda r: r["phase_margin_deg"])) if cands else rows[0]
    hold_deg = scenarios["free"].reference.peak_deg
    df_pred, relay_pred, chatter = _chatter(fmu_path, scenarios["free"], gains, nominal, hold_deg, table2)

    # Table 2 claims: nominal (the runs above), every feasible corner and the lab fabric (the design's
    # verification runs, same gains, same scenarios)
    floor = mpo_floor([r for r in table2 if r["scenario"] == "free"])
    by_plant: dict[str, dict] = {"nominal": {r["controller"]: r for r in table2 if r["scenario"] == "object"}}
    for r in design.verification:
        if r["scenario"] == "object" and r["plant"] != "nominal" and not r["plant"].startswith("random:"):
            by_plant.setdefault(r["plant"], {})[r["controller"]] = r
    claims = [{"plant": name, **table2_claims(rs, floor)} for name, rs in by_plant.items()]
    eta14 = eta_bound_along(scenarios["free"].reference, nominal, bounds, scenarios["free"].duration_s,
                            bounds.tau_m_nm, epsilon=gains.smc.epsilon)
    m_hold = nominal.alpha / segment_math.input_gain(math.radians(hold_deg), nominal)
    smc_eta = {"median": float(np.median(eta14)), "max": float(eta14.max()),
               "push_psi": float(np.median(eta14)) * m_hold / nominal.alpha, "box": box.kind}
    say(f"[6/7] margins at {len(corners)} plants x {len(spec.angles_deg)} angles (worst corner {worst_row['plant']}; "
        f"{len(infeasible)} infeasible, left out), chattering predictions ({time.perf_counter() - t0:.1f} s)")
    for name, why in infeasible.items():
        say(f"      infeasible corner {name}: {why}")
    steps["margins"] = time.perf_counter() - t0

    return PipelineResult(
        quick=quick, seed=seed, spec=spec, fmu_path=fmu_path, fmu_sha256=fmu_sha, from_rig_data=from_rig_data,
        source=source, trials=list(trials), ident=ident, params_toml=params_toml, box=box,
        design=design, controller_toml=controller_toml, scenarios=scenarios, runs=runs, table2=table2,
        robustness_jsonl=sweep.path, n_robustness=n_rob, samples=samples, corners=corners, infeasible=infeasible,
        margins=mt, corner_rows=rows, worst_corner=worst_row["plant"], worst_theta0_deg=worst_row["worst_theta0_deg"],
        hold_deg=hold_deg, df_pred=df_pred, relay_pred=relay_pred, chatter_rows=chatter, mpo_floor_deg=floor,
        claims=claims, excluded=dict(design.verify.excluded), smc_eta=smc_eta, steps_s=steps)


def _table2_runs(sim: CoSimulation, scenarios: dict[str, Scenario], gains, nominal: Parameters):
    """The four Table 2 runs on each scenario, and their rows."""
    runs: dict[str, list] = {}
    table2 = []
    for name, sc in scenarios.items():
        runs[name] = []
        for label, controller, observer in TABLE_RUNS:
            res = sim.run(controller, sc, gains, nominal=nominal, observer_input=observer)
            runs[name].append((label, res))
            m = res.metrics
            onset, detected = m["contact_onset_s"], m["contact_detected_s"]
            table2.append({"controller": label, "scenario": name, "np": m["np"], "mpo_deg": m["mpo_deg"],
                           "rmse_deg": m["rmse_deg"], "contact_onset_s": onset, "contact_detected_s": detected,
                           "detection_delay_s": None if onset is None or detected is None else detected - onset,
                           "max_pressure_psi": m["max_pressure_psi"],
                           "saturation_fraction": m["saturation_fraction"],
                           "chatter_deg": m["chatter"]["amplitude_deg"],
                           "chatter_hz": m["chatter"]["frequency_hz"], "recovered_s": m["recovered_s"],
                           "steady_error_deg": steady_error(res.trace, sc),
                           "status": res.status, "diverged_reason": res.diverged_reason})
    return runs, table2


def _robustness_samples(object_jsonl: Path, free_jsonl: Path) -> list[dict]:
    """One row per plant: the object run's metrics and whether the free run at the same plant detected contact."""
    free_by_id = {r["id"]: r for r in read_sweep(free_jsonl).records}
    samples = []
    for r in read_sweep(object_jsonl).records:
        row = robustness_row(r)
        f = free_by_id.get(r["id"]) or {}
        row["id"] = r["id"]
        row["free_status"] = f.get("status")
        row["false_detection"] = bool(f.get("status") == "ok" and (f.get("metrics") or {}).get(
            "contact_detected_s") is not None)
        samples.append(row)
    return samples


def _chatter(fmu_path: Path, free: Scenario, gains, nominal: Parameters, hold_deg: float, table2: list[dict]):
    """SMC's chattering, like against like: the predictions and a co-simulation without sensor noise, then both
    with it."""
    quiet = Sensor(free.sensor.latency_s, 0.0)
    df_pred = describing_function_chatter(math.radians(hold_deg), nominal=nominal, gains=gains, sensor=quiet)
    relay_pred = sampled_relay_chatter(math.radians(hold_deg), nominal=nominal, gains=gains, sensor=quiet)
    relay_noisy = sampled_relay_chatter(math.radians(hold_deg), nominal=nominal, gains=gains)
    csim = CoSimulation(fmu_path)
    try:
        quiet_run = csim.run("smc", dataclasses.replace(free, sensor=quiet), gains, nominal=nominal)
        cosim_quiet = quiet_run.metrics["chatter"]
    finally:
        csim.close()
    smc_free = next(r for r in table2 if r["scenario"] == "free" and r["controller"] == "smc")
    noise = f"{free.sensor.noise_deg:g} deg"
    rows = [
        {"source": "describing function", "noise": "none", "amplitude_deg": df_pred.amplitude_deg,
         "frequency_hz": df_pred.frequency_hz},
        {"source": "sampled relay", "noise": "none", "amplitude_deg": relay_pred.amplitude_deg,
         "frequency_hz": relay_pred.frequency_hz},
        {"source": "co-sim SMC", "noise": "none", "amplitude_deg": cosim_quiet["amplitude_deg"],
         "frequency_hz": cosim_quiet["frequency_hz"]},
        {"source": "sampled relay", "noise": noise, "amplitude_deg": relay_noisy.amplitude_deg,
         "frequency_hz": relay_noisy.frequency_hz},
        {"source": "co-sim SMC", "noise": noise, "amplitude_deg": smc_free["chatter_deg"],
         "frequency_hz": smc_free["chatter_hz"]},
    ]
    for r in rows:
        r["frequency"] = chatter_frequency_label(r["frequency_hz"])
    return df_pred, relay_pred, rows
