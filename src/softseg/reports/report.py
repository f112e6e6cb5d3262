"""``softseg report``: the whole pipeline into one multi-page PDF, with PNGs, CSVs and metrics.json beside it.

Pipeline: build the FMU (cached); identify k, d, alpha (synthetic trials of
the draft's excitation on the lab fabric by default -- the FMU with the
unmodelled fabric effects of ``examples/lab_fabric.toml``, so the trials spread
as a real arm's do -- or the rig's telemetry); choose the box
(:func:`softseg.design.box.load_box`: ``identified``, ``draft`` or a file;
its corners that cannot do the task are flagged and left out of the worst
corner); design the SMCNDO/SMCWNDOS gains on its nominal plant and box
(verified by co-simulation at the corners); co-simulate the four Table 2 runs on both
scenarios; margins per corner; SMC chattering predicted vs co-simulated; a
robustness sample of plants drawn uniformly from the box (:mod:`softseg.design.sweep`,
in-process; its JSON lines beside the PDF as ``<stem>_robustness.jsonl``).

Pages: 1 title and provenance, 2 model (offset r), 3 identification,
4 margins, 5-6 tracking (free, object), 7 Table 2, 8 chattering,
9 robustness.  Every number on page 7 is in ``metrics.json``; same inputs and
seed give the same ``metrics.json``.

Examples
--------
>>> from softseg.reports.report import build_report
>>> r = build_report("out/report.pdf", quick=True)   # doctest: +SKIP
>>> r.pdf, r.metrics_json                             # doctest: +SKIP
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softseg.design.scenario import OPTITRACK
from softseg.design.tuning import Spec
from softseg.errors import SoftsegError
from softseg.realtime.params import load_params

__all__ = ["ReportResult", "build_report", "N_ROBUSTNESS", "N_ROBUSTNESS_QUICK", "NOISE_DEG", "REPORT_SPEC",
           "table2_claims", "mpo_floor", "chatter_frequency_label"]

N_ROBUSTNESS = 200       # plants of the robustness sample (and the box's corners, and the lab fabric)
N_ROBUSTNESS_QUICK = 16
ROBUSTNESS_WORKERS = None  # Dask worker processes for the robustness sweeps (None: one per core)
#: The synthetic identification's motion-capture noise on theta [deg]: the one sensor model, the built-in
#: scenarios' (softseg.design.scenario.OPTITRACK, docs/design.md "Sensor model").
NOISE_DEG = OPTITRACK.noise_deg
#: The report's design: the spec's defaults, with the co-simulated verification at the nominal plant, the
#: feasible corners and the lab fabric; the samples drawn from the box are the robustness page's (200 of them,
#: on Dask) rather than the design's 32, which would double the report's time (docs/design.md).
REPORT_SPEC = Spec(n_samples=0, max_verified=1)
#: Below this [deg] a chatter spectrum's peak is the analysis floor's slow wander, not a limit cycle.
CHATTER_NONE_BELOW_HZ = 1.0
_PLAN_FULL = (9, 60.0)   # synthetic trials: number, length [s] (the draft's)
_PLAN_QUICK = (3, 30.0)


@dataclass
class ReportResult:
    """Where everything was written, and how long it took."""

    pdf: Path
    pngs: list[Path] = field(default_factory=list)
    csvs: list[Path] = field(default_factory=list)
    metrics_json: Path | None = None
    params_toml: Path | None = None
    controller_toml: Path | None = None
    robustness_jsonl: Path | None = None
    elapsed_s: float = 0.0
    n_pages: int = 0
    html: Path | None = None        # with html=True: the interactive, self-contained report.html

    def to_text(self) -> str:
        """Where the report and its files are (also ``str(result)``)."""
        return "\n".join([f"report: {self.pdf} ({self.n_pages} pages)",
                          f"figures: {len(self.pngs)} PNG files beside it",
                          "tables: " + ", ".join(str(p) for p in self.csvs),
                          f"metrics: {self.metrics_json}; params: {self.params_toml}; gains: {self.controller_toml}"])

    def __str__(self) -> str:
        return self.to_text()

    def plot(self, page: str = "table2", fig=None):
        """One page of the report, from its PNG (``page``: a name such as "table2", "tracking_object").

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure
        from matplotlib.image import imread

        found = [p for p in self.pngs if p.stem.endswith(page)]
        if not found:
            raise SoftsegError(f"no report page {page!r}: one of " + ", ".join(p.stem for p in self.pngs))
        fig = fig or Figure(figsize=(8.5, 11.0), layout="constrained")
        ax = fig.subplots()
        ax.imshow(imread(found[0]))
        ax.axis("off")
        return fig

    @property
    def paths(self) -> list[Path]:
        return [self.pdf, *self.pngs, *self.csvs,
                *(p for p in (self.metrics_json, self.params_toml, self.controller_toml, self.robustness_jsonl,
                              self.html) if p is not None)]


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _check_inputs(out_pdf, params, data, box="identified") -> tuple[Path, Path | None, Path | None]:
    """Every check that can fail on the user's input, before any work or any file is written."""
    out = Path(out_pdf) if out_pdf is not None else Path.cwd() / "softseg-out" / "report.pdf"
    if out.suffix.lower() != ".pdf":
        raise SoftsegError(f"{out}: the report must be a .pdf file")
    if out.is_dir():
        raise SoftsegError(f"{out}: is a folder, not a PDF file")
    parent = next((p for p in (out.parent, *out.parent.parents) if p.exists()), None)
    if parent is not None and (not parent.is_dir() or not os.access(parent, os.W_OK)):
        raise SoftsegError(f"{out.parent}: cannot write the report there")
    # the report writes its own params.toml and controller.toml beside the PDF: never over a designed or
    # identified one (a folder holding them without this PDF is not an earlier run of this report)
    for name in ("controller.toml", "params.toml"):
        if (out.parent / name).is_file() and not out.is_file():
            raise SoftsegError(f"{out.parent / name}: exists and is not this report's (softseg design or "
                               "identify wrote it?); the report writes its own: give the report its own folder "
                               "(softseg report --out DIR)")
    params_path = None
    if params is not None:
        params_path = Path(params)
        if not params_path.is_file():
            raise SoftsegError(f"{params_path}: no such parameters file")
        load_params(params_path)  # bad keys / values: one line naming the file
    data_path = None
    if data is not None:
        data_path = Path(data)
        if not data_path.is_dir():
            raise SoftsegError(f"{data_path}: no such data folder")
        if not os.access(data_path, os.R_OK | os.X_OK):
            raise SoftsegError(f"{data_path}: cannot read the data folder")
    from softseg.design.box import BOX_CHOICES, Box, load_box

    if not isinstance(box, Box) and box not in BOX_CHOICES:
        load_box(str(box))   # a box file: bad keys / values, one line naming the file and the key
    return out, params_path, data_path


def _write_csv(path: Path, rows: list[dict], columns: list[str] | None = None) -> Path:
    columns = columns or list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (f"{r[c]:.9g}" if isinstance(r[c], float) else r[c])
                        for c in columns])
    return path


def _clean(x):
    """JSON-ready and reproducible: floats rounded to 12 significant digits, numpy scalars unwrapped."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if not math.isfinite(x) else float(f"{x:.12g}")
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


#: The status of a corner that cannot do the task (softseg.design.box.infeasible_reason): left out of the worst corner.
TASK_INFEASIBLE = "task infeasible"


def _corner_rows(mt, feasibility: dict[str, str | None] | None = None) -> list[dict]:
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


def _wrapped(lines: list[tuple[str, str]], width: int = 95) -> list[tuple[str, str]]:
    """Long values of the title page over several lines (the page does not wrap them)."""
    import textwrap

    out = []
    for key, value in lines:
        parts = textwrap.wrap(value, width) or [""]
        out += [(key, parts[0])] + [("", p) for p in parts[1:]]
    return out


def _half_widths(values: dict, prefix: str, ident=None, box=None) -> str:
    """``k +/- 0.437 N.m/rad (66.4 %), ...`` for the title page."""
    from softseg.design.identification import ESTIMATED, UNITS

    pct = ident.relative_pct(values, prefix) if ident is not None else box.relative_pct()
    return ", ".join(f"{n} +/- {values[prefix + n]:.3g} {UNITS[n]} ({pct[n]:.3g} %)" for n in ESTIMATED)


def _robustness_row(rec: dict) -> dict:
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

    Returns ``{claim: True | False | None}`` (None: not decidable, a run diverged or has no value):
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
    ok = {k: v for k, v in runs.items() if v is not None and v.get("status", "ok") == "ok"}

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


def _steady_error(trace, scenario) -> float | None:
    """Mean |theta - theta_ref| [deg] over the last 5 s of the hold after the plate's removal."""
    r, ob = scenario.reference, scenario.obstacle
    if ob is None:
        return None
    t = trace["t_s"]
    sel = (t >= max(ob.remove_at_s, r.t_hold_end_s - 5.0)) & (t <= r.t_hold_end_s)
    if not sel.any():
        return None
    return float(np.mean(np.abs(trace["theta_deg"][sel] - trace["theta_ref_deg"][sel])))


def build_report(out_pdf=None, params=None, data=None, quick: bool = False, progress=print, *,
                 fmu=None, seed: int = 0, box="identified", plant=None, html: bool = False) -> ReportResult:
    """Run the pipeline and write the report.

    Parameters
    ----------
    out_pdf : path, optional
        The PDF (default ``./softseg-out/report.pdf``); PNGs, CSVs, ``metrics.json``,
        ``params.toml`` and ``controller.toml`` go beside it.
    params : path, optional
        ``params.toml``: the known plant (geometry, masses, psi; and the truth of the
        synthetic trials).  Default: the documented plant.
    data : path, optional
        Folder of rig telemetry CSV files to identify from (default: synthetic trials).
    quick : bool
        3 synthetic trials of 30 s and 8 robustness plants instead of 9 x 60 s and 30.
    progress : callable or None
        Called with one line per step.
    fmu : path, optional
        The segment FMU (default: built, cached, in the user cache folder).
    seed : int
        Excitation phases, synthetic noise and the robustness sample.
    box : {"identified", "draft"}, path or Box
        The box the design, the margins and the robustness sample hold over
        (:func:`softseg.design.box.load_box`, around the identified nominal): the
        plant box of this report's identification (default), the draft's eq 8, or a
        box file.  The title page says which and where it came from.
    plant : path, optional
        The true plant of the synthetic trials: a TOML whose ``[plant]`` table
        sets it (default: the lab fabric, :data:`softseg.design.scenario.LAB_FABRIC_FILE`).
    html : bool
        Also ``<stem>.html`` beside the PDF: the tracking, Table 2 and robustness pages, interactive and
        self-contained (:func:`softseg.live.html.write_report_html`; needs Bokeh).

    Raises
    ------
    SoftsegError
        Bad inputs (one line, before any work): a missing or invalid params file,
        a missing or unreadable data folder, an output that is not a writable .pdf path,
        an invalid box or plant file.
    """
    t_start = time.perf_counter()
    say = progress or (lambda _msg: None)
    out, params_path, data_path = _check_inputs(out_pdf, params, data, box)
    from softseg.design.scenario import LAB_FABRIC_NAME, lab_fabric, load_plant_file

    truth_plant = load_plant_file(plant) if plant is not None else lab_fabric()  # bad file: before any work
    truth_source = str(plant) if plant is not None else LAB_FABRIC_NAME
    if html:
        from softseg.live import require_bokeh

        require_bokeh("softseg report --html")   # before any work
    from softseg.design.identification import identify, load_trials

    trials = load_trials(data_path) if data_path is not None else None  # bad CSV files: fail before any work
    known = load_params(params_path)[0] if params_path is not None else None
    if fmu is not None and not Path(fmu).is_file():
        raise SoftsegError(f"{fmu}: no such FMU")

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_pdf import PdfPages

    from softseg import __version__
    from softseg.design.cosim import TABLE_RUNS, CoSimulation
    from softseg.design.describing import describing_function_chatter, sampled_relay_chatter
    from softseg.design.excitation import make_plan
    from softseg.design.identification import CONFIDENCE_METHOD, PLANT_BOX_METHOD, synthetic_trials, write_params
    from softseg.design.loop import margin_table, uncertainty_corners
    from softseg.design.scenario import Sensor, load_scenario
    from softseg.design.sweep import read_sweep, run_sweep
    from softseg.design.tuning import design_gains, write_controller
    from softseg.plant_fmu import Parameters, segment_math, segment_numpy
    from softseg.plant_fmu.build import build_fmu
    from softseg.realtime.gains import gains_hash
    from softseg.reports import figures

    out.parent.mkdir(parents=True, exist_ok=True)
    stem, folder = out.stem, out.parent
    result = ReportResult(out)

    # ---- FMU
    t0 = time.perf_counter()
    if fmu is None:
        built = build_fmu(None, fmi_version=2)
        fmu_path, fmu_sha = built.path, built.sha256
        say(f"[1/7] FMU {fmu_path} ({'built' if built.rebuilt else 'cached'}), sha256 {fmu_sha[:16]}")
    else:
        fmu_path = Path(fmu)
        fmu_sha = _sha256(fmu_path)
        say(f"[1/7] FMU {fmu_path} (given), sha256 {fmu_sha[:16]}")

    # ---- identification
    known_plant = known or Parameters()
    n_trials, duration = _PLAN_QUICK if quick else _PLAN_FULL
    if trials is None:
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
        source = f"rig data: {len(trials)} trials from {data_path}"
    ident = identify(trials, known_plant)
    params_toml = write_params(folder / "params.toml", ident)
    result.params_toml = params_toml
    nom, bd, conf = ident.nominal, ident.bounds, ident.confidence
    say(f"[2/7] identified from {source} ({time.perf_counter() - t0:.1f} s)")
    for line in (*ident.box_lines(), ident.nrmse_line()):
        say(f"      {line}")

    # ---- the box: the identified plant box, the draft's or a file's, around the identified nominal
    from softseg.design.box import Box, corner_feasibility, load_box

    box = box if isinstance(box, Box) else load_box(str(box), params=params_toml)
    nominal, bounds = box.nominal, box.bounds
    say(f"      {box.describe()}")

    # ---- design
    t0 = time.perf_counter()
    spec = REPORT_SPEC
    design = design_gains(spec, box=box, fmu=fmu_path, verify=True, workers=0)
    gains = design.gains
    controller_toml = write_controller(folder / "controller.toml", design, params_toml)
    result.controller_toml = controller_toml
    g = gains.smcwndos
    say(f"[3/7] designed lambda = {g.lambda_s:g}, k_sf = {g.k_sf:g}, eta = {g.eta:g}, k_w = {g.k_w:g}; "
        f"verification: {design.verify.summary()} ({time.perf_counter() - t0:.1f} s)")

    # ---- co-simulation: Table 2
    t0 = time.perf_counter()
    sim = CoSimulation(fmu_path)
    scenarios = {name: load_scenario(name) for name in ("free", "object")}
    runs: dict[str, list] = {}
    table2 = []
    try:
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
                               "steady_error_deg": _steady_error(res.trace, sc),
                               "status": res.status, "diverged_reason": res.diverged_reason})
        say(f"[4/7] co-simulated {len(table2)} runs (4 controllers x 2 scenarios) in {time.perf_counter() - t0:.1f} s")

        # ---- robustness: the sweep library over the declared box and its corners, on Dask (in this process
        # for --quick); 'object' for NP, MPO, detection and recovery, 'free' at the same plants for false
        # detections; the lab fabric from the design's verification
        t0 = time.perf_counter()
        n_rob = N_ROBUSTNESS_QUICK if quick else N_ROBUSTNESS
        rob_kw = dict(samples=n_rob, corners=True, seed=seed, gains=gains, nominal=nominal, bounds=bounds,
                      progress=False, overwrite=True)
        rob_kw.update(workers=0, sim=sim) if quick else rob_kw.update(workers=ROBUSTNESS_WORKERS)
        sweep = run_sweep("smcwndos", scenarios["object"], folder / f"{stem}_robustness.jsonl", **rob_kw)
        sweep_free = run_sweep("smcwndos", scenarios["free"], folder / f"{stem}_robustness_free.jsonl", **rob_kw)
        result.robustness_jsonl = sweep.path
        free_by_id = {r["id"]: r for r in read_sweep(sweep_free.path).records}
        samples = []
        for r in read_sweep(sweep.path).records:
            row = _robustness_row(r)
            f = free_by_id.get(r["id"]) or {}
            row["id"] = r["id"]
            row["free_status"] = f.get("status")
            row["false_detection"] = bool(f.get("status") == "ok" and (f.get("metrics") or {}).get(
                "contact_detected_s") is not None)
            samples.append(row)
        say(f"[5/7] robustness: {n_rob} plants from the box and its 8 corners, SMCWNDOS on 'object' and 'free' "
            f"({time.perf_counter() - t0:.1f} s)")
    finally:
        sim.close()

    # ---- margins and chattering
    t0 = time.perf_counter()
    corners = uncertainty_corners(nominal, bounds)
    # a corner that cannot do the object task at all (the peak or the plate out of the chambers' reach) is
    # flagged and left out of the worst corner, with its reason on the title page (docs/design.md)
    feasibility = corner_feasibility(corners, scenarios["object"])
    infeasible = {name: why for name, why in feasibility.items() if why}
    mt = margin_table(spec.angles_deg, corners, nominal=nominal, gains=gains, controller="smcwndos")
    corner_rows = _corner_rows(mt, feasibility)
    unstable = [r for r in corner_rows if r["status"] == "unstable"]
    cands = unstable or [r for r in corner_rows if r["status"] == "stable" and r["plant"] != "nominal"]
    worst_row = (unstable[0] if unstable else min(cands, key=lambda r: r["phase_margin_deg"])) if cands else \
        corner_rows[0]
    worst = worst_row["plant"]
    theta_margin = worst_row["worst_theta0_deg"]
    hold_deg = scenarios["free"].reference.peak_deg
    # like against like: the predictions and a co-simulation without sensor noise, then both with it
    quiet = Sensor(scenarios["free"].sensor.latency_s, 0.0)
    df_pred = describing_function_chatter(math.radians(hold_deg), nominal=nominal, gains=gains, sensor=quiet)
    relay_pred = sampled_relay_chatter(math.radians(hold_deg), nominal=nominal, gains=gains, sensor=quiet)
    relay_noisy = sampled_relay_chatter(math.radians(hold_deg), nominal=nominal, gains=gains)
    csim = CoSimulation(fmu_path)
    try:
        quiet_free = dataclasses.replace(scenarios["free"], sensor=quiet)
        cosim_quiet = csim.run("smc", quiet_free, gains, nominal=nominal).metrics["chatter"]
    finally:
        csim.close()
    smc_free = next(r for r in table2 if r["scenario"] == "free" and r["controller"] == "smc")
    chatter_rows = [
        {"source": "describing function", "noise": "none", "amplitude_deg": df_pred.amplitude_deg,
         "frequency_hz": df_pred.frequency_hz, "colour": "0.35"},
        {"source": "sampled relay", "noise": "none", "amplitude_deg": relay_pred.amplitude_deg,
         "frequency_hz": relay_pred.frequency_hz, "colour": "0.65"},
        {"source": "co-sim SMC", "noise": "none", "amplitude_deg": cosim_quiet["amplitude_deg"],
         "frequency_hz": cosim_quiet["frequency_hz"], "colour": figures.COLOURS["smc"]},
        {"source": "sampled relay", "noise": f"{scenarios['free'].sensor.noise_deg:g} deg",
         "amplitude_deg": relay_noisy.amplitude_deg, "frequency_hz": relay_noisy.frequency_hz, "colour": "0.65"},
        {"source": "co-sim SMC", "noise": f"{scenarios['free'].sensor.noise_deg:g} deg",
         "amplitude_deg": smc_free["chatter_deg"], "frequency_hz": smc_free["chatter_hz"],
         "colour": figures.COLOURS["smc"]},
    ]
    for r in chatter_rows:
        r["frequency"] = chatter_frequency_label(r["frequency_hz"])
    # ---- Table 2 claims: nominal (the runs above), every feasible corner and the lab fabric (the design's
    # verification runs, same gains, same scenarios)
    floor = mpo_floor([r for r in table2 if r["scenario"] == "free"])
    by_plant: dict[str, dict] = {"nominal": {r["controller"]: r for r in table2 if r["scenario"] == "object"}}
    for r in design.verification:
        if r["scenario"] == "object" and r["plant"] != "nominal" and not r["plant"].startswith("random:"):
            by_plant.setdefault(r["plant"], {})[r["controller"]] = r
    claims = [{"plant": name, **table2_claims(rs, floor)} for name, rs in by_plant.items()]
    excluded = dict(design.verify.excluded)
    from softseg.design.tuning import eta_bound_along

    eta14 = eta_bound_along(scenarios["free"].reference, nominal, bounds, scenarios["free"].duration_s,
                            bounds.tau_m_nm, epsilon=gains.smc.epsilon)
    m_hold = nominal.alpha / segment_math.input_gain(math.radians(hold_deg), nominal)
    smc_eta = {"median": float(np.median(eta14)), "max": float(eta14.max()),
               "push_psi": float(np.median(eta14)) * m_hold / nominal.alpha,
               "box": box.kind}
    say(f"[6/7] margins at {len(corners)} plants x {len(spec.angles_deg)} angles (worst corner {worst}; "
        f"{len(infeasible)} infeasible, left out), chattering predictions ({time.perf_counter() - t0:.1f} s)")
    for name, why in infeasible.items():
        say(f"      infeasible corner {name}: {why}")

    # ---- metrics.json (no wall times, no paths, no dates: reproducible)
    ok = [s for s in samples if s["status"] == "ok"]

    def worst_of(key):
        have = [s for s in ok if s[key] is not None]
        return max(have, key=lambda s: s[key]) if have else None

    metrics = _clean({
        "softseg_version": __version__, "quick": quick, "seed": seed, "fmu_sha256": fmu_sha,
        "gains_sha256": gains_hash(gains),
        "identification": {"source": source if data_path is None else f"rig data: {len(trials)} trials",
                           "nominal": nom, "bounds": bd, "plant_box": bd,
                           "plant_box_pct": ident.relative_pct(bd, "delta_"), "plant_box_method": PLANT_BOX_METHOD,
                           "confidence": conf, "confidence_pct": ident.relative_pct(conf, "conf_"),
                           "confidence_method": CONFIDENCE_METHOD,
                           "trials": [{"name": t.name, "sha256": t.sha256, "nrmse": float(q)}
                                      for t, q in zip(trials, ident.nrmse)]},
        "box": {k: v for k, v in box.as_dict().items() if k not in ("source", "nominal_source")},
        "infeasible_corners": infeasible,
        "table2": table2,
        "table2_claims": {"mpo_floor_deg": floor, "plants": claims, "excluded": excluded, "smc_eta": smc_eta},
        "verification": design.verification, "verification_failures": design.failures,
        "margins": corner_rows, "worst_corner": worst,
        "chatter": {"theta0_deg": hold_deg, "describing_function": {"amplitude_deg": df_pred.amplitude_deg,
                                                                      "frequency_hz": df_pred.frequency_hz},
                    "sampled_relay": {"amplitude_deg": relay_pred.amplitude_deg,
                                      "frequency_hz": relay_pred.frequency_hz},
                    "rows": [{k: v for k, v in r.items() if k != "colour"} for r in chatter_rows]},
        "robustness": {"n": len(samples), "seed": seed, "controller": "smcwndos", "scenario": "object",
                       "n_ok": len(ok), "n_diverged": sum(s["status"] != "ok" for s in samples),
                       "n_false_detections": sum(s["false_detection"] for s in samples),
                       "worst_np": worst_of("np"), "worst_mpo": worst_of("mpo_deg"),
                       "samples": samples},
    })
    metrics_path = folder / "metrics.json"
    metrics_path.write_text(json.dumps(metrics, indent=2) + "\n")
    result.metrics_json = metrics_path

    # ---- CSVs
    csvs = [
        _write_csv(folder / f"{stem}_table2.csv", table2),
        _write_csv(folder / f"{stem}_identification.csv", ident.per_trial),
        _write_csv(folder / f"{stem}_margins.csv", mt.rows),
        _write_csv(folder / f"{stem}_margins_corners.csv", corner_rows),
        _write_csv(folder / f"{stem}_verification.csv", design.verification),
        _write_csv(folder / f"{stem}_robustness.csv", samples),
        _write_csv(folder / f"{stem}_chatter.csv", [{k: v for k, v in r.items() if k != "colour"}
                                                    for r in chatter_rows]),
    ]
    result.csvs = csvs

    # ---- pages
    controller_sha = _sha256(controller_toml)
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    params_desc = (f"{params_path} (sha256 {_sha256(params_path)[:16]})" if params_path else
                   "documented plant, softseg.plant_fmu.Parameters() (docs/model.md)")
    lines = [("softseg version", __version__), ("date (UTC)", date),
             ("mode", "quick" if quick else "full"),
             ("known plant", params_desc),
             ("identified from", source),
             ("nominal k, d, alpha", f"{nom['k']:.5g} N.m/rad, {nom['d']:.5g} N.m.s/rad, {nom['alpha']:.5g} N.m/psi"),
             ("fit per trial", f"NRMSE {', '.join(f'{q:.3f}' for q in ident.nrmse)}"),
             ("plant box (identified)", _half_widths(bd, "delta_", ident) + "; largest |trial - mean|"),
             ("estimator confidence", _half_widths(conf, "conf_", ident) + "; 2 sigma of one trial's fit (noise)"),
             ("box used", f"{box.kind}: {_half_widths(box.as_dict(), 'delta_', None, box)}"),
             ("box from", f"{box.source}; nominal from {box.nominal_source}"),
             ("box provenance", box.provenance),
             ("infeasible corners", ("; ".join(f"{n}: {why}" for n, why in infeasible.items()) or "none")
              + " (left out of the worst corner)"),
             ("params.toml", f"{params_toml.name}  sha256 {_sha256(params_toml)}"),
             ("FMU", f"{fmu_path.name}  sha256 {fmu_sha}"),
             ("controller.toml", f"sha256 {controller_sha}"),
             ("gains hash", gains_hash(gains)),
             ("seeds", f"excitation/noise {seed}, robustness {seed}, scenarios "
                       f"{', '.join(f'{n} {s.seed}' for n, s in scenarios.items())}"),
             ("spec", f"PM >= {spec.phase_margin_deg:g} deg, GM >= {spec.gain_margin_db:g} dB, delay margin >= "
                      f"{spec.delay_margin_periods:g} periods at {', '.join(f'{a:g}' for a in spec.angles_deg)} deg")]
    lines = _wrapped(lines)
    shown = list(trials)[:12]
    for t in shown:
        lines.append((f"data {t.name}", f"sha256 {t.sha256}"))
    if len(trials) > len(shown):
        lines.append(("data", f"... and {len(trials) - len(shown)} more (params.toml lists them)"))
    data_fit = None
    if data_path is not None:
        data_fit = []
        for name, (t, meas, sim_th) in zip(ident.names, ident.fits):
            step = max(1, len(t) // 600)
            xm, _, zm = segment_numpy.tip_position(meas[::step], nominal)
            xp, _, zp = segment_numpy.tip_position(sim_th[::step], nominal)
            data_fit.append((name, t[::step], (xm / nominal.L, zm / nominal.L), (xp / nominal.L, zp / nominal.L)))
    pages = [
        ("title", lambda: figures.title_page(lines, "softseg design report",
                                             "pneumatic fabric soft-arm segment: model, identification, "
                                             "control design, co-simulation")),
        ("model", lambda: figures.model_page(nominal, data_fit)),
        ("identification", lambda: figures.identification_page(ident)),
        ("margins", lambda: figures.margins_page(mt, corner_rows, worst, theta_margin)),
        ("tracking_free", lambda: figures.tracking_page(5, "free", runs["free"], nominal.p_max_psi, gains)),
        ("tracking_object", lambda: figures.tracking_page(6, "object", runs["object"], nominal.p_max_psi, gains)),
        ("table2", lambda: figures.table2_page(table2, claims, floor, excluded, smc_eta, design.failures)),
        ("chatter", lambda: figures.chatter_page(chatter_rows, df_pred, relay_pred, hold_deg)),
        ("robustness", lambda: figures.robustness_page(samples, [r for r in design.verification
                                                                 if r["plant"] == "lab-fabric"], n_rob, seed,
                                                       design.spec, excluded)),
    ]
    hashes = f"FMU sha256 {fmu_sha}; controller.toml sha256 {controller_sha}; gains {gains_hash(gains)}"
    meta = {"Title": f"softseg {__version__} design report", "Author": f"softseg {__version__}",
            "Subject": f"softseg {__version__}: {hashes}",
            "Keywords": f"softseg {__version__}, fmu:{fmu_sha}, controller:{controller_sha}, seed:{seed}",
            "Creator": f"softseg {__version__} report", "CreationDate": None}
    tmp_pdf = out.with_name(f".{out.name}.tmp")
    try:
        with PdfPages(tmp_pdf, metadata=meta) as pdf:
            for i, (name, make) in enumerate(pages, start=1):
                fig = make()
                pdf.savefig(fig)
                png = folder / f"{stem}_p{i}_{name}.png"
                fig.savefig(png, dpi=100)
                result.pngs.append(png)
        os.replace(tmp_pdf, out)
    finally:
        if tmp_pdf.exists():
            tmp_pdf.unlink()
    result.n_pages = len(pages)
    if html:
        from softseg.live.html import write_report_html

        result.html = write_report_html(folder / f"{stem}.html", runs=runs, table2=table2, samples=samples,
                                        p_max_psi=nominal.p_max_psi,
                                        thresholds=(gains.modes.delta_th1_nm, gains.modes.delta_th2_nm),
                                        labels=figures.LABELS, colours=figures.COLOURS,
                                        title=f"softseg {__version__} design report")
    result.elapsed_s = time.perf_counter() - t_start
    say(f"[7/7] wrote {len(pages)} pages in {result.elapsed_s:.1f} s")
    return result
