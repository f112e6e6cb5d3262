"""Reading and writing softseg's files: TOML, JSON, CSV text, files and folders written all at once (stdlib only).

One home for the file helpers every layer uses, so that errors read the
same everywhere, and the one bounded reader behind every CSV, JSON and TOML
file the tools read (docs/rig.md, "Threat model and limits"):

* only a regular file is read (a FIFO, a device or a folder in its place is
  refused without a read that could block; a symbolic link is followed, and
  what it points to must be a regular file too), and at most ``max_bytes`` of it;
* bad bytes are ``path:line: not UTF-8 text``; TOML and JSON nested deeper than
  :data:`MAX_NESTING` are refused (TOML by a linear scan before tomllib's recursive
  parser sees it, JSON by json's recursion check and on the parsed value);
* every number a TOML or JSON file holds is finite and an integer fits 64
  bits (``nan``, ``inf``, ``1e400`` and a 5001-digit integer are refused);
* a CSV cell over the csv module's 128 KiB field limit is ``path:line``.

Each failure is a one-line :class:`~softseg.errors.SoftsegError` naming the
file (and the line or the key).  Written files go to a temporary name beside
the target and are renamed into place (:func:`write_atomic`, :func:`atomic_dir`),
so a failure leaves nothing behind.  It imports only the standard library and
:mod:`softseg.errors`, so :mod:`softseg.realtime` (which runs on the Pi) may
use it; it sits outside the plant_fmu <- realtime <- design <- reports layers.

Examples
--------
>>> print(toml_table({"k": 0.5, "name": "a \\"b\\"", "flags": [True, 2]}), end="")
k = 0.5
name = "a \\"b\\""
flags = [true, 2]
>>> print(csv_text(["t_s", "theta_rad"], [[0.0, 0.01], [1, 2.5e-13]]), end="")
t_s,theta_rad
0,1
0.01,2.5e-13
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import numbers
import os
import re
import secrets
import shutil
import stat
import tempfile
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from softseg.errors import SoftsegError

__all__ = ["MAX_FILE_BYTES", "MAX_TOML_BYTES", "MAX_JSON_BYTES", "MAX_NESTING", "file_sha256", "read_bytes",
           "decode_utf8", "read_text", "read_toml", "parse_toml", "read_json", "parse_json", "csv_rows",
           "check_output_file", "check_output_dir", "write_atomic", "toml_value", "toml_table", "csv_text",
           "atomic_dir", "OUT_ROOT", "default_out"]

#: The largest file :func:`read_bytes` reads unless told otherwise [bytes] (a trial of the rig is ~2 MB).
MAX_FILE_BYTES = 64 * 1024 * 1024
#: The largest TOML file read [bytes]: rig.toml, controller.toml, params.toml, a scenario, box, spec or plan
#: (each a few kB; params.toml with its trial tables ~10 kB).
MAX_TOML_BYTES = 4 * 1024 * 1024
#: The largest JSON file read whole [bytes] (metrics.json, status files; a sweep file has its own bound).
MAX_JSON_BYTES = 64 * 1024 * 1024
#: The deepest nesting of arrays and tables a TOML or JSON file may have (softseg's own files need 4).
MAX_NESTING = 32
_INT64 = 2**63 - 1
#: The folder (under the working directory) every command writes into unless told otherwise.
OUT_ROOT = "softseg-out"


def default_out(*parts: str) -> Path:
    """The default output path ``./softseg-out/<parts>`` (under the current working directory, when called)."""
    return Path.cwd() / OUT_ROOT / Path(*parts)


# ---------------------------------------------------------------------------------------------------- reading
def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, hex (read in 1 MiB chunks: wheels and FMUs can be large)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _size(n: int) -> str:
    """A byte count for a message: bytes, KiB or MiB."""
    if n >= 1 << 20:
        return f"{n / (1 << 20):.4g} MiB"
    return f"{n / 1024:.4g} KiB" if n >= 1024 else f"{n} bytes"


def _kind(mode: int) -> str:
    """What a non-regular file is, for the message."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _too_big(path: Path, what: str, max_bytes: int, why: str, size: int | None = None) -> SoftsegError:
    amount = "more than" if size is None else f"{_size(size)} is more than"
    return SoftsegError(f"{path}: {amount} the {_size(max_bytes)} a {what} may have" + (f" ({why})" if why else ""))


def read_bytes(path: str | os.PathLike, what: str = "file", max_bytes: int = MAX_FILE_BYTES,
               why: str = "") -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them.

    The file is opened non-blocking and checked with ``fstat`` before anything is read, so that a FIFO
    (which would block for ever), a device (``/dev/zero`` never ends) or a folder in its place is refused
    at once; a symbolic link is followed (``rsync -a`` keeps them) and must lead to a regular file.

    Parameters
    ----------
    path : path-like
    what : str
        What the file is, for the message ("trial file", "plan").
    max_bytes : int
        The bound [bytes]; a larger file is refused before it is read.
    why : str, optional
        Why the bound is what it is, appended to its message.

    Raises
    ------
    SoftsegError
        One line naming the file: it cannot be opened, is not a regular file, or is larger than the bound.
    """
    path = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SoftsegError(f"{path}: cannot read the {what}: {_kind(st.st_mode)}, not a regular file")
        if st.st_size > max_bytes:
            raise _too_big(path, what, max_bytes, why, st.st_size)
        chunks: list[bytes] = []
        n = 0
        while True:     # bounded even if the file grows while it is read
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - n))
            if not chunk:
                return b"".join(chunks)
            chunks.append(chunk)
            n += len(chunk)
            if n > max_bytes:
                raise _too_big(path, what, max_bytes, why)
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def decode_utf8(path: str | os.PathLike, data: bytes) -> str:
    """``data`` as UTF-8 text (a byte-order mark is dropped); bad bytes raise SoftsegError with ``path:line``."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise SoftsegError(f"{path}:{line}: not UTF-8 text (byte {data[exc.start]:#04x})") from None


def read_text(path: str | os.PathLike, what: str = "file", max_bytes: int = MAX_FILE_BYTES, why: str = "") -> str:
    """:func:`read_bytes` decoded as UTF-8 (:func:`decode_utf8`)."""
    return decode_utf8(path, read_bytes(path, what, max_bytes, why))


# TOML's nesting scan, before tomllib's recursive parser sees the text: brackets outside strings and comments, each
# string skipped whole; every search starts where the last one ended, so the scan is linear whatever the quotes
_TOML_OUTSIDE = re.compile(r'"""|\'\'\'|["\'#\[\]{}]')
_BASIC_END = {'"""': re.compile(r'\\.|"""', re.S), '"': re.compile(r'\\.|["\n]', re.S)}
_LITERAL_END = re.compile(r"['\n]")


def _skip_basic(text: str, pos: int, end: re.Pattern) -> int:
    """The position after a basic string that starts at ``pos`` (its escapes skipped), or the text's end."""
    while (m := end.search(text, pos)) is not None:
        pos = m.end()
        if not m.group().startswith("\\"):
            return pos
    return len(text)


def _toml_depth(text: str) -> int:
    """The deepest nesting of ``[ ]`` and ``{ }`` outside TOML's strings and comments, in one linear pass
    (it stops at the first bracket beyond :data:`MAX_NESTING`: 5000 brackets cost 33)."""
    depth = deepest = pos = 0
    n = len(text)
    while (m := _TOML_OUTSIDE.search(text, pos)) is not None:
        tok, pos = m.group(), m.end()
        if tok in "[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_NESTING:
                return deepest
        elif tok in "]}":
            depth = max(0, depth - 1)
        elif tok == "#":
            nl = text.find("\n", pos)
            pos = n if nl < 0 else nl + 1
        elif tok == "'''":
            close = text.find("'''", pos)
            pos = n if close < 0 else close + 3
        elif tok == "'":
            close_m = _LITERAL_END.search(text, pos)
            pos = n if close_m is None else close_m.end()
        else:
            pos = _skip_basic(text, pos, _BASIC_END[tok])
    return deepest


def _refuse_deep(where: str, what: str, depth: int) -> None:
    if depth > MAX_NESTING:
        raise SoftsegError(f"{where}: the {what} nests arrays or tables more than the {MAX_NESTING} deep softseg "
                           "reads")


def _key_text(parts: list[str | int]) -> str:
    """A key path as a message names it, TOML-style: ``duration_s``, ``[reference] peak_deg``, ``[i2c.calibration]
    p_max_psi``, ``[plant] k[2]``, ``[trial[1]] index``."""
    n = len(parts)
    while n and isinstance(parts[n - 1], int):     # trailing list indices belong to the key: k[2]
        n -= 1
    tail = "".join(f"[{p}]" for p in parts[n:])
    if not n:
        return "a value" + tail
    table = ""
    for p in parts[:n - 1]:
        table += f"[{p}]" if isinstance(p, int) else ("." if table else "") + p
    return (f"[{table}] " if table else "") + f"{parts[n - 1]}{tail}"


def _check_values(value: Any, where: str, what: str) -> None:
    """Every number finite and every integer within 64 bits; nesting (dotted keys too) within MAX_NESTING.

    Iterative, so that a structure deeper than the limit is refused here, not by a RecursionError later.
    """
    stack: list[tuple[Any, list[str | int]]] = [(value, [])]
    while stack:
        v, parts = stack.pop()
        if isinstance(v, dict | list):
            _refuse_deep(where, what, len(parts))
            items = v.items() if isinstance(v, dict) else enumerate(v)
            stack.extend((x, [*parts, k]) for k, x in items)
        elif isinstance(v, float) and not math.isfinite(v):
            raise SoftsegError(f"{where}: {_key_text(parts)} = {v!r} must be finite")
        elif isinstance(v, int) and not isinstance(v, bool) and not -_INT64 - 1 <= v <= _INT64:
            raise SoftsegError(f"{where}: {_key_text(parts)} = an integer of {len(str(abs(v)))} digits is out of "
                               "the 64-bit range")


def parse_toml(text: str, where: str, what: str, *, finite: bool = True) -> dict:
    """``text`` as TOML, checked as :func:`read_toml` checks a file; ``where`` names it in the messages.

    ``finite=False`` leaves the numbers unchecked (the nesting is always checked): for a reader that picks a
    few keys and checks those itself (``softseg rig safe`` reaching the DACs through a broken rig.toml).
    """
    _refuse_deep(where, what, _toml_depth(text))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SoftsegError(f"{where}: invalid TOML ({what}): {' '.join(str(exc).split())}") from None
    except (RecursionError, ValueError) as exc:   # what the depth scan missed; an integer of 4300+ digits
        raise SoftsegError(f"{where}: invalid TOML ({what}): {' '.join(str(exc).split())[:200]}") from None
    if finite:
        _check_values(data, where, what)
    else:
        _check_values(_containers_only(data), where, what)
    return data


def _containers_only(value: Any) -> Any:
    """The nesting of ``value`` without its numbers (the depth check of ``finite=False``); iterative."""
    root: Any = {} if isinstance(value, dict) else []
    stack = [(value, root)]
    while stack:
        src, dst = stack.pop()
        for k, x in (src.items() if isinstance(src, dict) else enumerate(src)):
            if isinstance(x, dict | list):
                child: Any = {} if isinstance(x, dict) else []
                if isinstance(dst, dict):
                    dst[k] = child
                else:
                    dst.append(child)
                stack.append((x, child))
    return root


def read_toml(path: str | os.PathLike, what: str, max_bytes: int = MAX_TOML_BYTES, *, finite: bool = True) -> dict:
    """Parse ``path`` (bounded: :func:`read_bytes`; nesting, numbers: :func:`parse_toml`).

    Unreadable or non-regular files, bad bytes, invalid TOML, nesting deeper than :data:`MAX_NESTING`,
    ``nan``/``inf`` and integers beyond 64 bits raise SoftsegError naming the file and ``what``.
    A UTF-8 byte-order mark is accepted.
    """
    path = Path(path)
    return parse_toml(read_text(path, what, max_bytes), str(path), what, finite=finite)


def _json_int(text: str) -> int:
    if len(text.lstrip("-")) > 19:     # before int(): Python refuses 4300+ digits with a ValueError of its own
        raise _JsonNumber(f"an integer of {len(text.lstrip('-'))} digits is out of the 64-bit range")
    value = int(text)
    if not -_INT64 - 1 <= value <= _INT64:
        raise _JsonNumber(f"the integer {text} is out of the 64-bit range")
    return value


def _json_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _JsonNumber(f"{text} is not a finite number")
    return value


def _json_constant(text: str) -> float:
    raise _JsonNumber(f"{text} is not a finite number")


class _JsonNumber(SoftsegError):
    """A number json.loads handed to a hook that refuses it (turned into the caller's SoftsegError)."""


def parse_json(data: str | bytes, where: str, what: str = "JSON", *, allow_nan: bool = False) -> Any:
    """``data`` as JSON: nesting within :data:`MAX_NESTING`, numbers finite, integers within 64 bits.

    ``allow_nan`` accepts ``NaN`` and ``Infinity`` (the status files write NaN for "no data yet").  The nesting
    is checked on the parsed value (json's C scanner refuses deeper than Python's recursion limit itself, as a
    RecursionError caught here): a sweep file's 100 000 lines are parsed at json's speed.

    Raises
    ------
    SoftsegError
        ``where: not valid JSON (...)`` in one line, whatever the bytes.
    """
    try:
        text = data.decode("utf-8-sig") if isinstance(data, bytes) else data
    except UnicodeDecodeError as exc:
        raise SoftsegError(f"{where}: not valid JSON (not UTF-8: byte {data[exc.start]:#04x})") from None
    hooks: dict[str, Any] = {"parse_int": _json_int}
    if not allow_nan:
        hooks.update(parse_float=_json_float, parse_constant=_json_constant)
    too_deep = (f"{where}: not valid JSON (the {what} nests arrays or objects more than the {MAX_NESTING} deep "
                "softseg reads)")
    try:
        value = json.loads(text, **hooks)
    except _JsonNumber as exc:
        raise SoftsegError(f"{where}: not valid JSON ({exc})") from None
    except RecursionError:      # json's scanner checks its recursion: 200 000 brackets end here, cleanly
        raise SoftsegError(too_deep) from None
    except ValueError as exc:   # JSONDecodeError is a ValueError
        raise SoftsegError(f"{where}: not valid JSON ({' '.join(str(exc).split())[:200]})") from None
    if _deepest(value) > MAX_NESTING:
        raise SoftsegError(too_deep)
    return value


def _deepest(value: Any) -> int:
    """The nesting depth of a parsed value's containers (0 for a scalar); iterative, containers only."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict | list):
            deepest = max(deepest, depth)
            stack.extend((x, depth + 1) for x in (v.values() if isinstance(v, dict) else v)
                         if isinstance(x, dict | list))
    return deepest


def read_json(path: str | os.PathLike, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES, *,
              allow_nan: bool = False) -> Any:
    """A JSON file read with :func:`read_bytes` and parsed with :func:`parse_json`."""
    path = Path(path)
    return parse_json(read_bytes(path, what, max_bytes), str(path), what, allow_nan=allow_nan)


def csv_rows(path: str | os.PathLike, text: str, first_line: int = 1) -> Iterator[tuple[int, list[str]]]:
    """``(line number, cells)`` of CSV ``text`` (whose first line is line ``first_line`` of ``path``); a line
    the csv module cannot read (a cell over its field limit of 128 KiB) is a SoftsegError ``path:line: ...``."""
    reader = csv.reader(io.StringIO(text))
    while True:
        try:
            cells = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise SoftsegError(f"{path}:{reader.line_num + first_line - 1}: not a CSV line softseg reads "
                               f"({exc})") from None
        yield reader.line_num + first_line - 1, cells


# ---------------------------------------------------------------------------------------------------- writing
def _nearest_folder(path: Path) -> Path:
    """The nearest ancestor of ``path`` that exists (the folder a new file or folder would be made in)."""
    for parent in path.absolute().parents:
        if parent.exists():
            return parent
    return Path(path.absolute().anchor)


def _check_parent(path: Path, what: str) -> None:
    parent = _nearest_folder(path)
    if not parent.is_dir():
        raise SoftsegError(f"{path}: cannot write the {what}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise SoftsegError(f"{path}: cannot write the {what}: {parent} is not writable")


def check_output_file(path: str | os.PathLike, what: str = "file") -> Path:
    """Refuse, before any work, a file that could not be written: a folder of that name, or no writable
    folder to create it in.  Creates nothing (a refused command leaves nothing behind)."""
    path = Path(path)
    if path.is_dir():
        raise SoftsegError(f"{path}: is a folder, not a file (the {what} to write: give its file name)")
    _check_parent(path, what)
    return path


def check_output_dir(path: str | os.PathLike, what: str = "output") -> Path:
    """Refuse, before any work, a folder that could not be written: a file of that name, or no writable
    folder to create it in.  Creates nothing."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise SoftsegError(f"{path}: exists and is not a folder (the {what} folder)")
    if not path.exists():
        _check_parent(path, f"{what} folder")
    return path


def write_atomic(path: str | os.PathLike, data: str | bytes | Callable[[Path], None], what: str = "file",
                 mode: int | None = None) -> Path:
    """Write ``path`` all at once: into a temporary file beside it, then renamed over it.

    ``data`` is the text or bytes, or a function that writes the temporary file it is given (a zip
    archive, say).  Any failure -- a folder in the way, a parent that cannot be made, a full disk, an
    exception of ``data`` -- removes the temporary file: nothing is left behind, an existing ``path`` is
    unchanged.  ``mode``: the file's permission bits (default: those of a new file under the umask).
    """
    path = Path(path)
    check_output_file(path, what)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp, fd = _temporary_beside(path)
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot write the {what}: {exc.strerror or exc}") from None
    try:
        if callable(data):
            os.close(fd)
            data(tmp)
        else:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data.encode() if isinstance(data, str) else data)
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise SoftsegError(f"{path}: cannot write the {what}: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _temporary_beside(path: Path) -> tuple[Path, int]:
    """A new, hidden file beside ``path`` (mode 0666 under the umask, as a plain open would make it)."""
    while True:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.partial")
        try:
            return tmp, os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue


def _toml_char(c: str) -> str:
    """One character inside a TOML basic string: quotes, backslashes and control characters escaped."""
    if c in '"\\':
        return "\\" + c
    if ord(c) < 0x20 or ord(c) == 0x7F:   # TOML refuses them raw (a carriage return would make the file invalid)
        return f"\\u{ord(c):04X}"
    return c


def toml_value(x) -> str:
    """``x`` as a TOML value: bool, integer, finite float (shortest repr), one-line string, or a list of them.

    In a string, newlines become spaces; quotes, backslashes and other control characters are escaped.
    """
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, numbers.Integral):
        return str(int(x))
    if isinstance(x, numbers.Real):
        if not math.isfinite(x):
            raise SoftsegError(f"cannot write the non-finite number {x!r} to TOML")
        return repr(float(x))     # float() so that numpy scalars are written as plain numbers
    if isinstance(x, str):
        return '"' + "".join(_toml_char(c) for c in x.replace("\n", " ")) + '"'
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in x) + "]"
    raise TypeError(f"no TOML form for {x!r}")


def toml_table(d: Mapping) -> str:
    """``key = value`` lines of a TOML table body (no header), one per item, in order."""
    return "".join(f"{k} = {toml_value(v)}\n" for k, v in d.items())


def csv_text(columns: Sequence[str], data: Sequence[Iterable[float]]) -> str:
    """CSV text: the header ``columns``, then one row per sample of the columns ``data`` (12 significant digits)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    cols = [c.tolist() if hasattr(c, "tolist") else list(c) for c in data]   # numpy arrays without numpy
    for row in zip(*cols):
        w.writerow([f"{float(x):.12g}" for x in row])
    return buf.getvalue()


def atomic_dir(out_dir: str | os.PathLike, files: Mapping[str, str], overwrite: bool) -> Path:
    """Write ``files`` (name -> text) as the folder ``out_dir``: all of them or nothing.

    The files are written into a hidden sibling folder that then replaces
    ``out_dir`` (an existing one only with ``overwrite``), so a reader never
    sees half a folder and a failure leaves the old one in place.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise SoftsegError(f"{out_dir}: already exists (--overwrite, or overwrite=True from Python, replaces it)")
    if out_dir.exists() and not out_dir.is_dir():
        raise SoftsegError(f"{out_dir}: exists and is not a folder")
    parent = out_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=parent))
    except OSError as exc:
        raise SoftsegError(f"{out_dir}: cannot create: {exc.strerror or exc}") from None
    old = None
    try:
        for name, text in files.items():
            with open(tmp / name, "w", newline="") as fh:
                fh.write(text)
        if out_dir.exists():
            old = parent / f".{out_dir.name}.old-{os.getpid()}"
            os.replace(out_dir, old)
        os.replace(tmp, out_dir)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not out_dir.exists():
            os.replace(old, out_dir)
        raise SoftsegError(f"{out_dir}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out_dir
