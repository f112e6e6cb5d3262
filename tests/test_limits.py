"""Every number softseg reads has its documented range, and every count and duration is bounded before the work.

The reference is docs/rig.md's table ("Threat model and limits", "Every other number softseg reads"): its rows
are compared with the code's tables both ways, and every numeric flag of the parser must have a row.  Each
probe with an out-of-range number is reproduced through ``softseg.cli.main`` in this process (or a subprocess where a
regression would run for minutes): exit status 2 (1 for a failed check), one line naming the file, key or
flag and the bound, no traceback (an exception would fail the test), and nothing written.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from softseg import cli
from softseg.ranges import Range

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"


def run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def refused(capsys, argv, *words, code=2) -> str:
    rc, out, err = run(capsys, *argv)
    err = err.strip()
    assert rc == code, (rc, out[-2000:], err)
    assert len(err.splitlines()) == 1 and err.startswith("softseg: "), err
    for w in words:
        assert w in err, (w, err)
    return err


def listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ---------------------------------------------------------------------------------------------------- the table
def _code_ranges() -> dict[tuple[str, str], Range]:
    """Every range of the code, by (file or command, key or flag): the tables the readers check against."""
    from softseg.design.identification.excitation import PLAN_RANGES
    from softseg.design.simulation import scenario
    from softseg.design.sweep.envelope import ENVELOPE_RANGES
    from softseg.design.tuning.box import BOX_RANGES
    from softseg.design.tuning.gains import SPEC_RANGES
    from softseg.plant_fmu.limits import RANGES as PLANT
    from softseg.realtime.gains import RANGES as GAINS
    from softseg.realtime.params import BOUND_RANGES

    rows: dict[tuple[str, str], Range] = {}
    for table, keys in scenario._RULES.items():    # the scenario's own rule table (kind, rule, upper bound)
        for key, (kind, rule, hi) in keys.items():
            if kind.startswith("str"):
                continue
            name = f"[{table}] {key}" if table else key
            rows["scenario", name] = (PLANT[key] if table == "plant" else Range(-hi, hi) if rule is None
                                      else Range(0, hi, lo_open=rule == ">0"))
    rows.update({("plant", k): r for k, r in PLANT.items()})
    rows.update({("params.toml", k): PLANT[k] for k in ("k", "d", "alpha")})
    rows.update({("params.toml", k): r for k, r in BOUND_RANGES.items()})
    rows.update({("controller.toml", f"[{t}] {k}" if t else k): Range(lo, hi) for (t, k), (lo, hi) in GAINS.items()})
    rows.update({("box", f"[box] {k}"): r for k, r in BOX_RANGES.items()})
    rows.update({("spec", k): r for k, r in SPEC_RANGES.items()})
    rows.update({("plan.toml", k): r for k, r in PLAN_RANGES.items()})
    rows.update({(f"softseg {c}", f): r for (c, f), (_, r) in cli.FLAG_RANGES.items()})
    rows.update({("envelope.toml", k): r for k, r in ENVELOPE_RANGES.items()})
    return rows


def _documented() -> dict[tuple[str, str], str]:
    text = (ROOT / "docs" / "rig.md").read_text()
    section = text[text.index("**Every other number softseg reads**"):]
    rows = re.findall(r"^\| ([a-z.\- ]+?) \| `([^`]+)` \| ((?:\S+ \(off\) or )?[\[(]\S+ \.\. \S+[\])]) \|", section,
                      re.M)
    return {(f, k): r for f, k, r in rows}


def test_every_number_softseg_reads_has_a_documented_range_equal_to_the_code():
    doc, code = _documented(), _code_ranges()
    assert set(code) - set(doc) == set(), "in the code, not in docs/rig.md"
    assert set(doc) - set(code) == set(), "in docs/rig.md, not in the code"
    for key, rng in code.items():
        assert doc[key] == rng.doc(), key


def test_every_numeric_flag_of_the_parser_has_a_range():
    """A new int or float flag without a row of FLAG_RANGES fails here (deprecated spellings share the dest)."""
    def walk(parser, prefix):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from walk(sub, f"{prefix} {name}".strip())
            elif action.type in (int, float) and action.help != argparse.SUPPRESS:
                yield prefix, action.option_strings[0], action.dest

    flags = list(walk(cli.build_parser(), ""))
    assert len(flags) >= 20
    for command, flag, dest in flags:
        if (command, flag) == ("fmu build", "--fmi-version"):   # choices (2, 3)
            continue
        assert (command, flag) in cli.FLAG_RANGES, (command, flag)
        assert cli.FLAG_RANGES[command, flag][0] == dest


def test_range_checks_and_messages_by_hand():
    r = Range(1.0, 1e5, "psi/s", off=0.0)
    assert r.contains(0.0) and r.contains(1.0) and not r.contains(0.5) and not r.contains(1e5 + 1)
    assert r.text() == "0 (off) or in 1..100000 psi/s" and r.doc() == "0 (off) or [1 .. 100000]"
    assert Range(0, 90, lo_open=True, hi_open=True).doc() == "(0 .. 90)"
    with pytest.raises(Exception, match=r"x = true must be a number 0 \(off\) or in 1\.\.100000"):
        r.check(True, "x")
    with pytest.raises(Exception, match=r"n = 2\.5 must be an integer in 0\.\.3"):
        Range(0, 3, integer=True).check(2.5, "n")
    import numpy as np

    assert Range(0, 3, integer=True).check(np.int64(2), "n") == 2 and Range(0, 1).check(np.float32(0.5), "y") == 0.5


# ---------------------------------------------------------------------------------------------------- the probes
PARAMS = "k = {k}\nd = {d}\nalpha = {alpha}\ndelta_k = 0.1\ndelta_d = 0.1\ndelta_alpha = 0.001\n"


@pytest.mark.parametrize("key, value", [("k", "1e308"), ("d", "1e308"), ("alpha", "1e308"), ("alpha", "1e-300")])
@pytest.mark.parametrize("command", ["cosim", "design", "rig virtual"])
def test_broken_5_params_out_of_range_are_refused_naming_the_file_and_key(here, capsys, key, value, command):
    values = {"k": 0.5, "d": 0.8, "alpha": 0.02, key: value}
    (here / "p.toml").write_text(PARAMS.format(**values))
    argv = {"cosim": ("cosim", "--controller", "smc", "--scenario", "free", "--params", "p.toml", "--out", "o"),
            "design": ("design", "--params", "p.toml", "--no-verify", "--out-file", "c.toml"),
            "rig virtual": ("rig", "virtual", "--scenario", "object", "--lockstep", "--params", "p.toml",
                            "--out", "o")}[command]
    refused(capsys, argv, f"p.toml: {key} = {float(value)!r} must be in")
    assert listing(here) == {"p.toml"}


@pytest.mark.parametrize("line, word", [("k = 1e308", "[box] k = 1e+308 must be in 0..100 N.m/rad"),
                                        ("tau_m_nm = 1e308", "[box] tau_m_nm = 1e+308 must be in 0..100 N.m")])
def test_broken_5_a_box_file_out_of_range_is_refused_before_the_design(here, capsys, line, word):
    (here / "box.toml").write_text(f"[box]\n{line}\ndelta_k = 0.1\ndelta_d = 0.1\ndelta_alpha = 0.001\n")
    refused(capsys, ("design", "--box", "box.toml", "--no-workspace", "--out-file", "c.toml"), "box.toml", word)
    assert listing(here) == {"box.toml"}


@pytest.mark.parametrize("argv, files, word", [
    (("design", "--spec", "spec.toml", "--no-workspace"), {"spec.toml": "n_samples = 1000000000\n"},
     "spec.toml: n_samples = 1000000000 must be in 0..1000"),
    (("identify", "--plan", "p", "--duration-s", "1e9"), {}, "--duration-s 1000000000.0: must be in 11..3600 s"),
])
def test_broken_6_sizes_are_bounded_before_any_allocation(here, capsys, argv, files, word):
    for name, text in files.items():
        (here / name).write_text(text)
    refused(capsys, argv, word)
    assert listing(here) == set(files)


@pytest.fixture
def garbage(here):
    (here / "garbage.fmu").write_bytes(os.urandom(2000))
    return here / "garbage.fmu"


@pytest.mark.parametrize("case", ["fmu build --out-file /proc", "fmu build --out-file DIR", "design --out-file DIR",
                                  "cosim --out FILE", "cosim --fmu garbage", "free-response --fmu garbage",
                                  "free-response --theta0-deg 1e308", "plot metrics.json"])
def test_broken_7_cli_mistakes_are_one_line_and_leave_nothing(here, capsys, garbage, case):
    (here / "DIR").mkdir()
    (here / "FILE").write_text("mine\n")
    (here / "m.json").write_text('{"rmse_deg": "x"}\n')
    before = listing(here)
    argv, word = {
        "fmu build --out-file /proc": (("fmu", "build", "--out-file", "/proc/nope/x.fmu"), "/proc/nope/x.fmu"),
        "fmu build --out-file DIR": (("fmu", "build", "--out-file", "DIR"), "DIR: is a folder"),
        "design --out-file DIR": (("design", "--no-verify", "--out-file", "DIR", "--no-workspace"), "DIR: is a folder"),
        "cosim --out FILE": (("cosim", "--controller", "smc", "--scenario", "free", "--out", "FILE",
                              "--no-workspace"), "FILE: exists and is not a folder"),
        "cosim --fmu garbage": (("cosim", "--controller", "smc", "--scenario", "free", "--fmu", garbage, "--out", "o",
                                 "--no-workspace"), "garbage.fmu: not an FMU (not a zip archive"),
        "free-response --fmu garbage": (("free-response", "--fmu", garbage), "garbage.fmu: not an FMU"),
        "free-response --theta0-deg 1e308": (("free-response", "--theta0-deg", "1e308"),
                                             "--theta0-deg 1e+308: must be in -90..90 deg"),
        "plot metrics.json": (("plot", "m.json"), "m.json: rmse_deg = 'x' is not a number"),
    }[case]
    refused(capsys, argv, word)
    assert listing(here) == before and (here / "FILE").read_text() == "mine\n"


def _plan(folder: Path, n_trials=1, duration_s=11.0) -> Path:
    from softseg.design.identification.excitation import write_plan

    return write_plan(folder / "plan", kind="draft", n_trials=n_trials, duration_s=duration_s, seed=2)


def _edit(plan: Path, name: str, edit) -> None:
    """Edit a plan file and record its new SHA-256 in plan.toml (a consistent edit, as a hand could make)."""
    f = plan / name
    old = hashlib.sha256(f.read_bytes()).hexdigest()
    f.write_text(edit(f.read_text()))
    toml = plan / "plan.toml"
    toml.write_text(toml.read_text().replace(old, hashlib.sha256(f.read_bytes()).hexdigest()))


@pytest.mark.parametrize("case, word", [
    ("1e6", "p_cmd_1_psi = 1e6 is outside [0, 25] psi"), ("-1e300", "p_cmd_2_psi = -1e300 is outside [0, 25] psi"),
    ("duplicate index", "[[trial]] index = 1 appears twice")])
def test_weak_6_plan_commands_outside_0_pmax_and_a_duplicate_index_are_refused(here, capsys, case, word):
    plan = _plan(here, n_trials=2)

    def cell(text: str, column: int, value: str) -> str:
        lines = text.splitlines()
        cells = lines[5].split(",")
        cells[column] = value
        lines[5] = ",".join(cells)
        return "\n".join(lines) + "\n"

    if case == "1e6":
        _edit(plan, "trial_01.csv", lambda t: cell(t, 1, "1e6"))
    elif case == "-1e300":
        _edit(plan, "trial_02.csv", lambda t: cell(t, 2, "-1e300"))
    else:
        toml = plan / "plan.toml"
        toml.write_text(toml.read_text().replace("index = 2", "index = 1"))
    before = listing(here)
    refused(capsys, ("rig", "virtual", "--excite", "plan", "--out", "data", "--trials", "1"), word)
    assert listing(here) == before


def test_weak_7_the_shortest_plan_records_trials_identify_accepts(here, capsys):
    """A 10 s plan recorded 9.992 s that identify --data refused: the shortest plan is now 11 s, and its
    recording (the lockstep virtual rig, the rig's own excite program) passes identify's 10 s."""
    refused(capsys, ("identify", "--plan", "p10", "--duration-s", "10"), "--duration-s 10.0: must be in 11..3600 s")
    assert not (here / "p10").exists()
    assert run(capsys, "identify", "--plan", "p11", "--duration-s", "11", "--trials", "1")[0] == 0
    assert run(capsys, "rig", "virtual", "--excite", "p11", "--out", "data")[0] == 0
    from softseg.design.identification import load_trials

    (trial,) = load_trials(here / "data")
    assert 10.0 <= trial.duration_s < 11.0     # what the rig recorded: short of the plan, above identify's bound


@pytest.mark.parametrize("line, word", [
    ("[plant]\nalpha = 1e-300", "[plant] alpha = 1e-300 must be in 1e-05..10 N.m/psi"),
    ("[plant]\nreg_deadband_psi = 1e308", "[plant] reg_deadband_psi = 1e+308 must be in 0..5 psi"),
    ("[plant]\nreg_rate_psi_s = 1e-300", "[plant] reg_rate_psi_s = 1e-300 must be 0 (off) or in 1..100000 psi/s"),
    ("[plant]\nfabric_hyst_torque = 1e3", "[plant] fabric_hyst_torque = 1000.0 must be in 0..1 N.m"),
    ("[plant]\nk_press_per_psi = 5.0", "[plant] k_press_per_psi = 5.0 must be in 0..4 N.m/rad/psi"),
])
def test_weak_8_non_physical_plants_are_refused_as_input(here, capsys, line, word):
    (here / "sc.toml").write_text(f"duration_s = 2.0\n{line}\n")
    refused(capsys, ("cosim", "--controller", "smc", "--scenario", "sc.toml", "--no-workspace", "--out", "o"),
            "sc.toml: ", word)
    assert listing(here) == {"sc.toml"}


def test_weak_8_a_sweep_whose_box_leaves_the_plant_range_is_refused_before_any_run(here, capsys):
    """Every sample would have failed with 'alpha must be <= 10' and the sweep exited 0: refused first."""
    (here / "box.toml").write_text("[box]\nalpha = 9.9\ndelta_k = 0.1\ndelta_d = 0.1\ndelta_alpha = 0.5\n")
    refused(capsys, ("sweep", "--controller", "smc", "--scenario", "free", "--box", "box.toml", "--samples", "3",
                     "--workers", "0", "--out-file", "s.jsonl", "--no-workspace"),
            "box.toml: [box]: delta_alpha: alpha + delta_alpha = 9.9 + 0.5 = 10.4, outside the plant's range")
    assert listing(here) == {"box.toml"}


def test_weak_8_a_relative_half_width_out_of_range_names_the_file_and_key(here, capsys):
    (here / "box.toml").write_text("[box]\ndelta_k_pct = 1e308\ndelta_d = 0.1\ndelta_alpha = 0.001\n")
    refused(capsys, ("design", "--box", "box.toml", "--no-workspace", "--no-verify"),
            "box.toml: [box] delta_k_pct = 1e+308 must be in 0..100 %")
    (here / "box.toml").write_text("[box]\ndelta_k_pct = 100\ndelta_d = 0.1\ndelta_alpha_pct = 100\n")
    refused(capsys, ("design", "--box", "box.toml", "--no-workspace", "--no-verify"),
            "box.toml: [box]: delta_alpha_pct (as delta_alpha): alpha - delta_alpha", "= 0, outside")


@pytest.mark.parametrize("argv, word", [
    (("fmu", "check", "--duration-s", "1e9"), "--duration-s 1000000000.0: must be in 0..600 s"),
    (("fmu", "check", "--duration-s", "-1"), "--duration-s -1.0: must be in 0..600 s"),
    (("fmu", "check", "--duration-s", "nan"), "--duration-s nan: must be in 0..600 s"),
    (("free-response", "--duration-s", "1e9"), "--duration-s 1000000000.0: must be > 0 and <= 600 s"),
    (("free-response", "--step-s", "1e-9"), "--step-s 1e-09: must be in 0.0001..1 s"),
    (("free-response", "--duration-s", "600", "--step-s", "1e-4"),
     "6000000 points is more than the 1000000 softseg runs at once"),
    (("sweep", "--controller", "smc", "--scenario", "free", "--samples", "1000000000"),
     "--samples 1000000000: must be in 0..100000 samples"),
    (("identify", "--plan", "p", "--trials", "100000", "--duration-s", "3600"), "--trials 100000: must be in 1..100"),
    (("identify", "--plan", "p", "--trials", "100", "--duration-s", "3600"),
     "36000100 command samples is more than the 2000000 softseg runs at once"),
    (("design", "--spec", "spec.toml", "--no-workspace"), "spec.toml: angles_deg: 20000 angles is more than the 16"),
    (("identify", "--synthetic", "--truth", "k=1e308"), "--truth k = 1e+308 must be in 0..100 N.m/rad"),
])
def test_weak_10_unbounded_work_is_refused_with_the_bound(here, capsys, argv, word):
    (here / "spec.toml").write_text("angles_deg = [" + ", ".join(["5.0"] * 20000) + "]\n")
    refused(capsys, argv, word)
    assert listing(here) == {"spec.toml"}


def test_the_refusals_are_the_same_from_a_subprocess(tmp_path):
    """One of them end to end: the process's exit status and stderr, no traceback."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "softseg.cli", "free-response", "--step-s", "1e-9"], cwd=tmp_path,
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and r.stderr == "softseg: error: --step-s 1e-09: must be in 0.0001..1 s\n", r.stderr
    assert "Traceback" not in r.stdout and list(tmp_path.iterdir()) == []


def test_params_half_widths_are_the_ranges_controller_toml_takes():
    """A design over a params.toml's box writes its half-widths into controller.toml's [bounds]: same ranges."""
    from softseg.realtime.gains import RANGES
    from softseg.realtime.params import BOUND_RANGES

    assert {k: (r.lo, r.hi) for k, r in BOUND_RANGES.items()} == {k: RANGES["bounds", k] for k in BOUND_RANGES}


def test_weak_8_a_sweep_from_python_refuses_a_sample_outside_the_plant_range_before_any_run(tmp_path):
    from softseg.design.sweep import run_sweep
    from softseg.errors import SoftsegError
    from softseg.plant_fmu import Parameters
    from softseg.realtime.gains import Bounds

    with pytest.raises(SoftsegError, match=r"box: sample random:\d+: alpha = 10\.\d+ must be in 1e-05\.\.10 N\.m/psi"):
        run_sweep("smc", "free", tmp_path / "s.jsonl", samples=4, nominal=Parameters(alpha=9.9),
                  bounds=Bounds(delta_alpha=0.5), workers=0, progress=False)
    assert list(tmp_path.iterdir()) == []
