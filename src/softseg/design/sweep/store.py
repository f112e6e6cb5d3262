"""The sweep's JSON-lines file: reading it, checking each line, repairing it, and the sink that appends to it.

Part of :mod:`softseg.design.sweep` (docs/sweeps.md has the file layout).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from softseg.design.sweep.sampling import CORNERS, FORMAT_VERSION, IDENTITY_KEYS, STATUSES
from softseg.errors import SoftsegError

__all__ = ["SweepFile", "read_sweep", "record_problem", "RepairResult", "repair_sweep", "Sink", "record_order"]

_FSYNC_EVERY_S = 1.0     # flush every line (a kill loses nothing written); fsync (power loss) at most this often


# --------------------------------------------------------------------------- the file
def record_order(rec: Mapping[str, Any]) -> tuple:
    """Canonical order of samples: random by index, then the corners, then anything else by id."""
    rid = str(rec.get("id"))
    if rid.startswith("random:") and isinstance(rec.get("index"), int):
        return (0, rec["index"], rid)
    if rid.startswith("corner:") and rid[7:] in CORNERS:
        return (1, CORNERS.index(rid[7:]), rid)
    return (2, 0, rid)


@dataclass
class SweepFile:
    """A sweep file read back (:func:`read_sweep`).

    Attributes
    ----------
    path : Path
    header : dict or None
        None for an empty file (or one holding only a cut-short first line).
    records : list of dict
        The finished samples, first occurrence of each id, in canonical order
        (random by index, then the corners).
    n_cut : int
        1 if the last line was cut short (by a kill) and ignored, else 0.
    end_offset : int
        Byte offset just after the last complete line.
    """

    path: Path
    header: dict | None
    records: list[dict]
    n_cut: int = 0
    end_offset: int = 0

    @property
    def ids(self) -> set[str]:
        return {r["id"] for r in self.records}


def read_sweep(path: str | os.PathLike) -> SweepFile:
    """Read a sweep file: the header and one record per finished sample.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    SweepFile

    Raises
    ------
    SoftsegError
        The file cannot be read, its first line is not a sweep header, or a
        complete line other than the last is not a sample record (one line
        naming the file and the line number).

    Examples
    --------
    >>> f = read_sweep("sweep.jsonl")                   # doctest: +SKIP
    >>> len(f.records), f.header["controller"]          # doctest: +SKIP
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SoftsegError(f"{path}: no such sweep file") from None
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the sweep file ({exc.strerror or exc})") from None
    end = data.rfind(b"\n") + 1  # only newline-terminated lines count: a kill can cut the last one short
    n_cut = 1 if data[end:].strip() else 0
    header, records, seen = None, [], set()
    for lineno, raw in enumerate(data[:end].split(b"\n")[:-1], start=1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise SoftsegError(f"{path}: line {lineno} is not valid JSON ({exc}); only the last line may be cut "
                               f"short by a kill (softseg sweep --repair {path} moves such lines to "
                               f"{_rejected_path(path).name})") from None
        if header is None:
            if not isinstance(obj, dict) or obj.get("softseg_sweep") is None:
                raise SoftsegError(f"{path}: not a softseg sweep file (line {lineno} is not a sweep header)")
            if obj["softseg_sweep"] != FORMAT_VERSION:
                raise SoftsegError(f"{path}: sweep file format {obj['softseg_sweep']!r}, this softseg reads "
                                   f"{FORMAT_VERSION}")
            header = obj
            continue
        problem = record_problem(obj)
        if problem:
            raise SoftsegError(f"{path}: line {lineno} is not a sample record ({problem}); "
                               f"softseg sweep --repair {path} keeps the valid records and moves the rest to "
                               f"{_rejected_path(path).name}")
        if obj["id"] not in seen:  # never written twice by run_sweep; keep the first should someone append
            seen.add(obj["id"])
            records.append(obj)
    records.sort(key=record_order)
    return SweepFile(path, header, records, n_cut, end)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def record_problem(obj: Any) -> str | None:
    """Why a parsed line is not a sample record that the summary and resume can use (None: it is one).

    The fields written by :func:`run_sweep`: ``id`` (str), ``status`` (one of :data:`STATUSES`),
    ``index`` (int or null), ``k``, ``d``, ``alpha`` (finite numbers), ``metrics`` (null or a table of
    numbers / nulls), ``wall_time_s`` (number or null), ``error`` (string or null).
    """
    if not isinstance(obj, dict):
        return f"a JSON {type(obj).__name__}, not an object"
    if not isinstance(obj.get("id"), str):
        return f"id = {_short(obj.get('id'))} is not a string"
    if obj.get("status") not in STATUSES:
        return f"status = {_short(obj.get('status'))} is not one of {', '.join(STATUSES)}"
    if obj.get("index") is not None and not (isinstance(obj["index"], int) and not isinstance(obj["index"], bool)):
        return f"index = {_short(obj['index'])} is not an integer"
    for key in ("k", "d", "alpha"):
        if not (_is_number(obj.get(key)) and math.isfinite(obj[key])):
            return f"{key} = {_short(obj.get(key))} is not a finite number"
    metrics = obj.get("metrics")
    if metrics is not None:
        if not isinstance(metrics, dict):
            return f"metrics = {_short(metrics)} is not a table"
        for name, v in metrics.items():
            if v is not None and not _is_number(v):
                return f"metrics.{name} = {_short(v)} is not a number"
    if obj.get("wall_time_s") is not None and not _is_number(obj["wall_time_s"]):
        return f"wall_time_s = {_short(obj['wall_time_s'])} is not a number"
    if obj.get("error") is not None and not isinstance(obj["error"], str):
        return f"error = {_short(obj['error'])} is not a string"
    return None


def _rejected_path(path: Path) -> Path:
    return path.with_name(path.name + ".rejected")


@dataclass
class RepairResult:
    """What :func:`repair_sweep` did: records kept, lines moved to ``rejected_path`` with their reasons."""

    path: Path
    rejected_path: Path
    kept: int
    rejected: list[tuple[int, str]]

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``format()`` is the old name)."""
        return self.format()

    def __str__(self) -> str:
        return self.to_text()

    def format(self, max_lines: int = 20) -> str:
        if not self.rejected:
            return f"{self.path}: {self.kept} valid records, nothing to repair"
        lines = [f"{self.path}: kept the header and {self.kept} records; moved {len(self.rejected)} line(s) to "
                 f"{self.rejected_path} (appended, as they were):"]
        lines += [f"  line {n}: {why}" for n, why in self.rejected[:max_lines]]
        if len(self.rejected) > max_lines:
            lines.append(f"  ... and {len(self.rejected) - max_lines} more")
        return "\n".join(lines)


def repair_sweep(path: str | os.PathLike) -> RepairResult:
    """Keep the header and the valid records of a sweep file; move every other line to ``FILE.rejected``.

    Nothing is deleted: the bad lines (invalid JSON, records :func:`record_problem` refuses, a last line
    cut short by a kill) are appended as they were to ``FILE.rejected`` (written and synced first), then
    the file is replaced, in one rename, by its header and valid lines in their order.  Refused while a
    sweep is writing the file (its lock), and when the first line is not a sweep header (not a sweep file).
    """
    path = Path(path)
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise SoftsegError(f"{path}: no such sweep file") from None
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the sweep file ({exc.strerror or exc})") from None
    with fh:
        try:
            import fcntl

            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:
            pass
        except OSError:
            raise SoftsegError(f"{path}: a sweep is writing this file; repair it when the sweep has stopped") from None
        data = fh.read()
        kept_lines, bad_lines, rejected, header_seen = [], [], [], False
        lines = data.split(b"\n")
        for lineno, raw in enumerate(lines, start=1):
            last = lineno == len(lines)
            if not raw.strip():
                continue
            obj = None
            if last:   # after the final newline: a line a kill cut short, whatever it parses as
                why = "cut short (no newline at the end: a kill)"
            else:
                try:
                    obj = json.loads(raw)
                    why = record_problem(obj) if header_seen else None
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    why = f"not valid JSON ({exc})"
            if not header_seen:
                if why is not None or not (isinstance(obj, dict) and obj.get("softseg_sweep") == FORMAT_VERSION):
                    raise SoftsegError(f"{path}: line {lineno} is not a sweep header of format {FORMAT_VERSION}: "
                                       "not a sweep file softseg can repair")
                header_seen = True
                kept_lines.append(raw)
                continue
            if why is None:
                kept_lines.append(raw)
            else:
                bad_lines.append(raw)
                rejected.append((lineno, why))
        rej_path = _rejected_path(path)
        if rejected:
            try:
                with open(rej_path, "ab") as rf:
                    rf.write(b"".join(line + b"\n" for line in bad_lines))
                    rf.flush()
                    os.fsync(rf.fileno())
                tmp = path.with_name(path.name + ".repair-tmp")
                with open(tmp, "wb") as tf:
                    tf.write(b"".join(line + b"\n" for line in kept_lines))
                    tf.flush()
                    os.fsync(tf.fileno())
                os.replace(tmp, path)
            except OSError as exc:
                raise SoftsegError(f"{path}: cannot write the repaired file or {rej_path.name} "
                                   f"({exc.strerror or exc}); the sweep file is unchanged") from None
    return RepairResult(path, rej_path, len(kept_lines) - (1 if header_seen else 0), rejected)


def _first_difference(old: Any, new: Any, key: str) -> tuple[str, Any, Any] | None:
    """The first leaf at which two JSON values differ: (dotted key, old, new)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in dict.fromkeys([*old, *new]):
            diff = _first_difference(old.get(k), new.get(k), f"{key}.{k}")
            if diff:
                return diff
        return None
    return None if old == new else (key, old, new)


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


class Sink:
    """The sweep file, open for appending under an exclusive lock."""

    def __init__(self, path: Path, overwrite: bool):
        self.path, self.fh = path, None
        if path.is_dir():
            raise SoftsegError(f"{path}: is a folder, not a sweep file")
        self.created = not path.exists()
        if not self.created:
            self._open()
            if overwrite:
                os.ftruncate(self.fh.fileno(), 0)
        try:
            self._read()
        except SoftsegError:
            if self.fh is not None:
                self.fh.close()
            raise
        self.n_written = 0
        self.last_sync = time.monotonic()

    def _open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.fh = open(self.path, "ab")
        except OSError as exc:
            raise SoftsegError(f"{self.path}: cannot write the sweep file ({exc.strerror or exc})") from None
        try:
            import fcntl

            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # not POSIX: no lock, the rest works
            pass
        except OSError:
            self.fh.close()
            self.fh = None
            raise SoftsegError(f"{self.path}: another sweep is writing this file") from None

    def _read(self) -> None:
        self.existing = read_sweep(self.path) if self.fh is not None else SweepFile(self.path, None, [])
        self.done = self.existing.ids
        self.header_written = self.existing.header is not None

    def check(self, header: Mapping[str, Any], keys: Iterable[str] = IDENTITY_KEYS) -> None:
        """Refuse to add to a file made by a different sweep."""
        old = self.existing.header
        if old is None:
            return
        for key in keys:
            diff = _first_difference(old.get(key), header.get(key), key)
            if diff:
                where, was, now = diff
                raise SoftsegError(f"{self.path}: made by a different sweep ({where} = {_short(was)} there, "
                                   f"{_short(now)} now); choose another --out or delete the file")

    def begin(self, header: Mapping[str, Any]) -> None:
        if self.fh is None:  # a new file: created only now, after every check passed
            self._open()
            self._read()  # another sweep may have started it in the meantime
            self.check(header)
        # drop a line cut short by a kill (its sample is run again) and an unfinished header
        os.ftruncate(self.fh.fileno(), self.existing.end_offset if self.header_written else 0)
        if not self.header_written:
            self._write(header)
            self.sync()
            self.header_written = True

    def _write(self, obj: Mapping[str, Any]) -> None:
        # one write call per line: a kill leaves whole lines, or a cut-short last one that resume drops
        self.fh.write((json.dumps(obj) + "\n").encode())
        self.fh.flush()

    def write(self, record: Mapping[str, Any]) -> None:
        self._write(record)
        self.n_written += 1
        self.done.add(record["id"])
        if time.monotonic() - self.last_sync >= _FSYNC_EVERY_S:
            self.sync()

    def sync(self) -> None:
        with contextlib.suppress(OSError):
            os.fsync(self.fh.fileno())
        self.last_sync = time.monotonic()

    def close(self, failed: bool) -> None:
        if self.fh is None:
            return
        if self.header_written:
            self.sync()
        self.fh.close()  # releases the lock
        if failed and self.created and not self.n_written:
            with contextlib.suppress(OSError):
                self.path.unlink()  # failed before any result (e.g. no scheduler): leave nothing behind
