"""The high level's live stream for ``softseg rig watch``: one fixed-format UDP datagram per published period.

Read-only and best effort: :class:`WatchPublisher` sends at most ``[watch] rate_hz`` datagrams a second on a
non-blocking socket it never reads, counts what fails and never retries or waits; :func:`unpack_watch` decodes
:data:`PACKET` bit for bit and refuses anything else.  The fields, the layout and the decisions: docs/rig.md,
"The live view" ("Decisions": "Read-only and best effort", "Format").

Examples
--------
>>> from softseg.realtime.columns import WATCH_FIELDS
>>> from softseg.realtime.watch import PACKET, pack_watch, unpack_watch
>>> values = {name: 0 for name, _ in WATCH_FIELDS[2:]}
>>> values.update(t_s=1.25, theta_rad=0.1, mode="compliant", state="run")
>>> d = unpack_watch(pack_watch(values))
>>> d["t_s"], d["theta_rad"], d["mode"], d["state"], PACKET.size
(1.25, 0.1, 'compliant', 'run', 266)
"""

from __future__ import annotations

import math
import socket
import struct

from softseg.realtime.columns import WATCH_COUNTERS, WATCH_FIELDS
from softseg.realtime.link import sender_socket

__all__ = ["MAGIC", "MODES", "PACKET", "STATES", "LOW_STATES", "VERSION", "WatchPublisher",
           "pack_watch", "unpack_watch"]

MAGIC = b"SSWT"
VERSION = 2
#: The controller's modes and the high level's states, as the datagram numbers them (255: unknown).
MODES = ("normal", "compliant", "recovery")
STATES = ("wait", "run", "hold", "safe")
#: The low level's state from its last report (softseg.realtime.link.REPORT_STATES, same order); 255: none.
LOW_STATES = ("wait", "run", "watchdog", "safe_request", "fault_nonfinite", "fault_i2c")
#: The high level's counters the datagram carries (uint64 each).
COUNTERS = WATCH_COUNTERS

#: (name, struct code) in datagram order (softseg.realtime.columns.WATCH: units and what each field is).  Angles
#: [rad], torques [N.m], pressures [psi], times [s], [µs].
PACKET = struct.Struct("<" + "".join(code for _, code in WATCH_FIELDS))
_NAMES = tuple(name for name, _ in WATCH_FIELDS)
_ENUMS = {"mode": MODES, "state": STATES, "low_state": LOW_STATES}
_UNKNOWN = 255
_MODE_CODE, _STATE_CODE, _LOW_CODE = ({v: i for i, v in enumerate(t)} for t in (MODES, STATES, LOW_STATES))
assert _NAMES[23:32] == tuple(f"n_{c}" for c in COUNTERS)   # WatchPublisher.publish packs them in this order


def _code(table: tuple[str, ...], value) -> int:
    try:
        return table.index(value)
    except ValueError:
        return _UNKNOWN


def pack_watch(values: dict) -> bytes:
    """The datagram of ``values`` (every name of :data:`WATCH_FIELDS` after magic and version; enums as strings)."""
    row = [MAGIC, VERSION]
    for name in _NAMES[2:]:
        v = values[name]
        row.append(_code(_ENUMS[name], v) if name in _ENUMS else v)
    return PACKET.pack(*row)


def unpack_watch(data: bytes) -> dict:
    """The values of one datagram; ValueError for a wrong size, magic or version (junk)."""
    if len(data) != PACKET.size:
        raise ValueError(f"watch datagram of {len(data)} bytes, not {PACKET.size}")
    row = PACKET.unpack(data)
    if row[0] != MAGIC or row[1] != VERSION:
        raise ValueError("not a softseg watch datagram (magic or version)")
    out = dict(zip(_NAMES, row))
    for name, table in _ENUMS.items():
        k = out[name]
        out[name] = table[k] if k < len(table) else None
    out["saturated"] = bool(out["saturated"])
    return out


class WatchPublisher:
    """Rate-limited, non-blocking publisher of the high level's periods (never raises on the network).

    Parameters
    ----------
    address : (host, port)
        The watcher (``[watch] host``, ``port``).
    rate_hz : float
        At most this many datagrams a second of the loop's clock (the first period is published).
    p_max_psi, delta_th1_nm, delta_th2_nm : float
        The limits the page draws (carried in every datagram: a watcher that starts late needs no file).
    reports : ReportReceiver-like, optional
        The low level's reports (``poll(0)``, ``latest()``): measured pressures and its state; polled only
        when a datagram goes out.
    sock : optional
        A socket-like object with ``sendto`` (tests); default a non-blocking UDP socket.
    """

    def __init__(self, address, rate_hz: float, *, p_max_psi: float = math.nan, delta_th1_nm: float = math.nan,
                 delta_th2_nm: float = math.nan, reports=None, sock=None):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"watch rate_hz = {rate_hz!r} must be > 0")
        self.address = (str(address[0]), int(address[1]))
        self.period_s = 1.0 / float(rate_hz)
        self.limits = (float(p_max_psi), float(delta_th1_nm), float(delta_th2_nm))
        self.reports = reports
        self.sent = self.errors = self.report_errors = 0
        self._next = -math.inf
        self._own = sock is None
        if sock is None:
            sock = sender_socket(self.address)      # 127.0.0.1 towards a watcher on this machine
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1)   # never read: keep nothing
            sock.setblocking(False)
        self._sock = sock

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The publisher's own (ephemeral) address, once the first datagram bound it; None for an injected sock."""
        try:
            host, port = self._sock.getsockname()[:2]
        except (AttributeError, OSError, ValueError, TypeError):
            return None
        return str(host), int(port)

    def due(self, now: float) -> bool:
        """True when a datagram is due at ``now`` (and takes the slot); phase-locked to the rate."""
        # a microsecond of slack: frames at k/120 s and a period of 4/120 s must not slip to the 5th frame
        if now + 1e-6 < self._next:
            return False
        nxt = self._next + self.period_s
        self._next = nxt if nxt > now else now + self.period_s
        return True

    def _low(self):
        r = self.reports
        if r is None:
            return (math.nan,) * 3, None, 0
        try:
            r.poll(0.0)
        except OSError:
            self.report_errors += 1
        last = r.latest()
        n = r.counters.get("accepted", 0) if hasattr(r, "counters") else 0
        if last is None:
            return (math.nan,) * 3, None, n
        return last[0].pressures_psi, last[0].state, n

    def publish(self, now: float, hl, p, theta: float, ref: float, cmd, frame_no: int, link_seq: int,
                step_us: float) -> bool:
        """Offer one period of ``hl`` (a HighLevel); True if a datagram went to the kernel."""
        if not self.due(now):
            return False
        p_meas, low_state, n_reports = self._low()
        c = hl.counts
        nan = math.nan
        if cmd is None:
            target = dh = ev = u = ua = nan
            sat = 0
        else:
            target, dh, ev, u, ua = cmd.theta_target, cmd.delta_hat_nm, cmd.evidence_nm, cmd.u, cmd.u_applied
            sat = 1 if cmd.saturated else 0
        # the tuple in WATCH_FIELDS order, packed at once (a dict per period would double the cost)
        data = PACKET.pack(
            MAGIC, VERSION, self.sent + self.errors, hl.t, frame_no, theta, ref, target, dh, ev, p[0], p[1], p[2],
            p_meas[0], p_meas[1], p_meas[2], u, ua, *self.limits, step_us, link_seq,
            c["frames"], c["invalid"], c["sent"], c["hold"], c["safe"], c["nonfinite"], c["send_errors"],
            c["bad_timestamp"], c["implausible"], n_reports, self.errors,
            _MODE_CODE.get(hl.mode, _UNKNOWN), _STATE_CODE.get(hl.state, _UNKNOWN),
            _LOW_CODE.get(low_state, _UNKNOWN), sat)
        try:
            self._sock.sendto(data, self.address)
        except OSError:       # EAGAIN (buffer full), ECONNREFUSED, ENETUNREACH...: the watcher's loss only
            self.errors += 1
            return False
        self.sent += 1
        return True

    def stats(self) -> dict:
        return {"sent": self.sent, "errors": self.errors, "report_errors": self.report_errors,
                "address": f"{self.address[0]}:{self.address[1]}", "rate_hz": 1.0 / self.period_s}

    def close(self) -> None:
        if self._own:
            self._sock.close()
        if self.reports is not None and hasattr(self.reports, "close"):
            self.reports.close()
