"""Reading a TOML file with one-line errors that name it (stdlib only: used on the Pi too)."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from softseg.errors import SoftsegError

__all__ = ["read_toml"]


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
