"""The command line's one grammar (README, "The command line"): help, old spellings, exit codes, "used" lines.

Every subcommand's --help has a paragraph and an example that parses with the new grammar (and no warning);
each old spelling parses to the same options as its new one and prints exactly one deprecation line; the
exit status is 0 on success, 1 when a check fails and 2 on bad input or usage.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shlex
from pathlib import Path

import pytest

from softseg import cli
from softseg.workflows import rig, workspace

README = Path(__file__).resolve().parents[2] / "README.md"


def _leaves(parser: argparse.ArgumentParser, path=()):
    """(path, parser) of every command and subcommand."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]  # noqa: SLF001 (argparse's)
    if path:
        yield path, parser
    for action in subs:
        for name, p in action.choices.items():
            yield from _leaves(p, (*path, name))


COMMANDS = [path for path, _ in _leaves(cli.build_parser())]


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    cli._warned.clear()   # noqa: SLF001 (the module's own once-per-process record, reset per call)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as exc:   # argparse: --help (0) and usage errors (2)
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def _parse(argv):
    err = io.StringIO()
    cli._warned.clear()   # noqa: SLF001
    with contextlib.redirect_stderr(err):
        ns = cli.build_parser().parse_args(argv)
    return {k: v for k, v in vars(ns).items() if k != "func"}, err.getvalue()


def test_every_command_is_listed():
    # guards the parametrisation below: a new subcommand is covered automatically, a lost one is seen
    assert {("fmu", "build"), ("fmu", "check"), ("fmu", "generate"), ("identify",), ("design",), ("cosim",),
            ("free-response",), ("report",), ("sweep",), ("plot",), ("rig", "low"), ("rig", "high"),
            ("rig", "safe"), ("rig", "status"), ("rig", "keygen"), ("rig", "excite"), ("rig", "virtual"),
            ("deploy",)} <= set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_help_has_a_description_and_an_example_in_the_new_grammar(command):
    code, out, err = _run([*command, "--help"])
    assert code == 0 and not err
    head, _, example = out.partition("\nexample:\n")
    usage_end = head.index("\n\n")
    paragraph = head[usage_end:].strip().split("\n\n")[0]
    assert len(paragraph.split()) >= 15 and paragraph.rstrip().endswith("."), paragraph
    line = example.strip().splitlines()[0].split("#")[0]
    assert line.startswith("softseg " + " ".join(command)), line
    if command != ("rig",) and command != ("fmu",):
        parsed, warned = _parse(shlex.split(line)[1:])   # the example is valid and uses no old spelling
        assert not warned, warned
    # every option has a help text (rig virtual --controller had none)
    options = [a for a in cli.build_parser()._actions]  # noqa: SLF001
    assert options
    parser = dict(_leaves(cli.build_parser()))[command]
    for action in parser._actions:  # noqa: SLF001
        if action.option_strings and action.help != argparse.SUPPRESS:
            assert action.help, (command, action.option_strings)


OLD_NEW = [   # old argv, new argv, the old flags (one warning line each)
    (["rig", "low", "--config", "r.toml"], ["rig", "low", "--rig", "r.toml"], ["--config"]),
    (["rig", "safe", "--config", "r.toml"], ["rig", "safe", "--rig", "r.toml"], ["--config"]),
    (["rig", "excite", "--plan", "p", "--config", "r.toml"], ["rig", "excite", "--plan", "p", "--rig", "r.toml"],
     ["--config"]),
    (["rig", "high", "--config", "r.toml", "--controller-file", "c.toml", "--duration", "5"],
     ["rig", "high", "--rig", "r.toml", "--gains", "c.toml", "--duration-s", "5"],
     ["--config", "--controller-file", "--duration"]),
    (["rig", "virtual", "--scenario", "object", "--duration", "3"],
     ["rig", "virtual", "--scenario", "object", "--duration-s", "3"], ["--duration"]),
    (["fmu", "build", "--force"], ["fmu", "build", "--overwrite"], ["--force"]),
    (["fmu", "check", "x.fmu", "--run-seconds", "1"], ["fmu", "check", "x.fmu", "--duration-s", "1"],
     ["--run-seconds"]),
    (["free-response", "--stop-time-s", "2"], ["free-response", "--duration-s", "2"], ["--stop-time-s"]),
    (["sweep", "--controller", "smc", "--scenario", "free", "--serial"],
     ["sweep", "--controller", "smc", "--scenario", "free", "--workers", "0"], ["--serial"]),
    (["deploy", "--controller", "c.toml", "--rig", "r.toml"], ["deploy", "--gains", "c.toml", "--rig", "r.toml"],
     ["--controller"]),
]


@pytest.mark.parametrize("old, new, flags", OLD_NEW, ids=[" ".join(o) for o, _, _ in OLD_NEW])
def test_old_spellings_parse_as_the_new_ones_and_warn_once(old, new, flags):
    got, warned = _parse(old)
    want, quiet = _parse(new)
    assert got == want and not quiet
    lines = warned.strip().splitlines()
    assert len(lines) == len(flags), warned
    for flag, line in zip(flags, lines):
        assert line.startswith(f"softseg: warning: {flag} is deprecated") and "use --" in line, line


def test_an_old_spelling_runs_and_warns_on_stderr(tmp_path):
    # run for real: the deprecated --config still reaches rig safe's own check of the file (exit 2, one error line)
    code, out, err = _run(["rig", "safe", "--config", str(tmp_path / "missing.toml")])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 2
    assert "--config is deprecated" in lines[0] and "use --rig" in lines[0]
    assert lines[1].startswith("softseg: error:") and "missing.toml" in lines[1]


def test_out_file_and_the_old_out_file(tmp_path):
    class A:
        out, out_file = None, str(tmp_path / "x.toml")

    assert workspace.out_file(A.out, A.out_file, ".toml", "params.toml") == tmp_path / "x.toml"
    A.out, A.out_file = str(tmp_path / "dir"), None
    assert workspace.out_file(A.out, A.out_file, ".toml", "params.toml") == tmp_path / "dir" / "params.toml"
    err = io.StringIO()
    cli._warned.clear()   # noqa: SLF001
    A.out = str(tmp_path / "old.toml")
    with contextlib.redirect_stderr(err):
        assert workspace.out_file(A.out, A.out_file, ".toml", "params.toml") == tmp_path / "old.toml"
    assert "--out-file old.toml" in err.getvalue() and "deprecated" in err.getvalue()
    A.out_file = str(tmp_path / "y.toml")
    with pytest.raises(cli.SoftsegError, match="not both"):
        workspace.out_file(A.out, A.out_file, ".toml", "params.toml")


def test_exit_codes_0_1_2(tmp_path, fmu2, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # 2: usage (argparse) and bad input (SoftsegError), each one line on stderr
    code, _, err = _run(["cosim", "--controller", "pid"])
    assert code == 2 and "invalid choice" in err
    code, _, err = _run(["cosim", "--controller", "smc", "--scenario", str(tmp_path / "none.toml"), "--fmu",
                         str(fmu2)])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "none.toml" in err
    # 1: a failed check -- a spec no gains can meet (nothing is written)
    (tmp_path / "spec.toml").write_text("gain_margin_db = 80.0\n")
    code, out, err = _run(["design", "--spec", "spec.toml", "--fmu", str(fmu2), "--no-verify"])
    assert code == 1 and "no gains meet the spec" in err and not (tmp_path / "softseg-out").exists()
    # 0: success
    code, out, err = _run(["fmu", "check", str(fmu2), "--duration-s", "0.2"])
    assert code == 0 and "result: OK" in out and not err


def test_fmu_check_has_a_default_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(["fmu", "check"])
    assert code == 2 and str(Path("softseg-out") / "softseg_segment.fmu") in out + err


def test_the_readme_table_uses_the_grammar():
    text = README.read_text()
    table = text[text.index("| command | what it does |"):text.index("The old spellings work")]
    for old in ("--config", "--controller-file", "--run-seconds", "--stop-time-s", "--serial", "--force",
                "--duration ", "--out report.pdf", "--out params.toml", "--out sweep.jsonl"):
        assert old not in table, old
    for path in COMMANDS:
        if path not in (("fmu",), ("rig",)):
            assert f"`softseg {' '.join(path)}" in table, path


# --------------------------------------------------------------------------- what was used; the workspace
def _sha12(path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def test_cosim_picks_up_the_workspace_and_says_so(tmp_path, fmu2, monkeypatch):
    import json

    from softseg.realtime.gains import gains_hash, load_gains

    monkeypatch.chdir(tmp_path)
    ws = tmp_path / "softseg-out"
    ws.mkdir()
    (ws / "controller.toml").write_text("[smc]\nlambda_s = 3.0\nepsilon = 20.0\n")
    code, out, err = _run(["cosim", "--controller", "smc", "--scenario", "free", "--fmu", str(fmu2),
                           "--out", "run"])
    assert code == 0, err
    first = out.splitlines()[:2]
    assert first[0] == "plant: the documented plant (docs/model.md)"
    assert first[1].startswith(f"gains: {Path('softseg-out') / 'controller.toml'} (sha256 "
                               f"{_sha12(ws / 'controller.toml')}) (from the workspace")
    used = json.loads((tmp_path / "run" / "metrics.json").read_text())["provenance"]["gains_sha256"]
    assert used == gains_hash(load_gains(ws / "controller.toml"))    # the run really used the file
    code, out, err = _run(["cosim", "--controller", "smc", "--scenario", "free", "--fmu", str(fmu2),
                           "--out", "run2", "--no-workspace"])
    assert code == 0 and out.splitlines()[1] == "gains: the documented hand-tuned gains (docs/controllers.md)"
    used = json.loads((tmp_path / "run2" / "metrics.json").read_text())["provenance"]["gains_sha256"]
    assert used == gains_hash(load_gains(None))


def test_report_goes_to_its_own_folder_and_never_over_a_designed_controller(tmp_path, monkeypatch):
    from softseg.reports import report

    monkeypatch.chdir(tmp_path)
    seen = []
    monkeypatch.setattr(report, "build_report", lambda pdf, **kw: seen.append(Path(pdf)) or (_ for _ in ()).throw(
        cli.SoftsegError("stop")))
    assert _run(["report", "--quick"])[0] == 2
    assert seen == [tmp_path / "softseg-out" / "report" / "report.pdf"]
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    ws = tmp_path / "softseg-out"
    ws.mkdir(exist_ok=True)
    designed = "[smc]\nlambda_s = 3.0\n"
    (ws / "controller.toml").write_text(designed)
    code, out, err = _run(["report", "--quick", "--out-file", str(ws / "report.pdf")])
    assert code == 2 and "controller.toml" in err and "its own folder" in err
    assert (ws / "controller.toml").read_text() == designed and not (ws / "report.pdf").exists()


def test_a_run_that_ends_before_the_plate_says_why_the_contact_metrics_are_missing(capsys):
    rig.contact_note("object", {"contact_onset_s": None}, 5.0)
    out = capsys.readouterr().out
    assert "never touched" in out and "5 s run" in out and "'-'" in out
    rig.contact_note("object", {"contact_onset_s": 12.0}, None)
    rig.contact_note("free", {"contact_onset_s": None}, 5.0)   # no plate: nothing to say
    assert capsys.readouterr().out == ""


def test_softseg_plot_draws_each_kind_of_file(tmp_path, fmu2, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _run(["cosim", "--controller", "smcwndos", "--scenario", "object", "--fmu", str(fmu2), "--out",
                 "run"])[0] == 0
    code, out, err = _run(["plot", "run/trace.csv"])
    assert code == 0 and (tmp_path / "run" / "trace.png").stat().st_size > 10_000, err
    code, out, err = _run(["plot", "run/metrics.json", "--out-file", "m.png"])
    assert code == 0 and (tmp_path / "m.png").is_file()
    (tmp_path / "x.txt").write_text("nothing")
    code, out, err = _run(["plot", "x.txt"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "x.txt" in err


def test_identify_plan_names_the_flag_that_replaces_a_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["identify", "--plan", "plan", "--trials", "1", "--duration-s", "20"]
    assert _run(argv)[0] == 0
    code, out, err = _run(argv)
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert _run([*argv, "--overwrite"])[0] == 0


def test_the_old_spellings_are_one_table_with_their_removal_version():
    from softseg import __version__

    def version(text):
        return tuple(int(x) for x in text.split("."))

    assert all(version(removed) > version(__version__) for _, removed in workspace.DEPRECATED.values())
    assert {old for _, old in workspace.DEPRECATED} - {"--out FILE"} == {f for _, _, fl in OLD_NEW for f in fl}


def test_accel_status_prints_what_is_in_use():
    import json

    code, out, err = _run(["accel", "status"])
    assert code == 0 and not err and set(json.loads(out)["modules"])


def test_the_command_line_is_parsing_and_one_call_per_command():
    source = Path(cli.__file__).read_text()
    assert len(source.splitlines()) < 450 and "print(" not in source.replace('print(f"softseg: error:', "")
