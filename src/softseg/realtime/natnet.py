"""NatNet 3.x / 4.x client for OptiTrack Motive: frames of data, connect, server info.

Why one module of this size: one wire protocol, kept in one file so that it can be read against the NatNet
SDK's PacketClient and the layout it parses (docs/rig.md).

Stdlib only, every struct format explicitly little-endian with standard sizes, so that 32- and 64-bit
Raspberry Pi OS agree.  The NAT_FRAMEOFDATA layout section by section and the byte counts of NatNet 4.1+:
docs/rig.md, "The NatNet frame layout"; what the client refuses and counts: "Hostile or broken input".
"""

from __future__ import annotations

import select
import socket
import struct
import time
from dataclasses import dataclass, field

from softseg.errors import SoftsegError

__all__ = [
    "DEFAULT_COMMAND_PORT",
    "DEFAULT_DATA_PORT",
    "DEFAULT_MULTICAST_GROUP",
    "NAT_CONNECT",
    "NAT_FRAMEOFDATA",
    "NAT_KEEPALIVE",
    "NAT_SERVERINFO",
    "Frame",
    "NatNetClient",
    "NatNetError",
    "RigidBody",
    "ServerInfo",
    "SkippedSections",
    "build_frame",
    "pack_connect",
    "pack_server_info",
    "parse_connect",
    "parse_frame",
    "parse_header",
    "parse_server_info",
]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"

MAX_PACKET_SIZE = 65507  # largest UDP/IPv4 payload
_MAX_PAYLOAD = 0xFFFF  # the header's uint16 size field

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_I16 = struct.Struct("<h")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_VEC3 = struct.Struct("<fff")
_RIGID_BODY = struct.Struct("<iffffffffh")  # id, x y z, qx qy qz qw, mean error, params (4+12+16+4+2 = 38)
_MARKER = struct.Struct("<iffffhf")  # id, x y z, size, params, residual (26)
_SUFFIX_3 = struct.Struct("<IIdQQQ")  # timecode, sub, timestamp, 3 hi-res stamps (40)
_PRECISION = struct.Struct("<II")
_VERSION4 = struct.Struct("<BBBB")
_SERVERINFO_4 = struct.Struct("<QH?4s")  # clock frequency, data port, multicast, group (15)

_NAME_LEN = 256


class NatNetError(SoftsegError, ValueError):
    """A malformed or unsupported NatNet packet (or an unsupported version).

    A :class:`~softseg.errors.SoftsegError` like every error a user can cause (a wrong Motive version or
    port); still a ``ValueError`` for code that caught it as one.
    """


@dataclass(frozen=True)
class RigidBody:
    """One rigid body of a frame: Motive's id, position [m], quaternion (qx, qy, qz, qw)."""

    id: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    mean_error: float = 0.0
    tracking_valid: bool = True
    params: int | None = None  # raw params word; None -> built from tracking_valid


@dataclass(frozen=True)
class SkippedSections:
    """Content of the sections the parser skips (build_frame writes it; tests use it).

    marker_sets: (name, [(x, y, z), ...]); other_markers: [(x, y, z)];
    skeletons: (id, [RigidBody]); assets (4.1+): (id, [RigidBody], [marker]);
    labeled_markers / asset markers: (id, (x, y, z), size, params, residual);
    force_plates / devices: (id, [[float, ...] per channel]).
    """

    marker_sets: tuple = ()
    other_markers: tuple = ()
    skeletons: tuple = ()
    assets: tuple = ()
    labeled_markers: tuple = ()
    force_plates: tuple = ()
    devices: tuple = ()


@dataclass(frozen=True)
class Frame:
    """The decoded part of a NAT_FRAMEOFDATA packet (skipped sections: counts only)."""

    frame_number: int
    timestamp: float
    rigid_bodies: list[RigidBody] = field(default_factory=list)
    timecode: int = 0
    timecode_sub: int = 0
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_secs: int = 0  # 4.1+
    precision_timestamp_frac_secs: int = 0  # 4.1+
    params: int = 0
    n_marker_sets: int = 0
    n_other_markers: int = 0
    n_skeletons: int = 0
    n_assets: int = 0
    n_labeled_markers: int = 0
    n_force_plates: int = 0
    n_devices: int = 0

    @property
    def is_recording(self) -> bool:
        return bool(self.params & 0x01)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & 0x02)

    def rigid_body(self, body_id: int) -> RigidBody | None:
        for rb in self.rigid_bodies:
            if rb.id == body_id:
                return rb
        return None


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO: application name and versions (4.x adds the stream settings)."""

    name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    high_res_clock_frequency: int | None = None
    data_port: int | None = None
    is_multicast: bool | None = None
    multicast_group: str | None = None


# --------------------------------------------------------------------- helpers


def _check_version(version) -> tuple[int, int]:
    try:
        major, minor = int(version[0]), int(version[1])
    except (TypeError, ValueError, IndexError) as e:
        raise NatNetError(f"NatNet version must be (major, minor), got {version!r}") from e
    if major not in (3, 4) or minor < 0:
        raise NatNetError(f"unsupported NatNet version {major}.{minor} (3.x and 4.x are supported)")
    return major, minor


def _has_sizes(major: int, minor: int) -> bool:
    return (major == 4 and minor > 0) or major > 4


class _Reader:
    """Bounds-checked little-endian cursor: every failure is a NatNetError."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: memoryview, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    @property
    def remaining(self) -> int:
        return self.end - self.pos

    def unpack(self, st: struct.Struct, what: str) -> tuple:
        if st.size > self.end - self.pos:
            raise NatNetError(f"truncated frame: {what} needs {st.size} bytes at offset {self.pos}, "
                              f"{self.end - self.pos} left")
        v = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return v

    def i32(self, what: str) -> int:
        return int(self.unpack(_I32, what)[0])

    def count(self, what: str, min_item: int) -> int:
        n = self.i32(what)
        if n < 0:
            raise NatNetError(f"negative {what}: {n}")
        if n * min_item > self.end - self.pos:
            raise NatNetError(f"{what} {n} cannot fit in the {self.end - self.pos} bytes left")
        return n

    def skip(self, n: int, what: str) -> None:
        if n < 0 or n > self.end - self.pos:
            raise NatNetError(f"truncated frame: {what} needs {n} bytes at offset {self.pos}")
        self.pos += n

    def cstring(self, what: str) -> str:
        for i in range(self.pos, self.end):
            if self.buf[i] == 0:
                s = bytes(self.buf[self.pos:i]).decode("utf-8", errors="replace")
                self.pos = i + 1
                return s
        raise NatNetError(f"unterminated {what} at offset {self.pos}")

    def section(self, what: str, min_item: int, sized: bool) -> tuple[int, int | None]:
        """Count (and 4.1+ byte count, checked against what is left)."""
        n = self.count(what, min_item)
        if not sized:
            return n, None
        nbytes = self.i32(what + " byte count")
        if nbytes < 0 or nbytes > self.end - self.pos:
            raise NatNetError(f"{what} byte count {nbytes} out of range ({self.end - self.pos} bytes left)")
        if n * min_item > nbytes:
            raise NatNetError(f"{what} {n} cannot fit in its byte count {nbytes}")
        return n, self.pos + nbytes


def _rigid_body(r: _Reader, what: str) -> RigidBody:
    i, x, y, z, qx, qy, qz, qw, err, params = r.unpack(_RIGID_BODY, what)
    return RigidBody(i, (x, y, z), (qx, qy, qz, qw), err, bool(params & 0x01), params)


def _skip_analog(r: _Reader, what: str) -> None:
    """Force plate / device: id, channel count, per channel: frame count + floats."""
    r.i32(what + " id")
    n_ch = r.count(what + " channel count", 4)
    for _ in range(n_ch):
        n_f = r.count(what + " channel frame count", 4)
        r.skip(4 * n_f, what + " channel data")


# --------------------------------------------------------------------- frames


def parse_header(data: bytes | memoryview) -> tuple[int, int]:
    """(message id, payload size) of a NatNet packet; the payload must be all there."""
    if len(data) < _HEADER.size:
        raise NatNetError(f"packet of {len(data)} bytes has no NatNet header")
    msg_id, size = _HEADER.unpack_from(data, 0)
    if size > len(data) - _HEADER.size:
        raise NatNetError(f"header announces {size} payload bytes, packet has {len(data) - _HEADER.size}")
    return msg_id, size


def parse_frame(data: bytes, version: tuple[int, int]) -> Frame:
    """Decode a whole NAT_FRAMEOFDATA packet (header included) sent with NatNet ``version``.

    Raises only :class:`NatNetError` for any malformed input.
    """
    major, minor = _check_version(version)
    sized = _has_sizes(major, minor)
    try:
        buf = memoryview(data).cast("B")
    except TypeError as e:
        raise NatNetError(f"frame data must be bytes-like, got {type(data).__name__}") from e
    msg_id, size = parse_header(buf)
    if msg_id != NAT_FRAMEOFDATA:
        raise NatNetError(f"message id {msg_id} is not NAT_FRAMEOFDATA ({NAT_FRAMEOFDATA})")
    r = _Reader(buf, _HEADER.size, _HEADER.size + size)

    frame_number = r.i32("frame number")

    # marker sets: name + count + xyz
    n_ms, end = r.section("marker set count", 5, sized)
    if end is not None:
        r.skip(end - r.pos, "marker sets")
    else:
        for _ in range(n_ms):
            r.cstring("marker set name")
            n = r.count("marker count", 12)
            r.skip(12 * n, "marker set markers")

    n_other, end = r.section("other marker count", 12, sized)
    r.skip((end - r.pos) if end is not None else 12 * n_other, "other markers")

    n_rb, end = r.section("rigid body count", _RIGID_BODY.size, sized)
    bodies = [_rigid_body(r, "rigid body") for _ in range(n_rb)]
    if end is not None:  # resync on the byte count (room for per-body fields of later versions)
        r.skip(end - r.pos, "rigid body section")

    n_sk, end = r.section("skeleton count", 8, sized)
    if end is not None:
        r.skip(end - r.pos, "skeletons")
    else:
        for _ in range(n_sk):
            r.i32("skeleton id")
            n = r.count("skeleton rigid body count", _RIGID_BODY.size)
            r.skip(_RIGID_BODY.size * n, "skeleton rigid bodies")

    n_assets = 0
    if sized:  # assets exist from 4.1 on, always with a byte count
        n_assets, end = r.section("asset count", 12, True)
        assert end is not None   # sized: the count comes with a byte count
        r.skip(end - r.pos, "assets")

    n_lm, end = r.section("labeled marker count", _MARKER.size, sized)
    r.skip((end - r.pos) if end is not None else _MARKER.size * n_lm, "labeled markers")

    n_fp, end = r.section("force plate count", 8, sized)
    if end is not None:
        r.skip(end - r.pos, "force plates")
    else:
        for _ in range(n_fp):
            _skip_analog(r, "force plate")

    n_dev, end = r.section("device count", 8, sized)
    if end is not None:
        r.skip(end - r.pos, "devices")
    else:
        for _ in range(n_dev):
            _skip_analog(r, "device")

    timecode, timecode_sub, timestamp, s_mid, s_recv, s_tx = r.unpack(_SUFFIX_3, "frame suffix")
    p_secs = p_frac = 0
    if sized:
        p_secs, p_frac = r.unpack(_PRECISION, "precision timestamp")
    (params,) = r.unpack(_I16, "frame params")
    # end-of-data tag (int32) and anything a later version appends: ignored

    return Frame(
        frame_number=frame_number, timestamp=timestamp, rigid_bodies=bodies,
        timecode=timecode, timecode_sub=timecode_sub,
        stamp_camera_mid_exposure=s_mid, stamp_data_received=s_recv, stamp_transmit=s_tx,
        precision_timestamp_secs=p_secs, precision_timestamp_frac_secs=p_frac, params=params & 0xFFFF,
        n_marker_sets=n_ms, n_other_markers=n_other, n_skeletons=n_sk, n_assets=n_assets,
        n_labeled_markers=n_lm, n_force_plates=n_fp, n_devices=n_dev,
    )


def _pack_rb(rb: RigidBody) -> bytes:
    params = rb.params if rb.params is not None else (0x01 if rb.tracking_valid else 0x00)
    if params >= 0x8000:
        params -= 0x10000
    return _RIGID_BODY.pack(rb.id, *rb.position, *rb.quaternion, rb.mean_error, params)


def _pack_marker(m) -> bytes:
    mid, pos, size, params, residual = m
    return _MARKER.pack(mid, *pos, size, params, residual)


def _pack_analog(items) -> bytes:
    out = bytearray()
    for item_id, channels in items:
        out += _I32.pack(item_id) + _I32.pack(len(channels))
        for ch in channels:
            out += _I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch)
    return bytes(out)


def build_frame(frame: Frame, version: tuple[int, int], sections: SkippedSections | None = None) -> bytes:
    """Encode ``frame`` as a NAT_FRAMEOFDATA packet (header included) for NatNet ``version``.

    The inverse of :func:`parse_frame`; ``sections`` fills the sections the
    parser skips (empty by default; the frame's ``n_*`` counts are ignored).
    """
    try:
        return _build_frame(frame, version, sections)
    except (struct.error, TypeError, UnicodeError, OverflowError) as e:
        raise NatNetError(f"cannot encode frame: {e}") from e


def _build_frame(frame: Frame, version, sections: SkippedSections | None) -> bytes:
    major, minor = _check_version(version)
    sized = _has_sizes(major, minor)
    s = sections or SkippedSections()

    def sec(count: int, body: bytes) -> bytes:
        return _I32.pack(count) + (_I32.pack(len(body)) if sized else b"") + body

    out = bytearray(_I32.pack(frame.frame_number))
    ms = bytearray()
    for name, markers in s.marker_sets:
        ms += name.encode("utf-8") + b"\0" + _I32.pack(len(markers))
        for m in markers:
            ms += _VEC3.pack(*m)
    out += sec(len(s.marker_sets), bytes(ms))
    out += sec(len(s.other_markers), b"".join(_VEC3.pack(*m) for m in s.other_markers))
    out += sec(len(frame.rigid_bodies), b"".join(_pack_rb(rb) for rb in frame.rigid_bodies))
    sk = bytearray()
    for sk_id, rbs in s.skeletons:
        sk += _I32.pack(sk_id) + _I32.pack(len(rbs)) + b"".join(_pack_rb(rb) for rb in rbs)
    out += sec(len(s.skeletons), bytes(sk))
    if sized:
        a = bytearray()
        for a_id, rbs, markers in s.assets:
            a += _I32.pack(a_id) + _I32.pack(len(rbs)) + b"".join(_pack_rb(rb) for rb in rbs)
            a += _I32.pack(len(markers)) + b"".join(_pack_marker(m) for m in markers)
        out += sec(len(s.assets), bytes(a))
    elif s.assets:
        raise NatNetError(f"assets need NatNet 4.1 or later, not {major}.{minor}")
    out += sec(len(s.labeled_markers), b"".join(_pack_marker(m) for m in s.labeled_markers))
    out += sec(len(s.force_plates), _pack_analog(s.force_plates))
    out += sec(len(s.devices), _pack_analog(s.devices))
    out += _SUFFIX_3.pack(frame.timecode, frame.timecode_sub, frame.timestamp, frame.stamp_camera_mid_exposure,
                          frame.stamp_data_received, frame.stamp_transmit)
    if sized:
        out += _PRECISION.pack(frame.precision_timestamp_secs, frame.precision_timestamp_frac_secs)
    params = frame.params & 0xFFFF
    out += _I16.pack(params - 0x10000 if params >= 0x8000 else params)
    out += _I32.pack(0)  # end-of-data tag
    if len(out) > min(_MAX_PAYLOAD, MAX_PACKET_SIZE - _HEADER.size):
        raise NatNetError(f"frame of {len(out)} bytes does not fit one NatNet packet")
    return _HEADER.pack(NAT_FRAMEOFDATA, len(out)) + bytes(out)


# ----------------------------------------------------------- connect / server info


def _name_field(name: str) -> bytes:
    raw = name.encode("utf-8")[: _NAME_LEN - 1]
    return raw + b"\0" * (_NAME_LEN - len(raw))


def _version4(v) -> tuple[int, int, int, int]:
    w = tuple(int(x) for x in v) + (0, 0, 0, 0)
    if not all(0 <= x <= 255 for x in w[:4]):
        raise NatNetError(f"version components must be bytes, got {w[:4]}")
    return w[0], w[1], w[2], w[3]


def pack_connect(natnet_version=(4, 1, 0, 0), app_version=(0, 0, 0, 0), name: str = "softseg") -> bytes:
    """NAT_CONNECT request (sSender: 256-byte name, app version, requested NatNet version)."""
    payload = _name_field(name) + _VERSION4.pack(*_version4(app_version)) + _VERSION4.pack(*_version4(natnet_version))
    return _HEADER.pack(NAT_CONNECT, len(payload)) + payload


def parse_connect(data: bytes) -> tuple[int, int, int, int] | None:
    """Requested NatNet version of a NAT_CONNECT packet (None if the client sent none)."""
    msg_id, size = parse_header(data)
    if msg_id != NAT_CONNECT:
        raise NatNetError(f"message id {msg_id} is not NAT_CONNECT")
    if size < _NAME_LEN + 8:
        return None
    return _VERSION4.unpack_from(data, _HEADER.size + _NAME_LEN + 4)


def pack_server_info(info: ServerInfo) -> bytes:
    """NAT_SERVERINFO reply; the 4.x stream fields are appended when data_port is given."""
    payload = _name_field(info.name) + _VERSION4.pack(*_version4(info.app_version))
    payload += _VERSION4.pack(*_version4(info.natnet_version))
    if info.data_port is not None:
        group = socket.inet_aton(info.multicast_group or DEFAULT_MULTICAST_GROUP)
        payload += _SERVERINFO_4.pack(info.high_res_clock_frequency or 0, info.data_port,
                                      bool(info.is_multicast), group)
    return _HEADER.pack(NAT_SERVERINFO, len(payload)) + payload


def parse_server_info(data: bytes) -> ServerInfo:
    """Decode a NAT_SERVERINFO packet (header included)."""
    buf = memoryview(data).cast("B")
    msg_id, size = parse_header(buf)
    if msg_id != NAT_SERVERINFO:
        raise NatNetError(f"message id {msg_id} is not NAT_SERVERINFO ({NAT_SERVERINFO})")
    if size < _NAME_LEN + 8:
        raise NatNetError(f"NAT_SERVERINFO payload of {size} bytes is shorter than {_NAME_LEN + 8}")
    p = _HEADER.size
    name = bytes(buf[p:p + _NAME_LEN]).split(b"\0", 1)[0].decode("utf-8", errors="replace")
    app = _VERSION4.unpack_from(buf, p + _NAME_LEN)
    nn = _VERSION4.unpack_from(buf, p + _NAME_LEN + 4)
    if size >= _NAME_LEN + 8 + _SERVERINFO_4.size:
        freq, port, mc, group = _SERVERINFO_4.unpack_from(buf, p + _NAME_LEN + 8)
        return ServerInfo(name, app, nn, freq, port, mc, socket.inet_ntoa(group))
    return ServerInfo(name, app, nn)


# --------------------------------------------------------------------- client


def _resolve(host: str) -> str:
    """The IPv4 address of ``host`` (as given if it cannot be resolved: then nothing matches it)."""
    try:
        return socket.gethostbyname(host)
    except OSError:
        return host


class NatNetClient:
    """UDP NatNet client: unicast (NAT_CONNECT -> SERVERINFO) or multicast.

    ``receive(timeout_s)`` returns the next frame or None (timeout, or a
    malformed packet, which it counts in ``malformed``); it never raises on
    packet content.  Frames are read from the data socket and, since Motive's
    unicast replies come there too, from the command socket.

    Hostile input (docs/rig.md, "Threat model"): NAT_SERVERINFO is taken only
    from the server's command port, and only while :meth:`connect` waits for
    it; the NatNet version never changes afterwards (a later SERVERINFO is
    counted in ``unsolicited`` and dropped).  In unicast, packets whose source
    address is not the server's are counted in ``foreign`` and dropped
    (multicast: any sender on the group is accepted, as the network allows).
    """

    def __init__(self, server_address: str = "127.0.0.1", *, local_address: str = "0.0.0.0",
                 multicast: bool = False, multicast_group: str = DEFAULT_MULTICAST_GROUP,
                 command_port: int = DEFAULT_COMMAND_PORT, data_port: int = DEFAULT_DATA_PORT,
                 version: tuple[int, int] | None = None, keepalive_s: float = 1.0):
        self.server_address = server_address
        self.multicast = multicast
        self.multicast_group = multicast_group
        self.command_port = command_port
        self.version = _check_version(version) if version is not None else None
        self.server_info: ServerInfo | None = None
        self.keepalive_s = keepalive_s
        self.malformed = 0
        self.ignored = 0
        self.frames = 0
        self.foreign = 0        # unicast: packets from an address other than the server's
        self.unsolicited = 0    # NAT_SERVERINFO outside connect() (never changes the version)
        self._last_keepalive = 0.0
        self._server_ip = _resolve(server_address)

        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            self._cmd.bind((local_address, 0))
            self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if multicast:
                self._data.bind(("", data_port))
                iface = socket.inet_aton(local_address)
                mreq = socket.inet_aton(multicast_group) + iface
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            else:
                self._data.bind((local_address, data_port))
        except OSError:
            self.close()
            raise

    def _from_server(self, addr) -> bool:
        """In unicast, only the server's address may send (multicast: whoever the group delivers)."""
        return self.multicast or (addr is not None and addr[0] == self._server_ip)

    @property
    def local_data_port(self) -> int:
        return int(self._data.getsockname()[1])

    @property
    def local_command_port(self) -> int:
        return int(self._cmd.getsockname()[1])

    def _send(self, packet: bytes) -> None:
        self._cmd.sendto(packet, (self.server_address, self.command_port))

    def connect(self, timeout_s: float = 2.0, requested=(4, 1, 0, 0)) -> ServerInfo:
        """Send NAT_CONNECT to the server's command port; wait for NAT_SERVERINFO; set the version."""
        self._send(pack_connect(requested))
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            r, _, _ = select.select([self._cmd], [], [], left)
            if not r:
                break
            data, addr = self._cmd.recvfrom(MAX_PACKET_SIZE)
            if addr != (self._server_ip, self.command_port):
                self.foreign += 1   # server info only from the server's command port
                continue
            try:
                msg_id, _ = parse_header(data)
                if msg_id != NAT_SERVERINFO:
                    self.ignored += 1
                    continue
                info = parse_server_info(data)
                version = _check_version(info.natnet_version[:2])
            except NatNetError:
                self.malformed += 1
                continue
            self.server_info, self.version = info, version
            self._last_keepalive = time.monotonic()
            return info
        raise TimeoutError(f"no NAT_SERVERINFO from {self.server_address}:{self.command_port} in {timeout_s} s")

    def _handle(self, data: bytes, addr=None) -> Frame | None:
        if not self._from_server(addr):
            self.foreign += 1
            return None
        try:
            msg_id, _ = parse_header(data)
            if msg_id == NAT_FRAMEOFDATA:
                if self.version is None:
                    self.ignored += 1  # no version yet: call connect() or pass version=
                    return None
                frame = parse_frame(data, self.version)
                self.frames += 1
                return frame
            if msg_id == NAT_SERVERINFO:
                self.unsolicited += 1   # the version is fixed by connect() (or version=): never mid-stream
            else:
                self.ignored += 1
        except NatNetError:
            self.malformed += 1
        return None

    def receive(self, timeout_s: float = 0.1) -> Frame | None:
        """The next frame within ``timeout_s``, or None (timeout or a malformed packet)."""
        now = time.monotonic()
        if not self.multicast and self.server_info is not None and now - self._last_keepalive > self.keepalive_s:
            self._last_keepalive = now
            try:
                self._send(_HEADER.pack(NAT_KEEPALIVE, 0))
            except OSError:
                pass
        r, _, _ = select.select([self._data, self._cmd], [], [], max(0.0, timeout_s))
        for sock in r:  # data socket first
            try:
                data, addr = sock.recvfrom(MAX_PACKET_SIZE)
            except OSError:
                continue
            return self._handle(data, addr)
        return None

    def close(self) -> None:
        for s in (self._cmd, self._data):
            try:
                s.close()
            except OSError:
                pass

    def __enter__(self) -> NatNetClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
