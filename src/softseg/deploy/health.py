"""Is the deployed release healthy: a program's status file judged against ``[deploy]``'s thresholds (stdlib only).

See docs/rig.md, "Deploying" (verify).
"""

from __future__ import annotations

import time
from typing import Any

from softseg.deploy.hostops import read_remote_status
from softseg.deploy.remote import DeployError, Remote
from softseg.realtime.rigconfig import RigConfig

__all__ = ["judge_status", "verify"]


def judge_status(role: str, status: dict[str, Any] | None, cfg: RigConfig, *, bundle_id: str | None = None,
                 controller_sha256: str | None = None, params_sha256: str | None = None) -> list[str]:
    """What is wrong with a program's status (empty: the deployed bundle runs with a healthy first second).

    Parameters
    ----------
    role : {"high", "low"}
    status : dict or None
        The status file (:mod:`softseg.realtime.status`).
    cfg : RigConfig
        Its ``[deploy]`` thresholds: ``min_rate_fraction``, ``max_jitter_ms``, ``max_overruns`` (low),
        ``max_frame_to_send_ms``, ``max_safe_commands`` (high).
    bundle_id, controller_sha256, params_sha256 : str, optional
        What must be reported (``params_sha256``: the high level's nominal plant file, or "defaults").
    """
    d = cfg.deploy
    if status is None:
        return ["no status file yet"]
    problems = []
    if bundle_id is not None and status.get("bundle") != bundle_id:
        problems.append(f"runs bundle {status.get('bundle')}, not {bundle_id}")
    if controller_sha256 is not None and status.get("controller_sha256") != controller_sha256:
        problems.append(f"reports controller sha256 {str(status.get('controller_sha256'))[:12]}, "
                        f"not {controller_sha256[:12]}")
    if params_sha256 is not None and status.get("params_sha256") != params_sha256:
        problems.append(f"runs the nominal plant {str(status.get('params_sha256'))[:12]}, not {params_sha256[:12]}")
    if not status.get("running", False):
        problems.append(f"not running (stopped by {status.get('stopped_by')})")
    first = status.get("first_second")
    if first is None:
        problems.append("no first second of loop timing yet")
        return problems
    rate = status.get("rate_hz") or 0.0
    if role == "low":
        if status.get("latched"):
            problems.append(f"latched fault {status['latched']}")
        if first["n"] < d.min_rate_fraction * rate:
            problems.append(f"{first['n']} periods in the first second (rate {rate:g} Hz)")
        if first.get("overruns", 0) > d.max_overruns:
            problems.append(f"{first['overruns']} overruns in the first second (at most {d.max_overruns})")
        if not first["jitter_us_p99"] <= d.max_jitter_ms * 1e3:
            problems.append(f"jitter p99 {first['jitter_us_p99']:.0f} us in the first second "
                            f"(at most {d.max_jitter_ms * 1e3:.0f} us)")
    else:
        counts = first.get("counts", {})
        if counts.get("nonfinite", 0):
            problems.append(f"{counts['nonfinite']} non-finite or failing controller outputs in the first "
                            f"{first['n']} frames")
        if counts.get("safe", 0) > d.max_safe_commands:
            problems.append(f"{counts['safe']} safe commands (no valid frame for mocap_timeout_ms) in the first "
                            f"{first['n']} frames (at most {d.max_safe_commands})")
        if not first["rate_hz"] >= d.min_rate_fraction * rate:
            problems.append(f"frames at {first['rate_hz']:.1f} Hz in the first second (expected {rate:g} Hz)")
        if not first["frame_to_send_us_p99"] <= d.max_frame_to_send_ms * 1e3:
            problems.append(f"frame -> command p99 {first['frame_to_send_us_p99']:.0f} us "
                            f"(at most {d.max_frame_to_send_ms * 1e3:.0f} us)")
        # late frames put the high level in "safe" for a moment: as tolerated as the safe commands are
        if status.get("state") not in (("run", "hold", "safe") if d.max_safe_commands else ("run", "hold")):
            problems.append(f"state {status.get('state')}")
    return problems


def verify(remotes: dict[str, Remote], cfg: RigConfig, sudo: dict[str, str], bundle_id: str, controller_sha: str,
           timeout_s: float, params_sha: str | None = None) -> dict[str, dict[str, Any]]:
    """Wait for both statuses to show the bundle and a healthy first second; the statuses."""
    end = time.monotonic() + timeout_s
    pending = dict(remotes)
    done: dict[str, dict] = {}
    last: dict[str, list[str]] = {}
    while pending:
        for role, remote in list(pending.items()):
            got = read_remote_status(remote, cfg, sudo[role])
            st = got["status"]
            problems = judge_status(role, st, cfg, bundle_id=bundle_id, controller_sha256=controller_sha,
                                    params_sha256=params_sha if role == "high" else None)
            # not yet the new program's file (or not its first second yet): wait; a problem of its own: fail now
            waiting = st is None or st.get("bundle") != bundle_id or (st.get("running") and
                                                                     st.get("first_second") is None)
            if not problems:
                done[role] = got
                del pending[role]
            elif not waiting or got["unit"].get("state") == "failed":
                unit = got["unit"]
                if unit.get("state") == "failed":   # e.g. crash-looped into start-limit-hit: say so first
                    problems = [f"unit failed ({unit.get('sub')}, {unit.get('restarts')} restarts)", *problems]
                raise DeployError(f"{remote.host.label}: " + "; ".join(problems), "verify", remote.host.label)
            last[role] = problems
        if pending and time.monotonic() > end:
            role = next(iter(pending))
            raise DeployError(f"{remotes[role].host.label}: after {timeout_s:g} s: " + "; ".join(last[role]),
                              "verify", remotes[role].host.label)
        if pending:
            time.sleep(0.3)
    # the low level must now be taking the high level's commands: the same key on both Pis
    t_end = time.monotonic() + 3.0
    while True:
        low = read_remote_status(remotes["low"], cfg, sudo["low"])["status"] or {}
        link = low.get("link", {})
        if link.get("accepted", 0) > 0:
            break
        if time.monotonic() > t_end:
            raise DeployError(f"{remotes['low'].host.label}: no command from the high level accepted "
                              f"(link counters {link}); is the key the same on both Pis?", "verify",
                              remotes["low"].host.label)
        time.sleep(0.3)
    done["low"]["status"] = low
    return done
