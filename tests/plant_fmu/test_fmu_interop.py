"""The FMU as other tools see it: FMI Library imports it without errors, the
declared dependencies match finite differences, ranges/nominals/display units validate, FMU states
round-trip bit for bit (also serialized into a second instance), and the C sources are
strict ISO C99 (docs/fmu.md)."""

from __future__ import annotations

import math
import shutil
import subprocess
import zipfile
from ctypes import POINTER, c_double

import fmpy
import numpy as np
import pytest
from fmpy.validation import validate_fmu

from softseg.plant_fmu import variables

VR = {v.name: i for i, v in enumerate(variables.VARIABLES)}
STATES = [v.name for v in variables.STATES]
INPUTS = [v.name for v in variables.INPUTS]
CALCULATED = [v.name for v in variables.OUTPUTS if not v.is_state]
DERIVATIVES = [f"der({s})" for s in STATES]
#: the lab fabric (examples/lab_fabric.toml): every effect on, so every declared dependency is live
EFFECTS_ON = {"fabric_hyst_torque": 0.02, "k_bend": 0.5, "k_press_per_psi": 0.015, "reg_deadband_psi": 0.05,
              "reg_rate_psi_s": 40.0, "reg_hyst_psi": 0.125}


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def fmu(request, fmu2, fmu3):
    return fmu2 if request.param == 2 else fmu3


# -- 1. FMI Library (libcosim) imports it without complaint ---------------------------------------

def test_fmi_library_logs_no_error_on_import_and_run(fmu2, capfd):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.INFO)
    try:
        ex = CosimExecution.from_step_size(step_size=int(1e7))
        assert ex.add_local_slave(CosimLocalSlave(fmu_path=str(fmu2), instance_name="segment")) == 0
        assert ex.simulate_until(target_time=int(1e8))
        del ex
    finally:
        log_output_level(CosimLogLevel.ERROR)
    log = capfd.readouterr()
    text = log.out + log.err
    assert "FMI Library" in text  # the capture sees FMIL's log: an empty log would prove nothing
    bad = [line for line in text.splitlines() if "[error]" in line or "[fatal]" in line or "[warning]" in line]
    assert not bad, "\n".join(bad)


def test_fmi2_description_leaves_time_out_and_fmi3_keeps_it(fmu2, fmu3):
    md2, md3 = fmpy.read_model_description(str(fmu2)), fmpy.read_model_description(str(fmu3))
    assert "time" not in [v.name for v in md2.modelVariables]
    assert md3.modelVariables[0].name == "time" and md3.modelVariables[0].causality == "independent"
    # every other variable keeps its value reference from variables.py in both
    for md in (md2, md3):
        assert {v.name: v.valueReference for v in md.modelVariables if v.name != "time"} == \
            {n: vr for n, vr in VR.items() if n != "time"}


# -- 2. dependencies ----------------------------------------------------------------------------

def _declared(md):
    return {u.variable.name: {d.name for d in u.dependencies}
            for u in md.outputs + md.derivatives if u.dependencies is not None}


class _ME:
    """A Model Exchange instance in continuous-time mode, states and inputs set by name."""

    def __init__(self, fmu, params):
        md = fmpy.read_model_description(str(fmu))
        self.v2 = md.fmiVersion == "2.0"
        cls = fmpy.fmi2.FMU2Model if self.v2 else fmpy.fmi3.FMU3Model
        self.m = cls(unzipDirectory=fmpy.extract(str(fmu)), modelIdentifier="softseg_segment",
                     instanceName="deps", guid=md.guid)
        self.m.instantiate()
        if self.v2:
            self.m.setupExperiment(startTime=0.0)
        self.set_real(list(params), list(params.values()))
        self.m.enterInitializationMode()
        self.m.exitInitializationMode()
        self.m.newDiscreteStates() if self.v2 else self.m.updateDiscreteStates()
        self.m.enterContinuousTimeMode()

    def set_real(self, names, values):
        vrs = [VR[n] for n in names]
        (self.m.setReal if self.v2 else self.m.setFloat64)(vrs, [float(x) for x in values])

    def evaluate(self, point):
        """Calculated outputs and derivatives at ``point`` (every state and input by name)."""
        x = np.array([point[s] for s in STATES])
        self.set_real(INPUTS, [point[n] for n in INPUTS])
        self.m.setContinuousStates(x.ctypes.data_as(POINTER(c_double)), len(x))
        out = (self.m.getReal if self.v2 else self.m.getFloat64)([VR[n] for n in CALCULATED])
        dx = np.empty(len(x))
        get = self.m.getDerivatives if self.v2 else self.m.getContinuousStateDerivatives
        get(dx.ctypes.data_as(POINTER(c_double)), len(x))
        return dict(zip(CALCULATED + DERIVATIVES, [*out, *dx]))

    def close(self):
        self.m.terminate()
        self.m.freeInstance()


def _points(rng, n):
    theta_o = math.radians(variables.DEFAULT_PARAMETERS["obstacle_deg"])
    for i in range(n):
        # half in contact, one just short of the plate (the perturbation makes it touch: in_contact moves)
        theta = theta_o - 5e-5 if i == 0 else rng.uniform(-1.0, 1.0) if i % 2 else theta_o + rng.uniform(1e-3, 0.05)
        p = {"theta": theta,
             "theta_dot": rng.uniform(0.2, 2.0), "tau_hyst": rng.uniform(-0.01, 0.01),
             "obstacle_present": 1.0}
        for c in (1, 2, 3):
            p[f"p_{c}_psi"] = rng.uniform(0.5, 20.0)
            p[f"p_cmd_{c}_psi"] = p[f"p_{c}_psi"] + rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 3.0)
            p[f"p_hyst_{c}_psi"] = rng.uniform(-0.1, 0.1)
        yield p


def _perturbed(point, name):
    q = dict(point)
    q[name] = 1.0 - q[name] if name == "obstacle_present" else q[name] + 1e-4 * (1.0 + abs(q[name]))
    return q


def test_declared_dependencies_agree_with_finite_differences(fmu):
    md = fmpy.read_model_description(str(fmu))
    declared = _declared(md)
    assert set(declared) >= set(CALCULATED + DERIVATIVES)
    for name in STATES:  # a state output is the state itself
        assert declared[name] == {name}
    me = _ME(fmu, EFFECTS_ON)
    moved = {name: set() for name in declared}
    try:
        for point in _points(np.random.default_rng(17), 40):
            base = me.evaluate(point)
            for known in STATES + INPUTS:
                now = me.evaluate(_perturbed(point, known))
                for unknown, value in now.items():
                    if value != base[unknown]:
                        moved[unknown].add(known)
    finally:
        me.close()
    for unknown in CALCULATED + DERIVATIVES:
        # undeclared knowns must not move it (bit for bit); each declared one moves it somewhere
        assert moved[unknown] == declared[unknown], unknown
    assert "obstacle_present" in declared["tau_ext"]  # a direct feedthrough, said so
    assert declared["tip_x"] == {"theta"}


# -- 3. ranges, nominals, display units ------------------------------------------------------------

def test_ranges_nominals_and_display_units_validate(fmu):
    assert validate_fmu(str(fmu)) == []
    md = fmpy.read_model_description(str(fmu))
    by = {v.name: v for v in md.modelVariables}
    for name in ("theta", "psi", "fabric_hyst_theta", "theta_s"):
        assert by[name].unit == "rad" and by[name].displayUnit == "deg"
    assert by["theta_dot"].displayUnit == "deg/s"
    deg = [u for u in md.unitDefinitions if u.name == "rad"][0].displayUnits[0]
    assert deg.name == "deg" and float(deg.factor) == pytest.approx(180.0 / math.pi, rel=1e-15)
    for c in (1, 2, 3):
        assert float(by[f"p_{c}_psi"].min) == 0.0 and by[f"p_{c}_psi"].max is None  # p_max_psi is a parameter
    assert float(by["p_max_psi"].min) == 0.0
    assert by["obstacle_present"].type == "Boolean" and by["obstacle_present"].min is None   # no range on a Boolean
    for s in variables.STATES:
        assert float(by[s.name].nominal) == s.nominal > 0


def test_me_nominals_of_states_are_the_declared_ones(fmu):
    me = _ME(fmu, {})
    try:
        x = np.empty(len(STATES))
        me.m.getNominalsOfContinuousStates(x.ctypes.data_as(POINTER(c_double)), len(x))
    finally:
        me.close()
    assert list(x) == [v.nominal for v in variables.STATES]


# -- 4. FMU states -------------------------------------------------------------------------------

class _CS:
    def __init__(self, fmu, name, initialize=True):
        md = fmpy.read_model_description(str(fmu))
        self.v2 = md.fmiVersion == "2.0"
        cls = fmpy.fmi2.FMU2Slave if self.v2 else fmpy.fmi3.FMU3Slave
        self.m = cls(unzipDirectory=fmpy.extract(str(fmu)), modelIdentifier="softseg_segment",
                     instanceName=name, guid=md.guid)
        self.m.instantiate()
        if not initialize:
            return
        if self.v2:
            self.m.setupExperiment(startTime=0.0)
        self.set({**EFFECTS_ON, "theta": 0.1, "p_cmd_3_psi": 8.0})
        self.m.enterInitializationMode()
        self.m.exitInitializationMode()

    def set(self, values):
        (self.m.setReal if self.v2 else self.m.setFloat64)([VR[n] for n in values], list(values.values()))

    def get(self, names):
        return (self.m.getReal if self.v2 else self.m.getFloat64)([VR[n] for n in names])

    def run(self, t0, seconds, h=0.01):
        """Steps of h with a chirp on chamber 1 (so the inputs are part of what is replayed)."""
        rows = []
        for k in range(int(round(seconds / h))):
            t = t0 + k * h
            self.set({"p_cmd_1_psi": 3.0 + 2.0 * math.sin(7.0 * t * t), "obstacle_present": float(t > 1.5)})
            self.m.doStep(t, h)
            rows.append([t + h, *self.get(["time", *STATES, *CALCULATED])])
        return np.array(rows)


def test_fmu_state_restores_the_run_bit_for_bit_also_serialized_into_a_second_instance(fmu):
    a = _CS(fmu, "a")
    b = _CS(fmu, "b", initialize=False)
    try:
        a.run(0.0, 1.0)
        saved = a.m.getFMUState()
        first = a.run(1.0, 1.0)
        a.m.setFMUState(saved)
        again = a.run(1.0, 1.0)
        blob = a.m.serializeFMUState(saved)
        a.m.freeFMUState(saved)
        restored = (b.m.deSerializeFMUstate(blob) if b.v2 else _deserialize3(b.m, blob))
        b.m.setFMUState(restored)
        other = b.run(1.0, 1.0)
        b.m.freeFMUState(restored)
    finally:
        a.m.freeInstance()
        b.m.freeInstance()
    assert np.any(first[:, 1 + STATES.index("tau_hyst")] != 0)  # the effects are live in the replay
    assert np.array_equal(first, again)
    assert np.array_equal(first, other)


def _deserialize3(m, blob):
    state = fmpy.fmi3.fmi3FMUState()
    m.deserializeFMUState(blob, state)
    return state


@pytest.mark.parametrize("corrupt, message", [
    (lambda b: b[:-1], "bytes are not a state of this FMU"),
    (lambda b: b[:20] + bytes([b[20] ^ 1]) + b[21:], "the state is of another build"),
    (lambda b: b"X" + b[1:], "not a serialized softseg FMU state"),
])
def test_a_foreign_or_damaged_serialized_state_is_refused(fmu2, corrupt, message):
    messages = []
    a = _CS(fmu2, "a")
    try:
        blob = a.m.serializeFMUState(a.m.getFMUState())
    finally:
        a.m.freeInstance()
    md = fmpy.read_model_description(str(fmu2))
    b = fmpy.fmi2.FMU2Slave(unzipDirectory=fmpy.extract(str(fmu2)), modelIdentifier="softseg_segment",
                            instanceName="b", guid=md.guid)
    callbacks = fmpy.fmi2.fmi2CallbackFunctions()
    callbacks.logger = fmpy.fmi2.fmi2CallbackLoggerTYPE(lambda *args: messages.append(args[-1].decode()))
    b.instantiate(callbacks=callbacks)
    try:
        with pytest.raises(fmpy.fmi1.FMICallException):
            b.deSerializeFMUstate(corrupt(blob))
    finally:
        b.freeInstance()
    assert any(message in m for m in messages), messages


# -- 5. strict ISO C ------------------------------------------------------------------------------

@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
def test_every_c_source_of_the_fmu_is_strict_c99(fmu, tmp_path):
    # the sources as the FMU ships them (sources/, headers included), each compiled on its own
    with zipfile.ZipFile(fmu) as z:
        z.extractall(tmp_path, members=[n for n in z.namelist() if n.startswith("sources/")])
    src = tmp_path / "sources"
    sources = sorted(src.rglob("*.c"))     # generated/ included
    assert len(sources) >= 5 and any(c.parent.name == "generated" for c in sources)
    for c in sources:
        cmd = ["gcc", "-std=c99", "-pedantic", "-Werror", "-Wall", "-Wextra", f"-I{src}", "-c", str(c),
               "-o", str(tmp_path / (c.stem + ".o"))]
        res = subprocess.run(cmd, capture_output=True, text=True)
        assert res.returncode == 0, f"{c.name}:\n{res.stderr}"


def test_a_model_exchange_state_is_refused_by_a_co_simulation_instance(fmu2):
    me = _ME(fmu2, {})
    try:
        blob = me.m.serializeFMUstate(me.m.getFMUstate())
    finally:
        me.close()
    messages = []
    md = fmpy.read_model_description(str(fmu2))
    cs = fmpy.fmi2.FMU2Slave(unzipDirectory=fmpy.extract(str(fmu2)), modelIdentifier="softseg_segment",
                             instanceName="cs", guid=md.guid)
    callbacks = fmpy.fmi2.fmi2CallbackFunctions()
    callbacks.logger = fmpy.fmi2.fmi2CallbackLoggerTYPE(lambda *args: messages.append(args[-1].decode()))
    cs.instantiate(callbacks=callbacks)
    try:
        state = cs.deSerializeFMUstate(blob)  # the bytes are a valid state of this binary ...
        with pytest.raises(fmpy.fmi1.FMICallException):
            cs.setFMUstate(state)              # ... of the other interface
    finally:
        cs.freeInstance()
    assert any("state is of an FMI 2 Model Exchange instance, this one is FMI 2 Co-Simulation" in m
               for m in messages), messages
