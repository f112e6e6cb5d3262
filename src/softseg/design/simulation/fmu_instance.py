"""One instance of the segment FMU, driven through fmpy's loader and raw ctypes calls.

Why one module of this size: it is, by rule (tests/test_architecture.py), the only module that drives the FMU
through fmpy's low-level classes and ctypes; all of that FFI is here so that nothing else needs it.

Everything in the design stack that runs the FMU (co-simulation, synthetic identification trials, the Model
Exchange linearisation, the sweep's workers, the virtual rig) goes through :class:`FmuInstance`: loading,
the FMU's messages, initialisation, resets, fast ports (:class:`FmuPort`), one ctypes call per controller
period (:class:`FmuPeriod`) and clean-up are written once.  docs/architecture.md, "One FMU driver", and
docs/performance.md, "One ctypes call per controller period", say how and why.

Examples
--------
>>> import tempfile, pathlib
>>> from softseg.design.simulation.fmu_instance import FmuInstance
>>> from softseg.plant_fmu import Parameters
>>> from softseg.plant_fmu.build import build_fmu
>>> tmp = tempfile.TemporaryDirectory()
>>> fmu = build_fmu(pathlib.Path(tmp.name) / "segment.fmu").path
>>> with FmuInstance(fmu) as inst:
...     inst.initialize(Parameters(), stop_time=2.0)
...     inst.set({"p_cmd_3_psi": 6.0})
...     for k in range(1000):                       # 1 s in 1 ms steps
...         inst.do_step(k * 1e-3, 1e-3)
...     theta, p3 = inst.get(["theta", "p_3_psi"])
>>> round(p3, 4), theta > 0.0          # the regulator's first-order lag: 1 + 5 (1 - e^-10) psi
(5.9998, True)
>>> tmp.cleanup()
"""

from __future__ import annotations

import collections
import ctypes
import itertools
import os
import shutil
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

from softseg import native
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters
from softseg.plant_fmu.build import resolve_fmu
from softseg.plant_fmu.variables import by_name

__all__ = ["FmuInstance", "FmuPort", "FmuPeriod", "CO_SIMULATION", "MODEL_EXCHANGE", "PURE_PYTHON_ENV",
           "pure_python", "period_code"]

CO_SIMULATION = "CoSimulation"
MODEL_EXCHANGE = "ModelExchange"

_STATUS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING")
_CALLBACKS = None                       # one set for the process: fmpy's logger proxy keeps one Python logger
_MESSAGES: dict[bytes, collections.deque] = {}   # instance name -> that instance's recent FMU messages
_INSTANCES = itertools.count()

#: Set to 1 (or any value but "" and "0") to use no compiled helper: the plain-Python paths throughout
#: (read by :func:`softseg.native.pure_python`, re-exported here).
PURE_PYTHON_ENV = native.PURE_PYTHON_ENV
pure_python = native.pure_python


def _collecting_callbacks():
    """fmi2 callbacks whose logger keeps the FMU's messages per instance (fmpy's default prints them).

    fmpy's native proxy (which formats the C varargs) holds a single Python logger for the whole
    process, so there is one callback set, and the logger routes each message by its instance name
    (FMI 2 passes the importer's componentEnvironment, not the instance, as the first argument).
    """
    global _CALLBACKS
    if _CALLBACKS is None:
        from ctypes import byref

        from fmpy import calloc, free
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )
        from fmpy.logging import addLoggerProxy

        def logger(component, instance_name, status, category, message):
            label = _STATUS[status] if 0 <= status < len(_STATUS) else status
            text = f"[{label}] {message.decode('utf-8', 'replace')}"
            box = _MESSAGES.get(instance_name)
            if box is not None:
                box.append(text)
            else:          # another fmpy instance in this process: what fmpy's default logger does
                print(text)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(cb))
        _CALLBACKS = cb
    return _CALLBACKS


def _refuse(why: str):
    def refused(*args):
        raise SoftsegError(why)

    return refused


class FmuPort:
    """A fixed list of FMU variables with preallocated ctypes arrays (made by :meth:`FmuInstance.port`).

    Attributes
    ----------
    names : tuple of str
        The variables, in the order of :attr:`values`.
    vr : ctypes array of c_uint
        Their value references.
    values : ctypes array of c_double
        The buffer :meth:`get` fills and :meth:`write` sends; reused by every call.

    Notes
    -----
    :meth:`get` returns :attr:`values` itself (no copy): read what you need
    before the next call.  The calls go straight to the library's
    fmi2GetReal / fmi2SetReal, whose argument types fmpy's loader has set.
    """

    def __init__(self, owner: FmuInstance, names: Sequence[str]):
        self.names = tuple(names)
        self.vr = (ctypes.c_uint * len(self.names))(*[by_name(n)[0] for n in self.names])
        self.values = (ctypes.c_double * len(self.names))()
        self._bind(owner)

    def _bind(self, owner: FmuInstance) -> None:
        # get and write are closures over the component and the arrays, set on the instance (shadowing the
        # documented methods below): an inner loop then pays no attribute look-up per call, as raw ctypes would
        get_real, set_real, component = owner._get_real, owner._set_real, owner._component
        vr, n, values, names, fail = self.vr, len(self.names), self.values, self.names, owner._fail

        def get():
            status = get_real(component, vr, n, values)
            if status != 0:
                fail("fmi2GetReal", status, names)
            return values

        def write():
            status = set_real(component, vr, n, values)
            if status != 0:
                fail("fmi2SetReal", status, names)

        get.__doc__, write.__doc__ = FmuPort.get.__doc__, FmuPort.write.__doc__
        self.get, self.write = get, write

    def _disable(self, why: str) -> None:
        self.get = self.write = _refuse(why)

    def get(self):
        """fmi2GetReal of the port's variables into :attr:`values`; returns :attr:`values`.

        Raises
        ------
        SoftsegError
            The FMU answered with a status other than OK (with its last message), or the instance is closed.
        """

    def write(self) -> None:
        """fmi2SetReal of :attr:`values` (set them first: ``port.values[i] = x``).

        Raises
        ------
        SoftsegError
            The FMU answered with a status other than OK (with its last message), or the instance is closed.
        """

    def set(self, values: Iterable[float]) -> None:
        """Copy ``values`` (one per name, in order) into :attr:`values` and :meth:`write` them."""
        self.values[:] = values
        self.write()


#: The period helper's C source (package data): one controller period's FMU calls, in the order of
#: FmuPeriod.python_period, in one ctypes call; built by softseg.native into its cache folder on first use.
PERIOD_SOURCE = Path(__file__).resolve().with_name("fmu_period.c")
#: -ffp-contract=off: every float operation a separately rounded IEEE double one, as in Python.
PERIOD_CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")


class _PeriodStruct(ctypes.Structure):
    _fields_ = [("c", ctypes.c_void_p), ("set", ctypes.c_void_p), ("get", ctypes.c_void_p),
                ("step", ctypes.c_void_p),
                ("vr_w", ctypes.c_void_p), ("w", ctypes.c_void_p), ("n_w", ctypes.c_size_t),
                ("vr_m", ctypes.c_void_p), ("m", ctypes.c_void_p), ("n_m", ctypes.c_size_t),
                ("vr_r", ctypes.c_void_p), ("r", ctypes.c_void_p), ("n_r", ctypes.c_size_t),
                ("T", ctypes.c_double), ("frac", ctypes.c_double)]


_PERIOD_LIB: list = []     # [the loaded helper, or None when it cannot be built]


def _period_function():
    """The compiled ``softseg_period`` (ctypes), or None: no compiler, a failed build, or pure Python asked."""
    if pure_python():
        return None
    if not _PERIOD_LIB:
        _PERIOD_LIB.append(_load_period_lib())
    return _PERIOD_LIB[0]


def _load_period_lib():
    try:
        lib = native.build_shared("softseg_period", [PERIOD_SOURCE], cflags=PERIOD_CFLAGS)
    except SoftsegError:     # no compiler, no source (an unusual install), a failed build: the Python calls
        return None
    try:
        fn = ctypes.CDLL(str(lib)).softseg_period
    except OSError:
        return None
    fn.argtypes, fn.restype = (ctypes.POINTER(_PeriodStruct), ctypes.c_double), ctypes.c_int
    return fn


_BY_ADDRESS: dict[int, Callable[[int, float], int]] = {}   # helper address -> its ctypes function (period_code)
_PERIOD_PROTOTYPE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double)


def period_code(function: int, state: int, t: float) -> int:
    """The C period helper at address ``function`` called on the period at address ``state`` from ``t``.

    The call :meth:`FmuPeriod.run` makes, by the addresses :attr:`FmuPeriod.address` and :attr:`FmuPeriod.state`:
    0, or the failure's code for :meth:`FmuPeriod.fail`.  Compiled (softseg.design.simulation.closed_loop cimports
    ``fmu_instance.pxd``), this is a C call through the pointer; here, a ctypes call.
    """
    call = _BY_ADDRESS.get(function)
    if call is None:
        call = _BY_ADDRESS[function] = _PERIOD_PROTOTYPE(function)
    return call(state, t)


class FmuPeriod:
    """One controller period's FMU calls in one call (made by :meth:`FmuInstance.period`).

    A period from ``t`` is: fmi2SetReal of ``write``; then with ``frac > 0``
    fmi2DoStep(t, T - frac), fmi2GetReal of ``mid`` (the values at
    t + T - frac) and fmi2DoStep(t + T - frac, frac), else fmi2DoStep(t, T);
    then fmi2GetReal of ``read`` (the values at t + T).  Set the commands in
    ``write.values`` before, read the results from ``mid.values`` and
    ``read.values`` after.

    Attributes
    ----------
    compiled : bool
        True when the C helper makes the calls (one ctypes call per period),
        False when :meth:`python_period` does (five ctypes calls); the calls
        and so the results are the same.
    address, state : int
        The C helper's address and that of this period's arguments (for
        :func:`period_code`: ``run(t)`` is ``period_code(address, state, t)``,
        then :meth:`fail` of a non-zero code); 0 when not compiled or closed.
    write, mid, read : FmuPort
    """

    def __init__(self, owner: FmuInstance, write: FmuPort, mid: FmuPort, read: FmuPort, T: float, frac: float):
        self.write, self.mid, self.read, self.T, self.frac = write, mid, read, float(T), float(frac)
        self._owner = owner
        self.address = self.state = 0
        fn = _period_function()
        self.compiled = fn is not None
        if fn is None:
            self.run = self._python_closure()
            return
        st = self._struct = _PeriodStruct()
        addr = ctypes.addressof
        fmu = owner._fmu
        dll = fmu.dll
        st.c = owner._component
        st.set, st.get, st.step = (ctypes.cast(getattr(dll, f), ctypes.c_void_p).value
                                   for f in ("fmi2SetReal", "fmi2GetReal", "fmi2DoStep"))
        st.vr_w, st.w, st.n_w = addr(write.vr), addr(write.values), len(write.names)
        st.vr_m, st.m, st.n_m = addr(mid.vr), addr(mid.values), len(mid.names)
        st.vr_r, st.r, st.n_r = addr(read.vr), addr(read.values), len(read.names)
        st.T, st.frac = self.T, self.frac
        ref = ctypes.byref(st)
        self.address, self.state = ctypes.cast(fn, ctypes.c_void_p).value or 0, ctypes.addressof(st)
        fail = self.fail

        def run(t):
            code = fn(ref, t)
            if code:
                fail(code, t)

        run.__doc__ = FmuPeriod.run.__doc__
        self.run = run

    def fail(self, code: int, t: float) -> None:
        """Raise the SoftsegError of the C helper's non-zero ``code`` for the period from ``t`` (see :meth:`run`)."""
        status, stage = code >> 4, code & 15
        if stage in (2, 4):
            t_step = t if stage == 2 else t + self.T - self.frac
            messages = self._owner.messages
            why = f": {messages[-1]}" if messages else " (diverged?)"
            raise SoftsegError(f"the FMU refused the step at t = {t_step:.4f} s{why}")
        function, names = {1: ("fmi2SetReal", self.write.names), 3: ("fmi2GetReal", self.mid.names),
                           5: ("fmi2GetReal", self.read.names)}[stage]
        self._owner._fail(function, status, names)

    def _disable(self, why: str) -> None:
        self.run = _refuse(why)
        self.address = self.state = 0

    def run(self, t: float) -> None:
        """The period from ``t``: set, step(s), get (see the class).

        Raises
        ------
        SoftsegError
            The FMU refused a step ("the FMU refused the step at t = ... s: <its last message>"), or a
            get/set failed, or the instance is closed.
        """

    def python_period(self, t: float) -> None:
        """The same calls as :meth:`run`, made from Python through the ports and ``do_step``."""
        self._owner._check_open()
        self._python_closure()(t)

    def _python_closure(self):
        # the calls bound once (no attribute look-up per period), as the loop made them before the helper
        write, mid_get, read_get, step = self.write.write, self.mid.get, self.read.get, self._owner.do_step
        T, frac = self.T, self.frac

        def python_period(t):
            write()
            if frac > 0.0:
                step(t, T - frac)
                mid_get()
                step(t + T - frac, frac)
            else:
                step(t, T)
            read_get()

        python_period.__doc__ = FmuPeriod.python_period.__doc__
        return python_period


class FmuInstance:
    """One instance of an FMI 2.0 segment FMU (Co-Simulation or Model Exchange).

    Parameters
    ----------
    fmu : path, optional
        The ``.fmu``; built (cached) in the user cache folder (``fmu_cache_dir``) when omitted.
    kind : {"CoSimulation", "ModelExchange"}, optional
        The interface to instantiate (default Co-Simulation).
    name : str, optional
        Prefix of the instance name the FMU's messages are routed by (made
        unique per process with the pid and a counter).
    keep_messages : int, optional
        How many of the FMU's latest messages :attr:`messages` keeps.

    Attributes
    ----------
    fmu_path : Path
        The FMU file.
    model_description : fmpy.model_description.ModelDescription
    model_identifier : str
        The chosen interface's modelIdentifier, from the model description.
    messages : collections.deque of str
        The FMU's latest log messages, ``"[STATUS] text"``, newest last.
    unzip_dir : Path
        The extracted archive (deleted by :meth:`close`).

    Raises
    ------
    SoftsegError
        The FMU is missing, not FMI 2.0, lacks the interface, or cannot be
        instantiated.
    """

    def __init__(self, fmu: str | os.PathLike | None = None, *, kind: str = CO_SIMULATION,
                 name: str = "segment", keep_messages: int = 8):
        import fmpy
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        if kind not in (CO_SIMULATION, MODEL_EXCHANGE):
            raise SoftsegError(f"FmuInstance: kind must be {CO_SIMULATION!r} or {MODEL_EXCHANGE!r}, not {kind!r}")
        self.fmu_path = resolve_fmu(fmu)
        self.kind = kind
        try:
            md = self.model_description = fmpy.read_model_description(str(self.fmu_path))
        except Exception as exc:   # fmpy raises several types for broken XML
            raise SoftsegError(f"{self.fmu_path}: unreadable modelDescription.xml: {' '.join(str(exc).split())}") \
                from None
        interface = md.coSimulation if kind == CO_SIMULATION else md.modelExchange
        if md.fmiVersion != "2.0" or interface is None:
            raise SoftsegError(f"{self.fmu_path}: needs an FMI 2.0 FMU with {kind} (this one is FMI "
                               f"{md.fmiVersion}{'' if interface else ' without it'})")
        self.model_identifier = interface.modelIdentifier
        self.messages: collections.deque[str] = collections.deque(maxlen=keep_messages)
        self.instance_name = f"{name}-{os.getpid()}-{next(_INSTANCES)}"
        self._fmu = None
        self._closed = False
        self.unzip_dir = Path(fmpy.extract(str(self.fmu_path)))
        # a forgotten close() must not leave the folder behind (at garbage collection or exit)
        self._remove_folder = weakref.finalize(self, shutil.rmtree, str(self.unzip_dir), True)
        try:
            cls = FMU2Slave if kind == CO_SIMULATION else FMU2Model
            self._fmu = cls(guid=md.guid, unzipDirectory=str(self.unzip_dir), modelIdentifier=self.model_identifier,
                            instanceName=self.instance_name)
            _MESSAGES[self.instance_name.encode()] = self.messages
            self._fmu.instantiate(callbacks=_collecting_callbacks())
        except Exception as exc:
            self.close()
            raise SoftsegError(f"{self.fmu_path}: cannot instantiate the {kind} FMU: {exc}") from None
        self._state = "instantiated"      # -> "initialized" -> (reset) "instantiated"
        dll = self._fmu.dll
        self._component = self._fmu.component
        self._get_real, self._set_real = dll.fmi2GetReal, dll.fmi2SetReal
        self._ports: weakref.WeakSet[FmuPort | FmuPeriod] = weakref.WeakSet()   # disabled by close()
        if kind == CO_SIMULATION:
            self.do_step = self._bound_do_step(dll.fmi2DoStep)
        else:
            self.n_states = md.numberOfContinuousStates
            self._set_states, self._get_derivatives = dll.fmi2SetContinuousStates, dll.fmi2GetDerivatives
            self._x = (ctypes.c_double * self.n_states)()
            self._dx = (ctypes.c_double * self.n_states)()

    # ---- life cycle ----------------------------------------------------------------------------
    def __enter__(self) -> FmuInstance:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def close(self) -> None:
        """Terminate (if initialised) and free the instance, unload the library, delete the extracted folder.

        Safe to call more than once.
        """
        if self._closed:
            return
        self._closed = True
        fmu, self._fmu = self._fmu, None
        self._component = None
        why = f"{self.fmu_path}: the FMU instance is closed"
        for port in list(getattr(self, "_ports", ())):   # they hold the freed component: refuse, never call it
            port._disable(why)
        if "do_step" in self.__dict__:
            self.do_step = _refuse(why)
        try:
            if fmu is not None and getattr(fmu, "component", None) is not None:
                if getattr(self, "_state", None) == "initialized":
                    try:
                        fmu.terminate()
                    except Exception:  # best effort: a failed instance may refuse; it is freed below
                        pass
                fmu.freeInstance()
        finally:
            _MESSAGES.pop(self.instance_name.encode(), None)
            self._remove_folder()

    def _check_open(self) -> None:
        if self._closed:
            raise SoftsegError(f"{self.fmu_path}: the FMU instance is closed")

    def reset(self) -> None:
        """fmi2Reset: back to the instantiated state (parameters and start values to their defaults)."""
        self._check_open()
        self._call("fmi2Reset", self._fmu.dll.fmi2Reset(self._component))
        self._state = "instantiated"

    def initialize(self, parameters: Parameters | Mapping[str, float] | None = None, stop_time: float | None = None,
                   *, start_time: float = 0.0, start_values: Mapping[str, float] | None = None) -> None:
        """Make the instance ready to run: reset if it ran before, set values, initialise.

        Parameters
        ----------
        parameters : Parameters or dict, optional
            Every field of a :class:`~softseg.plant_fmu.Parameters`, or some
            parameters by name; the FMU's defaults for the rest.
        stop_time : float, optional
            Passed to fmi2SetupExperiment as the stop time [s] (none when
            omitted).  The FMU refuses steps past it, so callers leave a margin.
        start_time : float, optional
            The experiment's start time [s].
        start_values : dict, optional
            Start values of states or inputs by name (set after ``parameters``).

        Notes
        -----
        Model Exchange instances also get the initial event update
        (fmi2NewDiscreteStates) and enter continuous-time mode.
        """
        self._check_open()
        if self._state != "instantiated":
            self.reset()
        values = parameters.as_dict() if isinstance(parameters, Parameters) else dict(parameters or {})
        values.update(start_values or {})
        if values:
            self.set(values)
        f = self._fmu
        self._state = "failed"            # until it is done: the next initialize resets
        try:
            f.setupExperiment(startTime=float(start_time), stopTime=None if stop_time is None else float(stop_time))
            f.enterInitializationMode()
            f.exitInitializationMode()
            if self.kind == MODEL_EXCHANGE:
                f.newDiscreteStates()
                f.enterContinuousTimeMode()
        except Exception as exc:          # fmpy's FMICallException: the FMU's own message says why
            why = f": {self.messages[-1]}" if self.messages else f" ({exc})"
            raise SoftsegError(f"{self.fmu_path}: the FMU refused to initialise{why}") from None
        self._state = "initialized"

    # ---- values by name ----------------------------------------------------------------------------
    def port(self, names: Sequence[str]) -> FmuPort:
        """A fast port for ``names`` (see :class:`FmuPort`); unknown names raise KeyError naming them."""
        self._check_open()
        port = FmuPort(self, names)
        self._ports.add(port)
        return port

    def period(self, write: FmuPort, mid: FmuPort, read: FmuPort, T: float, frac: float = 0.0) -> FmuPeriod:
        """The calls of one controller period of ``T`` [s] as one call (see :class:`FmuPeriod`).

        Made after :meth:`initialize` (it holds the component); valid until :meth:`close`.
        """
        self._check_open()
        period = FmuPeriod(self, write, mid, read, T, frac)
        self._ports.add(period)    # disabled by close() like the ports: it holds the component
        return period

    def set(self, values: Mapping[str, float]) -> None:
        """fmi2SetReal of ``{name: value}`` (not for inner loops: use a :meth:`port`)."""
        self._check_open()
        names = list(values)
        self.port(names).set([float(values[n]) for n in names])

    def get(self, names: Sequence[str]) -> list[float]:
        """fmi2GetReal of ``names``, as a list of floats (not for inner loops: use a :meth:`port`)."""
        self._check_open()
        return list(self.port(names).get())

    # ---- Co-Simulation ----------------------------------------------------------------------------
    def do_step(self, t: float, h: float) -> None:
        """fmi2DoStep from ``t`` over ``h`` [s] (Co-Simulation).

        Raises
        ------
        SoftsegError
            The FMU refused the step (the message carries the FMU's last one), the instance is
            closed, or it is a Model Exchange instance.
        """
        raise SoftsegError(f"{self.fmu_path}: do_step needs a Co-Simulation instance, this one is {self.kind}")

    def _bound_do_step(self, do):
        # a closure set on the instance, shadowing the documented method: no attribute look-up per step
        component, messages = self._component, self.messages

        def do_step(t, h):
            if do(component, t, h, 1) != 0:
                why = f": {messages[-1]}" if messages else " (diverged?)"
                raise SoftsegError(f"the FMU refused the step at t = {t:.4f} s{why}")

        do_step.__doc__ = FmuInstance.do_step.__doc__
        return do_step

    # ---- Model Exchange ----------------------------------------------------------------------------
    def set_continuous_states(self, x: Iterable[float]) -> None:
        """fmi2SetContinuousStates (Model Exchange), in the model description's state order."""
        self._check_open()
        self._x[:] = [float(v) for v in x]
        status = self._set_states(self._component, self._x, self.n_states)
        if status != 0:
            self._fail("fmi2SetContinuousStates", status)

    def get_derivatives(self) -> list[float]:
        """fmi2GetDerivatives (Model Exchange): the state derivatives, in state order."""
        self._check_open()
        status = self._get_derivatives(self._component, self._dx, self.n_states)
        if status != 0:
            self._fail("fmi2GetDerivatives", status)
        return self._dx[:]

    # ---- errors ------------------------------------------------------------------------------------
    def _call(self, function: str, status: int) -> None:
        if status != 0:
            self._fail(function, status)

    def _fail(self, function: str, status: int, names: Sequence[str] = ()):
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        of = f" of {', '.join(names)}" if names else ""
        why = f": {self.messages[-1]}" if self.messages else ""
        raise SoftsegError(f"{function}{of} failed ({label}){why}")
