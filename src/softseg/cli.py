"""The ``softseg`` command: a thin shell over the library functions.

Why one module of this size: it is the shell, the parser and one short function per command (arguments in, one
library call, its lines out); the command table reads best in one place, and nothing else imports it.  Each
subcommand calls one library function notebooks can call too (:mod:`softseg.api`).  The grammar, the exit status
and the old spellings: README, "The command line"; the shells among the layers: docs/architecture.md, "Layers".
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from softseg import SoftsegError, __version__
from softseg import ranges as R
from softseg.files import check_output_file, file_sha256, write_atomic
from softseg.ranges import Range

__all__ = ["main", "build_parser", "WORKSPACE", "FLAG_RANGES"]

#: The CLI's default output folder, and its workspace: design, cosim, sweep and rig virtual pick up
#: ``params.toml`` and ``controller.toml`` from it when present (``--no-workspace`` turns that off).
WORKSPACE = "softseg-out"

_warned: set[str] = set()


def _deprecation(old: str, new: str) -> None:
    """One stderr line per old spelling and process."""
    if old not in _warned:
        _warned.add(old)
        print(f"softseg: warning: {old} is deprecated and goes in the next release: use {new}", file=sys.stderr)


class _Deprecated(argparse.Action):
    """An old spelling kept for one release: stores into the new option's ``dest`` and says so on stderr."""

    def __init__(self, option_strings, dest, new: str, fixed=None, **kw):
        self.new, self.fixed = new, fixed
        if fixed is not None:
            kw["nargs"] = 0
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        _deprecation(option_string, self.new)
        setattr(namespace, self.dest, self.fixed if self.fixed is not None else values)


def _old(p, old: str, new: str, dest: str, **kw) -> None:
    """Keep ``old`` working as ``new`` (same ``dest``; add it after the new option so its default wins)."""
    p.add_argument(old, action=_Deprecated, new=new, dest=dest, **kw)


def _out_file(args, suffix: str, name: str) -> Path:
    """The file a command writes: ``--out-file``, else ``--out DIR``/``name``, else ./softseg-out/``name``.

    A ``--out`` ending in ``suffix`` is the old spelling (``--out`` was a file for this command): it still
    names the file, with a deprecation line.
    """
    if getattr(args, "out_file", None):
        if args.out:
            raise SoftsegError("give --out DIR or --out-file FILE, not both")
        return Path(args.out_file)
    if args.out:
        if Path(args.out).suffix.lower() == suffix:
            _deprecation(f"--out {Path(args.out).name}", f"--out-file {Path(args.out).name} (--out is a folder)")
            return Path(args.out)
        return Path(args.out) / name
    return Path.cwd() / WORKSPACE / name


def _need(value, flag: str, command: str):
    if value in (None, ""):
        raise SoftsegError(f"{command} needs {flag}")
    return value


def _sha(path) -> str:
    """The first 12 hex digits of a file's SHA-256 (what the "used" lines print)."""
    return file_sha256(path)[:12]


def _workspace(args) -> None:
    """Pick up ./softseg-out/params.toml and controller.toml for --params/--gains when not given.

    Records where each came from in ``args.used_from`` for :func:`_say_used`.
    """
    args.used_from = {}
    if getattr(args, "no_workspace", False):
        return
    ws = Path.cwd() / WORKSPACE
    for attr, name in (("params", "params.toml"), ("gains", "controller.toml")):
        if hasattr(args, attr) and getattr(args, attr) is None and (ws / name).is_file():
            setattr(args, attr, str(Path(WORKSPACE) / name))
            args.used_from[attr] = "workspace"


_DEFAULTS = {"plant": "the documented plant (docs/model.md)",
             "box": "the draft's bounds around the plant (docs/model.md)",
             "gains": "the documented hand-tuned gains (docs/controllers.md)"}


def _say_used(args, *what: str) -> None:
    """The first lines of a command: the plant, box and gains files it uses, with short SHA-256s."""
    src = {"plant": getattr(args, "params", None), "box": getattr(args, "params", None),
           "gains": getattr(args, "gains", None)}
    for key in what:
        path = src[key]
        if not path:
            print(f"{key}: {_DEFAULTS[key]}")
            continue
        if not Path(path).is_file():
            return  # the command's own check names the missing file (exit 2)
        how = " (from the workspace ./softseg-out/; --no-workspace ignores it)" if (
            getattr(args, "used_from", {}).get("params" if key != "gains" else "gains") == "workspace") else ""
        print(f"{key}: {path} (sha256 {_sha(path)}){how}")


def _fmu_build(args) -> int:
    from softseg.plant_fmu.build import build_fmu, default_fmu_path

    out = _out_file(args, ".fmu", default_fmu_path(args.fmi_version).name)
    r = build_fmu(out, fmi_version=args.fmi_version, force=args.overwrite)
    state = "built" if r.rebuilt else "up to date (sources unchanged)"
    print(f"{r.path}: FMI {r.fmi_version}.0 ME+CS FMU {state}; sha256 {r.sha256}")
    return 0


def _fmu_check(args) -> int:
    from softseg.plant_fmu.build import default_fmu_path
    from softseg.plant_fmu.check import check_fmu

    path = args.file or default_fmu_path(2)
    if args.file is None:
        print(f"checking {path} (the default FMU; softseg fmu build writes it)")
    report = check_fmu(path, run_seconds=args.duration_s)
    print(report.format())
    return 0 if report.ok else 1


def _fmu_generate(args) -> int:
    try:
        from softseg.plant_fmu import codegen
    except ImportError as exc:
        raise SoftsegError(f"code generation needs sympy (pip install 'softseg[codegen]'): {exc}") from None
    if not args.check:
        return codegen.main([])
    stale = codegen.stale_files()
    for line in stale:
        print(line)
    if stale:
        print("softseg fmu generate (from a source checkout) regenerates them", file=sys.stderr)
        return 1
    print(f"{len(codegen.OUTPUTS)} generated files up to date (inputs sha256 {codegen.inputs_hash()}, "
          f"sympy {codegen.sp.__version__})")
    return 0


def _free_response(args) -> int:
    from softseg.plant_fmu.build import build_fmu
    from softseg.plant_fmu.free_response import check_free_response, free_response

    check_free_response(args.theta0_deg, args.duration_s, args.step_s)   # before the FMU is built
    if args.fmu:
        fmu = args.fmu
    else:
        built = build_fmu(None, fmi_version=2)
        print(f"FMU: {built.path} ({'built' if built.rebuilt else 'cached'}, sha256 {built.sha256[:16]})")
        fmu = built.path
    r = free_response(fmu, theta0_deg=args.theta0_deg, stop_time_s=args.duration_s, step_s=args.step_s)
    print(r.summary())
    return 0


def _cosim(args) -> int:
    from softseg.design.simulation.cosim import run_cosim, run_table
    from softseg.design.simulation.metrics import metrics_table

    _workspace(args)
    _say_used(args, "plant", "gains")
    _watch_options(args)
    if args.all:
        if args.watch:
            raise SoftsegError("--watch replays one run: drop --all")
        if args.controller or args.scenario or args.observer_input:
            raise SoftsegError("--all runs every controller on both scenarios: drop --controller/--scenario")
        scenarios = tuple(_true_plant_scenario(name, args.plant) for name in ("free", "object"))
        rows = run_table(args.out, gains=args.gains, fmu=args.fmu, progress=print, params=args.params,
                         scenarios=scenarios)
        print()
        print(metrics_table(rows))
        # the verdict is SMCWNDOS's, the controller this tool designs; the baselines (the draft's SMC and SMCNDO,
        # and SMCNDO with the applied input) are the comparison, their verdicts shown, not counted
        # (docs/design.md, "The task verdict")
        own = [r for r in rows if r["controller"] == "smcwndos" and r["metrics"]["status"] != "ok"]
        for r in rows:
            baseline = r["controller"] != "smcwndos"
            _print_verdict(f"{r['controller']} on {r['scenario']}" + (" (baseline, not counted)" if baseline else ""),
                           r["metrics"])
        if own:
            print(f"softseg: {len(own)} of {sum(r['controller'] == 'smcwndos' for r in rows)} smcwndos runs did "
                  "not do their task", file=sys.stderr)
            return 1
        return 0
    if not (args.controller and args.scenario):
        raise SoftsegError("cosim needs --controller and --scenario (or --all)")
    result, folder = run_cosim(args.controller, _true_plant_scenario(args.scenario, args.plant), args.gains, args.out,
                               fmu=args.fmu, observer_input=args.observer_input, params=args.params)
    m = result.metrics
    print(f"{args.controller} on {result.scenario.name}: wrote {folder / 'trace.csv'} and {folder / 'metrics.json'}")
    print(metrics_table([{"controller": args.controller, "scenario": result.scenario.name, "metrics": m}]))
    _print_verdict(f"{args.controller} on {result.scenario.name}", m)
    if args.watch:
        from softseg.live.watch import watch_replay
        from softseg.plant_fmu import Parameters

        # the plant's regulator clamp (the controller's allocation clamps to the same documented value)
        watch_replay(folder / "trace.csv", port=args.port, speed=args.speed, gains=args.gains,
                     p_max_psi=Parameters().p_max_psi)
    return 0 if result.status == "ok" else 1


def _print_verdict(what: str, metrics: dict) -> bool:
    """Print why a run is not ok (DIVERGED with the reason, or FAILED with each task rule it broke); True if ok."""
    status = metrics.get("status", "ok")
    if status == "diverged":
        print(f"DIVERGED: {what}: {metrics.get('diverged_reason')}")
    elif status == "failed":
        print(f"FAILED: {what}: the task was not done")
        for line in metrics.get("failures") or []:
            print(f"  - {line}")
    return status == "ok"


def _watch_options(args) -> None:
    """--port and --speed belong to --watch (their ranges: :data:`FLAG_RANGES`, checked before anything runs)."""
    if not args.watch and (args.port is not None or args.speed != 1.0):
        raise SoftsegError("--port and --speed go with --watch")


def _add_watch_options(p, what: str) -> None:
    p.add_argument("--watch", action="store_true", help=f"{what} on the live page (Bokeh) on 127.0.0.1")
    p.add_argument("--port", type=int, help="with --watch: the page's TCP port (default 5006)")
    p.add_argument("--speed", type=float, default=1.0, help="with --watch: times real time (default 1)")


def _parse_truth(text: str | None) -> dict[str, float]:
    """``k=0.6,d=1.0,alpha=0.02`` -> dict (one-line error naming the bad item)."""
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
        from softseg.plant_fmu.limits import RANGES

        RANGES[key].check(truth[key], f"--truth {key}")   # the plant's range, named by the flag
    return truth


def _synthetic_truth(plant_file: str | None, truth_text: str | None) -> tuple[dict[str, float], str]:
    """The true plant of synthetic trials: the lab fabric (or ``--plant FILE``), ``--truth`` k, d, alpha on top."""
    from softseg.design.simulation.scenario import LAB_FABRIC_NAME, lab_fabric, load_plant_file

    plant = load_plant_file(plant_file) if plant_file else lab_fabric()
    extra = _parse_truth(truth_text)
    source = plant_file or LAB_FABRIC_NAME
    if extra:
        source += " with --truth " + ", ".join(f"{k}={v:g}" for k, v in extra.items())
    return {**plant.as_dict(), **extra}, source


def _identify(args) -> int:
    from softseg.design import identification
    from softseg.design.identification import excitation

    modes = [bool(args.plan), bool(args.data), bool(args.synthetic)]
    if sum(modes) != 1:
        raise SoftsegError("identify needs exactly one of --plan DIR, --data DIR or --synthetic")
    if args.plant and not args.synthetic:
        raise SoftsegError("--plant FILE sets the true plant of --synthetic trials: drop it with --plan/--data")
    params = identification.load_params(args.params)[0] if args.params else None
    _say_used(args, "plant")
    if args.plan:
        out = excitation.write_plan(args.plan, kind=args.kind, n_trials=args.trials, duration_s=args.duration_s,
                                    seed=args.seed, params=params, overwrite=args.overwrite)
        plan = excitation.load_plan(out)
        print(f"wrote the {args.kind} excitation plan ({args.trials} trials of {args.duration_s:g} s) to {out}")
        print(plan.coverage().text)
        return 0
    out = check_output_file(_out_file(args, ".toml", "params.toml"), "parameters")   # before the fit
    if args.data:
        trials = identification.load_trials(args.data, allow_cut=args.allow_cut)
    else:
        truth, source = _synthetic_truth(args.plant, args.truth)
        plan = excitation.make_plan(args.kind, n_trials=args.trials, duration_s=args.duration_s, seed=args.seed,
                                    params=params)
        print(f"synthetic trials on {source}")
        from softseg.design.simulation.scenario import OPTITRACK

        noise = OPTITRACK.noise_deg if args.noise_deg is None else args.noise_deg  # one sensor model
        trials = identification.synthetic_trials(plan, truth, noise_deg=noise, seed=args.seed, fmu=args.fmu,
                                                 truth_source=source)
    try:
        result = identification.identify(trials, params, allow_poor_fit=args.allow_poor_fit)
    except identification.PoorFitError as exc:   # a failed identification, not bad input: exit 1
        print(f"softseg: identification failed: {exc}", file=sys.stderr)
        return 1
    identification.write_params(out, result)
    print(result.summary())
    for note in result.notes:
        if note.startswith("accepted: "):
            print(f"warning: {note}")
    print(f"wrote {out}")
    return 0


def _design(args) -> int:
    import json

    from softseg.design.tuning.box import load_box
    from softseg.design.tuning.gains import DesignInfeasibleError, design_gains, load_spec, write_controller

    _workspace(args)
    _say_used(args, "plant", "box")
    spec = load_spec(args.spec)
    box = load_box(args.box or ("identified" if args.params else "draft"), params=args.params)
    if args.workers is not None and args.workers < 0:
        raise SoftsegError(f"--workers {args.workers}: must be >= 0 (0 runs in this process)")
    out = check_output_file(_out_file(args, ".toml", "controller.toml"), "controller file")   # before the design
    if args.margins_json:
        check_output_file(args.margins_json, "margins JSON")
    print(f"box: {box.describe()}")
    from softseg.design.sweep.envelope import load_envelope

    envelope = load_envelope(args.envelope)
    try:
        result = design_gains(spec, box=box, fmu=args.fmu, verify=not args.no_verify, progress=print,
                              workers=args.workers, envelope=envelope)
    except DesignInfeasibleError as exc:  # a failed check, not bad input: exit 1, nothing written
        print(f"softseg: design failed: {exc}", file=sys.stderr)
        return 1
    print(result.table())
    g = result.gains
    print(f"chosen: lambda = {g.smcwndos.lambda_s:g} 1/s, k_sf = {g.smcwndos.k_sf:g} 1/s, eta = {g.smcwndos.eta:g} "
          f"rad/s2, mu = {g.smcwndos.mu:g} rad/s, k_w = {g.smcwndos.k_w:g} 1/s")
    print(f"thresholds: {result.thresholds_line()}")
    for note in result.grid_edges:
        print(f"note: {note} (the answer may lie beyond it)")
    e = result.eta_check
    print(f"eta = {e['eta']:.4g} rad/s2 against the corrected eq 14 bound along the reference "
          f"(max {e['eq14_bound_max']:.4g}): {'covers it' if e['covers_bound'] else 'the observer carries the rest'}")
    print("command noise at the nominal plant: " + ", ".join(f"{x:.3g}" for x in result.command_noise_psi)
          + f" psi RMS per chamber (limit {spec.command_noise_psi:g})")
    v, bad = result.verify, result.failures
    if v is not None and v.envelope is not None:
        print(v.envelope.table())
    if v is not None:
        for name, why in v.excluded.items():
            print(f"excluded {name}: {why}")
        print(f"verification over the {box.kind} box: {v.summary()}; {len(v.excluded)} plants excluded as "
              "infeasible" + "".join(f"\n  FAILED: {r['controller']} at {r['plant']} on {r['scenario']}: "
                                      f"{r['error']}" for r in bad)
              + "".join(f"\n  baseline diverged (the draft's comparison controller; not a criterion): "
                        f"{r['controller']} at {r['plant']} on {r['scenario']}: {r['error']}"
                        for r in v.baseline_divergences))
        if not bad:
            print(f"verified: every criterion at {v.n_plants} plants (nominal, feasible corners, "
                  f"{spec.n_samples} samples{', lab fabric' if v.lab_fabric else ''})")
    if bad:
        for line in result.binding():
            print(line)
    if bad and not args.allow_partial:
        first = bad[0]
        print(f"softseg: verification failed: criterion '{first['criterion']}' at corner {first['plant']} "
              f"({first['controller']} on {first['scenario']}: {first.get('error')}); wrote nothing "
              "(--allow-partial writes the gains with a [verification] table)", file=sys.stderr)
        return 1
    write_controller(out, result, args.params)
    print(f"wrote {out} in {result.elapsed_s:.1f} s" + (" (FAILED verification: see its [verification] table)"
                                                         if bad else ""))
    if args.margins_json:
        write_atomic(args.margins_json, json.dumps(result.as_dict(), indent=2, default=str) + "\n", "margins JSON")
        print(f"wrote {args.margins_json}")
    if bad:  # --allow-partial keeps the file, not the verdict
        print(f"softseg: verification failed at {len(bad)} criteria; the gains were written as asked "
              "(--allow-partial)", file=sys.stderr)
        return 1
    return 0


def _report(args) -> int:
    from softseg.reports.report import build_report

    _say_used(args, "plant")
    if args.out_file:
        pdf = _out_file(args, ".pdf", "report.pdf")
    elif args.out and Path(args.out).suffix.lower() in (".pdf", ".png"):   # the old spelling: --out FILE.pdf
        pdf = _out_file(args, Path(args.out).suffix.lower(), "report.pdf")
    else:   # its own run folder: never beside a designed ./softseg-out/controller.toml
        pdf = Path(args.out or Path.cwd() / WORKSPACE / "report") / "report.pdf"
    kw = {"html": True} if args.html else {}
    r = build_report(pdf, params=args.params, data=args.data, quick=args.quick, progress=print, fmu=args.fmu,
                     seed=args.seed, box=args.box, plant=args.plant, **kw)
    print(f"report: {r.pdf} ({r.n_pages} pages)")
    print(f"figures: {len(r.pngs)} PNG files beside it, e.g. {r.pngs[0]}")
    print("tables: " + ", ".join(str(p) for p in r.csvs))
    print(f"metrics: {r.metrics_json}; params: {r.params_toml}; gains: {r.controller_toml}")
    if getattr(r, "html", None):
        print(f"interactive: {r.html}")
    if not r.verified:
        # the report is written (it documents the failure) but the gains in it are not verified: a failed check,
        # as for design --allow-partial, so that a script cannot take them for verified ones
        print(f"softseg: verification failed over the box: {r.verification}; controller.toml's [verification] "
              "table and the report's Table 2 and verification pages list the failures", file=sys.stderr)
        return 1
    return 0


class _rig_errors:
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


def _rig_low(args) -> int:
    import json

    from softseg.realtime.lowlevel import run_low
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(_need(args.rig, "--rig FILE (rig.toml)", "rig low"))
    with _rig_errors():
        stats = run_low(cfg, telemetry_path=args.telemetry, realtime=not args.no_realtime, status_path=args.status)
    print(json.dumps(stats, indent=2, default=str))
    return 1 if stats["i2c_fault"] else 0


def _rig_high(args) -> int:
    import json

    from softseg.realtime.highlevel import reference_from_toml, run_high, run_outcome
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(_need(args.rig, "--rig FILE (rig.toml)", "rig high"))
    print(f"rig: {args.rig} (sha256 {_sha(args.rig)})")
    if args.gains and Path(args.gains).is_file():
        print(f"gains: {args.gains} (sha256 {_sha(args.gains)})")
    elif not args.gains:
        print("gains: rig.toml's [controller] file")
    ref, dur = (None, None)
    if args.scenario:
        ref, dur = reference_from_toml(args.scenario)
    if args.duration_s is not None:
        dur = args.duration_s
    with _rig_errors():
        stats = run_high(cfg, args.gains, reference=ref, duration_s=dur, telemetry_path=args.telemetry,
                         time_origin=args.time_origin, realtime=not args.no_realtime, status_path=args.status)
    print(json.dumps(stats, indent=2, default=str))
    code, why = run_outcome(stats)   # 3: ended in the safe state (the unit's SuccessExitStatus: no restart)
    if code:
        print(f"softseg: {why} (exit status {code})", file=sys.stderr)
    return code


def _rig_safe(args) -> int:
    from softseg.realtime.i2c import I2CFault
    from softseg.realtime.lowlevel import power_down_from_raw, write_safe_output
    from softseg.realtime.rigconfig import load_rig_config

    _need(args.rig, "--rig FILE (rig.toml)", "rig safe")
    try:
        cfg = load_rig_config(args.rig)
    except SoftsegError as e:   # the unit's stop action: reach a safe output whenever one can be reached
        raise SoftsegError(f"{e}; {power_down_from_raw(args.rig)}") from None
    with _rig_errors():
        try:
            code = write_safe_output(cfg)
        except I2CFault as e:
            raise SoftsegError(f"could not write the safe output: {e}") from None
    print(f"DACs at the safe output ({'power-down' if cfg.safety.power_down_on_exit else f'code {code}'}, "
          f"{cfg.safety.p_safe_psi:g} psi)")
    return 0


def _rig_status(args) -> int:
    import json

    from softseg.deploy.rigstatus import rig_status

    st = rig_status(_need(args.rig, "--rig FILE (rig.toml)", "rig status"))
    print(json.dumps(st.as_dict(), indent=2, default=str) if args.json else st.format())
    return 0 if not st.errors else 1


def _deploy(args) -> int:
    from softseg.deploy.remote import DeployError
    from softseg.deploy.steps import deploy

    _need(args.rig, "--rig FILE (rig.toml)", "deploy")
    _need(args.gains, "--gains FILE (controller.toml from softseg design)", "deploy")
    for what, path in (("rig", args.rig), ("gains", args.gains), ("plant", args.params)):
        if path and Path(path).is_file():
            print(f"{what}: {path} (sha256 {_sha(path)})")
    try:
        res = deploy(args.rig, args.gains, params_path=args.params, dry_run=args.dry_run,
                     offline=args.offline, work_dir=args.work_dir, say=lambda line: print(line, flush=True))
    except DeployError as e:
        print(f"softseg: error: {e}", file=sys.stderr)
        return 2 if e.step == "check" else 1
    print(res.format())
    return 0


def _rig_keygen(args) -> int:
    from softseg.realtime.link import create_key_file

    print(f"wrote {create_key_file(args.file)} (mode 0600); copy it to the other Pi with scp -p")
    return 0


def _rig_excite(args) -> int:
    import json

    from softseg.realtime.excite import run_excite
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(_need(args.rig, "--rig FILE (rig.toml)", "rig excite"))
    out = Path(args.out) if args.out else Path.cwd() / WORKSPACE / "excite"
    with _rig_errors():
        res = run_excite(cfg, args.plan, out, trials=args.trials, realtime=not args.no_realtime)
    print(json.dumps(res, indent=2, default=str))
    return _excite_verdict(res["trials"], out)


def _excite_verdict(records, out) -> int:
    """Exit 0 when every trial ran to its end, 1 when one was cut short (flagged, kept, refused by identify)."""
    cut = [r for r in records if r["status"] != "complete"]
    for r in records:
        print(f"trial {r['index']:02d} ({r['file']}): {r['status']}" + (f" -- {r['reason']}" if r["reason"] else ""))
    if cut:
        print(f"{len(cut)} of {len(records)} trials cut short: kept in {out} and flagged in excite.toml; "
              "softseg identify --data refuses them (--allow-cut to use them anyway)")
        return 1
    print(f"wrote {len(records)} trials to {out}: softseg identify --data {out}")
    return 0


def _rig_virtual_excite(args) -> int:
    from softseg.design.virtual.lockstep import run_lockstep_excite

    # the hidden truth: the scenario's [plant] and/or the --plant file's (its keys win), as everywhere else
    plant = _true_plant_scenario(args.scenario or "free", args.plant).plant.as_dict()
    if not args.out:
        raise SoftsegError("rig virtual --excite needs --out DIR (where the trial files go)")
    res = run_lockstep_excite(args.excite, args.out, plant=plant, trials=args.trials, fmu=args.fmu, progress=print)
    return _excite_verdict(res["trials"], res["out"])


def _rig_virtual(args) -> int:
    if args.excite:
        return _rig_virtual_excite(args)
    if not args.scenario:
        raise SoftsegError("rig virtual needs --scenario (or --excite PLAN_DIR)")
    if args.lockstep:
        from softseg.design.virtual.lockstep import run_lockstep_rig as run
    else:
        from softseg.design.virtual.virtual_rig import run_virtual_rig as run

    _workspace(args)
    _say_used(args, "plant", "gains")
    _watch_options(args)
    scenario = _true_plant_scenario(args.scenario, args.plant)
    if args.watch:
        from softseg.live.watch import watch_virtual

        return watch_virtual(scenario, port=args.port, lockstep=args.lockstep, speed=args.speed,
                             run_kwargs={"duration_s": args.duration_s, "out_dir": args.out,
                                         "controller": args.controller, "gains": args.gains, "fmu": args.fmu,
                                         "progress": print, "params": args.params})
    res = run(scenario, duration_s=args.duration_s, out_dir=args.out, controller=args.controller,
              gains=args.gains, fmu=args.fmu, progress=print, params=args.params)
    m = res["metrics"]
    kind = "lockstep virtual rig" if args.lockstep else "virtual rig"
    print(f"{kind} on {res['scenario']}: wrote {res['trace']} and {res['metrics_json']}; "
          f"rmse {m.get('rmse_deg', float('nan')):.3f} deg")
    _contact_note(args.scenario, m, args.duration_s)
    return 0 if _print_verdict(f"{args.controller} on {res['scenario']}", m) else 1


def _true_plant_scenario(scenario: str, plant_file: str | None):
    """The scenario, on the plant of ``--plant FILE`` when given: the file's [plant] keys win, the scenario's
    other [plant] keys stay (docs/design.md, "The true plant"); says which of its keys the file replaced."""
    from softseg.design.simulation.scenario import load_plant_file, load_scenario, plant_overridden, with_plant

    sc = load_scenario(scenario)
    if not plant_file:
        return sc
    plant = load_plant_file(plant_file)
    replaced = plant_overridden(sc, plant)
    if replaced:
        print(f"note: --plant {plant_file} replaces the scenario's [plant] {', '.join(replaced)}")
    print(f"true plant: {sc.name} with the [plant] table of {plant_file}")
    return with_plant(sc, plant)


def _rig_watch(args) -> int:
    from softseg.live.watch import watch_rig
    from softseg.realtime.rigconfig import load_rig_config

    return watch_rig(load_rig_config(args.rig), port=args.port if args.port is not None else 5006)


def _contact_note(scenario, metrics: dict, duration_s: float | None) -> None:
    """Say why the contact metrics are "-" when a plate was there but the run never touched it."""
    from softseg.design.simulation.scenario import load_scenario

    sc = load_scenario(scenario)
    if sc.obstacle is None or metrics.get("contact_onset_s") is not None:
        return
    end = duration_s if duration_s is not None else sc.duration_s
    print(f"note: the plate at {sc.obstacle.angle_deg:g} deg was never touched in this {end:g} s run "
          f"(the {sc.duration_s:g} s scenario's contact metrics need the whole run): NP, the detection delay "
          "and the recovery are '-'")


def _sweep(args) -> int:
    from softseg.design.sweep import repair_sweep, run_sweep, summarize

    if args.repair:
        if args.controller or args.scenario or args.summary:
            raise SoftsegError("--repair mends a sweep file: drop --controller/--scenario/--summary")
        print(repair_sweep(args.repair).format())
        return 0
    if args.summary:
        if args.controller or args.scenario:
            raise SoftsegError("--summary reads a finished sweep file: drop --controller/--scenario")
        summary = summarize(args.summary)
        print(summary.format())
        return _sweep_verdict(summary)
    if not (args.controller and args.scenario):
        raise SoftsegError("sweep needs --controller and --scenario (or --summary FILE)")
    _workspace(args)
    _say_used(args, "plant", "gains")
    from softseg.design.tuning.box import load_box

    box = load_box(args.box or ("identified" if args.params else "draft"), params=args.params)
    print(f"box: {box.describe()}")
    scenario = _true_plant_scenario(args.scenario, args.plant)
    if args.plant and any(k in scenario.plant.as_dict() for k in ("k", "d", "alpha")):
        print("note: each sample's k, d, alpha replace the plant's; its other [plant] keys stay")
    out = None
    if args.out or args.out_file:   # else the library's ./softseg-out/sweep/<controller>_<scenario>.jsonl
        import re

        name = re.sub(r"[^A-Za-z0-9._-]+", "-", scenario.name).strip("-") or "scenario"
        out = _out_file(args, ".jsonl", f"{args.controller}_{name}.jsonl")
    workers = args.workers
    try:
        r = run_sweep(args.controller, scenario, out, samples=args.samples, corners=args.corners,
                      seed=args.seed, gains=args.gains, box=box, observer_input=args.observer_input,
                      workers=workers, scheduler=args.scheduler, fmu=args.fmu, batch_size=args.batch_size,
                      progress=not args.quiet,
                      dashboard=(lambda url: print(f"Dask dashboard: {url}", flush=True)) if args.dashboard else None)
    except KeyboardInterrupt:
        print("softseg: interrupted; the finished samples are in the file: run the same command to continue",
              file=sys.stderr)
        return 130
    print(r.format())
    print()
    summary = summarize(r.path)
    print(summary.format())
    return _sweep_verdict(summary)


def _envelope(args) -> int:
    from softseg.design.simulation.scenario import load_plant_file
    from softseg.design.sweep.envelope import load_envelope
    from softseg.design.sweep.envelope_run import default_envelope_dir, run_envelope
    from softseg.design.tuning.box import load_box

    _workspace(args)
    _say_used(args, "plant", "gains")
    if args.workers is not None and args.workers < 0:
        raise SoftsegError(f"--workers {args.workers}: must be >= 0 (0 runs in this process)")
    box = load_box(args.box or ("identified" if args.params else "draft"), params=args.params)
    envelope = load_envelope(args.envelope)
    fabric = load_plant_file(args.plant) if args.plant else True
    out = Path(args.out) if args.out else default_envelope_dir()
    if out.exists() and not out.is_dir():
        raise SoftsegError(f"--out {out}: exists and is not a folder")
    print(f"box: {box.describe()}")
    print(f"envelope: {envelope.source}; {len(envelope.cases())} cases")
    result = run_envelope(args.gains, box, envelope, fabric=fabric, workers=args.workers, out_dir=out,
                          progress=print, fmu=args.fmu)
    path = result.write(out / "envelope.json")
    print(result.table())
    print(f"wrote {path} and the runs under {out}/")
    if not result.ok:
        print(f"softseg: {result.summary()}", file=sys.stderr)
        return 1
    return 0


def _sweep_verdict(summary) -> int:
    """1 (with the count on stderr) when any sample of the sweep did not do its task, else 0."""
    bad = {s: summary.counts.get(s, 0) for s in ("failed", "diverged", "error") if summary.counts.get(s, 0)}
    if not bad:
        return 0
    judged = summary.n_samples - len(summary.infeasible)
    print(f"softseg: {sum(bad.values())} of {judged} samples did not do their task ("
          + ", ".join(f"{v} {k}" for k, v in bad.items()) + ")", file=sys.stderr)
    return 1


def _plot(args) -> int:
    from softseg.reports.plot import plot_file

    path = Path(args.file)
    out = Path(args.out_file) if args.out_file else path.with_name(path.stem + ".png")
    if out.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise SoftsegError(f"--out-file {out}: must end in .png, .pdf or .svg")
    if args.show:   # a pyplot figure: it has a window
        import matplotlib.pyplot as plt

        plot_file(path, fig=plt.figure(figsize=(8.0, 7.0), layout="constrained"))
        plt.show()
        return 0
    check_output_file(out, "image")
    fig = plot_file(path)
    write_atomic(out, lambda tmp: fig.savefig(tmp, dpi=120, format=out.suffix.lower()[1:]), "image")
    print(f"wrote {out}")
    return 0


def _cmd(sub, name: str, summary: str, description: str, example: str) -> argparse.ArgumentParser:
    """A subcommand with a one-line summary (the parent's list), a paragraph and an example (its --help)."""
    return sub.add_parser(name, help=summary, description=description, epilog="example:\n  " + example,
                          formatter_class=argparse.RawDescriptionHelpFormatter)


def _fmu_option(p) -> None:
    p.add_argument("--fmu", metavar="FILE", help="use this FMU instead of building ./softseg-out/softseg_segment.fmu")


def _workspace_option(p) -> None:
    p.add_argument("--no-workspace", action="store_true",
                   help="do not pick up ./softseg-out/params.toml and controller.toml for --params/--gains")


CONTROLLERS = ("smc", "smcndo", "smcwndos")

#: The range of every numeric flag, checked before a command reads or writes anything (docs/rig.md, "Threat
#: model and limits", lists them): (command, flag) -> (argparse dest, range).  Counts and durations are the
#: work-size bounds of softseg.ranges, which the library functions check too.
FLAG_RANGES: dict[tuple[str, str], tuple[str, Range]] = {
    ("fmu check", "--duration-s"): ("duration_s", R.CHECK_S),
    ("free-response", "--theta0-deg"): ("theta0_deg", R.FREE_RESPONSE_THETA0),
    ("free-response", "--duration-s"): ("duration_s", R.FREE_RESPONSE_S),
    ("free-response", "--step-s"): ("step_s", R.FREE_RESPONSE_STEP),
    ("identify", "--trials"): ("trials", R.PLAN_TRIALS),
    ("identify", "--duration-s"): ("duration_s", R.PLAN_TRIAL_S),
    ("identify", "--seed"): ("seed", R.SEED),
    ("identify", "--noise-deg"): ("noise_deg", R.NOISE_DEG),
    ("design", "--workers"): ("workers", R.WORKERS),
    ("envelope", "--workers"): ("workers", R.WORKERS),
    ("cosim", "--port"): ("port", R.PORT),
    ("cosim", "--speed"): ("speed", R.SPEED),
    ("report", "--seed"): ("seed", R.SEED),
    ("sweep", "--samples"): ("samples", R.SWEEP_SAMPLES),
    ("sweep", "--seed"): ("seed", R.SEED),
    ("sweep", "--workers"): ("workers", R.WORKERS),
    ("sweep", "--batch-size"): ("batch_size", R.BATCH),
    ("rig high", "--duration-s"): ("duration_s", R.RUN_S),
    ("rig high", "--time-origin"): ("time_origin", R.TIME_ORIGIN),
    ("rig virtual", "--duration-s"): ("duration_s", R.RUN_S),
    ("rig virtual", "--port"): ("port", R.PORT),
    ("rig virtual", "--speed"): ("speed", R.SPEED),
    ("rig watch", "--port"): ("port", R.PORT),
}


def _check_flags(args) -> None:
    """Every numeric flag of the command within :data:`FLAG_RANGES`: ``--step-s 1e-09: must be in ...``."""
    sub = getattr(args, "fmu_command", None) or getattr(args, "rig_command", None)
    command = f"{args.command} {sub}" if sub else args.command
    for (cmd, flag), (dest, rng) in FLAG_RANGES.items():
        value = getattr(args, dest, None) if cmd == command else None
        if value is not None and not (isinstance(value, int | float) and math.isfinite(value)
                                      and rng.contains(value)):
            raise SoftsegError(f"{flag} {value!r}: must be {rng.text()}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="softseg", description="Design tool for pneumatic fabric soft-arm segments.",
                                 epilog="exit status: 0 success, 1 a check or verification failed, 2 bad input or "
                                        "usage. Outputs go where --out/--out-file say, else under ./softseg-out/.")
    ap.add_argument("--version", action="version", version=f"softseg {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fmu = _cmd(sub, "fmu", "build, check or regenerate the segment FMU",
               "The segment model as a portable FMU (FMI 2.0/3.0, Model Exchange and Co-Simulation): build it from "
               "the C sources, check one, or regenerate the C and Python code from the symbolic model.",
               "softseg fmu build --fmi-version 3 --out build/")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = _cmd(fsub, "build", "build the ME+CS FMU from C source (skipped when up to date)",
             "Compiles the generated model equations and the FMI glue with the C compiler and packs the FMU "
             "(softseg_segment.fmu, softseg_segment_fmi3.fmu for FMI 3). Nothing is rebuilt while the sources, "
             "flags and compiler are unchanged.",
             "softseg fmu build --out build/            # build/softseg_segment.fmu")
    b.add_argument("--out", metavar="DIR", help="folder for the FMU (default ./softseg-out/)")
    b.add_argument("--out-file", metavar="FILE", help="the .fmu file to write instead")
    b.add_argument("--fmi-version", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    b.add_argument("--overwrite", action="store_true", help="rebuild even when the sources are unchanged")
    _old(b, "--force", "--overwrite", "overwrite", fixed=True)
    b.set_defaults(func=_fmu_build)
    c = _cmd(fsub, "check", "validate an FMU, list its symbols, run a short free response",
             "fmpy's validation of the modelDescription, the binary's exported and undefined symbols (libc and "
             "libm only), and a short free response compared with the Python model. Exit 1 when a check fails.",
             "softseg fmu check softseg-out/softseg_segment.fmu --duration-s 1")
    c.add_argument("file", nargs="?", help="the .fmu file (default ./softseg-out/softseg_segment.fmu)")
    c.add_argument("--duration-s", type=float, default=2.0, help="free-response length [s] (0 = skip; default 2)")
    _old(c, "--run-seconds", "--duration-s", "duration_s", type=float)
    c.set_defaults(func=_fmu_check)
    g = _cmd(fsub, "generate", "regenerate the C and Python code from the symbolic model (source checkout, sympy)",
             "Writes the generated model files (C equations, model config, Python scalar and numpy modules) from "
             "symbolic.py and variables.py. With --check only lists the stale ones (exit 1 if any) and otherwise "
             "says they are up to date.",
             "softseg fmu generate --check")
    g.add_argument("--check", action="store_true", help="only list stale generated files (exit 1 if any)")
    g.set_defaults(func=_fmu_generate)

    idp = _cmd(sub, "identify", "grey-box identification of k, d, alpha (eq 21 sum of sines)",
               "Three steps of the lab procedure: --plan DIR writes the excitation trials for the rig; --data DIR "
               "identifies k, d and alpha (with bounds) from the rig's recorded trials; --synthetic does the same on "
               "trials run on the FMU. Writes params.toml (exit 1 when an estimate ends on the search bound or a fit "
               "is poor).",
               "softseg identify --synthetic --noise-deg 0.03 --out softseg-out/")
    idp.add_argument("--plan", metavar="DIR", help="write the excitation files for the rig into DIR")
    idp.add_argument("--data", metavar="DIR", help="identify from the rig's telemetry CSV files in DIR")
    idp.add_argument("--synthetic", action="store_true", help="identify from synthetic trials run on the FMU")
    idp.add_argument("--allow-cut", action="store_true", help="with --data: use trials that excite.toml flags as "
                                                               "cut short (bend limit, motion capture lost)")
    idp.add_argument("--truth", help="synthetic truth's k, d, alpha, e.g. k=0.6,d=1.0,alpha=0.024 (default: the "
                                     "documented values, with the plant's fabric effects)")
    idp.add_argument("--plant", metavar="FILE", help="with --synthetic: the true plant, a TOML whose [plant] table "
                                                     "(a scenario's) sets it (default: the lab fabric, "
                                                     "examples/lab_fabric.toml; an empty [plant] is the reduced "
                                                     "model itself)")
    idp.add_argument("--noise-deg", type=float, default=None,
                     help="synthetic motion-capture noise [deg] (default: the scenarios' sensor, 0.01 deg; "
                          "docs/design.md 'Sensor model')")
    idp.add_argument("--kind", choices=("draft", "coverage"), default="draft",
                     help="excitation: the draft's eq 21, or one covering the controller's range")
    idp.add_argument("--trials", type=int, default=9, help="number of trials (default 9)")
    idp.add_argument("--duration-s", type=float, default=60.0, help="trial length [s] (default 60)")
    idp.add_argument("--seed", type=int, default=0, help="phases and noise seed (default 0)")
    idp.add_argument("--params", metavar="FILE", help="known plant (geometry, masses, psi) from a params.toml")
    idp.add_argument("--out", metavar="DIR", help="folder for params.toml (default ./softseg-out/)")
    idp.add_argument("--out-file", metavar="FILE", help="the params.toml to write instead")
    _fmu_option(idp)
    idp.add_argument("--overwrite", action="store_true", help="with --plan: replace an existing folder")
    idp.add_argument("--allow-poor-fit", action="store_true",
                     help="write params.toml even when an estimate ends on the search box bound or a trial's NRMSE "
                          "is above 0.2 (otherwise exit 1)")
    idp.set_defaults(func=_identify)

    de = _cmd(sub, "design", "choose SMCNDO/SMCWNDOS gains with margins at every corner of the box",
              "Chooses the gains on python-control loop margins (phase, gain, delay) at every corner of the "
              "uncertainty box and verifies them by co-simulation over it. Uses ./softseg-out/params.toml when "
              "present (and says so). Exit 1 and nothing written when the spec cannot be met or a verification "
              "run does not do its task (the binding criteria are named).",
              "softseg design --params softseg-out/params.toml --out softseg-out/")
    de.add_argument("--params", metavar="FILE", help="params.toml from softseg identify (default: "
                    "./softseg-out/params.toml if present, else the documented plant)")
    de.add_argument("--box", metavar="identified|draft|FILE",
                    help="the uncertainty box: identified (the params.toml's; the default with --params), "
                         "draft (the draft's eq 8; the default without) or a box TOML file")
    de.add_argument("--spec", metavar="FILE", help="spec TOML: margins and acceptance criteria (docs/design.md, "
                    "'Verification')")
    de.add_argument("--workers", type=int, default=None,
                    help="Dask worker processes for the verification (default: one per core; 0 = in this process)")
    de.add_argument("--out", metavar="DIR", help="folder for controller.toml (default ./softseg-out/)")
    de.add_argument("--out-file", metavar="FILE", help="the controller.toml to write instead")
    de.add_argument("--margins-json", metavar="FILE", help="also write the margins and the verification as JSON")
    _fmu_option(de)
    _workspace_option(de)
    de.add_argument("--envelope", metavar="FILE", help="envelope.toml: the operating envelope the thresholds are "
                    "set from and the gains verified over (default: the built-in one, docs/design.md)")
    de.add_argument("--no-verify", action="store_true", help="skip the co-simulated verification at the corners")
    de.add_argument("--allow-partial", action="store_true",
                    help="write controller.toml even when the verification fails (with a [verification] table "
                         "listing the failures); the exit status is still 1")
    de.set_defaults(func=_design)

    cs = _cmd(sub, "cosim", "co-simulate a controller against the FMU on a scenario",
              "One closed-loop run of a controller against the segment FMU on a scenario (or, with --all, every "
              "controller on both: the draft's Table 2); writes trace.csv and metrics.json per run. Uses "
              "./softseg-out/params.toml and controller.toml when present (and says so). Exit 1 when a run "
              "diverged.",
              "softseg cosim --controller smcwndos --scenario object --out softseg-out/cosim/")
    cs.add_argument("--controller", choices=CONTROLLERS, help="the controller's name")
    cs.add_argument("--scenario", help="free, object, or a scenario TOML file")
    cs.add_argument("--gains", metavar="FILE", help="controller.toml (default: ./softseg-out/controller.toml if "
                                                     "present, else the documented hand-tuned set)")
    cs.add_argument("--params", metavar="FILE", help="params.toml: the controller's nominal model (default: "
                                                      "./softseg-out/params.toml if present, else the documented "
                                                      "plant)")
    cs.add_argument("--observer-input", choices=("commanded", "applied"),
                    help="SMCNDO/SMCWNDOS observer input: commanded (the draft) or applied (saturation-aware)")
    cs.add_argument("--out", metavar="DIR", help="output folder (default ./softseg-out/cosim/...)")
    _fmu_option(cs)
    _workspace_option(cs)
    cs.add_argument("--all", action="store_true", help="every controller on both scenarios: the Table 2 analogue")
    cs.add_argument("--plant", metavar="FILE", help="the true plant: a TOML whose [plant] table (a scenario's, e.g. "
                                                    "examples/lab_fabric.toml) overrides the scenario's, key by key")
    _add_watch_options(cs, "then replay the run")
    cs.set_defaults(func=_cosim)

    fr = _cmd(sub, "free-response", "build the FMU and print a free-response summary",
              "Builds the FMU (cached under ./softseg-out/) and releases the segment from a bend: prints the time "
              "constant and the largest difference between the FMU and the Python model.",
              "softseg free-response --theta0-deg 15 --duration-s 3")
    _fmu_option(fr)
    fr.add_argument("--theta0-deg", type=float, default=10.0, help="initial bend [deg] (default 10)")
    fr.add_argument("--duration-s", type=float, default=5.0, help="duration [s] (default 5)")
    _old(fr, "--stop-time-s", "--duration-s", "duration_s", type=float)
    fr.add_argument("--step-s", type=float, default=0.01, help="communication step [s] (default 0.01)")
    fr.set_defaults(func=_free_response)

    rp = _cmd(sub, "report", "run the pipeline and write a PDF report (with PNGs, CSVs, metrics.json)",
              "The whole pipeline on one set of inputs: the FMU, identification (synthetic, or --data), gain "
              "design, the co-simulations, a robustness sample; writes report.pdf with every figure as PNG, the "
              "tables as CSV and the report's own params.toml and controller.toml into its run folder "
              "(default ./softseg-out/report/: a designed ./softseg-out/controller.toml is never overwritten).",
              "softseg report --quick --out softseg-out/report-quick/")
    rp.add_argument("--params", metavar="FILE", help="params.toml: the known plant (default: the documented plant)")
    rp.add_argument("--data", metavar="DIR", help="identify from the rig's telemetry in DIR (default: synthetic)")
    rp.add_argument("--out", metavar="DIR", help="the run folder (default ./softseg-out/report/)")
    rp.add_argument("--out-file", metavar="FILE", help="the PDF to write instead (its files go beside it)")
    rp.add_argument("--quick", action="store_true", help="fewer, shorter synthetic trials and robustness samples")
    rp.add_argument("--seed", type=int, default=0, help="excitation, noise and robustness seed (default 0)")
    _fmu_option(rp)
    rp.add_argument("--box", default="identified", metavar="identified|draft|FILE",
                    help="the box the design, margins and robustness hold over: the identified plant box (default), "
                         "the draft's eq 8 around the identified nominal, or a box TOML ([box], docs/design.md)")
    rp.add_argument("--plant", metavar="FILE", help="the true plant of the synthetic trials: a TOML whose [plant] "
                                                    "table sets it (default: the lab fabric, "
                                                    "examples/lab_fabric.toml)")
    rp.add_argument("--html", action="store_true",
                    help="also an interactive, self-contained report.html beside the PDF")
    rp.set_defaults(func=_report)

    sw = _cmd(sub, "sweep", "run a scenario on plants drawn from the uncertainty box (Dask), or summarise a sweep",
              "Runs a controller on a scenario at plants drawn uniformly from the uncertainty box (and its "
              "corners), on a Dask LocalCluster or an existing scheduler; one JSON line per run, resumed after an "
              "interruption. --summary FILE prints percentiles and the worst case per metric, --repair FILE moves "
              "bad lines aside. Uses ./softseg-out/params.toml and controller.toml when present (and says so).",
              "softseg sweep --controller smcwndos --scenario object --samples 200 --corners --workers 0")
    sw.add_argument("--controller", metavar="NAME", help="smc, smcndo or smcwndos")
    sw.add_argument("--scenario", help="free, object, or a scenario TOML file")
    sw.add_argument("--gains", metavar="FILE", help="controller.toml (default: ./softseg-out/controller.toml if "
                                                     "present, else the documented hand-tuned set)")
    sw.add_argument("--params", metavar="FILE", help="params.toml from softseg identify: the box's centre and "
                    "bounds (default: ./softseg-out/params.toml if present, else the documented plant and the "
                    "draft's bounds)")
    sw.add_argument("--observer-input", choices=("commanded", "applied"), help="SMCNDO/SMCWNDOS observer input")
    sw.add_argument("--box", metavar="identified|draft|FILE",
                    help="the box the plants are drawn from: the plant box of --params (default with --params), "
                         "the draft's eq 8 (default without; around --params' nominal when given) or a box TOML")
    sw.add_argument("--plant", metavar="FILE", help="the true plant: a TOML whose [plant] table (a scenario's, e.g. "
                                                    "examples/lab_fabric.toml) overrides the scenario's, key by key; "
                                                    "each sample's k, d, alpha replace its own")
    sw.add_argument("--samples", type=int, default=100, help="plants drawn uniformly from the box (default 100)")
    sw.add_argument("--corners", action="store_true", help="also the box's 8 corners")
    sw.add_argument("--seed", type=int, default=0, help="seed of the draw (default 0)")
    sw.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core; "
                                                "0 = serial, in this process without Dask)")
    _old(sw, "--serial", "--workers 0", "workers", fixed=0)
    sw.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    sw.add_argument("--batch-size", type=int, help="runs per Dask task (default: guided, up to 16)")
    sw.add_argument("--out", metavar="DIR", help="folder for <controller>_<scenario>.jsonl, resumed if it exists "
                                                 "(default ./softseg-out/sweep/)")
    sw.add_argument("--out-file", metavar="FILE", help="the JSON-lines file instead")
    _fmu_option(sw)
    _workspace_option(sw)
    sw.add_argument("--quiet", action="store_true", help="no progress line")
    sw.add_argument("--dashboard", action="store_true", help="serve Dask's dashboard on 127.0.0.1 and print its URL")
    sw.add_argument("--summary", metavar="FILE", help="print percentiles and the worst case per metric of FILE")
    sw.add_argument("--repair", metavar="FILE", help="keep FILE's valid records; move every other line to "
                                                     "FILE.rejected (nothing is deleted)")
    sw.set_defaults(func=_sweep)

    en = _cmd(sub, "envelope", "run the operating envelope (every class of scenarios a lab runs) on the box's plants",
              "Runs SMCWNDOS on every case of the operating envelope (free motion at 0.1-10 deg/s to 5-20 deg, long "
              "holds, plates at 2-16 deg from foam to wood, approaches at 0.05-3 deg/s, a plate touched twice, a "
              "plate that stays while the path retreats, early and late removal) on the box's nominal plant, the lab "
              "fabric and the box's corners, through the sweep library (Dask), and judges every run's task: a table "
              "per class with its worst case, the runs in DIR/<class>/<scenario>.jsonl and DIR/envelope.json. A case a "
              "plant cannot do at all is counted infeasible, apart. Exit 1 when any run did not do its task.",
              "softseg envelope --gains softseg-out/controller.toml --params softseg-out/params.toml --workers 2")
    en.add_argument("--gains", metavar="FILE", help="controller.toml (default: ./softseg-out/controller.toml if "
                                                     "present, else the documented hand-tuned set)")
    en.add_argument("--params", metavar="FILE", help="params.toml from softseg identify: the controller's model and "
                    "the box (default: ./softseg-out/params.toml if present, else the documented plant)")
    en.add_argument("--box", metavar="identified|draft|FILE",
                    help="the box whose plants run: identified (the default with --params), draft (the default "
                         "without) or a box TOML")
    en.add_argument("--envelope", metavar="FILE", help="envelope.toml: the classes and their ranges (default: the "
                                                        "built-in envelope, docs/design.md)")
    en.add_argument("--plant", metavar="FILE", help="the unmodelled plant among the true plants: a TOML whose "
                                                     "[plant] table sets it (default: the lab fabric, "
                                                     "examples/lab_fabric.toml)")
    en.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core; 0 = in this "
                                                "process without Dask)")
    en.add_argument("--out", metavar="DIR", help="folder for the runs and envelope.json (default "
                                                 "./softseg-out/envelope/)")
    _fmu_option(en)
    _workspace_option(en)
    en.set_defaults(func=_envelope)

    pl = _cmd(sub, "plot", "draw a trace.csv, metrics.json or sweep .jsonl file to a PNG (or a window)",
              "The report's figures for one run or one sweep, drawn from the file (nothing is re-run): a "
              "trace.csv gives theta and its reference, the pressures and the observer's estimate (with the "
              "plate and the pressure limit from the metrics.json beside it); a metrics.json the Table 2 "
              "quantities; a sweep file the NP and MPO distributions.",
              "softseg plot softseg-out/cosim/smcwndos_object/trace.csv --out-file trace.png")
    pl.add_argument("file", help="trace.csv, metrics.json or a sweep .jsonl file")
    pl.add_argument("--out-file", metavar="FILE", help="the image to write (default: FILE with .png, beside it)")
    pl.add_argument("--show", action="store_true", help="open a window instead of writing a file")
    pl.set_defaults(func=_plot)

    rg = _cmd(sub, "rig", "the rig's programs: the low- and high-level Pis, the virtual rig",
              "The programs of the rig's two Raspberry Pis, their status, the link key, identification trials on "
              "the rig, and the virtual rig (the FMU behind an emulated I2C bus and NatNet server).",
              "softseg rig virtual --scenario object --lockstep")
    rsub = rg.add_subparsers(dest="rig_command", required=True, metavar="ACTION")

    def rig_option(p, what: str = "rig.toml") -> None:
        p.add_argument("--rig", metavar="FILE", help=what)
        _old(p, "--config", "--rig", "rig")

    lo = _cmd(rsub, "low", "the low-level Pi: link commands -> DACs, pressures read (fixed rate)",
              "The low-level Pi's program: receives the high level's pressure commands over the authenticated "
              "link, writes the three DACs, reads the pressures, and falls back to the safe output on a watchdog "
              "timeout. Exit 1 after an I2C fault.",
              "softseg rig low --rig rig.toml")
    rig_option(lo)
    lo.add_argument("--telemetry", help="telemetry CSV (default: rig.toml's [telemetry] low; '' for none)")
    lo.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / mlockall / affinity")
    lo.add_argument("--status", help="status file (JSON, rewritten every second) for deploy and rig status")
    lo.set_defaults(func=_rig_low)
    hi = _cmd(rsub, "high", "the high-level Pi: NatNet -> controller -> commands",
              "The high-level Pi's program: motion capture frames in (NatNet), the controller of rig.toml (or "
              "--gains), pressure commands out to the low level, for rig.toml's reference or a scenario's.",
              "softseg rig high --rig rig.toml --gains controller.toml --scenario object")
    rig_option(hi)
    hi.add_argument("--gains", metavar="FILE", help="controller.toml (default: rig.toml's [controller] file)")
    _old(hi, "--controller-file", "--gains", "gains")
    hi.add_argument("--scenario", help="take the reference and duration from a scenario (free, object or TOML)")
    hi.add_argument("--duration-s", type=float, help="run length [s] of controller time")
    _old(hi, "--duration", "--duration-s", "duration_s", type=float)
    hi.add_argument("--telemetry", help="telemetry CSV (default: rig.toml's [telemetry] high; '' for none)")
    hi.add_argument("--time-origin", type=float, help="controller time = frame timestamp - this "
                                                       "(default: the first frame's timestamp)")
    hi.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / mlockall / affinity")
    hi.add_argument("--status", help="status file (JSON, rewritten every second) for deploy and rig status")
    hi.set_defaults(func=_rig_high)
    sf = _cmd(rsub, "safe", "write the safe output to the three DACs once (the low unit's stop action)",
              "Writes rig.toml's safe output (power-down or the p_safe_psi code) to the three DACs once; the "
              "low-level unit runs it after every end of the program. With a broken rig.toml it still tries "
              "the power-down.",
              "softseg rig safe --rig rig.toml")
    rig_option(sf)
    sf.set_defaults(func=_rig_safe)
    st = _cmd(rsub, "status", "per host: the deployed release and controller hash, unit state, timing",
              "Asks each Pi (over ssh, read only) for the deployed release, the controller's SHA-256, the units' "
              "state and the last second of loop timing. Exit 1 when a host cannot be read.",
              "softseg rig status --rig rig.toml --json")
    rig_option(st, "rig.toml ([deploy] says how to reach the Pis)")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.set_defaults(func=_rig_status)
    kg = _cmd(rsub, "keygen", "create the link key file (0600, never overwritten)",
              "Creates the shared key that authenticates the link between the two Pis (mode 0600; an existing "
              "file is never overwritten). Copy it to the other Pi with scp -p.",
              "softseg rig keygen link.key")
    kg.add_argument("file", help="the key file to create")
    kg.set_defaults(func=_rig_keygen)
    ex = _cmd(rsub, "excite", "the high-level Pi plays an identification plan open loop and records the trials",
              "On the high-level Pi: plays the trials of an identification plan open loop (bend limit and "
              "motion-capture timeout of rig.toml's [excite]) and writes the trial files softseg identify --data "
              "reads. Exit 1 when a trial was cut short (kept and flagged).",
              "softseg rig excite --plan plan --rig rig.toml --out data")
    ex.add_argument("--plan", required=True, metavar="DIR", help="plan folder (softseg identify --plan DIR)")
    rig_option(ex, "rig.toml ([excite] bend_limit_deg, rest_s)")
    ex.add_argument("--trials", help="the trials to play, e.g. 1,3,5 (default all)")
    ex.add_argument("--out", metavar="DIR", help="folder for the trial files (default ./softseg-out/excite)")
    ex.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / mlockall")
    ex.set_defaults(func=_rig_excite)
    vr = _cmd(rsub, "virtual", "the FMU as a virtual rig, running the unchanged high and low levels",
              "Runs the segment FMU behind an emulated I2C bus and NatNet server with the unchanged high- and "
              "low-level programs (real time, or --lockstep on one simulated clock); writes trace.csv and "
              "metrics.json. --excite plays an identification plan instead. Uses ./softseg-out/params.toml and "
              "controller.toml when present (and says so). Exit 1 when the run diverged.",
              "softseg rig virtual --scenario object --lockstep --out softseg-out/rig/object")
    vr.add_argument("--scenario", help="free, object or a scenario TOML (with --excite: its [plant] is the truth)")
    vr.add_argument("--excite", metavar="PLAN_DIR", help="play an identification plan open loop (softseg rig "
                    "excite on the FMU, always lockstep) and write the trial files into --out")
    vr.add_argument("--plant", metavar="FILE", help="the true plant: a TOML whose [plant] table (a scenario's, e.g. "
                    "examples/lab_fabric.toml) overrides the scenario's, key by key (with --excite: the hidden "
                    "truth)")
    vr.add_argument("--trials", help="with --excite: the trials to play, e.g. 1,3,5 (default all)")
    vr.add_argument("--duration-s", type=float, help="run length [s] (default: the scenario's)")
    _old(vr, "--duration", "--duration-s", "duration_s", type=float)
    vr.add_argument("--out", metavar="DIR", help="output folder (default ./softseg-out/rig/<scenario>)")
    vr.add_argument("--controller", choices=CONTROLLERS, default="smcwndos",
                    help="the controller the high level runs (default smcwndos)")
    vr.add_argument("--gains", metavar="FILE", help="controller.toml (default: ./softseg-out/controller.toml if "
                                                     "present, else the documented gains)")
    vr.add_argument("--params", metavar="FILE", help="params.toml the gains were designed for: the high level's "
                    "model of the plant (default: ./softseg-out/params.toml if present, else the documented plant)")
    _fmu_option(vr)
    _workspace_option(vr)
    vr.add_argument("--lockstep", action="store_true",
                    help="both programs and the FMU on one simulated clock in this process: faster than real "
                         "time and the same trace for the same seed (docs/rig.md)")
    _add_watch_options(vr, "stream the run")
    vr.set_defaults(func=_rig_virtual)
    wa = _cmd(rsub, "watch", "the live view of the rig in the browser (the high level's [watch] stream)",
              "Listens on rig.toml's [watch] host:port (UDP) for the stream the high level publishes and serves "
              "a page on 127.0.0.1 with the bend angle, reference, pressures and modes of the last window_s "
              "seconds. It only listens: nothing is sent to the rig. Ctrl-C stops it.",
              "softseg rig watch --rig rig.toml --port 5006")
    wa.add_argument("--rig", metavar="FILE", required=True, help="rig.toml ([watch] host, port, rate_hz, window_s)")
    wa.add_argument("--port", type=int, help="the page's TCP port on 127.0.0.1 (default 5006)")
    wa.set_defaults(func=_rig_watch)

    dp = _cmd(sub, "deploy", "bundle, copy, install, restart and verify the controller on the rig's Pis",
              "Checks rig.toml, controller.toml and the link key, probes both Pis over ssh, builds a "
              "content-addressed bundle, copies and installs it, restarts the units and waits until each Pi "
              "reports the controller's SHA-256 and healthy timing; rolls back on failure. Exit 1 when a step "
              "failed on a host, 2 when an input is bad. --dry-run --offline rehearses it without the Pis.",
              "softseg deploy --gains softseg-out/controller.toml --params softseg-out/params.toml --rig rig.toml "
              "--dry-run --offline")
    dp.add_argument("--gains", metavar="FILE", help="controller.toml (from softseg design)")
    _old(dp, "--controller", "--gains", "gains")
    dp.add_argument("--rig", metavar="FILE", help="rig.toml ([deploy] says how to reach the Pis)")
    dp.add_argument("--params", metavar="FILE", help="params.toml the controller was designed for (the high "
                    "level's nominal plant; required when controller.toml names one)")
    dp.add_argument("--dry-run", action="store_true",
                    help="check, build the bundle and units (in a temporary folder unless --work-dir), probe the "
                         "hosts read only and print the plan; change nothing")
    dp.add_argument("--offline", action="store_true",
                    help="with --dry-run: contact no host (no ssh, no rsync): rehearse without the Pis")
    dp.add_argument("--work-dir", metavar="DIR", help="bundles and logs (default ./softseg-out/deploy)")
    dp.set_defaults(func=_deploy)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # the CLI's FMU cache is the workspace (the library's is the user cache folder); restored for in-process calls
    saved = os.environ.get("SOFTSEG_FMU_DIR")
    if saved is None:
        os.environ["SOFTSEG_FMU_DIR"] = str(Path.cwd() / WORKSPACE)
    try:
        _check_flags(args)   # before the command reads or writes anything
        return args.func(args)
    except SoftsegError as exc:
        print(f"softseg: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if saved is None:
            os.environ.pop("SOFTSEG_FMU_DIR", None)


if __name__ == "__main__":
    sys.exit(main())
