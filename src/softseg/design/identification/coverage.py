"""What bend an identification experiment explores, against the task's (the plan's or the data's coverage).

A plan is assessed by passing its commands through the regulators' first-order lag and the reduced model; data
by the bends it measured.  When the trials do not span the task's 0..15 deg, k and alpha are extrapolated to
it, and the text says so (docs/design.md, "Coverage").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from softseg.design.identification.reduced_model import simulate_reduced
from softseg.plant_fmu import Parameters, static_theta
from softseg.plant_fmu import variables as _variables

__all__ = ["TASK_RANGE_DEG", "Coverage", "plan_coverage", "count_covering", "regulated_pressures"]

#: The bend the controller is asked for in the experiments: a 15 deg trapezoid from straight.
TASK_RANGE_DEG: tuple[float, float] = (0.0, 15.0)


@dataclass(frozen=True)
class Coverage:
    """What range of bend an experiment explores, against the task's.

    Attributes
    ----------
    source : str
        What was assessed ("draft plan", "coverage plan", "data").
    u_min_psi, u_max_psi : float
        Range of the net actuation u = R(psi) p [psi].
    theta_static_min_deg, theta_static_max_deg : float
        Static bend of that u range, k theta + g(theta) = alpha u [deg].
    theta_min_deg, theta_max_deg : float
        The bend actually reached: simulated (reduced model, regulator lag)
        for a plan, measured for data [deg].
    task_deg : (float, float)
        The bend range the controller is asked for [deg].
    dynamic : str
        "simulated" or "measured".
    n_trials, n_trials_covering : int
        How many trials there are, and how many span the task range on their own.
    """

    source: str
    u_min_psi: float
    u_max_psi: float
    theta_static_min_deg: float
    theta_static_max_deg: float
    theta_min_deg: float
    theta_max_deg: float
    task_deg: tuple[float, float] = TASK_RANGE_DEG
    dynamic: str = "simulated"
    n_trials: int = 0
    n_trials_covering: int = 0

    @property
    def covers_task(self) -> bool:
        """True when the bend reached spans the task range."""
        return self.theta_min_deg <= self.task_deg[0] + 1e-9 and self.theta_max_deg >= self.task_deg[1] - 1e-9

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(coverage)`` (the ``text`` property is the old name)."""
        return self.text

    def __str__(self) -> str:
        return self.to_text()

    @property
    def text(self) -> str:
        """One paragraph for a report: the ranges, and whether k and alpha are extrapolated to the task."""
        lo, hi = self.task_deg

        def f(x):
            return f"{round(x, 1) + 0.0:.1f}"

        s = (f"{self.source}: u in [{f(self.u_min_psi)}, {f(self.u_max_psi)}] psi, static bend "
             f"[{f(self.theta_static_min_deg)}, {f(self.theta_static_max_deg)}] deg, {self.dynamic} bend "
             f"[{f(self.theta_min_deg)}, {f(self.theta_max_deg)}] deg; ")
        why = "(only the gravity torque g(theta) is modelled as nonlinear)"
        if self.covers_task and self.n_trials_covering >= self.n_trials:
            return s + f"this covers the task's {lo:g}..{hi:g} deg" + (" in every trial." if self.n_trials > 1
                                                                       else ".")
        if self.covers_task:
            return (s + f"together the trials cover the task's {lo:g}..{hi:g} deg, but only {self.n_trials_covering}"
                    f" of {self.n_trials} on their own: the k and alpha of the others, whose spread makes the bounds, "
                    f"are extrapolated to the task {why}.")
        gaps = []
        if self.theta_max_deg < hi:
            gaps.append(f"above {f(self.theta_max_deg)} deg")
        if self.theta_min_deg > lo:
            gaps.append(f"below {f(self.theta_min_deg)} deg")
        return (s + f"the task uses {lo:g}..{hi:g} deg, so the linear stiffness k and gain alpha identified from it "
                f"are extrapolated {' and '.join(gaps)} {why}.")


def plan_coverage(plan, params: Parameters | None = None,
                  task_deg: tuple[float, float] = TASK_RANGE_DEG) -> Coverage:
    """The range of u, of the static bend and of the simulated bend of a plan.

    Parameters
    ----------
    plan : ExcitationPlan
        The plan (:func:`softseg.design.identification.excitation.make_plan`).
    params : Parameters, optional
        The plant to assess it on (default: the plan's).
    task_deg : (float, float), optional
        The bend range the controller will use (default 0..15 deg).

    Returns
    -------
    Coverage
        Its ``text`` says whether k and alpha would be extrapolated to the task.

    Notes
    -----
    The simulated bend passes the commands through the regulators' first-order
    lag (``tau_reg_s``, from the pre-inflation) and the reduced model of
    :mod:`softseg.design.identification`.
    """
    P = params if params is not None else plan.params
    u_min = min(float(tr.u_psi.min()) for tr in plan.trials)
    u_max = max(float(tr.u_psi.max()) for tr in plan.trials)
    s_min = min((tr for tr in plan.trials), key=lambda tr: tr.u_psi.min())
    s_max = max((tr for tr in plan.trials), key=lambda tr: tr.u_psi.max())
    th_lo = static_theta(s_min.p_cmd_psi[int(np.argmin(s_min.u_psi))], P)
    th_hi = static_theta(s_max.p_cmd_psi[int(np.argmax(s_max.u_psi))], P)
    ranges = []
    for tr in plan.trials:
        p = regulated_pressures(tr.t_s, tr.p_cmd_psi, P.tau_reg_s, _start_pressures(), P.p_max_psi)
        th = np.degrees(simulate_reduced(tr.t_s, p, P))
        ranges.append((float(th.min()), float(th.max())))
    task = tuple(float(x) for x in task_deg)
    return Coverage(f"{plan.kind} plan", u_min, u_max, math.degrees(th_lo), math.degrees(th_hi),
                    min(r[0] for r in ranges), max(r[1] for r in ranges), task, "simulated", len(ranges),
                    count_covering(ranges, task))


def count_covering(ranges_deg: Sequence[tuple[float, float]], task_deg: tuple[float, float]) -> int:
    """How many (min, max) bend ranges [deg] span the task range on their own."""
    return sum(1 for lo, hi in ranges_deg if lo <= task_deg[0] + 1e-9 and hi >= task_deg[1] - 1e-9)


def _start_pressures() -> tuple[float, float, float]:
    by = {v.name: v.start for v in _variables.STATES}
    return (by["p_1_psi"], by["p_2_psi"], by["p_3_psi"])


def regulated_pressures(t_s, p_cmd_psi, tau_reg_s: float, p0_psi=(1.0, 1.0, 1.0), p_max_psi: float = math.inf):
    """Chamber pressures behind first-order regulators with commands held between samples.

    Exact for zero-order-hold commands: p[n+1] = e^(-h/tau) p[n] + (1 - e^(-h/tau)) clip(c[n]).

    Returns
    -------
    ndarray, shape (n, 3)
        Pressures at the sample times [psi].
    """
    from scipy.signal import lfilter  # scipy is slow to import: only when a plan is assessed

    t = np.asarray(t_s, dtype=float)
    c = np.clip(np.asarray(p_cmd_psi, dtype=float), 0.0, p_max_psi)
    p = np.empty_like(c)
    p[0] = p0_psi
    dt = np.diff(t)
    if dt.size and np.ptp(dt) <= 1e-9 * dt.mean():  # uniform grid: one linear filter per chamber
        a = math.exp(-dt.mean() / tau_reg_s)
        for i in range(c.shape[1]):
            p[1:, i], _ = lfilter([1.0 - a], [1.0, -a], c[:-1, i], zi=[a * p[0, i]])
        return p
    a = np.exp(-dt / tau_reg_s)
    for n in range(len(t) - 1):
        p[n + 1] = a[n] * p[n] + (1.0 - a[n]) * c[n]
    return p
