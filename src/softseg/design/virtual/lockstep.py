"""The lockstep virtual rig: both rig programs and the FMU in one process, on one simulated clock.

The unchanged :class:`~softseg.realtime.highlevel.HighLevel` and :class:`~softseg.realtime.lowlevel.LowLevel`
objects (the per-frame and per-period logic that ``softseg rig high`` and ``softseg rig low`` run on the
Pis) are stepped in a fixed order between FMU steps: every 1/240 s the FMU's outputs set the emulated
ADC inputs and, every second step, a NatNet 4.1 frame of the tip goes to the high level, whose command
travels over an in-memory network (:class:`MemoryNetwork`: seeded loss, delay, reordering, forged and
replayed packets) to the low level's :class:`~softseg.realtime.link.CommandReceiver`; the low level runs
at its own rate, half an FMU step out of phase, on the emulated I2C bus (:class:`RigDevices`).  Nothing
depends on how promptly the machine runs a process: the same seed gives the same trace, to the bit, and
faults can be counted exactly.  The real-time rig with the programs as processes is
:func:`softseg.design.virtual.virtual_rig.run_virtual_rig`; ``docs/rig.md`` compares the two.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass
from pathlib import Path

from softseg.design.simulation.cosim import CoSimulation, plant_parameters
from softseg.design.simulation.scenario import MAX_DURATION_S, PlantOverride, Scenario, load_scenario
from softseg.design.virtual.i2c_emulator import RigDevices, VirtualClock
from softseg.design.virtual.virtual_rig import FMU_RATE_HZ, FRAME_EVERY, prepare_run_folder, rig_result, rig_toml_text
from softseg.errors import SoftsegError
from softseg.files import check_output_dir
from softseg.plant_fmu import Parameters
from softseg.realtime import natnet
from softseg.realtime.excite import (
    EXCITE_SUMMARY,
    Exciter,
    estimator_from,
    read_plan_commands,
    schedule_s,
    select_trials,
)
from softseg.realtime.highlevel import HIGH_COLUMNS, HighLevel, make_controller_from
from softseg.realtime.i2c import I2CFault, LowLevelIO
from softseg.realtime.link import (
    CommandReceiver,
    CommandSender,
    ReportReceiver,
    ReportSender,
    create_key_file,
    load_key,
    pack_command,
)
from softseg.realtime.lowlevel import LOW_COLUMNS, LowLevel
from softseg.realtime.rigconfig import load_rig_config
from softseg.realtime.telemetry import TelemetryWriter

__all__ = ["LinkFaults", "MemoryNetwork", "SimClock", "run_lockstep_excite", "run_lockstep_rig"]

_READ = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi", "tip_x", "tip_y", "tip_z", "in_contact", "tau_ext")
_WRITE = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")
#: The low level's periods fall half an FMU step after the frames (the command of a frame is in the
#: low level's socket by then, as on the rig where it takes ~1 ms).
LOW_PHASE_S = 0.5 / FMU_RATE_HZ
#: After the high level's end (its three FLAG_SAFE commands) the low level runs this long, then stops as on SIGTERM.
LOW_TAIL_S = 0.1
_FORGED_KEY = bytes(range(100, 132))


class SimClock:
    """Simulated seconds since the start (the programs' ``time.monotonic``); :meth:`wall` is their ``time.time``."""

    EPOCH_S = 1_800_000_000.0

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def wall(self) -> float:
        return self.EPOCH_S + self.t


@dataclass(frozen=True)
class LinkFaults:
    """What the in-memory network does to the high level's commands (all seeded).

    ``loss``: fraction dropped; ``inject_every``: after every n-th command, a forged one (a wrong key,
    asking for 25 psi) and a replay of the last delivered packet; ``delay_s`` + a uniform extra delay in
    ``[0, jitter_s)`` per packet (a jitter above the send interval reorders them).
    """

    loss: float = 0.0
    inject_every: int = 0
    delay_s: float = 0.001
    jitter_s: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.loss < 1.0:
            raise SoftsegError(f"link loss = {self.loss!r} must be in [0, 1)")
        if self.inject_every < 0:
            raise SoftsegError(f"link inject_every = {self.inject_every!r} must be >= 0")
        if not (0.0 <= self.delay_s <= 1.0 and 0.0 <= self.jitter_s <= 1.0):
            raise SoftsegError(f"link delay_s = {self.delay_s!r}, jitter_s = {self.jitter_s!r} must be in [0, 1] s")


class MemoryNetwork:
    """The rig network between one CommandSender (``sendto``) and one CommandReceiver (``recv``).

    A datagram is readable once the clock has reached its arrival time; datagrams that arrive at the
    same time are read in the order they were sent.  ``delivered`` lists ``(seq, arrival_s)`` of the
    sender's own packets that were not dropped, in sending order (tests derive the expected receiver
    counters from it).
    """

    def __init__(self, clock: SimClock, faults: LinkFaults = LinkFaults()):
        self.clock, self.faults = clock, faults
        self._rng = random.Random(faults.seed)
        self._queue: list[tuple[float, int, bytes]] = []
        self._order = 0
        self._last_delivered: bytes | None = None
        self.sent = self.forwarded = self.dropped = self.forged = self.replayed = 0
        self.delivered: list[tuple[int, float]] = []

    def _put(self, data: bytes, arrival: float) -> None:
        heapq.heappush(self._queue, (arrival, self._order, data))
        self._order += 1

    def sendto(self, data: bytes, address) -> int:
        f = self.faults
        now = self.clock()
        self.sent += 1
        if f.loss and self._rng.random() < f.loss:
            self.dropped += 1
        else:
            arrival = now + f.delay_s + (self._rng.random() * f.jitter_s if f.jitter_s else 0.0)
            self._put(data, arrival)
            self.forwarded += 1
            self._last_delivered = data
            self.delivered.append((int.from_bytes(data[6:14], "big"), arrival))
        if f.inject_every and self.sent % f.inject_every == 0:
            self._put(pack_command(_FORGED_KEY, 2**62 + self.sent, self.clock.wall(), (25.0, 25.0, 25.0)),
                      now + f.delay_s)
            self.forged += 1
            if self._last_delivered is not None:
                self._put(self._last_delivered, now + f.delay_s)
                self.replayed += 1
        return len(data)

    def recv(self, bufsize: int) -> bytes:
        if not self._queue or self._queue[0][0] > self.clock():
            raise BlockingIOError
        return heapq.heappop(self._queue)[2][:bufsize]

    def close(self) -> None:
        pass

    def counts(self) -> dict:
        return {"forwarded": self.forwarded, "dropped": self.dropped, "forged": self.forged,
                "replayed": self.replayed}


class _MocapWire:
    """What the high level's NatNet client does with a datagram on its data port (version 4.1, no handshake)."""

    version = (4, 1)

    def __init__(self):
        self.frames = self.malformed = self.ignored = 0

    def decode(self, data: bytes) -> natnet.Frame | None:
        try:
            msg_id, _ = natnet.parse_header(data)
            if msg_id != natnet.NAT_FRAMEOFDATA:
                self.ignored += 1
                return None
            frame = natnet.parse_frame(data, self.version)
        except natnet.NatNetError:
            self.malformed += 1
            return None
        self.frames += 1
        return frame


class _Fmu:
    """The co-simulation master's FMU instance, initialised for one run (its fast ports)."""

    def __init__(self, sim: CoSimulation, plant: Parameters, duration_s: float):
        inst = sim.start(plant, duration_s)
        self.read = inst.port(_READ).get
        self._write = inst.port(_WRITE)
        self._do = inst.do_step

    def step(self, t: float, h: float, p_cmd, present: float) -> None:
        w = self._write.values
        w[0], w[1], w[2], w[3] = p_cmd[0], p_cmd[1], p_cmd[2], present
        self._write.write()
        self._do(t, h)


def _link_faults(faults: dict) -> LinkFaults:
    return LinkFaults(loss=float(faults.get("command_loss", 0.0)), inject_every=int(faults.get("inject_every", 0)),
                      delay_s=float(faults.get("link_delay_s", 0.001)),
                      jitter_s=float(faults.get("link_jitter_s", 0.0)), seed=int(faults.get("seed", 0)))


def _timed_events(faults: dict, duration_s: float) -> list[tuple[float, int, str, object]]:
    """NatNet junk (spread evenly over its window) and I2C error bursts, in time order."""
    junk = list(faults.get("natnet_junk") or ())
    t0, t1 = faults.get("natnet_junk_window") or (1.0, max(1.0, duration_s - 1.0))
    events = [(t0 + (t1 - t0) * i / max(1, len(junk)), i, "junk", pkt) for i, pkt in enumerate(junk)]
    events += [(float(t), len(events) + i, "i2c", int(n)) for i, (t, n) in enumerate(faults.get("i2c_bursts") or ())]
    return sorted(events, key=lambda e: (e[0], e[1]))


def run_lockstep_rig(scenario, *, duration_s: float | None = None, out_dir=None, controller: str = "smcwndos",
                     gains=None, fmu=None, sim: CoSimulation | None = None, faults: dict | None = None,
                     safety: dict | None = None, progress=None, params=None, watch=None,
                     speed: float | None = None) -> dict:
    """Run the virtual rig in lockstep (simulated time, one process); the same result as ``run_virtual_rig``.

    Parameters
    ----------
    scenario : Scenario or path or "free"/"object"
    duration_s : float, optional
        Shorter than the scenario's duration (the reference and the plate keep their times).
    out_dir : path, optional
        Where ``trace.csv``, ``metrics.json``, the two programs' telemetry and ``rig.toml`` go
        (default ``./softseg-out/rig/<scenario>``).
    params : path, optional
        The params.toml the gains were designed for: the high level's nominal plant (the FMU's is the
        scenario's).
    faults : dict, optional
        ``command_loss``, ``inject_every``, ``link_delay_s``, ``link_jitter_s``, ``seed`` (the network,
        :class:`LinkFaults`); ``mocap_dropout`` (t0, t1): no frames then; ``kill_high_at_s``: the high
        level stops at that time without a word (as on SIGKILL); ``natnet_junk`` datagrams, spread over
        ``natnet_junk_window`` (default (1, duration - 1)); ``i2c_bursts`` [(t, n)]: the bus's next n calls
        fail from time t.
    watch : WatchPublisher, optional
        The high level's live stream (:mod:`softseg.realtime.watch`, rated on the simulated clock); the low
        level's reports reach it over a second in-memory channel (measured pressures, its state).
    speed : float, optional
        Pace the run at ``speed`` times real time (for a live view); default as fast as it goes.  The
        trace does not depend on it.

    Returns
    -------
    dict
        ``metrics``, ``trace`` and ``metrics_json`` (paths), ``out``, ``low`` and ``high`` (the programs'
        statistics), ``faults`` (what was done and measured, times in simulated seconds), ``result``.
    """
    say = progress or (lambda m: None)
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    dur = float(duration_s if duration_s is not None else sc.duration_s)
    if not 0.0 < dur <= sc.duration_s:
        raise SoftsegError(f"duration {dur:g} s must be > 0 and at most scenario {sc.name!r}'s {sc.duration_s:g} s")
    faults = dict(faults or {})
    link_faults = _link_faults(faults)
    out = prepare_run_folder(out_dir, sc.name, gains, params)
    rig_path = out / "rig.toml"
    # the ports are never opened: the network is in memory
    rig_path.write_text(rig_toml_text(out, low_port=9, mocap_port=9, data_port=9, controller=controller,
                                      gains=str(Path(gains).resolve()) if gains else None, duration_s=dur,
                                      safety=safety, params=str(Path(params).resolve()) if params else None))
    cfg = load_rig_config(rig_path)
    key = load_key(cfg.link.key_file)
    own_sim = sim is None
    sim = sim or CoSimulation(fmu)
    say(f"lockstep virtual rig: {controller} on {sc.name} for {dur:g} s of simulated time")
    try:
        run = _Lockstep(sc, cfg, key, sim, dur, faults, link_faults, out)
        if watch is not None:
            _attach_watch(run, cfg, key, watch)
        run.speed = speed
        run.run()
    finally:
        if own_sim:
            sim.close()
    provenance_extra = {"virtual_rig": "lockstep", "low_level": "lockstep", "frames_sent": run.frames_sent,
                        "bus_requests": len(run.devices.bus.log)}
    return rig_result(sc, controller, dur, run.rows, out, run.plant, sim, run.low_stats, run.high_stats,
                      faults, run.info, provenance_extra)


def _attach_watch(run, cfg, key, watch) -> None:
    """The live stream on the high level, and the low level's reports to it (a second in-memory channel)."""

    run.high.watch = watch
    if watch.reports is None:
        report_net = MemoryNetwork(run.clock)
        run.low.reporter = ReportSender(key, (cfg.high.host, cfg.high.report_port), start_seq=5000,
                                        clock=run.clock.wall, sock=report_net)
        watch.reports = ReportReceiver(key, (cfg.high.bind, cfg.high.report_port),
                                       max_age_s=cfg.link.max_age_ms / 1e3,
                                       future_tolerance_s=cfg.link.future_tolerance_ms / 1e3, clock=run.clock.wall,
                                       sock=report_net)


class _Lockstep:
    """One lockstep run; :meth:`run` fills ``rows``, ``low_stats``, ``high_stats`` and ``info``."""

    def __init__(self, sc, cfg, key, sim, dur, faults, link_faults, out):
        self.sc, self.cfg, self.dur, self.faults, self.out = sc, cfg, dur, faults, out
        self.clock = SimClock()
        self.bus_clock = VirtualClock()       # the ADC's conversion time: advanced by the low level's waits
        self.devices = RigDevices(cfg.calibration, clock=self.bus_clock)
        self.plant = plant_parameters(Parameters(), sc)
        self.fmu = _Fmu(sim, self.plant, dur)
        self.net = MemoryNetwork(self.clock, link_faults)
        self.wire = _MocapWire()
        self.rows: list[tuple] = []
        self.frames_sent = 0
        self.info: dict = {}
        tel = cfg.telemetry
        self.high_tel = TelemetryWriter(out / "high.csv", HIGH_COLUMNS, flush_interval_s=tel.flush_interval_s,
                                        fsync_interval_s=tel.fsync_interval_s)
        self.low_tel = TelemetryWriter(out / "low.csv", LOW_COLUMNS, flush_interval_s=tel.flush_interval_s,
                                       fsync_interval_s=tel.fsync_interval_s)
        ctrl, est = make_controller_from(cfg)
        sender = CommandSender(key, (cfg.low.host, cfg.low.command_port), start_seq=1000, clock=self.clock.wall,
                               sock=self.net)
        self.high = HighLevel(cfg, ctrl, est, sender, self._reference(), clock=self.clock, telemetry=self.high_tel,
                              time_origin=0.0)
        self.receiver = CommandReceiver(key, (cfg.low.bind, cfg.low.command_port),
                                        max_age_s=cfg.link.max_age_ms / 1e3,
                                        future_tolerance_s=cfg.link.future_tolerance_ms / 1e3,
                                        clock=self.clock.wall, sock=self.net)
        self.io = LowLevelIO(self.devices.bus, cfg.calibration, attempts=cfg.i2c.attempts,
                             p_safe_psi=cfg.safety.p_safe_psi, sleep=self.bus_clock.sleep, register_atexit=False)
        self.low = LowLevel(cfg, self.io, self.receiver, clock=self.clock, telemetry=self.low_tel)
        self.safe_code = cfg.calibration.dac_code(min(cfg.safety.p_safe_psi, cfg.safety.p_max_psi))
        self.speed: float | None = None      # real-time factor of the pacing (None: as fast as it goes)

    def _reference(self):
        return self.sc.reference.realtime()

    # ---- the two programs ----------------------------------------------------------------------------
    def _low_periods_until(self, t_end: float) -> None:
        """The low level's periods before ``t_end`` (each at its own simulated time)."""
        while self.low_running and self.t_low < t_end - 1e-12:
            self.clock.t = self.t_low
            self.bus_clock.t = max(self.bus_clock.t, self.t_low)
            try:
                self.low.step(self.j_low)
            except I2CFault as e:
                self.low.on_i2c_fault(e)
                self.low_running = False
                self.info["i2c_fault_at_s"] = self.t_low
                self.low_fault = str(e)
            if (self.t_killed is not None and self.info.get("safe_after_ms") is None
                    and self.devices.dacs_at_code(self.safe_code)):
                self.info["safe_after_ms"] = (self.clock.t - self.t_killed) * 1e3
            self.j_low += 1
            self.t_low = LOW_PHASE_S + self.j_low / self.cfg.low.rate_hz

    def _high_tick(self, k: int, t: float, tip) -> None:
        if not self.high_running:
            return
        dropout = self.faults.get("mocap_dropout")
        if k % FRAME_EVERY == 0 and not (dropout and dropout[0] <= t < dropout[1]):
            rb = natnet.RigidBody(self.cfg.mocap.rigid_body_id, tip, (0.0, 0.0, 0.0, 1.0), 0.0, True)
            frame = self.wire.decode(natnet.build_frame(natnet.Frame(k // FRAME_EVERY, t, [rb]), (4, 1)))
            self.frames_sent += 1
            self.high.on_frame(frame, t)
        else:
            self.high.on_idle(t)

    def _timed_event(self, kind: str, arg) -> None:
        if kind == "junk":
            self.info["natnet_junk_sent"] += 1
            frame = self.wire.decode(arg)
            if frame is not None and self.high_running:
                self.high.on_frame(frame, self.clock.t)
        else:
            self.devices.bus.fail_next(arg)
            self.info["i2c_bursts_done"].append((self.clock.t, arg, len(self.devices.bus.log), self.clock.t))

    # ---- the run -------------------------------------------------------------------------------------
    def run(self) -> None:
        h = 1.0 / FMU_RATE_HZ
        n = int(round(self.dur * FMU_RATE_HZ))
        remove_at = self.sc.obstacle.remove_at_s if self.sc.obstacle else -1.0
        t_kill = self.faults.get("kill_high_at_s")
        events = _timed_events(self.faults, self.dur)
        self.info.update({"natnet_junk_sent": 0, "i2c_bursts_done": []})
        self.high_running, self.low_running = True, True
        self.high_stopped_by = "duration"
        self.t_killed: float | None = None
        self.low_fault: str | None = None
        self.j_low, self.t_low = 0, LOW_PHASE_S
        i_ev = 0
        pace = _Pacer(self.speed)
        try:
            self.io.safe(self.cfg.safety.p_safe_psi)          # the low level starts from the safe output
            for k in range(n + 1):
                t = self.clock.t = k * h
                if k % FRAME_EVERY == 0:
                    pace(t)
                v = self.fmu.read()
                self.devices.set_chamber_pressures(v[2:5])
                p_cmd = self.devices.dac_psi()                 # what the regulators hold during this step
                present = 1.0 if t < remove_at else 0.0
                if k % FRAME_EVERY == 0:
                    self.rows.append((t, v[0], v[2], v[3], v[4], v[8], v[9], present, *p_cmd))
                while i_ev < len(events) and events[i_ev][0] <= t:
                    self._timed_event(events[i_ev][2], events[i_ev][3])
                    i_ev += 1
                if t_kill is not None and self.high_running and t >= t_kill:
                    self.high_running, self.t_killed = False, t
                    self.high_stopped_by = "killed"
                    self.info["killed_at_s"] = t
                self._high_tick(k, t, (v[5], v[6], v[7]))
                self._low_periods_until(t + h)
                if k == n:
                    break
                self.clock.t = t
                self.fmu.step(t, h, p_cmd, present)
            if self.high_running:
                self.clock.t = n * h
                self.high.finish()
                self.high_running = False
            self._low_periods_until(n * h + LOW_TAIL_S)
        finally:
            self._stop_programs()

    def _stop_programs(self) -> None:
        low, cfg = self.low, self.cfg
        if low.stopped_by is None:
            low.stopped_by = "SIGTERM"                        # what the rig's unit stop does
        try:
            low.safe_output(power_down=cfg.safety.power_down_on_exit)
            safe_written = True
        except I2CFault:
            safe_written = False
        self.io.closed = True
        self.high_tel.close()
        self.low_tel.close()
        self.low_stats = {"periods": self.j_low, "states": dict(low.counts), "final_state": low.state,
                          "stopped_by": low.stopped_by, "safe_written": safe_written, "i2c_fault": self.low_fault,
                          "i2c_retries": self.io.retries, "link": dict(self.receiver.counters),
                          "returncode": 1 if self.low_fault else 0, "telemetry": self.low_tel.stats(),
                          "telemetry_path": str(self.out / "low.csv")}
        hl = self.high
        self.high_stats = {"counts": dict(hl.counts), "final_state": hl.state, "t_s": hl.t,
                           "stopped_by": self.high_stopped_by,
                           "natnet": {"frames": self.wire.frames, "malformed": self.wire.malformed,
                                      "ignored": self.wire.ignored},
                           "telemetry_path": str(self.out / "high.csv")}
        self.info["proxy"] = self.net.counts()
        self.info["link_delivered"] = list(self.net.delivered)
        self.info["watchdog_ms"] = cfg.safety.watchdog_ms
        self.info["dacs_at_safe_at_exit"] = self.devices.dacs_at_code(self.safe_code)
        if not math.isfinite(self.high.t):
            raise SoftsegError("lockstep rig: the high level's time is not finite")


class _Pacer:
    """Sleeps so that simulated time ``t`` is reached no sooner than ``t / speed`` of wall time (None: no-op)."""

    def __init__(self, speed: float | None):
        import time

        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise SoftsegError(f"speed {speed!r} must be a finite number > 0")
        self.speed, self._time = speed, time
        self.t0 = time.monotonic()

    def __call__(self, t: float) -> None:
        if self.speed is None:
            return
        wait = self.t0 + t / self.speed - self._time.monotonic()
        if wait > 0:
            self._time.sleep(wait)


# ---------------------------------------------------------------------------------------------------- excite


def run_lockstep_excite(plan_dir, out_dir, *, plant: dict | None = None, trials=None, fmu=None,
                        sim: CoSimulation | None = None, excite: dict | None = None, safety: dict | None = None,
                        faults: dict | None = None, progress=None) -> dict:
    """``softseg rig virtual --excite``: the rig's excite program and low level against the FMU, in lockstep.

    The per-frame logic of ``softseg rig excite`` (:class:`~softseg.realtime.excite.Exciter`) takes the
    place of the high level's controller; the low level reports its measured pressures back over a
    second in-memory channel (:class:`~softseg.realtime.link.ReportSender` /
    :class:`~softseg.realtime.link.ReportReceiver`).  Everything else is :func:`run_lockstep_rig`'s.

    Parameters
    ----------
    plan_dir : path
        A plan folder (``softseg identify --plan``).
    out_dir : path
        The trial files and ``excite.toml`` (what ``softseg identify --data`` reads); the virtual rig's own
        files (rig.toml, link key, the low level's telemetry) go in ``out_dir/rig``.
    plant : dict, optional
        The hidden truth: k, d, alpha overriding ``Parameters()`` in the FMU.
    trials : str or list of int, optional
        Which trials (default all).
    excite, safety : dict, optional
        rig.toml ``[excite]`` (``rest_s`` default 2 s here, ``bend_limit_deg``) and ``[safety]`` values.
    faults : dict, optional
        As :func:`run_lockstep_rig` (``mocap_dropout``, link faults, ...).

    Returns
    -------
    dict
        ``trials`` (each trial's record), ``out``, ``truth``, ``low`` and ``high`` statistics, ``faults``.
    """
    import dataclasses

    say = progress or (lambda m: None)
    p_max = (safety or {}).get("p_max_psi")
    head, plan_trials = read_plan_commands(plan_dir, None if p_max is None else float(p_max))
    chosen = select_trials(plan_trials, trials)
    exc = {"rest_s": 2.0, **(excite or {})}
    # one frame of slack per trial for the frame that sees its end, and the tail of the last
    dur = schedule_s(chosen, float(exc["rest_s"])) + len(chosen) * 2.0 / 120.0 + 0.1
    if dur > MAX_DURATION_S:   # before any file is made; the lockstep run is one scenario of this duration
        raise SoftsegError(f"{plan_dir}: the {len(chosen)} trials chosen take {dur:.6g} s with their rests, more "
                           f"than the {MAX_DURATION_S:g} s of one lockstep run: choose fewer with --trials")
    out = Path(out_dir).resolve()   # rig.toml names its files absolutely
    check_output_dir(out, "trial")
    clash = [t.file for t in chosen if (out / t.file).exists()] + \
        ([EXCITE_SUMMARY] if (out / EXCITE_SUMMARY).exists() else [])
    if clash:
        raise SoftsegError(f"{out / clash[0]}: already exists; give another --out")
    out.mkdir(parents=True, exist_ok=True)
    rig_out = out / "rig"
    rig_out.mkdir(exist_ok=True)
    for name in ("link.key", "low.csv", "high.csv"):
        (rig_out / name).unlink(missing_ok=True)
    create_key_file(rig_out / "link.key")
    text = rig_toml_text(rig_out, low_port=9, mocap_port=9, data_port=9, controller="smcwndos", gains=None,
                         duration_s=dur, safety=safety)
    text += "[excite]\n" + "".join(f"{k} = {float(v)!r}\n" for k, v in exc.items())
    (rig_out / "rig.toml").write_text(text)
    cfg = load_rig_config(rig_out / "rig.toml")
    key = load_key(cfg.link.key_file)
    truth = dict(plant or {})
    sc = dataclasses.replace(load_scenario("free"), name="excite", duration_s=dur, obstacle=None,
                             plant=PlantOverride(**truth))
    own_sim = sim is None
    sim = sim or CoSimulation(fmu)
    say(f"lockstep virtual rig, excite: {len(chosen)} trials of {plan_dir}, {dur:.1f} s of simulated time"
        + (f", plant {truth}" if truth else ""))
    faults = dict(faults or {})
    try:
        run = _Lockstep(sc, cfg, key, sim, dur, faults, _link_faults(faults), rig_out)
        report_net = MemoryNetwork(run.clock)          # the second channel: low -> high, no faults
        run.low.reporter = ReportSender(key, (cfg.high.host, cfg.high.report_port), start_seq=5000,
                                        clock=run.clock.wall, sock=report_net)
        reports = ReportReceiver(key, (cfg.high.bind, cfg.high.report_port), max_age_s=cfg.link.max_age_ms / 1e3,
                                 future_tolerance_s=cfg.link.future_tolerance_ms / 1e3, clock=run.clock.wall,
                                 sock=report_net)
        summary_head = {"plan": str(Path(plan_dir).resolve()), "plan_seed": head.get("seed", -1),
                        "config": cfg.source, "bend_limit_deg": cfg.excite.bend_limit_deg, "rest_s": cfg.excite.rest_s,
                        "mocap_timeout_ms": cfg.safety.mocap_timeout_ms, "virtual_rig": "lockstep"}
        run.high = Exciter(cfg, chosen, estimator_from(cfg), run.high.tx, reports, out, clock=run.clock,
                           head=summary_head)
        run.run()
    finally:
        if own_sim:
            sim.close()
    ex = run.high
    return {"trials": [dataclasses.asdict(r) for r in ex.records], "out": out, "truth": truth,
            "plant": run.plant, "low": run.low_stats, "high": run.high_stats, "faults": run.info,
            "report_link": dict(reports.counters), "low_report_errors": run.low.report_errors,
            "rows": run.rows, "safe_code": run.safe_code, "duration_s": dur}
