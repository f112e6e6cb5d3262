"""The segment FMU (softseg.plant_fmu.build / check) against the Python model,
solve_ivp, hand derivations and a second importer (libcosimpy)."""

from __future__ import annotations

import math
import zipfile

import fmpy
import numpy as np
import pytest

from softseg import SoftsegError
from softseg.plant_fmu import Parameters, variables
from softseg.plant_fmu import segment_math as S
from softseg.plant_fmu import segment_numpy as N
from softseg.plant_fmu.build import build_fmu
from softseg.plant_fmu.check import check_fmu
from tests.support.plants import simulate_fmu_cs, simulate_python

P = Parameters()
VR = {v.name: i for i, v in enumerate(variables.VARIABLES)}


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def fmu(request, fmu2, fmu3):
    return fmu2 if request.param == 2 else fmu3


# -- build -------------------------------------------------------------------

def test_fmu_layout_has_binary_sources_and_both_interfaces(fmu2, fmu3):
    for path, plat in ((fmu2, "binaries/linux64/"), (fmu3, "binaries/x86_64-linux/")):
        names = zipfile.ZipFile(path).namelist()
        assert any(n.startswith(plat) and n.endswith("softseg_segment.so") for n in names)
        assert "sources/generated/segment_equations.c" in names and "sources/fmu_glue.c" in names
        md = fmpy.read_model_description(str(path))
        assert md.modelExchange is not None and md.coSimulation is not None
    assert "sources/buildDescription.xml" in zipfile.ZipFile(fmu3).namelist()


def test_rebuild_is_skipped_when_sources_are_unchanged(tmp_path):
    first = build_fmu(tmp_path / "a.fmu")
    again = build_fmu(tmp_path / "a.fmu")
    forced = build_fmu(tmp_path / "a.fmu", force=True)
    assert first.rebuilt and not again.rebuilt and forced.rebuilt
    assert first.sha256 == again.sha256 == forced.sha256  # deterministic bytes


def test_missing_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(SoftsegError, match="no C compiler found") as err:
        build_fmu(tmp_path / "x.fmu", force=True)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "x.fmu").exists()


@pytest.mark.parametrize("version", [2, 3])
def test_check_passes_validation_and_symbol_rules(version, fmu2, fmu3):
    report = check_fmu(fmu2 if version == 2 else fmu3, run_seconds=1.0)
    assert report.ok, report.format()
    assert all(s.startswith(f"fmi{version}") for s in report.exported)
    assert set(report.needed) <= {"libc.so.6", "libm.so.6"}
    assert "sin@GLIBC" in " ".join(report.undefined)  # libm really is linked


# -- Model Exchange derivatives vs the generated Python model ------------------

def _random_points(n, rng):
    th = rng.uniform(-1.5, 1.5, n)
    th[:4] = [0.0, 1e-9, -1e-6, math.radians(P.obstacle_deg) + 1e-3]  # near 0 and into the plate
    return dict(
        theta=th, theta_dot=rng.uniform(-3, 3, n),
        p=rng.uniform(0, P.p_max_psi, (3, n)), p_cmd=rng.uniform(-2, P.p_max_psi + 5, (3, n)),
        obstacle=rng.integers(0, 2, n).astype(float),
    )


def test_me_derivatives_match_the_python_model_at_1000_states(fmu):
    rng = np.random.default_rng(7)
    n = 1000
    pts = _random_points(n, rng)
    md = fmpy.read_model_description(str(fmu))
    unzip = fmpy.extract(str(fmu))
    cls = fmpy.fmi2.FMU2Model if md.fmiVersion == "2.0" else fmpy.fmi3.FMU3Model
    m = cls(unzipDirectory=unzip, modelIdentifier="softseg_segment", instanceName="me", guid=md.guid)
    m.instantiate()
    if md.fmiVersion == "2.0":
        m.setupExperiment(startTime=0.0)
        set_real, get_real = m.setReal, m.getReal
    else:
        set_real, get_real = m.setFloat64, m.getFloat64
    m.enterInitializationMode()
    m.exitInitializationMode()
    if md.fmiVersion == "2.0":
        m.newDiscreteStates()
    else:
        m.updateDiscreteStates()
    m.enterContinuousTimeMode()
    inputs = [VR["p_cmd_1_psi"], VR["p_cmd_2_psi"], VR["p_cmd_3_psi"], VR["obstacle_present"]]
    nx = len(variables.STATES)  # the five of the nominal model, then the effect states (0: off)
    got = np.empty((nx, n))
    x = np.zeros(nx)
    from ctypes import POINTER, c_double

    dx = np.empty(nx)
    for i in range(n):
        set_real(inputs, [*pts["p_cmd"][:, i], pts["obstacle"][i]])
        x[:5] = [pts["theta"][i], pts["theta_dot"][i], *pts["p"][:, i]]
        m.setContinuousStates(x.ctypes.data_as(POINTER(c_double)), nx)
        if md.fmiVersion == "2.0":
            m.getDerivatives(dx.ctypes.data_as(POINTER(c_double)), nx)
        else:
            m.getContinuousStateDerivatives(dx.ctypes.data_as(POINTER(c_double)), nx)
        got[:, i] = dx
    tip = get_real([VR["tip_x"], VR["tip_y"], VR["tip_z"]])  # outputs follow the last state set
    m.terminate()
    m.freeInstance()
    relaxed = np.zeros((nx - 5, n))
    want = np.array([np.broadcast_to(w, n) for w in N.derivatives(
        pts["theta"], pts["theta_dot"], *pts["p"], *relaxed, *pts["p_cmd"], pts["obstacle"], P)])
    assert not np.any(got[5:]) and not np.any(want[5:])  # effects off: their states do not move
    got, want = got[:5], want[:5]
    scale = np.maximum(np.abs(want), 1e-12 * np.max(np.abs(want), axis=1, keepdims=True))
    assert np.max(np.abs(got - want) / scale) < 1e-9
    assert tip == pytest.approx(S.tip_position(pts["theta"][-1], P), rel=1e-12, abs=1e-15)


# -- Co-Simulation trajectories vs solve_ivp ------------------------------------

@pytest.mark.parametrize("case", [
    dict(theta0=0.3),                                       # free release
    dict(p_cmd=(1.0, 1.0, 9.0)),                            # a step of chamber 3
    dict(p_cmd=(4.0, 6.0, 1.0), theta0=-0.1),               # chambers 1 and 2: a negative bend through 0
    dict(p_cmd=(1.0, 1.0, 20.0), obstacle=1.0),             # pressed on the plate
    dict(p_cmd=(1.0, 1.0, 40.0)),                           # command beyond p_max: clamped
])
def test_cs_trajectories_match_solve_ivp(fmu, case):
    params = P.replace(h_max_s=1e-4)
    res = simulate_fmu_cs(fmu, params, stop_time=3.0, step=0.01, **case)
    t, y = simulate_python(params, stop_time=3.0, step=0.01, method="LSODA", **case)
    np.testing.assert_allclose(res["time"], t, atol=1e-12)
    # contact onset switches the damping force on: fixed-step RK4 is first order across that one step
    tol = 1e-6 if case.get("obstacle") else 2e-8
    np.testing.assert_allclose(res["theta"], y[0], rtol=0, atol=tol)
    np.testing.assert_allclose(res["theta_dot"], y[1], rtol=0, atol=20 * tol)


def test_default_substep_stays_close_to_the_exact_solution(fmu2):
    res = simulate_fmu_cs(fmu2, P, p_cmd=(1.0, 1.0, 9.0), stop_time=3.0, step=0.01)
    t, y = simulate_python(P, p_cmd=(1.0, 1.0, 9.0), stop_time=3.0, step=0.01, method="LSODA")
    assert np.max(np.abs(res["theta"] - y[0])) < 1e-6  # RK4 at 1 ms on a d/M ~ 1150 1/s plant


# -- physics through the FMU, against hand derivations ---------------------------

def test_fmu_static_equilibrium_without_gravity(fmu2):
    params = P.replace(g=0.0)
    p_cmd = (2.0, 1.0, 8.0)
    u = sum(r * p for r, p in zip(S.actuation_row(params), p_cmd))
    res = simulate_fmu_cs(fmu2, params, p_cmd=p_cmd, stop_time=40.0, step=0.05)
    assert res["theta"][-1] == pytest.approx(params.alpha * u / params.k, rel=1e-6)


def test_fmu_conserves_energy_without_damping_gravity_input(fmu2):
    params = P.replace(d=0.0, g=0.0, h_max_s=1e-4)
    res = simulate_fmu_cs(fmu2, params, theta0=0.3, stop_time=10.0, step=0.01)
    th, thd = res["theta"], res["theta_dot"]
    energy = 0.5 * N.mass(th, params) * thd**2 + 0.5 * params.k * th**2
    assert np.max(np.abs(energy / energy[0] - 1)) < 1e-6


def test_fmu_small_oscillation_frequency_is_sqrt_k_over_m0(fmu2):
    params = P.replace(d=0.0, g=0.0, h_max_s=1e-4)
    L = params.L
    omega = math.sqrt(params.k / (params.m * L**2 / 16 + params.m_tip * L**2 / 4 + params.I_tip))
    res = simulate_fmu_cs(fmu2, params, theta0=1e-4, stop_time=2.0, step=1e-4)
    t, th = res["time"], res["theta"]
    ups = t[1:][(th[:-1] < 0) & (th[1:] >= 0)]
    assert 2 * math.pi / np.mean(np.diff(ups)) == pytest.approx(omega, rel=1e-3)


def test_fmu_hanging_gravity_is_restoring(fmu2):
    for theta0 in (0.4, -0.4):
        res = simulate_fmu_cs(fmu2, P, theta0=theta0, stop_time=8.0, step=0.05)
        assert abs(res["theta"][-1]) < 0.02 * abs(theta0)
        assert np.all(np.sign(res["theta"][1:]) == np.sign(theta0))  # overdamped: no overshoot


def test_plate_only_pushes_and_removing_it_releases_the_arm(fmu2):
    """Bend towards 15 deg against the plate at 10 deg, remove the plate at 6 s."""
    p_cmd = (1.0, 1.0, 9.0)
    free_final = simulate_python(P, p_cmd=p_cmd, stop_time=30.0, step=0.1, method="LSODA")[1][0, -1]
    assert math.degrees(free_final) > 12  # without the plate the arm would pass it
    start = {**P.as_dict(), "p_cmd_1_psi": 1.0, "p_cmd_2_psi": 1.0, "p_cmd_3_psi": 9.0}
    signal = np.array([(0.0, 1.0), (6.0, 1.0), (6.0 + 1e-9, 0.0), (40.0, 0.0)],
                      dtype=[("time", float), ("obstacle_present", float)])
    res = fmpy.simulate_fmu(str(fmu2), fmi_type="CoSimulation", start_values=start, stop_time=30.0,
                            output_interval=0.01, input=signal, output=["theta", "tau_ext", "in_contact"])
    t, th, tau = res["time"], res["theta"], res["tau_ext"]
    pressed = (t > 3.0) & (t < 6.0)
    theta_o = math.radians(P.obstacle_deg)
    assert np.all(th[pressed] < theta_o + math.radians(2))   # held near the plate (a stiff penalty)
    assert np.all(th[pressed] > theta_o)                      # and touching it
    assert np.all(tau <= 0)                                   # the plate never pulls
    assert np.all(res["in_contact"][pressed] == 1)
    assert np.all(tau[t > 6.05] == 0) and np.all(res["in_contact"][t > 6.05] == 0)
    assert th[-1] == pytest.approx(free_final, abs=1e-4)      # released to the free equilibrium


# -- a second importer -------------------------------------------------------------

def test_libcosimpy_gives_the_same_trajectory_as_fmpy(fmu2):
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    step, stop = 0.01, 2.0
    settings = {"theta": 0.2, "p_cmd_3_psi": 7.0, "p_cmd_1_psi": 2.0}
    ex = CosimExecution.from_step_size(step_size=int(round(step * 1e9)))
    idx = ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu2), instance_name="segment"))
    for name, value in settings.items():
        assert ex.real_initial_value(idx, VR[name], value)
    obs = CosimObserver.create_time_series()
    ex.add_observer(obs)
    watched = ["theta", "theta_dot", "tip_z"]
    for name in watched:
        obs.start_time_series(idx, value_reference=VR[name], variable_type=CosimVariableType.REAL)
    assert ex.simulate_until(target_time=int(round(stop * 1e9)))
    res = simulate_fmu_cs(fmu2, P, theta0=0.2, p_cmd=(2.0, 1.0, 7.0), stop_time=stop, step=step,
                          output=watched)
    for name in watched:
        times, _steps, values = obs.time_series_real_samples(idx, value_reference=VR[name],
                                                            from_step=0, sample_count=int(stop / step) + 5)
        times = np.asarray(times) / 1e9
        ref = np.interp(times, res["time"], res[name])
        assert len(values) >= stop / step
        np.testing.assert_allclose(values, ref, rtol=1e-12, atol=1e-15)


def test_a_chamber_held_at_zero_reaches_zero_instead_of_subnormals(fmu2):
    # exp(-80 s / tau_reg) is far below the smallest normal double: the pressure must be exactly 0,
    # not a subnormal that makes every later step twice as slow
    res = simulate_fmu_cs(fmu2, P, p_cmd=(0.0, 1.0, 1.0), stop_time=80.0, step=0.1, output=("p_1_psi",))
    assert res["p_1_psi"][-1] == 0.0
    assert np.all(res["p_1_psi"][res["p_1_psi"] != 0] >= np.finfo(float).tiny)
