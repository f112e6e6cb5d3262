"""Identification plans (design.identification.excitation): eq 21's spectrum from the commands (FFT), seeded phases,
the allocator's reachable range, the coverage plan's static bend, the files and their one-line errors."""

from __future__ import annotations

import doctest
import math
import os
import tomllib

import numpy as np
import pytest

from softseg.design.identification import excitation
from softseg.design.identification.excitation import (
    FREQUENCIES_HZ,
    load_plan,
    make_plan,
    plan_coverage,
    read_numeric_csv,
    write_plan,
)
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, segment_math, static_theta
from softseg.realtime.allocation import PressureAllocator

P = Parameters()
ROW = np.array(segment_math.actuation_row(P))
ALLOC = PressureAllocator(tuple(ROW), p_pre_psi=1.0, p_max_psi=P.p_max_psi)


@pytest.fixture(scope="module")
def draft():
    return make_plan("draft")


@pytest.fixture(scope="module")
def coverage():
    return make_plan("coverage")


def test_frequencies_are_ten_evenly_spaced_in_the_draft_band():
    assert np.allclose(FREQUENCIES_HZ, 0.001 + 0.011 * np.arange(10), rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------------------------------- spectrum


def _spectrum(plan, trial):
    """Amplitude and phase of u = R . p_cmd (from the commands, not the plan's u) at every FFT bin."""
    u = trial.p_cmd_psi @ ROW
    n = int(round(plan.duration_s * plan.sample_rate_hz))  # one whole period: drop the last sample (t = T)
    X = np.fft.rfft(u[:n])
    return 2.0 * np.abs(X) / n, np.angle(X), np.abs(X[0]) / n


@pytest.mark.parametrize("kind", ["draft", "coverage"])
def test_spectrum_has_ten_peaks_at_the_planned_frequencies_with_the_planned_phases(kind):
    # 1000 s: f_j T = 1 + 11 j are whole numbers, so every sine sits exactly on an FFT bin
    plan = make_plan(kind, n_trials=2, duration_s=1000.0, sample_rate_hz=10.0, seed=7)
    bins = [int(round(f * plan.duration_s)) for f in FREQUENCIES_HZ]
    assert bins == [1 + 11 * j for j in range(10)]
    for tr in plan.trials:
        amp, phase, dc = _spectrum(plan, tr)
        top = sorted(np.argsort(amp[1:])[-10:] + 1)
        assert top == bins
        assert amp[bins] == pytest.approx(np.full(10, tr.amp_psi), rel=1e-9)
        others = np.delete(amp[1:], np.array(bins) - 1)
        assert others.max() < 1e-9 * tr.amp_psi
        # sin(x + phi) = cos(x + phi - pi/2)
        err = np.angle(np.exp(1j * (phase[bins] - (np.array(tr.phases_rad) - np.pi / 2))))
        assert np.abs(err).max() < 1e-9
        assert dc == pytest.approx(abs(tr.offset_psi), rel=1e-9)
    if kind == "draft":
        assert all(tr.amp_psi == 1.25 and tr.offset_psi == 1.25 for tr in plan.trials)


def test_phases_are_seeded_uniform_draws_trial_by_trial():
    plan = make_plan("draft", n_trials=3, duration_s=11.0, seed=42)
    rng = np.random.default_rng(42)
    for tr in plan.trials:
        expected = rng.uniform(0.0, 2.0 * np.pi, 10)
        assert np.array_equal(np.array(tr.phases_rad), expected)
        assert all(0.0 <= p < 2.0 * np.pi for p in tr.phases_rad)
    again = make_plan("draft", n_trials=3, duration_s=11.0, seed=42)
    other = make_plan("draft", n_trials=3, duration_s=11.0, seed=43)
    assert [t.phases_rad for t in again.trials] == [t.phases_rad for t in plan.trials]
    assert other.trials[0].phases_rad != plan.trials[0].phases_rad


def test_default_plans_have_nine_trials_of_60_s_at_100_hz(draft):
    assert draft.n_trials == 9
    for tr in draft.trials:
        assert tr.t_s[0] == 0.0 and tr.t_s[-1] == pytest.approx(60.0) and tr.t_s.size == 6001
        assert np.allclose(np.diff(tr.t_s), 0.01)


# ---------------------------------------------------------------------------------------------------- ranges


@pytest.mark.parametrize("name", ["draft", "coverage"])
def test_u_stays_within_the_allocators_reachable_range_and_the_commands_realise_it(name, request):
    plan = request.getfixturevalue(name)
    for tr in plan.trials:
        assert ALLOC.u_min_floor <= tr.u_psi.min() and tr.u_psi.max() <= ALLOC.u_max_floor
        assert ALLOC.u_min <= tr.u_psi.min() and tr.u_psi.max() <= ALLOC.u_max
        assert tr.p_cmd_psi.min() >= 1.0 - 1e-12 and tr.p_cmd_psi.max() <= P.p_max_psi + 1e-12
        assert np.abs(tr.p_cmd_psi @ ROW - tr.u_psi).max() < 1e-9
        expected = excitation.sum_of_sines(tr.t_s, tr.amp_psi, tr.offset_psi, FREQUENCIES_HZ, tr.phases_rad)
        assert np.abs(expected - tr.u_psi).max() < 1e-9


def test_coverage_plan_sweeps_the_static_bend_exactly_over_the_range_in_every_trial(coverage):
    for tr in coverage.trials:
        lo = static_theta(tr.p_cmd_psi[np.argmin(tr.u_psi)], P)   # independent: bisection on the equilibrium
        hi = static_theta(tr.p_cmd_psi[np.argmax(tr.u_psi)], P)
        assert math.degrees(lo) == pytest.approx(0.0, abs=1e-6)
        assert math.degrees(hi) == pytest.approx(20.0, abs=1e-6)
    cov = coverage.coverage()
    assert cov.theta_static_min_deg == pytest.approx(0.0, abs=1e-6)
    assert cov.theta_static_max_deg == pytest.approx(20.0, abs=1e-6)
    assert cov.covers_task and cov.n_trials_covering == 9
    assert "every trial" in cov.text and "\n" not in cov.text


def test_coverage_report_says_when_k_and_alpha_are_extrapolated():
    small = make_plan("draft", n_trials=2, duration_s=20.0, amp_psi=0.25, offset_psi=0.25)
    cov = plan_coverage(small)
    assert cov.theta_max_deg < 15.0 and not cov.covers_task
    assert "extrapolated above" in cov.text and "k" in cov.text and "alpha" in cov.text
    # the static bend is the equilibrium of the largest u
    assert cov.u_max_psi == pytest.approx(max(t.u_psi.max() for t in small.trials))
    assert cov.theta_static_max_deg > cov.theta_max_deg  # the dynamics lag and attenuate


def test_draft_plans_rarely_reach_the_task_in_a_single_trial(draft):
    cov = draft.coverage()
    assert cov.n_trials == 9 and cov.n_trials_covering < 9
    assert "extrapolated" in cov.text


def test_a_coverage_range_beyond_the_pressure_limit_is_refused():
    with pytest.raises(SoftsegError, match=r"p_max|25 psi|beyond") as exc:
        make_plan("coverage", n_trials=1, duration_s=11.0, theta_range_deg=(0.0, 80.0))
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("kwargs, match", [
    ({"kind": "chirp"}, "kind"),
    ({"n_trials": 0}, "n_trials"),
    ({"duration_s": 5.0}, "at least 11 s"),
    ({"duration_s": 10.0}, "at least 11 s .*the frames the rig loses"),
    ({"sample_rate_hz": 0.15}, "twice the top frequency"),
    ({"kind": "coverage", "amp_psi": 2.0}, "chooses amp_psi"),
    ({"kind": "coverage", "theta_range_deg": (10.0, 5.0)}, "increasing"),
    ({"amp_psi": -1.0}, "amp_psi"),
])
def test_bad_plan_arguments_are_one_line_errors(kwargs, match):
    with pytest.raises(SoftsegError, match=match) as exc:
        make_plan(**kwargs)
    assert "\n" not in str(exc.value)


# ---------------------------------------------------------------------------------------------------- files


def test_write_and_load_plan_round_trip(tmp_path, draft):
    out = write_plan(tmp_path / "plan", draft)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["plan.toml"] + [f"trial_{i:02d}.csv" for i in range(1, 10)]
    meta = tomllib.loads((out / "plan.toml").read_text())
    assert meta["kind"] == "draft" and meta["n_trials"] == 9 and meta["frequencies_hz"] == list(FREQUENCIES_HZ)
    assert meta["p_max_psi"] == P.p_max_psi and len(meta["trial"]) == 9
    header = (out / "trial_01.csv").read_text().splitlines()[0]
    assert header == "t_s,p_cmd_1_psi,p_cmd_2_psi,p_cmd_3_psi,u_psi"
    back = load_plan(out)
    assert back.kind == "draft" and back.seed == draft.seed and back.params == draft.params
    for a, b in zip(draft.trials, back.trials):
        assert a.phases_rad == b.phases_rad and a.amp_psi == b.amp_psi
        assert np.abs(a.p_cmd_psi - b.p_cmd_psi).max() < 1e-10
        assert np.abs(a.t_s - b.t_s).max() < 1e-12


def test_write_plan_makes_the_plan_itself_and_refuses_an_existing_folder(tmp_path):
    out = write_plan(tmp_path / "p", kind="coverage", n_trials=1, duration_s=11.0)
    assert load_plan(out / "plan.toml").theta_range_deg == (0.0, 20.0)
    before = (out / "plan.toml").read_text()
    with pytest.raises(SoftsegError, match="already exists"):
        write_plan(out, kind="draft", n_trials=1, duration_s=11.0)
    assert (out / "plan.toml").read_text() == before
    write_plan(out, kind="draft", n_trials=1, duration_s=11.0, overwrite=True)
    assert load_plan(out).kind == "draft"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]  # no temporary folder left


def test_write_plan_leaves_nothing_when_it_fails(tmp_path, monkeypatch):
    plan = make_plan("draft", n_trials=2, duration_s=11.0)

    def fail(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(excitation.os, "replace", fail)
    with pytest.raises(SoftsegError, match="No space left") as exc:
        write_plan(tmp_path / "plan", plan)
    assert "\n" not in str(exc.value)
    assert list(tmp_path.iterdir()) == []


def test_load_plan_refuses_edited_files_and_unknown_keys(tmp_path):
    out = write_plan(tmp_path / "plan", kind="draft", n_trials=2, duration_s=11.0)
    csv_path = out / "trial_02.csv"
    lines = csv_path.read_text().splitlines()
    lines[5] = lines[5].replace(",", ",9", 1)
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SoftsegError, match="trial_02.csv: SHA-256 differs"):
        load_plan(out)
    text = (out / "plan.toml").read_text()
    (out / "plan.toml").write_text("colour = 1\n" + text)
    with pytest.raises(SoftsegError, match="unknown key 'colour'"):
        load_plan(out)


def test_read_numeric_csv_limits_and_comments(tmp_path):
    path = tmp_path / "x.csv"
    rows = "\n".join(f"{i / 100:.2f},{i}" for i in range(200))
    path.write_text("# a comment\nt_s,v\n" + rows + "\n\n")
    cols, digest = read_numeric_csv(path, ("t_s", "v"), min_duration_s=1.0)
    assert cols["v"].size == 200 and len(digest) == 64
    with pytest.raises(SoftsegError, match=r"x.csv:14: v = 11 is outside \[0, 10\] \(too big\)"):
        read_numeric_csv(path, ("t_s", "v"), limits={"v": (0.0, 10.0, "too big")}, min_duration_s=1.0)


def test_plot_returns_a_figure(tmp_path):
    fig = make_plan("draft", n_trials=2, duration_s=11.0).plot()
    fig.savefig(tmp_path / "plan.png")
    assert os.path.getsize(tmp_path / "plan.png") > 0


def test_doctests():
    failures, tried = doctest.testmod(excitation)
    assert tried > 0 and failures == 0
