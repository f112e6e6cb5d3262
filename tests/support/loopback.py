"""The loopback rig: sshd on 127.0.0.1, two folders standing for the Pis, and the virtual plant serving them.

A module-scoped fixture; a test module takes it with ``from tests.support.loopback import loopback``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from softseg.deploy.wheels import repack_installed
from softseg.realtime import supervise
from softseg.realtime.rigconfig import load_rig_config
from tests.support import sshd

ROOT = Path(__file__).resolve().parents[2]

__all__ = ["loopback"]


def _require_sshd():
    reason = sshd.missing_reason()
    if reason:
        if os.environ.get("SOFTSEG_REQUIRE_SSHD") == "1":
            pytest.fail(reason)
        pytest.skip(reason)


@pytest.fixture(scope="module")
def loopback(tmp_path_factory, fmu2):
    """sshd on 127.0.0.1, the virtual plant serving a bus and NatNet, and a rig.toml for two 'Pis'."""
    _require_sshd()
    from softseg.design.simulation.cosim import CoSimulation
    from softseg.design.simulation.scenario import load_scenario
    from softseg.design.virtual.virtual_rig import CALIBRATION, VirtualRig, _free_udp_port

    base = tmp_path_factory.mktemp("loopback")
    ssh = sshd.start_sshd(base / "ssh")
    ws = base / "workstation"
    ws.mkdir()
    house = ws / "wheels"
    for dist in ("numpy", "smbus2"):      # the Pis have no internet: the bundle brings their wheels
        repack_installed(dist, house)
    ports = {"low": _free_udp_port(), "mocap": _free_udp_port(), "data": _free_udp_port()}
    cal = "\n".join(f"{k} = {v!r}" for k, v in CALIBRATION.items())

    def rig_text(bus: str) -> str:
        return f"""name = "loopback rig"
[high]
host = "127.0.0.1"
[low]
host = "127.0.0.1"
bind = "127.0.0.1"
command_port = {ports['low']}
# each SMBus call of the emulated bus is a loopback round trip to this process: ~6-7 ms a cycle with the
# ADC's real conversion waits, more than the 8.3 ms of 120 Hz leaves on a shared machine
rate_hz = 60.0
[mocap]
server = "127.0.0.1"
local_address = "127.0.0.1"
command_port = {ports['mocap']}
data_port = {ports['data']}
connect_timeout_s = 20.0
[i2c]
virtual_bus = "{bus}"
[i2c.calibration]
{cal}
[safety]
p_max_psi = 25.0
p_safe_psi = 1.0
[link]
key_file = "link.key"
[reference]
duration_s = 3600.0
[deploy]
user = "{ssh.user}"
ssh_port = {ssh.port}
identity_file = "{ssh.identity_file}"
known_hosts_file = "{ssh.known_hosts_file}"
high_root = "{base / 'pi-high'}"
low_root = "{base / 'pi-low'}"
python = "{getattr(sys, '_base_executable', sys.executable)}"
service_manager = "supervisor"
wheelhouse = "wheels"
verify_timeout_s = 60.0
keep_releases = 2
# the wiring is checked here (statuses present, hashes right, commands accepted, no non-finite output),
# not how promptly a shared 2-core machine running both 'Pis', the plant and sshd schedules them: the
# timing thresholds are wide open (a Pi's defaults: test_judge_status_thresholds; figures: benchmarks/rig.py)
min_rate_fraction = 0.0
max_jitter_ms = 1000.0
max_overruns = 1000
max_frame_to_send_ms = 1000.0
max_safe_commands = 1000
"""
    rig = ws / "rig.toml"
    rig.write_text(rig_text(""))
    # the same rig, deployed to two other folders with "systemd" (a stand-in systemctl over the same units)
    units = base / "systemd"
    units.mkdir()
    fake = base / "systemctl"
    fake.write_text(f"#!/bin/sh\nexport FAKE_SYSTEMD_UNIT_DIR='{units}' PYTHONPATH='{ROOT / 'src'}:{ROOT}'\n"
                    f"exec '{sys.executable}' '{ROOT / 'tests' / 'support' / 'fake_systemctl.py'}' \"$@\"\n")
    fake.chmod(0o755)

    def systemd_variant(text: str) -> str:
        text = text.replace('service_manager = "supervisor"',
                            f'service_manager = "systemd"\nsystemctl = "{fake}"\nunit_dir = "{units}"')
        return text.replace(str(base / "pi-high"), str(base / "sd-high")).replace(str(base / "pi-low"),
                                                                                  str(base / "sd-low"))

    sim = CoSimulation(fmu2)
    plant = VirtualRig(load_scenario("free"), load_rig_config(rig), sim)
    bus = f"127.0.0.1:{plant.start_bus_server()}"
    rig.write_text(rig_text(bus))
    (ws / "rig-systemd.toml").write_text(systemd_variant(rig_text(bus)))
    plant.start()
    plant.run_plant(3600.0)
    yield {"base": base, "ws": ws, "rig": rig, "plant": plant, "ssh": ssh, "cfg": load_rig_config(rig),
           "units": units}
    for root in (base / "pi-high", base / "pi-low", units):
        for name in ("softseg-high", "softseg-low"):
            try:
                supervise.stop(name, root / "state", timeout_s=10)
            except OSError:
                pass
    plant.stop()
    sim.close()
    ssh.stop()
