"""The plant box: identification on the lab fabric, the plant box kept apart from the estimator
confidence, ``--box`` on sweep and report, infeasible corners counted apart, ``--plant FILE`` as the true plant.

The references are independent of the code under test: the draft's box and the hand reach formula of
tests/tuning/test_box.py for which corners are infeasible, the spread the reduced plant gives by itself (estimator
scatter only) against the lab fabric's, the box file's own numbers, and the scenario / plant files' values.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from softseg.cli import main
from softseg.design.identification import MAX_NRMSE, identify, load_params, synthetic_trials, write_params
from softseg.design.identification.excitation import make_plan
from softseg.design.simulation.scenario import (
    FREE,
    LAB_FABRIC_FILE,
    PlantOverride,
    lab_fabric,
    load_plant_file,
    load_scenario,
    with_plant,
)
from softseg.design.sweep import read_sweep, run_sweep, summarize
from softseg.design.sweep.envelope import DEFAULT as DEFAULT_ENVELOPE
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, variables
from softseg.realtime.gains import CORNER_NAMES

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "lab_fabric.toml"
#: The lab fabric's box with the draft's excitation (9 x 60 s, seed 0) and the draft's 0.03 deg noise:
#: the figures docs/model.md states, in % of the nominal (to 0.5 percentage point).
STATED_PCT = {"k": 66.4, "d": 55.1, "alpha": 54.4}


def _stated_docs_figures():
    text = (ROOT / "docs" / "model.md").read_text()
    m = re.search(r"k \+/- ([\d.]+) %, d \+/- ([\d.]+) %, alpha \+/- ([\d.]+) %", text)
    assert m, "docs/model.md states the lab fabric's spread as 'k +/- x %, d +/- y %, alpha +/- z %'"
    return dict(zip(("k", "d", "alpha"), map(float, m.groups())))


# ------------------------------------------------------------------ the lab fabric as the tools find it
def test_the_packaged_lab_fabric_is_the_example_file_byte_for_byte():
    assert LAB_FABRIC_FILE.read_bytes() == EXAMPLE.read_bytes()
    assert lab_fabric() == load_scenario(EXAMPLE).plant
    assert set(lab_fabric().as_dict()) == set(variables.EFFECT_PARAMETERS)


# ------------------------------------------------------------------ identification on the lab fabric
@pytest.fixture(scope="module")
def lab_ident(fmu2):
    plan = make_plan("draft", seed=0)   # the draft's nine 60 s trials
    trials = synthetic_trials(plan, lab_fabric().as_dict(), noise_deg=0.03, seed=0, fmu=fmu2)
    return plan, trials, identify(trials)


def test_lab_fabric_trials_spread_like_a_real_arm_and_as_stated(lab_ident):
    """The per-trial estimates spread as stated (largest |trial - mean| of each, from the estimates themselves);
    the plant box (alpha, k/alpha, d/alpha) holds every trial, so its hull is at least that wide."""
    _, _, r = lab_ident
    spread = np.max(np.abs(r.estimates - r.estimates.mean(axis=0)), axis=0) / r.estimates.mean(axis=0) * 100
    pct = dict(zip(("k", "d", "alpha"), spread))
    hull = r.relative_pct(r.bounds, "delta_")
    for name in ("k", "d", "alpha"):
        assert pct[name] >= 5.0, name                                       # the floor
        assert pct[name] == pytest.approx(STATED_PCT[name], abs=0.5), name  # the figures we state
        assert hull[name] >= pct[name] - 1e-9, name
    assert _stated_docs_figures() == STATED_PCT


def test_the_spread_comes_from_the_fabric_not_the_estimator(lab_ident, fmu2):
    plan, _, r = lab_ident
    # the same trials and noise on the reduced plant itself: estimator scatter only, below 1 %
    reduced = identify(synthetic_trials(plan, {}, noise_deg=0.03, seed=0, fmu=fmu2))
    reduced_conf = reduced.relative_pct(reduced.confidence, "conf_")
    for name, pct in reduced.relative_pct(reduced.bounds, "delta_").items():
        assert pct < 1.0, name
        assert r.relative_pct(r.bounds, "delta_")[name] > 50 * pct, name
        # there the box is the estimator's scatter: the largest of nine deviations is about 1-2 sigma, so it is
        # of the size of the 2-sigma confidence (what the noise allows)
        assert 0.25 * reduced_conf[name] < pct < 2.0 * reduced_conf[name], name
    # and the estimator confidence stays far inside the plant box on the lab fabric too
    conf = r.relative_pct(r.confidence, "conf_")
    for name in ("k", "d", "alpha"):
        assert 0 < conf[name] < r.relative_pct(r.bounds, "delta_")[name] / 10, name


def test_lab_fabric_fits_are_reported_honestly_and_pass_the_unrelaxed_check(lab_ident):
    _, _, r = lab_ident
    # no longer the reduced plant's 99 %: the reduced model leaves the fabric out (docs/model.md) ...
    assert np.all(r.nrmse > 0.02) and np.all(r.nrmse < MAX_NRMSE)
    assert MAX_NRMSE == 0.2                                      # ... and the check is the rig data's, unchanged
    text = r.summary()
    assert all(f"{q:.3f}" in text for q in r.nrmse)
    assert "plant box" in text and "estimator confidence" in text


def test_same_seed_same_box_other_seed_other_box(lab_ident, fmu2):
    plan, trials, r = lab_ident
    again = identify(synthetic_trials(make_plan("draft", seed=0), lab_fabric().as_dict(), noise_deg=0.03, seed=0,
                                      fmu=fmu2))
    assert again.bounds == r.bounds and again.nominal == r.nominal
    other = identify(synthetic_trials(make_plan("draft", seed=1), lab_fabric().as_dict(), noise_deg=0.03, seed=1,
                                      fmu=fmu2))
    assert other.bounds != r.bounds
    assert min(other.relative_pct(other.bounds, "delta_").values()) >= 5.0


# ------------------------------------------------------------------ params.toml keeps them apart
def test_params_toml_keeps_the_plant_box_and_the_confidence_apart(lab_ident, tmp_path):
    import tomllib

    _, _, r = lab_ident
    path = write_params(tmp_path / "params.toml", r)
    d = tomllib.loads(path.read_text())
    assert d["delta_k"] == r.bounds["delta_k"]
    assert d["plant_box"]["delta_k_pct"] == pytest.approx(100 * d["delta_k"] / d["k"])
    assert "N.m/rad" in d["plant_box"]["units"] and "trial - mean" in d["plant_box"]["method"]
    # the confidence from the per-trial standard errors the file also lists: 2 sigma, the largest trial
    want = max(2 * t["std_rel_k"] * t["k"] for t in d["trial"])
    assert d["confidence"]["conf_k"] == pytest.approx(want, rel=1e-12)
    assert "covariance" in d["confidence"]["method"] and "N.m/rad" in d["confidence"]["units"]
    assert [t["nrmse"] for t in d["trial"]] == pytest.approx(list(r.nrmse))
    assert d["truth"]["k_bend"] == lab_fabric().k_bend
    P, bounds = load_params(path)
    assert bounds == r.bounds and P.k == r.nominal["k"]


def test_load_params_still_reads_a_file_without_the_new_tables(lab_ident, tmp_path):
    _, _, r = lab_ident
    text = write_params(tmp_path / "new.toml", r).read_text()
    for table in ("plant_box", "confidence"):                          # as softseg wrote it before the plant box
        text = re.sub(rf"\n\[{table}\][^\[]*", "\n", text)
    old = text
    old = old.replace("nrmse_min = ", "# nrmse_min = ")
    assert "[confidence]" not in old and "[plant_box]" not in old
    (tmp_path / "old.toml").write_text(old)
    P_old, box_old = load_params(tmp_path / "old.toml")
    P_new, box_new = load_params(tmp_path / "new.toml")
    # without [plant_box] the box is the draft's kind, each half-width alone (docs/design.md, "The box"): the
    # same half-widths, none of the ratio box's keys
    assert P_old == P_new and box_new["shape"] == "ratios"
    assert box_old == {k: box_new[k] for k in ("delta_k", "delta_d", "delta_alpha")}


def test_params_toml_refuses_an_unknown_key_in_the_new_tables(lab_ident, tmp_path):
    _, _, r = lab_ident
    text = write_params(tmp_path / "p.toml", r).read_text().replace("conf_k = ", "conf_kk = ", 1)
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(SoftsegError, match=r"unknown key 'conf_kk' in \[confidence\]"):
        load_params(tmp_path / "bad.toml")


def test_cli_identify_synthetic_draws_from_the_lab_fabric_or_the_plant_file(tmp_path, fmu2, capsys):
    import tomllib

    args = ["identify", "--synthetic", "--trials", "2", "--duration-s", "20", "--noise-deg", "0.03", "--fmu",
            str(fmu2)]
    assert main([*args, "--out-file", str(tmp_path / "lab.toml")]) == 0
    out = capsys.readouterr().out
    assert "lab fabric" in out and "plant box" in out and "estimator confidence" in out and "NRMSE per trial" in out
    lab = tomllib.loads((tmp_path / "lab.toml").read_text())
    assert {k: lab["truth"][k] for k in variables.EFFECT_PARAMETERS} == lab_fabric().as_dict()
    assert "lab fabric" in lab["truth"]["source"]
    # --plant FILE: another plant (here no effects but a stiffer k), --truth on top of it
    (tmp_path / "stiff.toml").write_text("[plant]\nk = 0.7\n")
    assert main([*args, "--plant", str(tmp_path / "stiff.toml"), "--truth", "d=1.1", "--out-file",
                 str(tmp_path / "stiff_params.toml")]) == 0
    st = tomllib.loads((tmp_path / "stiff_params.toml").read_text())
    assert {k: v for k, v in st["truth"].items() if k not in ("noise_deg", "source")} == {"k": 0.7, "d": 1.1}
    assert st["k"] == pytest.approx(0.7, rel=0.02)      # no fabric effects: the reduced model finds the truth


@pytest.mark.parametrize("text, key", [("[plant]\nk_bend = -1\n", "k_bend"), ("[plant]\nkk = 1\n", "'kk'"),
                                       ("name = 'x'\n", "no [plant] table"), ("[plant\n", "invalid TOML")])
def test_a_malformed_plant_file_is_one_line_naming_file_and_key(tmp_path, capsys, text, key, monkeypatch):
    import softseg.plant_fmu.build as build

    def boom(*a, **k):
        raise AssertionError("work started on a bad plant file")

    monkeypatch.setattr(build, "build_fmu", boom)
    bad = tmp_path / "plant.toml"
    bad.write_text(text)
    for argv in (["identify", "--synthetic", "--plant", str(bad)],
                 ["report", "--quick", "--out-file", str(tmp_path / "r.pdf"), "--plant", str(bad)],
                 ["cosim", "--controller", "smc", "--scenario", "free", "--plant", str(bad)],
                 ["sweep", "--controller", "smc", "--scenario", "free", "--plant", str(bad), "--workers", "0"],
                 ["rig", "virtual", "--scenario", "free", "--lockstep", "--plant", str(bad)]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert str(bad) in err and key in err and "\n" not in err, (argv, err)


def test_plant_with_data_is_refused(tmp_path, capsys):
    assert main(["identify", "--data", str(tmp_path), "--plant", str(EXAMPLE)]) == 2
    assert "--plant FILE sets the true plant of --synthetic" in capsys.readouterr().err


# ------------------------------------------------------------------ --plant and a scenario's [plant]
def test_plant_file_keys_win_the_scenarios_other_keys_stay(tmp_path):
    (tmp_path / "sc.toml").write_text("duration_s = 5.0\n[plant]\nk = 0.9\nfabric_hyst_torque = 0.01\n")
    sc = with_plant(load_scenario(tmp_path / "sc.toml"), load_plant_file(EXAMPLE))
    assert sc.plant.k == 0.9                                   # the scenario's, the file does not set it
    assert sc.plant.fabric_hyst_torque == 0.006                # the file's, over the scenario's 0.01
    assert sc.plant.k_bend == 0.5 and sc.duration_s == 5.0
    assert with_plant(FREE, PlantOverride()).plant == FREE.plant   # an empty [plant]: the scenario as it is


def test_cosim_plant_reaches_the_true_plant_and_says_what_it_replaced(tmp_path, fmu2, capsys):
    sc = tmp_path / "short.toml"
    sc.write_text("duration_s = 4.0\n[reference]\nt_start_s = 0.5\npeak_deg = 3.0\n[plant]\nk = 0.9\n"
                  "fabric_hyst_torque = 0.01\n")
    out = tmp_path / "run"
    assert main(["cosim", "--controller", "smc", "--scenario", str(sc), "--plant", str(EXAMPLE), "--out", str(out),
                 "--fmu", str(fmu2)]) == 0
    said = capsys.readouterr().out
    assert "replaces the scenario's [plant] fabric_hyst_torque" in said
    plant = json.loads((out / "metrics.json").read_text())["provenance"]["plant"]
    assert plant["k"] == 0.9 and plant["fabric_hyst_torque"] == 0.006 and plant["reg_rate_psi_s"] == 20.0


def test_rig_virtual_plant_reaches_the_fmu(tmp_path, fmu2):
    sc = tmp_path / "short.toml"
    sc.write_text("duration_s = 2.0\n[reference]\nt_start_s = 0.5\npeak_deg = 2.0\n")
    plant = tmp_path / "plant.toml"
    plant.write_text("[plant]\nk = 0.7\nk_bend = 0.5\n")
    out = tmp_path / "rig"
    assert main(["rig", "virtual", "--scenario", str(sc), "--plant", str(plant), "--lockstep", "--out", str(out),
                 "--fmu", str(fmu2)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    text = json.dumps(metrics)
    assert '"k_bend": 0.5' in text and '"k": 0.7' in text


# ------------------------------------------------------------------ --box on sweep, infeasible corners
def test_sweep_box_draft_counts_the_infeasible_corners_apart(tmp_path, fmu2, capsys):
    path = tmp_path / "s.jsonl"
    assert main(["sweep", "--controller", "smc", "--scenario", "object", "--samples", "0", "--corners", "--workers",
                 "0", "--quiet", "--box", "draft", "--out-file", str(path), "--fmu", str(fmu2)]) == 1
    cap = capsys.readouterr()
    out = cap.out
    assert "draft box" in out and "infeasible corners (2" in out
    # SMC (no observer) swings past the path where the soft, light, strong corner leaves the plate: a failed
    # task, exit 1, said on stderr with the count that does not include the infeasible corners
    assert "softseg: 1 of 6 samples did not do their task (1 failed)" in cap.err
    f = read_sweep(path)
    bad = {r["id"]: r for r in f.records if r["status"] == "infeasible"}
    # tests/tuning/test_box.py's hand formula: the two stiff-weak corners of the draft's box reach 5.3 deg < 10 deg
    assert sorted(bad) == ["corner:stiff-damped-weak", "corner:stiff-light-weak"]
    assert all("short of the plate at 10 deg" in r["error"] and r["metrics"] is None for r in bad.values())
    s = summarize(path)
    assert s.counts["infeasible"] == 2 and len(s.infeasible) == 2
    assert not any(x["status"] == "infeasible" for x in s.failures)
    assert s.counts["ok"] + s.counts["failed"] + s.counts["diverged"] + s.counts["error"] == 6
    assert "draft box" in f.header["box_source"]
    # resuming runs nothing again: the infeasible corners are in the file
    r = run_sweep("smc", "object", path, samples=0, corners=True, workers=0, fmu=fmu2, progress=False)
    assert r.n_skipped == 8 and r.n_run == 0


def test_sweep_box_file_sets_the_half_widths(tmp_path, fmu2, capsys):
    box = tmp_path / "box.toml"
    box.write_text("[box]\ndelta_k_pct = 10\ndelta_d = 0.05\ndelta_alpha_pct = 5\nprovenance = 'bench 7'\n")
    path = tmp_path / "s.jsonl"
    assert main(["sweep", "--controller", "smc", "--scenario", "free", "--samples", "1", "--workers", "0", "--quiet",
                 "--box", str(box), "--out-file", str(path), "--fmu", str(fmu2)]) == 0
    assert "bench 7" in capsys.readouterr().out
    h = read_sweep(path).header
    P = Parameters()
    assert h["box"]["delta_k"] == pytest.approx(0.1 * P.k) and h["box"]["delta_d"] == 0.05
    assert h["box"]["delta_alpha"] == pytest.approx(0.05 * P.alpha)
    rec = read_sweep(path).records[0]
    assert abs(rec["k"] - P.k) <= 0.1 * P.k and abs(rec["d"] - P.d) <= 0.05


def test_sweep_box_identified_needs_params(capsys):
    assert main(["sweep", "--controller", "smc", "--scenario", "free", "--box", "identified", "--workers", "0"]) == 2
    assert "needs a params.toml" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["sweep", "report"])
def test_a_malformed_box_file_exits_2_naming_the_key(tmp_path, capsys, command, monkeypatch):
    import softseg.plant_fmu.build as build

    def boom(*a, **k):
        raise AssertionError("work started on a bad box file")

    monkeypatch.setattr(build, "build_fmu", boom)
    bad = tmp_path / "box.toml"
    bad.write_text("[box]\ndelta_k = 0.1\ndelta_d = 0.1\ndelta_alpha = 'wide'\n")
    argv = {"sweep": ["sweep", "--controller", "smc", "--scenario", "free", "--workers", "0"],
            "report": ["report", "--quick", "--out-file", str(tmp_path / "out" / "r.pdf")]}[command]
    assert main([*argv, "--box", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(bad) in err and "delta_alpha = 'wide'" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ --box on the report
@pytest.mark.slow
def test_report_box_draft_reaches_the_design_and_the_title_page(tmp_path, fmu2, capsys):
    """One quick report on the draft's box around the lab fabric's identified nominal: the title page names
    the box and its origin, metrics.json holds it, and the corners the hand formula says cannot reach the
    15 deg peak are flagged and left out of the worst corner."""
    import shutil
    import subprocess

    out = tmp_path / "r" / "report.pdf"
    # over the draft's box the designed gains fail the verification (docs/design.md, "What it finds"): the report
    # is written, it says so, and the exit status is 1 (a failed check), not 0
    assert main(["report", "--quick", "--box", "draft", "--out-file", str(out), "--fmu", str(fmu2)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("softseg: verification failed over the box:") and "failed criteria" in err[-1]
    assert out.exists() and (out.parent / "controller.toml").exists()
    ver = tomllib.loads((out.parent / "controller.toml").read_text())["verification"]
    assert ver["status"] == "failed" and ver["n_failed"] == len(ver["failures"]) > 0
    m = json.loads((out.parent / "metrics.json").read_text())
    # the exit status agrees with the runs themselves, read here against the spec's default limit: somewhere on
    # the box SMCWNDOS on the plate detects later than 1 s after the touch, or not at all, or diverges
    late = [r for r in m["verification"] if (r["scenario"], r["controller"]) == ("object", "smcwndos")
            and (r["status"] != "ok" or r["detection_delay_s"] is None or r["detection_delay_s"] > 1.0)]
    assert late, m["verification"]
    assert m["box"]["kind"] == "draft" and m["box"]["delta_k"] == 0.4345 and m["box"]["delta_d"] == 0.66
    nom = m["identification"]["nominal"]
    assert m["box"]["k"] == pytest.approx(nom["k"])              # around the identified nominal
    # hand reach without gravity: alpha * 25 psi / k; stiff-weak is far short of 10 deg, so also with gravity
    k, a = nom["k"] + 0.4345, nom["alpha"] - math.radians(1.0183)
    assert math.degrees(a * 25.0 / k) < 10.0
    assert set(m["infeasible_corners"]) == {"stiff-light-weak", "stiff-damped-weak"}
    assert m["worst_corner"] not in m["infeasible_corners"]
    rows = {r["plant"]: r for r in m["margins"]}
    assert rows["stiff-light-weak"]["status"] == "task infeasible" and rows["stiff-light-weak"]["infeasible_reason"]
    # the identification: the lab fabric's plant box and the confidence, kept apart, and the NRMSE per trial
    ident = m["identification"]
    assert "lab fabric" in ident["source"]
    assert all(ident["plant_box_pct"][n] > 5 for n in ("k", "d", "alpha"))
    assert all(ident["confidence_pct"][n] < ident["plant_box_pct"][n] for n in ("k", "d", "alpha"))
    assert all(0 < t["nrmse"] < 0.2 for t in ident["trials"])
    pdftotext = shutil.which("pdftotext")
    if pdftotext:
        title = subprocess.run([pdftotext, "-layout", "-f", "1", "-l", "1", str(out), "-"], capture_output=True,
                               text=True, check=True).stdout
        assert "box used" in title and "draft:" in title and "the draft's eq 8" in title
        assert "stiff-light-weak" in title and "estimator confidence" in title
        # the Table 2 page says when SMCWNDOS detects: the thresholds of controller.toml and the plant whose
        # free-motion evidence set Delta_th1 (a feasible corner, not one of the excluded ones)
        page7 = subprocess.run([pdftotext, "-layout", "-f", "7", "-l", "7", str(out), "-"], capture_output=True,
                               text=True, check=True).stdout
        e_th = tomllib.loads((out.parent / "controller.toml").read_text())["modes"]["e_th_deg"]
        assert f"declares contact when |e| > e_th = {e_th:.3g} deg" in page7, page7
        origin = re.search(r"largest evidence \(([0-9.]+) N.m, in (.+?) at ((corner:)?[a-z-]+)\)", page7)
        assert origin, page7
        # the run it names: a free-motion case of the envelope on a plant of the box
        assert origin.group(2) in {c.name for c in DEFAULT_ENVELOPE.cases() if c.scenario.obstacle is None}
        assert origin.group(3) in {"nominal", "lab-fabric", *(f"corner:{n}" for n in CORNER_NAMES)}
        # and the title page says the verdict the exit status says
        assert "NOT VERIFIED" in title
