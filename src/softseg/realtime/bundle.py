"""The deploy bundle: everything the two Pis need, in one folder with a content-addressed id (stdlib only).

A bundle holds

* ``wheels/``: a wheel of the softseg that is running here (rebuilt from the
  source checkout, or repacked from the installed distribution) and every
  wheel of ``[deploy] wheelhouse`` (numpy and smbus2 for the Pis' platform:
  they have no internet);
* ``controller.toml`` (the file as designed, byte for byte), ``params.toml`` (the plant it was designed
  for, when ``softseg design`` had one: the high level's nominal model) and ``rig.toml``
  (the checked configuration written out again, with the controller, the key
  and relative telemetry paths pointing into the Pi's folders);
* ``link.key`` (mode 0600; the bundle folder is 0700);
* ``units/softseg-high.service`` and ``units/softseg-low.service``: systemd
  units with a restart policy, real-time limits, and for the low level a stop
  action that writes the safe output to the DACs (``softseg rig safe``), which
  systemd runs after every end of the program, a SIGKILL included;
* ``manifest.json``: the bundle id (SHA-256 of every file's name and hash),
  the controller's hash (:func:`~softseg.realtime.gains.gains_hash`), the
  wheel set's hash (the Pis reuse a venv when it is unchanged).

Layout on each Pi (``[deploy] high_root`` / ``low_root``)::

    <root>/releases/<bundle>/   the bundle, plus venv -> ../../venvs/<wheelset>
    <root>/venvs/<wheelset>/    python -m venv --system-site-packages, the wheels installed
    <root>/current              -> releases/<bundle> (switched atomically)
    <root>/state/               status files (softseg rig low|high --status), supervisor state
    <root>/telemetry/           relative telemetry paths of rig.toml end up here
"""

from __future__ import annotations

import base64
import csv
import hashlib
import importlib.metadata
import io
import json
import os
import shutil
import tempfile
import unicodedata
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.realtime.status import file_sha256

__all__ = ["Bundle", "build_bundle", "repack_installed", "softseg_wheel", "wheel_from_source", "unit_text",
           "systemd_exec", "systemd_text",
           "wheel_content_hash", "UNITS"]

#: role -> systemd unit name
UNITS = {"high": "softseg-high", "low": "softseg-low"}




def _record_hash(data: bytes) -> str:
    return "sha256=" + base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()


def _wheel_tag(wheel_text: str) -> str:
    """The compressed tag set of a WHEEL file's ``Tag:`` lines (``cp311-cp311-plat1.plat2``)."""
    tags = [line.split(":", 1)[1].strip() for line in wheel_text.splitlines() if line.startswith("Tag:")]
    if not tags:
        raise SoftsegError("WHEEL file without a Tag line")
    parts = {tuple(t.split("-")) for t in tags}
    axes = [list(dict.fromkeys(t.split("-")[i] for t in tags)) for i in range(3)]
    if len(parts) == len(axes[0]) * len(axes[1]) * len(axes[2]):   # the tags are the product: compress
        return "-".join(".".join(a) for a in axes)
    return next((t for t in tags if t.startswith(("py3", "cp3"))), tags[0])


def repack_installed(name: str, dest: str | os.PathLike) -> Path:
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
    root = Path(dist.locate_file(""))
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
    out = Path(dest) / f"{norm}-{version}-{_wheel_tag(wheel_text)}.whl"
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    with zipfile.ZipFile(out.with_suffix(".part"), "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for f in dist.files:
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


def _source_root() -> Path | None:
    """The checkout the running softseg is imported from (src layout), if it is one."""
    import softseg

    root = Path(softseg.__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() and (root / "src" / "softseg").is_dir() else None


def wheel_from_source(root: str | os.PathLike, dest: str | os.PathLike) -> Path:
    """A ``py3-none-any`` wheel of the softseg checkout at ``root``, written without a build backend.

    softseg is pure Python: the wheel holds every ``.py`` file of ``src/softseg``, the package data that
    pyproject.toml's ``[tool.setuptools.package-data]`` names, and a dist-info (METADATA with the
    dependencies, the console script, WHEEL, RECORD) -- the files setuptools puts into it
    (tests/test_deploy.py compares the two).  Zip entries carry a fixed date, so the same sources give
    the same bytes.
    """
    import tomllib

    root = Path(root)
    meta = tomllib.loads((root / "pyproject.toml").read_text())
    project = meta["project"]
    version = _version_in(root / "src" / "softseg" / "__init__.py")
    pkg_root = root / "src"
    data_globs = meta.get("tool", {}).get("setuptools", {}).get("package-data", {})
    files = {p.relative_to(pkg_root) for p in (pkg_root / "softseg").rglob("*.py") if "__pycache__" not in p.parts}
    for package, globs in data_globs.items():
        pkg_dir = pkg_root / Path(*package.split("."))
        files |= {p.relative_to(pkg_root) for g in globs for p in pkg_dir.glob(g) if p.is_file()}
    files = sorted(files)
    info = f"softseg-{version}.dist-info"
    requires = [f"Requires-Dist: {d}" for d in project.get("dependencies", [])]
    for extra, deps in project.get("optional-dependencies", {}).items():
        requires.append(f"Provides-Extra: {extra}")
        requires += [f"Requires-Dist: {d}; extra == \"{extra}\"" for d in deps]
    metadata = "\n".join([
        "Metadata-Version: 2.1", f"Name: {project['name']}", f"Version: {version}",
        f"Summary: {project.get('description', '')}", f"Requires-Python: {project.get('requires-python', '')}",
        *requires]) + "\n"
    scripts = project.get("scripts", {})
    generated = {
        f"{info}/METADATA": metadata,
        f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: softseg.realtime.bundle\nRoot-Is-Purelib: true\n"
                         "Tag: py3-none-any\n",
        f"{info}/entry_points.txt": "[console_scripts]\n" + "".join(f"{k} = {v}\n" for k, v in scripts.items()),
        f"{info}/top_level.txt": "softseg\n",
    }
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / f"softseg-{version}-py3-none-any.whl"
    rows = []

    def put(z, name: str, data: bytes):
        zi = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
        zi.compress_type = zipfile.ZIP_DEFLATED
        zi.external_attr = 0o644 << 16
        z.writestr(zi, data)
        rows.append((name, _record_hash(data), str(len(data))))

    with zipfile.ZipFile(out.with_suffix(".part"), "w") as z:
        for rel in files:
            put(z, rel.as_posix(), (pkg_root / rel).read_bytes())
        for name, text in generated.items():
            put(z, name, text.encode())
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(rows + [(f"{info}/RECORD", "", "")])
        zi = zipfile.ZipInfo(f"{info}/RECORD", date_time=(2020, 1, 1, 0, 0, 0))
        z.writestr(zi, buf.getvalue())
    os.replace(out.with_suffix(".part"), out)
    return out


def _version_in(init: Path) -> str:
    for line in init.read_text().splitlines():
        if line.startswith("__version__"):
            return line.split("=", 1)[1].strip().strip("\"'")
    raise SoftsegError(f"{init}: no __version__")


def softseg_wheel(dest: str | os.PathLike) -> Path:
    """A wheel of the softseg that is running: from its source checkout, else repacked from site-packages.

    The Pis then run exactly the code that designed the controller; nothing is downloaded or built by a
    backend (see :func:`wheel_from_source`).
    """
    root = _source_root()
    if root is not None:
        return wheel_from_source(root, dest)
    import softseg

    dist = importlib.metadata.distribution("softseg")
    here = Path(softseg.__file__).resolve()
    if not any(Path(dist.locate_file(f)).resolve() == here for f in dist.files or ()):
        raise SoftsegError(f"the running softseg ({here}) is neither the installed distribution nor a source "
                           "checkout: reinstall it with pip install .")
    return repack_installed("softseg", dest)


#: What systemd splits an ExecStart line at (and nothing else: a no-break space is part of a word).
_SYSTEMD_WS = " \t\n\r"
#: Characters systemd refuses in an executable's path ("Executable name contains special characters").
_EXEC_PATH_FORBIDDEN = "'\"\\"


def _no_control(text: str, what: str) -> None:
    for ch in text:
        if unicodedata.category(ch) in ("Cc", "Zl", "Zp"):
            raise SoftsegError(f"{what} = {text!r} contains the control character U+{ord(ch):04X}: "
                               "it cannot be written into a systemd unit")


def systemd_text(value: str, what: str = "value") -> str:
    """``value`` for a systemd setting that takes the rest of the line (Description=, WorkingDirectory=).

    ``%`` becomes ``%%`` (systemd expands specifiers there); control characters, which would end the
    line and start another, and leading/trailing white space, which systemd strips, are refused.
    """
    _no_control(value, what)
    if value != value.strip(_SYSTEMD_WS):
        raise SoftsegError(f"{what} = {value!r} starts or ends with white space, which systemd drops")
    return value.replace("%", "%%")


def systemd_exec(argv: list[str], what: str = "command") -> str:
    """``argv`` as the value of ``ExecStart=`` / ``ExecStopPost=``, so that systemd runs exactly ``argv``.

    systemd (systemd.service(5), "Command lines") splits the value into words at white space, removes
    double or single quotes, resolves C-style backslash escapes, then expands ``%`` specifiers in each
    word and, in the arguments (not the executable), ``$VAR``/``${VAR}``; an unquoted ``;`` word separates
    commands.  So every word is written with ``%`` as ``%%``, an argument's ``$`` as ``$$``, and a word
    holding white space, quotes, a backslash or ``;`` (or an empty one) in double quotes with ``\\``
    and ``\\"`` escaped.  Refused: control characters anywhere, and an executable that is not an
    absolute path or holds a quote or a backslash (systemd refuses those).
    :func:`softseg.realtime.supervise.split_exec` reads the result back the same way.
    """
    if not argv:
        raise SoftsegError(f"{what}: an empty command")
    exe = argv[0]
    if not exe.startswith("/") or any(c in exe for c in _EXEC_PATH_FORBIDDEN):
        raise SoftsegError(f"{what}: the executable {exe!r} must be an absolute path without quotes or backslashes")
    words = []
    for i, arg in enumerate(argv):
        _no_control(arg, what)
        text = arg if i == 0 else arg.replace("$", "$$")
        if not text or any(c in text for c in _SYSTEMD_WS + "\"'\\;"):
            text = '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
        words.append(text.replace("%", "%%"))
    return " ".join(words)


def unit_text(role: str, root: str, cfg) -> str:
    """The systemd unit of ``role`` ("high" or "low") for a Pi whose deploy root is ``root``.

    Every value that comes from rig.toml (the rig's name, the root) is escaped as systemd reads it
    (:func:`systemd_text`, :func:`systemd_exec`); what cannot be expressed is refused (SoftsegError).
    """
    cur = f"{root}/current"
    exe = f"{cur}/venv/bin/softseg"
    sec = getattr(cfg, role)
    where = f"deploy.{role}_root"
    lines = ["# written by softseg deploy: do not edit (the next deploy replaces it)",
             "[Unit]", f"Description={systemd_text(f'softseg {role} level ({cfg.name})', 'name')}",
             "After=network-online.target", "Wants=network-online.target",
             "StartLimitIntervalSec=30", "StartLimitBurst=5", "", "[Service]", "Type=simple",
             f"WorkingDirectory={systemd_text(root, where)}", "Environment=PYTHONUNBUFFERED=1"]
    if role == "low":
        lines += ["ExecStart=" + systemd_exec([exe, "rig", "low", "--rig", f"{cur}/rig.toml",
                                               "--status", f"{root}/state/low.json"], where),
                  # systemd runs it after every end of ExecStart (stop, crash, SIGKILL): the MCP4725 would
                  # otherwise keep its last output
                  "ExecStopPost=" + systemd_exec([exe, "rig", "safe", "--rig", f"{cur}/rig.toml"], where)]
    else:
        lines += ["ExecStart=" + systemd_exec([exe, "rig", "high", "--rig", f"{cur}/rig.toml",
                                               "--gains", f"{cur}/controller.toml",
                                               "--status", f"{root}/state/high.json"], where)]
    lines += ["Restart=on-failure", "RestartSec=1", "TimeoutStopSec=5", "KillSignal=SIGTERM",
              # the program asks for SCHED_FIFO at [high|low] rt_priority for its loop thread only (not the
              # telemetry thread) and for mlockall; these limits allow it also when not run as root
              f"LimitRTPRIO={max(int(sec.rt_priority), 1)}", "LimitMEMLOCK=infinity", "",
              "[Install]", "WantedBy=multi-user.target", ""]
    return "\n".join(lines)


@dataclass
class Bundle:
    """A bundle folder and what its manifest says."""

    path: Path
    bundle_id: str
    controller_sha256: str
    wheelset: str
    wheels: list[str]
    files: dict[str, str] = field(default_factory=dict)
    key_created: bool = False

    @property
    def manifest(self) -> dict:
        return json.loads((self.path / "manifest.json").read_text())


def wheel_content_hash(path: Path) -> str:
    """SHA-256 of a wheel's RECORD: the same for the same files, whatever the zip's timestamps."""
    with zipfile.ZipFile(path) as z:
        record = next((n for n in z.namelist() if n.endswith(".dist-info/RECORD")), None)
        if record is None:
            raise SoftsegError(f"{path}: not a wheel (no .dist-info/RECORD)")
        lines = sorted(z.read(record).decode().splitlines())
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def build_bundle(cfg, controller_file, out_dir, *, raw_rig: dict | None = None, key: bytes | None = None,
                 softseg_wheel_path: Path | None = None, params_file=None) -> Bundle:
    """Write the bundle for ``cfg`` (a checked RigConfig) and ``controller_file`` into ``out_dir``/<id>.

    Parameters
    ----------
    cfg : RigConfig
    controller_file : path
        controller.toml from ``softseg design`` (checked here: unknown keys, ranges, relations).
    out_dir : path
        The bundles' folder; the bundle goes to ``out_dir/<bundle id>`` (reused when identical).
    raw_rig : dict, optional
        rig.toml as parsed, to tell relative telemetry paths (which go under the Pi's root) from absolute.
    key : bytes
        The link key (already checked by :func:`~softseg.realtime.link.load_key`).
    softseg_wheel_path : path, optional
        A softseg wheel to use instead of building one.
    params_file : path, optional
        params.toml of the plant the controller was designed for: the high level's nominal model
        (``[controller] params``); without it the documented defaults.
    """
    from softseg.realtime.gains import check_gains, gains_hash, load_gains
    from softseg.realtime.rigconfig import rig_config_toml

    gains = load_gains(controller_file)
    check_gains(gains, str(controller_file))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=out_dir))
    os.chmod(staging, 0o700)
    try:
        wheels = staging / "wheels"
        wheels.mkdir()
        if softseg_wheel_path is not None:
            shutil.copy2(softseg_wheel_path, wheels / Path(softseg_wheel_path).name)
        else:
            softseg_wheel(wheels)
        house = cfg.deploy.wheelhouse
        if house:
            if not Path(house).is_dir():
                raise SoftsegError(f"{cfg.source}: deploy.wheelhouse = {str(house)!r} is not a folder")
            for whl in sorted(Path(house).glob("*.whl")):
                if whl.name.startswith("softseg-"):
                    continue   # the running softseg is what goes, not an older wheel
                shutil.copy2(whl, wheels / whl.name)
        shutil.copy2(controller_file, staging / "controller.toml")
        if params_file:
            shutil.copy2(params_file, staging / "params.toml")
        key_path = staging / "link.key"
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(key)
        tel_raw = (raw_rig or {}).get("telemetry", {})
        overrides = {"controller": {"file": "controller.toml", "params": "params.toml" if params_file else ""},
                     "link": {"key_file": "link.key"},
                     "telemetry": {}}
        for role in ("high", "low"):
            raw = tel_raw.get(role, f"telemetry/{role}_{{stamp}}.csv")
            root = getattr(cfg.deploy, f"{role}_root")
            overrides["telemetry"][role] = raw if raw.startswith("/") or not raw else f"{root}/{raw}"
        (staging / "rig.toml").write_text(rig_config_toml(
            cfg, overrides, header=f"written by softseg deploy from {cfg.source}; the Pis read this copy"))
        units = staging / "units"
        units.mkdir()
        for role, name in UNITS.items():
            (units / f"{name}.service").write_text(unit_text(role, getattr(cfg.deploy, f"{role}_root"), cfg))
        # wheels by content (a rebuilt wheel of the same code has other zip timestamps): the bundle id and
        # the wheel set, hence the Pis' venv, stay the same when only the controller changes
        files = {str(p.relative_to(staging)): wheel_content_hash(p) if p.suffix == ".whl" else file_sha256(p)
                 for p in sorted(staging.rglob("*")) if p.is_file()}
        wheel_names = sorted(n.split("/", 1)[1] for n in files if n.startswith("wheels/"))
        wheelset = hashlib.sha256(json.dumps({n: files[f"wheels/{n}"] for n in wheel_names},
                                             sort_keys=True).encode()).hexdigest()[:16]
        bundle_id = hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()[:16]
        manifest = {"bundle": bundle_id, "softseg_version": _version(), "rig": cfg.name,
                    "controller": cfg.controller.name, "controller_sha256": gains_hash(gains),
                    "controller_source": str(controller_file),
                    "params_sha256": files.get("params.toml", "defaults"), "params_source": str(params_file or ""),
                    "wheelset": wheelset, "wheels": wheel_names,
                    "files": files}
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        final = out_dir / bundle_id
        if final.exists():
            shutil.rmtree(final)
        os.replace(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return Bundle(final, bundle_id, manifest["controller_sha256"], wheelset, wheel_names, files)


def _version() -> str:
    from softseg import __version__

    return __version__
