"""Cost of one 1 ms co-simulation step of the segment FMU, against the pure-Python model.

Each step does the work of a controller loop: fmi2SetReal of the three pressure
commands, fmi2DoStep(h = 1 ms) and fmi2GetReal of theta and theta_dot.  With the
default h_max_s = 1 ms that is one RK4 substep.  Measured in one run:

* fmpy   -- through fmpy's FMU2Slave, calling the raw ctypes functions of the
  loaded library (``FMU2Slave.dll``, argtypes set by fmpy) with reused ctypes
  arrays; the same through softseg's own driver,
  :class:`~softseg.design.simulation.fmu_instance.FmuInstance` (``port.set``, ``do_step``,
  ``port.get``: what the co-simulation's loop calls); for context also through
  FMU2Slave's ``fmi2*`` methods (fmpy's call wrapper with its status check) and
  its list API (setReal / doStep / getReal);
* C      -- a small C program, compiled now, that dlopens the same binary and
  times the same calls with clock_gettime;
* Python -- the baseline: :func:`softseg.plant_fmu.rk4_step` on the generated
  model (no FMU);
* effects -- the C host and the raw fmpy path again on an instance with every
  unmodelled effect on (``examples/lab_fabric.toml``), against the same paths
  with all off (the defaults), in the same run.

The commands switch between two sets every 1024 steps, as a controller would
move them, and keep every chamber above 0 psi: a chamber held at 0 psi decays
into subnormal numbers after about 71 s of simulated time (and stays there),
which makes every later step about twice as slow on x86-64.  Every figure is
the best of ``--repeats`` runs (the least disturbed one).

    python benchmarks/fmu_step.py [--fmu PATH] [--json PATH] [--repeats 5]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

try:
    import softseg  # noqa: F401
except ImportError:  # a source checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softseg.plant_fmu import Parameters, rk4_step
from softseg.plant_fmu.build import C_DIR, build_fmu, find_compiler
from softseg.plant_fmu.variables import STATES, by_name

H = 1e-3  # communication step [s]
TARGET_FMPY_US = 3.0
TARGET_C_US = 0.5
TARGET_EFFECTS_RATIO = 1.5  # a step with every unmodelled effect on, against all off (C host)
P_CMD = ((2.0, 1.0, 8.0), (1.0, 2.0, 4.0))  # psi; the set in use switches every 1024 steps
SWITCH_SHIFT = 10  # step i uses P_CMD[(i >> SWITCH_SHIFT) & 1]
VR_IN = tuple(by_name(f"p_cmd_{i}_psi")[0] for i in (1, 2, 3))
VR_OUT = (by_name("theta")[0], by_name("theta_dot")[0])

C_TIMER = r"""
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "fmi2FunctionTypes.h"

static void logger(fmi2ComponentEnvironment e, fmi2String i, fmi2Status s, fmi2String c, fmi2String m, ...) {
    va_list ap;
    (void)e;
    fprintf(stderr, "[%s] %s (%d): ", i, c, (int)s);
    va_start(ap, m);
    vfprintf(stderr, m, ap);
    va_end(ap);
    fputc('\n', stderr);
}

static double now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static void *need(void *lib, const char *name) {
    void *f = dlsym(lib, name);
    if (!f) { fprintf(stderr, "%s: %s\n", name, dlerror()); exit(1); }
    return f;
}

/* argv: LIB TOKEN STEPS REPEATS [VR=VALUE ...] (parameters set before initialization) */
int main(int argc, char **argv) {
    static const fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    const fmi2ValueReference vr_in[3] = {VR_IN0, VR_IN1, VR_IN2}, vr_out[2] = {VR_OUT0, VR_OUT1};
    const fmi2Real cmd[2][3] = {{P_CMD0, P_CMD1, P_CMD2}, {P_CMD3, P_CMD4, P_CMD5}}, h = H;
    fmi2Real out[2];
    fmi2InstantiateTYPE *instantiate;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter;
    fmi2ExitInitializationModeTYPE *leave;
    fmi2SetRealTYPE *set_real;
    fmi2GetRealTYPE *get_real;
    fmi2DoStepTYPE *do_step;
    fmi2Component c;
    void *lib;
    long steps, repeats, r, i;
    double t = 0.0;
    int bad = 0;
    if (argc < 5) { fprintf(stderr, "usage: %s LIB TOKEN STEPS REPEATS [VR=VALUE ...]\n", argv[0]); return 2; }
    steps = atol(argv[3]);
    repeats = atol(argv[4]);
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 1; }
    *(void **)&instantiate = need(lib, "fmi2Instantiate");
    *(void **)&setup = need(lib, "fmi2SetupExperiment");
    *(void **)&enter = need(lib, "fmi2EnterInitializationMode");
    *(void **)&leave = need(lib, "fmi2ExitInitializationMode");
    *(void **)&set_real = need(lib, "fmi2SetReal");
    *(void **)&get_real = need(lib, "fmi2GetReal");
    *(void **)&do_step = need(lib, "fmi2DoStep");
    c = instantiate("bench", fmi2CoSimulation, argv[2], NULL, &cb, fmi2False, fmi2False);
    if (!c) return 1;
    for (i = 5; i < argc; i++) {
        char *eq;
        const fmi2ValueReference vr = (fmi2ValueReference)strtoul(argv[i], &eq, 10);
        const fmi2Real value = strtod(eq + 1, NULL);
        if (*eq != '=' || set_real(c, &vr, 1, &value)) { fprintf(stderr, "bad parameter %s\n", argv[i]); return 1; }
    }
    if (setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) || enter(c) || leave(c)) return 1;
    for (r = -1; r < repeats; r++) { /* r = -1: warm-up, not reported */
        const long n = r < 0 ? steps / 10 : steps;
        const double t0 = now_ns();
        for (i = 0; i < n; i++) {
            bad |= set_real(c, vr_in, 3, cmd[(i >> SWITCH_SHIFT) & 1]);
            bad |= do_step(c, t, h, fmi2True);
            bad |= get_real(c, vr_out, 2, out);
            t += h;
        }
        if (r >= 0) printf("%.6f\n", (now_ns() - t0) / (double)n / 1e3);
    }
    if (bad) { fprintf(stderr, "an FMI call failed\n"); return 1; }
    fprintf(stderr, "theta %.6g\n", out[0]);
    return 0;
}
"""


def guid_of(fmu: Path) -> str:
    from fmpy import read_model_description

    md = read_model_description(str(fmu))
    if md.fmiVersion != "2.0":
        raise SystemExit(f"{fmu}: an FMI 2.0 FMU is needed, this one is FMI {md.fmiVersion}")
    return md.guid


def python_loop():
    """loop(n): n pure-Python RK4 steps of the generated model, continuing one trajectory."""
    P = Parameters()
    inputs = [(*cmd, 0.0) for cmd in P_CMD]
    state = [tuple(v.start for v in STATES)]

    def loop(n):
        x = state[0]
        for i in range(n):
            x = rk4_step(x, inputs[(i >> SWITCH_SHIFT) & 1], H, P)
        state[0] = x

    return loop


def fmpy_loops(fmu: Path, workdir: Path, params: dict[str, float] | None = None, tag: str = "fmpy"):
    """(the FMU2Slave, {variant: loop(n)}) for the raw ctypes, method and list paths.

    ``params`` are set before initialization (the effects-on run); ``tag`` names its own unzip folder.
    """
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu), str(workdir / tag)),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=tag)
    slave.instantiate()
    if params:
        slave.setReal([by_name(n)[0] for n in params], list(params.values()))
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    comp = slave.component
    vr_in = (ctypes.c_uint * 3)(*VR_IN)
    v_in = [(ctypes.c_double * 3)(*cmd) for cmd in P_CMD]
    vr_out = (ctypes.c_uint * 2)(*VR_OUT)
    v_out = (ctypes.c_double * 2)()
    clock = [0.0]  # the FMU's time, shared by the variants (they step one instance)

    # The library's own functions; fmpy's loader has set their argtypes and restype.
    raw = [getattr(slave.dll, name) for name in ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal")]
    if any(f.argtypes is None for f in raw):
        raise RuntimeError("fmpy did not set argtypes on the library functions: this fmpy is not supported")

    def loop_raw(n):
        set_real, do_step, get_real = raw
        t = clock[0]
        for i in range(n):
            if (set_real(comp, vr_in, 3, v_in[(i >> SWITCH_SHIFT) & 1]) or do_step(comp, t, H, 1)
                    or get_real(comp, vr_out, 2, v_out)):
                raise RuntimeError("an FMI call failed")
            t += H
        clock[0] = t

    def loop_methods(n):  # FMU2Slave.fmi2*: fmpy's wrapper raises on an error status
        set_real, do_step, get_real = slave.fmi2SetReal, slave.fmi2DoStep, slave.fmi2GetReal
        t = clock[0]
        for i in range(n):
            set_real(comp, vr_in, 3, v_in[(i >> SWITCH_SHIFT) & 1])
            do_step(comp, t, H, 1)
            get_real(comp, vr_out, 2, v_out)
            t += H
        clock[0] = t

    def loop_lists(n):  # setReal / getReal build new ctypes arrays every call
        vin, vout, cmds = list(VR_IN), list(VR_OUT), [list(cmd) for cmd in P_CMD]
        set_real, do_step, get_real = slave.setReal, slave.doStep, slave.getReal
        t = clock[0]
        for i in range(n):
            set_real(vin, cmds[(i >> SWITCH_SHIFT) & 1])
            do_step(t, H)
            get_real(vout)
            t += H
        clock[0] = t

    return slave, {"fmpy": loop_raw, "fmpy_methods": loop_methods, "fmpy_lists": loop_lists}


def fmu_instance_loop(fmu: Path):
    """(the FmuInstance, loop(n)): the same calls through FmuInstance's ports and do_step.

    Like the raw path, one preset command array per command set (a port each) and one read port:
    the difference to the raw path is the driver's own cost.
    """
    from softseg.design.simulation.fmu_instance import FmuInstance

    inst = FmuInstance(fmu, name="bench")
    inst.initialize()
    writes = [inst.port([f"p_cmd_{i}_psi" for i in (1, 2, 3)]) for _ in P_CMD]
    for port, cmd in zip(writes, P_CMD):
        port.values[:] = cmd
    read = inst.port(["theta", "theta_dot"])
    clock = [0.0]

    def loop(n):
        write, step, get = [port.write for port in writes], inst.do_step, read.get
        t = clock[0]
        for i in range(n):
            write[(i >> SWITCH_SHIFT) & 1]()
            step(t, H)
            get()
            t += H
        clock[0] = t

    return inst, loop


def c_timer(lib: Path, token: str, workdir: Path):
    """(loop(n) -> us per step, compiler): the C timer compiled now; each call is one timed run."""
    cc = find_compiler()
    src = workdir / "fmu_step_timer.c"
    exe = workdir / "fmu_step_timer"
    src.write_text(C_TIMER)
    include = C_DIR / "include"  # the FMI headers the FMU is built with
    defines = [f"-DVR_IN{i}={vr}" for i, vr in enumerate(VR_IN)]
    defines += [f"-DVR_OUT{i}={vr}" for i, vr in enumerate(VR_OUT)]
    defines += [f"-DP_CMD{i}={p!r}" for i, p in enumerate(P_CMD[0] + P_CMD[1])]
    defines += [f"-DH={H!r}", f"-DSWITCH_SHIFT={SWITCH_SHIFT}"]
    cmd = [cc, "-std=c99", "-O2", *defines, f"-I{include}", str(src), "-o", str(exe), "-ldl"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the C timer failed:\n{proc.stderr}")
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()

    def run(n, params=None):
        extra = [f"{by_name(name)[0]}={value!r}" for name, value in (params or {}).items()]
        proc = subprocess.run([str(exe), str(lib), token, str(n), "1", *extra], capture_output=True, text=True,
                              timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"the C timer failed:\n{proc.stderr}")
        return float(proc.stdout)

    return run, (version[0] if version else cc)


def instructions_per_step(lib: Path, token: str, workdir: Path, params=None, steps: int = 20_000) -> float | None:
    """Machine instructions per step of the C host under valgrind (None without valgrind).

    A count, not a time: it does not depend on how busy the machine is, so the effects-on/off ratio
    it gives is reproducible where the timed one is not (shared cores).  The timer runs a warm-up of
    n/10 steps and then n, so one step is the difference of two runs over 1.1 * (n2 - n1).
    """
    import re
    import shutil

    if shutil.which("valgrind") is None:
        return None
    exe = workdir / "fmu_step_timer"
    extra = [f"{by_name(name)[0]}={value!r}" for name, value in (params or {}).items()]

    def count(n):
        proc = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", str(exe), str(lib),
                               token, str(n), "1", *extra], capture_output=True, text=True, timeout=600)
        found = re.search(r"Collected : (\d+)", proc.stderr)
        if proc.returncode != 0 or not found:
            raise RuntimeError(f"valgrind failed:\n{proc.stderr[-2000:]}")
        return int(found.group(1))

    return (count(2 * steps) - count(steps)) / (1.1 * steps)


def measure(fmu: Path, workdir: Path, args) -> tuple[dict[str, list[float]], str]:
    """{path: [us per step, per run]} over ``args.repeats`` round-robin runs, and the compiler.

    Round robin, so that a disturbance of the machine does not hit one path only.
    """
    token = guid_of(fmu)  # checks first that it is an FMI 2.0 FMU
    slave, loops = fmpy_loops(fmu, workdir)
    inst, loops["fmu_instance"] = fmu_instance_loop(fmu)
    slave_on, loops_on = fmpy_loops(fmu, workdir, params=lab_fabric(), tag="fmpy_effects")
    loops["fmpy_effects"] = loops_on["fmpy"]
    loops["python"] = python_loop()
    steps = {"fmpy": args.fmpy_steps, "fmu_instance": args.fmpy_steps, "fmpy_methods": args.fmpy_steps // 4,
             "fmpy_lists": args.fmpy_steps // 4, "fmpy_effects": args.fmpy_steps, "python": args.python_steps}
    c_run, compiler = c_timer(extract_binary(fmu, workdir), token, workdir)
    for name, loop in loops.items():  # warm-up
        loop(steps[name] // 10)
    runs = {name: [] for name in (*loops, "c", "c_effects")}
    for _ in range(args.repeats):
        for name, loop in loops.items():
            t0 = time.perf_counter()
            loop(steps[name])
            runs[name].append((time.perf_counter() - t0) / steps[name] * 1e6)
        runs["c"].append(c_run(args.c_steps))  # the timer warms up by itself
        runs["c_effects"].append(c_run(args.c_steps, lab_fabric()))
    for s in (slave, slave_on):
        s.terminate()
        s.freeInstance()
    inst.close()
    return runs, compiler


def lab_fabric() -> dict[str, float]:
    """Every unmodelled effect on: the [plant] table of examples/lab_fabric.toml."""
    from softseg.design.simulation.scenario import load_scenario

    return load_scenario(Path(__file__).resolve().parents[1] / "examples" / "lab_fabric.toml").plant.as_dict()


def extract_binary(fmu: Path, workdir: Path) -> Path:
    import zipfile

    from softseg.plant_fmu.build import binary_platform
    from softseg.plant_fmu.model_description import MODEL_IDENTIFIER

    plat, ext = binary_platform(2)
    out = workdir / f"{MODEL_IDENTIFIER}{ext}"
    with zipfile.ZipFile(fmu) as z:
        out.write_bytes(z.read(f"binaries/{plat}/{MODEL_IDENTIFIER}{ext}"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmu", type=Path, help="an FMI 2.0 segment FMU (default: build one into a temp dir)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--repeats", type=int, default=5, help="runs per measurement; the best is reported")
    ap.add_argument("--c-steps", type=int, default=1_000_000)
    ap.add_argument("--fmpy-steps", type=int, default=100_000)
    ap.add_argument("--python-steps", type=int, default=2_000)
    ap.add_argument("--no-instructions", action="store_true",
                    help="skip the instruction count of the effects on/off (valgrind, about 20 s)")
    args = ap.parse_args(argv)

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="softseg-bench-") as tmp:
        tmp = Path(tmp)
        fmu = args.fmu or build_fmu(tmp / "segment.fmu", fmi_version=2).path
        runs, compiler = measure(fmu, tmp, args)
        instr = {}
        if not args.no_instructions:
            lib, token = extract_binary(fmu, tmp), guid_of(fmu)
            instr = {"c": instructions_per_step(lib, token, tmp),
                     "c_effects": instructions_per_step(lib, token, tmp, lab_fabric())}

    best = {name: min(r) for name, r in runs.items()}
    ratio_fmpy, ratio_c = best["python"] / best["fmpy"], best["python"] / best["c"]
    ok_fmpy, ok_c = best["fmpy"] <= TARGET_FMPY_US, best["c"] <= TARGET_C_US
    effects_c, effects_fmpy = best["c_effects"] / best["c"], best["fmpy_effects"] / best["fmpy"]
    ok_effects = effects_c <= TARGET_EFFECTS_RATIO
    verdict = {True: "PASS", False: "MISS"}

    print(f"segment FMU, one {H * 1e3:g} ms doStep (+ SetReal x3, GetReal x2); "
          f"best of {args.repeats} runs, us per step")
    print(f"  {'path':<38}{'us/step':>9}{'speed-up':>10}  target")
    rows = [
        ("Python rk4_step (baseline)", best["python"], "", ""),
        ("fmpy FMU2Slave, raw ctypes + arrays", best["fmpy"], f"{ratio_fmpy:.0f}x",
         f"<= {TARGET_FMPY_US:g}  {verdict[ok_fmpy]}"),
        ("softseg FmuInstance, ports + do_step", best["fmu_instance"], f"{best['python'] / best['fmu_instance']:.0f}x",
         ""),
        ("  (fmpy FMU2Slave.fmi2* methods)", best["fmpy_methods"], f"{best['python'] / best['fmpy_methods']:.0f}x", ""),
        ("  (fmpy setReal/doStep/getReal lists)", best["fmpy_lists"], f"{best['python'] / best['fmpy_lists']:.0f}x",
         ""),
        ("C host, dlopen + clock_gettime", best["c"], f"{ratio_c:.0f}x", f"<= {TARGET_C_US:g}  {verdict[ok_c]}"),
        ("C host, every effect on (lab fabric)", best["c_effects"], f"({effects_c:.2f})",
         f"<= {TARGET_EFFECTS_RATIO:g}x  {verdict[ok_effects]}"),
        ("fmpy raw, every effect on (lab fabric)", best["fmpy_effects"], f"({effects_fmpy:.2f})",
         "(on/off in brackets)"),
    ]
    for name, us, speedup, target in rows:
        print(f"  {name:<38}{us:>9.3f}{speedup:>10}  {target}")
    instr_ratio = None
    if instr.get("c") and instr.get("c_effects"):
        instr_ratio = instr["c_effects"] / instr["c"]
        print(f"  instructions per C-host step (valgrind): {instr['c']:.0f} effects off, {instr['c_effects']:.0f} on: "
              f"{instr_ratio:.2f}x  <= {TARGET_EFFECTS_RATIO:g}x  {verdict[instr_ratio <= TARGET_EFFECTS_RATIO]}")
    print(f"  ratios: baseline/fmpy = {ratio_fmpy:.1f}, baseline/C = {ratio_c:.1f}; "
          f"{platform.machine()}, Python {platform.python_version()}, {compiler}; "
          f"{time.perf_counter() - started:.0f} s")

    if args.json:
        import fmpy

        report = {
            "h_s": H, "p_cmd_psi": P_CMD, "p_cmd_switch_every_steps": 1 << SWITCH_SHIFT,
            "repeats": args.repeats, "statistic": "best of repeats",
            "steps": {"c": args.c_steps, "c_effects": args.c_steps, "fmpy": args.fmpy_steps,
                      "fmu_instance": args.fmpy_steps, "fmpy_effects": args.fmpy_steps,
                      "fmpy_methods": args.fmpy_steps // 4, "fmpy_lists": args.fmpy_steps // 4,
                      "python": args.python_steps},
            "effects": {"params": lab_fabric(), "c_on_over_off": effects_c, "fmpy_on_over_off": effects_fmpy,
                        "instructions_per_step": instr, "instructions_on_over_off": instr_ratio},
            "us_per_step": best,
            "runs_us_per_step": runs,
            "ratios": {"baseline_over_fmpy": ratio_fmpy, "baseline_over_c": ratio_c},
            "targets_us": {"fmpy": TARGET_FMPY_US, "c": TARGET_C_US},
            "target_effects_ratio": TARGET_EFFECTS_RATIO,
            "pass": {"fmpy": ok_fmpy, "c": ok_c, "effects": ok_effects},
            "environment": {"machine": platform.machine(), "python": platform.python_version(),
                            "fmpy": fmpy.__version__, "compiler": compiler,
                            "fmu": str(args.fmu) if args.fmu else "built into a temporary directory"},
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
