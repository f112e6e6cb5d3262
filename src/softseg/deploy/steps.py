"""``softseg deploy`` as a list of steps over one context, run in order; each named in the log and in an error.

check, bundle, preflight, upload, install, activate, restart, verify, prune: a failure in activate, restart
or verify rolls every host back to its previous release; a failure before changes nothing that runs.
``dry_run`` stops after preflight; ``offline`` (with ``dry_run``) also leaves preflight out, so no host is
contacted.  What each step does: docs/rig.md, "Deploying".
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from softseg.deploy.bundle import Bundle, build_bundle
from softseg.deploy.health import verify
from softseg.deploy.hostops import (
    activate,
    install,
    preflight,
    prune,
    restart_all,
    service,
    sudo_prefix,
    upload,
)
from softseg.deploy.remote import (
    CONNECT_TIMEOUT_S,
    ROLES,
    DeployError,
    DeployLog,
    Host,
    HostFailed,
    Remote,
    hosts_of,
    parallel,
    shq,
)
from softseg.deploy.units import UNITS
from softseg.errors import SoftsegError
from softseg.files import default_out, file_sha256, read_toml
from softseg.realtime.gains import check_gains, designed_params_sha256, gains_hash, load_gains, load_nominal
from softseg.realtime.link import create_key_file, load_key
from softseg.realtime.rigconfig import load_rig_config

__all__ = ["DeployContext", "DeployResult", "Step", "STEPS", "steps_for", "describe", "deploy", "check_params"]


@dataclass
class DeployContext:
    """What the steps share: the request, then what each step found or made (filled in step order)."""

    rig_path: Path
    controller_path: Path
    params_path: Path | None = None
    dry_run: bool = False
    offline: bool = False
    work_dir: Path | None = None
    say: Callable[[str], object] = print
    softseg_wheel_path: Path | None = None
    # check
    cfg: Any = None
    raw: dict[str, Any] = field(default_factory=dict)
    ctrl_sha: str = ""
    params_sha: str = "defaults"
    params_file: Path | None = None
    key: bytes | None = None
    hosts: dict[str, Host] = field(default_factory=dict)
    remotes: dict[str, Remote] = field(default_factory=dict)
    log: DeployLog = field(default_factory=lambda: DeployLog(None))
    house: list[str] = field(default_factory=list)
    plan: list[str] = field(default_factory=list)
    # bundle
    bundle: Bundle | None = None
    scratch: tempfile.TemporaryDirectory[str] | None = None
    # preflight
    probes: dict[str, dict[str, Any]] = field(default_factory=dict)
    sudo: dict[str, str] = field(default_factory=dict)
    # activate .. verify
    previous: dict[str, str | None] = field(default_factory=dict)
    statuses: dict[str, dict[str, Any]] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def the_bundle(self) -> Bundle:
        if self.bundle is None:
            raise SoftsegError("no bundle yet (the bundle step runs before this one)")
        return self.bundle


@dataclass(frozen=True)
class Step:
    """One deploy step: ``run(ctx)`` returns a line for the progress output (or "")."""

    name: str
    run: Callable[[DeployContext], str]
    local: bool            # contacts no host
    rollback: bool = False  # a failure puts every host back on its previous release


# ---- the steps, in the order they run ------------------------------------------------------------------------

def check(ctx: DeployContext) -> str:
    """rig.toml (refused if it holds key material), controller.toml, the nominal plant, the link key, the wheelhouse."""
    ctx.cfg = cfg = load_rig_config(ctx.rig_path)
    ctx.raw = read_toml(ctx.rig_path, "rig configuration")
    gains = load_gains(ctx.controller_path)
    check_gains(gains, str(ctx.controller_path))
    ctx.ctrl_sha = gains_hash(gains)
    ctx.params_file = Path(ctx.params_path or cfg.controller.params) if (ctx.params_path or cfg.controller.params) \
        else None
    ctx.params_sha, params_note = check_params(ctx.controller_path, ctx.params_file)
    key_path = Path(cfg.link.key_file)
    key_note = f"{key_path} (0600, not shown)"
    if not key_path.exists():
        if ctx.dry_run:
            key_note = f"{key_path} would be created (0600)"
        else:
            create_key_file(key_path)
            key_note = f"{key_path} created (0600, not shown)"
    if key_path.exists():
        ctx.key = load_key(key_path)
    if cfg.deploy.wheelhouse and not Path(cfg.deploy.wheelhouse).is_dir():
        raise SoftsegError(f"{ctx.rig_path}: deploy.wheelhouse = {str(cfg.deploy.wheelhouse)!r} is not a folder")
    ctx.house = sorted(p.name for p in Path(cfg.deploy.wheelhouse).glob("*.whl")) if cfg.deploy.wheelhouse else []
    work = _work(ctx)
    ctx.log = DeployLog(None if ctx.dry_run else work / f"deploy-{time.strftime('%Y%m%d-%H%M%S')}.log")
    ctx.hosts = hosts_of(cfg)
    ctx.remotes = {role: Remote(h, ctx.log) for role, h in ctx.hosts.items()}
    what = "plan (dry run: nothing is changed" + (", no host contacted)" if ctx.offline else ")") if ctx.dry_run \
        else "to the rig"
    ctx.plan = [f"deploy {what} {cfg.name!r} ({ctx.rig_path})",
                f"  controller     {cfg.controller.name}, {ctx.controller_path}, sha256 {ctx.ctrl_sha[:16]}",
                f"  nominal plant  {params_note}",
                f"  link key       {key_note}",
                f"  wheels         softseg (this one) + {', '.join(ctx.house) or 'none from a wheelhouse'}"]
    return f"rig {cfg.name!r}, controller sha256 {ctx.ctrl_sha[:12]}, link key {key_note}"


def make_bundle(ctx: DeployContext) -> str:
    """The bundle, built here: wheels, controller, params, rig.toml for the Pis, key, units, manifest."""
    if ctx.dry_run and ctx.work_dir is None:
        # a rehearsal writes nothing into the working directory: the bundle is built, shown, and removed
        ctx.scratch = tempfile.TemporaryDirectory(prefix="softseg-deploy-dry-run-")
        out, where = Path(ctx.scratch.name), "a temporary folder, removed after the dry run"
    else:
        out = _work(ctx) / "bundles"
        where = str(out)
    key, placeholder = (ctx.key, False) if ctx.key is not None else (os.urandom(32), True)
    b = ctx.bundle = build_bundle(ctx.cfg, ctx.controller_path, out, raw_rig=ctx.raw, key=key,
                                  softseg_wheel_path=ctx.softseg_wheel_path, params_file=ctx.params_file)
    note = "; with a placeholder key: the real bundle id will differ" if placeholder else ""
    ctx.plan.append(f"  bundle         {b.bundle_id} ({where}{note})")
    ctx.plan.append(f"  wheel set      {b.wheelset}: {', '.join(b.wheels)}")
    for role in ROLES:
        unit = (b.path / "units" / f"{UNITS[role]}.service").read_text()
        start = next(ln for ln in unit.splitlines() if ln.startswith("ExecStart="))
        ctx.plan.append(f"  unit {role:<9} {UNITS[role]}.service ({ctx.cfg.deploy.service_manager}): {start}")
    return f"bundle {b.bundle_id} ({b.path}): controller {ctx.ctrl_sha[:12]}, wheel set {b.wheelset}"


def probe_hosts(ctx: DeployContext) -> str:
    """ssh to both hosts at once (read only): Python >= 3.11 with venv, rsync, systemd if asked for, numpy/smbus2."""
    for role, h in ctx.hosts.items():
        ctx.say(f"probing {role} ({h.target}:{h.port}, timeout {CONNECT_TIMEOUT_S} s)…")
    wheel_names = ctx.the_bundle.wheels      # softseg's and the wheelhouse's
    ctx.probes = parallel(lambda role, r: preflight(r, ctx.cfg, wheel_names), ctx.remotes)
    ctx.sudo = {role: sudo_prefix(ctx.cfg, ctx.probes[role]) for role in ROLES}
    for role, h in ctx.hosts.items():
        p = ctx.probes[role]
        ctx.plan.append(f"  {role:<14} {h.target}:{h.port} {h.root} ({ctx.cfg.deploy.service_manager}): Python "
                        f"{'.'.join(map(str, p['python']))} {p['machine']}, current release {p['current'] or 'none'}")
    return ", ".join(f"{role} Python {'.'.join(map(str, p['python']))} {p['machine']}"
                     for role, p in ctx.probes.items())


def upload_bundle(ctx: DeployContext) -> str:
    """rsync to ``<root>/releases/<bundle>.partial``, renamed when complete (skipped when already there)."""
    copied = parallel(lambda role, r: upload(r, ctx.the_bundle), ctx.remotes)
    return "uploaded: " + ", ".join(f"{k} {'copied' if v else 'already there'}" for k, v in copied.items())


def install_release(ctx: DeployContext) -> str:
    """A venv per wheel set (no index), reused when unchanged; the host loads the release and reports its hashes."""
    installed = parallel(lambda role, r: install(r, ctx.cfg, ctx.the_bundle), ctx.remotes)
    return "installed: " + ", ".join(f"{k} {'new venv' if v['new_venv'] else 'venv reused'}"
                                     for k, v in installed.items())


def activate_release(ctx: DeployContext) -> str:
    """``<root>/current`` switched atomically to the release, the units installed; the previous release kept."""
    for role in ROLES:      # one after the other: ctx.previous says which hosts the rollback must switch back
        ctx.previous[role] = activate(ctx.remotes[role], ctx.cfg, ctx.the_bundle.bundle_id, ctx.sudo[role])
    return "previous release: " + ", ".join(f"{k} {v or 'none'}" for k, v in ctx.previous.items())


def restart_units(ctx: DeployContext) -> str:
    """Stop the high level, restart the low level, start the high level."""
    restart_all(ctx.remotes, ctx.cfg, ctx.sudo)
    return "high stopped, low restarted, high started"


def verify_release(ctx: DeployContext) -> str:
    """Both status files name the bundle and the hashes with a healthy first second; commands are accepted."""
    ctx.statuses = verify(ctx.remotes, ctx.cfg, ctx.sudo, ctx.the_bundle.bundle_id, ctx.ctrl_sha,
                          ctx.cfg.deploy.verify_timeout_s, ctx.params_sha)
    return "both hosts run the bundle"


def prune_releases(ctx: DeployContext) -> str:
    """Old releases beyond ``keep_releases`` and unused venvs removed (the current and the previous stay)."""
    for role in ROLES:
        prune(ctx.remotes[role], ctx.cfg.deploy.keep_releases, ctx.the_bundle.bundle_id, ctx.previous.get(role))
    return f"kept {ctx.cfg.deploy.keep_releases} releases"


STEPS: tuple[Step, ...] = (
    Step("check", check, local=True),
    Step("bundle", make_bundle, local=True),
    Step("preflight", probe_hosts, local=False),
    Step("upload", upload_bundle, local=False),
    Step("install", install_release, local=False),
    Step("activate", activate_release, local=False, rollback=True),
    Step("restart", restart_units, local=False, rollback=True),
    Step("verify", verify_release, local=False, rollback=True),
    Step("prune", prune_releases, local=False),
)


def steps_for(dry_run: bool, offline: bool) -> list[Step]:
    """The steps a deploy runs: all; a dry run up to preflight; an offline dry run only the local ones."""
    if offline and not dry_run:
        raise DeployError("offline is for a dry run only (--dry-run --offline): a deploy must reach the hosts",
                          "check")
    if offline:
        return [s for s in STEPS if s.local]
    if dry_run:
        return list(STEPS[:[s.name for s in STEPS].index("preflight") + 1])
    return list(STEPS)


# ---- the runner -------------------------------------------------------------------------------------------

@dataclass
class DeployResult:
    """What a deploy (or a dry run) did."""

    plan: list[str]
    dry_run: bool
    bundle_id: str | None = None
    controller_sha256: str | None = None
    statuses: dict[str, dict[str, Any]] = field(default_factory=dict)
    previous: dict[str, str | None] = field(default_factory=dict)
    log_path: Path | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    steps: list[str] = field(default_factory=list)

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


def deploy(rig_path: str | os.PathLike[str], controller_path: str | os.PathLike[str], *,
           params_path: str | os.PathLike[str] | None = None, dry_run: bool = False, offline: bool = False,
           work_dir: str | os.PathLike[str] | None = None, say: Callable[[str], object] = print,
           softseg_wheel_path: str | os.PathLike[str] | None = None) -> DeployResult:
    """Deploy ``controller_path`` with this softseg to the rig of ``rig_path``: :data:`STEPS` in order.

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
        Check, build the bundle (in a temporary folder unless ``work_dir`` is given), probe the hosts
        (read only) and print the plan; change nothing.
    offline : bool
        With ``dry_run``: contact no host (no preflight).
    work_dir : path, optional
        Bundles and logs (default ``./softseg-out/deploy``).
    say : callable
        Progress lines, one per step as it passes.

    Returns
    -------
    DeployResult

    Raises
    ------
    DeployError
        A step failed; its message names the step (and the host), and what the rollback did.
    """
    ctx = DeployContext(Path(rig_path), Path(controller_path), Path(params_path) if params_path else None,
                        dry_run, offline, Path(work_dir) if work_dir else None, say,
                        Path(softseg_wheel_path) if softseg_wheel_path else None)
    steps = steps_for(dry_run, offline)
    t_all = time.perf_counter()
    try:
        for i, step in enumerate(steps, 1):
            _run_step(ctx, step, i, len(steps))
    finally:
        if ctx.scratch is not None:
            ctx.scratch.cleanup()
    ctx.timings["total"] = time.perf_counter() - t_all
    if dry_run:
        if offline:
            ctx.plan += [f"  {role:<14} {h.target}:{h.port} {h.root} ({ctx.cfg.deploy.service_manager}): not probed "
                         "(--offline)" for role, h in ctx.hosts.items()]
        ctx.plan.append("  steps          " + ", ".join(s.name for s in STEPS)
                        + f" (keep {ctx.cfg.deploy.keep_releases} releases); this run: "
                        + ", ".join(s.name for s in steps))
        return DeployResult(ctx.plan, True, ctx.bundle.bundle_id if ctx.bundle else None, ctx.ctrl_sha,
                            timings_s=ctx.timings, steps=[s.name for s in steps])
    b = ctx.the_bundle
    ctx.log.write(json.dumps({"deployed": b.bundle_id, "previous": ctx.previous, "timings_s": ctx.timings}))
    return DeployResult(ctx.plan, False, b.bundle_id, ctx.ctrl_sha, ctx.statuses, ctx.previous, ctx.log.path,
                        ctx.timings, [s.name for s in steps])


def _run_step(ctx: DeployContext, step: Step, i: int, n: int) -> None:
    t0 = time.perf_counter()
    try:
        note = step.run(ctx)
    except HostFailed as f:
        _fail(ctx, step, str(f.error), ctx.hosts[f.role].label)
    except SoftsegError as e:
        host = getattr(e, "host", None)
        msg = str(e)
        if host and msg.startswith(f"{host}: "):
            msg = msg[len(host) + 2:]
        _fail(ctx, step, msg, host)
    dt = ctx.timings[step.name] = time.perf_counter() - t0
    ctx.log.write(f"step {i}/{n} {step.name}: done in {dt:.2f} s: {note}")
    ctx.say(f"[{i}/{n}] {step.name} ({dt:.1f} s): {note}")


def _fail(ctx: DeployContext, step: Step, msg: str, host: str | None) -> NoReturn:
    where = f" on {host}" if host else ""
    rb = None
    if step.rollback:
        rb = _rollback(ctx)
        msg = f"{msg}; {rb}"
    ctx.log.write(f"step {step.name} failed{where}: {msg}")
    raise DeployError(f"deploy failed at step {step.name}{where}: {msg}", step.name, host, rb) from None


def _work(ctx: DeployContext) -> Path:
    return ctx.work_dir if ctx.work_dir is not None else default_out("deploy")


def check_params(controller_path: Path, params_path: str | os.PathLike[str] | None) -> tuple[str, str]:
    """(sha256 or "defaults", plan text) of the nominal plant; refuses one that is not what the design used."""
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


def _rollback(ctx: DeployContext) -> str:
    """Put every host back on its previous release and check it runs; a sentence for the error message."""
    remotes, cfg, sudo, log = ctx.remotes, ctx.cfg, ctx.sudo, ctx.log
    if not any(ctx.previous.values()):
        for role in ROLES:
            try:
                service(remotes[role], cfg, "stop", sudo[role])
            except SoftsegError as e:
                log.write(f"rollback: stop {role}: {e}")
        return "no previous bundle to roll back to: the units are stopped (the low level's stop action wrote " \
               "the safe output)"
    prev_ids = {role: ctx.previous.get(role) for role in ROLES}
    try:
        for role in ROLES:
            pid = prev_ids[role]
            if pid:
                activate(remotes[role], cfg, pid, sudo[role])
        restart_all(remotes, cfg, sudo)
        ids = set(prev_ids.values())
        if len(ids) == 1:
            only = ids.pop()
            assert only is not None
            manifest = remotes["high"].sh(f"cat {shq(remotes['high'].host.root)}/releases/{only}/manifest.json")
            sha = json.loads(manifest.stdout)["controller_sha256"]
            verify(remotes, cfg, sudo, only, sha, cfg.deploy.verify_timeout_s)
            return f"rolled back to bundle {only} (verified: controller sha256 {sha[:12]} running on both hosts)"
        return f"rolled back to the previous bundles {prev_ids} (different per host: not verified)"
    except SoftsegError as e:
        return f"the rollback to {prev_ids} failed too: {e}"


def describe(steps: Sequence[Step] = STEPS) -> list[str]:
    """``name: what it does`` per step, in execution order (the first docstring line of each step function)."""
    return [f"{s.name}: {(s.run.__doc__ or '').strip().splitlines()[0]}" for s in steps]
