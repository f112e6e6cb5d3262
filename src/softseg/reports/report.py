"""``softseg report``: the whole pipeline into one multi-page PDF, with PNGs, CSVs and metrics.json beside it.

Pipeline: build the FMU (cached); identify k, d, alpha (synthetic trials of
the draft's excitation by default, or the rig's telemetry); design the
SMCNDO/SMCWNDOS gains on the identified plant and box (verified by
co-simulation at the corners); co-simulate the four Table 2 runs on both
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
import datetime
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softseg.errors import SoftsegError

__all__ = ["ReportResult", "build_report", "N_ROBUSTNESS", "N_ROBUSTNESS_QUICK", "NOISE_DEG"]

N_ROBUSTNESS = 30        # plants of the robustness sample
N_ROBUSTNESS_QUICK = 8
NOISE_DEG = 0.03         # synthetic motion-capture noise on theta [deg]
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
                *(p for p in (self.metrics_json, self.params_toml, self.controller_toml, self.robustness_jsonl)
                  if p is not None)]


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _check_inputs(out_pdf, params, data) -> tuple[Path, Path | None, Path | None]:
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
        from softseg.design.identification import load_params

        load_params(params_path)  # bad keys / values: one line naming the file
    data_path = None
    if data is not None:
        data_path = Path(data)
        if not data_path.is_dir():
            raise SoftsegError(f"{data_path}: no such data folder")
        if not os.access(data_path, os.R_OK | os.X_OK):
            raise SoftsegError(f"{data_path}: cannot read the data folder")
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


def _corner_rows(mt) -> list[dict]:
    """Per plant, the smallest margins over the operating points (unstable if any point is)."""
    out = []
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
        out.append(row)
    return out


def _robustness_row(rec: dict) -> dict:
    """A sweep record as the report's robustness row (the columns of metrics.json and the CSV)."""
    row = {"index": rec["index"], "k": rec["k"], "d": rec["d"], "alpha": rec["alpha"], "status": rec["status"]}
    if rec["status"] == "ok":
        m = rec["metrics"]
        row.update(np=m["np"], mpo_deg=m["mpo_deg"], rmse_deg=m["rmse_deg"],
                   contact_detected_s=m["contact_detected_s"], contact_onset_s=m["contact_onset_s"])
    else:
        row.update(np=None, mpo_deg=None, rmse_deg=None, error=rec["error"])
    return row


def build_report(out_pdf=None, params=None, data=None, quick: bool = False, progress=print, *,
                 fmu=None, seed: int = 0) -> ReportResult:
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

    Raises
    ------
    SoftsegError
        Bad inputs (one line, before any work): a missing or invalid params file,
        a missing or unreadable data folder, an output that is not a writable .pdf path.
    """
    t_start = time.perf_counter()
    say = progress or (lambda _msg: None)
    out, params_path, data_path = _check_inputs(out_pdf, params, data)
    from softseg.design.identification import identify, load_params, load_trials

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
    from softseg.design.identification import synthetic_trials, write_params
    from softseg.design.loop import margin_table, uncertainty_corners
    from softseg.design.scenario import load_scenario
    from softseg.design.sweep import read_sweep, run_sweep
    from softseg.design.tuning import Spec, design_gains, write_controller
    from softseg.plant_fmu import Parameters, segment_numpy
    from softseg.plant_fmu.build import build_fmu
    from softseg.realtime.gains import Bounds, gains_hash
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
        truth = {k: v for k, v in known_plant.as_dict().items() if v != defaults[k]}
        plan = make_plan("draft", n_trials=n_trials, duration_s=duration, seed=seed, params=known_plant)
        trials = synthetic_trials(plan, truth, noise_deg=NOISE_DEG, seed=seed, fmu=fmu_path)
        source = (f"synthetic: draft excitation (eq 21), {n_trials} trials x {duration:g} s, noise {NOISE_DEG:g} deg,"
                  f" seed {seed}")
    else:
        source = f"rig data: {len(trials)} trials from {data_path}"
    ident = identify(trials, known_plant)
    params_toml = write_params(folder / "params.toml", ident)
    result.params_toml = params_toml
    nominal = ident.params
    bounds = Bounds(**ident.bounds)
    nom, bd = ident.nominal, ident.bounds
    say(f"[2/7] identified from {source}: k = {nom['k']:.4g} +/- {bd['delta_k']:.2g} N.m/rad, "
        f"d = {nom['d']:.4g} +/- {bd['delta_d']:.2g} N.m.s/rad, alpha = {nom['alpha']:.4g} +/- "
        f"{bd['delta_alpha']:.2g} N.m/psi ({time.perf_counter() - t0:.1f} s)")

    # ---- design
    t0 = time.perf_counter()
    spec = Spec()
    design = design_gains(spec, nominal, bounds, fmu=fmu_path, verify=True)
    gains = design.gains
    controller_toml = write_controller(folder / "controller.toml", design, params_toml)
    result.controller_toml = controller_toml
    bad = [r for r in design.verification if r["status"] != "ok"]
    g = gains.smcwndos
    say(f"[3/7] designed lambda = {g.lambda_s:g}, k_sf = {g.k_sf:g}, eta = {g.eta:g}, k_w = {g.k_w:g}; "
        f"verification {len(design.verification) - len(bad)} ok, {len(bad)} diverged "
        f"({time.perf_counter() - t0:.1f} s)")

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
                               "status": res.status, "diverged_reason": res.diverged_reason})
        say(f"[4/7] co-simulated {len(table2)} runs (4 controllers x 2 scenarios) in {time.perf_counter() - t0:.1f} s")

        # ---- robustness: the sweep library, in this process on the Table 2 master (no cluster start-up for
        # a few dozen runs); its JSON-lines file sits beside the report for `softseg sweep --summary`
        t0 = time.perf_counter()
        n_rob = N_ROBUSTNESS_QUICK if quick else N_ROBUSTNESS
        sweep = run_sweep("smcwndos", scenarios["object"], folder / f"{stem}_robustness.jsonl", samples=n_rob,
                          seed=seed, gains=gains, nominal=nominal, bounds=bounds, workers=0, sim=sim,
                          progress=False, overwrite=True)
        result.robustness_jsonl = sweep.path
        samples = [_robustness_row(r) for r in read_sweep(sweep.path).records]
        say(f"[5/7] robustness: {n_rob} plants from the box, SMCWNDOS on 'object' ({time.perf_counter() - t0:.1f} s)")
    finally:
        sim.close()

    # ---- margins and chattering
    t0 = time.perf_counter()
    corners = uncertainty_corners(nominal, bounds)
    mt = margin_table(spec.angles_deg, corners, nominal=nominal, gains=gains, controller="smcwndos")
    corner_rows = _corner_rows(mt)
    unstable = [r for r in corner_rows if r["status"] == "unstable"]
    cands = unstable or [r for r in corner_rows if r["status"] == "stable" and r["plant"] != "nominal"]
    worst_row = (unstable[0] if unstable else min(cands, key=lambda r: r["phase_margin_deg"])) if cands else \
        corner_rows[0]
    worst = worst_row["plant"]
    theta_margin = worst_row["worst_theta0_deg"]
    hold_deg = scenarios["free"].reference.peak_deg
    df_pred = describing_function_chatter(math.radians(hold_deg), nominal=nominal, gains=gains)
    relay_pred = sampled_relay_chatter(math.radians(hold_deg), nominal=nominal, gains=gains)
    chatter_rows = [{"source": "describing function", "amplitude_deg": df_pred.amplitude_deg,
                     "frequency_hz": df_pred.frequency_hz, "colour": "0.35"},
                    {"source": "sampled relay", "amplitude_deg": relay_pred.amplitude_deg,
                     "frequency_hz": relay_pred.frequency_hz, "colour": "0.65"}]
    for r in table2:
        if r["scenario"] == "free":
            chatter_rows.append({"source": f"co-sim {figures.LABELS[r['controller']]}",
                                 "amplitude_deg": r["chatter_deg"], "frequency_hz": r["chatter_hz"],
                                 "colour": figures.COLOURS[r["controller"]]})
    say(f"[6/7] margins at {len(corners)} plants x {len(spec.angles_deg)} angles (worst corner {worst}), "
        f"chattering predictions ({time.perf_counter() - t0:.1f} s)")

    # ---- metrics.json (no wall times, no paths, no dates: reproducible)
    ok = [s for s in samples if s["status"] == "ok"]

    def worst_of(key):
        have = [s for s in ok if s[key] is not None]
        return max(have, key=lambda s: s[key]) if have else None

    metrics = _clean({
        "softseg_version": __version__, "quick": quick, "seed": seed, "fmu_sha256": fmu_sha,
        "gains_sha256": gains_hash(gains),
        "identification": {"source": source if data_path is None else f"rig data: {len(trials)} trials",
                           "nominal": nom, "bounds": bd,
                           "trials": [{"name": t.name, "sha256": t.sha256} for t in trials]},
        "table2": table2,
        "verification": design.verification,
        "margins": corner_rows, "worst_corner": worst,
        "chatter": {"theta0_deg": hold_deg, "describing_function": {"amplitude_deg": df_pred.amplitude_deg,
                                                                      "frequency_hz": df_pred.frequency_hz},
                    "sampled_relay": {"amplitude_deg": relay_pred.amplitude_deg,
                                      "frequency_hz": relay_pred.frequency_hz}},
        "robustness": {"n": len(samples), "seed": seed, "controller": "smcwndos", "scenario": "object",
                       "n_ok": len(ok), "worst_np": worst_of("np"), "worst_mpo": worst_of("mpo_deg"),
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
             ("bounds delta_k, d, alpha", f"{bd['delta_k']:.3g}, {bd['delta_d']:.3g}, {bd['delta_alpha']:.3g}"),
             ("params.toml", f"{params_toml.name}  sha256 {_sha256(params_toml)}"),
             ("FMU", f"{fmu_path.name}  sha256 {fmu_sha}"),
             ("controller.toml", f"sha256 {controller_sha}"),
             ("gains hash", gains_hash(gains)),
             ("seeds", f"excitation/noise {seed}, robustness {seed}, scenarios "
                       f"{', '.join(f'{n} {s.seed}' for n, s in scenarios.items())}"),
             ("spec", f"PM >= {spec.phase_margin_deg:g} deg, GM >= {spec.gain_margin_db:g} dB, delay margin >= "
                      f"{spec.delay_margin_periods:g} periods at {', '.join(f'{a:g}' for a in spec.angles_deg)} deg")]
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
        ("table2", lambda: figures.table2_page(table2)),
        ("chatter", lambda: figures.chatter_page(chatter_rows, df_pred, relay_pred, hold_deg)),
        ("robustness", lambda: figures.robustness_page(samples, [r for r in design.verification
                                                                 if r["controller"] == "smcwndos"], n_rob, seed)),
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
    result.elapsed_s = time.perf_counter() - t_start
    say(f"[7/7] wrote {len(pages)} pages in {result.elapsed_s:.1f} s")
    return result
