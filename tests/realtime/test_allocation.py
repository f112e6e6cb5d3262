"""Pressure allocation (softseg.realtime.allocation) against hand cases, linear
programs (scipy.optimize.linprog) and the Pi's import rules."""

from __future__ import annotations

import ast
import doctest
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import softseg
from softseg.plant_fmu.generated import segment_math as S
from softseg.realtime import allocation
from softseg.realtime.allocation import Allocation, PressureAllocator
from tests.support.blocked import PI_BLOCKED, run_blocked

SRC = Path(__file__).resolve().parents[2] / "src"
PRE, PMAX = 1.0, 25.0
TIES = [math.pi / 6 + k * math.pi / 3 for k in range(6)]  # two entries of R(psi) equal


def row(psi):
    return S.actuation_row(SimpleNamespace(psi=psi))


def dot(r, p):
    return math.fsum(ri * pi for ri, pi in zip(r, p))


def reach(r, sign, pre=PRE, pmax=PMAX):
    """Independent closed forms: the largest sign*u with every chamber >= pre, and with the antagonists at 0."""
    floor = sum(abs(x) * (pmax if sign * x > 0 else pre) * (1 if sign * x > 0 else -1) for x in r)
    return floor, sum(abs(x) * pmax for x in r if sign * x > 0)


# ---------------------------------------------------------------- hand cases (psi = pi/2: row = (-1/2, -1/2, 1))

A90 = PressureAllocator(row(math.pi / 2))


@pytest.mark.parametrize("u, p, relaxed", [
    (0.0, (1, 1, 1), False),
    (5.0, (1, 1, 6), False),
    (-4.0, (5, 5, 1), False),
    (24.0, (1, 1, 25), False),       # the last u with every chamber at the floor
    (-24.0, (25, 25, 1), False),
    (24.5, (0.5, 0.5, 25), True),    # antagonists 1 and 2 deflate together
    (-24.5, (25, 25, 0.5), True),    # antagonist 3 deflates
])
def test_hand_cases_at_psi_90(u, p, relaxed):
    a = A90.allocate(u)
    assert a.p_psi == pytest.approx(p, abs=1e-12)
    assert a.u_requested == u and a.u_applied == pytest.approx(u, abs=1e-12)
    assert not a.saturated and a.floor_relaxed is relaxed
    assert a.p_psi[0] == a.p_psi[1]  # symmetric


@pytest.mark.parametrize("u, p, u_reach", [(30.0, (0, 0, 25), 25.0), (1e9, (0, 0, 25), 25.0),
                                           (-30.0, (25, 25, 0), -25.0), (-1e9, (25, 25, 0), -25.0)])
def test_beyond_the_range_saturates_to_the_extreme(u, p, u_reach):
    a = A90.allocate(u)
    assert a.saturated and a.floor_relaxed
    assert a.p_psi == pytest.approx(p, abs=1e-12)
    assert a.u_requested == u and a.u_applied == pytest.approx(u_reach, abs=1e-12)
    assert A90.u_max == pytest.approx(25.0) and A90.u_min == pytest.approx(-25.0)
    assert A90.u_max_floor == pytest.approx(24.0) and A90.u_min_floor == pytest.approx(-24.0)


def test_the_exact_extreme_is_reached_not_saturated():
    a = PressureAllocator((-0.5, -0.5, 1.0))
    assert a.allocate(25.0) == Allocation((0.0, 0.0, 25.0), 25.0, 25.0, False, True)
    assert a.allocate(-25.0) == Allocation((25.0, 25.0, 0.0), -25.0, -25.0, False, True)
    assert a.allocate(25.0 + 1e-9).saturated


def test_tied_helpers_fill_together_and_order_by_magnitude():
    a = PressureAllocator(row(3 * math.pi / 2))  # (1/2, 1/2, -1)
    assert a.allocate(10.0).p_psi == pytest.approx((11, 11, 1), abs=1e-12)
    # psi = 0.8: chamber 3 has the largest |R_i| and fills alone first, then chamber 2
    r = row(0.8)
    assert r[2] > r[1] > 0 > r[0]
    b = PressureAllocator(r)
    p = b.allocate(10.0).p_psi
    assert p[0] == PRE and p[1] == PRE and p[2] == pytest.approx(PRE + 10 / r[2])
    p = b.allocate(r[2] * 24 + r[1] * 3).p_psi
    assert p == pytest.approx((PRE, PRE + 3, PMAX))


def test_zero_pre_inflation_never_relaxes():
    a = PressureAllocator((-0.5, -0.5, 1.0), p_pre_psi=0.0)
    assert a.allocate(10.0).p_psi == (0.0, 0.0, 10.0)
    s = a.allocate(30.0)
    assert s.p_psi == (0.0, 0.0, 25.0) and s.saturated and not s.floor_relaxed and s.u_applied == 25.0


def test_result_is_immutable_and_plain_floats():
    a = A90.allocate(np.float64(3))
    assert isinstance(a, tuple) and all(type(x) is float for x in (*a.p_psi, a.u_requested, a.u_applied))
    with pytest.raises(AttributeError):
        a.saturated = True
    assert A90.allocate(3).u_requested == 3.0


@pytest.mark.parametrize("u", [math.nan, math.inf, -math.inf, np.nan])
def test_non_finite_u_raises(u):
    with pytest.raises(ValueError, match="u must be finite"):
        A90.allocate(u)


@pytest.mark.parametrize("kwargs, name", [
    ({"row": (1.0, -1.0)}, "row"),
    ({"row": None}, "row"),
    ({"row": (1.0, 1.0, 1.0)}, "row"),
    ({"row": (0.0, 0.0, 0.0)}, "row"),
    ({"row": (1.0, -1.0, math.nan)}, "row[2]"),
    ({"row": ("a", 0.0, 0.0)}, "row[0]"),
    ({"row": (1.0, -1.0, 0.0), "p_pre_psi": -0.1}, "p_pre_psi"),
    ({"row": (1.0, -1.0, 0.0), "p_pre_psi": math.inf}, "p_pre_psi"),
    ({"row": (1.0, -1.0, 0.0), "p_max_psi": 1.0}, "p_max_psi"),
    ({"row": (1.0, -1.0, 0.0), "p_max_psi": math.nan}, "p_max_psi"),
    ({"row": (1.0, -1.0, 0.0), "p_max_psi": None}, "p_max_psi"),
])
def test_bad_constructor_arguments_give_one_line_errors(kwargs, name):
    with pytest.raises(ValueError) as exc:
        PressureAllocator(**kwargs)
    msg = str(exc.value)
    assert "\n" not in msg and f" {name} " in msg, msg


def test_rounding_in_the_row_sum_is_accepted():
    for psi in np.linspace(0, 2 * math.pi, 37):
        PressureAllocator(row(psi))
    PressureAllocator((0.1, 0.2, -0.30000000000000004))


# ---------------------------------------------------------------- properties for any psi and u

@settings(max_examples=400, deadline=None)
@given(psi=st.floats(0.0, 2 * math.pi, exclude_max=True), u=st.floats(-40.0, 40.0),
       pre=st.sampled_from([0.0, 0.5, 1.0, 3.0]), pmax=st.sampled_from([10.0, 25.0]))
def test_exact_when_feasible_and_bounds_always_hold(psi, u, pre, pmax):
    r = row(psi)
    a = PressureAllocator(r, pre, pmax).allocate(u)
    p = a.p_psi
    assert a.u_applied == r[0] * p[0] + r[1] * p[1] + r[2] * p[2]
    assert abs(a.u_applied - dot(r, p)) <= 1e-13
    lo, hi = -reach(r, -1, pre, pmax)[1], reach(r, 1, pre, pmax)[1]
    slack = 3e-12 * pmax  # entries below 1e-12 of the largest never move: that much reach is given up
    if lo + slack < u < hi - slack:
        assert not a.saturated and abs(a.u_applied - u) <= 1e-12
    elif not lo - slack <= u <= hi + slack:
        assert a.saturated and a.u_applied == pytest.approx(hi if u > 0 else lo, abs=slack)
    assert all(0.0 <= x <= pmax for x in p)
    below = [x < pre for x in p]
    assert a.floor_relaxed is any(below)
    # only antagonists ever go below the floor; chambers that do not help stay at it
    assert all(not b or r[i] * u < 0 for i, b in enumerate(below))
    assert all(p[i] <= pre + 1e-12 for i in range(3) if r[i] * u < 0)


def _lp(c, r, u, bounds, a_ub=None, b_ub=None):
    from scipy.optimize import linprog

    n = len(c)
    return linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=[list(r) + [0.0] * (n - 3)], b_eq=[u], bounds=bounds,
                   method="highs", options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})


def _reference(r, u):
    """linprog: least total pressure in [PRE, PMAX]; if infeasible, the least floor relaxation of the
    antagonists (down to 0); if infeasible too, the closest reachable u. Returns (kind, total, relaxation)."""
    floor = _lp(np.ones(3), r, u, [(PRE, PMAX)] * 3)
    if floor.status == 0:
        return "floor", floor.fun, 0.0
    assert floor.status == 2, floor.message
    anta = [ri * u < 0 for ri in r]
    bounds = [(0.0, PMAX) if a else (PRE, PMAX) for a in anta] + [(0.0, PRE) if a else (0.0, 0.0) for a in anta]
    a_ub = [[-1.0 if j in (i, i + 3) else 0.0 for j in range(6)] for i in range(3)]  # p_i + s_i >= PRE
    relax = _lp(np.r_[np.zeros(3), np.ones(3)], r, u, bounds, a_ub, [-PRE] * 3)
    if relax.status == 0:
        # at that optimum the helpers are at PMAX and each antagonist at PRE - s_i, so the total pressure is
        # determined (tied antagonists may share the relaxation differently, with the same total)
        return "relaxed", math.fsum(relax.x[:3]), relax.fun
    from scipy.optimize import linprog

    sign = 1.0 if u > 0 else -1.0
    best = linprog(-sign * np.asarray(r), bounds=bounds[:3], method="highs")
    return "saturated", sign * -best.fun, None


def _cases():
    rng = np.random.default_rng(20240611)
    psis = list(rng.uniform(0, 2 * math.pi, 24)) + TIES
    for psi in psis:
        r = row(psi)
        for sign in (1.0, -1.0):
            floor, ext = reach(r, sign)
            yield psi, sign * rng.uniform(0, floor)
            yield psi, sign * rng.uniform(floor, ext)
            yield psi, sign * rng.uniform(ext, ext + 10)


def test_least_total_pressure_against_linprog():
    seen = set()
    for psi, u in _cases():
        r = row(psi)
        a = PressureAllocator(r).allocate(u)
        kind, value, relaxation = _reference(r, u)
        seen.add(kind)
        assert a.floor_relaxed is (kind != "floor") and a.saturated is (kind == "saturated"), (psi, u, kind)
        if kind == "saturated":
            assert a.u_applied == pytest.approx(value, abs=1e-9), (psi, u)
        else:
            assert abs(a.u_applied - u) <= 1e-12
            assert math.fsum(a.p_psi) == pytest.approx(value, abs=1e-9), (psi, u, kind)
            assert math.fsum(max(0.0, PRE - x) for x in a.p_psi) == pytest.approx(relaxation, abs=1e-9)
    assert seen == {"floor", "relaxed", "saturated"}


def test_relaxed_phase_is_not_the_least_total_pressure_over_the_relaxed_box():
    """The documented choice: past u_max_floor the helpers stay at p_max and the floor relaxes as little as
    possible. The least total pressure with the antagonists' floor at 0 would jump there (antagonists to 0)."""
    a = A90
    u = a.u_max_floor + 1e-6
    p = a.allocate(u).p_psi
    jump = _lp(np.ones(3), row(math.pi / 2), u, [(0.0, PMAX), (0.0, PMAX), (PRE, PMAX)])
    assert jump.x == pytest.approx((0, 0, u), abs=1e-6)
    assert p == pytest.approx((1, 1, 25), abs=1e-5)


@pytest.mark.parametrize("psi", [0.0, 0.3, 1.0, math.pi / 2 + 1e-6, math.pi / 2 + 1e-13, math.pi, 4.0, 5.9, *TIES])
def test_pressures_are_continuous_in_u(psi):
    r = row(psi)
    alloc = PressureAllocator(r)
    lipschitz = 1.0 / min(abs(x) for x in r if abs(x) > 1e-9)
    us = np.linspace(alloc.u_min - 2, alloc.u_max + 2, 4001)
    p = np.array([alloc.allocate(float(u)).p_psi for u in us])
    step = np.abs(np.diff(p, axis=0)).max()
    assert step <= lipschitz * (us[1] - us[0]) * (1 + 1e-9) + 1e-12
    for edge in (alloc.u_max_floor, alloc.u_min_floor, alloc.u_max, alloc.u_min):
        below, above = alloc.allocate(edge - 1e-9).p_psi, alloc.allocate(edge + 1e-9).p_psi
        assert max(abs(x - y) for x, y in zip(below, above)) <= 3e-9 * lipschitz
    if psi in TIES or abs(psi - math.pi / 2) < 1e-12:  # tied chambers move together
        i, j = [(i, j) for i in range(3) for j in range(i) if abs(r[i] - r[j]) < 1e-12][0]
        assert np.array_equal(p[:, i], p[:, j])


# ---------------------------------------------------------------- the Pi's rules

def test_module_imports_only_stdlib_math():
    # the source, also when the compiled extension is loaded (softseg.accel): its __file__ is the .so
    tree = ast.parse((Path(softseg.__file__).parent / "realtime" / "allocation.py").read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add((node.module or "").split(".")[0])
    assert names <= {"__future__", "math", "typing"}, names


def test_imports_and_runs_with_the_design_stack_and_numpy_blocked():
    code = """
from softseg.realtime.allocation import PressureAllocator
print(PressureAllocator((-0.5, -0.5, 1.0)).allocate(5.0).p_psi)
"""
    r = run_blocked(code, PI_BLOCKED | {"numpy"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "(1.0, 1.0, 6.0)"


def test_docstring_examples():
    failures, tried = doctest.testmod(allocation)
    assert tried >= 8 and failures == 0
    assert allocation.__all__ == ["Allocation", "PressureAllocator"]
