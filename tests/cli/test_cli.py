"""The softseg command line (softseg.cli), run as a user would."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from softseg import __version__


def softseg(*args, cwd=None):
    script = Path(sys.executable).with_name("softseg")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "softseg.cli"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def test_version_and_help():
    r = softseg("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"softseg {__version__}"
    r = softseg("--help")
    assert r.returncode == 0 and "fmu" in r.stdout and "free-response" in r.stdout
    r = softseg("fmu", "--help")
    assert r.returncode == 0 and all(a in r.stdout for a in ("build", "check", "generate"))


def test_main_job_builds_into_softseg_out_and_prints_the_free_response(tmp_path):
    r = softseg("free-response", "--duration-s", "3", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "softseg-out" / "softseg_segment.fmu").is_file()
    assert "time to theta0/e" in r.stdout
    diff = float(r.stdout.split("largest |theta_FMU - theta_python| = ")[1].split()[0])
    assert diff < 1e-6
    again = softseg("free-response", "--duration-s", "1", cwd=tmp_path)
    assert "cached" in again.stdout  # the second run reuses the FMU


def test_fmu_build_and_check(tmp_path):
    out = tmp_path / "seg3.fmu"
    r = softseg("fmu", "build", "--out-file", str(out), "--fmi-version", "3")
    assert r.returncode == 0, r.stderr
    assert "FMI 3.0" in r.stdout and out.is_file()
    r = softseg("fmu", "check", str(out), "--duration-s", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "fmpy validation: passed" in r.stdout and "result: OK" in r.stdout


@pytest.mark.parametrize("make", ["missing", "garbage"])
def test_check_bad_file_is_a_one_line_error(tmp_path, make):
    path = tmp_path / "bad.fmu"
    if make == "garbage":
        path.write_bytes(b"not a zip")
    r = softseg("fmu", "check", str(path))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and lines[0].startswith("softseg: error:")


def test_bad_free_response_argument_is_a_one_line_error(tmp_path):
    r = softseg("free-response", "--duration-s", "-1", "--fmu", str(tmp_path / "none.fmu"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_identify_synthetic_then_cosim_with_the_identified_params(tmp_path):
    out = tmp_path / "params.toml"
    # an empty [plant] table: the reduced model itself (the default, the lab fabric, is not what is fitted:
    # tests/tuning/test_plant_box.py), so the identification finds the truth
    (tmp_path / "reduced.toml").write_text("[plant]\n")
    r = softseg("identify", "--synthetic", "--truth", "k=0.6,d=1.0", "--trials", "3", "--duration-s", "30",
                "--plant", str(tmp_path / "reduced.toml"), "--out-file", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    import tomllib

    params = tomllib.loads(out.read_text())
    assert params["k"] == pytest.approx(0.6, rel=0.01) and params["d"] == pytest.approx(1.0, rel=0.01)
    # one sensor model: without --noise-deg the synthetic trials carry the scenarios' sensor noise
    from softseg.design.simulation.scenario import OPTITRACK
    from softseg.reports.report import NOISE_DEG

    assert params["truth"]["noise_deg"] == OPTITRACK.noise_deg == NOISE_DEG == 0.01
    r = softseg("cosim", "--controller", "smcwndos", "--scenario", "free", "--params", str(out), "--out",
                str(tmp_path / "run"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "run" / "metrics.json").is_file()


def test_identify_plan_writes_the_rig_files(tmp_path):
    r = softseg("identify", "--plan", str(tmp_path / "plan"), "--kind", "coverage", "--trials", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "plan" / "plan.toml").is_file() and len(list((tmp_path / "plan").glob("*.csv"))) == 2


@pytest.mark.parametrize("args, word", [
    (["--synthetic", "--truth", "k=abc"], "k"),
    (["--synthetic", "--truth", "stiffness=1"], "stiffness"),
    (["--data", "missing-dir"], "missing-dir"),
    ([], "exactly one"),
])
def test_identify_bad_input_is_a_one_line_error(tmp_path, args, word):
    r = softseg("identify", *args, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and word in lines[0], r.stderr
    assert not (tmp_path / "softseg-out" / "params.toml").exists()


def test_a_command_that_runs_the_controllers_says_whether_they_are_compiled(tmp_path):
    # forced pure Python by the environment (the reference: what this test set), and the line says so; the
    # compiled case is tests/native/test_accel.py's (its build)
    import os

    script = Path(sys.executable).with_name("softseg")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "softseg.cli"]
    env = {**os.environ, "SOFTSEG_PURE_PYTHON": "1"}
    r = subprocess.run([*cmd, "cosim", "--controller", "smc", "--scenario", "free", "--no-workspace",
                        "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=tmp_path, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert "controllers: pure Python (SOFTSEG_PURE_PYTHON=1)" in r.stdout.splitlines()
