"""softseg.native, the one native build: the compiler, the pure-Python switch, the cache folder, shared objects.

The FMU build (tests/plant_fmu/test_fmu.py), the compiled controllers (tests/native/test_accel.py) and the period helper
(simulation/test_cosim_fast.py) are tested where they are used; here, what they share: the command, the cache's key
(an unchanged source is not rebuilt, an edited one is), a failed compilation's message, and the period helper
built from its package-data ``.c`` into the cache folder.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
from pathlib import Path

import pytest

from softseg import native
from softseg.errors import SoftsegError

SRC = Path(__file__).resolve().parents[2] / "src"
ADD = "double softseg_add(double a, double b) { return a + b; }\n"


@pytest.fixture
def cc():
    try:
        return native.find_compiler()
    except SoftsegError as exc:
        pytest.skip(str(exc))


def test_the_command_is_the_fmu_builds_own():
    # the FMU's flags carry -fPIC -shared in their place: nothing is added, the order is kept (its README says it)
    fmu = ("-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-fno-math-errno")
    assert native.shared_command("cc", ["a.c", "b.c"], "x.so", cflags=fmu, include_dirs=(".",)) == [
        "cc", *fmu, "-I.", "a.c", "b.c", "-o", "x.so", "-lm"]
    assert native.shared_command("cc", ["a.c"], "a.so", libs=()) == ["cc", "-fPIC", "-shared", "a.c", "-o", "a.so"]


@pytest.mark.parametrize(("value", "pure"), [("", False), ("0", False), ("1", True), ("yes", True)])
def test_the_pure_python_switch(value, pure, monkeypatch):
    monkeypatch.setenv(native.PURE_PYTHON_ENV, value)
    assert native.pure_python() is pure


def test_the_cache_root(monkeypatch, tmp_path):
    monkeypatch.setenv(native.CACHE_DIR_ENV, str(tmp_path / "c"))
    assert native.cache_root() == tmp_path / "c"
    monkeypatch.delenv(native.CACHE_DIR_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert native.cache_root() == tmp_path / "xdg" / "softseg" / "accel"
    from softseg import accel

    assert accel.accel_root() == native.cache_root()


def test_no_compiler_is_one_line(monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(SoftsegError, match=r"no C compiler found \(looked for /nonexistent/cc\)") as err:
        native.find_compiler()
    assert "\n" not in str(err.value)


def test_an_unchanged_source_is_not_rebuilt_an_edited_one_is(cc, tmp_path, monkeypatch):
    src = tmp_path / "add.c"
    src.write_text(ADD)
    first = native.build_shared("softseg_add", [src], cflags=("-O2",), root=tmp_path / "cache")
    assert first.parent == tmp_path / "cache" / "native" and first.name.startswith("softseg_add-")
    add = ctypes.CDLL(str(first)).softseg_add
    add.argtypes, add.restype = (ctypes.c_double, ctypes.c_double), ctypes.c_double
    assert add(1.5, 2.25) == 3.75

    def refuse(*args, **kwargs):
        raise AssertionError("rebuilt an unchanged source")

    monkeypatch.setattr(native, "compile_shared", refuse)
    assert native.build_shared("softseg_add", [src], cflags=("-O2",), root=tmp_path / "cache") == first
    monkeypatch.undo()
    other_flags = native.build_shared("softseg_add", [src], cflags=("-O1",), root=tmp_path / "cache")
    src.write_text(ADD.replace("a + b", "b + a"))
    edited = native.build_shared("softseg_add", [src], cflags=("-O2",), root=tmp_path / "cache")
    assert len({first, other_flags, edited}) == 3 and all(p.is_file() for p in (first, other_flags, edited))
    assert sorted(p.name for p in (tmp_path / "cache" / "native").iterdir()) == sorted(
        p.name for p in (first, other_flags, edited))       # no temporary folder left behind


def test_a_failed_compilation_says_what_and_why(cc, tmp_path):
    src = tmp_path / "bad.c"
    src.write_text("int f( { return 0; }\n")
    with pytest.raises(SoftsegError, match=r"compiling bad failed \(.*bad\.c.*\): .*error") as err:
        native.build_shared("bad", [src], root=tmp_path)
    assert "\n" not in str(err.value)
    assert not any((tmp_path / "native").glob("bad-*"))
    with pytest.raises(SoftsegError, match="cannot read its source"):
        native.build_shared("gone", [tmp_path / "gone.c"], root=tmp_path)


def test_the_period_helper_is_built_from_its_c_file_into_the_cache(cc, tmp_path):
    """``fmu_period.c`` (package data, not a string in the module) built into ``$SOFTSEG_ACCEL_DIR/native``."""
    from softseg.design.simulation import fmu_instance

    # the file beside the module (the checkout's, or the installed package's copy of it in CI's venv)
    checkout = SRC / "softseg" / "design" / "simulation" / "fmu_period.c"
    assert fmu_instance.PERIOD_SOURCE.name == "fmu_period.c"
    assert fmu_instance.PERIOD_SOURCE.read_bytes() == checkout.read_bytes()
    assert "int softseg_period(const period_t *p, double t)" in fmu_instance.PERIOD_SOURCE.read_text()
    code = ("from softseg.design.simulation import fmu_instance as f; "
            "print(f._period_function() is not None)")
    env = {**os.environ, "PYTHONPATH": str(SRC), native.CACHE_DIR_ENV: str(tmp_path)}
    env.pop(native.PURE_PYTHON_ENV, None)
    for _ in range(2):   # the second process reuses the first one's build
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.strip() == "True", r.stderr
        assert [p.name.split("-")[0] for p in (tmp_path / "native").iterdir()] == ["softseg_period"]
    r = subprocess.run([sys.executable, "-c", code], env={**env, native.PURE_PYTHON_ENV: "1"},
                       capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stderr


def test_the_cache_folder_holding_only_the_helpers_loads_no_build(tmp_path):
    """The finder does not hash the sources for a cache folder that holds only ``native/``."""
    (tmp_path / "native").mkdir()
    code = "import softseg.accel as a; print(a.install_finder())"
    env = {**os.environ, "PYTHONPATH": str(SRC), native.CACHE_DIR_ENV: str(tmp_path)}
    env.pop(native.PURE_PYTHON_ENV, None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
