"""Every module's Examples run as doctests (the style guide's rule), in an empty working directory so that an
example cannot write into the checkout unnoticed.  Before this test, only the modules with their own doctest
test were checked, and one stale example (a packet size) went unseen."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import softseg

MODULES = sorted(m.name for m in pkgutil.walk_packages(softseg.__path__, "softseg.")
                 if ".generated" not in m.name and not m.name.endswith("__main__"))


@pytest.fixture
def empty_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("name", MODULES)
def test_module_examples_run(name, empty_cwd):
    module = importlib.import_module(name)
    failures, tried = doctest.testmod(module, optionflags=doctest.ELLIPSIS, report=False)
    assert failures == 0, f"{name}: {failures} of {tried} examples failed (python -m doctest -v on the file)"
    if "Examples\n--------" in (module.__doc__ or ""):
        assert tried > 0, f"{name}: its docstring has an Examples section that runs nothing"
    assert list(empty_cwd.iterdir()) == [], f"{name}: its examples wrote into the working directory"
