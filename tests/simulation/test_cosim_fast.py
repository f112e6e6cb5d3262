"""The optimised co-simulation loop against a straightforward one written here: the same trace to the bit.

:meth:`CoSimulation.run` makes a period's FMU calls in one ctypes call (a C helper, :class:`FmuPeriod`),
keeps the latency samples in a ring and the trace in a preallocated list.  The reference below does what
the module docstring says, the plain way: by-name ``FmuInstance.get`` / ``set`` and ``do_step``, a list of
samples indexed by the delay, one row per step.  Both must agree exactly (float bits), with the helper and
with ``SOFTSEG_PURE_PYTHON=1`` (the same calls from Python).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from softseg.design.simulation import fmu_instance
from softseg.design.simulation.cosim import plant_parameters
from softseg.design.simulation.scenario import Obstacle, Sensor, load_scenario
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters
from softseg.realtime.columns import TRACE_COLUMNS
from softseg.realtime.controllers import make_controller
from softseg.realtime.gains import Gains
from softseg.realtime.sensing import ThetaEstimator

READ = ("theta", "p_1_psi", "p_2_psi", "p_3_psi", "in_contact", "tau_ext")
TIP = ("tip_x", "tip_y", "tip_z")


def reference_run(inst, controller, scenario, observer_input=None):
    """The closed loop written out plainly: (trace columns, refused message or None)."""
    gains = dataclasses.replace(Gains(), controller_rate_hz=scenario.controller_rate_hz)
    nominal = Parameters()
    ctrl = make_controller(controller, nominal, gains, observer_input)
    est = ThetaEstimator(nominal, scenario.controller_rate_hz, gains.sensing.velocity_cutoff_hz)
    T = 1.0 / scenario.controller_rate_hz
    n = int(round(scenario.duration_s / T)) + 1
    d = int(scenario.sensor.latency_s // T)
    frac = scenario.sensor.latency_s - d * T
    frac = 0.0 if frac < 1e-12 else frac
    noise = np.random.default_rng(scenario.seed).standard_normal((n + d + 2, 3))
    noise *= math.radians(scenario.sensor.noise_deg) * nominal.L / 2.0
    remove_at = scenario.obstacle.remove_at_s if scenario.obstacle else -1.0
    inst.initialize(plant_parameters(nominal, scenario), stop_time=scenario.duration_s + 1.0)

    samples = [inst.get(TIP)]           # samples[j]: the tip at t_j - frac (t_0 for j = 0)
    rows, refused = [], None
    for k in range(n):
        t = k * T
        now = dict(zip(READ + TIP, inst.get(READ + TIP)))
        if frac == 0.0 and k > 0:
            samples.append([now[c] for c in TIP])
        x, y, z = samples[max(0, k - d)]
        theta_m, theta_dot_m = est.update(x + noise[k, 0], y + noise[k, 1], z + noise[k, 2])
        ref_deg = scenario.reference.at(np.array([t]))
        ref = tuple(float(np.radians(r[0])) for r in ref_deg)
        cmd = ctrl.step(t, theta_m, theta_dot_m, ref)
        present = 1.0 if t < remove_at else 0.0
        inst.set({"p_cmd_1_psi": cmd.p_psi[0], "p_cmd_2_psi": cmd.p_psi[1], "p_cmd_3_psi": cmd.p_psi[2],
                  "obstacle_present": present})
        rows.append((t, float(ref_deg[0][0]), math.degrees(cmd.theta_target),
                     math.degrees(now["theta"]), math.degrees(theta_m), cmd.mode, cmd.delta_hat_nm,
                     cmd.evidence_nm, cmd.u, cmd.u_applied, float(cmd.saturated), *cmd.p_psi, now["p_1_psi"],
                     now["p_2_psi"], now["p_3_psi"], now["in_contact"], now["tau_ext"], present, cmd.w_theta,
                     cmd.w_rate, cmd.w_one, math.degrees(cmd.path_speed)))
        if k == n - 1:
            break
        try:
            if frac > 0.0:
                inst.do_step(t, T - frac)
                samples.append(inst.get(TIP))
                inst.do_step(t + T - frac, frac)
            else:
                inst.do_step(t, T)
        except SoftsegError as exc:
            refused = " ".join(str(exc).split())
            break
    return dict(zip(TRACE_COLUMNS, (list(c) for c in zip(*rows)))), refused


def _bits(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).view(np.int64)


def assert_same_trace(result, reference):
    cols, refused = reference
    assert result.diverged_reason == refused or (refused is None and result.diverged_reason is not None
                                                 and result.diverged_reason.startswith("tracking error"))
    for c in TRACE_COLUMNS:
        if c == "mode":
            assert result.trace[c].tolist() == cols[c]
        else:
            np.testing.assert_array_equal(_bits(result.trace[c]), _bits(cols[c]), err_msg=c)


P = Parameters()
CASES = {
    "object-smcwndos": ("object", "smcwndos", None, {}),
    "free-smcndo-applied": ("free", "smcndo", "applied", {}),
    "object-smc": ("object", "smc", None, {}),
    # latency: none, one whole period, a fraction above two periods; with noise
    "latency-0-noise": ("object", "smcwndos", None, {"sensor": Sensor(latency_s=0.0, noise_deg=0.05), "seed": 3}),
    "latency-1-period": ("object", "smcndo", None, {"sensor": Sensor(latency_s=1 / 120, noise_deg=0.05)}),
    "latency-2.5-periods": ("free", "smcwndos", None, {"sensor": Sensor(latency_s=0.0208, noise_deg=0.02)}),
    # the FMU refuses a step (a plate of 1e6 N/m, undamped: beyond its RK4 substep): the trace ends there, with
    # the same reason
    "refused": ("object", "smcwndos", None, {"obstacle": Obstacle(angle_deg=10.0, remove_at_s=22.0,
                                                                  stiffness_n_m=1e6, damping_n_s_m=0.0)}),
}


@pytest.fixture(scope="module")
def reference_inst(fmu2):
    inst = fmu_instance.FmuInstance(fmu2, name="reference")
    yield inst
    inst.close()


@pytest.mark.parametrize("pure", [False, True], ids=["helper", "pure-python"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_optimised_loop_gives_the_reference_trace_to_the_bit(case, pure, sim, reference_inst, monkeypatch):
    name, controller, observer, changes = CASES[case]
    sc = dataclasses.replace(load_scenario(name), duration_s=25.0, **changes)
    if pure:
        monkeypatch.setenv(fmu_instance.PURE_PYTHON_ENV, "1")
    result = sim.run(controller, sc, observer_input=observer)
    reference = reference_run(reference_inst, controller, sc, observer)
    # (the refused run ends at its first step: the FMU fixes its substep's stability limit at initialization)
    assert len(result.trace["t_s"]) == len(reference[0]["t_s"]) > (0 if case == "refused" else 100)
    if case == "refused":
        assert reference[1].startswith("the FMU refused the step at t = ")
    assert_same_trace(result, reference)


def test_the_c_helper_is_used_when_a_compiler_is_there(sim, monkeypatch):
    from softseg.plant_fmu.build import find_compiler

    find_compiler()   # the FMU was built with it: it is there
    port = sim.instance.port(("theta",))
    assert sim.instance.period(port, port, port, 0.01).compiled
    monkeypatch.setenv(fmu_instance.PURE_PYTHON_ENV, "1")
    assert not sim.instance.period(port, port, port, 0.01).compiled


def test_a_period_of_a_closed_instance_refuses(fmu2):
    inst = fmu_instance.FmuInstance(fmu2)
    inst.initialize(Parameters(), stop_time=1.0)
    write, read = inst.port(("p_cmd_1_psi",)), inst.port(("theta",))
    period = inst.period(write, read, read, 0.01, 0.004)
    period.run(0.0)
    if period.compiled:   # the helper by its address (what the compiled master loop calls): the same call
        assert fmu_instance.period_code(period.address, period.state, 0.01) == 0
    inst.close()
    with pytest.raises(SoftsegError, match="closed"):
        period.run(0.01)
    assert period.address == period.state == 0     # the master loop then calls run, which refuses
