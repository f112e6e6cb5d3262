"""Reference runs of the plant the tests compare against: fmpy's own co-simulation and solve_ivp on the model."""

from __future__ import annotations

import numpy as np

from softseg.plant_fmu import Parameters, rhs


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
