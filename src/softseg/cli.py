"""The ``softseg`` command: argument parsing, then one :mod:`softseg.workflows` call per command, whose keywords
are the options (same names, dashes as underscores, same defaults: tests/cli/test_cli_api_parity.py); shared options
are defined once (:data:`OPTIONS`), the old spellings in one table (``softseg.workflows.workspace.DEPRECATED``).
The grammar, exit status and old spellings: README, "The command line"; the layers: docs/architecture.md.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from softseg import SoftsegError, __version__
from softseg.workflows import accel, cosim, design, fmu, identify, plot, report, rig, sweep
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import DEPRECATED, FLAG_RANGES, WORKSPACE
from softseg.workflows.workspace import WARNED as _warned  # noqa: F401 (the tests reset it per call)

__all__ = ["main", "build_parser", "WORKSPACE", "FLAG_RANGES", "OPTIONS"]

_GAINS = "controller.toml (default: ./softseg-out/controller.toml if present, else the documented hand-tuned set)"
_TRUE = "the true plant: a TOML whose [plant] table (a scenario's, e.g. examples/lab_fabric.toml) overrides the " \
        "scenario's, key by key"
_RT = "do not ask for SCHED_FIFO / mlockall / affinity"
_STATUS = "status file (JSON, rewritten every second) for deploy and rig status"

#: The options several commands share: keyword -> add_argument's keywords (a command's own help text wins).
OPTIONS: dict[str, dict] = {
    "rig": {"metavar": "FILE", "help": "rig.toml"}, "gains": {"metavar": "FILE", "help": _GAINS},
    "params": {"metavar": "FILE"}, "plant": {"metavar": "FILE", "help": _TRUE}, "out": {"metavar": "DIR"},
    "box": {"metavar": "identified|draft|FILE"}, "out_file": {"metavar": "FILE"}, "workers": {"type": int},
    "overwrite": {"action": "store_true"}, "duration_s": {"type": float}, "scenario": {},
    "seed": {"type": int, "default": 0}, "trials": {}, "telemetry": {}, "status": {"help": _STATUS},
    "no_realtime": {"action": "store_true", "help": _RT}, "envelope": {"metavar": "FILE"},
    "fmu": {"metavar": "FILE", "help": "use this FMU instead of building ./softseg-out/softseg_segment.fmu"},
    "no_workspace": {"action": "store_true",
                     "help": "do not pick up ./softseg-out/params.toml and controller.toml for --params/--gains"},
}


class _Deprecated(argparse.Action):
    """An old spelling kept for one release: stores into the new option's ``dest`` and says so on stderr."""

    def __init__(self, option_strings, dest, new: str, fixed=None, **kw):
        self.new, self.fixed = new, fixed
        if fixed is not None:
            kw["nargs"] = 0
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        ws.deprecation(option_string, self.new)
        setattr(namespace, self.dest, self.fixed if self.fixed is not None else values)


def _old_spellings(p, command: str) -> None:
    """The old spellings of ``command`` (DEPRECATED), each storing into its new option's ``dest``."""
    for (cmd, old), (new, _removed_in) in DEPRECATED.items():
        if cmd != command:
            continue
        flag, _, value = new.partition(" ")
        action = next(a for a in p._actions if flag in a.option_strings)  # noqa: SLF001 (argparse's)
        if value:    # --serial: --workers 0
            fixed = action.type(value)
        else:
            fixed = True if isinstance(action, argparse._StoreTrueAction) else None  # noqa: SLF001
        kw = {"type": action.type} if fixed is None and action.type else {}
        p.add_argument(old, action=_Deprecated, new=new, dest=action.dest, fixed=fixed, **kw)


def _opt(p, *names: str, **kw) -> None:
    """Add ``--name`` (dashes for underscores) for each name with :data:`OPTIONS`'s settings, ``kw`` over them; a
    last argument with a space is the help text (``_opt(p, "out", "output folder")``)."""
    if " " in names[-1]:
        names, kw["help"] = names[:-1], names[-1]
    for name in names:
        p.add_argument("--" + name.replace("_", "-"), **{**OPTIONS.get(name, {}), **kw})


def _cmd(sub, name: str, summary: str, description: str, example: str, run=None) -> argparse.ArgumentParser:
    """A subcommand with a one-line summary (the parent's list), a paragraph and an example (its --help)."""
    p = sub.add_parser(name, help=summary, description=description, epilog="example:\n  " + example,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    if run is not None:
        p.set_defaults(func=run)
    return p


def _watch(p, what: str) -> None:
    p.add_argument("--watch", action="store_true", help=f"{what} on the live page (Bokeh) on 127.0.0.1")
    p.add_argument("--port", type=int, help="with --watch: the page's TCP port (default 5006)")
    p.add_argument("--speed", type=float, default=1.0, help="with --watch: times real time (default 1)")


def build_parser() -> argparse.ArgumentParser:
    controllers = ws.controller_names()
    ap = argparse.ArgumentParser(prog="softseg", description="Design tool for pneumatic fabric soft-arm segments.",
                                 epilog="exit status: 0 success, 1 a check or verification failed, 2 bad input or "
                                        "usage. Outputs go where --out/--out-file say, else under ./softseg-out/.")
    ap.add_argument("--version", action="version", version=f"softseg {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fm = _cmd(sub, "fmu", "build, check or regenerate the segment FMU",
              "The segment model as a portable FMU (FMI 2.0/3.0, Model Exchange and Co-Simulation): build it from "
              "the C sources, check one, or regenerate the C and Python code from the symbolic model.",
              "softseg fmu build --fmi-version 3 --out build/")
    fsub = fm.add_subparsers(dest="fmu_command", required=True, metavar="ACTION")
    p = _cmd(fsub, "build", "build the ME+CS FMU from C source (skipped when up to date)",
             "Compiles the generated model equations and the FMI glue with the C compiler and packs the FMU "
             "(softseg_segment.fmu, softseg_segment_fmi3.fmu for FMI 3). Nothing is rebuilt while the sources, "
             "flags and compiler are unchanged.",
             "softseg fmu build --out build/            # build/softseg_segment.fmu", fmu.fmu_build)
    _opt(p, "out", "folder for the FMU (default ./softseg-out/)")
    _opt(p, "out_file", "the .fmu file to write instead")
    p.add_argument("--fmi-version", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    _opt(p, "overwrite", "rebuild even when the sources are unchanged")
    p = _cmd(fsub, "check", "validate an FMU, list its symbols, run a short free response",
             "fmpy's validation of the modelDescription, the binary's exported and undefined symbols (libc and "
             "libm only), and a short free response compared with the Python model. Exit 1 when a check fails.",
             "softseg fmu check softseg-out/softseg_segment.fmu --duration-s 1", fmu.fmu_check)
    p.add_argument("file", nargs="?", help="the .fmu file (default ./softseg-out/softseg_segment.fmu)")
    _opt(p, "duration_s", "free-response length [s] (0 = skip; default 2)", default=2.0)
    p = _cmd(fsub, "generate", "regenerate the C and Python code from the symbolic model (source checkout, sympy)",
             "Writes the generated model files (C equations, model config, Python scalar and numpy modules) from "
             "symbolic.py and variables.py. With --check only lists the stale ones (exit 1 if any) and otherwise "
             "says they are up to date.", "softseg fmu generate --check", fmu.fmu_generate)
    p.add_argument("--check", action="store_true", help="only list stale generated files (exit 1 if any)")

    p = _cmd(sub, "identify", "grey-box identification of k, d, alpha (eq 21 sum of sines)",
             "Three steps of the lab procedure: --plan DIR writes the excitation trials for the rig; --data DIR "
             "identifies k, d and alpha (with bounds) from the rig's recorded trials; --synthetic does the same on "
             "trials run on the FMU. Writes params.toml (exit 1 when an estimate ends on the search bound or a fit "
             "is poor).", "softseg identify --synthetic --noise-deg 0.03 --out softseg-out/", identify.identify)
    p.add_argument("--plan", metavar="DIR", help="write the excitation files for the rig into DIR")
    p.add_argument("--data", metavar="DIR", help="identify from the rig's telemetry CSV files in DIR")
    p.add_argument("--synthetic", action="store_true", help="identify from synthetic trials run on the FMU")
    p.add_argument("--allow-cut", action="store_true", help="with --data: use trials that excite.toml flags as cut "
                                                             "short (bend limit, motion capture lost)")
    p.add_argument("--truth", help="synthetic truth's k, d, alpha, e.g. k=0.6,d=1.0,alpha=0.024 (default: the "
                                   "documented values, with the plant's fabric effects)")
    _opt(p, "plant", "with --synthetic: the true plant, a TOML whose [plant] table (a scenario's) sets it (default: "
                     "the lab fabric, examples/lab_fabric.toml; an empty [plant] is the reduced model itself)")
    p.add_argument("--noise-deg", type=float, default=None, help="synthetic motion-capture noise [deg] (default: the "
                   "scenarios' sensor, 0.01 deg; docs/design.md 'Sensor model')")
    p.add_argument("--kind", choices=("draft", "coverage"), default="draft",
                   help="excitation: the draft's eq 21, or one covering the controller's range")
    _opt(p, "trials", "number of trials (default 9)", type=int, default=9)
    _opt(p, "duration_s", "trial length [s] (default 60)", default=60.0)
    _opt(p, "seed", "phases and noise seed (default 0)")
    _opt(p, "params", "known plant (geometry, masses, psi) from a params.toml")
    _opt(p, "out", "folder for params.toml (default ./softseg-out/)")
    _opt(p, "out_file", "the params.toml to write instead")
    _opt(p, "fmu")
    _opt(p, "overwrite", "with --plan: replace an existing folder")
    p.add_argument("--allow-poor-fit", action="store_true", help="write params.toml even when an estimate ends on "
                   "the search box bound or a trial's NRMSE is above 0.2 (otherwise exit 1)")

    p = _cmd(sub, "design", "choose SMCNDO/SMCWNDOS gains with margins at every corner of the box",
             "Chooses the gains on python-control loop margins (phase, gain, delay) at every corner of the "
             "uncertainty box and verifies them by co-simulation over it. Uses ./softseg-out/params.toml when "
             "present (and says so). Exit 1 and nothing written when the spec cannot be met or a verification "
             "run does not do its task (the binding criteria are named).",
             "softseg design --params softseg-out/params.toml --out softseg-out/", design.design)
    _opt(p, "params", "params.toml from softseg identify (default: ./softseg-out/params.toml if present, else the "
                      "documented plant)")
    _opt(p, "box", "the uncertainty box: identified (the params.toml's; the default with --params), draft (the "
                   "draft's eq 8; the default without) or a box TOML file")
    p.add_argument("--spec", metavar="FILE", help="spec TOML: margins and acceptance criteria (docs/design.md, "
                   "'Verification')")
    _opt(p, "workers", "Dask worker processes for the verification (default: one per core; 0 = in this process)")
    _opt(p, "out", "folder for controller.toml (default ./softseg-out/)")
    _opt(p, "out_file", "the controller.toml to write instead")
    p.add_argument("--margins-json", metavar="FILE", help="also write the margins and the verification as JSON")
    _opt(p, "fmu", "no_workspace")
    _opt(p, "envelope", "envelope.toml: the operating envelope the thresholds are set from and the gains verified "
                        "over (default: the built-in one, docs/design.md)")
    p.add_argument("--no-verify", action="store_true", help="skip the co-simulated verification at the corners")
    p.add_argument("--allow-partial", action="store_true", help="write controller.toml even when the verification "
                   "fails (with a [verification] table listing the failures); the exit status is still 1")

    p = _cmd(sub, "cosim", "co-simulate a controller against the FMU on a scenario",
             "One closed-loop run of a controller against the segment FMU on a scenario (or, with --all, every "
             "controller on both: the draft's Table 2); writes trace.csv and metrics.json per run. Uses "
             "./softseg-out/params.toml and controller.toml when present (and says so). Exit 1 when a run "
             "diverged.", "softseg cosim --controller smcwndos --scenario object --out softseg-out/cosim/",
             cosim.cosim)
    p.add_argument("--controller", choices=controllers, help="the controller's name")
    _opt(p, "scenario", "free, object, or a scenario TOML file")
    _opt(p, "gains")
    _opt(p, "params", "params.toml: the controller's nominal model (default: ./softseg-out/params.toml if present, "
                      "else the documented plant)")
    p.add_argument("--observer-input", choices=("commanded", "applied"),
                   help="SMCNDO/SMCWNDOS observer input: commanded (the draft) or applied (saturation-aware)")
    _opt(p, "out", "output folder (default ./softseg-out/cosim/...)")
    _opt(p, "fmu", "no_workspace")
    p.add_argument("--all", action="store_true", help="every controller on both scenarios: the Table 2 analogue")
    _opt(p, "plant")
    _watch(p, "then replay the run")

    p = _cmd(sub, "free-response", "build the FMU and print a free-response summary",
             "Builds the FMU (cached under ./softseg-out/) and releases the segment from a bend: prints the time "
             "constant and the largest difference between the FMU and the Python model.",
             "softseg free-response --theta0-deg 15 --duration-s 3", fmu.free_response)
    _opt(p, "fmu")
    p.add_argument("--theta0-deg", type=float, default=10.0, help="initial bend [deg] (default 10)")
    _opt(p, "duration_s", "duration [s] (default 5)", default=5.0)
    p.add_argument("--step-s", type=float, default=0.01, help="communication step [s] (default 0.01)")

    p = _cmd(sub, "report", "run the pipeline and write a PDF report (with PNGs, CSVs, metrics.json)",
             "The whole pipeline on one set of inputs: the FMU, identification (synthetic, or --data), gain "
             "design, the co-simulations, a robustness sample; writes report.pdf with every figure as PNG, the "
             "tables as CSV and the report's own params.toml and controller.toml into its run folder "
             "(default ./softseg-out/report/: a designed ./softseg-out/controller.toml is never overwritten).",
             "softseg report --quick --out softseg-out/report-quick/", report.report)
    _opt(p, "params", "params.toml: the known plant (default: the documented plant)")
    p.add_argument("--data", metavar="DIR", help="identify from the rig's telemetry in DIR (default: synthetic)")
    _opt(p, "out", "the run folder (default ./softseg-out/report/)")
    _opt(p, "out_file", "the PDF to write instead (its files go beside it)")
    p.add_argument("--quick", action="store_true", help="fewer, shorter synthetic trials and robustness samples")
    _opt(p, "seed", "excitation, noise and robustness seed (default 0)")
    _opt(p, "fmu")
    _opt(p, "box", "the box the design, margins and robustness hold over: the identified plant box (default), the "
                   "draft's eq 8 around the identified nominal, or a box TOML ([box], docs/design.md)",
         default="identified")
    _opt(p, "plant", "the true plant of the synthetic trials: a TOML whose [plant] table sets it (default: the lab "
                     "fabric, examples/lab_fabric.toml)")
    p.add_argument("--html", action="store_true", help="also an interactive, self-contained report.html beside the "
                                                        "PDF")

    p = _cmd(sub, "sweep", "run a scenario on plants drawn from the uncertainty box (Dask), or summarise a sweep",
             "Runs a controller on a scenario at plants drawn uniformly from the uncertainty box (and its "
             "corners), on a Dask LocalCluster or an existing scheduler; one JSON line per run, resumed after an "
             "interruption. --summary FILE prints percentiles and the worst case per metric, --repair FILE moves "
             "bad lines aside. Uses ./softseg-out/params.toml and controller.toml when present (and says so).",
             "softseg sweep --controller smcwndos --scenario object --samples 200 --corners --workers 0", sweep.sweep)
    p.add_argument("--controller", metavar="NAME", help="smc, smcndo or smcwndos")
    _opt(p, "scenario", "free, object, or a scenario TOML file")
    _opt(p, "gains")
    _opt(p, "params", "params.toml from softseg identify: the box's centre and bounds (default: "
                      "./softseg-out/params.toml if present, else the documented plant and the draft's bounds)")
    p.add_argument("--observer-input", choices=("commanded", "applied"), help="SMCNDO/SMCWNDOS observer input")
    _opt(p, "box", "the box the plants are drawn from: the plant box of --params (default with --params), the "
                   "draft's eq 8 (default without; around --params' nominal when given) or a box TOML")
    _opt(p, "plant", _TRUE + "; each sample's k, d, alpha replace its own")
    p.add_argument("--samples", type=int, default=100, help="plants drawn uniformly from the box (default 100)")
    p.add_argument("--corners", action="store_true", help="also the box's 8 corners")
    _opt(p, "seed", "seed of the draw (default 0)")
    _opt(p, "workers", "LocalCluster worker processes (default: one per core; 0 = serial, in this process without "
                       "Dask)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--batch-size", type=int, help="runs per Dask task (default: guided, up to 16)")
    _opt(p, "out", "folder for <controller>_<scenario>.jsonl, resumed if it exists (default ./softseg-out/sweep/)")
    _opt(p, "out_file", "the JSON-lines file instead")
    _opt(p, "fmu", "no_workspace")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--dashboard", action="store_true", help="serve Dask's dashboard on 127.0.0.1 and print its URL")
    p.add_argument("--summary", metavar="FILE", help="print percentiles and the worst case per metric of FILE")
    p.add_argument("--repair", metavar="FILE", help="keep FILE's valid records; move every other line to "
                                                     "FILE.rejected (nothing is deleted)")

    p = _cmd(sub, "envelope", "run the operating envelope (every class of scenarios a lab runs) on the box's plants",
             "Runs SMCWNDOS on every case of the operating envelope (free motion at 0.1-10 deg/s to 5-20 deg, long "
             "holds, plates at 2-16 deg from foam to wood, approaches at 0.05-3 deg/s, a plate touched twice, a "
             "plate that stays while the path retreats, early and late removal) on the box's nominal plant, the lab "
             "fabric and the box's corners, through the sweep library (Dask), and judges every run's task: a table "
             "per class with its worst case, the runs in DIR/<class>/<scenario>.jsonl and DIR/envelope.json. A case a "
             "plant cannot do at all is counted infeasible, apart. Exit 1 when any run did not do its task.",
             "softseg envelope --gains softseg-out/controller.toml --params softseg-out/params.toml --workers 2",
             sweep.envelope)
    _opt(p, "gains")
    _opt(p, "params", "params.toml from softseg identify: the controller's model and the box (default: "
                      "./softseg-out/params.toml if present, else the documented plant)")
    _opt(p, "box", "the box whose plants run: identified (the default with --params), draft (the default without) "
                   "or a box TOML")
    _opt(p, "envelope", "envelope.toml: the classes and their ranges (default: the built-in envelope, "
                        "docs/design.md)")
    _opt(p, "plant", "the unmodelled plant among the true plants: a TOML whose [plant] table sets it (default: the "
                     "lab fabric, examples/lab_fabric.toml)")
    _opt(p, "workers", "LocalCluster worker processes (default: one per core; 0 = in this process without Dask)")
    _opt(p, "out", "folder for the runs and envelope.json (default ./softseg-out/envelope/)")
    _opt(p, "fmu", "no_workspace")

    p = _cmd(sub, "plot", "draw a trace.csv, metrics.json or sweep .jsonl file to a PNG (or a window)",
             "The report's figures for one run or one sweep, drawn from the file (nothing is re-run): a "
             "trace.csv gives theta and its reference, the pressures and the observer's estimate (with the "
             "plate and the pressure limit from the metrics.json beside it); a metrics.json the Table 2 "
             "quantities; a sweep file the NP and MPO distributions.",
             "softseg plot softseg-out/cosim/smcwndos_object/trace.csv --out-file trace.png", plot.plot)
    p.add_argument("file", help="trace.csv, metrics.json or a sweep .jsonl file")
    _opt(p, "out_file", "the image to write (default: FILE with .png, beside it)")
    p.add_argument("--show", action="store_true", help="open a window instead of writing a file")

    _rig_commands(sub, controllers)

    p = _cmd(sub, "deploy", "bundle, copy, install, restart and verify the controller on the rig's Pis",
             "Checks rig.toml, controller.toml and the link key, probes both Pis over ssh, builds a "
             "content-addressed bundle, copies and installs it, restarts the units and waits until each Pi "
             "reports the controller's SHA-256 and healthy timing; rolls back on failure. Exit 1 when a step "
             "failed on a host, 2 when an input is bad. --dry-run --offline rehearses it without the Pis.",
             "softseg deploy --gains softseg-out/controller.toml --params softseg-out/params.toml --rig rig.toml "
             "--dry-run --offline", rig.deploy)
    _opt(p, "gains", "controller.toml (from softseg design)")
    _opt(p, "rig", "rig.toml ([deploy] says how to reach the Pis)")
    _opt(p, "params", "params.toml the controller was designed for (the high level's nominal plant; required when "
                      "controller.toml names one)")
    p.add_argument("--dry-run", action="store_true", help="check, build the bundle and units (in a temporary folder "
                   "unless --work-dir), probe the hosts read only and print the plan; change nothing")
    p.add_argument("--offline", action="store_true",
                   help="with --dry-run: contact no host (no ssh, no rsync): rehearse without the Pis")
    p.add_argument("--work-dir", metavar="DIR", help="bundles and logs (default ./softseg-out/deploy)")

    p = _cmd(sub, "accel", "compile the controllers' hot path with Cython, or say what is in use",
             "The compiled controllers: the unchanged realtime sources built with Cython into the cache folder "
             "(used from the next import softseg on, when present), or what import softseg loads. Exit 1 when the "
             "build failed (Cython missing, no compiler, a compiler error: the reason on stderr).",
             "softseg accel build")
    asub = p.add_subparsers(dest="accel_command", required=True, metavar="ACTION")
    p = _cmd(asub, "build", "compile the controllers' hot path with Cython into the cache folder",
             "Compiles the controllers, allocation, sensing and reference (the realtime sources as they are, typed "
             "by the .pxd files beside them) with Cython; the next import softseg loads them. Exit 1 when the build "
             "failed.", "softseg accel build --dir /tmp/accel", accel.accel_build)
    p.add_argument("--dir", help="the cache folder to build into (default $SOFTSEG_ACCEL_DIR, else "
                                 "~/.cache/softseg/accel); the finder looks there when the variable names it")
    p.add_argument("--all", action="store_true", help="also compile accel.CANDIDATES (for measuring: such a build "
                                                      "is not loaded)")
    _cmd(asub, "status", "print what is in use (JSON): the build folder, each module compiled or pure",
         "Prints, as JSON, the build folder of the current sources, whether it is built, whether pure Python is "
         "forced, and for each compiled module whether import softseg loads it compiled or pure.",
         "softseg accel status", accel.accel_status)
    for command, parser in _commands(ap):
        _old_spellings(parser, command)
    return ap


def _rig_commands(sub, controllers) -> None:
    p = _cmd(sub, "rig", "the rig's programs: the low- and high-level Pis, the virtual rig",
             "The programs of the rig's two Raspberry Pis, their status, the link key, identification trials on "
             "the rig, and the virtual rig (the FMU behind an emulated I2C bus and NatNet server).",
             "softseg rig virtual --scenario object --lockstep")
    rsub = p.add_subparsers(dest="rig_command", required=True, metavar="ACTION")
    p = _cmd(rsub, "low", "the low-level Pi: link commands -> DACs, pressures read (fixed rate)",
             "The low-level Pi's program: receives the high level's pressure commands over the authenticated "
             "link, writes the three DACs, reads the pressures, and falls back to the safe output on a watchdog "
             "timeout. Exit 1 after an I2C fault.", "softseg rig low --rig rig.toml", rig.rig_low)
    _opt(p, "rig")
    _opt(p, "telemetry", "telemetry CSV (default: rig.toml's [telemetry] low; '' for none)")
    _opt(p, "no_realtime", "status")
    p = _cmd(rsub, "high", "the high-level Pi: NatNet -> controller -> commands",
             "The high-level Pi's program: motion capture frames in (NatNet), the controller of rig.toml (or "
             "--gains), pressure commands out to the low level, for rig.toml's reference or a scenario's.",
             "softseg rig high --rig rig.toml --gains controller.toml --scenario object", rig.rig_high)
    _opt(p, "rig")
    _opt(p, "gains", "controller.toml (default: rig.toml's [controller] file)")
    _opt(p, "scenario", "take the reference and duration from a scenario (free, object or TOML)")
    _opt(p, "duration_s", "run length [s] of controller time")
    _opt(p, "telemetry", "telemetry CSV (default: rig.toml's [telemetry] high; '' for none)")
    p.add_argument("--time-origin", type=float, help="controller time = frame timestamp - this (default: the first "
                                                      "frame's timestamp)")
    _opt(p, "no_realtime", "status")
    p = _cmd(rsub, "safe", "write the safe output to the three DACs once (the low unit's stop action)",
             "Writes rig.toml's safe output (power-down or the p_safe_psi code) to the three DACs once; the "
             "low-level unit runs it after every end of the program. With a broken rig.toml it still tries "
             "the power-down.", "softseg rig safe --rig rig.toml", rig.rig_safe)
    _opt(p, "rig")
    p = _cmd(rsub, "status", "per host: the deployed release and controller hash, unit state, timing",
             "Asks each Pi (over ssh, read only) for the deployed release, the controller's SHA-256, the units' "
             "state and the last second of loop timing. Exit 1 when a host cannot be read.",
             "softseg rig status --rig rig.toml --json", rig.rig_status)
    _opt(p, "rig", "rig.toml ([deploy] says how to reach the Pis)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p = _cmd(rsub, "keygen", "create the link key file (0600, never overwritten)",
             "Creates the shared key that authenticates the link between the two Pis (mode 0600; an existing "
             "file is never overwritten). Copy it to the other Pi with scp -p.", "softseg rig keygen link.key",
             rig.rig_keygen)
    p.add_argument("file", help="the key file to create")
    p = _cmd(rsub, "excite", "the high-level Pi plays an identification plan open loop and records the trials",
             "On the high-level Pi: plays the trials of an identification plan open loop (bend limit and "
             "motion-capture timeout of rig.toml's [excite]) and writes the trial files softseg identify --data "
             "reads. Exit 1 when a trial was cut short (kept and flagged).",
             "softseg rig excite --plan plan --rig rig.toml --out data", rig.rig_excite)
    p.add_argument("--plan", required=True, metavar="DIR", help="plan folder (softseg identify --plan DIR)")
    _opt(p, "rig", "rig.toml ([excite] bend_limit_deg, rest_s)")
    _opt(p, "trials", "the trials to play, e.g. 1,3,5 (default all)")
    _opt(p, "out", "folder for the trial files (default ./softseg-out/excite)")
    _opt(p, "no_realtime", "do not ask for SCHED_FIFO / mlockall")
    p = _cmd(rsub, "virtual", "the FMU as a virtual rig, running the unchanged high and low levels",
             "Runs the segment FMU behind an emulated I2C bus and NatNet server with the unchanged high- and "
             "low-level programs (real time, or --lockstep on one simulated clock); writes trace.csv and "
             "metrics.json. --excite plays an identification plan instead. Uses ./softseg-out/params.toml and "
             "controller.toml when present (and says so). Exit 1 when the run diverged.",
             "softseg rig virtual --scenario object --lockstep --out softseg-out/rig/object", rig.rig_virtual)
    _opt(p, "scenario", "free, object or a scenario TOML (with --excite: its [plant] is the truth)")
    p.add_argument("--excite", metavar="PLAN_DIR", help="play an identification plan open loop (softseg rig excite "
                   "on the FMU, always lockstep) and write the trial files into --out")
    _opt(p, "plant", _TRUE + " (with --excite: the hidden truth)")
    _opt(p, "trials", "with --excite: the trials to play, e.g. 1,3,5 (default all)")
    _opt(p, "duration_s", "run length [s] (default: the scenario's)")
    _opt(p, "out", "output folder (default ./softseg-out/rig/<scenario>)")
    p.add_argument("--controller", choices=controllers, default="smcwndos",
                   help="the controller the high level runs (default smcwndos)")
    _opt(p, "gains", "controller.toml (default: ./softseg-out/controller.toml if present, else the documented gains)")
    _opt(p, "params", "params.toml the gains were designed for: the high level's model of the plant (default: "
                      "./softseg-out/params.toml if present, else the documented plant)")
    _opt(p, "fmu", "no_workspace")
    p.add_argument("--lockstep", action="store_true", help="both programs and the FMU on one simulated clock in this "
                   "process: faster than real time and the same trace for the same seed (docs/rig.md)")
    _watch(p, "stream the run")
    p = _cmd(rsub, "watch", "the live view of the rig in the browser (the high level's [watch] stream)",
             "Listens on rig.toml's [watch] host:port (UDP) for the stream the high level publishes and serves "
             "a page on 127.0.0.1 with the bend angle, reference, pressures and modes of the last window_s "
             "seconds. It only listens: nothing is sent to the rig. Ctrl-C stops it.",
             "softseg rig watch --rig rig.toml --port 5006", rig.rig_watch)
    _opt(p, "rig", "rig.toml ([watch] host, port, rate_hz, window_s)", required=True)
    p.add_argument("--port", type=int, help="the page's TCP port on 127.0.0.1 (default 5006)")


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command, parser) of every subcommand that runs a workflow (``"rig high"``)."""
    if "func" in parser._defaults:  # noqa: SLF001 (argparse's)
        yield " ".join(path), parser
    for action in parser._actions:  # noqa: SLF001
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for name, p in action.choices.items():
                yield from _commands(p, (*path, name))


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    kw = {k: v for k, v in vars(args).items() if k not in ("func", "command") and not k.endswith("_command")}
    command = " ".join(v for k, v in vars(args).items() if k == "command" or k.endswith("_command"))
    # the CLI's FMU cache is the workspace (the library's is the user cache folder); restored for in-process calls
    saved = os.environ.get("SOFTSEG_FMU_DIR")
    if saved is None:
        os.environ["SOFTSEG_FMU_DIR"] = str(Path.cwd() / WORKSPACE)
    try:
        ws.check_flags(command, kw)   # before the command reads or writes anything
        return args.func(**kw).exit_code
    except SoftsegError as exc:
        print(f"softseg: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if saved is None:
            os.environ.pop("SOFTSEG_FMU_DIR", None)


if __name__ == "__main__":
    sys.exit(main())
