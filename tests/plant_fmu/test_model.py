"""The generated Python model against hand derivations, finite differences and
closed forms (softseg.plant_fmu.model and generated/segment_*)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from softseg import SoftsegError
from softseg.plant_fmu import Parameters, static_theta
from softseg.plant_fmu import segment_math as S
from softseg.plant_fmu import segment_numpy as N
from tests.support.plants import simulate_python

P = Parameters()


def fd(f, x, h=1e-6):
    return (f(x + h) - f(x - h)) / (2 * h)


def sinc_d(n, x):
    """Independent reference: sympy's exact n-th derivative of sin(x)/x, to 30 digits."""
    import sympy as sp

    t = sp.Symbol("t")
    expr = sp.diff(sp.sin(t) / t, t, n)
    return float(sp.limit(expr, t, 0)) if x == 0 else float(expr.subs(t, sp.Rational(x)).evalf(30))


@pytest.mark.parametrize("n", range(4))
@pytest.mark.parametrize("x", [0.0, 1e-9, -1e-6, 1e-3, 0.1, -0.4999, 0.5, 0.5001, 1.0, -2.5])
def test_sinc_helpers_match_exact_derivatives(n, x):
    ref = sinc_d(n, x)
    for fn in (getattr(S, f"sinc_d{n}"), getattr(N, f"sinc_d{n}")):
        assert float(fn(x)) == pytest.approx(ref, rel=1e-13, abs=1e-15)


def test_triangle_radius_is_eq_1():
    l = 0.06
    assert S.triangle_radius(l, 0.0) == pytest.approx(l / math.sqrt(3))            # a vertex
    assert S.triangle_radius(l, math.pi / 3) == pytest.approx(l / (2 * math.sqrt(3)))  # an edge midpoint
    for phi in np.linspace(-7, 7, 29):  # periodic in 2 pi / 3, and the numpy copy agrees
        assert S.triangle_radius(l, phi) == pytest.approx(S.triangle_radius(l, phi + 2 * math.pi / 3))
        assert float(N.triangle_radius(l, phi)) == pytest.approx(S.triangle_radius(l, phi))


def test_mass_at_zero_is_the_hand_derivation():
    # straight segment: mid-chord point moves L/4 per rad, the tip L/2 per rad, the plate turns 1:1
    L, m, mt, I = P.L, P.m, P.m_tip, P.I_tip
    assert S.mass(0.0, P) == pytest.approx(m * L**2 / 16 + mt * L**2 / 4 + I, rel=1e-14)


@pytest.mark.parametrize("theta", [-1.3, -0.4, 0.12, 0.26, 0.9, 1.5])
def test_j_gamma_is_the_derivative_of_b_not_eq_3(theta):
    jg = S.j_gamma(theta, P)
    assert jg[0] == jg[3] == 0.5
    assert jg[1] == jg[2] == pytest.approx(fd(lambda t: S.b_chord(t, P), theta), rel=1e-8, abs=1e-12)
    # the draft's eq 3 writes -r where the derivative of eq 2 has -sign(theta) r: right for theta > 0,
    # wrong for theta < 0.  Away from the smooth-sign band, sign(theta) r reproduces our J_gamma.
    r = S.triangle_radius(P.l_rect, P.psi + (math.pi if theta > 0 else 0.0))

    def h(offset):
        return 0.5 * (P.L / theta - offset) * math.cos(theta / 2) - P.L / theta**2 * math.sin(theta / 2)

    assert jg[1] == pytest.approx(h(math.copysign(r, theta)), abs=1e-4 * abs(theta) + 1e-9)
    if theta < 0:
        assert abs(jg[1] - h(r)) > 0.5 * r


@pytest.mark.parametrize("theta", [-1.2, -0.3, -2e-3, 3e-3, 0.3, 1.4])
@pytest.mark.parametrize("theta_dot", [-2.0, 0.7])
def test_coriolis_is_half_the_derivative_of_mass(theta, theta_dot):
    # 1-DOF Lagrangian: C(theta, theta_dot) theta_dot = 1/2 m'(theta) theta_dot^2
    expected = 0.5 * fd(lambda t: S.mass(t, P), theta, 1e-7) * theta_dot
    assert S.coriolis(theta, theta_dot, P) == pytest.approx(expected, rel=1e-6, abs=1e-12)


def _potential(theta, params):
    """Independent reference: gravity potential from the tip kinematics (mid-chord = tip / 2)."""
    x, y, z = S.tip_position(theta, params)
    u = -(x * math.cos(params.psi) + y * math.sin(params.psi))  # along the positive-bend direction
    beta = math.radians(params.gravity_angle_deg)
    g_dot_tip = params.g * (math.sin(beta) * u + math.cos(beta) * z)
    return -(params.m * g_dot_tip / 2 + params.m_tip * g_dot_tip)


@pytest.mark.parametrize("angle", [0.0, 90.0, 180.0, 250.0])
@pytest.mark.parametrize("theta", [-1.0, -0.2, 0.004, 0.3, 1.2])
def test_gravity_is_the_gradient_of_the_potential(angle, theta):
    params = P.replace(gravity_angle_deg=angle)
    expected = fd(lambda t: _potential(t, params), theta, 1e-7)
    assert S.gravity(theta, params) == pytest.approx(expected, rel=1e-6, abs=1e-10)


def test_hanging_gravity_is_restoring():
    for theta in [-1.2, -0.3, -0.01, 0.01, 0.3, 1.2]:
        assert S.gravity(theta, P) * theta > 0


@pytest.mark.parametrize("name", ["b_chord", "j_gamma", "mass", "gravity", "coriolis"])
def test_values_and_first_derivatives_continuous_across_zero(name):
    def f(t):
        out = S.coriolis(t, 1.0, P) if name == "coriolis" else getattr(S, name)(t, P)
        return np.atleast_1d(np.asarray(out, dtype=float))

    def df(t):
        return fd(f, t, 1e-7)

    # Lipschitz bounds of f and f' from a grid around 0 (generous: x10); a jump or a kink at 0 would
    # make the differences below stop shrinking with eps and break them.
    grid = np.linspace(-0.05, 0.05, 1001)
    slopes = np.array([df(t) for t in grid])
    k1 = 10 * np.max(np.abs(slopes)) + 1e-12
    k2 = 10 * np.max(np.abs(np.diff(slopes, axis=0) / np.diff(grid)[:, None])) + 1e-12
    fd_noise = 1e-6 * np.max(np.abs(slopes)) + 1e-9
    at0, d0 = f(0.0), df(0.0)
    for eps in (1e-9, 1e-6, 1e-3):
        for x in (eps, -eps):
            assert np.all(np.isfinite(f(x)))
            assert np.all(np.abs(f(x) - at0) <= k1 * eps + 1e-15)
            assert np.all(np.abs(df(x) - d0) <= k2 * eps + fd_noise)


def test_tip_follows_constant_curvature_closed_form_without_offset():
    params = P.replace(l_rect=0.0, psi=0.3)
    for theta in [-1.4, -0.5, 0.2, 1.0, 1.5]:
        rho = params.L / theta
        u, z = rho * (1 - math.cos(theta)), rho * math.sin(theta)
        x, y, zz = S.tip_position(theta, params)
        assert (x, y, zz) == pytest.approx((-u * math.cos(0.3), -u * math.sin(0.3), z), abs=1e-14)


def test_tip_with_offset_follows_the_centre_line_radius():
    # well away from 0, b = (L/theta - r) sin(theta/2): the centre line is an arc of radius L/theta - r
    theta = 0.8
    r = S.triangle_radius(P.l_rect, P.psi + math.pi)
    rho = P.L / theta - r
    x, y, z = S.tip_position(theta, P)
    assert math.hypot(x, y) == pytest.approx(rho * (1 - math.cos(theta)), rel=1e-9)
    assert z == pytest.approx(rho * math.sin(theta), rel=1e-9)


@settings(max_examples=200, deadline=None)
@given(theta=st.floats(-1.55, 1.55), psi=st.floats(0, 2 * math.pi))
def test_inverse_kinematics_inverts_the_tip(theta, psi):
    params = P.replace(psi=psi)
    assert S.theta_from_tip(*S.tip_position(theta, params), params) == pytest.approx(theta, abs=1e-12)


def test_tip_jacobian_is_the_derivative_of_the_tip():
    for theta in (-0.7, 0.001, 0.4):
        expected = [fd(lambda t, i=i: S.tip_position(t, P)[i], theta) for i in range(3)]
        assert S.tip_jacobian(theta, P) == pytest.approx(expected, rel=1e-7, abs=1e-12)


def test_actuation_row_is_eq_6():
    psi = P.psi
    A = np.array([[-0.5, -0.5, 1.0], [math.cos(math.pi / 6), -math.cos(math.pi / 6), 0.0]])
    assert S.actuation_row(P) == pytest.approx(np.array([math.sin(psi), -math.cos(psi)]) @ A, abs=1e-15)
    assert sum(S.actuation_row(P)) == pytest.approx(0.0, abs=1e-15)  # equal pre-inflation: no torque


def test_numpy_and_math_versions_agree():
    rng = np.random.default_rng(1)
    th, thd = rng.uniform(-1.5, 1.5, 500), rng.uniform(-3, 3, 500)
    th[:5] = [0.0, 1e-9, -1e-6, 1e-3, -0.5]
    np.testing.assert_allclose(N.mass(th, P), [S.mass(t, P) for t in th], rtol=1e-13)
    np.testing.assert_allclose(N.coriolis(th, thd, P), [S.coriolis(a, b, P) for a, b in zip(th, thd)],
                               rtol=1e-12, atol=1e-18)
    obst = rng.uniform(0, 1, 500)
    got = np.array(N.contact(th, thd, obst, P))
    want = np.array([S.contact(a, b, c, P) for a, b, c in zip(th, thd, obst)]).T
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


def test_contact_only_pushes_and_only_with_the_plate():
    th_o = math.radians(P.obstacle_deg)
    assert S.contact(th_o - 0.01, 0.0, 1.0, P) == (0.0, 0.0)
    tau, touching = S.contact(th_o + 0.01, 0.0, 1.0, P)
    assert touching == 1 and tau < 0  # pushes back towards smaller theta
    assert S.contact(th_o + 0.01, 0.0, 0.0, P)[0] == 0.0  # plate removed
    # leaving the plate fast: damping would pull, the plate never does
    assert S.contact(th_o + 1e-4, -50.0, 1.0, P)[0] == 0.0


def test_static_equilibrium_without_gravity_is_k_theta_equals_alpha_R_p():
    params = P.replace(g=0.0)
    p_cmd = (1.0, 2.0, 7.5)
    u = sum(r * p for r, p in zip(S.actuation_row(params), p_cmd))
    t, y = simulate_python(params, p_cmd=p_cmd, stop_time=40.0, step=0.1, method="LSODA")  # ~23 d/k
    assert y[0, -1] == pytest.approx(params.alpha * u / params.k, rel=1e-6)
    assert static_theta(p_cmd, params) == pytest.approx(params.alpha * u / params.k, rel=1e-9)


def test_energy_is_conserved_without_damping_gravity_and_input():
    params = P.replace(d=0.0, g=0.0)
    t, y = simulate_python(params, theta0=0.3, stop_time=10.0, step=0.01)
    energy = 0.5 * N.mass(y[0], params) * y[1] ** 2 + 0.5 * params.k * y[0] ** 2
    assert np.max(np.abs(energy / energy[0] - 1)) < 1e-6


def test_small_oscillation_frequency_is_sqrt_k_over_m0():
    params = P.replace(d=0.0, g=0.0)
    L, m, mt, I = params.L, params.m, params.m_tip, params.I_tip
    omega = math.sqrt(params.k / (m * L**2 / 16 + mt * L**2 / 4 + I))  # M(0) by hand
    t, y = simulate_python(params, theta0=1e-4, stop_time=1.0, step=1e-4)
    ups = t[1:][(y[0, :-1] < 0) & (y[0, 1:] >= 0)]  # upward zero crossings
    assert 2 * math.pi / np.mean(np.diff(ups)) == pytest.approx(omega, rel=1e-3)


@pytest.mark.parametrize("bad", [{"L": 0.0}, {"m": -0.1}, {"p_max_psi": 0.0}, {"k": float("nan")},
                                 {"theta_s": float("inf")}, {"l_rect": 0.5}])
def test_bad_parameters_raise_one_line_errors(bad):
    with pytest.raises(SoftsegError) as err:
        Parameters.from_mapping(bad, "params.toml")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("params.toml") and ("l_rect" in msg or next(iter(bad)) in msg)


def test_unknown_parameter_is_named():
    with pytest.raises(SoftsegError, match="unknown parameter 'stiffness'"):
        Parameters.from_mapping({"stiffness": 1.0}, "params.toml")
