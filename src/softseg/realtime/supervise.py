"""A small service supervisor that runs the rig's systemd unit files where there is no systemd (stdlib only).

On a host without systemd it runs **the same unit files** ``softseg deploy`` writes, honouring the keys they
use (``ExecStopPost`` after every end of the program, as systemd does), with its state in a JSON file per unit
and the commands ``start``, ``stop``, ``status`` and ``reset-failed``.  The keys, the state file and the
commands: docs/rig.md, "The supervisor".
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softseg.realtime.status import read_status, write_json_atomic

__all__ = ["Unit", "parse_unit", "split_exec", "split_words", "expand_specifiers", "start", "stop", "status",
           "reset_failed", "supervise", "main"]


@dataclass
class Unit:
    """The keys of a unit file this supervisor honours."""

    name: str
    exec_start: list[str]
    exec_stop_post: list[list[str]] = field(default_factory=list)
    working_directory: str | None = None
    environment: dict[str, str] = field(default_factory=dict)
    restart: str = "no"
    restart_s: float = 0.1
    start_limit_burst: int = 5
    start_limit_interval_s: float = 10.0
    timeout_stop_s: float = 90.0
    kill_signal: int = signal.SIGTERM
    limits: dict[int, int] = field(default_factory=dict)
    success_exit_status: frozenset[int] = frozenset()   # exit codes that count as success (no restart)


def _seconds(text: str, where: str) -> float:
    t = text.strip()
    try:
        if t.endswith("ms"):
            return float(t[:-2]) / 1e3
        return float(t[:-1] if t.endswith("s") else t)
    except ValueError:
        raise ValueError(f"{where} = {text!r} is not a time span") from None


def _exit_codes(text: str, where: str) -> int:
    """One word of ``SuccessExitStatus=``: an exit code 0..255 (signal names are not supported here)."""
    if not text.isdigit() or not 0 <= int(text) <= 255:
        raise ValueError(f"{where} = {text!r}: only exit codes 0..255 are supported")
    return int(text)


def _limit(text: str, where: str) -> int:
    t = text.strip()
    if t == "infinity":
        return resource.RLIM_INFINITY
    try:
        return int(t)
    except ValueError:
        raise ValueError(f"{where} = {text!r} must be an integer or 'infinity'") from None


_WS = " \t\n\r"
_C_ESCAPES = {"a": "\a", "b": "\b", "f": "\f", "n": "\n", "r": "\r", "t": "\t", "v": "\v", "s": " ",
              "\\": "\\", '"': '"', "'": "'"}
_HEX = "0123456789abcdefABCDEF"


def _unescape(text: str, i: int, where: str) -> tuple[str, int]:
    """The C-style escape at ``text[i]`` (a backslash), as systemd's cunescape reads it; (char, next index)."""
    c = text[i + 1: i + 2]
    if c in _C_ESCAPES and c:
        return _C_ESCAPES[c], i + 2
    for lead, n, digits in (("x", 2, _HEX), ("u", 4, _HEX), ("U", 8, _HEX)):
        if c == lead:
            code = text[i + 2: i + 2 + n]
            if len(code) == n and all(d in digits for d in code):
                return chr(int(code, 16)), i + 2 + n
            raise ValueError(f"{where}: invalid escape \\{lead}{code}")
    code = text[i + 1: i + 4]
    if len(code) == 3 and all(d in "01234567" for d in code):
        return chr(int(code, 8)), i + 4
    raise ValueError(f"{where}: unknown escape sequence \\{c}")


def split_words(text: str, where: str = "unit") -> list[str]:
    """``text`` split as systemd's ``extract_first_word(EXTRACT_UNQUOTE|EXTRACT_CUNESCAPE)`` does.

    Words end at unquoted space, tab, CR or LF; single or double quotes may open and close anywhere in a
    word and are removed; backslash escapes (``\\n``, ``\\s``, ``\\xNN``, ``\\NNN``, ``\\uNNNN``, ...)
    are resolved inside and outside quotes.  ValueError for unbalanced quotes or an unknown escape.
    """
    return [w for w, _ in _tokens(text, where)]


def _tokens(text: str, where: str) -> list[tuple[str, str]]:
    """(word, its source text) for each word of ``text`` (see :func:`split_words`)."""
    words: list[tuple[str, str]] = []
    i, n = 0, len(text)
    while True:
        while i < n and text[i] in _WS:
            i += 1
        if i >= n:
            return words
        start, word = i, []
        if text.startswith("\\;", i) and (i + 2 == n or text[i + 2] in _WS):
            words.append((";", "\\;"))   # systemd's literal ";" (an unquoted ";" separates commands)
            i += 2
            continue
        while i < n and text[i] not in _WS:
            c = text[i]
            if c in "\"'":
                end = i + 1
                while True:
                    if end >= n:
                        raise ValueError(f"{where}: unbalanced quoting: {text!r}")
                    if text[end] == c:
                        break
                    if text[end] == "\\":
                        ch, end = _unescape(text, end, where)
                        word.append(ch)
                        continue
                    word.append(text[end])
                    end += 1
                i = end + 1
            elif c == "\\":
                ch, i = _unescape(text, i, where)
                word.append(ch)
            else:
                word.append(c)
                i += 1
        words.append(("".join(word), text[start:i]))


def expand_specifiers(word: str, where: str = "unit") -> str:
    """``%%`` -> ``%``; any other systemd specifier is refused (this supervisor does not know its value)."""
    out, i = [], 0
    while i < len(word):
        if word[i] == "%":
            nxt = word[i + 1: i + 2]
            if nxt != "%":
                raise ValueError(f"{where}: specifier %{nxt} is not supported here (write %% for a %)")
            out.append("%")
            i += 2
        else:
            out.append(word[i])
            i += 1
    return "".join(out)


def _expand_dollars(word: str, where: str) -> str:
    """An argument's ``$$`` -> ``$``; ``$VAR`` / ``${VAR}`` are refused (no variables here)."""
    out, i = [], 0
    while i < len(word):
        if word[i] == "$":
            nxt = word[i + 1: i + 2]
            if nxt == "$":
                out.append("$")
                i += 2
                continue
            if nxt == "{" or nxt.isalpha() or nxt == "_":
                raise ValueError(f"{where}: environment variable expansion (${nxt}...) is not supported here")
        out.append(word[i])
        i += 1
    return "".join(out)


def split_exec(value: str, where: str = "ExecStart") -> list[str]:
    """The argv systemd runs for ``ExecStart=value`` (one command; the inverse of bundle.systemd_exec).

    The prefixes ``-@:+!`` of the executable are dropped; specifiers and (in the arguments) ``$$`` are
    expanded as systemd.service(5) says; a second command (an unquoted ``;`` word) is refused.
    """
    tokens = _tokens(value, where)
    if any(src == ";" for _, src in tokens[1:]):
        raise ValueError(f"{where}: more than one command (';') is not supported here")
    raw = [w for w, _ in tokens]
    if not raw:
        raise ValueError(f"{where}: empty command")
    raw[0] = raw[0].lstrip("-@:+!")
    argv = [expand_specifiers(w, where) for w in raw]
    return [argv[0]] + [_expand_dollars(w, where) for w in argv[1:]]


def _unit_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) as systemd reads a unit: lines end at LF, CR or NUL; a trailing backslash joins."""
    out, pending, start = [], None, 0
    for n, raw in enumerate(re.split(r"\r\n|[\n\r\0]", text), 1):
        line = raw.strip(_WS)
        if pending is not None:
            if line[:1] in ("#", ";"):
                continue   # comment lines inside a continuation are skipped
            line = pending + " " + line
        else:
            start = n
        if line.endswith("\\"):
            pending = line[:-1]
            continue
        pending = None
        out.append((start, line))
    if pending is not None:
        out.append((start, pending))
    return out


def parse_unit(path: str | os.PathLike) -> Unit:
    """Read a systemd unit file (the subset this module honours); ValueError names the file and key.

    Lines, quoting, escapes and ``%%`` are read as systemd reads them (:func:`split_exec`), so a value
    written by :mod:`softseg.deploy.units` means the same here as under systemd.
    """
    path = Path(path)
    name = path.name.removesuffix(".service")
    kv: dict[str, list[str]] = {}
    section = None
    for n, line in _unit_lines(path.read_text()):
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        if "=" not in line:
            raise ValueError(f"{path}:{n}: not 'Key=value': {line!r}")
        key, _, value = line.partition("=")
        kv.setdefault(f"{section}.{key.strip(_WS)}", []).append(value.strip(_WS))

    def one(key, default=None):
        vals = kv.get(f"Service.{key}") or kv.get(f"Unit.{key}")
        return vals[-1] if vals else default

    start_line = one("ExecStart")
    if not start_line:
        raise ValueError(f"{path}: no ExecStart in [Service]")
    u = Unit(name=name, exec_start=split_exec(start_line, f"{path}: ExecStart"))
    u.exec_stop_post = [split_exec(v, f"{path}: ExecStopPost") for v in kv.get("Service.ExecStopPost", []) if v]
    wd = one("WorkingDirectory")
    u.working_directory = expand_specifiers(wd, f"{path}: WorkingDirectory").lstrip("-") if wd else None
    for env in kv.get("Service.Environment", []):
        for item in split_words(env, f"{path}: Environment"):
            k, _, v = expand_specifiers(item, f"{path}: Environment").partition("=")
            u.environment[k] = v
    u.restart = one("Restart", "no")
    if u.restart not in ("no", "on-failure", "always"):
        raise ValueError(f"{path}: Restart = {u.restart!r} (supported: no, on-failure, always)")
    u.restart_s = _seconds(one("RestartSec", "0.1"), f"{path}: RestartSec")
    u.start_limit_burst = int(one("StartLimitBurst", "5"))
    u.start_limit_interval_s = _seconds(one("StartLimitIntervalSec", "10"), f"{path}: StartLimitIntervalSec")
    u.timeout_stop_s = _seconds(one("TimeoutStopSec", "90"), f"{path}: TimeoutStopSec")
    sig = one("KillSignal", "SIGTERM")
    try:
        u.kill_signal = signal.Signals[sig] if not sig.isdigit() else signal.Signals(int(sig))
    except (KeyError, ValueError):
        raise ValueError(f"{path}: KillSignal = {sig!r} is not a signal") from None
    u.success_exit_status = frozenset(_exit_codes(v, f"{path}: SuccessExitStatus")
                                      for line in kv.get("Service.SuccessExitStatus", []) for v in line.split())
    for key, res in (("LimitRTPRIO", resource.RLIMIT_RTPRIO), ("LimitMEMLOCK", resource.RLIMIT_MEMLOCK)):
        if one(key):
            u.limits[res] = _limit(one(key), f"{path}: {key}")
    return u


def _state_path(state_dir, name: str) -> Path:
    return Path(state_dir) / f"{name}.supervisor.json"


def _alive(pid) -> bool:
    if not pid:
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:   # a reused pid is not our supervisor
        return b"softseg.realtime.supervise" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return True


def status(name: str, state_dir) -> dict:
    """The unit's state: ``inactive`` (never started or stopped), ``active``, ``failed``, ... with pids."""
    st = read_status(_state_path(state_dir, name)) or {"name": name, "state": "inactive"}
    if st.get("state") in ("active", "activating", "deactivating") and not _alive(st.get("supervisor_pid")):
        st = {**st, "state": "failed", "result": "supervisor-gone"}
    return st


def _preexec(limits: dict[int, int]):
    def fn():
        os.setsid()
        for res, value in limits.items():
            try:
                resource.setrlimit(res, (value, value))
            except (ValueError, OSError):
                pass   # not permitted: the program reports what it could not get (SCHED_FIFO, mlockall)
    return fn


class _Supervisor:
    def __init__(self, unit: Unit, state_dir):
        self.u, self.path = unit, _state_path(state_dir, unit.name)
        self.state: dict[str, Any] = {"name": unit.name, "supervisor_pid": os.getpid(), "state": "activating",
                                      "main_pid": None, "restarts": 0, "last_exit": None, "since_unix": time.time(),
                                      "result": None}
        self.stopping = False
        self.child: subprocess.Popen | None = None

    def _save(self, **kv):
        self.state.update(kv)
        write_json_atomic(self.path, self.state)

    def _log(self, msg: str):
        print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {self.u.name}: {msg}", flush=True)

    def _on_term(self, signum, frame):
        self.stopping = True
        if self.child is not None and self.child.poll() is None:
            self.child.send_signal(self.u.kill_signal)

    def _stop_post(self):
        env = {**os.environ, **self.u.environment}
        for cmd in self.u.exec_stop_post:
            try:
                r = subprocess.run(cmd, cwd=self.u.working_directory, env=env, timeout=self.u.timeout_stop_s,
                                   capture_output=True, text=True)
                self._log(f"ExecStopPost {shlex.join(cmd)}: exit {r.returncode} {r.stderr.strip()[-300:]}")
            except (OSError, subprocess.TimeoutExpired) as e:
                self._log(f"ExecStopPost {shlex.join(cmd)}: {e}")

    def run(self) -> int:
        signal.signal(signal.SIGTERM, self._on_term)
        signal.signal(signal.SIGINT, self._on_term)
        starts: list[float] = []
        env = {**os.environ, **self.u.environment}
        while True:
            if self.stopping:
                self._save(state="inactive", result="success", main_pid=None)
                return 0
            now = time.monotonic()
            starts = [t for t in starts if now - t < self.u.start_limit_interval_s] + [now]
            if len(starts) > self.u.start_limit_burst:
                self._log("start limit hit: giving up")
                self._save(state="failed", result="start-limit-hit", main_pid=None)
                return 1
            try:
                self.child = subprocess.Popen(self.u.exec_start, cwd=self.u.working_directory, env=env,
                                              preexec_fn=_preexec(self.u.limits))
            except OSError as e:
                self._log(f"ExecStart failed: {e}")
                self._save(state="failed", result="exec", main_pid=None)
                return 1
            self._save(state="active", main_pid=self.child.pid)
            self._log(f"started pid {self.child.pid}: {shlex.join(self.u.exec_start)}")
            deadline = None
            while True:
                try:
                    rc = self.child.wait(timeout=0.2)
                    break
                except subprocess.TimeoutExpired:
                    if self.stopping:
                        deadline = deadline or time.monotonic() + self.u.timeout_stop_s
                        if time.monotonic() > deadline:
                            self._log("stop timed out: SIGKILL")
                            self.child.kill()
            exit_info = {"signal": signal.Signals(-rc).name} if rc < 0 else {"code": rc}
            self._log(f"main process exited: {exit_info}")
            self._save(state="deactivating", last_exit=exit_info, main_pid=None)
            self._stop_post()
            failed = rc != 0 and rc not in self.u.success_exit_status and not (
                self.stopping and rc == -self.u.kill_signal)
            if self.stopping:
                self._save(state="inactive", result="success" if not failed else "exit-code")
                return 0
            again = self.u.restart == "always" or (self.u.restart == "on-failure" and failed)
            if not again:
                self._save(state="failed" if failed else "inactive", result="exit-code" if failed else "success")
                return 1 if failed else 0
            self._save(state="activating", restarts=self.state["restarts"] + 1)
            end = time.monotonic() + self.u.restart_s
            while time.monotonic() < end and not self.stopping:
                time.sleep(0.05)
            if self.stopping:
                self._save(state="inactive", result="success")
                return 0


def supervise(unit_path, state_dir) -> int:
    """Run the unit in this process until it ends for good (the detached child of :func:`start`)."""
    return _Supervisor(parse_unit(unit_path), state_dir).run()


def start(unit_path, state_dir, log_path=None, timeout_s: float = 10.0) -> dict:
    """Start the unit's supervisor detached (own session; survives the ssh session); returns the state."""
    unit = parse_unit(unit_path)
    st = status(unit.name, state_dir)
    if st["state"] in ("active", "activating"):
        raise RuntimeError(f"{unit.name} is already {st['state']} (supervisor pid {st.get('supervisor_pid')})")
    state_dir = Path(state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    _state_path(state_dir, unit.name).unlink(missing_ok=True)
    log_path = Path(log_path) if log_path else state_dir / f"{unit.name}.log"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "softseg.realtime.supervise", "run", str(unit_path),
                                 "--state-dir", str(state_dir)], stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True, close_fds=True)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        now = read_status(_state_path(state_dir, unit.name))
        if now and now.get("state") in ("active", "failed", "inactive"):
            return now
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    return status(unit.name, state_dir)


def stop(name: str, state_dir, timeout_s: float = 30.0) -> dict:
    """Stop the unit (SIGTERM to its supervisor, which stops the program and runs ExecStopPost); the state."""
    st = status(name, state_dir)
    pid = st.get("supervisor_pid")
    if st["state"] not in ("active", "activating", "deactivating") or not _alive(pid):
        return st
    assert pid is not None   # _alive(None) is False
    os.kill(int(pid), signal.SIGTERM)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and _alive(pid):
        time.sleep(0.05)
    if _alive(pid):
        main = st.get("main_pid")
        for p in (main, pid):
            if p:
                try:
                    os.killpg(int(p), signal.SIGKILL)
                except OSError:
                    pass
        return {**status(name, state_dir), "state": "failed", "result": "stop-timeout"}
    return status(name, state_dir)


def reset_failed(name: str, state_dir) -> dict:
    """A ``failed`` unit's state becomes ``inactive`` (the last exit kept); any other state is left as it is."""
    st = status(name, state_dir)
    if st["state"] == "failed":
        st = {**st, "state": "inactive", "result": "reset", "main_pid": None}
        write_json_atomic(_state_path(state_dir, name), st)
    return st


_RUNNING = ("active", "activating", "deactivating")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m softseg.realtime.supervise", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="action", required=True)
    for action in ("start", "run"):
        p = sub.add_parser(action)
        p.add_argument("unit")
        p.add_argument("--state-dir", required=True)
        p.add_argument("--log")
    for action in ("stop", "status", "reset-failed"):
        p = sub.add_parser(action)
        p.add_argument("name")
        p.add_argument("--state-dir", required=True)
    args = ap.parse_args(argv)
    try:
        if args.action == "run":
            return supervise(args.unit, args.state_dir)
        if args.action == "start":
            st = start(args.unit, args.state_dir, args.log)
        elif args.action == "stop":
            st = stop(args.name, args.state_dir)
            print(json.dumps(st))
            # stopped is stopped: a unit that had failed (start-limit-hit) is not running either
            return 0 if st.get("state") not in _RUNNING and st.get("result") != "stop-timeout" else 1
        elif args.action == "reset-failed":
            st = reset_failed(args.name, args.state_dir)
        else:
            st = status(args.name, args.state_dir)
    except (ValueError, RuntimeError, OSError) as e:
        print(f"supervise: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(st))
    return 0 if st.get("state") in ("active", "inactive") else 1


if __name__ == "__main__":
    sys.exit(main())
