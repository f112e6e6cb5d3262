"""The strict reader of numeric CSV files with a header row: plans, trials, telemetry.

Every failure is one line naming the file and the line (docs/design.md, "Data"); the identification's trial
reader and the plan reader share it, with the limits they need.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from softseg.errors import SoftsegError
from softseg.files import csv_rows, decode_utf8, read_bytes
from softseg.ranges import MAX_PLAN_SAMPLES

__all__ = ["MIN_TRIAL_S", "MIN_TRIAL_ROWS", "MAX_CSV_ROWS", "read_numeric_csv"]

MIN_TRIAL_S = 10.0   # the shortest trial load_trials accepts [s]
MIN_TRIAL_ROWS = 100  # the fewest rows load_trials accepts
#: The most data rows read unless the caller says fewer (a plan's whole sample budget, softseg.ranges).
MAX_CSV_ROWS = MAX_PLAN_SAMPLES


def read_numeric_csv(path: str | os.PathLike, required: Sequence[str], *, data: bytes | None = None,
                     min_rows: int = MIN_TRIAL_ROWS, min_duration_s: float = MIN_TRIAL_S,
                     max_gap_factor: float = 10.0,
                     limits: Mapping[str, tuple[float, float, str]] | None = None,
                     max_rows: int = MAX_CSV_ROWS, why_max_rows: str = "") -> tuple[dict[str, np.ndarray], str]:
    """Read the ``required`` columns of a CSV with a header row, strictly.

    Blank lines and lines starting with ``#`` are skipped; other columns are
    ignored.  Every failure is a :class:`~softseg.SoftsegError` of one line,
    ``<file>:<line>: <what>``: missing column, wrong number of cells,
    non-numeric, empty, NaN or infinite cell, ``t_s`` not increasing or with a
    gap of more than ``max_gap_factor`` median steps, fewer than ``min_rows``
    rows or less than ``min_duration_s`` seconds, more than ``max_rows`` rows
    (refused as the row after the bound is read: the work-size rule), a
    value outside ``limits[name] = (lower, upper, hint)``; a line the csv
    module cannot read (a cell over 128 KiB) is ``<file>:<line>`` too.

    Returns
    -------
    (dict, str)
        Column name -> float array, and the file's SHA-256.
    """
    path = Path(path)
    raw = read_bytes(path, "CSV file") if data is None else data
    text = decode_utf8(path, raw)
    header, idx = None, None
    cols: list[list[float]] = [[] for _ in required]
    lim = [(limits or {}).get(name) for name in required]
    lines: list[int] = []
    line = 1
    for line, cells in csv_rows(path, text):
        if not cells or all(not c.strip() for c in cells) or cells[0].lstrip().startswith("#"):
            continue
        if header is None:
            header = [c.strip() for c in cells]
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise SoftsegError(f"{path}:{line}: column {dup[0]!r} appears twice in the header")
            missing = [c for c in required if c not in header]
            if missing:
                raise SoftsegError(f"{path}:{line}: missing column{'s' if len(missing) > 1 else ''} "
                                   f"{', '.join(missing)} (the header has {', '.join(header) or 'nothing'})")
            idx = [header.index(c) for c in required]
            continue
        if len(cells) != len(header):
            raise SoftsegError(f"{path}:{line}: {len(cells)} cells, the header has {len(header)}")
        if len(lines) >= max_rows:
            raise SoftsegError(f"{path}:{line}: more than the {max_rows} data rows softseg reads from one file"
                               + (f" ({why_max_rows})" if why_max_rows else ""))
        for j, (i, name) in enumerate(zip(idx, required)):
            cell = cells[i].strip()
            if not cell:
                raise SoftsegError(f"{path}:{line}: empty cell in column {name}")
            try:
                x = float(cell)
            except ValueError:
                raise SoftsegError(f"{path}:{line}: {name} = {cell!r} is not a number") from None
            if math.isnan(x):
                raise SoftsegError(f"{path}:{line}: NaN in column {name}")
            if not math.isfinite(x):
                raise SoftsegError(f"{path}:{line}: {name} = {cell} is not finite")
            if lim[j] is not None and not lim[j][0] <= x <= lim[j][1]:
                raise SoftsegError(f"{path}:{line}: {name} = {cell} is outside [{lim[j][0]:.6g}, {lim[j][1]:.6g}]"
                                   + (f" ({lim[j][2]})" if lim[j][2] else ""))
            cols[j].append(x)
        lines.append(line)
    if header is None:
        raise SoftsegError(f"{path}:1: empty file, expected a header row with {', '.join(required)}")
    out = {name: np.array(c, dtype=float) for name, c in zip(required, cols)}
    last = lines[-1] if lines else line
    if "t_s" in out and len(lines) >= 2:
        t = out["t_s"]
        dt = np.diff(t)
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            i = int(bad[0])
            raise SoftsegError(f"{path}:{lines[i + 1]}: t_s = {t[i + 1]:.9g} does not increase "
                               f"(t_s = {t[i]:.9g} at line {lines[i]})")
        med = float(np.median(dt))
        gap = np.flatnonzero(dt > max_gap_factor * med)
        if gap.size:
            i = int(gap[0])
            raise SoftsegError(f"{path}:{lines[i + 1]}: t_s jumps by {dt[i]:.4g} s from line {lines[i]} "
                               f"(median step {med:.4g} s): a gap in the data")
    if len(lines) < min_rows:
        raise SoftsegError(f"{path}:{last}: only {len(lines)} data rows, a trial needs at least {min_rows}")
    if "t_s" in out:
        span = float(out["t_s"][-1] - out["t_s"][0])
        if span < min_duration_s:
            raise SoftsegError(f"{path}:{last}: the data cover {span:.4g} s, a trial needs at least "
                               f"{min_duration_s:g} s")
    return out, hashlib.sha256(raw).hexdigest()
