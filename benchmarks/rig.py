"""The rig's loops on this machine: jitter at their rates, the controller step, frame -> DAC latency.

* controller -- ``SMCWNDOS.step`` (law, mode machine, observer, pressure allocation) on a ramp of theta,
  every call timed (gc disabled): p50, p99, max [µs].  Target p99 <= 30 µs.
* low level -- ``run_low`` at 120 Hz for ``--seconds`` with the emulated I2C bus (the ADS1115's
  conversion waits are real sleeps) and a command sender at 120 Hz on loopback: the scheduler's jitter
  (start - deadline) p50/p99/max, overruns and skipped periods.  Target p99 <= 200 µs, no missed deadline.
* high level -- a fixed-rate loop at 120 Hz around the high level's per-frame work (estimator,
  controller, allocation, link send) for ``--seconds``: jitter as above.  (On the rig the high level is
  driven by the frames themselves; this is its work at its rate.)
* frame -> DAC -- a NatNet server thread streams 120 Hz frames over loopback to ``run_high`` (a thread)
  whose commands go over the link to ``run_low`` (a thread, emulated bus): from ``sendto`` of a frame to
  the first DAC write of the command computed from it, median and p99 [ms].  The low level samples the
  link once a period, so this includes up to one 8.33 ms period of waiting (about 4 ms on average).
* virtual rig -- ``softseg rig low`` and ``softseg rig high`` as processes against the FMU, the high level
  SIGKILLed near the end: DACs at p_safe after the kill (target <= 50 ms), watchdog periods, overruns.

* flood -- the low level (``LowLevel.step`` in a 120 Hz ``FixedRateLoop``, LowLevelIO on the emulated bus)
  with a 120 Hz command sender and a junk flooder on loopback at several rates (random 78-byte datagrams,
  plus a run of well-formed datagrams with a wrong key, which cost an HMAC each): the datagrams/s the
  flooder achieved, the commands accepted per second, the share of periods in run / flood / watchdog,
  the output swings (run -> another state -> run) and the period's exec time.  Also the receiver's cost per
  datagram on a full queue: cheap checks only, and cheap checks + HMAC.

* watch -- the live stream's cost per period (``WatchPublisher.publish`` as ``HighLevel`` calls it, 120 Hz of
  the loop's clock, gc disabled): a datagram every period to a live watcher on loopback, to a port where nobody
  listens, to a watcher flooded by junk, with one low-level report to verify per datagram, and at 30 Hz (the
  default: most periods only check the rate).  Target p99 <= 20 µs.

    python benchmarks/rig.py [--seconds 60] [--json PATH] [--only controller,low,high,latency,flood,virtual,watch]
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softseg.design.virtual.i2c_emulator import EmulatedBus  # noqa: E402
from softseg.plant_fmu import Parameters, segment_math  # noqa: E402
from softseg.realtime import natnet  # noqa: E402
from softseg.realtime.controllers import make_controller  # noqa: E402
from softseg.realtime.highlevel import HighLevel, make_controller_from, run_high, trapezoid  # noqa: E402
from softseg.realtime.link import CommandReceiver, CommandSender  # noqa: E402
from softseg.realtime.lowlevel import run_low  # noqa: E402
from softseg.realtime.rigconfig import rig_config_from_dict  # noqa: E402
from softseg.realtime.scheduler import FixedRateLoop  # noqa: E402

KEY = os.urandom(32)
CAL = {"p_max_psi": 25.0, "dac_vref_v": 3.3, "opamp_gain": 3.0303, "reg_volts_per_psi": 0.2, "reg_offset_v": 0.0,
       "monitor_psi_per_volt": 25.0, "monitor_offset_v": 0.5}


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q / 100 * len(xs)))] if xs else math.nan


def _port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(low_port, mocap_port, data_port):
    return rig_config_from_dict({
        "low": {"host": "127.0.0.1", "bind": "127.0.0.1", "command_port": low_port},
        "mocap": {"server": "127.0.0.1", "local_address": "127.0.0.1", "command_port": mocap_port,
                  "data_port": data_port},
        "i2c": {"calibration": CAL}, "safety": {"p_max_psi": 25.0, "p_safe_psi": 1.0},
        "telemetry": {"low": "", "high": ""}}, "bench-rig.toml")


def bench_controller(n=20000):
    P = Parameters()
    c = make_controller("smcwndos", P)
    ref = trapezoid()
    out = []
    gc.disable()
    try:
        for k in range(n):
            t = k / 120
            th = ref(t)[0] * 0.98
            t0 = time.perf_counter_ns()
            c.step(t, th, 0.0, ref(t))
            out.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
    return {"n": n, "p50_us": _pct(out, 50) / 1e3, "p99_us": _pct(out, 99) / 1e3, "max_us": max(out) / 1e3}


def bench_low(seconds):
    cfg = _config(_port(), _port(), _port())
    rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.2)
    tx = CommandSender(KEY, rx.address)
    stop = threading.Event()
    done = threading.Event()

    def sender():
        while not done.is_set():
            tx.send((5.0, 5.0, 5.0))
            time.sleep(1 / 120)
    th = threading.Thread(target=sender, daemon=True)
    th.start()
    st = run_low(cfg, EmulatedBus(dac_vref_v=3.3), stop, receiver=rx, telemetry_path="",
                 n_periods=int(seconds * 120), handle_signals=False, log=lambda m: None)
    done.set()
    th.join(2)
    tx.close()
    return {k: st[k] for k in ("periods", "overruns", "skipped_periods", "jitter_us_p50", "jitter_us_p99",
                               "jitter_us_max", "exec_us_p50", "exec_us_p99", "exec_us_max", "realtime_refused")}


def bench_high(seconds):
    cfg = _config(_port(), _port(), _port())
    ctrl, est = make_controller_from(cfg)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    tx = CommandSender(KEY, sink.getsockname())
    hl = HighLevel(cfg, ctrl, est, tx, trapezoid())
    P = Parameters()
    ref = trapezoid()

    def step(k):
        th = ref(k / 120)[0] * 0.98
        pos = segment_math.tip_position(th, P)
        rb = natnet.RigidBody(1, tuple(pos), (0.0, 0.0, 0.0, 1.0))
        hl.on_frame(natnet.Frame(k, k / 120, [rb]), time.monotonic())
        if k % 256 == 0:
            try:
                while True:
                    sink.recv(128, socket.MSG_DONTWAIT)
            except BlockingIOError:
                pass
    loop = FixedRateLoop(120.0)
    st = loop.run(step, int(seconds * 120))
    tx.close()
    sink.close()
    return {k: st[k] for k in ("periods", "overruns", "skipped_periods", "jitter_us_p50", "jitter_us_p99",
                               "jitter_us_max", "exec_us_p50", "exec_us_p99", "exec_us_max")}


def bench_latency(seconds):
    low_port, mocap_port, data_port = _port(), _port(), _port()
    cfg = _config(low_port, mocap_port, data_port)
    tmp = Path(tempfile.mkdtemp())
    high_csv = tmp / "high.csv"
    rx = CommandReceiver(KEY, ("127.0.0.1", low_port), max_age_s=0.2)
    first_write: dict[int, int] = {}

    class Bus(EmulatedBus):
        def write_i2c_block_data(self, addr, reg, data, force=None):
            super().write_i2c_block_data(addr, reg, data, force)
            if addr == 0x60 and rx.last_seq not in first_write:
                first_write[rx.last_seq] = time.perf_counter_ns()

    stop_low, stop_srv = threading.Event(), threading.Event()
    low = threading.Thread(target=run_low, args=(cfg, Bus(dac_vref_v=3.3), stop_low),
                           kwargs={"receiver": rx, "telemetry_path": "", "handle_signals": False,
                                   "realtime": False, "log": lambda m: None}, daemon=True)
    low.start()
    sent_ns: dict[int, int] = {}
    cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cmd.bind(("127.0.0.1", mocap_port))
    cmd.settimeout(0.05)
    data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client = []

    def server():
        info = natnet.ServerInfo("bench", (1, 0, 0, 0), (4, 1, 0, 0), 0, data_port, False, "239.255.42.99")
        P, ref = Parameters(), trapezoid()
        k, t0 = 0, None
        while not stop_srv.is_set():
            if not client:
                try:
                    d, a = cmd.recvfrom(2048)
                except TimeoutError:
                    continue
                if natnet.parse_header(d)[0] == natnet.NAT_CONNECT:
                    cmd.sendto(natnet.pack_server_info(info), a)
                    client.append((a[0], data_port))
                    t0 = time.perf_counter()
                continue
            due = t0 + k / 120
            time.sleep(max(0.0, due - time.perf_counter()))
            pos = segment_math.tip_position(ref(k / 120)[0] * 0.98, P)
            pkt = natnet.build_frame(natnet.Frame(k, k / 120, [natnet.RigidBody(1, tuple(pos), (0, 0, 0, 1.0))]),
                                     (4, 1))
            sent_ns[k] = time.perf_counter_ns()
            data.sendto(pkt, client[0])
            k += 1
    srv = threading.Thread(target=server, daemon=True)
    srv.start()
    run_high(cfg, duration_s=seconds, key=KEY, telemetry_path=high_csv, handle_signals=False, realtime=False,
             log=lambda m: None)
    stop_srv.set()
    srv.join(2)
    stop_low.set()
    low.join(5)
    cmd.close()
    data.close()
    from softseg.realtime.telemetry import read_telemetry

    header, rows, _ = read_telemetry(high_csv)
    fi, si = header.index("frame"), header.index("seq")
    lat = []
    for r in rows:
        f, s = int(float(r[fi])), int(float(r[si]))
        if f >= 0 and f in sent_ns and s in first_write:
            lat.append((first_write[s] - sent_ns[f]) / 1e6)
    return {"samples": len(lat), "median_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99), "max_ms": max(lat or [math.nan])}


def bench_virtual_rig_processes(seconds):
    """The real programs as processes on the virtual rig: the timing the tests no longer assert.

    The high level is SIGKILLed at ``seconds - 1.5``: the time until the three DACs are at p_safe (target
    <= 50 ms: the 25 ms watchdog plus the safe slew and one period), the low level's watchdog periods and
    deadline misses, and the share of the 120 Hz frames the high level handled (target >= 98 %).
    """
    from softseg.design.simulation.cosim import CoSimulation
    from softseg.design.simulation.scenario import load_scenario
    from softseg.design.virtual.virtual_rig import run_virtual_rig
    from softseg.realtime.telemetry import read_telemetry

    sc = load_scenario("object")
    dur = max(4.0, float(seconds))
    with tempfile.TemporaryDirectory() as d:
        sim = CoSimulation()
        try:
            res = run_virtual_rig(sc, duration_s=dur, out_dir=Path(d) / "rig", sim=sim,
                                  faults={"kill_high_at_s": dur - 1.5})
        finally:
            sim.close()
        header, rows, _ = read_telemetry(Path(d) / "rig" / "high.csv")   # the killed program printed no summary
        i_frame = header.index("frame")
        frames = sum(1 for r in rows if int(r[i_frame]) >= 0)
    low, f = res["low"], res["faults"]
    killed_at = f.get("killed_at_s") or dur
    return {"seconds": dur, "safe_after_kill_ms": f.get("safe_after_ms"), "target_ms": 50.0,
            "safe_after_kill": "PASS" if (f.get("safe_after_ms") or math.inf) <= 50.0 else "MISS",
            "low_watchdog_periods": low.get("states", {}).get("watchdog"), "low_periods": low.get("periods"),
            "low_overruns": low.get("overruns"), "low_skipped_periods": low.get("skipped_periods"),
            "low_jitter_us_p99": low.get("jitter_us_p99"),
            "frames_handled_fraction": frames / (killed_at * 120.0 + 1),
            "fmu_overruns": res["result"].provenance.get("fmu_overruns")}


def _receiver_cost(n=4000):
    """Seconds per datagram of CommandReceiver.poll on a full queue: random junk, and well-formed junk (HMAC)."""
    from softseg.realtime.link import pack_command

    out = {}
    for kind in ("random", "wellformed"):
        rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=1.0, max_drain=n, max_mac=n)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(n):
                pkt = os.urandom(78) if kind == "random" else pack_command(os.urandom(32), i + 1, time.time(),
                                                                           (1.0, 1.0, 1.0))
                s.sendto(pkt, rx.address)
        t0 = time.perf_counter()
        rx.poll(0.0)
        dt = time.perf_counter() - t0
        read = sum(v for k, v in rx.counters.items() if k != "superseded")
        out[f"{kind}_us_per_datagram"] = dt / max(read, 1) * 1e6
        out[f"{kind}_queued_read"] = f"{read}/{n}"   # the kernel's buffer may hold fewer than were sent
        rx.close()
    return out


def _flooder(address, junk_rate, wellformed_every, stop, count):
    """Junk datagrams to ``address`` at ``junk_rate``/s in bursts of 50 (1 in ``wellformed_every`` well-formed)."""
    from softseg.realtime.link import pack_command

    junk = [os.urandom(78) for _ in range(64)]
    bad_key = os.urandom(32)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        t0, n = time.perf_counter(), 0
        while not stop.is_set():
            for _ in range(50):
                n += 1
                if wellformed_every and n % wellformed_every == 0:
                    pkt = pack_command(bad_key, 2**62 + n, time.time(), (25.0, 25.0, 25.0))
                else:
                    pkt = junk[n % 64]
                try:
                    s.sendto(pkt, address)
                except OSError:
                    pass
            count.value = n
            ahead = n / junk_rate - (time.perf_counter() - t0)
            if ahead > 0:
                time.sleep(ahead)


def _flood_run(seconds, junk_rate, wellformed_every):
    from softseg.realtime.i2c import LowLevelIO
    from softseg.realtime.lowlevel import LowLevel

    cfg = _config(_port(), _port(), _port())
    rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.05, max_drain=cfg.link.max_drain,
                         max_mac=cfg.link.max_mac)
    io = LowLevelIO(EmulatedBus(dac_vref_v=3.3), cfg.calibration, p_safe_psi=1.0, register_atexit=False)
    low = LowLevel(cfg, io, rx)
    tx = CommandSender(KEY, rx.address)
    done = threading.Event()
    sent = {"junk": 0}

    def sender():
        while not done.is_set():
            tx.send((5.0, 5.0, 5.0))
            time.sleep(1 / 120)

    states = []

    def step(k):
        low.step(k)
        states.append(low.state)
    import multiprocessing as mp

    th = threading.Thread(target=sender, daemon=True)
    th.start()
    ctx = mp.get_context("fork")
    junk_sent = ctx.Value("q", 0)
    stop_flood = ctx.Event()
    # the flooder is its own process: a thread would compete with the loop for the GIL, not for the socket
    flood = ctx.Process(target=_flooder, args=(rx.address, junk_rate, wellformed_every, stop_flood, junk_sent),
                        daemon=True) if junk_rate else None
    if flood is not None:
        flood.start()
    t0 = time.perf_counter()
    st = FixedRateLoop(120.0).run(step, int(seconds * 120))
    wall = time.perf_counter() - t0
    done.set()
    stop_flood.set()
    if flood is not None:
        flood.join(5)
    th.join(2)
    sent["junk"] = junk_sent.value
    tx.close()
    rx.close()
    n = max(len(states), 1)
    swings = sum(1 for a, b in zip(states, states[1:]) if a == "run" and b != "run")
    return {"junk_target_per_s": junk_rate, "junk_sent_per_s": round(sent["junk"] / wall),
            "accepted_per_s": round(rx.counters["accepted"] / wall, 1),
            "run_pct": round(100 * states.count("run") / n, 1), "flood_pct": round(100 * states.count("flood") / n, 1),
            "watchdog_pct": round(100 * states.count("watchdog") / n, 1), "swings": swings,
            "exec_us_p99": round(st["exec_us_p99"]), "overruns": st["overruns"],
            "link": {k: v for k, v in rx.counters.items() if v}, "rcvbuf_bytes": rx.rcvbuf_bytes}


def bench_flood(seconds, rates=(0, 10_000, 25_000, 40_000, 135_000, 400_000, 0)):
    """The low level under junk floods (random datagrams, 1 in 100 well-formed with a wrong key)."""
    out = {"receiver_cost": _receiver_cost()}
    out["runs"] = [_flood_run(seconds, r, 100) for r in rates]
    return out


class _HL:
    """What WatchPublisher.publish reads of a HighLevel."""

    t, mode, state = 0.0, "normal", "run"
    counts = {"frames": 0, "invalid": 0, "sent": 0, "hold": 0, "safe": 0, "nonfinite": 0, "send_errors": 0,
              "bad_timestamp": 0, "implausible": 0}


def _watch_case(n, rate_hz, target, reports=None, report_tx=None):
    from softseg.realtime.controllers import Command
    from softseg.realtime.watch import WatchPublisher

    pub = WatchPublisher(target, rate_hz, p_max_psi=25.0, delta_th1_nm=0.04, delta_th2_nm=0.015, reports=reports)
    hl = _HL()
    cmd = Command((1.0, 2.0, 3.0), 1.5, 1.5, False, "normal", 0.01, 0.2, 0.0)
    out = []
    gc.disable()
    try:
        for k in range(n):
            now = k / 120
            hl.t = now
            hl.counts["frames"] = k
            if report_tx is not None:
                report_tx.send_report("run", k, (1.0, 2.0, 3.0), 1.0)   # what the low level sends each period
            t0 = time.perf_counter_ns()
            pub.publish(now, hl, (1.0, 2.0, 3.0), 0.19, 0.2, cmd, k, k, 12.0)
            out.append(time.perf_counter_ns() - t0)
    finally:
        gc.enable()
        pub.close()
    return {"n": n, "rate_hz": rate_hz, "sent": pub.sent, "errors": pub.errors, "p50_us": _pct(out, 50) / 1e3,
            "p99_us": _pct(out, 99) / 1e3, "max_us": max(out) / 1e3}


_WATCHER = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    s.recv(2048)
"""
_FLOODER = """
import os, socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
port = int(sys.argv[1])
while True:
    s.sendto(os.urandom(64), ("127.0.0.1", port))
"""


def bench_watch(n=20000):
    """The watcher (and the flooder) in processes of their own, as on the rig where they are another machine."""
    import subprocess

    from softseg.realtime.link import ReportReceiver, ReportSender

    res = {}
    watcher = subprocess.Popen([sys.executable, "-c", _WATCHER], stdout=subprocess.PIPE, text=True)
    flooder = None
    try:
        target = ("127.0.0.1", int(watcher.stdout.readline()))
        res["live_watcher_120hz"] = _watch_case(n, 120.0, target)
        res["live_watcher_30hz"] = _watch_case(n, 30.0, target)
        res["absent_watcher_120hz"] = _watch_case(n, 120.0, ("127.0.0.1", _port()))
        flooder = subprocess.Popen([sys.executable, "-c", _FLOODER, str(target[1])])
        time.sleep(0.5)
        res["flooded_watcher_120hz"] = _watch_case(n, 120.0, target)
        flooder.kill()
        flooder.wait()
        flooder = None
        reports = ReportReceiver(KEY, ("127.0.0.1", 0), max_age_s=1.0, max_drain=6, max_mac=2)
        tx = ReportSender(KEY, reports.address)
        res["with_reports_120hz"] = _watch_case(n, 120.0, target, reports=reports, report_tx=tx)
        res["with_reports_30hz"] = _watch_case(n, 30.0, target, reports=reports, report_tx=tx)
        tx.close()
        reports.close()
    finally:
        for proc in (watcher, flooder):
            if proc is not None:
                proc.kill()
                proc.wait()
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each loop measurement (default 60)")
    ap.add_argument("--json", help="also write the figures as JSON")
    ap.add_argument("--only", default="controller,low,high,latency,flood,virtual,watch",
                    help="comma-separated sections (default all)")
    a = ap.parse_args(argv)
    only = set(a.only.split(","))
    res = {}
    if "controller" in only:
        res["controller_step"] = bench_controller()
        print("controller + allocation step:", json.dumps(res["controller_step"]))
    if "low" in only:
        res["low_level_120hz"] = bench_low(a.seconds)
        print("low level at 120 Hz:", json.dumps(res["low_level_120hz"]))
    if "high" in only:
        res["high_level_120hz"] = bench_high(a.seconds)
        print("high level work at 120 Hz:", json.dumps(res["high_level_120hz"]))
    if "latency" in only:
        res["frame_to_dac"] = bench_latency(min(a.seconds, 20.0))
        print("NatNet frame -> DAC write:", json.dumps(res["frame_to_dac"]))
    if "flood" in only:
        res["flood"] = bench_flood(min(a.seconds, 5.0))
        print("receiver cost:", json.dumps(res["flood"]["receiver_cost"]))
        for r in res["flood"]["runs"]:
            print("flood:", json.dumps(r))
    if "virtual" in only:
        res["virtual_rig_processes"] = bench_virtual_rig_processes(min(a.seconds, 10.0))
        print("virtual rig, programs as processes, high level SIGKILLed:", json.dumps(res["virtual_rig_processes"]))
    if "watch" in only:
        res["watch"] = bench_watch()
        for name, r in res["watch"].items():
            print(f"watch stream, {name}:", json.dumps(r))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
