"""Every ``.pxd`` declares what its classes assign: the attributes of each ``cdef class`` against the ``.py``.

A compiled extension type has only the attributes its ``.pxd`` declares: an attribute the ``.py`` assigns but
the ``.pxd`` does not declare is an AttributeError of the compiled build only (the Pi's plain ``.py`` runs), and
one declared but never assigned is a stale declaration.  For every ``.pxd`` under ``src/softseg`` (the realtime
modules, the co-simulation's, the generated model's), each ``cdef class X(Base)`` must declare exactly the
``self.<name>`` assigned in the methods of the ``.py``'s class ``X`` (``__init__`` and the rest, unpacked
tuples and augmented assignments included), less those its ``.pxd`` ancestors declare.  The check is shown to
fail on a synthetic pair.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"
PXDS = sorted((SRC / "softseg").rglob("*.pxd"))

_CLASS = re.compile(r"^cdef\s+class\s+(\w+)\s*(?:\(\s*([\w.]+)\s*\))?\s*:")
# an attribute line: cdef [public|readonly] <type> a, b, c  (a C type, a dotted or array type, or a ctuple)
_ATTRS = re.compile(r"^\s+cdef\s+(?:(?:public|readonly)\s+)?(?:\([^)]*\)|[\w.]+(?:\[[^\]]*\])?)\s+([\w\s,]+?)\s*$")


def pxd_classes(text: str) -> dict[str, tuple[str | None, set[str]]]:
    """{class: (base class or None, the attributes it declares)} of a ``.pxd``'s ``cdef class`` blocks."""
    out: dict[str, tuple[str | None, set[str]]] = {}
    current = None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = _CLASS.match(line)
        if m:
            current = m.group(1)
            out[current] = (m.group(2).split(".")[-1] if m.group(2) else None, set())
            continue
        if not line[0].isspace():
            current = None
            continue
        if current is not None:
            a = _ATTRS.match(line)
            if a:
                out[current][1].update(n.strip() for n in a.group(1).split(","))
    return out


def _self_targets(target: ast.expr) -> set[str]:
    if isinstance(target, ast.Attribute) and isinstance(target.value, ast.Name) and target.value.id == "self":
        return {target.attr}
    if isinstance(target, (ast.Tuple, ast.List)):
        return set().union(*(_self_targets(t) for t in target.elts)) if target.elts else set()
    if isinstance(target, ast.Starred):
        return _self_targets(target.value)
    return set()


def assigned_attributes(source: str) -> dict[str, set[str]]:
    """{class: the ``self.<name>`` its methods assign} of a module's classes (top level)."""
    out = {}
    for node in ast.parse(source).body:
        if not isinstance(node, ast.ClassDef):
            continue
        names: set[str] = set()
        for method in node.body:
            if not isinstance(method, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for sub in ast.walk(method):
                if isinstance(sub, ast.Assign):
                    for t in sub.targets:
                        names |= _self_targets(t)
                elif isinstance(sub, (ast.AugAssign, ast.AnnAssign)):
                    names |= _self_targets(sub.target)
        out[node.name] = names
    return out


def mismatches(pairs: dict[str, tuple[str, str]]) -> list[str]:
    """What differs, for ``{label: (pxd text, py text)}``; a class's ancestors are looked up in every pxd."""
    declared: dict[str, tuple[str | None, set[str]]] = {}
    parsed = {}
    for label, (pxd, py) in pairs.items():
        classes = pxd_classes(pxd)
        declared.update(classes)
        parsed[label] = (classes, assigned_attributes(py))

    def inherited(base: str | None) -> set[str]:
        out: set[str] = set()
        while base is not None and base in declared:
            base, attrs = declared[base]
            out |= attrs
        return out

    problems = []
    for label, (classes, assigned) in parsed.items():
        for cls, (base, attrs) in classes.items():
            if cls not in assigned:
                problems.append(f"{label}: cdef class {cls} has no class in the .py")
                continue
            own = assigned[cls] - inherited(base)
            if own - attrs:
                problems.append(f"{label}: {cls} assigns {sorted(own - attrs)}, not declared in the .pxd")
            if attrs - own:
                problems.append(f"{label}: {cls} declares {sorted(attrs - own)}, never assigned in the .py")
    return problems


def _tree_pairs() -> dict[str, tuple[str, str]]:
    return {str(p.relative_to(SRC)): (p.read_text(), p.with_suffix(".py").read_text()) for p in PXDS}


def test_the_pxd_files_are_found():
    names = {p.relative_to(SRC / "softseg").as_posix() for p in PXDS}
    assert {"realtime/controllers.pxd", "realtime/sensing.pxd", "realtime/allocation.pxd",
            "design/simulation/closed_loop.pxd", "plant_fmu/generated/segment_math.pxd"} <= names
    assert all(p.with_suffix(".py").is_file() for p in PXDS)


def test_the_parser_reads_the_classes():
    classes = pxd_classes((SRC / "softseg" / "realtime" / "controllers.pxd").read_text())
    assert classes["SMC"][0] == "_SlidingMode" and {"alpha_m", "tau_m_nm"} <= classes["SMC"][1]
    assert {"P", "gains", "allocator", "T", "alpha0"} == classes["_SlidingMode"][1]
    every = {c for p in PXDS for c in pxd_classes(p.read_text())}
    assert every == {"PressureAllocator", "_SlidingMode", "SMC", "SMCNDO", "SMCWNDOS", "ThetaEstimator"}


@pytest.mark.parametrize("pxd", PXDS, ids=lambda p: str(p.relative_to(SRC / "softseg")))
def test_each_pxd_declares_what_its_classes_assign(pxd):
    label = str(pxd.relative_to(SRC))
    assert [p for p in mismatches(_tree_pairs()) if p.startswith(label + ":")] == []


SYNTHETIC_PXD = """\
cdef class Base:
    cdef public double a

cdef class Filter(Base):
    cdef public double gain, state
    cdef public tuple _row

    cpdef double update(self, double x)
"""

SYNTHETIC_PY = """\
class Base:
    def __init__(self):
        self.a = 1.0


class Filter(Base):
    def __init__(self, gain):
        super().__init__()
        self.gain, self._row = float(gain), ()
        self.state = 0.0
        self.a = 2.0          # the base's: declared there

    def update(self, x):
        self.state += self.gain * (x - self.state)
        return self.state
"""


def test_a_synthetic_pair_passes_then_fails_on_an_undeclared_attribute():
    assert mismatches({"filter.pxd": (SYNTHETIC_PXD, SYNTHETIC_PY)}) == []
    added = SYNTHETIC_PY.replace("        self.state = 0.0\n", "        self.state = 0.0\n        self.bias = 0.0\n")
    assert mismatches({"filter.pxd": (SYNTHETIC_PXD, added)}) == [
        "filter.pxd: Filter assigns ['bias'], not declared in the .pxd"]
    stale = SYNTHETIC_PXD.replace("gain, state", "gain, state, old")
    assert mismatches({"filter.pxd": (stale, SYNTHETIC_PY)}) == [
        "filter.pxd: Filter declares ['old'], never assigned in the .py"]
    in_a_method = SYNTHETIC_PY.replace("        return self.state\n",
                                       "        self.last, self.n = x, 1\n        return self.state\n")
    assert mismatches({"filter.pxd": (SYNTHETIC_PXD, in_a_method)}) == [
        "filter.pxd: Filter assigns ['last', 'n'], not declared in the .pxd"]
