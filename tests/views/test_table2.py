"""The report's Table 2 claims and chatter comparison (softseg.reports.report), checked on co-simulated runs
against this file's own reduction of the raw traces."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from softseg.design.simulation.scenario import Sensor, load_scenario
from softseg.design.tuning.box import Box, load_box
from softseg.design.tuning.describing import sampled_relay_chatter
from softseg.design.tuning.gains import Spec, design_gains
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Bounds, Gains
from softseg.reports.report import chatter_frequency_label, mpo_floor, table2_claims
from tests.support.judge import free_motion_done

P = Parameters()
NARROW = Box(P, Bounds(delta_k=0.04345, delta_d=0.066, delta_alpha=0.1 * Bounds().delta_alpha), "identified",
             "tests", "the documented plant", "a tenth of the draft's box, like identification on good data")
RUNS = (("smc", None), ("smcndo", "commanded"), ("smcwndos", None))


def _np_mpo(tr, sc):
    """NP and MPO as the draft defines them, from the raw trace."""
    t, e = tr["t_s"], tr["theta_deg"] - tr["theta_ref_deg"]
    touch = t[np.argmax(tr["in_contact"] > 0.5)]
    during = (t >= touch) & (t < sc.obstacle.remove_at_s)
    p = np.max(np.stack([tr["p_1_psi"], tr["p_2_psi"], tr["p_3_psi"]]), axis=0)
    after = (t >= sc.obstacle.remove_at_s) & (t <= sc.reference.t_hold_end_s)
    return {"np": float(np.mean(p[during])) / P.p_max_psi, "mpo_deg": max(float(np.max(e[after])), 0.0)}


def _runs(g, box, sim, seed=None):
    """The three controllers on ``object`` and ``free`` (the scenarios' noise seed, or ``seed``): their metrics,
    this file's NP and MPO of the raw object traces, and the MPO floor of the raw free traces."""
    obj, free = load_scenario("object"), load_scenario("free")
    if seed is not None:
        obj, free = dataclasses.replace(obj, seed=seed), dataclasses.replace(free, seed=seed)
    rows, mine, free_rows = {}, {}, []
    for c, obs in RUNS:
        res = sim.run(c, obj, g, nominal=box.nominal, observer_input=obs)
        assert res.status != "diverged"   # a baseline may fail the task (SMCNDO overshoots after the plate)
        rows[c] = res.metrics
        mine[c] = _np_mpo(res.trace, obj)
        fr = sim.run(c, free, g, nominal=box.nominal, observer_input=obs)
        e = fr.trace["theta_deg"] - fr.trace["theta_ref_deg"]
        after = fr.trace["t_s"] >= free.reference.t_peak_s
        free_rows.append({"mpo_deg": max(float(np.max(e[after & (fr.trace["t_s"] <= free.reference.t_hold_end_s)])),
                                         0.0)})
    return rows, mine, mpo_floor(free_rows)


def _table(box, fmu2, sim):
    g = design_gains(Spec(n_samples=0), box=box, fmu=fmu2, verify=False).gains
    return (g, *_runs(g, box, sim))


@pytest.fixture(scope="module")
def draft(fmu2, sim):
    return _table(load_box("draft"), fmu2, sim)


@pytest.fixture(scope="module")
def identified(fmu2, sim):
    return _table(NARROW, fmu2, sim)


def test_claims_agree_with_the_hand_reduction(draft, identified):
    for _g, rows, mine, floor in (draft, identified):
        for c in rows:
            assert rows[c]["np"] == pytest.approx(mine[c]["np"], abs=1e-9)
            assert rows[c]["mpo_deg"] == pytest.approx(mine[c]["mpo_deg"], abs=1e-9)
        hand = table2_claims(mine, floor)
        assert table2_claims(rows, floor) == hand
        assert floor >= 0.01


def test_over_the_drafts_box_smc_and_smcndo_push_near_the_limit(draft):
    g, rows, mine, floor = draft
    assert g.bounds == load_box("draft").bounds          # SMC's eta from the declared box (eq 14)
    assert mine["smc"]["np"] >= 0.8 and mine["smcndo"]["np"] >= 0.8
    assert mine["smcndo"]["mpo_deg"] == max(m["mpo_deg"] for m in mine.values())


def test_over_the_drafts_box_no_smcwndos_detects_the_plate_and_design_says_so(draft, fmu2):
    """The draft's box (+-80 % each) admits no SMCWNDOS that tells a contact from its own corners' mismatch over
    the operating envelope (docs/design.md, "The draft's box"): its weak corners' free motion shows evidence of
    some 0.4 N.m, which sets th1 above what the wooden plate pushes; the claim "SMCWNDOS pushes least" fails
    there, and ``softseg design`` refuses such gains, naming the binding criterion."""
    g, rows, mine, floor = draft
    assert g.modes.delta_th1_nm >= 0.5
    assert rows["smcwndos"]["contact_detected_s"] is None
    assert mine["smcwndos"]["np"] > 0.5 * min(mine["smc"]["np"], mine["smcndo"]["np"])
    assert table2_claims(mine, floor)["NP(SMCWNDOS) <= 0.5 x both"] is False
    r = design_gains(Spec(n_samples=0, max_verified=1), box=load_box("draft"), fmu=fmu2, verify=True, workers=0)
    assert r.failures and not r.verify.ok
    assert any("contact not detected" in f["error"] for f in r.failures)
    assert r.binding() and r.binding()[0].startswith("binding: ")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_over_an_identified_box_the_claims_do_not_hang_on_one_noise_seed(identified, sim, seed):
    """Other sensor-noise seeds give the same verdict over the narrow box, read from the raw traces."""
    _, mine, floor = _runs(identified[0], NARROW, sim, seed)
    w = mine["smcwndos"]
    assert w["np"] <= 0.5 * mine["smcndo"]["np"]
    assert w["mpo_deg"] <= min(m["mpo_deg"] for m in mine.values()) + floor
    assert mine["smcndo"]["mpo_deg"] == max(m["mpo_deg"] for m in mine.values())


def test_over_an_identified_box_smc_follows_the_box_and_smcwndos_still_pushes_least(identified):
    g, rows, mine, floor = identified
    # SMC's push is eta/b beyond u_eq, eta from this narrow box: it does not reach the draft's NP ~ 1
    assert mine["smc"]["np"] < 0.8
    w = mine["smcwndos"]
    assert w["np"] <= 0.5 * mine["smcndo"]["np"]
    assert mine["smcndo"]["mpo_deg"] == max(m["mpo_deg"] for m in mine.values())
    assert w["mpo_deg"] <= min(m["mpo_deg"] for m in mine.values()) + floor


def test_chatter_prediction_against_a_noise_free_cosimulation(sim):
    # the draft's box gives SMC a large eta: a clear limit cycle at the 15 deg hold
    g = dataclasses.replace(Gains(), bounds=Bounds())
    free = load_scenario("free")
    quiet = Sensor(free.sensor.latency_s, 0.0)
    co = sim.run("smc", dataclasses.replace(free, sensor=quiet), g).metrics["chatter"]
    pred = sampled_relay_chatter(math.radians(free.reference.peak_deg), gains=g, sensor=quiet)
    assert co["frequency_hz"] is not None and co["frequency_hz"] > 5.0      # a limit cycle exists
    assert pred.amplitude_deg == pytest.approx(co["amplitude_deg"], rel=0.30)
    assert pred.frequency_hz == pytest.approx(co["frequency_hz"], rel=0.10)


def test_chatter_frequency_at_the_floor_is_none():
    assert chatter_frequency_label(None) == "none"
    assert chatter_frequency_label(0.53) == "none"          # the metric's 0.5 Hz floor: slow wander
    assert chatter_frequency_label(14.7) == "14.7 Hz"


def test_the_drafts_box_soft_damped_weak_corner_free_run(draft, sim):
    """The issue's case: at this corner the design's own gains declared a false contact at 2.83 s and held the arm
    at 0.17 deg against a 15 deg path.  Judged here from the trace: never out of Normal, on the path."""
    from softseg.design.simulation.scenario import PlantOverride
    from softseg.realtime.gains import box_corners

    box = load_box("draft")
    k, d, a = box_corners(box.nominal, box.bounds)["soft-damped-weak"]
    free = load_scenario("free")
    tr = sim.run("smcwndos", dataclasses.replace(free, plant=PlantOverride(k=k, d=d, alpha=a)), draft[0],
                 nominal=box.nominal).trace
    # the draft box's loop is the grid's slowest (lambda = 0.5 1/s): it settles over seconds, within the
    # documented 2 deg rather than the 0.5 deg the identified box's loop holds
    free_motion_done(tr, free, still_deg=2.0)
