"""The ``softseg`` command: a thin shell over the library functions.

Every subcommand calls one library function that notebooks can call too;
failures the user can fix are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from softseg import SoftsegError, __version__

__all__ = ["main", "build_parser"]


def _fmu_build(args) -> int:
    from softseg.plant_fmu.build import build_fmu

    r = build_fmu(args.out, fmi_version=args.fmi_version, force=args.force)
    state = "built" if r.rebuilt else "up to date (sources unchanged)"
    print(f"{r.path}: FMI {r.fmi_version}.0 ME+CS FMU {state}; sha256 {r.sha256}")
    return 0


def _fmu_check(args) -> int:
    from softseg.plant_fmu.check import check_fmu

    report = check_fmu(args.file, run_seconds=args.run_seconds)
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
    from softseg.plant_fmu.free_response import free_response

    if args.fmu:
        fmu = args.fmu
    else:
        built = build_fmu(None, fmi_version=2)
        print(f"FMU: {built.path} ({'built' if built.rebuilt else 'cached'}, sha256 {built.sha256[:16]})")
        fmu = built.path
    r = free_response(fmu, theta0_deg=args.theta0_deg, stop_time_s=args.stop_time_s, step_s=args.step_s)
    print(r.summary())
    return 0


def _cosim(args) -> int:
    from softseg.design.cosim import run_cosim, run_table
    from softseg.design.metrics import metrics_table

    if args.all:
        if args.controller or args.scenario or args.observer_input:
            raise SoftsegError("--all runs every controller on both scenarios: drop --controller/--scenario")
        rows = run_table(args.out, gains=args.gains, fmu=args.fmu, progress=print, params=args.params)
        print()
        print(metrics_table(rows))
        diverged = [r for r in rows if r["metrics"]["status"] != "ok"]
        for r in diverged:
            print(f"DIVERGED: {r['controller']} on {r['scenario']}: {r['metrics']['diverged_reason']}")
        if diverged:
            print(f"softseg: {len(diverged)} of {len(rows)} runs diverged", file=sys.stderr)
            return 1
        return 0
    if not (args.controller and args.scenario):
        raise SoftsegError("cosim needs --controller and --scenario (or --all)")
    result, folder = run_cosim(args.controller, args.scenario, args.gains, args.out, fmu=args.fmu,
                               observer_input=args.observer_input, params=args.params)
    m = result.metrics
    print(f"{args.controller} on {result.scenario.name}: wrote {folder / 'trace.csv'} and {folder / 'metrics.json'}")
    print(metrics_table([{"controller": args.controller, "scenario": result.scenario.name, "metrics": m}]))
    if result.status != "ok":
        print(f"DIVERGED: {args.controller} on {result.scenario.name}: {result.diverged_reason}")
        return 1
    return 0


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
    return truth


def _identify(args) -> int:
    from softseg.design import excitation, identification

    modes = [bool(args.plan), bool(args.data), bool(args.synthetic)]
    if sum(modes) != 1:
        raise SoftsegError("identify needs exactly one of --plan DIR, --data DIR or --synthetic")
    params = identification.load_params(args.params)[0] if args.params else None
    if args.plan:
        out = excitation.write_plan(args.plan, kind=args.kind, n_trials=args.trials, duration_s=args.duration_s,
                                    seed=args.seed, params=params, overwrite=args.overwrite)
        plan = excitation.load_plan(out)
        print(f"wrote the {args.kind} excitation plan ({args.trials} trials of {args.duration_s:g} s) to {out}")
        print(plan.coverage().text)
        return 0
    out = Path(args.out) if args.out else Path.cwd() / "softseg-out" / "params.toml"
    if args.data:
        trials = identification.load_trials(args.data, allow_cut=args.allow_cut)
    else:
        plan = excitation.make_plan(args.kind, n_trials=args.trials, duration_s=args.duration_s, seed=args.seed,
                                    params=params)
        trials = identification.synthetic_trials(plan, _parse_truth(args.truth), noise_deg=args.noise_deg,
                                                 seed=args.seed, fmu=args.fmu)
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

    from softseg.design.tuning import DesignInfeasibleError, design_gains, load_spec, write_controller
    from softseg.realtime.gains import Bounds

    spec = load_spec(args.spec)
    nominal, bounds = None, None
    if args.params:
        from softseg.design.identification import load_params

        nominal, b = load_params(args.params)
        bounds = Bounds(**b)
    out = Path(args.out) if args.out else Path.cwd() / "softseg-out" / "controller.toml"
    try:
        result = design_gains(spec, nominal, bounds, fmu=args.fmu, verify=not args.no_verify, progress=print)
    except DesignInfeasibleError as exc:  # a failed check, not bad input: exit 1, nothing written
        print(f"softseg: design failed: {exc}", file=sys.stderr)
        return 1
    print(result.table())
    g = result.gains
    print(f"chosen: lambda = {g.smcwndos.lambda_s:g} 1/s, k_sf = {g.smcwndos.k_sf:g} 1/s, eta = {g.smcwndos.eta:g} "
          f"rad/s2, mu = {g.smcwndos.mu:g} rad/s, k_w = {g.smcwndos.k_w:g} 1/s; e_th = {g.modes.e_th_deg:g} deg, "
          f"delta_th1 = {g.modes.delta_th1_nm:g} N.m, delta_th2 = {g.modes.delta_th2_nm:g} N.m")
    e = result.eta_check
    print(f"eta = {e['eta']:.4g} rad/s2 against the corrected eq 14 bound along the reference "
          f"(max {e['eq14_bound_max']:.4g}): {'covers it' if e['covers_bound'] else 'the observer carries the rest'}")
    bad = result.failures
    if result.verification:
        print(f"verification (object scenario): {len(result.verification) - len(bad)} runs ok, {len(bad)} failed"
              + "".join(f"\n  FAILED: {r['controller']} at {r['plant']}: {r['status']} ({r.get('error')})"
                        for r in bad))
    if bad and not args.allow_partial:
        first = bad[0]
        print(f"softseg: verification failed: {first['controller']} at corner {first['plant']}: {first['status']} "
              f"({first.get('error')}); wrote nothing (--allow-partial writes the gains with a [verification] "
              "table)", file=sys.stderr)
        return 1
    write_controller(out, result, args.params)
    print(f"wrote {out} in {result.elapsed_s:.1f} s" + (" (FAILED verification: see its [verification] table)"
                                                         if bad else ""))
    if args.margins_json:
        Path(args.margins_json).write_text(json.dumps(result.as_dict(), indent=2, default=str) + "\n")
        print(f"wrote {args.margins_json}")
    if bad:  # --allow-partial keeps the file, not the verdict
        print(f"softseg: verification failed at {len(bad)} run(s); the gains were written as asked "
              "(--allow-partial)", file=sys.stderr)
        return 1
    return 0


def _report(args) -> int:
    from softseg.reports.report import build_report

    r = build_report(args.out, params=args.params, data=args.data, quick=args.quick, progress=print, fmu=args.fmu,
                     seed=args.seed)
    print(f"report: {r.pdf} ({r.n_pages} pages)")
    print(f"figures: {len(r.pngs)} PNG files beside it, e.g. {r.pngs[0]}")
    print("tables: " + ", ".join(str(p) for p in r.csvs))
    print(f"metrics: {r.metrics_json}; params: {r.params_toml}; gains: {r.controller_toml}")
    return 0


#: The longest run ``--duration`` may ask for [s] (a day; rig.toml's [reference] duration_s has the same bound).
MAX_RUN_S = 86400.0


def _run_seconds(value: float | None, flag: str = "--duration") -> float | None:
    """``--duration`` checked before anything starts or is written: finite, > 0, at most :data:`MAX_RUN_S`."""
    if value is not None and not (math.isfinite(value) and 0.0 < value <= MAX_RUN_S):
        raise SoftsegError(f"{flag} {value!r}: must be a number of seconds > 0 and at most {MAX_RUN_S:g}")
    return value


class _rig_errors:
    """Key file, telemetry, bus and NatNet set-up failures as one-line SoftsegErrors."""

    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        from softseg.realtime.link import LinkError
        from softseg.realtime.telemetry import TelemetryError

        if exc is None:
            return False
        if isinstance(exc, LinkError | TelemetryError | TimeoutError):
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

    cfg = load_rig_config(args.config)
    with _rig_errors():
        stats = run_low(cfg, telemetry_path=args.telemetry, realtime=not args.no_realtime, status_path=args.status)
    print(json.dumps(stats, indent=2, default=str))
    return 1 if stats["i2c_fault"] else 0


def _rig_high(args) -> int:
    import json

    from softseg.realtime.highlevel import reference_from_toml, run_high
    from softseg.realtime.rigconfig import load_rig_config

    _run_seconds(args.duration)
    cfg = load_rig_config(args.config)
    ref, dur = (None, None)
    if args.scenario:
        ref, dur = reference_from_toml(args.scenario)
    if args.duration is not None:
        dur = args.duration
    with _rig_errors():
        stats = run_high(cfg, args.controller_file, reference=ref, duration_s=dur, telemetry_path=args.telemetry,
                         time_origin=args.time_origin, realtime=not args.no_realtime, status_path=args.status)
    print(json.dumps(stats, indent=2, default=str))
    return 0


def _rig_safe(args) -> int:
    from softseg.realtime.i2c import I2CFault
    from softseg.realtime.lowlevel import power_down_from_raw, write_safe_output
    from softseg.realtime.rigconfig import load_rig_config

    try:
        cfg = load_rig_config(args.config)
    except SoftsegError as e:   # the unit's stop action: reach a safe output whenever one can be reached
        raise SoftsegError(f"{e}; {power_down_from_raw(args.config)}") from None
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

    from softseg.realtime.deploy.rigstatus import rig_status

    st = rig_status(args.rig)
    print(json.dumps(st.as_dict(), indent=2, default=str) if args.json else st.format())
    return 0 if not st.errors else 1


def _deploy(args) -> int:
    from softseg.realtime.deploy.remote import DeployError
    from softseg.realtime.deploy.steps import deploy

    try:
        res = deploy(args.rig, args.controller, params_path=args.params, dry_run=args.dry_run,
                     offline=args.offline, work_dir=args.work_dir, say=lambda line: print(line, flush=True))
    except DeployError as e:
        print(f"softseg: error: {e}", file=sys.stderr)
        return 2 if e.step == "check" else 1
    print(res.format())
    return 0


def _rig_keygen(args) -> int:
    from softseg.realtime.link import LinkError, create_key_file

    try:
        print(f"wrote {create_key_file(args.file)} (mode 0600); copy it to the other Pi with scp -p")
    except LinkError as e:
        raise SoftsegError(str(e)) from None
    return 0


def _rig_excite(args) -> int:
    import json

    from softseg.realtime.excite import run_excite
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(args.config)
    out = Path(args.out) if args.out else Path.cwd() / "softseg-out" / "excite"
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
    from softseg.design.lockstep import read_plant_file, run_lockstep_excite
    from softseg.design.scenario import load_scenario

    if args.plant and args.scenario:
        raise SoftsegError("rig virtual --excite: give --plant FILE or --scenario FILE (its [plant]), not both")
    plant = read_plant_file(args.plant) if args.plant else (
        load_scenario(args.scenario).plant.as_dict() if args.scenario else {})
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
        from softseg.design.lockstep import run_lockstep_rig as run
    else:
        from softseg.design.virtual_rig import run_virtual_rig as run

    _run_seconds(args.duration)   # before any file of the run is written
    res = run(args.scenario, duration_s=args.duration, out_dir=args.out, controller=args.controller,
              gains=args.gains, fmu=args.fmu, progress=print, params=args.params)
    m = res["metrics"]
    kind = "lockstep virtual rig" if args.lockstep else "virtual rig"
    print(f"{kind} on {res['scenario']}: wrote {res['trace']} and {res['metrics_json']}; "
          f"rmse {m.get('rmse_deg', float('nan')):.3f} deg")
    if m.get("status", "ok") != "ok":
        print(f"DIVERGED: {res['scenario']}: {m['diverged_reason']}")
        return 1
    return 0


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
        print(summarize(args.summary).format())
        return 0
    if not (args.controller and args.scenario):
        raise SoftsegError("sweep needs --controller and --scenario (or --summary FILE)")
    workers = 0 if args.serial else args.workers
    if args.serial and args.workers not in (None, 0):
        raise SoftsegError("--serial runs in this process: drop --workers")
    try:
        r = run_sweep(args.controller, args.scenario, args.out, samples=args.samples, corners=args.corners,
                      seed=args.seed, gains=args.gains, params=args.params, observer_input=args.observer_input,
                      workers=workers, scheduler=args.scheduler, fmu=args.fmu, batch_size=args.batch_size,
                      progress=not args.quiet)
    except KeyboardInterrupt:
        print("softseg: interrupted; the finished samples are in the file: run the same command to continue",
              file=sys.stderr)
        return 130
    print(r.format())
    print()
    print(summarize(r.path).format())
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="softseg", description="Design tool for pneumatic fabric soft-arm segments.")
    ap.add_argument("--version", action="version", version=f"softseg {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fmu = sub.add_parser("fmu", help="build, check or regenerate the segment FMU")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    b = fsub.add_parser("build", help="build the ME+CS FMU from C source (skipped when up to date)")
    b.add_argument("--out", help="FMU file to write (default ./softseg-out/softseg_segment[_fmi3].fmu)")
    b.add_argument("--fmi-version", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    b.add_argument("--force", action="store_true", help="rebuild even when the sources are unchanged")
    b.set_defaults(func=_fmu_build)
    c = fsub.add_parser("check", help="validate an FMU, list its symbols, run a short free response")
    c.add_argument("file", help="the .fmu file")
    c.add_argument("--run-seconds", type=float, default=2.0, help="free-response length [s] (0 = skip)")
    c.set_defaults(func=_fmu_check)
    g = fsub.add_parser("generate", help="regenerate the C and Python code from the symbolic model "
                                         "(source checkout with sympy)")
    g.add_argument("--check", action="store_true", help="only list stale generated files")
    g.set_defaults(func=_fmu_generate)

    idp = sub.add_parser("identify", help="grey-box identification of k, d, alpha (eq 21 sum of sines)")
    idp.add_argument("--plan", metavar="DIR", help="write the excitation files for the rig into DIR")
    idp.add_argument("--data", metavar="DIR", help="identify from the rig's telemetry CSV files in DIR")
    idp.add_argument("--synthetic", action="store_true", help="identify from synthetic trials run on the FMU")
    idp.add_argument("--allow-cut", action="store_true", help="with --data: use trials that excite.toml flags as "
                                                               "cut short (bend limit, motion capture lost)")
    idp.add_argument("--truth", help="synthetic truth, e.g. k=0.6,d=1.0,alpha=0.024 (default: the documented plant)")
    idp.add_argument("--noise-deg", type=float, default=0.0, help="synthetic motion-capture noise [deg]")
    idp.add_argument("--kind", choices=("draft", "coverage"), default="draft",
                     help="excitation: the draft's eq 21, or one covering the controller's range")
    idp.add_argument("--trials", type=int, default=9, help="number of trials (default 9)")
    idp.add_argument("--duration-s", type=float, default=60.0, help="trial length [s] (default 60)")
    idp.add_argument("--seed", type=int, default=0, help="phases and noise seed (default 0)")
    idp.add_argument("--params", help="known plant (geometry, masses, psi) from a params.toml")
    idp.add_argument("--out", help="params.toml to write (default ./softseg-out/params.toml)")
    idp.add_argument("--fmu", help="FMU for synthetic trials (default: build ./softseg-out/softseg_segment.fmu)")
    idp.add_argument("--overwrite", action="store_true", help="with --plan: replace an existing folder")
    idp.add_argument("--allow-poor-fit", action="store_true",
                     help="write params.toml even when an estimate ends on the search box bound or a trial's NRMSE "
                          "is above 0.2 (otherwise exit 1)")
    idp.set_defaults(func=_identify)

    de = sub.add_parser("design", help="choose SMCNDO/SMCWNDOS gains with margins at every corner of the box")
    de.add_argument("--params", help="params.toml from softseg identify (default: the documented plant, draft bounds)")
    de.add_argument("--spec", help="spec TOML: phase_margin_deg, gain_margin_db, delay_margin_periods, angles_deg")
    de.add_argument("--out", help="controller.toml to write (default ./softseg-out/controller.toml)")
    de.add_argument("--margins-json", help="also write the margins and the verification table as JSON")
    de.add_argument("--fmu", help="FMU for the free-motion thresholds and the verification")
    de.add_argument("--no-verify", action="store_true", help="skip the co-simulated verification at the corners")
    de.add_argument("--allow-partial", action="store_true",
                    help="write controller.toml even when the verification fails (with a [verification] table "
                         "listing the failures); the exit status is still 1")
    de.set_defaults(func=_design)

    cs = sub.add_parser("cosim", help="co-simulate a controller against the FMU on a scenario")
    cs.add_argument("--controller", choices=("smc", "smcndo", "smcwndos"), help="the controller")
    cs.add_argument("--scenario", help="free, object, or a scenario TOML file")
    cs.add_argument("--gains", help="controller.toml (default: the documented hand-tuned set)")
    cs.add_argument("--params", help="params.toml: the controller's nominal model (default: the documented plant)")
    cs.add_argument("--observer-input", choices=("commanded", "applied"),
                    help="SMCNDO/SMCWNDOS observer input: commanded (the draft) or applied (saturation-aware)")
    cs.add_argument("--out", help="output folder (default ./softseg-out/cosim/...)")
    cs.add_argument("--fmu", help="use this FMU instead of building ./softseg-out/softseg_segment.fmu")
    cs.add_argument("--all", action="store_true", help="every controller on both scenarios: the Table 2 analogue")
    cs.set_defaults(func=_cosim)

    fr = sub.add_parser("free-response", help="build the FMU and print a free-response summary")
    fr.add_argument("--fmu", help="use this FMU instead of building ./softseg-out/softseg_segment.fmu")
    fr.add_argument("--theta0-deg", type=float, default=10.0, help="initial bend [deg] (default 10)")
    fr.add_argument("--stop-time-s", type=float, default=5.0, help="duration [s] (default 5)")
    fr.add_argument("--step-s", type=float, default=0.01, help="communication step [s] (default 0.01)")
    fr.set_defaults(func=_free_response)

    rp = sub.add_parser("report", help="run the pipeline and write a PDF report (with PNGs, CSVs, metrics.json)")
    rp.add_argument("--params", metavar="FILE", help="params.toml: the known plant (default: the documented plant)")
    rp.add_argument("--data", metavar="DIR", help="identify from the rig's telemetry in DIR (default: synthetic)")
    rp.add_argument("--out", default=None, help="the PDF to write (default ./softseg-out/report.pdf)")
    rp.add_argument("--quick", action="store_true", help="fewer, shorter synthetic trials and robustness samples")
    rp.add_argument("--seed", type=int, default=0, help="excitation, noise and robustness seed (default 0)")
    rp.add_argument("--fmu", help="use this FMU instead of building ./softseg-out/softseg_segment.fmu")
    rp.set_defaults(func=_report)

    sw = sub.add_parser("sweep", help="run a scenario on plants drawn from the uncertainty box (Dask), "
                                      "or summarise a sweep file")
    sw.add_argument("--controller", help="smc, smcndo or smcwndos")
    sw.add_argument("--scenario", help="free, object, or a scenario TOML file")
    sw.add_argument("--gains", help="controller.toml (default: the documented hand-tuned set)")
    sw.add_argument("--params", help="params.toml from softseg identify: the box's centre and bounds "
                                     "(default: the documented plant, the draft's bounds)")
    sw.add_argument("--observer-input", choices=("commanded", "applied"), help="SMCNDO/SMCWNDOS observer input")
    sw.add_argument("--samples", type=int, default=100, help="plants drawn uniformly from the box (default 100)")
    sw.add_argument("--corners", action="store_true", help="also the box's 8 corners")
    sw.add_argument("--seed", type=int, default=0, help="seed of the draw (default 0)")
    sw.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core; 0 = serial)")
    sw.add_argument("--serial", action="store_true", help="run in this process, without Dask")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    sw.add_argument("--batch-size", type=int, help="runs per Dask task (default: guided, up to 16)")
    sw.add_argument("--out", help="JSON-lines file, resumed if it exists (default ./softseg-out/sweep/...)")
    sw.add_argument("--fmu", help="use this FMU instead of building ./softseg-out/softseg_segment.fmu")
    sw.add_argument("--quiet", action="store_true", help="no progress line")
    sw.add_argument("--summary", metavar="FILE", help="print percentiles and the worst case per metric of FILE")
    sw.add_argument("--repair", metavar="FILE", help="keep FILE's valid records; move every other line to "
                                                     "FILE.rejected (nothing is deleted)")
    sw.set_defaults(func=_sweep)

    rg = sub.add_parser("rig", help="the rig's programs: the low- and high-level Pis, the virtual rig")
    rsub = rg.add_subparsers(dest="rig_command", required=True, metavar="ACTION")
    lo = rsub.add_parser("low", help="the low-level Pi: link commands -> DACs, pressures read (fixed rate)")
    lo.add_argument("--config", required=True, help="rig.toml")
    lo.add_argument("--telemetry", help="telemetry CSV (default: rig.toml's [telemetry] low; '' for none)")
    lo.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / mlockall / affinity")
    lo.add_argument("--status", help="status file (JSON, rewritten every second) for deploy and rig status")
    lo.set_defaults(func=_rig_low)
    hi = rsub.add_parser("high", help="the high-level Pi: NatNet -> controller -> commands")
    hi.add_argument("--config", required=True, help="rig.toml")
    hi.add_argument("--controller-file", help="controller.toml (default: rig.toml's [controller] file)")
    hi.add_argument("--scenario", help="take the reference and duration from a scenario (free, object or TOML)")
    hi.add_argument("--duration", type=float, help="run length [s] of controller time")
    hi.add_argument("--telemetry", help="telemetry CSV (default: rig.toml's [telemetry] high; '' for none)")
    hi.add_argument("--time-origin", type=float, help="controller time = frame timestamp - this "
                                                       "(default: the first frame's timestamp)")
    hi.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / mlockall / affinity")
    hi.add_argument("--status", help="status file (JSON, rewritten every second) for deploy and rig status")
    hi.set_defaults(func=_rig_high)
    sf = rsub.add_parser("safe", help="write the safe output to the three DACs once (the low unit's stop action)")
    sf.add_argument("--config", required=True, help="rig.toml")
    sf.set_defaults(func=_rig_safe)
    st = rsub.add_parser("status", help="per host: the deployed release and controller hash, unit state, timing")
    st.add_argument("--rig", required=True, help="rig.toml")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.set_defaults(func=_rig_status)
    kg = rsub.add_parser("keygen", help="create the link key file (0600, never overwritten)")
    kg.add_argument("file", help="the key file to create")
    kg.set_defaults(func=_rig_keygen)
    ex = rsub.add_parser("excite", help="the high-level Pi plays an identification plan open loop and records "
                                        "the trials for softseg identify --data")
    ex.add_argument("--plan", required=True, help="plan folder (softseg identify --plan DIR)")
    ex.add_argument("--config", required=True, help="rig.toml ([excite] bend_limit_deg, rest_s)")
    ex.add_argument("--trials", help="the trials to play, e.g. 1,3,5 (default all)")
    ex.add_argument("--out", help="folder for the trial files (default ./softseg-out/excite)")
    ex.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO / mlockall")
    ex.set_defaults(func=_rig_excite)
    vr = rsub.add_parser("virtual", help="the FMU as a virtual rig, running the unchanged high and low levels")
    vr.add_argument("--scenario", help="free, object or a scenario TOML (with --excite: its [plant] is the truth)")
    vr.add_argument("--excite", metavar="PLAN_DIR", help="play an identification plan open loop (softseg rig "
                    "excite on the FMU, always lockstep) and write the trial files into --out")
    vr.add_argument("--plant", metavar="FILE", help="with --excite: a TOML whose [plant] table (k, d, alpha) "
                    "sets the hidden truth")
    vr.add_argument("--trials", help="with --excite: the trials to play, e.g. 1,3,5 (default all)")
    vr.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    vr.add_argument("--out", help="output folder (default ./softseg-out/rig/<scenario>)")
    vr.add_argument("--controller", choices=("smc", "smcndo", "smcwndos"), default="smcwndos")
    vr.add_argument("--gains", help="controller.toml (default: the documented gains)")
    vr.add_argument("--params", help="params.toml the gains were designed for: the high level's model of the "
                                     "plant (default: the documented plant)")
    vr.add_argument("--fmu", help="use this FMU instead of building ./softseg-out/softseg_segment.fmu")
    vr.add_argument("--lockstep", action="store_true",
                    help="both programs and the FMU on one simulated clock in this process: faster than real "
                         "time and the same trace for the same seed (docs/rig.md)")
    vr.set_defaults(func=_rig_virtual)

    dp = sub.add_parser("deploy", help="bundle, copy, install, restart and verify the controller on the rig's Pis")
    dp.add_argument("--controller", required=True, help="controller.toml (from softseg design)")
    dp.add_argument("--rig", required=True, help="rig.toml ([deploy] says how to reach the Pis)")
    dp.add_argument("--params", help="params.toml the controller was designed for (the high level's nominal "
                                     "plant; required when controller.toml names one)")
    dp.add_argument("--dry-run", action="store_true",
                    help="check, build the bundle and units (in a temporary folder unless --work-dir), probe the "
                         "hosts read only and print the plan; change nothing")
    dp.add_argument("--offline", action="store_true",
                    help="with --dry-run: contact no host (no ssh, no rsync): rehearse without the Pis")
    dp.add_argument("--work-dir", help="bundles and logs (default ./softseg-out/deploy)")
    dp.set_defaults(func=_deploy)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except SoftsegError as exc:
        print(f"softseg: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
