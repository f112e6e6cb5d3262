"""Gain design as a library call: :func:`design` does what ``softseg design`` does (the box chosen, the gains on
loop margins at every corner, verified by co-simulation over the box and the operating envelope, controller.toml
written only when verified unless ``allow_partial``) and returns an :class:`~softseg.workflows.workspace.Outcome`
(exit code 1 when the spec cannot be met or a verification run did not do its task).
"""

from __future__ import annotations

import json

from softseg.files import check_output_file, write_atomic
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["design"]


def design(*, params: str | None = None, box: str | None = None, spec=None, workers: int | None = None,
           out: str | None = None, out_file: str | None = None, margins_json: str | None = None,
           fmu: str | None = None, no_workspace: bool = False, envelope: str | None = None, no_verify: bool = False,
           allow_partial: bool = False, say: Say | None = print, progress: Say | None = None,
           write: bool = True) -> Outcome:
    """Choose SMCNDO/SMCWNDOS gains with margins at every corner of the box and verify them.

    Parameters
    ----------
    params : str, optional
        params.toml from identify (default ./softseg-out/params.toml if present, else the documented plant).
    box : str, optional
        ``identified`` (the default with params), ``draft`` (the default without) or a box TOML.
    spec : str or Spec, optional
        Margins and acceptance criteria (default docs/design.md's).
    workers : int, optional
        Dask workers for the verification (default one per core; 0 in this process).
    out, out_file : str, optional
        Folder for controller.toml (default ./softseg-out/), or the file itself.
    margins_json : str, optional
        Also write the margins and the verification as JSON.
    fmu : str, optional
    no_workspace : bool
        Do not pick up ./softseg-out/params.toml.
    envelope : str, optional
        envelope.toml (default the built-in one).
    no_verify : bool
        Skip the co-simulated verification.
    allow_partial : bool
        Write controller.toml even when the verification fails (exit code still 1).
    say : callable, optional
        Where the lines go (default ``print``; None for none).
    progress : callable, optional
        The design's progress lines (default ``say``).
    write : bool
        Write controller.toml (False: only the result).

    Returns
    -------
    Outcome
        ``result`` the DesignResult; exit code 1 and nothing written when the design or its verification
        failed (``error`` the DesignInfeasibleError when no gains meet the spec).
    """
    from softseg.design.sweep.envelope import load_envelope
    from softseg.design.tuning.gains import DesignInfeasibleError, Spec, design_gains, load_spec, write_controller

    say = say_to(say)
    params, _, used_from = ws.pick_up(params, None, no_workspace=no_workspace, kinds=("params",))
    ws.say_used(say, "plant", "box", "controllers", params=params, used_from=used_from)
    spec = spec if isinstance(spec, Spec) else load_spec(spec)
    chosen = ws.choose_box(box, params)
    ws.check_workers(workers)
    target = check_output_file(ws.out_file(out, out_file, ".toml", "controller.toml"),   # before the design
                               "controller file") if write else None
    if margins_json:
        check_output_file(margins_json, "margins JSON")
    say(f"box: {chosen.describe()}")
    env = load_envelope(envelope)
    try:
        result = design_gains(spec, box=chosen, fmu=fmu, verify=not no_verify,
                              progress=say if progress is None else progress, workers=workers, envelope=env)
    except DesignInfeasibleError as exc:  # a failed check, not bad input: exit 1, nothing written
        ws.stderr(f"softseg: design failed: {exc}")
        return Outcome(1, None, error=exc)
    _say_result(say, result, spec, chosen)
    bad = result.failures
    if bad and not allow_partial:
        first = bad[0]
        ws.stderr(f"softseg: verification failed: criterion '{first['criterion']}' at corner {first['plant']} "
                  f"({first['controller']} on {first['scenario']}: {first.get('error')}); wrote nothing "
                  "(--allow-partial writes the gains with a [verification] table)")
        return Outcome(1, result)
    paths = {}
    if target is not None:
        write_controller(target, result, params)
        paths["controller"] = target
        say(f"wrote {target} in {result.elapsed_s:.1f} s" + (" (FAILED verification: see its [verification] table)"
                                                            if bad else ""))
    if margins_json:
        write_atomic(margins_json, json.dumps(result.as_dict(), indent=2, default=str) + "\n", "margins JSON")
        paths["margins_json"] = margins_json
        say(f"wrote {margins_json}")
    if bad:  # allow_partial keeps the file, not the verdict
        ws.stderr(f"softseg: verification failed at {len(bad)} criteria; the gains were written as asked "
                  "(--allow-partial)")
        return Outcome(1, result, paths)
    return Outcome(0, result, paths)


def _say_result(say: Say, result, spec, box) -> None:
    """The design's table, the chosen gains, the checks and the verification, as ``softseg design`` prints."""
    say(result.table())
    g = result.gains
    say(f"chosen: lambda = {g.smcwndos.lambda_s:g} 1/s, k_sf = {g.smcwndos.k_sf:g} 1/s, eta = {g.smcwndos.eta:g} "
        f"rad/s2, mu = {g.smcwndos.mu:g} rad/s, k_w = {g.smcwndos.k_w:g} 1/s")
    say(f"thresholds: {result.thresholds_line()}")
    for note in result.grid_edges:
        say(f"note: {note} (the answer may lie beyond it)")
    e = result.eta_check
    say(f"eta = {e['eta']:.4g} rad/s2 against the corrected eq 14 bound along the reference "
        f"(max {e['eq14_bound_max']:.4g}): {'covers it' if e['covers_bound'] else 'the observer carries the rest'}")
    say("command noise at the nominal plant: " + ", ".join(f"{x:.3g}" for x in result.command_noise_psi)
        + f" psi RMS per chamber (limit {spec.command_noise_psi:g})")
    v, bad = result.verify, result.failures
    if v is not None and v.envelope is not None:
        say(v.envelope.table())
    if v is not None:
        for name, why in v.excluded.items():
            say(f"excluded {name}: {why}")
        say(f"verification over the {box.kind} box: {v.summary()}; {len(v.excluded)} plants excluded as "
            "infeasible" + "".join(f"\n  FAILED: {r['controller']} at {r['plant']} on {r['scenario']}: "
                                    f"{r['error']}" for r in bad)
            + "".join(f"\n  baseline diverged (the draft's comparison controller; not a criterion): "
                      f"{r['controller']} at {r['plant']} on {r['scenario']}: {r['error']}"
                      for r in v.baseline_divergences))
        if not bad:
            say(f"verified: every criterion at {v.n_plants} plants (nominal, feasible corners, "
                f"{spec.n_samples} samples{', lab fabric' if v.lab_fabric else ''})")
    if bad:
        for line in result.binding():
            say(line)
