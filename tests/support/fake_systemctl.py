"""A stand-in for ``systemctl`` on a machine without systemd: the deploy test's "systemd" Pi.

It implements the calls softseg deploy makes (daemon-reload, enable, start, stop, restart, reset-failed,
show -p ...) by running the installed unit files from ``FAKE_SYSTEMD_UNIT_DIR`` with softseg.realtime.supervise,
and records every call in ``<unit dir>/calls.log`` so the test can check the sequence.  As systemd does, a unit
that crash-looped into ``start-limit-hit`` refuses ``start`` (exit 1, "start request repeated too quickly")
until ``reset-failed``; ``stop`` of a failed unit succeeds and leaves it failed.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from softseg.realtime import supervise

UNIT_DIR = Path(os.environ["FAKE_SYSTEMD_UNIT_DIR"])
STATE = UNIT_DIR / "state"


def main(argv: list[str]) -> int:
    with open(UNIT_DIR / "calls.log", "a") as f:
        f.write(" ".join(argv) + "\n")
    action, rest = argv[0], argv[1:]
    if action in ("daemon-reload", "enable"):
        return 0
    if action == "show":
        name = rest[-1]
        st = supervise.status(name, STATE)
        state = {"activating": "activating", "active": "active", "failed": "failed"}.get(st["state"], "inactive")
        print(f"ActiveState={state}\nSubState={st.get('result') or 'dead'}\nNRestarts={st.get('restarts', 0)}\n"
              f"ExecMainPID={st.get('main_pid') or 0}")
        return 0
    name = rest[0]
    if action == "reset-failed":
        supervise.reset_failed(name, STATE)
        return 0
    if action in ("stop", "restart"):
        supervise.stop(name, STATE)
    st = supervise.status(name, STATE)
    if action in ("start", "restart") and st["state"] == "failed" and st.get("result") == "start-limit-hit":
        print(f"Job for {name}.service failed: start request repeated too quickly (reset-failed first)",
              file=sys.stderr)
        return 1
    if action in ("start", "restart"):
        if supervise.status(name, STATE)["state"] not in ("active", "activating"):
            st = supervise.start(UNIT_DIR / f"{name}.service", STATE)
            return 0 if st["state"] == "active" else 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
