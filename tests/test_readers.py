"""The one bounded reader (softseg.files) and every file reader built on it: hostile bytes are one line, never a
traceback or a hang.

Each probe that fed a reader a hostile file is reproduced through the command line (loopback only,
subprocesses where a regression could hang: a FIFO, ``/dev/zero``) and checked for the exit status, the one
line on stderr naming the file and the bound, no traceback and no file left behind.  The fuzz test at the
end feeds every file reader byte strings (mutations of a valid file of its kind and plain noise): each gives a
result or a one-line SoftsegError naming the file.  The references are independent of the code: the csv
module's documented 128 KiB field limit, Python's 4300-digit integer limit, the files' own bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from softseg.errors import SoftsegError
from softseg.files import MAX_NESTING, parse_json, parse_toml, read_bytes, read_json, read_toml

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"


def cli(*args, cwd, timeout=300):
    """``softseg ARGS`` in a subprocess (the timeout only guards the test run; nothing asserts a duration)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "softseg.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


def refused(r, *words, code=2) -> str:
    """The run refused its input: exit ``code``, one line on stderr containing ``words``, no traceback."""
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert "Traceback" not in r.stdout + r.stderr, r.stderr[-3000:]
    assert len(err.splitlines()) == 1 and err.startswith("softseg: error:"), err
    for w in words:
        assert w in err, (w, err)
    return err


def listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _nested(depth: int, open_: str = "[", close: str = "]") -> str:
    return open_ * depth + close * depth


# ---------------------------------------------------------------------------------------------------- the reader
def test_only_regular_files_are_read_and_nothing_blocks(tmp_path):
    """A FIFO (would block), /dev/zero (never ends), a folder: refused by kind, before any read."""
    fifo = tmp_path / "f.toml"
    os.mkfifo(fifo)
    (tmp_path / "zero.toml").symlink_to("/dev/zero")
    (tmp_path / "dir.toml").mkdir()
    for name, kind in (("f.toml", "a FIFO"), ("zero.toml", "a character device"), ("dir.toml", "a folder")):
        with pytest.raises(SoftsegError, match=f"{name}: cannot read the scenario: {kind}, not a regular file"):
            read_toml(tmp_path / name, "scenario")
    (tmp_path / "ok.toml").write_text("a = 1\n")
    (tmp_path / "link.toml").symlink_to(tmp_path / "ok.toml")        # rsync -a keeps links: followed
    assert read_toml(tmp_path / "link.toml", "x") == {"a": 1}


def test_the_size_bound_is_checked_before_reading_and_named(tmp_path):
    p = tmp_path / "big.csv"
    p.write_bytes(b"x" * 2049)
    with pytest.raises(SoftsegError, match=r"big.csv: 2.001 KiB is more than the 2 KiB a trial may have \(why\)"):
        read_bytes(p, "trial", 2048, "why")
    assert read_bytes(p, "trial", 2049) == b"x" * 2049


@pytest.mark.parametrize("text, word", [
    ("k = " + _nested(5000), "more than the 32 deep"),
    ("k = " + "{a = " * 40 + "1" + "}" * 40, "more than the 32 deep"),
    ("[" + ".".join(["a"] * 40) + "]\nx = 1", "more than the 32 deep"),   # dotted tables nest without a bracket
    ("x = nan", "x = nan must be finite"), ("[t]\ny = -inf", "[t] y = -inf must be finite"),
    ("z = 99999999999999999999", "out of the 64-bit range"), ("w = " + "1" * 5001, "invalid TOML"),
    ("a = [1, 2\n", "invalid TOML"),
])
def test_toml_nesting_numbers_and_syntax_are_one_line(text, word):
    with pytest.raises(SoftsegError) as e:
        parse_toml(text, "f.toml", "scenario")
    assert str(e.value).startswith("f.toml: ") and "\n" not in str(e.value) and word in str(e.value)


def test_brackets_in_strings_and_comments_are_not_nesting():
    text = 'a = "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[" # ]]]]]]]]]]\nb = """\n' + "{" * 40 + '\n"""\nc = [[1]]\n'
    assert parse_toml(text, "x", "y")["c"] == [[1]]
    assert MAX_NESTING == 32


@pytest.mark.parametrize("data, word", [
    (_nested(200_000), "more than the 32 deep"), ("[" * 33 + "]" * 33, "more than the 32 deep"),
    ('{"m": ' + "1" * 5001 + "}", "5001 digits"), ("[1e400]", "1e400"),
    ("[NaN]", "NaN"), (b"\xff\xfe{", "not UTF-8"), ('{"a": ', "not valid JSON"),
])
def test_json_nesting_numbers_and_bytes_are_one_line(data, word):
    with pytest.raises(SoftsegError) as e:
        parse_json(data, "m.json")
    assert str(e.value).startswith("m.json: not valid JSON (") and "\n" not in str(e.value) and word in str(e.value)
    assert parse_json('{"t": "[[[[{{{{"}', "m.json") == {"t": "[[[[{{{{"}
    assert parse_json("[" * 32 + "]" * 32, "m.json") is not None          # 32 deep is read


# ---------------------------------------------------------------------------------------------------- the probes
def _trial_rows(n: int = 1500) -> list[str]:
    return ["t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg"] + [f"{i / 100:.2f},1.0,1.0,{1 + (i % 7) * 0.1:.1f},0.0"
                                                       for i in range(n)]


@pytest.mark.parametrize("command", ["identify", "plot", "rig virtual --excite"])
def test_broken_1_a_csv_cell_over_128_kib_is_one_line(tmp_path, command):
    """The csv module's documented field limit is 131072 characters: a cell over it was a _csv.Error traceback."""
    cell = '"' + "x" * 140_000 + '"'
    if command == "identify":
        (tmp_path / "data").mkdir()
        (tmp_path / "data" / "t.csv").write_text("\n".join(_trial_rows(3)[:2] + ["0.02,1,1,1," + cell]) + "\n")
        before = listing(tmp_path)
        refused(cli("identify", "--data", "data", cwd=tmp_path), "data/t.csv:3", "field limit (131072)")
    elif command == "plot":
        (tmp_path / "trace.csv").write_text("t_s,theta_deg\n0," + cell + "\n")
        before = listing(tmp_path)
        refused(cli("plot", "trace.csv", cwd=tmp_path), "trace.csv:2", "field limit")
    else:   # the plan reader the Pi's rig excite uses, through its virtual twin
        plan = _plan(tmp_path)
        f = plan / "trial_01.csv"
        lines = f.read_text().splitlines()
        lines[3] = lines[3] + "," + cell
        _rewrite(plan, f, ("\n".join(lines) + "\n").encode())
        before = listing(tmp_path)
        refused(cli("rig", "virtual", "--excite", "plan", "--out", "data", cwd=tmp_path), "trial_01.csv:4",
                "field limit")
    assert listing(tmp_path) == before


def _plan(tmp_path: Path, n_trials: int = 1) -> Path:
    from softseg.design.identification.excitation import write_plan

    return write_plan(tmp_path / "plan", kind="draft", n_trials=n_trials, duration_s=11.0, seed=3)


def _rewrite(plan: Path, trial: Path, data: bytes) -> None:
    """Replace a trial file's bytes and its SHA-256 in plan.toml (a consistent edit: the reader gets past it)."""
    old = hashlib.sha256(trial.read_bytes()).hexdigest()
    trial.write_bytes(data)
    toml = plan / "plan.toml"
    toml.write_text(toml.read_text().replace(old, hashlib.sha256(data).hexdigest()))


def _sweep_header() -> str:
    return json.dumps({"softseg_sweep": 1, "controller": "smc"})


@pytest.mark.parametrize("line, word", [
    ("[" * 200_000 + "]" * 200_000, "more than the 32 deep"),
    ('{"id": "random:0", "index": 0, "status": "ok", "k": 0.5, "d": 0.8, "alpha": 0.02, "metrics": {"np": '
     + "1" * 5001 + '}, "error": null, "wall_time_s": 1.0}', "5001 digits"),
], ids=["nested", "5001-digits"])
@pytest.mark.parametrize("command", ["--summary", "plot", "--repair"])
def test_broken_3_sweep_files_with_a_bomb_line_are_one_line_and_repair_moves_it(tmp_path, line, word, command):
    f = tmp_path / "s.jsonl"
    f.write_text(_sweep_header() + "\n" + line + "\n")
    if command == "--repair":
        r = cli("sweep", "--repair", f, cwd=tmp_path)
        assert r.returncode == 0 and "Traceback" not in r.stderr and word in r.stdout, (r.stdout, r.stderr)
        assert f.read_text() == _sweep_header() + "\n"                        # the documented repair route
        assert (tmp_path / "s.jsonl.rejected").read_text() == line + "\n"
        return
    argv = ("sweep", "--summary", f) if command == "--summary" else ("plot", f)
    refused(cli(*argv, cwd=tmp_path), "line 2 is not valid JSON", word, "--repair")
    assert listing(tmp_path) == {"s.jsonl"}


@pytest.mark.parametrize("what", ["scenario", "controller.toml", "rig.toml", "rig safe", "deploy"])
def test_broken_4_toml_nested_5000_deep_is_one_line(tmp_path, what):
    bomb = tmp_path / "bomb.toml"
    bomb.write_text("k = " + _nested(5000) + "\n")
    argv = {"scenario": ("cosim", "--controller", "smc", "--scenario", bomb, "--no-workspace"),
            "controller.toml": ("cosim", "--controller", "smc", "--scenario", "free", "--gains", bomb,
                                "--no-workspace"),
            "rig.toml": ("rig", "high", "--rig", bomb, "--no-realtime"),
            "rig safe": ("rig", "safe", "--rig", bomb),
            "deploy": ("deploy", "--gains", bomb, "--rig", bomb, "--dry-run", "--offline")}[what]
    before = listing(tmp_path)
    err = refused(cli(*argv, cwd=tmp_path), "bomb.toml", "nests arrays or tables more than the 32 deep")
    if what == "rig safe":   # the stop action still tries the power-down (no [i2c] tables: the default bus)
        assert "the bus cannot be opened" in err or "power-down" in err
    assert listing(tmp_path) == before


def test_rig_safe_powers_down_through_a_rig_toml_that_does_not_parse(tmp_path):
    """The [i2c] tables of a file that does not parse are read alone: the emulated DACs end in power-down."""
    from tests.support.hostile_rig import BusServer
    from tests.support.hostile_rig import rig_file as _rig_file

    bus = BusServer()
    try:
        rig = _rig_file(tmp_path, i2c={"virtual_bus": bus.address})
        rig.write_text(rig.read_text() + "\n[reference]\nbomb = " + _nested(5000) + "\n")
        err = refused(cli("rig", "safe", "--rig", rig, cwd=tmp_path), "more than the 32 deep",
                      "wrote the MCP4725 power-down")
        assert "nothing was written" not in err
        assert all(d.power_down == 0b01 and d.code == 0 for d in bus.bus.dacs.values())
    finally:
        bus.close()


@pytest.mark.parametrize("kind", ["binary", "symlink to /dev/zero", "FIFO"])
def test_broken_8_the_plan_reader_refuses_binary_devices_and_fifos(tmp_path, kind):
    plan = _plan(tmp_path)
    trial = plan / "trial_01.csv"
    if kind == "binary":   # with a matching SHA-256: past the hash check, into the parser
        _rewrite(plan, trial, bytes(range(256)) * 8)
        words = ("trial_01.csv:2: not UTF-8 text (byte 0x80)",)   # 0x0a is byte 10, 0x80 (not UTF-8) byte 128
    elif kind == "symlink to /dev/zero":
        trial.unlink()
        trial.symlink_to("/dev/zero")
        words = ("trial_01.csv: cannot read the trial file: a character device, not a regular file",)
    else:
        trial.unlink()
        os.mkfifo(trial)
        words = ("trial_01.csv: cannot read the trial file: a FIFO, not a regular file",)
    before = listing(tmp_path)
    refused(cli("rig", "virtual", "--excite", "plan", "--out", "data", cwd=tmp_path, timeout=120), *words)
    assert listing(tmp_path) == before


@pytest.mark.parametrize("case", ["excite.toml folder over the limit", "FIFO in a data folder",
                                  "plan trial over the limit", "plan longer than a lockstep run"])
def test_weak_5_data_and_plan_folders_are_bounded(tmp_path, case, monkeypatch):
    from softseg.design import identification
    from softseg.design.identification import load_trials

    data = tmp_path / "data"
    data.mkdir()
    if case == "excite.toml folder over the limit":   # the mechanism with a small bound, not a 207 MB file
        rows = ["t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg,state"] + [f"{i / 120:.5f},1,1,1,0.1,run" for i in range(2000)]
        (data / "trial_01.csv").write_text("\n".join(rows) + "\n")
        (data / "excite.toml").write_text('[[trial]]\nfile = "trial_01.csv"\nstatus = "complete"\n')
        size = (data / "trial_01.csv").stat().st_size
        monkeypatch.setattr(identification.trials, "MAX_TRIAL_BYTES", size - 1)
        with pytest.raises(SoftsegError, match=r"trial_01.csv: .* is more than the .* a trial file may have"):
            load_trials(data)
        return
    if case == "FIFO in a data folder":
        os.mkfifo(data / "trial_01.csv")
        refused(cli("identify", "--data", "data", cwd=tmp_path, timeout=120), "trial_01.csv", "a FIFO")
        assert listing(tmp_path) == {"data", "data/trial_01.csv"}
        return
    if case == "plan trial over the limit":
        from softseg.realtime import excite

        plan = _plan(tmp_path)
        trial = plan / "trial_01.csv"
        rows = trial.read_text().splitlines()
        monkeypatch.setattr(excite, "MAX_PLAN_SAMPLES", len(rows) - 2)
        with pytest.raises(SoftsegError, match=rf"trial_01.csv:{len(rows)}: more than the {len(rows) - 2} rows"):
            excite.read_plan_commands(plan)
        return
    # 2 trials of 3600 s and their rests are more than the 3600 s of one lockstep run: the plan is named
    from softseg.design.identification.excitation import write_plan

    write_plan(tmp_path / "long", kind="draft", n_trials=2, duration_s=1800.0, seed=1, sample_rate_hz=5.0)
    before = listing(tmp_path)
    refused(cli("rig", "virtual", "--excite", "long", "--out", "out", cwd=tmp_path), "long: the 2 trials chosen take",
            "more than the 3600 s of one lockstep run")
    assert listing(tmp_path) == before


def test_weak_9_sweep_records_must_be_the_headers_and_duplicates_are_on_neither_line(tmp_path):
    """A forged random:7 and a duplicate placed before the genuine record: refused, then moved by --repair."""
    from softseg.design.sweep import box_samples, read_sweep, repair_sweep
    from softseg.design.sweep.sampling import SweepSpec

    spec = SweepSpec.create("smc", "free", seed=5)
    header = spec.header("0" * 64)
    genuine = [dict(s.as_dict(), status="ok", metrics={"np": None, "mpo_deg": 0.1}, error=None, wall_time_s=1.0,
                    worker="w") for s in box_samples(8, seed=5, nominal=spec.nominal, bounds=spec.bounds)]
    forged = dict(genuine[7], k=genuine[7]["k"] * 1.5)                     # right id, wrong plant
    dup = dict(genuine[3], metrics={"np": None, "mpo_deg": 0.0})            # right plant, other result, first
    lines = [header, dup, *genuine[:7], forged]
    f = tmp_path / "s.jsonl"
    f.write_text("".join(json.dumps(x) + "\n" for x in lines))
    with pytest.raises(SoftsegError) as e:
        read_sweep(f)
    assert "line 2 is not a sample record (id 'random:3' is on lines 2 and 6)" in str(e.value), e.value
    r = repair_sweep(f)
    assert [n for n, _ in r.rejected] == [2, 6, 10]
    assert "is not the" in r.rejected[2][1] and "the header's seed and box give random:7" in r.rejected[2][1]
    kept = read_sweep(f)
    assert sorted(x["id"] for x in kept.records) == sorted(f"random:{i}" for i in (0, 1, 2, 4, 5, 6))
    assert kept.records[0]["k"] == genuine[0]["k"]          # the reference: box_samples' own draw


def test_weak_10_sweep_summary_of_dev_null_or_an_empty_file_is_refused(tmp_path):
    refused(cli("sweep", "--summary", "/dev/null", cwd=tmp_path), "/dev/null: cannot read the sweep file",
            "a character device")
    (tmp_path / "e.jsonl").write_bytes(b"")
    refused(cli("sweep", "--summary", "e.jsonl", cwd=tmp_path), "e.jsonl: no sweep header")


# ---------------------------------------------------------------------------------------------------- the fuzz test
LAB_FABRIC = (ROOT / "examples" / "lab_fabric.toml").read_bytes()
RIG = (ROOT / "examples" / "rig.toml").read_bytes()
SCENARIO = b"""name = "probe"
duration_s = 5.0
controller_rate_hz = 120.0
[reference]
peak_deg = 8.0
rate_deg_s = 2.0
[obstacle]
angle_deg = 4.0
remove_at_s = 3.0
[plant]
k = 0.5
reg_rate_psi_s = 20.0
[sensor]
noise_deg = 0.01
"""
GAINS = b"controller_rate_hz = 120.0\n[smc]\nlambda_s = 4.0\n[smcwndos]\nk_sf = 500.0\nobserver_input = \"applied\"\n" \
        b"[modes]\ne_th_deg = 0.3\n[bounds]\ndelta_k = 0.4\n[design]\nparams_sha256 = \"x\"\n"
PARAMS = b"k = 0.5\nd = 0.8\nalpha = 0.02\ndelta_k = 0.1\ndelta_d = 0.1\ndelta_alpha = 0.001\n[model]\nL = 0.22\n" \
         b"[fit]\nn_trials = 2\n[[trial]]\nname = \"a\"\nk = 0.5\n"
BOX = b"[box]\nk = 0.5\ndelta_k = 0.1\ndelta_d_pct = 10.0\ndelta_alpha = 0.001\ntau_m_nm = 0.05\nprovenance = \"x\"\n"
SPEC = b"phase_margin_deg = 45.0\nangles_deg = [5.0, 10.0]\nn_samples = 4\nseed = 1\nmax_verified = 2\n"
TRIAL = ("\n".join(_trial_rows(1200)) + "\n").encode()
RIG_TRIAL = ("t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg,state\n"
             + "".join(f"{i / 120:.5f},1,1,{1 + (i % 9) * 0.2:.1f},{(i % 9) * 0.1:.2f},{'run' if i % 50 else 'hold'}\n"
                       for i in range(1500))).encode()
EXCITE = b'plan = "p"\n[[trial]]\nindex = 1\nfile = "trial_01.csv"\nstatus = "complete"\n'
SYNTHETIC = b"noise_deg = 0.01\nprovenance = \"x\"\n[truth]\nk = 0.6\n"
TRACE = b"t_s,theta_ref_deg,theta_deg,p_1_psi,p_2_psi,p_3_psi,delta_hat,mode\n" + b"".join(
    f"{i / 10},{i},{i - 0.1},1,1,{i},0,normal\n".encode() for i in range(30))
METRICS = json.dumps({"rmse_deg": 0.1, "np": None, "mpo_deg": 0.02, "status": "ok", "provenance": {
    "scenario": {"obstacle": {"angle_deg": 10.0, "remove_at_s": 22.0}}, "plant": {"p_max_psi": 25.0}}}).encode()
STATUS = b'{"state": "run", "timing": {"jitter_us_p99": NaN}, "link": {"accepted": 3}}'
TELEMETRY = b"t_s,p_1_psi,state\n0.0,1.0,run\n0.01,1.1,run\n0.02,1."


def _sweep_file() -> bytes:
    from softseg.design.sweep import box_samples
    from softseg.design.sweep.sampling import SweepSpec

    spec = SweepSpec.create("smc", "free", seed=2)
    recs = [dict(s.as_dict(), status="ok", metrics={"np": 0.5, "mpo_deg": 0.1}, error=None, wall_time_s=1.0)
            for s in box_samples(3, seed=2, nominal=spec.nominal, bounds=spec.bounds, corners=True)[:5]]
    return "".join(json.dumps(x) + "\n" for x in [spec.header("0" * 64), *recs]).encode()


def _plan_dir(tmp: Path) -> Path:
    from softseg.design.identification.excitation import write_plan

    return write_plan(tmp / "plan", kind="draft", n_trials=1, duration_s=11.0, seed=1)


def _read_rig_plan_csv(path: Path) -> None:
    """The rig's plan reader on ``path`` as trial_01.csv of a plan whose plan.toml records its hash."""
    from softseg.realtime.excite import read_plan_commands

    plan = _FIXED["plan"]
    trial = plan / "trial_01.csv"
    data = path.read_bytes()
    toml = (plan / "plan.toml").read_text()
    old = hashlib.sha256(trial.read_bytes()).hexdigest()
    trial.write_bytes(data)
    (plan / "plan.toml").write_text(toml.replace(old, hashlib.sha256(data).hexdigest()))
    read_plan_commands(plan)


def _in_folder(name: str, call):
    """A reader of a folder whose file ``name`` is the fuzzed bytes (the other files valid)."""
    def read(path: Path):
        folder = path.parent / f"{name}.d"
        folder.mkdir(exist_ok=True)
        for f in folder.iterdir():
            f.unlink()
        (folder / name).write_bytes(path.read_bytes())
        (folder / "trial_01.csv").write_bytes(RIG_TRIAL if name == "excite.toml" else TRIAL)
        return call(folder)
    return read


def _readers():
    from softseg.design.identification import load_trials, read_rig_trial
    from softseg.design.identification.excitation import load_plan
    from softseg.design.plotting import read_trace_csv
    from softseg.design.simulation.scenario import load_plant_file, load_scenario
    from softseg.design.sweep import read_sweep, repair_sweep, summarize
    from softseg.design.sweep.envelope import load_envelope
    from softseg.design.tuning.box import load_box
    from softseg.design.tuning.gains import load_spec
    from softseg.realtime.gains import load_gains
    from softseg.realtime.highlevel import reference_from_toml
    from softseg.realtime.params import load_params
    from softseg.realtime.reference import read_points_csv
    from softseg.realtime.rigconfig import load_rig_config
    from softseg.realtime.status import read_status
    from softseg.realtime.telemetry import read_telemetry
    from softseg.reports.plot import plot_file

    def plan_toml(path: Path):
        plan = _FIXED["plan"]
        (plan / "plan.toml").write_bytes(path.read_bytes())
        try:
            return load_plan(plan)
        finally:
            (plan / "plan.toml").write_bytes(_FIXED["plan.toml"])

    def rig_plan_toml(path: Path):
        from softseg.realtime.excite import read_plan_commands

        plan = _FIXED["plan"]
        (plan / "plan.toml").write_bytes(path.read_bytes())
        try:
            return read_plan_commands(plan)
        finally:
            (plan / "plan.toml").write_bytes(_FIXED["plan.toml"])

    return {
        "scenario": ("s.toml", SCENARIO, load_scenario),
        "plant file": ("p.toml", LAB_FABRIC, load_plant_file),
        "high-level scenario": ("s.toml", SCENARIO, reference_from_toml),
        "controller.toml": ("controller.toml", GAINS, load_gains),
        "params.toml": ("params.toml", PARAMS, load_params),
        "box file": ("box.toml", BOX, load_box),
        "spec": ("spec.toml", SPEC, load_spec),
        "rig.toml": ("rig.toml", RIG, load_rig_config),
        "plan.toml": ("plan.toml", None, plan_toml),
        "rig plan.toml": ("plan.toml", None, rig_plan_toml),
        "rig plan trial": ("t.csv", None, _read_rig_plan_csv),
        "trial CSV": ("trial.csv", TRIAL, load_trials),
        "rig trial CSV": ("trial.csv", RIG_TRIAL, read_rig_trial),
        "excite.toml": ("excite.toml", EXCITE, _in_folder("excite.toml", load_trials)),
        "synthetic.toml": ("synthetic.toml", SYNTHETIC, _in_folder("synthetic.toml", load_trials)),
        "trace.csv": ("trace.csv", TRACE, read_trace_csv),
        "metrics.json (plot)": ("metrics.json", METRICS, plot_file),
        "metrics.json": ("metrics.json", METRICS, lambda p: read_json(p, "metrics.json")),
        "sweep file": ("s.jsonl", None, read_sweep),
        "sweep summary": ("s.jsonl", None, summarize),
        "sweep repair": ("s.jsonl", None, repair_sweep),
        "status file": ("low.json", STATUS, read_status),
        "reference CSV": ("ref.csv", b"t_s,theta_deg\n0,0\n5,10\n20,10\n30,0\n",
                          lambda p: read_points_csv(p, "[reference] csv")),
        "envelope.toml": ("envelope.toml", b"[free_rate]\ncases = [[1.0, 20.0]]\n[plate_angle]\nangle_deg = [4.0]\n",
                          load_envelope),
        "telemetry": ("low.csv", TELEMETRY, read_telemetry),
    }


_FIXED: dict = {}
HOSTILE = [b"nan", b"inf", b"1e400", b"-1e308", b"99999999999999999999999", b"1" * 5001, b"[" * 60, b"{" * 60,
           b"\xff\xfe", b"\x00", b'"', b"'''", b"\n[plant]\n", b"\n[[trial]]\n", b"= =", b"true", b'"x"', b"[]",
           b"{}", b"\r", b",,,,", b"\n#", b"1e-300", b"0", b"-1"]


def _fuzz_strategy(seed: bytes):
    from hypothesis import strategies as st

    def mutate(draw_args):
        pos, cut, insert = draw_args
        pos = pos % (len(seed) + 1)
        return seed[:pos] + insert + seed[pos + cut:]

    edits = st.tuples(st.integers(0, 10_000), st.integers(0, 40),
                      st.one_of(st.sampled_from(HOSTILE), st.binary(max_size=12))).map(mutate)
    return st.one_of(st.binary(max_size=300), edits, edits.flatmap(
        lambda once: st.tuples(st.integers(0, 10_000), st.sampled_from(HOSTILE)).map(
            lambda a: once[:a[0] % (len(once) + 1)] + a[1] + once[a[0] % (len(once) + 1):])))


@pytest.fixture(scope="module")
def fixed_plan(tmp_path_factory):
    """A valid plan folder the plan readers' fuzzing edits one file of (and restores)."""
    _FIXED["plan"] = _plan_dir(tmp_path_factory.mktemp("fixed"))
    _FIXED["plan.toml"] = (_FIXED["plan"] / "plan.toml").read_bytes()
    _FIXED["trial"] = (_FIXED["plan"] / "trial_01.csv").read_bytes()
    return _FIXED["plan"]


@pytest.mark.parametrize("reader", list(_readers()))
def test_every_file_reader_gives_a_result_or_one_line_for_any_bytes(reader, tmp_path, fixed_plan):
    """The fuzz test: any bytes give a result or a one-line SoftsegError naming the file; never another exception."""
    from hypothesis import HealthCheck, given, settings

    name, seed, call = _readers()[reader]
    plan = fixed_plan
    if seed is None:
        seed = {"plan.toml": _FIXED["plan.toml"], "t.csv": _FIXED["trial"]}.get(name) or _sweep_file()
    target = tmp_path / name

    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(_fuzz_strategy(seed))
    def check(data):
        target.write_bytes(data)
        try:
            call(target)
        except SoftsegError as e:
            msg = str(e)
            assert "\n" not in msg and msg.strip(), (reader, msg)
            assert name in msg or "plan" in msg or "trial_01.csv" in msg, (reader, msg)
        finally:   # the rig plan reader rewrote the fixed plan's trial: restore it for the next example
            if reader == "rig plan trial":
                (plan / "trial_01.csv").write_bytes(_FIXED["trial"])
                (plan / "plan.toml").write_bytes(_FIXED["plan.toml"])

    check()


def test_default_out_is_under_the_working_directory(tmp_path, monkeypatch):
    from softseg.files import OUT_ROOT, default_out

    monkeypatch.chdir(tmp_path)
    assert default_out("rig", "object") == tmp_path / "softseg-out" / "rig" / "object" and OUT_ROOT == "softseg-out"
    assert default_out() == tmp_path / "softseg-out"


def test_the_output_root_is_spelled_once():
    # softseg.files.OUT_ROOT; the shells (cli, api) are switched to default_out by their own change
    src = Path(__file__).resolve().parents[1] / "src" / "softseg"
    spelled = sorted(str(p.relative_to(src)) for p in src.rglob("*.py") if '"softseg-out"' in p.read_text())
    assert set(spelled) <= {"files.py", "cli.py", "api.py"}, spelled
