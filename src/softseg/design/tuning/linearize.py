"""Linearisation of the segment plant at a held bending angle.

An operating point is an equilibrium of eq 7 with the regulators at rest, its pressures from the rig's own
allocation; the plant is linearised there twice, independently, from the generated numpy model
(:func:`linearize_numpy`) and from the Model Exchange FMU (:func:`linearize_fmu`, :class:`FMULinearizer`), both
as a :class:`control.StateSpace` (states theta, theta_dot, p_1..3, the three commands in, theta out);
:func:`reduce_to_net` projects it onto the net actuation the loop analysis uses.  The derivation is in
docs/design.md, "The linearisation".

Examples
--------
>>> from softseg.design.tuning.linearize import operating_point, linearize_numpy, reduce_to_net
>>> op = operating_point(0.2)
>>> sys5 = linearize_numpy(op)
>>> sys5.nstates, sys5.ninputs, sys5.noutputs
(5, 3, 1)
>>> plant = reduce_to_net(sys5, op)
>>> plant.nstates
3
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softseg.design.simulation.fmu_instance import MODEL_EXCHANGE, FmuInstance
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, segment_math, segment_numpy, variables
from softseg.realtime.allocation import PressureAllocator

__all__ = ["STATES", "INPUTS", "NET_STATES", "OperatingPoint", "operating_point", "linearize_numpy",
           "FMULinearizer", "linearize_fmu", "allocation_gain", "with_net_input", "reduce_to_net", "net_plant"]

#: State names of the full linear plant (the FMU's states of the nominal model; the effect states are held at 0).
STATES = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi")
_N_FMU_STATES = len(variables.STATES)   # kept for the relaxed effect states below
_N_EFFECT_STATES = _N_FMU_STATES - len(STATES)  # the unmodelled effects' states (tau_hyst, p_hyst_*)
#: Inputs of the full linear plant (the FMU's pressure commands).
INPUTS = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi")
#: States of the net-actuation plant (:func:`reduce_to_net`).
NET_STATES = ("theta", "theta_dot", "p_net_psi")


@dataclass(frozen=True)
class OperatingPoint:
    """An equilibrium of the plant holding ``theta0`` (see :func:`operating_point`).

    Attributes
    ----------
    theta0 : float
        Held bending angle [rad].
    u0 : float
        Net actuation that holds it, ``(k theta0 + g(theta0)) / alpha`` [psi].
    p0 : tuple of 3 float
        Chamber pressures = commands at rest [psi], from the allocation.
    u_applied : float
        ``R(psi) . p0`` [psi]; differs from u0 when the allocation saturates.
    feasible : bool
        The pressures can hold theta0 (the allocation does not saturate).
    params : Parameters
        The (true) plant the equilibrium belongs to.
    p_pre_psi : float
        Pre-inflation floor of the allocation [psi].
    """

    theta0: float
    u0: float
    p0: tuple[float, float, float]
    u_applied: float
    feasible: bool
    params: Parameters = field(repr=False)
    p_pre_psi: float = 1.0

    @property
    def theta0_deg(self) -> float:
        """theta0 in degrees."""
        return math.degrees(self.theta0)

    @property
    def x0(self) -> np.ndarray:
        """The five states (theta, theta_dot, p_1, p_2, p_3) at rest."""
        return np.array([self.theta0, 0.0, *self.p0])

    @property
    def inputs0(self) -> np.ndarray:
        """The three pressure commands at rest (equal to the pressures)."""
        return np.array(self.p0)

    @property
    def row(self) -> tuple[float, float, float]:
        """R(psi) of the plant, ``u = row . p``."""
        return segment_math.actuation_row(self.params)

    def allocator(self) -> PressureAllocator:
        """The rig's allocation for this plant's R(psi) and pressure limit."""
        return PressureAllocator(self.row, p_pre_psi=self.p_pre_psi, p_max_psi=self.params.p_max_psi)


def operating_point(theta0: float, params: Parameters | None = None, *, p_pre_psi: float = 1.0) -> OperatingPoint:
    """The equilibrium holding ``theta0`` [rad] on the plant ``params``.

    Parameters
    ----------
    theta0 : float
        Bending angle to hold [rad].
    params : Parameters, optional
        The plant (default: the nominal table).
    p_pre_psi : float, optional
        Pre-inflation floor of the allocation [psi] (the controllers' default 1 psi).

    Returns
    -------
    OperatingPoint
        With ``feasible = False`` when the pressure limits cannot give u0
        (the pressures are then the nearest reachable ones and the state is
        not an equilibrium).

    Examples
    --------
    >>> op = operating_point(math.radians(15.0))
    >>> round(op.u0, 2), op.p0[2] > op.p0[0], op.feasible
    (7.18, True, True)
    """
    P = params or Parameters()
    theta0 = float(theta0)
    u0 = (P.k * theta0 + segment_math.gravity(theta0, P)) / P.alpha
    alloc = PressureAllocator(segment_math.actuation_row(P), p_pre_psi=p_pre_psi, p_max_psi=P.p_max_psi)
    a = alloc.allocate(u0)
    return OperatingPoint(theta0, u0, a.p_psi, a.u_applied, not a.saturated, P, p_pre_psi)


def _as_ss(A, B, name: str):
    import control

    C = np.zeros((1, 5))
    C[0, 0] = 1.0
    return control.ss(A, B, C, np.zeros((1, 3)), states=list(STATES), inputs=list(INPUTS), outputs=["theta"],
                      name=name)


def _central_jacobian(fun, z0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """d fun / d z by central differences; ``fun`` maps an (8, n) array of columns to (5, n)."""
    n = len(z0)
    Z = np.repeat(z0[:, None], 2 * n, axis=1)
    idx = np.arange(n)
    Z[idx, 2 * idx] += steps
    Z[idx, 2 * idx + 1] -= steps
    F = fun(Z)
    return (F[:, 0::2] - F[:, 1::2]) / (2.0 * steps)


def _steps(op: OperatingPoint, rel_step: float) -> np.ndarray:
    z0 = np.concatenate([op.x0, op.inputs0])
    return rel_step * np.maximum(np.abs(z0), 1.0)  # rad, rad/s, psi: unit scales


def linearize_numpy(op: OperatingPoint, *, rel_step: float = 1e-6):
    """Linear plant at ``op`` from the generated numpy model.

    Parameters
    ----------
    op : OperatingPoint
        From :func:`operating_point`.
    rel_step : float, optional
        Finite-difference step, relative to max(|value|, 1) of each state and
        input (rad, rad/s, psi).  The default keeps the truncation error near
        (1e-6 / 0.01)^2 = 1e-8 of the smooth-sign scale theta_s = 0.01 rad
        and the rounding error near 1e-10.

    Returns
    -------
    control.StateSpace
        States theta, theta_dot, p_1_psi, p_2_psi, p_3_psi; inputs
        p_cmd_1_psi, p_cmd_2_psi, p_cmd_3_psi; output theta.

    Examples
    --------
    >>> sys5 = linearize_numpy(operating_point(0.1))
    >>> round(float(sys5.A[2, 2]), 6)   # regulator pole -1/tau_reg
    -10.0
    """
    P = op.params
    z0 = np.concatenate([op.x0, op.inputs0])
    steps = _steps(op, rel_step)

    def fun(Z):
        # the effect states (hysteresis) held at their relaxed value 0: the linear plant is the nominal one's
        relaxed = np.zeros((_N_EFFECT_STATES, Z.shape[1]))
        out = segment_numpy.derivatives(*Z[:5], *relaxed, *Z[5:], np.zeros(Z.shape[1]), P)[:5]
        return np.array([np.broadcast_to(np.asarray(o, dtype=float), Z.shape[1]) for o in out])

    J = _central_jacobian(fun, z0, steps)
    return _as_ss(J[:, :5], J[:, 5:], "segment_numpy")


class FMULinearizer:
    """The plant's Model Exchange FMU, loaded once, for derivatives and linearisation.

    Parameters
    ----------
    fmu : path, optional
        An FMI 2.0 FMU of the segment with Model Exchange; built (cached)
        in the user cache folder (``fmu_cache_dir``) when omitted.

    Examples
    --------
    >>> with FMULinearizer() as lin:              # doctest: +SKIP
    ...     sys5 = lin.linearize(operating_point(0.2))
    """

    def __init__(self, fmu: str | Path | None = None):
        self._inst = FmuInstance(fmu, kind=MODEL_EXCHANGE, name="linearize")
        self.fmu_path = self._inst.fmu_path
        self._params: dict | None = None
        self._inputs = self._inst.port((*INPUTS, "obstacle_present"))

    def close(self) -> None:
        """Free the FMU instance and delete its extracted folder (idempotent)."""
        self._inst.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _setup(self, P: Parameters) -> None:
        values = P.as_dict()
        if values == self._params:
            return
        self._inst.initialize(values)
        self._params = values

    def derivatives(self, x, p_cmd, params: Parameters | None = None) -> np.ndarray:
        """fmi2GetDerivatives at the states ``x`` (5) and pressure commands ``p_cmd`` (3), plate absent."""
        if self._inst.closed:
            raise SoftsegError("FMULinearizer: the FMU is closed")
        self._setup(params or Parameters())
        self._inputs.set([float(c) for c in p_cmd] + [0.0])
        # the effect states relaxed (0), as linearize_numpy; the rigid plant's five derivatives
        self._inst.set_continuous_states([float(v) for v in x] + [0.0] * _N_EFFECT_STATES)
        return np.array(self._inst.get_derivatives()[:5])

    def linearize(self, op: OperatingPoint, *, rel_step: float = 1e-6):
        """Linear plant at ``op`` by central differences of the FMU's derivatives.

        Same steps, states, inputs and output as :func:`linearize_numpy`.
        """
        z0 = np.concatenate([op.x0, op.inputs0])
        steps = _steps(op, rel_step)

        def fun(Z):
            return np.array([self.derivatives(Z[:5, j], Z[5:, j], op.params) for j in range(Z.shape[1])]).T

        J = _central_jacobian(fun, z0, steps)
        return _as_ss(J[:, :5], J[:, 5:], "segment_fmu")


def linearize_fmu(op: OperatingPoint, fmu: str | Path | FMULinearizer | None = None, *, rel_step: float = 1e-6):
    """Linear plant at ``op`` from the Model Exchange FMU (see :class:`FMULinearizer`).

    Parameters
    ----------
    op : OperatingPoint
    fmu : path or FMULinearizer, optional
        An open :class:`FMULinearizer` is reused (cheaper for many points);
        a path (or None: the cached build) is loaded and closed again.
    rel_step : float, optional
        As in :func:`linearize_numpy`.

    Returns
    -------
    control.StateSpace
    """
    if isinstance(fmu, FMULinearizer):
        return fmu.linearize(op, rel_step=rel_step)
    with FMULinearizer(fmu) as lin:
        return lin.linearize(op, rel_step=rel_step)


def allocation_gain(op: OperatingPoint, *, step: float = 1e-6) -> np.ndarray:
    """The allocation's local gain dp/du [psi/psi] at the operating point.

    The allocation is piecewise linear in u; the gain is its central
    difference (the mean of both sides at a kink, e.g. at u = 0 where the
    helping chambers change).  While the allocation does not saturate,
    ``R(psi) . dp/du = 1`` on either side, so the net actuation follows u
    exactly; saturated, the gain is 0.

    Parameters
    ----------
    op : OperatingPoint
    step : float, optional
        Difference step [psi].

    Returns
    -------
    ndarray, shape (3,)

    Examples
    --------
    >>> op = operating_point(0.2)
    >>> allocation_gain(op).round(6).tolist()   # chamber 3 alone (psi = pi/2)
    [0.0, 0.0, 1.0]
    """
    alloc = op.allocator()
    hi = np.array(alloc.allocate(op.u0 + step).p_psi)
    lo = np.array(alloc.allocate(op.u0 - step).p_psi)
    return (hi - lo) / (2.0 * step)


def with_net_input(sys5, op: OperatingPoint, dp_du: np.ndarray | None = None):
    """The five-state plant driven by the net actuation u through the allocation's local gain.

    Parameters
    ----------
    sys5 : control.StateSpace
        From :func:`linearize_numpy` or :func:`linearize_fmu` (three command inputs).
    op : OperatingPoint
    dp_du : array_like of 3, optional
        Default :func:`allocation_gain` of ``op``.

    Returns
    -------
    control.StateSpace
        States theta, theta_dot, p_1_psi, p_2_psi, p_3_psi; input u_psi; output theta.
        Two pressure modes are unobservable (zero torque); :func:`reduce_to_net` drops them.

    Examples
    --------
    >>> op = operating_point(0.2)
    >>> with_net_input(linearize_numpy(op), op).input_labels
    ['u_psi']
    """
    import control

    g = allocation_gain(op) if dp_du is None else np.asarray(dp_du, dtype=float)
    return control.ss(sys5.A, np.asarray(sys5.B) @ g[:, None], sys5.C, np.zeros((1, 1)), states=list(STATES),
                      inputs=["u_psi"], outputs=["theta"], name=f"{sys5.name}_u")


def reduce_to_net(sys5, op: OperatingPoint, dp_du: np.ndarray | None = None, *, tol: float = 1e-6):
    """Project the five-state plant onto (theta, theta_dot, p_net = R(psi) . p), input u.

    The three regulators are identical lags and theta'' depends on the
    pressures only through R(psi) . p, so ``z = T x`` with
    ``T = [e_theta; e_theta_dot; (0, 0, R)]`` is an exact reduction
    (``T A = A_r T``); the two pressure combinations with zero torque are
    unobservable from theta and are dropped.  The input is the net
    actuation u, mapped to the three commands by the allocation's local
    gain.

    Parameters
    ----------
    sys5 : control.StateSpace
        From :func:`linearize_numpy` or :func:`linearize_fmu`.
    op : OperatingPoint
        The point it was linearised at (gives R(psi) and the allocation).
    dp_du : array_like of 3, optional
        Command gain dp/du; default :func:`allocation_gain` of ``op``.
    tol : float, optional
        Largest relative residual ``|T A - A_r T| / |A|`` accepted.

    Returns
    -------
    control.StateSpace
        States theta, theta_dot, p_net_psi; input u_psi; output theta.

    Raises
    ------
    SoftsegError
        The projection is not exact (regulators with different lags?).
    """
    import control

    R = np.asarray(op.row, dtype=float)
    g = allocation_gain(op) if dp_du is None else np.asarray(dp_du, dtype=float)
    T = np.zeros((3, 5))
    T[0, 0] = T[1, 1] = 1.0
    T[2, 2:] = R
    A, B, C = np.asarray(sys5.A), np.asarray(sys5.B), np.asarray(sys5.C)
    Ar = T @ A @ np.linalg.pinv(T)
    resid = np.linalg.norm(T @ A - Ar @ T) / max(np.linalg.norm(A), 1e-300)
    if resid > tol:
        raise SoftsegError(f"reduce_to_net: the pressures do not reduce to R(psi).p (residual {resid:.2g})")
    Br = T @ B @ g[:, None]
    Cr = C @ np.linalg.pinv(T)
    return control.ss(Ar, Br, Cr, np.zeros((1, 1)), states=list(NET_STATES), inputs=["u_psi"],
                      outputs=["theta"], name="segment_net")


def net_plant(theta0: float, params: Parameters | None = None, *, source: str = "numpy",
              fmu: str | Path | FMULinearizer | None = None, p_pre_psi: float = 1.0):
    """The three-state plant from the net actuation u [psi] to theta [rad] at ``theta0`` [rad].

    Parameters
    ----------
    theta0 : float
        Held angle [rad].
    params : Parameters, optional
        The plant (default nominal).
    source : {"numpy", "fmu"}
        Which model to linearise.
    fmu : path or FMULinearizer, optional
        For ``source="fmu"``.
    p_pre_psi : float
        The allocation's floor.

    Returns
    -------
    (control.StateSpace, OperatingPoint)

    Examples
    --------
    >>> plant, op = net_plant(0.2)
    >>> round(float(plant.dcgain()), 4)   # alpha / (k + g'(theta0)) [rad/psi]
    0.0406
    """
    op = operating_point(theta0, params, p_pre_psi=p_pre_psi)
    if source == "numpy":
        sys5 = linearize_numpy(op)
    elif source == "fmu":
        sys5 = linearize_fmu(op, fmu)
    else:
        raise ValueError(f"source must be 'numpy' or 'fmu', not {source!r}")
    return reduce_to_net(sys5, op), op
