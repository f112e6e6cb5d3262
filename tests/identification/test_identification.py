"""Identification of k, d, alpha (softseg.design.identification) against synthetic trials from the FMU:
the reduced model against the full one, recovery of a truth that is not the default, bounds under noise,
independence of the start, every bad-data case, params.toml round trip, the Fig 5 analogue."""

from __future__ import annotations

import dataclasses
import doctest
import hashlib
import math
import os
import time
import tomllib

import numpy as np
import pytest

from softseg.design import identification
from softseg.design.identification import (
    Trial,
    identify,
    load_params,
    load_trials,
    reduced_model,
    simulate_reduced,
    synthetic_trials,
    write_params,
    write_trials,
)
from softseg.design.identification.excitation import make_plan
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, segment_math
from softseg.realtime.gains import load_nominal

P0 = Parameters()
TRUTH = {"k": 0.6, "d": 1.0, "alpha": 1.1 * P0.alpha}  # none of them the default
PT = P0.replace(**TRUTH)
ROW = np.array(segment_math.actuation_row(P0))


@pytest.fixture(scope="module")
def clean3(fmu2):
    """Three noise-free draft trials of 60 s from the FMU at the truth."""
    return synthetic_trials(make_plan("draft", n_trials=3, seed=11), TRUTH, fmu=fmu2)


@pytest.fixture(scope="module")
def noisy9(fmu2):
    """The default size: nine draft trials of 60 s, 0.03 deg noise on theta."""
    return synthetic_trials(make_plan("draft", seed=0), TRUTH, noise_deg=0.03, seed=3, fmu=fmu2)


@pytest.fixture(scope="module")
def noisy9_result(noisy9):
    t0 = time.perf_counter()
    result = identify(noisy9)
    return result, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------------- the model


def test_reduced_model_matches_the_full_model_within_1_percent_of_the_range(clean3):
    # the FMU integrates the full model (inertia, Coriolis, regulators) with 1 ms RK4 substeps
    for tr in clean3:
        theta = simulate_reduced(tr.t_s, tr.p_psi, PT, theta0_rad=0.0)
        span = np.ptp(tr.theta_rad)
        assert span > math.radians(10.0)
        assert np.abs(theta - tr.theta_rad).max() < 0.01 * span
        assert np.abs(theta - tr.theta_rad).max() < 1e-3 * span  # in fact far better


def test_trapezoidal_solver_matches_solve_ivp_on_the_reduced_ode(clean3):
    from scipy.integrate import solve_ivp

    tr = clean3[0]
    n = 2001  # the first 20 s
    t, u = tr.t_s[:n], (tr.p_psi @ ROW)[:n]

    def f(time_s, x):
        return [(PT.alpha * np.interp(time_s, t, u) - PT.k * x[0] - segment_math.gravity(x[0], PT)) / PT.d]

    ref = solve_ivp(f, (0.0, t[-1]), [0.0], t_eval=t, method="DOP853", rtol=1e-10, atol=1e-12).y[0]
    theta = simulate_reduced(t, tr.p_psi[:n], PT)
    assert np.abs(theta - ref).max() < 1e-5 * np.ptp(ref)


def test_the_sample_by_sample_fallback_agrees_with_the_global_newton(clean3):
    tr = clean3[0]
    n = 1001
    model = reduced_model.ReducedModel(0.01, (tr.p_psi @ ROW)[:n], PT)
    glob = model.solve(PT.k, PT.d, PT.alpha, 0.0)
    seq = model._sequential(PT.k, PT.d, PT.alpha, 0.0)
    assert np.abs(glob - seq).max() < 1e-11


def test_sensitivity_jacobian_matches_finite_differences(clean3):
    tr = clean3[1]
    n = 1001
    model = reduced_model.ReducedModel(0.01, (tr.p_psi @ ROW)[:n], PT)
    x = np.array([math.log(PT.k), math.log(PT.d), math.log(PT.alpha), 0.01])
    _, jac = model.solve(*np.exp(x[:3]), x[3], jacobian=True)
    for j in range(4):
        e = np.zeros(4)
        e[j] = 1e-6
        plus = model.solve(*np.exp((x + e)[:3]), (x + e)[3])
        minus = model.solve(*np.exp((x - e)[:3]), (x - e)[3])
        fd = (plus - minus) / 2e-6
        assert np.abs(jac[:, j] - fd).max() < 1e-6 * max(1e-3, np.abs(fd).max())


# ---------------------------------------------------------------------------------------------------- estimation


def test_noise_free_trials_recover_the_truth_within_1_percent(clean3):
    result = identify(clean3)
    truth = np.array([TRUTH[n] for n in ("k", "d", "alpha")])
    assert np.all(np.abs(result.estimates / truth - 1.0) < 0.01)
    for j, name in enumerate(("k", "d", "alpha")):
        assert result.nominal[name] == pytest.approx(truth[j], rel=0.01)
    assert np.all(result.nrmse < 1e-3)
    assert result.truth == TRUTH and result.noise_deg == 0.0


def test_default_size_with_noise_the_bounds_contain_the_truth(noisy9_result):
    result, wall = noisy9_result
    assert result.n_trials == 9 and all(tr.duration_s == pytest.approx(60.0) for tr in result.trials)
    b, nom = result.bounds, result.nominal
    k, d, a = result.estimates.T
    assert b["shape"] == "ratios"
    # the box of alpha, k/alpha and d/alpha, each the largest deviation of a trial from the mean (docs/design.md)
    a0 = nom["alpha"]
    assert b["delta_alpha"] == pytest.approx(np.abs(a - a.mean()).max(), rel=1e-12)
    assert abs(a0 - TRUTH["alpha"]) <= b["delta_alpha"]
    for name, col in (("k", k), ("d", d)):
        r0, dr = nom[name] / a0, b[f"delta_{name}_per_alpha"]
        assert dr > 0 and dr == pytest.approx(np.abs(col / a - r0).max(), rel=1e-12)
        assert abs(r0 - TRUTH[name] / TRUTH["alpha"]) <= dr, name
        # its hull in k (d): the product of the two ends, by hand
        hull = max((a0 + b["delta_alpha"]) * (r0 + dr) - nom[name], nom[name] - (a0 - b["delta_alpha"]) * (r0 - dr))
        assert b[f"delta_{name}"] == pytest.approx(hull, rel=1e-12)
        assert abs(nom[name] - TRUTH[name]) <= b[f"delta_{name}"], name
    # 0.03 deg noise on a bend of some 10 deg: NRMSE well below 5 %
    assert np.all(result.nrmse < 0.05)
    print(f"\nidentify 9 x 60 s: {wall:.2f} s (the target is in benchmarks/identify_design.py)")


def test_the_estimate_does_not_depend_on_the_start(noisy9):
    trial = [noisy9[4]]
    starts = [None, {"k": 0.1, "d": 0.2, "alpha": 0.005}, {"k": 3.0, "d": 5.0, "alpha": 0.2},
              {"k": 1e-3, "d": 50.0, "alpha": 1.0}, {"k": 20.0, "d": 1e-3, "alpha": 1e-5}]
    estimates = np.array([identify(trial, start=s).estimates[0] for s in starts])
    assert np.abs(estimates / estimates[0] - 1.0).max() < 1e-3


def test_data_without_gravity_are_refused_as_not_identifiable(fmu2):
    plan = make_plan("draft", n_trials=1, duration_s=20.0)
    trials = synthetic_trials(plan, {**TRUTH, "g": 0.0}, noise_deg=0.03, fmu=fmu2)
    with pytest.raises(SoftsegError, match="not separately identifiable") as exc:
        identify(trials, P0.replace(g=0.0))
    assert "\n" not in str(exc.value)


def test_jittered_time_stamps_are_interpolated_onto_a_uniform_grid(clean3):
    tr = clean3[2]
    rng = np.random.default_rng(0)
    t = tr.t_s + rng.uniform(-2e-3, 2e-3, tr.t_s.size) * (np.arange(tr.t_s.size) > 0)
    jittered = Trial(tr.name, t, tr.p_psi, tr.theta_rad, "jittered", "")
    result = identify([jittered])
    assert any("interpolated" in n for n in result.notes)
    assert np.all(np.abs(result.estimates[0] / np.array(list(TRUTH.values())) - 1) < 0.01)


@pytest.mark.parametrize("kwargs, match", [
    ({"start": {"k": 100.0}}, "outside the search box"),
    ({"start": {"m": 1.0}}, "unknown parameter 'm'"),
    ({"search_box": {"k": (1.0, 0.5)}}, "lower < upper"),
    ({"search_box": {"L": (0.1, 0.3)}}, "unknown parameter 'L'"),
])
def test_bad_identify_arguments(clean3, kwargs, match):
    with pytest.raises(SoftsegError, match=match):
        identify(clean3[:1], **kwargs)


# ---------------------------------------------------------------------------------------------------- data files


def test_synthetic_trials_written_and_loaded_back(tmp_path, clean3, fmu2):
    out = tmp_path / "data"
    write_trials(out, clean3)
    assert sorted(p.name for p in out.iterdir()) == ["synthetic.toml", "trial_01.csv", "trial_02.csv",
                                                      "trial_03.csv"]
    back = load_trials(out)
    for a, b in zip(clean3, back):
        assert a.name == b.name and b.source == str(out / a.name)
        assert b.sha256 == a.sha256 == hashlib.sha256((out / a.name).read_bytes()).hexdigest()
        assert np.abs(a.theta_rad - b.theta_rad).max() < 1e-12
        assert np.abs(a.p_psi - b.p_psi).max() < 1e-10
        assert b.truth == TRUTH and b.noise_deg == 0.0
    header = (out / "trial_01.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["t_s", "p_1_psi", "p_2_psi", "p_3_psi", "theta_deg"]
    with pytest.raises(SoftsegError, match="already exists"):
        write_trials(out, clean3)


def test_synthetic_noise_has_the_asked_standard_deviation(fmu2):
    plan = make_plan("draft", n_trials=1, duration_s=30.0)
    clean = synthetic_trials(plan, TRUTH, fmu=fmu2)[0]
    noisy = synthetic_trials(plan, TRUTH, noise_deg=0.03, seed=5, fmu=fmu2)[0]
    noise = np.degrees(noisy.theta_rad - clean.theta_rad)
    assert noise.std() == pytest.approx(0.03, rel=0.05) and abs(noise.mean()) < 0.003
    assert np.array_equal(noisy.p_psi, clean.p_psi)
    # the regulators lag the commands: measured pressures are not the commands
    assert np.abs(clean.p_psi - clean.p_cmd_psi).max() > 0.01


def _valid_rows(n=1201, rate=100.0):
    t = np.arange(n) / rate
    return ["t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg,extra"] + [
        f"{x:.4f},1.0,1.0,{2.0 + math.sin(x):.6f},{math.degrees(0.05 * math.sin(x)):.6f},note" for x in t]


def _legacy(rows):
    """The same file as softseg 0.x wrote it: the bend as theta_rad, in radians."""
    head, *data = rows
    out = [head.replace("theta_deg", "theta_rad")]
    for line in data:
        c = line.split(",")
        c[4] = f"{math.radians(float(c[4])):.9f}"
        out.append(",".join(c))
    return out


BAD = {
    # name: (edit of the valid rows, expected message, line)
    "nan": (lambda r: r.__setitem__(40, "0.3900,1.0,nan,2.0,0.01,x"), r"NaN in column p_2_psi", 41),
    "empty cell": (lambda r: r.__setitem__(12, "0.1100,1.0,1.0,,0.01,x"), r"empty cell in column p_3_psi", 13),
    "text": (lambda r: r.__setitem__(300, "2.9900,1.0,1.0,2.0,abc,x"), r"theta_deg = 'abc' is not a number", 301),
    "inf": (lambda r: r.__setitem__(7, "0.0600,inf,1.0,2.0,0.01,x"), r"p_1_psi = inf is not finite", 8),
    "not increasing": (lambda r: r.__setitem__(500, "4.9800,1.0,1.0,2.0,0.01,x"), r"t_s = 4.98 does not increase",
                       501),
    "cells": (lambda r: r.__setitem__(99, "0.9800,1.0,1.0"), r"3 cells, the header has 6", 100),
    "not degrees": (lambda r: r.__setitem__(20, "0.1900,1.0,1.0,2.0,214.5,x"), r"not a bend in degrees", 21),
    "legacy in degrees": (lambda r: (r.__setitem__(slice(0, None), _legacy(r)),
                                     r.__setitem__(20, "0.1900,1.0,1.0,2.0,14.5,x")),
                          r"degrees instead of radians", 21),
    "gap": (lambda r: r.__setitem__(slice(200, 400), []), r"jumps by 2.01 s .*a gap", 201),
    "missing column": (lambda r: r.__setitem__(0, "t_s,p_1_psi,p_2_psi,p3,theta_deg,extra"),
                       r"missing columns? p_3_psi", 1),
    "few rows": (lambda r: r.__setitem__(slice(60, None), []), r"only 59 data rows, .* at least 100", 60),
    "short": (lambda r: r.__setitem__(slice(0, None), _valid_rows(501, 100.0)), r"cover 5 s, .* at least 10 s",
              502),
    "empty": (lambda r: r.__setitem__(slice(0, None), []), r"empty file", 1),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_data_is_a_one_line_error_naming_file_and_line(tmp_path, case):
    edit, message, line = BAD[case]
    rows = _valid_rows()
    edit(rows)
    path = tmp_path / f"bad_{case.replace(' ', '_')}.csv"
    path.write_text("\n".join(rows) + ("\n" if rows else ""))
    with pytest.raises(SoftsegError) as exc:
        load_trials(path)
    text = str(exc.value)
    assert "\n" not in text
    assert text.startswith(f"{path}:{line}: "), text
    assert __import__("re").search(message, text), text


def test_unreadable_and_non_utf8_files(tmp_path):
    folder = tmp_path / "trial.csv"
    folder.mkdir()
    with pytest.raises(SoftsegError, match=r"trial.csv: cannot read the trial file: a folder") as exc:
        load_trials([folder])
    assert "\n" not in str(exc.value)
    path = tmp_path / "latin.csv"
    rows = _valid_rows()
    path.write_bytes(("\n".join(rows[:30]) + "\n").encode() + b"0.3000,1.0,1.0,2.0,0.01,caf\xe9\n")
    with pytest.raises(SoftsegError, match=rf"{path}:31: not UTF-8"):
        load_trials(path)
    with pytest.raises(SoftsegError, match="no \\*.csv"):
        load_trials(tmp_path / "trial.csv")


def test_a_valid_file_with_extra_columns_and_comments_loads(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("# rig telemetry v1\n" + "\n".join(_valid_rows()) + "\n")
    (tr,) = load_trials(path)
    assert tr.t_s.size == 1201 and tr.p_psi.shape == (1201, 3) and tr.truth is None
    assert tr.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_one_angle_column_in_degrees_and_legacy_radian_files_read_alike(tmp_path):
    """theta_deg is the bend of every file (docs/rig.md); a theta_rad file of softseg 0.x is read in radians."""
    rows = _valid_rows()
    (tmp_path / "deg.csv").write_text("\n".join(rows) + "\n")
    (tmp_path / "rad.csv").write_text("\n".join(_legacy(rows)) + "\n")
    (a,), (b,) = load_trials(tmp_path / "deg.csv"), load_trials(tmp_path / "rad.csv")
    t = np.arange(1201) / 100.0
    assert np.abs(a.theta_rad - 0.05 * np.sin(np.round(t, 4))).max() < 1e-7   # the 6 decimals of the file
    assert np.abs(a.theta_rad - b.theta_rad).max() < 1e-8


# ---------------------------------------------------------------------------------------------------- params.toml


def test_params_toml_round_trip(tmp_path, noisy9_result):
    result, _ = noisy9_result
    path = write_params(tmp_path / "params.toml", result)
    P, bounds = load_params(path)
    for name in ("k", "d", "alpha"):
        assert getattr(P, name) == result.nominal[name]
        assert bounds[f"delta_{name}"] == result.bounds[f"delta_{name}"]
    assert {n: getattr(P, n) for n in P0.as_dict() if n not in TRUTH} == {
        n: v for n, v in P0.as_dict().items() if n not in TRUTH}
    data = tomllib.loads(path.read_text())
    assert data["provenance"].startswith("softseg ") and "identify" in data["provenance"]
    assert len(data["trial"]) == 9 and data["truth"]["noise_deg"] == 0.03
    assert data["truth"]["k"] == TRUTH["k"]
    assert [t["sha256"] for t in data["trial"]] == [tr.sha256 for tr in result.trials]
    text = path.read_text()
    assert "# N.m/rad" in text and "# N.m/psi, absolute" in text
    assert [p.name for p in tmp_path.iterdir()] == ["params.toml"]
    assert load_nominal(path) == P


def test_params_hashes_are_those_of_the_data_files(tmp_path, clean3):
    out = write_trials(tmp_path / "data", clean3)
    result = identify(out)
    path = write_params(tmp_path / "params.toml", result)
    data = tomllib.loads(path.read_text())
    for row in data["trial"]:
        assert row["sha256"] == hashlib.sha256((out / row["name"]).read_bytes()).hexdigest()
        assert row["file"] == str(out / row["name"])


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("delta_d = ", "delta_dd = "), "unknown key 'delta_dd'"),
    (lambda t: "\n".join(x for x in t.splitlines() if not x.startswith("alpha = ")), "missing key 'alpha'"),
    (lambda t: t.replace("k = ", "k = -", 1), "must be > 0"),
    (lambda t: t.replace("delta_k = ", "delta_k = -1.0  # ", 1), "must be >= 0"),
    (lambda t: t.replace("delta_k = ", 'delta_k = "big" # ', 1), "not a finite number"),
    (lambda t: t.replace("[model]", "[model]\ncolour = 1", 1), "unknown parameter 'colour'"),
    (lambda t: t.replace("[[trial]]", "[[trial]]\nweight = 1", 1), "unknown key 'weight' in \\[\\[trial\\]\\] 1"),
    (lambda t: t + "\n[fit2]\nx = 1\n", "unknown key 'fit2'"),
    (lambda t: t + "[[[", "invalid TOML"),
])
@pytest.mark.parametrize("reader", [load_params, load_nominal], ids=["workstation", "pi"])
def test_load_params_one_line_errors(tmp_path, clean3, edit, match, reader):
    # the high level's nominal plant (gains.load_nominal) goes through the same reader: the same refusals
    path = write_params(tmp_path / "params.toml", identify(clean3[:1]))
    path.write_text(edit(path.read_text()))
    with pytest.raises(SoftsegError, match=match) as exc:
        reader(path)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)


def test_write_params_leaves_the_old_file_when_it_fails(tmp_path, clean3, monkeypatch):
    path = tmp_path / "params.toml"
    path.write_text("old\n")

    def fail(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(identification.params.os, "replace", fail)
    with pytest.raises(SoftsegError, match="No space left"):
        write_params(path, identify(clean3[:1]))
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["params.toml"]


def test_missing_params_file(tmp_path):
    with pytest.raises(SoftsegError, match="cannot read"):
        load_params(tmp_path / "none.toml")


# ---------------------------------------------------------------------------------------------------- the result


def test_result_summary_coverage_and_plot(tmp_path, noisy9_result):
    result, _ = noisy9_result
    text = result.summary()
    assert "nominal" in text and "bound" in text and "truth" in text
    cov = result.coverage
    assert cov.dynamic == "measured" and cov.n_trials == 9
    assert cov.theta_max_deg == pytest.approx(max(np.degrees(t.theta_rad).max() for t in result.trials))
    assert len(result.per_trial) == 9 and {"k", "d", "alpha", "nrmse", "sha256"} <= set(result.per_trial[0])
    fig = result.plot()
    assert len([ax for ax in fig.get_axes() if ax.get_visible()]) == 9 + 3
    fig.savefig(tmp_path / "fig5.png", dpi=60)
    assert os.path.getsize(tmp_path / "fig5.png") > 0


@pytest.mark.parametrize("module", [identification, reduced_model])
def test_doctests(module):
    failures, tried = doctest.testmod(module)
    assert tried > 0 and failures == 0


# ---------------------------------------------------------------------------------------------- hostile trial files


def _ms_copy(tmp_path, trials):
    """The trials written out, then t_s rewritten in milliseconds (the probe)."""
    out = write_trials(tmp_path / "ms", trials)
    for f in sorted(out.glob("*.csv")):
        lines = f.read_text().splitlines()
        i_t = lines[0].split(",").index("t_s")
        body = []
        for line in lines[1:]:
            cells = line.split(",")
            cells[i_t] = repr(1000.0 * float(cells[i_t]))
            body.append(",".join(cells))
        f.write_text("\n".join([lines[0], *body]) + "\n")
    return out


def test_t_s_in_milliseconds_is_refused_as_an_implausible_sample_rate(tmp_path, clean3):
    folder = _ms_copy(tmp_path, clean3)
    with pytest.raises(SoftsegError, match=r"a sample rate of 0\.1 Hz, outside the plausible 5\.\.10000 Hz "
                                           r"\(is t_s in milliseconds\?\)") as e:
        load_trials(folder)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(folder))
    # the same when the trials come as objects
    ms = [dataclasses.replace(t, t_s=1000.0 * t.t_s) for t in clean3]
    with pytest.raises(SoftsegError, match="milliseconds"):
        identify(ms)


def test_an_estimate_on_the_search_bound_is_a_failed_identification(clean3):
    box = {"k": (1.0, 2.0)}                       # the truth k = 0.6 is outside: the fit must end at 1.0
    with pytest.raises(identification.PoorFitError, match=r"k ended on the search box bound \(k in \(1\.0, 2\.0\)\)"):
        identify(clean3, search_box=box, start={"k": 1.5})
    r = identify(clean3, search_box=box, start={"k": 1.5}, allow_poor_fit=True)
    assert np.allclose(r.estimates[:, 0], 1.0) and all("k" in a for a in r.active)
    assert any(n.startswith("accepted: ") and "search box bound" in n for n in r.notes)
    assert identification.fit_problems(identify(clean3)) == []   # the truth inside the box: no problem


def test_a_poor_fit_is_a_failed_identification(clean3):
    rng = np.random.default_rng(0)
    bad = [dataclasses.replace(t, theta_rad=t.theta_rad + rng.normal(0.0, 0.5 * np.std(t.theta_rad), t.theta_rad.size))
           for t in clean3]                      # noise at half the signal: NRMSE ~ 0.45 > 0.2
    with pytest.raises(identification.PoorFitError, match=r"NRMSE 0\.\d+ is above 0\.2"):
        identify(bad)
    r = identify(bad, allow_poor_fit=True)
    assert np.all(r.nrmse > identification.MAX_NRMSE)


def test_oversized_trials_are_refused_with_the_reason(tmp_path, clean3, monkeypatch):
    folder = write_trials(tmp_path / "big", clean3)
    size = max(f.stat().st_size for f in folder.glob("*.csv"))
    monkeypatch.setattr(identification.trials, "MAX_TRIAL_BYTES", size - 1)   # the mechanism, not a 64 MiB file
    with pytest.raises(SoftsegError, match="the fit solves the model at every sample"):
        load_trials(folder)
    monkeypatch.setattr(identification.trials, "MAX_TRIAL_BYTES", size)
    monkeypatch.setattr(identification.trials, "MAX_TRIAL_ROWS", clean3[0].t_s.size - 1)
    # refused while it is read (the row after the bound), before the rows are kept: the work-size rule
    with pytest.raises(SoftsegError, match=rf"more than the {clean3[0].t_s.size - 1} data rows .*the fit solves"):
        load_trials(folder)


def test_cli_identify_exit_status_of_a_failed_fit(tmp_path, clean3):
    import contextlib
    import io

    from softseg import cli

    rng = np.random.default_rng(1)
    bad = [dataclasses.replace(t, theta_rad=t.theta_rad + rng.normal(0.0, 0.5 * np.std(t.theta_rad), t.theta_rad.size))
           for t in clean3]
    folder = write_trials(tmp_path / "bad", bad)
    out = tmp_path / "params.toml"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["identify", "--data", str(folder), "--out-file", str(out)]) == 1
    assert not out.exists() and "identification failed" in err.getvalue()
    with contextlib.redirect_stdout(io.StringIO()) as so:
        assert cli.main(["identify", "--data", str(folder), "--out-file", str(out), "--allow-poor-fit"]) == 0
    assert out.exists() and "warning: accepted: " in so.getvalue()
    with contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(["identify", "--data", str(_ms_copy(tmp_path, clean3)), "--out-file", str(out)]) == 2


def test_a_search_stopped_at_its_evaluation_limit_is_a_failed_identification(tmp_path, capsys, monkeypatch):
    """A plan that holds chamber 1 at 20 psi (nothing to tell k from alpha) recorded on
    the lockstep virtual rig; least_squares stops at its evaluation limit far from the truth (the documented
    plant, k = 0.4897): accepted before with a note, exit 0; now exit 1, nothing written, unless
    --allow-poor-fit (which keeps the estimate and says why)."""
    import hashlib

    from softseg import cli
    from softseg.plant_fmu import Parameters

    monkeypatch.chdir(tmp_path)
    assert cli.main(["identify", "--plan", "plan", "--trials", "1", "--duration-s", "20"]) == 0
    trial, toml = tmp_path / "plan" / "trial_01.csv", tmp_path / "plan" / "plan.toml"
    lines = trial.read_text().splitlines()
    text = "\n".join([lines[0]] + [f"{row.split(',')[0]},20,0,0,0" for row in lines[1:]]) + "\n"
    old = hashlib.sha256(trial.read_bytes()).hexdigest()
    trial.write_text(text)
    toml.write_text(toml.read_text().replace(old, hashlib.sha256(text.encode()).hexdigest()))
    assert cli.main(["rig", "virtual", "--excite", "plan", "--out", "data"]) == 0
    capsys.readouterr()
    assert cli.main(["identify", "--data", "data", "--out-file", "params.toml"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "stopped at its evaluation limit (300 model solves)" in err, err
    assert not (tmp_path / "params.toml").exists()
    result = identification.identify(identification.load_trials(tmp_path / "data"), allow_poor_fit=True)
    assert result.converged == (False,) and result.nfev[0] >= 300
    assert not 0.5 < result.nominal["k"] / Parameters().k < 2.0     # the estimate it would have written
    assert any("evaluation limit" in n for n in result.notes if n.startswith("accepted: "))
