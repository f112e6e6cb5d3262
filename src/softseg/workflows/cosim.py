"""Co-simulation as a library call: :func:`cosim` does what ``softseg cosim`` does (one controller on one
scenario against the FMU, or with ``all=True`` every controller on both scenarios, the draft's Table 2; the true
plant of ``plant``; the workspace's params.toml and controller.toml picked up) and returns an
:class:`~softseg.workflows.workspace.Outcome` (exit code 1 when a run did not do its task).
"""

from __future__ import annotations

from softseg.errors import SoftsegError
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["cosim", "check_watch_options"]


def check_watch_options(watch: bool, port: int | None, speed: float) -> None:
    """``port`` and ``speed`` belong to ``watch``."""
    if not watch and (port is not None or speed != 1.0):
        raise SoftsegError("--port and --speed go with --watch")


def cosim(*, controller: str | None = None, scenario: str | None = None, gains: str | None = None,
          params: str | None = None, observer_input: str | None = None, out: str | None = None,
          fmu: str | None = None, no_workspace: bool = False, all: bool = False, plant: str | None = None,
          watch: bool = False, port: int | None = None, speed: float = 1.0, say: Say | None = print) -> Outcome:
    """Co-simulate a controller against the FMU on a scenario (or every controller on both: ``all``).

    Parameters
    ----------
    controller : {"smc", "smcndo", "smcwndos"}, optional
    scenario : str, optional
        free, object, or a scenario TOML file.
    gains, params : str, optional
        controller.toml and params.toml (default ./softseg-out/'s if present, else the documented ones).
    observer_input : {"commanded", "applied"}, optional
    out : str, optional
        Output folder (default ./softseg-out/cosim/...).
    fmu : str, optional
    no_workspace : bool
        Do not pick up ./softseg-out/params.toml and controller.toml.
    all : bool
        Every controller on both scenarios (the Table 2 analogue).
    plant : str, optional
        The true plant: a TOML whose [plant] table overrides the scenario's, key by key.
    watch, port, speed
        Then replay the run on the live page (127.0.0.1:``port``, ``speed`` times real time).
    say : callable, optional
        Where the lines go (default ``print``; None for none).

    Returns
    -------
    Outcome
        ``result`` the CosimResult (with ``all``: the rows); exit code 1 when an SMCWNDOS run (with ``all``) or
        the run did not do its task.
    """
    from softseg.design.simulation.cosim import run_cosim, run_table
    from softseg.design.simulation.metrics import metrics_table

    say = say_to(say)
    params, gains, used_from = ws.pick_up(params, gains, no_workspace=no_workspace)
    ws.say_used(say, "plant", "gains", "controllers", params=params, gains=gains, used_from=used_from)
    check_watch_options(watch, port, speed)
    if all:
        if watch:
            raise SoftsegError("--watch replays one run: drop --all")
        if controller or scenario or observer_input:
            raise SoftsegError("--all runs every controller on both scenarios: drop --controller/--scenario")
        scenarios = tuple(ws.true_plant_scenario(name, plant, say) for name in ("free", "object"))
        rows = run_table(out, gains=gains, fmu=fmu, progress=say, params=params, scenarios=scenarios)
        say("")
        say(metrics_table(rows))
        # the verdict is SMCWNDOS's, the controller this tool designs; the baselines (the draft's SMC and SMCNDO,
        # and SMCNDO with the applied input) are the comparison, their verdicts shown, not counted
        # (docs/design.md, "The task verdict")
        own = [r for r in rows if r["controller"] == "smcwndos" and r["metrics"]["status"] != "ok"]
        for r in rows:
            baseline = r["controller"] != "smcwndos"
            ws.print_verdict(say, f"{r['controller']} on {r['scenario']}"
                             + (" (baseline, not counted)" if baseline else ""), r["metrics"])
        if own:
            ws.stderr(f"softseg: {len(own)} of {sum(r['controller'] == 'smcwndos' for r in rows)} smcwndos runs "
                      "did not do their task")
            return Outcome(1, rows)
        return Outcome(0, rows)
    if not (controller and scenario):
        raise SoftsegError("cosim needs --controller and --scenario (or --all)")
    result, folder = run_cosim(controller, ws.true_plant_scenario(scenario, plant, say), gains, out,
                               fmu=fmu, observer_input=observer_input, params=params)
    m = result.metrics
    say(f"{controller} on {result.scenario.name}: wrote {folder / 'trace.csv'} and {folder / 'metrics.json'}")
    say(metrics_table([{"controller": controller, "scenario": result.scenario.name, "metrics": m}]))
    ws.print_verdict(say, f"{controller} on {result.scenario.name}", m)
    if watch:
        from softseg.live.watch import watch_replay
        from softseg.plant_fmu import Parameters

        # the plant's regulator clamp (the controller's allocation clamps to the same documented value)
        watch_replay(folder / "trace.csv", port=port, speed=speed, gains=gains, p_max_psi=Parameters().p_max_psi)
    return Outcome(0 if result.status == "ok" else 1, result, {"trace": folder / "trace.csv",
                                                              "metrics": folder / "metrics.json"})
