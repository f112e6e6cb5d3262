"""The rig's programs and tooling as library calls: the two Pis' programs (:func:`rig_low`, :func:`rig_high`),
the safe output (:func:`rig_safe`), the link key (:func:`rig_keygen`), identification trials on the rig
(:func:`rig_excite`), the virtual rig (:func:`rig_virtual`), the live view (:func:`rig_watch`), the deployed state
(:func:`rig_status`) and :func:`deploy`; each does what its ``softseg rig ...`` command does and returns an
:class:`~softseg.workflows.workspace.Outcome`.
"""

from __future__ import annotations

import json as jsonlib
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.files import default_out
from softseg.workflows import workspace as ws
from softseg.workflows.cosim import check_watch_options
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["rig_low", "rig_high", "rig_safe", "rig_status", "rig_keygen", "rig_excite", "rig_virtual", "rig_watch",
           "deploy", "rig_errors", "excite_verdict", "contact_note"]

_RIG = "--rig FILE (rig.toml)"


class rig_errors:
    """The operating system's set-up failures (sockets, devices, a missing smbus2) as one-line SoftsegErrors."""

    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        # softseg's own errors (link, telemetry, bus, NatNet) are SoftsegErrors already: main() prints them
        if exc is None:
            return False
        if isinstance(exc, TimeoutError):
            raise SoftsegError(str(exc)) from None
        if isinstance(exc, ImportError) and "smbus2" in str(exc):
            raise SoftsegError("the low level needs smbus2 (pip install smbus2) on the Pi") from None
        if isinstance(exc, OSError) and not isinstance(exc, ConnectionError):
            raise SoftsegError(f"rig set-up failed: {exc}") from None
        return False


def rig_low(*, rig: str | None = None, telemetry: str | None = None, no_realtime: bool = False,
            status: str | None = None, say: Say | None = print) -> Outcome:
    """The low-level Pi's program: link commands -> DACs, pressures read (fixed rate).

    Parameters
    ----------
    rig : str
        rig.toml.
    telemetry : str, optional
        Telemetry CSV (default rig.toml's [telemetry] low; '' for none).
    no_realtime : bool
        Do not ask for SCHED_FIFO / mlockall / affinity.
    status : str, optional
        Status file (JSON, rewritten every second).
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the run's statistics; exit code 1 after an I2C fault.
    """
    from softseg.realtime.lowlevel import run_low
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(ws.need(rig, _RIG, "rig low"))
    with rig_errors():
        stats = run_low(cfg, telemetry_path=telemetry, realtime=not no_realtime, status_path=status)
    say_to(say)(jsonlib.dumps(stats, indent=2, default=str))
    return Outcome(1 if stats["i2c_fault"] else 0, stats)


def rig_high(*, rig: str | None = None, gains: str | None = None, scenario: str | None = None,
             duration_s: float | None = None, telemetry: str | None = None, time_origin: float | None = None,
             no_realtime: bool = False, status: str | None = None, say: Say | None = print) -> Outcome:
    """The high-level Pi's program: NatNet -> controller -> commands.

    Parameters
    ----------
    rig : str
        rig.toml.
    gains : str, optional
        controller.toml (default rig.toml's [controller] file).
    scenario : str, optional
        Take the reference and duration from a scenario (free, object or TOML).
    duration_s : float, optional
        Run length [s] of controller time.
    telemetry : str, optional
        Telemetry CSV (default rig.toml's [telemetry] high; '' for none).
    time_origin : float, optional
        Controller time = frame timestamp - this (default the first frame's).
    no_realtime : bool
    status : str, optional
        Status file (JSON, rewritten every second).
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the run's statistics; exit code 3 when the run ended in the safe state.
    """
    from softseg.realtime.highlevel import reference_from_toml, run_high, run_outcome
    from softseg.realtime.rigconfig import load_rig_config

    say = say_to(say)
    cfg = load_rig_config(ws.need(rig, _RIG, "rig high"))
    say(f"rig: {rig} (sha256 {ws.sha(rig)})")
    if gains and Path(gains).is_file():
        say(f"gains: {gains} (sha256 {ws.sha(gains)})")
    elif not gains:
        say("gains: rig.toml's [controller] file")
    ref, dur = (None, None)
    if scenario:
        ref, dur = reference_from_toml(scenario)
    if duration_s is not None:
        dur = duration_s
    with rig_errors():
        stats = run_high(cfg, gains, reference=ref, duration_s=dur, telemetry_path=telemetry,
                         time_origin=time_origin, realtime=not no_realtime, status_path=status)
    say(jsonlib.dumps(stats, indent=2, default=str))
    code, why = run_outcome(stats)   # 3: ended in the safe state (the unit's SuccessExitStatus: no restart)
    if code:
        ws.stderr(f"softseg: {why} (exit status {code})")
    return Outcome(code, stats)


def rig_safe(*, rig: str | None = None, say: Say | None = print) -> Outcome:
    """Write the safe output to the three DACs once (the low unit's stop action).

    Parameters
    ----------
    rig : str
        rig.toml (when broken, the power-down is still tried).
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the DAC code written.
    """
    from softseg.realtime.i2c import I2CFault
    from softseg.realtime.lowlevel import power_down_from_raw, write_safe_output
    from softseg.realtime.rigconfig import load_rig_config

    ws.need(rig, _RIG, "rig safe")
    try:
        cfg = load_rig_config(rig)
    except SoftsegError as e:   # the unit's stop action: reach a safe output whenever one can be reached
        raise SoftsegError(f"{e}; {power_down_from_raw(rig)}") from None
    with rig_errors():
        try:
            code = write_safe_output(cfg)
        except I2CFault as e:
            raise SoftsegError(f"could not write the safe output: {e}") from None
    say_to(say)(f"DACs at the safe output ({'power-down' if cfg.safety.power_down_on_exit else f'code {code}'}, "
                f"{cfg.safety.p_safe_psi:g} psi)")
    return Outcome(0, code)


def rig_status(*, rig: str | None = None, json: bool = False, say: Say | None = print) -> Outcome:
    """Per host: the deployed release and controller hash, unit state, timing (ssh, read only).

    Parameters
    ----------
    rig : str
        rig.toml ([deploy] says how to reach the Pis).
    json : bool
        Say JSON instead of the table.
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the status; exit code 1 when a host cannot be read.
    """
    from softseg.deploy.rigstatus import rig_status as read

    st = read(ws.need(rig, _RIG, "rig status"))
    say_to(say)(jsonlib.dumps(st.as_dict(), indent=2, default=str) if json else st.format())
    return Outcome(0 if not st.errors else 1, st)


def deploy(*, gains: str | None = None, rig: str | None = None, params: str | None = None, dry_run: bool = False,
           offline: bool = False, work_dir: str | None = None, say: Say | None = print) -> Outcome:
    """Bundle, copy, install, restart and verify the controller on the rig's Pis (rolled back on failure).

    Parameters
    ----------
    gains : str
        controller.toml (from design).
    rig : str
        rig.toml ([deploy] says how to reach the Pis).
    params : str, optional
        params.toml the controller was designed for.
    dry_run : bool
        Check, build the bundle and units, probe the hosts read only and say the plan; change nothing.
    offline : bool
        With ``dry_run``: contact no host.
    work_dir : str, optional
        Bundles and logs (default ./softseg-out/deploy).
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the deployment; exit code 1 when a step failed on a host, 2 when an input is bad.
    """
    from softseg.deploy.remote import DeployError
    from softseg.deploy.steps import deploy as run

    say = say_to(say)
    ws.need(rig, _RIG, "deploy")
    ws.need(gains, "--gains FILE (controller.toml from softseg design)", "deploy")
    for what, path in (("rig", rig), ("gains", gains), ("plant", params)):
        if path and Path(path).is_file():
            say(f"{what}: {path} (sha256 {ws.sha(path)})")
    try:
        res = run(rig, gains, params_path=params, dry_run=dry_run, offline=offline, work_dir=work_dir,
                  say=ws.flushed(say))
    except DeployError as e:
        ws.stderr(f"softseg: error: {e}")
        return Outcome(2 if e.step == "check" else 1, None, error=e)
    say(res.format())
    return Outcome(0, res)


def rig_keygen(*, file: str, say: Say | None = print) -> Outcome:
    """Create the link key file (0600, never overwritten).

    Parameters
    ----------
    file : str
        The key file to create.
    say : callable, optional

    Returns
    -------
    Outcome
        ``paths["key"]`` the file.
    """
    from softseg.realtime.link import create_key_file

    path = create_key_file(file)
    say_to(say)(f"wrote {path} (mode 0600); copy it to the other Pi with scp -p")
    return Outcome(0, path, {"key": Path(path)})


def rig_excite(*, plan: str, rig: str | None = None, trials: str | None = None, out: str | None = None,
               no_realtime: bool = False, say: Say | None = print) -> Outcome:
    """On the high-level Pi: play an identification plan open loop and record the trials.

    Parameters
    ----------
    plan : str
        Plan folder (identify ``plan=DIR``).
    rig : str
        rig.toml ([excite] bend_limit_deg, rest_s).
    trials : str, optional
        The trials to play, e.g. "1,3,5" (default all).
    out : str, optional
        Folder for the trial files (default ./softseg-out/excite).
    no_realtime : bool
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the trial records; exit code 1 when a trial was cut short.
    """
    from softseg.realtime.excite import run_excite
    from softseg.realtime.rigconfig import load_rig_config

    say = say_to(say)
    cfg = load_rig_config(ws.need(rig, _RIG, "rig excite"))
    folder = Path(out) if out else default_out("excite")
    with rig_errors():
        res = run_excite(cfg, plan, folder, trials=trials, realtime=not no_realtime)
    say(jsonlib.dumps(res, indent=2, default=str))
    return Outcome(excite_verdict(say, res["trials"], folder), res, {"out": folder})


def excite_verdict(say: Say, records, out) -> int:
    """0 when every trial ran to its end, 1 when one was cut short (flagged, kept, refused by identify)."""
    cut = [r for r in records if r["status"] != "complete"]
    for r in records:
        say(f"trial {r['index']:02d} ({r['file']}): {r['status']}" + (f" -- {r['reason']}" if r["reason"] else ""))
    if cut:
        say(f"{len(cut)} of {len(records)} trials cut short: kept in {out} and flagged in excite.toml; "
            "softseg identify --data refuses them (--allow-cut to use them anyway)")
        return 1
    say(f"wrote {len(records)} trials to {out}: softseg identify --data {out}")
    return 0


def rig_virtual(*, scenario: str | None = None, excite: str | None = None, plant: str | None = None,
                trials: str | None = None, duration_s: float | None = None, out: str | None = None,
                controller: str = "smcwndos", gains: str | None = None, params: str | None = None,
                fmu: str | None = None, no_workspace: bool = False, lockstep: bool = False, watch: bool = False,
                port: int | None = None, speed: float = 1.0, say: Say | None = print) -> Outcome:
    """The FMU as a virtual rig, running the unchanged high and low levels (or playing a plan: ``excite``).

    Parameters
    ----------
    scenario : str, optional
        free, object or a scenario TOML (with ``excite``: its [plant] is the truth).
    excite : str, optional
        Play this identification plan open loop (always lockstep) and write the trial files into ``out``.
    plant : str, optional
        The true plant: a TOML whose [plant] table overrides the scenario's, key by key.
    trials : str, optional
        With ``excite``: the trials to play, e.g. "1,3,5".
    duration_s : float, optional
        Run length [s] (default the scenario's).
    out : str, optional
        Output folder (default ./softseg-out/rig/<scenario>).
    controller : str
        The controller the high level runs (default smcwndos).
    gains, params : str, optional
        controller.toml and params.toml (default ./softseg-out/'s if present, else the documented ones).
    fmu : str, optional
    no_workspace : bool
    lockstep : bool
        Both programs and the FMU on one simulated clock in this process.
    watch, port, speed
        Stream the run to the live page.
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the run's dict (trace, metrics_json, metrics); exit code 1 when the run did not do its task
        (with ``excite``: a trial was cut short).
    """
    say = say_to(say)
    if excite:
        from softseg.design.virtual.lockstep import run_lockstep_excite

        # the hidden truth: the scenario's [plant] and/or the --plant file's (its keys win), as everywhere else
        truth = ws.true_plant_scenario(scenario or "free", plant, say).plant.as_dict()
        if not out:
            raise SoftsegError("rig virtual --excite needs --out DIR (where the trial files go)")
        res = run_lockstep_excite(excite, out, plant=truth, trials=trials, fmu=fmu, progress=say)
        return Outcome(excite_verdict(say, res["trials"], res["out"]), res)
    if not scenario:
        raise SoftsegError("rig virtual needs --scenario (or --excite PLAN_DIR)")
    if lockstep:
        from softseg.design.virtual.lockstep import run_lockstep_rig as run
    else:
        from softseg.design.virtual.virtual_rig import run_virtual_rig as run

    params, gains, used_from = ws.pick_up(params, gains, no_workspace=no_workspace)
    ws.say_used(say, "plant", "gains", "controllers", params=params, gains=gains, used_from=used_from)
    check_watch_options(watch, port, speed)
    sc = ws.true_plant_scenario(scenario, plant, say)
    if watch:
        from softseg.live.watch import watch_virtual

        return Outcome(watch_virtual(sc, port=port, lockstep=lockstep, speed=speed,
                                     run_kwargs={"duration_s": duration_s, "out_dir": out, "controller": controller,
                                                 "gains": gains, "fmu": fmu, "progress": say, "params": params}))
    res = run(sc, duration_s=duration_s, out_dir=out, controller=controller, gains=gains, fmu=fmu, progress=say,
              params=params)
    m = res["metrics"]
    kind = "lockstep virtual rig" if lockstep else "virtual rig"
    say(f"{kind} on {res['scenario']}: wrote {res['trace']} and {res['metrics_json']}; "
        f"rmse {m.get('rmse_deg', float('nan')):.3f} deg")
    contact_note(scenario, m, duration_s, say)
    return Outcome(0 if ws.print_verdict(say, f"{controller} on {res['scenario']}", m) else 1, res)


def contact_note(scenario, metrics: dict, duration_s: float | None, say: Say = print) -> None:
    """Say why the contact metrics are "-" when a plate was there but the run never touched it."""
    from softseg.design.simulation.scenario import load_scenario

    sc = load_scenario(scenario)
    if sc.obstacle is None or metrics.get("contact_onset_s") is not None:
        return
    end = duration_s if duration_s is not None else sc.duration_s
    say(f"note: the plate at {sc.obstacle.angle_deg:g} deg was never touched in this {end:g} s run "
        f"(the {sc.duration_s:g} s scenario's contact metrics need the whole run): NP, the detection delay "
        "and the recovery are '-'")


def rig_watch(*, rig: str, port: int | None = None, say: Say | None = print) -> Outcome:
    """The live view of the rig in the browser (the high level's [watch] stream); only listens.

    Parameters
    ----------
    rig : str
        rig.toml ([watch] host, port, rate_hz, window_s).
    port : int, optional
        The page's TCP port on 127.0.0.1 (default 5006).
    say : callable, optional

    Returns
    -------
    Outcome
        The page's exit status.
    """
    from softseg.live.watch import watch_rig
    from softseg.realtime.rigconfig import load_rig_config

    return Outcome(watch_rig(load_rig_config(rig), port=port if port is not None else 5006))
