"""The variable table (softseg.plant_fmu.variables) against docs/model.md and the FMI rules."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from softseg.plant_fmu import variables

DOCS = Path(__file__).resolve().parents[2] / "docs" / "model.md"


def test_value_reference_zero_is_time_and_names_are_unique():
    names = [v.name for v in variables.VARIABLES]
    assert names[0] == "time"
    assert len(names) == len(set(names))


def test_interface_names_the_issue_promises_exist():
    names = {v.name for v in variables.VARIABLES}
    promised = """p_cmd_1_psi p_cmd_2_psi p_cmd_3_psi obstacle_present theta theta_dot p_1_psi p_2_psi p_3_psi
        tip_x tip_y tip_z tau_ext in_contact L m m_tip I_tip l_rect k d alpha psi g gravity_angle_deg
        tau_reg_s p_max_psi obstacle_deg contact_stiffness contact_damping theta_s h_max_s""".split()
    assert set(promised) <= names


def test_every_state_has_one_derivative():
    states = [v.name for v in variables.STATES]
    ders = [v.derivative_of for v in variables.VARIABLES if v.derivative_of]
    assert sorted(states) == sorted(ders)


def test_non_si_units_are_in_the_name():
    for v in variables.VARIABLES:
        if v.unit in ("psi", "psi/s", "deg"):
            unit = {"psi": "psi", "psi/s": "psi", "deg": "deg"}[v.unit]
            suffix = "_psi_s" if v.unit == "psi/s" and not v.name.startswith("der(") else f"_{unit}"
            assert v.name.endswith(suffix) or v.name.startswith("der("), v.name
            assert unit in v.name


def test_every_default_is_documented_with_its_value():
    text = DOCS.read_text()
    rows = dict(re.findall(r"^\| `(\w+)` \| ([-+0-9.e]+) \|", text, flags=re.M))
    for v in variables.PARAMETERS:
        assert v.name in rows, f"docs/model.md has no row for {v.name}"
        assert float(rows[v.name]) == pytest.approx(v.start, rel=1e-4), v.name
        assert v.provenance, v.name
