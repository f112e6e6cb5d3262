"""Crash-safe CSV telemetry for the rig, in the format ``softseg identify --data`` reads.

:class:`TelemetryWriter` queues rows from the control loop and writes whole lines from a thread of its own
(``os.write`` every ``flush_interval_s``, ``os.fsync`` every ``fsync_interval_s``); :func:`read_telemetry`
ignores a truncated last line and :func:`recover` cuts it off.  What a kill or a power loss leaves in the file:
docs/rig.md, "Crash-safe telemetry".

Examples
--------
>>> import os, tempfile
>>> from softseg.realtime.telemetry import TelemetryWriter, read_telemetry
>>> path = os.path.join(tempfile.mkdtemp(), "trial_01.csv")
>>> with TelemetryWriter(path, extra_columns=("p_cmd_1_psi",)) as w:
...     w.log((0.0, 1.0, 2.0, 3.0, 0.1, 1.5))
>>> header, rows, truncated = read_telemetry(path)
>>> header[:2], rows, truncated
(['t_s', 'p_1_psi'], [['0.0', '1.0', '2.0', '3.0', '0.1', '1.5']], False)
"""

from __future__ import annotations

import csv
import io
import os
import queue
import threading
import time
from collections.abc import Sequence

from softseg.errors import SoftsegError
from softseg.files import csv_rows, decode_utf8, read_bytes
from softseg.realtime.columns import TELEMETRY_COLUMNS

__all__ = ["TelemetryError", "TelemetryWriter", "read_telemetry", "recover", "MAX_TELEMETRY_BYTES"]

#: The largest telemetry file read back [bytes] (a day at 120 Hz is ~1 GB of rows; the virtual rig's runs a few MB).
MAX_TELEMETRY_BYTES = 1024 * 1024 * 1024

# Every telemetry file starts with softseg.realtime.columns.TELEMETRY_COLUMNS; the bend is in degrees in every
# file (as trace.csv and the draft's tables; docs/rig.md "The angle column").

_STOP = object()


class TelemetryError(SoftsegError):
    """A telemetry file failure; one line, naming the file (exit 2 in the CLI)."""


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


class TelemetryWriter:
    """Appends rows to a new CSV file from a background thread.

    Parameters
    ----------
    path
        The file; refused if it exists unless ``overwrite``.
    extra_columns
        Names after :data:`TELEMETRY_COLUMNS`; every row has ``len(columns)`` values.
    flush_interval_s, fsync_interval_s
        How often the rows go to the kernel, and to the storage.
    max_queue
        Rows waiting for the thread; beyond it :meth:`log` drops the row and
        counts it (it never blocks the caller).
    """

    def __init__(self, path: str | os.PathLike, extra_columns: Sequence[str] = (), *,
                 flush_interval_s: float = 0.1, fsync_interval_s: float = 1.0, max_queue: int = 100_000,
                 overwrite: bool = False):
        self.path = os.fspath(path)
        extra = tuple(str(c) for c in extra_columns)
        self.columns = TELEMETRY_COLUMNS + extra
        bad = sorted({c for c in self.columns if self.columns.count(c) > 1 or not c or any(x in c for x in ',"\r\n')})
        if bad:
            raise TelemetryError(f"{self.path}: bad or repeated column name {bad[0]!r}")
        if not (0 < flush_interval_s <= fsync_interval_s):
            raise ValueError("need 0 < flush_interval_s <= fsync_interval_s")
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = float(fsync_interval_s)
        self._n = len(self.columns)
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise TelemetryError(f"{self.path}: telemetry file already exists; not overwriting it") from None
        except OSError as e:
            raise TelemetryError(f"{self.path}: cannot create the telemetry file ({e.strerror})") from None
        try:
            _write_all(self._fd, (",".join(self.columns) + "\n").encode())
            os.fsync(self._fd)
        except OSError as e:
            os.close(self._fd)
            raise TelemetryError(f"{self.path}: cannot write the header ({e.strerror})") from None
        self._q: queue.Queue = queue.Queue(maxsize=int(max_queue))
        self.rows_written = 0
        self.dropped = 0
        self.flushes = 0
        self.fsyncs = 0
        self.error: str | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"telemetry:{os.path.basename(self.path)}",
                                        daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ caller side
    def log(self, row: tuple) -> None:
        """Queue one row (a tuple of ``len(columns)`` numbers or strings); cheap, no I/O.

        Raises ValueError for a wrong number of values.  A row is dropped
        (and counted in ``dropped``) if the queue is full, the writer is
        closed or has failed (see ``error``); it never blocks.
        """
        if len(row) != self._n:
            raise ValueError(f"telemetry row has {len(row)} values, the columns are {self._n}")
        if self._closed or self.error is not None:
            self.dropped += 1
            return
        try:
            self._q.put_nowait(row)
        except queue.Full:
            self.dropped += 1

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        now = time.monotonic()
        next_flush, next_sync = now + self.flush_interval_s, now + self.fsync_interval_s
        dirty = False  # written to the kernel since the last fsync
        n_buf = 0
        stopping = False
        try:
            while True:
                timeout = max(0.0, next_flush - time.monotonic())
                try:
                    item = self._q.get(timeout=timeout)
                except queue.Empty:
                    item = None
                # take whatever else is waiting, bounded
                while item is not None:
                    if item is _STOP:
                        stopping = True
                        break
                    w.writerow(item)
                    n_buf += 1
                    if n_buf >= 10_000:
                        break
                    try:
                        item = self._q.get_nowait()
                    except queue.Empty:
                        item = None
                now = time.monotonic()
                if n_buf and (now >= next_flush or stopping or n_buf >= 10_000):
                    _write_all(self._fd, buf.getvalue().encode())
                    buf.seek(0)
                    buf.truncate()
                    self.rows_written += n_buf
                    n_buf = 0
                    self.flushes += 1
                    dirty = True
                if now >= next_flush:
                    next_flush = now + self.flush_interval_s
                if dirty and (now >= next_sync or stopping):
                    os.fsync(self._fd)
                    self.fsyncs += 1
                    dirty = False
                if now >= next_sync:
                    next_sync = now + self.fsync_interval_s
                if stopping:
                    return
        except Exception as e:  # disk full, I/O error, a row csv cannot write
            self.error = f"{self.path}: telemetry writer stopped: {e}"

    # ------------------------------------------------------------------ closing
    def stats(self) -> dict:
        return {"rows_written": self.rows_written, "dropped": self.dropped, "flushes": self.flushes,
                "fsyncs": self.fsyncs, "error": self.error}

    def close(self, timeout_s: float = 10.0) -> None:
        """Write and fsync everything queued, stop the thread, close the file.

        Raises TelemetryError if the writer failed or did not finish in time.
        """
        if self._closed:
            return
        self._closed = True
        t_end = time.monotonic() + timeout_s
        try:
            self._q.put(_STOP, timeout=timeout_s if self._thread.is_alive() else 0.0)
        except queue.Full:
            pass
        self._thread.join(max(0.0, t_end - time.monotonic()))
        alive = self._thread.is_alive()
        if not alive:
            os.close(self._fd)
        if self.error is not None:
            raise TelemetryError(self.error)
        if alive:
            raise TelemetryError(f"{self.path}: telemetry writer did not finish within {timeout_s} s")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_telemetry(path: str | os.PathLike) -> tuple[list[str], list[list[str]], bool]:
    """(header, rows as strings, truncated): a last line without its newline is left out, ``truncated=True``."""
    path = os.fspath(path)
    try:
        data = read_bytes(path, "telemetry file", MAX_TELEMETRY_BYTES)
    except SoftsegError as e:
        raise TelemetryError(str(e)) from None
    truncated = bool(data) and not data.endswith(b"\n")
    if truncated:
        data = data[: data.rfind(b"\n") + 1]
    rows = [cells for _, cells in csv_rows(path, decode_utf8(path, data))]
    if not rows:
        raise TelemetryError(f"{path}: no header line")
    return rows[0], rows[1:], truncated


def recover(path: str | os.PathLike) -> int:
    """Cut a truncated last line (no final newline) off ``path``; returns the bytes removed (0: none)."""
    path = os.fspath(path)
    with open(path, "r+b") as f:
        data = f.read()
        if not data or data.endswith(b"\n"):
            return 0
        keep = data.rfind(b"\n") + 1
        f.truncate(keep)
        f.flush()
        os.fsync(f.fileno())
    return len(data) - keep
