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
from softseg.realtime.gains import Gains, check_gains

__all__ = ["Command", "SMC", "SMCNDO", "SMCWNDOS", "CONTROLLERS", "make_controller",
           "NORMAL", "COMPLIANT", "RECOVERY", "MISMATCH_P0"]

NORMAL, COMPLIANT, RECOVERY = "normal", "compliant", "recovery"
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
        return _tuple_new(Command, (p_psi, u, u_applied, saturated, NORMAL, 0.0, th_d, sigma, 0.0))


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
                                       ref[0], sigma, 0.0))


#: the mismatch model's prior covariance (per weight, the regressors in rad, rad/s and 1): weak, the data decide
MISMATCH_P0 = 1e4


class SMCWNDOS(SMCNDO):
    """SMCNDO with the three-mode machine of section 2.5 (docs/controllers.md).

    * Normal: track the original path; learn the model mismatch as a function of the state,
      ``baseline = w_theta theta_f + w_rate theta_dot_f + w_one one_f`` (the regressors through the observer's
      own lag ``k_w / (s + k_w)``, the weights by recursive least squares forgetting over ``baseline_tau_s``),
      while the contact evidence stays below ``th1 / 2``.  Contact evidence ``D = -d (Delta_hat - baseline) m``
      [N.m], with ``d`` the direction from the arm to the path.  Normal -> Compliant when ``|e| > e_th`` and
      ``D > th1``.
    * Compliant: target = the current position plus ``probe_deg`` towards the path, at rest: a
      constant gentle push that keeps the plate detectable (and, once it is gone, a creep towards the
      path); only the baseline is compensated, not the contact.  Compliant -> Recovery when ``D < th2``,
      or at once when the arm has moved more than ``e_th`` towards the path from where Compliant began.
    * Recovery: a ramp at ``recovery_rate_deg_s`` from the position at the switch towards the path,
      full compensation; once the arm has braked to twice the ramp's rate or less, a lead over the ramp moves
      the ramp up to the arm;
      -> Compliant when ``D > th1`` and the ramp's error exceeds ``e_th``; -> Normal when the ramp meets the
      path.
    * Every switch but "the ramp meets the path" waits ``dwell_s`` after the previous one.  At a switch
      z is shifted so that Delta_hat stays continuous (bumpless).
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
        self.delta_th1_nm, self.delta_th2_nm = mg.delta_th1_nm, mg.delta_th2_nm
        self.mode = NORMAL
        self.t_switch = -math.inf
        self.baseline = 0.0
        self.direction = 1.0
        self.anchor = 0.0      # Compliant: contact position; Recovery: ramp start
        self.t_anchor = 0.0
        # the mismatch model: regressors (theta, theta_dot, 1) through the observer's lag, their weights and
        # the least-squares covariance (symmetric: six entries); it forgets only while the covariance is
        # below its start, so that a long hold (one direction excited) cannot wind it up
        self.lag = self.T * self.k_w
        self.forget = 1.0 - self.T / mg.baseline_tau_s
        self.r_theta: float = 0.0
        self.r_rate: float = 0.0
        self.r_one: float = 0.0
        self.w_theta: float = 0.0
        self.w_rate: float = 0.0
        self.w_one: float = 0.0
        self.c00 = self.c11 = self.c22 = MISMATCH_P0
        self.c01 = self.c02 = self.c12 = 0.0
        self.c_max = 3.0 * MISMATCH_P0

    def _regress(self, theta: float, theta_dot: float) -> float:
        """Filter the regressors one period; the mismatch the model predicts now (the baseline)."""
        a: float = self.lag
        self.r_theta += a * (theta - self.r_theta)
        self.r_rate += a * (theta_dot - self.r_rate)
        self.r_one += a * (1.0 - self.r_one)
        return self.w_theta * self.r_theta + self.w_rate * self.r_rate + self.w_one * self.r_one

    def _learn(self, residual: float) -> None:
        """One recursive least-squares step of the mismatch model on ``residual = Delta_hat - baseline``."""
        x0, x1, x2 = self.r_theta, self.r_rate, self.r_one
        q0 = self.c00 * x0 + self.c01 * x1 + self.c02 * x2
        q1 = self.c01 * x0 + self.c11 * x1 + self.c12 * x2
        q2 = self.c02 * x0 + self.c12 * x1 + self.c22 * x2
        lam = self.forget if self.c00 + self.c11 + self.c22 < self.c_max else 1.0
        den = lam + x0 * q0 + x1 * q1 + x2 * q2
        k0, k1, k2 = q0 / den, q1 / den, q2 / den
        self.w_theta += k0 * residual
        self.w_rate += k1 * residual
        self.w_one += k2 * residual
        self.c00 = (self.c00 - k0 * q0) / lam
        self.c01 = (self.c01 - k0 * q1) / lam
        self.c02 = (self.c02 - k0 * q2) / lam
        self.c11 = (self.c11 - k1 * q1) / lam
        self.c12 = (self.c12 - k1 * q2) / lam
        self.c22 = (self.c22 - k2 * q2) / lam

    def _target(self, t, ref, theta, theta_dot):
        if self.mode == COMPLIANT:
            # the current position, a probe's width further towards the path: a constant gentle push
            return (theta + self.direction * self.probe, 0.0, 0.0)
        if self.mode == RECOVERY:
            rate = self.ramp_rate * self.direction
            return (self.anchor + rate * (t - self.t_anchor), rate, 0.0)
        return ref

    def _switch(self, mode, t, theta, ref):
        self.mode, self.t_switch = mode, t
        self.anchor, self.t_anchor = theta, t
        if mode != NORMAL:
            self.direction = 1.0 if ref[0] >= theta else -1.0

    def step(self, t, theta, theta_dot, ref) -> Command:
        f, b = self._model(theta, theta_dot)
        m = self.alpha0 / b
        target = self._target(t, ref, theta, theta_dot)
        if self.mode == RECOVERY and self.direction * theta_dot <= 2.0 * self.ramp_rate:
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

        # -- the mode machine --------------------------------------------------------
        e = theta - ref[0]
        if self.mode == NORMAL:
            direction = -1.0 if e > 0 else 1.0
            evidence = -direction * (delta_hat - self.baseline) * m
            if evidence < 0.5 * self.delta_th1_nm:
                # what opposes the motion less than half a contact is mismatch: learn it
                self._learn(delta_hat - self.baseline)
        else:
            evidence = -self.direction * (delta_hat - self.baseline) * m
        settled = t - self.t_switch >= self.dwell_s
        new = self.mode
        if self.mode == NORMAL and settled and abs(e) > self.e_th and evidence > self.delta_th1_nm:
            new = COMPLIANT
        elif self.mode == COMPLIANT and ((settled and evidence < self.delta_th2_nm)
                                         or self.direction * (theta - self.anchor) > self.e_th):
            # the evidence is gone, or the arm has moved towards the path by more than e_th: nothing holds
            # it any more (without the second test a light, strongly actuated plant can run away within
            # the dwell time, since Compliant has no position feedback)
            new = RECOVERY
        elif self.mode == RECOVERY:
            if settled and evidence > self.delta_th1_nm and abs(theta - target[0]) > self.e_th:
                new = COMPLIANT
            elif self.direction * (target[0] - ref[0]) >= 0.0:
                new = NORMAL
        if new != self.mode:
            self._switch(new, t, theta, ref)
            target = self._target(t, ref, theta, theta_dot)
            new_sigma = theta_dot - target[1] + self.lambda_s * (theta - target[0])
            self.z -= self.k_w * (new_sigma - sigma)  # keeps Delta_hat continuous across the switch
            sigma = new_sigma

        compensation = self.baseline if self.mode == COMPLIANT else delta_hat
        u, sigma, nominal = self._law(theta, theta_dot, target, f, b, compensation)
        if self.mode == COMPLIANT:
            nominal = 0.0  # the target moves with theta: e is constant, so sigma' = theta'' (eq 20 holds)
        p_psi, _, u_applied, saturated, _ = self.allocator.allocate(u)
        self._observe(u, u_applied, nominal, f, b, delta_hat)
        return _tuple_new(Command, (p_psi, u, u_applied, saturated, self.mode, delta_hat * m, target[0],
                                       sigma, evidence))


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
