"""What softseg serves and sends on this machine stays on it, loopback only.

* The live page answers 127.0.0.1 and localhost, and refuses any other Host (DNS rebinding: a page fetched as
  ``evil.example:PORT`` got a session token and the websocket); so does Dask's dashboard of ``sweep
  --dashboard``, whose websocket also takes its own origins only.  The reference is the raw HTTP exchange.
* A forged watch datagram (``t_s = 1e6``, ``seq = 2**64 - 1``) no longer moves the page's time axis or sets
  "lost"; the datagrams go through a real UDP socket on loopback.
* Senders towards 127.0.0.1 are bound to 127.0.0.1 (they were bound to 0.0.0.0 by their first sendto), and
  the virtual rig's rig.toml gives the low level no report port unless something listens.
"""

from __future__ import annotations

import asyncio
import base64
import http.client
import os
import socket
import threading
import time

import pytest

from softseg.design.localweb import REFUSED
from softseg.live.stream import MAX_SEQ_GAP, UdpWatchReceiver, WatchBuffer
from softseg.realtime.columns import WATCH_FIELDS as FIELDS
from softseg.realtime.watch import pack_watch, unpack_watch

pytest.importorskip("bokeh", reason="the live views need Bokeh (pip install 'softseg[live]'; the test extra has it)")


def _get(port: int, host: str, path: str = "/") -> tuple[int, bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", path, headers={"Host": host})
    r = c.getresponse()
    return r.status, r.read()


def _upgrade(port: int, host: str, origin: str, path: str) -> bytes:
    """The first line of the answer to a websocket upgrade with these Host and Origin headers."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall((f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nOrigin: {origin}\r\n"
                   "Sec-WebSocket-Protocol: bokeh, x\r\n\r\n").encode())
        return s.recv(200).split(b"\r\n")[0]


@pytest.fixture
def live_page():
    """The page of ``softseg rig watch`` on a free port, served by its own IO loop in a thread."""
    from softseg.live.server import free_tcp_port, serve

    port, box = free_tcp_port(), {}
    started = threading.Event()

    def run():
        asyncio.set_event_loop(asyncio.new_event_loop())
        box["server"] = serve(WatchBuffer(), port=port)
        started.set()
        box["server"].io_loop.start()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert started.wait(30)
    yield port
    server = box["server"]
    server.io_loop.add_callback(server.io_loop.stop)
    t.join(10)


@pytest.mark.parametrize("host", ["evil.example", "127.0.0.1.evil.example", "LOCALHOST.evil"])
def test_weak_1_the_live_page_refuses_any_other_host(live_page, host):
    port = live_page
    status, body = _get(port, f"127.0.0.1:{port}")
    assert status == 200 and b"token" in body                      # the page itself, with its session token
    assert _get(port, f"localhost:{port}")[0] == 200
    status, body = _get(port, f"{host}:{port}")
    assert status == 403 and body == REFUSED and b"token" not in body
    # the websocket: Origin equal to the Host passed Tornado's check without asking Bokeh
    assert _upgrade(port, f"{host}:{port}", f"http://{host}:{port}", "/ws") == b"HTTP/1.1 403 Forbidden"


def test_weak_3_the_dask_dashboard_refuses_other_hosts_and_origins(tmp_path, fmu2):
    from softseg.design.sweep import run_sweep

    seen = {}

    def probe(url: str) -> None:   # while the cluster is up, before the runs
        port = int(url.split(":")[2].split("/")[0])
        seen["local"] = _get(port, f"127.0.0.1:{port}", "/status")[0]
        seen["rebound"] = _get(port, f"evil.example:{port}", "/status")
        seen["origin"] = _upgrade(port, f"127.0.0.1:{port}", "http://evil.example", "/status/ws")
        seen["own_origin"] = _upgrade(port, f"127.0.0.1:{port}", f"http://127.0.0.1:{port}", "/status/ws")

    r = run_sweep("smc", "free", tmp_path / "s.jsonl", samples=1, workers=1, fmu=fmu2, progress=False,
                  dashboard=probe)
    assert r.n_run == 1
    assert seen["local"] == 200 and seen["rebound"] == (403, REFUSED)
    assert seen["origin"] == b"HTTP/1.1 403 Forbidden"                 # Dask's default allowed any origin
    assert seen["own_origin"].startswith(b"HTTP/1.1 101")


def _datagram(seq: int, t_s: float) -> bytes:
    """A watch datagram of the publisher's layout (integers where the layout has them)."""
    values = {name: (0 if code in "qQHB" else 0.0) for name, code in FIELDS[2:]}
    values.update(seq=seq, t_s=t_s, frame=seq % 2**31, mode="normal", state="run", low_state="run")
    return pack_watch(values)


def _values(seq, t_s):
    return unpack_watch(_datagram(seq, t_s))


@pytest.mark.parametrize("forged", [{"t_s": 1e6}, {"seq": 2**64 - 1}, {"t_s": float("nan")}, {"seq": 3},
                                    {"seq": 10 + MAX_SEQ_GAP + 2}])
def test_weak_2_one_forged_watch_datagram_changes_neither_the_axis_nor_lost(forged):
    """Through a UDP socket on loopback: ten genuine datagrams, one forged, ten genuine."""
    buf = WatchBuffer(maxlen=1000)
    rx = UdpWatchReceiver(buf, ("127.0.0.1", 0)).start()
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        seqs = list(range(1, 11))
        for i in seqs:
            tx.sendto(_datagram(i, i / 30), rx.address)
        d = {"seq": 10, "t_s": 10 / 30, **forged}
        tx.sendto(_datagram(d["seq"], d["t_s"]), rx.address)
        for i in range(11, 21):
            tx.sendto(_datagram(i, i / 30), rx.address)
        deadline = time.monotonic() + 30
        while rx.received < 21 and time.monotonic() < deadline:   # a poll, never a timed assert
            time.sleep(0.01)
        tx.close()
    finally:
        rx.stop()
    n, rows = buf.since(0)
    assert [r["seq"] for r in rows] == list(range(1, 21))             # the genuine stream, whole, in order
    assert buf.lost == 0 and buf.junk == 1 and max(r["t_s"] for r in rows) == pytest.approx(20 / 30)


def test_weak_2_a_restarted_stream_is_taken_after_three_datagrams():
    buf = WatchBuffer()
    for i in range(1, 6):
        buf.add(_values(i, i / 30))
    for i in range(0, 3):                     # the high level restarted: numbering from 0, time from 0
        buf.add(_values(i, i / 30))
    n, rows = buf.since(0)
    assert [r["seq"] for r in rows] == [1, 2, 3, 4, 5, 0, 1, 2] and buf.lost == 0
    assert any("stream restarted at seq 0" in e for _, e in buf.events_list())


def test_weak_4_senders_to_this_machine_are_bound_to_loopback():
    from softseg.realtime.link import CommandSender, ReportSender
    from softseg.realtime.watch import WatchPublisher

    key = os.urandom(32) + b"k" * 32
    senders = [CommandSender(key, ("127.0.0.1", 9)), ReportSender(key, ("localhost", 9)),
               WatchPublisher(("127.0.0.1", 9), 30.0)]
    try:
        for s in senders:         # bound before anything is sent: never 0.0.0.0
            assert s._sock.getsockname()[0] == "127.0.0.1", type(s)
        far = CommandSender(key, ("192.0.2.1", 9))      # TEST-NET-1: constructed, never sent to
        assert far._sock.getsockname() == ("0.0.0.0", 0)  # the system chooses at the first send, as before
        far.close()
    finally:
        for s in senders:
            s.close()


def test_weak_4_the_virtual_rig_gives_no_report_port_unless_something_listens(tmp_path):
    from softseg.design.virtual.virtual_rig import rig_toml_text
    from softseg.files import parse_toml
    from softseg.realtime.rigconfig import rig_config_from_dict

    text = rig_toml_text(tmp_path, low_port=9, mocap_port=9, data_port=9, controller="smc", gains=None,
                         duration_s=1.0)
    cfg = rig_config_from_dict(parse_toml(text, "rig.toml", "rig"), "rig.toml", tmp_path)
    assert cfg.high.report_port == 0 and cfg.high.bind == "127.0.0.1"   # the default 9871 sent to nobody
    watched = rig_toml_text(tmp_path, low_port=9, mocap_port=9, data_port=9, controller="smc", gains=None,
                            duration_s=1.0, watch_port=5, report_port=7)
    assert rig_config_from_dict(parse_toml(watched, "rig.toml", "rig"), "rig.toml", tmp_path).high.report_port == 7


def test_the_virtual_bus_takes_junk_and_bombs_as_junk():
    """The virtual rig's I2C-over-UDP: a request or a reply nested 30 000 deep is ignored, never a RecursionError
    in the bus server's thread or in the low level's loop."""
    from softseg.design.virtual.i2c_emulator import EmulatedBus
    from softseg.realtime.remote_bus import RemoteBus, serve_request

    bus = EmulatedBus(dac_vref_v=3.3)
    bomb = ("[" * 30_000 + "]" * 30_000).encode()          # one datagram (under 64 KiB)
    assert serve_request(bus, bomb) is None and serve_request(bus, b"\xff") is None and serve_request(bus, b"1") is None
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))

    def answer():   # a bomb first, then the genuine reply
        data, addr = server.recvfrom(65536)
        server.sendto(bomb, addr)
        server.sendto(serve_request(bus, data), addr)

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    remote = RemoteBus(f"127.0.0.1:{server.getsockname()[1]}")
    try:
        remote.write_byte(0x70, 1)        # the mux: the reply after the bomb is taken
    finally:
        remote.close()
        t.join(10)
        server.close()
