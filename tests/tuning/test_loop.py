"""The equivalent linear loop of SMCNDO (design.tuning.loop): against the realtime code and the co-simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softseg.design.simulation.scenario import PlantOverride, Reference, Scenario, Sensor
from softseg.design.tuning.loop import (
    KINDS,
    controller_coefficients,
    disk_margins_from_response,
    linear_loop,
    loop_margins,
    margin_table,
    sampled_plant,
    uncertainty_corners,
)
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, segment_math
from softseg.realtime.controllers import make_controller
from softseg.realtime.gains import Gains
from softseg.realtime.sensing import ThetaEstimator

P = Parameters()
G = Gains()
T = 1.0 / G.controller_rate_hz
CORNERS = uncertainty_corners()
NO_SENSOR = Sensor(latency_s=0.0, noise_deg=0.0)


@pytest.fixture(scope="module")
def table():
    return margin_table()  # nominal + 8 corners at 0, 5, 10, 15, 20 deg, exact sampled loop


# -- the linear controller is the realtime controller --------------------------------------------------
def test_in_the_boundary_layer_the_observer_integrates_sigma():
    """z_{k+1} - z_k = T k_w (k_sf + eta/mu) sigma_k exactly, with the commanded u (the draft's observer)."""
    ctrl = make_controller("smcndo", P, G)
    g = G.smcndo
    K = g.k_sf + g.eta / g.mu
    ctrl.step(0.0, 0.2, 0.0, (0.2, 0.0, 0.0))  # the bumpless start sets z on the first step; sigma = 0 there
    assert ctrl.z == 0.0
    rng = np.random.default_rng(1)
    for _ in range(20):
        z = ctrl.z
        th, om = 0.2 + 1e-3 * rng.standard_normal(), 1e-3 * rng.standard_normal()
        cmd = ctrl.step(0.0, th, om, (0.2, 0.0, 0.0))
        assert abs(cmd.sigma) < g.mu
        assert ctrl.z - z == pytest.approx(T * g.k_w * K * cmd.sigma, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("deg", (0.0, 10.0, 20.0))
def test_the_linear_controller_reproduces_the_realtime_controller_for_small_signals(deg):
    import control

    theta0 = math.radians(deg)
    loop = linear_loop(theta0, sensor=NO_SENSOR)
    ctrl = make_controller("smcndo", P, G)
    est = ThetaEstimator(P, G.controller_rate_hz, G.sensing.velocity_cutoff_hz)
    rng = np.random.default_rng(2)
    n = 240
    dtheta = np.concatenate([[0.0], 2e-5 * np.cumsum(rng.standard_normal(n - 1))])  # a small random walk
    u = []
    for k in range(n):
        th, om = est.update(*segment_math.tip_position(theta0 + dtheta[k], P))
        cmd = ctrl.step(k * T, th, om, (theta0, 0.0, 0.0))
        assert abs(cmd.sigma) < G.smcndo.mu and not cmd.saturated
        u.append(cmd.u - loop.op.u0)
    C = loop.controller("discrete")
    lin = control.forced_response(C, np.arange(n) * T, np.vstack([dtheta, np.zeros(n)]))
    ulin = np.asarray(lin.outputs).reshape(-1)
    assert np.max(np.abs(np.array(u) - ulin)) < 1e-3 * np.max(np.abs(ulin))


def test_the_model_cancellation_is_a_positive_velocity_feedback_of_d0_over_alpha0():
    c = controller_coefficients(0.2, 5.0, P, G.smcndo)
    assert c.g_w == pytest.approx(P.d / P.alpha - G.smcndo.lambda_s / c.b0, rel=1e-6)
    assert c.k_i == pytest.approx(G.smcndo.k_w * (G.smcndo.k_sf + G.smcndo.eta / G.smcndo.mu))


def test_the_sampled_plant_is_the_exact_zoh_discretisation():
    import control

    loop = linear_loop(math.radians(10.0), sensor=NO_SENSOR)
    t = np.arange(0, 240) * T
    y_c = np.asarray(control.step_response(loop.plant, t).outputs).reshape(-1)
    Pd = sampled_plant(loop.plant, G.controller_rate_hz, 0.0)
    y_d = np.asarray(control.step_response(Pd, t).outputs)[:, 0, :]
    np.testing.assert_allclose(y_d[0], y_c, rtol=1e-8, atol=1e-12)  # theta_m = theta without latency
    np.testing.assert_allclose(y_d[1], y_c, rtol=1e-8, atol=1e-12)
    # 5 ms latency: theta_m,k = theta(t_k - 5 ms); a 20 ms latency adds two whole periods
    fine = np.arange(0, 240 * 20) / (20 * G.controller_rate_hz)  # T / 20: 5 ms and 20 ms are whole steps
    y_fine = np.asarray(control.step_response(loop.plant, fine).outputs).reshape(-1)
    for lat, shift in ((0.005, 12), (0.02, 48)):
        Pd = sampled_plant(loop.plant, G.controller_rate_hz, lat)
        y = np.asarray(control.step_response(Pd, t).outputs)[:, 0, :]
        idx = np.arange(240) * 20 - shift
        want = np.where(idx >= 0, y_fine[np.clip(idx, 0, None)], 0.0)
        np.testing.assert_allclose(y[0], want, rtol=1e-6, atol=1e-10)
        np.testing.assert_allclose(y[1], y_c, rtol=1e-8, atol=1e-12)
    with pytest.raises(ValueError):
        sampled_plant(loop.plant, 120.0, -1.0)


# -- the linear loop against the nonlinear world: a small step in co-simulation --------------------------
def _step_runs(sim, plant: PlantOverride, sensor: Sensor, theta0_deg=10.0, step_deg=0.5, k0=360):
    """Co-simulate SMCNDO holding theta0 with and without a reference step at sample k0 (t = 3 s).

    The arm starts at 0 deg; the run without the step is subtracted, so what remains of the start
    transient (< 0.01 deg after 3 s) cancels to first order.  The reference jumps between two samples
    (a 0.5 ms ramp), so the controller sees a clean step with zero rate and acceleration.
    """
    def scenario(peak):
        ref = Reference(start_deg=theta0_deg, peak_deg=peak, rate_deg_s=1000.0, t_start_s=(k0 - 1) * T + 1e-3,
                        hold_s=100.0)
        return Scenario(name="step", duration_s=k0 * T + 3.0, reference=ref, sensor=sensor, plant=plant)

    a = sim.run("smcndo", scenario(theta0_deg + step_deg))
    b = sim.run("smcndo", scenario(theta0_deg))
    return a, b


def _sigma(trace, lam, cutoff_hz):
    """sigma as the controller computed it (noise-free runs: the estimator is deterministic)."""
    th = np.radians(trace["theta_meas_deg"])
    ref = np.radians(trace["theta_ref_deg"])
    a = math.exp(-2 * math.pi * cutoff_hz * T)
    w = np.zeros_like(th)
    for k in range(1, len(th)):
        w[k] = a * w[k - 1] + (1 - a) * (th[k] - th[k - 1]) / T
    return w + lam * (th - ref)


@pytest.mark.parametrize("case", ["nominal, no latency", "nominal, 5 ms", "soft-light-weak, no latency"])
def test_the_linear_loop_predicts_a_small_step_of_the_cosimulation(sim, case):
    """The independent check that the linear model is right.

    Tolerance: 1 % of the step for the exact sampled loop.  What the linear model leaves out is second
    order in the deviation -- the model's curvature over 0.5 deg (0.009 rad against an angle scale of
    the order of 1 rad: about 1 %), the Coriolis term (quadratic in a rate below 0.04 rad/s) -- and the
    FMU's RK4 substeps (1 ms, error far below that).  The run must stay inside the boundary layer and
    unsaturated, or the comparison is void.  The Pade model adds the approximation of the hold and the
    estimator (0.1 deg of phase margin near the crossover): 2 %.
    """
    name, latency = {"nominal, no latency": ("nominal", 0.0), "nominal, 5 ms": ("nominal", 0.005),
                     "soft-light-weak, no latency": ("soft-light-weak", 0.0)}[case]
    true = CORNERS[name]
    sensor = Sensor(latency_s=latency, noise_deg=0.0)
    a, b = _step_runs(sim, PlantOverride(k=true.k, d=true.d, alpha=true.alpha), sensor)
    k0, step = 360, 0.5
    assert a.trace["theta_ref_deg"][k0 - 1] == 10.0 and a.trace["theta_ref_deg"][k0] == 10.5
    after = slice(k0 - 1, None)
    assert not a.trace["saturated"][after].any()
    sigma = _sigma(a.trace, G.smcndo.lambda_s, G.sensing.velocity_cutoff_hz)
    assert np.max(np.abs(sigma[after])) < G.smcndo.mu  # inside the boundary layer: the law is linear
    measured = (a.trace["theta_deg"] - b.trace["theta_deg"])[k0:]

    loop = linear_loop(math.radians(10.0), true, sensor=sensor)
    t, y = loop.step_response(math.radians(step), 3.0 - T)
    n = min(len(y), len(measured))
    assert np.max(np.abs(measured[:n] - np.degrees(y[:n]))) < 0.01 * step
    tp, yp = loop.step_response(math.radians(step), 3.0, kind="pade", n=4 * n)
    yp = np.interp(np.arange(n) * T, tp, np.degrees(yp))
    assert np.max(np.abs(measured[:n] - yp)) < 0.02 * step


def test_an_unstable_linear_corner_oscillates_in_cosimulation(sim, table):
    """soft-light-strong is unstable at 10 deg (docs/controllers.md: it oscillates); nominal settles."""
    assert table.status("soft-light-strong", 10.0) == "unstable"
    assert table.status("nominal", 10.0) == "stable"
    ref = Reference(start_deg=10.0, peak_deg=10.0, rate_deg_s=1.0, t_start_s=1.0, hold_s=10.0)
    spread = {}
    for name in ("nominal", "soft-light-strong"):
        true = CORNERS[name]
        sc = Scenario(name="hold", duration_s=6.0, reference=ref, sensor=NO_SENSOR,
                      plant=PlantOverride(k=true.k, d=true.d, alpha=true.alpha))
        try:
            tr = sim.run("smcndo", sc).trace
            spread[name] = float(np.ptp(tr["theta_deg"][tr["t_s"] > 4.0]))
        except SoftsegError:  # swung past pi: the FMU refuses the step
            spread[name] = math.inf
    assert spread["nominal"] < 0.01
    assert spread["soft-light-strong"] > 1.0


# -- margins ----------------------------------------------------------------------------------------------
def test_margins_of_the_nominal_loop_and_the_three_representations_agree():
    loop = linear_loop(math.radians(10.0))
    m = {k: loop.margins(k) for k in KINDS}
    d, f, p = m["discrete"], m["frd"], m["pade"]
    assert d.status == f.status == p.status == "stable"
    # the hand-tuned gains: about 19 deg of phase margin at 2.5 Hz, 12.8 dB of gain margin
    assert 15 < d.phase_margin_deg < 25 and 2.0 < d.crossover_hz < 3.0 and 10 < d.gain_margin_db < 16
    assert d.delay_margin_s == pytest.approx(math.radians(d.phase_margin_deg) / (2 * math.pi * d.crossover_hz),
                                             rel=1e-6)
    # frd drops only the aliased terms; pade approximates the hold and the estimator
    assert f.phase_margin_deg == pytest.approx(d.phase_margin_deg, abs=0.05)
    assert f.gain_margin_db == pytest.approx(d.gain_margin_db, abs=0.05)
    assert f.disk_margin == pytest.approx(d.disk_margin, rel=1e-3)
    assert p.phase_margin_deg == pytest.approx(d.phase_margin_deg, abs=0.5)
    assert p.gain_margin_db == pytest.approx(d.gain_margin_db, abs=1.0)
    assert p.disk_margin == pytest.approx(d.disk_margin, rel=0.02)
    assert d.disk_phase_margin_deg <= d.phase_margin_deg and d.disk_gain_margin_db <= d.gain_margin_db
    assert d.stability_margin == pytest.approx(d.disk_margin, rel=0.1)  # SISO: close to min |1+L|


def test_the_margins_table_over_the_uncertainty_box(table):
    unstable = set(table.unstable())
    # light damping with a strong actuator: the damping cancellation d0/alpha0 through an actuator 1.9x
    # stronger than modelled, on a plant with a quarter of the damping (docs/controllers.md)
    assert unstable == {(c, a) for c in ("soft-light-strong", "stiff-light-strong") for a in (5.0, 10.0, 15.0, 20.0)}
    infeasible = {(r["plant"], r["theta0_deg"]) for r in table.rows if r["status"] == "infeasible"}
    assert infeasible == {(c, a) for c in ("stiff-light-weak", "stiff-damped-weak") for a in (10.0, 15.0, 20.0)}
    for r in table.rows:
        if r["status"] != "stable":
            assert r["phase_margin_deg"] is None and r["gain_margin_db"] is None and r["disk_margin"] is None
        else:
            assert r["phase_margin_deg"] > 0 and r["gain_margin_db"] > 0 and r["slowest_pole"] < 0
    text = table.to_text()
    assert text.count("\n") == len(table.rows) + 1 and "unstable" in text
    assert table.worst()["phase_margin_deg"] > 0


def test_the_pade_model_gives_the_same_stability_verdicts(table):
    pade = margin_table(kind="pade")
    assert [r["status"] for r in pade.rows] == [r["status"] for r in table.rows]


def test_stability_is_checked_before_the_margins():
    """python-control returns finite margins for the unstable loop; loop_margins does not."""
    import control

    loop = linear_loop(math.radians(10.0), CORNERS["soft-light-strong"])
    assert not loop.is_stable() and not loop.is_stable("pade")
    assert np.max(loop.closed_loop_poles().real) > 0
    gm, pm, *_ = control.stability_margins(loop.loop("pade"))
    dm = control.disk_margins(loop.loop("pade"), loop.default_omega("pade"))[0]
    assert math.isfinite(gm) and math.isfinite(pm) and dm > 0
    for kind in KINDS:
        m = loop_margins(loop, kind)
        assert m.status == "unstable" and m.phase_margin_deg is None and m.disk_margin is None


def test_disk_margins_from_a_response_match_python_control():
    import control

    L = linear_loop(math.radians(10.0)).loop("pade")
    w = np.logspace(-2, 4, 2000)
    Ljw = np.asarray(L.frequency_response(w).complex).reshape(-1)
    ours = disk_margins_from_response(Ljw)
    theirs = control.disk_margins(L, w)
    assert ours == pytest.approx(tuple(float(x) for x in theirs), rel=1e-9)


def test_plots_draw_bode_and_nyquist(table):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = table.plot(plants=["nominal", "soft-light-strong"], theta0_deg=10.0)
    assert len(axes) == 3 and len(axes[0].lines) >= 2
    plt.close("all")
    axes = linear_loop(0.2).plot()
    assert len(axes) == 3
    plt.close("all")
