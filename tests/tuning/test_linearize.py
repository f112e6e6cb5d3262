"""Linearisation of the plant (softseg.design.tuning.linearize): FMU against numpy, hand formulas, small signals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softseg.design.tuning.linearize import (
    FMULinearizer,
    allocation_gain,
    linearize_numpy,
    net_plant,
    operating_point,
    reduce_to_net,
    with_net_input,
)
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, rhs, segment_math, variables
from softseg.realtime.gains import Bounds

P = Parameters()
B = Bounds()
ANGLES = (0.0, 5.0, 10.0, 15.0, 20.0, -10.0)
PLANTS = {"nominal": P, "soft-light-strong": P.replace(k=P.k - B.delta_k, d=P.d - B.delta_d,
                                                        alpha=P.alpha + B.delta_alpha)}


@pytest.fixture(scope="module")
def fmu_lin(fmu2):
    with FMULinearizer(fmu2) as lin:
        yield lin


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("deg", ANGLES)
def test_fmu_and_numpy_linearisations_agree(fmu_lin, plant, deg):
    op = operating_point(math.radians(deg), PLANTS[plant])
    a, b = linearize_numpy(op), fmu_lin.linearize(op)
    for M, N in ((a.A, b.A), (a.B, b.B)):
        np.testing.assert_allclose(N, M, rtol=1e-6, atol=1e-6 * np.abs(M).max())
    assert a.state_labels == b.state_labels == ["theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi"]
    assert a.input_labels == ["p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi"] and a.output_labels == ["theta"]


RELAXED = (0.0,) * len(variables.EFFECT_STATES)  # the unmodelled effects' states (off)


@pytest.mark.parametrize("deg", ANGLES)
def test_operating_point_is_an_equilibrium_from_the_allocation(deg):
    op = operating_point(math.radians(deg))
    assert op.feasible
    assert op.u0 == pytest.approx((P.k * op.theta0 + segment_math.gravity(op.theta0, P)) / P.alpha)
    assert sum(r * p for r, p in zip(op.row, op.p0)) == pytest.approx(op.u0, abs=1e-12)
    assert min(op.p0) >= 1.0 - 1e-12  # the 1 psi pre-inflation floor holds
    d = segment_math.derivatives(*op.x0, *RELAXED, *op.p0, 0.0, P)
    assert max(abs(v) for v in d) < 1e-9


def test_an_angle_beyond_the_pressure_limits_is_infeasible():
    stiff_weak = P.replace(k=P.k + B.delta_k, alpha=P.alpha - B.delta_alpha)
    op = operating_point(math.radians(15.0), stiff_weak)
    assert not op.feasible and op.u0 > 60 and op.u_applied == pytest.approx(25.0)


@pytest.mark.parametrize("deg", (5.0, 15.0))
def test_the_linear_plant_has_the_hand_structure(deg):
    op = operating_point(math.radians(deg))
    s = linearize_numpy(op)
    A, Bm = np.asarray(s.A), np.asarray(s.B)
    m = segment_math.mass(op.theta0, P)
    h = 1e-6
    dg = (segment_math.gravity(op.theta0 + h, P) - segment_math.gravity(op.theta0 - h, P)) / (2 * h)
    assert A[0].tolist() == pytest.approx([0, 1, 0, 0, 0], abs=1e-9)
    assert A[1, 0] == pytest.approx(-(P.k + dg) / m, rel=1e-6)  # 1/m' multiplies a zero net torque at rest
    assert A[1, 1] == pytest.approx(-P.d / m, rel=1e-6)  # Coriolis is quadratic in theta_dot: gone at rest
    assert A[1, 2:] == pytest.approx(P.alpha * np.array(op.row) / m, rel=1e-6)
    assert A[2:, 2:] == pytest.approx(-np.eye(3) / P.tau_reg_s, abs=1e-6)
    assert Bm[2:] == pytest.approx(np.eye(3) / P.tau_reg_s, abs=1e-6) and Bm[:2] == pytest.approx(0, abs=1e-9)


def test_the_linear_plant_predicts_a_small_pressure_step_of_the_nonlinear_model():
    """An independent check of the Jacobian: solve_ivp on the full model against the linear step response."""
    import control
    from scipy.integrate import solve_ivp

    op = operating_point(math.radians(10.0))
    dp = 0.1  # psi on chamber 3: about 0.23 deg
    cmd = np.array(op.p0) + np.array([0.0, 0.0, dp])
    t = np.linspace(0.0, 2.0, 201)
    sol = solve_ivp(rhs(P, cmd), (0, t[-1]), op.x0, t_eval=t, rtol=1e-10, atol=1e-12, method="LSODA")
    lin = control.step_response(linearize_numpy(op)[0, 2], t)
    dtheta = sol.y[0] - op.theta0
    assert np.max(np.abs(dtheta - dp * np.asarray(lin.outputs))) < 0.01 * np.max(np.abs(dtheta))


def test_allocation_gain_gives_unit_net_gain_on_both_sides_and_zero_when_saturated():
    for deg in (10.0, 0.0, -10.0):
        op = operating_point(math.radians(deg))
        g = allocation_gain(op)
        assert float(np.dot(op.row, g)) == pytest.approx(1.0, abs=1e-9)
    assert allocation_gain(operating_point(math.radians(10.0))).tolist() == pytest.approx([0, 0, 1], abs=1e-9)
    assert allocation_gain(operating_point(math.radians(-10.0))).tolist() == pytest.approx([-1, -1, 0], abs=1e-9)
    stiff_weak = P.replace(k=P.k + B.delta_k, alpha=P.alpha - B.delta_alpha)
    assert allocation_gain(operating_point(math.radians(15.0), stiff_weak)) == pytest.approx(0, abs=1e-9)


@pytest.mark.parametrize("deg", (0.0, 10.0, -10.0))
def test_the_net_reduction_keeps_the_transfer_function(fmu_lin, deg):
    op = operating_point(math.radians(deg))
    full = linearize_numpy(op)
    g = allocation_gain(op)
    red = reduce_to_net(full, op)
    red_fmu = reduce_to_net(fmu_lin.linearize(op), op)
    assert red.nstates == 3 and red.state_labels == ["theta", "theta_dot", "p_net_psi"]
    w = np.logspace(-2, 3, 60)
    five = with_net_input(full, op)
    assert five.nstates == 5 and five.input_labels == ["u_psi"]
    np.testing.assert_allclose(five.B[:, 0], full.B @ g)
    want = np.asarray(five.frequency_response(w).complex).reshape(-1)
    for sys in (red, red_fmu):
        got = np.asarray(sys.frequency_response(w).complex).reshape(-1)
        np.testing.assert_allclose(got, want, rtol=1e-6)


def test_the_reduction_refuses_unequal_regulators():
    import control

    op = operating_point(0.1)
    s = linearize_numpy(op)
    A = np.asarray(s.A).copy()
    A[4, 4] *= 2.0
    with pytest.raises(SoftsegError, match="do not reduce"):
        reduce_to_net(control.ss(A, s.B, s.C, s.D), op)


def test_net_plant_dc_gain_is_the_static_compliance(fmu2):
    plant, op = net_plant(0.2)
    h = 1e-6
    dtau = (P.k * (0.2 + h) + segment_math.gravity(0.2 + h, P) - P.k * (0.2 - h) - segment_math.gravity(0.2 - h, P))
    assert float(plant.dcgain()) == pytest.approx(P.alpha / (dtau / (2 * h)), rel=1e-6)
    fmu_plant, _ = net_plant(0.2, source="fmu", fmu=fmu2)
    assert float(fmu_plant.dcgain()) == pytest.approx(float(plant.dcgain()), rel=1e-6)
    with pytest.raises(ValueError):
        net_plant(0.2, source="nope")

