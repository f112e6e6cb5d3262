"""The segment FMU's commands as library calls: :func:`fmu_build` (``softseg fmu build``), :func:`fmu_check`
(``softseg fmu check``), :func:`fmu_generate` (``softseg fmu generate``) and :func:`free_response`
(``softseg free-response``); each says the command's lines through ``say`` and returns an
:class:`~softseg.workflows.workspace.Outcome`.
"""

from __future__ import annotations

import sys

from softseg.errors import SoftsegError
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["fmu_build", "fmu_check", "fmu_generate", "free_response"]


def fmu_build(*, out: str | None = None, out_file: str | None = None, fmi_version: int = 2,
              overwrite: bool = False, say: Say | None = print) -> Outcome:
    """Build (or reuse) the ME+CS FMU from C source.

    Parameters
    ----------
    out : str, optional
        Folder for the FMU (default ./softseg-out/).
    out_file : str, optional
        The ``.fmu`` file to write instead.
    fmi_version : {2, 3}
    overwrite : bool
        Rebuild even when the sources are unchanged.
    say : callable, optional
        Where the lines go (default ``print``; None for none).

    Returns
    -------
    Outcome
        ``result`` the BuildResult; exit code 0.
    """
    from softseg.plant_fmu.build import build_fmu, default_fmu_path

    target = ws.out_file(out, out_file, ".fmu", default_fmu_path(fmi_version).name)
    r = build_fmu(target, fmi_version=fmi_version, force=overwrite)
    state = "built" if r.rebuilt else "up to date (sources unchanged)"
    say_to(say)(f"{r.path}: FMI {r.fmi_version}.0 ME+CS FMU {state}; sha256 {r.sha256}")
    return Outcome(0, r, {"fmu": r.path})


def fmu_check(*, file: str | None = None, duration_s: float = 2.0, say: Say | None = print) -> Outcome:
    """Validate an FMU, list its symbols and run a short free response.

    Parameters
    ----------
    file : str, optional
        The ``.fmu`` (default ./softseg-out/softseg_segment.fmu, or the cache the library uses).
    duration_s : float
        Free-response length [s] (0 = skip).
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the check report; exit code 1 when a check failed.
    """
    from softseg.plant_fmu.build import default_fmu_path
    from softseg.plant_fmu.check import check_fmu

    say = say_to(say)
    path = file or default_fmu_path(2)
    if file is None:
        say(f"checking {path} (the default FMU; softseg fmu build writes it)")
    report = check_fmu(path, run_seconds=duration_s)
    say(report.format())
    return Outcome(0 if report.ok else 1, report)


def fmu_generate(*, check: bool = False, say: Say | None = print) -> Outcome:
    """Regenerate the C and Python code from the symbolic model (source checkout, sympy).

    Parameters
    ----------
    check : bool
        Only list the stale generated files (exit code 1 if any).
    say : callable, optional

    Returns
    -------
    Outcome
        Exit code 1 when ``check`` found stale files.
    """
    try:
        from softseg.plant_fmu import codegen
    except ImportError as exc:
        raise SoftsegError(f"code generation needs sympy (pip install 'softseg[codegen]'): {exc}") from None
    say = say_to(say)
    if not check:
        return Outcome(codegen.main([]))
    stale = codegen.stale_files()
    for line in stale:
        say(line)
    if stale:
        print("softseg fmu generate (from a source checkout) regenerates them", file=sys.stderr)
        return Outcome(1, stale)
    say(f"{len(codegen.OUTPUTS)} generated files up to date (inputs sha256 {codegen.inputs_hash()}, "
        f"sympy {codegen.sp.__version__})")
    return Outcome(0, stale)


def free_response(*, fmu: str | None = None, theta0_deg: float = 10.0, duration_s: float = 5.0,
                  step_s: float = 0.01, say: Say | None = print) -> Outcome:
    """Build the FMU (cached) and release the segment from a bend.

    Parameters
    ----------
    fmu : str, optional
        Use this FMU instead of building one.
    theta0_deg, duration_s, step_s : float
        Initial bend [deg], duration [s], communication step [s].
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the free response (its ``summary()`` is said).
    """
    from softseg.plant_fmu.build import build_fmu
    from softseg.plant_fmu.free_response import check_free_response
    from softseg.plant_fmu.free_response import free_response as run

    say = say_to(say)
    check_free_response(theta0_deg, duration_s, step_s)   # before the FMU is built
    if not fmu:
        built = build_fmu(None, fmi_version=2)
        say(f"FMU: {built.path} ({'built' if built.rebuilt else 'cached'}, sha256 {built.sha256[:16]})")
        fmu = built.path
    r = run(fmu, theta0_deg=theta0_deg, stop_time_s=duration_s, step_s=step_s)
    say(r.summary())
    return Outcome(0, r)
