"""The virtual rig: the segment FMU in real time behind the rig's I2C devices and a NatNet server.

This process steps the FMU at 240 Hz behind the emulated bus (:class:`~softseg.design.virtual.i2c_emulator.EmulatedBus`)
and streams the tip from a NatNet 4.1 server on loopback; the unchanged low- and high-level programs run as
separate processes with the Pis' entry points.  It writes ``trace.csv`` and ``metrics.json`` as ``softseg
cosim`` does.  What runs where, the files and the measured figures: docs/rig.md, "The virtual rig"; the
deterministic variant the tests use: "The lockstep virtual rig".
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from softseg.design.simulation.cosim import CosimResult, CoSimulation, plant_parameters
from softseg.design.simulation.metrics import compute_metrics, divergence
from softseg.design.simulation.scenario import Scenario, load_scenario, scenario_to_dict
from softseg.design.simulation.verdict import DETECTOR_CONTROLLERS, rig_failures, run_status, task_failures
from softseg.design.virtual.i2c_emulator import RigDevices
from softseg.errors import SoftsegError
from softseg.files import check_output_dir, default_out, toml_value
from softseg.plant_fmu import Parameters
from softseg.realtime import natnet
from softseg.realtime.columns import MISMATCH_COLUMNS, TRACE_COLUMNS
from softseg.realtime.gains import load_gains
from softseg.realtime.highlevel import EXIT_SAFE
from softseg.realtime.link import create_key_file
from softseg.realtime.params import load_params
from softseg.realtime.remote_bus import serve_request
from softseg.realtime.rigconfig import load_rig_config
from softseg.realtime.telemetry import read_telemetry

__all__ = ["VirtualRig", "run_virtual_rig", "rig_result", "rig_toml_text", "prepare_run_folder"]

_READ = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi", "tip_x", "tip_y", "tip_z", "in_contact", "tau_ext")
_WRITE = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")
FMU_RATE_HZ = 240.0
FRAME_EVERY = 2          # 240 / 2 = 120 Hz frames

CALIBRATION = {"p_max_psi": 25.0, "dac_vref_v": 3.3, "opamp_gain": 3.0303, "reg_volts_per_psi": 0.2,
               "reg_offset_v": 0.0, "monitor_psi_per_volt": 25.0, "monitor_offset_v": 0.5}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rig_toml_text(out: Path, *, low_port: int, mocap_port: int, data_port: int, controller: str,
                  gains: str | None, duration_s: float, safety: dict | None = None, virtual_bus: str = "",
                  params: str | None = None, watch_port: int | None = None, report_port: int = 0) -> str:
    """A rig.toml for the loopback rig (key file, telemetry and ports in ``out``).

    ``params``: the params.toml the gains were designed for (the high level's nominal plant), else the defaults.
    ``watch_port``: the high level streams to 127.0.0.1 on that UDP port (``[watch]``, 30 Hz), with the low
    level's reports on ``report_port`` (0: none) for the measured pressures.
    """
    watch = "" if watch_port is None else f"""[watch]
enabled = true
host = "127.0.0.1"
port = {int(watch_port)}
"""
    # always said: the default report_port (9871) made the low level send its reports to a port nobody opened
    watch += f"""[high]
bind = "127.0.0.1"
report_port = {int(report_port)}
"""
    s = {"p_max_psi": 25.0, "p_safe_psi": 1.0, "watchdog_ms": 25.0, "mocap_timeout_ms": 100.0,
         "slew_psi_s": 500.0, "safe_slew_psi_s": 1000.0, **(safety or {})}
    cal = "\n".join(f"{k} = {v!r}" for k, v in CALIBRATION.items())
    saf = "\n".join(f"{k} = {float(v)!r}" for k, v in s.items())
    return f"""# written by softseg rig virtual
name = "virtual rig"
[low]
host = "127.0.0.1"
bind = "127.0.0.1"
command_port = {low_port}
rate_hz = 120.0
[mocap]
server = "127.0.0.1"
local_address = "127.0.0.1"
command_port = {mocap_port}
data_port = {data_port}
rigid_body_id = 1
rate_hz = 120.0
connect_timeout_s = 20.0
[i2c]
virtual_bus = "{virtual_bus}"
[i2c.calibration]
{cal}
[safety]
{saf}
[link]
key_file = "{out / 'link.key'}"
max_age_ms = 50.0
[telemetry]
low = "{out / 'low.csv'}"
high = "{out / 'high.csv'}"
[reference]
duration_s = {float(duration_s)!r}
[controller]
name = "{controller}"
file = "{gains or ''}"
params = "{params or ''}"
{watch}"""


class VirtualRig:
    """FMU + emulated bus + NatNet server; :meth:`start` and :meth:`stop` the threads."""

    def __init__(self, scenario: Scenario, config, sim: CoSimulation, nominal: Parameters | None = None):
        self.sc, self.cfg, self.sim = scenario, config, sim
        self.plant = plant_parameters(nominal or Parameters(), scenario)
        self.devices = RigDevices(config.calibration)
        self.bus = self.devices.bus
        self.rows: list[tuple] = []        # (t, theta, p1..3, in_contact, tau_ext, present, pcmd1..3) at frames
        self.started = threading.Event()   # the FMU clock runs
        self.connected = threading.Event()
        self.finished = threading.Event()
        self._stop = threading.Event()
        self.client_addr = None
        self.frames_sent = 0
        self.overruns = 0
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._cmd.bind(("127.0.0.1", config.mocap.command_port))
        self._cmd.settimeout(0.05)
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.t = 0.0
        self.error: BaseException | None = None
        self.bus_active = threading.Event()
        self.bus_requests = 0
        self.bus_first_request_mono: float | None = None   # time.monotonic() of the first bus request
        self._bus_sock: socket.socket | None = None

    # ---- the bus server (the low level as its own process) --------------------------------------
    def start_bus_server(self) -> int:
        """Serve the emulated bus on 127.0.0.1 (softseg.realtime.remote_bus); returns the port."""
        self._bus_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._bus_sock.bind(("127.0.0.1", 0))
        self._bus_sock.settimeout(0.05)
        self._bus_thread = threading.Thread(target=self._serve_bus, name="bus-server", daemon=True)
        self._bus_thread.start()
        return self._bus_sock.getsockname()[1]

    def _serve_bus(self):
        sock = self._bus_sock
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if self.bus_first_request_mono is None:
                self.bus_first_request_mono = time.monotonic()
            reply = serve_request(self.bus, data)
            self.bus_requests += 1
            self.bus_active.set()
            if reply is not None:
                try:
                    sock.sendto(reply, addr)
                except OSError:
                    pass

    # ---- threads ---------------------------------------------------------------------------------
    def start(self):
        self._server = threading.Thread(target=self._serve, name="natnet-server", daemon=True)
        self._server.start()

    def run_plant(self, duration_s: float):
        """Step the FMU in real time for ``duration_s`` (call after the client connected)."""
        self._plant = threading.Thread(target=self._guard, args=(duration_s,), name="fmu", daemon=True)
        self._plant.start()

    def _guard(self, duration_s):
        try:
            self._run_fmu(duration_s)
        except BaseException as e:  # noqa: BLE001 - reported by the caller
            self.error = e
        finally:
            self.finished.set()

    def stop(self):
        self._stop.set()
        for th in (getattr(self, "_plant", None), getattr(self, "_server", None), getattr(self, "_bus_thread", None)):
            if th is not None:
                th.join(5.0)
        self._cmd.close()
        self._data.close()
        if self._bus_sock is not None:
            self._bus_sock.close()

    def _serve(self):
        info = natnet.ServerInfo("softseg virtual rig", (1, 0, 0, 0), (4, 1, 0, 0), 1_000_000_000,
                                 self.cfg.mocap.data_port, False, natnet.DEFAULT_MULTICAST_GROUP)
        reply = natnet.pack_server_info(info)
        while not self._stop.is_set():
            try:
                data, addr = self._cmd.recvfrom(natnet.MAX_PACKET_SIZE)
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                msg_id, _ = natnet.parse_header(data)
            except natnet.NatNetError:
                continue
            if msg_id == natnet.NAT_CONNECT:
                self.client_addr = (addr[0], self.cfg.mocap.data_port)
                self._cmd.sendto(reply, addr)
                self.connected.set()

    def _run_fmu(self, duration_s: float):
        inst = self.sim.start(self.plant, duration_s)   # the CoSimulation's FmuInstance, reset and initialised
        read, write, do = inst.port(_READ).get, inst.port(_WRITE), inst.do_step
        wval = write.values
        h = 1.0 / FMU_RATE_HZ
        n = int(round(duration_s * FMU_RATE_HZ))
        remove_at = self.sc.obstacle.remove_at_s if self.sc.obstacle else -1.0
        period_ns = round(1e9 * h)
        t0 = time.perf_counter_ns()
        self.started.set()
        for k in range(n + 1):
            if self._stop.is_set():
                break
            deadline = t0 + k * period_ns
            wait = deadline - time.perf_counter_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
            elif wait < -period_ns:
                self.overruns += 1
            t = k * h
            self.t = t
            v = list(read())
            self.devices.set_chamber_pressures(v[2:5])
            p_cmd = self.devices.dac_psi()
            present = 1.0 if t < remove_at else 0.0
            if k % FRAME_EVERY == 0:
                self.rows.append((t, v[0], v[2], v[3], v[4], v[8], v[9], present, *p_cmd))
                self._send_frame(k // FRAME_EVERY, t, v[5], v[6], v[7])
            if k == n:
                break
            wval[0], wval[1], wval[2], wval[3] = p_cmd[0], p_cmd[1], p_cmd[2], present
            write.write()
            do(t, h)

    def _send_frame(self, n: int, t: float, x: float, y: float, z: float):
        if self.client_addr is None:
            return
        rb = natnet.RigidBody(self.cfg.mocap.rigid_body_id, (x, y, z), (0.0, 0.0, 0.0, 1.0), 0.0, True)
        pkt = natnet.build_frame(natnet.Frame(n, t, [rb]), (4, 1))
        try:
            self._data.sendto(pkt, self.client_addr)
            self.frames_sent += 1
        except OSError:
            pass


def _scenario_toml(sc: Scenario, duration_s: float) -> str:
    """The scenario file the high level reads: the duration and the path (trapezoid or waypoints)."""
    table = "".join(f"{k} = {toml_value(v)}\n" for k, v in sc.reference.as_table().items())
    return f"duration_s = {float(duration_s)!r}\n[reference]\n{table}"


def _level_states(out: Path) -> tuple[list[str], list[str]]:
    """The two levels' ``state`` columns over the high level's run (the low level's rows after the high level's
    last period, when it has sent its safe flag and stopped, are not the run's)."""
    header, rows, _ = read_telemetry(out / "high.csv")
    high = _column(rows, header, "state", str)
    t_end = _column(rows, header, "t_s")[-1] if rows else -math.inf
    low_path = out / "low.csv"
    if not low_path.is_file():
        return high, []
    lheader, lrows, _ = read_telemetry(low_path)
    times, states = _column(lrows, lheader, "t_s"), _column(lrows, lheader, "state", str)
    return high, [s for t, s in zip(times, states) if t <= t_end]


def _column(rows, header, name, conv=float):
    i = header.index(name)
    return [conv(r[i]) for r in rows]


def build_trace(plant_rows, high_csv) -> dict:
    """The cosim-format trace: FMU rows at the frames, high-level signals the newest at or before each."""
    header, rows, _ = read_telemetry(high_csv)
    if not rows:
        raise SoftsegError(f"{high_csv}: the high level logged nothing")
    th = np.array(_column(rows, header, "t_s"))
    ctrl = [r for r in rows]
    p = np.array(plant_rows, dtype=float)
    t = p[:, 0]
    idx = np.clip(np.searchsorted(th, t + 1e-9, side="right") - 1, 0, len(th) - 1)

    def pick(name, conv=float):
        col = _column(ctrl, header, name, conv)
        return [col[i] for i in idx]

    theta_meas = pick("theta_deg")
    last = 0.0
    meas = []
    for x in theta_meas:       # hold/safe rows have no measurement: keep the last one
        last = x if math.isfinite(x) else last
        meas.append(last)

    def fin(col):
        out, last = [], 0.0
        for x in col:
            last = x if math.isfinite(x) else last
            out.append(last)
        return out

    trace = {
        "t_s": t, "theta_deg": np.degrees(p[:, 1]), "theta_meas_deg": np.array(meas),
        "theta_target_deg": np.array(fin(pick("theta_target_deg"))),
        "mode": np.array(pick("mode", str), dtype=str), "delta_hat": np.array(fin(pick("delta_hat"))),
        "evidence_nm": np.array(fin(pick("evidence_nm"))),
        **{c: np.array(fin(pick(c))) for c in MISMATCH_COLUMNS},
        "u": np.array(fin(pick("u"))), "u_applied": np.array(fin(pick("u_applied"))),
        "saturated": np.array(pick("saturated")),
        "p_1_psi": p[:, 2], "p_2_psi": p[:, 3], "p_3_psi": p[:, 4], "in_contact": p[:, 5], "tau_ext": p[:, 6],
        "obstacle_present": p[:, 7],
        "p_cmd_1_psi": p[:, 8], "p_cmd_2_psi": p[:, 9], "p_cmd_3_psi": p[:, 10],
    }
    return trace


def prepare_run_folder(out_dir, scenario_name: str, gains, params) -> Path:
    """A virtual rig's folder (default ``./softseg-out/rig/<scenario>/``), made only after its inputs are read and
    checked: the gains and the params.toml the two programs will read, and the folder itself (an alpha of 1e308
    in params.toml left a folder with a key, a rig.toml and an empty telemetry file behind).  The last run's
    key and telemetry go; a new link key is written."""
    if gains is not None:
        load_gains(gains)
    if params is not None:
        load_params(params)
    out = check_output_dir(Path(out_dir).resolve() if out_dir is not None else default_out("rig", scenario_name),
                           "virtual rig's")
    out.mkdir(parents=True, exist_ok=True)
    for name in ("link.key", "low.csv", "high.csv"):
        (out / name).unlink(missing_ok=True)
    create_key_file(out / "link.key")
    return out


def run_virtual_rig(scenario, *, duration_s: float | None = None, out_dir=None, controller: str = "smcwndos",
                    gains=None, fmu=None, sim: CoSimulation | None = None, progress=None, faults=None,
                    safety: dict | None = None, params=None, watch_port: int | None = None) -> dict:
    """Run the virtual rig in real time with the unchanged high level and low level as separate processes.

    ``params``: the params.toml the gains were designed for (``softseg deploy --params``): the high
    level's model of the plant (the FMU's plant is the scenario's).

    ``faults``: {"kill_high_at_s": t, "kill_high_signal": "SIGKILL" (default) or "SIGTERM"} signals the high
    level at FMU time ``t`` and measures (wall clock) how long the DACs take to reach p_safe.  Every other
    fault, counted exactly, is the lockstep rig's (:func:`softseg.design.virtual.lockstep.run_lockstep_rig`).
    Returns a dict with the metrics, the paths written, the two programs' statistics and the fault
    measurements.
    """
    if duration_s is not None and not (isinstance(duration_s, int | float) and 0 < duration_s < math.inf):
        raise SoftsegError(f"duration_s = {duration_s!r} must be a finite number of seconds > 0")
    faults = dict(faults or {})
    unknown = sorted(set(faults) - {"kill_high_at_s", "kill_high_signal"})
    if unknown:
        raise SoftsegError(f"run_virtual_rig: unknown fault {unknown[0]!r} (the lockstep rig has the others)")
    say = progress or (lambda m: None)
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    dur = float(duration_s if duration_s is not None else sc.duration_s)
    if dur > sc.duration_s:
        raise SoftsegError(f"--duration-s {dur:g} is longer than scenario {sc.name!r} ({sc.duration_s:g} s)")
    out = prepare_run_folder(out_dir, sc.name, gains, params)
    low_port, mocap_port, data_port = _free_udp_port(), _free_udp_port(), _free_udp_port()
    own_sim = sim is None
    sim = sim or CoSimulation(fmu)
    rig = None
    procs: dict[str, subprocess.Popen] = {}
    low_stats: dict = {}
    info: dict = {}
    try:
        common = {"mocap_port": mocap_port, "data_port": data_port, "controller": controller,
                  "gains": str(Path(gains).resolve()) if gains else None, "duration_s": dur, "safety": safety,
                  "params": str(Path(params).resolve()) if params else None, "watch_port": watch_port,
                  "report_port": _free_udp_port() if watch_port else 0}
        # the same rig.toml for both (the low level's names its bus server, the high level's does not)
        low_path, high_path = out / "rig.toml", out / "rig_high.toml"
        # the bus server needs the config's calibration: two passes (the port is known after binding)
        low_path.write_text(rig_toml_text(out, low_port=low_port, **common))
        cfg = load_rig_config(low_path)
        rig = VirtualRig(sc, cfg, sim)
        bus_addr = f"127.0.0.1:{rig.start_bus_server()}"
        low_path.write_text(rig_toml_text(out, low_port=low_port, virtual_bus=bus_addr, **common))
        cfg = load_rig_config(low_path)
        high_path.write_text(rig_toml_text(out, low_port=low_port, **common))
        scen_path = out / "scenario.toml"
        scen_path.write_text(_scenario_toml(sc, dur))
        rig.start()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[3]),
                                                            os.environ.get("PYTHONPATH", "")])}
        cmd = [sys.executable, "-m", "softseg.cli", "rig", "low", "--rig", str(low_path), "--no-realtime"]
        say("starting: softseg " + " ".join(cmd[3:]))
        procs["low"] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        t_wait = time.monotonic() + 30.0
        while not rig.bus_active.wait(0.1):
            if procs["low"].poll() is not None or time.monotonic() > t_wait:
                raise SoftsegError("the low level did not start: " + (
                    procs["low"].stderr.read().strip()[-500:] if procs["low"].poll() is not None else "timeout"))
        cmd = [sys.executable, "-m", "softseg.cli", "rig", "high", "--rig", str(high_path), "--scenario",
               str(scen_path), "--time-origin", "0", "--no-realtime"]
        say("starting: softseg " + " ".join(cmd[3:]))
        procs["high"] = proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                                env=env)
        t_wait = time.monotonic() + 30.0
        while not rig.connected.wait(0.1):
            if proc.poll() is not None or time.monotonic() > t_wait:
                raise SoftsegError("the high level did not connect to the virtual NatNet server: "
                                   + (proc.stderr.read().strip()[-500:] if proc.poll() is not None else "timeout"))
        rig.run_plant(dur)
        if "kill_high_at_s" in faults:
            info.update(_kill_high_and_measure(rig, proc, cfg, faults["kill_high_at_s"],
                                               faults.get("kill_high_signal", "SIGKILL")))
        try:
            stdout, stderr = proc.communicate(timeout=dur + 30.0)
        except subprocess.TimeoutExpired:
            raise SoftsegError("the high level did not finish in time") from None
        rig.finished.wait(dur + 10.0)
        if rig.error is not None:
            raise SoftsegError(f"virtual rig: {rig.error}")
        # EXIT_SAFE is a run that ended in the safe state: finished, its trace says what happened
        if proc.returncode not in (0, EXIT_SAFE) and "kill_high_at_s" not in faults:
            raise SoftsegError(f"the high level exited with {proc.returncode}: {stderr.strip()[-500:]}")
        high_stats = {**_json_tail(stdout, stderr), "returncode": proc.returncode}
        low = procs["low"]
        low.send_signal(signal.SIGTERM)        # as on the Pi: SIGTERM -> safe output -> exit (if still running)
        try:
            lout, lerr = low.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            raise SoftsegError("the low level did not stop on SIGTERM") from None
        low_stats.update(_json_tail(lout, lerr))
        low_stats["returncode"] = low.returncode
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)
        if rig is not None:
            rig.stop()
        if own_sim:
            sim.close()
    safe_code = cfg.calibration.dac_code(min(cfg.safety.p_safe_psi, cfg.safety.p_max_psi))
    info["dacs_at_safe_at_exit"] = rig.devices.dacs_at_code(safe_code)
    extra = {"virtual_rig": True, "low_level": "process", "fmu_overruns": rig.overruns,
             "frames_sent": rig.frames_sent, "bus_requests": rig.bus_requests}
    return rig_result(sc, controller, dur, rig.rows, out, rig.plant, sim, low_stats, high_stats, faults, info, extra)


def rig_result(sc: Scenario, controller: str, duration_s: float, plant_rows, out: Path, plant: Parameters, sim,
               low_stats: dict, high_stats: dict, faults: dict, info: dict, provenance_extra: dict) -> dict:
    """``trace.csv`` and ``metrics.json`` of a virtual-rig run (real time or lockstep) and its result dict."""
    trace = build_trace(plant_rows, out / "high.csv")
    trace["theta_ref_deg"] = np.asarray(sc.reference.at(trace["t_s"])[0], dtype=float)
    reason = divergence(trace)  # the co-simulation's rule (docs/design.md); non-finite traces fail below
    metrics = compute_metrics(trace, sc, plant.p_max_psi)
    failures = [] if reason else (task_failures(trace, sc, detector=controller in DETECTOR_CONTROLLERS)
                                  + rig_failures(*_level_states(out)))
    metrics["status"] = run_status(reason, failures)
    metrics["diverged_reason"] = reason
    metrics["failures"] = failures
    provenance = {"controller": controller, "scenario": scenario_to_dict(sc), "duration_s": duration_s,
                  "fmu": str(sim.fmu_path), **provenance_extra, "low_level_stats": low_stats,
                  "high_level_stats": high_stats,
                  "faults": {**{k: _jsonable_fault(k, v) for k, v in faults.items()},
                             **{k: v for k, v in info.items() if k != "link_delivered"}}}
    res = CosimResult(controller, sc, trace, metrics, provenance)
    res.trace = {c: trace[c] for c in TRACE_COLUMNS}
    trace_path, metrics_path = res.write(out)
    return VirtualRigResult(scenario=sc.name, metrics=metrics, trace=trace_path, metrics_json=metrics_path,
                            out=out, low=low_stats, high=high_stats, faults=info, result=res)


class VirtualRigResult(dict):
    """A virtual-rig run: the dict it always was (``scenario``, ``metrics``, ``trace``, ``metrics_json``,
    ``out``, ``low``, ``high``, ``faults``, ``result``) with the result objects' methods."""

    def to_text(self) -> str:
        """The run's Table 2 row and where its files are (also ``str(result)``)."""
        return f"{self['result'].to_text()}\nwrote {self['trace']} and {self['metrics_json']}"

    def __str__(self) -> str:
        return self.to_text()

    def to_pandas(self):
        """The trace as a pandas DataFrame (pandas optional)."""
        return self["result"].to_pandas()

    def plot(self, fig=None):
        """theta, the pressures and Delta_hat of the run (as :meth:`CosimResult.plot`)."""
        return self["result"].plot(fig=fig)


def _jsonable_fault(key, value):
    if key == "natnet_junk":
        return {"packets": len(value)}
    return list(value) if isinstance(value, tuple) else value


def _json_tail(stdout: str, stderr: str) -> dict:
    """The statistics JSON a program printed last (or its output, for the record)."""
    try:
        return json.loads(stdout[stdout.index("\n{") + 1 if "\n{" in stdout else stdout.index("{"):])
    except ValueError:
        return {"stdout": stdout[-2000:], "stderr": stderr[-2000:]}


def _kill_high_and_measure(rig: VirtualRig, proc, cfg, t_kill: float, signal_name: str = "SIGKILL") -> dict:
    """Signal the high level at FMU time ``t_kill``; time until all three DACs are at p_safe (polled at 1 kHz)."""
    target = cfg.calibration.dac_code(min(cfg.safety.p_safe_psi, cfg.safety.p_max_psi))
    t_end = time.monotonic() + t_kill + 10.0
    while rig.t < t_kill and time.monotonic() < t_end and not rig.finished.is_set():
        time.sleep(0.002)
    proc.send_signal(getattr(signal, signal_name))
    t_k = time.perf_counter()
    t_safe = None
    limit = t_k + 2.0
    while time.perf_counter() < limit:
        if all(d.code == target for d in rig.bus.dacs.values()):
            t_safe = time.perf_counter()
            break
        time.sleep(0.0005)
    return {"killed_at_s": rig.t, "kill_signal": signal_name,
            "safe_after_ms": None if t_safe is None else (t_safe - t_k) * 1e3, "watchdog_ms": cfg.safety.watchdog_ms}
