"""Identification as a library call: :func:`identify` does what ``softseg identify`` does (``plan`` writes the
excitation trials for the rig, ``data`` identifies k, d and alpha from the rig's trials, ``synthetic`` from trials
run on the FMU) and returns an :class:`~softseg.workflows.workspace.Outcome` (exit code 1 on a poor fit).
"""

from __future__ import annotations

from softseg.errors import SoftsegError
from softseg.files import check_output_file
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["identify", "parse_truth", "synthetic_truth"]


def parse_truth(text: str | dict | None) -> dict[str, float]:
    """``k=0.6,d=1.0,alpha=0.02`` (or a dict) -> dict, each in the plant's range (one-line error naming it)."""
    from softseg.plant_fmu.limits import RANGES

    if isinstance(text, dict):
        text = ",".join(f"{k}={v}" for k, v in text.items())
    truth = {}
    for item in filter(None, (text or "").split(",")):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in ("k", "d", "alpha"):
            raise SoftsegError(f"--truth: {item!r} is not k=..., d=... or alpha=...")
        try:
            truth[key] = float(value)
        except ValueError:
            raise SoftsegError(f"--truth: {key} = {value!r} is not a number") from None
        RANGES[key].check(truth[key], f"--truth {key}")   # the plant's range, named by the flag
    return truth


def synthetic_truth(plant_file: str | None, truth: str | dict | None) -> tuple[dict[str, float], str]:
    """The true plant of synthetic trials: the lab fabric (or ``plant_file``), ``truth``'s k, d, alpha on top."""
    from softseg.design.simulation.scenario import LAB_FABRIC_NAME, lab_fabric, load_plant_file

    plant = load_plant_file(plant_file) if plant_file else lab_fabric()
    extra = parse_truth(truth)
    source = plant_file or LAB_FABRIC_NAME
    if extra:
        source += " with --truth " + ", ".join(f"{k}={v:g}" for k, v in extra.items())
    return {**plant.as_dict(), **extra}, source


def identify(*, plan: str | None = None, data: str | None = None, synthetic: bool = False, allow_cut: bool = False,
             truth: str | dict | None = None, plant: str | None = None, noise_deg: float | None = None,
             kind: str = "draft", trials: int = 9, duration_s: float = 60.0, seed: int = 0,
             params: str | None = None, out: str | None = None, out_file: str | None = None, fmu: str | None = None,
             overwrite: bool = False, allow_poor_fit: bool = False, say: Say | None = print,
             write: bool = True) -> Outcome:
    """Grey-box identification of k, d, alpha (the draft's eq 21 sum of sines), or its excitation plan.

    Parameters
    ----------
    plan : str, optional
        Write the excitation files for the rig into this folder (and nothing else).
    data : str, optional
        Identify from the rig's telemetry CSV files in this folder.
    synthetic : bool
        Identify from synthetic trials run on the FMU (exactly one of ``plan``, ``data``, ``synthetic``).
    allow_cut : bool
        With ``data``: use trials flagged as cut short.
    truth : str or dict, optional
        The synthetic truth's k, d, alpha (``"k=0.6,d=1.0"`` or a dict), over the true plant.
    plant : str, optional
        With ``synthetic``: the true plant, a TOML whose [plant] table sets it (default the lab fabric).
    noise_deg : float, optional
        Synthetic motion-capture noise [deg] (default the scenarios' sensor).
    kind : {"draft", "coverage"}
    trials, duration_s, seed
        The plan: number of trials, trial length [s], phases and noise seed.
    params : str, optional
        The known plant (geometry, masses, psi) from a params.toml.
    out, out_file : str, optional
        Folder for params.toml (default ./softseg-out/), or the file itself.
    fmu : str, optional
    overwrite : bool
        With ``plan``: replace an existing folder.
    allow_poor_fit : bool
        Write params.toml even when an estimate ends on the search bound or a fit is poor.
    say : callable, optional
        Where the lines go (default ``print``; None for none).
    write : bool
        Write params.toml (False: only the result; the library's default when no path is given).

    Returns
    -------
    Outcome
        ``result`` the IdentificationResult (or the Plan); exit code 1 on a failed identification
        (``error`` the PoorFitError).
    """
    from softseg.design import identification
    from softseg.design.identification import excitation

    say = say_to(say)
    if sum([bool(plan), bool(data), bool(synthetic)]) != 1:
        raise SoftsegError("identify needs exactly one of --plan DIR, --data DIR or --synthetic")
    if plant and not synthetic:
        raise SoftsegError("--plant FILE sets the true plant of --synthetic trials: drop it with --plan/--data")
    known = identification.load_params(params)[0] if params else None
    ws.say_used(say, "plant", params=params)
    if plan:
        folder = excitation.write_plan(plan, kind=kind, n_trials=trials, duration_s=duration_s, seed=seed,
                                       params=known, overwrite=overwrite)
        loaded = excitation.load_plan(folder)
        say(f"wrote the {kind} excitation plan ({trials} trials of {duration_s:g} s) to {folder}")
        say(loaded.coverage().text)
        return Outcome(0, loaded, {"plan": folder})
    target = check_output_file(ws.out_file(out, out_file, ".toml", "params.toml"), "parameters") if write else None
    if data:
        records = identification.load_trials(data, allow_cut=allow_cut)
    else:
        true_plant, source = synthetic_truth(plant, truth)
        p = excitation.make_plan(kind, n_trials=trials, duration_s=duration_s, seed=seed, params=known)
        say(f"synthetic trials on {source}")
        from softseg.design.simulation.scenario import OPTITRACK

        noise = OPTITRACK.noise_deg if noise_deg is None else noise_deg  # one sensor model
        records = identification.synthetic_trials(p, true_plant, noise_deg=noise, seed=seed, fmu=fmu,
                                                  truth_source=source)
    try:
        result = identification.identify(records, known, allow_poor_fit=allow_poor_fit)
    except identification.PoorFitError as exc:   # a failed identification, not bad input: exit 1
        ws.stderr(f"softseg: identification failed: {exc}")
        return Outcome(1, None, error=exc)
    if target is not None:
        identification.write_params(target, result)
    say(result.summary())
    for note in result.notes:
        if note.startswith("accepted: "):
            say(f"warning: {note}")
    if target is not None:
        say(f"wrote {target}")
    return Outcome(0, result, {"params": target} if target else {})
