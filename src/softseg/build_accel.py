"""``python -m softseg.build_accel``: compile the controllers' hot path with Cython (see :mod:`softseg.accel`).

    python -m softseg.build_accel [--dir FOLDER] [--all] [--status]

Exit 0 when built (or with ``--status``), 1 when the build failed (Cython missing, no compiler, a
compiler error: the reason on stderr), 2 on bad usage.
"""

from __future__ import annotations

import argparse
import json
import sys

from softseg import accel
from softseg.errors import SoftsegError

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m softseg.build_accel", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", help=f"the cache folder to build into (default ${accel.ACCEL_DIR_ENV}, else "
                                  "~/.cache/softseg/accel); the finder looks there when the variable names it")
    ap.add_argument("--all", action="store_true", help="also compile accel.CANDIDATES (for measuring: such a "
                                                      "build is not loaded)")
    ap.add_argument("--status", action="store_true", help="print what is in use and exit")
    args = ap.parse_args(argv)
    if args.status:
        print(json.dumps(accel.status(), indent=2))
        return 0
    try:
        accel.build(args.dir, modules=accel.MODULES + (accel.CANDIDATES if args.all else ()), quiet=False)
    except SoftsegError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
