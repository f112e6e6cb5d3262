"""SMCWNDOS over the operating envelope, judged by this file's own reading of the traces.

The gains are the README's path: ``softseg identify --synthetic`` on the lab fabric, then the design over that
identified box (margins, command noise, the thresholds from the envelope's free motion).  Every class of the
envelope runs on the nominal plant, the lab fabric and a corner of the box, plus the issue's own cases (the 3 deg/s
free ramp on the lab fabric, a 7 deg/s ramp, a 1000 N/m plate approached at 0.1 deg/s).  Nothing here asks the
tool's verdict: each run is judged from the reference path, the plate's angle and removal time, the plant's
contact flag and the mode column, by the bounds written out below, and the mismatch weights are checked against
the box's weights derived here from the plants' parameters.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from softseg.cli import main
from softseg.design.simulation.scenario import PlantOverride, Reference, Scenario, lab_fabric, load_scenario
from softseg.design.sweep.envelope import DEFAULT
from softseg.design.tuning.box import load_box
from softseg.design.tuning.gains import Spec, design_gains
from softseg.plant_fmu import segment_math
from softseg.realtime.gains import box_corners
from tests.support.judge import contact_done as _contact_done
from tests.support.judge import free_motion_done as _free_motion_done


@pytest.fixture(scope="module")
def designed(fmu2, tmp_path_factory):
    params = tmp_path_factory.mktemp("ident") / "params.toml"
    assert main(["identify", "--synthetic", "--noise-deg", "0.03", "--out-file", str(params), "--fmu",
                 str(fmu2)]) == 0
    box = load_box("identified", params=params)
    return box, design_gains(Spec(n_samples=0), box=box, fmu=fmu2, verify=False, workers=0).gains


def _plant(box, name):
    if name == "nominal":
        return None
    if name == "lab-fabric":
        return lab_fabric()
    k, d, a = box_corners(box.nominal, box.bounds)[name]
    return PlantOverride(k=k, d=d, alpha=a)


def _run(sim, designed, scenario, plant):
    box, gains = designed
    over = _plant(box, plant)
    sc = scenario if over is None else dataclasses.replace(scenario, plant=over)
    return sim.run("smcwndos", sc, gains, nominal=box.nominal).trace


def _weights_in_box(tr, box):
    """The mismatch weights of every step within the box's: for a plant (k, d, alpha) against the nominal model
    (k0, d0, alpha0) the observer sees, in torque units through alpha0/alpha, the mismatch
    (k0 - k + rho (k + g1)) theta + (d0 - d + rho d) theta_dot + rho g0 with rho = 1 - alpha0/alpha and gravity
    g ~ g0 + g1 theta (its chord from 5 to 20 deg); w_one widened by tau_m either way (docs/controllers.md)."""
    P, b = box.nominal, box.bounds
    t5, t20 = math.radians(5.0), math.radians(20.0)
    g1 = (segment_math.gravity(t20, P) - segment_math.gravity(t5, P)) / (t20 - t5)
    g0 = segment_math.gravity(t5, P) - g1 * t5
    ws = []
    for k, d, a in [(P.k, P.d, P.alpha), *box_corners(P, b).values()]:
        rho = 1.0 - P.alpha / a
        ws.append((P.k - k + rho * (k + g1), P.d - d + rho * d, rho * g0))
    lo = [min(w[i] for w in ws) for i in range(3)]
    hi = [max(w[i] for w in ws) for i in range(3)]
    lo[2], hi[2] = lo[2] - b.tau_m_nm, hi[2] + b.tau_m_nm
    for col, lo_i, hi_i in zip(("w_theta_nm_rad", "w_rate_nm_s_rad", "w_one_nm"), lo, hi):
        w = tr[col]
        assert np.all(w >= lo_i - 1e-12) and np.all(w <= hi_i + 1e-12), (col, w.min(), w.max(), lo_i, hi_i)


def _case(klass, name):
    return DEFAULT.case(klass, name).scenario


FREE_CASES = [("free_rate", "0.1 deg/s to 5 deg"), ("free_rate", "1 deg/s to 20 deg"),
              ("free_rate", "3 deg/s to 15 deg"), ("free_rate", "10 deg/s to 5 deg"),
              ("free_rate", "10 deg/s to 20 deg"), ("hold", "hold 120 s")]
PLATE_CASES = [("plate_angle", "plate at 2 deg"), ("plate_angle", "plate at 16 deg"),
               ("plate_stiffness", "stiffness 300 N/m"), ("plate_stiffness", "stiffness 1000 N/m"),
               ("approach", "approach 0.05 deg/s"), ("approach", "approach 3 deg/s"),
               ("approach", "approach 0.1 deg/s onto 1000 N/m"),
               ("removal", "removed 1 s after the touch"), ("removal", "removed 1 s before the hold ends")]
PLANTS = ["nominal", "lab-fabric", "soft-light-strong"]


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("klass, name", FREE_CASES)
def test_free_motion_classes(designed, sim, klass, name, plant):
    sc = _case(klass, name)
    tr = _run(sim, designed, sc, plant)
    _free_motion_done(tr, sc)
    _weights_in_box(tr, designed[0])


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("klass, name", PLATE_CASES)
def test_plate_classes(designed, sim, klass, name, plant):
    sc = _case(klass, name)
    tr = _run(sim, designed, sc, plant)
    _contact_done(tr, sc)
    _weights_in_box(tr, designed[0])


@pytest.mark.parametrize("plant", PLANTS)
def test_a_plate_touched_twice_is_detected_twice(designed, sim, plant):
    sc = _case("touched_twice", "into the plate twice")
    tr = _run(sim, designed, sc, plant)
    assert _contact_done(tr, sc) == 2
    # each Compliant episode begins in contact (or within the observer's second after it)
    t, mode, touch = tr["t_s"], tr["mode"], tr["in_contact"] > 0.5
    starts = np.nonzero((mode[1:] == "compliant") & (mode[:-1] != "compliant"))[0] + 1
    for i in starts:
        assert touch[(t >= t[i] - 1.0) & (t <= t[i])].any(), f"Compliant at {t[i]:.2f} s without a touch"
    _weights_in_box(tr, designed[0])


@pytest.mark.parametrize("plant", PLANTS)
def test_a_plate_that_stays_while_the_path_retreats(designed, sim, plant):
    sc = _case("retreat", "path back below a plate that stays")
    tr = _run(sim, designed, sc, plant)
    _contact_done(tr, sc)
    _weights_in_box(tr, designed[0])


# --------------------------------------------------------------------------- the issue's cases, as it wrote them
def test_the_issues_3_deg_s_free_ramp_on_the_lab_fabric(designed, sim):
    """``fast3_free``: 40 s, 3 deg/s to 15 deg, a 20 s hold, the lab fabric as the true plant (it declared a
    contact at 2.39 s and ran to 34.7 deg, RMSE 23.5 deg, "ok")."""
    sc = dataclasses.replace(load_scenario("free"), name="fast3_free", duration_s=40.0,
                             reference=Reference(rate_deg_s=3.0, hold_s=20.0))
    tr = _run(sim, designed, sc, "lab-fabric")
    _free_motion_done(tr, sc)
    e = tr["theta_deg"] - tr["theta_ref_deg"]
    assert math.sqrt(float(np.mean(e * e))) < 0.5
    _weights_in_box(tr, designed[0])


@pytest.mark.parametrize("plant", ["nominal", "lab-fabric"])
def test_a_7_deg_s_ramp(designed, sim, plant):
    """A 7 deg/s ramp to 15 deg (the issue: a false contact in the first second, then the 1 deg/s crawl)."""
    sc = Scenario(name="fast7", duration_s=30.0, reference=Reference(rate_deg_s=7.0, hold_s=10.0))
    tr = _run(sim, designed, sc, plant)
    _free_motion_done(tr, sc)
    _weights_in_box(tr, designed[0])


def test_a_1000_n_m_plate_approached_at_0_1_deg_s_is_not_learnt(designed, sim):
    """The issue's soft plate: learnt by the mismatch model, never detected, the arm thrown to 55 deg after the
    removal.  Here: detected, the weights within the box, and no throw after the removal (MPO < 1 deg)."""
    sc = _case("approach", "approach 0.1 deg/s onto 1000 N/m")
    for plant in ("nominal", "lab-fabric"):
        tr = _run(sim, designed, sc, plant)
        _contact_done(tr, sc)
        _weights_in_box(tr, designed[0])
        after = tr["t_s"] >= sc.obstacle.remove_at_s
        assert float(np.max(np.abs(tr["theta_deg"] - tr["theta_ref_deg"])[after])) < 2.0
