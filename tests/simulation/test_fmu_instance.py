"""FmuInstance (design.simulation.fmu_instance), the one FMU driver, against fmpy's own simulate_fmu, the generated
Python model and closed forms: trajectories, resets, clean-up, refused steps, by-name access and the ports."""

from __future__ import annotations

import doctest

import fmpy
import numpy as np
import pytest

from softseg.design.simulation import fmu_instance
from softseg.design.simulation.fmu_instance import MODEL_EXCHANGE, FmuInstance
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, rhs
from softseg.plant_fmu.variables import STATES, by_name

H = 1e-3                     # communication step [s]
N = 1500                     # steps: 1.5 s
INPUTS = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")
OUTPUTS = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi", "tip_x", "tip_z", "tau_ext", "in_contact")
PLANT = Parameters().replace(k=0.6, obstacle_deg=2.0)   # the tip reaches the plate at about 0.6 s


def input_table() -> np.ndarray:
    """Commands that change every 0.25 s, the plate in place for the first second.

    Halves of a psi, so that fmpy's linear interpolation between the table's rows gives exactly a
    row's value at the row's time (the only times it is evaluated at): y0 + w (y1 - y0) is exact.
    """
    t = np.arange(N + 1) * H
    block = (t // 0.25).astype(int)
    table = np.zeros(N + 1, dtype=[("time", np.float64)] + [(n, np.float64) for n in INPUTS])
    table["time"] = t
    table["p_cmd_1_psi"] = 1.0 + 0.5 * (block % 3)
    table["p_cmd_2_psi"] = 1.0
    table["p_cmd_3_psi"] = np.where(block % 2 == 0, 8.0, 2.5)
    table["obstacle_present"] = np.where(t < 1.0, 1.0, 0.0)
    return table


def run(inst: FmuInstance, params: Parameters, table: np.ndarray) -> np.ndarray:
    """The table played through ``inst`` as fmpy's CS loop does: inputs at t_k, then doStep(t_k, h)."""
    inst.initialize(params, stop_time=N * H)
    read, write = inst.port(OUTPUTS), inst.port(INPUTS)
    rows = np.empty((N + 1, len(OUTPUTS)))
    rows[0] = read.get()[:]
    for k in range(N):
        write.set([table[n][k] for n in INPUTS])
        t = k * H                                   # fmpy: time = start + n * interval
        inst.do_step(t, (k + 1) * H - t)
        rows[k + 1] = read.get()[:]
    return rows


@pytest.fixture()
def inst(fmu2):
    with FmuInstance(fmu2) as i:
        yield i


def test_a_trajectory_equals_fmpys_simulate_fmu(inst, fmu2):
    table = input_table()
    ours = run(inst, PLANT, table)
    ref = fmpy.simulate_fmu(str(fmu2), fmi_type="CoSimulation", start_values=PLANT.as_dict(), stop_time=N * H,
                            output_interval=H, input=table, output=list(OUTPUTS))
    assert len(ref) == N + 1 and np.allclose(ref["time"], table["time"], rtol=0, atol=1e-12)
    theirs = np.column_stack([ref[n] for n in OUTPUTS])
    assert np.max(np.abs(ours - theirs)) <= 1e-12
    # the run is not trivial: the tip met the plate, and the plate went away
    contact = theirs[:, OUTPUTS.index("in_contact")]
    assert contact.max() == 1.0 and contact[-1] == 0.0


def test_reset_gives_the_same_trajectory_again(inst):
    table = input_table()
    first = run(inst, PLANT, table)
    other = run(inst, PLANT.replace(k=1.2), table)      # a different plant in between
    again = run(inst, PLANT, table)
    assert np.array_equal(first, again)
    assert not np.allclose(first, other)


def test_close_removes_the_extracted_folder_and_is_idempotent(fmu2):
    inst = FmuInstance(fmu2)
    folder = inst.unzip_dir
    assert (folder / "modelDescription.xml").is_file()
    inst.initialize(PLANT, stop_time=1.0)
    port = inst.port(["theta"])
    inst.close()
    assert not folder.exists() and inst.closed
    inst.close()
    for use in (lambda: inst.initialize(PLANT), port.get, port.write, lambda: inst.do_step(0.0, 0.1),
                lambda: inst.get(["theta"])):
        with pytest.raises(SoftsegError, match="closed"):   # never a call into the freed instance
            use()
    with FmuInstance(fmu2, kind=MODEL_EXCHANGE) as me:       # the context manager, never initialised
        folder = me.unzip_dir
    assert not folder.exists()


def test_a_refused_step_raises_with_the_fmus_message_and_prints_nothing(inst, fmu2, capfd):
    with FmuInstance(fmu2) as bystander:
        bystander.initialize(PLANT, stop_time=1.0)
        inst.initialize(PLANT, stop_time=0.01)
        with pytest.raises(SoftsegError) as e:
            inst.do_step(0.0, 0.02)
        msg = str(e.value)
        assert msg.startswith("the FMU refused the step at t = 0.0000 s: [ERROR]") and "stopTime" in msg
        assert "\n" not in msg and inst.messages and not bystander.messages   # kept per instance
        bystander.do_step(0.0, 0.5)
    assert capfd.readouterr().out == ""
    inst.initialize(PLANT, stop_time=1.0)                     # reset: usable again
    inst.do_step(0.0, 0.5)
    with pytest.raises(SoftsegError, match=r"refused to initialise: \[ERROR\] .*stopTime = -1 is before startTime"):
        inst.initialize(PLANT, stop_time=-1.0)
    inst.initialize(PLANT, stop_time=1.0)


def test_by_name_get_and_set_round_trip(inst):
    inst.initialize({"k": 0.7}, start_values={"theta": 0.125})
    assert inst.get(["k", "theta", "d"]) == [0.7, 0.125, Parameters().d]
    inst.set({"p_cmd_2_psi": 3.25, "obstacle_present": 1.0})
    assert inst.get(["obstacle_present", "p_cmd_2_psi"]) == [1.0, 3.25]
    with pytest.raises(KeyError, match="'thetta'"):
        inst.get(["thetta"])


def test_ports_reuse_their_arrays_and_check_the_status(inst):
    inst.initialize(PLANT, stop_time=1.0)
    port = inst.port(["p_cmd_1_psi", "p_cmd_3_psi"])
    assert list(port.vr) == [by_name("p_cmd_1_psi")[0], by_name("p_cmd_3_psi")[0]]
    values = port.values
    port.values[0], port.values[1] = 4.5, 0.25
    port.write()
    assert port.get() is values and values[:] == [4.5, 0.25]
    port.set([2.0, 7.0])
    assert inst.get(["p_cmd_3_psi", "p_cmd_1_psi"]) == [7.0, 2.0]
    with pytest.raises(SoftsegError, match=r"fmi2SetReal of theta failed \(ERROR\): \[ERROR\] .*'theta'"):
        inst.port(["theta"]).set([0.5])            # a state after initialisation: the FMU refuses, and says why
    port.vr[1] = 10_000                              # not a value reference of this FMU
    with pytest.raises(SoftsegError, match=r"fmi2GetReal of p_cmd_1_psi, p_cmd_3_psi failed \(ERROR\)"):
        port.get()


def test_model_exchange_derivatives_equal_the_python_model(fmu2):
    x = [0.2, -0.3, 2.0, 1.5, 6.0]
    p_cmd = (1.0, 2.0, 5.0)
    with FmuInstance(fmu2, kind=MODEL_EXCHANGE) as me:
        # the nominal model's five states, then the four effect states (relaxed: 0, and off at PLANT's defaults)
        assert me.n_states == len(STATES) == 9
        me.initialize(PLANT)
        me.set({"p_cmd_1_psi": p_cmd[0], "p_cmd_2_psi": p_cmd[1], "p_cmd_3_psi": p_cmd[2],
                "obstacle_present": 0.0})
        me.set_continuous_states([*x, 0.0, 0.0, 0.0, 0.0])
        dx = me.get_derivatives()
    expected = rhs(PLANT, p_cmd, 0.0)(0.0, np.array(x))
    assert np.allclose(dx[:5], expected, rtol=1e-12, atol=1e-12)
    assert not np.any(dx[5:])


def test_bad_kind_and_missing_interface_are_one_line_errors(fmu2, fmu3, tmp_path):
    with pytest.raises(SoftsegError, match="kind must be"):
        FmuInstance(fmu2, kind="cs")
    with pytest.raises(SoftsegError, match="needs an FMI 2.0 FMU"):
        FmuInstance(fmu3)
    with pytest.raises(SoftsegError, match="no such FMU"):
        FmuInstance(tmp_path / "missing.fmu")


def test_doctests():
    failures, tried = doctest.testmod(fmu_instance)
    assert tried > 0 and failures == 0
