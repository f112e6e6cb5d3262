"""Packaging rules: one import package, a Pi-safe realtime (the import graph: tests/test_architecture.py)."""

from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path

import pytest

from tests.support.blocked import run_blocked

SRC = Path(__file__).resolve().parents[1] / "src" / "softseg"


def test_realtime_and_the_model_import_without_the_design_stack():
    code = """
import softseg.realtime, softseg.plant_fmu
from softseg.plant_fmu import Parameters, segment_math
P = Parameters()
print(segment_math.theta_from_tip(*segment_math.tip_position(0.2, P), P))
"""
    r = run_blocked(code)
    assert r.returncode == 0, r.stderr
    assert float(r.stdout) == pytest.approx(0.2)


def test_the_blocker_really_blocks():
    r = run_blocked("import scipy")
    assert r.returncode != 0 and "blocked on the Pi" in r.stderr


# The layering (plant_fmu <- realtime <- design <- reports), the import cycles and the private reaches are
# checked on the import graph in tests/test_architecture.py.


def test_realtime_uses_no_native_struct_formats():
    pattern = re.compile(r"struct\.(?:pack|unpack|unpack_from|pack_into|calcsize|Struct)\(\s*['\"]([^'\"]*)")
    for path in (SRC / "realtime").rglob("*.py"):
        for fmt in pattern.findall(path.read_text()):
            assert fmt[:1] in "<>!", f"{path}: struct format {fmt!r} uses native sizes"


def test_installed_distribution_has_one_top_level_package():
    try:
        dist = importlib.metadata.distribution("softseg")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("softseg is not installed (running from the source tree)")
    tops = {Path(str(f)).parts[0] for f in dist.files or [] if not str(f).startswith("..")}
    tops = {t for t in tops if not t.endswith(".dist-info") and not t.startswith("__editable__")}
    editable = '"editable": true' in (dist.read_text("direct_url.json") or "")
    # an editable install lists only its path hook (__editable__...pth), no package files
    assert tops <= {"softseg"} if editable else tops == {"softseg"}, tops
    if not editable:
        # a non-editable install must carry the C sources the FMU is built from
        names = {str(f) for f in dist.files}
        assert "softseg/plant_fmu/c/generated/segment_equations.c" in names
        assert "softseg/plant_fmu/c/include/fmi2Functions.h" in names
        assert "softseg/design/simulation/fmu_period.c" in names     # the period helper, built at first use


def test_every_file_read_at_run_time_is_package_data():
    """The C sources (the FMU's, the period helper), the Cython declarations and the data files are shipped: each
    matches a ``[tool.setuptools.package-data]`` pattern of its package (a fresh ``pip install .`` has them)."""
    import fnmatch
    import tomllib

    data = tomllib.loads((SRC.parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    missing = []
    for path in sorted(SRC.rglob("*")):
        if not path.is_file() or path.suffix not in (".c", ".h", ".pxd", ".toml") or "__pycache__" in path.parts:
            continue
        rel = path.relative_to(SRC.parent)
        # the nearest package's patterns, relative to it (setuptools' rule)
        shipped = False
        for depth in range(len(rel.parts) - 1, 0, -1):
            package = ".".join(rel.parts[:depth])
            inside = "/".join(rel.parts[depth:])
            if any(fnmatch.fnmatch(inside, pat) for pat in data.get(package, ())):
                shipped = True
                break
        if not shipped:
            missing.append(str(rel))
    assert missing == [], f"not in pyproject.toml's package-data: {missing}"
    assert (SRC / "design" / "simulation" / "fmu_period.c").is_file()
