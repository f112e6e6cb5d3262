"""softseg deploy, rig status, rig safe and the supervisor.

The end-to-end test is the issue's: an OpenSSH server on 127.0.0.1 (a
throwaway host key and client key), two folders standing for the two Pis,
the virtual rig's plant (FMU + emulated I2C bus server + NatNet server) as
what the deployed programs talk to; deploy, verify the hashes, deploy a
changed controller, then a broken one and see the rollback.  It needs
Debian's openssh-server and rsync (``.ci/run`` installs them and sets
``SOFTSEG_REQUIRE_SSHD=1`` so that CI fails rather than skips without them).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from softseg import SoftsegError
from softseg.deploy.bundle import build_bundle
from softseg.deploy.health import judge_status
from softseg.deploy.units import unit_text
from softseg.deploy.wheels import repack_installed, wheel_content_hash, wheel_fits, wheel_tag
from softseg.realtime import supervise
from softseg.realtime.gains import gains_hash, load_gains
from softseg.realtime.rigconfig import SCHEMA, load_rig_config, rig_config_toml

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE_RIG = ROOT / "examples" / "rig.toml"


def _cli(*args, cwd=None, timeout=600):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "softseg.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


# ---- rig.toml written back (the copy that goes on the Pis) ---------------------------------------------------

def test_rig_config_toml_round_trips_every_table(tmp_path):
    cfg = load_rig_config(EXAMPLE_RIG)
    text = rig_config_toml(cfg, {"controller": {"file": "controller.toml"}, "deploy": {"ssh_port": 2222}})
    (tmp_path / "rig.toml").write_text(text)
    back = load_rig_config(tmp_path / "rig.toml")
    for table in SCHEMA:
        want = getattr(cfg, table).as_dict()
        if table == "controller":
            want["file"] = tmp_path / "controller.toml"     # relative: next to the copy
        if table == "deploy":
            want["ssh_port"] = 2222
        assert getattr(back, table).as_dict() == want, table
    assert back.calibration == cfg.calibration and back.name == cfg.name


@pytest.mark.parametrize("key, value, words", [
    ("service_manager", '"upstart"', "deploy.service_manager"),
    ("high_root", '"relative/path"', "deploy.high_root"),
    ("low_root", '"/opt/soft seg/$HOME"', "deploy.low_root"),
    ("ssh_port", "0", "deploy.ssh_port"),
    ("ssh_password", '"hunter2"', "deploy.ssh_password looks like key material"),
])
def test_bad_deploy_table_is_one_line_naming_the_key(tmp_path, key, value, words):
    text = EXAMPLE_RIG.read_text() + f"\n[deploy]\n{key} = {value}\n"
    (tmp_path / "rig.toml").write_text(text)
    with pytest.raises(SoftsegError) as e:
        load_rig_config(tmp_path / "rig.toml")
    assert words in str(e.value) and "\n" not in str(e.value) and "rig.toml" in str(e.value)


# ---- wheels ---------------------------------------------------------------------------------------------

def test_repacked_wheel_holds_exactly_the_recorded_files(tmp_path):
    """Independent reference: the hashes pip wrote into the installed RECORD when it installed smbus2."""
    import importlib.metadata

    dist = importlib.metadata.distribution("smbus2")
    whl = repack_installed("smbus2", tmp_path)
    assert whl.name.startswith(f"smbus2-{dist.version}-") and whl.name.endswith(".whl")
    recorded = {str(f): f.hash.value for f in dist.files
                if f.hash and not str(f).startswith("..") and "__pycache__" not in str(f)
                and not str(f).endswith((".dist-info/INSTALLER", ".dist-info/REQUESTED", ".dist-info/direct_url.json"))}
    with zipfile.ZipFile(whl) as z:
        names = set(z.namelist())
        record = next(n for n in names if n.endswith(".dist-info/RECORD"))
        rows = {r[0]: r[1] for r in csv.reader(io.StringIO(z.read(record).decode()))}
        for name in names - {record}:
            digest = hashlib.sha256(z.read(name)).digest()
            import base64
            b64 = base64.urlsafe_b64encode(digest).rstrip(b"=").decode()
            assert rows[name] == f"sha256={b64}"
            if name in recorded:
                assert recorded[name] == b64, name
    assert set(recorded) <= names
    # pip accepts it: install it into a folder and compare one module byte for byte
    target = tmp_path / "target"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--target",
                    str(target), str(whl)], check=True, capture_output=True)
    import smbus2
    src = Path(smbus2.__file__)
    assert (target / "smbus2" / src.name).read_bytes() == src.read_bytes()
    # same content, other zip timestamps: the same content hash
    again = repack_installed("smbus2", tmp_path / "again")
    assert wheel_content_hash(again) == wheel_content_hash(whl)


def test_wheel_from_source_is_the_build_backends_of_the_checkout_and_leaves_it_alone(tmp_path):
    """Reference: the checkout's own files byte for byte, pyproject.toml's metadata, and pip installing the wheel."""
    import tomllib

    from softseg.deploy.wheels import wheel_from_source

    def listing():
        return sorted(p.name for p in ROOT.iterdir()), sorted(p.name for p in (ROOT / "src").iterdir())

    before = listing()
    whl = wheel_from_source(ROOT, tmp_path)
    assert listing() == before                       # no build/ or *.egg-info left in the checkout
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    src = ROOT / "src"
    want = {p.relative_to(src).as_posix() for p in (src / "softseg").rglob("*.py") if "__pycache__" not in p.parts}
    for package, globs in meta["tool"]["setuptools"]["package-data"].items():
        folder = src / Path(*package.split("."))
        want |= {p.relative_to(src).as_posix() for g in globs for p in folder.glob(g) if p.is_file()}
    with zipfile.ZipFile(whl) as z:
        ours = {n for n in z.namelist() if ".dist-info/" not in n}
        assert ours == want
        for name in ours:
            assert z.read(name) == (src / name).read_bytes(), name
        info = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA")).rsplit("/", 1)[0]
        metadata = z.read(f"{info}/METADATA").decode()
        eps = z.read(f"{info}/entry_points.txt").decode()
        wheel = z.read(f"{info}/WHEEL").decode()
    assert whl.name == f"softseg-{meta_version()}-py3-none-any.whl" and "Tag: py3-none-any" in wheel
    requires = {ln.split(":", 1)[1].strip() for ln in metadata.splitlines() if ln.startswith("Requires-Dist:")}
    assert set(meta["project"]["dependencies"]) <= {r.replace(" ", "") for r in requires} | requires
    assert "softseg = softseg.cli:main" in eps
    # the same sources: the same content (the bundle id and the Pis' venv do not change)
    assert wheel_content_hash(wheel_from_source(ROOT, tmp_path / "again")) == wheel_content_hash(whl)
    target = tmp_path / "target"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--target",
                    str(target), str(whl)], check=True, capture_output=True)
    assert (target / "softseg" / "realtime" / "lowlevel.py").read_bytes() == \
        (src / "softseg" / "realtime" / "lowlevel.py").read_bytes()


def meta_version() -> str:
    import softseg

    return softseg.__version__


def test_wheel_from_source_names_a_missing_build_backend(tmp_path):
    from softseg.deploy.wheels import wheel_from_source

    (tmp_path / "src" / "softseg").mkdir(parents=True)
    (tmp_path / "src" / "softseg" / "__init__.py").write_text("")
    (tmp_path / "pyproject.toml").write_text('[build-system]\nrequires = ["nosuchbackend>=1"]\n'
                                             'build-backend = "nosuchbackend.api"\n[project]\nname = "x"\n')
    with pytest.raises(SoftsegError, match="nosuchbackend.api failed .*pip install 'nosuchbackend>=1'") as e:
        wheel_from_source(tmp_path, tmp_path / "out")
    assert "\n" not in str(e.value) and not list((tmp_path / "out").glob("*.whl"))


def test_repack_refuses_a_modified_installation(tmp_path, monkeypatch):
    import importlib.metadata

    real = importlib.metadata.distribution("smbus2")
    victim = next(f for f in real.files if str(f).endswith(".py") and f.hash)

    class Fake:
        def __init__(self):
            self.files, self.version, self.metadata = real.files, real.version, real.metadata
            self._root = tmp_path / "site"
            for f in real.files:
                p = Path(real.locate_file(f))
                if p.is_file() and not str(f).startswith(".."):
                    dst = self._root / str(f)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    dst.write_bytes(p.read_bytes())
            (self._root / str(victim)).write_text("# changed after install\n")

        def locate_file(self, f):
            return self._root / str(f)

    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: Fake())
    with pytest.raises(SoftsegError, match="differs from the hash pip recorded"):
        repack_installed("smbus2", tmp_path / "out")


def test_wheel_tags_and_platform_fit():
    assert wheel_tag("Tag: cp311-cp311-manylinux_2_27_x86_64\nTag: cp311-cp311-manylinux_2_28_x86_64\n") == \
        "cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64"
    assert wheel_tag("Tag: py2-none-any\nTag: py3-none-any\n") == "py2.py3-none-any"
    assert wheel_tag("Tag: cp311-cp311-linux_x86_64\nTag: cp311-abi3-linux_x86_64\nTag: py3-none-any\n") == \
        "cp311-cp311-linux_x86_64"
    py = (3, 11)
    assert wheel_fits("numpy-2.2.0-cp311-cp311-manylinux_2_17_aarch64.manylinux2014_aarch64.whl", "aarch64", py)
    assert not wheel_fits("numpy-2.2.0-cp311-cp311-manylinux_2_17_aarch64.whl", "armv7l", py)
    assert wheel_fits("numpy-2.2.0-cp311-cp311-linux_armv7l.whl", "armv7l", py)        # piwheels
    assert not wheel_fits("numpy-2.2.0-cp312-cp312-linux_armv7l.whl", "armv7l", py)
    assert wheel_fits("smbus2-0.5.1-py2.py3-none-any.whl", "armv7l", py)


# ---- the bundle ----------------------------------------------------------------------------------------

def _controller(path: Path, **ndo) -> Path:
    lines = ["[smcwndos]"] + [f"{k} = {v!r}" for k, v in ndo.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _fake_wheel(folder: Path) -> Path:
    """A small valid wheel standing for softseg's (the bundle tests need no real build)."""
    folder.mkdir(parents=True, exist_ok=True)
    whl = folder / "softseg-0.1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as z:
        z.writestr("softseg_fake/__init__.py", "")
        z.writestr("softseg-0.1.0.dist-info/RECORD", "softseg_fake/__init__.py,,\n")
    return whl


def test_bundle_is_content_addressed_and_keeps_the_key_private(tmp_path):
    cfg = load_rig_config(EXAMPLE_RIG)
    ctrl = _controller(tmp_path / "controller.toml", k_sf=500.0)
    whl = _fake_wheel(tmp_path / "w")
    key = os.urandom(32)
    a = build_bundle(cfg, ctrl, tmp_path / "bundles", key=key, softseg_wheel_path=whl,
                     raw_rig={"telemetry": {"low": "/var/lib/softseg/low.csv", "high": "tele/high.csv"}})
    b = build_bundle(cfg, ctrl, tmp_path / "bundles", key=key, softseg_wheel_path=whl,
                     raw_rig={"telemetry": {"low": "/var/lib/softseg/low.csv", "high": "tele/high.csv"}})
    assert a.bundle_id == b.bundle_id and a.wheelset == b.wheelset
    assert a.controller_sha256 == gains_hash(load_gains(ctrl))
    assert (a.path / "controller.toml").read_bytes() == ctrl.read_bytes()
    assert (a.path / "link.key").stat().st_mode & 0o777 == 0o600
    assert a.path.stat().st_mode & 0o777 == 0o700
    assert (a.path / "link.key").read_bytes() == key
    assert key.hex() not in json.dumps(a.manifest) and key.hex() not in (a.path / "rig.toml").read_text()
    deployed = load_rig_config(a.path / "rig.toml")
    assert deployed.link.key_file == a.path / "link.key"
    assert deployed.controller.file == a.path / "controller.toml"
    assert str(deployed.telemetry.low) == "/var/lib/softseg/low.csv"              # absolute: as written
    assert str(deployed.telemetry.high) == "/opt/softseg/tele/high.csv"           # relative: under the root
    # a changed controller: another bundle, the same wheel set (the Pis keep their venv)
    c = build_bundle(cfg, _controller(tmp_path / "c2.toml", k_sf=400.0), tmp_path / "bundles", key=key,
                     softseg_wheel_path=whl)
    assert c.bundle_id != a.bundle_id and c.wheelset == a.wheelset


def test_bundle_refuses_a_bad_controller_before_writing(tmp_path):
    cfg = load_rig_config(EXAMPLE_RIG)
    bad = tmp_path / "controller.toml"
    bad.write_text("[modes]\ndelta_th1_nm = 0.01\ndelta_th2_nm = 0.02\n")
    with pytest.raises(SoftsegError, match="hysteresis"):
        build_bundle(cfg, bad, tmp_path / "bundles", key=os.urandom(32), softseg_wheel_path=_fake_wheel(tmp_path))
    assert not any((tmp_path / "bundles").glob("*")) if (tmp_path / "bundles").exists() else True


def test_units_have_restart_realtime_limits_and_the_safe_stop_action():
    cfg = load_rig_config(EXAMPLE_RIG)
    low = unit_text("low", "/opt/softseg", cfg)
    high = unit_text("high", "/opt/softseg", cfg)
    assert "ExecStopPost=/opt/softseg/current/venv/bin/softseg rig safe --rig /opt/softseg/current/rig.toml" in low
    assert "ExecStopPost" not in high
    for text in (low, high):
        assert "Restart=on-failure" in text and "LimitMEMLOCK=infinity" in text and "LimitRTPRIO=" in text
        assert "--status /opt/softseg/state/" in text
    assert "--gains /opt/softseg/current/controller.toml" in high


# ---- health judgement (hand-written statuses) -----------------------------------------------------------

def _low_status(**first):
    fs = {"n": 120, "overruns": 0, "jitter_us_p50": 5.0, "jitter_us_p99": 40.0, "jitter_us_max": 90.0, **first}
    return {"program": "low", "bundle": "b1", "controller_sha256": "c" * 64, "running": True, "rate_hz": 120.0,
            "latched": None, "first_second": fs}


def test_judge_low_status_against_the_thresholds():
    cfg = load_rig_config(EXAMPLE_RIG)    # defaults: 90 % of the rate, 1 overrun, jitter p99 <= 1 ms
    kw = {"bundle_id": "b1", "controller_sha256": "c" * 64}
    assert judge_status("low", _low_status(), cfg, **kw) == []
    assert judge_status("low", _low_status(n=108), cfg, **kw) == []             # exactly 90 %
    assert "107 periods" in judge_status("low", _low_status(n=107), cfg, **kw)[0]
    assert judge_status("low", _low_status(overruns=1), cfg, **kw) == []       # one warm-up period allowed
    assert "2 overruns" in judge_status("low", _low_status(overruns=2), cfg, **kw)[0]
    assert "jitter p99 1001 us" in judge_status("low", _low_status(jitter_us_p99=1001.0), cfg, **kw)[0]
    assert "runs bundle b1, not b2" in judge_status("low", _low_status(), cfg, bundle_id="b2")[0]
    assert "controller sha256 cccc" in judge_status("low", _low_status(), cfg, controller_sha256="d" * 64)[0]
    assert judge_status("low", None, cfg) == ["no status file yet"]
    stopped = {**_low_status(), "running": False, "stopped_by": "SIGTERM"}
    assert "not running (stopped by SIGTERM)" in judge_status("low", stopped, cfg)


def test_judge_high_status_counts_non_finite_outputs():
    cfg = load_rig_config(EXAMPLE_RIG)
    st = {"program": "high", "running": True, "rate_hz": 120.0, "state": "run",
          "first_second": {"n": 120, "rate_hz": 119.8, "frame_to_send_us_p99": 900.0,
                           "counts": {"nonfinite": 0, "safe": 0}}}
    assert judge_status("high", st, cfg) == []
    bad = json.loads(json.dumps(st))
    bad["first_second"]["counts"]["nonfinite"] = 120
    bad["state"] = "safe"
    problems = judge_status("high", bad, cfg)
    assert "120 non-finite or failing controller outputs in the first 120 frames" in problems[0]
    assert "state safe" in problems
    slow = json.loads(json.dumps(st))
    slow["first_second"]["frame_to_send_us_p99"] = 4100.0
    assert "frame -> command p99 4100 us" in judge_status("high", slow, cfg)[0]


def test_judge_high_status_safe_commands_against_max_safe_commands(tmp_path):
    """A Pi's default: no safe command in the first second; the loopback rig's wiring check allows them."""
    st = {"program": "high", "running": True, "rate_hz": 120.0, "state": "safe",
          "first_second": {"n": 120, "rate_hz": 119.8, "frame_to_send_us_p99": 900.0,
                           "counts": {"nonfinite": 0, "safe": 3}}}
    strict = load_rig_config(EXAMPLE_RIG)
    problems = judge_status("high", st, strict)
    assert problems == ["3 safe commands (no valid frame for mocap_timeout_ms) in the first 120 frames (at most 0)",
                        "state safe"]
    loose = tmp_path / "rig.toml"
    loose.write_text(EXAMPLE_RIG.read_text().replace("[deploy]", "[deploy]\nmax_safe_commands = 3", 1)
                     if "[deploy]" in EXAMPLE_RIG.read_text() else EXAMPLE_RIG.read_text()
                     + "\n[deploy]\nmax_safe_commands = 3\n")
    assert judge_status("high", st, load_rig_config(loose)) == []
    st["first_second"]["counts"]["safe"] = 4
    assert "4 safe commands" in judge_status("high", st, load_rig_config(loose))[0]


# ---- the nominal plant goes with the controller ------------------------------------------------------

def _params(path: Path, k=0.55, d=0.9, alpha=0.0215) -> Path:
    path.write_text(f"k = {k}\nd = {d}\nalpha = {alpha}\ndelta_k = 0.01\ndelta_d = 0.01\ndelta_alpha = 0.0001\n")
    return path


def _designed_for(ctrl: Path, params: Path | None) -> Path:
    sha = hashlib.sha256(params.read_bytes()).hexdigest() if params else "defaults"
    ctrl.write_text(ctrl.read_text() + f'\n[design]\nparams_sha256 = "{sha}"\n')
    return ctrl


def test_deploy_refuses_a_nominal_plant_other_than_the_designed_one(tmp_path):
    from softseg.deploy import DeployError
    from softseg.deploy.steps import check_params as _check_params

    params = _params(tmp_path / "params.toml")
    other = _params(tmp_path / "other.toml", k=0.6)
    ctrl = _designed_for(_controller(tmp_path / "c.toml", k_sf=500.0), params)
    sha = hashlib.sha256(params.read_bytes()).hexdigest()
    assert _check_params(ctrl, params)[0] == sha
    with pytest.raises(DeployError, match="is not the plant .* was designed for"):
        _check_params(ctrl, other)
    with pytest.raises(DeployError, match="designed for a params file .*pass it with --params"):
        _check_params(ctrl, None)
    plain = _designed_for(_controller(tmp_path / "d.toml"), None)
    assert _check_params(plain, None)[0] == "defaults"
    with pytest.raises(DeployError, match="documented plant"):
        _check_params(plain, params)
    assert _check_params(_controller(tmp_path / "e.toml"), params)[0] == sha     # no [design]: any plant


def test_bundle_carries_the_params_and_the_high_level_uses_them(tmp_path):
    from softseg.realtime.highlevel import make_controller_from

    cfg = load_rig_config(EXAMPLE_RIG)
    params = _params(tmp_path / "params.toml")
    b = build_bundle(cfg, _controller(tmp_path / "c.toml"), tmp_path / "bundles", key=os.urandom(32),
                     softseg_wheel_path=_fake_wheel(tmp_path / "w"), params_file=params)
    assert b.manifest["params_sha256"] == hashlib.sha256(params.read_bytes()).hexdigest()
    deployed = load_rig_config(b.path / "rig.toml")
    assert deployed.controller.params == b.path / "params.toml"
    ctrl, est = make_controller_from(deployed)
    assert (ctrl.P.k, ctrl.P.d, ctrl.P.alpha) == (0.55, 0.9, 0.0215)
    ctrl0, _ = make_controller_from(cfg)          # no params: the documented plant
    from softseg.plant_fmu import Parameters
    assert ctrl0.P == Parameters()


# ---- the low unit's stop action ---------------------------------------------------------------------

@pytest.mark.parametrize("power_down", [False, True])
def test_rig_safe_writes_the_safe_output_to_every_dac(power_down):
    """Reference: the calibration's code of p_safe_psi (or MCP4725 power-down), read back from the emulated DACs."""
    import dataclasses

    from softseg.design.virtual.i2c_emulator import EmulatedBus
    from softseg.realtime.lowlevel import write_safe_output

    cfg = load_rig_config(EXAMPLE_RIG)
    cfg = dataclasses.replace(cfg, safety=type(cfg.safety)({**cfg.safety.as_dict(), "p_safe_psi": 2.0,
                                                            "power_down_on_exit": power_down}))
    cal = cfg.calibration
    bus = EmulatedBus(mux_address=cal.mux_address, dac_address=cal.dac_address, adc_address=cal.adc_address,
                      dac_channels=cal.dac_channels, adc_channel=cal.adc_mux_channel, dac_vref_v=cal.dac_vref_v,
                      analog=lambda ain: 0.5)
    for d in bus.dacs.values():
        d.code = 4000                       # what a killed low level leaves behind
    code = write_safe_output(cfg, bus)
    want = 0 if power_down else round(2.0 * cal.reg_volts_per_psi / cal.opamp_gain / cal.dac_vref_v * 4096)
    assert code == want and all(d.code == want for d in bus.dacs.values())
    if power_down:
        assert all(d.power_down == 0b01 for d in bus.dacs.values())


def test_rig_safe_cli_reports_a_missing_bus_in_one_line(tmp_path):
    text = EXAMPLE_RIG.read_text().replace("bus = 1 ", "bus = 97 ")
    (tmp_path / "rig.toml").write_text(text)
    r = _cli("rig", "safe", "--rig", tmp_path / "rig.toml")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "softseg: error:" in r.stderr


# ---- the supervisor (systemd's semantics for the keys the units use) --------------------------------

def _unit(tmp_path: Path, name: str, start: str, stop_post: str = "", restart: str = "on-failure") -> Path:
    u = tmp_path / f"{name}.service"
    u.write_text(f"[Unit]\nDescription=test\nStartLimitIntervalSec=30\nStartLimitBurst=3\n[Service]\n"
                 f"ExecStart={start}\n" + (f"ExecStopPost={stop_post}\n" if stop_post else "")
                 + f"Restart={restart}\nRestartSec=0.2\nTimeoutStopSec=3\nLimitMEMLOCK=infinity\n")
    return u


def _wait(pred, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    return pred()


def test_supervisor_runs_stop_action_after_sigkill_and_restarts(tmp_path):
    marks = tmp_path / "marks.txt"
    py = sys.executable
    start = f"{py} -c \"import time; open('{tmp_path}/started', 'a').write('x'); time.sleep(60)\""
    # systemd resolves C escapes inside quotes: "\\n" in the unit is the two characters \n python reads
    post = f"{py} -c \"open('{marks}', 'a').write('safe\\\\n')\""
    u = _unit(tmp_path, "t1", start, post)
    state = tmp_path / "state"
    st = supervise.start(u, state)
    assert st["state"] == "active" and st["main_pid"]
    first = st["main_pid"]
    started = tmp_path / "started"
    assert _wait(lambda: started.exists() and started.read_text() == "x"), "the program did not start"
    os.kill(first, signal.SIGKILL)                 # what SIGKILL does to the low level: not catchable
    assert _wait(lambda: marks.exists() and marks.read_text() == "safe\n"), "ExecStopPost did not run"
    st = _wait(lambda: (s := supervise.status("t1", state))["state"] == "active" and s["main_pid"] != first and s)
    assert st and st["restarts"] == 1 and st["last_exit"] == {"signal": "SIGKILL"}
    assert _wait(lambda: started.read_text() == "xx"), "the program was not started again"
    st = supervise.stop("t1", state)
    assert st["state"] == "inactive" and marks.read_text() == "safe\nsafe\n"


def test_supervisor_gives_up_after_the_start_limit(tmp_path):
    u = _unit(tmp_path, "t2", f"{sys.executable} -c \"raise SystemExit(3)\"")
    state = tmp_path / "state"
    supervise.start(u, state)
    st = _wait(lambda: (s := supervise.status("t2", state))["state"] == "failed" and s)
    assert st["result"] == "start-limit-hit" and st["last_exit"] == {"code": 3} and st["restarts"] == 3
    # stopping a failed unit succeeds (it is not running), as systemctl stop does: a rollback's stop must not
    # fail on it; reset-failed makes it inactive
    assert supervise.main(["stop", "t2", "--state-dir", str(state)]) == 0
    assert supervise.status("t2", state)["state"] == "failed"
    assert supervise.main(["reset-failed", "t2", "--state-dir", str(state)]) == 0
    assert supervise.status("t2", state)["state"] == "inactive"


def test_supervisor_clean_exit_is_not_restarted(tmp_path):
    u = _unit(tmp_path, "t3", f"{sys.executable} -c \"pass\"")
    state = tmp_path / "state"
    supervise.start(u, state)
    st = _wait(lambda: (s := supervise.status("t3", state))["state"] == "inactive" and s)
    assert st["result"] == "success" and st["restarts"] == 0


def test_parse_unit_refuses_what_it_cannot_honour(tmp_path):
    u = tmp_path / "x.service"
    u.write_text("[Service]\nExecStart=/bin/true\nRestart=on-watchdog\n")
    with pytest.raises(ValueError, match="Restart"):
        supervise.parse_unit(u)
    u.write_text("[Service]\nType=simple\n")
    with pytest.raises(ValueError, match="no ExecStart"):
        supervise.parse_unit(u)


def _tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.exists() else []


@pytest.mark.slow
def test_dry_run_changes_nothing_and_a_secret_is_refused(loopback):
    ws, rig, base = loopback["ws"], loopback["rig"], loopback["base"]
    ctrl = _controller(ws / "dry.toml", k_sf=550.0)
    before = {p: _tree(base / p) for p in ("pi-high", "pi-low")}
    r = _cli("deploy", "--gains", ctrl, "--rig", rig, "--dry-run", cwd=ws)
    assert r.returncode == 0, r.stderr
    assert "dry run: nothing is changed" in r.stdout and "would be created (0600)" in r.stdout
    assert "Python 3.11" in r.stdout and "current release none" in r.stdout
    assert {p: _tree(base / p) for p in ("pi-high", "pi-low")} == before
    assert not (ws / "link.key").exists() and not (ws / "softseg-out").exists()
    secret = ws / "secret-rig.toml"
    secret.write_text(rig.read_text().replace("[link]\n", "[link]\nhmac_key = \"00112233\"\n"))
    r = _cli("deploy", "--gains", ctrl, "--rig", secret, cwd=ws)
    assert r.returncode == 2 and "link.hmac_key looks like key material" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _status(root: Path, role: str) -> dict:
    return json.loads((root / "state" / f"{role}.json").read_text())


@pytest.mark.slow
def test_deploy_changed_then_broken_controller_rolls_back(loopback):
    ws, rig, base, plant = loopback["ws"], loopback["rig"], loopback["base"], loopback["plant"]
    high, low = base / "pi-high", base / "pi-low"
    cfg = loopback["cfg"]
    safe_code = cfg.calibration.dac_code(cfg.safety.p_safe_psi)

    # 1. the first deploy: the key is created once (0600, never printed), both hosts verified
    v1 = _controller(ws / "v1.toml", k_sf=600.0)
    r = _cli("deploy", "--gains", v1, "--rig", rig, cwd=ws)
    print(r.stdout, r.stderr)     # in the CI log when something later fails
    assert r.returncode == 0, r.stdout + r.stderr
    key = (ws / "link.key").read_bytes()
    assert (ws / "link.key").stat().st_mode & 0o777 == 0o600
    assert key.hex() not in r.stdout + r.stderr and key.hex() not in "".join(
        p.read_text(errors="replace") for p in (ws / "softseg-out" / "deploy").glob("*.log"))
    sha1 = gains_hash(load_gains(v1))
    for root, role in ((high, "high"), (low, "low")):
        st = _status(root, role)
        assert st["controller_sha256"] == sha1 and st["running"], st
        assert st["first_second"] is not None
        assert (root / "current" / "controller.toml").read_bytes() == v1.read_bytes()
    assert _status(low, "low")["link"]["accepted"] > 0 and _status(low, "low")["link"]["bad_mac"] == 0
    rel1 = os.readlink(high / "current")
    assert "new venv" in r.stdout

    # rig status shows both hosts with the hash and the latest timing
    r = _cli("rig", "status", "--rig", rig, cwd=ws)
    print(r.stdout)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count(sha1[:16]) == 2 and "unit active" in r.stdout and "last second:" in r.stdout

    # 2. a changed controller: a new release, the venv reused, the new hash reported
    params = _params(ws / "params.toml")
    v2 = _designed_for(_controller(ws / "v2.toml", k_sf=500.0, eta=50.0), params)
    key_mtime = (ws / "link.key").stat().st_mtime_ns
    r = _cli("deploy", "--gains", v2, "--rig", rig, cwd=ws)       # designed for params.toml: refused
    assert r.returncode == 2 and "pass it with --params" in r.stderr
    r = _cli("deploy", "--gains", v2, "--rig", rig, "--params", params, cwd=ws)
    assert r.returncode == 0, r.stdout + r.stderr
    assert _status(high, "high")["params_sha256"] == hashlib.sha256(params.read_bytes()).hexdigest()
    assert "venv reused" in r.stdout and (ws / "link.key").stat().st_mtime_ns == key_mtime
    sha2 = gains_hash(load_gains(v2))
    assert sha2 != sha1
    for root, role in ((high, "high"), (low, "low")):
        assert _status(root, role)["controller_sha256"] == sha2
    rel2 = os.readlink(high / "current")
    assert rel2 != rel1 and os.readlink(low / "current") == rel2

    # 3a. absurd gains are refused on the workstation, before anything is built or copied
    broken = _controller(ws / "broken.toml", eta=1e308, k_sf=1e308)
    r = _cli("deploy", "--gains", broken, "--rig", rig, cwd=ws)
    assert r.returncode == 2 and "must be in" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert os.readlink(high / "current") == rel2 and os.readlink(low / "current") == rel2
    # 3b. a release that does not work on the rig: its rig.toml follows a rigid body Motive does not stream, so
    # the high level never gets a valid frame (deterministically) and verify fails; both hosts go back to v2
    wrong_body = ws / "rig-wrong-body.toml"
    text = rig.read_text()
    assert "[mocap]\n" in text and "verify_timeout_s = 60.0" in text      # the plant streams body 1 (the default)
    wrong_body.write_text(text.replace("[mocap]\n", "[mocap]\nrigid_body_id = 7\n", 1)
                          .replace("verify_timeout_s = 60.0", "verify_timeout_s = 12.0"))
    r = _cli("deploy", "--gains", v1, "--rig", wrong_body, cwd=ws)
    print(r.stdout, r.stderr)
    assert r.returncode == 1, r.stdout + r.stderr
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1
    assert "deploy failed at step verify on" in err, err
    assert f"rolled back to bundle {Path(rel2).name}" in err and f"controller sha256 {sha2[:12]}" in err
    assert os.readlink(high / "current") == rel2 and os.readlink(low / "current") == rel2
    for root, role in ((high, "high"), (low, "low")):
        st = _status(root, role)
        assert st["controller_sha256"] == sha2 and st["running"]

    # 4. back to v1: its release is still there (not copied again); the broken one is pruned (keep 2)
    r = _cli("deploy", "--gains", v1, "--rig", rig, cwd=ws)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "high already there, low already there" in r.stdout
    for root, role in ((high, "high"), (low, "low")):
        assert _status(root, role)["controller_sha256"] == sha1
        assert sorted(p.name for p in (root / "releases").iterdir()) == sorted([Path(rel1).name, Path(rel2).name])

    # 5. the low unit's stop action: SIGKILL the low level, the DACs go to the safe output, it restarts
    sup = supervise.status("softseg-low", low / "state")
    pid = sup["main_pid"]
    assert sup["state"] == "active" and pid
    _wait(lambda: any(d.code != safe_code for d in plant.bus.dacs.values()), 5.0)
    assert any(d.code != safe_code for d in plant.bus.dacs.values()), "the controller is not commanding"
    os.kill(pid, signal.SIGKILL)
    new = _wait(lambda: (s := supervise.status("softseg-low", low / "state"))["main_pid"] not in (None, pid) and s,
                15.0)
    assert new and new["restarts"] == sup["restarts"] + 1
    log = (low / "state" / "softseg-low.log").read_text()
    assert "ExecStopPost" in log and "rig safe" in log and "exit 0" in log.split("ExecStopPost")[-1]


@pytest.mark.slow
def test_deploy_with_systemd_runs_the_unit_sequence(loopback):
    """The systemd path: units installed into the unit folder, daemon-reload, enable, stop/restart/start, show."""
    ws, base, units = loopback["ws"], loopback["base"], loopback["units"]
    rig = ws / "rig-systemd.toml"
    for name in ("softseg-high", "softseg-low"):       # the other test's supervisor-mode units hold the ports
        for root in (base / "pi-high", base / "pi-low"):
            supervise.stop(name, root / "state", timeout_s=10)
    ctrl = _controller(ws / "sd.toml", k_sf=450.0)
    r = _cli("deploy", "--gains", ctrl, "--rig", rig, cwd=ws)
    print(r.stdout, r.stderr)
    assert r.returncode == 0, r.stdout + r.stderr
    calls = (units / "calls.log").read_text().splitlines()
    assert calls[:2] == ["daemon-reload", "enable softseg-high"] or "daemon-reload" in calls
    seq = [c for c in calls if c.split()[0] in ("stop", "start", "restart")]
    assert seq == ["stop softseg-high", "stop softseg-low", "start softseg-low", "start softseg-high"]
    assert (units / "softseg-low.service").read_text() == (base / "sd-low" / "current" / "units" /
                                                            "softseg-low.service").read_text()
    sha = gains_hash(load_gains(ctrl))
    for root, role in ((base / "sd-high", "high"), (base / "sd-low", "low")):
        assert _status(root, role)["controller_sha256"] == sha
    r = _cli("rig", "status", "--rig", rig, cwd=ws)
    assert r.returncode == 0 and r.stdout.count("unit active") == 2 and r.stdout.count(sha[:16]) == 2, r.stdout

    # a release whose low level crash-loops (its bus server address refuses) into start-limit-hit: verify fails
    # on the failed unit, and the rollback must reset-failed it before systemd starts the previous release again
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:     # a UDP port nothing listens on
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    text = rig.read_text()
    assert 'virtual_bus = "127.0.0.1:' in text and "verify_timeout_s = 60.0" in text
    crash = ws / "rig-systemd-crash.toml"
    crash.write_text(text.replace('virtual_bus = "127.0.0.1:', f'virtual_bus = "127.0.0.1:{closed}" #', 1)
                     .replace("verify_timeout_s = 60.0", "verify_timeout_s = 120.0"))
    (units / "calls.log").write_text("")
    r = _cli("deploy", "--gains", _controller(ws / "sd2.toml", k_sf=470.0), "--rig", crash, cwd=ws)
    print(r.stdout, r.stderr)
    err = r.stderr.strip()
    assert r.returncode == 1 and len(err.splitlines()) == 1, r.stdout + r.stderr
    assert "deploy failed at step verify on low" in err and "unit failed (start-limit-hit" in err, err
    assert "rolled back to bundle" in err and f"controller sha256 {sha[:12]}" in err, err
    calls = (units / "calls.log").read_text().splitlines()
    last_start = len(calls) - 1 - calls[::-1].index("start softseg-low")
    assert "reset-failed softseg-low" in calls[:last_start], calls
    for root, role in ((base / "sd-high", "high"), (base / "sd-low", "low")):
        st = _status(root, role)
        assert st["controller_sha256"] == sha and st["running"], st


def test_rig_status_and_dry_run_name_an_unreachable_host(tmp_path):
    import shutil
    import socket

    if not shutil.which("ssh"):
        pytest.skip("no ssh client")
    with socket.socket() as s:              # a port nothing listens on: connection refused at once
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rig = tmp_path / "rig.toml"
    rig.write_text(EXAMPLE_RIG.read_text().replace('host = "192.168.50.11"', 'host = "127.0.0.1"')
                   .replace('host = "192.168.50.12"', 'host = "127.0.0.1"')
                   + f"\n[deploy]\nssh_port = {port}\nknown_hosts_file = \"{tmp_path / 'kh'}\"\n")
    r = _cli("rig", "status", "--rig", rig)
    assert r.returncode == 1 and r.stdout.count("unreachable: ssh failed") == 2, r.stdout + r.stderr
    ctrl = _controller(tmp_path / "c.toml", k_sf=500.0)
    r = _cli("deploy", "--gains", ctrl, "--rig", rig, "--dry-run", cwd=tmp_path)
    assert r.returncode == 1 and "deploy failed at step preflight on" in r.stderr and "ssh failed" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "softseg-out").exists()


# ---- rehearsal without the Pis, and probes in parallel ----------------------------------------------------

def _invalid_rig(tmp_path: Path, extra: str = "") -> Path:
    """The example rig with hosts no resolver knows (RFC 6761 .invalid) and a key file under tmp_path."""
    text = EXAMPLE_RIG.read_text()
    for old in ('host = "192.168.50.11"', 'host = "192.168.50.12"', 'key_file = "/etc/softseg/link.key"'):
        assert old in text, old
    text = (text.replace('host = "192.168.50.11"', 'host = "pi-high.invalid"')
            .replace('host = "192.168.50.12"', 'host = "pi-low.invalid"')
            .replace('key_file = "/etc/softseg/link.key"', f'key_file = "{tmp_path / "link.key"}"'))
    rig = tmp_path / "rig.toml"
    rig.write_text(text + extra)
    return rig


def _stand_in(bin_dir: Path, name: str, body: str) -> None:
    bin_dir.mkdir(exist_ok=True)
    p = bin_dir / name
    p.write_text(f"#!{sys.executable}\nimport sys, os, time, pathlib\n{body}\n")
    p.chmod(0o755)


def _cli_path(bin_dir: Path, *args, cwd):
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
           "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "softseg.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=120)


def test_offline_dry_run_builds_bundle_and_units_and_contacts_no_host(tmp_path):
    """ssh and rsync on PATH are stand-ins that record the call and fail: an offline rehearsal must not run them."""
    called = tmp_path / "called.txt"
    for tool in ("ssh", "rsync"):
        _stand_in(tmp_path / "bin", tool, f"open({str(called)!r}, 'a').write({tool!r} + ' ' + ' '.join(sys.argv[1:])"
                                          " + '\\n')\nsys.exit(99)")
    rig = _invalid_rig(tmp_path)
    ctrl = _controller(tmp_path / "c.toml", k_sf=500.0)
    work = tmp_path / "ws"
    work.mkdir()
    r = _cli_path(tmp_path / "bin", "deploy", "--gains", ctrl, "--rig", rig, "--dry-run", "--offline", cwd=work)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not called.exists(), called.read_text()
    out = r.stdout
    # the local steps, in order, then the plan: the bundle, both units' command lines, hosts not probed
    assert out.index("[1/2] check") < out.index("[2/2] bundle") < out.index("deploy plan (dry run")
    assert "no host contacted" in out and out.count("not probed (--offline)") == 2 and "probing" not in out
    assert "pi-high.invalid:22" in out and "pi-low.invalid:22" in out
    assert "ExecStart=/opt/softseg/current/venv/bin/softseg rig low" in out
    assert "ExecStart=/opt/softseg/current/venv/bin/softseg rig high" in out
    assert "softseg-0.1.0-py3-none-any.whl" in out and "would be created (0600)" in out
    assert "placeholder key" in out              # no key yet: the real bundle's id will differ, and says so
    # nothing written: no key, no softseg-out in the working directory
    assert not (tmp_path / "link.key").exists() and list(work.iterdir()) == []
    # with --work-dir the rehearsed bundle is kept there, and with a key it is the bundle a deploy would build
    from softseg.realtime.link import create_key_file

    create_key_file(tmp_path / "link.key")
    r = _cli_path(tmp_path / "bin", "deploy", "--gains", ctrl, "--rig", rig, "--dry-run", "--offline",
                  "--work-dir", tmp_path / "kept", cwd=work)
    assert r.returncode == 0 and not called.exists(), r.stdout + r.stderr
    (bundle,) = (tmp_path / "kept" / "bundles").iterdir()
    assert f"bundle         {bundle.name} (" in r.stdout and "placeholder" not in r.stdout
    assert sorted(p.name for p in (bundle / "units").iterdir()) == ["softseg-high.service", "softseg-low.service"]
    assert json.loads((bundle / "manifest.json").read_text())["controller_sha256"] == gains_hash(load_gains(ctrl))
    # --offline is a rehearsal only
    r = _cli_path(tmp_path / "bin", "deploy", "--gains", ctrl, "--rig", rig, "--offline", cwd=work)
    assert r.returncode == 2 and "--dry-run --offline" in r.stderr and not called.exists()


#: an ssh stand-in that does not answer until the other host's probe has started too: probes one after the
#: other would wait here for ever (until the 30 s guard, which marks the run as serial); in parallel both go on
_BARRIER_SSH = """
args = sys.argv[1:]
target = args[args.index("--") + 1]
d = pathlib.Path({folder!r})
(d / ("started-" + target)).write_text("")
end = time.monotonic() + 30
while len(list(d.glob("started-*"))) < 2:
    if time.monotonic() > end:
        (d / "serial").write_text(target)
        break
    time.sleep(0.02)
sys.stderr.write(f"ssh: connect to host {{target}} port 22: Connection refused\\n")
sys.exit(255)
"""


@pytest.mark.parametrize("command", [("rig", "status"), ("deploy", "--dry-run")])
def test_hosts_are_probed_in_parallel(tmp_path, command):
    marks = tmp_path / "marks"
    marks.mkdir()
    _stand_in(tmp_path / "bin", "ssh", _BARRIER_SSH.format(folder=str(marks)))
    _stand_in(tmp_path / "bin", "rsync", "sys.exit(99)")
    rig = _invalid_rig(tmp_path)
    args = [*command, "--rig", rig] + (["--gains", _controller(tmp_path / "c.toml")] if command[0] == "deploy"
                                       else [])
    r = _cli_path(tmp_path / "bin", *args, cwd=tmp_path)
    assert not (marks / "serial").exists(), "the second host was probed only after the first one"
    assert sorted(p.name for p in marks.glob("started-*")) == ["started-pi-high.invalid", "started-pi-low.invalid"]
    assert r.returncode == 1, r.stdout + r.stderr
    if command[0] == "rig":
        assert r.stdout.count("unreachable: ssh failed: ssh: connect to host") == 2, r.stdout
    else:
        # the local steps pass and say so, then both probes are announced with their timeout
        out = r.stdout
        assert out.index("[1/3] check") < out.index("[2/3] bundle") < out.index("probing high (")
        assert "probing high (pi-high.invalid:22, timeout 10 s)…" in out and "probing low (pi-low.invalid:22" in out
        assert "deploy failed at step preflight on high" in r.stderr and len(r.stderr.strip().splitlines()) == 1
