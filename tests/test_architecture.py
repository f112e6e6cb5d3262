"""Architecture rules, read from the source (the AST of every module's imports, module- and function-level):

* no import cycle among softseg's modules;
* no module reaches into another one's private names (``from softseg.x import _y``, ``x._y``);
* one module drives FMUs through fmpy's low-level classes (softseg.design.simulation.fmu_instance);
* the layers point one way, ``plant_fmu`` <- ``realtime`` <- ``deploy`` <- ``design`` <- ``live`` <- ``reports``
  <- ``workflows`` (one library call per command), and the shared modules outside them (``softseg``,
  ``softseg.errors``, ``softseg.files``, ``softseg.ranges``, ``softseg.accel``, ``softseg.native``) import no
  layer and only the standard library; ``softseg.cli`` and ``softseg.api``, the shells, stand on the workflows;
* the command line is argument parsing only: ``softseg.cli`` imports no layer but ``softseg.workflows`` (and the
  shared modules ``softseg``, ``softseg.errors``, ``softseg.files``, ``softseg.ranges``: :data:`CLI_MAY_IMPORT`);
* softseg's own imports are at module top, where they show the graph: only the shells (``softseg.cli``,
  ``softseg.api``) and the workflows they call (``softseg.workflows``, the commands' bodies, which keep
  ``softseg --help`` quick) import softseg modules inside functions, and the modules that need sympy or
  matplotlib at import (:data:`LAZY_TARGETS`) may be imported late by anyone;
* one error hierarchy: every exception class softseg defines is a ``softseg.errors.SoftsegError`` (what the
  command line prints as one line, exit status 2, or what its commands turn into exit status 1);
* the workstation's rig tooling (``softseg.deploy``: deploy, bundle, rig status) is a room of its own
  beside ``realtime``: it may import the Pi's modules, but only the shells and the workflows import it (the Pi's
  programs never do);
* a module that is one other module's part (:data:`PART_OF`: the co-simulation's compiled master loop) is imported
  by that module only.
* one column schema: outside ``softseg.realtime.columns`` (and the FMU's own package, whose variables are another
  table) no module spells a tuple, list or set of 3 or more column names of the schema (:func:`column_literals`:
  a literal of FMU variable names only, the co-simulation's read and write lists, is the FMU's schema, not a file's).

Every check runs on the real tree and on synthetic sources that break it, so each is seen to fail.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
LAYERS = ("plant_fmu", "realtime", "deploy", "design", "live", "reports",   # each may import only those before it
          "workflows")
SHARED = ("softseg", "softseg.errors", "softseg.files", "softseg.ranges", "softseg.accel",  # stdlib + each other
          "softseg.native")
SHELL = ("softseg.cli", "softseg.api")                  # outside the layers: may import everything
#: all softseg.cli may import: the workflows (a package and its modules) and these shared modules
CLI_MAY_IMPORT = ("softseg", "softseg.errors", "softseg.files", "softseg.ranges", "softseg.workflows")
WORKFLOWS = "softseg.workflows"                          # the layer that may import late, and the workstation room
PI_ALLOWED = ("numpy", "smbus2")                         # all softseg.realtime may import beyond the stdlib
WORKSTATION = ("softseg.deploy",)     # rooms that only their own modules, the workflows and the shells import
#: module -> the one module that imports it
PART_OF = {"softseg.design.simulation.closed_loop": "softseg.design.simulation.cosim"}

Sources = dict[str, tuple[str, bool]]   # module name -> (source text, is a package's __init__)


# --------------------------------------------------------------------------- reading the sources
def tree_sources(root: Path = SRC) -> Sources:
    """Every module of the softseg package under ``root``."""
    out = {}
    for path in sorted((root / "softseg").rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        package = parts[-1] == "__init__"
        if package:
            parts.pop()
        out[".".join(parts)] = (path.read_text(), package)
    return out


def _absolute(name: str, package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = name.split(".") if package else name.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(name: str, source: str, package: bool, modules) -> list[tuple[str, str | None, int]]:
    """(imported softseg module, the name taken from it or None, line) for every import statement."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] == "softseg"]
        elif isinstance(node, ast.ImportFrom):
            mod = _absolute(name, package, node)
            if mod.split(".")[0] != "softseg":
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((sub, None, node.lineno) if sub in modules else (mod, a.name, node.lineno))
    return out


def import_graph(sources: Sources) -> dict[str, set[str]]:
    """Module -> the softseg modules it imports (anywhere in it); importing ``a.b`` is an edge to ``a.b`` only."""
    return {name: {m for m, _, _ in imports(name, src, pkg, sources) if m in sources and m != name}
            for name, (src, pkg) in sources.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}   # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(v):
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, ())):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state:
                found = visit(w)
                if found:
                    return found
        state[v] = 2
        path.pop()
        return None

    for v in sorted(graph):
        if v not in state:
            found = visit(v)
            if found:
                return found
    return None


def _private(attr: str) -> bool:
    return attr.startswith("_") and not (attr.startswith("__") and attr.endswith("__"))


def _dotted(node: ast.expr) -> list[str] | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return [node.id, *reversed(parts)]


def private_reaches(sources: Sources) -> list[str]:
    """``module:line: what`` for every private name of one softseg module used by another."""
    found = []
    for name, (src, pkg) in sources.items():
        tree = ast.parse(src)
        bound: dict[str, str] = {}   # local name -> the softseg module it is
        for mod, taken, line in imports(name, src, pkg, sources):
            if mod != name and (taken is not None and _private(taken)
                                or any(_private(p) for p in mod.split(".")[1:])):
                found.append(f"{name}:{line}: imports {mod}{'.' + taken if taken else ''}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == "softseg":
                        bound[a.asname or "softseg"] = a.name if a.asname else "softseg"
            elif isinstance(node, ast.ImportFrom):
                mod = _absolute(name, pkg, node)
                for a in node.names:
                    if f"{mod}.{a.name}" in sources:
                        bound[a.asname or a.name] = f"{mod}.{a.name}"
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and _private(node.attr)):
                continue
            chain = _dotted(node.value)
            if not chain or chain[0] not in bound:
                continue
            target = ".".join([bound[chain[0]], *chain[1:]])
            if target in sources and target != name:
                found.append(f"{name}:{node.lineno}: uses {target}.{node.attr}")
    return found


def layer_of(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def layer_violations(sources: Sources) -> list[str]:
    """``a imports b`` for every arrow against the layers (or from a shared module into any layer)."""
    bad = []
    for name, targets in import_graph(sources).items():
        own = layer_of(name)
        for t in sorted(targets):
            theirs = layer_of(t)
            if name in SHELL or theirs is None:
                continue
            if own is None or LAYERS.index(theirs) > LAYERS.index(own):
                bad.append(f"{name} imports {t}")
    return bad


def _in_room(name: str, room: str) -> bool:
    return name == room or name.startswith(room + ".")


def room_violations(sources: Sources) -> list[str]:
    """``a imports b`` for every import of a workstation room from outside it (the shells and workflows excepted)."""
    bad = []
    for name, targets in import_graph(sources).items():
        for room in WORKSTATION:
            if name in SHELL or _in_room(name, WORKFLOWS) or _in_room(name, room):
                continue
            bad += [f"{name} imports {t}" for t in sorted(targets) if _in_room(t, room)]
    return bad


def cli_violations(sources: Sources) -> list[str]:
    """``softseg.cli imports b`` for every softseg module it imports outside :data:`CLI_MAY_IMPORT`."""
    allowed = CLI_MAY_IMPORT[:-1]
    return [f"softseg.cli imports {t}" for t in sorted(import_graph(sources).get("softseg.cli", ()))
            if t not in allowed and not _in_room(t, WORKFLOWS)]


def part_violations(sources: Sources) -> list[str]:
    """``a imports b`` for every import of a module of :data:`PART_OF` by another module than its owner."""
    return [f"{name} imports {t}" for name, targets in import_graph(sources).items()
            for t in sorted(targets) if t in PART_OF and PART_OF[t] != name]


def non_stdlib_imports(name: str, source: str) -> list[str]:
    """Top-level packages other than the standard library and softseg that ``source`` imports."""
    tops = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            tops |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            tops.add(node.module.split(".")[0])
    return sorted(t for t in tops if t not in sys.stdlib_module_names and t not in ("softseg", "__future__"))


FMU_DRIVER = "softseg.design.simulation.fmu_instance"
_FMPY_LOW_LEVEL = {"FMU2Slave", "FMU2Model", "FMU3Slave", "FMU3Model", "extract", "instantiate_fmu"}


def fmu_drivers(sources: Sources) -> list[str]:
    """Modules other than FMU_DRIVER that load FMUs with fmpy's low-level classes (``fmpy.simulate_fmu`` is fine)."""
    found = set()
    for name, (src, _) in sources.items():
        if name == FMU_DRIVER:
            continue
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "fmpy":
                if any(a.name in _FMPY_LOW_LEVEL for a in node.names):
                    found.add(name)
            elif isinstance(node, ast.Attribute) and node.attr in _FMPY_LOW_LEVEL:
                chain = _dotted(node.value)
                if chain and chain[0] == "fmpy":
                    found.add(name)
    return sorted(found)


#: Modules whose import pulls in sympy (the generator) or matplotlib (the report's pages): imported when used.
LAZY_TARGETS = ("softseg.plant_fmu.codegen", "softseg.plant_fmu.symbolic", "softseg.reports.figures")


def late_imports(sources: Sources) -> list[str]:
    """softseg imports inside functions, outside the shells and of modules not in :data:`LAZY_TARGETS`."""
    found = []
    for name, (src, package) in sources.items():
        if name in SHELL or _in_room(name, WORKFLOWS):
            continue
        for fn in ast.walk(ast.parse(src)):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom):
                    target = _absolute(name, package, node)
                    targets = [target, *(f"{target}.{a.name}" for a in node.names)]
                elif isinstance(node, ast.Import):
                    targets = [a.name for a in node.names]
                else:
                    continue
                if any(t.split(".")[0] == "softseg" for t in targets) and not any(t in LAZY_TARGETS for t in targets):
                    found.append(f"{name}:{node.lineno} imports {targets[0]} inside {fn.name}()")
    return sorted(set(found))


def foreign_exceptions(sources: Sources) -> list[str]:
    """Exception classes (by their bases' names, across the tree) that are not SoftsegErrors."""
    import builtins

    bases: dict[str, list[str]] = {}
    where: dict[str, str] = {}
    for name, (src, _) in sources.items():
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.ClassDef):
                bases[node.name] = [b.id if isinstance(b, ast.Name) else b.attr if isinstance(b, ast.Attribute)
                                    else "" for b in node.bases]
                where[node.name] = name

    def ancestry(cls: str, seen: frozenset = frozenset()) -> set[str]:
        out = {cls}
        for b in bases.get(cls, []):
            if b not in seen:
                out |= ancestry(b, seen | {cls})
        return out

    def builtin_exception(n: str) -> bool:
        obj = getattr(builtins, n, None)
        return isinstance(obj, type) and issubclass(obj, BaseException)

    found = []
    for cls in bases:
        anc = ancestry(cls)
        if cls != "SoftsegError" and any(builtin_exception(a) for a in anc) and "SoftsegError" not in anc:
            found.append(f"{where[cls]}.{cls}")
    return sorted(found)


#: The one module that spells the files' column names (stdlib only: the Pi's modules read it too).
SCHEMA = "softseg.realtime.columns"


def _schema_names() -> tuple[frozenset[str], frozenset[str]]:
    """(every column name of the schema's tables, every FMU variable name)."""
    from softseg.plant_fmu.variables import VARIABLES
    from softseg.realtime.columns import TABLES

    return (frozenset(c.name for table in TABLES.values() for c in table), frozenset(v.name for v in VARIABLES))


def column_literals(sources: Sources, columns: frozenset[str], fmu: frozenset[str]) -> list[str]:
    """``module:line`` of every tuple/list/set literal of 3 or more schema column names outside :data:`SCHEMA` and
    softseg.plant_fmu (a literal of FMU variable names only is the FMU's, not a file's)."""
    found = []
    for name, (src, _) in sources.items():
        if name == SCHEMA or _in_room(name, "softseg.plant_fmu"):
            continue
        for node in ast.walk(ast.parse(src)):
            if not isinstance(node, ast.Tuple | ast.List | ast.Set):
                continue
            strings = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
            named = [x for x in strings if x in columns]
            if len(named) >= 3 and not all(x in fmu for x in named):
                found.append(f"{name}:{node.lineno}")
    return found


# --------------------------------------------------------------------------- the real tree
@pytest.fixture(scope="module")
def tree() -> Sources:
    sources = tree_sources()
    assert {"softseg", "softseg.cli", "softseg.files", "softseg.design.simulation.fmu_instance"} <= set(sources)
    return sources


def test_no_import_cycle(tree):
    assert find_cycle(import_graph(tree)) is None


def test_no_module_uses_another_ones_private_names(tree):
    assert private_reaches(tree) == []


def test_layers_point_one_way(tree):
    assert layer_violations(tree) == []
    assert all(layer_of(m) or m in SHARED + SHELL for m in tree), "a module outside the layers is not classified"


def test_only_the_shell_enters_the_workstation_room(tree):
    assert any(_in_room(m, WORKSTATION[0]) for m in tree) and room_violations(tree) == []


def test_the_command_line_imports_only_the_workflows(tree):
    assert "softseg.cli" in tree and cli_violations(tree) == []
    assert any(_in_room(t, WORKFLOWS) for t in import_graph(tree)["softseg.cli"])


def test_the_shells_stand_on_the_workflows(tree):
    graph = import_graph(tree)
    assert all(any(_in_room(t, WORKFLOWS) for t in graph[shell]) for shell in SHELL)


def test_a_layer_imported_by_the_command_line_is_found():
    sources = {"softseg.cli": ("from softseg.workflows import cosim\nfrom softseg.files import write_atomic\n"
                               "def f():\n    from softseg.design.sweep import run_sweep\n", False),
               "softseg.workflows": ("", True), "softseg.workflows.cosim": ("import softseg.design.sweep\n", False),
               "softseg.design.sweep": ("", True), "softseg.files": ("", False)}
    assert cli_violations(sources) == ["softseg.cli imports softseg.design.sweep"]
    assert layer_violations(sources) == []        # the shell may import every layer; the cli rule is narrower
    sources["softseg.cli"] = ("from softseg.workflows import cosim\nimport softseg.accel\n", False)
    sources["softseg.accel"] = ("", False)
    assert cli_violations(sources) == ["softseg.cli imports softseg.accel"]
    sources["softseg.cli"] = ("from softseg.workflows import cosim\n", False)
    assert cli_violations(sources) == []


def test_the_workflows_sit_above_the_reports():
    sources = {"softseg.workflows.report": ("import softseg.deploy.steps\ndef f():\n    import softseg.reports.r\n",
                                            False),
               "softseg.reports.r": ("import softseg.workflows.workspace\n", False),
               "softseg.workflows.workspace": ("", False), "softseg.deploy.steps": ("", False)}
    assert layer_violations(sources) == ["softseg.reports.r imports softseg.workflows.workspace"]
    assert room_violations(sources) == []        # the workflows may enter the workstation room
    assert late_imports(sources) == []           # and import late, as the shells do
    sources["softseg.reports.r"] = ("def f():\n    import softseg.deploy.steps\n", False)
    assert layer_violations(sources) == []
    assert room_violations(sources) == ["softseg.reports.r imports softseg.deploy.steps"]
    assert late_imports(sources) == ["softseg.reports.r:2 imports softseg.deploy.steps inside f()"]


def test_the_master_loop_is_imported_by_the_cosimulation_only(tree):
    assert set(PART_OF) <= set(tree) and part_violations(tree) == []


def test_an_import_of_a_modules_part_is_found():
    sources = {"softseg.design.simulation.closed_loop": ("", False), "softseg.design.simulation.cosim": (
        "from softseg.design.simulation.closed_loop import run_periods\n", False),
        "softseg.design.sweep": ("from softseg.design.simulation import closed_loop\n", True)}
    assert part_violations(sources) == ["softseg.design.sweep imports softseg.design.simulation.closed_loop"]


def test_one_module_drives_the_fmu(tree):
    assert fmu_drivers(tree) == []


def test_softseg_imports_are_at_module_top(tree):
    assert late_imports(tree) == []


def test_every_error_is_a_softseg_error(tree):
    assert foreign_exceptions(tree) == []


@pytest.mark.parametrize("module", SHARED)
def test_shared_modules_need_only_the_standard_library(tree, module):
    assert non_stdlib_imports(module, tree[module][0]) == []


def pi_violations(sources: Sources) -> list[str]:
    """``module: package`` for every import in softseg.realtime of a package outside :data:`PI_ALLOWED`."""
    return [f"{name}: {top}" for name, (src, _) in sorted(sources.items()) if _in_room(name, "softseg.realtime")
            for top in non_stdlib_imports(name, src) if top not in PI_ALLOWED]


def test_the_pis_modules_import_only_the_allowlist(tree):
    # the source's side of the Pi guard (tests/realtime/test_rig.py loads every module and checks the same allowlist)
    assert pi_violations(tree) == []


def test_column_names_are_spelled_in_the_schema_only(tree):
    assert column_literals(tree, *_schema_names()) == []


# --------------------------------------------------------------------------- each check can fail
def _snippets(**modules: str) -> Sources:
    return {name.replace("__", "."): (src, False) for name, src in modules.items()}


def test_a_cycle_through_a_function_level_import_is_found():
    sources = _snippets(softseg__design__a="from softseg.design import b\n",
                        softseg__design__b="def f():\n    from softseg.design.a import g\n",
                        softseg__design__c="import softseg.design.a\n")
    assert find_cycle(import_graph(sources)) == ["softseg.design.a", "softseg.design.b", "softseg.design.a"]
    del sources["softseg.design.b"]
    assert find_cycle(import_graph(sources)) is None


def test_relative_imports_are_resolved():
    sources = {"softseg.design": ("from . import a\n", True),
               "softseg.design.a": ("from .b import x\n", False),
               "softseg.design.b": ("from ..design import a\n", False)}
    assert find_cycle(import_graph(sources)) == ["softseg.design.a", "softseg.design.b", "softseg.design.a"]


@pytest.mark.parametrize("source, what", [
    ("from softseg.design.b import _helper\n", "imports softseg.design.b._helper"),
    ("def f():\n    from softseg.design.b import public, _helper\n", "imports softseg.design.b._helper"),
    ("from softseg.design import b\nb._helper()\n", "uses softseg.design.b._helper"),
    ("import softseg.design.b as bee\nx = bee._TABLE\n", "uses softseg.design.b._TABLE"),
    ("import softseg.design.b\nsoftseg.design.b._helper()\n", "uses softseg.design.b._helper"),
])
def test_a_private_reach_is_found(source, what):
    found = private_reaches(_snippets(softseg__design__a=source, softseg__design__b="_helper = _TABLE = public = 1\n"))
    assert len(found) == 1 and found[0].startswith("softseg.design.a:") and found[0].endswith(what), found


def test_public_names_private_aliases_and_own_privates_are_allowed():
    source = ("from softseg.design import b as _b\nfrom softseg.design.b import public\n_b.public\n"
              "import softseg.design.a as me\nme._own\n_x = 1\n"
              "class K:\n    def m(self):\n        self._y = __name__\n")
    assert private_reaches(_snippets(softseg__design__a=source, softseg__design__b="public = 1\n")) == []


@pytest.mark.parametrize("importer, imported", [
    ("softseg.realtime.x", "softseg.design.y"),
    ("softseg.plant_fmu.x", "softseg.realtime.y"),
    ("softseg.design.x", "softseg.reports.y"),
    ("softseg.files", "softseg.realtime.y"),
    ("softseg.errors", "softseg.plant_fmu.y"),
])
def test_an_arrow_against_the_layers_is_found(importer, imported):
    sources = {importer: (f"def f():\n    import {imported}\n", False), imported: ("", False)}
    assert layer_violations(sources) == [f"{importer} imports {imported}"]
    sources[importer] = ("", False)
    assert layer_violations(sources) == []


def test_the_shell_and_downward_arrows_are_allowed():
    sources = {"softseg.cli": ("import softseg.reports.r\n", False), "softseg.reports.r": ("import softseg.design.d\n",
               False), "softseg.design.d": ("from softseg.files import read_toml\n", False),
               "softseg.files": ("import tomllib\nfrom softseg.errors import SoftsegError\n", False),
               "softseg.errors": ("", False)}
    assert layer_violations(sources) == []


@pytest.mark.parametrize("importer", ["softseg.realtime.lowlevel", "softseg.realtime", "softseg.design.sweep"])
def test_an_import_of_the_workstation_room_is_found(importer):
    room = {"softseg.deploy": ("from softseg.deploy.steps import deploy\n", True),
            "softseg.deploy.steps": ("from softseg.realtime.gains import load_gains\n", False),
            "softseg.realtime.gains": ("", False), "softseg.cli": ("import softseg.deploy.steps\n", False)}
    lazy = "def f():\n    from softseg.deploy import steps\n"
    sources = {**room, importer: (lazy, importer == "softseg.realtime")}
    assert room_violations(sources) == [f"{importer} imports softseg.deploy.steps"]
    sources[importer] = ("import softseg.realtime.gains\n", False)
    assert room_violations(sources) == []


def test_an_import_outside_the_pis_allowlist_is_found():
    sources = _snippets(softseg__realtime__telemetry="import numpy\ndef f():\n    import dask.distributed, pandas\n",
                        softseg__design__x="import pandas\n")
    assert pi_violations(sources) == ["softseg.realtime.telemetry: dask", "softseg.realtime.telemetry: pandas"]


def test_a_third_party_import_in_a_shared_module_is_found():
    assert non_stdlib_imports("softseg.files", "import tomllib\ndef f():\n    import numpy as np\n") == ["numpy"]


@pytest.mark.parametrize("source", ["from fmpy.fmi2 import FMU2Slave\n", "import fmpy\nd = fmpy.extract('x.fmu')\n",
                                    "def f():\n    import fmpy.fmi2\n    fmpy.fmi2.FMU2Model\n"])
def test_a_second_fmu_driver_is_found(source):
    sources = _snippets(softseg__design__other=source, softseg__design__simulation__fmu_instance=source)
    assert fmu_drivers(sources) == ["softseg.design.other"]
    assert fmu_drivers(_snippets(softseg__design__other="import fmpy\nfmpy.simulate_fmu('x.fmu')\n")) == []


def test_an_error_outside_the_hierarchy_is_found():
    sources = _snippets(softseg__errors="class SoftsegError(Exception):\n    pass\n",
                        softseg__realtime__a="class BusError(RuntimeError):\n    pass\n"
                                             "class Late(BusError):\n    pass\n"
                                             "class Fine(errors.SoftsegError, ValueError):\n    pass\n"
                                             "class Plain:\n    pass\n")
    assert foreign_exceptions(sources) == ["softseg.realtime.a.BusError", "softseg.realtime.a.Late"]


def test_a_late_import_is_found():
    sources = _snippets(softseg__design__a="def f():\n    from softseg.design import b\n    import numpy\n",
                        softseg__design__b="def g():\n    from softseg.reports import figures\n",
                        softseg__cli="def main():\n    from softseg.design import a\n")
    assert late_imports(sources) == ["softseg.design.a:2 imports softseg.design inside f()"]


@pytest.mark.parametrize("source, line", [
    ('COLUMNS = ("t_s", "p_1_psi", "p_2_psi", "p_3_psi", "theta_deg")\n', 1),
    ('def f(row):\n    return [row[c] for c in ["theta_deg", "mode", "delta_hat"]]\n', 2),
    ('NEED = {"t_s", "u", "u_applied", "other"}\n', 1),
    ('_READ = ("theta", "p_1_psi", "p_2_psi", "p_3_psi")\n', None),     # FMU variables only: the FMU's schema
    ('PAIR = ("t_s", "theta_deg")\nWORDS = ("alpha", "beta", "gamma")\n', None),
])
def test_a_column_tuple_outside_the_schema_is_found(source, line):
    columns, fmu = _schema_names()
    sources = _snippets(softseg__design__a=source, softseg__realtime__columns=source, softseg__plant_fmu__b=source)
    assert column_literals(sources, columns, fmu) == ([] if line is None else [f"softseg.design.a:{line}"])
