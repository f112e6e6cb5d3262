"""softseg from Python: one flat namespace, in python-control's style.

Each function does what the command of the same name does (:func:`build_fmu`, :func:`identify`, :func:`design`,
:func:`cosimulate`, :func:`sweep`, :func:`virtual_rig`, :func:`report`, :func:`plot_file`) with the command's
policies (the box, the true plant, nothing written after a failed verification unless ``allow_partial``) and
returns a result object with ``to_text()``, ``plot()`` and, for tables, ``to_pandas()``; nothing is written into
the working directory unless a path is given (``report`` alone, like ``softseg report``, defaults to its run
folder ./softseg-out/report/).  The commands themselves, lines and exit status included, are the workflow
functions re-exported here (:func:`cosim`, :func:`envelope`, :func:`fmu_check`, :func:`rig_virtual`,
:func:`deploy`, ...: :mod:`softseg.workflows`).  The functions, their results, files and errors: docs/python.md.

Examples
--------
>>> from softseg import api
>>> sorted(api.__all__)[:4]
['Outcome', 'accel_build', 'accel_status', 'build_fmu']
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from softseg import workflows
from softseg.errors import SoftsegError
from softseg.realtime.params import load_params  # (Parameters, bounds) of a params.toml
from softseg.workflows import design as _design
from softseg.workflows import identify as _identify
from softseg.workflows import report as _report
from softseg.workflows import workspace as _ws
from softseg.workflows.accel import accel_build, accel_status
from softseg.workflows.cosim import cosim
from softseg.workflows.fmu import fmu_build, fmu_check, fmu_generate, free_response
from softseg.workflows.plot import plot
from softseg.workflows.rig import (
    deploy,
    rig_excite,
    rig_high,
    rig_keygen,
    rig_low,
    rig_safe,
    rig_status,
    rig_virtual,
    rig_watch,
)
from softseg.workflows.sweep import envelope
from softseg.workflows.workspace import Outcome

__all__ = ["build_fmu", "identify", "design", "cosimulate", "sweep", "virtual_rig", "report", "load_params",
           "plot_file", "workflows", "Outcome",
           # the commands as calls (their lines through say=, an Outcome with the exit code): softseg.workflows
           "fmu_build", "fmu_check", "fmu_generate", "free_response", "cosim", "envelope", "plot", "rig_low",
           "rig_high", "rig_safe", "rig_status", "rig_keygen", "rig_excite", "rig_virtual", "rig_watch", "deploy",
           "accel_build", "accel_status"]


def build_fmu(out_file: str | os.PathLike | None = None, *, fmi_version: int = 2, overwrite: bool = False):
    """Build (or reuse) the segment FMU.

    Parameters
    ----------
    out_file : path, optional
        The ``.fmu`` to write; default the user cache folder.
    fmi_version : {2, 3}
    overwrite : bool
        Rebuild even when nothing changed.

    Returns
    -------
    BuildResult
        ``path``, ``rebuilt``, ``sha256``; ``str()`` is one line.

    Examples
    --------
    >>> r = build_fmu()                          # cached: seconds the first time, then a hash check
    >>> r.path.suffix, r.fmi_version
    ('.fmu', 2)
    """
    from softseg.plant_fmu.build import build_fmu as _build

    return _build(out_file, fmi_version=fmi_version, force=overwrite)


def identify(data: str | os.PathLike | None = None, *, synthetic: bool = False, truth: dict | None = None,
             params=None, trials: int = 9, duration_s: float = 60.0, noise_deg: float = 0.0, seed: int = 0,
             kind: str = "draft", allow_poor_fit: bool = False, allow_cut: bool = False, fmu=None,
             out_file: str | os.PathLike | None = None, plan: str | os.PathLike | None = None,
             plant: str | os.PathLike | None = None, overwrite: bool = False):
    """Grey-box identification of k, d and alpha (the draft's eq 21 trials), or the plan of its trials.

    Parameters
    ----------
    data : path, optional
        A folder of the rig's trials (``softseg rig excite``); or use ``synthetic=True``, or ``plan``.
    synthetic : bool
        Run the plan on the FMU with the hidden ``truth`` (k, d, alpha) over the true plant.
    truth : dict, optional
        k, d, alpha of the synthetic truth (default: the true plant's).
    plant : path, optional
        With ``synthetic``: the true plant, a TOML whose [plant] table sets it (``softseg identify --plant``;
        default the documented plant).
    params : Parameters or path, optional
        The known plant (geometry, masses); a params.toml path is read.
    trials, duration_s, noise_deg, seed, kind
        The synthetic plan and its motion-capture noise.
    out_file : path, optional
        Also write the params.toml there.
    plan : path, optional
        Only write the excitation plan for the rig into this folder (``softseg identify --plan``; ``overwrite``
        replaces an existing one) and return it.

    Returns
    -------
    IdentificationResult
        ``nominal``, ``bounds``, ``params``; ``to_pandas()`` per trial, ``plot()`` the draft's Fig 5 (with
        ``plan``: the Plan, ``coverage()`` its coverage).

    Raises
    ------
    PoorFitError
        An estimate ends on the search bound or a fit is poor (unless ``allow_poor_fit``).

    Examples
    --------
    >>> r = identify(synthetic=True, truth={"k": 0.6}, trials=2, duration_s=20.0)
    >>> round(r.nominal["k"], 2)
    0.6
    """
    from softseg.design import identification
    from softseg.design.identification import excitation

    if sum([data is not None, bool(synthetic), plan is not None]) != 1:
        raise SoftsegError("identify: give data=FOLDER, synthetic=True or plan=FOLDER")
    if plant is not None and not synthetic:
        raise SoftsegError("identify: plant=FILE sets the true plant of synthetic=True trials")
    if isinstance(params, str | os.PathLike):
        params = load_params(params)[0]
    if plan is not None:
        folder = excitation.write_plan(plan, kind=kind, n_trials=trials, duration_s=duration_s, seed=seed,
                                       params=params, overwrite=overwrite)
        return excitation.load_plan(folder)
    if data is not None:
        tr = identification.load_trials(data, allow_cut=allow_cut)
    else:
        p = excitation.make_plan(kind, n_trials=trials, duration_s=duration_s, seed=seed, params=params)
        true_plant, source = _identify.synthetic_truth(_path(plant), truth) if plant is not None else (truth or {},
                                                                                                     None)
        tr = identification.synthetic_trials(p, true_plant, noise_deg=noise_deg, seed=seed, fmu=fmu,
                                             **({"truth_source": source} if source else {}))
    result = identification.identify(tr, params, allow_poor_fit=allow_poor_fit)
    if out_file is not None:
        identification.write_params(out_file, result)
    return result


def design(params: str | os.PathLike | None = None, *, spec=None, fmu=None, verify: bool = True,
           out_file: str | os.PathLike | None = None, progress=None, box: str | os.PathLike | None = None,
           envelope: str | os.PathLike | None = None, workers: int | None = 0, allow_partial: bool = False,
           margins_json: str | os.PathLike | None = None):
    """Choose the SMCNDO/SMCWNDOS gains on loop margins at every corner of the uncertainty box.

    ``softseg design``'s policy: controller.toml is written (to ``out_file``) only when the verification
    passed, or with ``allow_partial=True`` (then with a ``[verification]`` table listing the failures).

    Parameters
    ----------
    params : path, optional
        params.toml: the nominal plant and the box (default the documented plant, the draft's bounds).
    spec : Spec or path, optional
        The margins asked for (default: docs/design.md's).
    verify : bool
        Co-simulate the chosen gains over the box and the operating envelope.
    out_file : path, optional
        Also write controller.toml there.
    box : {"identified", "draft"} or path, optional
        The uncertainty box: identified (the default with ``params``), draft (the default without) or a box TOML.
    envelope : path, optional
        envelope.toml (default the built-in operating envelope).
    workers : int or None
        Dask workers for the verification: 0 in this process (default), None one per core.
    allow_partial : bool
        Write ``out_file`` even when the verification failed.
    margins_json : path, optional
        Also write the margins and the verification as JSON.

    Returns
    -------
    DesignResult
        ``gains``, ``checks``, ``verification``, ``failures``; ``to_pandas()`` the margins, ``plot()`` PM per corner.

    Raises
    ------
    DesignInfeasibleError
        No gains meet the spec.

    Examples
    --------
    >>> r = design(verify=False)                                       # doctest: +SKIP
    >>> min(c.phase_margin_deg for c in r.checks) >= r.spec.phase_margin_deg   # doctest: +SKIP
    True
    """
    out = _design.design(params=_path(params), box=_path(box), spec=spec, workers=workers, out_file=_path(out_file),
                         margins_json=_path(margins_json), fmu=fmu, no_workspace=True, envelope=envelope,
                         no_verify=not verify, allow_partial=allow_partial, say=None,
                         progress=progress or _ws.quiet, write=out_file is not None)
    if out.error is not None:
        raise out.error
    return out.result


def cosimulate(controller: str, scenario, *, gains=None, params=None, fmu=None, observer_input: str | None = None,
               out: str | os.PathLike | None = None, plant: str | os.PathLike | None = None):
    """One closed-loop run of a controller against the FMU on a scenario.

    Parameters
    ----------
    controller : {"smc", "smcndo", "smcwndos"}
    scenario : "free", "object", a scenario TOML path or a Scenario
    gains : path or Gains, optional
        controller.toml (default the documented hand-tuned set).
    params : path or Parameters, optional
        The controller's nominal plant (default the documented plant).
    out : path, optional
        A folder for ``trace.csv`` and ``metrics.json`` (nothing is written without it).
    plant : path, optional
        The true plant: a TOML whose [plant] table overrides the scenario's, key by key (``--plant``).

    Returns
    -------
    CosimResult
        ``metrics``, ``trace``, ``status``; ``to_pandas()`` the trace, ``plot()`` theta/pressures/Delta_hat.

    Examples
    --------
    >>> r = cosimulate("smcwndos", "object")
    >>> r.status, round(r.metrics["rmse_deg"], 1) < 3.0
    ('ok', True)
    """
    from softseg.design.simulation.cosim import CoSimulation
    from softseg.plant_fmu.model import Parameters
    from softseg.realtime.gains import Gains, load_gains

    names = _ws.controller_names()
    if controller not in names:
        raise SoftsegError(f"controller {controller!r}: one of {', '.join(names)}")
    sc = _ws.true_plant_scenario(scenario, _path(plant), _ws.quiet)
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    nominal = params if params is None or isinstance(params, Parameters) else load_params(params)[0]
    result = CoSimulation(fmu).run(controller, sc, g, nominal=nominal, observer_input=observer_input)
    if out is not None:
        result.write(out)
    return result


def sweep(controller: str, scenario, out_file: str | os.PathLike, *, samples: int = 100, corners: bool = False,
          seed: int = 0, gains=None, params=None, workers: int = 0, scheduler: str | None = None, fmu=None,
          progress: bool = False, box: str | os.PathLike | None = None, plant: str | os.PathLike | None = None,
          observer_input: str | None = None, batch_size: int | None = None):
    """The scenario at plants drawn uniformly from the uncertainty box (JSON lines, resumable).

    Parameters
    ----------
    out_file : path
        The sweep file (resumed if it exists).
    workers : int
        0 runs in this process (default); N a Dask LocalCluster of N workers.
    box : {"identified", "draft"} or path, optional
        The box the plants are drawn from (default: identified with ``params``, else the draft's).
    plant : path, optional
        The true plant's [plant] table over the scenario's (each sample's k, d, alpha replace its own).

    Returns
    -------
    SweepResult
        ``to_pandas()`` the records, ``plot()`` NP and MPO histograms.
    """
    from softseg.design.sweep import run_sweep

    kw = {}
    if box is not None:
        kw["box"] = _ws.choose_box(_path(box), _path(params))
    if plant is not None:
        scenario = _ws.true_plant_scenario(scenario, _path(plant), _ws.quiet)
    if batch_size is not None:
        kw["batch_size"] = batch_size
    return run_sweep(controller, scenario, out_file, samples=samples, corners=corners, seed=seed, gains=gains,
                     params=params, workers=workers, scheduler=scheduler, fmu=fmu, progress=progress,
                     observer_input=observer_input, **kw)


def virtual_rig(scenario, *, out: str | os.PathLike | None = None, controller: str = "smcwndos",
                duration_s: float | None = None, gains=None, params=None, fmu=None, lockstep: bool = True,
                plant: str | os.PathLike | None = None, excite: str | os.PathLike | None = None,
                trials: str | None = None):
    """The rig's unchanged programs against the FMU (lockstep by default: simulated time).

    Parameters
    ----------
    out : path, optional
        The run folder (default a new temporary folder: the programs exchange files there).
    plant : path, optional
        The true plant: a TOML whose [plant] table overrides the scenario's, key by key (``--plant``).
    excite : path, optional
        Play this identification plan open loop instead (``softseg rig virtual --excite``; always lockstep) and
        write the trial files into ``out``; ``trials`` (e.g. "1,3,5") picks some.

    Returns
    -------
    VirtualRigResult
        The dict ``softseg rig virtual`` prints from, with ``to_text()``, ``to_pandas()``, ``plot()`` (with
        ``excite``: the dict of the trials, ``"trials"`` and ``"out"``).
    """
    folder = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="softseg-rig-"))
    sc = _ws.true_plant_scenario(scenario if scenario is not None else "free",
                                 _path(plant), _ws.quiet)
    if excite is not None:
        from softseg.design.virtual.lockstep import run_lockstep_excite

        return run_lockstep_excite(excite, folder, plant=sc.plant.as_dict(), trials=trials, fmu=fmu)
    if lockstep:
        from softseg.design.virtual.lockstep import run_lockstep_rig as run
    else:
        from softseg.design.virtual.virtual_rig import run_virtual_rig as run
    return run(sc if plant is not None else scenario, duration_s=duration_s, out_dir=folder, controller=controller,
               gains=gains, fmu=fmu, params=params)


def report(out: str | os.PathLike | None = None, *, params=None, data=None, quick: bool = False, fmu=None,
           seed: int = 0, progress=None, box: str = "identified", plant: str | os.PathLike | None = None,
           html: bool = False, out_file: str | os.PathLike | None = None):
    """The whole pipeline and the PDF report, written into the folder ``out`` (report.pdf and its files).

    Parameters
    ----------
    out : path, optional
        The run folder (default ./softseg-out/report/, as ``softseg report``); or ``out_file`` the PDF.
    box : {"identified", "draft"} or path
        The box the design, margins and robustness hold over (default the identified plant box).
    plant : path, optional
        The true plant of the synthetic trials (default the lab fabric).
    html : bool
        Also an interactive, self-contained report.html beside the PDF.

    Returns
    -------
    ReportResult
        ``pdf``, ``pngs``, ``csvs``, ``verified``; ``plot(page)`` shows one page.
    """
    res = _report.report(params=_path(params), data=data, out=_path(out), out_file=_path(out_file), quick=quick,
                         seed=seed, fmu=fmu, box=_path(box), plant=_path(plant), html=html, say=None,
                         progress=progress or _ws.quiet)
    return res.result


def _path(value):
    """A path-like as the ``str`` the workflows take (anything else as it is)."""
    return os.fspath(value) if isinstance(value, os.PathLike) else value


def plot_file(path):
    """The figure of a trace.csv, metrics.json or sweep .jsonl file (``softseg plot``)."""
    from softseg.reports.plot import plot_file as _plot

    return _plot(path)
