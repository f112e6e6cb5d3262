"""Wall time of the default report (``softseg report``) with the share of each stage.

    python benchmarks/report.py [--quick] [--json PATH]

Target on this machine (the issue): the default report in <= 60 s.  Stage times are read from the
pipeline's own progress lines (the time between consecutive ``[i/7]`` messages); the baseline measured in
the same run is one co-simulation, so the figure can be compared across machines as a ratio.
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
    ap.add_argument("--quick", action="store_true", help="time the --quick report instead")
    ap.add_argument("--json", help="also write the figures as JSON")
    args = ap.parse_args(argv)

    from softseg.design.simulation.cosim import CoSimulation
    from softseg.design.simulation.scenario import load_scenario
    from softseg.plant_fmu.build import build_fmu
    from softseg.reports.report import build_report

    with tempfile.TemporaryDirectory() as tmp:
        fmu = build_fmu(Path(tmp) / "segment.fmu").path  # built outside the timed run, as a cached build would be
        sim = CoSimulation(fmu)
        sim.run("smcwndos", load_scenario("object"))
        t = time.perf_counter()
        sim.run("smcwndos", load_scenario("object"))
        cosim_s = time.perf_counter() - t
        sim.close()

        marks = []

        def progress(msg: str) -> None:
            marks.append((time.perf_counter(), msg))

        t0 = time.perf_counter()
        result = build_report(Path(tmp) / "report.pdf", quick=args.quick, progress=progress, fmu=fmu)
        total = time.perf_counter() - t0

    stages, last = [], t0
    for t, msg in marks:
        if msg.startswith("["):
            stages.append((msg.split("]")[0] + "] " + msg.split("]")[1].strip()[:60], t - last))
            last = t
    print(f"{'quick' if args.quick else 'default'} report: {result.n_pages} pages in {total:.1f} s "
          f"(target <= 60 s: {'PASS' if total <= 60 else 'MISS'}); one co-simulation {cosim_s:.2f} s "
          f"-> {total / cosim_s:.0f}x")
    for name, s in stages:
        print(f"  {s:6.2f} s  {100 * s / total:5.1f} %  {name}")
    print(f"  {platform.machine()}, Python {platform.python_version()}")
    if args.json:
        Path(args.json).write_text(json.dumps({"total_s": total, "cosim_s": cosim_s, "target_s": 60.0,
                                               "stages": [{"stage": n, "seconds": s} for n, s in stages]},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
