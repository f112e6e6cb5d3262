"""What ``softseg deploy`` runs on a Pi after installing a release: can this host load it, and which files?

Run as ``python -m softseg.realtime.install_check RIG_TOML`` in the release's venv: it loads the rig file, the
link key, the gains and the plant parameters the way the rig's programs will, imports both programs, and prints
one JSON line (softseg's and numpy's versions, the SHA-256 of the controller and params files it loaded) that
deploy compares with the bundle's.  Any failure is a traceback and a non-zero exit, which deploy reports.
"""

from __future__ import annotations

import json
import sys

import numpy

import softseg
import softseg.realtime.highlevel  # noqa: F401  (the programs must import on this host)
import softseg.realtime.lowlevel  # noqa: F401
from softseg.files import file_sha256
from softseg.realtime.gains import load_nominal
from softseg.realtime.link import load_key
from softseg.realtime.rigconfig import load_rig_config
from softseg.realtime.status import controller_sha256

__all__ = ["check", "main"]


def check(rig_toml: str) -> dict[str, str]:
    """Load what the rig's programs load from ``rig_toml``; the versions and file hashes deploy compares."""
    import smbus2  # noqa: F401  (the low level's I2C; imported here so a missing one fails the install)

    cfg = load_rig_config(rig_toml)
    load_key(cfg.link.key_file)
    load_nominal(cfg.controller.params or None)
    params = cfg.controller.params
    return {"softseg": softseg.__version__, "numpy": numpy.__version__,
            "controller_sha256": controller_sha256(cfg.controller.file),
            "params_sha256": file_sha256(params) if params else "defaults"}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m softseg.realtime.install_check RIG_TOML", file=sys.stderr)
        return 2
    print(json.dumps(check(args[0])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
