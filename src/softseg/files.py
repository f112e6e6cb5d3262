"""Reading and writing softseg's files: TOML, CSV text, folders written all at once (stdlib only).

One home for the file helpers every layer uses, so that errors read the
same everywhere: a file that cannot be read, is not UTF-8 or is not valid
TOML is a one-line :class:`~softseg.errors.SoftsegError` naming the file
(and the line, for bad bytes).  It imports only the standard library and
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
import math
import numbers
import os
import shutil
import tempfile
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from softseg.errors import SoftsegError

__all__ = ["file_sha256", "read_bytes", "decode_utf8", "read_toml", "toml_value", "toml_table", "csv_text",
           "atomic_dir"]


# ---------------------------------------------------------------------------------------------------- reading
def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, hex (read in 1 MiB chunks: wheels and FMUs can be large)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_bytes(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of ``path``; an unreadable file raises SoftsegError naming it and ``what`` it is."""
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None


def decode_utf8(path: str | os.PathLike, data: bytes) -> str:
    """``data`` as UTF-8 text (a byte-order mark is dropped); bad bytes raise SoftsegError with ``path:line``."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise SoftsegError(f"{path}:{line}: not UTF-8 text (byte {data[exc.start]:#04x})") from None


def read_toml(path: str | os.PathLike, what: str) -> dict:
    """Parse ``path``; unreadable files, bad bytes and invalid TOML raise SoftsegError naming the file and ``what``."""
    path = Path(path)
    text = decode_utf8(path, read_bytes(path, what))
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SoftsegError(f"{path}: invalid TOML ({what}): {exc}") from None


# ---------------------------------------------------------------------------------------------------- writing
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
