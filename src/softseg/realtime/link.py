"""Authenticated UDP pressure commands from the high-level Pi to the low-level Pi.

Why one module of this size: the datagram layout, the key file, the HMAC and the replay and staleness checks
are the link's security; sender, receiver and reports share them, and one file is what a review of the link
reads.

One 78-byte datagram per command (network byte order, HMAC-SHA256 with a shared key file of the owner only),
refused and counted when forged, replayed, out of order, stale or from the future.  The layout and the clocks
it needs: docs/rig.md, "The command datagram"; floods and non-finite commands: "Hostile or broken input"; the
key file's checks: "Threat model and limits".

Examples
--------
>>> import os, tempfile
>>> from softseg.realtime.link import CommandReceiver, CommandSender, create_key_file, load_key
>>> d = tempfile.mkdtemp()
>>> create_key_file(os.path.join(d, "link.key"))       # doctest: +ELLIPSIS
'...link.key'
>>> key = load_key(os.path.join(d, "link.key"))
>>> with CommandReceiver(key, ("127.0.0.1", 0), max_age_s=0.5) as rx, CommandSender(key, rx.address) as tx:
...     seq = tx.send((1.0, 2.0, 3.0))
...     rx.poll(timeout_s=1.0)
...     cmd, age_s = rx.latest()
1
>>> cmd.pressures_psi, cmd.safe_requested
((1.0, 2.0, 3.0), False)
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import secrets
import select
import socket
import stat
import struct
import time
import zlib
from dataclasses import dataclass

from softseg.errors import SoftsegError

__all__ = [
    "sender_socket",
    "MAGIC",
    "VERSION",
    "FLAG_SAFE",
    "PACKET_SIZE",
    "KEY_MIN_BYTES",
    "KEY_MIN_ENTROPY_BITS",
    "key_entropy_bits",
    "LinkError",
    "Command",
    "pack_command",
    "load_key",
    "create_key_file",
    "CommandSender",
    "CommandReceiver",
]

MAGIC = b"SSGC"
VERSION = 1
#: Flag bit: the high-level side asks the low-level side to go to its safe state.
FLAG_SAFE = 0x01
KEY_MIN_BYTES = 32
#: The least entropy a key file may have by :func:`key_entropy_bits` (HMAC-SHA256 with a 128-bit key).
KEY_MIN_ENTROPY_BITS = 128

_BODY = struct.Struct("!4sBBQd3d")
_SEQ = struct.Struct("!Q")   # the sequence number at offset 6, read before the HMAC to drop replays cheaply
_MAC_SIZE = hashlib.sha256().digest_size  # 32
PACKET_SIZE = _BODY.size + _MAC_SIZE  # 78
_UINT64_MAX = 2**64 - 1

#: The receiver's counters, in this order.
COUNTERS = ("accepted", "bad_length", "bad_magic", "bad_version", "bad_mac", "replayed", "out_of_order",
            "stale", "future", "non_finite", "unchecked", "superseded")
#: Receive buffer asked for per datagram of ``max_drain`` (the kernel counts a datagram's whole buffer, ~1-2 KiB,
#: not its 78 bytes): the socket can queue more than one drain reads, so a flood shows as a drain that hits its
#: bound instead of as datagrams the kernel drops silently (the valid command among them).
RCVBUF_BYTES_PER_DATAGRAM = 2048


class LinkError(SoftsegError):
    """A key file or link set-up failure; the message is one line and names the file (exit 2 in the CLI)."""


@dataclass(frozen=True)
class Command:
    """One accepted command."""

    seq: int
    send_time: float  # sender's time.time() [s]
    pressures_psi: tuple[float, float, float]
    flags: int
    recv_time: float  # receiver's time.time() when it was accepted [s]

    @property
    def safe_requested(self) -> bool:
        return bool(self.flags & FLAG_SAFE)


def pack_command(key: bytes, seq: int, send_time: float, pressures_psi, flags: int = 0) -> bytes:
    """The datagram for one command (no validation of the values: tests use it to forge packets)."""
    p1, p2, p3 = pressures_psi
    body = _BODY.pack(MAGIC, VERSION, flags, seq, send_time, p1, p2, p3)
    return body + hmac.new(key, body, hashlib.sha256).digest()


# ---------------------------------------------------------------------------------------------------- key file


def key_entropy_bits(key: bytes) -> float:
    """A conservative estimate of the bits of entropy in ``key``: the smaller of two upper bounds.

    * the byte histogram's Shannon entropy times the length (all-zero: 0; one repeated pattern of
      k distinct bytes: at most ``len * log2(k)``);
    * 8 bits per byte of the key compressed by zlib (level 9), less zlib's fixed overhead (the size of
      an empty input compressed): catches repetition, which the histogram cannot see
      (``b"password" * 32`` has a rich histogram but compresses to a few bytes).

    A random key is neither skewed nor compressible, so both bounds are near ``8 * len`` for
    long keys and ``len * log2(len)`` (the histogram's limit) for short ones: about 150 bits for
    :func:`create_key_file`'s 32 bytes.
    """
    if not key:
        return 0.0
    n = len(key)
    counts = [0] * 256
    for b in key:
        counts[b] += 1
    shannon = -sum(c / n * math.log2(c / n) for c in counts if c) * n
    compressed = 8.0 * max(0, len(zlib.compress(key, 9)) - len(zlib.compress(b"", 9)))
    return min(shannon, compressed)


def load_key(path: str | os.PathLike) -> bytes:
    """The shared key: the whole content of ``path``.

    The name is checked with ``lstat`` before anything is opened (a FIFO, a device or a socket would
    block a read, or never end), then opened with ``O_NONBLOCK | O_NOFOLLOW`` and checked again with
    ``fstat`` (the same regular file, not one swapped in between).

    Raises
    ------
    LinkError
        The file is missing, not a regular file (a symlink, FIFO, device...), readable or writable by
        group or others (``mode & 0o077``), shorter than 32 bytes, or with less than
        :data:`KEY_MIN_ENTROPY_BITS` of entropy by :func:`key_entropy_bits` (all-zero, a repeated
        pattern, a short password).
    """
    path = os.fspath(path)
    try:
        before = os.lstat(path)
    except FileNotFoundError:
        raise LinkError(f"{path}: link key file is missing (create it with create_key_file)") from None
    except OSError as e:
        raise LinkError(f"{path}: cannot read the link key file ({e.strerror})") from None
    if not stat.S_ISREG(before.st_mode):
        raise LinkError(f"{path}: the link key file is not a regular file ({_file_kind(before.st_mode)})")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        raise LinkError(f"{path}: cannot open the link key file ({e.strerror})") from None
    try:
        st = os.fstat(fd)  # of the file we opened, not of whatever the name points to now
        if not stat.S_ISREG(st.st_mode) or (st.st_dev, st.st_ino) != (before.st_dev, before.st_ino):
            raise LinkError(f"{path}: the link key file changed while it was opened; not a regular file")
        if st.st_mode & 0o077:
            raise LinkError(f"{path}: link key file has mode {stat.S_IMODE(st.st_mode):04o}, readable or writable "
                            "by group/others; run chmod 600 on it")
        chunks = []
        while True:
            b = os.read(fd, 4096)
            if not b:
                break
            chunks.append(b)
            if sum(map(len, chunks)) > 1 << 16:
                raise LinkError(f"{path}: link key file is larger than 64 KiB; is it the right file?")
        key = b"".join(chunks)
    finally:
        os.close(fd)
    if len(key) < KEY_MIN_BYTES:
        raise LinkError(f"{path}: link key file has {len(key)} bytes, needs at least {KEY_MIN_BYTES}")
    bits = key_entropy_bits(key)
    if bits < KEY_MIN_ENTROPY_BITS:
        raise LinkError(f"{path}: the link key has about {bits:.0f} bits of entropy, needs {KEY_MIN_ENTROPY_BITS} "
                        "(all-zero, repeated or typed?); make one with softseg rig keygen")
    return key


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISDIR, "a folder"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def create_key_file(path: str | os.PathLike, nbytes: int = KEY_MIN_BYTES) -> str:
    """Create ``path`` with ``nbytes`` random bytes, mode 0600; never overwrites, never prints the key.

    A draw below :data:`KEY_MIN_ENTROPY_BITS` by :func:`key_entropy_bits` (a vanishingly rare run of
    repeated bytes) is drawn again, so :func:`load_key` accepts every key made here.

    Copy the same file to the other Pi (``scp -p``) and keep it 0600 there.
    Returns the path.
    """
    path = os.fspath(path)
    if nbytes < KEY_MIN_BYTES:
        raise LinkError(f"{path}: a link key needs at least {KEY_MIN_BYTES} bytes, not {nbytes}")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except FileExistsError:
        raise LinkError(f"{path}: link key file already exists; not overwriting it") from None
    except OSError as e:
        raise LinkError(f"{path}: cannot create the link key file ({e.strerror})") from None
    try:
        os.fchmod(fd, 0o600)  # in case the umask or the file system made it something else
        data = secrets.token_bytes(nbytes)
        while key_entropy_bits(data) < KEY_MIN_ENTROPY_BITS:   # about 1e-10 of 32-byte draws: so load_key
            data = secrets.token_bytes(nbytes)                 # never refuses a key made here
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)
    return path


def sender_socket(address: tuple[str, int]) -> socket.socket:
    """A UDP socket for sending to ``address``: bound to 127.0.0.1 when ``address`` is on this machine.

    A socket that only sends is bound by its first ``sendto`` to 0.0.0.0 and an ephemeral port, where any
    host of the network can reach it; towards a loopback address nothing needs more than loopback (the
    virtual rig's senders were reachable from the LAN).  Towards another host the system's choice stands.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        loopback = socket.inet_aton(socket.gethostbyname(address[0]))[0] == 127
    except OSError:   # a name that does not resolve now: the send will say so
        loopback = False
    if loopback:
        sock.bind(("127.0.0.1", 0))
    return sock


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) < KEY_MIN_BYTES:
        raise LinkError(f"link key must be at least {KEY_MIN_BYTES} bytes (use load_key on the key file)")
    return bytes(key)


# ---------------------------------------------------------------------------------------------------- sender


class CommandSender:
    """Sends commands to ``address`` = (host, port).

    ``start_seq`` defaults to the clock in microseconds, so a restarted
    sender keeps numbering above what the receiver has already accepted
    (as long as the clock does not step backwards); ``send`` adds one.
    ``clock`` (the send time, default ``time.time``) and ``sock`` (anything
    with ``sendto`` and ``close``) are for the lockstep virtual rig, which
    runs both programs on one simulated clock over an in-memory network.
    """

    def __init__(self, key: bytes, address: tuple[str, int], *, start_seq: int | None = None,
                 clock=time.time, sock=None):
        self._key = _check_key(key)
        self.address = (address[0], int(address[1]))
        self._clock = clock
        self._seq = int(clock() * 1e6) if start_seq is None else int(start_seq)
        if not 0 <= self._seq < _UINT64_MAX:
            raise LinkError(f"start_seq {start_seq} is outside the uint64 range")
        self._sock = sock if sock is not None else sender_socket(self.address)

    @property
    def seq(self) -> int:
        """The last sequence number sent (``start_seq`` before the first send)."""
        return self._seq

    def send(self, pressures_psi, flags: int = 0) -> int:
        """Send one command; returns its sequence number.

        Raises ValueError for a non-finite pressure or flags outside 0..255
        (the receiver would refuse it anyway).  A send error of the network
        (e.g. ECONNREFUSED from an earlier datagram) is left to the caller.
        """
        p = tuple(float(x) for x in pressures_psi)
        if len(p) != 3 or not all(math.isfinite(x) for x in p):
            raise ValueError(f"pressures must be three finite numbers, got {pressures_psi!r}")
        if not 0 <= flags <= 0xFF:
            raise ValueError(f"flags must be 0..255, got {flags}")
        if self._seq >= _UINT64_MAX:
            raise LinkError("sequence number exhausted")
        self._seq += 1
        self._sock.sendto(pack_command(self._key, self._seq, self._clock(), p, flags), self.address)
        return self._seq

    def close(self) -> None:
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------------- receiver


class CommandReceiver:
    """Receives, authenticates and filters commands; keeps only the newest valid one.

    Parameters
    ----------
    key
        The shared key (:func:`load_key`).
    bind
        (host, port) to bind; port 0 picks a free one (see :attr:`address`).
    max_age_s
        A command older than this on arrival (receiver's ``time.time()``
        minus the send time) is refused as ``stale``.
    future_tolerance_s
        A send time more than this ahead of the receiver's clock is refused
        as ``future``.
    max_drain
        At most this many datagrams are read per :meth:`poll` (bounded work).
    max_mac
        At most this many HMACs are computed per :meth:`poll`: the newest
        datagrams that pass the cheap checks (length, magic, version,
        sequence number above the last accepted one); older ones are counted
        as ``unchecked``.
    clock, sock
        The receiver's ``time.time`` and, instead of a bound UDP socket, an
        object whose ``recv`` raises BlockingIOError when nothing is waiting
        (the lockstep virtual rig's simulated clock and in-memory network;
        :meth:`poll` then never waits).

    Every datagram read lands in exactly one of :data:`COUNTERS` other than
    ``superseded``, which counts the accepted ones replaced by a newer one in
    the same poll before the caller could use them.  :attr:`saturated` is
    True after a poll that hit either bound (a flood: more may be queued, and
    the newest command may not have been seen).  An authenticated, fresh,
    in-order command with a non-finite pressure is counted ``non_finite``,
    never returned by :meth:`latest`, and kept in :attr:`nonfinite` (the
    sender is broken: the low level latches its safe output).
    """

    _MAGIC = MAGIC                 # what the cheap checks expect (a report receiver expects REPORT_MAGIC)
    _REFUSE_NON_FINITE = True      # a command with NaN pressures is refused; a measured NaN is reported

    def __init__(self, key: bytes, bind: tuple[str, int], max_age_s: float, *, future_tolerance_s: float = 0.05,
                 max_drain: int = 256, max_mac: int = 64, clock=time.time, sock=None):
        self._key = _check_key(key)
        if not (max_age_s > 0 and math.isfinite(max_age_s)):
            raise ValueError(f"max_age_s must be positive, got {max_age_s}")
        self.max_age_s = float(max_age_s)
        self.future_tolerance_s = float(future_tolerance_s)
        self.max_drain = int(max_drain)
        self.max_mac = int(max_mac)
        if self.max_drain < 1 or self.max_mac < 1:
            raise ValueError(f"max_drain and max_mac must be >= 1, got {max_drain}, {max_mac}")
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.saturated = False     # the last poll hit max_drain or max_mac
        self.saturated_polls = 0
        self.nonfinite: Command | None = None
        self._last_seq = -1
        self._latest: Command | None = None
        self._clock = clock
        self._selectable = sock is None
        if sock is not None:
            self._sock = sock
            return
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((bind[0], int(bind[1])))
        except OSError as e:
            self._sock.close()
            raise LinkError(f"cannot bind the command receiver to {bind[0]}:{bind[1]} ({e.strerror})") from None
        self._sock.setblocking(False)
        try:   # capped by net.core.rmem_max (then doubled by Linux); rcvbuf_bytes says what was granted
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.max_drain * RCVBUF_BYTES_PER_DATAGRAM)
        except OSError:
            pass
        self.rcvbuf_bytes = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def last_seq(self) -> int:
        """The sequence number of the last accepted command (-1 before the first)."""
        return self._last_seq

    def _precheck(self, data: bytes) -> str | None:
        """The checks that cost no HMAC: length, magic, version and the (unauthenticated) sequence number."""
        if len(data) != PACKET_SIZE:
            return "bad_length"
        if data[:4] != self._MAGIC:
            return "bad_magic"
        if data[4] != VERSION:
            return "bad_version"
        seq = _SEQ.unpack_from(data, 6)[0]
        if seq == self._last_seq:
            return "replayed"
        if seq < self._last_seq:
            return "out_of_order"
        return None

    def _check(self, data: bytes, now: float) -> Command | str:
        pre = self._precheck(data)
        if pre is not None:
            return pre
        body, mac = data[:_BODY.size], data[_BODY.size:]
        _, _, flags, seq, t_send, p1, p2, p3 = _BODY.unpack(body)
        if not hmac.compare_digest(mac, hmac.new(self._key, body, hashlib.sha256).digest()):
            return "bad_mac"
        if not math.isfinite(t_send):
            return "stale"
        age = now - t_send
        if age > self.max_age_s:
            return "stale"
        if age < -self.future_tolerance_s:
            return "future"
        return Command(seq, t_send, (p1, p2, p3), flags, now)

    def _drain(self) -> list[bytes]:
        """Read up to ``max_drain`` datagrams; those passing the cheap checks, oldest first."""
        candidates: list[bytes] = []
        for _ in range(self.max_drain):
            try:
                data = self._sock.recv(PACKET_SIZE + 1)  # +1: a longer datagram shows up as bad_length
            except (BlockingIOError, InterruptedError):
                return candidates
            except ConnectionRefusedError:  # ICMP from an earlier send on some stacks; nothing to read
                continue
            res = self._precheck(data)
            if res is None:
                candidates.append(data)
            else:
                self.counters[res] += 1
        self.saturated = True   # the bound, not an empty socket, ended the drain
        return candidates

    def poll(self, timeout_s: float = 0.0) -> int:
        """Wait up to ``timeout_s`` for a datagram, then drain the socket (bounded: ``max_drain``, ``max_mac``).

        Returns the number of commands accepted in this call; the newest of
        them is kept (:meth:`latest`).
        """
        self.saturated = False
        if timeout_s > 0 and self._selectable:
            r, _, _ = select.select([self._sock], [], [], timeout_s)
            if not r:
                return 0
        candidates = self._drain()
        if len(candidates) > self.max_mac:   # authenticate only the newest: the older would be superseded
            self.counters["unchecked"] += len(candidates) - self.max_mac
            candidates = candidates[-self.max_mac:]
            self.saturated = True
        accepted = 0
        now = self._clock()
        for data in candidates:
            res = self._check(data, now)
            if isinstance(res, str):
                self.counters[res] += 1
                continue
            self._last_seq = res.seq
            if self._REFUSE_NON_FINITE and not all(math.isfinite(p) for p in res.pressures_psi):
                self.counters["non_finite"] += 1
                self.nonfinite = res
                continue
            self.counters["accepted"] += 1
            if accepted:
                self.counters["superseded"] += 1
            self._latest = res
            accepted += 1
        self.saturated_polls += self.saturated
        return accepted

    def latest(self) -> tuple[Command, float] | None:
        """The newest accepted command and its age now [s] (receiver clock - send time), or None.

        The age keeps growing until a newer command arrives: the caller's
        watchdog compares it with its own limit.
        """
        if self._latest is None:
            return None
        return self._latest, self._clock() - self._latest.send_time

    def close(self) -> None:
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------------- reports
#
# The reverse direction: once per period the low level reports what it measured and which command it
# applied, so that the high-level Pi (``softseg rig excite``) can record the chamber pressures beside the
# motion capture.  Same key, its own magic (domain separation: the MAC covers the magic, so a command can
# never be accepted as a report nor a report as a command), network byte order, and the same size as a
# command so that the receiver's reading and checks are the command receiver's (subclassed, not copied).
#
# ======  ========  =====================================================
# offset  format    field
# ======  ========  =====================================================
# 0       ``4s``    magic ``b"SSGR"``
# 4       ``B``     version (:data:`VERSION`)
# 5       ``B``     the low level's state, an index into :data:`REPORT_STATES`
# 6       ``Q``     report sequence number (uint64, strictly increasing per sender)
# 14      ``d``     send time, the low level's ``time.time()`` [s]
# 22      ``Q``     seq of the command the low level applied in this period (0: none yet)
# 30      ``3f``    measured chamber pressures p_1, p_2, p_3 [psi] (float32: far below the ADC's step)
# 42      ``f``     age of that command at the period [ms] (NaN: none)
# 46      ``32s``   HMAC-SHA256 over bytes 0..45 with the shared key
# ======  ========  =====================================================

REPORT_MAGIC = b"SSGR"
#: The low level's states as the report numbers them (softseg.realtime.lowlevel.STATES, same order).
REPORT_STATES = ("wait", "run", "watchdog", "safe_request", "fault_nonfinite", "fault_i2c")
_REPORT_BODY = struct.Struct("!4sBBQdQ3ff")
assert _REPORT_BODY.size + _MAC_SIZE == PACKET_SIZE   # one size: the command receiver's reading applies

__all__ += ["REPORT_MAGIC", "REPORT_STATES", "Report", "pack_report", "ReportSender", "ReportReceiver"]


@dataclass(frozen=True)
class Report:
    """One accepted report of the low level (``seq`` is the report's own number)."""

    seq: int
    send_time: float                               # the low level's time.time() [s]
    state: str
    command_seq: int                               # the command applied in that period (0: none yet)
    pressures_psi: tuple[float, float, float]      # measured [psi]
    command_age_ms: float
    recv_time: float                               # the receiver's time.time() when accepted [s]


def pack_report(key: bytes, seq: int, send_time: float, state: str, command_seq: int, pressures_psi,
                command_age_ms: float = math.nan) -> bytes:
    """The datagram for one report (no validation of the values: tests use it to forge packets)."""
    p1, p2, p3 = pressures_psi
    body = _REPORT_BODY.pack(REPORT_MAGIC, VERSION, REPORT_STATES.index(state), seq, send_time,
                             max(0, int(command_seq)), p1, p2, p3, command_age_ms)
    return body + hmac.new(key, body, hashlib.sha256).digest()


class ReportSender(CommandSender):
    """The low level's side: :meth:`send_report` once per period, to ``address`` = ([high] host, report_port).

    Numbering, clock and socket as :class:`CommandSender` (whose :meth:`send` is not for reports).
    """

    def send(self, pressures_psi, flags: int = 0) -> int:   # a report sender sends no commands
        raise LinkError("ReportSender sends reports (send_report), not commands")

    def send_report(self, state: str, command_seq: int, pressures_psi, command_age_ms: float = math.nan) -> int:
        """Send one report; returns its sequence number (a network error is left to the caller)."""
        if state not in REPORT_STATES:
            raise ValueError(f"state must be one of {', '.join(REPORT_STATES)}, got {state!r}")
        if self._seq >= _UINT64_MAX:
            raise LinkError("sequence number exhausted")
        self._seq += 1
        p = tuple(float(x) for x in pressures_psi)
        self._sock.sendto(pack_report(self._key, self._seq, self._clock(), state, command_seq, p,
                                      float(command_age_ms)), self.address)
        return self._seq


class ReportReceiver(CommandReceiver):
    """The high level's side: authenticates and filters reports as :class:`CommandReceiver` does commands.

    The same counters (``bad_magic`` for a command sent here), replay/order/staleness checks and bounded
    drain; :meth:`latest` gives the newest :class:`Report`.  A report whose pressures are not finite is
    accepted (the low level measured them; it latches ``fault_nonfinite`` itself), the caller sees NaN.
    """

    _MAGIC = REPORT_MAGIC
    _REFUSE_NON_FINITE = False

    def _check(self, data: bytes, now: float):
        if len(data) != PACKET_SIZE:
            return "bad_length"
        body, mac = data[:_REPORT_BODY.size], data[_REPORT_BODY.size:]
        magic, version, state, seq, t_send, cmd_seq, p1, p2, p3, age_ms = _REPORT_BODY.unpack(body)
        if magic != REPORT_MAGIC:
            return "bad_magic"
        if version != VERSION:
            return "bad_version"
        if not hmac.compare_digest(mac, hmac.new(self._key, body, hashlib.sha256).digest()):
            return "bad_mac"
        if seq == self._last_seq:
            return "replayed"
        if seq < self._last_seq:
            return "out_of_order"
        if not math.isfinite(t_send) or now - t_send > self.max_age_s:
            return "stale"
        if now - t_send < -self.future_tolerance_s:
            return "future"
        if state >= len(REPORT_STATES):
            return "bad_version"      # a state this version does not know
        return Report(seq, t_send, REPORT_STATES[state], cmd_seq, (p1, p2, p3), age_ms, now)
