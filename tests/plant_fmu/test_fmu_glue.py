"""The real segment FMU's state machine and bad-input handling, call by call.

Ported from the glue's raw-call tests against its toy model, for FMI 2.0 and 3.0
through fmpy's raw classes (FMU2Slave/FMU2Model, FMU3Slave/FMU3Model).  A refused
call must return fmi2Error/fmi3Error (fmpy raises FMICallException with status 3)
and log exactly one one-line error naming the culprit.  Values read back are
compared with expectations from outside the FMU: variables.py, the generated
Python model, or what the test itself set.
"""

from __future__ import annotations

import ctypes
import math
import re
from string import Template

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Model, FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi3 import FMU3Model, FMU3Slave, fmi3Boolean, fmi3Float64

from softseg.plant_fmu import Parameters, rk4_step, segment_math
from softseg.plant_fmu.variables import INPUTS, RELATIONS, STATES, VARIABLES

VR = {v.name: i for i, v in enumerate(VARIABLES)}
START = {v.name: v.start for v in VARIABLES if v.start is not None}  # parameters, states, inputs
STATE_NAMES = [v.name for v in STATES]
INPUT_NAMES = [v.name for v in INPUTS]
X0 = tuple(START[n] for n in STATE_NAMES)
RELAXED = tuple(START[n] for n in STATE_NAMES[5:])  # the unmodelled effects' states (0: off)
U0 = tuple(START[n] for n in INPUT_NAMES)
NAN, INF = math.nan, math.inf
OK, WARNING, ERROR = 0, 1, 3


class Seg:
    """One instance of the segment FMU: version-neutral helpers and its own message log."""

    CLASSES = {(2, "cs"): FMU2Slave, (2, "me"): FMU2Model, (3, "cs"): FMU3Slave, (3, "me"): FMU3Model}

    def __init__(self, version, fmu, folder, kind="cs", guid=None, name="seg"):
        md = read_model_description(str(fmu))
        self.version, self.md = version, md
        self.log: list[tuple[int, str]] = []
        self.fmu = self.CLASSES[version, kind](guid=guid or md.guid, unzipDirectory=folder,
                                               modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        # Placeholders for expected messages: $F fmi2/fmi3, $SET/$GET the Real accessors,
        # $STEP the CS state after initialization, $ERR the state a failed call leaves.
        self.names = dict(F=f"fmi{version}", SET="fmi2SetReal" if version == 2 else "fmi3SetFloat64",
                          GET="fmi2GetReal" if version == 2 else "fmi3GetFloat64",
                          STEP="StepComplete" if version == 2 else "StepMode",
                          ERR="Error" if version == 2 else "Terminated")
        self.freed = False

    # The FMI 2 logger is printf-like; the glue escapes '%' and passes no arguments.
    def _log2(self, env, instance_name, status, category, message):
        self.log.append((status, message.decode().replace("%%", "%")))

    def _log3(self, env, status, category, message):
        self.log.append((status, message.decode()))

    def instantiate(self, **kw):
        if self.version == 2:
            self.callbacks = fmi2CallbackFunctions()
            self.callbacks.logger = fmi2CallbackLoggerTYPE(self._log2)
            self.fmu.instantiate(callbacks=self.callbacks, **kw)
        else:
            self.fmu.instantiate(logMessage=self._log3, **kw)

    def free(self):
        if not self.freed:
            self.freed = True
            self.fmu.freeInstance()

    def set_vr(self, vrs, values):
        (self.fmu.setReal if self.version == 2 else self.fmu.setFloat64)(list(vrs), list(values))

    def get_vr(self, vrs):
        return (self.fmu.getReal if self.version == 2 else self.fmu.getFloat64)(list(vrs))

    def set(self, values: dict):
        self.set_vr([VR[n] for n in values], values.values())

    def get(self, *names):
        return self.get_vr([VR[n] for n in names])

    def get_all(self):
        return self.get_vr(range(len(VARIABLES)))

    def enter(self, start=0.0, stop=None):
        if self.version == 2:
            self.fmu.setupExperiment(startTime=start, stopTime=stop)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=start, stopTime=stop)

    def init(self, start=0.0, stop=None):
        self.enter(start, stop)
        self.fmu.exitInitializationMode()

    def step(self, t, h):
        return self.fmu.doStep(t, h)

    # -- Model Exchange
    def to_continuous(self):
        self.fmu.newDiscreteStates() if self.version == 2 else self.fmu.updateDiscreteStates()
        self.fmu.enterContinuousTimeMode()

    def set_states(self, x):
        self.fmu.setContinuousStates((ctypes.c_double * len(x))(*x), len(x))

    def derivatives(self):
        dx = (ctypes.c_double * len(STATE_NAMES))()
        (self.fmu.getDerivatives if self.version == 2 else self.fmu.getContinuousStateDerivatives)(dx, len(dx))
        return list(dx)


def fails(seg, call, *fragments):
    """``call()`` must return the error status and log one one-line error containing every fragment."""
    n = len(seg.log)
    try:
        status = call()  # raw ctypes calls return the status, fmpy's wrappers raise
    except FMICallException as e:
        status = e.status
    errors = [m for s, m in seg.log[n:] if s == ERROR]
    assert status == ERROR, f"expected an error, got {status!r}; log {seg.log[n:]}"
    assert len(errors) == 1 and "\n" not in errors[0], f"expected one one-line error, got {errors}"
    for f in fragments:
        f = Template(f).substitute(seg.names)
        assert f in errors[0], f"{f!r} not in {errors[0]!r}"
    return errors[0]


def python_diverges(x, u, h, P):
    """The independent expectation for a blow-up: the Python reference RK4 step does not stay finite."""
    try:
        y = rk4_step(x, u, h, P)
    except (ValueError, OverflowError):  # math.sin(inf) and friends
        return True
    return not all(map(math.isfinite, y))


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def version(request):
    return request.param


@pytest.fixture
def new(version, request, tmp_path):
    """``new(kind="cs", **kw)`` -> a fresh, not yet instantiated :class:`Seg`; all are freed afterwards."""
    fmu = request.getfixturevalue(f"fmu{version}")
    folder = extract(fmu, unzipdir=tmp_path / "fmu")
    made = []

    def make(kind="cs", **kw):
        made.append(Seg(version, fmu, folder, kind, **kw))
        return made[-1]

    yield make
    for seg in made:
        seg.free()


# ----------------------------------------------------------------- instantiation


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_wrong_token_gives_no_instance(new, kind):
    seg = new(kind, guid="{00000000-0000-0000-0000-000000000000}")
    with pytest.raises(Exception, match="Failed to instantiate"):
        seg.instantiate()
    assert not seg.fmu.component
    errors = [m for s, m in seg.log if s == ERROR]
    assert len(errors) == 1 and errors[0].startswith(Template("${F}Instantiate").substitute(seg.names))
    assert "instantiation token '{00000000-0000-0000-0000-000000000000}' does not match" in errors[0]
    assert seg.md.guid in errors[0]


def test_other_refused_instantiations(new, version):
    seg = new()
    token = seg.md.guid.encode()
    if version == 2:
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(seg._log2)
        assert seg.fmu.fmi2Instantiate(b"x", 7, token, b"", ctypes.byref(cb), 0, 0) is None
        assert "unknown interface type" in seg.log[-1][1]  # (it prints -1, not the 7 asked for)
        assert seg.fmu.fmi2Instantiate(b"", 1, token, b"", ctypes.byref(cb), 0, 0) is None
        assert "instanceName must be a non-empty string" in seg.log[-1][1]
        assert seg.fmu.fmi2Instantiate(b"x", 1, token, b"", None, 0, 0) is None  # no logger, no instance
    else:
        with pytest.raises(Exception, match="Failed to instantiate"):
            seg.instantiate(eventModeUsed=True)
        assert "eventModeUsed = true, but this FMU has no event mode" in seg.log[-1][1]
        with pytest.raises(Exception, match="Failed to instantiate"):
            seg.instantiate(requiredIntermediateVariables=[VR["theta"]])
        assert "1 required intermediate variables" in seg.log[-1][1]
    assert all(s == ERROR for s, _ in seg.log)


def test_debug_logging_switch(new):
    seg = new()
    seg.instantiate(loggingOn=True)
    assert any(s == OK and "Co-Simulation instance of softseg_segment created" in m for s, m in seg.log)
    seg.init()
    n = len(seg.log)
    seg.step(0.0, 0.01)
    assert any(s == OK and "in 10 RK4 substeps of 0.001" in m for s, m in seg.log[n:])  # ceil(0.01 / h_max_s)
    for on, categories in [(False, []), (True, ["logStatusError"])]:  # errors are logged anyway; only logAll switches
        seg.fmu.setDebugLogging(on, categories)
        n = len(seg.log)
        seg.step(seg.get("time")[0], 0.01)
        assert seg.log[n:] == []
    seg.fmu.setDebugLogging(True, ["no-such-category"])  # a warning, not an error
    assert seg.log[-1] == (WARNING, Template("${F}SetDebugLogging: unknown log category 'no-such-category' ignored")
                           .substitute(seg.names))


# ----------------------------------------------------------------- non-finite values

NONFINITE_CASES = [  # variable, state it is set in, a valid variable set in the same call
    ("k", "Instantiated", "d"),
    ("h_max_s", "InitializationMode", "g"),
    ("theta", "InitializationMode", "theta_dot"),  # a state's start value
    ("p_cmd_2_psi", "StepMode", "p_cmd_1_psi"),  # inputs may be set after initialization
    ("p_cmd_3_psi", "Instantiated", "p_cmd_1_psi"),
]


@pytest.mark.parametrize("bad", [NAN, INF, -INF], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("name, state, other", NONFINITE_CASES)
def test_nonfinite_value_is_refused_and_not_stored(new, name, state, other, bad):
    seg = new()
    seg.instantiate()
    if state != "Instantiated":
        seg.enter()
    if state == "StepMode":
        seg.fmu.exitInitializationMode()
    before = {name: START[name] + 0.5, other: START[other] + 0.25}
    seg.set(before)
    fails(seg, lambda: seg.set({other: START[other] + 0.75, name: bad}),
          f"$SET: '{name}' (vr {VR[name]}) = {bad:g} is not finite")
    # Nothing of the refused call was stored, not even the valid value before the bad one.
    # (Reading is allowed after an error: FMI 2 "for debugging", FMI 3 in Terminated.)
    assert seg.get(name, other) == [before[name], before[other]]


# ----------------------------------------------------------------- model_check at ExitInitializationMode

MODEL_CHECK_CASES = [  # values set before initialization, the message (printed with %.17g)
    ({"L": 0.0}, "parameter 'L' = 0 must be > 0"),
    ({"L": -0.25}, "parameter 'L' = -0.25 must be > 0"),
    ({"m": -0.5}, "parameter 'm' = -0.5 must be >= 0"),
    ({"m_tip": -0.125}, "parameter 'm_tip' = -0.125 must be >= 0"),
    ({"p_max_psi": 0.0}, "parameter 'p_max_psi' = 0 must be > 0"),
    ({"p_max_psi": -25.0}, "parameter 'p_max_psi' = -25 must be > 0"),
    ({"h_max_s": 0.0}, "parameter 'h_max_s' = 0 must be > 0"),
    ({"h_max_s": -0.001}, "parameter 'h_max_s' = -0.001 must be > 0"),
    ({"p_1_psi": -1.0}, "start value 'p_1_psi' = -1 must be >= 0"),
    ({"p_3_psi": -0.5}, "start value 'p_3_psi' = -0.5 must be >= 0"),
    ({"m": 0.0, "m_tip": 0.0, "I_tip": 0.0}, "parameters violate {}: {}".format(*RELATIONS[0])),
    ({"l_rect": 0.2}, "parameters violate {}: {}".format(*RELATIONS[1])),  # r = 0.115 > L/pi = 0.07
]


@pytest.mark.parametrize("values, message", MODEL_CHECK_CASES,
                         ids=[",".join(f"{k}={x:g}" for k, x in v.items()) for v, _ in MODEL_CHECK_CASES])
def test_invalid_parameters_fail_at_exit_initialization(new, values, message):
    seg = new()
    seg.instantiate()
    seg.set(values)  # finite, so accepted here; checked when initialization ends
    seg.enter()
    fails(seg, seg.fmu.exitInitializationMode, f"${{F}}ExitInitializationMode: {message}")
    fails(seg, lambda: seg.step(0.0, 1e-3), "${F}DoStep: not allowed in state $ERR")


def test_boundary_values_pass_model_check(new):
    """Every ">= 0" bound is inclusive: zeros are valid (m and I_tip must be > 0: limits.py)."""
    seg = new()
    seg.instantiate()
    zeros = ["l_rect", "k", "d", "g", "contact_stiffness", "contact_damping", "p_1_psi"]
    seg.set(dict.fromkeys(zeros, 0.0))
    seg.init()
    assert seg.get(*zeros) == [0.0] * len(zeros)
    seg.step(0.0, 1e-3)
    assert seg.get("time") == [1e-3]


# ----------------------------------------------------------------- calls out of order, bad step arguments


def _init(seg):
    seg.init()


BOTH = (2, 3)
OUT_OF_ORDER = [  # id, versions, preparation, the refused call, message fragment
    ("doStep-Instantiated", BOTH, None, lambda s: s.step(0.0, 1e-3), "${F}DoStep: not allowed in state Instantiated"),
    ("doStep-InitializationMode", BOTH, lambda s: s.enter(), lambda s: s.step(0.0, 1e-3),
     "${F}DoStep: not allowed in state InitializationMode"),
    ("exitInit-Instantiated", BOTH, None, lambda s: s.fmu.exitInitializationMode(),
     "${F}ExitInitializationMode: not allowed in state Instantiated"),
    ("enterInit-twice", BOTH, lambda s: s.enter(), lambda s: s.fmu.enterInitializationMode(),
     "${F}EnterInitializationMode: not allowed in state InitializationMode"),
    ("terminate-Instantiated", BOTH, None, lambda s: s.fmu.terminate(),
     "${F}Terminate: not allowed in state Instantiated"),
    ("getReal-Instantiated", (2,), None, lambda s: s.get("k"), "fmi2GetReal: not allowed in state Instantiated"),
    ("enterEventMode-CS", (3,), _init, lambda s: s.fmu.enterEventMode(),
     "fmi3EnterEventMode: the instance was created with eventModeUsed = false"),
    ("parameter-after-init", BOTH, _init, lambda s: s.set({"k": 1.0}),
     "$SET: 'k' (vr 20) can only be set before initialization ends, not in state $STEP"),
    ("start-value-after-init", BOTH, _init, lambda s: s.set({"theta": 0.1}),
     "$SET: 'theta' (vr 1) can only be set before initialization ends, not in state $STEP"),
    ("set-output", BOTH, None, lambda s: s.set({"tip_x": 0.0}), "$SET: 'tip_x' (vr 10) cannot be set"),
    ("set-output-StepMode", BOTH, _init, lambda s: s.set({"tau_ext": 0.0}), "$SET: 'tau_ext' (vr 13) cannot be set"),
    ("set-time", BOTH, None, lambda s: s.set({"time": 1.0}), "$SET: 'time' (vr 0) cannot be set"),
    ("set-derivative", BOTH, lambda s: s.enter(), lambda s: s.set({"der(theta_dot)": 0.0}),
     "$SET: 'der(theta_dot)' (vr 34) cannot be set"),
    ("set-unknown-vr", BOTH, None, lambda s: s.set_vr([len(VARIABLES)], [1.0]),
     f"$SET: unknown value reference {len(VARIABLES)}"),
    ("get-unknown-vr", BOTH, _init, lambda s: s.get_vr([1, 1000]), "$GET: unknown value reference 1000"),
    ("doStep-wrong-time", BOTH, _init, lambda s: s.step(0.5, 1e-3),
     "${F}DoStep: currentCommunicationPoint = 0.5 is not the FMU's time 0"),
    ("doStep-repeated", BOTH, lambda s: (s.init(), s.step(0.0, 0.01)), lambda s: s.step(0.0, 0.01),
     "currentCommunicationPoint = 0 is not the FMU's time 0.01"),
    ("doStep-ignores-startTime", BOTH, lambda s: s.init(start=2.0), lambda s: s.step(0.0, 0.01),
     "currentCommunicationPoint = 0 is not the FMU's time 2"),
    ("doStep-h-zero", BOTH, _init, lambda s: s.step(0.0, 0.0),
     "${F}DoStep: communicationStepSize = 0 must be positive and finite"),
    ("doStep-h-negative", BOTH, _init, lambda s: s.step(0.0, -1e-3), "communicationStepSize = -0.001 must be positive"),
    ("doStep-h-nan", BOTH, _init, lambda s: s.step(0.0, NAN), "communicationStepSize = nan must be positive"),
    ("doStep-h-inf", BOTH, _init, lambda s: s.step(0.0, INF), "communicationStepSize = inf must be positive"),
    ("doStep-past-stopTime", BOTH, lambda s: s.init(stop=0.5), lambda s: s.step(0.0, 1.0),
     "${F}DoStep: step to t=1 goes past stopTime = 0.5"),
    ("doStep-after-terminate", BOTH, lambda s: (s.init(), s.fmu.terminate()), lambda s: s.step(0.0, 1e-3),
     "${F}DoStep: not allowed in state Terminated"),
    ("startTime-nan", BOTH, None, lambda s: s.enter(start=NAN), "startTime = nan is not finite"),
    ("stopTime-before-startTime", BOTH, None, lambda s: s.enter(start=1.0, stop=0.5),
     "stopTime = 0.5 is before startTime = 1"),
]


@pytest.mark.parametrize("version, prepare, call, message",
                         [pytest.param(v, p, c, m, id=f"fmi{v}-{i}") for i, vs, p, c, m in OUT_OF_ORDER for v in vs])
def test_call_out_of_order_or_with_bad_arguments(new, prepare, call, message):
    seg = new()
    seg.instantiate()
    if prepare:
        prepare(seg)
    fails(seg, lambda: call(seg), message)


# ----------------------------------------------------------------- after an error; Reset


def _fail_step_before_init(seg):
    fails(seg, lambda: seg.step(0.0, 1e-3))


def _fail_nan_input(seg):
    seg.init()
    fails(seg, lambda: seg.set({"p_cmd_1_psi": NAN}))


def _fail_model_check(seg):
    seg.set({"L": -1.0})
    seg.enter()
    fails(seg, seg.fmu.exitInitializationMode)


@pytest.mark.parametrize("cause", [_fail_step_before_init, _fail_nan_input, _fail_model_check],
                         ids=["doStep-before-init", "nan-input", "model_check"])
def test_after_an_error_only_reset_and_free_work(new, cause):
    """... and reading, which both standards allow for diagnosis."""
    seg = new()
    seg.instantiate()
    cause(seg)
    refused = [lambda: seg.set({"p_cmd_1_psi": 2.0}), lambda: seg.set({"k": 1.0}), seg.enter,
               seg.fmu.exitInitializationMode, lambda: seg.step(0.0, 1e-3), seg.fmu.terminate]
    for call in refused:
        fails(seg, call, "not allowed in state $ERR")
    # Reading stays allowed (FMI 2: values "for debugging only"; FMI 3: Terminated allows it).
    assert seg.get("k", "d") == [START["k"], START["d"]]
    seg.fmu.reset()
    seg.set({"theta": 0.2})
    seg.init()
    seg.step(0.0, 0.01)
    want = rk4_step((0.2, *X0[1:]), U0, 0.01, Parameters())
    np.testing.assert_allclose(seg.get(*STATE_NAMES), want, rtol=1e-12, atol=1e-15)
    seg.free()


def test_reset_restores_start_values(new, version):
    seg = new()
    seg.instantiate()
    if version == 3:  # FMI 3 may read in Instantiated: the start values from variables.py
        assert seg.get(*START) == list(START.values())
    changed = {"k": 1.0, "L": 0.25, "h_max_s": 5e-4, "gravity_angle_deg": 90.0, "p_cmd_1_psi": 7.0,
               "obstacle_present": 1.0}
    seg.set({**changed, "theta": 0.3, "p_2_psi": 4.0})
    seg.init(start=1.0)
    seg.step(1.0, 0.01)
    assert seg.get(*changed) == list(changed.values())
    assert seg.get("theta", "p_2_psi") != [START["theta"], START["p_2_psi"]]
    seg.fmu.reset()
    if version == 3:
        assert seg.get("time", *START) == [0.0, *START.values()]
    seg.enter()
    assert seg.get(*START) == list(START.values())
    seg.fmu.exitInitializationMode()
    seg.step(0.0, 0.01)  # time is back at 0
    np.testing.assert_allclose(seg.get(*STATE_NAMES), rk4_step(X0, U0, 0.01, Parameters()), rtol=1e-12, atol=1e-15)


def test_two_instances_are_independent(new):
    a, b = new(name="a"), new(name="b")
    a.instantiate()
    b.instantiate()
    a.set({"theta": 0.2})
    b.set({"theta": -0.1, "k": 2.0, "p_cmd_3_psi": 5.0})
    a.init()
    b.init()
    xa, xb = (0.2, *X0[1:]), (-0.1, *X0[1:])
    ub = (*U0[:2], 5.0, U0[3])
    for i in range(5):
        a.step(i * 2e-3, 2e-3)
        b.step(i * 2e-3, 2e-3)
        xa, xb = rk4_step(xa, U0, 2e-3, Parameters()), rk4_step(xb, ub, 2e-3, Parameters(k=2.0))
    np.testing.assert_allclose(a.get(*STATE_NAMES), xa, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(b.get(*STATE_NAMES), xb, rtol=1e-11, atol=1e-14)


# ----------------------------------------------------------------- no NaN returned silently


@pytest.mark.parametrize("h_max_s, first, bad", [(1.0, None, 10.0), (0.01, 0.001, 1.0)], ids=["from-start", "later"])
def test_diverging_step_fails_and_restores_the_state(new, version, h_max_s, first, bad):
    """h_max_s passes model_check but RK4 is unstable far above 2.78 M(0)/d ~ 2.4 ms: the step is refused.

    Unchecked, the state overflowed ("state ... became inf"); now the substep is compared with the
    RK4 stability limit first (docs/model.md), and Python's RK4 confirms that the step would diverge.
    """
    P = Parameters(h_max_s=h_max_s)
    x, t = (0.1, *X0[1:]), 0.0
    seg = new()
    seg.instantiate()
    seg.set({"h_max_s": h_max_s, "theta": 0.1})
    seg.init()
    if first:
        seg.step(0.0, first)
        x, t = rk4_step(x, U0, first, P), first
        np.testing.assert_allclose(seg.get(*STATE_NAMES), x, rtol=1e-12, atol=1e-15)
    assert python_diverges(x, U0, bad, P)
    before = seg.get_all()
    assert all(map(math.isfinite, before))
    if version == 2:
        fails(seg, lambda: seg.step(t, bad), "fmi2DoStep: RK4 substep ", " exceeds the stability limit ")
    else:  # the raw call, to see the output arguments of the failed step
        last, flags = fmi3Float64(-1.0), [fmi3Boolean(True) for _ in range(3)]
        fails(seg, lambda: seg.fmu.fmi3DoStep(seg.fmu.component, t, bad, False, *map(ctypes.byref, flags),
                                              ctypes.byref(last)), "fmi3DoStep: RK4 substep ",
              " exceeds the stability limit ")
        assert last.value == t and not any(f.value for f in flags)
    assert seg.get_all() == before  # NaN != NaN, so this also says "no NaN"
    assert seg.get("time") == [t]
    np.testing.assert_allclose(seg.get(*STATE_NAMES), x, rtol=1e-12, atol=1e-15)


def _extreme_start_value(seg):
    seg.set({"theta_dot": 1e200})  # finite, so accepted; theta_dot^2 overflows in der(theta_dot)
    seg.init()
    return (0.0, 1e200, *X0[2:])


def _after_ok_steps(seg):
    seg.set({"h_max_s": 1.0, "theta": 0.1})  # diverges, but the state stays finite for three steps
    seg.init()
    x = (0.1, *X0[1:])
    for t in range(3):
        seg.step(float(t), 1.0)
        x = rk4_step(x, U0, 1.0, Parameters(h_max_s=1.0))
    return x


@pytest.mark.parametrize("how", [_extreme_start_value, _after_ok_steps], ids=["start-value", "after-ok-steps"])
def test_no_nonfinite_value_is_read_with_ok_status(new, how):
    seg = new()
    seg.instantiate()
    try:
        x = how(seg)
        values = seg.get_all()
    except FMICallException:
        return  # refusing is fine; returning NaN with status OK is not
    assert all(map(math.isfinite, x))
    assert not all(map(math.isfinite, segment_math.derivatives(*x, *U0, Parameters())))  # so the FMU must object
    assert all(map(math.isfinite, values)), [VARIABLES[i].name for i, v in enumerate(values) if not math.isfinite(v)]


# ----------------------------------------------------------------- Model Exchange

ME_STATES = [  # (theta, theta_dot, p_1, p_2, p_3), (p_cmd_1, p_cmd_2, p_cmd_3, obstacle_present)
    (X0, U0),
    ((1e-4, 0.0, 1.0, 1.0, 1.0), U0),  # the Taylor branches of sinc and the smooth sign
    ((0.3, -2.0, 5.0, 0.5, 12.0), (3.0, 0.0, 30.0, 0.0)),  # p_cmd_3 above p_max_psi
    ((-0.7, 1.5, 0.0, 25.0, 2.0), (0.0, 10.0, 2.0, 0.0)),
    ((0.25, 0.5, 1.0, 1.0, 1.0), (1.0, 1.0, 1.0, 1.0)),  # past obstacle_deg = 10 deg with the plate in place
    ((2.5, -8.0, 3.0, 7.0, 11.0), (4.0, 4.0, 4.0, 1.0)),
]
CUSTOM = {"L": 0.25, "m_tip": 0.06, "l_rect": 0.05, "k": 1.1, "d": 0.3, "psi": 0.3, "gravity_angle_deg": 180.0,
          "obstacle_deg": -5.0, "contact_stiffness": 500.0, "tau_reg_s": 0.05, "p_max_psi": 20.0, "theta_s": 0.05}


@pytest.mark.parametrize("changes", [{}, CUSTOM], ids=["defaults", "custom"])
def test_me_derivatives_match_python_model(new, changes):
    P = Parameters().replace(**changes)
    seg = new("me")
    seg.instantiate()
    seg.set(changes)  # nothing for the defaults: the FMU's start values must be Parameters()'s
    seg.init()
    seg.to_continuous()
    for t, (x, u) in enumerate(ME_STATES):
        x = (*x[:5], *RELAXED)
        seg.fmu.setTime(0.1 * t)
        seg.set(dict(zip(INPUT_NAMES, u)))
        seg.set_states(x)
        want = segment_math.derivatives(*x, *u, P)
        np.testing.assert_allclose(seg.derivatives(), want, rtol=1e-10, atol=1e-9, err_msg=f"x={x} u={u}")
        np.testing.assert_allclose(seg.get(*(f"der({n})" for n in STATE_NAMES)), want, rtol=1e-10, atol=1e-9)


def _me_do_step(seg):
    f, c = (seg.fmu.dll.fmi2DoStep, ctypes.c_int) if seg.version == 2 else (seg.fmu.dll.fmi3DoStep, ctypes.c_bool)
    f.restype = ctypes.c_int
    rest = [] if seg.version == 2 else [None] * 4
    return f(ctypes.c_void_p(seg.fmu.component), ctypes.c_double(0.0), ctypes.c_double(0.1), c(True), *rest)


ME_BAD = [  # id, in continuous-time mode?, the refused call, message fragment
    ("state-nan", True, lambda s: s.set_states((0.0, 0.0, NAN, 1.0, 1.0, *RELAXED)),
     "SetContinuousStates: state 'p_1_psi' (vr 3) = nan is not finite"),
    ("state-inf", True, lambda s: s.set_states((INF, 0.0, 1.0, 1.0, 1.0, *RELAXED)),
     "SetContinuousStates: state 'theta' (vr 1) = inf is not finite"),
    ("state-count", True, lambda s: s.set_states(X0[:-1]),
     f"called with {len(X0) - 1} elements, the FMU has {len(X0)}"),
    ("time-inf", True, lambda s: s.fmu.setTime(INF), "SetTime: time = inf is not finite"),
    ("input-nan", True, lambda s: s.set({"p_cmd_3_psi": NAN}), "$SET: 'p_cmd_3_psi' (vr 8) = nan is not finite"),
    ("parameter-after-init", True, lambda s: s.set({"d": 1.0}),
     "'d' (vr 21) can only be set before initialization ends, not in state ContinuousTimeMode"),
    ("states-in-EventMode", False, lambda s: s.set_states(X0), "SetContinuousStates: not allowed in state EventMode"),
    ("doStep-on-ME", False, _me_do_step, "${F}DoStep: not allowed in state EventMode"),
]


@pytest.mark.parametrize("continuous, call, message", [pytest.param(*c[1:], id=c[0]) for c in ME_BAD])
def test_me_bad_inputs(new, continuous, call, message):
    seg = new("me")
    seg.instantiate()
    seg.init()
    if continuous:
        seg.to_continuous()
    fails(seg, lambda: call(seg), message)


def test_me_nonfinite_derivative_is_an_error(new):
    x = (0.0, 1e200, 1.0, 1.0, 1.0, *RELAXED)  # finite, but theta_dot^2 overflows
    assert not all(map(math.isfinite, segment_math.derivatives(*x, *U0, Parameters())))
    seg = new("me")
    seg.instantiate()
    seg.init()
    seg.to_continuous()
    seg.set_states(x)
    fails(seg, seg.derivatives, "'der(theta_dot)' (vr 34) = ", " at t=0 is not finite")


# ----------------------------------------------------------------- physical parameters, RK4 limit

from softseg.errors import SoftsegError  # noqa: E402
from softseg.plant_fmu.limits import PHYSICAL  # noqa: E402


@pytest.mark.parametrize("name, why", PHYSICAL, ids=[n for n, _ in PHYSICAL])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_physical_parameters_are_refused_by_the_fmu_and_by_parameters(new, name, why, value):
    # 0 passed the table's ">= 0" and is refused by the physical check; -1 may be refused by either
    message = f"parameter '{name}' = {value:.17g} must be > 0 ({why})" if value == 0 else \
        f"parameter '{name}' = {value:.17g} must be >"
    seg = new()
    seg.instantiate()
    seg.set({name: value})
    seg.enter()
    fails(seg, seg.fmu.exitInitializationMode, f"${{F}}ExitInitializationMode: {message}")
    with pytest.raises(SoftsegError, match=re.escape(message).replace(re.escape(" = -1 "), r" = -1(\.0)? ")):
        Parameters(**{name: value})
    # a small positive value is physical: both accept it
    small = 1e-3 * getattr(Parameters(), name)
    Parameters(**{name: small})
    ok = new()
    ok.instantiate()
    ok.set({name: small, "h_max_s": 1e-6})
    ok.init()


def _rk4_radius(phi: float) -> float:
    """Smallest r > 0 with |R(r e^{i phi})| = 1, R the RK4 polynomial: roots of |R|^2 - 1, a polynomial in r."""
    e = np.exp(1j * phi)
    coeffs = [e**k / math.factorial(k) for k in range(5)]           # R(z) = sum c_k z^k, z = r e^{i phi}
    # |R|^2 = sum_{j,k} c_j conj(c_k) r^{j+k}: a real polynomial of degree 8 in r
    poly = np.zeros(9)
    for j in range(5):
        for k in range(5):
            poly[j + k] += (coeffs[j] * np.conj(coeffs[k])).real
    poly[0] -= 1.0
    low = next(k for k in range(1, 9) if abs(poly[k]) > 1e-12)     # r = 0 is a root of multiplicity low
    roots = np.roots(poly[low:][::-1])
    real = sorted(r.real for r in roots if abs(r.imag) < 1e-7 * max(1.0, abs(r)) and r.real > 0)
    return real[0]


def _hand_limit(P) -> float:
    """RK4 limit of the plant pressed on the plate: M theta'' + D theta' + K theta = 0 at theta_o.

    K = k + k_c |J|^2, D = d + d_c |J|^2 with J the tip's velocity per rad at theta_o (the plate's normal is
    along it), M = M(theta_o); gravity is off in the cases below (g = 0).  The eigenvalues go through the
    ray boundary of the RK4 region.
    """
    th = math.radians(P.obstacle_deg)
    J2 = sum(c * c for c in segment_math.tip_jacobian(th, P))
    M = segment_math.mass(th, P)
    K, D = P.k + P.contact_stiffness * J2, P.d + P.contact_damping * J2
    lams = np.roots([M, D, K])
    return min(_rk4_radius(math.atan2(lam.imag, lam.real)) / abs(lam) for lam in lams)


def test_rk4_region_radius_matches_the_closed_forms():
    assert _rk4_radius(math.pi) == pytest.approx(2.785293563405282, rel=1e-12)   # real axis
    assert _rk4_radius(math.pi / 2) == pytest.approx(2 * math.sqrt(2), rel=1e-9)  # |R(iy)|^2 = 1 - y^6/72 + y^8/576


@pytest.mark.parametrize("changes", [
    {"d": 0.0, "contact_damping": 0.0, "g": 0.0, "contact_stiffness": 1e9},   # the issue's probe, undamped
    {"g": 0.0, "contact_stiffness": 1e6},                                     # damped, complex pair
    {"g": 0.0, "contact_stiffness": 1e9, "contact_damping": 5e3},             # strongly damped by the plate
], ids=["undamped-1e9", "damped-1e6", "plate-damped"])
def test_substep_beyond_the_rk4_stability_limit_is_refused(new, changes):
    P = Parameters().replace(**changes)
    h_star = _hand_limit(P)
    if changes["contact_stiffness"] == 1e9 and changes.get("d") == 0.0:
        th = math.radians(P.obstacle_deg)
        omega = math.sqrt((P.k + P.contact_stiffness * sum(c * c for c in segment_math.tip_jacobian(th, P)))
                          / segment_math.mass(th, P))
        assert h_star == pytest.approx(2 * math.sqrt(2) / omega, rel=1e-9)
    for factor, accepted in ((0.99, True), (1.01, False)):
        h = factor * h_star
        seg = new()
        seg.instantiate()
        seg.set({**changes, "h_max_s": h})
        seg.init()
        if accepted:
            seg.step(0.0, h)
            assert seg.get("time") == [h]
        else:
            fails(seg, lambda s=seg, h=h: s.step(0.0, h), "${F}DoStep: RK4 substep ", " exceeds the stability limit ",
                  "in contact with the plate", "lower h_max_s")
            # a communication step split into stable substeps is fine: the limit is on the substep
            seg2 = new()
            seg2.instantiate()
            seg2.set({**changes, "h_max_s": 0.5 * h_star})
            seg2.init()
            seg2.step(0.0, h)


def test_default_plant_is_well_inside_the_limit():
    """1 ms against ~2.4 ms: the free mode at d/M(0) limits (docs/model.md)."""
    P = Parameters()
    M0 = segment_math.mass(0.0, P)
    free = 2.785293563405282 / max(abs(lam) for lam in np.roots([M0, P.d, P.k]))
    assert P.h_max_s < min(free, _hand_limit(P.replace(g=0.0)))


# ----------------------------------------------------------------- obstacle_present, a Boolean input

def _bools(seg):
    return seg.fmu.getBoolean, seg.fmu.setBoolean   # fmpy's wrappers of fmi2/fmi3 Get/SetBoolean


def test_obstacle_present_is_a_boolean_in_the_model_description(new):
    seg = new()
    v = next(x for x in seg.md.modelVariables if x.name == "obstacle_present")
    assert (v.type, v.causality, v.variability, v.start) == ("Boolean", "input", "discrete", "false")
    assert v.valueReference == VR["obstacle_present"]


def test_set_boolean_moves_the_plate_in_and_out(new):
    """setBoolean(true) puts the plate in place: beyond obstacle_deg the tip is pushed back (tau_ext < 0 for a
    bend above the plate, eq 4's penalty); false takes it away (no contact torque) -- the physics, not a flag."""
    seg = new()
    seg.instantiate()
    seg.enter()     # FMI 2 reads no value before initialization mode
    get_b, set_b = _bools(seg)
    assert get_b([VR["obstacle_present"]]) in ([False], [0])        # the declared start
    theta = math.radians(START["obstacle_deg"] + 2.0)               # 2 deg into the plate
    seg.set({"theta": theta})
    set_b([VR["obstacle_present"]], [True])
    seg.fmu.exitInitializationMode()
    assert bool(get_b([VR["obstacle_present"]])[0]) is True and seg.get("obstacle_present") == [1.0]
    tau_in, contact_in = seg.get("tau_ext", "in_contact")
    assert tau_in < 0.0 and contact_in == 1.0
    set_b([VR["obstacle_present"]], [False])
    tau_out, contact_out = seg.get("tau_ext", "in_contact")
    assert tau_out == 0.0 and contact_out == 0.0
    assert bool(get_b([VR["obstacle_present"]])[0]) is False


def test_boolean_access_is_checked(new):
    seg = new()
    seg.instantiate()
    get_b, set_b = _bools(seg)
    fails(seg, lambda: set_b([VR["p_cmd_1_psi"]], [True]), "${F}SetBoolean: 'p_cmd_1_psi'", "is not of type Boolean")
    seg2 = new()
    seg2.instantiate()
    # softseg's own driver writes every input as a Real in one call: 0 and 1 only, nothing stored otherwise
    seg2.set({"obstacle_present": 1.0})
    fails(seg2, lambda: seg2.set({"p_cmd_1_psi": 4.0, "obstacle_present": 0.5}),
          "$SET: 'obstacle_present' (vr 9) is a Boolean: 0.5 is neither 0 nor 1")
    assert seg2.get("obstacle_present", "p_cmd_1_psi") == [1.0, START["p_cmd_1_psi"]]


def test_issue_probe_contact_stiffness_1e9_is_refused_not_nonsense(new):
    """Before: |theta_dot| = 1480 rad/s with status OK (RK4 at 1 ms on a 22 µs mode)."""
    seg = new()
    seg.instantiate()
    seg.set({"contact_stiffness": 1e9, "theta": 0.2, "obstacle_present": 1.0})
    seg.init()
    fails(seg, lambda: seg.step(0.0, 0.01), "${F}DoStep: RK4 substep 0.001 s", "exceeds the stability limit",
          "in contact with the plate")
