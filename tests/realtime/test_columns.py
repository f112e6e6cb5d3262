"""The column schema (softseg.realtime.columns), checked independently of the code that uses it: names unique in
each table, each name's unit suffix agreeing with the unit the table gives it, every angle saying its unit, the
derived tuples in the tables, and the module importing the standard library only (it runs on the Pi)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

from softseg.realtime import columns as C

#: Name suffix -> the unit it says (the longest suffix that matches a name decides).
SUFFIX_UNITS = {"_deg_s": "deg/s", "_nm_s_rad": "N.m.s/rad", "_nm_rad": "N.m/rad", "_deg": "deg", "_rad": "rad",
                "_psi": "psi", "_nm": "N.m", "_ms": "ms", "_us": "us", "_s": "s"}
UNITS = {"", "1", "s", "ms", "us", "deg", "rad", "deg/s", "psi", "m", "N.m", "N.m/rad", "N.m.s/rad"}


def suffix_unit(name: str) -> str | None:
    """The unit ``name``'s suffix says, or None for a name without a unit suffix."""
    matches = [s for s in SUFFIX_UNITS if name.endswith(s) and len(name) > len(s)]
    return SUFFIX_UNITS[max(matches, key=len)] if matches else None


def suffix_problems(table) -> list[str]:
    out = []
    for c in table:
        said = suffix_unit(c.name)
        if said is not None and said != c.unit:
            out.append(f"{c.name}: the name says {said}, the table {c.unit}")
        if said is None and c.unit in ("deg", "rad"):
            out.append(f"{c.name}: an angle in {c.unit} without the unit in its name")
    return out


@pytest.mark.parametrize("name", sorted(C.TABLES))
def test_names_are_unique_in_each_table(name):
    table = C.TABLES[name]
    names = [c.name for c in table]
    assert len(names) == len(set(names)), sorted({n for n in names if names.count(n) > 1})


@pytest.mark.parametrize("name", sorted(C.TABLES))
def test_each_columns_suffix_agrees_with_its_unit(name):
    assert suffix_problems(C.TABLES[name]) == []


@pytest.mark.parametrize("name", sorted(C.TABLES))
def test_each_column_has_a_known_unit_and_one_line_description(name):
    for c in C.TABLES[name]:
        assert c.unit in UNITS, c
        assert c.description and "\n" not in c.description and c.description == c.description.strip(), c
        assert c.name.isidentifier() and c.name == c.name.lower(), c


def test_a_wrong_suffix_and_an_unsaid_angle_are_found():
    bad = (C.Column("theta_deg", "rad", "x"), C.Column("t_local_s", "ms", "x"), C.Column("bend", "deg", "x"),
           C.Column("theta_dot_deg_s", "deg/s", "x"), C.Column("u", "psi", "x"), C.Column("w_one_nm", "N.m", "x"))
    assert suffix_problems(bad) == ["theta_deg: the name says deg, the table rad",
                                    "t_local_s: the name says s, the table ms",
                                    "bend: an angle in deg without the unit in its name"]


def test_the_suffixes():
    assert [suffix_unit(n) for n in ("t_s", "theta_dot_deg_s", "w_rate_nm_s_rad", "step_us", "mode", "_s")] == \
        ["s", "deg/s", "N.m.s/rad", "us", None, None]


def test_the_name_tuples_come_from_the_tables():
    assert C.TRACE_COLUMNS == tuple(c.name for c in C.TRACE)
    assert C.TELEMETRY_COLUMNS == ("t_s", "p_1_psi", "p_2_psi", "p_3_psi", "theta_deg")
    assert C.SYNTHETIC_COLUMNS[:5] == C.TELEMETRY_COLUMNS
    assert C.WATCH_FIELDS[:2] == (("magic", "4s"), ("version", "H")) and all(c.code for c in C.WATCH)
    assert not any(c.code for name, t in C.TABLES.items() if name != "watch" for c in t)
    for sub in (C.STEP_COLUMNS, C.METRICS_COLUMNS, C.DRAWN_COLUMNS, C.WATCH_TRACE_COLUMNS, C.MISMATCH_COLUMNS):
        assert set(sub) <= set(C.TRACE_COLUMNS)
    assert set(C.TRACE_COLUMNS) - set(C.STEP_COLUMNS) == {"t_s", "theta_ref_deg", "mode", "obstacle_present"}
    assert set(C.__all__) <= set(dir(C))


def test_the_schema_imports_the_standard_library_only():
    tree = ast.parse(Path(C.__file__).read_text())
    tops = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    tops |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert all(t in sys.stdlib_module_names or t == "__future__" for t in tops), tops
