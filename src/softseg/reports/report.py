"""``softseg report``: the whole pipeline into one multi-page PDF, with PNGs, CSVs and metrics.json beside it.

:func:`build_report` checks the inputs, runs :func:`softseg.design.pipeline.run_pipeline` (FMU, identification
on the lab fabric or the rig's data, the box, the design, Table 2, the robustness sweeps, margins, chattering)
and renders it with :func:`render_report`: pages 1 title and provenance, 2 model, 3 identification,
4 margins, 5-6 tracking, 7 Table 2, 8 chattering, 9 robustness.  Every number on page 7 is in
``metrics.json``; same inputs and seed give the same ``metrics.json`` (docs/design.md).

Examples
--------
>>> from softseg.reports.report import build_report
>>> r = build_report("out/report.pdf", quick=True)   # doctest: +SKIP
>>> r.pdf, r.metrics_json                             # doctest: +SKIP
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from softseg import __version__
from softseg.design.identification import load_trials
from softseg.design.pipeline import (
    CHATTER_NONE_BELOW_HZ,
    N_ROBUSTNESS,
    N_ROBUSTNESS_QUICK,
    NOISE_DEG,
    REPORT_SPEC,
    TASK_INFEASIBLE,
    PipelineResult,
    chatter_frequency_label,
    mpo_floor,
    run_pipeline,
    table2_claims,
)
from softseg.design.plotting import plain_figures
from softseg.design.simulation.scenario import LAB_FABRIC_NAME, lab_fabric, load_plant_file
from softseg.design.style import CONTROLLER_COLOURS, CONTROLLER_LABELS
from softseg.design.tuning.box import BOX_CHOICES, Box, load_box
from softseg.errors import SoftsegError
from softseg.files import default_out, file_sha256
from softseg.live import require_bokeh
from softseg.live.html import write_report_html
from softseg.plant_fmu import segment_numpy
from softseg.realtime.gains import gains_hash
from softseg.realtime.params import ESTIMATED, UNITS, load_params
from softseg.reports import figures

# the pipeline's constants and claims, re-exported: the report's own names since softseg 0.1
__all__ = ["ReportResult", "build_report", "render_report", "N_ROBUSTNESS", "N_ROBUSTNESS_QUICK", "NOISE_DEG",
           "REPORT_SPEC", "TASK_INFEASIBLE", "CHATTER_NONE_BELOW_HZ", "table2_claims", "mpo_floor",
           "chatter_frequency_label"]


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
    #: the design's co-simulated verification over the box: True only when every criterion held on every plant
    verified: bool = False
    #: its one-line summary (plants, runs, exclusions, failures)
    verification: str = ""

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


def _check_inputs(out_pdf, params, data, box="identified") -> tuple[Path, Path | None, Path | None]:
    """Every check that can fail on the user's input, before any work or any file is written."""
    out = Path(out_pdf) if out_pdf is not None else default_out("report.pdf")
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
    pct = ident.relative_pct(values, prefix) if ident is not None else box.relative_pct()
    return ", ".join(f"{n} +/- {values[prefix + n]:.3g} {UNITS[n]} ({pct[n]:.3g} %)" for n in ESTIMATED)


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
        (:func:`softseg.design.tuning.box.load_box`, around the identified nominal): the
        plant box of this report's identification (default), the draft's eq 8, or a
        box file.  The title page says which and where it came from.
    plant : path, optional
        The true plant of the synthetic trials: a TOML whose ``[plant]`` table
        sets it (default: the lab fabric, :data:`softseg.design.simulation.scenario.LAB_FABRIC_FILE`).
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

    truth_plant = load_plant_file(plant) if plant is not None else lab_fabric()  # bad file: before any work
    truth_source = str(plant) if plant is not None else LAB_FABRIC_NAME
    if html:

        require_bokeh("softseg report --html")   # before any work

    trials = load_trials(data_path) if data_path is not None else None  # bad CSV files: fail before any work
    known = load_params(params_path)[0] if params_path is not None else None
    if fmu is not None and not Path(fmu).is_file():
        raise SoftsegError(f"{fmu}: no such FMU")
    out.parent.mkdir(parents=True, exist_ok=True)
    run = run_pipeline(out.parent, trials=trials, data_source=str(data_path) if data_path else None, known=known,
                       truth_plant=truth_plant, truth_source=truth_source, quick=quick, fmu=fmu, seed=seed, box=box,
                       robustness_stem=out.stem, progress=say)
    result = render_report(run, out, params_path=params_path, html=html)
    result.elapsed_s = time.perf_counter() - t_start
    say(f"[7/7] wrote {result.n_pages} pages in {result.elapsed_s:.1f} s")
    return result


#: The chatter page's colour per source (grey for the predictions, SMC's colour for its co-simulations).
_CHATTER_COLOURS = {"describing function": "0.35", "sampled relay": "0.65"}


def _threshold_origin(modes, free_motion: dict, margin: float) -> dict:
    """What set SMCWNDOS's thresholds, for the Table 2 page: the nominal plant's free-motion error, the largest
    evidence of the envelope's free motion and the run it came from (``free_motion``:
    :attr:`softseg.design.tuning.gains.DesignResult.free_motion`), the thresholds as lines in the path's speed."""
    return {"e_th_deg": modes.e_th_deg, "delta_th1_nm": modes.delta_th1_nm, "margin": margin,
            "delta_th1_nm_s_deg": modes.delta_th1_nm_s_deg, "delta_push_nm": modes.delta_push_nm,
            "delta_push_nm_s_deg": modes.delta_push_nm_s_deg,
            "nominal_error_deg": free_motion.get("nominal_error_deg", float("nan")),
            "max_evidence_nm": free_motion.get("max_evidence_anywhere_nm", float("nan")),
            "evidence_case": free_motion.get("evidence_anywhere_case") or "-"}


def render_report(run: PipelineResult, out_pdf: str | os.PathLike, *, params_path=None,
                  html: bool = False) -> ReportResult:
    """Draw a computed pipeline (:func:`softseg.design.pipeline.run_pipeline`): the PDF, its PNGs and CSVs,
    ``metrics.json``, and with ``html`` the interactive page, all beside ``out_pdf``.

    Returns
    -------
    ReportResult
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_pdf import PdfPages

    out = Path(out_pdf)
    stem, folder = out.stem, out.parent
    folder.mkdir(parents=True, exist_ok=True)
    result = ReportResult(out, params_toml=run.params_toml, controller_toml=run.controller_toml,
                          robustness_jsonl=run.robustness_jsonl, verified=bool(run.design.verify.ok),
                          verification=run.design.verify.summary())
    ident, box, gains, nominal, spec, design = run.ident, run.box, run.gains, run.nominal, run.spec, run.design
    nom, bd, conf = ident.nominal, ident.bounds, ident.confidence
    chatter_rows = [{**r, "colour": _CHATTER_COLOURS.get(r["source"], CONTROLLER_COLOURS["smc"])}
                    for r in run.chatter_rows]

    # ---- metrics.json (no wall times, no paths, no dates: reproducible)
    metrics_path = folder / "metrics.json"
    metrics_path.write_text(json.dumps(run.metrics(), indent=2) + "\n")
    result.metrics_json = metrics_path

    # ---- CSVs
    result.csvs = [
        _write_csv(folder / f"{stem}_table2.csv", run.table2),
        _write_csv(folder / f"{stem}_identification.csv", ident.per_trial),
        _write_csv(folder / f"{stem}_margins.csv", run.margins.rows),
        _write_csv(folder / f"{stem}_margins_corners.csv", run.corner_rows),
        _write_csv(folder / f"{stem}_verification.csv", run.design.verification),
        _write_csv(folder / f"{stem}_robustness.csv", run.samples),
        _write_csv(folder / f"{stem}_chatter.csv", run.chatter_rows),
    ]

    # ---- pages
    controller_sha = file_sha256(run.controller_toml)
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    params_desc = (f"{params_path} (sha256 {file_sha256(params_path)[:16]})" if params_path else
                   "documented plant, softseg.plant_fmu.Parameters() (docs/model.md)")
    infeasible = run.infeasible
    v = design.verify
    verdict = ("VERIFIED: every criterion met on every plant and over the operating envelope" if v.ok else
               f"NOT VERIFIED: {len(design.failures)} failed criteria; "
               + "; ".join(design.binding()[:2]))
    g = gains.smcwndos
    lines = [("softseg version", __version__), ("date (UTC)", date),
             ("verdict", verdict),
             ("verification", v.summary()),
             ("SMCWNDOS gains", f"lambda = {g.lambda_s:g} 1/s, k_sf = {g.k_sf:g} 1/s, eta = {g.eta:g} rad/s2, "
                                f"mu = {g.mu:g} rad/s, k_w = {g.k_w:g} 1/s"),
             ("SMCWNDOS thresholds", design.thresholds_line()),
             ("mode", "quick" if run.quick else "full"),
             ("known plant", params_desc),
             ("identified from", run.source),
             ("nominal k, d, alpha", f"{nom['k']:.5g} N.m/rad, {nom['d']:.5g} N.m.s/rad, {nom['alpha']:.5g} N.m/psi"),
             ("fit per trial", f"NRMSE {', '.join(f'{q:.3f}' for q in ident.nrmse)}"),
             ("plant box (identified)", _half_widths(bd, "delta_", ident) + "; largest |trial - mean|"),
             ("estimator confidence", _half_widths(conf, "conf_", ident) + "; 2 sigma of one trial's fit (noise)"),
             ("box used", f"{box.kind}: {_half_widths(box.as_dict(), 'delta_', None, box)}"
                          + ("" if box.ratios_pct() is None else
                             " (the hull of the ratio box: alpha with k/alpha +- {k/alpha:g} % and d/alpha +- "
                             "{d/alpha:g} %)".format_map(box.ratios_pct()))),
             ("box from", f"{box.source}; nominal from {box.nominal_source}"),
             ("box provenance", box.provenance),
             ("infeasible corners", ("; ".join(f"{n}: {why}" for n, why in infeasible.items()) or "none")
              + " (left out of the worst corner)"),
             ("params.toml", f"{run.params_toml.name}  sha256 {file_sha256(run.params_toml)}"),
             ("FMU", f"{run.fmu_path.name}  sha256 {run.fmu_sha256}"),
             ("controller.toml", f"sha256 {controller_sha}"),
             ("gains hash", gains_hash(gains)),
             ("seeds", f"excitation/noise {run.seed}, robustness {run.seed}, scenarios "
                       f"{', '.join(f'{n} {s.seed}' for n, s in run.scenarios.items())}"),
             ("spec", f"PM >= {spec.phase_margin_deg:g} deg, GM >= {spec.gain_margin_db:g} dB, delay margin >= "
                      f"{spec.delay_margin_periods:g} periods at {', '.join(f'{a:g}' for a in spec.angles_deg)} deg")]
    lines = _wrapped(lines)
    trials = run.trials
    shown = list(trials)[:12]
    for t in shown:
        lines.append((f"data {t.name}", f"sha256 {t.sha256}"))
    if len(trials) > len(shown):
        lines.append(("data", f"... and {len(trials) - len(shown)} more (params.toml lists them)"))
    data_fit = None
    if run.from_rig_data:      # the fit to the rig's data drawn on the model page
        data_fit = []
        for name, (t, meas, sim_th) in zip(ident.names, ident.fits):
            step = max(1, len(t) // 600)
            xm, _, zm = segment_numpy.tip_position(meas[::step], nominal)
            xp, _, zp = segment_numpy.tip_position(sim_th[::step], nominal)
            data_fit.append((name, t[::step], (xm / nominal.L, zm / nominal.L), (xp / nominal.L, zp / nominal.L)))
    runs = run.runs
    pages = [
        ("title", lambda: figures.title_page(lines, "softseg design report",
                                             "pneumatic fabric soft-arm segment: model, identification, "
                                             "control design, co-simulation")),
        ("model", lambda: figures.model_page(nominal, data_fit)),
        ("identification", lambda: figures.identification_page(ident)),
        ("margins", lambda: figures.margins_page(run.margins, run.corner_rows, run.worst_corner,
                                                 run.worst_theta0_deg)),
        ("tracking_free", lambda: figures.tracking_page(5, "free", runs["free"], nominal.p_max_psi, gains)),
        ("tracking_object", lambda: figures.tracking_page(6, "object", runs["object"], nominal.p_max_psi, gains)),
        ("table2", lambda: figures.table2_page(run.table2, run.claims, run.mpo_floor_deg, run.excluded, run.smc_eta,
                                               design.failures, _threshold_origin(
                                                   gains.modes, design.free_motion, spec.threshold_margin),
                                               design.baseline_divergences)),
        ("chatter", lambda: figures.chatter_page(chatter_rows, run.df_pred, run.relay_pred, run.hold_deg)),
        ("robustness", lambda: figures.robustness_page(run.samples, [r for r in design.verification
                                                                     if r["plant"] == "lab-fabric"],
                                                       run.n_robustness, run.seed, design.spec, run.excluded)),
    ]
    hashes = f"FMU sha256 {run.fmu_sha256}; controller.toml sha256 {controller_sha}; gains {gains_hash(gains)}"
    meta = {"Title": f"softseg {__version__} design report", "Author": f"softseg {__version__}",
            "Subject": f"softseg {__version__}: {hashes}",
            "Keywords": f"softseg {__version__}, fmu:{run.fmu_sha256}, controller:{controller_sha}, seed:{run.seed}",
            "Creator": f"softseg {__version__} report", "CreationDate": None}
    tmp_pdf = out.with_name(f".{out.name}.tmp")
    try:
        with PdfPages(tmp_pdf, metadata=meta) as pdf, plain_figures():   # user text printed as written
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
        result.html = write_report_html(folder / f"{stem}.html", runs=runs, table2=run.table2, samples=run.samples,
                                        p_max_psi=nominal.p_max_psi,
                                        thresholds=(gains.modes.delta_th1_nm, gains.modes.delta_th2_nm),
                                        labels=CONTROLLER_LABELS, colours=CONTROLLER_COLOURS,
                                        title=f"softseg {__version__} design report")
    return result
