"""The unmodelled fabric effects of the plant FMU (docs/model.md, "Unmodelled fabric effects").

Defaults off against the pre-effects FMU (a golden file made from main), each effect against its hand
derivation (Dahl's closed-form steady loop, the stiffening law's equilibrium by brentq, the dead band's
zero band and the regulator's static loop, the rate limit), the energy of a passive release, and the
Model Exchange derivatives against the generated Python model with every effect on.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from scipy.optimize import brentq

from softseg import SoftsegError
from softseg.design.simulation.cosim import plant_parameters
from softseg.design.simulation.scenario import FREE, PlantOverride, load_scenario
from softseg.plant_fmu import Parameters, rhs, rk4_step, segment_math, segment_numpy, static_theta, variables

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "plant_fmu" / "golden"
LAB_FABRIC = ROOT / "examples" / "lab_fabric.toml"
P = Parameters()
STATE_NAMES = [v.name for v in variables.STATES]
EFFECT_DEFAULTS = {name: variables.DEFAULT_PARAMETERS[name] for name in variables.EFFECT_PARAMETERS}


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def fmu(request, fmu2, fmu3):
    return fmu2 if request.param == 2 else fmu3


def _simulate(fmu, params: Parameters, stop_time, step, output, start=None, signals=None):
    """fmpy co-simulation with every parameter of ``params`` set, optional start values and input signals."""
    values = {**params.as_dict(), **(start or {})}
    res = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", start_values=values, stop_time=stop_time,
                            output_interval=step, output=list(output), input=signals)
    return {name: np.asarray(res[name], dtype=float) for name in ("time", *output)}


def _signal(t, **columns):
    """fmpy's input array: the given columns, the other inputs at their start values."""
    for v in variables.INPUTS:
        columns.setdefault(v.name, np.full(len(t), v.start))
    dtype = [("time", np.float64)] + [(name, np.float64) for name in columns]
    out = np.zeros(len(t), dtype=dtype)
    out["time"] = t
    for name, values in columns.items():
        out[name] = values
    return out


# ------------------------------------------------------------------ defaults: the pre-effects plant, exactly

def _golden():
    import sys

    sys.path.insert(0, str(GOLDEN))
    try:
        from make_default_trajectories import CASES, OUTPUTS, STEP_S, STOP_S
    finally:
        sys.path.remove(str(GOLDEN))
    rows = [line for line in (GOLDEN / "default_trajectories.csv").read_text().splitlines() if not line.startswith("#")]
    data = list(csv.DictReader(rows))
    want = {name: np.array([[float(r[c]) for c in ("time", *OUTPUTS)] for r in data if r["case"] == name])
            for name in CASES}
    return CASES, OUTPUTS, STOP_S, STEP_S, want


@pytest.mark.parametrize("explicit", [False, True], ids=["untouched", "effects-set-to-defaults"])
def test_defaults_reproduce_the_pre_effects_fmu_bit_for_bit(fmu, explicit):
    cases, outputs, stop, step, want = _golden()
    assert "ec04ec4" in (GOLDEN / "default_trajectories.csv").read_text().splitlines()[1]  # made from main
    for name, start in cases.items():
        values = {**(EFFECT_DEFAULTS if explicit else {}), **start}
        res = fmpy.simulate_fmu(str(fmu), fmi_type="CoSimulation", start_values=values, stop_time=stop,
                                output_interval=step, output=list(outputs))
        got = np.array([[float(r[c]) for c in ("time", *outputs)] for r in res])
        assert got.shape == want[name].shape, name
        np.testing.assert_allclose(got, want[name], rtol=0, atol=1e-12, err_msg=name)
        assert np.array_equal(got, want[name]), f"{name}: equal to 1e-12 but not bit for bit"


def test_effect_states_stay_exactly_zero_with_the_effects_off(fmu2):
    res = _simulate(fmu2, P, 3.0, 0.01, ["theta", *variables.EFFECT_STATES],
                    start={"theta": 0.3, "p_cmd_3_psi": 12.0, "obstacle_present": 1.0})
    assert np.ptp(res["theta"]) > 0.1  # the segment moved
    for name in variables.EFFECT_STATES:
        assert not np.any(res[name]), name


def test_every_default_switches_its_effect_off():
    # amplitudes, gains and limits 0 (off); the two widths > 0 only shape a loop of amplitude 0
    for name, value in EFFECT_DEFAULTS.items():
        if name in ("fabric_hyst_theta", "reg_hyst_memory_psi"):
            assert value > 0, name
        else:
            assert value == 0.0, name
    assert [f for f in Parameters.__dataclass_fields__ if f in EFFECT_DEFAULTS] == list(EFFECT_DEFAULTS)


def test_the_python_model_with_effects_off_matches_the_five_state_model():
    x5 = (0.2, -0.4, 3.0, 1.0, 7.0)
    u = (2.0, 1.0, 9.0, 0.0)
    full = rk4_step((*x5, 0.0, 0.0, 0.0, 0.0), u, 0.05, P)
    assert rk4_step(x5, u, 0.05, P) == full[:5]
    assert full[5:] == (0.0, 0.0, 0.0, 0.0)
    assert rhs(P, u[:3])(0.0, x5) == rhs(P, u[:3])(0.0, (*x5, 0.0, 0.0, 0.0, 0.0))[:5]


def test_a_five_state_call_is_refused_when_a_hysteresis_is_on():
    Ph = P.replace(fabric_hyst_torque=0.01)
    with pytest.raises(SoftsegError, match="'fabric_hyst_torque' = 0.01 gives the plant effect states"):
        rk4_step((0.0, 0.0, 1.0, 1.0, 1.0), (1.0, 1.0, 1.0, 0.0), 0.01, Ph)
    with pytest.raises(SoftsegError, match="rhs: a state has 5 or 9 entries"):
        rhs(P)(0.0, (0.0, 0.0, 1.0))


# ------------------------------------------------------------------ fabric hysteresis: Dahl's steady loop

def _last_cycle(res, period, stop):
    keep = res["time"] >= stop - period - 1e-9
    return {k: v[keep] for k, v in res.items()}


def _loop_area(theta, torque):
    """The work of the torque around the closed path, the integral of torque d(theta) (trapezoidal)."""
    return float(np.sum(0.5 * (torque[1:] + torque[:-1]) * np.diff(theta)))


@pytest.mark.parametrize("T_h, theta_h", [(0.01, 0.05), (0.02, 0.02)])
def test_hysteresis_loop_matches_dahls_closed_form(fmu2, T_h, theta_h):
    """A slow sinusoid of chamber 3: the steady loop of tau_hyst against theta.

    For Dahl's law along theta = theta_c + A sin(w t) the steady loop has (any w):
    peak tau = T_h tanh(A/theta_h), width at the centre 2 T_h (1 - sech(A/theta_h)),
    area 4 T_h (A - theta_h tanh(A/theta_h)).
    """
    period, stop = 20.0, 60.0
    Ph = P.replace(fabric_hyst_torque=T_h, fabric_hyst_theta=theta_h)
    t = np.arange(0.0, stop + 1e-9, 0.01)
    cmd = 5.0 + 4.0 * np.sin(2 * math.pi * t / period)
    res = _simulate(fmu2, Ph, stop, 0.01, ["theta", "tau_hyst"], signals=_signal(t, p_cmd_3_psi=cmd))
    cyc = _last_cycle(res, period, stop)
    th, tau = cyc["theta"], cyc["tau_hyst"]
    A = 0.5 * (th.max() - th.min())
    centre = 0.5 * (th.max() + th.min())
    assert A > 2 * theta_h  # a loop that saturates noticeably
    assert tau.max() == pytest.approx(T_h * math.tanh(A / theta_h), rel=1e-4)
    assert tau.min() == pytest.approx(-T_h * math.tanh(A / theta_h), rel=1e-4)
    area = _loop_area(th, tau)
    assert area == pytest.approx(4 * T_h * (A - theta_h * math.tanh(A / theta_h)), rel=1e-3)
    # width at the centre: the two branches where theta crosses theta_c
    rising = np.gradient(th) > 0
    up = np.interp(centre, th[rising][np.argsort(th[rising])], tau[rising][np.argsort(th[rising])])
    down = np.interp(centre, th[~rising][np.argsort(th[~rising])], tau[~rising][np.argsort(th[~rising])])
    assert up - down == pytest.approx(2 * T_h * (1 - 1 / math.cosh(A / theta_h)), rel=2e-3)


def test_hysteresis_dissipates_on_the_loop(fmu2):
    """The loop runs so that the work tau_hyst d(theta) per cycle is positive: energy leaves the segment."""
    Ph = P.replace(fabric_hyst_torque=0.01, g=0.0)
    t = np.arange(0.0, 40.0 + 1e-9, 0.01)
    res = _simulate(fmu2, Ph, 40.0, 0.01, ["theta", "tau_hyst"],
                    signals=_signal(t, p_cmd_3_psi=4.0 + 3.0 * np.sin(2 * math.pi * t / 10.0)))
    for k in range(2, 4):  # every steady cycle
        keep = (res["time"] >= 10.0 * k - 1e-9) & (res["time"] <= 10.0 * (k + 1) + 1e-9)
        assert _loop_area(res["theta"][keep], res["tau_hyst"][keep]) > 1e-4


def _energy(res, Pe):
    """Kinetic + spring + the Dahl element's storage theta_h tau^2 / (2 T_h) [J] (no gravity, u = 0)."""
    th, thd, tau = res["theta"], res["theta_dot"], res["tau_hyst"]
    M = np.array([segment_math.mass(x, Pe) for x in th])
    stored = Pe.fabric_hyst_theta * tau**2 / (2 * Pe.fabric_hyst_torque) if Pe.fabric_hyst_torque > 0 else 0.0
    return 0.5 * M * thd**2 + 0.5 * Pe.k * th**2 + 0.25 * Pe.k_bend * th**4 + stored


@pytest.mark.parametrize("T_h", [0.0, 0.01, 0.05])
def test_a_passive_release_never_gains_energy(fmu2, T_h):
    """No gravity, no damping, equal pressures: only the hysteresis can take energy away, and never adds any.

    With T_h = 0 the energy is conserved (to the integrator's accuracy): the check can see a gain.
    """
    Pe = P.replace(g=0.0, d=0.0, k_bend=0.3, fabric_hyst_torque=T_h, h_max_s=1e-4)
    res = _simulate(fmu2, Pe, 2.0, 1e-3, ["theta", "theta_dot", "tau_hyst"], start={"theta": 0.3})
    E = _energy(res, Pe)
    steps = np.diff(E)
    # never increases beyond RK4's error (largest where theta crosses 0 and the smooth sign of eq 2 bends M);
    # the Dahl term with the wrong sign would add T_h * |d theta|, about 1e-5 J per sample here
    assert steps.max() < 1e-7 * E[0]
    if T_h == 0.0:
        assert abs(E[-1] - E[0]) < 1e-6 * E[0]
    else:
        assert E[-1] < 0.5 * E[0]  # and really dissipates


# ------------------------------------------------------------------ stiffening: the static curve

@pytest.mark.parametrize("p3", [3.0, 8.0, 16.0])
def test_stiffening_equilibrium_matches_the_law(fmu2, p3):
    """(k + k_bend theta^2 + k_press pbar) theta = alpha R(psi) p, solved by brentq, against the FMU at rest."""
    Ps = P.replace(g=0.0, d=0.05, k_bend=2.0, k_press_per_psi=0.04)
    p = (1.0, 1.0, p3)
    u = sum(r * x for r, x in zip(segment_math.actuation_row(Ps), p))
    pbar = sum(p) / 3

    def residual(th):
        return (Ps.k + Ps.k_bend * th**2 + Ps.k_press_per_psi * pbar) * th - Ps.alpha * u

    want = brentq(residual, -1.5, 1.5, xtol=1e-15)
    res = _simulate(fmu2, Ps, 6.0, 0.5, ["theta", "theta_dot"], start={"p_cmd_3_psi": p3})
    assert res["theta"][-1] == pytest.approx(want, rel=1e-9)
    assert static_theta(p, Ps) == pytest.approx(want, rel=1e-9)
    linear = Ps.alpha * u / Ps.k
    assert res["theta"][-1] < linear * (1 - 0.05)  # the stiffening is really there: 5 % or more below k alone


# ------------------------------------------------------------------ the regulator

def _regulator_run(fmu, Pr, p_start, commands, stop, step=0.01):
    t = np.arange(0.0, stop + 1e-9, step)
    cmd = np.interp(t, commands[0], commands[1])
    # held constant between the breakpoints: fmpy interpolates linearly, so breakpoints come in pairs
    return _simulate(fmu, Pr, stop, step, ["p_3_psi", "der(p_3_psi)", "p_hyst_3_psi"],
                     start={"p_3_psi": p_start, "p_cmd_3_psi": p_start}, signals=_signal(t, p_cmd_3_psi=cmd))


def test_dead_band_holds_the_output_for_command_changes_within_it(fmu2):
    band = 0.2
    Pr = P.replace(reg_deadband_psi=band)
    # from rest at 5 psi, commands wander within +-0.9 band: the output does not change at all
    times = [0.0, 0.5, 0.6, 1.5, 1.6, 3.0]
    cmds = [5.0, 5.0, 5.0 + 0.9 * band, 5.0 + 0.9 * band, 5.0 - 0.9 * band, 5.0 - 0.9 * band]
    res = _regulator_run(fmu2, Pr, 5.0, (times, cmds), 3.0)
    assert np.all(res["p_3_psi"] == 5.0)
    assert np.all(res["der(p_3_psi)"] == 0.0)


def test_dead_band_step_stops_short_by_the_band(fmu2):
    """A 1 psi step from rest: the error e = c - p decays as (e - 1.5 band) = (1 - 1.5 band) exp(-t/tau) down
    to 2 band (at t1 = tau ln((1 - 1.5 band) / (0.5 band))), then in the quadratic corner as
    e - band = band / (1 + (t - t1) / (2 tau)): never reaching the band, no creep past it."""
    band, tau = 0.2, P.tau_reg_s
    Pr = P.replace(reg_deadband_psi=band)
    res = _simulate(fmu2, Pr, 10.0, 0.01, ["p_3_psi"], start={"p_3_psi": 5.0, "p_cmd_3_psi": 6.0})
    t, p = res["time"], res["p_3_psi"]
    t1 = tau * math.log((1.0 - 1.5 * band) / (0.5 * band))
    linear = t < t1
    want = np.where(linear, 6.0 - 1.5 * band - (1.0 - 1.5 * band) * np.exp(-t / tau),
                    6.0 - band - band / (1.0 + (t - t1) / (2 * tau)))
    np.testing.assert_allclose(p, want, rtol=0, atol=1e-7)
    assert p.max() < 6.0 - band  # never closer than the band
    assert np.all(np.diff(p) >= 0.0)  # and only rose


@pytest.mark.parametrize("error", [-0.9, -0.35, -0.25, -0.1, 0.0, 0.15, 0.3, 0.39, 0.41, 2.0])
def test_dead_band_rate_is_the_c1_law(error):
    """der(p) = DB(e)/tau with DB from docs/model.md: 0 in the band, quadratic corners, linear beyond."""
    band = 0.2
    Pr = P.replace(reg_deadband_psi=band)
    a = abs(error)
    hand = 0.0 if a <= band else ((a - band) ** 2 / (2 * band) if a <= 2 * band else a - 1.5 * band)
    hand = math.copysign(hand, error) / Pr.tau_reg_s
    x = (0.0, 0.0, 1.0, 1.0, 5.0, 0.0, 0.0, 0.0, 0.0)
    d = segment_math.derivatives(*x, 1.0, 1.0, 5.0 + error, 0.0, Pr)
    assert d[4] == pytest.approx(hand, rel=1e-12, abs=1e-15)


def test_dead_band_is_c1_at_its_corners():
    band = 0.2
    Pr = P.replace(reg_deadband_psi=band)

    def rate(e):
        return segment_math.derivatives(0.0, 0.0, 1.0, 1.0, 5.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 5.0 + e, 0.0, Pr)[4]

    for corner in (band, 2 * band, -band, -2 * band):
        h = 1e-7
        left, mid, right = rate(corner - h), rate(corner), rate(corner + h)
        assert abs(right - left) < 3 * h / Pr.tau_reg_s  # continuous
        slope_l, slope_r = (mid - left) / h, (right - mid) / h
        assert abs(slope_r - slope_l) < 1e-4 / Pr.tau_reg_s  # and so is its slope


def test_rate_limit_bounds_the_output_slope(fmu2):
    R = 10.0
    Pr = P.replace(reg_rate_psi_s=R)
    res = _regulator_run(fmu2, Pr, 1.0, ([0.0, 0.1, 0.101, 5.0], [1.0, 1.0, 20.0, 20.0]), 5.0, step=0.001)
    rate = res["der(p_3_psi)"]
    slope = np.diff(res["p_3_psi"]) / np.diff(res["time"])
    assert rate.max() <= R and slope.max() <= R * (1 + 1e-12)  # tanh saturates to 1.0 in floating point
    assert rate.max() > 0.99 * R  # the limit binds on a 19 psi step (the lag alone asks 190 psi/s)
    # the hand figure: at the limit the 19 psi take about 19 / R s (1.9 s) instead of a few tau_reg
    t90 = res["time"][np.argmax(res["p_3_psi"] >= 1.0 + 0.9 * 19.0)]
    assert 0.1 + 0.9 * 19.0 / R < t90 < 0.1 + 0.9 * 19.0 / R + 3 * P.tau_reg_s


def test_rate_limit_is_the_smooth_law():
    R = 10.0
    Pr = P.replace(reg_rate_psi_s=R)
    for e in (-30.0, -1.0, 0.0, 0.3, 2.0, 19.0):
        d = segment_math.derivatives(0.0, 0.0, 1.0, 1.0, 5.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 5.0 + e, 0.0, Pr)
        e = min(max(5.0 + e, 0.0), Pr.p_max_psi) - 5.0  # the command is clamped to [0, p_max] first
        assert d[4] == pytest.approx(R * math.tanh(e / Pr.tau_reg_s / R), rel=1e-12, abs=1e-15)


def test_regulator_hysteresis_makes_a_static_loop_of_twice_its_width(fmu2):
    """Rising to a command settles H below it, falling to one H above: p + p_hyst = command at rest,
    with p_hyst saturated at +-H after a travel of many reg_hyst_memory_psi."""
    H = 0.3
    Pr = P.replace(reg_hyst_psi=H, reg_hyst_memory_psi=0.1)
    res = _regulator_run(fmu2, Pr, 1.0, ([0.0, 0.1, 0.11, 3.0, 3.01, 6.0], [1.0, 1.0, 5.0, 5.0, 3.0, 3.0]), 6.0)
    t, p, h = res["time"], res["p_3_psi"], res["p_hyst_3_psi"]
    risen, fallen = int(np.argmin(abs(t - 3.0))), -1
    # at rest the regulator holds what it senses at the command
    assert p[risen] + h[risen] == pytest.approx(5.0, abs=1e-9)
    assert p[fallen] + h[fallen] == pytest.approx(3.0, abs=1e-9)
    # Dahl along a monotone travel of p: h = +-H - (+-H - h0) exp(-|p - p0| / w)
    w = Pr.reg_hyst_memory_psi
    assert h[risen] == pytest.approx(H - H * math.exp(-(p[risen] - 1.0) / w), abs=1e-9)
    assert h[fallen] == pytest.approx(-H + (h[risen] + H) * math.exp(-(p[risen] - p[fallen]) / w), abs=1e-9)
    fall = t > 3.0
    assert np.all(np.diff(p[fall]) <= 1e-15)  # (the travel was monotone)
    # so the static loop: H below a command reached from below, H above one reached from above
    assert p[risen] == pytest.approx(5.0 - H, abs=1e-6) and p[fallen] == pytest.approx(3.0 + H, abs=1e-6)


# ------------------------------------------------------------------ ME derivatives with every effect on

def _random_effect_points(n, rng):
    return dict(
        x=np.vstack([rng.uniform(-1.2, 1.2, n), rng.uniform(-3, 3, n), rng.uniform(0, 25, (3, n)),
                     rng.uniform(-0.05, 0.05, n), rng.uniform(-0.5, 0.5, (3, n))]),
        u=np.vstack([rng.uniform(-2, 30, (3, n)), rng.integers(0, 2, n).astype(float)]),
    )


ON = dict(fabric_hyst_torque=0.03, fabric_hyst_theta=0.04, k_bend=0.8, k_press_per_psi=0.02,
          reg_deadband_psi=0.3, reg_rate_psi_s=15.0, reg_hyst_psi=0.4, reg_hyst_memory_psi=0.15)


def test_me_derivatives_with_every_effect_on_match_the_python_model(fmu):
    from ctypes import POINTER, c_double

    rng = np.random.default_rng(12)
    n = 400
    pts = _random_effect_points(n, rng)
    pts["x"][4, :8] = 5.0  # chamber 3 inside and at the edges of the dead band
    pts["u"][2, :8] = 5.0 + np.array([0.0, 0.1, 0.3, 0.45, 0.6, -0.3, -0.6, -2.0])
    pts["x"][7, :8] = 0.0
    Pon = P.replace(**ON)
    md = fmpy.read_model_description(str(fmu))
    cls = fmpy.fmi2.FMU2Model if md.fmiVersion == "2.0" else fmpy.fmi3.FMU3Model
    m = cls(unzipDirectory=fmpy.extract(str(fmu)), modelIdentifier="softseg_segment", instanceName="me",
            guid=md.guid)
    m.instantiate()
    vr = {v.name: i for i, v in enumerate(variables.VARIABLES)}
    set_real = m.setReal if md.fmiVersion == "2.0" else m.setFloat64
    if md.fmiVersion == "2.0":
        m.setupExperiment(startTime=0.0)
    set_real([vr[k] for k in ON], list(ON.values()))
    m.enterInitializationMode()
    m.exitInitializationMode()
    m.newDiscreteStates() if md.fmiVersion == "2.0" else m.updateDiscreteStates()
    m.enterContinuousTimeMode()
    nx = len(STATE_NAMES)
    got = np.empty((nx, n))
    x, dx = np.empty(nx), np.empty(nx)
    inputs = [vr[k] for k in ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")]
    for i in range(n):
        set_real(inputs, list(pts["u"][:, i]))
        x[:] = pts["x"][:, i]
        m.setContinuousStates(x.ctypes.data_as(POINTER(c_double)), nx)
        get = m.getDerivatives if md.fmiVersion == "2.0" else m.getContinuousStateDerivatives
        get(dx.ctypes.data_as(POINTER(c_double)), nx)
        got[:, i] = dx
    m.terminate()
    m.freeInstance()
    want = np.array([np.broadcast_to(w, n) for w in segment_numpy.derivatives(*pts["x"], *pts["u"], Pon)])
    scalar = np.array([segment_math.derivatives(*pts["x"][:, i], *pts["u"][:, i], Pon) for i in range(n)]).T
    scale = np.maximum(np.abs(want), 1e-9 * np.max(np.abs(want), axis=1, keepdims=True) + 1e-300)
    assert np.max(np.abs(got - want) / scale) < 1e-9
    assert np.max(np.abs(scalar - want) / scale) < 1e-12
    assert got[4, 0] == 0.0 and got[4, 1] == 0.0  # inside the dead band: exactly still
    assert np.all(np.abs(got[2:5]) < ON["reg_rate_psi_s"])  # the rate limit


def test_numpy_model_raises_no_warning_with_effects_off_or_on():
    rng = np.random.default_rng(3)
    pts = _random_effect_points(50, rng)
    with np.errstate(all="raise"):
        for Pt in (P, P.replace(**ON)):
            out = segment_numpy.derivatives(*pts["x"], *pts["u"], Pt)
            assert all(np.all(np.isfinite(o)) for o in out)


# ------------------------------------------------------------------ parameters, the scenario table, the lab fabric

@pytest.mark.parametrize("name, value, message", [
    ("fabric_hyst_theta", 0.0, "parameter 'fabric_hyst_theta' = 0 must be > 0"),
    ("reg_hyst_memory_psi", -0.1, "parameter 'reg_hyst_memory_psi' = -0.1 must be > 0"),
    ("fabric_hyst_torque", -0.01, "parameter 'fabric_hyst_torque' = -0.01 must be >= 0"),
    ("reg_rate_psi_s", -1.0, "parameter 'reg_rate_psi_s' = -1 must be >= 0"),
])
def test_effect_parameters_are_checked_by_the_fmu_and_python(fmu2, name, value, message):
    head, rule = message.split(" = ")[0], message.split(" must be ")[1]
    with pytest.raises(SoftsegError, match=re.escape(head) + r" = .* must be " + re.escape(rule)):
        P.replace(**{name: value})
    with pytest.raises(FMICallException):
        fmpy.simulate_fmu(str(fmu2), fmi_type="CoSimulation", start_values={name: value}, stop_time=0.01,
                          output_interval=0.01)


def test_lab_fabric_is_a_scenario_with_every_effect_on_in_its_plant_table():
    sc = load_scenario(LAB_FABRIC)
    table = sc.plant.as_dict()
    assert set(table) == set(variables.EFFECT_PARAMETERS)  # every effect, and k, d, alpha nominal
    assert all(table[name] > 0 for name in table)
    Pl = plant_parameters(Parameters(), sc)
    assert (Pl.k, Pl.d, Pl.alpha) == (P.k, P.d, P.alpha)
    assert sc.reference == FREE.reference and sc.obstacle is None
    # documented as the docs say: the regulator's static loop 2 (band + H) is 0.5 % of 130.5 psi
    assert 2 * (Pl.reg_deadband_psi + Pl.reg_hyst_psi) == pytest.approx(0.005 * 130.5, rel=0.02)
    text = (ROOT / "docs" / "model.md").read_text()
    for name, value in table.items():
        assert f"| `{name}` | {value:g} " in text, name


@pytest.mark.parametrize("line, message", [
    ("reg_hyst_memory_psi = 0", "[plant] reg_hyst_memory_psi = 0 must be > 0"),
    ("fabric_hyst_torque = -0.01", "[plant] fabric_hyst_torque = -0.01 must be >= 0"),
    ("k_bend = true", "[plant] k_bend = true must be a number"),
    ('reg_rate_psi_s = "fast"', '[plant] reg_rate_psi_s = "fast" must be a number'),
])
def test_scenario_plant_table_rejects_bad_effect_values(tmp_path, line, message):
    path = tmp_path / "bad.toml"
    path.write_text(f"[plant]\n{line}\n")
    with pytest.raises(SoftsegError) as err:
        load_scenario(path)
    assert str(err.value) == f"{path}: {message}"


def test_plant_override_carries_the_effects_into_the_plant():
    sc = FREE.__class__(name="x", duration_s=1.0, plant=PlantOverride(k_bend=0.5, reg_rate_psi_s=20.0))
    Pl = plant_parameters(Parameters(), sc)
    assert Pl.k_bend == 0.5 and Pl.reg_rate_psi_s == 20.0 and Pl.fabric_hyst_torque == 0.0


def test_a_sweep_sample_keeps_the_scenarios_fabric_effects():
    from softseg.design.sweep import Sample, sample_scenario

    lab = load_scenario(LAB_FABRIC)
    sc = sample_scenario(lab, Sample("random:0", 0, k=0.3, d=1.2, alpha=0.02))
    Pl = plant_parameters(Parameters(), sc)
    assert (Pl.k, Pl.d, Pl.alpha) == (0.3, 1.2, 0.02)
    assert {n: getattr(Pl, n) for n in variables.EFFECT_PARAMETERS} == lab.plant.as_dict()
    assert sample_scenario(FREE, Sample("random:0", 0, k=0.3, d=1.2, alpha=0.02)).plant == PlantOverride(
        k=0.3, d=1.2, alpha=0.02)  # the built-ins: as before, the sample's plant only
