"""The segment model, written once, symbolically (sympy).

The single source of truth for the physics: :mod:`softseg.plant_fmu.codegen` turns the expressions built here
into the FMU's C equations and the Python functions the controllers and the analysis use; it is imported only
to generate code (nothing at run time needs sympy).  The conventions (q = theta in the bending plane psi, the
augmented chain with its smooth sign, the masses, M, C and G) and the unmodelled fabric effects, off at their
defaults: docs/model.md, "Coordinates and signs" to "Unmodelled fabric effects"; the generated files: "The
generated code".
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from softseg.plant_fmu.variables import EFFECT_PARAMETERS

__all__ = ["SincD", "TriangleRadius", "SegmentExpressions", "build"]


class SincD(sp.Function):
    """n-th derivative of sin(x)/x, regular at x = 0.

    Printed as a call to a helper (``sinc_d0`` ...) that switches to a Taylor
    series near zero, where the closed forms cancel catastrophically.
    """

    nargs = 2

    def fdiff(self, argindex=2):
        if argindex != 2:
            raise sp.ArgumentIndexError(self, argindex)
        n, x = self.args
        return SincD(n + 1, x)

    def closed_form(self):
        n, x = self.args
        t = sp.Dummy("t")
        return sp.diff(sp.sin(t) / t, t, int(n)).subs(t, x)

    def _helper(self, printer):
        return f"sinc_d{int(self.args[0])}({printer._print(self.args[1])})"

    _ccode = _pythoncode = _numpycode = _helper


class TriangleRadius(sp.Function):
    """Eq 1: distance from the centre to the triangle of side l at azimuth phi.

    r = l/sqrt(3) * cos(pi/3) / cos((phi mod 2pi/3) - pi/3).  Its arguments
    are parameters only (constant in theta), so no derivative is needed.
    """

    nargs = 2

    def _helper(self, printer):
        return f"triangle_radius({printer._print(self.args[0])}, {printer._print(self.args[1])})"

    _ccode = _pythoncode = _numpycode = _helper


@dataclass
class SegmentExpressions:
    """Every expression the code generator prints, with its symbols."""

    theta: sp.Symbol
    theta_dot: sp.Symbol
    params: dict[str, sp.Symbol]
    inputs: dict[str, sp.Symbol]
    pressures: tuple[sp.Symbol, sp.Symbol, sp.Symbol]
    u: sp.Symbol
    tau_ext_sym: sp.Symbol
    b: sp.Expr
    j_gamma: tuple[sp.Expr, ...]
    mass: sp.Expr
    coriolis: sp.Expr  # c(theta, theta_dot): Coriolis torque is c * theta_dot
    gravity: sp.Expr
    actuation_row: tuple[sp.Expr, sp.Expr, sp.Expr]
    tip: tuple[sp.Expr, sp.Expr, sp.Expr]
    tip_jacobian: tuple[sp.Expr, sp.Expr, sp.Expr]
    tau_ext: sp.Expr
    in_contact: sp.Expr
    theta_ddot: sp.Expr  # in terms of u and tau_ext_sym: the nominal model (no unmodelled effects)
    pressure_rates: tuple[sp.Expr, sp.Expr, sp.Expr]
    theta_from_tip: sp.Expr
    # -- unmodelled effects: the plant the FMU simulates ---------------------
    effect_states: tuple[sp.Symbol, ...] = ()   # tau_hyst, p_hyst_1_psi, p_hyst_2_psi, p_hyst_3_psi
    elastic_torque: sp.Expr = sp.S.Zero          # (k + k_bend theta^2 + k_press_per_psi pbar) theta [N m]
    theta_ddot_plant: sp.Expr = sp.S.Zero        # theta_ddot with the effects (in terms of u and tau_ext_sym)
    effect_rates: tuple[sp.Expr, ...] = ()       # derivatives of effect_states


def _planar_chain(gamma, m, m_tip, I_tip):
    """Inertia matrix B(gamma) of the planar RPPR chain, coordinates (u, z)."""
    g1, g2, g3, g4 = gamma
    direction = sp.Matrix([sp.sin(g1), sp.cos(g1)])
    p_mid = g2 * direction
    p_tip = (g2 + g3) * direction
    gvec = sp.Matrix(gamma)
    J_mid = p_mid.jacobian(gvec)
    J_tip = p_tip.jacobian(gvec)
    J_rot = sp.Matrix([[1, 0, 0, 1]])
    B = m * J_mid.T * J_mid + m_tip * J_tip.T * J_tip + I_tip * J_rot.T * J_rot
    return B, p_mid, p_tip


def _christoffel_matrix(B, gamma, gamma_dot):
    """C(gamma, gamma_dot) with C_ij = sum_k c_ijk gamma_dot_k (first kind)."""
    n = len(gamma)
    C = sp.zeros(n, n)
    for i in range(n):
        for j in range(n):
            C[i, j] = sum(
                sp.Rational(1, 2)
                * (sp.diff(B[i, j], gamma[k]) + sp.diff(B[i, k], gamma[j]) - sp.diff(B[j, k], gamma[i]))
                * gamma_dot[k]
                for k in range(n)
            )
    return C


def dahl_rate(z, rate, amplitude, width):
    """Dahl's rate-independent hysteresis: dz/dt = (amplitude * rate - |rate| * z) / width.

    z tends to +amplitude while the driving coordinate increases and to
    -amplitude while it decreases, over a travel of about ``width``; the
    initial slope dz/dx is amplitude/width.  With amplitude 0 and z(0) = 0 the
    rate is exactly 0 (0*x - |x|*0), so z stays 0: the effect is off without
    any branch.  |rate| is continuous (a kink at rate = 0, where dz/dt = 0
    from both sides), so RK4 sees a Lipschitz right-hand side.
    """
    return (amplitude * rate - sp.Abs(rate) * z) / width


def _positive_or_one(x):
    """A denominator for a branch that is only used when x > 0.

    The numpy module evaluates every branch and the hoisted parameter-only subexpressions are
    computed whatever the branch, so 1/x must stay finite at x = 0 (the effect off).  A floor of
    1e-200 keeps (e / floor) finite for any error e below 1e100 psi; for x > 1e-200 it is x itself.
    (A Piecewise would not do: sympy turns 1/Piecewise into a Piecewise of 1/x.)
    """
    return sp.Max(x, sp.Float("1e-200"))


def c1_dead_band(e, width):
    """Dead band of half-width ``width`` > 0 with quadratic corners: C1, exactly 0 for |e| <= width.

    0 for |e| <= w, sign(e) (|e| - w)^2 / (2 w) for w < |e| <= 2 w, and e - 1.5 w sign(e) beyond:
    value and slope are continuous at |e| = w and 2 w (slope 0 and 1), so RK4 keeps its order
    except for a bounded third-order defect at the corners, and nothing creeps inside the band.
    """
    w = width
    w_div = _positive_or_one(width)  # the same as w wherever the quadratic corners are used
    return sp.Piecewise(
        (e + sp.Rational(3, 2) * w, e < -2 * w),
        (-(e + w) ** 2 / (2 * w_div), e < -w),
        (0, e <= w),
        ((e - w) ** 2 / (2 * w_div), e <= 2 * w),
        (e - sp.Rational(3, 2) * w, True),
    )


def regulator_rate(error, P):
    """Pressure rate [psi/s] of one regulator for the error [psi] between the (clamped) command and
    the pressure it senses.

    error / tau_reg_s through a dead band (``reg_deadband_psi`` > 0, :func:`c1_dead_band`) and a
    smooth rate limit R tanh(rate / R) (``reg_rate_psi_s`` > 0: |rate| < R always, slope 1 at 0,
    no corner).  A parameter <= 0 switches its stage off: the Piecewise returns its argument, so
    the default path is the first-order lag's operations exactly.
    """
    band = P["reg_deadband_psi"]
    limit = P["reg_rate_psi_s"]
    rate = sp.Piecewise((error, band <= 0), (c1_dead_band(error, band), True)) / P["tau_reg_s"]
    r = _positive_or_one(limit)
    return sp.Piecewise((rate, limit <= 0), (r * sp.tanh(rate / r), True))


def build() -> SegmentExpressions:
    """Derive every expression of the segment model.

    Returns
    -------
    SegmentExpressions
        Unsimplified sympy expressions; ``codegen`` applies common
        subexpression elimination.
    """
    theta, theta_dot = sp.symbols("theta theta_dot", real=True)
    names = ["L", "m", "m_tip", "I_tip", "l_rect", "k", "d", "alpha", "psi", "g", "gravity_angle_deg",
             "tau_reg_s", "p_max_psi", "obstacle_deg", "contact_stiffness", "contact_damping", "theta_s",
             *EFFECT_PARAMETERS]
    P = {n: sp.Symbol(n, real=True) for n in names}
    p = sp.symbols("p_1_psi p_2_psi p_3_psi", real=True)
    p_cmd = sp.symbols("p_cmd_1_psi p_cmd_2_psi p_cmd_3_psi", real=True)
    obstacle_present = sp.Symbol("obstacle_present", real=True)
    u_sym, tau_ext_sym = sp.symbols("u tau_ext", real=True)
    L, psi = P["L"], P["psi"]

    # -- geometry: smooth sign and the offset r (eqs 1-2) --------------------
    s = sp.tanh(theta / P["theta_s"])
    r_pos = TriangleRadius(P["l_rect"], psi + sp.pi)  # tip azimuth for theta > 0
    r_neg = TriangleRadius(P["l_rect"], psi)          # tip azimuth for theta < 0
    r = (r_pos + r_neg) / 2 + s * (r_pos - r_neg) / 2
    half = theta / 2
    b = L / 2 * SincD(0, half) - s * r * sp.sin(half)
    gamma_of_theta = [half, b, b, half]
    j_gamma = [sp.diff(gi, theta) for gi in gamma_of_theta]

    # -- augmented chain, projected onto theta --------------------------------
    gam = sp.symbols("g1:5", real=True)
    gam_dot = sp.symbols("gd1:5", real=True)
    B, p_mid_g, p_tip_g = _planar_chain(gam, P["m"], P["m_tip"], P["I_tip"])
    Cxi = _christoffel_matrix(B, gam, gam_dot)
    beta = P["gravity_angle_deg"] * sp.pi / 180
    gvec = P["g"] * sp.Matrix([sp.sin(beta), sp.cos(beta)])
    potential = -(P["m"] * gvec.dot(p_mid_g) + P["m_tip"] * gvec.dot(p_tip_g))
    Gxi = sp.Matrix([sp.diff(potential, gi) for gi in gam])

    J = sp.Matrix(j_gamma)
    Jdot = sp.Matrix([sp.diff(ji, theta) for ji in j_gamma]) * theta_dot
    on_theta = dict(zip(gam, gamma_of_theta))
    on_theta.update({gd: ji * theta_dot for gd, ji in zip(gam_dot, j_gamma)})
    B_t = B.subs(on_theta)
    mass = (J.T * B_t * J)[0, 0]
    coriolis_torque = (J.T * (B_t * Jdot + Cxi.subs(on_theta) * J * theta_dot))[0, 0]
    # the torque is h(theta) * theta_dot^2, so c = h * theta_dot exactly
    coriolis = coriolis_torque.subs(theta_dot, 1) * theta_dot
    gravity = (J.T * Gxi.subs(on_theta))[0, 0]

    # -- actuation (eqs 5-6) ------------------------------------------------------
    A = sp.Matrix([[-sp.sin(sp.pi / 6), -sp.sin(sp.pi / 6), 1], [sp.cos(sp.pi / 6), -sp.cos(sp.pi / 6), 0]])
    R = (sp.Matrix([[sp.sin(psi), -sp.cos(psi)]]) * A)
    actuation_row = tuple(R[0, i] for i in range(3))

    # -- tip kinematics in the base frame --------------------------------------
    u_tip = 2 * b * sp.sin(half)
    z_tip = 2 * b * sp.cos(half)
    bend_dir = (-sp.cos(psi), -sp.sin(psi))  # where a positive bend takes the tip
    tip = (u_tip * bend_dir[0], u_tip * bend_dir[1], z_tip)
    tip_jacobian = tuple(sp.diff(c, theta) for c in tip)
    # inverse: the chord leaves the base at theta/2 from the axis, whatever r is
    tx, ty, tz = sp.symbols("tip_x tip_y tip_z", real=True)
    theta_from_tip = 2 * sp.atan2(tx * bend_dir[0] + ty * bend_dir[1], tz)

    # -- contact with the plate (eq 4, penalty, pushes only) ------------------------
    theta_o = P["obstacle_deg"] * sp.pi / 180
    planar = sp.Matrix([u_tip, z_tip])
    t_planar = planar.diff(theta)
    t_o = t_planar.subs(theta, theta_o)
    side = sp.Piecewise((1, theta_o >= 0), (-1, True))
    normal = side * t_o / sp.sqrt(t_o.dot(t_o))
    penetration = normal.dot(planar - planar.subs(theta, theta_o))
    penetration_rate = normal.dot(t_planar) * theta_dot
    touching = sp.And(penetration > 0, obstacle_present > sp.Rational(1, 2))
    push = sp.Max(0, P["contact_stiffness"] * penetration + P["contact_damping"] * penetration_rate)
    force = sp.Piecewise((push, touching), (0, True))
    tau_ext = -force * normal.dot(t_planar)
    in_contact = sp.Piecewise((1, touching), (0, True))

    # -- dynamics (eq 7) and the regulators ----------------------------------------
    torque = (P["alpha"] * u_sym + tau_ext_sym - coriolis * theta_dot - gravity
              - P["k"] * theta - P["d"] * theta_dot)
    theta_ddot = torque / mass
    # -- unmodelled effects (the plant; the nominal expressions above stay as they were) -------
    tau_hyst = sp.Symbol("tau_hyst", real=True)
    p_hyst = sp.symbols("p_hyst_1_psi p_hyst_2_psi p_hyst_3_psi", real=True)
    mean_p = (p[0] + p[1] + p[2]) / 3
    # Absolute stiffness increments (not relative to k): no product shares both k and theta with the old
    # term k*theta, which the CSE would otherwise rewrite as a symbol, reordering the old sum.
    stiffening = P["k_bend"] * theta**3 + P["k_press_per_psi"] * mean_p * theta
    elastic = P["k"] * theta + stiffening
    # added to the numerator: both terms are exactly 0 with the effects off
    theta_ddot_plant = (torque - stiffening - tau_hyst) / mass
    # each regulator: first-order lag on the error between the clamped command and the pressure it
    # senses (p + p_hyst), through the dead band and the rate limit
    pressure_rates = tuple(
        regulator_rate(sp.Min(sp.Max(pc, 0), P["p_max_psi"]) - pi - hi, P)
        for pc, pi, hi in zip(p_cmd, p, p_hyst)
    )
    effect_rates = (dahl_rate(tau_hyst, theta_dot, P["fabric_hyst_torque"], P["fabric_hyst_theta"]),
                    *(dahl_rate(hi, ri, P["reg_hyst_psi"], P["reg_hyst_memory_psi"])
                      for hi, ri in zip(p_hyst, pressure_rates)))

    return SegmentExpressions(
        theta=theta, theta_dot=theta_dot, params=P,
        inputs={**{str(pc): pc for pc in p_cmd}, "obstacle_present": obstacle_present},
        pressures=p, u=u_sym, tau_ext_sym=tau_ext_sym,
        b=b, j_gamma=tuple(j_gamma), mass=mass, coriolis=coriolis, gravity=gravity,
        actuation_row=actuation_row, tip=tip, tip_jacobian=tip_jacobian,
        tau_ext=tau_ext, in_contact=in_contact, theta_ddot=theta_ddot,
        pressure_rates=pressure_rates, theta_from_tip=theta_from_tip,
        effect_states=(tau_hyst, *p_hyst), elastic_torque=elastic,
        theta_ddot_plant=theta_ddot_plant, effect_rates=effect_rates,
    )
