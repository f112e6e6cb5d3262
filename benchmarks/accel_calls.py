"""Per-call cost of the compiled hot path's entry points (softseg.accel), compiled and pure, in one run.

Each configuration runs in a fresh interpreter, round robin over ``--repeats`` rounds (after a warm-up round);
a figure is the best of its rounds, each the best of 7 x 20 000 calls timed with ``time.thread_time`` (the
CPU time of the calling thread: a preemption by another process is not counted).

* ``default`` -- the build of the current sources in the cache (``softseg accel build``);
* ``pure``    -- ``SOFTSEG_PURE_PYTHON=1``: the ``.py`` files (the Pi's code);
* ``baseline`` (with ``--baseline-rev REV``) -- the package at git revision REV (``git archive``), with whatever
  build of its sources the same cache holds.

    python benchmarks/accel_calls.py [--repeats 3] [--baseline-rev REV] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve()
CALLS = (  # (label, statement); the set-up is CHILD's
    ("segment_math.drift_and_gain", "drift_and_gain(0.1, 0.2, P)"),
    ("PressureAllocator.allocate", "alloc.allocate(3.0)"),
    ("ThetaEstimator.update", "est.update(0.01, 0.002, 0.1)"),
    ("reference.trapezoid_deg", "trapezoid_deg(12.0, 0.0, 15.0, 1.0, 2.0, 15.0)"),
    ("SMCWNDOS.step (with allocation)", "ctrl.step(1.0, 0.1, 0.2, (0.1, 0.0, 0.0))"),
)
CHILD = """
import json, sys, time, timeit
from softseg import accel
from softseg.plant_fmu import Parameters
from softseg.plant_fmu.generated.segment_math import drift_and_gain
from softseg.realtime.controllers import make_controller
from softseg.realtime.reference import trapezoid_deg
from softseg.realtime.sensing import ThetaEstimator
P = Parameters()
ctrl = make_controller("smcwndos", P)
alloc = ctrl.allocator
est = ThetaEstimator(P, 120.0, 12.0)
est.update(0.01, 0.0, 0.1)
n = 20_000
out = {label: min(timeit.repeat(stmt, globals=globals(), number=n, repeat=7, timer=time.thread_time)) / n * 1e9
       for label, stmt in json.loads(sys.argv[1])}
try:
    out["(compiled)"] = sorted(m.rsplit(".", 1)[1] for m, s in accel.status()["modules"].items() if s == "compiled")
except AttributeError:  # a baseline before softseg.accel
    out["(compiled)"] = []
print(json.dumps(out))
"""


def run_child(src: Path, extra_env: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src), **extra_env}
    r = subprocess.run([sys.executable, "-c", CHILD, json.dumps(CALLS)], env=env, capture_output=True, text=True,
                       check=True)
    return json.loads(r.stdout)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds; the best is reported")
    ap.add_argument("--baseline-rev", help="also measure the package at this git revision")
    ap.add_argument("--json", type=Path, help="also write the figures here (benchmarks/run_all.py's layout)")
    args = ap.parse_args(argv)
    src = HERE.parents[1] / "src"
    pure_env = {"SOFTSEG_PURE_PYTHON": "1"}
    with tempfile.TemporaryDirectory(prefix="softseg-accel-calls-") as tmp:
        configs = {"default": (src, {}), "pure": (src, pure_env)}
        if args.baseline_rev:
            archive = subprocess.run(["git", "-C", str(HERE.parents[1]), "archive", args.baseline_rev, "src"],
                                     capture_output=True, check=True)
            subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
            configs[f"baseline {args.baseline_rev}"] = (Path(tmp) / "src", {})
        best: dict[str, dict] = {}
        for r in range(args.repeats + 1):
            for name, (where, env) in configs.items():
                got = run_child(where, env)
                if r == 0:
                    continue   # the warm-up round
                prev = best.setdefault(name, got)
                for label, _ in CALLS:
                    prev[label] = min(prev[label], got[label])
    names = list(configs)
    print(f"ns per call, best of {args.repeats} interleaved rounds of 7 x 20 000 calls (time.thread_time)")
    print(f"  {'call':34s}" + "".join(f"{n:>22s}" for n in names))
    for label, _ in CALLS:
        print(f"  {label:34s}" + "".join(f"{best[n][label]:22.0f}" for n in names))
    for n in names:
        print(f"  compiled in {n}: {', '.join(best[n]['(compiled)']) or 'none'}")
    if args.json:
        pure = best["pure"]
        figures = [{"name": f"{label}, {n}", "value": best[n][label], "unit": "ns/call", "target": None,
                    "baseline": pure[label], "baseline_name": "pure", "ratio": best[n][label] / pure[label],
                    "pass": None} for label, _ in CALLS for n in names if n != "pure"]
        args.json.write_text(json.dumps({"repeats": args.repeats, "configurations": best, "figures": figures},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
