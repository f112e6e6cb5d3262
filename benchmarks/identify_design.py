"""Wall time of identification and of gain design, against one co-simulation measured in the same run.

    python benchmarks/identify_design.py [--fmu PATH] [--json PATH]

Targets on this machine: identification of 9 x 60 s synthetic trials <= 5 s, ``design`` at the default spec
<= 120 s with the operating envelope in its verification (issue 26; it was <= 10 s before the envelope).
Synthetic trials are generated first (timed separately); identification is timed on them.
``design`` runs with the documented plant and the draft's bounds (the default spec), with its co-simulated
verification, as the command does.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fmu", help="segment FMU (default: build one into a temporary folder)")
    ap.add_argument("--json", help="also write the figures as JSON")
    args = ap.parse_args(argv)

    from softseg.design.identification import identify, synthetic_trials
    from softseg.design.identification.excitation import make_plan
    from softseg.design.simulation.cosim import CoSimulation
    from softseg.design.simulation.scenario import load_scenario
    from softseg.design.tuning.gains import Spec, design_gains
    from softseg.plant_fmu.build import build_fmu

    with tempfile.TemporaryDirectory() as tmp:
        fmu = Path(args.fmu) if args.fmu else build_fmu(Path(tmp) / "segment.fmu").path
        sim = CoSimulation(fmu)
        sc = load_scenario("object")
        sim.run("smcwndos", sc)  # warm-up
        t = time.perf_counter()
        sim.run("smcwndos", sc)
        cosim_s = time.perf_counter() - t
        sim.close()

        t = time.perf_counter()
        trials = synthetic_trials(make_plan("draft"), {"k": 0.6, "d": 1.0}, noise_deg=0.03, fmu=fmu)
        trials_s = time.perf_counter() - t
        t = time.perf_counter()
        identify(trials)
        identify_s = time.perf_counter() - t

        t = time.perf_counter()
        design_gains(Spec(), fmu=fmu, verify=True)
        design_s = time.perf_counter() - t

    rows = [
        ("one co-simulation (smcwndos, object, 50 s)", cosim_s, None),
        ("synthetic trials, 9 x 60 s through the FMU", trials_s, None),
        ("identification of those 9 trials", identify_s, 5.0),
        # over the draft's bounds no gains pass the envelope (docs/design.md, "What it finds"): the time to that
        # refusal, every candidate verified; the design over an identified box is benchmarks/envelope.py's
        ("design at the default spec (draft bounds), with verification", design_s, 120.0),
    ]
    print("identification and design; wall time [s], ratio to one co-simulation")
    for name, s, target in rows:
        verdict = "" if target is None else f"<= {target:g} s  {'PASS' if s <= target else 'MISS'}"
        print(f"  {name:<62} {s:7.2f}  {s / cosim_s:6.1f}x  {verdict}")
    print(f"  {platform.machine()}, Python {platform.python_version()}")
    if args.json:
        Path(args.json).write_text(json.dumps({name: {"seconds": s, "ratio_to_cosim": s / cosim_s, "target_s": tg}
                                               for name, s, tg in rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
