"""Writes default_trajectories.csv: the segment FMU's co-simulation trajectories at the default parameters.

Made ONCE from branch ``main`` at commit ec04ec4 (before the unmodelled fabric effects existed), with

    PYTHONPATH=src python tests/plant_fmu/golden/make_default_trajectories.py

and kept: ``tests/plant_fmu/test_effects.py`` checks that the FMU with every effect parameter at its default still
produces these numbers (to 1e-12; they are written with 17 significant digits, so bit-for-bit equality is
checkable too).  Do not regenerate it from a later commit: it is the reference for "effects off = the old plant".
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import fmpy

from softseg.plant_fmu import Parameters
from softseg.plant_fmu.build import build_fmu

#: name -> (start values and inputs, stop time [s]); the cases of test_fmu's solve_ivp comparison, at the
#: default h_max_s (1 ms: what the co-simulations use) and one at a finer substep.
CASES = {
    "release": dict(theta=0.3),
    "step3": dict(p_cmd_3_psi=9.0),
    "negative": dict(theta=-0.1, p_cmd_1_psi=4.0, p_cmd_2_psi=6.0),
    "plate": dict(p_cmd_3_psi=20.0, obstacle_present=1.0),
    "clamped": dict(p_cmd_3_psi=40.0),
    "fine": dict(theta=0.2, theta_dot=-1.0, p_cmd_2_psi=12.0, h_max_s=1e-4),
}
OUTPUTS = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi", "tip_x", "tip_y", "tip_z", "tau_ext",
           "in_contact")
STOP_S, STEP_S = 3.0, 0.01


def main() -> int:
    out = Path(__file__).with_name("default_trajectories.csv")
    with tempfile.TemporaryDirectory() as tmp:
        fmu = build_fmu(Path(tmp) / "segment.fmu", fmi_version=2).path
        lines = [line.strip() for line in __doc__.splitlines() if line.strip()]
        rows = ["# " + line for line in lines]
        rows.append("case,time," + ",".join(OUTPUTS))
        for name, start in CASES.items():
            values = {**Parameters().as_dict(), **start}
            res = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", start_values=values, stop_time=STOP_S,
                                    output_interval=STEP_S, output=list(OUTPUTS))
            for r in res:
                rows.append(",".join([name, repr(float(r["time"]))] + [repr(float(r[o])) for o in OUTPUTS]))
    out.write_text("\n".join(rows) + "\n")
    print(f"wrote {out} ({len(rows)} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
