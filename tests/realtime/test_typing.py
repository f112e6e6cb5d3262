"""mypy's configuration (pyproject.toml [tool.mypy], run by .ci/run on src/softseg/realtime) catches what it is for.

The Pi's code is checked for None and int/float mix-ups: each case below is a small function that mypy, with the
project's configuration, must refuse (and a correct twin it must accept), so a weakened configuration fails here.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
api = pytest.importorskip("mypy.api", reason="mypy is in the test extra")

#: case -> (a mistake, its fix); each is the body of a module-level function named after the case
CASES = {
    "optional": ("def optional(x: int | None) -> int:\n    return x + 1\n",                       # strict_optional
                 "def optional(x: int | None) -> int:\n    return 0 if x is None else x + 1\n"),
    "float_for_int": ("def float_for_int(n: int) -> int:\n    return n / 2\n",
                      "def float_for_int(n: int) -> int:\n    return n // 2\n"),
    "assign_float": ("def assign_float() -> None:\n    n = 0\n    n = 2.5\n",
                     "def assign_float() -> None:\n    n = 0.0\n    n = 2.5\n"),
    "untyped_body": ("def untyped_body(x):\n    y: int = 'a'\n    return y\n",                    # check_untyped_defs
                     "def untyped_body(x):\n    y: int = 1\n    return y\n"),
    "return_any": ("def return_any(s: str) -> int:\n    return json.loads(s)\n",                   # warn_return_any
                   "def return_any(s: str) -> int:\n    return int(json.loads(s))\n"),
}


def _mypy(tmp_path: Path, which: int) -> tuple[int, dict[str, list[str]]]:
    """Run mypy on one module of every case's mistake (0) or fix (1): exit status, {case: its errors}."""
    lines, owner = ["import json", ""], {}
    for case, texts in CASES.items():
        for line in texts[which].splitlines():
            owner[len(lines) + 1] = case
            lines.append(line)
        lines.append("")
    mod = tmp_path / f"cases{which}.py"
    mod.write_text("\n".join(lines) + "\n")
    out, err, rc = api.run(["--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(tmp_path / "cache"),
                            str(mod)])
    errors: dict[str, list[str]] = {}
    for m in re.finditer(rf"{re.escape(mod.name)}:(\d+): error: (.*)", out):
        errors.setdefault(owner.get(int(m.group(1)), "?"), []).append(m.group(2))
    return rc, errors if out or not err else {"?": [err]}


def test_the_configuration_refuses_each_mistake_and_accepts_each_fix(tmp_path):
    rc, errors = _mypy(tmp_path, 0)
    assert rc == 1 and sorted(errors) == sorted(CASES), errors
    rc, errors = _mypy(tmp_path, 1)
    assert rc == 0 and errors == {}, errors
