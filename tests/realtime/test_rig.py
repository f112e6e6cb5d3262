"""The rig's two programs (softseg.realtime.lowlevel / highlevel) and rig.toml, with fakes and on loopback."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from softseg.errors import SoftsegError
from softseg.realtime.highlevel import HighLevel, make_controller_from, run_high, trapezoid
from softseg.realtime.link import FLAG_SAFE, CommandReceiver, CommandSender, create_key_file
from softseg.realtime.lowlevel import LowLevel, run_low
from softseg.realtime.natnet import Frame, RigidBody
from softseg.realtime.rigconfig import load_rig_config
from softseg.realtime.telemetry import read_telemetry
from tests.support.blocked import PI_ALLOWED, loaded_packages, run_blocked
from tests.support.rig import CAL, KEY, Clock, FakeIO, FakeRx, FakeSender
from tests.support.rig import rig_config as _cfg

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------------------- rig.toml
def test_example_rig_toml_loads():
    c = load_rig_config(ROOT / "examples" / "rig.toml")
    assert c.calibration.dac_channels == (0, 1, 2) and c.calibration.mux_address == 0x70
    assert c.safety.p_max_psi <= c.calibration.p_max_psi
    assert c.calibration.code_max == c.calibration.dac_code(c.safety.p_max_psi)
    assert c.natnet_version == (4, 1)


@pytest.mark.parametrize("tables, words", [
    ({"safety": {"p_max_psi": 25.0, "watchdg_ms": 3}}, ["test-rig.toml", "safety.watchdg_ms"]),
    ({"safety": {"p_max_psi": -1.0}}, ["safety.p_max_psi", "0.1..200"]),
    ({"safety": {"p_max_psi": 30.0}}, ["safety.p_max_psi", "calibration"]),
    ({"low": {"command_port": 70000}}, ["low.command_port"]),
    ({"mocap": {"multicast": "yes"}}, ["mocap.multicast"]),
    ({"link": {"hmac_key": "00112233"}}, ["link.hmac_key", "key material"]),
    ({"link": {"key": "abc"}}, ["link.key", "no secrets"]),
    ({"bogus": {}}, ["unknown key 'bogus'"]),
])
def test_bad_rig_toml_is_one_line_naming_the_key(tables, words):
    with pytest.raises(SoftsegError) as e:
        _cfg(**tables)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_rig_toml_file_errors_name_the_file(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text('[link]\nsecret = "x"\n')
    with pytest.raises(SoftsegError, match=str(p)):
        load_rig_config(p)


def realtime_modules() -> list[str]:
    root = SRC / "softseg" / "realtime"
    return sorted(".".join(["softseg", "realtime", *p.relative_to(root).with_suffix("").parts]).removesuffix(
        ".__init__") for p in root.rglob("*.py"))


def test_programs_import_on_a_pi():
    # every module of softseg.realtime imports with the workstation's packages blocked ...
    modules = realtime_modules()
    assert {"softseg.realtime.supervise", "softseg.realtime.lowlevel", "softseg.realtime.install_check"} <= set(
        modules)
    assert not any(m.startswith("softseg.deploy") for m in modules)   # the workstation's tooling lives apart
    r = run_blocked("".join(f"import {m}\n" for m in modules))
    assert r.returncode == 0, r.stderr


def test_programs_load_only_the_allowlist():
    # ... and, nothing blocked, loads nothing beyond the standard library, numpy and smbus2 (an allowlist: a
    # new dependency fails here whatever its name)
    r, loaded = loaded_packages("".join(f"import {m}\n" for m in realtime_modules()))
    assert r.returncode == 0, r.stderr
    assert "numpy" in loaded and set(loaded) <= PI_ALLOWED, loaded


def test_the_allowlist_check_sees_a_new_dependency():
    r, loaded = loaded_packages("import softseg.realtime.telemetry\nimport pytest\n")
    assert r.returncode == 0, r.stderr
    assert "pytest" in loaded and not set(loaded) <= PI_ALLOWED


# ---------------------------------------------------------------------------------------------------- low level
def _low(**tables):
    cfg = _cfg(**tables)
    rx, io, clk = FakeRx(), FakeIO(), Clock()
    return LowLevel(cfg, io, rx, clock=clk), rx, io, clk


def test_waits_at_safe_before_the_first_command():
    low, rx, io, clk = _low()
    for _ in range(5):
        low.step()
        clk.t += 1 / 120
    assert low.state == "wait" and io.written[-1] == (0.0, 0.0, 0.0)


def test_slew_limit_and_clamp():
    low, rx, io, clk = _low()
    step = 100.0 / 120.0
    outs = []
    for _ in range(60):
        rx.give((40.0, 10.0, 0.0))     # 40 psi: above p_max
        low.step()
        clk.t += 1 / 120
        outs.append(io.written[-1])
    assert low.state == "run"
    for a, b in zip(outs, outs[1:]):
        assert all(abs(y - x) <= step + 1e-12 for x, y in zip(a, b))
    assert outs[0][0] == pytest.approx(step)
    assert max(o[0] for o in outs) == 25.0 and outs[-1] == (25.0, 10.0, 0.0)


def test_watchdog_ramps_to_safe_after_watchdog_ms():
    low, rx, io, clk = _low()
    for _ in range(30):
        rx.give((5.0, 5.0, 5.0))
        low.step()
        clk.t += 1 / 120
    assert io.written[-1] == (5.0, 5.0, 5.0)
    t_last = clk.t - 1 / 120
    states = []
    for _ in range(20):                 # no new command from here on
        low.step()
        states.append((clk.t - t_last, low.state, io.written[-1][0]))
        clk.t += 1 / 120
    for dt, st, p in states:
        if dt <= 0.025:
            assert st == "run" and p == 5.0
        else:
            assert st == "watchdog"
    ramp = [p for dt, st, p in states if st == "watchdog"]
    assert ramp[0] == pytest.approx(5.0 - 1000.0 / 120)  or ramp[0] == 0.0
    assert ramp[-1] == 0.0 and low.t_safe_reached is not None
    # a new valid command resumes
    rx.give((2.0, 2.0, 2.0))
    low.step()
    assert low.state == "run"


def test_safe_flag_goes_to_safe_and_back():
    low, rx, io, clk = _low()
    rx.give((3.0, 3.0, 3.0))
    for _ in range(10):
        low.step()
        clk.t += 1 / 120
    rx.give((3.0, 3.0, 3.0), FLAG_SAFE)
    low.step()
    assert low.state == "safe_request" and io.written[-1] == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("where", ["command", "measured"])
def test_nan_anywhere_latches_safe(where):
    low, rx, io, clk = _low()
    for _ in range(20):
        rx.give((5.0, 5.0, 5.0))
        low.step()
        clk.t += 1 / 120
    if where == "command":
        rx.give((5.0, math.nan, 5.0))
    else:
        io.meas = (1.0, math.inf, 1.0)
    low.step()
    assert low.state == "fault_nonfinite" and io.written[-1] == (0.0, 0.0, 0.0)
    io.meas = (1.0, 1.0, 1.0)
    for _ in range(5):                  # latched: good commands do not bring it back
        rx.give((5.0, 5.0, 5.0))
        clk.t += 1 / 120
        low.step()
    assert low.state == "fault_nonfinite" and io.written[-1] == (0.0, 0.0, 0.0)


def _run_low_thread(cfg, bus, **kw):
    """run_low in a thread with a loopback receiver; returns (thread, result dict, sender, stop)."""
    from softseg.realtime.link import CommandReceiver

    rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.5)
    tx = CommandSender(KEY, rx.address)
    stop = threading.Event()
    out = {}

    def target():
        out.update(run_low(cfg, bus, stop, receiver=rx, telemetry_path="", realtime=False, log=lambda m: None, **kw))
    th = threading.Thread(target=target, daemon=True)
    th.start()
    return th, out, tx, stop


def test_i2c_fault_burst_goes_safe_and_stops():
    from softseg.design.virtual.i2c_emulator import EmulatedBus

    cfg = _cfg(safety={"watchdog_ms": 1000.0})   # the sender's thread may be late: no watchdog in this test
    bus = EmulatedBus(dac_vref_v=cfg.calibration.dac_vref_v)
    bus.fault_at = {40, 41}             # a short burst: absorbed by the retries
    th, out, tx, stop = _run_low_thread(cfg, bus, n_periods=600)
    t_end = time.monotonic() + 5.0
    while len(bus.log) < 400 and time.monotonic() < t_end:
        tx.send((8.0, 8.0, 8.0))
        time.sleep(1 / 120)
    assert bus.dacs[0].code > 0         # running at the command
    n = len(bus.log)
    bus.fault_at = set(range(n + 5, n + 35))   # a long burst: the fault
    while th.is_alive() and time.monotonic() < t_end:
        tx.send((8.0, 8.0, 8.0))
        time.sleep(1 / 120)
    th.join(2.0)
    stop.set()
    tx.close()
    assert not th.is_alive()
    assert out["stopped_by"] == "i2c_fault" and out["final_state"] == "fault_i2c" and out["safe_written"]
    assert out["i2c_retries"] >= 2
    assert [d.code for d in bus.dacs.values()] == [cfg.calibration.dac_code(0.0)] * 3


_CHILD = """
import json, sys
from softseg.design.virtual.i2c_emulator import EmulatedBus
from softseg.realtime.lowlevel import run_low
from softseg.realtime.rigconfig import load_rig_config
cfg = load_rig_config(sys.argv[1])
bus = EmulatedBus(dac_vref_v=cfg.calibration.dac_vref_v)
stats = run_low(cfg, bus, realtime=False, on_ready=lambda rx: print("ready", flush=True), log=lambda m: None)
print(json.dumps({"codes": [d.code for d in bus.dacs.values()], "volts": bus.dac_volts,
                  "stopped_by": stats["stopped_by"], "safe_written": stats["safe_written"]}), flush=True)
"""


def _rig_file(tmp_path, port, **extra) -> Path:
    key = create_key_file(tmp_path / "link.key")
    cal = "\n".join(f"{k} = {v}" for k, v in CAL.items())
    text = textwrap.dedent(f"""
        [low]
        host = "127.0.0.1"
        bind = "127.0.0.1"
        command_port = {port}
        rate_hz = 120.0
        [i2c.calibration]
        {{cal}}
        [safety]
        p_max_psi = 25.0
        p_safe_psi = 1.0
        watchdog_ms = 25.0
        [link]
        key_file = "{key}"
        max_age_ms = 200.0
        [telemetry]
        low = "{tmp_path / 'low.csv'}"
        high = "{tmp_path / 'high.csv'}"
        """).replace("{cal}", cal)
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def test_sigterm_writes_the_safe_output_before_exit(tmp_path):
    port = _free_port()
    rig = _rig_file(tmp_path, port)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(rig)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "ready"
        from softseg.realtime.link import load_key

        with CommandSender(load_key(tmp_path / "link.key"), ("127.0.0.1", port)) as tx:
            for _ in range(40):
                tx.send((10.0, 10.0, 10.0))
                time.sleep(1 / 120)
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    cfg = load_rig_config(rig)
    assert res["stopped_by"] == "SIGTERM" and res["safe_written"]
    assert res["codes"] == [cfg.calibration.dac_code(1.0)] * 3
    header, rows, _ = read_telemetry(tmp_path / "low.csv")
    i = header.index("p_cmd_1_psi")
    assert max(float(r[i]) for r in rows) == pytest.approx(10.0)   # it was running at 10 psi before


# ---------------------------------------------------------------------------------------------------- high level
def _frame(n, ts, theta=0.05, valid=True, body=1):
    from softseg.plant_fmu import Parameters, segment_math

    pos = segment_math.tip_position(theta, Parameters())
    return Frame(n, ts, [RigidBody(body, tuple(pos), (0.0, 0.0, 0.0, 1.0), 0.0, valid)])


def test_high_level_holds_then_goes_safe_after_mocap_timeout():
    cfg = _cfg(safety={"mocap_timeout_ms": 100.0, "p_safe_psi": 0.5})
    ctrl, est = make_controller_from(cfg)
    clk = Clock()
    tx = FakeSender(clk)
    hl = HighLevel(cfg, ctrl, est, tx, trapezoid())
    for k in range(60):
        assert hl.on_frame(_frame(k, k / 120), clk.t)
        clk.t += 1 / 120
    last_p = tx.sent[-1][1]
    t_last = clk.t - 1 / 120
    n0 = len(tx.sent)
    for k in range(60):                 # invalid frames then nothing: 0.5 s
        if k < 10:
            hl.on_frame(_frame(60 + k, (60 + k) / 120, valid=False), clk.t)
        else:
            hl.on_idle(clk.t)
        clk.t += 1 / 120
    after = tx.sent[n0:]
    assert after, "nothing sent while frames were missing"
    for t, p, flags in after:
        if t - t_last <= 0.1:
            assert flags == 0 and p == last_p          # hold
        else:
            assert flags == FLAG_SAFE and p == (0.5, 0.5, 0.5)
    first_safe = min(t for t, p, f in after if f & FLAG_SAFE)
    assert 0.1 < first_safe - t_last <= 0.1 + 2 / 120
    assert hl.state == "safe" and hl.counts["invalid"] == 10
    # frames come back: commands again
    # (a timestamp consistent with the local clock: one that leaps ahead of it is dropped)
    assert hl.on_frame(_frame(200, clk.t - 100.0), clk.t) and tx.sent[-1][2] == 0 and hl.state == "run"


class SimClock(Clock):
    """A monotonic clock that only the fake client moves (``ns`` for the loop's timing)."""

    def ns(self):
        return round(self.t * 1e9)


class FakeClient:
    """Frames at 120 Hz for ``n`` frames, then silence; on the real clock, or moving ``sim`` (no sleeping)."""

    def __init__(self, n, sim: SimClock | None = None):
        self.sim = sim
        self.n, self.k, self.t0 = n, 0, (sim.t if sim else time.monotonic())
        self.frames = self.malformed = 0

    def receive(self, timeout_s=0.1):
        due = self.t0 + self.k / 120
        if self.k >= self.n:
            if self.sim:
                self.sim.t += timeout_s
            else:
                time.sleep(timeout_s)
            return None
        if self.sim:
            self.sim.t = max(self.sim.t, due)
        else:
            time.sleep(max(0.0, due - time.monotonic()))
        self.k += 1
        return _frame(self.k, self.k / 120)


def test_run_high_goes_safe_without_frames_and_ends():
    cfg = _cfg(safety={"mocap_timeout_ms": 100.0})
    sim = SimClock()
    tx = FakeSender(sim)
    st = run_high(cfg, client=FakeClient(36, sim), sender=tx, duration_s=0.8, telemetry_path="", realtime=False,
                  log=lambda m: None, clock=sim, clock_ns=sim.ns)
    assert st["counts"]["frames"] == 36 and st["final_state"] == "safe" and st["stopped_by"] == "duration"
    run_sends = [t for t, p, f in tx.sent if f == 0]
    t_last_frame = run_sends[35]                          # one command per frame, then holds
    assert len(run_sends) > 36 and all(t - t_last_frame <= 0.1 + 1e-9 for t in run_sends[36:])
    first_safe = min(t for t, p, f in tx.sent if f & FLAG_SAFE)
    # hold for mocap_timeout_ms (re-sent at the frame rate), then FLAG_SAFE at the next send (wait: 1/240 s)
    assert 0.1 < first_safe - t_last_frame <= 0.1 + 1 / 120 + 1 / 240 + 1e-9
    assert all(f & FLAG_SAFE for t, p, f in tx.sent if t >= first_safe)


def test_high_and_low_on_loopback(tmp_path):
    """The two programs together: real link, emulated bus, fake mocap; commands reach the DACs."""
    from softseg.design.virtual.i2c_emulator import EmulatedBus
    from softseg.realtime.link import load_key

    port = _free_port()
    cfg = load_rig_config(_rig_file(tmp_path, port))
    bus = EmulatedBus(dac_vref_v=cfg.calibration.dac_vref_v)
    rx = CommandReceiver(load_key(cfg.link.key_file), ("127.0.0.1", port), max_age_s=0.2)
    stop = threading.Event()
    low_out = {}
    th = threading.Thread(target=lambda: low_out.update(run_low(cfg, bus, stop, receiver=rx, realtime=False,
                                                                log=lambda m: None)), daemon=True)
    th.start()
    try:
        st = run_high(cfg, client=FakeClient(60), duration_s=0.6, realtime=False, log=lambda m: None)
    finally:
        stop.set()
        th.join(5)
    assert not th.is_alive()
    assert st["counts"]["frames"] == 60
    # real threads and sockets on a shared machine: how many periods ran is scheduling (the lockstep rig counts)
    assert low_out["states"]["run"] > 0 and low_out["link"]["accepted"] > 0 and low_out["link"]["bad_mac"] == 0
    header, rows, _ = read_telemetry(tmp_path / "high.csv")
    assert header[:5] == ["t_s", "p_1_psi", "p_2_psi", "p_3_psi", "theta_deg"] and len(rows) >= 60
    assert [d.code for d in bus.dacs.values()] == [cfg.calibration.dac_code(1.0)] * 3   # safe at the end


# ---------------------------------------------------------------------------------------------------- CLI
def _cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.run([sys.executable, "-m", "softseg.cli", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=60)


def test_cli_rig_errors_are_one_line(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text('[safety]\np_max_psi = 25.0\nwatchdog = 1\n')
    for action in ("low", "high"):
        r = _cli("rig", action, "--rig", str(bad), "--no-realtime")
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "safety.watchdog" in r.stderr
    ok = _rig_file(tmp_path, _free_port())
    os.chmod(tmp_path / "link.key", 0o644)
    r = _cli("rig", "low", "--rig", str(ok), "--no-realtime")
    assert r.returncode == 2 and "chmod 600" in r.stderr and r.stderr.count("\n") == 1


def test_cli_keygen(tmp_path):
    r = _cli("rig", "keygen", str(tmp_path / "k.key"))
    assert r.returncode == 0 and (os.stat(tmp_path / "k.key").st_mode & 0o777) == 0o600
    r = _cli("rig", "keygen", str(tmp_path / "k.key"))
    assert r.returncode == 2 and "not overwriting" in r.stderr


# ---------------------------------------------------------------------------------------------------- remote bus
def test_remote_bus_runs_the_i2c_driver_against_the_emulator():
    from softseg.design.virtual.i2c_emulator import EmulatedBus
    from softseg.realtime.i2c import I2CFault, LowLevelIO
    from softseg.realtime.remote_bus import RemoteBus, serve_request

    emu = EmulatedBus(dac_vref_v=3.3, ain=(1.0, 1.5, 2.0, 0.0))
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(0.05)
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            try:
                data, addr = srv.recvfrom(65536)
            except TimeoutError:
                continue
            reply = serve_request(emu, data)
            if reply:
                srv.sendto(reply, addr)
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        bus = RemoteBus(f"127.0.0.1:{srv.getsockname()[1]}")
        io = LowLevelIO(bus, CAL, register_atexit=False)
        codes = io.set_pressures((5.0, 10.0, 40.0))
        assert [d.code for d in emu.dacs.values()] == list(codes) and codes[2] == io.cal.code_max
        p = io.read_pressures()
        assert p == pytest.approx(((1.0 - 0.5) * 25, (1.5 - 0.5) * 25, (2.0 - 0.5) * 25), abs=0.01)
        emu.fail_next(10)                       # the emulator's errors arrive as OSError: retries, then I2CFault
        with pytest.raises(I2CFault):
            io.set_pressures((1.0, 1.0, 1.0))
        with pytest.raises(OSError):
            RemoteBus("127.0.0.1:9", timeout_s=0.05).read_byte(0x70)   # nobody there: a timeout, not a hang
        bus.close()
    finally:
        stop.set()
        th.join(2)
        srv.close()


# ---------------------------------------------------------------------------------------------------- status files
def test_controller_that_raises_is_a_non_finite_output_sent_as_flag_safe():
    cfg = _cfg(safety={"p_safe_psi": 0.5})
    _, est = make_controller_from(cfg)

    class Overflowing:                     # what absurd gains do: the allocator refuses u = inf
        def step(self, *a):
            raise ValueError("PressureAllocator.allocate: u must be finite, got -inf")

    clk = Clock()
    tx = FakeSender(clk)
    hl = HighLevel(cfg, Overflowing(), est, tx, trapezoid())
    for k in range(5):
        assert hl.on_frame(_frame(k, k / 120), clk.t)
        clk.t += 1 / 120
    assert all(f == FLAG_SAFE and p == (0.5, 0.5, 0.5) for _, p, f in tx.sent)
    assert hl.counts["nonfinite"] == 5 and hl.state == "safe"


def test_high_status_file_first_second_matches_the_frames_sent(tmp_path):
    """Reference: the fake NatNet client paces 240 frames at 120 Hz."""
    from softseg.realtime.status import read_status

    cfg = _cfg()
    path = tmp_path / "state" / "high.json"
    sim = SimClock()
    run_high(cfg, client=FakeClient(240, sim), sender=FakeSender(sim), duration_s=1.9, telemetry_path="",
             realtime=False, log=lambda m: None, status_path=path, clock=sim, clock_ns=sim.ns)
    st = read_status(path)
    fs = st["first_second"]
    assert fs["n"] == 120 and fs["counts"]["frames"] == 120 and fs["counts"]["nonfinite"] == 0
    # exact but for the clock's 1 ns resolution
    assert fs["rate_hz"] == pytest.approx(120.0, rel=1e-6) and fs["gap_us_max"] == pytest.approx(1e6 / 120, rel=1e-6)
    # the simulated clock does not move while a frame is handled
    assert fs["frame_to_send_us_p50"] == fs["frame_to_send_us_p99"] == fs["frame_to_send_us_max"] == 0.0
    assert st["running"] is False and st["stopped_by"] == "duration" and st["program"] == "high"
    from softseg.realtime.gains import Gains, gains_hash
    assert st["controller_sha256"] == gains_hash(Gains()) and st["bundle"] is None


def test_low_status_file_counts_overruns_as_the_loop_does(tmp_path):
    """window_stats' overrun rule (jitter + exec >= period) against FixedRateLoop's own counter."""
    from softseg.design.virtual.i2c_emulator import EmulatedBus
    from softseg.realtime.scheduler import FixedRateLoop
    from softseg.realtime.status import read_status, window_stats

    loop = FixedRateLoop(200.0)
    loop.run(lambda k: time.sleep(0.008) if k % 10 == 3 else None, 100)
    n, jit, exe = loop.samples(0)
    assert n == 100 and loop.overruns >= 5
    assert window_stats(jit, exe, loop.period_ns)["overruns"] == loop.overruns

    cfg = _cfg(safety={"p_safe_psi": 1.0})
    cal = cfg.calibration
    bus = EmulatedBus(mux_address=cal.mux_address, dac_address=cal.dac_address, adc_address=cal.adc_address,
                      dac_channels=cal.dac_channels, adc_channel=cal.adc_mux_channel, dac_vref_v=cal.dac_vref_v,
                      analog=lambda ain: 0.54)
    path = tmp_path / "low.json"
    th, out, tx, stop = _run_low_thread(cfg, bus, status_path=path)
    # until the loop has run its first second (however late this busy machine starts the thread), then a little
    t_end, sent_after = time.monotonic() + 30.0, 0
    while time.monotonic() < t_end and sent_after < 30:
        tx.send((2.0, 2.0, 2.0))
        time.sleep(1 / 120)
        st = read_status(path) if path.exists() else None
        sent_after += bool(st and st.get("first_second"))
    stop.set()
    th.join(10)
    st = read_status(path)
    assert st["first_second"]["n"] == round(cfg.low.rate_hz)
    assert st["periods"] == out["periods"] and st["overruns"] == out["overruns"]
    assert st["running"] is False and st["stopped_by"] == "stop" and st["safe_written"] is True
    assert st["link"]["accepted"] == out["link"]["accepted"] > 100 and st["state"] == out["final_state"]
