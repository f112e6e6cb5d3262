"""The deploy bundle: everything the two Pis need, in one folder named by the SHA-256 of its files (stdlib only).

A bundle holds ``wheels/`` (softseg's and ``[deploy] wheelhouse``'s), ``controller.toml``, ``params.toml``,
the rig.toml the Pis read, ``link.key`` (0600, in a 0700 folder), ``units/`` and ``manifest.json``; what each
is and the layout on the Pis: docs/rig.md, "Deploying".
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softseg import __version__
from softseg.deploy.units import UNITS, unit_text
from softseg.deploy.wheels import softseg_wheel, wheel_content_hash
from softseg.errors import SoftsegError
from softseg.files import file_sha256
from softseg.realtime.gains import check_gains, gains_hash, load_gains
from softseg.realtime.rigconfig import RigConfig, rig_config_toml

__all__ = ["Bundle", "build_bundle"]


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
    def manifest(self) -> dict[str, Any]:
        manifest: dict[str, Any] = json.loads((self.path / "manifest.json").read_text())
        return manifest


def build_bundle(cfg: RigConfig, controller_file: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                 raw_rig: dict[str, Any] | None = None, key: bytes,
                 softseg_wheel_path: str | os.PathLike[str] | None = None,
                 params_file: str | os.PathLike[str] | None = None) -> Bundle:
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
    controller_file = Path(controller_file)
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
        manifest = {"bundle": bundle_id, "softseg_version": __version__, "rig": cfg.name,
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
