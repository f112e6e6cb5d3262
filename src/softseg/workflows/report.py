"""The report as a library call: :func:`report` does what ``softseg report`` does (the whole pipeline on one set of
inputs into its own run folder, default ./softseg-out/report/, never beside a designed controller.toml) and
returns an :class:`~softseg.workflows.workspace.Outcome` (exit code 1 when the design's verification failed over
the box: the report is still written and lists the failures).
"""

from __future__ import annotations

from pathlib import Path

from softseg.files import default_out
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["report", "report_pdf"]


def report_pdf(out: str | None, out_file: str | None) -> Path:
    """Where the report goes: ``out_file``, else ``out``/report.pdf, else ./softseg-out/report/report.pdf.

    The old spelling, ``out`` a ``.pdf`` (or ``.png``) file, still names the file, with a deprecation line.
    """
    if out_file:
        return ws.out_file(out, out_file, ".pdf", "report.pdf")
    if out and Path(out).suffix.lower() in (".pdf", ".png"):   # the old spelling: --out FILE.pdf
        return ws.out_file(out, out_file, Path(out).suffix.lower(), "report.pdf")
    # its own run folder: never beside a designed ./softseg-out/controller.toml
    return Path(out) / "report.pdf" if out else default_out("report", "report.pdf")


def report(*, params: str | None = None, data: str | None = None, out: str | None = None,
           out_file: str | None = None, quick: bool = False, seed: int = 0, fmu: str | None = None,
           box: str = "identified", plant: str | None = None, html: bool = False, say: Say | None = print,
           progress: Say | None = None) -> Outcome:
    """Run the pipeline and write the PDF report (with PNGs, CSVs, metrics.json) into its run folder.

    Parameters
    ----------
    params : str, optional
        params.toml: the known plant (default the documented plant).
    data : str, optional
        Identify from the rig's telemetry in this folder (default synthetic trials).
    out, out_file : str, optional
        The run folder (default ./softseg-out/report/), or the PDF itself (its files go beside it).
    quick : bool
        Fewer, shorter synthetic trials and robustness samples.
    seed : int
        Excitation, noise and robustness seed.
    fmu : str, optional
    box : str
        The box the design, margins and robustness hold over: ``identified``, ``draft`` or a box TOML.
    plant : str, optional
        The true plant of the synthetic trials (default the lab fabric).
    html : bool
        Also an interactive, self-contained report.html beside the PDF.
    say : callable, optional
        Where the lines go (default ``print``; None for none).
    progress : callable, optional
        The pipeline's progress lines (default ``say``).

    Returns
    -------
    Outcome
        ``result`` the ReportResult (``pdf``, ``pngs``, ``csvs``); exit code 1 when the verification failed.
    """
    from softseg.reports.report import build_report

    say = say_to(say)
    ws.say_used(say, "plant", "controllers", params=params)
    pdf = report_pdf(out, out_file)
    kw = {"html": True} if html else {}
    r = build_report(pdf, params=params, data=data, quick=quick, progress=say if progress is None else progress,
                     fmu=fmu, seed=seed, box=box, plant=plant, **kw)
    say(f"report: {r.pdf} ({r.n_pages} pages)")
    say(f"figures: {len(r.pngs)} PNG files beside it, e.g. {r.pngs[0]}")
    say("tables: " + ", ".join(str(p) for p in r.csvs))
    say(f"metrics: {r.metrics_json}; params: {r.params_toml}; gains: {r.controller_toml}")
    if getattr(r, "html", None):
        say(f"interactive: {r.html}")
    if not r.verified:
        # the report is written (it documents the failure) but the gains in it are not verified: a failed check,
        # as for design --allow-partial, so that a script cannot take them for verified ones
        ws.stderr(f"softseg: verification failed over the box: {r.verification}; controller.toml's [verification] "
                  "table and the report's Table 2 and verification pages list the failures")
        return Outcome(1, r, {"pdf": Path(r.pdf)})
    return Outcome(0, r, {"pdf": Path(r.pdf)})
