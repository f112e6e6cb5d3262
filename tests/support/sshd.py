"""A throwaway OpenSSH server on 127.0.0.1 for the deploy tests (Debian's openssh-server)."""

from __future__ import annotations

import getpass
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

SSHD = shutil.which("sshd") or ("/usr/sbin/sshd" if Path("/usr/sbin/sshd").exists() else None)


def missing_reason() -> str | None:
    """Why the loopback server cannot run here (None: it can)."""
    for tool, path in (("sshd (openssh-server)", SSHD), ("ssh", shutil.which("ssh")),
                       ("ssh-keygen", shutil.which("ssh-keygen")), ("rsync", shutil.which("rsync"))):
        if not path:
            return f"{tool} is not installed (.ci/run installs openssh-server and rsync)"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LoopbackSSH:
    port: int
    user: str
    identity_file: Path
    known_hosts_file: Path
    proc: subprocess.Popen

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def start_sshd(folder: Path) -> LoopbackSSH:
    """sshd -D on a free port of 127.0.0.1 with a new host key and a new client key (no passwords)."""
    folder.mkdir(parents=True, exist_ok=True)
    host_key, client_key = folder / "host_ed25519", folder / "client_ed25519"
    for k in (host_key, client_key):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(k)], check=True)
    (folder / "authorized_keys").write_text(Path(f"{client_key}.pub").read_text())
    os.chmod(folder / "authorized_keys", 0o600)
    port = _free_port()
    (folder / "known_hosts").write_text(f"[127.0.0.1]:{port} {Path(f'{host_key}.pub').read_text()}")
    user = getpass.getuser()
    config = folder / "sshd_config"
    config.write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {host_key}
AuthorizedKeysFile {folder / 'authorized_keys'}
PidFile {folder / 'sshd.pid'}
PasswordAuthentication no
KbdInteractiveAuthentication no
PubkeyAuthentication yes
PermitRootLogin prohibit-password
UsePAM no
StrictModes no
AllowUsers {user}
MaxStartups 50:30:100
MaxSessions 50
LogLevel ERROR
""")
    if os.geteuid() == 0:
        Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)   # privilege separation directory
    log = open(folder / "sshd.log", "ab")
    proc = subprocess.Popen([SSHD, "-D", "-e", "-f", str(config)], stdout=log, stderr=subprocess.STDOUT)
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"sshd exited with {proc.returncode}: {(folder / 'sshd.log').read_text()[-500:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        raise RuntimeError("sshd did not listen within 10 s")
    return LoopbackSSH(port, user, client_key, folder / "known_hosts", proc)
