"""Build the segment FMU from its C sources (FMI 2.0 default, 3.0 on request).

One FMU supports Model Exchange and Co-Simulation.  It carries the host
binary and its sources (so that users elsewhere can recompile it), depends on
libc and libm only, and needs no Python at run time.  A rebuild is skipped
when the sources, the compiler and the flags have not changed: the build's
hash is kept in the zip comment.

Examples
--------
>>> from softseg.plant_fmu.build import build_fmu
>>> result = build_fmu("out/segment.fmu")          # doctest: +SKIP
>>> result.path, result.rebuilt                     # doctest: +SKIP
(PosixPath('out/segment.fmu'), True)
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import stat
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from softseg import native
from softseg.errors import SoftsegError
from softseg.files import check_output_file, file_sha256, write_atomic
from softseg.plant_fmu.model_description import MODEL_IDENTIFIER, build_description, model_description

__all__ = ["BuildResult", "build_fmu", "default_fmu_path", "fmu_cache_dir", "find_compiler", "binary_platform",
           "resolve_fmu", "fmu_file", "C_DIR"]

C_DIR = Path(__file__).resolve().parent / "c"
# paths relative to c/ (and to the FMU's sources/, which mirrors it): the generated ones in generated/
COMMON_SOURCES = ("fmu_glue.c", "model.c", "generated/model_config.c", "generated/segment_equations.c")
VERSION_SOURCES = {2: "fmi2_functions.c", 3: "fmi3_functions.c"}
HEADERS = ("fmu_glue.h", "model.h", "generated/model_config.h", "generated/segment_equations.h")
FMI_HEADERS = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
# -fno-math-errno lets the compiler share repeated sin/cos calls; visibility keeps
# everything but the FMI API out of the dynamic symbol table.
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", "-fno-math-errno")
LIBS = native.LIBM  # fmpy's CMake template forgets libm: a C host then fails on 'sin'
_HASH_PREFIX = b"softseg-build-sha256="
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed timestamps: same inputs, same bytes


@dataclass(frozen=True)
class BuildResult:
    """Where the FMU is, whether it was rebuilt, and its identity."""

    path: Path
    rebuilt: bool
    build_hash: str
    sha256: str
    fmi_version: int

    def to_text(self) -> str:
        """One line: where the FMU is, whether it was built, its SHA-256 (also ``str(result)``)."""
        state = "built" if self.rebuilt else "up to date (sources unchanged)"
        return f"{self.path}: FMI {self.fmi_version}.0 ME+CS FMU {state}; sha256 {self.sha256}"

    def __str__(self) -> str:
        return self.to_text()


def fmu_cache_dir() -> Path:
    """Where the default FMU is built: ``$SOFTSEG_FMU_DIR``, else the user cache folder (platformdirs).

    A library call never writes into the working directory unless given a path; the ``softseg`` command
    sets ``SOFTSEG_FMU_DIR`` to ``./softseg-out`` (its documented output folder) for its own run.

    Examples
    --------
    >>> import os
    >>> os.environ["SOFTSEG_FMU_DIR"] = "/tmp/fmus"
    >>> str(fmu_cache_dir())
    '/tmp/fmus'
    >>> del os.environ["SOFTSEG_FMU_DIR"]
    >>> fmu_cache_dir().name
    'fmu'
    """
    env = os.environ.get("SOFTSEG_FMU_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("softseg", appauthor=False)) / "fmu"


def default_fmu_path(fmi_version: int = 2) -> Path:
    """:func:`fmu_cache_dir` / ``softseg_segment.fmu`` (``_fmi3`` suffix for FMI 3)."""
    suffix = "" if fmi_version == 2 else "_fmi3"
    return fmu_cache_dir() / f"{MODEL_IDENTIFIER}{suffix}.fmu"


#: The C compiler the FMU is built with: :func:`softseg.native.find_compiler` (``$CC``, else cc, gcc or clang).
find_compiler = native.find_compiler


def binary_platform(fmi_version: int) -> tuple[str, str]:
    """(platform folder, shared-library suffix) of this host for the FMI version."""
    machine = platform.machine().lower()
    arch = {"x86_64": "x86_64", "amd64": "x86_64", "aarch64": "aarch64", "arm64": "aarch64",
            "i386": "x86", "i686": "x86", "armv7l": "aarch32", "armv6l": "aarch32"}.get(machine)
    if sys.platform.startswith("linux"):
        system, ext = "linux", ".so"
    elif sys.platform == "darwin":
        system, ext = "darwin", ".dylib"
    else:
        raise SoftsegError(f"building the FMU on {sys.platform!r} is not supported (Linux and macOS are)")
    if arch is None:
        raise SoftsegError(f"unknown machine {platform.machine()!r}: cannot name the FMU platform folder")
    if fmi_version == 2:
        bits = "64" if sys.maxsize > 2**32 else "32"
        return f"{system}{bits}", ext
    return f"{arch}-{system}", ext


def _token() -> str:
    text = (C_DIR / "generated" / "model_config.h").read_text()
    match = re.search(r'#define INSTANTIATION_TOKEN "([^"]+)"', text)
    if not match:
        raise SoftsegError(f"{C_DIR / 'generated' / 'model_config.h'}: no INSTANTIATION_TOKEN (regenerate the code)")
    return match.group(1)


def _read_build_hash(path: Path) -> str | None:
    try:
        with zipfile.ZipFile(path) as z:
            comment = z.comment
    except (OSError, zipfile.BadZipFile):
        return None
    return comment[len(_HASH_PREFIX):].decode() if comment.startswith(_HASH_PREFIX) else None


def build_fmu(out: str | os.PathLike | None = None, fmi_version: int = 2, force: bool = False) -> BuildResult:
    """Build (or reuse) the segment FMU.

    Parameters
    ----------
    out : path, optional
        Where to write the ``.fmu``; default :func:`default_fmu_path`.
    fmi_version : {2, 3}
        FMI 2.0 (default) or 3.0.
    force : bool
        Rebuild even when the sources have not changed.

    Returns
    -------
    BuildResult

    Raises
    ------
    SoftsegError
        No C compiler, a compile error (with the compiler's first lines), or
        an unsupported platform.
    """
    if fmi_version not in (2, 3):
        raise SoftsegError(f"--fmi-version must be 2 or 3, not {fmi_version!r}")
    out = check_output_file(Path(out) if out is not None else default_fmu_path(fmi_version), "FMU")
    cc = find_compiler()
    plat, ext = binary_platform(fmi_version)
    sources = [*COMMON_SOURCES, VERSION_SOURCES[fmi_version]]
    files = {name: (C_DIR / name).read_bytes() for name in [*sources, *HEADERS]}
    files.update({name: (C_DIR / "include" / name).read_bytes() for name in FMI_HEADERS[fmi_version]})
    md = model_description(fmi_version, _token(), sources).encode()

    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + files[name])
    h.update(md + " ".join([*CFLAGS, *LIBS, plat, native.compiler_identity(cc)]).encode())
    build_hash = h.hexdigest()

    if not force and out.exists() and _read_build_hash(out) == build_hash:
        return BuildResult(out, False, build_hash, file_sha256(out), fmi_version)

    with tempfile.TemporaryDirectory(prefix="softseg-fmu-") as tmp:
        tmp = Path(tmp)
        for name, data in files.items():
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_bytes(data)
        binary = f"{MODEL_IDENTIFIER}{ext}"
        # relative names: the binary then does not depend on the temporary path
        cmd = native.compile_shared(sources, binary, what="the FMU", cflags=CFLAGS, include_dirs=(".",), libs=LIBS,
                                    cc=cc, cwd=tmp)

        def pack(partial: Path) -> None:
            with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
                z.comment = _HASH_PREFIX + build_hash.encode()
                _add(z, "modelDescription.xml", md)
                _add(z, f"binaries/{plat}/{binary}", (tmp / binary).read_bytes())
                for name in sorted(files):
                    _add(z, f"sources/{name}", files[name])
                if fmi_version == 3:
                    _add(z, "sources/buildDescription.xml", build_description(sources).encode())
                _add(z, "documentation/README.txt", _readme(cmd, plat).encode())

        # a unique temporary name beside it, renamed into place: never a half-written FMU under the final name
        # (two processes may build the same cached FMU at once), nothing left behind when the write fails
        write_atomic(out, pack, "FMU", mode=0o644)
    return BuildResult(out, True, build_hash, file_sha256(out), fmi_version)


def resolve_fmu(fmu: str | os.PathLike | None = None) -> Path:
    """The FMU a tool should load: ``fmu`` if given (it must be one: :func:`fmu_file`), else the default one,
    built if needed."""
    if fmu is None:
        return build_fmu().path
    return fmu_file(fmu)


def fmu_file(fmu: str | os.PathLike) -> Path:
    """``fmu`` if it is an FMU as every tool takes one: a regular file (checked with ``stat``, so that a FIFO
    is never opened), a zip archive, holding ``modelDescription.xml``.

    Raises
    ------
    SoftsegError
        One line naming the file (a ``garbage.fmu`` was a ``BadZipFile`` traceback in cosim and free-response).
    """
    path = Path(fmu)
    try:
        mode = path.stat().st_mode
    except OSError:
        raise SoftsegError(f"{path}: no such FMU") from None
    if not stat.S_ISREG(mode):
        raise SoftsegError(f"{path}: not an FMU (not a regular file)")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise SoftsegError(f"{path}: not an FMU (not a zip archive: {exc})") from None
    if "modelDescription.xml" not in names:
        raise SoftsegError(f"{path}: not an FMU (no modelDescription.xml in the archive)")
    return path


def _add(z: zipfile.ZipFile, name: str, data: bytes) -> None:
    info = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    z.writestr(info, data)


def _readme(cmd, plat) -> str:
    return (
        "softseg segment FMU\n\n"
        f"Built for {plat} with:\n    {' '.join(Path(c).name if i == 0 else c for i, c in enumerate(cmd))}\n"
        "run inside sources/.  To rebuild for another platform, run the same command there with\n"
        "that platform's C compiler and put the library under binaries/<platform>/.\n"
        "The model equations (generated/segment_equations.c) and the variable table\n"
        "(generated/model_config.[ch]) are generated from softseg's symbolic model;\n"
        "fmu_glue.c, fmi2_functions.c / fmi3_functions.c are the generic FMI glue.\n"
    )
