"""The Pi's controller source, compiled on the workstation (Cython), used automatically when built.

The controllers, allocation, sensing, reference and scalar segment model stay plain Python (what the Pis
run), as does the co-simulation's master loop (``design.simulation.closed_loop``); on a workstation :func:`build`
compiles the files of :data:`MODULES` with Cython into a cache folder (``$SOFTSEG_ACCEL_DIR``, else the user
cache: :func:`softseg.native.cache_root`, whose compiler and shared-object build it uses), and a finder
installed at ``import softseg`` loads them in place of the ``.py`` when the build matches the sources and the
interpreter.  The ``.py`` files are compiled as they are; the ``.pxd`` files beside them (which the Pi's
interpreter ignores) declare the classes as extension types with C double attributes and the helpers as C
functions.  ``SOFTSEG_PURE_PYTHON=1`` forces the plain path (:func:`softseg.native.pure_python`).
:func:`running_compiled` (and :func:`describe`, its text) says which path this process runs, for a command to
print.
Why Cython, what is compiled and how both paths stay bit-identical: docs/performance.md, "The controllers' hot
path compiled on the workstation".

Examples
--------
>>> from softseg import accel
>>> accel.MODULES[0]
'softseg.plant_fmu.generated.segment_math'
>>> accel.status()["modules"]["softseg.realtime.controllers"] in ("compiled", "pure")
True
>>> accel.describe().startswith(("compiled", "pure Python"))
True
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import sysconfig
from pathlib import Path

from softseg import native
from softseg.errors import SoftsegError

__all__ = ["MODULES", "CANDIDATES", "PURE_PYTHON_ENV", "ACCEL_DIR_ENV", "accel_root", "build_dir", "build", "status",
           "compiled_modules", "install_finder", "running_compiled", "describe"]

#: The modules compiled, built and loaded together: the controllers and sensing call the model's and the
#: allocation's C functions directly (their ``.pxd`` files cimport those modules), the co-simulation's master
#: loop the estimator's.
MODULES = ("softseg.plant_fmu.generated.segment_math", "softseg.realtime.allocation", "softseg.realtime.sensing",
           "softseg.realtime.reference", "softseg.realtime.controllers", "softseg.design.simulation.closed_loop")
#: Modules not compiled whose ``.pxd`` a compiled one cimports (C declarations only: the master loop calls the
#: FMU period helper through them); part of the build's key.
DECLARATIONS = ("softseg.design.simulation.fmu_instance",)
#: Modules that compile (``build(modules=MODULES + CANDIDATES)``) but are not loaded, for measuring one that
#: would run slower compiled than interpreted (docs/performance.md); none at present.
CANDIDATES: tuple[str, ...] = ()
#: Cython directives per module.  The realtime modules' types are their ``.pxd`` declarations only: their
#: ``float`` annotations (for the reader and mypy) must not make C doubles of arguments that the ``.py`` checks
#: itself (``PressureAllocator(p_max_psi=None)`` is a ValueError, not Cython's TypeError).  The model's
#: generated ``float`` annotations are its typing (docs/performance.md).
DIRECTIVES = {m: ("annotation_typing=False",) for m in MODULES
              if m.startswith(("softseg.realtime.", "softseg.design."))}
PURE_PYTHON_ENV = native.PURE_PYTHON_ENV
ACCEL_DIR_ENV = native.CACHE_DIR_ENV
#: Extra C flags (:func:`softseg.native.compile_shared` adds ``-fPIC -shared`` and links libm): no fused
#: multiply-add contraction (each float operation rounded on its own, as in CPython), and pow() called, not
#: folded into x * x (CPython calls the C library's pow for x ** 2).
CFLAGS = ("-O2", "-ffp-contract=off", "-fno-builtin-pow", "-fno-strict-aliasing")

_PACKAGE = Path(__file__).resolve().parent
_SUFFIX = importlib.machinery.EXTENSION_SUFFIXES[0]


def _pure() -> bool:
    return native.pure_python()


def _source(module: str) -> Path:
    return _PACKAGE.joinpath(*module.split(".")[1:]).with_suffix(".py")


def accel_root() -> Path:
    """The cache folder of the builds (``$SOFTSEG_ACCEL_DIR``, else the user's cache folder):
    :func:`softseg.native.cache_root`."""
    return native.cache_root()


def _tag() -> str:
    return sysconfig.get_config_var("SOABI") or "py"


def _declarations(module: str) -> bytes:
    """The Cython declarations beside a module's ``.py`` (its ``.pxd``: the types), empty when it has none."""
    pxd = _source(module).with_suffix(".pxd")
    return pxd.read_bytes() if pxd.is_file() else b""


def _key(modules=MODULES) -> str:
    h = hashlib.sha256()
    for m in modules:
        h.update(m.encode() + b"\0" + _source(m).read_bytes() + b"\0" + _declarations(m) + b"\0")
    for m in DECLARATIONS:
        h.update(m.encode() + b"\0" + _declarations(m) + b"\0")
    flags = " ".join([*CFLAGS, *native.SHARED_FLAGS, *native.LIBM])
    h.update(_SUFFIX.encode() + b"\0" + flags.encode() + b"\0" + repr(sorted(DIRECTIVES.items())).encode())
    return h.hexdigest()[:16]


def build_dir(root: str | os.PathLike | None = None, modules=MODULES) -> Path:
    """The folder, under ``root`` (default :func:`accel_root`), of the build of ``modules`` that matches the
    current sources and interpreter (it may not exist)."""
    return (Path(root) if root is not None else accel_root()) / f"{_tag()}-{_key(modules)}"


def _extension(folder: Path, module: str) -> Path:
    return folder / (module + _SUFFIX)


def compiled_modules(root: str | os.PathLike | None = None) -> dict[str, Path]:
    """{module: extension path} of the current build (empty when there is none)."""
    try:
        folder = build_dir(root)
    except OSError:        # a source file cannot be read (an unusual install): no build matches
        return {}
    if not folder.is_dir():
        return {}
    found = {m: _extension(folder, m) for m in MODULES}
    return found if all(p.is_file() for p in found.values()) else {}


class _Finder(importlib.abc.MetaPathFinder):
    """Loads the compiled extension of a module of :data:`MODULES` in place of its ``.py``."""

    def __init__(self, extensions: dict[str, Path]):
        self.extensions = extensions

    def find_spec(self, name, path=None, target=None):
        ext = self.extensions.get(name)
        if ext is None:
            return None
        loader = importlib.machinery.ExtensionFileLoader(name, str(ext))
        return importlib.util.spec_from_file_location(name, str(ext), loader=loader)


def install_finder() -> bool:
    """Install the finder when a matching build exists and pure Python is not asked; True if installed.

    Called by ``import softseg``; modules already imported are not replaced.
    """
    if _pure() or any(isinstance(f, _Finder) for f in sys.meta_path):
        return False
    root = accel_root()
    if not root.is_dir():    # the Pi, and every machine without a build: no hashing, nothing to do
        return False
    prefix = _tag() + "-"
    try:                     # the folder holds only the C helpers (softseg.native), or another Python's builds
        if not any(p.name.startswith(prefix) for p in root.iterdir()):
            return False
    except OSError:
        return False
    found = compiled_modules()
    if not found:
        return False
    sys.meta_path.insert(0, _Finder(found))
    return True


def status() -> dict:
    """What is in use: ``{"build_dir", "built", "pure_python_forced", "modules": {name: "compiled"|"pure"}}``.

    A module not yet imported is reported as what its import would give.
    """
    found = compiled_modules()
    finder = any(isinstance(f, _Finder) for f in sys.meta_path)
    modules = {}
    for m in MODULES:
        mod = sys.modules.get(m)
        if mod is not None:
            modules[m] = "compiled" if str(getattr(mod, "__file__", "")).endswith(_SUFFIX) else "pure"
        else:
            modules[m] = "compiled" if (finder and m in found) else "pure"
    return {"build_dir": str(build_dir()), "built": bool(found), "pure_python_forced": _pure(), "modules": modules}


def build(root: str | os.PathLike | None = None, *, modules=MODULES, quiet: bool = True) -> Path:
    """Compile ``modules`` (default :data:`MODULES`) with Cython into :func:`build_dir` under ``root``; return
    the folder (only a build of :data:`MODULES` is loaded by ``import softseg``).

    The ``.py`` files are compiled as they are (Cython's pure-Python mode, language level 3).  The
    result is used from the next ``import softseg`` on (not by modules already imported).

    Raises
    ------
    SoftsegError
        Cython is not installed, no C compiler, or the compilation failed (its output in the message).
    """
    import shutil
    import subprocess
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    if importlib.util.find_spec("Cython") is None:   # run as `python -m cython` below: not imported here
        raise SoftsegError("building the compiled controllers needs Cython: pip install cython")
    cc = native.find_compiler()
    modules = tuple(modules)
    unknown = [m for m in modules if m not in MODULES + CANDIDATES]
    if unknown:
        raise SoftsegError(f"softseg.accel.build: cannot compile {', '.join(unknown)} (only "
                           f"{', '.join(MODULES + CANDIDATES)})")
    out = build_dir(root, modules)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="softseg-accel-", dir=out.parent))
    try:
        cythons = []
        for m in modules:   # in parallel: a module's translation reads the .pxd files it cimports, not their C
            # -I: where the .pxd files of the modules a .pxd cimports are (their C functions called directly)
            directives = [a for d in DIRECTIVES.get(m, ()) for a in ("-X", d)]
            cmd = [sys.executable, "-m", "cython", "-3", *directives, "-I", str(_PACKAGE.parent), "--module-name", m,
                   "-o", str(work / f"{m}.c"), str(_source(m))]
            cythons.append((m, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)))
        outputs = [(m, p, p.communicate()[0]) for m, p in cythons]   # every one waited for
        for m, p, text in outputs:
            if p.returncode != 0:
                raise SoftsegError(f"cython {m} failed: {text.strip()}")
        include = sysconfig.get_paths()["include"]

        def compile_one(m: str) -> None:
            native.compile_shared([work / f"{m}.c"], work / (m + _SUFFIX), what=m, cflags=CFLAGS,
                                  include_dirs=(include,), cc=cc, output_lines=None)

        with ThreadPoolExecutor(max_workers=len(modules) or 1) as pool:   # the C compilations are independent
            for f in [pool.submit(compile_one, m) for m in modules]:
                f.result()
        final = work / "final"
        final.mkdir()
        for m in modules:
            os.replace(work / (m + _SUFFIX), _extension(final, m))
        if out.exists():
            shutil.rmtree(out)
        os.replace(final, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if not quiet:
        print(f"built {', '.join(modules)} into {out}")
    return out


def running_compiled() -> tuple[bool, str]:
    """Whether this process runs the compiled controllers, and one line saying so, for a command to print.

    ``(True, "compiled (6 modules)")`` when every module of :data:`MODULES` is (or, not yet imported, will be)
    the build's; else False with why: ``"pure Python (SOFTSEG_PURE_PYTHON=1)"`` (forced),
    ``"pure Python (not built: softseg accel build)"`` (no build of the current sources and interpreter),
    ``"pure Python (built after import softseg: the next run uses it)"`` (the finder was not installed), or
    ``"compiled (3 of 6 modules)"`` when some were imported before the finder (a mix, still False).  The FMU
    period helper (softseg.native) is not counted: it is used whenever a compiler is there.

    Examples
    --------
    >>> from softseg import accel
    >>> compiled, text = accel.running_compiled()
    >>> compiled == text.startswith("compiled (6 modules)")
    True
    """
    st = status()
    n = sum(v == "compiled" for v in st["modules"].values())
    total = len(MODULES)
    if n == total:
        return True, f"compiled ({total} modules)"
    if n:
        return False, f"compiled ({n} of {total} modules)"
    if st["pure_python_forced"]:
        return False, f"pure Python ({PURE_PYTHON_ENV}=1)"
    if not st["built"]:
        return False, "pure Python (not built: softseg accel build)"
    return False, "pure Python (built after import softseg: the next run uses it)"


def describe() -> str:
    """The text of :func:`running_compiled`: ``"compiled (6 modules)"``, ``"pure Python (SOFTSEG_PURE_PYTHON=1)"``,
    ``"pure Python (not built: softseg accel build)"``, ..."""
    return running_compiled()[1]
