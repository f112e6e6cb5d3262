"""softseg.realtime.link: authenticated UDP commands, on loopback only."""

from __future__ import annotations

import os
import random
import socket
import stat
import struct
import time

import pytest

from softseg.realtime import link
from softseg.realtime.link import (
    FLAG_SAFE,
    PACKET_SIZE,
    CommandReceiver,
    CommandSender,
    LinkError,
    create_key_file,
    load_key,
    pack_command,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


@pytest.fixture
def rx():
    r = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.5, future_tolerance_s=0.05)
    yield r
    r.close()


@pytest.fixture
def raw():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield s
    s.close()


def _drain(rx, expect_datagrams, timeout_s=2.0):
    """Poll until ``expect_datagrams`` datagrams were counted (bounded)."""
    t_end = time.monotonic() + timeout_s
    while sum(v for k, v in rx.counters.items() if k != "superseded") < expect_datagrams:
        assert time.monotonic() < t_end, f"only {rx.counters} after {timeout_s} s"
        rx.poll(timeout_s=0.05)


def test_layout_is_explicit():
    assert PACKET_SIZE == 78
    pkt = pack_command(KEY, 7, 1.5, (1.0, 2.0, 3.0), FLAG_SAFE)
    assert pkt[:4] == link.MAGIC and pkt[4] == link.VERSION and pkt[5] == FLAG_SAFE
    assert struct.unpack("!Q", pkt[6:14]) == (7,)
    assert struct.unpack("!4d", pkt[14:46]) == (1.5, 1.0, 2.0, 3.0)


def test_round_trip(rx):
    with CommandSender(KEY, rx.address, start_seq=100) as tx:
        assert rx.latest() is None
        assert tx.send((1.0, 2.5, -0.5)) == 101
        tx.send((4.0, 5.0, 6.0), flags=FLAG_SAFE)
        _drain(rx, 2)
    cmd, age = rx.latest()
    assert cmd.seq == 102 and cmd.pressures_psi == (4.0, 5.0, 6.0) and cmd.safe_requested
    assert 0 <= age < 0.5
    assert rx.counters["accepted"] == 2 and rx.last_seq == 102
    with pytest.raises(ValueError):
        CommandSender(KEY, rx.address).send((float("nan"), 0.0, 0.0))


def test_rejections_are_counted(rx, raw):
    now = time.time()
    good = pack_command(KEY, 10, now, (1.0, 1.0, 1.0))
    forged = bytearray(good)
    forged[-1] ^= 1
    tampered = bytearray(good)
    tampered[30] ^= 0x40  # a pressure bit, MAC unchanged
    cases = [
        (bytes(forged), "bad_mac"),
        (bytes(tampered), "bad_mac"),
        (pack_command(OTHER_KEY, 11, now, (1.0, 1.0, 1.0)), "bad_mac"),
        (good[:-1], "bad_length"),
        (good[:20], "bad_length"),
        (good + b"x", "bad_length"),
        (b"XXXX" + good[4:], "bad_magic"),
        (good[:4] + b"\x09" + good[5:], "bad_version"),
        (good, None),  # accepted: seq 10
        (good, "replayed"),
        (pack_command(KEY, 9, time.time(), (1.0, 1.0, 1.0)), "out_of_order"),
        (pack_command(KEY, 12, now - 2.0, (1.0, 1.0, 1.0)), "stale"),
        (pack_command(KEY, 13, time.time() + 5.0, (1.0, 1.0, 1.0)), "future"),
        (pack_command(KEY, 14, time.time(), (1.0, float("nan"), 1.0)), "non_finite"),
        (pack_command(KEY, 15, time.time(), (float("inf"), 1.0, 1.0)), "non_finite"),
    ]
    for i, (pkt, kind) in enumerate(cases):
        before = dict(rx.counters)
        raw.sendto(pkt, rx.address)
        _drain(rx, i + 1)
        changed = {k for k in rx.counters if rx.counters[k] != before[k]}
        assert changed == {kind or "accepted"}, (i, kind, changed)
    cmd, _ = rx.latest()
    assert cmd.seq == 10  # nothing after the one good packet got through
    assert rx.counters["bad_mac"] == 3 and rx.counters["bad_length"] == 3 and rx.counters["non_finite"] == 2


def test_keeps_only_newest_of_a_burst(rx):
    with CommandSender(KEY, rx.address, start_seq=0) as tx:
        for i in range(50):
            tx.send((float(i), 0.0, 0.0))
    time.sleep(0.05)  # all on loopback, queued in the socket
    n = rx.poll(timeout_s=0.5)
    assert n == 50
    cmd, _ = rx.latest()
    assert cmd.seq == 50 and cmd.pressures_psi[0] == 49.0
    assert rx.counters["superseded"] == 49 and rx.poll(timeout_s=0.0) == 0


def test_packet_loss_still_gives_increasing_sequences(rx):
    rng = random.Random(1)
    seen = []
    with CommandSender(KEY, rx.address, start_seq=1000) as tx:
        real_sendto = tx._sock.sendto
        sent = dropped = 0

        def lossy(data, addr):
            nonlocal dropped
            if rng.random() < 0.10:
                dropped += 1
                return len(data)
            return real_sendto(data, addr)

        tx._sock = type("S", (), {"sendto": staticmethod(lossy), "close": tx._sock.close})()
        for _ in range(300):
            tx.send((1.0, 2.0, 3.0))
            sent += 1
            if rx.poll(timeout_s=0.002):
                seen.append(rx.latest()[0].seq)
        for _ in range(20):  # whatever is still in flight
            if rx.poll(timeout_s=0.01):
                seen.append(rx.latest()[0].seq)
    assert 10 <= dropped <= 60
    assert seen and all(b > a for a, b in zip(seen, seen[1:]))
    assert rx.counters["accepted"] == sent - dropped
    assert sum(rx.counters[k] for k in link.COUNTERS if k not in ("accepted", "superseded")) == 0


# ---------------------------------------------------------------------------------------------------- key file


def test_create_key_file_0600_and_no_overwrite(tmp_path, capsys):
    p = tmp_path / "link.key"
    assert create_key_file(p) == str(p)
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    key = load_key(p)
    assert len(key) == 32
    with pytest.raises(LinkError, match="already exists"):
        create_key_file(p)
    assert load_key(p) == key
    out = capsys.readouterr()
    assert key.hex() not in out.out + out.err


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620, 0o602])
def test_key_file_permissions_refused(tmp_path, mode):
    p = tmp_path / "link.key"
    create_key_file(p)
    os.chmod(p, mode)
    with pytest.raises(LinkError) as e:
        load_key(p)
    msg = str(e.value)
    assert str(p) in msg and "\n" not in msg and f"{mode:04o}" in msg


def test_key_file_missing_and_short(tmp_path):
    with pytest.raises(LinkError, match="missing") as e:
        load_key(tmp_path / "nope.key")
    assert "nope.key" in str(e.value)
    short = tmp_path / "short.key"
    fd = os.open(short, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"x" * 31)
    os.close(fd)
    with pytest.raises(LinkError, match="31 bytes") as e:
        load_key(short)
    assert "short.key" in str(e.value)
    with pytest.raises(LinkError):
        CommandSender(b"short", ("127.0.0.1", 9))
