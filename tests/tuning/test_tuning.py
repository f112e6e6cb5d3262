"""Gain selection (softseg.design.tuning.gains, softseg design) against an independent margin computation."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from softseg import SoftsegError
from softseg.design.tuning.box import given_box
from softseg.design.tuning.gains import Spec, design_gains, write_controller
from softseg.design.tuning.loop import margin_table, uncertainty_corners
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Bounds, gains_hash, load_gains

P = Parameters()
# a box like the one identification gives on good data: a tenth of the draft's bounds
NARROW = Bounds(delta_k=0.04345, delta_d=0.066, delta_alpha=0.1 * Bounds().delta_alpha)


@pytest.fixture(scope="module")
def designed(fmu2):
    # margins, command noise and the free-motion thresholds; the co-simulated verification: tests/tuning/test_verify.py
    return design_gains(Spec(n_samples=0), given_box(P, NARROW), fmu=fmu2, verify=False)


def test_every_corner_meets_the_spec(designed):
    T = 1.0 / designed.gains.controller_rate_hz
    for c in designed.checks:
        if c.status == "infeasible":
            continue
        assert c.status == "stable"
        assert c.phase_margin_deg >= 45.0 and c.gain_margin_db >= 6.0 and c.delay_margin_s >= 2 * T, c


def test_margins_agree_with_an_independent_margin_table(designed):
    # rebuilt from scratch by softseg.design.tuning.loop (its own loops, a finer frequency grid)
    plants = {k: v for k, v in uncertainty_corners(P, NARROW).items() if k in ("nominal", "soft-light-strong")}
    table = margin_table((10.0,), plants, nominal=P, gains=designed.gains, controller="smcwndos")
    for row in table.rows:
        mine = next(c for c in designed.checks if c.plant == row["plant"] and c.theta0_deg == 10.0)
        assert row["phase_margin_deg"] == pytest.approx(mine.phase_margin_deg, abs=0.5)
        assert row["phase_margin_deg"] >= 45.0 - 0.5


def test_controller_toml_round_trip(designed, tmp_path):
    path = write_controller(tmp_path / "controller.toml", designed)
    assert gains_hash(load_gains(path)) == gains_hash(designed.gains)
    meta = tomllib.loads(path.read_text())["design"]
    assert meta["spec_phase_margin_deg"] == 45.0 and len(meta["content_sha256"]) == 64


def _path_speed_deg_s(scenario, t):
    """The path's remembered speed as docs/controllers.md defines it, written out here: |the reference's rate|
    held at its peak and decaying with SPEED_MEMORY_S."""
    from softseg.realtime.controllers import SPEED_MEMORY_S

    rate = np.abs(scenario.reference.at(t)[1])
    out, held, decay = np.empty_like(rate), 0.0, math.exp(-(t[1] - t[0]) / SPEED_MEMORY_S)
    for i, r in enumerate(rate):
        held = max(r, held * decay)
        out[i] = held
    return out


@pytest.mark.parametrize("plant", ["nominal", "lab-fabric", "soft-light-strong"])
def test_thresholds_stay_twice_above_the_free_motion_evidence_at_its_speed(designed, sim, plant):
    """Every free-motion sample of the envelope's fastest and slowest ramps, the switch off, re-run here: its
    evidence is below half th1 at the path's speed where the error exceeds e_th, below half Delta_push
    everywhere (the margin 2 of the spec); Delta_push >= 2 th1 at every speed; the floors hold."""
    import dataclasses

    from softseg.design.simulation.scenario import PlantOverride, lab_fabric
    from softseg.design.sweep.envelope import DEFAULT

    fm, m = designed.free_motion, designed.gains.modes
    assert m.e_th_deg >= 2.0 * fm["nominal_error_deg"] - 1e-3 and m.e_th_deg >= 0.24
    assert m.delta_th1_nm >= 0.02 and m.delta_push_nm >= 2 * m.delta_th1_nm - 1e-4
    assert m.delta_push_nm_s_deg >= 2 * m.delta_th1_nm_s_deg - 1e-5
    assert m.delta_th2_nm == pytest.approx(0.4 * m.delta_th1_nm, abs=1e-4)
    off = dataclasses.replace(designed.gains, modes=dataclasses.replace(m, delta_th1_nm=100.0, delta_push_nm=100.0))
    corner = uncertainty_corners(P, NARROW).get(plant)
    over = lab_fabric() if plant == "lab-fabric" else (
        PlantOverride(k=corner.k, d=corner.d, alpha=corner.alpha) if corner is not None else None)
    for case in ("10 deg/s to 20 deg", "10 deg/s to 5 deg", "0.1 deg/s to 5 deg"):
        sc = DEFAULT.case("free_rate", case).scenario
        tr = sim.run("smcwndos", dataclasses.replace(sc, plant=over) if over else sc, off, nominal=P).trace
        t = tr["t_s"]
        speed = _path_speed_deg_s(sc, t)
        np.testing.assert_allclose(tr["path_speed_deg_s"], speed, rtol=1e-9, atol=1e-9)   # the controller's own
        d, e = tr["evidence_nm"], np.abs(tr["theta_meas_deg"] - tr["theta_ref_deg"])
        late = t > 1.0
        th1 = m.delta_th1_nm + m.delta_th1_nm_s_deg * speed
        push = m.delta_push_nm + m.delta_push_nm_s_deg * speed
        assert np.all(d[late] <= push[late] / 2 + 1e-3), (plant, case)
        off_path = late & (e > m.e_th_deg)
        assert np.all(d[off_path] <= th1[off_path] / 2 + 1e-3), (plant, case)


def test_the_speed_lines_are_the_least_that_cover_the_bins(designed):
    """th1's slope is the least from Delta_th1 that reaches 2x every speed bin's largest off-path evidence at the
    bin's slow end: some bin binds it (or it is 0 and none is above), and no bin lies above it."""
    fm, m = designed.free_motion, designed.gains.modes
    speeds, off = fm["by_speed"]["speed_deg_s"], fm["by_speed"]["off_path_max_nm"]
    need = [2 * x for x in off]
    line = [m.delta_th1_nm + m.delta_th1_nm_s_deg * v for v in speeds]
    assert all(lv >= n - 1e-4 for lv, n in zip(line, need))
    if m.delta_th1_nm_s_deg > 0:
        assert min(lv - n for lv, n, v in zip(line, need, speeds) if v > 0) == pytest.approx(0.0, abs=1e-4)


def test_an_infeasible_spec_names_the_binding_corner_and_writes_nothing(fmu2, tmp_path):
    with pytest.raises(SoftsegError) as err:
        design_gains(Spec(gain_margin_db=80.0), given_box(P, NARROW), fmu=fmu2, verify=False)
    msg = str(err.value)
    assert "\n" not in msg and "corner" in msg and "deg" in msg and "margin" in msg
    spec = tmp_path / "spec.toml"
    spec.write_text("gain_margin_db = 80.0\n")
    out = tmp_path / "controller.toml"
    r = subprocess.run([sys.executable, "-m", "softseg.cli", "design", "--spec", str(spec), "--out-file", str(out),
                        "--fmu", str(fmu2), "--no-verify"], capture_output=True, text=True, timeout=600)
    # a spec the box cannot meet is a failed check (exit 1), not bad input (exit 2); nothing is written
    assert r.returncode == 1 and "no gains meet the spec" in r.stderr and not out.exists()
    assert "verified" not in r.stdout and "wrote" not in r.stdout


def test_a_command_noise_no_candidate_meets_names_the_quietest(fmu2):
    # the noise gate runs before python-control's margins: when every screened candidate is too noisy the
    # message names the quietest one and its noise, which must be above the limit
    with pytest.raises(SoftsegError) as err:
        design_gains(Spec(command_noise_psi=0.001), given_box(P, NARROW), fmu=fmu2, verify=False)
    msg = str(err.value)
    assert "\n" not in msg and "criterion 'command noise' at the nominal plant" in msg and "quietest" in msg
    m = re.search(r"\(([0-9.e+-]+) psi RMS against 0.001\)", msg)
    assert m and float(m.group(1)) > 0.001, msg


def test_bad_spec_file_is_a_one_line_error(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text("phase_margin = 50\n")
    r = subprocess.run([sys.executable, "-m", "softseg.cli", "design", "--spec", str(spec)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "phase_margin" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_eta_bound_is_the_corrected_eq_14(designed):
    # at rest at the start of the reference the bound reduces to (alpha_m |f| + tau_m / m + eps) / (1 - alpha_m)
    from softseg.design.simulation.scenario import load_scenario
    from softseg.design.tuning.gains import eta_bound_along

    ref = load_scenario("free").reference
    b = eta_bound_along(ref, P, NARROW, 1.0, NARROW.tau_m_nm, n=3)
    alpha_m = NARROW.delta_alpha / P.alpha
    m0 = P.m * P.L**2 / 16 + P.m_tip * P.L**2 / 4 + P.I_tip
    assert b[0] == pytest.approx((NARROW.tau_m_nm / m0) / (1 - alpha_m), rel=1e-9)
    assert math.isfinite(designed.eta_check["eq14_bound_max"])
