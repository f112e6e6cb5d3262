"""Wall time of the operating envelope and of ``softseg design`` over it, against one co-simulation in the same run.

    python benchmarks/envelope.py [--fmu PATH] [--workers N] [--quick] [--json PATH]

Figures (``figures`` in the JSON, the convention of benchmarks/run_all.py):

* one co-simulation (SMCWNDOS on ``object``, 50 s): the baseline of every ratio below;
* the envelope's runs (the built-in envelope on the identified box's 10 plants: 200 runs) in this process and on
  ``--workers`` Dask workers, and the speed-up between them;
* ``softseg design`` on the lab fabric's identified box (the README's ``identify --synthetic`` params), with its
  whole verification (42 plants x 4 runs and the envelope): the target is 120 s on this 2-core machine.

Before the envelope (commit b77ab27) the same design took about 40 s here (measured then, not in this run).
``--quick`` runs the envelope's free-motion cases only and skips the design (a smoke test, not the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sweep import figure  # noqa: E402  (the figures' layout of benchmarks/run_all.py, one definition)

DESIGN_TARGET_S = 120.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmu", type=Path, help="an FMI 2.0 segment FMU (default: build one into a temp dir)")
    ap.add_argument("--workers", type=int, default=2, help="Dask workers of the parallel envelope (default 2)")
    ap.add_argument("--quick", action="store_true", help="free-motion cases only, no design")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)

    from softseg.design.identification import identify, synthetic_trials, write_params
    from softseg.design.identification.excitation import make_plan
    from softseg.design.simulation.cosim import CoSimulation
    from softseg.design.simulation.scenario import lab_fabric, load_scenario
    from softseg.design.sweep.envelope_run import run_envelope
    from softseg.design.tuning.box import load_box
    from softseg.design.tuning.gains import Spec, design_gains
    from softseg.plant_fmu.build import build_fmu
    from softseg.realtime.gains import Gains

    with tempfile.TemporaryDirectory() as tmp:
        fmu = args.fmu or build_fmu(Path(tmp) / "segment.fmu").path
        sim = CoSimulation(fmu)
        sc = load_scenario("object")
        sim.run("smcwndos", sc)  # warm-up
        t = time.perf_counter()
        sim.run("smcwndos", sc)
        cosim_s = time.perf_counter() - t

        trials = synthetic_trials(make_plan("draft"), lab_fabric().as_dict(), noise_deg=0.03, fmu=fmu)
        params = write_params(Path(tmp) / "params.toml", identify(trials))
        box = load_box("identified", params=params)
        gains = Gains()

        t = time.perf_counter()
        serial = run_envelope(gains, box, sim=sim, free_only=args.quick, progress=False)
        serial_s = time.perf_counter() - t
        sim.close()
        t = time.perf_counter()
        parallel = run_envelope(gains, box, workers=args.workers, fmu=fmu, free_only=args.quick, progress=False)
        parallel_s = time.perf_counter() - t
        n = len(serial.records)
        assert len(parallel.records) == n
        figures = [
            figure("one co-simulation (smcwndos, object, 50 s)", cosim_s, "s"),
            figure(f"envelope, {n} runs, in this process", serial_s, "s", None, cosim_s, "one co-simulation"),
            figure(f"envelope, {n} runs, on {args.workers} workers", parallel_s, "s", None, serial_s,
                   "the envelope in this process"),
            figure(f"envelope runs/min on {args.workers} workers", 60.0 * n / parallel_s, "runs/min", None,
                   60.0 / cosim_s, "one process's co-simulations/min"),
        ]
        if not args.quick:
            t = time.perf_counter()
            result = design_gains(Spec(), box=box, fmu=fmu, verify=True, workers=args.workers)
            design_s = time.perf_counter() - t
            figures.append(figure("softseg design, identified lab-fabric box, whole verification", design_s, "s",
                                  f"<= {DESIGN_TARGET_S:g}", cosim_s, "one co-simulation",
                                  design_s <= DESIGN_TARGET_S))
            figures.append(figure("design verified (1) or not (0)", float(bool(result.verify and result.verify.ok)),
                                  "", "== 1", None, None, bool(result.verify and result.verify.ok)))

    print("the operating envelope and the design over it; wall time, ratio to its baseline")
    for f in figures:
        ratio = "" if f["ratio"] is None else f"  {f['ratio']:7.2f}x {f['baseline_name']}"
        verdict = "" if f["target"] is None else f"  {f['target']}  {'PASS' if f['pass'] else 'MISS'}"
        print(f"  {f['name']:<62} {f['value']:9.2f} {f['unit']}{ratio}{verdict}")
    print(f"  {platform.machine()}, Python {platform.python_version()}, {os.cpu_count()} cores")
    if args.json:
        args.json.write_text(json.dumps({"benchmark": "envelope", "figures": figures}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
