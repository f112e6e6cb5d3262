"""Closed-loop co-simulation (softseg.design.simulation.cosim) against the draft's experimental claims (Table 2)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from softseg.design.simulation.cosim import run_cosim
from softseg.design.simulation.scenario import PlantOverride, Sensor, load_scenario
from softseg.plant_fmu import Parameters
from softseg.realtime.columns import TRACE_COLUMNS
from softseg.realtime.gains import Bounds

P = Parameters()
B = Bounds()
# Corners of the uncertainty box (true plant off-nominal, controller nominal) on which the task is feasible;
# docs/controllers.md says why the corners with a weak actuator and a stiff segment are not.
PLANTS = {
    "nominal": PlantOverride(),
    "soft-light-weak": PlantOverride(k=P.k - B.delta_k, d=P.d - B.delta_d, alpha=P.alpha - B.delta_alpha),
    "stiff-damped-strong": PlantOverride(k=P.k + B.delta_k, d=P.d + B.delta_d, alpha=P.alpha + B.delta_alpha),
    "soft-damped-strong": PlantOverride(k=P.k - B.delta_k, d=P.d + B.delta_d, alpha=P.alpha + B.delta_alpha),
}
RUNS = (("smc", None), ("smcndo", "commanded"), ("smcndo-sat", "applied"), ("smcwndos", None))


@pytest.fixture(scope="module")
def table(sim):
    """Every controller on both scenarios and every plant: {(plant, scenario, label): result}."""
    out = {}
    for plant, override in PLANTS.items():
        for name in ("free", "object"):
            sc = dataclasses.replace(load_scenario(name), plant=override)
            for label, observer in RUNS:
                controller = label.replace("-sat", "")
                out[plant, name, label] = sim.run(controller, sc, observer_input=observer)
    return out


@pytest.mark.parametrize("plant", PLANTS)
def test_object_competitors_press_near_the_limit_smcwndos_is_compliant(table, plant):
    np_ = {label: table[plant, "object", label].metrics["np"] for label, _ in RUNS}
    assert np_["smc"] >= 0.8 and np_["smcndo"] >= 0.8  # "both competitors get close to the maximum"
    assert np_["smcwndos"] <= 0.5 * min(np_["smc"], np_["smcndo"])


@pytest.mark.parametrize("plant", PLANTS)
def test_object_overshoot_ranking(table, plant):
    mpo = {label: table[plant, "object", label].metrics["mpo_deg"] for label, _ in RUNS}
    assert mpo["smcwndos"] <= min(mpo.values()) + 0.1          # smallest, ties within 0.1 deg
    assert mpo["smcndo"] == max(mpo.values())                    # the draft's observer: largest
    assert mpo["smcndo-sat"] < 0.2 * mpo["smcndo"]               # the saturation-aware observer closes the gap


@pytest.mark.parametrize("plant", PLANTS)
def test_smcwndos_detects_contact_and_recovers(table, plant):
    m = table[plant, "object", "smcwndos"].metrics
    sc = load_scenario("object")
    assert m["contact_onset_s"] is not None and m["contact_detected_s"] is not None
    assert 0 <= m["contact_detected_s"] - m["contact_onset_s"] <= 1.0
    assert m["recovered_s"] is not None and m["recovered_s"] - sc.obstacle.remove_at_s <= 10.0
    modes = [mode for _, mode in m["mode_switches"]]
    assert modes[:4] == ["normal", "compliant", "recovery", "normal"]


@pytest.mark.parametrize("plant", PLANTS)
def test_free_smcwndos_stays_normal_and_tracks(table, plant):
    m = table[plant, "free", "smcwndos"].metrics
    assert [mode for _, mode in m["mode_switches"]] == ["normal"]
    assert m["rmse_deg"] <= 0.5


def test_conventional_smc_chatters(table):
    chatter = table["nominal", "free", "smc"].metrics["chatter"]
    smooth = table["nominal", "free", "smcndo"].metrics["chatter"]
    assert chatter["amplitude_deg"] > 3 * smooth["amplitude_deg"] and chatter["frequency_hz"] > 1.0


def test_nothing_diverges_and_pressures_stay_in_range(table):
    for result in table.values():
        tr = result.trace
        for c in TRACE_COLUMNS:
            if c != "mode":
                assert np.all(np.isfinite(tr[c])), c
        for c in ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "p_1_psi", "p_2_psi", "p_3_psi"):
            assert tr[c].min() >= -1e-9 and tr[c].max() <= P.p_max_psi + 1e-9, c


def test_saturation_is_reported_not_hidden(table):
    tr = table["nominal", "object", "smc"].trace
    sat = tr["saturated"] == 1
    assert sat.any()
    assert np.all(np.abs(tr["u_applied"][sat]) < np.abs(tr["u"][sat]))
    assert np.allclose(tr["u_applied"][~sat], tr["u"][~sat], atol=1e-9)


@pytest.mark.parametrize("name", ["free", "object"])
def test_motion_capture_noise_and_latency_neither_trigger_nor_hide_contact(sim, name):
    sc = dataclasses.replace(load_scenario(name), sensor=Sensor(latency_s=0.010, noise_deg=0.03), seed=3)
    m = sim.run("smcwndos", sc).metrics
    if name == "free":
        assert [mode for _, mode in m["mode_switches"]] == ["normal"]
    else:
        assert 0 <= m["contact_detected_s"] - m["contact_onset_s"] <= 1.0
        assert m["recovered_s"] - sc.obstacle.remove_at_s <= 10.0


def test_same_seed_same_numbers(sim):
    sc = dataclasses.replace(load_scenario("object"), sensor=Sensor(latency_s=0.004, noise_deg=0.02), seed=11)
    a, b = sim.run("smcwndos", sc), sim.run("smcwndos", sc)
    np.testing.assert_array_equal(a.trace["theta_deg"], b.trace["theta_deg"])
    c = sim.run("smcwndos", dataclasses.replace(sc, seed=12))
    assert not np.array_equal(a.trace["theta_meas_deg"], c.trace["theta_meas_deg"])


def test_latency_delays_the_measurement(sim):
    base = dataclasses.replace(load_scenario("free"), sensor=Sensor(latency_s=0.0, noise_deg=0.0), duration_s=20.0)
    late = dataclasses.replace(base, sensor=Sensor(latency_s=0.0125, noise_deg=0.0))  # 1.5 periods at 120 Hz
    a, b = sim.run("smcndo", base), sim.run("smcndo", late)
    # on the ramp (1 deg/s) the measurement lags the truth by latency * rate
    t = a.trace["t_s"]
    ramp = (t > 5) & (t < 15)
    lag = np.mean(b.trace["theta_deg"][ramp] - b.trace["theta_meas_deg"][ramp])
    assert lag == pytest.approx(0.0125 * 1.0, rel=0.05)
    assert np.max(np.abs(a.trace["theta_deg"][ramp] - a.trace["theta_meas_deg"][ramp])) < 1e-9


def test_run_writes_trace_and_metrics(tmp_path, fmu2):
    result, folder = run_cosim("smcwndos", "object", out_dir=tmp_path / "run", fmu=fmu2)
    with open(folder / "trace.csv") as fh:
        rows = list(csv.DictReader(fh))
    required = {"t_s", "theta_ref_deg", "theta_deg", "mode", "delta_hat", "u", "p_cmd_1_psi", "p_cmd_2_psi",
                "p_cmd_3_psi", "p_1_psi", "p_2_psi", "p_3_psi", "in_contact"}
    assert required <= set(rows[0])
    assert len(rows) == len(result.trace["t_s"]) == int(round(50.0 * 120)) + 1
    assert float(rows[1200]["t_s"]) == pytest.approx(10.0)
    metrics = json.loads((folder / "metrics.json").read_text())
    for key in ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "contact_onset_s", "contact_detected_s",
                "contact_end_s", "mode_switches", "saturation_fraction", "wall_time_s", "chatter"):
        assert key in metrics, key
    # the metrics agree with the trace they were computed from (recomputed here by hand)
    t = np.array([float(r["t_s"]) for r in rows])
    pmax = np.max([[float(r[f"p_{i}_psi"]) for i in (1, 2, 3)] for r in rows], axis=1)
    touch = np.array([float(r["in_contact"]) for r in rows]) > 0.5
    window = (t >= t[touch][0]) & (t < 22.0)
    assert metrics["np"] == pytest.approx(np.mean(pmax[window]) / P.p_max_psi, rel=1e-6)
    assert metrics["contact_onset_s"] == pytest.approx(t[touch][0])


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "softseg.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


@pytest.mark.parametrize("content, key", [
    ("duration_s = -5\n", "duration_s"),
    ("[reference]\nrate_deg_s = 'fast'\n", "rate_deg_s"),
    ("[sensor]\nlatency_s = 0.01\nfoo = 1\n", "foo"),
    ("controller_rate_hz = 0\n", "controller_rate_hz"),
])
def test_bad_scenario_file_is_a_one_line_error_with_exit_2(tmp_path, fmu2, content, key):
    bad = tmp_path / "bad.toml"
    bad.write_text(content)
    r = _cli("cosim", "--controller", "smc", "--scenario", str(bad), "--fmu", str(fmu2), cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "bad.toml" in lines[0] and key in lines[0], r.stderr
    assert not (tmp_path / "softseg-out").exists()  # nothing written


def test_bad_gains_file_is_a_one_line_error_with_exit_2(tmp_path, fmu2):
    bad = tmp_path / "controller.toml"
    bad.write_text("[smcndo]\nk_w = 500.0\n")  # unstable at 120 Hz
    r = _cli("cosim", "--controller", "smcndo", "--scenario", "free", "--gains", str(bad), "--fmu", str(fmu2),
             cwd=tmp_path)
    assert r.returncode == 2 and "k_w" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_cli_all_prints_the_table(tmp_path, fmu2):
    r = _cli("cosim", "--all", "--fmu", str(fmu2), "--out", str(tmp_path / "all"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "smcwndos" in r.stdout and "NP" in r.stdout
    rows = json.loads((tmp_path / "all" / "table2.json").read_text())
    assert len(rows) == 8 and math.isfinite(rows[-1]["metrics"]["np"])


def test_a_diverging_run_says_why_and_prints_nothing(sim, capfd):
    """An FMU refusal is a result with status diverged (the FMU's own message as the reason, not on stdout:
    sweep workers share it) and the trace up to the refused step: a damper d/m beyond the FMU's RK4 stability
    limit (d = 20 N.m.s/rad), refused whatever the controller does."""
    sc = dataclasses.replace(load_scenario("object"), plant=PlantOverride(d=20.0))
    res = sim.run("smcwndos", sc)
    why = res.diverged_reason
    assert res.status == "diverged" and res.metrics["status"] == "diverged"
    assert "the FMU refused the step at t = " in why and "RK4" in why
    assert "[ERROR]" in why and "\n" not in why
    t_refused = float(why.split("t = ")[1].split(" s")[0])
    assert res.trace["t_s"][-1] == pytest.approx(t_refused, abs=1.0 / sc.controller_rate_hz)
    assert res.trace["t_s"][-1] < sc.duration_s - 1.0     # cut at the refusal, not run to the end
    out, err = capfd.readouterr()
    assert "RK4" not in out + err
    assert sim.run("smcwndos", load_scenario("free")).metrics["rmse_deg"] < 0.1   # the instance still works


# a soft plant: k = 0.05 N.m/rad (a tenth of the nominal) with the light damper and strong actuator of the
# draft's box, in a scenario's [plant] table: SMCNDO runs away after the plate (no FMU error), SMCWNDOS stays in
# bounds but does not do the task (it swings past the path after the plate)
SOFT = """name = "soft"
[obstacle]
angle_deg = 10.0
remove_at_s = 22.0
[plant]
k = 0.05
d = 0.2016
alpha = 0.0398
"""


def test_a_soft_plant_is_a_diverged_verdict_exit_1(tmp_path, fmu2, capsys):
    from softseg.cli import main

    scenario = tmp_path / "soft.toml"
    scenario.write_text(SOFT)
    out = tmp_path / "soft-smcndo"
    assert main(["cosim", "--controller", "smcndo", "--scenario", str(scenario), "--fmu", str(fmu2),
                 "--out", str(out)]) == 1
    stdout = capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "diverged" and m["diverged_reason"].startswith("tracking error")
    assert f"DIVERGED: smcndo on soft: {m['diverged_reason']}" in stdout
    # the reference: the trace itself, read back from the CSV: the first sample beyond 15 + 45 deg of error
    with open(out / "trace.csv") as fh:
        rows = list(csv.DictReader(fh))
    err = np.array([abs(float(r["theta_deg"]) - float(r["theta_ref_deg"])) for r in rows])
    first = int(np.argmax(err > 60.0))
    assert err.max() > 60.0 and f"t = {float(rows[first]['t_s']):.4g} s" in m["diverged_reason"]

    out = tmp_path / "soft-smcwndos"
    assert main(["cosim", "--controller", "smcwndos", "--scenario", str(scenario), "--fmu", str(fmu2),
                 "--out", str(out)]) == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "failed" and m["diverged_reason"] is None and m["failures"]
    printed = capsys.readouterr().out
    assert "FAILED: smcwndos on soft: the task was not done" in printed
    assert all(f"  - {line}" in printed for line in m["failures"])

    # a plant the FMU refuses to step whatever the controller does (d/m beyond its RK4 stability limit): the
    # refusal is a diverged run too, not an error
    stiff = tmp_path / "overdamped.toml"
    stiff.write_text(SOFT.replace('name = "soft"', 'name = "overdamped"').replace("d = 0.2016", "d = 20.0"))
    out = tmp_path / "overdamped-smcwndos"
    assert main(["cosim", "--controller", "smcwndos", "--scenario", str(stiff), "--fmu", str(fmu2),
                 "--out", str(out)]) == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "diverged" and "the FMU refused the step" in m["diverged_reason"]
    assert "DIVERGED" in capsys.readouterr().out

    out = tmp_path / "nominal"
    assert main(["cosim", "--controller", "smcwndos", "--scenario", "object", "--fmu", str(fmu2),
                 "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["diverged_reason"] is None
    assert "DIVERGED:" not in capsys.readouterr().out


def test_bad_input_stays_exit_2(tmp_path, fmu2, capsys):
    from softseg.cli import main

    scenario = tmp_path / "bad.toml"
    scenario.write_text(SOFT.replace("k = 0.05", "k = -1.0"))
    assert main(["cosim", "--controller", "smcndo", "--scenario", str(scenario), "--fmu", str(fmu2),
                 "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_cosim_all_exits_1_and_names_the_diverged_runs(tmp_path, fmu2, capsys, monkeypatch):
    """cosim --all on the real runs, with one scenario swapped for the soft plant: its diverged rows are
    named, and the exit status is 1 since SMCWNDOS did not do its task there (the table still prints every
    row; the baselines' verdicts are shown, not counted)."""
    import softseg.design.simulation.cosim as cosim
    from softseg.cli import main

    scenario = tmp_path / "soft.toml"
    scenario.write_text(SOFT)
    real = cosim.run_table
    monkeypatch.setattr(cosim, "run_table", lambda *a, **k: real(*a, **{**k, "scenarios": ("free", scenario)}))
    assert main(["cosim", "--all", "--fmu", str(fmu2), "--out", str(tmp_path / "all")]) == 1
    out = capsys.readouterr().out
    rows = json.loads((tmp_path / "all" / "table2.json").read_text())
    diverged = [r for r in rows if r["metrics"]["status"] == "diverged"]
    assert {r["scenario"] for r in diverged} == {"soft"} and "smcndo" in {r["controller"] for r in diverged}
    for r in diverged:
        assert (f"DIVERGED: {r['controller']} on soft (baseline, not counted): {r['metrics']['diverged_reason']}"
                in out)
    table = [line for line in out.splitlines() if line.split() and line.split()[0] in ("smc", "smcndo",
                                                                                          "smcndo-sat", "smcwndos")]
    assert sum(line.split()[-1] == "DIVERGED" for line in table) == len(diverged)
    own = [r for r in rows if r["controller"] == "smcwndos" and r["scenario"] == "soft"][0]
    assert own["metrics"]["status"] == "failed" and "FAILED: smcwndos on soft: the task was not done" in out
    assert "sat [-]" in out and '"-": no value' in out
