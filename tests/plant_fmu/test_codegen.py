"""Generated code (softseg.plant_fmu.codegen): fresh, and the staleness check can fail."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from softseg.plant_fmu import codegen

SOURCE_PACKAGE = Path(__file__).resolve().parents[2] / "src" / "softseg" / "plant_fmu"


@pytest.fixture
def source_tree(monkeypatch):
    """Point the generator at the repository's source tree (not an installed copy)."""
    monkeypatch.setattr(codegen, "PACKAGE_DIR", SOURCE_PACKAGE)
    return SOURCE_PACKAGE


@pytest.fixture(scope="module")
def fresh_texts():
    """One generation from the source tree (about 10 s) shared by the tests: relative path -> text."""
    saved, codegen.PACKAGE_DIR = codegen.PACKAGE_DIR, SOURCE_PACKAGE
    try:
        return {str(p.relative_to(SOURCE_PACKAGE)): text for p, text in codegen.generate().items()}
    finally:
        codegen.PACKAGE_DIR = saved


def _fresh_at(root, fresh_texts):
    return {root / rel: text for rel, text in fresh_texts.items()}


def test_committed_generated_files_are_fresh(source_tree, fresh_texts):
    assert codegen.stale_files(fresh=_fresh_at(source_tree, fresh_texts)) == [], f"regenerate: {codegen.COMMAND}"


def test_every_generated_file_says_how_it_was_generated(source_tree):
    for rel in codegen.OUTPUTS:
        head = (source_tree / rel).read_text()[:600]
        assert codegen.COMMAND in head and "inputs-sha256:" in head and "do not edit" in head, rel


def test_an_edit_to_the_symbolic_model_makes_the_files_stale(source_tree, tmp_path, monkeypatch):
    copy = tmp_path / "plant_fmu"
    shutil.copytree(source_tree, copy, ignore=shutil.ignore_patterns("__pycache__"))
    with open(copy / "symbolic.py", "a") as f:
        f.write("\n# an edit\n")
    monkeypatch.setattr(codegen, "PACKAGE_DIR", copy)
    stale = codegen.stale_files(compare_content=False)
    assert len(stale) == len(codegen.OUTPUTS) and all("inputs changed" in s for s in stale)


def test_another_sympy_version_fails_the_check_and_names_the_pin(source_tree, fresh_texts, monkeypatch):
    """A fresh generation is comparable only under the recorded sympy: another one must not pass silently."""
    recorded = (source_tree / codegen.OUTPUTS[0]).read_text().split("sympy: ", 1)[1].split()[0]
    monkeypatch.setattr(codegen.sp, "__version__", "0.0.1")
    stale = codegen.stale_files(fresh=_fresh_at(source_tree, fresh_texts))
    assert len(stale) == len(codegen.OUTPUTS)
    assert all(f"generated with sympy {recorded}, this is sympy 0.0.1" in s and f"sympy=={recorded}" in s
               for s in stale), stale


def test_the_codegen_extra_pins_the_recorded_sympy(source_tree):
    import tomllib

    extras = tomllib.loads((source_tree.parents[2] / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    recorded = {(source_tree / rel).read_text().split("sympy: ", 1)[1].split()[0] for rel in codegen.OUTPUTS}
    assert len(recorded) == 1 and extras["codegen"] == [f"sympy=={recorded.pop()}"]


def test_a_hand_edit_to_a_generated_file_is_caught(source_tree, fresh_texts, tmp_path, monkeypatch):
    copy = tmp_path / "plant_fmu"
    shutil.copytree(source_tree, copy, ignore=shutil.ignore_patterns("__pycache__"))
    target = copy / "c" / "generated" / "segment_equations.c"
    target.write_text(target.read_text().replace("v[VR_der_theta] =", "v[VR_der_theta] = 2.0 *", 1))
    monkeypatch.setattr(codegen, "PACKAGE_DIR", copy)
    assert codegen.stale_files(fresh=_fresh_at(copy, fresh_texts)) == [
        "segment_equations.c: content differs from a fresh generation"]


def test_a_hand_edit_to_the_pxd_is_caught(source_tree, fresh_texts, tmp_path, monkeypatch):
    """segment_math.pxd (the Cython declarations of segment_math.py) is generated and checked like the rest."""
    assert "generated/segment_math.pxd" in codegen.OUTPUTS
    copy = tmp_path / "plant_fmu"
    shutil.copytree(source_tree, copy, ignore=shutil.ignore_patterns("__pycache__"))
    target = copy / "generated" / "segment_math.pxd"
    target.write_text(target.read_text().replace("double theta_dot, object P", "double theta_dot, double P", 1))
    monkeypatch.setattr(codegen, "PACKAGE_DIR", copy)
    assert codegen.stale_files(fresh=_fresh_at(copy, fresh_texts)) == [
        "segment_math.pxd: content differs from a fresh generation"]


def test_the_pxd_declares_the_generated_signatures(fresh_texts):
    """Each C function the .pxd declares has the .py function's arguments, in order (P an object)."""
    import ast
    import re

    py = {f.name: [a.arg for a in f.args.args] for f in ast.parse(fresh_texts["generated/segment_math.py"]).body
          if isinstance(f, ast.FunctionDef)}
    declared = re.findall(r"^cpdef .*?(\w+)\(([^)]*)\)$", fresh_texts["generated/segment_math.pxd"], re.M)
    assert [n for n, _ in declared] == ["sinc_d0", "sinc_d1", "sinc_d2", "sinc_d3", *codegen.PXD_FUNCTIONS]
    for name, args in declared:
        assert [a.split()[-1] for a in args.split(", ")] == py[name], name
