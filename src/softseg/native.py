"""softseg's one native build: the C compiler, the pure-Python switch, the cache folder, shared objects.

Three things are compiled on a workstation, all through this module:

* the segment FMU's shared library (:mod:`softseg.plant_fmu.build`, which packs it into the ``.fmu`` and keeps
  its own build hash in the zip comment);
* the compiled controllers (:mod:`softseg.accel`: Cython's C of the ``.py`` files, one extension module each);
* the FMU period helper (``design/simulation/fmu_period.c``, loaded with ctypes by
  :mod:`softseg.design.simulation.fmu_instance`), built with :func:`build_shared` into :func:`cache_root`.

This module finds the C compiler (:func:`find_compiler`: ``$CC``, else cc, gcc or clang), reads the
pure-Python switch (:func:`pure_python`: ``SOFTSEG_PURE_PYTHON=1`` uses no compiled code at all), owns the cache
folder (:func:`cache_root`: ``$SOFTSEG_ACCEL_DIR``, else the user's cache folder), and compiles and links shared
objects (:func:`shared_command`, :func:`compile_shared`, and :func:`build_shared`, which keys its result by the
sources' content, the compiler and the flags, so an unchanged source is not rebuilt).  It is a shared module: it
imports the standard library and :mod:`softseg.errors` only (``import softseg`` imports it, on the Pi too, so
its module level does no work).  Why, and what each build is: docs/performance.md, "One native module".

Examples
--------
>>> from softseg import native
>>> native.shared_command("cc", ["a.c"], "a.so", cflags=["-O2"])
['cc', '-O2', '-fPIC', '-shared', 'a.c', '-o', 'a.so', '-lm']
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from softseg.errors import SoftsegError

__all__ = ["PURE_PYTHON_ENV", "CACHE_DIR_ENV", "LIBM", "SHARED_FLAGS", "pure_python", "cache_root",
           "find_compiler", "compiler_identity", "shared_command", "compile_shared", "build_shared",
           "shared_suffix"]

#: Set to 1 (or any value but "" and "0") to use no compiled code: the ``.py`` files and the plain-Python FMU
#: calls throughout.
PURE_PYTHON_ENV = "SOFTSEG_PURE_PYTHON"
#: The cache folder of every native build (the compiled controllers' builds, ``native/`` for the C helpers).
CACHE_DIR_ENV = "SOFTSEG_ACCEL_DIR"
#: Linked into every shared object (fmpy's CMake template forgets libm: a C host then fails on 'sin').
LIBM = ("-lm",)
#: What makes a shared object; added to the flags when they do not have it.
SHARED_FLAGS = ("-fPIC", "-shared")


def pure_python() -> bool:
    """True when ``$SOFTSEG_PURE_PYTHON`` asks for the plain-Python paths (no compiled code)."""
    return os.environ.get(PURE_PYTHON_ENV, "") not in ("", "0")


def cache_root() -> Path:
    """The cache folder of the native builds (``$SOFTSEG_ACCEL_DIR``, else ``~/.cache/softseg/accel``, under
    ``$XDG_CACHE_HOME`` when set)."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "softseg" / "accel"


def find_compiler() -> str:
    """The C compiler: ``$CC``, else cc, gcc or clang on PATH.

    Raises
    ------
    SoftsegError
        None found (the message names the ones looked for and how to install one).
    """
    import shutil

    candidates = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for c in candidates:
        found = shutil.which(c)
        if found:
            return found
    raise SoftsegError(
        f"no C compiler found (looked for {', '.join(candidates)}): install one "
        "(Debian / Raspberry Pi OS: apt-get install gcc) or set CC"
    )


def compiler_identity(cc: str) -> str:
    """The first line of ``cc --version`` (what a build hash records of the compiler)."""
    import subprocess

    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as exc:
        raise SoftsegError(f"C compiler {cc!r} does not run: {exc}") from None
    return out.stdout.splitlines()[0] if out.stdout else cc


def shared_suffix() -> str:
    """The file suffix of a shared object loaded with ctypes on this platform (``.so``, ``.dylib`` on macOS)."""
    return ".dylib" if sys.platform == "darwin" else ".so"


def shared_command(cc: str, sources: Sequence[str | os.PathLike], output: str | os.PathLike, *,
                   cflags: Sequence[str] = (), include_dirs: Sequence[str | os.PathLike] = (),
                   libs: Sequence[str] = LIBM) -> list[str]:
    """The one compile-and-link command of a shared object: ``cc flags -Idir... sources -o output libs``.

    :data:`SHARED_FLAGS` are appended to ``cflags`` when missing (the FMU's flags carry them in their place).
    """
    flags = [*cflags, *(f for f in SHARED_FLAGS if f not in cflags)]
    return [cc, *flags, *(f"-I{d}" for d in include_dirs), *map(str, sources), "-o", str(output), *libs]


def compile_shared(sources: Sequence[str | os.PathLike], output: str | os.PathLike, *, what: str,
                   cflags: Sequence[str] = (), include_dirs: Sequence[str | os.PathLike] = (),
                   libs: Sequence[str] = LIBM, cc: str | None = None, cwd: str | os.PathLike | None = None,
                   timeout: float | None = None, output_lines: int | None = 3) -> list[str]:
    """Compile and link ``sources`` into the shared object ``output`` (:func:`shared_command`); return the
    command.

    Relative names are taken from ``cwd`` (the FMU's build uses them: its binary then does not depend on a
    temporary path).

    Raises
    ------
    SoftsegError
        No compiler, or it failed: "compiling <what> failed (<command>): <its first ``output_lines`` lines>"
        (all of them with ``output_lines=None``).
    """
    import subprocess

    cmd = shared_command(cc or find_compiler(), sources, output, cflags=cflags, include_dirs=include_dirs, libs=libs)
    try:
        proc = subprocess.run(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              timeout=timeout)
    except (OSError, subprocess.SubprocessError) as exc:
        raise SoftsegError(f"compiling {what} failed ({' '.join(cmd)}): {exc}") from None
    if proc.returncode != 0:
        lines = proc.stdout.strip().splitlines()
        raise SoftsegError(f"compiling {what} failed ({' '.join(cmd)}): "
                           f"{' | '.join(lines[:output_lines] if output_lines is not None else lines)}")
    return cmd


def build_shared(name: str, sources: Sequence[str | os.PathLike], *, cflags: Sequence[str] = (),
                 libs: Sequence[str] = LIBM, root: str | os.PathLike | None = None,
                 timeout: float | None = 120) -> Path:
    """The shared object ``name`` built from ``sources`` (C files) into ``<root>/native/`` (default
    :func:`cache_root`), reused while its key matches: the sources' names and bytes, the compiler, the flags and
    the libraries (``<name>-<key><suffix>``).

    The object is compiled in a temporary folder beside it and renamed into place: concurrent processes (the
    sweep's workers) each build, one file wins, none is ever seen half-written; a loaded object is never
    overwritten (another key is another name).

    Raises
    ------
    SoftsegError
        No compiler, a source cannot be read, or the compilation failed.
    """
    import shutil
    import tempfile

    cc = find_compiler()
    paths = [Path(s) for s in sources]
    h = hashlib.sha256()
    try:
        for p in paths:
            h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    except OSError as exc:
        raise SoftsegError(f"building {name}: cannot read its source ({exc})") from None
    h.update("\0".join([cc, *cflags, *SHARED_FLAGS, *libs]).encode())
    folder = (Path(root) if root is not None else cache_root()) / "native"
    out = folder / f"{name}-{h.hexdigest()[:16]}{shared_suffix()}"
    if out.is_file():
        return out
    folder.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=folder))
    try:
        partial = work / out.name
        compile_shared(paths, partial, what=name, cflags=cflags, libs=libs, cc=cc, timeout=timeout)
        os.replace(partial, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out
