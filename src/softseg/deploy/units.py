"""The systemd units of the two programs, every value escaped as systemd reads it (stdlib only).

See docs/rig.md, "Deploying" and "Unit quoting".
"""

from __future__ import annotations

import unicodedata

from softseg.errors import SoftsegError
from softseg.realtime.highlevel import EXIT_SAFE
from softseg.realtime.rigconfig import RigConfig

__all__ = ["UNITS", "unit_text", "systemd_exec", "systemd_text"]

#: role -> systemd unit name
UNITS = {"high": "softseg-high", "low": "softseg-low"}


#: What systemd splits an ExecStart line at (and nothing else: a no-break space is part of a word).
_SYSTEMD_WS = " \t\n\r"
#: Characters systemd refuses in an executable's path ("Executable name contains special characters").
_EXEC_PATH_FORBIDDEN = "'\"\\"


def _no_control(text: str, what: str) -> None:
    for ch in text:
        if unicodedata.category(ch) in ("Cc", "Zl", "Zp"):
            raise SoftsegError(f"{what} = {text!r} contains the control character U+{ord(ch):04X}: "
                               "it cannot be written into a systemd unit")


def systemd_text(value: str, what: str = "value") -> str:
    """``value`` for a systemd setting that takes the rest of the line (Description=, WorkingDirectory=).

    ``%`` becomes ``%%`` (systemd expands specifiers there); control characters, which would end the
    line and start another, and leading/trailing white space, which systemd strips, are refused.
    """
    _no_control(value, what)
    if value != value.strip(_SYSTEMD_WS):
        raise SoftsegError(f"{what} = {value!r} starts or ends with white space, which systemd drops")
    return value.replace("%", "%%")


def systemd_exec(argv: list[str], what: str = "command") -> str:
    """``argv`` as the value of ``ExecStart=`` / ``ExecStopPost=``, so that systemd runs exactly ``argv``.

    systemd (systemd.service(5), "Command lines") splits the value into words at white space, removes
    double or single quotes, resolves C-style backslash escapes, then expands ``%`` specifiers in each
    word and, in the arguments (not the executable), ``$VAR``/``${VAR}``; an unquoted ``;`` word separates
    commands.  So every word is written with ``%`` as ``%%``, an argument's ``$`` as ``$$``, and a word
    holding white space, quotes, a backslash or ``;`` (or an empty one) in double quotes with ``\\``
    and ``\\"`` escaped.  Refused: control characters anywhere, and an executable that is not an
    absolute path or holds a quote or a backslash (systemd refuses those).
    :func:`softseg.realtime.supervise.split_exec` reads the result back the same way.
    """
    if not argv:
        raise SoftsegError(f"{what}: an empty command")
    exe = argv[0]
    if not exe.startswith("/") or any(c in exe for c in _EXEC_PATH_FORBIDDEN):
        raise SoftsegError(f"{what}: the executable {exe!r} must be an absolute path without quotes or backslashes")
    words = []
    for i, arg in enumerate(argv):
        _no_control(arg, what)
        text = arg if i == 0 else arg.replace("$", "$$")
        if not text or any(c in text for c in _SYSTEMD_WS + "\"'\\;"):
            text = '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
        words.append(text.replace("%", "%%"))
    return " ".join(words)


def unit_text(role: str, root: str, cfg: RigConfig) -> str:
    """The systemd unit of ``role`` ("high" or "low") for a Pi whose deploy root is ``root``.

    Every value that comes from rig.toml (the rig's name, the root) is escaped as systemd reads it
    (:func:`systemd_text`, :func:`systemd_exec`); what cannot be expressed is refused (SoftsegError).
    """
    cur = f"{root}/current"
    exe = f"{cur}/venv/bin/softseg"
    sec = getattr(cfg, role)
    where = f"deploy.{role}_root"
    lines = ["# written by softseg deploy: do not edit (the next deploy replaces it)",
             "[Unit]", f"Description={systemd_text(f'softseg {role} level ({cfg.name})', 'name')}",
             "After=network-online.target", "Wants=network-online.target",
             "StartLimitIntervalSec=30", "StartLimitBurst=5", "", "[Service]", "Type=simple",
             f"WorkingDirectory={systemd_text(root, where)}", "Environment=PYTHONUNBUFFERED=1"]
    if role == "low":
        lines += ["ExecStart=" + systemd_exec([exe, "rig", "low", "--rig", f"{cur}/rig.toml",
                                               "--status", f"{root}/state/low.json"], where),
                  # systemd runs it after every end of ExecStart (stop, crash, SIGKILL): the MCP4725 would
                  # otherwise keep its last output
                  "ExecStopPost=" + systemd_exec([exe, "rig", "safe", "--rig", f"{cur}/rig.toml"], where)]
    else:
        lines += ["ExecStart=" + systemd_exec([exe, "rig", "high", "--rig", f"{cur}/rig.toml",
                                               "--gains", f"{cur}/controller.toml",
                                               "--status", f"{root}/state/high.json"], where),
                  # a run that ended in the safe state is over, not failed: restarting it would move the arm again
                  f"SuccessExitStatus={EXIT_SAFE}"]
    lines += ["Restart=on-failure", "RestartSec=1", "TimeoutStopSec=5", "KillSignal=SIGTERM",
              # the program asks for SCHED_FIFO at [high|low] rt_priority for its loop thread only (not the
              # telemetry thread) and for mlockall; these limits allow it also when not run as root
              f"LimitRTPRIO={max(int(sec.rt_priority), 1)}", "LimitMEMLOCK=infinity", "",
              "[Install]", "WantedBy=multi-user.target", ""]
    return "\n".join(lines)
