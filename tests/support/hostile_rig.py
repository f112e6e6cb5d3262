"""A rig of hostile-input tests: rig.toml files of test values, and the emulated I2C bus served on loopback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

from softseg.realtime.link import create_key_file
from softseg.realtime.rigconfig import rig_config_from_dict
from tests.support.rig import CAL

SRC = Path(__file__).resolve().parents[2] / "src"

__all__ = ["base_rig", "cfg", "cli", "one_line_exit_2", "rig_toml_text", "BusServer", "closed_port", "rig_file"]


def base_rig() -> dict:
    """The tables every test rig.toml starts from."""
    return {"name": "test rig", "i2c": {"calibration": dict(CAL)},
            "safety": {"p_max_psi": 25.0, "p_safe_psi": 1.0, "watchdog_ms": 25.0}}


def cfg(**tables):
    """A rig configuration: :func:`base_rig` with each table's keys (or a top-level value) given over it."""
    d = base_rig()
    for k, v in tables.items():
        if isinstance(v, dict):
            d.setdefault(k, {}).update(v)
        else:
            d[k] = v
    return rig_config_from_dict(d, "test-rig.toml")


def cli(*args, cwd=None, timeout=120):
    """``python -m softseg.cli ARGS`` from this checkout: the completed process."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "softseg.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


def one_line_exit_2(r, *words):
    """The process exited 2 with one ``softseg: error:`` line holding every word (and no traceback)."""
    err = r.stderr.strip()
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert len(err.splitlines()) == 1 and err.startswith("softseg: error:"), err
    assert "Traceback" not in r.stdout + r.stderr
    for w in words:
        assert w in err, (w, err)
    return err


def rig_toml_text(d: dict) -> str:
    """A rig.toml of ``d`` (tables one level deep, plus [i2c.calibration])."""
    from softseg.files import toml_value

    lines = [f"{k} = {toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for table, vals in d.items():
        if isinstance(vals, dict):
            lines.append(f"[{table}]")
            lines += [f"{k} = {toml_value(v)}" for k, v in vals.items() if not isinstance(v, dict)]
            for sub, subvals in vals.items():
                if isinstance(subvals, dict):
                    lines.append(f"[{table}.{sub}]")
                    lines += [f"{k} = {toml_value(v)}" for k, v in subvals.items()]
    return "\n".join(lines) + "\n"


class BusServer:
    """The emulated I2C bus (the virtual rig's) served on loopback, as ``[i2c] virtual_bus`` reaches it."""

    def __init__(self):
        from softseg.design.virtual.i2c_emulator import EmulatedBus

        self.bus = EmulatedBus(dac_vref_v=CAL["dac_vref_v"], analog=lambda ain: 0.5)
        for d in self.bus.dacs.values():
            d.code = 4000                      # what a killed low level leaves behind: near full scale
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.sock.getsockname()[1]}"

    def _serve(self):
        from softseg.realtime.remote_bus import serve_request

        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            reply = serve_request(self.bus, data)
            if reply is not None:
                self.sock.sendto(reply, addr)

    def close(self):
        self.stop.set()
        self.thread.join(2.0)
        self.sock.close()


def closed_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rig_file(tmp_path: Path, **tables) -> Path:
    d = base_rig()
    d["link"] = {"key_file": str(tmp_path / "link.key")}
    d["telemetry"] = {"low": str(tmp_path / "low.csv"), "high": str(tmp_path / "high.csv")}
    d["low"] = {"bind": "127.0.0.1", "command_port": closed_port()}
    for k, v in tables.items():
        d.setdefault(k, {})
        d[k] = {**d[k], **v} if k != "i2c" else {**d[k], **v, "calibration": {**CAL, **v.get("calibration", {})}}
    if not (tmp_path / "link.key").exists():
        create_key_file(tmp_path / "link.key")
    p = tmp_path / "rig.toml"
    p.write_text(rig_toml_text(d))
    return p
