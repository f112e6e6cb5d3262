"""The wheels a bundle carries: softseg's own (its build backend's, or repacked) and which fit a Pi (stdlib only).

See docs/rig.md, "Deploying".
"""

from __future__ import annotations

import base64
import csv
import hashlib
import importlib.metadata
import io
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

import softseg
from softseg.errors import SoftsegError

__all__ = ["repack_installed", "wheel_tag", "wheel_content_hash", "wheel_fits", "source_root", "wheel_from_source",
           "softseg_wheel"]


def _record_hash(data: bytes) -> str:
    return "sha256=" + base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()


def wheel_tag(wheel_text: str) -> str:
    """The compressed tag set of a WHEEL file's ``Tag:`` lines (``cp311-cp311-plat1.plat2``).

    Examples
    --------
    >>> wheel_tag("Tag: py2-none-any\\nTag: py3-none-any\\n")
    'py2.py3-none-any'
    """
    tags = [line.split(":", 1)[1].strip() for line in wheel_text.splitlines() if line.startswith("Tag:")]
    if not tags:
        raise SoftsegError("WHEEL file without a Tag line")
    parts = {tuple(t.split("-")) for t in tags}
    axes = [list(dict.fromkeys(t.split("-")[i] for t in tags)) for i in range(3)]
    if len(parts) == len(axes[0]) * len(axes[1]) * len(axes[2]):   # the tags are the product: compress
        return "-".join(".".join(a) for a in axes)
    return next((t for t in tags if t.startswith(("py3", "cp3"))), tags[0])


def wheel_fits(name: str, machine: str, py: tuple[int, ...]) -> bool:
    """Does a wheel file name fit a host (machine from ``platform.machine()``, CPython ``py``)?

    Examples
    --------
    >>> wheel_fits("numpy-2.2.0-cp311-cp311-linux_armv7l.whl", "armv7l", (3, 11))
    True
    >>> wheel_fits("numpy-2.2.0-cp312-cp312-linux_armv7l.whl", "armv7l", (3, 11))
    False
    """
    parts = name[:-4].split("-")
    if len(parts) < 5:
        return False
    pys, abis, plats = parts[-3].split("."), parts[-2].split("."), parts[-1].split(".")
    cp = f"cp{py[0]}{py[1]}"
    py_ok = any(p in (cp, "py3", f"py{py[0]}{py[1]}") or p == "py2.py3" for p in pys) or \
        (any(p.startswith("cp3") for p in pys) and "abi3" in abis)
    plat_ok = "any" in plats or any(p.startswith(("linux_", "manylinux", "musllinux")) and p.endswith(machine)
                                    for p in plats)
    return py_ok and plat_ok and ("none" in abis or "abi3" in abis or cp in abis)


def repack_installed(name: str, dest: str | os.PathLike[str]) -> Path:
    """A wheel of the installed distribution ``name``, from the files its RECORD lists.

    Every file is checked against the hash pip recorded when it installed it
    (a modified installation is refused).  Scripts outside site-packages and
    byte-code are left out; pip regenerates them from ``entry_points.txt``.

    Parameters
    ----------
    name : str
        Distribution name (``numpy``, ``smbus2``, ``softseg``).
    dest : path
        Folder to write ``<name>-<version>-<tags>.whl`` into.

    Returns
    -------
    Path
        The wheel.

    Examples
    --------
    >>> repack_installed("smbus2", "wheels")          # doctest: +SKIP
    PosixPath('wheels/smbus2-0.5.1-py2.py3-none-any.whl')
    """
    try:
        dist = importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        raise SoftsegError(f"{name} is not installed here: it cannot be repacked into a wheel") from None
    root = Path(str(dist.locate_file("")))
    info_dir = next((Path(str(f)).parts[0] for f in dist.files or () if str(f).endswith(".dist-info/METADATA")),
                    None)
    if info_dir is None:
        raise SoftsegError(f"{name}: no .dist-info in its RECORD (not installed by pip?)")
    skip = {f"{info_dir}/{n}" for n in ("RECORD", "INSTALLER", "REQUESTED", "direct_url.json")}
    try:
        wheel_text = (root / info_dir / "WHEEL").read_text()
    except OSError:
        raise SoftsegError(f"{name}: {root / info_dir / 'WHEEL'} is missing") from None
    version = dist.version
    norm = dist.metadata["Name"].replace("-", "_").replace(".", "_")
    out = Path(dest) / f"{norm}-{version}-{wheel_tag(wheel_text)}.whl"
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with zipfile.ZipFile(out.with_suffix(".part"), "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for f in dist.files or ():
            rel = str(f)
            if rel.startswith("..") or "__pycache__" in rel or rel.endswith(".pyc") or rel in skip:
                continue
            data = (root / rel).read_bytes()
            if f.hash is not None and f.hash.mode == "sha256":
                if _record_hash(data).split("=", 1)[1] != f.hash.value:
                    raise SoftsegError(f"{name}: {root / rel} differs from the hash pip recorded "
                                       "(a modified installation; reinstall it)")
            z.writestr(rel, data)
            rows.append((rel, _record_hash(data), str(len(data))))
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(rows + [(f"{info_dir}/RECORD", "", "")])
        z.writestr(f"{info_dir}/RECORD", buf.getvalue())
    os.replace(out.with_suffix(".part"), out)
    return out


def wheel_content_hash(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a wheel's RECORD: the same for the same files, whatever the zip's timestamps."""
    with zipfile.ZipFile(path) as z:
        record = next((n for n in z.namelist() if n.endswith(".dist-info/RECORD")), None)
        if record is None:
            raise SoftsegError(f"{path}: not a wheel (no .dist-info/RECORD)")
        lines = sorted(z.read(record).decode().splitlines())
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def source_root() -> Path | None:
    """The checkout the running softseg is imported from (src layout), if it is one."""
    root = Path(softseg.__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() and (root / "src" / "softseg").is_dir() else None


#: build-backend hook, run in a child process inside the copied tree (as a PEP 517 frontend does, without
#: build isolation: the backend must be installed here, and nothing is downloaded)
_BUILD = ("import importlib, sys\n"
          "backend = importlib.import_module(sys.argv[1])\n"
          "print('WHEEL=' + backend.build_wheel(sys.argv[2]))\n")


def wheel_from_source(root: str | os.PathLike[str], dest: str | os.PathLike[str], timeout_s: float = 300.0) -> Path:
    """A wheel of the checkout at ``root``, built by the build backend its pyproject.toml names (PEP 517).

    The backend runs on a copy of ``pyproject.toml``, the readme and ``src/`` in a temporary folder (so
    ``build/`` and ``*.egg-info`` never land in the checkout), in this Python, with no build isolation and
    no network: ``[build-system] requires`` (setuptools) must be installed here (the ``test`` extra has it).

    Raises
    ------
    SoftsegError
        The backend is missing or failed (its last output line is in the message).
    """
    root = Path(root)
    meta = tomllib.loads((root / "pyproject.toml").read_text())
    system = meta.get("build-system", {})
    backend = system.get("build-backend", "setuptools.build_meta:__legacy__").split(":")[0]
    readme = meta.get("project", {}).get("readme")
    readme = readme.get("file") if isinstance(readme, dict) else readme
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="softseg-wheel-") as tmp:
        tree, out = Path(tmp) / "tree", Path(tmp) / "dist"
        tree.mkdir()
        for name in ("pyproject.toml", "setup.py", "setup.cfg", "MANIFEST.in", "LICENSE", readme):
            if name and (root / name).is_file():
                shutil.copy2(root / name, tree / name)
        shutil.copytree(root / "src", tree / "src",
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build"))
        try:
            r = subprocess.run([sys.executable, "-c", _BUILD, backend, str(out)], cwd=tree, capture_output=True,
                               text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise SoftsegError(f"building the softseg wheel with {backend} took more than {timeout_s:g} s") from None
        built = next((ln[6:] for ln in r.stdout.splitlines() if ln.startswith("WHEEL=")), None)
        if r.returncode != 0 or built is None:
            lines = [ln for ln in (r.stderr or r.stdout).strip().splitlines() if ln.strip()]
            needs = " ".join(repr(x) for x in system.get("requires", [])) or "setuptools"
            raise SoftsegError(f"building the softseg wheel from {root} with {backend} failed "
                               f"({lines[-1].strip() if lines else f'exit {r.returncode}'}); the backend must be "
                               f"installed in this Python: pip install {needs}")
        final = dest / built
        shutil.copy2(out / built, final)
    return final


def softseg_wheel(dest: str | os.PathLike[str]) -> Path:
    """A wheel of the softseg that is running: built from its source checkout, else repacked from site-packages.

    The Pis then run exactly the code that designed the controller; nothing is downloaded.
    """
    root = source_root()
    if root is not None:
        return wheel_from_source(root, dest)
    dist = importlib.metadata.distribution("softseg")
    here = Path(softseg.__file__).resolve()
    if not any(Path(str(dist.locate_file(f))).resolve() == here for f in dist.files or ()):
        raise SoftsegError(f"the running softseg ({here}) is neither the installed distribution nor a source "
                           "checkout: reinstall it with pip install .")
    return repack_installed("softseg", dest)
