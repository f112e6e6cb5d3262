"""Throughput of robustness sweeps (``softseg sweep``): object-scenario runs per minute, 1 and 2 Dask workers.

Measured in one run, round robin over ``--rounds`` rounds, each in a rotated order (a disturbance of the
machine then hits one measurement, not one configuration); every figure is the best of the rounds.  This
machine (a 2-vCPU VM) is noisy: the same run takes 0.10 to 0.19 s from one minute to the next, so the
efficiency is taken within each round (1 and 2 workers minutes apart) and the median over the rounds reported;
the ratio of the best rates, which come from different rounds, is shown beside it.

* serial loop (the baseline) -- a plain loop of :meth:`CoSimulation.run` (SMCWNDOS on the built-in
  ``object`` scenario, 50 s at 120 Hz) over the first ``--runs`` plants of the sweep, on one master loaded
  once, in this process: what a user would write without the sweep.
* sweep, 1 worker / 2 workers -- :func:`softseg.design.sweep.run_sweep` on a ``LocalCluster`` of 1 or 2
  single-threaded worker processes, the same plants, results streamed to a JSON-lines file.  The rate is
  over the runs themselves (``SweepResult.run_s``: first task submitted to last line written); the cluster
  start-up and the workers' FMU loading are reported separately, as the end-to-end rate.

Targets: >= 3000 runs/min with 2 workers on this 2-core machine (issue 19; issue 8 asked for 1000, also
printed), and an efficiency rate(2) / (2 rate(1)) >= 85 %.  The ratios are against the serial loop measured in
the same run.  The sweep's own cost per run (scheduling, serialisation, the JSON-lines writing; issue 19: <= 10 %
of a run) is measured apart as the 1-worker sweep's time less the serial loop's, per run, within each round
(median over the rounds).  The sweeps' metrics are checked equal to the serial loop's.

    python benchmarks/sweep.py [--runs 40] [--rounds 5] [--fmu PATH] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    import softseg  # noqa: F401
except ImportError:  # a source checkout without an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softseg.design.simulation.cosim import CoSimulation
from softseg.design.simulation.scenario import load_scenario
from softseg.design.sweep import box_samples, read_sweep, run_sweep
from softseg.plant_fmu.build import build_fmu

CONTROLLER = "smcwndos"
SCENARIO = "object"
SEED = 0
TARGET_RATE = 3000.0      # runs/min with 2 workers: at least (issue 19)
TARGET_RATE_FIRST = 1000.0  # the first target (issue 8), printed beside it
TARGET_EFFICIENCY = 0.85  # rate(2) / (2 rate(1)): at least
TARGET_OVERHEAD = 0.10    # the sweep's own cost per run (1 worker - serial loop), as a fraction of a run: at most
KEYS = ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "saturation_fraction", "contact_detected_s",
        "recovered_s")


def serial_loop(sim: CoSimulation, n: int) -> tuple[float, dict]:
    """Seconds for n plain CoSimulation.run calls on the sweep's first n plants; metrics by sample id."""
    sc = load_scenario(SCENARIO)
    plants = box_samples(n, seed=SEED)
    out = {}
    t0 = time.perf_counter()
    for s in plants:
        try:
            res = sim.run(CONTROLLER, dataclasses.replace(sc, plant=s.plant()))
            # a diverged run is a result without metrics, as the sweep records it (status "diverged")
            out[s.id] = {k: res.metrics[k] for k in KEYS} if res.status == "ok" else None
        except Exception:  # noqa: BLE001 - a plant the FMU refuses counts as a run, as in the sweep
            out[s.id] = None
    return time.perf_counter() - t0, out


def sweep(fmu: Path, n: int, workers: int, out: Path):
    """run_sweep on a fresh LocalCluster; (SweepResult, metrics by sample id)."""
    r = run_sweep(CONTROLLER, SCENARIO, out, samples=n, seed=SEED, workers=workers, fmu=fmu, progress=False,
                  overwrite=True)
    if r.n_run != n:
        raise RuntimeError(f"the sweep ran {r.n_run} of {n} samples")
    got = {rec["id"]: None if rec["status"] != "ok" else {k: rec["metrics"][k] for k in KEYS}
           for rec in read_sweep(out).records}
    return r, got


def figure(name, value, unit, target=None, baseline=None, baseline_name=None, passed=None):
    return {"name": name, "value": value, "unit": unit, "target": target, "baseline": baseline,
            "baseline_name": baseline_name, "ratio": None if baseline in (None, 0) else value / baseline,
            "pass": passed}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=40, help="object-scenario runs per measurement (default 40)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the best is reported (default 5)")
    ap.add_argument("--fmu", type=Path, help="an FMI 2.0 segment FMU (default: build one into a temp dir)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.runs < 2 or args.rounds < 1:
        ap.error("--runs must be >= 2 and --rounds >= 1")

    started = time.perf_counter()
    n = args.runs
    best = {"serial_s": float("inf"), 1: None, 2: None}
    rounds = []
    with tempfile.TemporaryDirectory(prefix="softseg-bench-") as tmp:
        tmp = Path(tmp)
        fmu = args.fmu or build_fmu(tmp / "segment.fmu", fmi_version=2).path
        sim = CoSimulation(fmu)
        sim.run(CONTROLLER, load_scenario(SCENARIO))  # warm-up, as the sweep's workers warm up on their first run
        try:
            reference = None
            for i in range(args.rounds):
                row = {}
                # each round in a rotated order, so that no configuration always runs first or last
                for what in (("serial", 1, 2) * 2)[i % 3:i % 3 + 3]:
                    if what == "serial":
                        row["serial_s"], reference = serial_loop(sim, n)
                        continue
                    r, got = sweep(fmu, n, what, tmp / f"w{what}_{i}.jsonl")
                    row[what] = {"run_s": r.run_s, "elapsed_s": r.elapsed_s, "rate": r.runs_per_min,
                                 "rate_end_to_end": n / r.elapsed_s * 60.0, "metrics": got}
                for w in (1, 2):
                    got = row[w].pop("metrics")
                    if got != reference:
                        bad = next(k for k in reference if got.get(k) != reference[k])
                        raise RuntimeError(f"the {w}-worker sweep's metrics differ from the serial loop's at {bad}")
                    if best[w] is None or row[w]["run_s"] < best[w]["run_s"]:
                        best[w] = row[w]
                serial_s = row["serial_s"]
                best["serial_s"] = min(best["serial_s"], serial_s)
                rounds.append(row)
                print(f"  round {i + 1}: serial {n / serial_s * 60:.0f}, 1 worker {row[1]['rate']:.0f}, "
                      f"2 workers {row[2]['rate']:.0f} runs/min", file=sys.stderr)
        finally:
            sim.close()

    serial = n / best["serial_s"] * 60.0
    r1, r2 = best[1]["rate"], best[2]["rate"]
    # efficiency within each round (1 and 2 workers minutes apart), the median over the rounds: the best-of
    # rates come from different rounds, and their ratio carries the machine's drift between them
    per_round = sorted(r[2]["rate"] / (2.0 * r[1]["rate"]) for r in rounds)
    efficiency = float(np.median(per_round))
    best_ratio = r2 / (2.0 * r1)
    # the sweep's own cost per run (scheduling, serialisation, the JSON-lines file), measured apart: the
    # 1-worker sweep's time per run less the serial loop's in the same round, as a fraction of a run
    overhead = sorted((r[1]["run_s"] - r["serial_s"]) / r["serial_s"] for r in rounds)
    overhead_frac = float(np.median(overhead))
    overhead_ms = float(np.median([(r[1]["run_s"] - r["serial_s"]) / n * 1e3 for r in rounds]))
    ok_rate, ok_eff = r2 >= TARGET_RATE, efficiency >= TARGET_EFFICIENCY
    ok_over = overhead_frac <= TARGET_OVERHEAD
    verdict = {True: "PASS", False: "MISS"}
    print(f"{CONTROLLER} on {SCENARIO!r} (50 s at 120 Hz), {n} plants from the draft's box (seed {SEED}); best of "
          f"{args.rounds} interleaved rounds; {os.cpu_count()} cores")
    print(f"  {'measurement':<44}{'runs/min':>10}{'x serial':>10}  target")
    print(f"  {'serial loop of CoSimulation.run (baseline)':<44}{serial:>10.0f}{1.0:>10.2f}")
    print(f"  {'sweep, LocalCluster, 1 worker':<44}{r1:>10.0f}{r1 / serial:>10.2f}")
    print(f"  {'sweep, LocalCluster, 2 workers':<44}{r2:>10.0f}{r2 / serial:>10.2f}  >= {TARGET_RATE:g} runs/min  "
          f"{verdict[ok_rate]} (issue 8's >= {TARGET_RATE_FIRST:g}: {verdict[r2 >= TARGET_RATE_FIRST]})")
    print(f"  {'efficiency 1 -> 2 workers, r2 / (2 r1), median':<44}{100 * efficiency:>9.1f}%{'':>10}  >= "
          f"{100 * TARGET_EFFICIENCY:g} %  {verdict[ok_eff]}")
    spread = f"{100 * per_round[0]:.0f}-{100 * per_round[-1]:.0f}%"
    print(f"  {'  (range over the rounds; of the best rates)':<44}{spread:>10}{100 * best_ratio:>9.1f}%")
    print(f"  {'sweep overhead per run, 1 worker - serial':<44}{overhead_ms:>8.1f}ms{100 * overhead_frac:>9.1f}%  "
          f"<= {100 * TARGET_OVERHEAD:g} % of a run  {verdict[ok_over]}")
    print(f"  {'  (range over the rounds, % of a run)':<44}{100 * overhead[0]:>9.1f}%{100 * overhead[-1]:>9.1f}%")
    print(f"  {'  (end to end, with cluster start-up: 1 worker)':<44}{best[1]['rate_end_to_end']:>10.0f}"
          f"{best[1]['rate_end_to_end'] / serial:>10.2f}  start-up {best[1]['elapsed_s'] - best[1]['run_s']:.1f} s")
    print(f"  {'  (end to end, with cluster start-up: 2 workers)':<44}{best[2]['rate_end_to_end']:>10.0f}"
          f"{best[2]['rate_end_to_end'] / serial:>10.2f}  start-up {best[2]['elapsed_s'] - best[2]['run_s']:.1f} s")
    print(f"  checks: both sweeps' metrics equal the serial loop's; {platform.machine()}, Python "
          f"{platform.python_version()}; {time.perf_counter() - started:.0f} s")

    if args.json:
        figures = [
            figure("object runs/min, sweep on 2 workers", r2, "runs/min", f">= {TARGET_RATE:g}", serial,
                   "serial loop of CoSimulation.run", ok_rate),
            figure("efficiency 1 -> 2 workers", 100 * efficiency, "%", f">= {100 * TARGET_EFFICIENCY:g}",
                   100.0, "perfect scaling, 2 x the 1-worker rate", ok_eff),
            figure("sweep overhead per run (1 worker - serial loop)", 100 * overhead_frac, "% of a run",
                   f"<= {100 * TARGET_OVERHEAD:g}", None, None, ok_over),
            figure("object runs/min, sweep on 1 worker", r1, "runs/min", None, serial,
                   "serial loop of CoSimulation.run"),
            figure("object runs/min, serial loop (baseline)", serial, "runs/min"),
            figure("object runs/min, sweep on 2 workers, end to end", best[2]["rate_end_to_end"], "runs/min", None,
                   serial, "serial loop of CoSimulation.run"),
        ]
        report = {"benchmark": "sweep", "controller": CONTROLLER, "scenario": SCENARIO, "runs": n,
                  "rounds": args.rounds, "statistic": "best of interleaved rounds", "figures": figures,
                  "best": {"serial_s": best["serial_s"], "workers_1": best[1], "workers_2": best[2]},
                  "efficiency_per_round": per_round, "efficiency_of_best_rates": best_ratio,
                  "all_rounds": [{"serial_s": r["serial_s"], "workers_1": r[1], "workers_2": r[2]} for r in rounds],
                  "environment": {"machine": platform.machine(), "python": platform.python_version(),
                                  "cores": os.cpu_count(),
                                  "fmu": str(args.fmu) if args.fmu else "built into a temporary directory"}}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
