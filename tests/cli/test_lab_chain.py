"""The lab's chain on the virtual rig, end to end: plan -> excite -> identify -> design -> deploy -> track.

One slow test (README's five-line lab procedure): a plant with non-default k, d, alpha is hidden
in the FMU; the rig's own excite program records the trials; identification must find the hidden values
within 2 %; the designed controller is deployed to the loopback rig of tests/support/loopback.py (sshd, two
folders as the Pis) and the deployed files then run on the lockstep virtual rig against the same plant,
where they must track the reference as the offline co-simulation of the same gains and model does.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from softseg.cli import main

ROOT = Path(__file__).resolve().parents[2]

TRUTH = {"k": 0.62, "d": 1.08, "alpha": 0.0262}    # Parameters(): k 0.4897, d 0.8616, alpha 0.02205


def _cli(*args, cwd):
    """softseg as its own process (deploy runs ssh, rsync and the Pis' programs as a user's shell would)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "softseg.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=600)


@pytest.mark.slow
def test_plan_excite_identify_design_deploy_track(loopback, fmu2, sim, tmp_path, monkeypatch):  # noqa: F811
    from softseg.design.identification import load_params
    from softseg.design.simulation.scenario import load_scenario
    from softseg.design.virtual.lockstep import run_lockstep_rig
    from softseg.realtime.gains import load_gains

    monkeypatch.chdir(tmp_path)
    (tmp_path / "plant.toml").write_text("[plant]\n" + "".join(f"{k} = {v!r}\n" for k, v in TRUTH.items()))
    # 1-3. plan, excite on the virtual rig (the hidden plant), identify from the rig's files
    assert main(["identify", "--plan", "plan", "--trials", "2", "--duration-s", "20", "--seed", "5"]) == 0
    assert main(["rig", "virtual", "--excite", "plan", "--plant", "plant.toml", "--out", "data",
                 "--fmu", str(fmu2)]) == 0
    assert main(["identify", "--data", "data", "--out-file", "params.toml"]) == 0
    found, bounds = load_params(tmp_path / "params.toml")
    for name, value in TRUTH.items():
        assert getattr(found, name) == pytest.approx(value, rel=0.02), name
    # 4. design on the identified plant (the co-simulated check at the corners is skipped for time; step 6 is
    # the closed-loop check, on the rig's programs)
    assert main(["design", "--params", "params.toml", "--out-file", "controller.toml", "--fmu", str(fmu2),
                 "--no-verify"]) == 0
    # 5. deploy to the loopback rig
    ws = loopback["ws"]
    r = _cli("deploy", "--gains", tmp_path / "controller.toml", "--params", tmp_path / "params.toml",
             "--rig", loopback["rig"], cwd=ws)
    print(r.stdout, r.stderr)
    assert r.returncode == 0, r.stdout + r.stderr
    release = loopback["base"] / "pi-high" / "current"
    assert (release / "controller.toml").read_bytes() == (tmp_path / "controller.toml").read_bytes()
    assert (release / "params.toml").read_bytes() == (tmp_path / "params.toml").read_bytes()
    # 6. the deployed controller and model on the virtual rig, against the hidden plant
    (tmp_path / "track.toml").write_text(
        "duration_s = 16.0\n[reference]\nstart_deg = 0.0\npeak_deg = 10.0\nrate_deg_s = 2.0\nt_start_s = 1.0\n"
        "hold_s = 6.0\n[plant]\n" + "".join(f"{k} = {v!r}\n" for k, v in TRUTH.items()))
    sc = load_scenario(tmp_path / "track.toml")
    res = run_lockstep_rig(sc, out_dir=tmp_path / "track", sim=sim, gains=release / "controller.toml",
                           params=release / "params.toml")
    offline = sim.run("smcwndos", sc, gains=load_gains(release / "controller.toml"), nominal=found)
    m_rig, m_off = res["metrics"], offline.metrics
    print(f"identified {found.k:.4f} {found.d:.4f} {found.alpha:.5f}; rmse rig {m_rig['rmse_deg']:.4f} deg, "
          f"offline {m_off['rmse_deg']:.4f} deg")
    assert m_rig["rmse_deg"] <= m_off["rmse_deg"] + 0.05 and m_rig["rmse_deg"] < 0.5
    assert res["low"]["link"]["bad_mac"] == 0 and res["high"]["counts"]["nonfinite"] == 0
