"""rig.toml: where everything is on the rig, the I2C calibration and the safety limits (stdlib only).

Every table and key is in :data:`SCHEMA`; an unknown key or a bad value is one line of :class:`SoftsegError`
naming the file and the key, and a field that looks like key material is refused (the link key has its own 0600
file).  The schema, the secrets rule, relative paths and ``{stamp}``: docs/rig.md, "rig.toml"; every range:
"Threat model and limits"; the draft's rig: ``examples/rig.toml``.
"""

from __future__ import annotations

import math
import os
import re
import unicodedata
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from softseg.errors import SoftsegError
from softseg.files import read_toml, toml_value
from softseg.realtime.i2c import Calibration

__all__ = ["CONTROLLER_NAMES", "RigConfig", "SCHEMA", "control_character", "next_free_path", "SERVICE_MANAGERS",
           "load_rig_config", "rig_config_from_dict", "rig_config_toml"]

# table -> key -> (kind, rule, default); kind: "str", "int", "float", "bool", "path", "dict"
# rule for numbers: (lo, hi), inclusive -- every number has one (docs/rig.md "Threat model and limits" gives the
# reasons); rule for strings: None (any text without control characters), "host" (a host name or address for
# ssh and sockets), "host?" (the same, or "" for none), "user" (a POSIX user name or ""), "command" (a program).
_REQUIRED = object()
_DAY_S = 86400.0
SCHEMA: dict[str, dict[str, tuple]] = {
    "high": {"host": ("str", "host", "127.0.0.1"), "rate_hz": ("float", (1.0, 1000.0), 120.0),
             "cpu": ("int", (-1, 63), -1), "rt_priority": ("int", (1, 99), 50),
             # the low level's reports (measured pressures, applied command) come here; 0 = the low level sends none
             "report_port": ("int", (0, 65535), 9871), "bind": ("str", "host", "0.0.0.0")},
    "low": {"host": ("str", "host", "127.0.0.1"), "bind": ("str", "host", "0.0.0.0"),
            "command_port": ("int", (1, 65535), 9870), "rate_hz": ("float", (1.0, 150.0), 120.0),
            "cpu": ("int", (-1, 63), -1), "rt_priority": ("int", (1, 99), 60)},
    "mocap": {"server": ("str", "host", "127.0.0.1"), "local_address": ("str", "host", "0.0.0.0"),
              "command_port": ("int", (1, 65535), 1510), "data_port": ("int", (0, 65535), 1511),
              "multicast": ("bool", None, False), "multicast_group": ("str", "host", "239.255.42.99"),
              "natnet_version": ("str", None, "4.1"), "rigid_body_id": ("int", (0, 2**31 - 1), 1),
              "rate_hz": ("float", (1.0, 1000.0), 120.0), "connect_timeout_s": ("float", (0.1, 60.0), 5.0),
              # plausibility of frames (docs/rig.md, "Threat model"): a frame failing one is dropped as missing
              "max_timestamp_lead_ms": ("float", (0.1, 10000.0), 50.0),  # timestamp ahead of the local clock
              "max_theta_deg": ("float", (1.0, 180.0), 90.0),            # |theta| of the arm's workspace
              "max_pose_error_mm": ("float", (0.1, 1000.0), 25.0),       # position off the model's arc
              "max_step_deg": ("float", (0.01, 90.0), 5.0)},             # |delta theta| in one frame period
    "i2c": {"bus": ("int", (0, 1023), 1), "attempts": ("int", (1, 20), 3), "calibration": ("dict", None, _REQUIRED),
            "virtual_bus": ("str", None, "")},   # "host:port" of the virtual rig's bus server; "" = smbus2
    "safety": {"p_max_psi": ("float", (0.1, 200.0), _REQUIRED), "p_safe_psi": ("float", (0.0, 200.0), 0.0),
               "watchdog_ms": ("float", (5.0, 1000.0), 25.0), "mocap_timeout_ms": ("float", (5.0, 2000.0), 100.0),
               "slew_psi_s": ("float", (0.1, 10000.0), 100.0), "safe_slew_psi_s": ("float", (0.1, 100000.0), 1000.0),
               "power_down_on_exit": ("bool", None, False)},
    "link": {"key_file": ("path", None, "link.key"), "max_age_ms": ("float", (1.0, 500.0), 50.0),
             "future_tolerance_ms": ("float", (0.0, 250.0), 50.0),
             # flood bounds (docs/rig.md, "Threat model"): datagrams read and HMACs computed per period,
             # and how long the low level stays safe after a period whose drain hit one of them
             "max_drain": ("int", (16, 65536), 256), "max_mac": ("int", (1, 4096), 64),
             "flood_hold_ms": ("float", (1.0, 60000.0), 500.0)},
    "telemetry": {"low": ("path", None, "telemetry/low_{stamp}.csv"),
                  "high": ("path", None, "telemetry/high_{stamp}.csv"),
                  "flush_interval_s": ("float", (0.001, 10.0), 0.1),
                  "fsync_interval_s": ("float", (0.001, 600.0), 1.0)},
    "reference": {"start_deg": ("float", (-180.0, 180.0), 0.0), "peak_deg": ("float", (-180.0, 180.0), 15.0),
                  "rate_deg_s": ("float", (0.001, 1000.0), 1.0), "t_start_s": ("float", (0.0, _DAY_S), 2.0),
                  "hold_s": ("float", (0.0, _DAY_S), 15.0), "duration_s": ("float", (0.01, _DAY_S), 50.0)},
    # softseg rig excite: open-loop identification trials (docs/rig.md)
    "excite": {"bend_limit_deg": ("float", (0.0, 90.0), 60.0), "rest_s": ("float", (0.0, _DAY_S), 30.0)},
    # softseg rig watch: the high level's live UDP stream (softseg.realtime.watch; docs/rig.md "Live view")
    "watch": {"enabled": ("bool", None, False), "host": ("str", "host", "127.0.0.1"),
              "port": ("int", (1, 65535), 9872), "rate_hz": ("float", (1.0, 1000.0), 30.0),
              "window_s": ("float", (1.0, 3600.0), 30.0)},
    "controller": {"name": ("str", None, "smcwndos"), "file": ("path", None, ""), "params": ("path", None, "")},
    # softseg deploy (workstation side; the Pis ignore it).  Remote paths are kept as written (str).
    "deploy": {"user": ("str", "user", ""), "ssh_port": ("int", (1, 65535), 22),
               "identity_file": ("path", None, ""), "known_hosts_file": ("path", None, ""),
               "high_ssh_host": ("str", "host?", ""), "low_ssh_host": ("str", "host?", ""),
               "high_root": ("str", None, "/opt/softseg"), "low_root": ("str", None, "/opt/softseg"),
               "python": ("str", "command", "python3"), "service_manager": ("str", None, "systemd"),
               "systemctl": ("str", "command", "systemctl"), "unit_dir": ("str", None, "/etc/systemd/system"),
               "sudo": ("bool", None, True), "wheelhouse": ("path", None, ""),
               "keep_releases": ("int", (2, 100), 3), "verify_timeout_s": ("float", (1.0, 3600.0), 30.0),
               "min_rate_fraction": ("float", (0.0, 1.0), 0.9), "max_jitter_ms": ("float", (0.001, 1000.0), 1.0),
               "max_overruns": ("int", (0, 1_000_000), 1), "max_frame_to_send_ms": ("float", (0.001, 1000.0), 4.0),
               "max_safe_commands": ("int", (0, 1_000_000), 0)},
}
CONTROLLER_NAMES = ("smc", "smcndo", "smcwndos")
SERVICE_MANAGERS = ("systemd", "supervisor")
_TOP = {"name": ("str", None, "rig")}
_SECRET_WORDS = ("secret", "password", "passwd", "token", "hmac", "private")


def _looks_secret(key: str) -> bool:
    k = key.lower()
    if k == "key_file":
        return False
    return k in ("key", "psk") or k.endswith("_key") or k.startswith("key_") or any(w in k for w in _SECRET_WORDS)


class _Section:
    """Attribute access to one table's checked values."""

    def __init__(self, values: dict):
        self.__dict__.update(values)

    if TYPE_CHECKING:   # the table's keys are attributes (checked values: str, int, float, bool, Path, Calibration)
        def __getattr__(self, name: str) -> Any: ...

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.__dict__!r})"


@dataclass
class RigConfig:
    """The checked contents of a rig.toml (one attribute per table)."""

    source: str
    name: str
    high: _Section
    low: _Section
    mocap: _Section
    i2c: _Section
    safety: _Section
    link: _Section
    telemetry: _Section
    reference: _Section
    controller: _Section
    deploy: _Section
    calibration: Calibration
    excite: _Section | None = None
    watch: _Section | None = None

    @property
    def natnet_version(self) -> tuple[int, int]:
        major, _, minor = self.mocap.natnet_version.partition(".")
        return int(major), int(minor or 0)

    def telemetry_path(self, which: str, stamp: str | None = None) -> Path | None:
        """A new telemetry file of ``which`` ("low" or "high"): ``{stamp}`` filled in; None if empty.

        An existing file is never reused or overwritten: when the name is taken (a fixed name such as
        ``low.csv`` after a restart by ``Restart=on-failure``, or two starts within one second of
        ``{stamp}``), the next free numbered name is returned (``low.1.csv``, ``low.2.csv``, ...).
        """
        import time

        p = getattr(self.telemetry, which)
        if not p:
            return None
        return next_free_path(Path(str(p).replace("{stamp}", stamp or time.strftime("%Y%m%d-%H%M%S"))))


#: A host name or address as ssh, rsync and sockets take it: never an option ("-oProxyCommand=..."), no spaces.
_HOST_RE = re.compile(r"[A-Za-z0-9_.:\[\]][A-Za-z0-9_.:\[\]-]*")
#: A POSIX portable user name (what ``user@host`` can carry without becoming an option or a second host).
_USER_RE = re.compile(r"[A-Za-z0-9_.][A-Za-z0-9_.-]*")


#: How many numbered names :func:`next_free_path` tries before it gives up.
MAX_ROTATIONS = 9999


def next_free_path(path: Path) -> Path:
    """``path`` if no file has that name, else the first free ``<stem>.<n><suffix>`` for n = 1, 2, ...

    Existing files are left as they are (nothing renamed, nothing overwritten); without gaps in the
    numbers the newest run has the highest.  SoftsegError after :data:`MAX_ROTATIONS` taken names.
    """
    if not os.path.lexists(path):
        return path
    for n in range(1, MAX_ROTATIONS + 1):
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
        if not os.path.lexists(candidate):
            return candidate
    raise SoftsegError(f"{path}: {MAX_ROTATIONS} numbered telemetry files beside it already; "
                       "move the old ones away")


def control_character(text: str) -> str | None:
    """The first control character of ``text`` (C0, DEL, C1, line/paragraph separators) as ``U+XXXX``, or None.

    None of them has a place in a rig.toml value; a newline or carriage return would end a line of a
    generated systemd unit (and Python's ``splitlines`` also ends lines at U+0085, U+2028 and U+2029).
    """
    for ch in text:
        if unicodedata.category(ch) in ("Cc", "Zl", "Zp"):
            return f"U+{ord(ch):04X}"
    return None


def _check_text(bad: str, value: str, rule) -> str:
    cc = control_character(value)
    if cc:
        raise SoftsegError(f"{bad} contains the control character {cc}")
    if rule in ("host", "host?"):
        if not value and rule == "host?":
            return value
        if not _HOST_RE.fullmatch(value):
            raise SoftsegError(f"{bad} is not a host name or address (letters, digits, '.', '-', '_', ':'; "
                               "not starting with '-')")
    elif rule == "user":
        if value and not _USER_RE.fullmatch(value):
            raise SoftsegError(f"{bad} is not a user name (letters, digits, '.', '-', '_'; not starting with '-')")
    elif rule == "command":
        if not value.strip() or value.startswith("-"):
            raise SoftsegError(f"{bad} must name a program (not empty, not starting with '-')")
    return value


def _check_value(source: str, where: str, value, kind: str, rule, base: Path):
    bad = f"{source}: {where} = {_show(value)}"
    if kind == "str":
        if not isinstance(value, str):
            raise SoftsegError(f"{bad} must be a string")
        return _check_text(bad, value, rule)
    if kind == "path":
        if not isinstance(value, str):
            raise SoftsegError(f"{bad} must be a path string")
        _check_text(bad, value, None)
        if not value:
            return ""
        p = Path(os.path.expanduser(value))
        return p if p.is_absolute() else base / p
    if kind == "bool":
        if not isinstance(value, bool):
            raise SoftsegError(f"{bad} must be true or false")
        return value
    if kind == "dict":
        if not isinstance(value, dict):
            raise SoftsegError(f"{bad} must be a table")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float) or (kind == "int" and not isinstance(value, int)):
        raise SoftsegError(f"{bad} must be {'an integer' if kind == 'int' else 'a number'}")
    if not math.isfinite(value):
        raise SoftsegError(f"{bad} is not finite")
    lo, hi = rule
    if not lo <= value <= hi:
        raise SoftsegError(f"{bad} must be in {lo:g}..{hi:g}")
    return float(value) if kind == "float" else int(value)


def _show(v) -> str:
    t = repr(v)   # repr escapes control characters: the message stays one line
    return t if len(t) <= 40 else t[:37] + "..."


def _find_secret(d: dict, prefix: str = "") -> str | None:
    for k, v in d.items():
        if _looks_secret(str(k)):
            return prefix + str(k)
        if isinstance(v, dict):
            found = _find_secret(v, prefix + str(k) + ".")
            if found:
                return found
    return None


def rig_config_from_dict(data: dict, source: str = "rig.toml", base: str | Path | None = None) -> RigConfig:
    """Check ``data`` (a parsed rig.toml); relative paths are taken from ``base`` (default: the cwd)."""
    base = Path(base) if base is not None else Path.cwd()
    secret = _find_secret(data)
    if secret:
        raise SoftsegError(f"{source}: {secret} looks like key material; rig.toml must hold no secrets "
                           "(put the link key in its own chmod 600 file and name it in [link] key_file)")
    out: dict = {}
    for key, value in data.items():
        if key in SCHEMA:
            if not isinstance(value, dict):
                raise SoftsegError(f"{source}: {key} must be a table [{key}]")
        elif key in _TOP:
            out[key] = _check_value(source, key, value, *_TOP[key][:2], base)
        else:
            raise SoftsegError(f"{source}: unknown key {key!r} (tables: {', '.join(SCHEMA)})")
    for table, rules in SCHEMA.items():   # unknown keys (typos) first: they explain a "missing" key
        unknown = sorted(set(data.get(table, {})) - set(rules))
        if unknown:
            raise SoftsegError(f"{source}: unknown key {table}.{unknown[0]} (known: {', '.join(rules)})")
    sections = {}
    for table, rules in SCHEMA.items():
        given = data.get(table, {})
        vals = {}
        for key, (kind, rule, default) in rules.items():
            if key in given:
                vals[key] = _check_value(source, f"{table}.{key}", given[key], kind, rule, base)
            elif default is _REQUIRED:
                raise SoftsegError(f"{source}: missing key {table}.{key}")
            else:
                vals[key] = _check_value(source, f"{table}.{key}", default, kind, rule, base) \
                    if kind == "path" else default
        sections[table] = _Section(vals)
    try:
        cal = Calibration.from_dict(sections["i2c"].calibration)
    except (ValueError, TypeError) as e:
        raise SoftsegError(f"{source}: i2c.calibration: {e}") from None
    s = sections["safety"]
    if s.p_max_psi > cal.p_max_psi:
        raise SoftsegError(f"{source}: safety.p_max_psi = {s.p_max_psi:g} is above i2c.calibration.p_max_psi = "
                           f"{cal.p_max_psi:g} (the DAC code limit)")
    if s.p_safe_psi > s.p_max_psi:
        raise SoftsegError(f"{source}: safety.p_safe_psi = {s.p_safe_psi:g} is above safety.p_max_psi")
    v = sections["mocap"].natnet_version
    major, _, minor = v.partition(".")
    if not (major.isdigit() and (minor.isdigit() or not minor)) or int(major) not in (3, 4):
        raise SoftsegError(f"{source}: mocap.natnet_version = {v!r} must be like \"4.1\" or \"3.1\"")
    dep = sections["deploy"]
    if dep.service_manager not in SERVICE_MANAGERS:
        raise SoftsegError(f"{source}: deploy.service_manager = {dep.service_manager!r} must be one of "
                           f"{', '.join(SERVICE_MANAGERS)}")
    for key in ("high_root", "low_root", "unit_dir"):
        root = getattr(dep, key)
        if not root.startswith("/") or any(c in root for c in "'\"$`\\") or "/../" in root + "/" \
                or root != root.strip():
            raise SoftsegError(f"{source}: deploy.{key} = {root!r} must be an absolute path on the Pi "
                               "without quotes, '$', '`', '..' or white space at either end")
    if sections["controller"].name not in CONTROLLER_NAMES:
        raise SoftsegError(f"{source}: controller.name = {_show(sections['controller'].name)} must be one of "
                           f"{', '.join(CONTROLLER_NAMES)}")
    vb = sections["i2c"].virtual_bus
    if vb:
        host, _, port = vb.rpartition(":")
        if not (_HOST_RE.fullmatch(host) and port.isdigit() and 1 <= int(port) <= 65535):
            raise SoftsegError(f"{source}: i2c.virtual_bus = {_show(vb)} must be \"host:port\" (or \"\" for smbus2)")
    if not sections["excite"].bend_limit_deg > 0:
        raise SoftsegError(f"{source}: excite.bend_limit_deg must be > 0")
    if sections["watch"].rate_hz > sections["mocap"].rate_hz:
        raise SoftsegError(f"{source}: watch.rate_hz = {sections['watch'].rate_hz:g} must not exceed "
                           f"mocap.rate_hz = {sections['mocap'].rate_hz:g} (one datagram per period at most)")
    t = sections["telemetry"]
    if t.flush_interval_s > t.fsync_interval_s:
        raise SoftsegError(f"{source}: telemetry.flush_interval_s must not exceed telemetry.fsync_interval_s")
    return RigConfig(source=source, name=out.get("name", "rig"), calibration=cal, **sections)


def load_rig_config(path: str | os.PathLike) -> RigConfig:
    """Read and check rig.toml; one-line SoftsegError naming the file and key on any problem."""
    path = Path(path)
    return rig_config_from_dict(read_toml(path, "rig configuration"), str(path), path.resolve().parent)


def rig_config_toml(cfg: RigConfig, overrides: dict[str, dict] | None = None, header: str = "") -> str:
    """A rig.toml that loads back to ``cfg`` with ``overrides`` ({table: {key: value}}) applied.

    Paths are written as they were resolved (absolute) unless overridden; the calibration table is
    written from the checked values.  Used by ``softseg deploy`` for the copy that goes on the Pis.
    """
    overrides = overrides or {}
    lines = [f"# {line}" for line in header.splitlines()] + [f"name = {toml_value(cfg.name)}"]
    for table in SCHEMA:
        vals = {**getattr(cfg, table).as_dict(), **overrides.get(table, {})}
        cal = vals.pop("calibration", None)
        lines.append(f"\n[{table}]")
        lines += [f"{k} = {toml_value(str(v) if isinstance(v, Path) else v)}" for k, v in vals.items()]
        if cal is not None:
            lines.append(f"\n[{table}.calibration]")
            lines += [f"{k} = {toml_value(v)}" for k, v in cal.items()]
    return "\n".join(lines) + "\n"
