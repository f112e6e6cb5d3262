"""Run code in a fresh interpreter where some packages cannot be imported (what a Pi has not)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"
#: What softseg.realtime must do without: it runs on the rig's Raspberry Pis.
PI_BLOCKED = frozenset({"fmpy", "scipy", "control", "matplotlib", "sympy", "libcosimpy"})
#: All softseg.realtime may load besides the standard library and softseg itself (the allowlist: what a Pi's
#: release venv holds).
PI_ALLOWED = frozenset({"numpy", "smbus2"})

_LOADED = """
import json as _json, sys as _sys
_new = {_m.split(".")[0] for _m in _sys.modules} - _BEFORE
print("LOADED " + _json.dumps(sorted(_m for _m in _new if _m not in _sys.stdlib_module_names
                                    and _m not in ("softseg", "__main__") and not _m.startswith("_"))))
"""

_PRELUDE = """
import importlib.abc, sys
BLOCKED = {blocked!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked on the Pi: {{name}}")
sys.meta_path.insert(0, Block())
"""
# after the code: nothing blocked got in, and the blocker really blocks
_POSTLUDE = """
assert not any(m.split(".")[0] in BLOCKED for m in sys.modules), sorted(sys.modules)
for _mod in BLOCKED:
    try:
        __import__(_mod)
    except ImportError:
        pass
    else:
        raise SystemExit(f"the blocker did not block {_mod}")
"""


def run_blocked(code: str, blocked=PI_BLOCKED) -> subprocess.CompletedProcess:
    """Run ``code`` with ``blocked`` top-level packages unimportable; softseg from this checkout first."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    program = _PRELUDE.format(blocked=set(blocked)) + code + _POSTLUDE
    return subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=env, timeout=120)


def loaded_packages(code: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    """Run ``code`` in a fresh interpreter (nothing blocked): the top-level non-stdlib packages it loaded.

    What the interpreter had loaded before ``code`` ran (site's own hooks) is not counted; nor are private
    top-level names (``_cffi_backend``-style extension helpers are their package's part)."""
    import json

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    program = "import sys as _s0\n_BEFORE = {_m.split('.')[0] for _m in _s0.modules}\n" + code + _LOADED
    r = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=env, timeout=120)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("LOADED ")), "LOADED null")
    return r, json.loads(line[len("LOADED "):]) or []
