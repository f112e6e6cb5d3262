"""NatNet, frame plausibility and the link against hostile or broken input.

Each test reproduces one probe (it failed before its defence).  Packets go over loopback only;
the low level is stepped by hand with a fake clock, and no assertion depends on wall-clock timing.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time

import pytest

from softseg.plant_fmu import Parameters, segment_math
from softseg.realtime.highlevel import HighLevel, make_controller_from, trapezoid
from softseg.realtime.link import FLAG_SAFE, MAGIC, VERSION, CommandReceiver, CommandSender, pack_command
from softseg.realtime.lowlevel import LowLevel
from softseg.realtime.natnet import (
    Frame,
    NatNetClient,
    RigidBody,
    ServerInfo,
    build_frame,
    pack_server_info,
)
from tests.support.rig import KEY, Clock, FakeIO, FakeSender
from tests.support.rig import rig_config as _cfg

OTHER_KEY = bytes(range(1, 33))


# ---------------------------------------------------------------------------------------------- NatNet packets


def _bodies():
    return [RigidBody(1, (0.01, 0.02, 0.2), (0.0, 0.0, 0.0, 1.0), 0.0, True)]


def _info(version, data_port=None):
    return pack_server_info(ServerInfo("Motive", (3, 1, 0, 0), version, 1_000_000, data_port, False))


def _collect(client, n, guard_s=5.0):
    """Up to ``n`` frames (the guard only bounds a broken run; nothing is asserted on time)."""
    frames, end = [], time.monotonic() + guard_s
    while len(frames) < n and time.monotonic() < end:
        f = client.receive(timeout_s=0.2)
        if f is not None:
            frames.append(f)
    return frames


def test_server_info_only_from_the_server_during_connect_never_mid_stream():
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(5.0)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    client = NatNetClient("127.0.0.1", local_address="127.0.0.1", command_port=server.getsockname()[1], data_port=0)
    errors = []

    def motive():
        try:
            _, addr = server.recvfrom(65535)
            # an attacker answers first, from another port, announcing 3.0
            attacker.sendto(_info((3, 0, 0, 0)), ("127.0.0.1", client.local_command_port))
            time.sleep(0.05)
            server.sendto(_info((4, 1, 0, 0), client.local_data_port), addr)
        except OSError as e:
            errors.append(e)

    th = threading.Thread(target=motive, daemon=True)
    try:
        th.start()
        info = client.connect(timeout_s=3.0)
        th.join(5.0)
        assert not errors and info.natnet_version == (4, 1, 0, 0) and client.version == (4, 1)
        assert client.foreign == 1
        dest = ("127.0.0.1", client.local_data_port)
        # mid-stream: SERVERINFO 3.0 from the attacker and even from the server itself, then genuine 4.1 frames
        attacker.sendto(_info((3, 0, 0, 0)), dest)
        server.sendto(_info((3, 0, 0, 0)), dest)
        for i in range(5):
            server.sendto(build_frame(Frame(100 + i, i / 120, _bodies()), (4, 1)), dest)
        frames = _collect(client, 5)
        assert [f.frame_number for f in frames] == list(range(100, 105))
        assert all(f.rigid_body(1) is not None for f in frames)   # before the fix: rigid_bodies=[]
        assert client.version == (4, 1) and client.malformed == 0
        # the attacker shares the server's address here (both 127.0.0.1): not foreign, but unsolicited
        assert client.unsolicited == 2 and client.foreign == 1
    finally:
        client.close()
        server.close()
        attacker.close()


def test_unicast_frames_only_from_the_server_address():
    # the server at 127.0.0.2 (still the loopback interface); the attacker on 127.0.0.1
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        server.bind(("127.0.0.2", 0))
    except OSError:
        server.close()
        pytest.skip("127.0.0.2 is not available on this loopback")
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client = NatNetClient("127.0.0.2", local_address="127.0.0.1", command_port=server.getsockname()[1], data_port=0,
                          version=(4, 1))
    try:
        dest = ("127.0.0.1", client.local_data_port)
        forged = RigidBody(1, (0.0, 0.0, -0.2), (0.0, 0.0, 0.0, 1.0), 0.0, True)
        attacker.sendto(build_frame(Frame(7, 0.0, [forged]), (4, 1)), dest)
        server.sendto(build_frame(Frame(8, 0.0, _bodies()), (4, 1)), dest)
        frames = _collect(client, 1)
        assert [f.frame_number for f in frames] == [8] and client.foreign == 1
    finally:
        client.close()
        server.close()
        attacker.close()


# ------------------------------------------------------------------------------------------- frame plausibility


def _frame(n, ts, theta=0.05, position=None, valid=True):
    pos = tuple(segment_math.tip_position(theta, Parameters())) if position is None else position
    return Frame(n, ts, [RigidBody(1, pos, (0.0, 0.0, 0.0, 1.0), 0.0, valid)])


def _high(**safety):
    cfg = _cfg(safety={"mocap_timeout_ms": 100.0, "p_safe_psi": 0.5, **safety})
    ctrl, est = make_controller_from(cfg)
    clk = Clock()
    tx = FakeSender(clk)
    return HighLevel(cfg, ctrl, est, tx, trapezoid()), clk, tx


def _run_frames(hl, clk, k0, n, theta=0.05):
    for k in range(k0, k0 + n):
        hl.on_frame(_frame(k, k / 120, theta), clk.t)
        clk.t += 1 / 120


def test_spoofed_timestamps_are_dropped_and_do_not_move_the_clock():
    hl, clk, tx = _high()
    # a first frame with inf: dropped, the origin is not set (before the fix: controller time -inf)
    assert not hl.on_frame(_frame(0, math.inf), clk.t)
    assert hl.time_origin is None and hl.counts["bad_timestamp"] == 1
    _run_frames(hl, clk, 0, 30)
    last_p, t_before = tx.sent[-1][1], hl.t
    # one frame at 1e9 s (before the fix: the run ended as a normal finish, with a 16.4 psi command)
    assert not hl.on_frame(_frame(30, 1e9, theta=0.3), clk.t)
    assert hl.t < 1.0 and hl.counts["bad_timestamp"] == 2
    assert tx.sent[-1][1] == last_p or len(tx.sent) == 30   # held (or nothing new sent in this period)
    clk.t += 1 / 120
    # a step back and a repeated stamp: dropped too
    assert not hl.on_frame(_frame(31, 10 / 120), clk.t)
    assert not hl.on_frame(_frame(31, 29 / 120), clk.t)
    assert hl.counts["bad_timestamp"] == 4
    # the genuine stream carries on
    _run_frames(hl, clk, 31, 5)
    assert hl.state == "run" and abs(hl.t - 35 / 120) < 1e-9 and t_before < hl.t


@pytest.mark.parametrize("bad", ["theta_2pi", "off_the_arc", "jump_90deg"])
def test_implausible_poses_are_held_then_safe(bad):
    hl, clk, tx = _high()
    _run_frames(hl, clk, 0, 30)
    t_last, last_p = tx.sent[-1][:2]
    if bad == "theta_2pi":          # (0, 0, -0.2): theta = 2 pi, 25 psi before the fix
        pos = (0.0, 0.0, -0.2)
    elif bad == "off_the_arc":      # 5 cm beside the arc at theta = 0.05
        x, y, z = segment_math.tip_position(0.05, Parameters())
        pos = (x + 0.05, y, z)
    else:                           # a one-frame jump of 90 deg: full pressure for 3 frames before the fix
        pos = tuple(segment_math.tip_position(0.05 + math.pi / 2, Parameters()))
    n0 = len(tx.sent)
    for k in range(30, 60):         # 30 frames = 250 ms of the bad pose: hold, then FLAG_SAFE after 100 ms
        assert not hl.on_frame(_frame(k, k / 120, position=pos), clk.t)
        clk.t += 1 / 120
    after = tx.sent[n0:]
    assert hl.counts["implausible"] == 30 and after
    for t, p, flags in after:
        if t - t_last <= 0.1:
            assert flags == 0 and p == last_p              # hold
        else:
            assert flags == FLAG_SAFE and p == (0.5, 0.5, 0.5)
    assert hl.state == "safe"
    # genuine frames again: commands resume
    _run_frames(hl, clk, 60, 3)
    assert hl.state == "run" and tx.sent[-1][2] == 0


def test_a_moderate_step_within_the_limit_is_accepted():
    hl, clk, tx = _high()
    _run_frames(hl, clk, 0, 10)
    step = math.radians(4.0)        # below max_step_deg = 5 in one period
    assert hl.on_frame(_frame(10, 10 / 120, 0.05 + step), clk.t) and hl.counts["implausible"] == 0


# ---------------------------------------------------------------------------------------------------- the link


def _low_with_receiver(**link):
    cfg = _cfg(link={"max_drain": 32, "max_mac": 8, "flood_hold_ms": 100.0, **link},
               safety={"slew_psi_s": 1000.0})
    rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=5.0, max_drain=cfg.link.max_drain,
                         max_mac=cfg.link.max_mac)
    io, clk = FakeIO(), Clock()
    return LowLevel(cfg, io, rx, clock=clk), rx, io, clk


def _junk(rng_bytes, n_random, n_wellformed, seq0):
    """Random datagrams (fail the cheap checks) and well-formed ones with a wrong key (cost an HMAC each)."""
    out = [rng_bytes(78) for _ in range(n_random)]
    out += [pack_command(OTHER_KEY, seq0 + 10**6 + i, time.time(), (25.0, 25.0, 25.0)) for i in range(n_wellformed)]
    return out


def _mac_work(c):
    return c["accepted"] + c["bad_mac"] + c["stale"] + c["future"] + c["non_finite"]


def _read(c):
    return sum(v for k, v in c.items() if k != "superseded")


def test_flood_within_the_bounds_lets_commands_through_and_beyond_them_holds_safe_without_swinging():
    low, rx, io, clk = _low_with_receiver()
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = CommandSender(KEY, rx.address, start_seq=1)
    rng = os.urandom
    try:
        # (a) per period 20 random + 4 well-formed junk datagrams around one valid command: within both bounds
        states = []
        for k in range(40):
            junk = _junk(rng, 20, 4, k)
            for pkt in junk[:12]:
                raw.sendto(pkt, rx.address)
            tx.send((2.0, 2.0, 2.0))
            for pkt in junk[12:]:
                raw.sendto(pkt, rx.address)
            before = dict(rx.counters)
            low.step()
            c = rx.counters
            assert _read(c) - _read(before) <= rx.max_drain and _mac_work(c) - _mac_work(before) <= rx.max_mac
            states.append(low.state)
            clk.t += 1 / 120
        assert states == ["run"] * 40 and io.written[-1] == (2.0, 2.0, 2.0)
        assert not rx.saturated and rx.counters["bad_mac"] == 160
        # (b) 100 junk datagrams a period: the drain hits its bound -> flood: the safe output, and it stays there
        outs, states = [], []
        for k in range(40, 80):
            for pkt in _junk(rng, 96, 4, k)[:50]:
                raw.sendto(pkt, rx.address)
            tx.send((2.0, 2.0, 2.0))
            for pkt in _junk(rng, 50, 0, k):
                raw.sendto(pkt, rx.address)
            before = dict(rx.counters)
            low.step()
            c = rx.counters
            assert _read(c) - _read(before) <= rx.max_drain and _mac_work(c) - _mac_work(before) <= rx.max_mac
            outs.append(io.written[-1][0])
            states.append(low.state)
            clk.t += 1 / 120
        # the first flooded poll alone is not a flood (a stall of the loop leaves as much); the second is
        assert states[0] == "run" and set(states[1:]) == {"flood"}, states
        assert all(b <= a for a, b in zip(outs[1:], outs[2:])), "the output swung back up during the flood"
        assert outs[-1] == 0.0
        # (c) the flood stops: whatever it left queued is drained, then after flood_hold_ms commands resume
        states = []
        for _ in range(30):
            tx.send((2.0, 2.0, 2.0))
            low.step()
            states.append(low.state)
            clk.t += 1 / 120
        assert states[-1] == "run" and "watchdog" not in states
        assert states.index("run") * (1 / 120) >= 0.1 - 1e-9   # held for flood_hold_ms after the last flooded poll
    finally:
        raw.close()
        tx.close()
        rx.close()


def test_authenticated_nan_command_latches_the_safe_output_at_once():
    low, rx, io, clk = _low_with_receiver()
    low.step_safe = 10.0 / 120     # a slow ramp, so "at once" and "ramped" differ
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for seq in range(1, 11):
            raw.sendto(pack_command(KEY, seq, time.time(), (5.0, 5.0, 5.0)), rx.address)
            low.step()
            clk.t += 1 / 120
        assert low.state == "run" and io.written[-1] == (5.0, 5.0, 5.0)
        raw.sendto(pack_command(KEY, 11, time.time(), (5.0, math.nan, 5.0), FLAG_SAFE), rx.address)
        low.step()
        assert rx.counters["non_finite"] == 1
        assert low.state == "fault_nonfinite" and io.written[-1] == (0.0, 0.0, 0.0)   # not 5 - 10/120
        for seq in range(12, 17):      # latched: good commands do not bring it back
            clk.t += 1 / 120
            raw.sendto(pack_command(KEY, seq, time.time(), (5.0, 5.0, 5.0)), rx.address)
            low.step()
        assert low.state == "fault_nonfinite" and io.written[-1] == (0.0, 0.0, 0.0)
        # a forged NaN (wrong key) is not the sender's: counted as bad_mac, latches nothing
        low2, rx2, io2, clk2 = _low_with_receiver()
        try:
            raw.sendto(pack_command(OTHER_KEY, 1, time.time(), (math.nan,) * 3), rx2.address)
            raw.sendto(pack_command(KEY, 1, time.time(), (1.0, 1.0, 1.0)), rx2.address)
            low2.step()
            assert rx2.counters["bad_mac"] == 1 and low2.state == "run"
        finally:
            rx2.close()
    finally:
        raw.close()
        rx.close()


def test_cheap_checks_cost_no_hmac():
    rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=5.0, max_drain=64, max_mac=4)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = pack_command(KEY, 5, time.time(), (1.0, 1.0, 1.0))
        for pkt in [b"x" * 78, b"x" * 77, MAGIC + bytes([VERSION + 1]) + good[5:]] * 10 + [good]:
            raw.sendto(pkt, rx.address)
        for _ in range(100):             # loopback delivers at once; bounded retries, no timing assertion
            if rx.poll(timeout_s=0.05) or _read(rx.counters) >= 31:
                break
        assert rx.counters["accepted"] == 1 and not rx.saturated
        assert rx.counters["bad_magic"] == 10 and rx.counters["bad_length"] == 10 and rx.counters["bad_version"] == 10
    finally:
        raw.close()
        rx.close()


def test_run_high_is_not_ended_by_a_spoofed_timestamp():
    """The probe through run_high: before the fix one 1e9 stamp ended the run at once as a normal finish."""
    from softseg.realtime.highlevel import run_high

    class Client:
        frames = malformed = 0

        def __init__(self):
            self.k, self.t0 = 0, time.monotonic()

        def receive(self, timeout_s=0.1):
            self.k += 1
            time.sleep(max(0.0, self.t0 + self.k / 120 - time.monotonic()))
            # paced frames never run ahead of the local clock (a stall only delays them); the third is spoofed.
            # The arm sits on the path (0 deg): a command far from the pre-pressure is the spoofed frame's doing
            return _frame(self.k, 1e9 if self.k == 3 else self.k / 120, theta=0.0)

    cfg = _cfg(safety={"mocap_timeout_ms": 100.0})
    tx = FakeSender(time.monotonic)
    st = run_high(cfg, client=Client(), sender=tx, duration_s=0.5, telemetry_path="", realtime=False,
                  log=lambda m: None, handle_signals=False)
    assert st["counts"]["bad_timestamp"] == 1 and st["counts"]["frames"] >= 2
    assert 0.5 < st["t_s"] < 1.0 and st["stopped_by"] == "duration"
    assert max(max(p) for _, p, f in tx.sent if f == 0) < 16.0
