"""The high level's live stream: the datagram format, the rate limit, and that it changes nothing.

* The format: little-endian standard sizes (the struct string starts with ``<``; the size is the hand sum
  of the fields), every field decoded as packed (floats bit for bit, NaN included), junk refused.
* The stream of a lockstep run decodes to the loop's own values exactly: each datagram against the high
  level's telemetry row of the same period (high.csv, written by ``repr``: exact).
* The rate limit counts the datagrams of a hand derivation (frames at k/120 s, one per 1/rate).
* A dead, absent or refusing watcher and a flood of junk at the watch port or at the publisher's socket
  leave the run bit for bit the same: trace, the programs' counters and the link's.
"""

from __future__ import annotations

import math
import os
import random
import socket
import struct
import threading
import time

import pytest

from softseg.errors import SoftsegError
from softseg.realtime.columns import WATCH_FIELDS as FIELDS
from softseg.realtime.telemetry import read_telemetry
from softseg.realtime.watch import MAGIC, PACKET, WatchPublisher, pack_watch, unpack_watch

SHORT = """
name = "watch-short"
duration_s = 3.0
[reference]
start_deg = 0.0
peak_deg = 8.0
rate_deg_s = 3.0
t_start_s = 0.5
hold_s = 5.0
[obstacle]
angle_deg = 4.0
remove_at_s = 6.0
"""
_SIZES = {"4s": 4, "H": 2, "Q": 8, "q": 8, "d": 8, "B": 1}   # the standard sizes, by hand


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("scenario") / "watch_short.toml"
    p.write_text(SHORT)
    return p


class Recorder:
    """A socket that keeps what was sent (and can refuse, as a dead watcher's host does)."""

    def __init__(self, fail_after: int | None = None, exc=ConnectionRefusedError):
        self.sent: list[bytes] = []
        self.fail_after, self.exc = fail_after, exc

    def sendto(self, data, address):
        if self.fail_after is not None and len(self.sent) >= self.fail_after:
            raise self.exc("watcher gone")
        self.sent.append(bytes(data))
        return len(data)


def _values(**over):
    v = {name: 0 for name, _ in FIELDS[2:]}
    v.update(mode="normal", state="run", low_state=None, saturated=0)
    v.update(over)
    return v


# ---- the format -----------------------------------------------------------------------------------------

def test_the_datagram_has_a_fixed_little_endian_layout():
    assert PACKET.format.startswith("<")
    assert PACKET.size == sum(_SIZES[code] for _, code in FIELDS)
    data = pack_watch(_values(seq=0x0102030405060708, t_s=1.5))
    assert data[:4] == MAGIC and data[4:6] == b"\x02\x00"                 # version 2, little-endian
    assert data[6:14] == bytes.fromhex("0807060504030201")                # seq, least significant byte first
    assert data[14:22] == struct.pack("<d", 1.5) == bytes.fromhex("000000000000f83f")


def test_every_field_round_trips_exactly():
    rng = random.Random(3)
    for _ in range(200):
        v = _values()
        for name, code in FIELDS[2:]:
            if code == "d":
                v[name] = rng.choice([rng.uniform(-1e3, 1e3), math.nan, math.inf, -0.0, 5e-324])
            elif code in ("Q",):
                v[name] = rng.randrange(2**64)
            elif code == "q":
                v[name] = rng.randrange(-2**63, 2**63)
        v.update(mode=rng.choice(["normal", "compliant", "recovery"]),
                 state=rng.choice(["wait", "run", "hold", "safe"]), low_state=rng.choice([None, "run", "watchdog"]),
                 saturated=rng.randrange(2))
        d = unpack_watch(pack_watch(v))
        for name, code in FIELDS[2:]:
            if code == "d":
                assert struct.pack("<d", d[name]) == struct.pack("<d", v[name]), name   # bit for bit, NaN too
            elif name == "saturated":
                assert d[name] is bool(v[name])
            else:
                assert d[name] == v[name], name


@pytest.mark.parametrize("junk", [b"", b"SSWT", os.urandom(PACKET.size - 1), os.urandom(PACKET.size + 1),
                                  b"XXXX" + bytes(PACKET.size - 4), MAGIC + b"\x03\x00" + bytes(PACKET.size - 6)])
def test_junk_is_refused(junk):
    with pytest.raises(ValueError):
        unpack_watch(junk)


# ---- the stream of a run --------------------------------------------------------------------------------

def _run(short, out, sim, watch=None):
    from softseg.design.virtual.lockstep import run_lockstep_rig

    return run_lockstep_rig(short, out_dir=out, sim=sim, watch=watch)


def test_the_stream_decodes_to_the_loops_values_exactly(short, tmp_path, sim):
    rec = Recorder()
    pub = WatchPublisher(("127.0.0.1", 9), 120.0, p_max_psi=25.0, delta_th1_nm=0.04, delta_th2_nm=0.015, sock=rec)
    res = _run(short, tmp_path, sim, pub)
    header, rows, _ = read_telemetry(res["high"]["telemetry_path"])
    assert len(rec.sent) == len(rows) == pub.sent > 300            # 120 Hz: one datagram per period
    col = {name: i for i, name in enumerate(header)}
    for k, (data, row) in enumerate(zip(rec.sent, rows)):
        d = unpack_watch(data)
        assert d["seq"] == k
        # the stream carries radians (SI), the telemetry degrees: the same float through math.degrees
        for name, column in (("theta_rad", "theta_deg"), ("theta_ref_rad", "theta_ref_deg"),
                             ("theta_target_rad", "theta_target_deg")):
            a, b = math.degrees(d[name]), float(row[col[column]])
            assert a == b or (math.isnan(a) and math.isnan(b)), (k, name, a, b)
        for name, column in (("t_s", "t_s"), ("delta_hat_nm", "delta_hat"), ("evidence_nm", "evidence_nm"),
                             ("u", "u"), ("u_applied", "u_applied"), ("p_cmd_1_psi", "p_1_psi"),
                             ("p_cmd_2_psi", "p_2_psi"), ("p_cmd_3_psi", "p_3_psi"), ("step_us", "step_us")):
            a, b = d[name], float(row[col[column]])
            assert a == b or (math.isnan(a) and math.isnan(b)), (k, name, a, b)
        assert d["mode"] == row[col["mode"]] and d["state"] == row[col["state"]]
        assert d["link_seq"] == int(row[col["seq"]]) and d["frame"] == int(row[col["frame"]])
        assert d["saturated"] == bool(int(row[col["saturated"]]))
        assert (d["p_max_psi"], d["delta_th1_nm"], d["delta_th2_nm"]) == (25.0, 0.04, 0.015)
    last = unpack_watch(rec.sent[-1])
    # the counters of the last datagram are the high level's at that period: all its frames but none after
    assert last["n_frames"] == res["high"]["counts"]["frames"] and last["n_sent"] == last["n_frames"]
    # the low level's reports arrive one period late: the measured pressure lags the command, and is one
    assert last["low_state"] == "run" and last["n_reports"] > 300
    assert all(math.isfinite(unpack_watch(x)["p_1_psi"]) for x in rec.sent[2:])


@pytest.mark.parametrize("rate_hz", [30.0, 50.0, 1.0])
def test_the_rate_limit_counts_by_hand(short, tmp_path, sim, rate_hz):
    # frames at k/120 s for k = 0..360 (3 s); a datagram at the first frame at or after each n/rate s
    rec = Recorder()
    _run(short, tmp_path, sim, WatchPublisher(("127.0.0.1", 9), rate_hz, sock=rec))
    times = [unpack_watch(x)["t_s"] for x in rec.sent]
    expected = [math.ceil(n / rate_hz * 120 - 1e-6) / 120 for n in range(int(3.0 * rate_hz) + 1)]
    assert times == pytest.approx(expected, abs=1e-9)


def test_a_rate_above_the_loop_rate_is_refused(tmp_path):
    from softseg.design.virtual.virtual_rig import rig_toml_text
    from softseg.realtime.rigconfig import load_rig_config

    text = rig_toml_text(tmp_path, low_port=9, mocap_port=9, data_port=9, controller="smcwndos", gains=None,
                         duration_s=5.0, watch_port=9872)
    (tmp_path / "rig.toml").write_text(text.replace("[watch]\n", "[watch]\nrate_hz = 200.0\n"))
    with pytest.raises(SoftsegError, match=r"rig.toml: watch.rate_hz = 200 must not exceed mocap.rate_hz = 120"):
        load_rig_config(tmp_path / "rig.toml")


def _fingerprint(res) -> tuple:
    low = dict(res["low"])
    low.pop("telemetry", None)          # the writer's own statistics (timing of its flushes)
    low.pop("telemetry_path")           # another folder per run
    return (open(res["trace"], "rb").read(), res["high"]["counts"], res["high"]["final_state"], low,
            res["faults"]["proxy"], res["faults"]["link_delivered"])


@pytest.fixture(scope="module")
def baseline(short, tmp_path_factory, sim):
    """The run without any stream."""
    return _fingerprint(_run(short, tmp_path_factory.mktemp("base"), sim))


@pytest.mark.parametrize("case", ["listening", "absent", "killed", "unreachable"])
def test_a_dead_or_absent_watcher_changes_nothing(short, tmp_path, sim, baseline, case):
    rx = None
    if case == "listening":
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        pub = WatchPublisher(rx.getsockname(), 120.0)
    elif case == "absent":   # a real socket to a port where nobody listens (ICMP port unreachable)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            pub = WatchPublisher(s.getsockname(), 120.0)
    elif case == "killed":   # the watcher dies after 100 datagrams: every later send is refused
        pub = WatchPublisher(("127.0.0.1", 9), 120.0, sock=Recorder(fail_after=100))
    else:
        pub = WatchPublisher(("127.0.0.1", 9), 120.0, sock=Recorder(fail_after=0, exc=OSError))
    try:
        res = _run(short, tmp_path, sim, pub)
    finally:
        pub.close()
        if rx is not None:
            rx.close()
    assert _fingerprint(res) == baseline
    if case == "killed":
        assert pub.sent == 100 and pub.errors > 200
    if case == "unreachable":
        assert pub.sent == 0 and pub.errors > 300


def test_a_flood_of_junk_on_the_watch_port_changes_nothing(short, tmp_path, sim, baseline):
    from softseg.live.stream import UdpWatchReceiver, WatchBuffer

    buf = WatchBuffer(maxlen=10_000)
    rx = UdpWatchReceiver(buf, ("127.0.0.1", 0)).start()
    pub = WatchPublisher(rx.address, 30.0)
    stop, going = threading.Event(), threading.Event()
    flooded = {"n": 0}

    def flood():
        rng = random.Random(7)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            # at least 1000 datagrams whatever the scheduling (the run waits for them), then until it ends
            while (not stop.is_set() or flooded["n"] < 1000) and flooded["n"] < 20_000:
                if flooded["n"] >= 1000:
                    going.set()
                junk = rng.randbytes(rng.choice([0, 1, 64, PACKET.size, PACKET.size, 1400]))
                if rng.random() < 0.3:
                    junk = MAGIC + junk[4:]
                for target in (rx.address, pub.local_address):   # the publisher's port: bound by its first send
                    if target and target[1]:
                        try:
                            s.sendto(junk, target)
                            flooded["n"] += 1
                        except OSError:
                            pass
                if flooded["n"] % 64 == 0:
                    time.sleep(0.0005)   # a flood, not a GIL monopoly: the run must finish in seconds

    threads = [threading.Thread(target=flood)]
    for t in threads:
        t.start()
    try:
        going.wait(timeout=120)   # the junk first: the run meets it from its start
        res = _run(short, tmp_path, sim, pub)
    finally:
        stop.set()
        for t in threads:
            t.join()
        pub.close()
    deadline = time.monotonic() + 5
    while buf.n < pub.sent and time.monotonic() < deadline:
        time.sleep(0.05)
    rx.stop()
    assert flooded["n"] > 1000
    assert _fingerprint(res) == baseline
    # the watcher refused the junk and kept the genuine datagrams (each in order; a few may be lost to the flood)
    assert buf.junk > 0
    n, samples = buf.since(0)
    assert 0 < n <= pub.sent and [d["seq"] for d in samples] == sorted({d["seq"] for d in samples})
    assert all(d["seq"] < pub.sent and math.isfinite(d["t_s"]) for d in samples)


def test_watch_publisher_of_rig_toml(tmp_path):
    from softseg.design.virtual.virtual_rig import rig_toml_text
    from softseg.realtime.highlevel import make_controller_from, watch_publisher
    from softseg.realtime.link import create_key_file
    from softseg.realtime.rigconfig import load_rig_config

    create_key_file(tmp_path / "link.key")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        report_port = s.getsockname()[1]
    text = rig_toml_text(tmp_path, low_port=9, mocap_port=9, data_port=9, controller="smcwndos", gains=None,
                         duration_s=5.0, watch_port=9872, report_port=report_port)
    (tmp_path / "rig.toml").write_text(text)
    cfg = load_rig_config(tmp_path / "rig.toml")
    ctrl, _ = make_controller_from(cfg)
    pub = watch_publisher(cfg, ctrl)
    try:
        assert pub.address == ("127.0.0.1", 9872) and pub.period_s == pytest.approx(1 / 30)
        assert pub.limits == (25.0, ctrl.gains.modes.delta_th1_nm, ctrl.gains.modes.delta_th2_nm)
        assert pub.reports is not None and pub.reports.address == ("127.0.0.1", report_port)
    finally:
        pub.close()
    (tmp_path / "rig.toml").write_text(text.replace("enabled = true", "enabled = false"))
    assert watch_publisher(load_rig_config(tmp_path / "rig.toml"), ctrl) is None


# ---- the watcher's buffer, events and replay (no browser) ----------------------------------------------

def _sample(seq, t, **over):
    d = _values(seq=seq, t_s=t)
    d.update(over)
    return unpack_watch(pack_watch(d))


def test_watch_buffer_window_events_and_losses():
    from softseg.live.stream import WatchBuffer

    b = WatchBuffer(maxlen=5)
    b.add(_sample(0, 0.0))
    b.add(_sample(1, 0.1, n_invalid=2))
    b.add(_sample(4, 0.4, mode="compliant", n_invalid=2))            # datagrams 2 and 3 lost
    b.add(_sample(5, 0.5, mode="compliant", state="hold", low_state="watchdog"))
    for k in range(6, 10):
        b.add(_sample(k, k / 10, mode="recovery"))
    n, rows = b.since(0)
    assert n == 8 and [r["seq"] for r in rows] == [5, 6, 7, 8, 9]    # the window keeps the last 5
    assert [r["seq"] for r in b.since(6)[1]] == [8, 9] and b.since(8)[1] == []
    assert b.lost == 2
    assert [e[1] for e in b.events_list()] == [
        "invalid +2 (total 2)", "mode normal -> compliant", "high level run -> hold", "low level none -> watchdog",
        "mode compliant -> recovery", "high level hold -> run"]


def test_mode_intervals_by_hand():
    from softseg.live.server import mode_intervals

    rows = [{"t_s": t, "mode": m} for t, m in [(0, "normal"), (1, "compliant"), (2, "compliant"), (3, "recovery"),
                                               (4, "normal"), (5, "compliant")]]
    assert mode_intervals(rows) == {"x0": [1, 3, 5], "x1": [3, 4, 5], "mode": ["compliant", "recovery", "compliant"],
                                    "color": ["#f6c85f", "#9dd9d2", "#f6c85f"]}


def test_replay_goes_at_the_asked_speed_on_a_simulated_clock():
    from softseg.live.stream import WatchBuffer, replay_trace

    now = [0.0]
    waits = []

    class Stop:
        def wait(self, dt):
            waits.append(dt)
            now[0] += dt
            return False

        def is_set(self):
            return False

    b = WatchBuffer()
    samples = [_sample(k, 10.0 + k / 30) for k in range(31)]
    assert replay_trace(b, samples, speed=3.0, stop=Stop(), clock=lambda: now[0]) == 31
    assert now[0] == pytest.approx(1.0 / 3.0) and b.n == 31          # 1 s of run at 3x: a third of a second
    assert all(w == pytest.approx(1 / 90) for w in waits)
    with pytest.raises(SoftsegError, match="--speed"):
        replay_trace(b, samples, speed=0.0)


def test_the_stream_needs_nothing_the_pi_has_not():
    """realtime.watch and the high level with it import and publish with the design stack and Bokeh blocked."""
    from tests.support.blocked import PI_BLOCKED, run_blocked

    code = """
import math
from softseg.realtime.highlevel import watch_publisher
from softseg.realtime.watch import WatchPublisher, unpack_watch
sent = []
class Sock:
    def sendto(self, data, address):
        sent.append(data)
class HL:
    t, mode, state = 0.5, "normal", "run"
    counts = dict.fromkeys(("frames", "invalid", "sent", "hold", "safe", "nonfinite", "send_errors",
                            "bad_timestamp", "implausible"), 0)
pub = WatchPublisher(("127.0.0.1", 9), 30.0, sock=Sock())
assert pub.publish(0.0, HL(), (1.0, 2.0, 3.0), 0.1, 0.2, None, 7, 8, 9.0)
d = unpack_watch(sent[0])
assert (d["t_s"], d["p_cmd_2_psi"], d["frame"], d["link_seq"]) == (0.5, 2.0, 7, 8) and math.isnan(d["u"])
"""
    r = run_blocked(code, PI_BLOCKED | {"bokeh", "tornado", "jinja2"})
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("argv, message", [
    (["cosim", "--controller", "smc", "--scenario", "free", "--port", "5006"], "--port and --speed go with --watch"),
    (["cosim", "--all", "--watch"], "--watch replays one run: drop --all"),
    (["cosim", "--controller", "smc", "--scenario", "free", "--watch", "--speed", "0"], "--speed 0.0: must be"),
    (["rig", "virtual", "--scenario", "free", "--watch", "--port", "70000"], "--port 70000: must be in 1..65535"),
    (["rig", "virtual", "--scenario", "free", "--speed", "2"], "--port and --speed go with --watch"),
    (["rig", "watch", "--rig", "no-such-rig.toml"], "no-such-rig.toml"),
])
def test_bad_watch_options_are_one_line_errors(argv, message, capsys, tmp_path, monkeypatch):
    from softseg.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "softseg-out").exists()


def test_rig_watch_on_a_taken_udp_port_is_a_one_line_error(tmp_path, capsys):
    from softseg.cli import main
    from softseg.design.virtual.virtual_rig import rig_toml_text

    pytest.importorskip("bokeh")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        (tmp_path / "rig.toml").write_text(rig_toml_text(tmp_path, low_port=9, mocap_port=9, data_port=9,
                                                         controller="smcwndos", gains=None, duration_s=5.0,
                                                         watch_port=port))
        assert main(["rig", "watch", "--rig", str(tmp_path / "rig.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot listen on UDP 127.0.0.1:{port}" in err[0], err
