"""SMC chattering (softseg.design.tuning.describing): describing function and sampled relay against co-simulation.

The co-simulated reference is the conventional SMC on the built-in "free" scenario (the 15 deg hold),
``metrics["chatter"]``: about 0.18 deg at 11 Hz on the default plant (docs/controllers.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from softseg.design.simulation.cosim import CoSimulation
from softseg.design.simulation.scenario import OPTITRACK, Sensor, load_scenario
from softseg.design.tuning.describing import (
    BiasedRelay,
    describing_function_chatter,
    first_harmonic,
    sampled_relay_chatter,
    smc_relay,
)
from softseg.realtime.gains import Bounds, Gains

THETA0 = math.radians(15.0)  # the hold of the built-in scenarios
SENSORS = {"optitrack": OPTITRACK, "5 ms": Sensor(0.005, 0.0), "0 ms": Sensor(0.0, 0.0), "10 ms": Sensor(0.01, 0.0)}


@pytest.fixture(scope="module")
def cosim(fmu2):
    """SMC on "free" with each sensor: {name: (chatter metrics, first harmonic [deg], mean error [deg])}."""
    sim = CoSimulation(fmu2)
    out = {}
    for name, sensor in SENSORS.items():
        r = sim.run("smc", dataclasses.replace(load_scenario("free"), sensor=sensor))
        ch = r.metrics["chatter"]
        tr = r.trace
        sel = (tr["t_s"] >= ch["window_s"][0]) & (tr["t_s"] <= ch["window_s"][1])
        e = tr["theta_deg"][sel] - tr["theta_ref_deg"][sel]
        out[name] = (ch, first_harmonic(tr["t_s"][sel], e, ch["frequency_hz"]), float(np.mean(e)))
    sim.close()
    return out


def test_the_default_smc_is_a_relay_between_the_pressure_limits():
    r = smc_relay(THETA0)
    assert r.regime == "clipped" and r.levels == (-25.0, 25.0)
    assert r.switch_psi > 60  # eta/b: the corrected bound with alpha_m = 0.81 is large
    small = Gains(bounds=Bounds(delta_k=0.0, delta_d=0.0, delta_alpha=0.0, tau_m_nm=0.0))
    r2 = smc_relay(THETA0, gains=small)
    assert r2.regime == "unclipped" and r2.switch_psi == pytest.approx(small.smc.epsilon / r2.b0)
    assert r2.levels == pytest.approx((r2.u_lin0 - r2.switch_psi, r2.u_lin0 + r2.switch_psi))


def test_the_biased_relay_is_the_ideal_relay_without_bias():
    import control

    F = BiasedRelay(25.0, 0.0, 0.04, 4.0)
    for A in (0.01, 0.1, 1.0):
        assert F.bias(A) == pytest.approx(0.0, abs=1e-12)
        assert F.describing_function(A) == pytest.approx(4 * 25.0 / (math.pi * A), rel=1e-12)
        # python-control's numerical describing function of the same static relay
        assert abs(control.describing_function(F, A, try_method=False)) == pytest.approx(
            F.describing_function(A), rel=1e-3)
    # a relay whose levels sit off the equilibrium: the bias lowers the first harmonic
    G = BiasedRelay(25.0, -7.0, 0.04, 4.0)
    beta = G.bias(0.06)
    assert -1 < beta < 0 and G.describing_function(0.06) < F.describing_function(0.06)
    assert beta * 0.06 / 4.0 == pytest.approx(0.04 * (-7.0 - 50 / math.pi * math.asin(beta)), rel=1e-9)


def test_the_sampled_relay_predicts_the_cosimulated_chatter(cosim):
    """The brief's comparison: metrics["chatter"] of SMC on "free" (5 ms latency, 0.01 deg noise)."""
    ch, _, _ = cosim["optitrack"]
    p = sampled_relay_chatter(THETA0, sensor=OPTITRACK)
    assert p.amplitude_deg == pytest.approx(ch["amplitude_deg"], rel=0.30)
    assert p.frequency_hz == pytest.approx(ch["frequency_hz"], rel=0.05)


@pytest.mark.parametrize("sensor", ["5 ms", "0 ms", "10 ms"])
def test_without_noise_the_sampled_relay_on_the_linear_loop_is_the_cosimulation(cosim, sensor):
    ch, h1, mean = cosim[sensor]
    p = sampled_relay_chatter(THETA0, sensor=SENSORS[sensor])
    assert p.amplitude_deg == pytest.approx(ch["amplitude_deg"], rel=0.03)
    assert p.frequency_hz == pytest.approx(ch["frequency_hz"], rel=0.01)
    assert p.offset_deg == pytest.approx(mean, abs=0.02)  # the relay's bias: the arm hangs below the path
    assert p.first_harmonic_deg == pytest.approx(h1, rel=0.05)


@pytest.mark.parametrize("sensor", ["5 ms", "10 ms"])
def test_the_describing_function_predicts_the_first_harmonic_and_the_frequency(cosim, sensor):
    """What harmonic balance can predict: theta's first harmonic and the cycle's frequency.

    The chatter *amplitude* of the metric (half the 1-99 % range of theta) is about twice the first
    harmonic here: the sampled relay slips between switching patterns, which beats and moves the bias
    (see the module docstring); the sampled-relay model above predicts that amplitude.
    """
    ch, h1, mean = cosim[sensor]
    p = describing_function_chatter(THETA0, sensor=SENSORS[sensor])
    assert p.first_harmonic_deg == pytest.approx(h1, rel=0.30)
    assert p.frequency_hz == pytest.approx(ch["frequency_hz"], rel=0.20)
    assert p.offset_deg < 0 and mean < 0


def test_without_latency_the_cycle_period_doubles(cosim):
    """At 18.5 Hz a cycle lasts 6.5 samples: the sampled relay alternates 6- and 7-sample cycles and the
    dominant frequency of theta is half the describing function's."""
    ch, _, _ = cosim["0 ms"]
    p = describing_function_chatter(THETA0, sensor=SENSORS["0 ms"])
    assert p.frequency_hz == pytest.approx(2 * ch["frequency_hz"], rel=0.10)


def test_plots(cosim):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax = describing_function_chatter(THETA0).plot()
    assert len(ax.lines) >= 3
    axes = sampled_relay_chatter(THETA0, sensor=SENSORS["5 ms"]).plot()
    assert len(axes) == 2
    plt.close("all")
