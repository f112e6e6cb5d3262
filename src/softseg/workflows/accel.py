"""The compiled controllers' hot path as library calls: :func:`accel_build` (``softseg accel build``) compiles it
with Cython through :func:`softseg.accel.build`, :func:`accel_status` (``softseg accel status``) says what is in
use through :func:`softseg.accel.status`; each returns an :class:`~softseg.workflows.workspace.Outcome` (the
build's exit code 1 when Cython, a compiler or the compilation failed: the reason on stderr).
"""

from __future__ import annotations

import json

from softseg import accel
from softseg.errors import SoftsegError
from softseg.workflows import workspace as ws
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["accel_build", "accel_status"]


def accel_build(*, dir: str | None = None, all: bool = False, say: Say | None = print) -> Outcome:
    """Compile the controllers' hot path with Cython into the cache folder.

    Parameters
    ----------
    dir : str, optional
        The cache folder to build into (default $SOFTSEG_ACCEL_DIR, else ~/.cache/softseg/accel).
    all : bool
        Also compile ``accel.CANDIDATES`` (for measuring: such a build is not loaded).
    say : callable, optional
        Unused (the build reports through Cython's own output).

    Returns
    -------
    Outcome
        ``result`` the build folder; exit code 1 when the build failed.
    """
    try:
        folder = accel.build(dir, modules=accel.MODULES + (accel.CANDIDATES if all else ()), quiet=False)
    except SoftsegError as exc:
        ws.stderr(f"error: {exc}")
        return Outcome(1, None, error=exc)
    return Outcome(0, folder, {"build": folder})


def accel_status(*, say: Say | None = print) -> Outcome:
    """What is in use: the build folder and, per module, compiled or pure (JSON).

    Parameters
    ----------
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the status dict.
    """
    st = accel.status()
    say_to(say)(json.dumps(st, indent=2))
    return Outcome(0, st)
