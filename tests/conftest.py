"""Shared fixtures: FMUs built once per session into a temporary folder."""

from __future__ import annotations

import numpy as np
import pytest

from softseg.plant_fmu import Parameters, rhs


@pytest.fixture(scope="session")
def fmu2(tmp_path_factory):
    from softseg.plant_fmu.build import build_fmu

    return build_fmu(tmp_path_factory.mktemp("fmu2") / "segment.fmu", fmi_version=2).path


@pytest.fixture(scope="session")
def sim(fmu2):
    """One co-simulation master on the session's FMU (loaded once, reset between runs)."""
    from softseg.design.simulation.cosim import CoSimulation

    s = CoSimulation(fmu2)
    yield s
    s.close()


@pytest.fixture(scope="session")
def fmu3(tmp_path_factory):
    from softseg.plant_fmu.build import build_fmu

    return build_fmu(tmp_path_factory.mktemp("fmu3") / "segment3.fmu", fmi_version=3).path


def simulate_fmu_cs(fmu, params: Parameters, theta0=0.0, theta_dot0=0.0, p_cmd=(1.0, 1.0, 1.0),
                    obstacle=0.0, stop_time=1.0, step=1e-3, output=("theta", "theta_dot")):
    """Co-simulation through fmpy with constant inputs; returns the result array."""
    import fmpy

    start = {**params.as_dict(), "theta": theta0, "theta_dot": theta_dot0,
             "p_cmd_1_psi": p_cmd[0], "p_cmd_2_psi": p_cmd[1], "p_cmd_3_psi": p_cmd[2],
             "obstacle_present": obstacle}
    return fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", start_values=start, stop_time=stop_time,
                             output_interval=step, output=list(output))


def simulate_python(params: Parameters, theta0=0.0, theta_dot0=0.0, p_cmd=(1.0, 1.0, 1.0), obstacle=0.0,
                    stop_time=1.0, step=1e-3, p0=(1.0, 1.0, 1.0), method="DOP853"):
    """solve_ivp (tight tolerances) on the generated Python model; returns (t, y)."""
    from scipy.integrate import solve_ivp

    t = np.arange(0.0, stop_time + step / 2, step)
    sol = solve_ivp(rhs(params, p_cmd, obstacle), (0.0, t[-1]), [theta0, theta_dot0, *p0], method=method,
                    t_eval=t, rtol=1e-11, atol=1e-13)
    assert sol.success, sol.message
    return sol.t, sol.y
