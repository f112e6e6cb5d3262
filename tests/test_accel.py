"""The compiled controllers' hot path (softseg.accel) against the plain-Python source: the same bits.

The compiled extension is the build of the current sources in the cache folder when there is one, else it is
built now into a temporary folder (Cython and a C compiler, about 15 s); without Cython these tests skip and
say so.  The reference is the ``.py`` file itself, loaded under another name, and the closed loop run with
``SOFTSEG_PURE_PYTHON=1`` in a separate interpreter.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from softseg import accel
from softseg.plant_fmu import Parameters

SRC = Path(__file__).resolve().parents[1] / "src"
MODULE = "softseg.plant_fmu.generated.segment_math"


@pytest.fixture(scope="session")
def accel_root(tmp_path_factory):
    """A cache folder holding a build of the current sources (the user's one, or one built now)."""
    if accel.compiled_modules():
        return accel.accel_root()
    try:
        import Cython  # noqa: F401
    except ImportError:
        pytest.skip("Cython is not installed (pip install cython): the compiled path is not tested here")
    root = tmp_path_factory.mktemp("accel")
    accel.build(root)
    return root


def _load_extension(root: Path):
    path = accel.compiled_modules(root)[MODULE]
    loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
    spec = importlib.util.spec_from_file_location(MODULE, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _load_source():
    path = SRC / "softseg" / "plant_fmu" / "generated" / "segment_math.py"
    spec = importlib.util.spec_from_file_location("segment_math_plain_source", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _bits(x):
    """A result as comparable bits: floats by their IEEE encoding (every NaN alike), tuples elementwise."""
    if isinstance(x, tuple):
        return tuple(_bits(v) for v in x)
    if isinstance(x, float):
        return "nan" if math.isnan(x) else struct.pack("<d", x)
    return x


def test_every_model_function_gives_the_same_bits_compiled(accel_root):
    compiled, plain = _load_extension(Path(accel_root)), _load_source()
    assert compiled.__file__.endswith(importlib.machinery.EXTENSION_SUFFIXES[0])
    assert not plain.__file__.endswith(".so")
    rng = np.random.default_rng(19)
    P0 = Parameters()
    plants = [P0] + [P0.replace(k=P0.k * s, d=P0.d * s, alpha=P0.alpha * (2 - s), psi=float(psi), obstacle_deg=8.0)
                     for s, psi in zip(rng.uniform(0.5, 1.5, 4), rng.uniform(0, 2 * math.pi, 4))]
    for name in plain.__all__:
        f_plain, f_comp = getattr(plain, name), getattr(compiled, name)
        n_args = f_plain.__code__.co_argcount - 1      # the last argument is P
        checked = 0
        for P in plants:
            # angles and rates around the working range, a few large ones, exact zeros (the series branches)
            args = rng.normal(0.0, 0.5, size=(150, n_args))
            args[:10] = 0.0
            args[10:20] *= 1e-4
            for row in args.tolist():
                if name == "contact":
                    row[2] = float(row[2] > 0)            # obstacle_present is 0 or 1
                assert _bits(f_comp(*row, P)) == _bits(f_plain(*row, P)), (name, row)
                checked += 1
        assert checked == len(plants) * 150


CLOSED_LOOP = r"""
import json, sys
import numpy as np
from softseg import accel
from softseg.design.cosim import CoSimulation, TABLE_RUNS, TRACE_COLUMNS
from softseg.design.scenario import load_scenario
sim = CoSimulation(sys.argv[1])
out = {"status": accel.status()["modules"]}
for name in ("free", "object"):
    sc = load_scenario(name)
    for label, controller, observer in TABLE_RUNS:
        r = sim.run(controller, sc, observer_input=observer)
        out[f"{label}/{name}"] = {c: (r.trace[c].tolist() if c == "mode" else r.trace[c].view(np.int64).tolist())
                                  for c in TRACE_COLUMNS}
sim.close()
json.dump(out, open(sys.argv[2], "w"))
"""


def _closed_loop(fmu, out: Path, env: dict) -> dict:
    script = out.with_suffix(".py")
    script.write_text(CLOSED_LOOP)
    r = subprocess.run([sys.executable, str(script), str(fmu), str(out)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def test_default_scenarios_same_trace_compiled_and_pure(accel_root, fmu2, tmp_path):
    """Table 2's eight runs (every controller on free and object): every trace column, to the bit."""
    env = {**os.environ, "PYTHONPATH": str(SRC), accel.ACCEL_DIR_ENV: str(accel_root)}
    env.pop(accel.PURE_PYTHON_ENV, None)
    compiled = _closed_loop(fmu2, tmp_path / "compiled.json", env)
    pure = _closed_loop(fmu2, tmp_path / "pure.json", {**env, accel.PURE_PYTHON_ENV: "1"})
    assert compiled.pop("status") == {MODULE: "compiled"}
    assert pure.pop("status") == {MODULE: "pure"}
    assert sorted(compiled) == sorted(pure) and len(pure) == 8
    for run in pure:
        for c, values in pure[run].items():
            assert compiled[run][c] == values, (run, c)


def _status(env: dict) -> dict:
    code = "import json, softseg.plant_fmu.generated.segment_math, softseg.accel as a; print(json.dumps(a.status()))"
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_pure_python_is_forced_by_the_environment(accel_root):
    env = {**os.environ, "PYTHONPATH": str(SRC), accel.ACCEL_DIR_ENV: str(accel_root)}
    env.pop(accel.PURE_PYTHON_ENV, None)
    assert _status(env)["modules"][MODULE] == "compiled"
    forced = _status({**env, accel.PURE_PYTHON_ENV: "1"})
    assert forced["modules"][MODULE] == "pure" and forced["pure_python_forced"] and forced["built"]


def test_without_a_build_the_source_is_imported(tmp_path):
    """An empty cache folder (and a stale build: another key) loads the .py files: what the Pi does."""
    stale = tmp_path / "cpython-0-0000000000000000"
    stale.mkdir()
    (stale / (MODULE + importlib.machinery.EXTENSION_SUFFIXES[0])).write_bytes(b"not an extension")
    env = {**os.environ, "PYTHONPATH": str(SRC), accel.ACCEL_DIR_ENV: str(tmp_path)}
    env.pop(accel.PURE_PYTHON_ENV, None)
    st = _status(env)
    assert st["modules"][MODULE] == "pure" and not st["built"]


def test_build_refuses_a_module_outside_the_hot_path(tmp_path):
    from softseg.errors import SoftsegError

    try:
        import Cython  # noqa: F401
    except ImportError:
        pytest.skip("Cython is not installed: build() stops at that first")
    with pytest.raises(SoftsegError, match="cannot compile softseg.design.cosim"):
        accel.build(tmp_path, modules=("softseg.design.cosim",))
