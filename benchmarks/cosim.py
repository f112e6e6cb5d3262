"""Cost of one closed-loop co-simulation run (SMCWNDOS on ``object`` at 120 Hz) and of its controller step.

Measured in one run, round robin over ``--repeats`` rounds (so that a
disturbance of the machine does not hit one measurement only), after one
warm-up round; every figure is the best of the rounds (the least disturbed):

* closed loop -- one :meth:`CoSimulation.run` of ``smcwndos`` on the
  built-in ``object`` scenario (50 s at 120 Hz, 6001 controller steps): wall
  time and real-time factor (scenario duration / wall time).  The FMU is
  loaded and instantiated once (CoSimulation's constructor), as in a sweep;
  gc is left on, as in normal use.
* open loop   -- ``fmpy.simulate_fmu`` on the same FMU (fmi_type
  "CoSimulation", the same plant as start values, output_interval = 1/120 s,
  stop_time = the duration: the same 6000 communication steps), fed an input
  table with the closed loop's p_cmd_*_psi and obstacle_present columns.
  Like for like ("loaded"): the extracted FMU, its model description and one
  instance reused (reset before each run), as CoSimulation does; for context
  also the plain call on the .fmu file ("cold": read and validate the model
  description, extract, load, instantiate, free).  The closed loop / loaded
  open loop ratio is the figure with a target.  The replay must reproduce
  the closed loop's theta (checked; the closed loop splits each period into
  two DoSteps for the 5 ms sensor latency, so the RK4 substeps differ).
* controller  -- ``SMCWNDOS.step`` (law, mode machine, observer and pressure
  allocation) alone, on the closed loop's own inputs replayed: theta_meas_deg
  in rad, a backward-difference theta_dot, the reference from
  ``scenario.reference.at``; a fresh controller per round, every one of the
  6001 calls timed with ``time.perf_counter_ns`` with gc disabled; p50, p99
  and max per round, the round with the lowest p99 reported.

``--profile`` also prints a cProfile of one closed-loop run: the stages
(cumulative) and the top functions by own time.  ctypes calls into the FMU
are not seen by cProfile: their time is the own time of their caller
(``FmuInstance.do_step``, ``FmuPort.get`` and ``FmuPort.write``).

    python benchmarks/cosim.py [--fmu PATH] [--json PATH] [--repeats 5] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import gc
import json
import math
import platform
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    import softseg  # noqa: F401
except ImportError:  # a source checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softseg.design.cosim import CoSimulation, plant_parameters
from softseg.design.scenario import load_scenario
from softseg.plant_fmu import Parameters
from softseg.plant_fmu.build import build_fmu
from softseg.realtime.controllers import make_controller
from softseg.realtime.gains import Gains

CONTROLLER = "smcwndos"
SCENARIO = "object"
RATE_HZ = 120.0
TARGET_RTF = 500.0        # closed loop: at least this many times faster than real time
TARGET_RATIO = 1.0        # closed loop / loaded open loop: at most
TARGET_P99_US = 30.0      # controller + allocation step: p99 at most
INPUTS = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")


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


def measure(sim: CoSimulation, fmu: Path, workdir: Path, repeats: int):
    scenario = scenario_at_rate()
    gains = dataclasses.replace(Gains(), controller_rate_hz=scenario.controller_rate_hz)
    warm = sim.run(CONTROLLER, scenario, gains)  # warm-up; its trace feeds the replays
    table = input_table(warm.trace)
    inputs = controller_inputs(warm.trace, scenario)
    open_loop = OpenLoop(fmu, workdir, scenario, table)
    open_loop.loaded()
    open_loop.cold()
    time_controller(inputs, gains)

    runs = {"closed_s": [], "open_loaded_s": [], "open_cold_s": [], "ctrl": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = sim.run(CONTROLLER, scenario, gains)
        runs["closed_s"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        open_res = open_loop.loaded()
        runs["open_loaded_s"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        open_loop.cold()
        runs["open_cold_s"].append(time.perf_counter() - t0)
        lat, ctrl_modes = time_controller(inputs, gains)
        runs["ctrl"].append(lat)
    open_loop.close()

    # sanity: the open loop ran the same steps and, fed the same commands, the same trajectory
    if len(open_res) != len(res.trace["t_s"]):
        raise RuntimeError(f"open loop recorded {len(open_res)} points, the closed loop {len(res.trace['t_s'])}")
    dtheta = float(np.max(np.abs(np.degrees(open_res["theta"]) - res.trace["theta_deg"])))
    info = {"scenario": scenario, "steps": len(res.trace["t_s"]), "open_loop_max_dtheta_deg": dtheta,
            "closed_loop_modes": mode_entries(res.trace), "replay_modes": ctrl_modes,
            "metrics_wall_time_s": res.metrics["wall_time_s"]}
    return runs, info, gains


# --------------------------------------------------------------------------- profile
STAGES = (  # (label, file suffix, function): cumulative time of each
    ("FMU fmi2DoStep (FmuInstance.do_step)", "design/fmu_instance.py", "do_step"),
    ("FMU fmi2GetReal (FmuPort.get)", "design/fmu_instance.py", "get"),
    ("FMU fmi2SetReal (FmuPort.write)", "design/fmu_instance.py", "write"),
    ("sensing: ThetaEstimator.update", "realtime/sensing.py", "update"),
    ("controller: SMCWNDOS.step (+ allocation)", "realtime/controllers.py", "step"),
    ("  of which PressureAllocator.allocate", "realtime/allocation.py", "allocate"),
    ("reference: Reference.at", "design/scenario.py", "at"),
    ("metrics: compute_metrics", "design/metrics.py", "compute_metrics"),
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
    run_key = next(f for f in st if f[0].endswith("design/cosim.py") and f[2] == "run")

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
    own = st[run_key][2]
    stages.append({"stage": "master loop body (run's own time)", "calls": 1, "cumtime_s": own})
    print(f"  {'master loop body (run own time)':<44}{1:>7}{own * 1e3:>8.1f}{100 * own / total:>6.1f}")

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
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="softseg-bench-") as tmp:
        tmp = Path(tmp)
        fmu = args.fmu or build_fmu(tmp / "segment.fmu", fmi_version=2).path
        sim = CoSimulation(fmu)
        try:
            runs, info, gains = measure(sim, fmu, tmp, args.repeats)
            timer_ns = timer_overhead_ns()
            if args.profile:
                print()
                prof = profile(sim, gains, args.top)
                print()
        finally:
            sim.close()

    sc, steps = info["scenario"], info["steps"]
    closed, loaded, cold = min(runs["closed_s"]), min(runs["open_loaded_s"]), min(runs["open_cold_s"])
    rtf = sc.duration_s / closed
    ratio, ratio_cold = closed / loaded, closed / cold
    per_round = [{"p50": float(np.percentile(lat, 50)) / 1e3, "p99": float(np.percentile(lat, 99)) / 1e3,
                  "max": float(lat.max()) / 1e3} for lat in runs["ctrl"]]
    best = min(per_round, key=lambda r: r["p99"])
    pooled = np.concatenate(runs["ctrl"])
    ok = {"rtf": rtf >= TARGET_RTF, "ratio": ratio <= TARGET_RATIO, "p99": best["p99"] <= TARGET_P99_US}
    verdict = {True: "PASS", False: "MISS"}

    print(f"{CONTROLLER} on {sc.name!r}: {sc.duration_s:g} s at {sc.controller_rate_hz:g} Hz, {steps} controller "
          f"steps; best of {args.repeats} interleaved rounds (after a warm-up round)")
    print(f"  {'measurement':<46}{'wall ms':>9}{'x real time':>13}{'ratio':>7}  target")
    print(f"  {'closed loop, CoSimulation.run (gc on)':<46}{closed * 1e3:>9.1f}{rtf:>13.0f}{'':>7}  "
          f">= {TARGET_RTF:g}x  {verdict[ok['rtf']]}")
    print(f"  {'open loop, simulate_fmu, instance reused':<46}{loaded * 1e3:>9.1f}{sc.duration_s / loaded:>13.0f}"
          f"{ratio:>6.2f}x  closed/open <= {TARGET_RATIO:g}x  {verdict[ok['ratio']]}")
    print(f"  {'  (open loop, simulate_fmu on the .fmu, cold)':<46}{cold * 1e3:>9.1f}{sc.duration_s / cold:>13.0f}"
          f"{ratio_cold:>6.2f}x")
    print(f"  {'controller step alone, SMCWNDOS.step (gc off)':<46}{'p50':>9}{'p99':>13}{'max':>7}")
    print(f"  {'  us per call, best round (lowest p99)':<46}{best['p50']:>9.2f}{best['p99']:>13.2f}"
          f"{best['max']:>7.1f}  p99 <= {TARGET_P99_US:g} us  {verdict[ok['p99']]}")
    print(f"  {'  us per call, all rounds pooled':<46}{np.percentile(pooled, 50) / 1e3:>9.2f}"
          f"{np.percentile(pooled, 99) / 1e3:>13.2f}{pooled.max() / 1e3:>7.1f}")
    print(f"  checks: open-loop replay max |dtheta| = {info['open_loop_max_dtheta_deg']:.2g} deg; mode entries "
          f"closed loop {info['closed_loop_modes']}, replay {info['replay_modes']}; timer overhead "
          f"{timer_ns:.0f} ns/call (included)")
    print(f"  {platform.machine()}, Python {platform.python_version()}; {time.perf_counter() - started:.0f} s")

    if args.json:
        import fmpy

        report = {
            "controller": CONTROLLER, "scenario": sc.name, "duration_s": sc.duration_s,
            "controller_rate_hz": sc.controller_rate_hz, "steps": steps,
            "repeats": args.repeats, "statistic": "best of interleaved rounds, after one warm-up round",
            "closed_loop": {"wall_s": closed, "real_time_factor": rtf, "runs_wall_s": runs["closed_s"]},
            "open_loop": {"loaded_wall_s": loaded, "cold_wall_s": cold, "runs_loaded_wall_s": runs["open_loaded_s"],
                          "runs_cold_wall_s": runs["open_cold_s"], "ratio_closed_over_loaded": ratio,
                          "ratio_closed_over_cold": ratio_cold,
                          "max_dtheta_deg_vs_closed_loop": info["open_loop_max_dtheta_deg"]},
            "controller_step_us": {"best_round": best, "rounds": per_round,
                                   "pooled": {"p50": float(np.percentile(pooled, 50)) / 1e3,
                                              "p99": float(np.percentile(pooled, 99)) / 1e3,
                                              "max": float(pooled.max()) / 1e3},
                                   "timer_overhead_ns": timer_ns, "gc": "disabled during the timing loop"},
            "targets": {"real_time_factor_min": TARGET_RTF, "ratio_max": TARGET_RATIO, "p99_us_max": TARGET_P99_US},
            "pass": ok,
            "environment": {"machine": platform.machine(), "python": platform.python_version(),
                            "fmpy": fmpy.__version__,
                            "fmu": str(args.fmu) if args.fmu else "built into a temporary directory"},
        }
        if args.profile:
            report["profile"] = prof
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
