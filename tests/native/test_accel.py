"""The compiled controllers' hot path (softseg.accel) against the plain-Python source: the same bits.

The compiled extensions are the build of the current sources in the cache folder when there is one, else they
are built now into a temporary folder (Cython and a C compiler, about 40 s); without Cython these tests skip and
say so.  The reference is the ``.py`` file itself (the model's functions: loaded under another name), and the
same calls or closed loop run with ``SOFTSEG_PURE_PYTHON=1`` in a separate interpreter (the allocation, the
sensing, the reference and the controllers, whose compiled forms load together).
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

SRC = Path(__file__).resolve().parents[2] / "src"
MODULE = "softseg.plant_fmu.generated.segment_math"
COMPILED = {m: "compiled" for m in accel.MODULES}
PURE = {m: "pure" for m in accel.MODULES}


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
import dataclasses, json, sys
import numpy as np
from softseg import accel
from softseg.design.simulation.cosim import TABLE_RUNS, CoSimulation
from softseg.realtime.columns import TRACE_COLUMNS
from softseg.design.simulation.scenario import load_scenario
sim = CoSimulation(sys.argv[1])
out = {"status": accel.status()["modules"]}
runs = [(f"{label}/{name}", controller, load_scenario(name), observer)
        for name in ("free", "object") for label, controller, observer in TABLE_RUNS]
ob = load_scenario("object")
# the master loop's other paths: the FMU refusing a step (a diverged run cut there), no fractional latency
# (a plate of 1e6 N/m, undamped: its contact is beyond the FMU's RK4 substep, which it refuses)
runs += [("refused", "smcwndos", dataclasses.replace(ob, obstacle=dataclasses.replace(ob.obstacle, stiffness_n_m=1e6,
                                                                                   damping_n_s_m=0.0)),
          None),
         ("no latency", "smcwndos", dataclasses.replace(ob, sensor=dataclasses.replace(ob.sensor, latency_s=0.0)),
          None)]
for key, controller, sc, observer in runs:
    r = sim.run(controller, sc, observer_input=observer)
    out[key] = {c: (r.trace[c].tolist() if c == "mode" else r.trace[c].view(np.int64).tolist())
                for c in TRACE_COLUMNS}
    out[key]["metrics"] = repr(sorted((k, v) for k, v in r.metrics.items() if k != "wall_time_s"))
sim.close()
json.dump(out, open(sys.argv[2], "w"))
"""


def _compiled_and_pure(code: str, args: list, folder: Path, accel_root) -> tuple[dict, dict]:
    """``code`` run as a script with ``args`` and its output file, compiled then ``SOFTSEG_PURE_PYTHON=1``,
    in fresh interpreters: the two JSON outputs, each with its ``status`` checked and removed."""
    env = {**os.environ, "PYTHONPATH": str(SRC), accel.ACCEL_DIR_ENV: str(accel_root)}
    env.pop(accel.PURE_PYTHON_ENV, None)
    script = folder / "script.py"
    script.write_text(code)
    got = {}
    for name, extra in (("compiled", {}), ("pure", {accel.PURE_PYTHON_ENV: "1"})):
        out = folder / f"{name}.json"
        r = subprocess.run([sys.executable, str(script), *map(str, args), str(out)], env={**env, **extra},
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        got[name] = json.loads(out.read_text())
    assert got["compiled"].pop("status") == COMPILED
    assert got["pure"].pop("status") == PURE
    return got["compiled"], got["pure"]


def test_default_scenarios_same_trace_compiled_and_pure(accel_root, fmu2, tmp_path):
    """Table 2's eight runs (every controller on free and object), a run the FMU refuses and one without
    fractional latency: every trace column to the bit, the metrics and the reason of the refusal."""
    compiled, pure = _compiled_and_pure(CLOSED_LOOP, [fmu2], tmp_path, accel_root)
    assert sorted(compiled) == sorted(pure) and len(pure) == 10
    assert "the FMU refused the step at t = " in pure["refused"]["metrics"]
    for run in pure:
        for c, values in pure[run].items():
            assert compiled[run][c] == values, (run, c)


CALLS = r"""
# the realtime modules' entry points on many inputs, every result as bits: run compiled and pure, compared
import json, math, struct, sys
import numpy as np
from softseg import accel
from softseg.plant_fmu import Parameters
from softseg.plant_fmu.generated import segment_math as S
from softseg.realtime.allocation import PressureAllocator
from softseg.realtime.controllers import COMPLIANT, NORMAL, RECOVERY, make_controller
from softseg.realtime.gains import Gains
from softseg.realtime.reference import trapezoid, trapezoid_deg
from softseg.realtime.sensing import ThetaEstimator

def bits(x):
    if isinstance(x, (tuple, list)):
        return [type(x).__name__, [bits(v) for v in x]]
    if isinstance(x, float):
        return ["f", struct.pack("<d", x).hex()]
    return [type(x).__name__, x]

def attempt(f, *args):
    try:
        return bits(f(*args))
    except Exception as e:  # the same exception type on both paths (Cython words a ZeroDivisionError its own way)
        return ["raised", type(e).__name__]

rng = np.random.default_rng(19)
out = {"status": accel.status()["modules"]}
P0 = Parameters()
plants = [P0] + [P0.replace(k=P0.k * s, alpha=P0.alpha * (2 - s), psi=float(psi))
                 for s, psi in zip(rng.uniform(0.5, 1.5, 3), rng.uniform(0, 2 * math.pi, 3))]
special = [0.0, -0.0, 1e-300, -1e-300, 1e300, math.inf, -math.inf, math.nan]

rows = [S.actuation_row(P) for P in plants] + [(-0.5, -0.5, 1.0), (1.0, -1.0, 0.0), (0.5, 0.5, -1.0)]
res = []
for row in rows:
    for pre, pmax in ((1.0, 25.0), (0.0, 25.0), (3.0, 4.0)):
        a = PressureAllocator(row, p_pre_psi=pre, p_max_psi=pmax)
        us = rng.normal(0.0, 15.0, 300).tolist() + rng.normal(0.0, 1e-6, 20).tolist() + special
        us += [a.u_max, a.u_min, a.u_max_floor, a.u_min_floor, 3, np.float64(2.5)]
        res += [attempt(a.allocate, u) for u in us]
out["allocate"] = res

res = []
for P in plants:
    est = ThetaEstimator(P, 120.0, 12.0)
    for th in rng.normal(0.0, 0.3, 300).tolist() + special:
        x, y, z = S.tip_position(th, P) if math.isfinite(th) else (th, th, th)
        res.append(attempt(est.update, x, y, z))
out["update"] = res

res = []
for row in rng.normal(0.0, 5.0, (400, 6)).tolist() + [[t, 0.0, 15.0, 1.0, 2.0, 15.0] for t in special]:
    t, start, peak, rate, t_start, hold = row
    res.append(attempt(trapezoid_deg, t, start, peak, abs(rate), t_start, abs(hold)))
    res.append(attempt(trapezoid_deg, t, start, start, 0.0, t_start, hold))   # a zero rate: ZeroDivisionError
    res.append(attempt(trapezoid(start, peak, abs(rate) + 0.1, t_start, abs(hold)), t))
out["reference"] = res

for name in ("smc", "smcndo", "smcwndos"):
    for obs in (None, "applied"):
        if name == "smc" and obs:
            continue
        ctrl = make_controller(name, P0, Gains(), observer_input=obs)
        res = []
        for k in range(1500):
            t = k / 120.0
            if name == "smcwndos" and k % 100 == 0:   # every mode, from set states (as realtime/test_controllers.py)
                ctrl.mode = (NORMAL, COMPLIANT, RECOVERY)[(k // 100) % 3]
                ctrl.direction, ctrl.anchor, ctrl.t_anchor = (1.0, -1.0)[(k // 300) % 2], 0.05, t - 0.5
                ctrl.t_switch, ctrl.w_one = t - 1.0, float(rng.normal(0.0, 2.0))   # the mismatch model's offset
            th, thd = float(rng.normal(0.1, 0.1)), float(rng.normal(0.0, 0.5))
            ref = tuple(rng.normal(0.1, 0.1, 3).tolist())
            if k % 50 == 7:
                th = special[(k // 50) % len(special)]
            res.append(attempt(ctrl.step, t, th, thd, ref))
            res.append(bits([ctrl.z if name != "smc" else 0.0, getattr(ctrl, "mode", "")]
                            + [getattr(ctrl, a, 0.0) for a in ("w_theta", "w_rate", "w_one", "c00", "c01", "c12",
                                                               "anchor")]))
        out[f"{name}/{obs}"] = res
json.dump(out, open(sys.argv[1], "w"))
"""


def test_realtime_calls_same_bits_compiled_and_pure(accel_root, tmp_path):
    """Allocation, sensing, reference and every controller (every mode) on many inputs: the same bits."""
    compiled, pure = _compiled_and_pure(CALLS, [], tmp_path, accel_root)
    assert sorted(compiled) == sorted(pure) and len(pure) == 8
    for key in pure:
        assert len(compiled[key]) == len(pure[key]) > 300
        for i, (c, p) in enumerate(zip(compiled[key], pure[key])):
            assert c == p, (key, i)
    assert any(r[0] == "raised" for r in pure["allocate"]) and any(r[0] == "raised" for r in pure["reference"])


def _status(env: dict) -> dict:
    """accel.status() in a fresh interpreter, with ``running`` (accel.running_compiled()) added."""
    code = ("import json, softseg.realtime.controllers, softseg.realtime.sensing, softseg.realtime.reference, "
            "softseg.accel as a; print(json.dumps({**a.status(), 'running': a.running_compiled()}))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_pure_python_is_forced_by_the_environment(accel_root):
    env = {**os.environ, "PYTHONPATH": str(SRC), accel.ACCEL_DIR_ENV: str(accel_root)}
    env.pop(accel.PURE_PYTHON_ENV, None)
    compiled = _status(env)
    assert compiled["modules"] == COMPILED and compiled["running"] == [True, f"compiled ({len(accel.MODULES)} modules)"]
    forced = _status({**env, accel.PURE_PYTHON_ENV: "1"})
    assert forced["modules"] == PURE and forced["pure_python_forced"] and forced["built"]
    assert forced["running"] == [False, "pure Python (SOFTSEG_PURE_PYTHON=1)"]


def test_without_a_build_the_source_is_imported(tmp_path):
    """An empty cache folder (and a stale build: another key) loads the .py files: what the Pi does."""
    stale = tmp_path / "cpython-0-0000000000000000"
    stale.mkdir()
    (stale / (MODULE + importlib.machinery.EXTENSION_SUFFIXES[0])).write_bytes(b"not an extension")
    env = {**os.environ, "PYTHONPATH": str(SRC), accel.ACCEL_DIR_ENV: str(tmp_path)}
    env.pop(accel.PURE_PYTHON_ENV, None)
    st = _status(env)
    assert st["modules"] == PURE and not st["built"]
    assert st["running"] == [False, "pure Python (not built: softseg accel build)"]


def test_a_build_made_after_import_is_reported_for_the_next_run(monkeypatch):
    """The finder is installed at ``import softseg``: a build that appears later is used from the next run."""
    if any(accel.status()["modules"][m] == "compiled" for m in accel.MODULES if m in sys.modules):
        pytest.skip("this process runs compiled modules")
    monkeypatch.delenv(accel.PURE_PYTHON_ENV, raising=False)
    monkeypatch.setattr(accel, "compiled_modules", lambda root=None: {m: Path("x") for m in accel.MODULES})
    monkeypatch.setattr(sys, "meta_path", [f for f in sys.meta_path if type(f).__name__ != "_Finder"])
    assert accel.running_compiled() == (False, "pure Python (built after import softseg: the next run uses it)")
    assert accel.describe() == accel.running_compiled()[1]


def test_build_refuses_a_module_outside_the_hot_path(tmp_path):
    from softseg.errors import SoftsegError

    try:
        import Cython  # noqa: F401
    except ImportError:
        pytest.skip("Cython is not installed: build() stops at that first")
    with pytest.raises(SoftsegError, match="cannot compile softseg.design.simulation.cosim"):
        accel.build(tmp_path, modules=("softseg.design.simulation.cosim",))
