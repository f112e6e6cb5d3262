"""Robustness sweeps and the operating envelope as library calls: :func:`sweep` does what ``softseg sweep`` does
(a scenario at plants drawn from the box, on Dask; or ``summary``/``repair`` of a sweep file) and
:func:`envelope` what ``softseg envelope`` does (SMCWNDOS on every case of the envelope on the box's plants);
each returns an :class:`~softseg.workflows.workspace.Outcome` (exit code 1 when a run did not do its task).
"""

from __future__ import annotations

import re
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["sweep", "envelope", "sweep_verdict"]


def sweep(*, controller: str | None = None, scenario: str | None = None, gains: str | None = None,
          params: str | None = None, observer_input: str | None = None, box: str | None = None,
          plant: str | None = None, samples: int = 100, corners: bool = False, seed: int = 0,
          workers: int | None = None, scheduler: str | None = None, batch_size: int | None = None,
          out: str | None = None, out_file: str | None = None, fmu: str | None = None, no_workspace: bool = False,
          quiet: bool = False, dashboard: bool = False, summary: str | None = None, repair: str | None = None,
          say: Say | None = print) -> Outcome:
    """Run a scenario on plants drawn from the uncertainty box (Dask), or summarise or repair a sweep file.

    Parameters
    ----------
    controller : str, optional
        smc, smcndo or smcwndos.
    scenario : str, optional
        free, object, or a scenario TOML file.
    gains, params : str, optional
        controller.toml; params.toml (the box's centre and bounds); default ./softseg-out/'s if present.
    observer_input : {"commanded", "applied"}, optional
    box : str, optional
        ``identified`` (the default with params), ``draft`` (the default without) or a box TOML.
    plant : str, optional
        The true plant's [plant] table over the scenario's (each sample's k, d, alpha replace its own).
    samples, corners, seed
        Plants drawn uniformly from the box, also its 8 corners, the draw's seed.
    workers : int, optional
        LocalCluster workers (default one per core; 0 in this process); or ``scheduler`` an address.
    batch_size : int, optional
        Runs per Dask task.
    out, out_file : str, optional
        Folder for <controller>_<scenario>.jsonl (default ./softseg-out/sweep/), or the file; resumed.
    fmu : str, optional
    no_workspace : bool
    quiet : bool
        No progress line.
    dashboard : bool
        Serve Dask's dashboard on 127.0.0.1 and say its URL.
    summary : str, optional
        Only summarise this sweep file (percentiles, the worst case per metric).
    repair : str, optional
        Only keep this file's valid records (the rest moved to FILE.rejected).
    say : callable, optional
        Where the lines go (default ``print``; None for none).

    Returns
    -------
    Outcome
        ``result`` the SweepResult (or the summary, or the repair); exit code 1 when a sample did not do its
        task, 130 when interrupted.
    """
    from softseg.design.sweep import repair_sweep, run_sweep, summarize

    say = say_to(say)
    if repair:
        if controller or scenario or summary:
            raise SoftsegError("--repair mends a sweep file: drop --controller/--scenario/--summary")
        fixed = repair_sweep(repair)
        say(fixed.format())
        return Outcome(0, fixed)
    if summary:
        if controller or scenario:
            raise SoftsegError("--summary reads a finished sweep file: drop --controller/--scenario")
        s = summarize(summary)
        say(s.format())
        return Outcome(sweep_verdict(s), s)
    if not (controller and scenario):
        raise SoftsegError("sweep needs --controller and --scenario (or --summary FILE)")
    params, gains, used_from = ws.pick_up(params, gains, no_workspace=no_workspace)
    ws.say_used(say, "plant", "gains", "controllers", params=params, gains=gains, used_from=used_from)
    chosen = ws.choose_box(box, params)
    say(f"box: {chosen.describe()}")
    sc = ws.true_plant_scenario(scenario, plant, say)
    if plant and any(k in sc.plant.as_dict() for k in ("k", "d", "alpha")):
        say("note: each sample's k, d, alpha replace the plant's; its other [plant] keys stay")
    target = None
    if out or out_file:   # else the library's ./softseg-out/sweep/<controller>_<scenario>.jsonl
        name = re.sub(r"[^A-Za-z0-9._-]+", "-", sc.name).strip("-") or "scenario"
        target = ws.out_file(out, out_file, ".jsonl", f"{controller}_{name}.jsonl")
    show = ws.flushed(say)
    try:
        r = run_sweep(controller, sc, target, samples=samples, corners=corners, seed=seed, gains=gains, box=chosen,
                      observer_input=observer_input, workers=workers, scheduler=scheduler, fmu=fmu,
                      batch_size=batch_size, progress=not quiet,
                      dashboard=(lambda url: show(f"Dask dashboard: {url}")) if dashboard else None)
    except KeyboardInterrupt:
        ws.stderr("softseg: interrupted; the finished samples are in the file: run the same command to continue")
        return Outcome(130)
    say(r.format())
    say("")
    s = summarize(r.path)
    say(s.format())
    return Outcome(sweep_verdict(s), r, {"sweep": Path(r.path)})


def sweep_verdict(summary) -> int:
    """1 (with the count on stderr) when any sample of the sweep did not do its task, else 0."""
    bad = {s: summary.counts.get(s, 0) for s in ("failed", "diverged", "error") if summary.counts.get(s, 0)}
    if not bad:
        return 0
    judged = summary.n_samples - len(summary.infeasible)
    ws.stderr(f"softseg: {sum(bad.values())} of {judged} samples did not do their task ("
              + ", ".join(f"{v} {k}" for k, v in bad.items()) + ")")
    return 1


def envelope(*, gains: str | None = None, params: str | None = None, box: str | None = None,
             envelope: str | None = None, plant: str | None = None, workers: int | None = None,
             out: str | None = None, fmu: str | None = None, no_workspace: bool = False,
             say: Say | None = print) -> Outcome:
    """Run the operating envelope (every class of scenarios a lab runs) on the box's plants.

    Parameters
    ----------
    gains, params : str, optional
        controller.toml and params.toml (default ./softseg-out/'s if present, else the documented ones).
    box : str, optional
        ``identified`` (the default with params), ``draft`` (the default without) or a box TOML.
    envelope : str, optional
        envelope.toml (default the built-in envelope).
    plant : str, optional
        The unmodelled plant among the true plants (default the lab fabric).
    workers : int, optional
        LocalCluster workers (default one per core; 0 in this process).
    out : str, optional
        Folder for the runs and envelope.json (default ./softseg-out/envelope/).
    fmu : str, optional
    no_workspace : bool
    say : callable, optional
        Where the lines go (default ``print``; None for none).

    Returns
    -------
    Outcome
        ``result`` the envelope's result; exit code 1 when any run did not do its task.
    """
    from softseg.design.simulation.scenario import load_plant_file
    from softseg.design.sweep.envelope import load_envelope
    from softseg.design.sweep.envelope_run import default_envelope_dir, run_envelope

    say = say_to(say)
    params, gains, used_from = ws.pick_up(params, gains, no_workspace=no_workspace)
    ws.say_used(say, "plant", "gains", "controllers", params=params, gains=gains, used_from=used_from)
    ws.check_workers(workers)
    chosen = ws.choose_box(box, params)
    env = load_envelope(envelope)
    fabric = load_plant_file(plant) if plant else True
    folder = Path(out) if out else default_envelope_dir()
    if folder.exists() and not folder.is_dir():
        raise SoftsegError(f"--out {folder}: exists and is not a folder")
    say(f"box: {chosen.describe()}")
    say(f"envelope: {env.source}; {len(env.cases())} cases")
    result = run_envelope(gains, chosen, env, fabric=fabric, workers=workers, out_dir=folder, progress=say, fmu=fmu)
    path = result.write(folder / "envelope.json")
    say(result.table())
    say(f"wrote {path} and the runs under {folder}/")
    if not result.ok:
        ws.stderr(f"softseg: {result.summary()}")
        return Outcome(1, result, {"envelope": path})
    return Outcome(0, result, {"envelope": path})
