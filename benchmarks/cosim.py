"""Cost of one closed-loop co-simulation run (SMCWNDOS on ``object`` at 120 Hz), of its plant alone and its controller.

Measured in one run, round robin over ``--repeats`` rounds (so that a
disturbance of the machine does not hit one measurement only), after one
warm-up round; every figure is the best of the rounds (the least disturbed).
The closed loop and the controller step are measured in fresh interpreters,
one per configuration and round, so that the configurations are alike:

* ``default`` -- what a workstation runs: the co-simulation's C period helper
  (:class:`softseg.design.simulation.fmu_instance.FmuPeriod`) and the compiled modules
  (:mod:`softseg.accel`: the model, allocation, sensing, reference and
  controllers; built now into the temporary folder when the cache has no
  build and Cython is installed);
* ``pure``    -- ``SOFTSEG_PURE_PYTHON=1``: every FMU call from Python, the
  ``.py`` model (the Pi's code path);
* ``baseline`` (with ``--baseline-rev REV``) -- the package as it was at the
  git revision REV of this checkout (``git archive``), e.g. the branch point.

Figures:

* closed loop -- one :meth:`CoSimulation.run` of ``smcwndos`` on the
  built-in ``object`` scenario (50 s at 120 Hz, 6001 controller steps; each
  period split in two DoSteps at the 5 ms sensor latency), the FMU loaded
  once, gc on;
* C host, plant only -- a C program, compiled now, that dlopens the same FMU
  binary and makes exactly the closed loop's FMU calls (the same commands,
  read from the closed loop's trace; the same DoStep sizes, hence the same
  RK4 substeps; the same GetReal calls) and nothing else: the plant's C
  limit.  Target: closed loop / C host <= 2.0;
* open loop -- ``fmpy.simulate_fmu`` on the same FMU (instance reused, as
  CoSimulation does; for context also the cold call on the .fmu), fed the
  closed loop's commands.  Target: closed loop / open loop <= 0.5;
* controller -- ``SMCWNDOS.step`` alone on the closed loop's own inputs
  replayed, every one of the 6001 calls timed with ``time.perf_counter_ns``,
  gc off; p50, p99 and max each of its best round.  Target: default p50 <= 1.5 us.

``--profile`` also prints a cProfile of one closed-loop run (default
configuration, in a child): the stages (cumulative) and the top
functions by own time.  ctypes calls are not seen by cProfile: their time is
the own time of their caller (``FmuPeriod.run``: one call per period).

    python benchmarks/cosim.py [--fmu PATH] [--json PATH] [--repeats 5] [--profile] [--baseline-rev REV]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import gc
import json
import math
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    import softseg  # noqa: F401
except ImportError:  # a source checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softseg.design.simulation.cosim import CoSimulation, plant_parameters
from softseg.design.simulation.scenario import load_scenario
from softseg.plant_fmu import Parameters
from softseg.plant_fmu.build import C_DIR, build_fmu, find_compiler
from softseg.plant_fmu.variables import by_name
from softseg.realtime.controllers import make_controller
from softseg.realtime.gains import Gains

CONTROLLER = "smcwndos"
SCENARIO = "object"
RATE_HZ = 120.0
TARGET_C_RATIO = 2.0      # closed loop / C host plant only: at most
TARGET_RATIO = 0.5        # closed loop / loaded open loop: at most
TARGET_P50_US = 1.5       # controller + allocation step, default configuration: p50 at most
INPUTS = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")
READ = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi", "tip_x", "tip_y", "tip_z", "in_contact", "tau_ext")
MID = ("tip_x", "tip_y", "tip_z")
HERE = Path(__file__).resolve()


def scenario_at_rate():
    sc = load_scenario(SCENARIO)
    if sc.controller_rate_hz != RATE_HZ:
        sc = dataclasses.replace(sc, controller_rate_hz=RATE_HZ)
    return sc


def input_table(trace: dict) -> np.ndarray:
    """The closed loop's commands as fmpy's input table (time + the four FMU inputs)."""
    table = np.zeros(len(trace["t_s"]), dtype=[("time", np.float64)] + [(c, np.float64) for c in INPUTS])
    table["time"] = trace["t_s"]
    for c in INPUTS:
        table[c] = trace[c]
    return table


class OpenLoop:
    """fmpy.simulate_fmu on the FMU: ``loaded`` (instance reused) and ``cold`` (the plain call)."""

    def __init__(self, fmu: Path, workdir: Path, scenario, table: np.ndarray):
        import fmpy
        from fmpy.fmi2 import FMU2Slave

        self.fmpy, self.fmu, self.table = fmpy, fmu, table
        self.md = fmpy.read_model_description(str(fmu))
        self.unzip = fmpy.extract(str(fmu), str(workdir / "open-loop"))
        self.inst = FMU2Slave(guid=self.md.guid, unzipDirectory=self.unzip,
                              modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="open-loop")
        self.inst.instantiate()
        self.start_values = plant_parameters(Parameters(), scenario).as_dict()  # the closed loop's plant
        self.kw = dict(fmi_type="CoSimulation", start_time=0.0, stop_time=scenario.duration_s,
                       output_interval=1.0 / scenario.controller_rate_hz, input=table)

    def loaded(self):
        self.inst.reset()
        return self.fmpy.simulate_fmu(self.unzip, model_description=self.md, fmu_instance=self.inst,
                                      start_values=self.start_values, **self.kw)

    def cold(self):
        return self.fmpy.simulate_fmu(str(self.fmu), start_values=self.start_values, **self.kw)

    def close(self):
        self.inst.freeInstance()


def controller_inputs(trace: dict, scenario) -> list[tuple]:
    """(t, theta, theta_dot, (ref, dref, ddref)) per step, in rad, replayed from a closed-loop trace."""
    T = 1.0 / scenario.controller_rate_hz
    theta = np.radians(trace["theta_meas_deg"])
    theta_dot = np.zeros_like(theta)
    theta_dot[1:] = np.diff(theta) / T  # backward difference: what a loop could compute
    rad, ref_at = math.radians, scenario.reference.at
    out = []
    for t, th, thd in zip(trace["t_s"].tolist(), theta.tolist(), theta_dot.tolist()):
        r0, r1, r2 = ref_at(t)
        out.append((t, th, thd, (rad(r0), rad(r1), rad(r2))))
    return out


def time_controller(inputs: list[tuple], gains: Gains) -> tuple[np.ndarray, dict]:
    """ns per SMCWNDOS.step call over one replay (fresh controller, gc disabled), and the modes seen."""
    ctrl = make_controller(CONTROLLER, Parameters(), gains)
    step, ns = ctrl.step, time.perf_counter_ns
    lat = [0] * len(inputs)
    modes: dict[str, int] = {}
    last = None
    enabled = gc.isenabled()
    gc.disable()
    try:
        for i, (t, th, thd, ref) in enumerate(inputs):
            t0 = ns()
            cmd = step(t, th, thd, ref)
            lat[i] = ns() - t0
            if cmd.mode != last:
                modes[cmd.mode] = modes.get(cmd.mode, 0) + 1
                last = cmd.mode
    finally:
        if enabled:
            gc.enable()
    return np.array(lat, dtype=np.int64), modes


def timer_overhead_ns(n: int = 20_000) -> float:
    """Median of back-to-back perf_counter_ns pairs: the floor of every per-call figure."""
    ns = time.perf_counter_ns
    d = [0] * n
    for i in range(n):
        t0 = ns()
        d[i] = ns() - t0
    return float(np.median(d))


def mode_entries(trace: dict) -> dict:
    out: dict[str, int] = {}
    last = None
    for m in trace["mode"].tolist():
        if m != last:
            out[m] = out.get(m, 0) + 1
            last = m
    return out


# --------------------------------------------------------------------------- the C host
C_HOST = r"""
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "fmi2FunctionTypes.h"

static void logger(fmi2ComponentEnvironment e, fmi2String i, fmi2Status s, fmi2String c, fmi2String m, ...) {
    (void)e; (void)i; (void)s; (void)c; (void)m;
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

/* argv: LIB TOKEN TABLE N T FRAC STOP REPEATS [VR=VALUE ...]
 * TABLE: N x 4 doubles, the commands of each period.  Per period, the closed loop's calls: SetReal(4),
 * DoStep(t, T - frac), GetReal(3), DoStep(t + T - frac, frac) (or DoStep(t, T) when frac = 0), GetReal(10). */
int main(int argc, char **argv) {
    static const fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    const fmi2ValueReference vr_w[4] = {VR_W}, vr_m[3] = {VR_M}, vr_r[10] = {VR_R};
    fmi2Real mid[3], out[10], T, frac, stop, *cmd;
    fmi2InstantiateTYPE *instantiate; fmi2SetupExperimentTYPE *setup; fmi2ResetTYPE *reset;
    fmi2EnterInitializationModeTYPE *enter; fmi2ExitInitializationModeTYPE *leave;
    fmi2SetRealTYPE *set_real; fmi2GetRealTYPE *get_real; fmi2DoStepTYPE *do_step;
    fmi2Component c; void *lib; FILE *fh; long n, k, r, repeats, i; int bad = 0;
    if (argc < 9) { fprintf(stderr, "usage: LIB TOKEN TABLE N T FRAC STOP REPEATS [VR=VALUE ...]\n"); return 2; }
    n = atol(argv[4]); T = strtod(argv[5], NULL); frac = strtod(argv[6], NULL); stop = strtod(argv[7], NULL);
    repeats = atol(argv[8]);
    cmd = malloc(sizeof(double) * 4 * (size_t)n);
    fh = fopen(argv[3], "rb");
    if (!cmd || !fh || fread(cmd, sizeof(double) * 4, (size_t)n, fh) != (size_t)n) {
        fprintf(stderr, "table\n");
        return 1;
    }
    fclose(fh);
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 1; }
    *(void **)&instantiate = need(lib, "fmi2Instantiate"); *(void **)&setup = need(lib, "fmi2SetupExperiment");
    *(void **)&reset = need(lib, "fmi2Reset");
    *(void **)&enter = need(lib, "fmi2EnterInitializationMode");
    *(void **)&leave = need(lib, "fmi2ExitInitializationMode");
    *(void **)&set_real = need(lib, "fmi2SetReal"); *(void **)&get_real = need(lib, "fmi2GetReal");
    *(void **)&do_step = need(lib, "fmi2DoStep");
    c = instantiate("chost", fmi2CoSimulation, argv[2], NULL, &cb, fmi2False, fmi2False);
    if (!c) return 1;
    for (r = -1; r < repeats; r++) {  /* r = -1: warm-up, not reported */
        double t0;
        if (reset(c)) return 1;
        for (i = 9; i < argc; i++) {
            char *eq;
            const fmi2ValueReference vr = (fmi2ValueReference)strtoul(argv[i], &eq, 10);
            const fmi2Real value = strtod(eq + 1, NULL);
            if (*eq != '=' || set_real(c, &vr, 1, &value)) { fprintf(stderr, "bad parameter %s\n", argv[i]); return 1; }
        }
        if (setup(c, fmi2False, 0.0, 0.0, fmi2True, stop) || enter(c) || leave(c)) return 1;
        t0 = now_ns();
        bad |= get_real(c, vr_r, 10, out);
        for (k = 0; k + 1 < n; k++) {
            const double t = (double)k * T;
            bad |= set_real(c, vr_w, 4, cmd + 4 * k);
            if (frac > 0.0) {
                bad |= do_step(c, t, T - frac, fmi2True);
                bad |= get_real(c, vr_m, 3, mid);
                bad |= do_step(c, t + T - frac, frac, fmi2True);
            } else {
                bad |= do_step(c, t, T, fmi2True);
            }
            bad |= get_real(c, vr_r, 10, out);
        }
        if (r >= 0) printf("%.9f\n", (now_ns() - t0) / 1e9);
    }
    if (bad) { fprintf(stderr, "an FMI call failed\n"); return 1; }
    fprintf(stderr, "theta %.17g\n", out[0]);
    return 0;
}
"""


def extract_binary(fmu: Path, workdir: Path) -> Path:
    import zipfile

    from softseg.plant_fmu.build import binary_platform
    from softseg.plant_fmu.model_description import MODEL_IDENTIFIER

    plat, ext = binary_platform(2)
    out = workdir / f"c-host-{MODEL_IDENTIFIER}{ext}"
    with zipfile.ZipFile(fmu) as z:
        out.write_bytes(z.read(f"binaries/{plat}/{MODEL_IDENTIFIER}{ext}"))
    return out


class CHost:
    """The closed loop's FMU calls from C (module docstring); ``run(repeats)`` -> seconds per run."""

    def __init__(self, fmu: Path, workdir: Path, scenario, trace: dict):
        import fmpy

        cc = find_compiler()
        src, self.exe = workdir / "c_host.c", workdir / "c_host"
        src.write_text(C_HOST)
        vr = {k: ",".join(str(by_name(nm)[0]) for nm in names) for k, names in
              (("W", INPUTS), ("M", MID), ("R", READ))}
        cmd = [cc, "-std=c99", "-O2", f"-DVR_W={vr['W']}", f"-DVR_M={vr['M']}", f"-DVR_R={vr['R']}",
               f"-I{C_DIR / 'include'}", str(src), "-o", str(self.exe), "-ldl"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the C host failed:\n{proc.stderr}")
        self.lib = extract_binary(fmu, workdir)
        self.token = fmpy.read_model_description(str(fmu)).guid
        self.table = workdir / "commands.bin"
        np.ascontiguousarray(np.column_stack([trace[c] for c in INPUTS]), dtype=np.float64).tofile(self.table)
        self.n = len(trace["t_s"])
        T = 1.0 / scenario.controller_rate_hz
        d = int(scenario.sensor.latency_s // T)
        frac = scenario.sensor.latency_s - d * T
        self.T, self.frac = T, (0.0 if frac < 1e-12 else frac)
        self.stop = scenario.duration_s + 1.0
        self.params = [f"{by_name(k)[0]}={v!r}" for k, v in plant_parameters(Parameters(), scenario).as_dict().items()]
        self.theta_end = None

    def run(self, repeats: int = 1) -> list[float]:
        proc = subprocess.run([str(self.exe), str(self.lib), self.token, str(self.table), str(self.n), repr(self.T),
                               repr(self.frac), repr(self.stop), str(repeats), *self.params],
                              capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"the C host failed:\n{proc.stderr}")
        self.theta_end = float(proc.stderr.split()[-1])
        return [float(x) for x in proc.stdout.split()]


# --------------------------------------------------------------------------- children (one configuration each)
def child_closed(fmu: Path, runs: int) -> dict:
    """In a fresh interpreter: ``runs`` closed loops after one warm-up; their wall times and what was in use."""
    try:
        from softseg import accel
    except ImportError:   # a baseline revision before softseg.accel
        accel = None
    sim = CoSimulation(fmu)
    scenario = scenario_at_rate()
    gains = dataclasses.replace(Gains(), controller_rate_hz=scenario.controller_rate_hz)
    res = sim.run(CONTROLLER, scenario, gains)
    walls = []
    for _ in range(runs):
        t0 = time.perf_counter()
        res = sim.run(CONTROLLER, scenario, gains)
        walls.append(time.perf_counter() - t0)
    period = getattr(sim.instance, "period", None)
    helper = None
    if period is not None:
        port = sim.instance.port(("theta",))
        helper = period(port, port, port, 0.01).compiled
    sim.close()
    status = accel.status()["modules"] if accel is not None else {}
    return {"walls_s": walls, "theta_end": float(res.trace["theta_deg"][-1]), "helper": helper, "accel": status}


def child_controller(inputs_file: Path, rounds: int) -> dict:
    """In a fresh interpreter: the controller replay ``rounds`` times; per round p50, p99, max [us]."""
    inputs = [(t, th, thd, tuple(r)) for t, th, thd, r in json.loads(inputs_file.read_text())]
    gains = dataclasses.replace(Gains(), controller_rate_hz=RATE_HZ)
    time_controller(inputs, gains)
    out = []
    for _ in range(rounds):
        lat, _ = time_controller(inputs, gains)
        out.append({"p50": float(np.percentile(lat, 50)) / 1e3, "p99": float(np.percentile(lat, 99)) / 1e3,
                    "max": float(lat.max()) / 1e3})
    return {"rounds": out}


class Config:
    """A configuration: the environment and PYTHONPATH its children run with."""

    def __init__(self, name: str, src: Path, env_extra: dict):
        self.name, self.src = name, src
        self.env = {**os.environ, "PYTHONPATH": str(src), **env_extra}
        if "SOFTSEG_PURE_PYTHON" not in env_extra:
            self.env.pop("SOFTSEG_PURE_PYTHON", None)

    def child(self, *args) -> dict:
        proc = subprocess.run([sys.executable, str(HERE), "--child", *map(str, args)], env=self.env,
                              capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"{self.name}: the child failed:\n{proc.stderr}")
        return json.loads(proc.stdout.strip().splitlines()[-1])


def prepare_accel(workdir: Path) -> tuple[dict, str]:
    """(environment for the default configuration, what it has): the cache's build, or one built now."""
    from softseg import accel

    if accel.compiled_modules():
        return {}, f"compiled (cache {accel.build_dir()})"
    try:
        root = workdir / "accel"
        accel.build(root)
        return {accel.ACCEL_DIR_ENV: str(root)}, "compiled (built now into the temporary folder)"
    except Exception as exc:  # noqa: BLE001 - no Cython or no compiler: the default is then the pure model
        return {}, f"not compiled ({str(exc).splitlines()[0]})"


def baseline_tree(rev: str, workdir: Path) -> Path:
    """``git archive REV src`` of this checkout, unpacked: the package as it was then."""
    out = workdir / f"baseline-{rev}"
    out.mkdir()
    repo = HERE.parents[1]
    archive = subprocess.run(["git", "-C", str(repo), "archive", rev, "src"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive.stdout, check=True)
    return out / "src"


def measure(fmu: Path, workdir: Path, repeats: int, baseline_rev: str | None):
    scenario = scenario_at_rate()
    gains = dataclasses.replace(Gains(), controller_rate_hz=scenario.controller_rate_hz)
    sim = CoSimulation(fmu)
    warm = sim.run(CONTROLLER, scenario, gains)  # its trace feeds the replays
    sim.close()
    table = input_table(warm.trace)
    inputs = controller_inputs(warm.trace, scenario)
    inputs_file = workdir / "controller_inputs.json"
    inputs_file.write_text(json.dumps(inputs))
    open_loop = OpenLoop(fmu, workdir, scenario, table)
    open_loop.loaded()
    open_loop.cold()
    chost = CHost(fmu, workdir, scenario, warm.trace)
    chost.run(1)

    src = HERE.parents[1] / "src"
    accel_env, accel_note = prepare_accel(workdir)
    configs = [Config("default", src, accel_env), Config("pure", src, {"SOFTSEG_PURE_PYTHON": "1"})]
    if baseline_rev:
        configs.append(Config(f"baseline {baseline_rev}", baseline_tree(baseline_rev, workdir),
                              {"SOFTSEG_PURE_PYTHON": "1"}))
    runs = {"c_host_s": [], "open_loaded_s": [], "open_cold_s": []}
    for c in configs:
        runs[f"closed_s/{c.name}"] = []
        runs[f"ctrl/{c.name}"] = []
    info = {"accel": accel_note, "children": {}}
    for _ in range(repeats):
        for c in configs:
            got = c.child("closed", fmu, 1)
            runs[f"closed_s/{c.name}"] += got["walls_s"]
            info["children"][c.name] = {k: got[k] for k in ("helper", "accel", "theta_end")}
            runs[f"ctrl/{c.name}"] += c.child("controller", inputs_file, 1)["rounds"]
        runs["c_host_s"] += chost.run(1)
        t0 = time.perf_counter()
        open_res = open_loop.loaded()
        runs["open_loaded_s"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        open_loop.cold()
        runs["open_cold_s"].append(time.perf_counter() - t0)
    open_loop.close()

    # sanity: the replays ran the same plant: the open loop within the RK4 substep difference, the C host exactly
    if len(open_res) != len(warm.trace["t_s"]):
        raise RuntimeError(f"open loop recorded {len(open_res)} points, the closed loop {len(warm.trace['t_s'])}")
    info["open_loop_max_dtheta_deg"] = float(np.max(np.abs(np.degrees(open_res["theta"]) - warm.trace["theta_deg"])))
    info["c_host_theta_end_equal"] = bool(math.degrees(chost.theta_end) == float(warm.trace["theta_deg"][-1]))
    for name, child in info["children"].items():
        if child["theta_end"] != float(warm.trace["theta_deg"][-1]):
            raise RuntimeError(f"{name}: the closed loop ended at another theta ({child['theta_end']!r})")
    info.update(scenario=scenario, steps=len(warm.trace["t_s"]), closed_loop_modes=mode_entries(warm.trace),
                configs=[c.name for c in configs], chost_periods=chost.n, default_config=configs[0])
    return runs, info, gains

# --------------------------------------------------------------------------- profile
STAGES = (  # (label, file suffix, function): cumulative time of each
    ("FMU, one period's calls (FmuPeriod.run)", "design/simulation/fmu_instance.py", "run"),
    ("FMU fmi2DoStep (FmuInstance.do_step)", "design/simulation/fmu_instance.py", "do_step"),
    ("FMU fmi2GetReal (FmuPort.get)", "design/simulation/fmu_instance.py", "get"),
    ("FMU fmi2SetReal (FmuPort.write)", "design/simulation/fmu_instance.py", "write"),
    ("sensing: ThetaEstimator.update", "realtime/sensing.py", "update"),
    ("controller: SMCWNDOS.step (+ allocation)", "realtime/controllers.py", "step"),
    ("  of which PressureAllocator.allocate", "realtime/allocation.py", "allocate"),
    ("reference: Reference.at", "design/simulation/scenario.py", "at"),
    ("metrics: compute_metrics", "design/simulation/metrics.py", "compute_metrics"),
)


def _short(func: tuple) -> str:
    file, line, name = func
    if file == "~":
        return name
    parts = Path(file).parts
    if "softseg" in parts:
        rel = "/".join(parts[len(parts) - parts[::-1].index("softseg"):])
    else:
        rel = "/".join(parts[-2:])
    return f"{rel}:{line}({name})"


def profile(sim: CoSimulation, gains: Gains, top: int) -> dict:
    scenario = scenario_at_rate()
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    sim.run(CONTROLLER, scenario, gains)
    prof.disable()
    wall = time.perf_counter() - t0
    st = pstats.Stats(prof).stats  # func -> (primitive calls, calls, tottime, cumtime, callers)
    total = sum(v[2] for v in st.values())
    run_key = next(f for f in st if f[0].endswith("design/simulation/cosim.py") and f[2] == "run")

    print(f"profile of one closed-loop run (cProfile, {wall * 1e3:.0f} ms profiled: the tracing inflates "
          "Python calls more than the FMU)")
    print(f"  {'stage (cumulative)':<44}{'calls':>7}{'ms':>8}{'%':>6}")
    stages = []
    for label, suffix, name in STAGES:
        keys = [f for f in st if f[0].endswith(suffix) and f[2] == name]
        calls = sum(st[f][1] for f in keys)
        cum = sum(st[f][3] for f in keys)
        stages.append({"stage": label, "calls": calls, "cumtime_s": cum})
        print(f"  {label:<44}{calls:>7}{cum * 1e3:>8.1f}{100 * cum / total:>6.1f}")
    # the loop body is softseg.design.simulation.closed_loop.run_periods (a revision before it: in run itself)
    loop_keys = [f for f in st if f[0].endswith("design/simulation/closed_loop.py") and f[2] == "run_periods"]
    own = st[run_key][2] + sum(st[f][2] for f in loop_keys)
    stages.append({"stage": "master loop body (run's and run_periods' own time)", "calls": 1, "cumtime_s": own})
    print(f"  {'master loop body (run, run_periods own time)':<44}{1:>7}{own * 1e3:>8.1f}{100 * own / total:>6.1f}")
    try:
        from softseg import accel
        compiled = sorted(m.rsplit(".", 1)[1] for m, s in accel.status()["modules"].items() if s == "compiled")
    except ImportError:   # a revision before softseg.accel
        compiled = []
    if compiled:
        print(f"    (compiled: {', '.join(compiled)}; cProfile does not see the methods of their extension types "
              "nor the compiled master loop's C calls, whose time is counted in the master loop's own time)")

    rows = sorted(st.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    print(f"  top {top} functions by own time (tottime)")
    print(f"  {'calls':>7}{'own ms':>8}{'%':>6}{'us/call':>9}{'cum ms':>8}  function")
    funcs = []
    for func, (_, calls, tt, ct, _) in rows:
        funcs.append({"function": _short(func), "calls": calls, "tottime_s": tt, "cumtime_s": ct})
        print(f"  {calls:>7}{tt * 1e3:>8.1f}{100 * tt / total:>6.1f}{tt / calls * 1e6:>9.2f}{ct * 1e3:>8.1f}  "
              f"{_short(func)}")
    return {"profiled_wall_s": wall, "total_tottime_s": total, "stages": stages, "top": funcs}


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmu", type=Path, help="an FMI 2.0 segment FMU (default: build one into a temp dir)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds; the best is reported")
    ap.add_argument("--profile", action="store_true", help="also print a cProfile of one closed-loop run")
    ap.add_argument("--top", type=int, default=12, help="functions in the profile (with --profile)")
    ap.add_argument("--baseline-rev", help="also measure the package at this git revision (e.g. the branch point)")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        kind, path, n = args.child
        if kind == "profile":
            import contextlib
            import io

            buf = io.StringIO()
            sim = CoSimulation(Path(path))
            gains = dataclasses.replace(Gains(), controller_rate_hz=RATE_HZ)
            sim.run(CONTROLLER, scenario_at_rate(), gains)   # warm-up (the C helper's first load)
            with contextlib.redirect_stdout(buf):
                prof = profile(sim, gains, int(n))
            sim.close()
            print(json.dumps({**prof, "text": buf.getvalue().rstrip()}))
            return 0
        print(json.dumps(child_closed(Path(path), int(n)) if kind == "closed" else
                         child_controller(Path(path), int(n))))
        return 0
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="softseg-bench-") as tmp:
        tmp = Path(tmp)
        fmu = args.fmu or build_fmu(tmp / "segment.fmu", fmi_version=2).path
        runs, info, gains = measure(fmu, tmp, args.repeats, args.baseline_rev)
        timer_ns = timer_overhead_ns()
        if args.profile:   # in a child of the default configuration (its compiled model, if any)
            prof = info["default_config"].child("profile", fmu, args.top)
            print("\n" + prof.pop("text") + "\n")

    sc, steps = info["scenario"], info["steps"]
    best = {k: min(v) for k, v in runs.items() if not k.startswith("ctrl/")}
    # p50 and p99 each of its best round (the machine's disturbances inflate whole rounds)
    ctrl = {k.split("/", 1)[1]: {q: min(r[q] for r in v) for q in ("p50", "p99", "max")}
            for k, v in runs.items() if k.startswith("ctrl/")}
    chost, loaded, cold = best["c_host_s"], best["open_loaded_s"], best["open_cold_s"]
    closed = best["closed_s/default"]
    ok = {"c_ratio": closed / chost <= TARGET_C_RATIO, "open_ratio": closed / loaded <= TARGET_RATIO,
          "p50": ctrl["default"]["p50"] <= TARGET_P50_US}
    verdict = {True: "PASS", False: "MISS"}

    print(f"{CONTROLLER} on {sc.name!r}: {sc.duration_s:g} s at {sc.controller_rate_hz:g} Hz, {steps} controller "
          f"steps; best of {args.repeats} interleaved rounds (after a warm-up round)")
    print(f"  default = C period helper + compiled model [{info['accel']}]; pure = SOFTSEG_PURE_PYTHON=1")
    print(f"  {'measurement':<50}{'wall ms':>9}{'x real time':>12}{'ratio':>8}  target")
    for name in info["configs"]:
        w = best[f"closed_s/{name}"]
        tag = f"closed loop, {name}"
        extra = (f"{w / chost:>7.2f}x  closed/C host <= {TARGET_C_RATIO:g}x  {verdict[ok['c_ratio']]}"
                 if name == "default" else f"{w / chost:>7.2f}x")
        print(f"  {tag:<50}{w * 1e3:>9.1f}{sc.duration_s / w:>12.0f} {extra}")
    print(f"  {'C host, plant only (the same FMU calls from C)':<50}{chost * 1e3:>9.1f}{sc.duration_s / chost:>12.0f}"
          f"{1.0:>7.2f}x")
    print(f"  {'open loop, simulate_fmu, instance reused':<50}{loaded * 1e3:>9.1f}{sc.duration_s / loaded:>12.0f}"
          f"{closed / loaded:>7.2f}x  closed(default)/open <= {TARGET_RATIO:g}x  {verdict[ok['open_ratio']]}")
    print(f"  {'  (open loop, simulate_fmu on the .fmu, cold)':<50}{cold * 1e3:>9.1f}{sc.duration_s / cold:>12.0f}"
          f"{closed / cold:>7.2f}x")
    print(f"  {'controller step alone, SMCWNDOS.step (gc off)':<50}{'p50 us':>9}{'p99 us':>12}{'max us':>8}")
    for name in info["configs"]:
        r = ctrl[name]
        tail = f"  p50 <= {TARGET_P50_US:g} us  {verdict[ok['p50']]}" if name == "default" else ""
        label = f"  {name}, each of its best round"
        print(f"  {label:<50}{r['p50']:>9.2f}{r['p99']:>12.2f}{r['max']:>8.1f}{tail}")
    print(f"  checks: C host ends at the closed loop's theta to the bit: {info['c_host_theta_end_equal']}; open-loop "
          f"replay max |dtheta| = {info['open_loop_max_dtheta_deg']:.2g} deg; in use per configuration "
          f"{ {k: (v['helper'], v['accel']) for k, v in info['children'].items()} }; modes {info['closed_loop_modes']};"
          f" timer overhead {timer_ns:.0f} ns/call (included)")
    print(f"  {platform.machine()}, Python {platform.python_version()}; {time.perf_counter() - started:.0f} s")

    if args.json:
        import fmpy

        report = {
            "controller": CONTROLLER, "scenario": sc.name, "duration_s": sc.duration_s,
            "controller_rate_hz": sc.controller_rate_hz, "steps": steps, "repeats": args.repeats,
            "statistic": "best of interleaved rounds, after one warm-up round",
            "closed_loop_s": {name: best[f"closed_s/{name}"] for name in info["configs"]},
            "c_host_plant_only_s": chost, "open_loop_loaded_s": loaded, "open_loop_cold_s": cold,
            "ratio_closed_over_c_host": closed / chost, "ratio_closed_over_open_loaded": closed / loaded,
            "controller_step_us": ctrl, "runs": runs, "accel": info["accel"],
            "targets": {"closed_over_c_host_max": TARGET_C_RATIO, "closed_over_open_max": TARGET_RATIO,
                        "controller_p50_us_max": TARGET_P50_US},
            "pass": ok, "timer_overhead_ns": timer_ns,
            "environment": {"machine": platform.machine(), "python": platform.python_version(),
                            "fmpy": fmpy.__version__,
                            "fmu": str(args.fmu) if args.fmu else "built into a temporary directory"},
        }
        if args.profile:
            report["profile"] = prof
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
