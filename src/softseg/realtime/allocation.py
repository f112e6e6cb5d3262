"""Pressure allocation: the three chamber pressures that realise a net actuation u.

:class:`PressureAllocator` turns the controller's u = R(psi) . p [psi] into chamber pressures within [p_pre,
p_max] with the least total pressure (a fractional knapsack, solved exactly), relaxing the antagonists' floor
(``floor_relaxed``) and then saturating (``saturated``) when u is out of reach; stdlib only, for the rig's
120 Hz loop.  The rule and its phases: docs/controllers.md, "The allocation rule".

Examples
--------
>>> from softseg.realtime.allocation import PressureAllocator
>>> alloc = PressureAllocator((-0.5, -0.5, 1.0))  # R(psi) at psi = pi/2
>>> alloc.allocate(5.0).p_psi
(1.0, 1.0, 6.0)
>>> alloc.allocate(-4.0).p_psi
(5.0, 5.0, 1.0)
"""

from __future__ import annotations

import math
from typing import NamedTuple

__all__ = ["Allocation", "PressureAllocator"]

_TOL = 1e-12  # relative to the largest |R_i|: equal |R_i| and zero R_i
_SUM_TOL = 1e-9  # relative to the largest |R_i|: the row must sum to 0
#: tuple.__new__, looked up once (not at each result: the compiled step makes two a call)
_tuple_new = tuple.__new__


class Allocation(NamedTuple):
    """The result of :meth:`PressureAllocator.allocate` (immutable).

    Attributes
    ----------
    p_psi : tuple of 3 float
        Commanded chamber pressures [psi], each in [0, p_max_psi].
    u_requested : float
        The net actuation asked for [psi].
    u_applied : float
        R . p_psi, the net actuation the pressures give [psi]; equal to
        u_requested (to rounding) unless ``saturated``.
    saturated : bool
        u_requested is out of reach; u_applied is the closest reachable value.
    floor_relaxed : bool
        Some chamber is below the pre-inflation p_pre_psi.
    """

    p_psi: tuple[float, float, float]
    u_requested: float
    u_applied: float
    saturated: bool
    floor_relaxed: bool


def _real(name: str, x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"PressureAllocator: {name} must be a real number, got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"PressureAllocator: {name} must be finite, got {v!r}")
    return v


class PressureAllocator:
    """Least-total-pressure allocation of a net actuation u to three chambers.

    Parameters
    ----------
    row : sequence of 3 float
        R(psi), e.g. ``segment_math.actuation_row(P)``: finite, not all zero,
        summing to 0 (within 1e-9 of the largest entry).
    p_pre_psi : float, optional
        Pre-inflation, the floor every chamber keeps unless relaxing it is the
        only way to reach u [psi]; ``0 <= p_pre_psi < p_max_psi``.
    p_max_psi : float, optional
        Pressure limit of every chamber [psi].

    Raises
    ------
    ValueError
        A one-line message naming the argument at fault.

    Notes
    -----
    Everything that does not depend on u (the order and grouping of the
    chambers, their capacities, the reachable range) is computed here;
    :meth:`allocate` is a few float operations and allocates only its result.

    Examples
    --------
    >>> alloc = PressureAllocator((-0.5, -0.5, 1.0), p_pre_psi=1.0, p_max_psi=25.0)
    >>> alloc.u_min_floor, alloc.u_max_floor  # reachable with every chamber >= p_pre
    (-24.0, 24.0)
    >>> alloc.u_min, alloc.u_max  # reachable by relaxing the floor
    (-25.0, 25.0)
    """

    __slots__ = ("_row", "_pre", "_pmax", "_u0", "_pos", "_neg", "_hi", "_lo", "_p_hi", "_p_lo",
                 "_hi_floor", "_lo_floor")

    def __init__(self, row, p_pre_psi: float = 1.0, p_max_psi: float = 25.0):
        try:
            entries = tuple(row)
        except TypeError:
            raise ValueError(f"PressureAllocator: row must be a sequence of 3 numbers, got {row!r}") from None
        if len(entries) != 3:
            raise ValueError(f"PressureAllocator: row must have 3 entries, got {len(entries)}")
        r = (_real("row[0]", entries[0]), _real("row[1]", entries[1]), _real("row[2]", entries[2]))
        scale = max(abs(x) for x in r)
        if scale == 0.0:
            raise ValueError("PressureAllocator: row must have a nonzero entry, got (0, 0, 0)")
        if abs(math.fsum(r)) > _SUM_TOL * scale:
            raise ValueError(f"PressureAllocator: row must sum to 0, got sum {math.fsum(r)!r} for {r!r}")
        pre = _real("p_pre_psi", p_pre_psi)
        pmax = _real("p_max_psi", p_max_psi)
        if pre < 0.0:
            raise ValueError(f"PressureAllocator: p_pre_psi must be >= 0, got {pre!r}")
        if not pmax > pre:
            raise ValueError(f"PressureAllocator: p_max_psi must exceed p_pre_psi = {pre!r}, got {pmax!r}")
        self._row, self._pre, self._pmax = r, pre, pmax
        self._u0 = pre * (r[0] + r[1] + r[2])  # R . (p_pre, p_pre, p_pre): 0 up to rounding

        # capacity of a helper; nudged so that p_pre + width <= p_max holds in floats
        width = pmax - pre
        while pre + width > pmax:
            width = math.nextafter(width, 0.0)
        tol = _TOL * scale
        for sign in (1.0, -1.0):
            helpers = _groups([i for i in range(3) if sign * r[i] > tol], r, tol)
            antagonists = _groups([i for i in range(3) if sign * r[i] < -tol], r, tol)
            # stage: (chambers, sum |R_i|, capacity per chamber, value when full, direction, torque capacity)
            stages = [(g, k, width, pmax, 1.0, k * width) for g, k in helpers]
            if pre > 0.0:
                stages += [(g, k, pre, 0.0, -1.0, k * pre) for g, k in antagonists]
            p_floor = [pre, pre, pre]
            for g, _ in helpers:
                for i in g:
                    p_floor[i] = pmax
            p_ext = list(p_floor)
            for g, _ in antagonists:
                for i in g:
                    p_ext[i] = 0.0
            u_floor = r[0] * p_floor[0] + r[1] * p_floor[1] + r[2] * p_floor[2]
            u_ext = r[0] * p_ext[0] + r[1] * p_ext[1] + r[2] * p_ext[2]
            p3 = (p_ext[0], p_ext[1], p_ext[2])
            if sign > 0.0:
                self._pos, self._hi, self._p_hi, self._hi_floor = tuple(stages), u_ext, p3, u_floor
            else:
                self._neg, self._lo, self._p_lo, self._lo_floor = tuple(stages), u_ext, p3, u_floor

    @property
    def row(self) -> tuple[float, float, float]:
        """R(psi), as floats."""
        return self._row

    @property
    def p_pre_psi(self) -> float:
        """The pre-inflation floor [psi]."""
        return self._pre

    @property
    def p_max_psi(self) -> float:
        """The pressure limit [psi]."""
        return self._pmax

    @property
    def u_max(self) -> float:
        """The largest reachable u [psi] (helpers at p_max, antagonists at 0)."""
        return self._hi

    @property
    def u_min(self) -> float:
        """The smallest reachable u [psi]."""
        return self._lo

    @property
    def u_max_floor(self) -> float:
        """The largest u reachable with every chamber at or above p_pre [psi]."""
        return self._hi_floor

    @property
    def u_min_floor(self) -> float:
        """The smallest u reachable with every chamber at or above p_pre [psi]."""
        return self._lo_floor

    def allocate(self, u: float) -> Allocation:
        """The chamber pressures for the net actuation u.

        Parameters
        ----------
        u : float
            Requested net actuation R . p [psi].

        Returns
        -------
        Allocation
            Pressures in [0, p_max] (in [p_pre, p_max] unless ``floor_relaxed``),
            with R . p = u unless ``saturated``.

        Raises
        ------
        ValueError
            If u is NaN or infinite.

        Examples
        --------
        >>> alloc = PressureAllocator((-0.5, -0.5, 1.0))
        >>> alloc.allocate(24.5)
        Allocation(p_psi=(0.5, 0.5, 25.0), u_requested=24.5, u_applied=24.5, saturated=False, floor_relaxed=True)
        >>> alloc.allocate(40.0)
        Allocation(p_psi=(0.0, 0.0, 25.0), u_requested=40.0, u_applied=25.0, saturated=True, floor_relaxed=True)
        """
        u = float(u)
        if not math.isfinite(u):
            raise ValueError(f"PressureAllocator.allocate: u must be finite, got {u!r}")
        pre = self._pre
        need = u - self._u0
        # _tuple_new(Allocation, (...)) is what Allocation(...) does (a NamedTuple's __new__), without its
        # Python frame: the results are the same objects, made in half the time
        if need >= 0.0:
            if u >= self._hi:
                return _tuple_new(Allocation, (self._p_hi, u, self._hi, u > self._hi, pre > 0.0))
            stages = self._pos
        else:
            if u <= self._lo:
                return _tuple_new(Allocation, (self._p_lo, u, self._lo, u < self._lo, pre > 0.0))
            stages = self._neg
            need = -need
        p = [pre, pre, pre]
        for group, k, width, full, direction, cap in stages:
            dq = need / k
            if dq < width:
                v = pre + direction * dq
                for i in group:
                    p[i] = v
                break
            for i in group:
                p[i] = full
            need -= cap
        p0, p1, p2 = p
        r0, r1, r2 = self._row
        return _tuple_new(Allocation, ((p0, p1, p2), u, r0 * p0 + r1 * p1 + r2 * p2, False,
                                          p0 < pre or p1 < pre or p2 < pre))

    def __repr__(self) -> str:
        return f"PressureAllocator(row={self._row!r}, p_pre_psi={self._pre!r}, p_max_psi={self._pmax!r})"


def _groups(chambers: list[int], r: tuple[float, float, float], tol: float) -> list[tuple[tuple[int, ...], float]]:
    """Chambers by decreasing |R_i|, those within tol of the previous one grouped: [(indices, sum |R_i|)]."""
    order = sorted(chambers, key=lambda i: -abs(r[i]))
    groups: list[list[int]] = []
    for i in order:
        if groups and abs(r[groups[-1][-1]]) - abs(r[i]) <= tol:
            groups[-1].append(i)
        else:
            groups.append([i])
    return [(tuple(g), sum(abs(r[i]) for i in g)) for g in groups]
