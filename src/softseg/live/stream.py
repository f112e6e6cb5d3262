"""The watcher's side of the high level's stream: receive, decode, keep a rolling window, derive events.

:class:`WatchBuffer` holds the last samples (each the dict :func:`softseg.realtime.watch.unpack_watch`
gives), numbered from the start so that every page session reads "what came after sample n" without
copying the window; :meth:`WatchBuffer.add` derives the events the page lists (mode switches, the high
level's state, the low level's watchdog and faults, counters that moved, datagrams lost).
:class:`UdpWatchReceiver` fills it from a UDP port (junk is counted, never shown);
:func:`replay_trace` fills it from a finished co-simulation's ``trace.csv`` at ``speed`` times real time.

Examples
--------
>>> from softseg.live.stream import WatchBuffer
>>> b = WatchBuffer(maxlen=100)
>>> base = {"seq": 0, "t_s": 0.0, "mode": "normal", "state": "run", "low_state": None}
>>> b.add(dict(base))
>>> b.add({**base, "seq": 1, "t_s": 0.5, "mode": "compliant"})
>>> n, rows = b.since(0)
>>> n, [r["mode"] for r in rows], [e[1] for e in b.events_list()]
(2, ['normal', 'compliant'], ['mode normal -> compliant'])
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import deque
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.files import csv_rows, read_text
from softseg.realtime.columns import WATCH_TRACE_COLUMNS
from softseg.realtime.watch import COUNTERS, unpack_watch

__all__ = ["UdpWatchReceiver", "WatchBuffer", "replay_trace", "MAX_SEQ_GAP", "MAX_T_JUMP_S", "RESYNC"]

#: Counters whose increase is an event on the page (the others grow every period).
_EVENT_COUNTERS = tuple(c for c in COUNTERS if c not in ("frames", "sent", "hold", "safe"))


#: The most datagrams that may be missing between two samples of one stream, and the most stream time [s]
#: that may pass between them: a sample beyond either (``t_s = 1e6``, ``seq = 2**64 - 1``, a non-finite
#: ``t_s``) is dropped, not shown, so one forged datagram neither moves the page's time axis nor sets
#: "lost" for good.  :data:`RESYNC` such samples in a row that follow each other within the bounds are a
#: new stream (a restarted high level numbers from 0 again) and are taken.
MAX_SEQ_GAP = 1000
MAX_T_JUMP_S = 60.0
RESYNC = 3


def _follows(a: dict, b: dict) -> bool:
    """``b`` is a plausible next sample after ``a`` of the same stream."""
    return 0 < b["seq"] - a["seq"] <= MAX_SEQ_GAP + 1 and a["t_s"] <= b["t_s"] <= a["t_s"] + MAX_T_JUMP_S


class WatchBuffer:
    """A thread-safe rolling window of decoded samples, numbered from 0, and the last events."""

    def __init__(self, maxlen: int = 4000, max_events: int = 40):
        self._rows: deque = deque(maxlen=int(maxlen))
        self._events: deque = deque(maxlen=int(max_events))
        self._lock = threading.Lock()
        self.n = 0              # samples added since the start
        self.junk = 0           # datagrams that did not decode, or did not follow the stream (dropped)
        self.lost = 0           # datagrams missing between two sequence numbers
        self.last: dict | None = None
        self._stray: list[dict] = []   # samples that did not follow the stream, in a row

    def add(self, d: dict) -> None:
        """Take one decoded sample: appended if it follows the stream (:func:`_follows`), else held aside;
        :data:`RESYNC` held samples that follow each other start the stream anew."""
        with self._lock:
            if not (isinstance(d.get("t_s"), float | int) and math.isfinite(d["t_s"])
                    and isinstance(d.get("seq"), int)):
                self.junk += 1
                return
            prev = self.last
            if prev is not None and not _follows(prev, d):
                self._hold(d)
                return
            self.junk += len(self._stray)     # the genuine stream went on: they were strays
            self._stray.clear()
            self._append(prev, d)

    def _hold(self, d: dict) -> None:
        if self._stray and not _follows(self._stray[-1], d):
            self.junk += len(self._stray)
            self._stray.clear()
        self._stray.append(d)
        if len(self._stray) == RESYNC:      # a stream of its own: a restarted publisher
            run, self._stray = self._stray, []
            self._events.append((run[0]["t_s"], f"stream restarted at seq {run[0]['seq']}"))
            prev = None
            for x in run:
                self._append(prev, x)
                prev = x

    def _append(self, prev: dict | None, d: dict) -> None:
        if prev is not None:
            gap = d["seq"] - prev["seq"] - 1
            if gap > 0:
                self.lost += gap
            self._derive_events(prev, d)
        self._rows.append(d)
        self.last = d
        self.n += 1

    def _derive_events(self, a: dict, b: dict) -> None:
        t = b["t_s"]
        for key, label in (("mode", "mode"), ("state", "high level"), ("low_state", "low level")):
            if b.get(key) != a.get(key) and b.get(key) is not None:
                self._events.append((t, f"{label} {a.get(key) or 'none'} -> {b[key]}"))
        for c in _EVENT_COUNTERS:
            k = f"n_{c}"
            if k in b and b[k] > a.get(k, b[k]):
                self._events.append((t, f"{c} +{b[k] - a[k]} (total {b[k]})"))

    def since(self, n: int) -> tuple[int, list[dict]]:
        """(samples added so far, the samples numbered ``n`` and later that are still in the window)."""
        with self._lock:
            first = self.n - len(self._rows)
            start = max(n, first) - first
            return self.n, list(self._rows)[start:] if start < len(self._rows) else []

    def events_list(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self._events)


class UdpWatchReceiver:
    """A thread that reads datagrams on ``bind`` into ``buffer`` (``start()``/``stop()``)."""

    def __init__(self, buffer: WatchBuffer, bind: tuple[str, int]):
        self.buffer = buffer
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((bind[0], int(bind[1])))
        except OSError as e:
            self._sock.close()

            raise SoftsegError(f"rig watch: cannot listen on UDP {bind[0]}:{bind[1]} ({e.strerror})") from None
        self._sock.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="softseg-watch-rx", daemon=True)
        self.received = 0

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()[:2]

    def start(self) -> UdpWatchReceiver:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(2048)
            except TimeoutError:
                continue
            except OSError:
                break
            self.received += 1
            try:
                d = unpack_watch(data)
            except ValueError:
                self.buffer.junk += 1
                continue
            self.buffer.add(d)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()


def _num(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def trace_samples(trace_csv, *, rate_hz: float = 30.0, p_max_psi: float = math.nan,
                  delta_th1_nm: float = math.nan, delta_th2_nm: float = math.nan) -> list[dict]:
    """A co-simulation's ``trace.csv`` as watch samples, decimated to ``rate_hz`` (the page's fields)."""
    path = Path(trace_csv)
    cells = [c for _, c in csv_rows(path, read_text(path, "trace file"))]   # bounded, as every file softseg reads
    need = WATCH_TRACE_COLUMNS
    missing = [c for c in need if not cells or c not in cells[0]]
    if missing:
        raise SoftsegError(f"{path}: not a softseg trace.csv (no column {missing[0]})")
    rows = [dict(zip(cells[0], c + [""] * (len(cells[0]) - len(c)))) for c in cells[1:]]   # short rows: empty
    out: list[dict] = []
    period = 1.0 / rate_hz
    next_t = -math.inf
    for r in rows:
        t = _num(r["t_s"])
        # trace.csv keeps 9 significant digits (1e-8 s after 1 s): a tenth of a millisecond of slack
        if t + 1e-4 < next_t:
            continue
        next_t = next_t + period if next_t + period > t else t + period     # phase-locked to the first row
        d = {"seq": len(out), "t_s": t, "frame": len(out), "mode": r.get("mode") or None, "state": "run",
             "low_state": None, "saturated": _num(r.get("saturated", "0")) > 0,
             "theta_rad": math.radians(_num(r["theta_deg"])), "theta_ref_rad": math.radians(_num(r["theta_ref_deg"])),
             "theta_target_rad": math.radians(_num(r["theta_target_deg"])), "delta_hat_nm": _num(r["delta_hat"]),
             # a trace.csv written before softseg had the column: no evidence (NaN), the rest as it is
             "evidence_nm": _num(r.get("evidence_nm", "nan")),
             "u": _num(r["u"]), "u_applied": _num(r["u_applied"]), "p_max_psi": p_max_psi,
             "delta_th1_nm": delta_th1_nm, "delta_th2_nm": delta_th2_nm, "step_us": math.nan, "link_seq": -1,
             "n_reports": 0, "publish_errors": 0}
        for i in (1, 2, 3):
            d[f"p_cmd_{i}_psi"] = _num(r[f"p_cmd_{i}_psi"])
            d[f"p_{i}_psi"] = _num(r[f"p_{i}_psi"])
        for c in COUNTERS:
            d[f"n_{c}"] = 0
        out.append(d)
    return out


def replay_trace(buffer: WatchBuffer, samples: list[dict], *, speed: float = 1.0, stop: threading.Event | None = None,
                 clock=time.monotonic) -> int:
    """Feed ``samples`` into ``buffer`` at ``speed`` times real time (their ``t_s``); returns how many went in."""
    if not (math.isfinite(speed) and speed > 0):
        raise SoftsegError(f"--speed {speed!r} must be a finite number > 0")
    stop = stop or threading.Event()
    t0 = clock()
    t_first = samples[0]["t_s"] if samples else 0.0
    n = 0
    for d in samples:
        wait = t0 + (d["t_s"] - t_first) / speed - clock()
        if wait > 0 and stop.wait(wait):
            break
        if stop.is_set():
            break
        buffer.add(d)
        n += 1
    return n
