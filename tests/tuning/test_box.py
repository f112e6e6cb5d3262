"""The declared uncertainty box (softseg.design.tuning.box): the draft's numbers, box files, corner feasibility."""

import math

import pytest

from softseg.design.simulation.scenario import FREE, OBJECT
from softseg.design.tuning.box import corner_feasibility, infeasible_reason, load_box
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters


def test_draft_box_is_the_drafts_eq_8_around_the_documented_plant():
    box = load_box("draft")
    assert (box.bounds.delta_k, box.bounds.delta_d) == (0.4345, 0.6600)
    assert box.bounds.delta_alpha == pytest.approx(1.0183 * math.pi / 180)  # docs/model.md: the draft's deg as rad
    assert box.nominal == Parameters()
    # the corners are the nominal -+ the half-widths, named as the draft's tables are
    c = box.corners()
    assert len(c) == 8 and c["soft-light-weak"].k == pytest.approx(0.4897 - 0.4345)
    assert c["stiff-damped-strong"].d == pytest.approx(0.8616 + 0.66)


def _write(tmp_path, text):
    p = tmp_path / "box.toml"
    p.write_text(text)
    return p


def test_box_file_absolute_and_relative_half_widths(tmp_path):
    p = _write(tmp_path, "[box]\ndelta_k = 0.1\ndelta_d_pct = 50\ndelta_alpha_pct = 10\nk = 0.5\n"
                         'provenance = "bench test 3"\n')
    box = load_box(str(p))
    assert box.kind == "file" and box.provenance == "bench test 3"
    assert box.nominal.k == 0.5 and box.nominal.d == Parameters().d
    assert box.bounds.delta_k == 0.1
    assert box.bounds.delta_d == pytest.approx(0.5 * 0.8616)
    assert box.bounds.delta_alpha == pytest.approx(0.1 * Parameters().alpha)
    assert box.relative_pct() == {"k": 20.0, "d": 50.0, "alpha": 10.0}
    assert "20 %" in box.describe() and "bench test 3" in box.describe()


@pytest.mark.parametrize("text, words", [
    ("[box]\ndelta_k = 0.1\ndelta_d = 0.1\n", "delta_alpha"),                       # missing
    ("[box]\ndelta_k = 0.1\ndelta_k_pct = 3\ndelta_d = 0.1\ndelta_alpha = 0.001\n", "delta_k"),  # both
    ("[box]\ndelta_k = -0.1\ndelta_d = 0.1\ndelta_alpha = 0.001\n", "delta_k = -0.1"),
    ("[box]\ndelta_k = 'a'\ndelta_d = 0.1\ndelta_alpha = 0.001\n", "delta_k = 'a'"),
    ("[box]\ndelta_kk = 1\n", "'delta_kk'"),
    ("[bx]\n", "'bx'"),
    ("[box]\nk = 0\ndelta_k = 0\ndelta_d = 0\ndelta_alpha = 0\n", "k = 0.0"),
    ("[box\n", "invalid TOML"),
])
def test_malformed_box_file_names_file_and_key(tmp_path, text, words):
    p = _write(tmp_path, text)
    with pytest.raises(SoftsegError) as exc:
        load_box(str(p))
    msg = str(exc.value)
    assert str(p) in msg and words in msg and "\n" not in msg


def test_unknown_choice_and_identified_without_params():
    with pytest.raises(SoftsegError, match="neither identified nor draft"):
        load_box("no-such-box.toml")
    with pytest.raises(SoftsegError, match="needs a params.toml"):
        load_box("identified")


def test_feasibility_against_the_hand_formula_without_gravity():
    # no gravity, no stiffening: the static bend at u is alpha u / k (docs/model.md); u_max = 25 psi for
    # R = (-1/2, -1/2, 1) at psi = 90 deg with the antagonists at 0 psi.  Choose alpha so that the reach
    # is 9.9 deg (short of the 10 deg plate) and 10.1 deg (past it, short of the 15 deg peak).
    k = 0.4897
    for reach_deg, expect in ((9.9, "plate"), (10.1, "peak"), (15.1, None)):
        alpha = k * math.radians(reach_deg) / 25.0
        P = Parameters(g=0.0, alpha=alpha)
        why = infeasible_reason(P, OBJECT)
        if expect is None:
            assert why is None
        else:
            assert expect in why and f"{reach_deg:.3g} deg" in why
    # free motion has no plate: only the peak counts
    P = Parameters(g=0.0, alpha=k * math.radians(9.9) / 25.0)
    assert "peak" in infeasible_reason(P, FREE)


def test_drafts_box_has_two_infeasible_corners_on_the_drafts_experiments():
    # stiff and weak: k = 0.924 N.m/rad, alpha = 0.0043 N.m/psi reach about 5 deg at 25 psi, short of the
    # 10 deg plate and the 15 deg peak; every other corner reaches beyond 50 deg
    for sc in (FREE, OBJECT):
        why = corner_feasibility(load_box("draft").corners(), sc)
        assert sorted(n for n, w in why.items() if w) == ["stiff-damped-weak", "stiff-light-weak"]
