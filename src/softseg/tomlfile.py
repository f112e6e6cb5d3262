"""Reading a TOML file with one-line errors that name it, and writing TOML values (stdlib only: used on the Pi too)."""

from __future__ import annotations

import math
import numbers
import os
import tomllib
from pathlib import Path

from softseg.errors import SoftsegError

__all__ = ["read_toml", "toml_value"]


def read_toml(path: str | os.PathLike, what: str) -> dict:
    """Parse ``path``; unreadable files and invalid TOML raise SoftsegError naming the file and ``what`` it is."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the {what}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise SoftsegError(f"{path}: the {what} is not UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SoftsegError(f"{path}: invalid TOML: {exc}") from None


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
