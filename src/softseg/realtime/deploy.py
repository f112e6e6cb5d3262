"""``softseg deploy``: the tuned controller and the runtime onto the two Pis, started and verified (stdlib only).

Steps (each named in an error, and in the log under ``<work-dir>/deploy-<stamp>.log``):

1. **check** -- rig.toml (refused if it holds anything like key material),
   controller.toml (keys, ranges, relations), the link key (created once,
   mode 0600, when missing; never printed), the wheelhouse;
2. **bundle** -- :func:`softseg.realtime.bundle.build_bundle`;
3. **preflight** -- ssh to each host (read only): Python >= 3.11 with venv,
   rsync, systemd if asked for, numpy/smbus2 from the system or a wheel
   that fits the host's platform;
4. **upload** -- rsync to ``<root>/releases/<bundle>.partial``, renamed
   when complete (skipped when the release is already there);
5. **install** -- a venv per wheel set (``--system-site-packages``, no
   index: only the bundle's wheels), reused when unchanged; the host then
   loads the bundle's rig.toml, key and controller.toml and must report the
   manifest's controller hash;
6. **activate** -- ``<root>/current`` switched atomically to the release;
   the units installed (systemd: ``/etc/systemd/system`` + daemon-reload);
7. **restart** -- stop the high level, restart the low level, start the
   high level;
8. **verify** -- each program's status file must name the bundle and the
   controller hash and show a healthy first second of loop timing
   (``[deploy]`` thresholds); the low level must then have accepted the
   high level's commands (the key matches);
9. **prune** -- old releases beyond ``keep_releases`` and unused venvs.

A failure in 6-8 rolls every host back to its previous release (activate,
restart, verify again) and says which step failed; a failure before 6
changes nothing that runs.  ``--dry-run`` does 1 and 3 and prints the plan.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import shlex
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from softseg.errors import SoftsegError

__all__ = ["Host", "DeployError", "DeployResult", "RigStatus", "deploy", "rig_status", "judge_status", "hosts_of"]

ROLES = ("high", "low")


class DeployError(SoftsegError):
    """A deploy step failed (after the rollback, if there was one)."""

    def __init__(self, message: str, step: str, host: str | None = None, rollback: str | None = None):
        super().__init__(message)
        self.step, self.host, self.rollback = step, host, rollback


@dataclass(frozen=True)
class Host:
    """One Pi as ``softseg deploy`` reaches it."""

    role: str
    address: str
    root: str
    user: str = ""
    port: int = 22
    identity_file: str = ""
    known_hosts_file: str = ""

    def __post_init__(self):
        # ssh and rsync take a leading "-" as an option (-oProxyCommand=... runs a command here): refuse it,
        # whatever built this Host (rigconfig checks the same names with the same rule)
        for what, value in (("host", self.address), ("user", self.user)):
            if value.startswith("-") or any(c.isspace() or not c.isprintable() or c in "@'\"`$;" for c in value):
                raise SoftsegError(f"{self.role}: ssh {what} {value!r} is not a host or user name "
                                   "(it must not start with '-' or hold spaces, quotes, '@', '$' or ';')")
        if not self.address:
            raise SoftsegError(f"{self.role}: no ssh host")

    @property
    def target(self) -> str:
        return f"{self.user}@{self.address}" if self.user else self.address

    @property
    def label(self) -> str:
        return f"{self.role} ({self.target}:{self.root})"

    def ssh_base(self) -> list[str]:
        cmd = ["ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=10", "-p", str(self.port)]
        if self.identity_file:
            cmd += ["-i", self.identity_file, "-o", "IdentitiesOnly=yes"]
        if self.known_hosts_file:
            cmd += ["-o", f"UserKnownHostsFile={self.known_hosts_file}", "-o", "StrictHostKeyChecking=yes"]
        return cmd


def hosts_of(cfg) -> dict[str, Host]:
    """The two hosts of a RigConfig (``[deploy] <role>_ssh_host``, else ``[<role>] host``)."""
    d = cfg.deploy
    return {role: Host(role, getattr(d, f"{role}_ssh_host") or getattr(cfg, role).host, getattr(d, f"{role}_root"),
                       d.user, d.ssh_port, str(d.identity_file or ""), str(d.known_hosts_file or ""))
            for role in ROLES}


class _Log:
    """Every remote command and its output, in a file (nothing lost when a step fails)."""

    def __init__(self, path: Path | None, say):
        self.path, self.say = path, say
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, text: str) -> None:
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(text.rstrip("\n") + "\n")


class _Remote:
    def __init__(self, host: Host, log: _Log):
        self.host, self.log = host, log

    def sh(self, script: str, timeout_s: float = 120.0, check: bool = True) -> subprocess.CompletedProcess:
        """Run a POSIX sh script on the host (sent on stdin: nothing to quote twice)."""
        cmd = [*self.host.ssh_base(), "--", self.host.target, "sh", "-s"]   # "--": the target is no option
        self.log.write(f"--- {self.host.label}: sh -s <<EOF\n{script}\nEOF")
        try:
            r = subprocess.run(cmd, input=script, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise SoftsegError(f"ssh to {self.host.label} timed out after {timeout_s:g} s") from None
        except FileNotFoundError:
            raise SoftsegError("ssh is not installed here (apt install openssh-client)") from None
        self.log.write(f"exit {r.returncode}\nstdout:\n{r.stdout}\nstderr:\n{r.stderr}")
        if check and r.returncode != 0:
            raise SoftsegError(_last_line(r.stderr) or _last_line(r.stdout) or f"exit status {r.returncode}")
        return r

    def rsync(self, local: Path, remote: str, timeout_s: float = 600.0) -> None:
        ssh = shlex.join(self.host.ssh_base())
        cmd = ["rsync", "-a", "--delete", "-e", ssh, f"{local}/", f"{self.host.target}:{remote}/"]
        self.log.write(f"--- {self.host.label}: {shlex.join(cmd)}")
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except FileNotFoundError:
            raise SoftsegError("rsync is not installed here (apt install rsync)") from None
        except subprocess.TimeoutExpired:
            raise SoftsegError(f"rsync to {self.host.label} timed out") from None
        self.log.write(f"exit {r.returncode}\n{r.stdout}{r.stderr}")
        if r.returncode != 0:
            raise SoftsegError(f"rsync failed: {_last_line(r.stderr)}")


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in (text or "").strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def _q(s) -> str:
    return shlex.quote(str(s))


# ---- remote scripts -------------------------------------------------------------------------------------

_PROBE = r'''
import importlib.util, json, os, platform, shutil, sys, sysconfig
root, systemctl = sys.argv[1], sys.argv[2]
p = root
while not os.path.exists(p):
    p = os.path.dirname(p) or "/"
cur = os.path.join(root, "current")
print(json.dumps({
    "python": list(sys.version_info[:3]), "machine": platform.machine(), "platform": sysconfig.get_platform(),
    "venv": importlib.util.find_spec("ensurepip") is not None,
    "numpy": importlib.util.find_spec("numpy") is not None, "smbus2": importlib.util.find_spec("smbus2") is not None,
    "systemctl": shutil.which(systemctl) is not None, "rsync": shutil.which("rsync") is not None,
    "uid": os.getuid(), "free_bytes": shutil.disk_usage(p).free,
    "current": os.path.basename(os.readlink(cur)) if os.path.islink(cur) else None}))
'''

_CHECK = r'''
import json, sys
from softseg.realtime.rigconfig import load_rig_config
from softseg.realtime.link import load_key
from softseg.realtime.status import controller_sha256, file_sha256
from softseg.realtime.gains import load_nominal
import softseg, numpy, smbus2
import softseg.realtime.highlevel, softseg.realtime.lowlevel
cfg = load_rig_config(sys.argv[1])
load_key(cfg.link.key_file)
load_nominal(cfg.controller.params or None)
p = cfg.controller.params
print(json.dumps({"softseg": softseg.__version__, "numpy": numpy.__version__,
                  "controller_sha256": controller_sha256(cfg.controller.file),
                  "params_sha256": file_sha256(p) if p else "defaults"}))
'''


def _sudo(cfg, probe: dict | None) -> str:
    if not cfg.deploy.sudo or (probe or {}).get("uid") == 0 or cfg.deploy.user == "root":
        return ""
    return "sudo -n "


def _wheel_fits(name: str, machine: str, py: tuple) -> bool:
    """Does a wheel file name fit a host (machine from platform.machine(), CPython ``py``)?"""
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


def _preflight(remote: _Remote, cfg, wheels: list[str]) -> dict:
    h = remote.host
    r = remote.sh(f"{_q(cfg.deploy.python)} - {_q(h.root)} {_q(cfg.deploy.systemctl)} <<'PY'\n{_PROBE}\nPY",
                  timeout_s=60, check=False)
    if r.returncode == 255:
        raise SoftsegError(f"ssh failed: {_last_line(r.stderr)}")
    if r.returncode != 0:
        raise SoftsegError(f"{cfg.deploy.python} on the host did not run the probe: "
                           f"{_last_line(r.stderr) or _last_line(r.stdout)}")
    probe = json.loads(_last_line(r.stdout))
    py = tuple(probe["python"])
    problems = []
    if py < (3, 11):
        problems.append(f"Python {'.'.join(map(str, py))} is older than 3.11")
    if not probe["venv"]:
        problems.append("Python has no venv/ensurepip (apt install python3-venv)")
    if not probe["rsync"]:
        problems.append("rsync is missing (apt install rsync)")
    if cfg.deploy.service_manager == "systemd" and not probe["systemctl"]:
        problems.append(f"{cfg.deploy.systemctl} not found (use [deploy] service_manager = \"supervisor\" on hosts "
                        "without systemd)")
    for dep in ("numpy", "smbus2"):
        if not probe[dep] and not any(w.lower().startswith(dep) and _wheel_fits(w, probe["machine"], py)
                                      for w in wheels):
            problems.append(f"no {dep} for {probe['machine']} / cp{py[0]}{py[1]}: neither the system's (apt "
                            f"install python3-{dep}) nor a wheel in [deploy] wheelhouse (pip download "
                            f"--only-binary=:all: --python-version {py[0]}.{py[1]} --platform "
                            f"<manylinux tag for {probe['machine']}> -d WHEELHOUSE {dep})")
    if problems:
        raise SoftsegError("; ".join(problems))
    return probe


def _upload(remote: _Remote, bundle) -> bool:
    """rsync the bundle unless the release is already complete there; True if it was copied."""
    root, bid = remote.host.root, bundle.bundle_id
    rel = f"{root}/releases/{bid}"
    r = remote.sh(f"umask 077; mkdir -p {_q(root)}/releases && test -f {_q(rel)}/.complete && echo HAVE || true")
    if "HAVE" in r.stdout:
        return False
    remote.rsync(bundle.path, f"{rel}.partial")
    remote.sh(f"set -e; chmod 700 {_q(rel)}.partial; rm -rf {_q(rel)}; mv {_q(rel)}.partial {_q(rel)}")
    return True


def _install(remote: _Remote, cfg, bundle) -> dict:
    root = remote.host.root
    rel, venv = f"{root}/releases/{bundle.bundle_id}", f"{root}/venvs/{bundle.wheelset}"
    py = cfg.deploy.python
    script = f"""set -eu
umask 022
R={_q(rel)}; V={_q(venv)}
if [ ! -f "$V/.complete" ]; then
  rm -rf "$V"; mkdir -p {_q(root)}/venvs
  {_q(py)} -m venv --system-site-packages "$V"
  "$V/bin/python" -m pip install -q --disable-pip-version-check --no-index --no-deps "$R"/wheels/softseg-*.whl
  # numpy and smbus2: the system's (apt) or the bundle's wheels; never the internet
  "$V/bin/python" -m pip install -q --disable-pip-version-check --no-index --find-links "$R/wheels" numpy smbus2
  touch "$V/.complete"
  echo NEW_VENV
fi
ln -sfn ../../venvs/{_q(bundle.wheelset)} "$R/venv"
"$R/venv/bin/python" - "$R/rig.toml" <<'PY'
{_CHECK}
PY
touch "$R/.complete"
"""
    r = remote.sh(script, timeout_s=900)
    got = json.loads(_last_line(r.stdout))
    if got["controller_sha256"] != bundle.controller_sha256:
        raise SoftsegError(f"the host loads controller sha256 {got['controller_sha256'][:12]}, the bundle has "
                           f"{bundle.controller_sha256[:12]}")
    if got["params_sha256"] != bundle.manifest["params_sha256"]:
        raise SoftsegError(f"the host loads params sha256 {got['params_sha256'][:12]}, the bundle has "
                           f"{bundle.manifest['params_sha256'][:12]}")
    got["new_venv"] = "NEW_VENV" in r.stdout
    return got


def _activate(remote: _Remote, cfg, bundle_id: str, sudo: str) -> str | None:
    """Point ``current`` at the release and install the units; returns the previous release id."""
    root, role = remote.host.root, remote.host.role
    from softseg.realtime.bundle import UNITS

    unit = UNITS[role]
    script = f"""set -eu
R={_q(root)}
prev=$(readlink "$R/current" 2>/dev/null || true)
echo "PREV=$prev"
test -f "$R/releases/{bundle_id}/.complete"
mkdir -p "$R/state" "$R/telemetry"
ln -sfn releases/{bundle_id} "$R/current.new"
mv -T "$R/current.new" "$R/current"
"""
    if cfg.deploy.service_manager == "systemd":
        ctl, udir = _q(cfg.deploy.systemctl), _q(cfg.deploy.unit_dir)
        script += (f"{sudo}install -m 0644 \"$R/current/units/{unit}.service\" {udir}/{unit}.service\n"
                   f"{sudo}{ctl} daemon-reload\n{sudo}{ctl} enable {unit} >/dev/null 2>&1\n")
    r = remote.sh(script)
    prev = next((ln[5:] for ln in r.stdout.splitlines() if ln.startswith("PREV=")), "")
    return Path(prev).name if prev else None


def _service(remote: _Remote, cfg, action: str, sudo: str) -> None:
    """``action`` (stop, start, restart) the host's unit; with the supervisor, the same unit file."""
    from softseg.realtime.bundle import UNITS

    root, unit = remote.host.root, UNITS[remote.host.role]
    state = f"{root}/state"
    status_file = f"{state}/{remote.host.role}.json"
    if cfg.deploy.service_manager == "systemd":
        ctl = f"{sudo}{_q(cfg.deploy.systemctl)}"
        lines = ["set -e"]
        # stop and start, not restart: the old program's last status write must land before the file is removed
        if action in ("stop", "restart"):
            lines.append(f"{ctl} stop {unit}")
        if action in ("start", "restart"):
            lines += [f"rm -f {_q(status_file)}", f"{ctl} start {unit}"]
        remote.sh("\n".join(lines), timeout_s=60)
        return
    sup = f"{_q(root)}/current/venv/bin/python -m softseg.realtime.supervise"
    lines = ["set -e"]
    if action in ("stop", "restart"):
        lines.append(f"if [ -x {_q(root)}/current/venv/bin/python ]; then "
                     f"{sup} stop {unit} --state-dir {_q(state)}; fi")
    if action in ("start", "restart"):
        lines.append(f"rm -f {_q(status_file)}")
        lines.append(f"{sup} start {_q(root)}/current/units/{unit}.service --state-dir {_q(state)}")
    remote.sh("\n".join(lines), timeout_s=60)


def _restart_all(remotes: dict[str, _Remote], cfg, sudo: dict[str, str]) -> None:
    # the high level stops first (the low level's watchdog then holds the safe output), the low level
    # restarts before the high level starts sending
    _service(remotes["high"], cfg, "stop", sudo["high"])
    _service(remotes["low"], cfg, "restart", sudo["low"])
    _service(remotes["high"], cfg, "start", sudo["high"])


def _read_remote_status(remote: _Remote, cfg, sudo: str) -> dict:
    from softseg.realtime.bundle import UNITS

    root, role = remote.host.root, remote.host.role
    unit = UNITS[role]
    if cfg.deploy.service_manager == "systemd":
        unit_cmd = (f"{_q(cfg.deploy.systemctl)} show -p ActiveState,SubState,NRestarts,ExecMainPID {unit} "
                    "2>/dev/null | tr '\\n' ' ' || true")
    else:
        unit_cmd = (f"if [ -x {_q(root)}/current/venv/bin/python ]; then {_q(root)}/current/venv/bin/python -m "
                    f"softseg.realtime.supervise status {unit} --state-dir {_q(root)}/state || true; fi")
    script = f"""R={_q(root)}
echo "CURRENT=$(readlink "$R/current" 2>/dev/null || true)"
echo "UNIT=$({unit_cmd})"
echo "STATUS=$(cat "$R/state/{role}.json" 2>/dev/null || true)"
"""
    r = remote.sh(script, timeout_s=30, check=False)
    if r.returncode == 255:
        raise SoftsegError(f"ssh failed: {_last_line(r.stderr)}")
    out = {"current": None, "unit": {}, "status": None}
    for line in r.stdout.splitlines():
        key, _, value = line.partition("=")
        if key == "CURRENT":
            out["current"] = Path(value).name or None
        elif key == "UNIT":
            out["unit"] = _parse_unit_state(value, cfg.deploy.service_manager)
        elif key == "STATUS" and value:
            try:
                out["status"] = json.loads(value)
            except ValueError:
                out["status"] = None
    return out


def _parse_unit_state(text: str, manager: str) -> dict:
    text = text.strip()
    if manager == "systemd":
        kv = dict(item.split("=", 1) for item in text.split() if "=" in item)
        return {"state": kv.get("ActiveState", "unknown"), "sub": kv.get("SubState"),
                "restarts": int(kv["NRestarts"]) if kv.get("NRestarts", "").isdigit() else None}
    try:
        st = json.loads(text) if text else {"state": "inactive"}
    except ValueError:
        return {"state": "unknown"}
    return {"state": st.get("state"), "sub": st.get("result"), "restarts": st.get("restarts")}


# ---- health ------------------------------------------------------------------------------------------------

def judge_status(role: str, status: dict | None, cfg, *, bundle_id: str | None = None,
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


def _verify(remotes, cfg, sudo, bundle_id: str, controller_sha: str, timeout_s: float,
            params_sha: str | None = None) -> dict[str, dict]:
    """Wait for both statuses to show the bundle and a healthy first second; the statuses."""
    end = time.monotonic() + timeout_s
    pending = dict(remotes)
    done: dict[str, dict] = {}
    last: dict[str, list[str]] = {}
    while pending:
        for role, remote in list(pending.items()):
            got = _read_remote_status(remote, cfg, sudo[role])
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
        low = _read_remote_status(remotes["low"], cfg, sudo["low"])["status"] or {}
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


def _prune(remote: _Remote, keep: int, current: str, previous: str | None) -> None:
    root = remote.host.root
    protect = " ".join(_q(x) for x in (current, previous) if x)
    script = f"""R={_q(root)}
cd "$R/releases" 2>/dev/null || exit 0
# the current and the previous release always stay; then the newest others up to keep_releases in all
n=$(for p in {protect}; do [ -d "$p" ] && echo "$p"; done | wc -l)
for d in $(ls -1t); do
  case "$d" in *.partial) continue;; esac
  mine=0
  for p in {protect}; do [ "$d" = "$p" ] && mine=1; done
  [ $mine = 1 ] && continue
  if [ "$n" -lt {int(keep)} ]; then n=$((n+1)); else rm -rf "$d"; fi
done
used=$(for d in */venv; do readlink "$d" 2>/dev/null; done | xargs -n1 basename 2>/dev/null | sort -u)
cd "$R/venvs" 2>/dev/null || exit 0
for v in *; do echo "$used" | grep -qx "$v" || rm -rf "$v"; done
"""
    remote.sh(script, check=False)


# ---- the command ----------------------------------------------------------------------------------------

@dataclass
class DeployResult:
    """What a deploy (or a dry run) did."""

    plan: list[str]
    dry_run: bool
    bundle_id: str | None = None
    controller_sha256: str | None = None
    statuses: dict[str, dict] = field(default_factory=dict)
    previous: dict[str, str | None] = field(default_factory=dict)
    log_path: Path | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    def format(self) -> str:
        lines = list(self.plan)
        for role, got in self.statuses.items():
            st = got.get("status") or {}
            fs = st.get("first_second") or {}
            if role == "low":
                t = (f"{fs.get('n')} periods, overruns {fs.get('overruns')}, jitter p99 "
                     f"{fs.get('jitter_us_p99', math.nan):.1f} us")
            else:
                t = (f"{fs.get('n')} frames at {fs.get('rate_hz', math.nan):.1f} Hz, frame->command p99 "
                     f"{fs.get('frame_to_send_us_p99', math.nan):.0f} us")
            lines.append(f"  verified {role:<5} bundle {st.get('bundle')}  controller "
                         f"{str(st.get('controller_sha256'))[:12]}  first second: {t}")
        if self.log_path:
            lines.append(f"  log            {self.log_path}")
        return "\n".join(lines)


def _parallel(fn, items: dict):
    """Run ``fn(key, value)`` for every item at once; {key: result}; the first error (with its key) is raised."""
    with concurrent.futures.ThreadPoolExecutor(len(items)) as ex:
        futs = {k: ex.submit(fn, k, v) for k, v in items.items()}
        out, err = {}, None
        for k, f in futs.items():
            try:
                out[k] = f.result()
            except SoftsegError as e:
                err = err or (k, e)
    if err:
        raise _Failed(*err)
    return out


class _Failed(Exception):
    def __init__(self, role, error):
        super().__init__(str(error))
        self.role, self.error = role, error


def deploy(rig_path, controller_path, *, params_path=None, dry_run: bool = False, work_dir=None, say=print,
           softseg_wheel_path=None) -> DeployResult:
    """Deploy ``controller_path`` with this softseg to the rig of ``rig_path``; see the module docstring.

    Parameters
    ----------
    rig_path : path
        rig.toml (``[deploy]`` says how to reach the Pis).
    controller_path : path
        controller.toml from ``softseg design``.
    params_path : path, optional
        params.toml the controller was designed for (default rig.toml's ``[controller] params``); it
        goes along as the high level's nominal model.  Refused if controller.toml's ``[design]
        params_sha256`` names another file, and required when it names one.
    dry_run : bool
        Check, probe the hosts (read only) and print the plan; change nothing.
    work_dir : path, optional
        Bundles and logs (default ``./softseg-out/deploy``).
    say : callable
        Progress lines.

    Returns
    -------
    DeployResult

    Raises
    ------
    DeployError
        A step failed; its message names the step and the host, and what the rollback did.
    """
    from softseg.files import read_toml
    from softseg.realtime.bundle import build_bundle
    from softseg.realtime.gains import check_gains, gains_hash, load_gains
    from softseg.realtime.link import LinkError, create_key_file, load_key
    from softseg.realtime.rigconfig import load_rig_config

    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    rig_path, controller_path = Path(rig_path), Path(controller_path)
    # ---- 1 check
    cfg = load_rig_config(rig_path)
    raw = read_toml(rig_path, "rig configuration")
    gains = load_gains(controller_path)
    check_gains(gains, str(controller_path))
    ctrl_sha = gains_hash(gains)
    params_sha, params_note = _check_params(controller_path, params_path or cfg.controller.params or None)
    key_path = Path(cfg.link.key_file)
    key_note = f"{key_path} (0600, not shown)"
    if not key_path.exists():
        if dry_run:
            key_note = f"{key_path} would be created (0600)"
        else:
            try:
                create_key_file(key_path)
            except LinkError as e:
                raise DeployError(str(e), "check") from None
            key_note = f"{key_path} created (0600, not shown)"
    key = None
    if key_path.exists():
        try:
            key = load_key(key_path)
        except LinkError as e:
            raise DeployError(str(e), "check") from None
    work = Path(work_dir) if work_dir else Path.cwd() / "softseg-out" / "deploy"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    log = _Log(None if dry_run else work / f"deploy-{stamp}.log", say)
    hosts = hosts_of(cfg)
    remotes = {role: _Remote(h, log) for role, h in hosts.items()}
    house = sorted(p.name for p in Path(cfg.deploy.wheelhouse).glob("*.whl")) if cfg.deploy.wheelhouse else []
    if cfg.deploy.wheelhouse and not Path(cfg.deploy.wheelhouse).is_dir():
        raise DeployError(f"{rig_path}: deploy.wheelhouse = {str(cfg.deploy.wheelhouse)!r} is not a folder", "check")
    plan = [f"deploy {'plan (dry run: nothing is changed)' if dry_run else 'to the rig'} {cfg.name!r} ({rig_path})",
            f"  controller     {cfg.controller.name}, {controller_path}, sha256 {ctrl_sha[:16]}",
            f"  nominal plant  {params_note}",
            f"  link key       {key_note}",
            f"  wheels         softseg (this one) + {', '.join(house) or 'none from a wheelhouse'}"]
    timings["check"] = time.perf_counter() - t_all
    # ---- 3 preflight (read only; before the bundle so that a dry run builds nothing)
    t0 = time.perf_counter()
    wheel_names = ["softseg-0-py3-none-any.whl", *house]
    try:
        probes = _parallel(lambda role, r: _preflight(r, cfg, wheel_names), remotes)
    except _Failed as f:
        raise DeployError(f"deploy failed at step preflight on {hosts[f.role].label}: {f.error}", "preflight",
                          hosts[f.role].label) from None
    timings["preflight"] = time.perf_counter() - t0
    for role, h in hosts.items():
        p = probes[role]
        plan.append(f"  {role:<14} {h.target}:{h.port} {h.root} ({cfg.deploy.service_manager}): Python "
                    f"{'.'.join(map(str, p['python']))} {p['machine']}, current release {p['current'] or 'none'}")
    plan.append("  steps          bundle, upload, install (venv per wheel set), activate, restart (stop high, "
                "restart low, start high), verify (bundle, controller hash, first second), prune "
                f"(keep {cfg.deploy.keep_releases})")
    if dry_run:
        return DeployResult(plan, True, controller_sha256=ctrl_sha, timings_s=timings)
    sudo = {role: _sudo(cfg, probes[role]) for role in ROLES}
    # ---- 2 bundle
    t0 = time.perf_counter()
    try:
        bundle = build_bundle(cfg, controller_path, work / "bundles", raw_rig=raw, key=key,
                              softseg_wheel_path=softseg_wheel_path, params_file=params_path or cfg.controller.params
                              or None)
    except SoftsegError as e:
        raise DeployError(f"deploy failed at step bundle: {e}", "bundle") from None
    timings["bundle"] = time.perf_counter() - t0
    say(f"bundle {bundle.bundle_id} ({bundle.path}): controller {ctrl_sha[:12]}, wheel set {bundle.wheelset}")
    plan.insert(1, f"  bundle         {bundle.bundle_id} ({bundle.path})")

    def step(name, fn):
        t = time.perf_counter()
        try:
            res = _parallel(fn, remotes)
        except _Failed as f:
            raise DeployError(f"deploy failed at step {name} on {hosts[f.role].label}: {f.error}", name,
                              hosts[f.role].label) from None
        timings[name] = time.perf_counter() - t
        return res

    # ---- 4, 5: nothing that runs changes yet
    copied = step("upload", lambda role, r: _upload(r, bundle))
    say("uploaded: " + ", ".join(f"{k} {'copied' if v else 'already there'}" for k, v in copied.items()))
    installed = step("install", lambda role, r: _install(r, cfg, bundle))
    say("installed: " + ", ".join(f"{k} {'new venv' if v['new_venv'] else 'venv reused'}"
                                   for k, v in installed.items()))
    # ---- 6-8, with rollback
    previous: dict[str, str | None] = {}
    stage = "activate"
    try:
        t0 = time.perf_counter()
        for role in ROLES:
            previous[role] = _activate(remotes[role], cfg, bundle.bundle_id, sudo[role])
        timings["activate"] = time.perf_counter() - t0
        stage = "restart"
        t0 = time.perf_counter()
        _restart_all(remotes, cfg, sudo)
        timings["restart"] = time.perf_counter() - t0
        stage = "verify"
        t0 = time.perf_counter()
        statuses = _verify(remotes, cfg, sudo, bundle.bundle_id, ctrl_sha, cfg.deploy.verify_timeout_s, params_sha)
        timings["verify"] = time.perf_counter() - t0
    except SoftsegError as e:
        host = getattr(e, "host", None)
        where = f" on {host}" if host else ""
        msg = str(e)
        if msg.startswith(f"{host}: "):
            msg = msg[len(host) + 2:]
        rb = _rollback(remotes, cfg, sudo, previous, log)
        raise DeployError(f"deploy failed at step {stage}{where}: {msg}; {rb}", stage, host, rb) from None
    t0 = time.perf_counter()
    for role in ROLES:
        _prune(remotes[role], cfg.deploy.keep_releases, bundle.bundle_id, previous.get(role))
    timings["prune"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_all
    log.write(json.dumps({"deployed": bundle.bundle_id, "previous": previous, "timings_s": timings}))
    return DeployResult(plan, False, bundle.bundle_id, ctrl_sha, statuses, previous, log.path, timings)


def _check_params(controller_path: Path, params_path) -> tuple[str, str]:
    """(sha256 or "defaults", plan text) of the nominal plant; refuses one that is not what the design used."""
    from softseg.realtime.gains import designed_params_sha256, load_nominal
    from softseg.realtime.status import file_sha256

    designed = designed_params_sha256(controller_path)
    if params_path is None:
        if designed not in (None, "defaults"):
            raise DeployError(f"{controller_path} was designed for a params file (sha256 {designed[:12]}): "
                              "pass it with --params", "check")
        return "defaults", "the documented plant (no params file)"
    params_path = Path(params_path)
    load_nominal(params_path)
    sha = file_sha256(params_path)
    if designed is not None and designed != sha:
        what = "the documented plant (no params file)" if designed == "defaults" else f"sha256 {designed[:12]}"
        raise DeployError(f"{params_path} (sha256 {sha[:12]}) is not the plant {controller_path} was designed "
                          f"for ({what})", "check")
    return sha, f"{params_path}, sha256 {sha[:16]}"


def _rollback(remotes, cfg, sudo, previous: dict[str, str | None], log: _Log) -> str:
    """Put every host back on its previous release and check it runs; a sentence for the error message."""
    if not previous or not any(previous.values()):
        for role in ("high", "low"):
            try:
                _service(remotes[role], cfg, "stop", sudo[role])
            except SoftsegError as e:
                log.write(f"rollback: stop {role}: {e}")
        return "no previous bundle to roll back to: the units are stopped (the low level's stop action wrote " \
               "the safe output)"
    prev_ids = {role: previous.get(role) for role in ROLES}
    try:
        for role in ROLES:
            if prev_ids[role]:
                _activate(remotes[role], cfg, prev_ids[role], sudo[role])
        _restart_all(remotes, cfg, sudo)
        ids = set(prev_ids.values())
        if len(ids) == 1:
            pid = ids.pop()
            sha = json.loads(remotes["high"].sh(f"cat {_q(remotes['high'].host.root)}/releases/{pid}/manifest.json"
                                                ).stdout)["controller_sha256"]
            _verify(remotes, cfg, sudo, pid, sha, cfg.deploy.verify_timeout_s)
            return f"rolled back to bundle {pid} (verified: controller sha256 {sha[:12]} running on both hosts)"
        return f"rolled back to the previous bundles {prev_ids} (different per host: not verified)"
    except SoftsegError as e:
        return f"the rollback to {prev_ids} failed too: {e}"


# ---- rig status -----------------------------------------------------------------------------------------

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


def rig_status(rig_path) -> RigStatus:
    """Ask both hosts what they run (read only)."""
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(rig_path)
    hosts = hosts_of(cfg)
    log = _Log(None, print)
    got, errors, problems = {}, {}, {}
    for role, h in hosts.items():
        try:
            got[role] = _read_remote_status(_Remote(h, log), cfg, _sudo(cfg, None))
            problems[role] = judge_status(role, got[role]["status"], cfg)
        except SoftsegError as e:
            errors[role] = str(e)
    return RigStatus(hosts, got, errors, problems)
