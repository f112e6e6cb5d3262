"""Controllers (softseg.realtime.controllers) against hand derivations.

The plant of the closed-loop tests is eq 9 itself, nothing more: x1' = x2, x2' = f(x1, x2) + b(x1) u + Delta
with f = ``segment_math.drift`` and b = ``segment_math.input_gain`` of the controllers' own nominal
parameters, u = R(psi).p from the commanded pressures, held over a sample and integrated with RK4 substeps.
No regulator lag, no plate. The pressures are what actuates, so the allocation is always in the loop; a
1e6 psi limit takes its saturation out.

The plant's damping pole d/M is about 1150 1/s: over a held sample x2 relaxes, and the sigma a held u gives
falls short of the continuous one by about (d/M) T / 2. The rates below keep that short-fall to about 1 %
where the tolerance is a few %; at the rig's 120 Hz the continuous formulas would not hold.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from softseg.plant_fmu import Parameters
from softseg.plant_fmu.generated import segment_math as S
from softseg.realtime.allocation import PressureAllocator
from softseg.realtime.controllers import (
    COMPLIANT,
    COVERAGE_P0,
    NORMAL,
    RECOVERY,
    REGULATOR_DOUBT,
    SMC,
    SMCNDO,
    SMCWNDOS,
    SPEED_MEMORY_S,
    Command,
    make_controller,
)
from softseg.realtime.gains import Bounds, Gains
from tests.support.blocked import run_blocked

SRC = Path(__file__).resolve().parents[2] / "src"
P = Parameters()
ROW = S.actuation_row(P)


def with_gains(rate_hz: float = 120.0, **sections) -> Gains:
    """Default gains at ``rate_hz`` with some fields of some sections replaced: with_gains(smcndo={"eta": 5})."""
    g = Gains(controller_rate_hz=rate_hz)
    return dataclasses.replace(g, **{k: dataclasses.replace(getattr(g, k), **v) for k, v in sections.items()})


def unlimited(params=P) -> PressureAllocator:
    return PressureAllocator(S.actuation_row(params), p_pre_psi=1.0, p_max_psi=1e6)


def mass(theta: float) -> float:
    """m(theta) = alpha / b(theta) [kg m^2]."""
    return P.alpha / S.input_gain(theta, P)


def dot(r, p) -> float:
    return math.fsum(ri * pi for ri, pi in zip(r, p))


class IdealPlant:
    """Eq 9 with u = R.p held over the sample; RK4 with substeps of at most 0.2 ms."""

    def __init__(self, theta: float, theta_dot: float):
        self.x1, self.x2 = theta, theta_dot

    @staticmethod
    def _acc(x1, x2, u, delta):
        return S.drift(x1, x2, P) + S.input_gain(x1, P) * u + delta

    def advance(self, p_psi, T: float, delta: float = 0.0) -> None:
        u = dot(ROW, p_psi)
        n = max(1, math.ceil(T / 2e-4 - 1e-9))
        h = T / n
        x1, x2, a = self.x1, self.x2, self._acc
        for _ in range(n):
            k1x, k1v = x2, a(x1, x2, u, delta)
            k2x, k2v = x2 + h / 2 * k1v, a(x1 + h / 2 * k1x, x2 + h / 2 * k1v, u, delta)
            k3x, k3v = x2 + h / 2 * k2v, a(x1 + h / 2 * k2x, x2 + h / 2 * k2v, u, delta)
            k4x, k4v = x2 + h * k3v, a(x1 + h * k3x, x2 + h * k3v, u, delta)
            x1 += h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
            x2 += h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        self.x1, self.x2 = x1, x2


def run(ctrl, plant: IdealPlant, n: int, ref=lambda t: (0.0, 0.0, 0.0), delta=lambda t: 0.0):
    """n controller steps on the plant; [(t, theta, theta_dot, Command)] with the state the step measured.

    ``delta(t)`` is the disturbance over the hold that starts at t.
    """
    out = []
    for k in range(n):
        t = k * ctrl.T
        th, thd = plant.x1, plant.x2
        cmd = ctrl.step(t, th, thd, ref(t))
        out.append((t, th, thd, cmd))
        plant.advance(cmd.p_psi, ctrl.T, delta(t))
    return out


def delta_hat(row) -> float:
    """Delta_hat [rad/s^2] from Command.delta_hat_nm = Delta_hat m(theta)."""
    _, th, _, cmd = row
    return cmd.delta_hat_nm / mass(th)


# =========================================================================== 1. reaching


def still(value):
    return lambda t: (value, 0.0, 0.0)


def sine(offset, amplitude, hz, phase=0.0):
    w = 2 * math.pi * hz
    return lambda t: (offset + amplitude * math.sin(w * t + phase), amplitude * w * math.cos(w * t + phase),
                      -amplitude * w * w * math.sin(w * t + phase))


@pytest.mark.parametrize("theta0, theta_dot0, ref", [
    (0.0, 0.0, still(0.3)),         # sigma0 = lambda e0 = -1.2 rad/s
    (0.2, 0.5, sine(0.0, 0.3, 1.0)),  # sigma0 = 0.5 - 1.88 + 0.8 = -0.58 rad/s on a path with xdd_d up to 12 rad/s^2
    (0.2, 2.0, sine(0.0, 0.3, 0.5)),  # sigma0 = 2 - 0.94 + 0.8 = +1.86 rad/s
], ids=["still", "sine-1Hz", "sine-0.5Hz"])
def test_smcndo_reaching_time_is_the_closed_form(theta0, theta_dot0, ref):
    """Outside the layer sigma' = -k_sf sigma - eta sign(sigma) (eq 16, Delta = Delta_hat = 0), so
    |sigma| + eta/k_sf decays at k_sf: t_r = ln((|sigma0| + eta/k_sf) / (mu + eta/k_sf)) / k_sf. Inside,
    sigma' = -(k_sf + eta/mu) sigma."""
    k_sf, eta, mu, rate = 50.0, 5.0, 0.05, 50_000.0
    # observer off (k_w = 0, Delta_hat = 0): it would learn the hold's short-fall as a disturbance and
    # bend the law under test; the observer has its own tests below
    g = with_gains(rate, smcndo={"k_sf": k_sf, "eta": eta, "mu": mu, "k_w": 0.0})
    ctrl = SMCNDO(P, g, unlimited())
    lam = g.smcndo.lambda_s
    r0 = ref(0.0)
    sigma0 = theta_dot0 - r0[1] + lam * (theta0 - r0[0])
    a = eta / k_sf
    t_r = math.log((abs(sigma0) + a) / (mu + a)) / k_sf
    layer = k_sf + eta / mu
    rows = run(ctrl, IdealPlant(theta0, theta_dot0), int((1.1 * t_r + 1.0 / layer) * rate), ref)
    sig = [r[3].sigma for r in rows]
    assert sig[0] == pytest.approx(sigma0, abs=1e-12)

    n = next(i for i, s in enumerate(sig) if abs(s) <= mu)
    assert all(s * sigma0 > 0 for s in sig[:n])      # a monotone approach from one side
    t_hit = (n - 1 + (abs(sig[n - 1]) - mu) / (abs(sig[n - 1]) - abs(sig[n]))) / rate
    assert t_hit == pytest.approx(t_r, rel=0.02)
    assert 0.025 < t_r < 0.06                         # long enough to measure, as designed
    without_eta = math.log(abs(sigma0) / mu) / k_sf   # what a law missing eta would take: > 25 % longer
    assert abs(without_eta / t_r - 1) > 0.25

    # inside the boundary layer, sat is linear: |sigma| = mu exp(-(k_sf + eta/mu) (t - t_r)); one time constant
    # (later, the hold's short-fall on a moving path, about (d/M) T/2 xdd_d, is no longer small against sigma)
    m = n + int(1.0 / layer * rate)
    assert abs(sig[m]) == pytest.approx(mu * math.exp(-layer * (m / rate - t_hit)), rel=0.03)
    assert all(r[3].delta_hat_nm == 0.0 and not r[3].saturated for r in rows)


def eta_eq14(g: Gains, theta, theta_dot, ref) -> float:
    """Eq 14 with the corrected factor 1/(1 - alpha_m) (docs/model.md), from the measured state."""
    b = g.bounds
    alpha_m = b.delta_alpha / P.alpha
    e_dot = theta_dot - ref[1]
    f, m = S.drift(theta, theta_dot, P), mass(theta)
    return (alpha_m * abs(g.smc.lambda_s * e_dot - ref[2] + f)
            + abs(b.delta_k * theta / m) + abs(b.delta_d * theta_dot / m) + abs(b.tau_m_nm / m)
            + g.smc.epsilon) / (1.0 - alpha_m)


@pytest.mark.parametrize("bounds", [
    {},                                                                  # the draft's: eta of 1e3-1e4 rad/s^2
    {"delta_d": 0.01, "delta_alpha": 0.02 * P.alpha, "tau_m_nm": 0.005},  # narrow: eta ~ 150, below xdd_d
], ids=["draft-bounds", "narrow-bounds"])
def test_smc_sigma_moves_at_eta_of_eq14_each_step(bounds):
    """With Delta = 0 the law of eq 14 gives sigma' = -eta sign(sigma) exactly; eta depends on the state."""
    rate = 50_000.0
    g = with_gains(rate, bounds=bounds)
    ctrl = SMC(P, g, unlimited())
    ref = sine(0.05, 0.1, 8.0, math.pi / 2)  # a moving path (xdd_d about -250 rad/s^2): the feed-forward counts
    r0 = ref(0.0)
    rows = run(ctrl, IdealPlant(r0[0] - 0.05, r0[1]), 300, ref)   # sigma0 = -0.2 rad/s, at rest
    T = 1.0 / rate
    etas = []
    for (t, th, thd, cmd), nxt in zip(rows, rows[1:]):
        r = ref(t)
        assert cmd.sigma == pytest.approx(thd - r[1] + g.smc.lambda_s * (th - r[0]), abs=1e-12)
        eta = eta_eq14(g, th, thd, r)
        etas.append(eta)
        rate_k = (nxt[3].sigma - cmd.sigma) / T
        # tolerance: the hold's short-fall, about (d/M) T/2 = 1.2 % of x2' = xdd_d - eta sign(sigma) - lambda e'
        assert rate_k == pytest.approx(-eta * math.copysign(1.0, cmd.sigma), abs=0.02 * (eta + abs(r[2]))), t
    if not bounds:
        assert max(etas) > 5 * min(etas)     # the state-dependent terms of eq 14 really matter here
    else:                                    # the path's acceleration is not small against eta
        assert max(abs(ref(r[0])[2]) for r in rows) > max(etas)

    # the first crossing of sigma = 0 comes no later than |sigma0| / (the smallest eta on the way)
    sig = [r[3].sigma for r in rows]
    n = next(i for i, s in enumerate(sig) if s * sig[0] <= 0)
    assert n > 3                             # a reaching phase of several steps, then chattering
    assert n * T <= abs(sig[0]) / min(etas[:n]) + T


# =========================================================================== 2. observer


@pytest.mark.parametrize("name", ["smcndo", "smcwndos"])
@pytest.mark.parametrize("delta, ref", [(40.0, still(0.1)), (-40.0, sine(0.1, 0.1, 0.5))], ids=["still", "sine"])
def test_observer_follows_eq20_after_a_step_disturbance(name, delta, ref):
    """Delta_hat' = k_w (Delta - Delta_hat) (eq 20): after a step at t0, Delta_hat = Delta (1 - exp(-k_w (t - t0)))
    and, discretely (Euler in z), Delta (1 - (1 - k_w T)^n); the error decays at k_w."""
    rate = 5000.0
    g = with_gains(rate)
    ctrl = SMCNDO(P, g, unlimited()) if name == "smcndo" else SMCWNDOS(P, g, unlimited())
    assert ctrl.ndo.observer_input == "commanded"
    k_w, T = ctrl.ndo.k_w, 1.0 / rate
    n0 = 100                                            # t0 = 20 ms, on a sample
    r0 = ref(0.0)
    rows = run(ctrl, IdealPlant(r0[0], r0[1]), n0 + 1000, ref, lambda t: delta if t >= n0 * T - 1e-12 else 0.0)
    dh = [delta_hat(r) for r in rows]
    assert max(abs(x) for x in dh[:n0 + 1]) < 2e-3 * abs(delta)   # on the path, before the step
    assert all(r[3].mode == NORMAL and not r[3].saturated for r in rows)
    for n in range(1, 1000):
        assert dh[n0 + n] == pytest.approx(delta * (1 - math.exp(-k_w * n * T)), abs=5e-3 * abs(delta))
        assert dh[n0 + n] == pytest.approx(delta * (1 - (1 - k_w * T) ** n), abs=5e-3 * abs(delta))
    assert dh[-1] == pytest.approx(delta * (1 - math.exp(-k_w * 0.2)), rel=2e-3)

    # least-squares slope of ln|Delta - Delta_hat| over 10-150 ms after the step: -k_w
    pts = [(n * T, math.log(abs(delta - dh[n0 + n]))) for n in range(50, 750)]
    mt = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    slope = sum((p[0] - mt) * (p[1] - my) for p in pts) / sum((p[0] - mt) ** 2 for p in pts)
    assert slope == pytest.approx(-k_w, rel=0.01)


# =========================================================================== 3. saturation-aware observer


def test_applied_observer_stays_at_delta_while_commanded_winds_up():
    """Under saturation the plant gets u_applied: Delta_hat' = k_w (Delta - Delta_hat) + k_w b (u_applied - u_obs).
    With u_obs = u_applied it is eq 20 (bounded, -> Delta); with the commanded u the error term feeds itself."""
    rate, delta, n0, n = 5000.0, -200.0, 100, 2000      # Delta [rad/s^2]; step at 20 ms; 0.4 s after
    g = with_gains(rate)
    tight = P.replace(p_max_psi=4.0)                     # b u_max = 29 rad/s^2/psi * 4 psi < |Delta|
    ref = (0.05, 0.0, 0.0)
    res = {}
    for obs in ("commanded", "applied"):
        ctrl = make_controller("smcndo", tight, g, observer_input=obs)
        assert ctrl.allocator.p_max_psi == 4.0 and ctrl.ndo.observer_input == obs
        rows = run(ctrl, IdealPlant(0.05, 0.0), n0 + n, lambda t: ref,
                   lambda t: delta if t >= n0 / rate - 1e-12 else 0.0)
        res[obs] = rows
        assert sum(r[3].saturated for r in rows[n0:]) > 0.9 * n
        assert not any(r[3].saturated for r in rows[:n0])
        # the generalised eq 20, step by step
        k_w, T = ctrl.ndo.k_w, 1.0 / rate
        for k in range(n0 + 30, n0 + n - 1):   # after the first 6 ms (the hold's short-fall at the step)
            (_, th, _, cmd), nxt = rows[k], rows[k + 1]
            u_obs = cmd.u if obs == "commanded" else cmd.u_applied
            want = k_w * (delta - delta_hat(rows[k])) + k_w * S.input_gain(th, P) * (cmd.u_applied - u_obs)
            got = (delta_hat(nxt) - delta_hat(rows[k])) / T
            assert got == pytest.approx(want, abs=0.01 * k_w * abs(delta)), (obs, k)

    applied = [delta_hat(r) for r in res["applied"]]
    commanded = [delta_hat(r) for r in res["commanded"]]
    assert max(abs(x) for x in applied) <= 1.01 * abs(delta)           # never beyond the true Delta
    assert applied[-1] == pytest.approx(delta, rel=0.02)
    assert commanded[-1] < 4.0 * delta                                  # far beyond: windup
    assert all(b < a for a, b in zip(commanded[n0 + n // 2:], commanded[n0 + n // 2 + 1:]))  # still drifting
    assert res["commanded"][-1][3].u > 5 * res["commanded"][-1][3].u_applied


# =========================================================================== 4. SMCWNDOS mode machine

TH1, TH2 = Gains().modes.delta_th1_nm, Gains().modes.delta_th2_nm
E_TH = math.radians(Gains().modes.e_th_deg)
UP, DOWN = 1 + 1e-6, 1 - 1e-6   # just above / just below a threshold
T_NOW = 10.0


#: A model-mismatch baseline the evidence must subtract [N.m]: the mismatch model's constant, within the box.
BASELINE_NM = 0.01


def wndos(**modes) -> SMCWNDOS:
    ctrl = SMCWNDOS(P, with_gains(modes=modes) if modes else Gains())
    ctrl.w_one = BASELINE_NM
    ctrl.t_switch = T_NOW - 5.0  # long settled
    return ctrl


def settle(ctrl, theta, theta_dot) -> float:
    """Put the mismatch model where this step's state leaves it unchanged and fully covered: its regressors at
    (theta, theta_dot, 1), nothing left to doubt, the regulators' model at rest; returns the baseline this step
    then computes [N.m], written out by hand."""
    ctrl.r_theta, ctrl.r_rate, ctrl.r_one = theta, theta_dot, 1.0
    ctrl.g00 = ctrl.g01 = ctrl.g02 = ctrl.g11 = ctrl.g12 = ctrl.g22 = 0.0
    ctrl.r_act = ctrl.r_slow = 0.0
    return ctrl.w_theta * theta + ctrl.w_rate * theta_dot + ctrl.w_one


def target_of(ctrl, t, theta, ref):
    """The target each mode tracks (section 2.5, the class docstring), written out by hand."""
    mg = ctrl.gains.modes
    if ctrl.mode == COMPLIANT:
        return theta + ctrl.direction * math.radians(mg.probe_deg), 0.0, 0.0
    if ctrl.mode == RECOVERY:   # the path plus an offset (anchor) closing at the recovery rate
        rate = ctrl.direction * math.radians(mg.recovery_rate_deg_s)
        return ref[0] + ctrl.anchor + rate * (t - ctrl.t_anchor), ref[1] + rate, ref[2]
    return ref


def sigma_for(ctrl, target, theta, theta_dot):
    return theta_dot - target[1] + ctrl.ndo.lambda_s * (theta - target[0])


def put_evidence(ctrl, t, theta, theta_dot, ref, evidence_nm) -> float:
    """Set z so that this step sees D = -d (Delta_hat m - baseline) = evidence_nm, the model settled and covered
    (:func:`settle`: no doubt); returns that Delta_hat [rad/s^2]."""
    if ctrl.mode == NORMAL:
        d = -1.0 if theta - ref[0] > 0 else 1.0
    else:
        d = ctrl.direction
    baseline = settle(ctrl, theta, theta_dot)
    dh = (baseline - evidence_nm / d) / mass(theta)
    ctrl.z = dh - ctrl.ndo.k_w * sigma_for(ctrl, target_of(ctrl, t, theta, ref), theta, theta_dot)
    ctrl._started = True  # z is set by hand: no bumpless start
    return dh


def check_bumpless(ctrl, cmd, t, theta, theta_dot, ref, dh_before, old_target):
    """Delta_hat just after the switch (this step's observer update, eq 19 in Euler form, taken back out of z)
    equals Delta_hat before it; and without the z shift it would have jumped by k_w (sigma_new - sigma_old)."""
    k_w, T = ctrl.ndo.k_w, ctrl.T
    new_target = target_of(ctrl, t, theta, ref)
    assert cmd.sigma == pytest.approx(sigma_for(ctrl, new_target, theta, theta_dot), abs=1e-12)
    assert cmd.delta_hat_nm == pytest.approx(dh_before * mass(theta), rel=1e-12)
    f, b = S.drift(theta, theta_dot, P), S.input_gain(theta, P)
    # in Compliant e is held constant by construction, so the observer drops the lambda e' term
    nominal = 0.0 if ctrl.mode == COMPLIANT else ctrl.ndo.lambda_s * (theta_dot - new_target[1]) - new_target[2]
    z_after_switch = ctrl.z + T * k_w * (nominal + f + b * cmd.u + dh_before)
    assert z_after_switch + k_w * cmd.sigma == pytest.approx(dh_before, abs=1e-9)
    jump = k_w * (cmd.sigma - sigma_for(ctrl, old_target, theta, theta_dot))
    assert abs(jump) > 1e-3


@pytest.mark.parametrize("side, e_factor, d_factor, expect", [
    (+1, UP, UP, COMPLIANT),          # arm beyond the path, pushed back
    (-1, UP, UP, COMPLIANT),          # arm short of the path, held back
    (+1, DOWN, UP, NORMAL),           # |e| just below e_th
    (-1, DOWN, UP, NORMAL),
    (+1, UP, DOWN, NORMAL),           # D just below th1
    (-1, UP, DOWN, NORMAL),
    (+1, 3.0, -3.0, NORMAL),          # a large disturbance, but towards the path: no contact
])
def test_normal_to_compliant_needs_both_thresholds(side, e_factor, d_factor, expect):
    ctrl = wndos()
    ref = (0.1, 0.02, 0.3)
    theta, theta_dot = ref[0] + side * e_factor * E_TH, 0.01
    old_target = target_of(ctrl, T_NOW, theta, ref)
    dh = put_evidence(ctrl, T_NOW, theta, theta_dot, ref, d_factor * TH1)
    cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
    assert cmd.mode == ctrl.mode == expect
    if expect == COMPLIANT:
        assert ctrl.direction == -side and ctrl.t_switch == T_NOW
        probe = math.radians(ctrl.gains.modes.probe_deg)
        assert cmd.theta_target == pytest.approx(theta - side * probe, abs=1e-15)  # probe_deg towards the path
        check_bumpless(ctrl, cmd, T_NOW, theta, theta_dot, ref, dh, old_target)
    else:
        assert cmd.theta_target == ref[0]


@pytest.mark.parametrize("since, expect", [(0.4 - 1e-6, NORMAL), (0.4 + 1e-6, COMPLIANT)])
def test_dwell_blocks_an_early_normal_to_compliant(since, expect):
    ctrl = wndos(dwell_s=0.4)
    ctrl.t_switch = T_NOW - since
    ref = (0.1, 0.0, 0.0)
    theta = ref[0] - 3 * E_TH
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, 3 * TH1)
    assert ctrl.step(T_NOW, theta, 0.0, ref).mode == expect


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("d_factor, since, expect", [
    (DOWN, 5.0, RECOVERY),            # D just below th2: the plate is gone
    (UP, 5.0, COMPLIANT),             # D just above th2: still there
    (0.0, 0.4 - 1e-6, COMPLIANT),     # gone, but the dwell has not passed
    (0.0, 0.4 + 1e-6, RECOVERY),
])
def test_compliant_to_recovery_when_evidence_falls_below_th2(direction, d_factor, since, expect):
    ctrl = wndos(dwell_s=0.4)
    ctrl.mode, ctrl.direction, ctrl.t_switch = COMPLIANT, direction, T_NOW - since
    theta, theta_dot = 0.15, -0.003
    ctrl.anchor = theta  # the arm has not moved since Compliant began
    ref = (theta + direction * 0.1, 0.0, 0.0)          # the path lies in `direction`
    old_target = target_of(ctrl, T_NOW, theta, ref)
    dh = put_evidence(ctrl, T_NOW, theta, theta_dot, ref, d_factor * TH2)
    cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
    assert cmd.mode == ctrl.mode == expect
    if expect == COMPLIANT:                            # the current position plus probe_deg towards the path
        probe = math.radians(ctrl.gains.modes.probe_deg)
        assert cmd.theta_target == pytest.approx(theta + direction * probe, abs=1e-15)
    else:                                              # the ramp starts where the arm is, as an offset from the path
        assert (ctrl.anchor, ctrl.t_anchor, ctrl.t_switch, ctrl.direction) == (theta - ref[0], T_NOW, T_NOW, direction)
        assert cmd.theta_target == pytest.approx(theta, abs=1e-15)
        check_bumpless(ctrl, cmd, T_NOW, theta, theta_dot, ref, dh, old_target)


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("moved, expect", [(0.999, COMPLIANT), (1.001, RECOVERY)])
def test_compliant_ends_at_once_when_the_arm_moves_towards_the_path(direction, moved, expect):
    """The plate is gone when the arm has moved more than e_th towards the path, dwell or not."""
    ctrl = wndos(dwell_s=0.4)
    ctrl.mode, ctrl.direction, ctrl.t_switch, ctrl.anchor = COMPLIANT, direction, T_NOW - 0.01, 0.15
    theta = 0.15 + direction * moved * E_TH
    ref = (theta + direction * 0.1, 0.0, 0.0)
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, 3 * TH1)  # the evidence alone says: still pressed
    assert ctrl.step(T_NOW, theta, 0.0, ref).mode == expect


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_recovery_target_ramps_at_the_recovery_rate(direction):
    """Enter Recovery from Compliant, then hold the arm still: the target is theta_switch + d rate (t - t_switch)."""
    ctrl = wndos()
    ctrl.mode, ctrl.direction = COMPLIANT, direction
    theta = 0.05
    ref = (theta + direction * 0.3, 0.0, 0.0)
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, 0.0)
    rate = math.radians(ctrl.gains.modes.recovery_rate_deg_s)
    targets = []
    for k in range(25):
        t = T_NOW + k * ctrl.T
        cmd = ctrl.step(t, theta, 0.0, ref)
        assert cmd.mode == RECOVERY
        assert cmd.theta_target == pytest.approx(theta + direction * rate * (t - T_NOW), abs=1e-12)
        targets.append(cmd.theta_target)
    steps = [b - a for a, b in zip(targets, targets[1:])]
    assert steps == pytest.approx([direction * rate * ctrl.T] * len(steps), rel=1e-6)


@pytest.mark.parametrize("behind", [False, True])
@pytest.mark.parametrize("err_factor, d_factor, since, expect", [
    (UP, UP, 5.0, COMPLIANT),         # the plate is back: D > th1 and the ramp left the arm behind
    (DOWN, UP, 5.0, RECOVERY),        # ramp error just below e_th
    (UP, DOWN, 5.0, RECOVERY),        # D just below th1
    (UP, UP, 0.4 - 1e-6, RECOVERY),   # dwell
    (UP, UP, 0.4 + 1e-6, COMPLIANT),
])
def test_recovery_to_compliant_needs_evidence_and_ramp_error(behind, err_factor, d_factor, since, expect):
    ctrl = wndos(dwell_s=0.4)
    direction = 1.0
    ctrl.mode, ctrl.direction, ctrl.t_switch = RECOVERY, direction, T_NOW - since
    rate = math.radians(ctrl.gains.modes.recovery_rate_deg_s)
    # an arm ahead of the ramp moves faster than twice its rate, or the ramp would move up to it
    theta, theta_dot = 0.1, (3.0 * rate if behind else 0.0)
    ref = (0.3, 0.0, 0.0)
    gap = (-1.0 if behind else 1.0) * err_factor * E_TH   # ramp target - theta
    ctrl.t_anchor = T_NOW - 2.0
    ctrl.anchor = theta + gap - direction * rate * 2.0 - ref[0]
    old_target = target_of(ctrl, T_NOW, theta, ref)
    assert old_target[0] == pytest.approx(theta + gap, abs=1e-15)
    dh = put_evidence(ctrl, T_NOW, theta, theta_dot, ref, d_factor * TH1)
    cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
    assert cmd.mode == ctrl.mode == expect
    if expect == COMPLIANT:
        assert ctrl.t_switch == T_NOW and ctrl.direction == 1.0
        assert cmd.theta_target == pytest.approx(theta + math.radians(ctrl.gains.modes.probe_deg), abs=1e-15)
        check_bumpless(ctrl, cmd, T_NOW, theta, theta_dot, ref, dh, old_target)
    else:
        assert cmd.theta_target == pytest.approx(old_target[0], abs=1e-15)


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("lead_factor, speed_factor, moves", [
    (0.5, 0.0, True), (3.0, 1.0, True), (0.5, 2.0 - 1e-6, True),   # braked to twice the ramp's rate or less
    (0.5, 2.0 + 1e-6, False), (3.0, 5.0, False),                    # faster: a runaway, pulled back
    (-0.5, 0.0, False),                                              # behind the ramp: nothing to move
])
def test_the_recovery_ramp_moves_up_to_a_braked_arm_only(direction, lead_factor, speed_factor, moves):
    """An arm ahead of the ramp that has braked to twice the ramp's rate or less moves the ramp up to it; a
    faster arm (a runaway) or one behind the ramp leaves the ramp where it was."""
    ctrl = wndos()
    ctrl.mode, ctrl.direction, ctrl.t_switch = RECOVERY, direction, T_NOW - 5.0
    rate = math.radians(ctrl.gains.modes.recovery_rate_deg_s)
    ref = (0.3 * direction, 0.0, 0.0)
    ctrl.t_anchor, ctrl.anchor = T_NOW - 1.0, 0.05 * direction - ref[0]
    ramp = 0.05 * direction + direction * rate * 1.0
    theta, theta_dot = ramp + direction * lead_factor * E_TH, direction * speed_factor * rate
    put_evidence(ctrl, T_NOW, theta, theta_dot, ref, 0.0)
    cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
    assert cmd.mode == RECOVERY
    assert cmd.theta_target == pytest.approx(theta if moves else ramp, abs=1e-15)
    # and the ramp goes on from there at its rate
    nxt = ctrl.step(T_NOW + ctrl.T, cmd.theta_target - direction * 1e-3, 0.0, ref)
    assert nxt.theta_target == pytest.approx(cmd.theta_target + direction * rate * ctrl.T, abs=1e-12)


def _lagged(xs, a):
    """The observer's lag k_w / (s + k_w) in forward Euler (a = k_w T), written out: y += a (x - y)."""
    y, out = 0.0, []
    for x in xs:
        y += a * (x - y)
        out.append(y)
    return np.array(out)


def _lagged_regressors(ctrl, theta, theta_dot):
    a = ctrl.T * ctrl.ndo.k_w
    return np.stack([_lagged(theta, a), _lagged(theta_dot, a), _lagged(np.ones(len(theta)), a)], axis=1)


def test_the_mismatch_model_is_ridge_least_squares_on_the_lagged_regressors():
    """The recursive least squares of the mismatch model against the batch solution: with (almost) no forgetting
    and weights inside the box its weights are argmin |y - X w|^2 + |w|^2 / P0, X the regressors (theta,
    theta_dot, 1) through the observer's lag, solved here by numpy [N.m/rad, N.m.s/rad, N.m].  The prior
    shrinks the weights towards the nominal model (zero): with data of ten times the task's excitation the slopes
    come out within 5 % of the true weights, the constant within 15 %."""
    from softseg.realtime.controllers import MISMATCH_P0

    wide = Bounds(delta_k=10.0, delta_d=10.0, delta_alpha=0.5 * P.alpha, tau_m_nm=10.0)   # no projection acts
    ctrl = SMCWNDOS(P, dataclasses.replace(Gains(), bounds=wide))
    ctrl.forget = 1.0                                         # no forgetting: the batch solution is the ridge one
    rng = np.random.default_rng(7)
    n = 2400
    t = np.arange(n) * ctrl.T
    theta = 2.0 * np.sin(0.7 * t) + 0.5 * np.sin(2.3 * t)
    theta_dot = np.gradient(theta, ctrl.T)
    X = _lagged_regressors(ctrl, theta, theta_dot)
    w_true = np.array([-0.3, -0.4, 0.02])                     # inside the draft's box (the default gains')
    y = X @ w_true + rng.normal(0.0, 0.002, n)
    for k in range(n):
        baseline = ctrl._regress(float(theta[k]), float(theta_dot[k]))
        assert baseline == pytest.approx(float(X[k] @ [ctrl.w_theta, ctrl.w_rate, ctrl.w_one]), rel=1e-12, abs=1e-12)
        ctrl._learn(float(y[k]) - baseline)
    w = np.array([ctrl.w_theta, ctrl.w_rate, ctrl.w_one])
    ridge = np.linalg.solve(X.T @ X + np.eye(3) / MISMATCH_P0, X.T @ y)
    np.testing.assert_allclose(w, ridge, rtol=1e-6)
    np.testing.assert_allclose(w[:2], w_true[:2], rtol=0.05)
    np.testing.assert_allclose(w[2], w_true[2], rtol=0.15)   # the prior's pull is largest on the constant


def _mismatch_range_by_hand(P, b):
    """The weights' ranges over an independent box, from the corners' parameter errors (the module's rule, written
    out: w_theta = k0 - k + rho (k + g1), w_rate = d0 - d + rho d, w_one = rho g0 +- tau_m, rho = 1 - alpha0/alpha,
    g = g0 + g1 theta the line through the gravity torque at 5 and 20 deg)."""
    th0, th1 = math.radians(5.0), math.radians(20.0)
    g1 = (S.gravity(th1, P) - S.gravity(th0, P)) / (th1 - th0)
    g0 = S.gravity(th0, P) - g1 * th0
    rows = []
    for k in (P.k, P.k - b.delta_k, P.k + b.delta_k):
        for d in (P.d, P.d - b.delta_d, P.d + b.delta_d):
            for a in (P.alpha, P.alpha - b.delta_alpha, P.alpha + b.delta_alpha):
                rho = 1.0 - P.alpha / a
                rows.append((P.k - k + rho * (k + g1), P.d - d + rho * d, rho * g0))
    w = np.array(rows)
    return [(w[:, i].min(), w[:, i].max()) for i in range(3)], b.tau_m_nm


def test_the_mismatch_model_never_leaves_the_box():
    """Data no plant of the box can make (a mismatch 100 times the box's) drive the weights to the box's edge
    and no further, at every step: the baseline stays a mismatch some plant of the box has."""
    ctrl = wndos()
    (lt, ht), (lr, hr), (lo, ho) = (ctrl.w_theta_lo, ctrl.w_theta_hi), (ctrl.w_rate_lo, ctrl.w_rate_hi), \
        (ctrl.w_one_lo, ctrl.w_one_hi)
    ranges, tau = _mismatch_range_by_hand(P, Gains().bounds)
    assert (lt, ht) == pytest.approx(ranges[0], rel=1e-12)
    assert (lr, hr) == pytest.approx(ranges[1], rel=1e-12)
    assert (lo, ho) == pytest.approx((ranges[2][0] - tau, ranges[2][1] + tau), rel=1e-12)
    n = 3000
    t = np.arange(n) * ctrl.T
    theta = 0.2 * np.sin(0.9 * t)
    theta_dot = np.gradient(theta, ctrl.T)
    X = _lagged_regressors(ctrl, theta, theta_dot)
    y = X @ np.array([-100.0 * (ht - lt), 100.0 * (hr - lr), 100.0 * (ho - lo)])
    for k in range(n):
        ctrl._learn(float(y[k]) - ctrl._regress(float(theta[k]), float(theta_dot[k])))
        assert lt <= ctrl.w_theta <= ht and lr <= ctrl.w_rate <= hr and lo <= ctrl.w_one <= ho
    free = np.linalg.lstsq(X, y, rcond=None)[0]              # what the data alone say: far outside the box
    assert not (lt <= free[0] <= ht and lr <= free[1] <= hr and lo <= free[2] <= ho)


def test_a_long_hold_cannot_wind_the_mismatch_model_up():
    """At a hold only one direction of (theta, theta_dot, 1) is excited; forgetting the others each period would
    grow their covariance as (1 - T/tau)^-n (e^30 over a minute at tau = 2 s).  It forgets only while the
    covariance is below its start, so it stays bounded, and the weights stay in the box."""
    ctrl = wndos()
    rng = np.random.default_rng(3)
    for _ in range(round(60.0 / ctrl.T)):
        ctrl._learn(float(rng.normal(0.0, 0.1)) - ctrl._regress(0.2, 0.0))
    trace = ctrl.c00 + ctrl.c11 + ctrl.c22
    assert trace <= ctrl.c_max / ctrl.forget
    assert ctrl.w_theta_lo <= ctrl.w_theta <= ctrl.w_theta_hi and ctrl.w_one_lo <= ctrl.w_one <= ctrl.w_one_hi


@pytest.mark.parametrize("e_factor, evidence_factor, learns", [
    (0.5, 0.4, True), (0.5, 3.0, True), (0.5, -3.0, True),   # on the path (no switch can fire): mismatch, learnt
    (DOWN, 3.0, True),
    (UP, 0.4, False), (UP, -3.0, False), (2.0, 0.0, False),  # off the path: a contact is plausible, not learnt
])
def test_normal_learns_the_mismatch_only_on_the_path(e_factor, evidence_factor, learns):
    """The mismatch model learns where no switch can fire (|e| <= e_th), whatever the evidence; off the path a
    contact is plausible and it learns nothing (what it learnt can never be a contact it is about to miss)."""
    ctrl = wndos()
    ref = (0.1, 0.0, 0.0)
    theta = ref[0] - e_factor * E_TH
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, evidence_factor * min(TH1, Gains().modes.delta_push_nm / 4))
    before = (ctrl.w_theta, ctrl.w_rate, ctrl.w_one)
    cmd = ctrl.step(T_NOW, theta, 0.0, ref)
    assert cmd.mode == NORMAL
    assert ((ctrl.w_theta, ctrl.w_rate, ctrl.w_one) != before) == learns


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("overshoot, since, expect", [
    (1e-9, 5.0, NORMAL),              # the ramp has just met the path
    (-1e-9, 5.0, RECOVERY),           # not yet
    (1e-9, 0.0, NORMAL),              # meeting the path does not wait for the dwell
])
def test_recovery_to_normal_when_the_ramp_meets_the_path(direction, overshoot, since, expect):
    ctrl = wndos(dwell_s=0.4)
    ctrl.mode, ctrl.direction, ctrl.t_switch = RECOVERY, direction, T_NOW - since
    rate = math.radians(ctrl.gains.modes.recovery_rate_deg_s)
    ref = (0.2 * direction, 0.01, -0.02)
    theta, theta_dot = ref[0] - direction * 0.5 * E_TH, 0.002
    ctrl.t_anchor = T_NOW - 1.0
    ctrl.anchor = direction * overshoot - direction * rate * 1.0
    old_target = target_of(ctrl, T_NOW, theta, ref)
    dh = put_evidence(ctrl, T_NOW, theta, theta_dot, ref, 0.0)
    cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
    assert cmd.mode == ctrl.mode == expect
    if expect == NORMAL:
        assert cmd.theta_target == ref[0] and ctrl.t_switch == T_NOW
        check_bumpless(ctrl, cmd, T_NOW, theta, theta_dot, ref, dh, old_target)


def test_compliant_compensates_only_the_baseline():
    """In Compliant, u = -(f + lambda e' - xdd_t + k_sf sigma + eta sat(sigma/mu) + baseline) / b: the contact
    part of Delta_hat is not fought; in Normal and Recovery the full Delta_hat is."""
    for mode, comp in ((COMPLIANT, "baseline"), (RECOVERY, "delta_hat"), (NORMAL, "delta_hat")):
        ctrl = wndos()
        theta, theta_dot, ref = 0.1, 0.0, ((0.1 + 2 * E_TH, 0.01, 0.7) if mode == NORMAL else (0.4, 0.0, 0.0))
        anchor = theta if mode == COMPLIANT else theta - ref[0]      # Recovery's anchor: the offset from the path
        ctrl.mode, ctrl.direction, ctrl.anchor, ctrl.t_anchor = mode, 1.0, anchor, T_NOW
        evidence = 0.5 * (TH1 + TH2) if mode != NORMAL else 0.5 * TH1   # no switch anywhere
        dh = put_evidence(ctrl, T_NOW, theta, theta_dot, ref, evidence)
        target = target_of(ctrl, T_NOW, theta, ref)
        r_act = ctrl.r_act              # the regulators' lag as the step sees it (the step moves it on after the law)
        cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
        assert cmd.mode == mode
        g = ctrl.ndo
        sigma = sigma_for(ctrl, target, theta, theta_dot)
        # the modelled mismatch, a torque [N.m], without the regulators' lag
        c = (ctrl.baseline - r_act) / mass(theta) if comp == "baseline" else dh
        u = -(S.drift(theta, theta_dot, P) + g.lambda_s * (theta_dot - target[1]) - target[2] + g.k_sf * sigma
              + g.eta * max(-1.0, min(1.0, sigma / g.mu)) + c) / S.input_gain(theta, P)
        assert cmd.u == pytest.approx(u, rel=1e-12, abs=1e-12)


# --------------------------------------------------------------------------- thresholds in the path's speed
TH1_SLOPE, PUSH_SLOPE = 0.01, 0.02      # N.m per deg/s


@pytest.mark.parametrize("speed_deg_s", [0.0, 2.0, 10.0])
@pytest.mark.parametrize("factor, expect", [(DOWN, NORMAL), (UP, COMPLIANT)])
def test_th1_grows_with_the_paths_speed(speed_deg_s, factor, expect):
    """Off the path by 3 e_th on a path moving at s: Compliant exactly when D > delta_th1 + slope x s (docs)."""
    ctrl = wndos(delta_th1_nm_s_deg=TH1_SLOPE, delta_push_nm=10.0, delta_push_nm_s_deg=PUSH_SLOPE)
    ref = (0.1, math.radians(speed_deg_s), 0.0)
    theta = ref[0] - 3 * E_TH
    th1 = TH1 + TH1_SLOPE * speed_deg_s
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, factor * th1)
    cmd = ctrl.step(T_NOW, theta, 0.0, ref)
    assert cmd.mode == expect
    assert math.degrees(cmd.path_speed) == pytest.approx(speed_deg_s, abs=1e-12)


@pytest.mark.parametrize("speed_deg_s", [0.0, 5.0])
@pytest.mark.parametrize("factor, expect", [(DOWN, NORMAL), (UP, COMPLIANT)])
def test_push_switches_on_the_path_above_its_speed_line(speed_deg_s, factor, expect):
    """On the path (|e| < e_th, where the draft's rule cannot fire): Compliant exactly when D > Delta_push(s)."""
    push = 0.08
    ctrl = wndos(delta_push_nm=push, delta_th1_nm_s_deg=TH1_SLOPE, delta_push_nm_s_deg=PUSH_SLOPE)
    ref = (0.1, math.radians(speed_deg_s), 0.0)
    theta = ref[0] - 0.5 * E_TH
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, factor * (push + PUSH_SLOPE * speed_deg_s))
    assert ctrl.step(T_NOW, theta, 0.0, ref).mode == expect


def test_the_paths_speed_is_held_at_its_peak_and_decays():
    """s_k = max(|rate_k|, s_(k-1) exp(-T / SPEED_MEMORY_S)), written out here over a ramp, a stop and a slower
    ramp: the Command's path_speed is that recursion."""
    ctrl = wndos()
    T = ctrl.T
    rates = [0.0] * 5 + [math.radians(10.0)] * 30 + [0.0] * 200 + [math.radians(-0.5)] * 100
    held, decay = 0.0, math.exp(-T / SPEED_MEMORY_S)
    for k, r in enumerate(rates):
        held = max(abs(r), held * decay)
        cmd = ctrl.step(k * T, 0.0, 0.0, (0.0, r, 0.0))
        assert cmd.path_speed == pytest.approx(held, rel=1e-12, abs=1e-15), k
    # 200 periods (1.67 s) after the 10 deg/s stretch the memory is 10 exp(-1.67) deg/s, then the 0.5 deg/s floor
    assert math.degrees(ctrl.path_speed) == pytest.approx(max(0.5, 10.0 * math.exp(-300 * T / SPEED_MEMORY_S)))


def test_a_push_slope_below_th1s_is_refused():
    from softseg.errors import SoftsegError
    from softseg.realtime.gains import check_gains

    with pytest.raises(SoftsegError, match="delta_push_nm_s_deg"):
        check_gains(with_gains(modes={"delta_th1_nm_s_deg": 0.02, "delta_push_nm_s_deg": 0.01}))


# --------------------------------------------------------------------------- the regulators' model and the doubt
def test_the_regulators_model_is_a_first_order_lag_of_the_applied_command():
    """After a step of the applied command the model's pressure is u0 + du (1 - exp(-n T / tau_reg)), the closed
    form; the lag term alpha0 (p_hat - u) it puts into the baseline then settles to zero."""
    ctrl = wndos()
    a = 1.0 - math.exp(-ctrl.T / P.tau_reg_s)
    ctrl.p_hat, ctrl.p_slow = 2.0, 2.0
    for n in range(1, 40):
        ctrl._actuate(5.0, 5.0)
        assert ctrl.p_hat == pytest.approx(5.0 - 3.0 * (1.0 - a) ** n, rel=1e-12)
        assert ctrl.p_hat == pytest.approx(5.0 - 3.0 * math.exp(-n * ctrl.T / P.tau_reg_s), rel=1e-9)
    for _ in range(3000):
        ctrl._actuate(5.0, 5.0)
    assert abs(ctrl.r_act) < 1e-9 and abs(ctrl.r_slow) < 1e-9
    # the slow regulators' model (REGULATOR_DOUBT x tau_reg) lags behind the model's: that gap is the doubt
    ctrl.p_hat = ctrl.p_slow = 0.0
    ctrl._actuate(10.0, 10.0)
    assert ctrl.p_slow == pytest.approx(10.0 * (1.0 - math.exp(-ctrl.T / (REGULATOR_DOUBT * P.tau_reg_s))))
    assert ctrl.p_slow < ctrl.p_hat


@pytest.mark.parametrize("mode", [NORMAL, COMPLIANT])
def test_the_evidence_is_an_interval_read_at_its_right_end(mode):
    """With nothing covered (G = G0) the doubt is the box's largest error of the prediction at the regressors,
    sum |x_i| max(hi - w, w - lo), written out here; Normal compares D - doubt, Compliant D + doubt."""
    ctrl = wndos()
    ctrl.mode, ctrl.direction, ctrl.t_switch = mode, 1.0, T_NOW - 0.1     # within the dwell: no switch
    theta, theta_dot = 0.12, 0.02
    ref = (theta + 3 * E_TH, 0.0, 0.0)
    ctrl.anchor = theta
    raw = 0.5 * TH1
    put_evidence(ctrl, T_NOW, theta, theta_dot, ref, raw)
    ctrl.g00 = ctrl.g11 = ctrl.g22 = COVERAGE_P0                           # what the data left: everything
    x = (theta, theta_dot, 1.0)
    w = (ctrl.w_theta, ctrl.w_rate, ctrl.w_one)
    box = ((ctrl.w_theta_lo, ctrl.w_theta_hi), (ctrl.w_rate_lo, ctrl.w_rate_hi), (ctrl.w_one_lo, ctrl.w_one_hi))
    worst = sum(abs(xi) * max(hi - wi, wi - lo) for xi, wi, (lo, hi) in zip(x, w, box))
    assert worst > 0
    cmd = ctrl.step(T_NOW, theta, theta_dot, ref)
    assert cmd.mode == mode
    assert cmd.evidence_nm == pytest.approx(raw - worst if mode == NORMAL else raw + worst, rel=1e-9)


def test_what_the_data_have_covered_is_not_doubted():
    """After the model has learnt along one direction the doubt's share there falls as 1/sqrt(samples)."""
    ctrl = wndos()
    theta = 0.1
    settle(ctrl, theta, 0.0)
    ctrl.g00 = ctrl.g11 = ctrl.g22 = COVERAGE_P0
    ctrl.g01 = ctrl.g02 = ctrl.g12 = 0.0
    x = np.array([theta, 0.0, 1.0])
    shares = []
    for n in (0, 99):
        for _ in range(n):
            ctrl._learn(0.0)
        G = np.array([[ctrl.g00, ctrl.g01, ctrl.g02], [ctrl.g01, ctrl.g11, ctrl.g12], [ctrl.g02, ctrl.g12, ctrl.g22]])
        shares.append(math.sqrt(x @ G @ x / (COVERAGE_P0 * x @ x)))
    # one sample's prior and 99 samples along x: G = (I + 99 x x')^-1 along x is 1 / (1 + 99 |x|^2) of the prior
    assert shares[0] == pytest.approx(1.0)
    assert shares[1] == pytest.approx(1.0 / math.sqrt(1.0 + 99 * (x @ x)), rel=1e-9)


# --------------------------------------------------------------------------- leaving Compliant, Recovery on a path
@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("back, expect", [(0.999, COMPLIANT), (1.001, RECOVERY)])
def test_compliant_lets_go_when_the_path_retreats_past_the_arm(direction, back, expect):
    """A plate that stays while the path comes back: Recovery once the path is on the arm's free side by more
    than e_th, whatever the evidence and the dwell."""
    ctrl = wndos(dwell_s=0.4)
    ctrl.mode, ctrl.direction, ctrl.t_switch, ctrl.anchor = COMPLIANT, direction, T_NOW - 0.01, 0.15
    theta = 0.15
    ref = (theta - direction * back * E_TH, -direction * 0.01, 0.0)
    put_evidence(ctrl, T_NOW, theta, 0.0, ref, 3 * TH1)
    assert ctrl.step(T_NOW, theta, 0.0, ref).mode == expect


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_recovery_ramps_relative_to_a_moving_path_and_meets_it(direction):
    """On a path moving at 0.5 deg/s the Recovery target is the path plus the arm's offset at the switch, closing
    at the recovery rate (by hand); Normal on the step the offset has closed."""
    ctrl = wndos()
    ctrl.mode, ctrl.direction, ctrl.t_switch = RECOVERY, direction, T_NOW
    rate = math.radians(ctrl.gains.modes.recovery_rate_deg_s)
    path_rate = direction * math.radians(0.5)
    offset0 = -direction * math.radians(0.3)          # the arm 0.3 deg on the plate's side of the path
    ctrl.anchor, ctrl.t_anchor = offset0, T_NOW
    meets = T_NOW + abs(offset0) / rate
    k = 0
    while True:
        t = T_NOW + k * ctrl.T
        ref = (0.2 + path_rate * (t - T_NOW), path_rate, 0.0)
        target = ref[0] + offset0 + direction * rate * (t - T_NOW)
        theta = target - direction * 0.1 * E_TH          # a little behind the target: no lead to move it
        put_evidence(ctrl, t, theta, path_rate, ref, 0.0)
        cmd = ctrl.step(t, theta, path_rate, ref)
        if t < meets - 1e-9:
            assert cmd.mode == RECOVERY and cmd.theta_target == pytest.approx(target, abs=1e-12), k
        else:
            assert cmd.mode == NORMAL and t - meets < ctrl.T + 1e-9
            break
        k += 1


# =========================================================================== 5. allocation


@pytest.mark.parametrize("name", ["smc", "smcndo", "smcwndos"])
def test_the_allocation_is_what_the_controllers_command(name):
    params = P.replace(psi=1.0, p_max_psi=20.0)          # a row other than the default's, another limit
    row = S.actuation_row(params)
    ctrl = make_controller(name, params)
    assert ctrl.allocator.row == pytest.approx(row) and ctrl.allocator.p_max_psi == 20.0
    assert ctrl.allocator.p_pre_psi == ctrl.gains.sensing.p_pre_psi
    seen = set()
    for k, (theta, theta_dot, ref) in enumerate([
        (0.0, 0.0, (0.001, 0.0, 0.0)), (0.1, 0.0, (0.1, 0.0, 0.0)), (0.2, 0.05, (0.2, 0.01, 0.0)),
        (-0.1, 0.0, (-0.1, 0.0, 0.0)), (0.0, 0.0, (0.6, 0.0, 0.0)), (0.3, 0.0, (-0.6, 0.0, 0.0)),
        (0.0, 2.0, (0.0, 0.0, 0.0)), (0.0, -2.0, (0.0, 0.0, 0.0)),
    ]):
        cmd = ctrl.step(k / 120.0, theta, theta_dot, ref)
        assert isinstance(cmd, Command)
        assert dot(row, cmd.p_psi) == pytest.approx(cmd.u_applied, abs=1e-9)
        assert all(0.0 <= p <= 20.0 for p in cmd.p_psi)
        assert cmd.p_psi == ctrl.allocator.allocate(cmd.u).p_psi
        if cmd.saturated:
            assert cmd.u_applied == (ctrl.allocator.u_max if cmd.u > 0 else ctrl.allocator.u_min)
            assert abs(cmd.u) > abs(cmd.u_applied)
        else:
            assert cmd.u_applied == pytest.approx(cmd.u, abs=1e-9)
        seen.add(cmd.saturated)
    assert seen == {True, False}


# =========================================================================== 6. import isolation

def test_controllers_import_and_step_without_the_design_stack():
    code = """
from softseg.realtime.controllers import make_controller
from softseg.plant_fmu import Parameters
for name in ("smc", "smcndo", "smcwndos"):
    cmd = make_controller(name, Parameters()).step(0.0, 0.0, 0.0, (0.01, 0.0, 0.0))
    assert len(cmd.p_psi) == 3 and cmd.mode == "normal", cmd
    print(name, cmd.u)
"""
    r = run_blocked(code)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.split()
    assert lines[0::2] == ["smc", "smcndo", "smcwndos"]
    assert all(float(u) > 0 for u in lines[1::2])   # a path above the arm asks for a positive bend
