"""Reaching the Pis from the workstation: hosts, ssh and rsync, the deploy log, one thread per host (stdlib only).

See docs/rig.md, "Deploying".
"""

from __future__ import annotations

import concurrent.futures
import shlex
import subprocess
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from softseg.errors import SoftsegError

__all__ = ["ROLES", "CONNECT_TIMEOUT_S", "Host", "hosts_of", "DeployError", "HostFailed", "DeployLog", "Remote",
           "last_line", "shq", "parallel", "parallel_each"]

ROLES = ("high", "low")
#: ssh's ConnectTimeout: how long a probe of an unreachable host waits [s]
CONNECT_TIMEOUT_S = 10

T = TypeVar("T")
V = TypeVar("V")


class DeployError(SoftsegError):
    """A deploy step failed (after the rollback, if there was one); ``step`` names it, ``host`` where."""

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

    def __post_init__(self) -> None:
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
        cmd = ["ssh", "-o", "BatchMode=yes", "-o", f"ConnectTimeout={CONNECT_TIMEOUT_S}", "-p", str(self.port)]
        if self.identity_file:
            cmd += ["-i", self.identity_file, "-o", "IdentitiesOnly=yes"]
        if self.known_hosts_file:
            cmd += ["-o", f"UserKnownHostsFile={self.known_hosts_file}", "-o", "StrictHostKeyChecking=yes"]
        return cmd


def hosts_of(cfg: Any) -> dict[str, Host]:
    """The two hosts of a RigConfig (``[deploy] <role>_ssh_host``, else ``[<role>] host``)."""
    d = cfg.deploy
    return {role: Host(role, getattr(d, f"{role}_ssh_host") or getattr(cfg, role).host, getattr(d, f"{role}_root"),
                       d.user, d.ssh_port, str(d.identity_file or ""), str(d.known_hosts_file or ""))
            for role in ROLES}


class DeployLog:
    """Every remote command and its output, in a file (nothing lost when a step fails); None: no file."""

    def __init__(self, path: Path | None):
        self.path = path
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, text: str) -> None:
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(text.rstrip("\n") + "\n")


class Remote:
    """ssh and rsync to one host, every call and its output in the log."""

    def __init__(self, host: Host, log: DeployLog):
        self.host, self.log = host, log

    def sh(self, script: str, timeout_s: float = 120.0, check: bool = True) -> subprocess.CompletedProcess[str]:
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
            raise SoftsegError(last_line(r.stderr) or last_line(r.stdout) or f"exit status {r.returncode}")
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
            raise SoftsegError(f"rsync failed: {last_line(r.stderr)}")


def last_line(text: str | None) -> str:
    """The last non-blank line of a command's output ("" for none)."""
    lines = [ln.strip() for ln in (text or "").strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def shq(s: object) -> str:
    """``s`` quoted for a POSIX shell."""
    return shlex.quote(str(s))


class HostFailed(SoftsegError):
    """What :func:`parallel` raises: the role whose call failed first (in role order) and its error."""

    def __init__(self, role: str, error: SoftsegError):
        super().__init__(str(error))
        self.role, self.error = role, error


def parallel_each(fn: Callable[[str, V], T], items: Mapping[str, V]) -> tuple[dict[str, T], dict[str, SoftsegError]]:
    """``fn(key, value)`` for every item at once, one thread each: ({key: result}, {key: SoftsegError})."""
    out: dict[str, T] = {}
    errors: dict[str, SoftsegError] = {}
    if not items:
        return out, errors
    with concurrent.futures.ThreadPoolExecutor(len(items)) as ex:
        futs = {k: ex.submit(fn, k, v) for k, v in items.items()}
        for k, f in futs.items():
            try:
                out[k] = f.result()
            except SoftsegError as e:
                errors[k] = e
    return out, errors


def parallel(fn: Callable[[str, V], T], items: Mapping[str, V]) -> dict[str, T]:
    """As :func:`parallel_each`, but the first error (in the items' order) is raised as :class:`HostFailed`."""
    out, errors = parallel_each(fn, items)
    for k in items:
        if k in errors:
            raise HostFailed(k, errors[k])
    return out
