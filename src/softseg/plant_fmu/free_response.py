"""Free response of the segment FMU, checked against the Python model.

The segment is released at rest from ``theta0`` with every chamber at the
1 psi pre-inflation (no net actuation), in co-simulation through fmpy; the
same release is integrated with :func:`scipy.integrate.solve_ivp` on the
generated Python model, so the summary doubles as a consistency check.

Examples
--------
>>> from softseg.plant_fmu.free_response import free_response
>>> r = free_response("softseg-out/softseg_segment.fmu")   # doctest: +SKIP
>>> print(r.summary())                                      # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softseg.errors import SoftsegError
from softseg.plant_fmu.build import fmu_file
from softseg.plant_fmu.model import Parameters, rhs
from softseg.ranges import (
    FREE_RESPONSE_S,
    FREE_RESPONSE_STEP,
    FREE_RESPONSE_THETA0,
    MAX_FREE_RESPONSE_POINTS,
    check_work,
)

__all__ = ["FreeResponse", "free_response", "check_free_response"]


@dataclass
class FreeResponse:
    """Result of :func:`free_response`; ``summary()`` for text, ``plot()`` to draw."""

    fmu: Path
    time_s: np.ndarray
    theta_rad: np.ndarray
    theta_reference_rad: np.ndarray  # solve_ivp on the Python model
    tip_z_m: np.ndarray
    params: Parameters

    @property
    def max_difference_rad(self) -> float:
        return float(np.max(np.abs(self.theta_rad - self.theta_reference_rad)))

    def time_to_fraction(self, fraction: float = math.exp(-1), reference: bool = False) -> float:
        """First time [s] at which theta falls to ``fraction`` of its start (nan if never)."""
        th = self.theta_reference_rad if reference else self.theta_rad
        below = np.nonzero(np.abs(th) <= fraction * abs(th[0]))[0]
        if len(below) == 0:
            return math.nan
        i = below[0]
        if i == 0:
            return 0.0
        # linear interpolation between the samples around the crossing
        t0, t1, y0, y1 = self.time_s[i - 1], self.time_s[i], abs(th[i - 1]), abs(th[i])
        target = fraction * abs(th[0])
        return float(t0 + (y0 - target) / (y0 - y1) * (t1 - t0))

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``summary()`` is the old name)."""
        return self.summary()

    def __str__(self) -> str:
        return self.to_text()

    def summary(self) -> str:
        deg = math.degrees
        t_e, t_e_ref = self.time_to_fraction(), self.time_to_fraction(reference=True)
        lines = [
            f"free response of {self.fmu}",
            f"  released at rest from theta = {deg(self.theta_rad[0]):.3f} deg, chambers at 1 psi "
            f"(k = {self.params.k:g} N.m/rad, d = {self.params.d:g} N.m.s/rad)",
        ]
        end = float(self.time_s[-1])
        for t in sorted({min(t, end) for t in (0.5, 1.0, 2.0, end)}):
            i = int(np.argmin(np.abs(self.time_s - t)))
            lines.append(f"  t = {self.time_s[i]:5.2f} s   theta = {deg(self.theta_rad[i]):8.4f} deg   "
                         f"tip_z = {self.tip_z_m[i] * 1000:7.2f} mm")
        lines.append(f"  time to theta0/e: FMU {t_e:.4f} s, solve_ivp on the Python model {t_e_ref:.4f} s")
        lines.append(f"  largest |theta_FMU - theta_python| = {self.max_difference_rad:.2e} rad")
        return "\n".join(lines)

    def plot(self, ax=None):
        """Draw theta over time (FMU and Python reference); returns the axes."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots()
        ax.plot(self.time_s, np.degrees(self.theta_rad), label="FMU (fmpy, CS)")
        ax.plot(self.time_s, np.degrees(self.theta_reference_rad), "--", label="Python model (solve_ivp)")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("theta [deg]")
        ax.legend()
        return ax


def check_free_response(theta0_deg: float, stop_time_s: float, step_s: float) -> None:
    """The arguments of :func:`free_response` within their ranges, and the work it would do within its bound
    (the work-size rule: one recorded point per step, for fmpy and for solve_ivp); one-line SoftsegError."""
    FREE_RESPONSE_THETA0.check(theta0_deg, "free_response: theta0_deg")
    FREE_RESPONSE_S.check(stop_time_s, "free_response: stop_time_s")
    FREE_RESPONSE_STEP.check(step_s, "free_response: step_s")
    check_work(stop_time_s / step_s, MAX_FREE_RESPONSE_POINTS, f"free response of {stop_time_s:g} s in steps of "
               f"{step_s:g} s", "points")


def free_response(fmu, theta0_deg: float = 10.0, stop_time_s: float = 5.0, step_s: float = 0.01,
                  params: Parameters | None = None) -> FreeResponse:
    """Release the segment from ``theta0_deg`` and record theta.

    Parameters
    ----------
    fmu : path
        The segment FMU (FMI 2 or 3).
    theta0_deg : float
        Initial bending angle [deg]; at rest.
    stop_time_s, step_s : float
        Duration and co-simulation communication step [s].
    params : Parameters, optional
        Plant parameters; defaults of the table when omitted.
    """
    import fmpy
    from scipy.integrate import solve_ivp

    fmu = fmu_file(fmu)
    check_free_response(theta0_deg, stop_time_s, step_s)
    P = params or Parameters()
    theta0 = math.radians(theta0_deg)
    start = {**P.as_dict(), "theta": theta0}
    res = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", start_values=start, stop_time=stop_time_s,
                            output_interval=step_s,  # the CS communication step in fmpy
                            output=["theta", "tip_z"])
    t = res["time"]
    sol = solve_ivp(rhs(P), (0.0, stop_time_s), [theta0, 0.0, 1.0, 1.0, 1.0], method="LSODA",
                    t_eval=t, rtol=1e-10, atol=1e-12)
    if not sol.success:
        raise SoftsegError(f"solve_ivp failed on the Python model: {sol.message}")
    return FreeResponse(fmu, t, res["theta"], sol.y[0], res["tip_z"], P)
