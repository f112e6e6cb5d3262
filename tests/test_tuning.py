"""Gain selection (softseg.design.tuning, softseg design) against an independent margin computation."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import tomllib

import pytest

from softseg import SoftsegError
from softseg.design.loop import margin_table, uncertainty_corners
from softseg.design.tuning import Spec, design_gains, write_controller
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Bounds, gains_hash, load_gains

P = Parameters()
# a box like the one identification gives on good data: a tenth of the draft's bounds
NARROW = Bounds(delta_k=0.04345, delta_d=0.066, delta_alpha=0.1 * Bounds().delta_alpha)


@pytest.fixture(scope="module")
def designed(fmu2):
    # margins, command noise and the free-motion thresholds; the co-simulated verification: tests/test_verify.py
    return design_gains(Spec(n_samples=0), P, NARROW, fmu=fmu2, verify=False)


def test_every_corner_meets_the_spec(designed):
    T = 1.0 / designed.gains.controller_rate_hz
    for c in designed.checks:
        if c.status == "infeasible":
            continue
        assert c.status == "stable"
        assert c.phase_margin_deg >= 45.0 and c.gain_margin_db >= 6.0 and c.delay_margin_s >= 2 * T, c


def test_margins_agree_with_an_independent_margin_table(designed):
    # rebuilt from scratch by softseg.design.loop (its own loops, a finer frequency grid)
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


def test_thresholds_come_from_free_motion_with_the_margin(designed):
    fm, modes = designed.free_motion, designed.gains.modes
    assert modes.e_th_deg >= 2.0 * fm["nominal_error_deg"] - 1e-3 and modes.e_th_deg >= 0.24
    assert modes.delta_th1_nm >= 2.0 * fm["max_evidence_nm"] - 1e-3
    assert modes.delta_th2_nm < modes.delta_th1_nm


def test_an_infeasible_spec_names_the_binding_corner_and_writes_nothing(fmu2, tmp_path):
    with pytest.raises(SoftsegError) as err:
        design_gains(Spec(gain_margin_db=80.0), P, NARROW, fmu=fmu2, verify=False)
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
        design_gains(Spec(command_noise_psi=0.001), P, NARROW, fmu=fmu2, verify=False)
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
    from softseg.design.scenario import load_scenario
    from softseg.design.tuning import eta_bound_along

    ref = load_scenario("free").reference
    b = eta_bound_along(ref, P, NARROW, 1.0, NARROW.tau_m_nm, n=3)
    alpha_m = NARROW.delta_alpha / P.alpha
    m0 = P.m * P.L**2 / 16 + P.m_tip * P.L**2 / 4 + P.I_tip
    assert b[0] == pytest.approx((NARROW.tau_m_nm / m0) / (1 - alpha_m), rel=1e-9)
    assert math.isfinite(designed.eta_check["eq14_bound_max"])
