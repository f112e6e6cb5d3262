"""NatNet client: layouts per version, golden bytes, 32-bit safety, fuzzing, loopback."""

from __future__ import annotations

import ast
import inspect
import math
import socket
import struct
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softseg.realtime import natnet
from softseg.realtime.natnet import (
    Frame,
    NatNetClient,
    NatNetError,
    RigidBody,
    ServerInfo,
    SkippedSections,
    build_frame,
    pack_connect,
    pack_server_info,
    parse_connect,
    parse_frame,
    parse_server_info,
)
from tests.support import natnet_packets as golden

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1)]


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _bodies(n: int, base: int = 0) -> list[RigidBody]:
    out = []
    for i in range(n):
        q = [f32(v) for v in (0.1 * i, -0.2, 0.3, math.sqrt(max(0.0, 1 - 0.01 * i * i - 0.13)))]
        out.append(RigidBody(base + i + 1, (f32(0.25 * i), f32(-1.5 + i), f32(2.0)), tuple(q),
                             f32(1e-4 * (i + 1)), tracking_valid=(i % 2 == 0)))
    return out


def _frame(n_bodies: int = 3, number: int = 1000) -> Frame:
    return Frame(frame_number=number, timestamp=12.345678901, rigid_bodies=_bodies(n_bodies),
                 timecode=0xA1B2C3D4, timecode_sub=9, stamp_camera_mid_exposure=2**63 + 5,
                 stamp_data_received=2**64 - 1, stamp_transmit=123456789012345,
                 precision_timestamp_secs=1700000000, precision_timestamp_frac_secs=2**31 + 1, params=0x0003)


def _sections(version) -> SkippedSections:
    rb = _bodies(2, base=100)
    marker = (0x00010002, (f32(0.5), f32(0.25), f32(0.125)), f32(0.014), 0x0021, f32(0.0002))
    return SkippedSections(
        marker_sets=(("Arm", [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]), ("all", [])),
        other_markers=((7.0, 8.0, 9.0),),
        skeletons=((3, rb), (4, [])),
        assets=((50, rb[:1], [marker, marker]),) if version >= (4, 1) else (),
        labeled_markers=(marker, marker, marker),
        force_plates=((1, [[0.5] * 4, [1.0] * 4, []]),),
        devices=((2, [[0.1, 0.2]]), (3, [])),
    )


def _expected_rb(rb: RigidBody) -> RigidBody:
    return RigidBody(rb.id, rb.position, rb.quaternion, rb.mean_error, rb.tracking_valid,
                     0x01 if rb.tracking_valid else 0x00)


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("with_sections", [False, True])
def test_round_trip(version, with_sections):
    frame = _frame(4)
    sections = _sections(version) if with_sections else None
    packet = build_frame(frame, version, sections)
    out = parse_frame(packet, version)
    assert out.frame_number == frame.frame_number
    assert out.timestamp == frame.timestamp
    assert out.rigid_bodies == [_expected_rb(rb) for rb in frame.rigid_bodies]
    assert [rb.tracking_valid for rb in out.rigid_bodies] == [True, False, True, False]
    assert (out.timecode, out.timecode_sub) == (frame.timecode, frame.timecode_sub)
    assert out.stamp_camera_mid_exposure == 2**63 + 5
    assert out.stamp_data_received == 2**64 - 1
    assert out.stamp_transmit == frame.stamp_transmit
    assert out.is_recording and out.tracked_models_changed
    if version >= (4, 1):
        assert (out.precision_timestamp_secs, out.precision_timestamp_frac_secs) == (1700000000, 2**31 + 1)
    else:
        assert (out.precision_timestamp_secs, out.precision_timestamp_frac_secs) == (0, 0)
    if with_sections:
        s = sections
        assert (out.n_marker_sets, out.n_other_markers, out.n_skeletons, out.n_labeled_markers,
                out.n_force_plates, out.n_devices) == (2, 1, 2, 3, 1, 2)
        assert out.n_assets == len(s.assets)


def test_versions_differ_in_layout():
    frame = _frame(2)
    sizes = {v: len(build_frame(frame, v)) for v in VERSIONS}
    assert sizes[(3, 0)] == sizes[(3, 1)] == sizes[(4, 0)]
    # 4.1: 8 byte counts (incl. assets' count+size = 8 more) and the precision timestamp
    assert sizes[(4, 1)] == sizes[(3, 0)] + 4 * 7 + 8 + 8
    with pytest.raises(NatNetError):  # a 4.1 packet does not parse as 3.0
        parse_frame(build_frame(_frame(2), (4, 1), _sections((4, 1))), (3, 0))


def test_4_1_uses_byte_counts_to_skip():
    """Unknown content inside a sized section (e.g. a future per-marker field) is jumped over."""
    packet = bytearray(build_frame(_frame(1), (4, 1)))
    # marker sets at payload offset 4: count 0, size 0 -> count 1, size 10, 10 opaque bytes
    head, rest = packet[:8], packet[16:]
    body = struct.pack("<ii", 1, 10) + bytes([0xFF] * 10)
    new = head + body + rest
    struct.pack_into("<H", new, 2, len(new) - 4)
    out = parse_frame(bytes(new), (4, 1))
    assert out.n_marker_sets == 1 and out.rigid_bodies == [_expected_rb(_frame(1).rigid_bodies[0])]


def test_unsupported_versions_and_ids():
    packet = build_frame(_frame(1), (3, 0))
    for bad in [(2, 10), (5, 0), (3,), "4.1", None]:
        with pytest.raises(NatNetError):
            parse_frame(packet, bad)
    with pytest.raises(NatNetError):
        parse_frame(golden.SERVERINFO_4_1, (4, 1))


# ------------------------------------------------------------------ golden bytes


@pytest.mark.parametrize("version", [(3, 0), (4, 0)])
def test_golden_3_0(version):
    out = parse_frame(golden.FRAME_3_0, version)
    assert out.frame_number == 123456
    assert out.rigid_bodies == [RigidBody(7, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.5, True, 1)]
    assert out.timecode == 0x01020304 and out.timecode_sub == 5 and out.timestamp == 1.5
    assert (out.stamp_camera_mid_exposure, out.stamp_data_received, out.stamp_transmit) == (1, 2**64 - 2, 2**40)
    assert out.params == 1 and out.is_recording and not out.tracked_models_changed


def test_golden_4_1():
    out = parse_frame(golden.FRAME_4_1, (4, 1))
    assert out.frame_number == 123456
    assert out.rigid_bodies == [RigidBody(7, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.5, True, 1)]
    assert out.stamp_data_received == 2**64 - 2
    assert (out.precision_timestamp_secs, out.precision_timestamp_frac_secs) == (10, 11)
    assert out.params == 1


@pytest.mark.parametrize("version,packet", [((3, 0), golden.FRAME_3_0), ((4, 1), golden.FRAME_4_1)])
def test_build_matches_golden(version, packet):
    frame = Frame(frame_number=123456, timestamp=1.5,
                  rigid_bodies=[RigidBody(7, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.5, True)],
                  timecode=0x01020304, timecode_sub=5, stamp_camera_mid_exposure=1,
                  stamp_data_received=2**64 - 2, stamp_transmit=2**40,
                  precision_timestamp_secs=10, precision_timestamp_frac_secs=11, params=1)
    assert build_frame(frame, version) == packet


def test_server_info_and_connect():
    info = parse_server_info(golden.SERVERINFO_4_1)
    assert info == ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0))
    assert pack_server_info(info) == golden.SERVERINFO_4_1
    full = ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, True, "239.255.42.99")
    assert parse_server_info(pack_server_info(full)) == full
    req = pack_connect((4, 1, 0, 0))
    assert req[:4] == bytes([0, 0, 8, 1]) and len(req) == 4 + 264
    assert parse_connect(req) == (4, 1, 0, 0)
    with pytest.raises(NatNetError):
        parse_server_info(golden.SERVERINFO_4_1[:100])


# ------------------------------------------------------------------ 32-bit safety


def _format_nodes():
    tree = ast.parse(inspect.getsource(natnet))
    funcs = {"Struct", "pack", "unpack", "unpack_from", "pack_into", "calcsize", "iter_unpack"}
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in funcs
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "struct"):
            yield node.args[0]


def test_no_native_struct_formats():
    nodes = list(_format_nodes())
    assert len(nodes) >= 10
    for arg in nodes:
        if isinstance(arg, ast.Constant):
            fmt = arg.value
        elif isinstance(arg, ast.JoinedStr) and isinstance(arg.values[0], ast.Constant):
            fmt = arg.values[0].value + "".join(v.value for v in arg.values[1:] if isinstance(v, ast.Constant))
        else:
            raise AssertionError(f"non-literal struct format at line {arg.lineno}")
        assert fmt.startswith("<"), f"native struct format {fmt!r} at line {arg.lineno}"
        assert "L" not in fmt and "l" not in fmt and "P" not in fmt and "n" not in fmt.lower(), fmt
    for name in dir(natnet):  # and every precompiled Struct is standard-size little-endian
        obj = getattr(natnet, name)
        if isinstance(obj, struct.Struct):
            assert obj.format.startswith("<"), (name, obj.format)
    assert natnet._U64.size == 8 and natnet._SUFFIX_3.size == 40 and natnet._RIGID_BODY.size == 38


def test_64_bit_fields_independent_of_native_long():
    """On 32-bit ARM calcsize('L') == 4; the parser only uses '<Q', so a 64-bit stamp still decodes."""
    assert struct.calcsize("<Q") == 8 and struct.calcsize("<L") == 4  # standard sizes, every platform
    out = parse_frame(golden.FRAME_3_0, (3, 0))
    assert out.stamp_data_received == 0xFFFFFFFFFFFFFFFE  # would be 0xFFFFFFFF + shifted fields with 'L'==4
    assert out.stamp_transmit == 2**40 and out.params == 1
    big = Frame(frame_number=2**31 - 1, timestamp=0.0, stamp_transmit=2**64 - 1)
    out = parse_frame(build_frame(big, (4, 1)), (4, 1))
    assert out.frame_number == 2**31 - 1 and out.stamp_transmit == 2**64 - 1


# ------------------------------------------------------------------ fuzzing

FUZZ_SETTINGS = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck))
_VALID = {v: build_frame(_frame(3), v, _sections(v)) for v in VERSIONS}
_counter = {"n": 0, "rejected": 0}


def _parse_only_natnet_error(data: bytes, version) -> None:
    _counter["n"] += 1
    try:
        parse_frame(data, version)
    except NatNetError:
        _counter["rejected"] += 1


@settings(max_examples=4000, **FUZZ_SETTINGS)
@given(st.binary(max_size=600), st.sampled_from(VERSIONS), st.booleans())
def test_fuzz_random_bytes(data, version, with_header):
    if with_header:  # give random payloads a plausible frame header so they reach the section parser
        data = struct.pack("<HH", natnet.NAT_FRAMEOFDATA, len(data)) + data
    _parse_only_natnet_error(data, version)


@settings(max_examples=3000, **FUZZ_SETTINGS)
@given(st.sampled_from(VERSIONS), st.sampled_from(VERSIONS), st.integers(0, 10_000), st.booleans())
def test_fuzz_truncations(built_with, parsed_as, cut, fix_header):
    packet = bytearray(_VALID[built_with])
    cut = cut % len(packet)
    data = packet[:cut]
    if fix_header and cut >= 4:  # consistent header: the payload itself is short
        struct.pack_into("<H", data, 2, cut - 4)
    _parse_only_natnet_error(bytes(data), parsed_as)


@settings(max_examples=3000, **FUZZ_SETTINGS)
@given(st.sampled_from(VERSIONS), st.lists(st.tuples(st.integers(0, 10_000), st.sampled_from(
    [0, 1, -1, 2**31 - 1, -(2**31), 0x7FFF, 1000, 65535, 38, 26])), min_size=1, max_size=4))
def test_fuzz_corrupted_counts(version, edits):
    """Overwrite aligned-or-not int32 fields (counts, byte counts, ids) with hostile values."""
    packet = bytearray(_VALID[version])
    for where, value in edits:
        pos = 4 + where % (len(packet) - 7)
        struct.pack_into("<i", packet, pos, value)
    _parse_only_natnet_error(bytes(packet), version)


def test_fuzz_total():
    """Runs after the three fuzz tests (file order): at least 10,000 malformed packets parsed."""
    if _counter["n"] == 0:
        pytest.skip("fuzz tests not run in this session")
    assert _counter["n"] >= 10_000, _counter["n"]
    assert _counter["rejected"] >= 0.6 * _counter["n"], _counter  # mostly truly malformed, not lucky valid ones
    print(f"natnet fuzz: {_counter['n']} packets, {_counter['rejected']} rejected with NatNetError")


# ------------------------------------------------------------------ loopback


class _FakeMotive(threading.Thread):
    """Unicast NatNet server on 127.0.0.1: SERVERINFO 4.1 on NAT_CONNECT, then 10 frames + 1 bad packet."""

    def __init__(self, n_frames: int = 10):
        super().__init__(daemon=True)
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.cmd.settimeout(5.0)
        self.port = self.cmd.getsockname()[1]
        self.n_frames = n_frames
        self.client_data_port: int | None = None
        self.requested = None
        self.keepalives = 0
        self.error: BaseException | None = None

    def run(self):
        try:
            data, addr = self.cmd.recvfrom(65535)
            self.requested = parse_connect(data)
            info = ServerInfo("FakeMotive", (3, 1, 0, 0), (4, 1, 0, 0), 1_000_000, self.client_data_port, False)
            self.cmd.sendto(pack_server_info(info), addr)
            time.sleep(0.05)
            dest = ("127.0.0.1", self.client_data_port)
            for i in range(self.n_frames):
                frame = Frame(frame_number=500 + i, timestamp=i / 120.0, rigid_bodies=_bodies(2))
                self.cmd.sendto(build_frame(frame, (4, 1)), dest)
                if i == 4:  # truncated frame with a lying header
                    self.cmd.sendto(build_frame(frame, (4, 1))[:30], dest)
                time.sleep(0.002)
        except BaseException as e:  # surfaced by the test
            self.error = e
        finally:
            self.cmd.close()


def test_loopback_unicast():
    server = _FakeMotive(10)
    client = NatNetClient("127.0.0.1", local_address="127.0.0.1", command_port=server.port, data_port=0)
    try:
        server.client_data_port = client.local_data_port
        server.start()
        info = client.connect(timeout_s=3.0)
        assert info.name == "FakeMotive" and info.natnet_version == (4, 1, 0, 0)
        assert client.version == (4, 1) and server.requested == (4, 1, 0, 0)
        frames = []
        deadline = time.monotonic() + 5.0
        while len(frames) < 10 and time.monotonic() < deadline:
            f = client.receive(timeout_s=0.5)
            if f is not None:
                frames.append(f)
        server.join(5.0)
        while client.receive(timeout_s=0.05) is not None or client.malformed == 0:  # drain
            if time.monotonic() > deadline:
                break
        assert server.error is None
        assert [f.frame_number for f in frames] == list(range(500, 510))
        assert frames[3].rigid_bodies == [_expected_rb(rb) for rb in _bodies(2)]
        assert client.malformed == 1
        assert client.frames == 10
    finally:
        client.close()


def test_receive_timeout_returns_none():
    with NatNetClient("127.0.0.1", local_address="127.0.0.1", command_port=9, data_port=0, version=(3, 0)) as c:
        assert c.receive(timeout_s=0.05) is None and c.malformed == 0


# ------------------------------------------------------------------ natnet (PyPI) comparison


def _natnet_pkg():
    return pytest.importorskip("natnet", reason="PyPI package natnet==0.3.0 not installed (pip install natnet==0.3.0)")


@pytest.mark.parametrize("version", VERSIONS)
def test_against_natnet_package(version):
    nn = _natnet_pkg()
    from natnet.packet_buffer import PacketBuffer

    if struct.calcsize("L") != 8:
        pytest.skip("natnet 0.3.0 reads uint64 with native 'L' (4 bytes here): its suffix is wrong on this platform")
    packets = [golden.FRAME_3_0 if version < (4, 1) else golden.FRAME_4_1,
               build_frame(_frame(5), version, _sections(version)), build_frame(_frame(0, number=7), version)]
    for packet in packets:
        ours = parse_frame(packet, version)
        buf = PacketBuffer(packet)
        assert buf.read_uint16() == natnet.NAT_FRAMEOFDATA
        buf.read_uint16()
        theirs = nn.DataFrame.read_from_buffer(buf, nn.Version(*version))
        assert theirs.prefix.frame_number == ours.frame_number
        assert len(theirs.rigid_bodies) == len(ours.rigid_bodies)
        for a, b in zip(ours.rigid_bodies, theirs.rigid_bodies):
            assert (a.id, a.position, a.quaternion) == (b.id_num, tuple(b.pos), tuple(b.rot))
            assert (a.mean_error, a.tracking_valid) == (b.marker_error, b.tracking_valid)
        assert len(theirs.skeletons) == ours.n_skeletons
        assert len(theirs.labeled_markers) == ours.n_labeled_markers
        assert theirs.suffix.timestamp == ours.timestamp
        assert theirs.suffix.stamp_transmit == ours.stamp_transmit
        if version < (4, 1):  # natnet 0.3.0 omits 4.1's precision timestamp: its params are then wrong
            assert theirs.suffix.param == ours.params
