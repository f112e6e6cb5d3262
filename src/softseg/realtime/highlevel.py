"""The high-level Pi's program: motion capture in, controller, pressure commands out.

On each NatNet frame the rigid body's position goes through the inverse kinematics
(:class:`~softseg.realtime.sensing.ThetaEstimator`), the controller and its allocation to
:class:`~softseg.realtime.link.CommandSender`; missing or implausible frames hold the last command, then send
``FLAG_SAFE``.  The frame, the hold and the controller's clock: docs/rig.md, "The high level's frame"; what
counts as a missing frame: "Safety behaviour" and "Hostile or broken input".
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from softseg.errors import SoftsegError
from softseg.files import file_sha256, read_toml
from softseg.plant_fmu.generated import segment_math
from softseg.realtime.columns import HIGH_COLUMNS
from softseg.realtime.controllers import make_controller
from softseg.realtime.gains import load_gains, load_nominal
from softseg.realtime.link import FLAG_SAFE, CommandSender, LinkError, ReportReceiver, load_key
from softseg.realtime.natnet import NatNetClient
from softseg.realtime.reference import check_points, read_points_csv, trapezoid, waypoints
from softseg.realtime.rigconfig import SCHEMA
from softseg.realtime.scheduler import try_realtime
from softseg.realtime.sensing import ThetaEstimator
from softseg.realtime.status import EventRing, StatusReporter, bundle_of, controller_sha256, window_stats
from softseg.realtime.telemetry import TelemetryWriter
from softseg.realtime.watch import WatchPublisher

__all__ = ["HIGH_COLUMNS", "HighLevel", "trapezoid", "reference_from_toml", "run_high", "watch_publisher",
           "EXIT_SAFE", "run_outcome"]

# HIGH_COLUMNS (softseg.realtime.columns.HIGH): angles in degrees like every file's bend (docs/rig.md, "The angle
# column"); the loop itself works in radians.


def reference_from_toml(path) -> tuple:
    """(ref, duration_s) from a scenario TOML's ``[reference]`` and ``duration_s`` ("free"/"object": built-in).

    Each value must lie in the range of the same key of rig.toml's ``[reference]`` table
    (:data:`softseg.realtime.rigconfig.SCHEMA`); one-line SoftsegError naming the file and key.
    """

    if str(path) in ("free", "object"):
        return trapezoid(), 50.0
    d = read_toml(path, "scenario")
    r = d.get("reference", {})
    if not isinstance(r, dict):
        raise SoftsegError(f"{path}: reference must be a table [reference]")
    if "waypoints" in r or "csv" in r:     # a waypoint path (docs/controllers.md, "Scenarios and metrics")
        return _waypoint_reference(path, r), _duration(path, d)
    known = {"start_deg", "peak_deg", "rate_deg_s", "t_start_s", "hold_s"}
    bad = sorted(set(r) - known)
    if bad:
        raise SoftsegError(f"{path}: unknown key reference.{bad[0]}")
    limits = SCHEMA["reference"]
    for where, k, v in [*(("reference.", k, v) for k, v in r.items()), ("", "duration_s", d.get("duration_s", 50.0))]:
        lo, hi = limits[k][1]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise SoftsegError(f"{path}: {where}{k} = {v!r} is not a finite number")
        if not lo <= v <= hi:
            raise SoftsegError(f"{path}: {where}{k} = {v!r} must be in {lo:g}..{hi:g}")
    return trapezoid(**{k: float(v) for k, v in r.items()}), float(d.get("duration_s", 50.0))


def _waypoint_reference(path, table: dict):
    extra = sorted(set(table) - {"waypoints", "csv"})
    if extra or len(table) != 1:
        raise SoftsegError(f"{path}: [reference] holds waypoints or csv alone, not {', '.join(sorted(table))}")
    if "waypoints" in table:
        points = check_points(table["waypoints"], f"{path}: [reference] waypoints")
    else:
        name = table["csv"]
        if not isinstance(name, str) or not name.strip():
            raise SoftsegError(f"{path}: [reference] csv = {name!r} must be the path of a CSV file")
        csv_path = Path(name) if Path(name).is_absolute() else Path(path).parent / name
        points = read_points_csv(csv_path, f"{path}: [reference] csv")
    return waypoints([p[0] for p in points], [p[1] for p in points])


def _duration(path, d: dict) -> float:
    lo, hi = SCHEMA["reference"]["duration_s"][1]
    v = d.get("duration_s", 50.0)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
        raise SoftsegError(f"{path}: duration_s = {v!r} must be a finite number in {lo:g}..{hi:g}")
    return float(v)


def _finite(*xs) -> bool:
    return all(math.isfinite(x) for x in xs)


class HighLevel:
    """Per-frame logic (no sockets of its own): ``sender`` has ``send(pressures, flags) -> seq``."""

    def __init__(self, config, controller, estimator, sender, reference, *, clock=time.monotonic, telemetry=None,
                 time_origin: float | None = None, clock_ns=time.perf_counter_ns, watch=None):
        self.cfg = config
        # watch: a softseg.realtime.watch.WatchPublisher (the live stream; rate-limited, never blocks) or None
        self.watch = watch
        self.ctrl, self.est, self.tx, self.ref = controller, estimator, sender, reference
        self.clock, self.clock_ns, self.tel = clock, clock_ns, telemetry
        self.body = config.mocap.rigid_body_id
        self.p_max = config.safety.p_max_psi
        self.p_safe = (config.safety.p_safe_psi,) * 3
        self.timeout_s = config.safety.mocap_timeout_ms / 1e3
        self.period_s = 1.0 / config.mocap.rate_hz
        self.time_origin = time_origin
        self.t = 0.0
        self.last_valid: float | None = None
        self.last_send = -math.inf
        self.last_p: tuple | None = None
        self.last_cmd = None
        self.state = "wait"
        self.state_at_end: str | None = None   # set by finish()
        self.mode = "normal"
        self.counts = {"frames": 0, "invalid": 0, "sent": 0, "hold": 0, "safe": 0, "nonfinite": 0, "send_errors": 0,
                       "bad_timestamp": 0, "implausible": 0}
        m = config.mocap
        self.max_lead_s = m.max_timestamp_lead_ms / 1e3
        self.max_theta = math.radians(m.max_theta_deg)
        self.max_pose_error_m = m.max_pose_error_mm / 1e3
        self.max_step = math.radians(m.max_step_deg)
        self._ts_ref: tuple[float, float] | None = None     # (timestamp, local time) of the last plausible stamp
        self._pose_ref: tuple[float, float] | None = None   # (timestamp, theta) of the last accepted pose
        self.t0_local = clock()
        # per handled frame: (arrival, arrival -> command sent) [ns], for the statistics and the status file
        self.frames = EventRing()
        self.n_first = max(1, round(config.mocap.rate_hz))   # the "first second" of frames
        self.counts_first: dict | None = None                 # the counters when it was complete

    def _send(self, p, flags=0):
        try:
            seq = self.tx.send(p, flags)
        except OSError:
            self.counts["send_errors"] += 1
            return -1
        self.counts["sent"] += 1
        return seq

    def _log(self, now, p, theta, theta_dot, ref, cmd, seq, frame_no, tip, step_us):
        if self.watch is not None:
            self.watch.publish(now, self, p, theta, ref, cmd, frame_no, seq, step_us)
        if self.tel is None:
            return
        deg = math.degrees
        nan = math.nan
        if cmd is None:
            row = (nan, deg(ref), nan, self.mode, nan, nan, nan, nan, 0)
            model: tuple[float, float, float, float] = (nan, nan, nan, nan)
        else:
            row = (deg(theta_dot), deg(ref), deg(cmd.theta_target), cmd.mode, cmd.delta_hat_nm, cmd.evidence_nm, cmd.u,
                   cmd.u_applied, int(cmd.saturated))
            model = (cmd.w_theta, cmd.w_rate, cmd.w_one, deg(cmd.path_speed))
        self.tel.log((self.t, *p, deg(theta), *row, self.state, seq, frame_no, now - self.t0_local, *tip, step_us,
                      *model))

    def on_frame(self, frame, now: float, t_arrival_ns: int | None = None) -> bool:
        """Handle one frame; True if it gave a new command."""
        rb = frame.rigid_body(self.body)
        ok = rb is not None and rb.tracking_valid and _finite(*rb.position)
        if not ok:
            self.counts["invalid"] += 1
            self.on_idle(now)
            return False
        ts = frame.timestamp
        if not self._timestamp_plausible(ts, now):
            self.counts["bad_timestamp"] += 1
            self.on_idle(now)
            return False
        if self.state in ("safe", "wait"):
            self._pose_ref = None        # the arm may be anywhere after a safe period: no jump check
        if not self._pose_plausible(ts, rb.position):
            self.counts["implausible"] += 1
            self.on_idle(now)
            return False
        if self.time_origin is None:
            self.time_origin = ts
        t = ts - self.time_origin
        if self.state in ("safe", "wait"):
            self.est.reset()
        self.t = t
        t_step = self.clock_ns()
        theta, theta_dot = self.est.update(*rb.position)
        ref = self.ref(t)
        cmd = None
        if _finite(theta, theta_dot):
            try:
                cmd = self.ctrl.step(t, theta, theta_dot, ref)
            except (ValueError, ArithmeticError):
                cmd = None     # a controller that overflows (absurd gains) is a non-finite output: FLAG_SAFE
        self.counts["frames"] += 1
        if cmd is None or not _finite(*cmd.p_psi):
            self.counts["nonfinite"] += 1
            self.state = "safe"
            p: tuple[float, ...] = self.p_safe
            seq = self._send(p, FLAG_SAFE)
        else:
            p = tuple(min(max(x, 0.0), self.p_max) for x in cmd.p_psi)
            self.state = "run"
            self.mode = cmd.mode
            seq = self._send(p)
            self.last_valid = now
            self.last_p, self.last_cmd = p, cmd
        self.last_send = now
        if t_arrival_ns is not None:
            self.frames.record(t_arrival_ns, self.clock_ns() - t_arrival_ns)
        if self.counts["frames"] == self.n_first:
            self.counts_first = dict(self.counts)
        self._log(now, p, theta, theta_dot, ref[0], cmd, seq, frame.frame_number, rb.position,
                  (self.clock_ns() - t_step) / 1e3)
        return True

    def _timestamp_plausible(self, ts: float, now: float) -> bool:
        """Finite, increasing, and not ahead of this machine's clock by more than ``max_timestamp_lead_ms``.

        Measured from the last plausible stamp: the mocap clock cannot run faster than ours, so a stamp
        may advance by the local time elapsed (frames lost in between included) plus the lead, which
        absorbs network jitter.  A stamp that steps back or leaps ahead is dropped and counted; it does
        not move the reference, so the genuine stream goes on being accepted.
        """
        if not math.isfinite(ts):
            return False
        if self._ts_ref is None:
            # the first stamp sets the controller's clock: with a given origin it must not be before it
            if self.time_origin is not None and ts < self.time_origin - self.max_lead_s:
                return False
        else:
            ts0, now0 = self._ts_ref
            if not ts > ts0 or ts - ts0 > (now - now0) + self.max_lead_s:
                return False
        self._ts_ref = (ts, now)
        return True

    def _pose_plausible(self, ts: float, position) -> bool:
        """In the arm's workspace (|theta| and distance to the model's arc) and within ``max_step_deg``.

        The step allowed grows with the frame periods since the last accepted pose; a rejected pose
        leaves the reference where it was, so a one-frame jump is dropped and the next genuine frame
        is compared with the last genuine one.
        """
        x, y, z = position
        theta = segment_math.theta_from_tip(x, y, z, self.est.params)
        if not abs(theta) <= self.max_theta:
            return False
        tx, ty, tz = segment_math.tip_position(theta, self.est.params)
        if not math.hypot(x - tx, y - ty, z - tz) <= self.max_pose_error_m:
            return False
        if self._pose_ref is not None:
            ts0, theta0 = self._pose_ref
            periods = max(1.0, (ts - ts0) / self.period_s)
            if not abs(theta - theta0) <= self.max_step * periods:
                return False
        self._pose_ref = (ts, theta)
        return True

    def on_idle(self, now: float) -> None:
        """No valid frame: hold the last command within the mocap timeout, then FLAG_SAFE (at the frame rate)."""
        if now - self.last_send < self.period_s:
            return
        if self.last_valid is None:
            return  # nothing commanded yet: the low level is at its safe output
        if now - self.last_valid <= self.timeout_s:
            self.state = "hold"
            self.counts["hold"] += 1
            p, flags = self.last_p, 0
        else:
            self.state = "safe"
            self.counts["safe"] += 1
            p, flags = self.p_safe, FLAG_SAFE
        self.t += now - self.last_send if math.isfinite(self.last_send) else 0.0
        seq = self._send(p, flags)
        self.last_send = now
        self._log(now, p, math.nan, math.nan, self.ref(self.t)[0], None, seq, -1, (math.nan,) * 3, 0.0)

    def finish(self, n: int = 3) -> None:
        self.state_at_end = self.state      # what the run ended in, before the closing safe commands
        for _ in range(n):
            self._send(self.p_safe, FLAG_SAFE)
        self.state = "safe"


def make_controller_from(config, controller_toml=None):
    """(controller, estimator) of rig.toml's ``[controller]`` (``controller_toml`` overrides its file).

    The controller's model of the plant is ``[controller] params`` (a params.toml), else the defaults.
    """
    import dataclasses

    path = controller_toml if controller_toml else (config.controller.file or None)
    gains = load_gains(path)
    if gains.controller_rate_hz != config.mocap.rate_hz:
        gains = dataclasses.replace(gains, controller_rate_hz=config.mocap.rate_hz)
    nominal = load_nominal(config.controller.params or None)   # the plant the gains were designed for
    ctrl = make_controller(config.controller.name, nominal, gains)
    est = ThetaEstimator(nominal, config.mocap.rate_hz, gains.sensing.velocity_cutoff_hz)
    return ctrl, est


def run_high(config, controller_toml=None, stop: threading.Event | None = None, *, reference=None,
             duration_s: float | None = None, key: bytes | None = None, client=None, sender=None,
             telemetry_path=None, time_origin: float | None = None, realtime: bool = True,
             handle_signals: bool = True, log=print, status_path=None, clock=time.monotonic,
             clock_ns=time.perf_counter_ns, watch=None) -> dict:
    """Run the high level for ``duration_s`` of controller time (default rig.toml's reference.duration_s).

    ``reference`` is a callable ``t -> (theta, theta_dot, theta_ddot)`` [rad] (default: rig.toml's
    trapezoid).  ``client`` (NatNetClient-like, ``receive(timeout_s)``) and ``sender`` may be injected;
    by default a unicast/multicast NatNet client to ``[mocap]`` and a CommandSender to the low level.
    The wall time is bounded too: ``duration_s`` + 10 s.  ``status_path``: the status file
    (:mod:`softseg.realtime.status`), rewritten every second.  ``clock`` [s] and ``clock_ns`` [ns] are
    the monotonic clocks of the loop and its timing (tests pass a simulated one with a fake client).
    ``watch``: a WatchPublisher to use instead of rig.toml's ``[watch]`` (:func:`watch_publisher`).
    """

    stop = stop or threading.Event()
    msgs = []
    if realtime:
        msgs = try_realtime(config.high.rt_priority, config.high.cpu if config.high.cpu >= 0 else None)
        for m in msgs:
            log(f"softseg rig high: {m}")
    r = config.reference
    reference = reference or trapezoid(r.start_deg, r.peak_deg, r.rate_deg_s, r.t_start_s, r.hold_s)
    duration_s = r.duration_s if duration_s is None else float(duration_s)
    ctrl, est = make_controller_from(config, controller_toml)
    own_client = client is None
    if own_client:
        m = config.mocap
        client = NatNetClient(m.server, local_address=m.local_address, multicast=m.multicast,
                              multicast_group=m.multicast_group, command_port=m.command_port,
                              data_port=m.data_port, version=config.natnet_version if m.multicast else None)
    own_sender = sender is None
    if own_sender:
        key = key if key is not None else load_key(config.link.key_file)
        sender = CommandSender(key, (config.low.host, config.low.command_port))
    tel = None
    path = config.telemetry_path("high") if telemetry_path is None else telemetry_path
    if path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tel = TelemetryWriter(path, HIGH_COLUMNS, flush_interval_s=config.telemetry.flush_interval_s,
                              fsync_interval_s=config.telemetry.fsync_interval_s)
    pub = watch_publisher(config, ctrl) if watch is None else watch
    hl = HighLevel(config, ctrl, est, sender, reference, telemetry=tel, time_origin=time_origin, clock=clock,
                   clock_ns=clock_ns, watch=pub)
    reporter = None
    if status_path:
        reporter = _status_reporter(status_path, config, controller_toml, hl).start()
    old = {}
    stopped_by = None
    if handle_signals and threading.current_thread() is threading.main_thread():
        def _on_signal(signum, frame):
            nonlocal stopped_by
            stopped_by = signal.Signals(signum).name
            stop.set()
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _on_signal)
    wall_end = clock() + duration_s + 10.0
    try:
        if own_client and not config.mocap.multicast:
            info = client.connect(timeout_s=config.mocap.connect_timeout_s)
            log(f"softseg rig high: connected to {info.name} NatNet {info.natnet_version[0]}.{info.natnet_version[1]}")
        wait = min(0.5 * hl.period_s, 0.02)
        while not stop.is_set() and hl.t <= duration_s and clock() < wall_end:
            frame = client.receive(timeout_s=wait)
            t_arr = clock_ns()
            now = clock()
            if frame is not None:
                hl.on_frame(frame, now, t_arr)
            else:
                hl.on_idle(now)
    finally:
        hl.finish()
        if reporter is not None:
            reporter.stop(stopped_by=stopped_by or ("stop" if stop.is_set() else "duration"))
        for sig, h in old.items():
            signal.signal(sig, h)
        if tel is not None:
            tel.close()
        if own_client:
            client.close()
        if own_sender:
            sender.close()
        if pub is not None and watch is None:
            pub.close()
    lat = sorted(hl.frames.since(0)[2])

    def pct(q):
        return lat[min(len(lat) - 1, int(q / 100 * len(lat)))] / 1e3 if lat else math.nan

    return {"counts": hl.counts, "final_state": hl.state, "state_at_end": hl.state_at_end, "t_s": hl.t,
            "stopped_by": stopped_by or ("stop" if stop.is_set() else "duration"),
            "frame_to_send_us_p50": pct(50), "frame_to_send_us_p99": pct(99),
            "natnet": {k: getattr(client, k, None) for k in ("frames", "malformed", "foreign", "unsolicited")},
            "realtime_refused": msgs, "telemetry_path": str(path) if path else None,
            "watch": pub.stats() if pub is not None else None}


#: The exit status of ``softseg rig high`` after a run that did not control the arm to its end: it went to the
#: safe state (motion capture lost, a non-finite command) or never left it (no valid frame).  Neither a
#: success nor a crash: the high unit lists it in ``SuccessExitStatus=`` so that systemd does not restart the
#: experiment (the arm would move again unattended); docs/rig.md, "The high level's exit status".
EXIT_SAFE = 3


def run_outcome(stats: dict) -> tuple[int, str]:
    """(exit status, why) of a run of :func:`run_high` from its statistics.

    0 when the high level controlled the arm to the end: it ended in ``run`` or ``hold`` and sent no safe
    command before (``counts["safe"]`` and ``counts["nonfinite"]`` 0); :data:`EXIT_SAFE` otherwise, with the
    counters that say why.
    """
    c, end = stats["counts"], stats.get("state_at_end")
    if end in ("run", "hold") and not c.get("safe") and not c.get("nonfinite"):
        return 0, ""
    why = ("no valid motion-capture frame: the arm was never controlled" if end in (None, "wait")
           and not c.get("frames") else f"{c.get('safe', 0)} safe commands (motion capture lost for more than "
           f"mocap_timeout_ms), {c.get('nonfinite', 0)} non-finite controller outputs, last state {end}")
    return EXIT_SAFE, f"the run went to the safe state: {why}"


def watch_publisher(config, ctrl, *, reports: bool = True, sock=None):
    """The :class:`~softseg.realtime.watch.WatchPublisher` of rig.toml's ``[watch]``, or None when it is off.

    With ``reports`` and ``[high] report_port``, the low level's reports (measured pressures, its state)
    are received on ``([high] bind, report_port)`` for the stream; a port that cannot be bound leaves the
    stream without them (the loop does not depend on them).
    """
    w = config.watch
    if w is None or not w.enabled:
        return None

    rx = None
    if reports and config.high.report_port:
        try:
            rx = ReportReceiver(load_key(config.link.key_file), (config.high.bind, config.high.report_port),
                                max_age_s=config.link.max_age_ms / 1e3,
                                future_tolerance_s=config.link.future_tolerance_ms / 1e3,
                                # what arrives between two datagrams (twice, for jitter); only the newest matters
                                max_drain=min(4096, 2 * math.ceil(config.low.rate_hz / w.rate_hz) + 4),
                                max_mac=2)
        except LinkError:
            rx = None
    modes = ctrl.gains.modes
    return WatchPublisher((w.host, w.port), w.rate_hz, p_max_psi=config.safety.p_max_psi,
                          delta_th1_nm=modes.delta_th1_nm, delta_th2_nm=modes.delta_th2_nm, reports=rx, sock=sock)


def frame_window(arrival_ns, latency_ns, rate_hz: float) -> dict:
    """Timing of a run of frames: measured rate, the largest gap and frame -> command sent [µs]."""

    n = len(arrival_ns)
    gaps = [b - a for a, b in zip(arrival_ns, arrival_ns[1:])]
    w = window_stats([abs(g - 1e9 / rate_hz) for g in gaps] or [0], latency_ns)
    span = (arrival_ns[-1] - arrival_ns[0]) / 1e9 if n > 1 else 0.0
    return {"n": n, "rate_hz": (n - 1) / span if span > 0 else math.nan,
            "gap_us_max": max(gaps) / 1e3 if gaps else math.nan, "interval_error_us_p99": w["jitter_us_p99"],
            "frame_to_send_us_p50": w["exec_us_p50"], "frame_to_send_us_p99": w["exec_us_p99"],
            "frame_to_send_us_max": w["exec_us_max"]}


def _status_reporter(path, config, controller_toml, hl: HighLevel):
    """The high level's :class:`~softseg.realtime.status.StatusReporter`."""
    cfile = controller_toml if controller_toml else (config.controller.file or None)
    info = {"program": "high", "pid": os.getpid(), "started_unix": time.time(), "config": config.source,
            "bundle": bundle_of(config.source), "controller": config.controller.name,
            "controller_file": str(cfile) if cfile else None, "controller_sha256": controller_sha256(cfile),
            # "defaults" for none, as softseg design writes [design] params_sha256
            "params_sha256": file_sha256(config.controller.params) if config.controller.params else "defaults",
            "rate_hz": config.mocap.rate_hz}
    seen: dict[str, Any] = {"n": 0, "first": None}

    def snapshot() -> dict:
        n_now, arr, lat = hl.frames.since(seen["n"])
        last = frame_window(arr, lat, config.mocap.rate_hz)
        seen["n"] = n_now
        if seen["first"] is None and hl.counts_first is not None:
            _, a1, l1 = hl.frames.since(0, hl.n_first)
            seen["first"] = {**frame_window(a1, l1, config.mocap.rate_hz), "counts": hl.counts_first}
        return {**info, "running": True, "uptime_s": time.time() - info["started_unix"], "state": hl.state,
                "mode": hl.mode, "t_s": hl.t, "counts": dict(hl.counts), "first_second": seen["first"],
                "last_second": last}

    return StatusReporter(path, snapshot)

