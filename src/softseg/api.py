"""softseg from Python: one flat namespace, in python-control's style.

Each function does what the command of the same name does (:func:`build_fmu`, :func:`identify`, :func:`design`,
:func:`cosimulate`, :func:`sweep`, :func:`virtual_rig`, :func:`report`, :func:`plot_file`) and returns a result
object with ``to_text()``, ``plot()`` and, for tables, ``to_pandas()``; nothing is written into the working
directory unless a path is given.  The functions, their results, files and errors: docs/python.md.

Examples
--------
>>> from softseg import api
>>> sorted(api.__all__)[:4]
['CONTROLLERS', 'build_fmu', 'cosimulate', 'design']
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.realtime.params import load_params  # (Parameters, bounds) of a params.toml

__all__ = ["CONTROLLERS", "build_fmu", "identify", "design", "cosimulate", "sweep", "virtual_rig", "report",
           "load_params", "plot_file"]

#: The rig's controllers, by name.
CONTROLLERS = ("smc", "smcndo", "smcwndos")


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
             out_file: str | os.PathLike | None = None):
    """Grey-box identification of k, d and alpha (the draft's eq 21 trials).

    Parameters
    ----------
    data : path, optional
        A folder of the rig's trials (``softseg rig excite``); or use ``synthetic=True``.
    synthetic : bool
        Run the plan on the FMU with the hidden ``truth`` (k, d, alpha; default the documented plant).
    params : Parameters or path, optional
        The known plant (geometry, masses); a params.toml path is read.
    trials, duration_s, noise_deg, seed, kind
        The synthetic plan and its motion-capture noise.
    out_file : path, optional
        Also write the params.toml there.

    Returns
    -------
    IdentificationResult
        ``nominal``, ``bounds``, ``params``; ``to_pandas()`` per trial, ``plot()`` the draft's Fig 5.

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

    if (data is None) == (not synthetic):
        raise SoftsegError("identify: give data=FOLDER or synthetic=True")
    if isinstance(params, str | os.PathLike):
        params = load_params(params)[0]
    if data is not None:
        tr = identification.load_trials(data, allow_cut=allow_cut)
    else:
        plan = excitation.make_plan(kind, n_trials=trials, duration_s=duration_s, seed=seed, params=params)
        tr = identification.synthetic_trials(plan, truth or {}, noise_deg=noise_deg, seed=seed, fmu=fmu)
    result = identification.identify(tr, params, allow_poor_fit=allow_poor_fit)
    if out_file is not None:
        identification.write_params(out_file, result)
    return result


def design(params: str | os.PathLike | None = None, *, spec=None, fmu=None, verify: bool = True,
           out_file: str | os.PathLike | None = None, progress=None):
    """Choose the SMCNDO/SMCWNDOS gains on loop margins at every corner of the uncertainty box.

    Parameters
    ----------
    params : path, optional
        params.toml: the nominal plant and the box (default the documented plant, the draft's bounds).
    spec : Spec or path, optional
        The margins asked for (default: docs/design.md's).
    verify : bool
        Co-simulate the chosen gains at the corners.
    out_file : path, optional
        Also write controller.toml there.

    Returns
    -------
    DesignResult
        ``gains``, ``checks``, ``verification``; ``to_pandas()`` the margins, ``plot()`` PM per corner.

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
    from softseg.design.tuning.box import given_box
    from softseg.design.tuning.gains import Spec, design_gains, load_spec, write_controller
    from softseg.realtime.gains import Bounds

    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    nominal = bounds = None
    if params is not None:
        nominal, b = load_params(params)
        bounds = Bounds(**b)
    result = design_gains(spec, given_box(nominal, bounds), fmu=fmu, verify=verify, progress=progress)
    if out_file is not None:
        write_controller(out_file, result, params)
    return result


def cosimulate(controller: str, scenario, *, gains=None, params=None, fmu=None, observer_input: str | None = None,
               out: str | os.PathLike | None = None):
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
    from softseg.design.simulation.scenario import Scenario, load_scenario
    from softseg.plant_fmu.model import Parameters
    from softseg.realtime.gains import Gains, load_gains

    if controller not in CONTROLLERS:
        raise SoftsegError(f"controller {controller!r}: one of {', '.join(CONTROLLERS)}")
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    nominal = params if params is None or isinstance(params, Parameters) else load_params(params)[0]
    result = CoSimulation(fmu).run(controller, sc, g, nominal=nominal, observer_input=observer_input)
    if out is not None:
        result.write(out)
    return result


def sweep(controller: str, scenario, out_file: str | os.PathLike, *, samples: int = 100, corners: bool = False,
          seed: int = 0, gains=None, params=None, workers: int = 0, scheduler: str | None = None, fmu=None,
          progress: bool = False):
    """The scenario at plants drawn uniformly from the uncertainty box (JSON lines, resumable).

    Parameters
    ----------
    out_file : path
        The sweep file (resumed if it exists).
    workers : int
        0 runs in this process (default); N a Dask LocalCluster of N workers.

    Returns
    -------
    SweepResult
        ``to_pandas()`` the records, ``plot()`` NP and MPO histograms.
    """
    from softseg.design.sweep import run_sweep

    return run_sweep(controller, scenario, out_file, samples=samples, corners=corners, seed=seed, gains=gains,
                     params=params, workers=workers, scheduler=scheduler, fmu=fmu, progress=progress)


def virtual_rig(scenario, *, out: str | os.PathLike | None = None, controller: str = "smcwndos",
                duration_s: float | None = None, gains=None, params=None, fmu=None, lockstep: bool = True):
    """The rig's unchanged programs against the FMU (lockstep by default: simulated time).

    Parameters
    ----------
    out : path, optional
        The run folder (default a new temporary folder: the programs exchange files there).

    Returns
    -------
    VirtualRigResult
        The dict ``softseg rig virtual`` prints from, with ``to_text()``, ``to_pandas()``, ``plot()``.
    """
    if lockstep:
        from softseg.design.virtual.lockstep import run_lockstep_rig as run
    else:
        from softseg.design.virtual.virtual_rig import run_virtual_rig as run
    folder = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="softseg-rig-"))
    return run(scenario, duration_s=duration_s, out_dir=folder, controller=controller, gains=gains, fmu=fmu,
               params=params)


def report(out: str | os.PathLike, *, params=None, data=None, quick: bool = False, fmu=None, seed: int = 0,
           progress=None):
    """The whole pipeline and the PDF report, written into the folder ``out`` (report.pdf and its files).

    Returns
    -------
    ReportResult
        ``pdf``, ``pngs``, ``csvs``; ``plot(page)`` shows one page.
    """
    from softseg.reports.report import build_report

    return build_report(Path(out) / "report.pdf", params=params, data=data, quick=quick, progress=progress,
                        fmu=fmu, seed=seed)


def plot_file(path):
    """The figure of a trace.csv, metrics.json or sweep .jsonl file (``softseg plot``)."""
    from softseg.reports.plot import plot_file as _plot

    return _plot(path)
