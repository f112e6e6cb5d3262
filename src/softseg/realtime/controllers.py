"""SMC, SMCNDO and SMCWNDOS: the draft's three controllers, in discrete time.

All three work on the model of eq 9 with the nominal parameters (the generated scalar model): a step takes the
measured theta, theta_dot and the reference, and returns the three chamber-pressure commands of the least-pressure
allocation, the saturation reported.  Plain floats only: this is the hot path on the Pi.  docs/controllers.md has
the step and the model ("What every controller sees and does"), the observer update ("SMCNDO") and every choice
the draft leaves open (the mode machine in particular: "SMCWNDOS").

Examples
--------
>>> from softseg.plant_fmu import Parameters
>>> from softseg.realtime.controllers import make_controller
>>> c = make_controller("smcndo", Parameters())
>>> cmd = c.step(0.0, 0.0, 0.0, (0.01, 0.0, 0.0))
>>> cmd.mode, len(cmd.p_psi)
('normal', 3)
"""

from __future__ import annotations

import math
from typing import NamedTuple

from softseg.errors import SoftsegError
from softseg.plant_fmu.generated import segment_math
from softseg.realtime.allocation import PressureAllocator
from softseg.realtime.gains import Gains, box_corners, check_gains

__all__ = ["Command", "SMC", "SMCNDO", "SMCWNDOS", "CONTROLLERS", "make_controller",
           "NORMAL", "COMPLIANT", "RECOVERY", "MISMATCH_P0", "COVERAGE_P0", "REGULATOR_DOUBT", "SPEED_MEMORY_S",
           "mismatch_box"]

NORMAL, COMPLIANT, RECOVERY = "normal", "compliant", "recovery"
#: How long SMCWNDOS remembers the path's speed [s]: the speed is held at its peak and decays with this time
#: constant, so that the evidence a fast stretch leaves behind (the regulators catching up) still meets the
#: thresholds of that speed.
SPEED_MEMORY_S = 1.0
#: tuple.__new__, looked up once (not at each result: the compiled step makes two a call)
_tuple_new = tuple.__new__


class Command(NamedTuple):
    """One controller step's output."""

    p_psi: tuple[float, float, float]  # chamber pressure commands [psi]
    u: float                           # requested actuation R(psi).p [psi]
    u_applied: float                   # what the allocation could apply [psi]
    saturated: bool
    mode: str
    delta_hat_nm: float                # observer estimate as a torque, Delta_hat * m(theta) [N.m]
    theta_target: float                # the path the law tracked this step [rad]
    sigma: float                       # sliding variable [rad/s]
    evidence_nm: float                 # SMCWNDOS's contact evidence D [N.m] (0 for SMC and SMCNDO)
    w_theta: float                     # SMCWNDOS's mismatch model: the weight of theta [N.m/rad] (0 otherwise)
    w_rate: float                      # ... of theta_dot [N.m.s/rad]
    w_one: float                       # ... and its constant [N.m]
    path_speed: float                  # SMCWNDOS's memory of the path's speed [rad/s], its thresholds' scale (0
                                       # otherwise)


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _sat(x: float) -> float:
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


class _SlidingMode:
    """What the three share: the nominal model, the allocation, the period.

    Compiled on a workstation (:mod:`softseg.accel`), the classes are extension types whose attributes are
    declared in ``controllers.pxd``: every gain a step reads is copied into an attribute (at construction or
    :meth:`reset`), so that the compiled step reads a C double, not a field of a gains dataclass.
    """

    name = ""
    _section = ""   # the gains table of the observer-based ones, SMCNDO and SMCWNDOS (their class attribute)

    def __init__(self, params, gains: Gains | None = None, allocator: PressureAllocator | None = None):
        self.P = params
        self.alpha0 = params.alpha
        self.gains = gains or Gains()
        self.T = 1.0 / self.gains.controller_rate_hz
        self.allocator = allocator or PressureAllocator(
            segment_math.actuation_row(params), p_pre_psi=self.gains.sensing.p_pre_psi,
            p_max_psi=params.p_max_psi)
        self.reset()

    def reset(self) -> None:
        """Forget the controller's state (observer, modes)."""

    def _model(self, theta, theta_dot):
        return segment_math.drift_and_gain(theta, theta_dot, self.P)


class SMC(_SlidingMode):
    """Conventional sliding-mode control, eq 14 with the corrected bound.

    ``eta >= (alpha_m |lambda e' - xdd_d + f| + (Dk|x1| + Dd|x2| + tau_m)/m + eps) / (1 - alpha_m)``
    with ``alpha_m = delta_alpha / alpha0 < 1`` (docs/model.md).
    """

    name = "smc"

    def __init__(self, params, gains=None, allocator=None):
        super().__init__(params, gains, allocator)
        b = self.gains.bounds
        self.alpha_m = b.delta_alpha / params.alpha
        if not self.alpha_m < 1.0:
            raise ValueError(f"delta_alpha = {b.delta_alpha} must be below alpha = {params.alpha} "
                             "(relative bound alpha_m < 1), or the plant may reverse")

    def reset(self) -> None:
        """Re-read the gains (SMC has no state)."""
        g, b = self.gains.smc, self.gains.bounds
        self.lambda_s, self.epsilon = g.lambda_s, g.epsilon
        self.delta_k, self.delta_d, self.tau_m_nm = b.delta_k, b.delta_d, b.tau_m_nm

    def step(self, t, theta, theta_dot, ref) -> Command:
        th_d, thd_d, thdd_d = ref
        e, e_dot = theta - th_d, theta_dot - thd_d
        sigma = e_dot + self.lambda_s * e
        f, b = self._model(theta, theta_dot)
        m = self.alpha0 / b
        nominal = self.lambda_s * e_dot - thdd_d + f
        eta = (self.alpha_m * abs(nominal) + (self.delta_k * abs(theta) + self.delta_d * abs(theta_dot)
                                              + self.tau_m_nm) / m + self.epsilon) / (1.0 - self.alpha_m)
        u = (thdd_d - self.lambda_s * e_dot - f - eta * _sign(sigma)) / b
        p_psi, _, u_applied, saturated, _ = self.allocator.allocate(u)
        # _tuple_new(Command, (...)) is what Command(...) does (a NamedTuple's __new__), without its Python frame
        return _tuple_new(Command, (p_psi, u, u_applied, saturated, NORMAL, 0.0, th_d, sigma, 0.0, 0.0, 0.0, 0.0,
                                    0.0))


class SMCNDO(_SlidingMode):
    """SMC with the nonlinear disturbance observer, eqs 15-20.

    ``u = -(f + lambda e' - xdd_d + k_sf sigma + eta sat(sigma/mu) + Delta_hat) / b`` and
    ``Delta_hat = z + k_w sigma`` with ``z' = -k_w (lambda e' - xdd_d + f + b u_obs + Delta_hat)``,
    which makes ``Delta_hat' = k_w (Delta - Delta_hat)`` (eq 20) in continuous time; z is updated by
    forward Euler at the controller period.  ``u_obs`` is the commanded u (the draft) or, with
    ``observer_input = "applied"``, the u the allocation could apply.  z starts so that Delta_hat = 0.
    """

    name = "smcndo"
    _section = "smcndo"

    def reset(self) -> None:
        """Forget the observer (and modes); re-read the gains."""
        self.ndo = g = getattr(self.gains, self._section)
        self.lambda_s, self.k_sf, self.eta, self.mu, self.k_w = g.lambda_s, g.k_sf, g.eta, g.mu, g.k_w
        self.commanded = g.observer_input == "commanded"
        self.z = 0.0
        self._started = False

    def _start(self, sigma) -> None:
        # bumpless start: Delta_hat = z + k_w sigma begins at 0, not at k_w sigma0
        if not self._started:
            self.z = -self.k_w * sigma
            self._started = True

    def _law(self, theta, theta_dot, target, f, b, compensation):
        """(u, sigma, e_dot-term) for a target (value, rate, acceleration)."""
        e, e_dot = theta - target[0], theta_dot - target[1]
        sigma = e_dot + self.lambda_s * e
        u = -(f + self.lambda_s * e_dot - target[2] + self.k_sf * sigma + self.eta * _sat(sigma / self.mu)
              + compensation) / b
        return u, sigma, self.lambda_s * e_dot - target[2]

    def _observe(self, u, u_applied, nominal, f, b, delta_hat):
        u_obs = u if self.commanded else u_applied
        self.z += self.T * (-self.k_w * (nominal + f + b * u_obs + delta_hat))

    def step(self, t, theta, theta_dot, ref) -> Command:
        f, b = self._model(theta, theta_dot)
        e, e_dot = theta - ref[0], theta_dot - ref[1]
        self._start(e_dot + self.lambda_s * e)
        delta_hat = self.z + self.k_w * (e_dot + self.lambda_s * e)
        u, sigma, nominal = self._law(theta, theta_dot, ref, f, b, delta_hat)
        p_psi, _, u_applied, saturated, _ = self.allocator.allocate(u)
        self._observe(u, u_applied, nominal, f, b, delta_hat)
        return _tuple_new(Command, (p_psi, u, u_applied, saturated, NORMAL, delta_hat * self.alpha0 / b,
                                       ref[0], sigma, 0.0, 0.0, 0.0, 0.0, 0.0))


#: The mismatch model's prior covariance per weight [(N.m/rad)^2, (N.m.s/rad)^2, (N.m)^2]: weak, the data decide
#: (the projection onto the box, not the prior, keeps the weights physical).
MISMATCH_P0 = 1e-2
#: The prior of what the data have covered (the doubt's share): one sample's worth, so that along what the learning
#: has seen the share falls as one over the root of the samples, and stays 1 in a direction it has not.
COVERAGE_P0 = 1.0
#: The slowest the regulators may be, as a multiple of their model's time constant ``tau_reg``: a flow-limited
#: regulator (the lab fabric's 20 psi/s) lags a fast ramp's pressure step about as a lag five times as long.
REGULATOR_DOUBT = 5.0


def mismatch_box(params, bounds) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """The range of each mismatch weight over the declared box: ``((lo, hi) of w_theta [N.m/rad], of w_rate
    [N.m.s/rad], of w_one [N.m])``.

    In free motion the torque the nominal model misses is ``(k0 - k) theta + (d0 - d) theta_dot + (alpha - alpha0)
    p``, with the pressure ``p ~ (k theta + d theta_dot + g(theta)) / alpha`` that holds the arm on its path; with
    ``rho = 1 - alpha0 / alpha`` and the gravity torque as a line ``g0 + g1 theta`` over the task's 5-20 deg, the
    weights are ``w_theta = k0 - k + rho (k + g1)``, ``w_rate = d0 - d + rho d``, ``w_one = rho g0``.  Their
    extremes over the nominal and the box's eight corners (:func:`softseg.realtime.gains.box_corners`, either
    shape), with ``w_one`` widened by the free-motion torque bound ``tau_m_nm`` each way.  Every corner's alpha must
    be > 0 (else the box holds plants with no actuation, and no weight is bounded).
    """
    k0, d0, a0 = params.k, params.d, params.alpha
    th0, th1 = math.radians(5.0), math.radians(20.0)
    g_lo, g_hi = segment_math.gravity(th0, params), segment_math.gravity(th1, params)
    g1 = (g_hi - g_lo) / (th1 - th0)
    g0 = g_lo - g1 * th0
    ws: list[tuple[float, float, float]] = []
    for k, d, a in [(k0, d0, a0), *box_corners(params, bounds).values()]:
        if not a > 0.0:
            raise ValueError(f"the box's alpha reaches {a:g} (delta_alpha = {bounds.delta_alpha} against alpha = "
                             f"{a0}): it would hold plants with no actuation, and the mismatch model no bound")
        rho = 1.0 - a0 / a
        ws.append((k0 - k + rho * (k + g1), d0 - d + rho * d, rho * g0))
    tau = bounds.tau_m_nm
    return ((min(w[0] for w in ws), max(w[0] for w in ws)), (min(w[1] for w in ws), max(w[1] for w in ws)),
            (min(w[2] for w in ws) - tau, max(w[2] for w in ws) + tau))


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


class SMCWNDOS(SMCNDO):
    """SMCNDO with the three-mode machine of section 2.5 (docs/controllers.md, "SMCWNDOS").

    * Contact evidence ``D = -d (Delta_hat m - baseline)`` [N.m], ``d`` the direction from the arm to the path:
      the part of the observer's estimate that opposes the motion towards the path and that the baseline does not
      explain.  The baseline is what free motion puts into Delta_hat: the regulators' lag (the net pressure the
      regulators deliver, ``tau_reg`` behind the allocation's, against the command the observer is fed) and a
      model of the mismatch ``w_theta theta + w_rate theta_dot + w_one`` [N.m], every term through the observer's
      own lag ``k_w / (s + k_w)``.
    * The mismatch model learns by recursive least squares (forgetting over ``baseline_tau_s``) in Normal mode
      while ``|e| <= e_th`` only (where no switch can fire: what it learns can never be a contact it is about to
      miss), its weights projected onto their range over the declared box (:func:`mismatch_box`): whatever the
      data, the baseline is a mismatch some plant of the box has.
    * Normal -> Compliant when ``|e| > e_th`` and ``D > th1``, or when ``D > Delta_push`` (a push along the path).
      Each threshold grows with the path's recent speed ``s`` (its peak, decaying over :data:`SPEED_MEMORY_S`):
      ``th1 = delta_th1_nm + delta_th1_nm_s_deg s``, ``Delta_push`` likewise, ``th2 = th1 delta_th2/delta_th1``.
    * Compliant: target = the current position plus ``probe_deg`` towards the path, at rest (a gentle push that
      keeps the plate detectable); only the baseline is compensated, not the contact.  -> Recovery when
      ``D < th2``, at once when the arm has moved more than ``e_th`` towards the path, or when the path has come
      back to the arm's free side (a plate that stays while the path retreats).
    * Recovery: the path plus an offset that closes at ``recovery_rate_deg_s`` (from the arm's offset at the
      switch), full compensation; a braked arm's lead over it moves it up to the arm; -> Compliant when
      ``D > th1`` and the ramp's error exceeds ``e_th``; -> Normal when the offset has closed.
    * Every switch but "the ramp meets the path" waits ``dwell_s`` after the previous one; at a switch z is shifted
      so that Delta_hat stays continuous (bumpless).
    """

    name = "smcwndos"
    _section = "smcwndos"

    def reset(self) -> None:
        super().reset()
        mg = self.gains.modes
        # thresholds in the units of the loop, once (this runs at 120 Hz on a Pi)
        self.e_th = math.radians(mg.e_th_deg)
        self.probe = math.radians(mg.probe_deg)
        self.ramp_rate = math.radians(mg.recovery_rate_deg_s)
        self.dwell_s = mg.dwell_s
        self.delta_th1_nm, self.delta_push_nm = mg.delta_th1_nm, mg.delta_push_nm
        # the thresholds grow with the path's recent speed [N.m per rad/s]: fast motion shows evidence (the
        # regulators' slew and lag, inertia) that slow motion does not, and a slow push must not wait for it
        self.th1_per_speed = math.degrees(mg.delta_th1_nm_s_deg)
        self.push_per_speed = math.degrees(mg.delta_push_nm_s_deg)
        self.th2_share = mg.delta_th2_nm / mg.delta_th1_nm
        self.path_speed = 0.0  # the path's speed, held at its peak and decaying over SPEED_MEMORY_S [rad/s]
        self.speed_decay = math.exp(-self.T / SPEED_MEMORY_S)
        self.mode = NORMAL
        self.t_switch = -math.inf
        self.baseline = 0.0    # [N.m]
        self.direction = 1.0
        self.anchor = 0.0      # Compliant: contact position [rad]; Recovery: the offset from the path [rad]
        self.t_anchor = 0.0
        # the regulators as the model has them: the net pressure follows the applied command with tau_reg
        self.a_reg = 1.0 - math.exp(-self.T / self.P.tau_reg_s)
        self.p_hat = 0.0       # the pre-inflation: equal chambers, no net actuation [psi]
        self.r_act = 0.0       # alpha0 (p_hat - u_obs) through the observer's lag [N.m]
        # the slowest regulators the evidence allows for: what they could hide, alpha0 (p_slow - p_hat) lagged
        self.a_slow = 1.0 - math.exp(-self.T / (REGULATOR_DOUBT * self.P.tau_reg_s))
        self.p_slow = 0.0
        self.r_slow = 0.0
        # the mismatch model: regressors (theta, theta_dot, 1) through the observer's lag, their weights [N.m per
        # unit] projected onto the box, the least-squares covariance (symmetric: six entries); it forgets only
        # while the covariance is below its start, so that a long hold (one direction excited) cannot wind it up
        (self.w_theta_lo, self.w_theta_hi), (self.w_rate_lo, self.w_rate_hi), (self.w_one_lo, self.w_one_hi) = \
            mismatch_box(self.P, self.gains.bounds)
        self.lag = self.T * self.k_w
        self.forget = 1.0 - self.T / mg.baseline_tau_s
        self.r_theta: float = 0.0
        self.r_rate: float = 0.0
        self.r_one: float = 0.0
        self.w_theta: float = _clip(0.0, self.w_theta_lo, self.w_theta_hi)
        self.w_rate: float = _clip(0.0, self.w_rate_lo, self.w_rate_hi)
        self.w_one: float = _clip(0.0, self.w_one_lo, self.w_one_hi)
        self.c00 = self.c11 = self.c22 = MISMATCH_P0
        self.c01 = self.c02 = self.c12 = 0.0
        self.c_max = 3.0 * MISMATCH_P0
        # what the data have covered, never forgotten (the plant does not change within a run): the doubt's share
        self.g00 = self.g11 = self.g22 = COVERAGE_P0
        self.g01 = self.g02 = self.g12 = 0.0

    def _regress(self, theta: float, theta_dot: float) -> float:
        """Filter the regressors one period; the baseline [N.m]: the regulators' lag and the modelled mismatch."""
        a: float = self.lag
        self.r_theta += a * (theta - self.r_theta)
        self.r_rate += a * (theta_dot - self.r_rate)
        self.r_one += a * (1.0 - self.r_one)
        return self.r_act + self.w_theta * self.r_theta + self.w_rate * self.r_rate + self.w_one * self.r_one

    def _learn(self, residual: float) -> None:
        """One recursive least-squares step of the mismatch model on ``residual`` [N.m], then the projection."""
        x0, x1, x2 = self.r_theta, self.r_rate, self.r_one
        q0 = self.c00 * x0 + self.c01 * x1 + self.c02 * x2
        q1 = self.c01 * x0 + self.c11 * x1 + self.c12 * x2
        q2 = self.c02 * x0 + self.c12 * x1 + self.c22 * x2
        lam = self.forget if self.c00 + self.c11 + self.c22 < self.c_max else 1.0
        den = lam + x0 * q0 + x1 * q1 + x2 * q2
        k0, k1, k2 = q0 / den, q1 / den, q2 / den
        self.w_theta = _clip(self.w_theta + k0 * residual, self.w_theta_lo, self.w_theta_hi)
        self.w_rate = _clip(self.w_rate + k1 * residual, self.w_rate_lo, self.w_rate_hi)
        self.w_one = _clip(self.w_one + k2 * residual, self.w_one_lo, self.w_one_hi)
        self.c00 = (self.c00 - k0 * q0) / lam
        self.c01 = (self.c01 - k0 * q1) / lam
        self.c02 = (self.c02 - k0 * q2) / lam
        self.c11 = (self.c11 - k1 * q1) / lam
        self.c12 = (self.c12 - k1 * q2) / lam
        self.c22 = (self.c22 - k2 * q2) / lam
        q0 = self.g00 * x0 + self.g01 * x1 + self.g02 * x2
        q1 = self.g01 * x0 + self.g11 * x1 + self.g12 * x2
        q2 = self.g02 * x0 + self.g12 * x1 + self.g22 * x2
        den = 1.0 + x0 * q0 + x1 * q1 + x2 * q2
        self.g00 -= q0 * q0 / den
        self.g01 -= q0 * q1 / den
        self.g02 -= q0 * q2 / den
        self.g11 -= q1 * q1 / den
        self.g12 -= q1 * q2 / den
        self.g22 -= q2 * q2 / den

    def _doubt(self) -> float:
        """What the mismatch model may still be wrong about at the current regressors [N.m]: the box's largest error
        of its prediction there, times the share of the uncertainty the data have left in that direction
        (``sqrt(x' G x / x' G0 x)``, G what the learning has covered, never forgotten); and what the slowest
        regulators could hide.

        Right after the state takes a direction the data never had (a fast ramp's first second, a speed never
        seen) the model cannot know the plant's mismatch there, and the evidence is discounted by what the box
        leaves open; along what it has fitted the share is small and the evidence counts in full.
        """
        x0, x1, x2 = self.r_theta, self.r_rate, self.r_one
        prior = COVERAGE_P0 * (x0 * x0 + x1 * x1 + x2 * x2)
        slow = self.r_slow if self.r_slow > 0.0 else -self.r_slow
        if prior <= 0.0:
            return slow
        spread = (self.g00 * x0 * x0 + self.g11 * x1 * x1 + self.g22 * x2 * x2
                  + 2.0 * (self.g01 * x0 * x1 + self.g02 * x0 * x2 + self.g12 * x1 * x2))
        share = math.sqrt(spread / prior) if spread > 0.0 else 0.0
        worst = (abs(x0) * max(self.w_theta_hi - self.w_theta, self.w_theta - self.w_theta_lo)
                 + abs(x1) * max(self.w_rate_hi - self.w_rate, self.w_rate - self.w_rate_lo)
                 + abs(x2) * max(self.w_one_hi - self.w_one, self.w_one - self.w_one_lo))
        return (share if share < 1.0 else 1.0) * worst + slow

    def _actuate(self, u_obs: float, u_applied: float) -> None:
        """The regulators' lag one period on: what the observer will see of it next step, then the pressure."""
        self.r_act += self.lag * (self.alpha0 * (self.p_hat - u_obs) - self.r_act)
        self.r_slow += self.lag * (self.alpha0 * (self.p_slow - self.p_hat) - self.r_slow)
        self.p_hat += self.a_reg * (u_applied - self.p_hat)
        self.p_slow += self.a_slow * (u_applied - self.p_slow)

    def _target(self, t, ref, theta, theta_dot):
        if self.mode == COMPLIANT:
            # the current position, a probe's width further towards the path: a constant gentle push
            return (theta + self.direction * self.probe, 0.0, 0.0)
        if self.mode == RECOVERY:
            # the path plus an offset closing at the ramp's rate: it meets a moving path too
            rate = self.ramp_rate * self.direction
            return (ref[0] + self.anchor + rate * (t - self.t_anchor), ref[1] + rate, ref[2])
        return ref

    def _switch(self, mode, t, theta, ref):
        self.mode, self.t_switch = mode, t
        self.t_anchor = t
        if mode != NORMAL:
            self.direction = 1.0 if ref[0] >= theta else -1.0
        self.anchor = theta - ref[0] if mode == RECOVERY else theta

    def step(self, t, theta, theta_dot, ref) -> Command:
        f, b = self._model(theta, theta_dot)
        m = self.alpha0 / b
        target = self._target(t, ref, theta, theta_dot)
        if self.mode == RECOVERY and self.direction * (theta_dot - ref[1]) <= 2.0 * self.ramp_rate:
            # once the arm has braked to about the ramp's rate, a lead over the ramp moves the ramp up to the arm:
            # pulled back by a slow loop, the arm would still lead when the ramp meets the path, and overshoot
            # it.  A faster arm (a runaway) is pulled back
            lead = self.direction * (theta - target[0])
            if lead > 0.0:
                self.anchor += self.direction * lead
                target = self._target(t, ref, theta, theta_dot)
        sigma = theta_dot - target[1] + self.lambda_s * (theta - target[0])
        self._start(sigma)
        delta_hat = self.z + self.k_w * sigma
        self.baseline = self._regress(theta, theta_dot)
        dh_nm = delta_hat * m

        # -- the mode machine --------------------------------------------------------
        e = theta - ref[0]
        speed = ref[1] if ref[1] > 0.0 else -ref[1]
        held = self.path_speed * self.speed_decay
        self.path_speed = speed if speed > held else held
        th1 = self.delta_th1_nm + self.th1_per_speed * self.path_speed
        push = self.delta_push_nm + self.push_per_speed * self.path_speed
        th2 = self.th2_share * th1
        # the evidence is known to within the doubt: a contact must stand out by it, and the plate is gone only
        # when the evidence stays below th2 by it (in Compliant the upper end of the interval is what is compared)
        doubt = self._doubt()
        if self.mode == NORMAL:
            direction = -1.0 if e > 0 else 1.0
            evidence = -direction * (dh_nm - self.baseline) - doubt
            if -self.e_th <= e <= self.e_th:
                # on the path no switch can fire: what the observer sees there is mismatch (or a contact too
                # light to push the arm off the path, bounded by the box whatever it is)
                self._learn(dh_nm - self.baseline)
        elif self.mode == COMPLIANT:
            evidence = -self.direction * (dh_nm - self.baseline) + doubt
        else:
            evidence = -self.direction * (dh_nm - self.baseline) - doubt
        settled = t - self.t_switch >= self.dwell_s
        new = self.mode
        if self.mode == NORMAL and settled and (abs(e) > self.e_th and evidence > th1 or evidence > push):
            # the draft's contact: the arm off its path and the evidence above th1; or evidence no free motion
            # shows, while the loop pushes the arm along the path into a yielding plate
            new = COMPLIANT
        elif self.mode == COMPLIANT and ((settled and evidence < th2)
                                         or self.direction * (theta - self.anchor) > self.e_th
                                         or self.direction * (ref[0] - theta) < -self.e_th):
            # the evidence is gone, the arm has moved towards the path by more than e_th (nothing holds it any
            # more: without this a light, strongly actuated plant can run away within the dwell time, since
            # Compliant has no position feedback), or the path is back on the arm's free side (the plate no
            # longer stands between them)
            new = RECOVERY
        elif self.mode == RECOVERY:
            if settled and (evidence > th1 and abs(theta - target[0]) > self.e_th or evidence > push):
                new = COMPLIANT
            elif self.direction * (target[0] - ref[0]) >= 0.0:
                new = NORMAL
        if new != self.mode:
            self._switch(new, t, theta, ref)
            target = self._target(t, ref, theta, theta_dot)
            new_sigma = theta_dot - target[1] + self.lambda_s * (theta - target[0])
            self.z -= self.k_w * (new_sigma - sigma)  # keeps Delta_hat continuous across the switch
            sigma = new_sigma

        # Compliant compensates the modelled mismatch, a torque on the arm, not the regulators' lag in Delta_hat (an
        # artefact of the observer's input: fed back, it pulled the arm off the plate at every switch)
        compensation = (self.baseline - self.r_act) / m if self.mode == COMPLIANT else delta_hat
        u, sigma, nominal = self._law(theta, theta_dot, target, f, b, compensation)
        if self.mode == COMPLIANT:
            nominal = 0.0  # the target moves with theta: e is constant, so sigma' = theta'' (eq 20 holds)
        p_psi, _, u_applied, saturated, _ = self.allocator.allocate(u)
        self._observe(u, u_applied, nominal, f, b, delta_hat)
        self._actuate(u if self.commanded else u_applied, u_applied)
        return _tuple_new(Command, (p_psi, u, u_applied, saturated, self.mode, dh_nm, target[0], sigma, evidence,
                                       self.w_theta, self.w_rate, self.w_one, self.path_speed))


CONTROLLERS = {"smc": SMC, "smcndo": SMCNDO, "smcwndos": SMCWNDOS}


def make_controller(name: str, params, gains: Gains | None = None, observer_input: str | None = None):
    """The controller called ``name`` (smc, smcndo, smcwndos) on the nominal ``params``.

    ``observer_input`` overrides the gains' choice ("commanded" or "applied").
    """
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}") from None
    gains = gains or Gains()
    check_gains(gains, "gains")
    if observer_input is not None and cls is not SMC:
        import dataclasses

        section = cls._section
        gains = dataclasses.replace(gains, **{section: dataclasses.replace(getattr(gains, section),
                                                                            observer_input=observer_input)})
    try:
        return cls(params, gains)
    except ValueError as e:   # gains that do not fit the plant (p_pre_psi above p_max_psi, delta_alpha >= alpha)
        raise SoftsegError(f"{name}: {e}") from None
