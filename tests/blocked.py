"""Run code in a fresh interpreter where some packages cannot be imported (what a Pi has not)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
#: What softseg.realtime must do without: it runs on the rig's Raspberry Pis.
PI_BLOCKED = frozenset({"fmpy", "scipy", "control", "matplotlib", "sympy", "libcosimpy"})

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
