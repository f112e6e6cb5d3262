"""The virtual rig: FMU + emulated I2C + NatNet server, the unchanged high level (a process) and low level.

Real time: each test lasts as long as its scenario (20 s, 6 s, 6 s).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from softseg.design.scenario import load_scenario
from softseg.design.virtual_rig import run_virtual_rig
from softseg.realtime.telemetry import read_telemetry

pytestmark = pytest.mark.slow

# object-like, shortened: the tip meets the plate at 8 deg on the way up (~6.3 s), the plate goes at 12 s
# while the reference holds its 12 deg peak (9..17 s), then the way down begins.
SHORT = """
name = "object-short"
duration_s = 20.0
[reference]
start_deg = 0.0
peak_deg = 12.0
rate_deg_s = 1.5
t_start_s = 1.0
hold_s = 8.0
[obstacle]
angle_deg = 8.0
remove_at_s = 12.0
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("scenario") / "object_short.toml"
    p.write_text(SHORT)
    return load_scenario(p)


def _states(path, col="state"):
    header, rows, _ = read_telemetry(path)
    i, t = header.index(col), header.index("t_s")
    return [(float(r[t]), r[i]) for r in rows]


def test_virtual_rig_agrees_with_the_offline_cosimulation(sim, short, tmp_path):
    offline = sim.run("smcwndos", short)
    res = run_virtual_rig(short, out_dir=tmp_path, sim=sim)
    m_off, m_vr = offline.metrics, res["metrics"]
    print(f"rmse offline {m_off['rmse_deg']:.4f} deg, virtual rig {m_vr['rmse_deg']:.4f} deg")
    assert abs(m_vr["rmse_deg"] - m_off["rmse_deg"]) <= 0.5
    # the same story: contact, compliance, recovery after the plate goes
    modes = set(res["result"].trace["mode"])
    assert {"normal", "compliant", "recovery"} <= modes
    assert (tmp_path / "trace.csv").exists() and "rmse_deg" in json.loads((tmp_path / "metrics.json").read_text())
    low = res["low"]
    assert low["stopped_by"] == "SIGTERM" and low["returncode"] == 0 and low["safe_written"]
    assert low["states"]["fault_i2c"] == low["states"]["fault_nonfinite"] == 0 and res["faults"]["dacs_at_safe_at_exit"]
    assert low["states"]["watchdog"] <= 0.01 * low["periods"]
    trace = res["result"].trace
    assert max(trace[f"p_cmd_{i}_psi"].max() for i in (1, 2, 3)) <= 25.0 + 1e-9
    assert res["high"]["counts"]["frames"] >= 0.98 * 20 * 120


def test_mocap_dropout_then_killed_high_level(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=6.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, faults={"mocap_dropout": (2.0, 2.5), "kill_high_at_s": 4.5})
    # dropout: the high level holds, then (after mocap_timeout_ms = 100) asks for safe, then resumes
    high = _states(tmp_path / "high.csv")
    during = [s for t, s in high if 2.0 < t < 2.5]
    assert "hold" in during and "safe" in during
    assert any(s == "run" for t, s in high if 2.6 < t < 4.4)
    low = _states(tmp_path / "low.csv")
    assert "safe_request" in {s for _, s in low}
    i_safe = max(i for i, (_, s) in enumerate(low) if s == "safe_request")
    assert any(s == "run" for _, s in low[i_safe:])        # back to run after the dropout
    # SIGKILL of the high level: the low level's watchdog takes it to p_safe
    ms = res["faults"]["safe_after_ms"]
    print(f"high level killed at t = {res['faults']['killed_at_s']:.3f} s: low level at p_safe after {ms:.1f} ms "
          f"(watchdog {res['faults']['watchdog_ms']:g} ms)")
    assert ms is not None and ms < 50.0
    assert res["low"]["states"]["watchdog"] > 0


def test_packet_loss_and_forged_and_replayed_commands(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=6.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim,
                          faults={"command_loss": 0.10, "inject_every": 25, "seed": 1})
    proxy = res["faults"]["proxy"]
    link = res["low"]["link"]
    n = proxy["forwarded"] + proxy["dropped"]
    assert 0.06 < proxy["dropped"] / n < 0.14
    assert proxy["forged"] > 20 and link["bad_mac"] == proxy["forged"]
    assert link["replayed"] + link["out_of_order"] == proxy["replayed"]
    assert link["accepted"] <= proxy["forwarded"]
    # the forged p_max commands never reached the DACs
    header, rows, _ = read_telemetry(tmp_path / "low.csv")
    i = header.index("p_cmd_1_psi")
    assert max(float(r[i]) for r in rows) < 25.0
    # 10 % loss: three lost in a row (0.1 %) trips the 25 ms watchdog only rarely; tracking is still good
    assert res["low"]["states"]["watchdog"] <= 0.02 * res["low"]["periods"]
    e = res["result"].trace["theta_deg"] - res["result"].trace["theta_ref_deg"]
    assert np.sqrt(np.mean(e[res["result"].trace["t_s"] < 5.0] ** 2)) < 1.0


def test_low_level_in_a_thread(sim, short, tmp_path):
    """The fallback: the low level in a thread of the virtual rig, on the emulated bus directly."""
    sc = dataclasses.replace(short, duration_s=3.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, low_process=False)
    assert res["low"]["stopped_by"] == "stop" and res["low"]["states"]["run"] > 300
    assert res["faults"]["dacs_at_safe_at_exit"] and res["metrics"]["rmse_deg"] < 0.5
