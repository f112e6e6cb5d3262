"""``softseg rig status``: per Pi, the release, the unit's state and the program's status file (stdlib only).

See docs/rig.md, "Deploying".
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

from softseg.deploy.health import judge_status
from softseg.deploy.hostops import read_remote_status, sudo_prefix
from softseg.deploy.remote import DeployLog, Host, Remote, hosts_of, parallel_each
from softseg.realtime.rigconfig import load_rig_config

__all__ = ["RigStatus", "rig_status"]


@dataclass
class RigStatus:
    """Per host: the release, the unit state and the program's status file."""

    hosts: dict[str, Host]
    got: dict[str, dict]
    errors: dict[str, str]
    problems: dict[str, list[str]]

    def as_dict(self) -> dict:
        return {role: {"host": self.hosts[role].label, **self.got.get(role, {}), "error": self.errors.get(role),
                       "problems": self.problems.get(role)} for role in self.hosts}

    def format(self) -> str:
        lines = []
        for role, h in self.hosts.items():
            if role in self.errors:
                lines.append(f"{role:<5} {h.label}: unreachable: {self.errors[role]}")
                continue
            g = self.got[role]
            st = g.get("status") or {}
            unit = g.get("unit", {})
            lines.append(f"{role:<5} {h.label}")
            lines.append(f"      release {g.get('current') or 'none'}   unit {unit.get('state')}"
                         f"{' (' + str(unit.get('sub')) + ')' if unit.get('sub') else ''}   restarts "
                         f"{unit.get('restarts')}")
            lines.append(f"      controller sha256 {str(st.get('controller_sha256'))[:16]}   bundle "
                         f"{st.get('bundle')}   running {st.get('running')}   state {st.get('state')}   "
                         f"uptime {st.get('uptime_s', math.nan):.0f} s")
            last = st.get("last_second") or {}
            if role == "low":
                lines.append(f"      last second: {last.get('n')} periods, overruns {last.get('overruns')}, jitter "
                             f"p50/p99/max {last.get('jitter_us_p50', math.nan):.1f}/"
                             f"{last.get('jitter_us_p99', math.nan):.1f}/{last.get('jitter_us_max', math.nan):.0f} us,"
                             f" exec p99 {last.get('exec_us_p99', math.nan):.0f} us; link {st.get('link')}")
            else:
                lines.append(f"      last second: {last.get('n')} frames at {last.get('rate_hz', math.nan):.1f} Hz, "
                             f"frame->command p50/p99 {last.get('frame_to_send_us_p50', math.nan):.0f}/"
                             f"{last.get('frame_to_send_us_p99', math.nan):.0f} us; counts {st.get('counts')}")
            if self.problems.get(role):
                lines.append("      problems: " + "; ".join(self.problems[role]))
        return "\n".join(lines)


def rig_status(rig_path: str | os.PathLike[str]) -> RigStatus:
    """Ask both hosts what they run (read only), both at once: an unreachable host costs one ssh timeout, not two."""
    cfg = load_rig_config(rig_path)
    hosts = hosts_of(cfg)
    log = DeployLog(None)

    def probe(role: str, h: Host) -> tuple[dict[str, Any], list[str]]:
        got = read_remote_status(Remote(h, log), cfg, sudo_prefix(cfg, None))
        return got, judge_status(role, got["status"], cfg)

    results, errors = parallel_each(probe, hosts)
    return RigStatus(hosts, {r: g for r, (g, _) in results.items()}, {r: str(e) for r, e in errors.items()},
                     {r: p for r, (_, p) in results.items()})
