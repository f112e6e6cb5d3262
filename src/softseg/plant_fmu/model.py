"""The segment model in Python: parameters, state derivatives, a reference RK4.

The equations come from the generated modules (``generated/segment_math``
for scalars, ``generated/segment_numpy`` for arrays); this module adds the
parameter set with its checks, the right-hand side for ``solve_ivp``, and a
pure-Python RK4 step that mirrors the FMU's co-simulation step.

Examples
--------
>>> from softseg.plant_fmu import Parameters, segment_math
>>> P = Parameters()
>>> round(segment_math.mass(0.0, P), 6)  # m L^2/16 + m_tip L^2/4 + I_tip [kg m^2]
0.000751
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

from softseg.errors import SoftsegError
from softseg.plant_fmu import variables
from softseg.plant_fmu.generated import segment_math
from softseg.plant_fmu.limits import check_physical, check_ranges

__all__ = ["Parameters", "STATE_NAMES", "INPUT_NAMES", "N_RIGID_STATES", "rhs", "rk4_step", "static_theta"]

STATE_NAMES = tuple(v.name for v in variables.STATES)
INPUT_NAMES = tuple(v.name for v in variables.INPUTS)
_DEFAULT_STATE = tuple(v.start for v in variables.STATES)


def _check(values: Mapping[str, float], source: str) -> None:
    for v in variables.PARAMETERS:
        x = values[v.name]
        if not math.isfinite(x):
            raise SoftsegError(f"{source}: parameter '{v.name}' = {x!r} is not finite")
        if v.lower == ">0" and not x > 0 or v.lower == ">=0" and not x >= 0:
            raise SoftsegError(f"{source}: parameter '{v.name}' = {x!r} must be {v.lower[:-1]} {v.lower[-1]}")
    for expr, why in variables.RELATIONS:
        if not eval(expr, {"__builtins__": {}}, dict(values)):  # our own fixed expressions
            raise SoftsegError(f"{source}: parameters violate {expr}: {why}")
    check_physical(values, source)   # alpha, m, I_tip > 0 (limits.py; the FMU refuses the same)
    check_ranges(values, source)     # and every parameter within its documented range (limits.RANGES)


@dataclasses.dataclass(frozen=True)
class _ParametersBase:
    def __post_init__(self):
        _check(dataclasses.asdict(self), "Parameters")

    def replace(self, **changes: float) -> Parameters:
        """A copy with some values changed (checked like the original)."""
        unknown = set(changes) - set(variables.DEFAULT_PARAMETERS)
        if unknown:
            raise SoftsegError(f"Parameters: unknown parameter {sorted(unknown)[0]!r}")
        return dataclasses.replace(self, **{k: float(x) for k, x in changes.items()})

    @classmethod
    def from_mapping(cls, values: Mapping[str, float], source: str = "parameters") -> Parameters:
        """Defaults overridden by ``values``; unknown keys and bad values raise
        :class:`~softseg.SoftsegError` naming ``source`` and the key."""
        known = variables.DEFAULT_PARAMETERS
        for key, x in values.items():
            if key not in known:
                raise SoftsegError(f"{source}: unknown parameter {key!r}")
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise SoftsegError(f"{source}: parameter {key!r} = {x!r} is not a number")
        merged = {**known, **{k: float(x) for k, x in values.items()}}
        _check(merged, source)
        return cls(**merged)

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


#: Plant parameters (SI, radians; psi and degrees where the name says).
#: Fields and defaults come from :data:`softseg.plant_fmu.variables.VARIABLES`.
Parameters = dataclasses.make_dataclass(
    "Parameters",
    [(v.name, float, dataclasses.field(default=v.start)) for v in variables.PARAMETERS],
    bases=(_ParametersBase,),
    frozen=True,
)
Parameters.__module__ = __name__
Parameters.__doc__ = "Plant parameters; see docs/model.md for units and provenance.\n\n" + "\n".join(
    f"{v.name} : float  [{v.unit}] {v.description} (default {v.start:g})" for v in variables.PARAMETERS
)


#: Number of states of the reduced model (theta, theta_dot, p_1..p_3): the effect states follow them.
N_RIGID_STATES = 5
_N_STATES = len(STATE_NAMES)
_EFFECT_START = _DEFAULT_STATE[N_RIGID_STATES:]
_STATEFUL_EFFECTS = ("fabric_hyst_torque", "reg_hyst_psi")  # amplitudes of the Dahl states


def _padding(P, n: int, source: str) -> tuple[float, ...]:
    """Effect states to append to a reduced state of length ``n`` (none for a full state).

    A reduced state (the five states of the nominal model, as before the effects existed) is exact only
    while every effect with a state is off: their states then stay at their start values (0).
    """
    if n == _N_STATES:
        return ()
    if n != N_RIGID_STATES:
        raise SoftsegError(f"{source}: a state has {N_RIGID_STATES} or {_N_STATES} entries ({', '.join(STATE_NAMES)}), "
                           f"not {n}")
    on = [name for name in _STATEFUL_EFFECTS if getattr(P, name) != 0.0]
    if on:
        raise SoftsegError(f"{source}: parameter {on[0]!r} = {getattr(P, on[0])!r} gives the plant effect states; "
                           f"pass all {_N_STATES} states")
    return _EFFECT_START


def rhs(P, p_cmd_psi=(1.0, 1.0, 1.0), obstacle_present: float = 0.0):
    """Right-hand side ``f(t, x)`` for :func:`scipy.integrate.solve_ivp`.

    ``x`` = (theta, theta_dot, p_1_psi, p_2_psi, p_3_psi, tau_hyst, p_hyst_1_psi .. p_hyst_3_psi), or only
    its first five entries while the hysteresis effects are off (their states then stay 0); ``f``
    returns as many entries as ``x`` has.  Inputs constant.
    """
    c1, c2, c3 = (float(c) for c in p_cmd_psi)
    der = segment_math.derivatives

    def f(t, x):
        n = len(x)
        full = (*x, *_padding(P, n, "rhs"))
        return list(der(*full, c1, c2, c3, obstacle_present, P))[:n]

    return f


def rk4_step(x, inputs, h: float, P, h_max_s: float | None = None):
    """One co-simulation step of length ``h`` [s] exactly as the FMU takes it:
    ``ceil(h / h_max_s)`` classic RK4 substeps with inputs held constant.

    ``x`` has all the FMU's states, or the first five while the hysteresis effects are off (as
    :func:`rhs`); the result has as many.  Pure Python (the benchmark baseline and a reference for
    the C code).
    """
    n = max(1, math.ceil(h / (h_max_s or P.h_max_s) - 1e-12))
    dt = h / n
    der = segment_math.derivatives
    size = len(x)
    x = (*x, *_padding(P, size, "rk4_step"))
    for _ in range(n):
        k1 = der(*x, *inputs, P)
        k2 = der(*(xi + 0.5 * dt * ki for xi, ki in zip(x, k1)), *inputs, P)
        k3 = der(*(xi + 0.5 * dt * ki for xi, ki in zip(x, k2)), *inputs, P)
        k4 = der(*(xi + dt * ki for xi, ki in zip(x, k3)), *inputs, P)
        x = tuple(xi + dt / 6.0 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))
    return x[:size]


def static_theta(p_psi, P, lo: float = -math.pi / 2, hi: float = math.pi / 2) -> float:
    """Bending angle [rad] where the spring torque plus g(theta) equals alpha R(psi) p, by bisection.

    The spring torque is :func:`segment_math.elastic_torque` (k theta, plus the stiffening with bend
    and pressure when it is on); hysteresis is taken as relaxed (tau_hyst = 0).  Without gravity and
    stiffening this is alpha R p / k, the hand formula.
    """
    u = sum(r * p for r, p in zip(segment_math.actuation_row(P), p_psi))
    p1, p2, p3 = (float(p) for p in p_psi)

    def residual(th):
        return segment_math.elastic_torque(th, p1, p2, p3, P) + segment_math.gravity(th, P) - P.alpha * u

    if residual(lo) > 0 or residual(hi) < 0:
        raise SoftsegError(f"static_theta: no equilibrium in [{lo:.3g}, {hi:.3g}] rad for u = {u:.4g} psi")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if residual(mid) < 0 else (lo, mid)
    return 0.5 * (lo + hi)
