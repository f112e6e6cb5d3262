"""The rig programs' status file: what a deploy verifies and ``softseg rig status`` shows (stdlib only).

Each program rewrites one small JSON file about once a second, atomically, with who runs, the state, the counters
and the loop timing of its first and its last second, taken from :class:`EventRing`.  The file's content, the
windows and the rings: docs/rig.md, "The status files"; what verify checks: "Healthy first second" (in
"Deploying").
"""

from __future__ import annotations

import array
import json
import math
import os
import threading
import time
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.files import read_json
from softseg.realtime.gains import gains_hash, load_gains
from softseg.realtime.scheduler import percentile

__all__ = ["EventRing", "StatusReporter", "window_stats", "write_json_atomic", "read_status",
           "bundle_of", "controller_sha256", "MAX_STATUS_BYTES"]

#: The largest status file read [bytes] (one is ~2 kB).
MAX_STATUS_BYTES = 1024 * 1024


def window_stats(jitter_ns, exec_ns, period_ns: int | None = None) -> dict:
    """Timing of one window of periods (or frames).

    Parameters
    ----------
    jitter_ns, exec_ns : sequences of int
        Per period: start - deadline, and the time spent in the period's work [ns].
    period_ns : int, optional
        With it, ``overruns`` counts the periods whose work ended after the next deadline
        (``jitter + exec >= period``), as :class:`~softseg.realtime.scheduler.FixedRateLoop` counts them.

    Returns
    -------
    dict
        ``n``, ``overruns`` (with ``period_ns``), and p50/p99/max of both in µs.
    """
    js, es = sorted(jitter_ns), sorted(exec_ns)
    out: dict[str, float] = {"n": len(js)}
    if period_ns is not None:
        out["overruns"] = sum(1 for j, e in zip(jitter_ns, exec_ns) if j + e >= period_ns)
    for name, vals in (("jitter", js), ("exec", es)):
        out[f"{name}_us_p50"] = percentile(vals, 50) / 1e3
        out[f"{name}_us_p99"] = percentile(vals, 99) / 1e3
        out[f"{name}_us_max"] = vals[-1] / 1e3 if vals else math.nan
    return out


class EventRing:
    """A fixed ring of (a, b) int64 pairs; ``n`` counts every pair ever recorded.

    The loop calls :meth:`record`; another thread calls :meth:`since` (under
    the GIL a torn read can only mix neighbouring events, which the 1 s
    statistics do not notice).
    """

    def __init__(self, capacity: int = 65536):
        self.cap = int(capacity)
        self.a = array.array("q", bytes(8 * self.cap))
        self.b = array.array("q", bytes(8 * self.cap))
        self.n = 0

    def record(self, a: int, b: int) -> None:
        i = self.n % self.cap
        self.a[i] = a
        self.b[i] = b
        self.n += 1

    def since(self, n_from: int, n_to: int | None = None) -> tuple[int, list[int], list[int]]:
        """(n_now, a's, b's) of events n_from .. n_to-1 (those still in the ring)."""
        n_now = self.n if n_to is None else min(n_to, self.n)
        lo = max(n_from, n_now - self.cap, 0)
        idx = [k % self.cap for k in range(lo, n_now)]
        return n_now, [self.a[i] for i in idx], [self.b[i] for i in idx]


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as JSON to ``path`` so that a reader sees the old or the new file, never a part."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, default=_jsonable, allow_nan=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _jsonable(v):
    if isinstance(v, Path):
        return str(v)
    return repr(v)


def read_status(path: str | os.PathLike) -> dict | None:
    """The status file's contents; None if missing or unreadable (a program that never started)."""
    try:   # bounded: a status file is a few kB; NaN is how it says "no timing yet"
        data = read_json(path, "status file", MAX_STATUS_BYTES, allow_nan=True)
    except SoftsegError:
        return None
    return data if isinstance(data, dict) else None


def bundle_of(config_path: str | os.PathLike | None) -> str | None:
    """The deploy bundle id of the release that holds ``config_path`` (its ``manifest.json``), else None."""
    if not config_path:
        return None
    data = read_status(Path(config_path).resolve().parent / "manifest.json")
    return data.get("bundle") if isinstance(data, dict) else None


def controller_sha256(controller_file) -> str:
    """:func:`~softseg.realtime.gains.gains_hash` of a controller.toml (the documented gains for None)."""

    return gains_hash(load_gains(controller_file or None))


class StatusReporter:
    """A daemon thread that writes ``snapshot()`` to ``path`` every ``interval_s``.

    Parameters
    ----------
    path : path
        The status file (its folder is created).
    snapshot : callable
        Returns the dict to write; called in the reporter thread.
    interval_s : float
        Time between writes [s].
    """

    def __init__(self, path, snapshot, interval_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.snapshot = snapshot
        self.interval_s = float(interval_s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)
        self.errors = 0

    def start(self) -> StatusReporter:
        self._write()
        self._thread.start()
        return self

    def _write(self, **extra) -> None:
        try:
            write_json_atomic(self.path, {**self.snapshot(), **extra, "written_unix": time.time()})
        except OSError:
            self.errors += 1   # a full disk must not stop the loop; the reader sees an old file

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._write()

    def stop(self, **final) -> None:
        """Stop the thread and write once more with ``running = False`` and ``final``."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._write(running=False, **final)
