"""The reference paths of the bending angle, in plain floats (the high level needs them on the Pi).

Two shapes.  The draft's **trapezoid**: hold ``start`` until ``t_start``, ramp at ``rate`` to ``peak``, hold for
``hold_s``, ramp back, hold ``start``.  A **waypoint path**: straight lines between ``(t_s, deg)`` points,
the first angle held before the first point and the last after the last one (any path a lab writes down:
faster ramps, a plate touched twice, a path that retreats below a plate).  The rate is taken from the right at
the corners; the acceleration is returned as 0 everywhere (at the corners it is an impulse a feed-forward
term should not see).  :class:`Reference` and :class:`Waypoints` of ``softseg.design.simulation.scenario``
are the same paths with their checks and a vectorised form.

Examples
--------
>>> trapezoid_deg(12.0, 0.0, 15.0, 1.0, 2.0, 15.0)
(10.0, 1.0, 0.0)
>>> waypoints_deg(3.0, (0.0, 2.0, 7.0), (0.0, 0.0, 10.0))
(2.0, 2.0, 0.0)
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from softseg.errors import SoftsegError
from softseg.files import read_text

__all__ = ["trapezoid_deg", "trapezoid", "waypoints_deg", "waypoints", "check_points", "read_points_csv",
           "MAX_WAYPOINTS", "MAX_PATH_RATE_DEG_S", "MAX_PATH_TIME_S", "MAX_PATH_ANGLE_DEG"]


#: The most points a waypoint path may have (2 h at 120 Hz is 864 000 rows: resample such a path).
MAX_WAYPOINTS = 100_000
#: The fastest a path may move [deg/s] (the trapezoid's rate bound).
MAX_PATH_RATE_DEG_S = 1000.0
#: The latest point [s] (a scenario's longest run) and the largest angle [deg].
MAX_PATH_TIME_S = 3600.0
MAX_PATH_ANGLE_DEG = 180.0


def trapezoid_deg(t: float, start_deg: float, peak_deg: float, rate_deg_s: float, t_start_s: float,
                  hold_s: float) -> tuple[float, float, float]:
    """(angle [deg], rate [deg/s], acceleration [deg/s^2]) of the trapezoid at time ``t`` [s]."""
    s = 1.0 if peak_deg >= start_deg else -1.0
    span = abs(peak_deg - start_deg)
    t1 = t_start_s + span / rate_deg_s
    t2 = t1 + hold_s
    t3 = t2 + span / rate_deg_s
    up = min(max((t - t_start_s) * rate_deg_s, 0.0), span)
    down = min(max((t - t2) * rate_deg_s, 0.0), span)
    if t_start_s <= t < t1:
        rate = s * rate_deg_s
    elif t2 <= t < t3:
        rate = -s * rate_deg_s
    else:
        rate = 0.0
    return start_deg + s * (up - down), rate, 0.0


def trapezoid(start_deg=0.0, peak_deg=15.0, rate_deg_s=1.0, t_start_s=2.0, hold_s=15.0, **_ignored):
    """``ref(t) -> (theta, theta_dot, theta_ddot)`` [rad, rad/s, rad/s^2]: what the controllers take."""
    d2r = math.pi / 180.0

    def ref(t: float):
        th, thd, thdd = trapezoid_deg(t, start_deg, peak_deg, rate_deg_s, t_start_s, hold_s)
        return th * d2r, thd * d2r, thdd * d2r

    return ref


def waypoints_deg(t: float, times_s: Sequence[float], angles_deg: Sequence[float]) -> tuple[float, float, float]:
    """(angle [deg], rate [deg/s], acceleration [deg/s^2]) of the waypoint path at time ``t`` [s].

    ``times_s`` strictly increasing (checked by the callers that read a file), ``angles_deg`` of the same
    length, at least one point.  Before the first point and after the last the path holds; at a point the
    rate is the next segment's.
    """
    i = bisect.bisect_right(times_s, t) - 1
    if i < 0:
        return float(angles_deg[0]), 0.0, 0.0
    if i >= len(times_s) - 1:
        return float(angles_deg[-1]), 0.0, 0.0
    t0, t1 = times_s[i], times_s[i + 1]
    a0, a1 = angles_deg[i], angles_deg[i + 1]
    rate = (a1 - a0) / (t1 - t0)
    return a0 + rate * (t - t0), rate, 0.0


def waypoints(times_s: Sequence[float], angles_deg: Sequence[float]):
    """``ref(t) -> (theta, theta_dot, theta_ddot)`` [rad, rad/s, rad/s^2] of a waypoint path."""
    d2r = math.pi / 180.0
    times, angles = [float(x) for x in times_s], [float(x) for x in angles_deg]

    def ref(t: float):
        th, thd, thdd = waypoints_deg(t, times, angles)
        return th * d2r, thd * d2r, thdd * d2r

    return ref


def _number(x: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise SoftsegError(f"{where} = {x!r} must be a number")
    v = float(x)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise SoftsegError(f"{where} = {x!r} must be in {lo:g}..{hi:g}")
    return v


def check_points(points: Any, where: str) -> tuple[tuple[float, float], ...]:
    """Waypoints as a tuple of ``(t_s, deg)`` float pairs, checked; one-line :class:`SoftsegError` naming ``where``.

    At least two points and at most :data:`MAX_WAYPOINTS`; times in 0..:data:`MAX_PATH_TIME_S` and strictly
    increasing; angles within +-:data:`MAX_PATH_ANGLE_DEG`; no segment faster than :data:`MAX_PATH_RATE_DEG_S`.

    >>> check_points([[0, 0], [2, 5]], "points")
    ((0.0, 0.0), (2.0, 5.0))
    """
    if isinstance(points, str | bytes) or not isinstance(points, Sequence):
        raise SoftsegError(f"{where} must be a list of [t_s, deg] pairs")
    if len(points) < 2:
        raise SoftsegError(f"{where} needs at least two [t_s, deg] points, got {len(points)}")
    if len(points) > MAX_WAYPOINTS:
        raise SoftsegError(f"{where} has {len(points)} points, more than {MAX_WAYPOINTS} (resample the path)")
    out: list[tuple[float, float]] = []
    for i, p in enumerate(points):
        if isinstance(p, str | bytes) or not isinstance(p, Sequence) or len(p) != 2:
            raise SoftsegError(f"{where}[{i}] = {p!r:.40} must be a pair [t_s, deg]")
        t = _number(p[0], f"{where}[{i}] t_s", 0.0, MAX_PATH_TIME_S)
        a = _number(p[1], f"{where}[{i}] deg", -MAX_PATH_ANGLE_DEG, MAX_PATH_ANGLE_DEG)
        if out and not t > out[-1][0]:
            raise SoftsegError(f"{where}[{i}] t_s = {t:g} must be later than the point before ({out[-1][0]:g} s)")
        if out and abs(a - out[-1][1]) / (t - out[-1][0]) > MAX_PATH_RATE_DEG_S:
            raise SoftsegError(f"{where}[{i}]: the path moves faster than {MAX_PATH_RATE_DEG_S:g} deg/s "
                               f"from {out[-1][0]:g} s to {t:g} s")
        out.append((t, a))
    return tuple(out)


def read_points_csv(path: str | Path, where: str) -> tuple[tuple[float, float], ...]:
    """The ``t_s, theta_deg`` columns of a reference CSV (a header row, then numbers; ``#`` lines skipped),
    checked as :func:`check_points`; one-line :class:`SoftsegError` naming ``where`` and the file."""
    path = Path(path)
    # the one bounded reader (regular files only, a size limit, UTF-8): a FIFO or /dev/zero is refused at once
    try:
        text = read_text(path, "reference CSV", max_bytes=64 * MAX_WAYPOINTS)
    except SoftsegError as exc:     # "<file>: [reference] csv: <csv>: cannot read the reference CSV: <why>"
        raise SoftsegError(f"{where}: {exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise SoftsegError(f"{where} = {str(path)!r}: empty (needs a header t_s,theta_deg and rows)")
    head = [c.strip() for c in lines[0].split(",")]
    if "t_s" not in head or "theta_deg" not in head:
        raise SoftsegError(f"{where} = {str(path)!r}: the header needs columns t_s and theta_deg, has {head}")
    it, ia = head.index("t_s"), head.index("theta_deg")
    rows = []
    for n, line in enumerate(lines[1:MAX_WAYPOINTS + 2], start=2):
        cells = line.split(",")
        try:
            rows.append((float(cells[it]), float(cells[ia])))
        except (ValueError, IndexError):
            raise SoftsegError(f"{where} = {str(path)!r}: row {n} is not two numbers t_s, theta_deg") from None
    return check_points(rows, f"{where} ({path.name})")
