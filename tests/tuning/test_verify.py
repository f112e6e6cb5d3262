"""The co-simulated verification of `softseg design` (softseg.design.tuning.verify) and its honest verdicts.

The designed gains are checked here by a loop of this file's own: the co-simulation's raw traces, reduced by
hand-written formulas (not softseg.design.simulation.metrics, not the design's verdict), at every feasible corner.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib

import numpy as np
import pytest

from softseg.cli import main
from softseg.design.simulation.scenario import PlantOverride, load_scenario
from softseg.design.tuning.box import Box, corner_feasibility
from softseg.design.tuning.gains import Spec, design_gains
from softseg.design.tuning.verify import Criteria, command_noise, diverged_baselines, judge_plant
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Bounds, Gains, gains_hash, load_gains

P = Parameters()
# a tenth of the draft's box: what identification on good data gives.  Over it SMC's eta (eq 14) is small,
# so SMC pushes the plate at NP ~ 0.4 and is no baseline of the NP-ratio criterion there (it does not press
# the plate); SMCNDO is (docs/design.md, "Verification").  Every criterion at its default.
NARROW = Box(P, Bounds(delta_k=0.04345, delta_d=0.066, delta_alpha=0.1 * Bounds().delta_alpha), "file",
             "tests", "the documented plant", "a tenth of the draft's box")
SPEC = Spec(n_samples=2, max_verified=2)


@pytest.fixture(scope="module")
def designed(fmu2):
    # the box's plants only: the lab fabric lies outside a box this narrow around the documented plant (its
    # regulators' slew and its stiffening are mismatch the box cannot hold), which the next fixture's design
    # refuses for; the lab's own box comes from identifying its fabric (tests/sweep/test_envelope_cases.py)
    return design_gains(SPEC, box=NARROW, fmu=fmu2, verify=True, workers=0, lab_fabric=False)


def _own_reduction(tr, scenario, p_max):
    """Table 2's quantities from a raw trace, written out here (the draft's definitions, docs/design.md)."""
    t, th, ref = tr["t_s"], tr["theta_deg"], tr["theta_ref_deg"]
    e = th - ref
    out = {"rmse": math.sqrt(float(np.mean(e * e))), "left_normal": bool(np.any(tr["mode"] != "normal")),
           "finite": bool(np.all(np.isfinite(th))), "max_abs_theta": float(np.max(np.abs(th)))}
    ob = scenario.obstacle
    if ob is None:
        return out
    touch = np.nonzero(tr["in_contact"] > 0.5)[0]
    comp = np.nonzero(tr["mode"] == "compliant")[0]
    out["detect_delay"] = None if len(touch) == 0 or len(comp) == 0 else t[comp[0]] - t[touch[0]]
    during = (t >= t[touch[0]]) & (t < ob.remove_at_s)
    pmax = np.max(np.stack([tr["p_1_psi"], tr["p_2_psi"], tr["p_3_psi"]]), axis=0)
    out["np"] = float(np.mean(pmax[during])) / p_max
    after = (t >= ob.remove_at_s) & (t <= scenario.reference.t_hold_end_s)
    out["mpo"] = max(float(np.max(e[after])), 0.0)            # the peak lies above the plate: passing = e > 0
    bad = np.nonzero(after & (np.abs(e) > 0.5))[0]
    out["back_after_s"] = 0.0 if len(bad) == 0 else t[bad[-1] + 1] - ob.remove_at_s
    return out


def test_design_meets_every_criterion_by_an_independent_loop_at_every_feasible_corner(designed, sim):
    assert not designed.failures, designed.failures[:3]
    g, spec = designed.gains, SPEC
    assert g.bounds == NARROW.bounds          # SMC's eta (eq 14) from the declared box
    free, obj = load_scenario("free"), load_scenario("object")
    feasible = [n for n, why in corner_feasibility(NARROW.corners(), obj).items() if why is None]
    assert len(feasible) == 8
    for name in ["nominal", *feasible]:
        plant = NARROW.nominal if name == "nominal" else NARROW.corners()[name]
        over = PlantOverride(k=plant.k, d=plant.d, alpha=plant.alpha)
        f = _own_reduction(sim.run("smcwndos", dataclasses.replace(free, plant=over), g, nominal=P).trace, free,
                           P.p_max_psi)
        assert f["finite"] and f["max_abs_theta"] < 90.0, name
        assert f["rmse"] <= spec.free_rmse_deg and not f["left_normal"], (name, f)
        o = {c: _own_reduction(sim.run(c, dataclasses.replace(obj, plant=over), g, nominal=P,
                                       observer_input=obs).trace, obj, P.p_max_psi)
             for c, obs in (("smc", None), ("smcndo", "commanded"), ("smcwndos", None))}
        assert all(r["finite"] and r["max_abs_theta"] < 90.0 for r in o.values()), name
        w = o["smcwndos"]
        assert w["detect_delay"] is not None and 0.0 <= w["detect_delay"] <= spec.detect_s, (name, w)
        # the baselines by hand: SMCNDO always, SMC where it presses the plate (NP >= 0.8)
        base = [o["smcndo"]["np"]] + ([o["smc"]["np"]] if o["smc"]["np"] >= spec.presses_np else [])
        assert w["np"] <= spec.np_ratio * min(base), (name, w, o)
        assert w["mpo"] <= spec.mpo_deg and w["back_after_s"] <= spec.recover_s, (name, w)
    # the command noise, measured here: the same run with and without the sensor's noise
    quiet = dataclasses.replace(free, sensor=dataclasses.replace(free.sensor, noise_deg=0.0))
    a, b = (sim.run("smcwndos", s, g, nominal=P).trace for s in (free, quiet))
    sel = a["t_s"] >= 1.0
    for i in (1, 2, 3):
        rms = math.sqrt(float(np.mean((a[f"p_cmd_{i}_psi"][sel] - b[f"p_cmd_{i}_psi"][sel]) ** 2)))
        assert rms <= spec.command_noise_psi


def test_design_reports_its_search_and_the_box(designed):
    d = designed.as_dict()
    assert d["box"]["delta_k"] == NARROW.bounds.delta_k and d["failures"] == []
    assert designed.verify.n_plants == 9 + SPEC.n_samples           # nominal, 8 corners, samples
    assert not designed.verify.lab_fabric
    # and the operating envelope on the nominal and the corners (docs/design.md, "The operating envelope")
    env = designed.verify.envelope
    assert env is not None and env.ok and len({r["id"] for r in env.records}) == 9
    # margins hold at every corner and angle (python-control's, the reported table)
    T = 1.0 / designed.gains.controller_rate_hz
    for c in designed.checks:
        if c.status != "infeasible":
            assert c.phase_margin_deg >= 45.0 and c.gain_margin_db >= 6.0 and c.delay_margin_s >= 2 * T


def test_command_noise_is_zero_without_noise_and_grows_with_it(sim):
    free = load_scenario("free")
    short = dataclasses.replace(free, duration_s=4.0)
    g = Gains()
    zero = command_noise(g, P, sim, dataclasses.replace(short, sensor=dataclasses.replace(short.sensor,
                                                                                          noise_deg=0.0)))
    assert zero == [0.0, 0.0, 0.0]
    one = command_noise(g, P, sim, short)
    two = command_noise(g, P, sim, dataclasses.replace(short, sensor=dataclasses.replace(short.sensor,
                                                                                         noise_deg=0.02)))
    # inside the boundary layer the law is linear: twice the noise, about twice the command noise
    assert one[2] > 0 and two[2] / one[2] == pytest.approx(2.0, rel=0.15)


_GOOD = {("object", "smc"): {"status": "ok", "np": 0.9}, ("object", "smcndo"): {"status": "ok", "np": 0.8},
         ("object", "smcwndos"): {"status": "ok", "np": 0.4, "mpo_deg": 0.5, "detection_delay_s": 1.0,
                                  "recovered_s": 32.0},
         ("free", "smcwndos"): {"status": "ok", "rmse_deg": 0.5, "contact_detected_s": None}}


def test_smc_is_a_baseline_only_where_it_presses_the_plate():
    # over a narrow box SMC presses at NP 0.47 and SMCNDO at 0.95 (the quick report's nominal plant)
    runs = {k: dict(v) for k, v in _GOOD.items()}
    runs[("object", "smc")]["np"], runs[("object", "smcndo")]["np"] = 0.47, 0.95
    runs[("object", "smcwndos")]["np"] = 0.33
    assert judge_plant("p", runs, Criteria(), remove_at_s=22.0) == []      # 0.33 <= 0.5 x 0.95 = 0.475
    runs[("object", "smcwndos")]["np"] = 0.48
    failed = judge_plant("p", runs, Criteria(), remove_at_s=22.0)
    assert [f["criterion"] for f in failed] == ["NP ratio"] and failed[0]["limit"] == "<= 0.5 x min(NP(SMCNDO)) = 0.475"
    # where SMC presses (NP >= 0.8) it is a baseline too, and the smaller NP sets the limit: 0.5 x 0.8
    runs[("object", "smc")]["np"], runs[("object", "smcwndos")]["np"] = 0.8, 0.41
    failed = judge_plant("p", runs, Criteria(), remove_at_s=22.0)
    assert [f["limit"] for f in failed] == ["<= 0.5 x min(NP(SMC), NP(SMCNDO)) = 0.4"]
    assert judge_plant("p", runs, Criteria(presses_np=0.81), remove_at_s=22.0) == []   # SMC below: SMCNDO only


def test_a_diverged_baseline_is_reported_not_failed_and_the_np_limit_uses_the_baselines_left():
    # SMCNDO winding up against the plate overshoots past the divergence rule at a light, strongly actuated
    # corner (the default report's identified box: 60.5 deg): the baseline's behaviour, not the designed gains'
    runs = {k: dict(v) for k, v in _GOOD.items()}
    runs[("object", "smcndo")].update(status="diverged", diverged_reason="tracking error 60.03 deg > 60 deg")
    assert judge_plant("p", runs, Criteria(), remove_at_s=22.0) == []     # SMC (NP 0.9) is the baseline left
    noted = diverged_baselines("p", runs)
    assert [(n["controller"], n["status"]) for n in noted] == [("smcndo", "diverged")]
    assert "60.03" in noted[0]["error"] and "\n" not in noted[0]["error"]
    runs[("object", "smcwndos")]["np"] = 0.46                             # above 0.5 x NP(SMC) = 0.45
    assert [f["limit"] for f in judge_plant("p", runs, Criteria(), remove_at_s=22.0)] == [
        "<= 0.5 x min(NP(SMC)) = 0.45"]
    # no baseline left to compare with (SMC does not press): the NP ratio cannot be shown, so it fails
    runs[("object", "smc")]["np"] = 0.5
    failed = judge_plant("p", runs, Criteria(), remove_at_s=22.0)
    assert [f["criterion"] for f in failed] == ["NP ratio"] and "no baseline" in failed[0]["error"]
    assert diverged_baselines("p", _GOOD) == []


@pytest.mark.parametrize("where, key, value, criterion", [
    (("object", "smcwndos"), "np", 0.4001, "NP ratio"),
    (("object", "smcwndos"), "mpo_deg", 0.5001, "MPO [deg]"),
    (("object", "smcwndos"), "detection_delay_s", 1.0001, "detection delay [s]"),
    (("object", "smcwndos"), "detection_delay_s", None, "detection delay [s]"),
    (("object", "smcwndos"), "recovered_s", 32.001, "back within 0.5 deg after removal [s]"),
    (("object", "smcwndos"), "recovered_s", None, "back within 0.5 deg after removal [s]"),
    (("free", "smcwndos"), "rmse_deg", 0.5001, "free RMSE [deg]"),
    (("free", "smcwndos"), "contact_detected_s", 12.0, "no false contact"),
    (("object", "smcwndos"), "status", "diverged", "no divergence"),
    (("free", "smcwndos"), "status", "diverged", "no divergence"),
])
def test_each_criterion_at_its_limit(where, key, value, criterion):
    assert judge_plant("p", _GOOD, Criteria(), remove_at_s=22.0) == []    # every value exactly at its limit
    runs = {k: dict(v) for k, v in _GOOD.items()}
    runs[where][key] = value
    failed = judge_plant("p", runs, Criteria(), remove_at_s=22.0)
    assert [f["criterion"] for f in failed] == [criterion]
    assert failed[0]["plant"] == "p" and "\n" not in failed[0]["error"]


def test_an_infeasible_spec_exits_1_names_corner_and_criterion_and_writes_nothing(fmu2, tmp_path, capsys):
    box = tmp_path / "box.toml"
    box.write_text("[box]\ndelta_k = 0.04345\ndelta_d = 0.066\ndelta_alpha = 0.0017773\n")
    spec = tmp_path / "spec.toml"
    # one operating angle: the failing criterion (the detection delay) does not depend on it, and the margin
    # search over 3 angles was most of this test's time
    spec.write_text("detect_s = 0.001\nnp_ratio = 1.0\nn_samples = 0\nmax_verified = 1\nangles_deg = [10.0]\n")
    # an envelope of one free ramp (its other classes empty): the criterion fails on the draft's object run, and
    # the envelope's 200 runs were most of the time left
    env = tmp_path / "envelope.toml"
    env.write_text("[free_rate]\ncases = [[3.0, 15.0]]\n[hold]\nhold_s = []\n[plate_angle]\nangle_deg = []\n"
                   "[plate_stiffness]\nstiffness_n_m = []\n[approach]\nrate_deg_s = []\nsoft = []\n"
                   "[touched_twice]\nenabled = false\n[retreat]\nenabled = false\n[removal]\nearly_s = []\n"
                   "late_s = []\n")
    out = tmp_path / "controller.toml"
    args = ["design", "--box", str(box), "--spec", str(spec), "--out-file", str(out), "--fmu", str(fmu2),
            "--workers", "0", "--envelope", str(env)]
    assert main(args) == 1
    cap = capsys.readouterr()
    assert not out.exists()
    assert re.search(r"criterion 'detection delay \[s\]' at corner \S+ \(smcwndos on object", cap.err), cap.err
    assert "verified:" not in cap.out and "wrote" not in cap.out
    assert main(args + ["--allow-partial"]) == 1
    assert out.exists()
    data = tomllib.loads(out.read_text())
    ver = data["verification"]
    assert ver["status"] == "failed" and ver["n_failed"] == len(ver["failures"]) >= 9  # every feasible plant
    assert any(f.startswith("smcwndos at nominal on object: failed: detection delay") for f in ver["failures"])
    assert gains_hash(load_gains(out)) == data["design"]["gains_sha256"]
