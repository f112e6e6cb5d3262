"""The low-level Pi's program: link commands in, DACs out, pressures read, at a fixed rate.

Each period of :class:`~softseg.realtime.scheduler.FixedRateLoop` drains the link, chooses the target (the
newest valid command, or ``p_safe_psi`` in the states ``wait``, ``watchdog``, ``safe_request`` and ``flood``),
slew-limits and clamps it, writes the DACs, reads the monitors and logs one telemetry row; non-finite values
and I2C faults latch the safe output.  The period, the states and the faults: docs/rig.md, "The low level's
period and states"; the safety table: "Safety behaviour".
"""

from __future__ import annotations

import math
import os
import re
import signal
import threading
import time
from typing import Any

from softseg.errors import SoftsegError
from softseg.files import MAX_TOML_BYTES, parse_toml, read_text, read_toml
from softseg.realtime.columns import LOW_COLUMNS
from softseg.realtime.i2c import I2CFault, LowLevelIO
from softseg.realtime.link import CommandReceiver, ReportSender, load_key
from softseg.realtime.remote_bus import RemoteBus
from softseg.realtime.rigconfig import rig_config_from_dict
from softseg.realtime.scheduler import FixedRateLoop, try_realtime
from softseg.realtime.status import StatusReporter, bundle_of, controller_sha256, window_stats
from softseg.realtime.telemetry import TelemetryWriter

__all__ = ["LOW_COLUMNS", "LowLevel", "run_low", "STATES", "open_bus", "power_down_from_raw", "write_safe_output"]

STATES = ("wait", "run", "watchdog", "safe_request", "flood", "fault_nonfinite", "fault_i2c")
# LOW_COLUMNS (softseg.realtime.columns.LOW): the telemetry columns after t_s, p_1..3_psi (measured), theta_deg
# (not known here: NaN).


#: Consecutive polls that hit the link's bounds before the low level calls it a flood (state ``flood``).
FLOOD_POLLS = 2


def _finite3(p) -> bool:
    return len(p) == 3 and all(isinstance(x, int | float) and math.isfinite(x) for x in p)


class LowLevel:
    """The per-period logic (no sockets of its own): testable with fakes.

    ``receiver`` has ``poll(timeout_s)`` and ``latest()`` like CommandReceiver;
    ``io`` has ``set_pressures``, ``read_pressures`` and ``safe``.
    """

    def __init__(self, config, io, receiver, *, clock=time.monotonic, telemetry=None, not_before: float | None = None,
                 reporter=None):
        s = config.safety
        # commands sent before this program started (sender's time.time() < not_before) are never used: a
        # datagram recorded before a restart cannot be replayed to the new process, whatever its age
        self.not_before = not_before
        self.before_start = 0
        # reporter: a link.ReportSender (send_report) to the high level, once per period; None = no reports
        self.reporter = reporter
        self.report_errors = 0
        self.io, self.rx, self.clock, self.tel = io, receiver, clock, telemetry
        self.rate_hz = config.low.rate_hz
        self.dt = 1.0 / self.rate_hz
        self.p_max = min(s.p_max_psi, config.calibration.p_max_psi)
        self.p_safe = min(s.p_safe_psi, self.p_max)
        self.watchdog_s = s.watchdog_ms / 1e3
        self.flood_hold_s = config.link.flood_hold_ms / 1e3
        self._flood_until = -math.inf      # local clock until which a flooded link keeps the safe output
        self._saturated_polls = 0          # consecutive polls that hit the receiver's bounds
        self.step_run = s.slew_psi_s * self.dt
        self.step_safe = s.safe_slew_psi_s * self.dt
        self.out = [self.p_safe] * 3
        self.measured = (math.nan,) * 3
        self.state = "wait"
        self.latched: str | None = None
        self.last_seq = -1
        self._last_valid = None            # local clock of the last valid command
        self._last_target = (self.p_safe,) * 3
        self.counts = dict.fromkeys(STATES, 0)
        self.t0 = clock()
        self.t_safe_reached: float | None = None   # first time at the safe output after leaving "run"
        self.stopped_by: str | None = None

    def _choose(self, now):
        latest = self.rx.latest()
        if latest is not None:
            cmd = latest[0]
            if self.not_before is not None and cmd.send_time < self.not_before:
                if cmd.seq != self.last_seq:
                    self.before_start += 1
                    self.last_seq = cmd.seq
            elif cmd.seq != self.last_seq:
                self.last_seq = cmd.seq
                self._cmd = cmd
                self._last_valid = now
        if getattr(self.rx, "nonfinite", None) is not None:   # an authenticated NaN: the sender is broken
            self.latched = "fault_nonfinite"
            return self.latched, (self.p_safe,) * 3, math.nan
        # two flooded polls in a row: one alone is what a single stall of this loop leaves in the queue
        self._saturated_polls = self._saturated_polls + 1 if getattr(self.rx, "saturated", False) else 0
        if self._saturated_polls >= FLOOD_POLLS:
            self._flood_until = now + self.flood_hold_s
        if self._last_valid is None:
            return "wait", (self.p_safe,) * 3, math.nan
        age = now - self._last_valid
        cmd = self._cmd
        if not _finite3(cmd.pressures_psi):
            self.latched = "fault_nonfinite"
            return self.latched, (self.p_safe,) * 3, age
        if now < self._flood_until:
            # a flood: the newest command may be behind what was not read; following the commands that do
            # get through would swing the output between them and the watchdog's ramp.  Safe, and stay.
            return "flood", (self.p_safe,) * 3, age
        if age > self.watchdog_s:
            return "watchdog", (self.p_safe,) * 3, age
        if cmd.safe_requested:
            return "safe_request", (self.p_safe,) * 3, age
        return "run", tuple(cmd.pressures_psi), age

    def step(self, k: int = 0) -> None:
        t_exec0 = time.perf_counter()
        self.rx.poll(0.0)
        now = self.clock()
        if self.latched:
            state, target, age = self.latched, (self.p_safe,) * 3, math.nan
        else:
            state, target, age = self._choose(now)
        if state == "run":
            lim = self.step_run
        else:
            lim = self.step_safe
        if self.latched:
            out = [self.p_safe] * 3  # at once, no ramp (a latched fault, a NaN command included)
        else:
            out = []
            for o, tg in zip(self.out, target):
                d = tg - o
                o = o + (lim if d > lim else (-lim if d < -lim else d))
                out.append(min(max(o, 0.0), self.p_max))
        if not _finite3(out):
            self.latched = state = "fault_nonfinite"
            out = [self.p_safe] * 3
        self.out = out
        self.io.set_pressures(out)
        meas = self.io.read_pressures()
        if not _finite3(meas) and not self.latched:
            self.latched = state = "fault_nonfinite"
            self.out = [self.p_safe] * 3
            self.io.set_pressures(self.out)
        self.measured = meas
        self.state = state
        self.counts[state] += 1
        if state != "run" and self.t_safe_reached is None and all(abs(o - self.p_safe) < 1e-9 for o in self.out) \
                and self.counts["run"]:
            self.t_safe_reached = now
        elif state == "run":
            self.t_safe_reached = None
        if self.tel is not None:
            self.tel.log((now - self.t0, *meas, math.nan, *out, *target, state, self.last_seq,
                          age * 1e3, (time.perf_counter() - t_exec0) * 1e6))
        if self.reporter is not None:
            self._report(state, meas, age)

    def _report(self, state, meas, age_s) -> None:
        """Tell the high level what was measured and which command was applied (a lost report is counted)."""
        try:
            p = tuple(float(x) for x in meas) if len(meas) == 3 else (math.nan,) * 3
            self.reporter.send_report(state, max(self.last_seq, 0), p, age_s * 1e3)
        except (OSError, ValueError, TypeError):
            self.report_errors += 1

    def on_i2c_fault(self, fault: I2CFault) -> None:
        """A transaction still failing after its retries: latch ``fault_i2c``; the caller stops the loop."""
        self.state = self.latched = "fault_i2c"
        self.counts["fault_i2c"] += 1
        self.stopped_by = "i2c_fault"

    def safe_output(self, power_down: bool = False) -> None:
        """Write the safe output; bounded retries of the whole write (an error burst may still be on)."""
        self.out = [self.p_safe] * 3
        last = None
        for _ in range(5):
            try:
                self.io.safe(self.p_safe, power_down=power_down)
                return
            except I2CFault as e:
                last = e
                getattr(self.io, "sleep", time.sleep)(0.002)
        if last is not None:
            raise last


def _release_bus(io: LowLevelIO, bus) -> None:
    """The safe output is written (or cannot be): no more writes from ``io`` (atexit included), bus closed."""
    io.closed = True
    try:
        bus.close()
    except OSError:
        pass


def open_bus(config):
    """The rig's bus: ``smbus2.SMBus([i2c] bus)``, or the virtual rig's bus server with ``[i2c] virtual_bus``."""
    if config.i2c.virtual_bus:
        return RemoteBus(config.i2c.virtual_bus)
    from smbus2 import SMBus

    return SMBus(config.i2c.bus)


def write_safe_output(config, bus=None) -> int:
    """Write the safe output to the three DACs once (the services' stop action); returns the DAC code.

    ``p_safe_psi``, or the MCP4725 power-down with ``power_down_on_exit``.  Meant for after the low level
    stopped, crashed or was killed: the MCP4725 keeps its last output otherwise.  Raises I2CFault if a
    DAC could not be written after the retries (all three are tried).
    """
    bus = bus if bus is not None else open_bus(config)
    io = LowLevelIO(bus, config.calibration, attempts=config.i2c.attempts, p_safe_psi=config.safety.p_safe_psi,
                    register_atexit=False)
    power_down = config.safety.power_down_on_exit
    try:
        io.safe(config.safety.p_safe_psi, power_down=power_down)
    finally:
        _release_bus(io, bus)
    return 0 if power_down else config.calibration.dac_code(min(config.safety.p_safe_psi, config.safety.p_max_psi))


def _first_safe_output(config, io: LowLevelIO, bus) -> None:
    """Start from the safe output; a bus that does not take it is a one-line SoftsegError (nothing started)."""
    try:
        io.safe(config.safety.p_safe_psi)
    except I2CFault as e:
        _release_bus(io, bus)
        where = f"i2c.virtual_bus {config.i2c.virtual_bus}" if config.i2c.virtual_bus else f"i2c.bus {config.i2c.bus}"
        raise SoftsegError(f"{config.source}: the I2C bus ({where}) does not take the safe output: {e}; "
                           "the low level did not start") from None


#: The keys the MCP4725 power-down needs: where the DACs are ([i2c] and three of [i2c.calibration]).
_WHERE_I2C = ("bus", "virtual_bus", "attempts")
_WHERE_DACS = ("mux_address", "dac_address", "dac_channels")
# a stand-in calibration: power-down writes code 0 whatever the volts; only the addresses are used
_STAND_IN = {"p_max_psi": 1.0, "dac_vref_v": 3.3, "opamp_gain": 1.0, "reg_volts_per_psi": 1.0, "reg_offset_v": 0.0,
             "monitor_psi_per_volt": 1.0, "monitor_offset_v": 0.0}
_SECTION = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\s\"']+?)\s*\]\s*(?:#.*)?$", re.M)


def _i2c_tables(path) -> dict:
    """rig.toml's ``[i2c]`` and ``[i2c.calibration]`` tables, from whatever the file holds.

    The whole file first (numbers not checked: the keys used are checked one by one); when it does not
    parse (a 5000-deep array in another table, a stray quote), the text of those two tables alone; when
    the file cannot be read at all, nothing.
    """
    try:
        return read_toml(path, "rig configuration", finite=False)
    except SoftsegError:
        pass
    try:
        text = read_text(path, "rig configuration", MAX_TOML_BYTES)
    except SoftsegError:
        return {}
    heads = list(_SECTION.finditer(text))
    parts = [text[m.start():(heads[i + 1].start() if i + 1 < len(heads) else len(text))]
             for i, m in enumerate(heads) if m.group(1).replace(" ", "") in ("i2c", "i2c.calibration")]
    try:
        return parse_toml("\n".join(parts), str(path), "rig configuration", finite=False)
    except SoftsegError:
        return {}


def power_down_from_raw(path) -> str:
    """The last resort of ``softseg rig safe`` when rig.toml does not load: MCP4725 power-down on the 3 DACs.

    The power-down (mode 01: 1 kohm to ground, 0 V: the regulators vent) needs only where the DACs are:
    ``[i2c] bus`` / ``virtual_bus`` / ``attempts`` and the calibration's ``mux_address``, ``dac_address``
    and ``dac_channels``, read from whatever the file holds (:func:`_i2c_tables`: a file that does not parse
    still gives its ``[i2c]`` tables), each checked as in a full load, defaults where absent.  A bad one
    means the DACs' place is unknown: nothing is written.  Returns a sentence for the error message: what
    was written, or why nothing could be.
    """
    raw = _i2c_tables(path)
    i2c: dict = raw["i2c"] if isinstance(raw.get("i2c"), dict) else {}
    cal: dict = i2c["calibration"] if isinstance(i2c.get("calibration"), dict) else {}
    where = {k: cal[k] for k in _WHERE_DACS if k in cal}
    try:
        minimal = rig_config_from_dict({"i2c": {**{k: i2c[k] for k in _WHERE_I2C if k in i2c},
                                                "calibration": {**_STAND_IN, **where}},
                                        "safety": {"p_max_psi": 1.0}}, str(path))
    except SoftsegError:   # the same error the full load named (or the file is unreadable)
        return "the DACs cannot be addressed from it either: nothing was written"
    try:
        bus = open_bus(minimal)
    except (OSError, ImportError) as e:
        return f"the bus cannot be opened ({e}): nothing was written"
    io = LowLevelIO(bus, minimal.calibration, attempts=minimal.i2c.attempts, register_atexit=False)
    try:
        io.safe(power_down=True)
    except I2CFault as e:
        return f"the MCP4725 power-down failed too: {e}"
    finally:
        _release_bus(io, bus)
    return "wrote the MCP4725 power-down (0 V: the regulators vent) to the three DACs instead"


def run_low(config, bus=None, stop: threading.Event | None = None, *, receiver=None, key: bytes | None = None,
            telemetry_path=None, n_periods: int | None = None, io_sleep=time.sleep, realtime: bool = True,
            handle_signals: bool = True, on_ready=None, log=print, status_path=None) -> dict:
    """Run the low-level loop until ``stop``, SIGINT/SIGTERM, an I2C fault or ``n_periods``; returns statistics.

    Parameters
    ----------
    config : RigConfig
    bus : smbus2.SMBus-like, optional
        Default ``smbus2.SMBus(config.i2c.bus)``, or with ``[i2c] virtual_bus`` the virtual rig's bus
        server (:class:`~softseg.realtime.remote_bus.RemoteBus`); tests pass an emulated bus.
    receiver : CommandReceiver-like, optional
        Default: bound to ``config.low.bind:command_port`` with the key of ``config.link.key_file``.
    telemetry_path : path, "" for none, optional
        Default ``config.telemetry.low``.
    on_ready : callable, optional
        Called with the receiver once the loop is about to start (tests, virtual rig).
    status_path : path, optional
        Status file (:mod:`softseg.realtime.status`) rewritten every second: state, link counters,
        the first and the last second of loop timing.
    """
    stop = stop or threading.Event()
    started_unix = time.time()   # commands sent before this are refused (replay across a restart)
    msgs = []
    if realtime:
        cpu = config.low.cpu if config.low.cpu >= 0 else None
        msgs = try_realtime(config.low.rt_priority, cpu)
        for m in msgs:
            log(f"softseg rig low: {m}")
    if receiver is None:
        key = key if key is not None else load_key(config.link.key_file)
        receiver = CommandReceiver(key, (config.low.bind, config.low.command_port),
                                   max_age_s=config.link.max_age_ms / 1e3,
                                   future_tolerance_s=config.link.future_tolerance_ms / 1e3,
                                   max_drain=config.link.max_drain, max_mac=config.link.max_mac)
    io = None
    try:
        bus = bus if bus is not None else open_bus(config)
        io = LowLevelIO(bus, config.calibration, attempts=config.i2c.attempts, p_safe_psi=config.safety.p_safe_psi,
                        sleep=io_sleep, register_atexit=True)
        _first_safe_output(config, io, bus)   # before any file is made: a dead bus leaves nothing behind
        tel = None
        path = config.telemetry_path("low") if telemetry_path is None else telemetry_path
        if path:
            path = __import__("pathlib").Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            tel = TelemetryWriter(path, LOW_COLUMNS, flush_interval_s=config.telemetry.flush_interval_s,
                                  fsync_interval_s=config.telemetry.fsync_interval_s)
    except BaseException:
        if io is not None and not io.closed:
            _release_bus(io, bus)       # the safe output was written by _first_safe_output
        if hasattr(receiver, "close"):
            receiver.close()
        raise
    report_tx = None
    if config.high.report_port and key is not None:   # own receiver: key loaded above; a fake receiver: no reports

        report_tx = ReportSender(key, (config.high.host, config.high.report_port))
    low = LowLevel(config, io, receiver, telemetry=tel, not_before=started_unix, reporter=report_tx)
    loop = FixedRateLoop(config.low.rate_hz)
    reporter = _status_reporter(status_path, config, low, loop, receiver, io) if status_path else None
    old = {}
    if handle_signals and threading.current_thread() is threading.main_thread():
        def _on_signal(signum, frame):
            low.stopped_by = signal.Signals(signum).name
            stop.set()
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _on_signal)
    fault = None
    try:
        if reporter is not None:
            reporter.start()
        if on_ready is not None:
            on_ready(receiver)
        try:
            stats = loop.run(low.step, n_periods, stop=stop)
        except I2CFault as e:
            fault = e
            low.on_i2c_fault(e)
            stats = loop.stats()
            log(f"softseg rig low: {e}; going to the safe output and stopping")
    finally:
        try:
            low.safe_output(power_down=config.safety.power_down_on_exit)
            safe_written = True
        except I2CFault as e:
            safe_written = False
            log(f"softseg rig low: could not write the safe output: {e}")
        _release_bus(io, bus)
        for sig, h in old.items():
            signal.signal(sig, h)
        if tel is not None:
            tel.close()
        if receiver is not None and hasattr(receiver, "close"):
            receiver.close()
        if report_tx is not None:
            report_tx.close()
    if low.stopped_by is None:
        low.stopped_by = "stop" if stop.is_set() else "n_periods"
    if reporter is not None:
        reporter.stop(stopped_by=low.stopped_by, safe_written=safe_written)
    return {**stats, "states": low.counts, "final_state": low.state, "stopped_by": low.stopped_by,
            "safe_written": safe_written, "i2c_fault": str(fault) if fault else None, "i2c_retries": io.retries,
            "commands_before_start": low.before_start,
            "link": dict(getattr(receiver, "counters", {})), "realtime_refused": msgs,
            "telemetry": tel.stats() if tel else None, "telemetry_path": str(path) if path else None,
            "report_errors": low.report_errors}


def _status_reporter(path, config, low: LowLevel, loop: FixedRateLoop, receiver, io):
    """The low level's :class:`~softseg.realtime.status.StatusReporter` (first and last second of timing)."""

    period_ns = loop.period_ns
    n_first = max(1, round(config.low.rate_hz))
    seen: dict[str, Any] = {"n": 0, "first": None}
    info = {"program": "low", "pid": os.getpid(), "started_unix": time.time(), "config": config.source,
            "bundle": bundle_of(config.source), "rate_hz": config.low.rate_hz}
    try:   # the low level does not run the controller: its hash only says which release this is
        info["controller_sha256"] = controller_sha256(config.controller.file)
    except SoftsegError as e:
        info["controller_sha256"], info["controller_error"] = None, str(e)

    def snapshot() -> dict:
        n_now, jit, exe = loop.samples(seen["n"])
        last = window_stats(jit, exe, period_ns)
        seen["n"] = n_now
        if seen["first"] is None and n_now >= n_first:
            _, j1, e1 = loop.samples(0, n_first)
            seen["first"] = window_stats(j1, e1, period_ns)
        return {**info, "running": True, "uptime_s": time.time() - info["started_unix"], "state": low.state,
                "latched": low.latched, "states": dict(low.counts), "periods": loop.periods,
                "overruns": loop.overruns, "skipped_periods": loop.skipped, "first_second": seen["first"],
                "last_second": last, "link": dict(getattr(receiver, "counters", {})), "i2c_retries": io.retries}

    return StatusReporter(path, snapshot)
