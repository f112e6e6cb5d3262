"""What deploy and ``rig status`` do on a Pi, each a shell script sent over ssh (stdlib only).

The probe (read only), upload, install, activate, service actions, the status read and the prune;
see docs/rig.md, "Deploying".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from softseg.deploy.bundle import Bundle
from softseg.deploy.remote import Remote, last_line, shq
from softseg.deploy.units import UNITS
from softseg.deploy.wheels import wheel_fits
from softseg.errors import SoftsegError
from softseg.files import parse_json
from softseg.realtime.rigconfig import RigConfig

__all__ = ["sudo_prefix", "preflight", "upload", "install", "activate", "service", "restart_all",
           "read_remote_status", "prune"]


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

def sudo_prefix(cfg: RigConfig, probe: dict[str, Any] | None) -> str:
    """``sudo -n `` when the units need root and the deploy user is not root, else ""."""
    if not cfg.deploy.sudo or (probe or {}).get("uid") == 0 or cfg.deploy.user == "root":
        return ""
    return "sudo -n "


def preflight(remote: Remote, cfg: RigConfig, wheels: list[str]) -> dict[str, Any]:
    h = remote.host
    r = remote.sh(f"{shq(cfg.deploy.python)} - {shq(h.root)} {shq(cfg.deploy.systemctl)} <<'PY'\n{_PROBE}\nPY",
                  timeout_s=60, check=False)
    if r.returncode == 255:
        raise SoftsegError(f"ssh failed: {last_line(r.stderr)}")
    if r.returncode != 0:
        raise SoftsegError(f"{cfg.deploy.python} on the host did not run the probe: "
                           f"{last_line(r.stderr) or last_line(r.stdout)}")
    probe: dict[str, Any] = parse_json(last_line(r.stdout), f"{remote.host.role}: the host's answer")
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
        if not probe[dep] and not any(w.lower().startswith(dep) and wheel_fits(w, probe["machine"], py)
                                      for w in wheels):
            problems.append(f"no {dep} for {probe['machine']} / cp{py[0]}{py[1]}: neither the system's (apt "
                            f"install python3-{dep}) nor a wheel in [deploy] wheelhouse (pip download "
                            f"--only-binary=:all: --python-version {py[0]}.{py[1]} --platform "
                            f"<manylinux tag for {probe['machine']}> -d WHEELHOUSE {dep})")
    if problems:
        raise SoftsegError("; ".join(problems))
    return probe


def upload(remote: Remote, bundle: Bundle) -> bool:
    """rsync the bundle unless the release is already complete there; True if it was copied."""
    root, bid = remote.host.root, bundle.bundle_id
    rel = f"{root}/releases/{bid}"
    r = remote.sh(f"umask 077; mkdir -p {shq(root)}/releases && test -f {shq(rel)}/.complete && echo HAVE || true")
    if "HAVE" in r.stdout:
        return False
    remote.rsync(bundle.path, f"{rel}.partial")
    remote.sh(f"set -e; chmod 700 {shq(rel)}.partial; rm -rf {shq(rel)}; mv {shq(rel)}.partial {shq(rel)}")
    return True


def install(remote: Remote, cfg: RigConfig, bundle: Bundle) -> dict[str, Any]:
    """The venv of the bundle's wheel set (made once), then the host loads the release: what it reports."""
    root = remote.host.root
    rel, venv = f"{root}/releases/{bundle.bundle_id}", f"{root}/venvs/{bundle.wheelset}"
    py = cfg.deploy.python
    script = f"""set -eu
umask 022
R={shq(rel)}; V={shq(venv)}
if [ ! -f "$V/.complete" ]; then
  rm -rf "$V"; mkdir -p {shq(root)}/venvs
  {shq(py)} -m venv --system-site-packages "$V"
  "$V/bin/python" -m pip install -q --disable-pip-version-check --no-index --no-deps "$R"/wheels/softseg-*.whl
  # numpy and smbus2: the system's (apt) or the bundle's wheels; never the internet
  "$V/bin/python" -m pip install -q --disable-pip-version-check --no-index --find-links "$R/wheels" numpy smbus2
  touch "$V/.complete"
  echo NEW_VENV
fi
ln -sfn ../../venvs/{shq(bundle.wheelset)} "$R/venv"
"$R/venv/bin/python" -m softseg.realtime.install_check "$R/rig.toml"
touch "$R/.complete"
"""
    r = remote.sh(script, timeout_s=900)
    got: dict[str, Any] = parse_json(last_line(r.stdout), f"{remote.host.role}: the host's answer")
    if got["controller_sha256"] != bundle.controller_sha256:
        raise SoftsegError(f"the host loads controller sha256 {got['controller_sha256'][:12]}, the bundle has "
                           f"{bundle.controller_sha256[:12]}")
    if got["params_sha256"] != bundle.manifest["params_sha256"]:
        raise SoftsegError(f"the host loads params sha256 {got['params_sha256'][:12]}, the bundle has "
                           f"{bundle.manifest['params_sha256'][:12]}")
    got["new_venv"] = "NEW_VENV" in r.stdout
    return got


def activate(remote: Remote, cfg: RigConfig, bundle_id: str, sudo: str) -> str | None:
    """Point ``current`` at the release and install the units; returns the previous release id."""
    root, role = remote.host.root, remote.host.role
    unit = UNITS[role]
    script = f"""set -eu
R={shq(root)}
prev=$(readlink "$R/current" 2>/dev/null || true)
echo "PREV=$prev"
test -f "$R/releases/{bundle_id}/.complete"
mkdir -p "$R/state" "$R/telemetry"
ln -sfn releases/{bundle_id} "$R/current.new"
mv -T "$R/current.new" "$R/current"
"""
    if cfg.deploy.service_manager == "systemd":
        ctl, udir = shq(cfg.deploy.systemctl), shq(cfg.deploy.unit_dir)
        script += (f"{sudo}install -m 0644 \"$R/current/units/{unit}.service\" {udir}/{unit}.service\n"
                   f"{sudo}{ctl} daemon-reload\n{sudo}{ctl} enable {unit} >/dev/null 2>&1\n")
    r = remote.sh(script)
    prev = next((ln[5:] for ln in r.stdout.splitlines() if ln.startswith("PREV=")), "")
    return Path(prev).name if prev else None


def service(remote: Remote, cfg: RigConfig, action: str, sudo: str) -> None:
    """``action`` (stop, start, restart) the host's unit; with the supervisor, the same unit file."""
    root, unit = remote.host.root, UNITS[remote.host.role]
    state = f"{root}/state"
    status_file = f"{state}/{remote.host.role}.json"
    if cfg.deploy.service_manager == "systemd":
        ctl = f"{sudo}{shq(cfg.deploy.systemctl)}"
        lines = ["set -e"]
        # stop and start, not restart: the old program's last status write must land before the file is removed
        if action in ("stop", "restart"):
            lines.append(f"{ctl} stop {unit}")
        if action in ("start", "restart"):
            # a unit that crash-looped into start-limit-hit (a release that failed verify) refuses "start" until
            # its failed state is reset: the rollback's start of the previous release needs this
            lines += [f"rm -f {shq(status_file)}", f"{ctl} reset-failed {unit} >/dev/null 2>&1 || true",
                      f"{ctl} start {unit}"]
        remote.sh("\n".join(lines), timeout_s=60)
        return
    sup = f"{shq(root)}/current/venv/bin/python -m softseg.realtime.supervise"
    if action in ("stop", "restart"):
        # judged here from the state it prints, not from its exit status: the supervisor of a release deployed
        # of an older release exits 1 for a unit that is stopped but "failed" (crash-looped into start-limit-hit)
        r = remote.sh(f"if [ -x {shq(root)}/current/venv/bin/python ]; then {sup} stop {unit} --state-dir "
                      f"{shq(state)}; else echo '{{\"state\": \"inactive\"}}'; fi", timeout_s=60, check=False)
        try:
            st = parse_json(last_line(r.stdout), f"{remote.host.role}: the host's answer", allow_nan=True)
        except SoftsegError:
            raise SoftsegError(f"stopping {unit}: {last_line(r.stderr) or f'exit status {r.returncode}'}") from None
        if st.get("state") in ("active", "activating", "deactivating") or st.get("result") == "stop-timeout":
            raise SoftsegError(f"{unit} did not stop: state {st.get('state')} ({st.get('result')})")
    if action in ("start", "restart"):
        # as with systemd above: a unit that crash-looped into start-limit-hit is reset before it is started
        # again (the rollback after a release that failed verify), whichever release's supervisor reads it
        remote.sh(f"set -e\nrm -f {shq(status_file)}\n"
                  f"{sup} reset-failed {unit} --state-dir {shq(state)} >/dev/null 2>&1 || true\n"
                  f"{sup} start {shq(root)}/current/units/{unit}.service --state-dir {shq(state)}", timeout_s=60)


def restart_all(remotes: dict[str, Remote], cfg: RigConfig, sudo: dict[str, str]) -> None:
    """Stop the high level, restart the low level, start the high level."""
    # the high level stops first (the low level's watchdog then holds the safe output), the low level
    # restarts before the high level starts sending
    service(remotes["high"], cfg, "stop", sudo["high"])
    service(remotes["low"], cfg, "restart", sudo["low"])
    service(remotes["high"], cfg, "start", sudo["high"])


def read_remote_status(remote: Remote, cfg: RigConfig, sudo: str) -> dict[str, Any]:
    """The host's current release, its unit's state and its program's status file (None when there is none)."""
    root, role = remote.host.root, remote.host.role
    unit = UNITS[role]
    if cfg.deploy.service_manager == "systemd":
        unit_cmd = (f"{shq(cfg.deploy.systemctl)} show -p ActiveState,SubState,NRestarts,ExecMainPID {unit} "
                    "2>/dev/null | tr '\\n' ' ' || true")
    else:
        unit_cmd = (f"if [ -x {shq(root)}/current/venv/bin/python ]; then {shq(root)}/current/venv/bin/python -m "
                    f"softseg.realtime.supervise status {unit} --state-dir {shq(root)}/state || true; fi")
    script = f"""R={shq(root)}
echo "CURRENT=$(readlink "$R/current" 2>/dev/null || true)"
echo "UNIT=$({unit_cmd})"
echo "STATUS=$(cat "$R/state/{role}.json" 2>/dev/null || true)"
"""
    r = remote.sh(script, timeout_s=30, check=False)
    if r.returncode == 255:
        raise SoftsegError(f"ssh failed: {last_line(r.stderr)}")
    out: dict[str, Any] = {"current": None, "unit": {}, "status": None}
    for line in r.stdout.splitlines():
        key, _, value = line.partition("=")
        if key == "CURRENT":
            out["current"] = Path(value).name or None
        elif key == "UNIT":
            out["unit"] = _parse_unit_state(value, cfg.deploy.service_manager)
        elif key == "STATUS" and value:
            try:
                out["status"] = parse_json(value, "status", allow_nan=True)
            except SoftsegError:
                out["status"] = None
    return out


def _parse_unit_state(text: str, manager: str) -> dict[str, Any]:
    text = text.strip()
    if manager == "systemd":
        kv = dict(item.split("=", 1) for item in text.split() if "=" in item)
        return {"state": kv.get("ActiveState", "unknown"), "sub": kv.get("SubState"),
                "restarts": int(kv["NRestarts"]) if kv.get("NRestarts", "").isdigit() else None}
    try:
        st = parse_json(text, "supervisor state", allow_nan=True) if text else {"state": "inactive"}
    except SoftsegError:
        return {"state": "unknown"}
    return {"state": st.get("state"), "sub": st.get("result"), "restarts": st.get("restarts")}


def prune(remote: Remote, keep: int, current: str, previous: str | None) -> None:
    root = remote.host.root
    protect = " ".join(shq(x) for x in (current, previous) if x)
    script = f"""R={shq(root)}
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
