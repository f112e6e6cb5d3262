"""The sweep's JSON-lines file: reading it, checking each line, repairing it, and the sink that appends to it.

Part of :mod:`softseg.design.sweep` (docs/sweeps.md has the file layout).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from softseg.design.sweep.sampling import CORNERS, FORMAT_VERSION, IDENTITY_KEYS, STATUSES, box_samples
from softseg.errors import SoftsegError
from softseg.files import parse_json, read_bytes
from softseg.plant_fmu import Parameters
from softseg.ranges import MAX_SWEEP_SAMPLES
from softseg.realtime.gains import Bounds

__all__ = ["SweepFile", "MAX_SWEEP_BYTES", "read_sweep", "record_problem", "RepairResult", "repair_sweep", "Sink",
           "record_order"]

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


#: The largest sweep file read [bytes]: ~400 000 lines of ~600 bytes, four times the most samples one sweep draws.
MAX_SWEEP_BYTES = 256 * 1024 * 1024


@dataclass
class _Line:
    """One complete line of a sweep file, parsed: its object, or why it is not a record."""

    lineno: int
    raw: bytes
    obj: Any = None
    why: str | None = None
    parsed: bool = True       # False: not JSON softseg reads (``why`` says what)

    def problem(self) -> str:
        """``is not valid JSON (...)`` or ``is not a sample record (...)``, for a message after ``line N``."""
        return f"is {self.why}" if not self.parsed else f"is not a sample record ({self.why})"


def _parse(path: Path, lineno: int, raw: bytes) -> _Line:
    """One line through the bounded JSON parser (nesting, numbers): a bad line is a reason, never an exception."""
    try:
        return _Line(lineno, raw, parse_json(raw, f"line {lineno}", "line"))
    except SoftsegError as exc:
        return _Line(lineno, raw, why=str(exc).removeprefix(f"line {lineno}: "), parsed=False)


def _read_lines(path: Path) -> tuple[bytes, list[_Line], int]:
    """The file's bytes (bounded), its complete non-blank lines parsed, and the offset after the last one."""
    if not path.exists():
        raise SoftsegError(f"{path}: no such sweep file")
    data = read_bytes(path, "sweep file", MAX_SWEEP_BYTES)
    end = data.rfind(b"\n") + 1  # only newline-terminated lines count: a kill can cut the last one short
    lines = [_parse(path, n, raw) for n, raw in enumerate(data[:end].split(b"\n")[:-1], start=1) if raw.strip()]
    return data, lines, end


def _is_header(line: _Line) -> bool:
    return line.why is None and isinstance(line.obj, dict) and line.obj.get("softseg_sweep") is not None


def _judge(header: dict, lines: list[_Line]) -> None:
    """Set ``why`` on every record line that is not a record the header's sweep wrote.

    Beyond the fields (:func:`record_problem`): a ``random:<index>`` id has that index, a ``corner:`` id names a
    corner, and the k, d, alpha of either are the ones the header's seed and box give for it (drawn again
    with :func:`~softseg.design.sweep.sampling.box_samples`: a forged ``random:7`` is not taken as done); other
    ids (the named plants of a verification) are not drawn, so not checked so; a header without box and seed,
    written by hand, is not checked so either.  An id on two lines is on neither (which one is genuine cannot
    be told: the sample runs again).  A header whose box or seed is not one raises SoftsegError (the caller
    names the file).
    """
    for line in lines:
        if line.why is None:
            line.why = record_problem(line.obj) or _id_problem(line.obj)
    if "box" in header or "seed" in header:     # every header run_sweep writes has both
        indices = [ln.obj["index"] for ln in lines if ln.why is None and ln.obj["id"].startswith("random:")]
        drawn = _header_samples(header, max(indices, default=-1) + 1)
        for line in lines:
            want = drawn.get(line.obj["id"]) if line.why is None else None
            if want is not None:
                line.why = _plant_problem(line.obj, want)
    first: dict[str, _Line] = {}
    for line in lines:
        if line.why is None:
            other = first.setdefault(line.obj["id"], line)
            if other is not line:
                other.why = line.why = f"id {line.obj['id']!r} is on lines {other.lineno} and {line.lineno}"


def _header_samples(header: dict, n: int) -> dict[str, tuple[float, float, float]]:
    """k, d, alpha by id of the first ``n`` random samples and the corners of the header's seed and box."""
    box, seed = header.get("box"), header.get("seed")
    try:
        if not isinstance(box, dict) or isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError("not a table and an integer")
        nominal = Parameters.from_mapping({**(header.get("nominal") or {}), **{k: box[k] for k in _ESTIMATED}},
                                          "the header's nominal")
        bounds = Bounds(**{f.name: box[f.name] for f in dataclasses.fields(Bounds) if f.name in box})
        samples = box_samples(n, seed, nominal, bounds, corners=True)
    except (TypeError, KeyError, ValueError, SoftsegError) as exc:
        raise SoftsegError(f"box = {_short(box)}, seed = {_short(seed)}: not the box and seed of a sweep header "
                           f"({exc})") from None
    return {s.id: (s.k, s.d, s.alpha) for s in samples}


_ESTIMATED = ("k", "d", "alpha")


def _judge_or_refuse(path: Path, header: dict, lines: list[_Line]) -> None:
    try:
        _judge(header, lines)
    except SoftsegError as exc:
        raise SoftsegError(f"{path}: line 1 (the header): {exc}") from None


def _id_problem(obj: dict) -> str | None:
    """A ``random:`` id must carry its index (bounded), a ``corner:`` id a corner's name; other ids are other plants."""
    rid, index = obj["id"], obj.get("index")
    if rid.startswith("random:") and not (isinstance(index, int) and 0 <= index < MAX_SWEEP_SAMPLES
                                           and rid == f"random:{index}"):
        return f"id {_short(rid)} with index = {_short(index)} is not a sample of a sweep"
    if rid.startswith("corner:") and (rid[7:] not in CORNERS or index is not None):
        return f"id {_short(rid)} is not a corner of a sweep"
    return None


def _plant_problem(obj: dict, want: tuple[float, float, float]) -> str | None:
    for key, w in zip(_ESTIMATED, want):
        if not math.isclose(obj[key], w, rel_tol=1e-12, abs_tol=1e-300):
            return f"{key} = {obj[key]!r} is not the {w!r} the header's seed and box give {obj['id']}"
    return None


def read_sweep(path: str | os.PathLike, *, finished: bool = False) -> SweepFile:
    """Read a sweep file: the header and one record per finished sample.

    The file is read bounded (:data:`MAX_SWEEP_BYTES`, a regular file: ``/dev/null`` is refused), each line
    through softseg's bounded JSON parser (200 000 nested brackets or a 5001-digit metric are a bad line,
    not a traceback), and each record is checked against the header (:func:`_judge`).

    Parameters
    ----------
    path : path-like
    finished : bool
        The file must have its header (``--summary``, ``plot``): an empty file is refused; resume
        reads an empty file (a sweep killed before its header) as a sweep not begun.

    Returns
    -------
    SweepFile

    Raises
    ------
    SoftsegError
        The file cannot be read, is empty with ``finished``, its first line is not a sweep header, or a
        complete line other than the last is not a sample record of the header's
        sweep (one line naming the file and the line number, and ``--repair``).

    Examples
    --------
    >>> f = read_sweep("sweep.jsonl")                   # doctest: +SKIP
    >>> len(f.records), f.header["controller"]          # doctest: +SKIP
    """
    path = Path(path)
    data, lines, end = _read_lines(path)
    n_cut = 1 if data[end:].strip() else 0
    if not lines and finished:
        raise SoftsegError(f"{path}: no sweep header (an empty file, or one line cut short): not a sweep file")
    if not lines:
        return SweepFile(path, None, [], n_cut, end)
    head, rest = lines[0], lines[1:]
    if not head.parsed:
        raise SoftsegError(f"{path}: line {head.lineno} {head.problem()}; not a sweep file softseg reads")
    if not _is_header(head):
        raise SoftsegError(f"{path}: not a softseg sweep file (line {head.lineno} is not a sweep header)")
    header = head.obj
    if header["softseg_sweep"] != FORMAT_VERSION:
        raise SoftsegError(f"{path}: sweep file format {_short(header['softseg_sweep'])}, this softseg reads "
                           f"{FORMAT_VERSION}")
    _judge_or_refuse(path, header, rest)
    bad = next((ln for ln in rest if ln.why is not None), None)
    if bad is not None and not bad.parsed:
        raise SoftsegError(f"{path}: line {bad.lineno} {bad.problem()}; only the last line may be cut short by a "
                           f"kill (softseg sweep --repair {path} moves such lines to {_rejected_path(path).name})")
    if bad is not None:
        raise SoftsegError(f"{path}: line {bad.lineno} {bad.problem()}; softseg sweep --repair {path} keeps the "
                           f"valid records and moves the rest to {_rejected_path(path).name}")
    records = sorted((ln.obj for ln in rest), key=record_order)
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

    Nothing is deleted: the bad lines (invalid JSON, records :func:`record_problem` refuses, records the
    header's seed and box do not give, both lines of an id written twice, a last line cut short by a kill)
    are appended as they were to ``FILE.rejected`` (written and synced first), then the file is replaced, in
    one rename, by its header and valid lines in their order.  Refused while a sweep is writing the file
    (its lock), and when the first line is not a sweep header (not a sweep file).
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
        data, lines, end = _read_lines(path)
        if not lines or not (_is_header(lines[0]) and lines[0].obj.get("softseg_sweep") == FORMAT_VERSION):
            n = lines[0].lineno if lines else 1
            raise SoftsegError(f"{path}: line {n} is not a sweep header of format {FORMAT_VERSION}: "
                               "not a sweep file softseg can repair")
        head, rest = lines[0], lines[1:]
        _judge_or_refuse(path, head.obj, rest)
        tail = data[end:]
        if tail.strip():   # after the final newline: a line a kill cut short, whatever it parses as
            rest.append(_Line(data[:end].count(b"\n") + 1, tail, why="cut short (no newline at the end: a kill)",
                              parsed=False))
        kept = [head.raw] + [ln.raw for ln in rest if ln.why is None]
        bad = [ln for ln in rest if ln.why is not None]
        rej_path = _rejected_path(path)
        if bad:
            try:
                with open(rej_path, "ab") as rf:
                    rf.write(b"".join(ln.raw + b"\n" for ln in bad))
                    rf.flush()
                    os.fsync(rf.fileno())
                tmp = path.with_name(path.name + ".repair-tmp")
                with open(tmp, "wb") as tf:
                    tf.write(b"".join(line + b"\n" for line in kept))
                    tf.flush()
                    os.fsync(tf.fileno())
                os.replace(tmp, path)
            except OSError as exc:
                raise SoftsegError(f"{path}: cannot write the repaired file or {rej_path.name} "
                                   f"({exc.strerror or exc}); the sweep file is unchanged") from None
    return RepairResult(path, rej_path, len(kept) - 1,
                        [(ln.lineno, ln.why if not ln.parsed or ln.why.startswith("cut short") else
                          f"not a sample record ({ln.why})") for ln in bad])


def _first_difference(old: Any, new: Any, key: str) -> tuple[str, Any, Any] | None:
    """The first leaf at which two JSON values differ: (dotted key, old, new)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in dict.fromkeys([*old, *new]):
            diff = _first_difference(old.get(k), new.get(k), f"{key}.{k}")
            if diff:
                return diff
        return None
    return None if old == new else (key, old, new)


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (inside dicts and lists) as None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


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
        # one write call per line: a kill leaves whole lines, or a cut-short last one that resume drops; a
        # non-finite metric is written as null (no value), the only form the reader takes (numbers are finite)
        self.fh.write((json.dumps(_finite(obj)) + "\n").encode())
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
