"""Hostile input to what deploy writes and runs: systemd units and the ssh command line.

The references are independent of the code under test: the unit text as systemd's documentation (and, when
installed, ``systemd-analyze verify``) reads it, and the argument vectors ssh is given.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from softseg.deploy.units import systemd_exec, unit_text
from softseg.errors import SoftsegError
from softseg.realtime import supervise
from softseg.realtime.rigconfig import load_rig_config, rig_config_toml
from tests.support.hostile_rig import base_rig as _base
from tests.support.hostile_rig import cfg as _cfg
from tests.support.hostile_rig import rig_toml_text as _toml

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"

# ---- systemd unit injection ------------------------------------------------------------------------

INJECTION = 'x)\n[Service]\nExecStartPre=/bin/sh -c "touch /tmp/softseg-pwned"\n#'


@pytest.mark.parametrize("text", [INJECTION, "a\rb", "a\x00b", "a\u2028b", "tab\there", "del\x7f"])
def test_control_characters_in_any_rig_toml_string_are_refused(text):
    for table, key in [("", "name"), ("high", "host"), ("deploy", "high_root"), ("telemetry", "low"),
                       ("deploy", "python"), ("controller", "name")]:
        with pytest.raises(SoftsegError) as e:
            _cfg(**({key: text} if not table else {table: {key: text}}))
        msg = str(e.value)
        assert "\n" not in msg and (key if not table else f"{table}.{key}") in msg


def test_injected_name_never_reaches_a_unit_and_unit_text_refuses_it_too(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(_toml(_base()).replace('name = "test rig"', 'name = "x)\\n[Service]\\nExecStartPre=/bin/sh"'))
    with pytest.raises(SoftsegError, match="name .*control character U\\+000A"):
        load_rig_config(p)
    cfg = _cfg()
    cfg.name = INJECTION                         # a RigConfig made some other way: unit_text checks again
    with pytest.raises(SoftsegError, match="control character"):
        unit_text("low", "/opt/softseg", cfg)


ROOT_WITH_SPACES = "/opt/soft seg/100% rig"


def _unit_lines(text: str) -> list[str]:
    return [ln for ln in text.split("\n") if ln and not ln.startswith("#")]


def test_units_quote_spaces_and_percent_and_the_supervisor_reads_them_as_written(tmp_path):
    """Reference: systemd.service(5) -- quotes removed, ``%%`` is ``%``, ``$$`` is ``$``; argv by hand."""
    cfg = _cfg(name="50% rig; $HOME (lab)")
    for role in ("low", "high"):
        text = unit_text(role, ROOT_WITH_SPACES, cfg)
        lines = _unit_lines(text)
        # the structure is fixed: two sections, no key twice, every line Key=value
        assert [ln for ln in lines if ln.startswith("[")] == ["[Unit]", "[Service]", "[Install]"]
        keys = [ln.split("=", 1)[0] for ln in lines if not ln.startswith("[")]
        assert len(keys) == len(set(keys)) and "ExecStartPre" not in keys
        assert f"Description=softseg {role} level (50%% rig; $HOME (lab))" in lines
        assert "WorkingDirectory=/opt/soft seg/100%% rig" in lines
        path = tmp_path / f"softseg-{role}.service"
        path.write_text(text)
        u = supervise.parse_unit(path)
        cur = f"{ROOT_WITH_SPACES}/current"
        want = [f"{cur}/venv/bin/softseg", "rig", role, "--rig", f"{cur}/rig.toml"]
        if role == "low":
            want += ["--status", f"{ROOT_WITH_SPACES}/state/low.json"]
            assert u.exec_stop_post == [[f"{cur}/venv/bin/softseg", "rig", "safe", "--rig", f"{cur}/rig.toml"]]
        else:
            want += ["--gains", f"{cur}/controller.toml", "--status", f"{ROOT_WITH_SPACES}/state/high.json"]
        assert u.exec_start == want
        assert u.working_directory == ROOT_WITH_SPACES


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_itself_reads_the_executable_path_we_wrote(tmp_path):
    """Reference: systemd's own parser (``systemd-analyze verify`` names the executable it would run)."""
    cfg = _cfg()
    path = tmp_path / "softseg-low.service"
    path.write_text(unit_text("low", ROOT_WITH_SPACES, cfg))
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", str(path)], capture_output=True, text=True,
                       timeout=60)
    out = r.stdout + r.stderr
    exe = f"{ROOT_WITH_SPACES}/current/venv/bin/softseg"
    assert f"Command {exe} is not executable" in out, out
    assert "special characters" not in out and "Unbalanced" not in out and "escape" not in out


@pytest.mark.parametrize("value, argv", [
    # systemd.service(5) "Command lines": quotes are removed, C escapes resolved, %% and $$ unescaped
    ('/bin/echo "one two" \'three\' a\\sb %%x $$y', ["/bin/echo", "one two", "three", "a b", "%x", "$y"]),
    ('-/bin/x "a\\"b" "c\\\\d" \\x41\\101', ["/bin/x", 'a"b', "c\\d", "AA"]),
    ('/opt/a"b c"d e', ["/opt/ab cd", "e"]),       # quotes may close inside a word (as systemd 252 reads it)
    ("/bin/x \\;", ["/bin/x", ";"]),                 # "\;" is a literal ";"
])
def test_split_exec_reads_systemd_command_lines(value, argv):
    assert supervise.split_exec(value) == argv


@pytest.mark.parametrize("value, word", [
    ("/bin/x ; /bin/y", "more than one command"),
    ("/bin/x %n", "specifier %n"),
    ("/bin/x $HOME", "variable"),
    ('/bin/x "open', "unbalanced"),
    ("/bin/x \\q", "escape"),
])
def test_split_exec_refuses_what_it_would_read_differently_from_systemd(value, word):
    with pytest.raises(ValueError, match=word):
        supervise.split_exec(value)


def test_unit_lines_end_where_systemd_ends_them(tmp_path):
    """Reference: systemd ends a line at LF, CR or NUL (``systemd-analyze verify`` shows the same)."""
    u = tmp_path / "x.service"
    u.write_bytes(b"[Service]\rExecStart=/bin/true a\\\n  b\0Restart=always\n")
    unit = supervise.parse_unit(u)
    assert unit.exec_start == ["/bin/true", "a", "b"] and unit.restart == "always"


def test_systemd_exec_round_trips_hostile_arguments():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    printable = st.text(st.characters(blacklist_categories=("Cc", "Zl", "Zp", "Cs")), max_size=20)

    @settings(max_examples=300, deadline=None)
    @given(st.lists(printable, max_size=6), st.text(alphabet="abc /%$;_", max_size=12))
    def check(args, exe_tail):
        exe = "/opt/" + exe_tail.replace("/", "_")
        assert supervise.split_exec(systemd_exec([exe, *args])) == [exe, *args]

    check()


# ---- deploy arguments -----------------------------------------------------------------------------

@pytest.mark.parametrize("key, value", [
    ("high_ssh_host", "-oProxyCommand=touch /tmp/softseg-pwned"), ("low_ssh_host", "-p1"),
    ("user", "-oProxyCommand=x"), ("user", "root@evil"), ("high_ssh_host", "host name"),
])
def test_ssh_options_as_host_or_user_are_refused(key, value):
    with pytest.raises(SoftsegError) as e:
        _cfg(deploy={key: value})
    assert f"deploy.{key}" in str(e.value) and "\n" not in str(e.value)


def test_a_host_address_starting_with_dash_is_refused_and_ssh_gets_double_dash(monkeypatch):
    from softseg.deploy import remote

    with pytest.raises(SoftsegError, match="must not start with '-'"):
        remote.Host("high", "-oProxyCommand=x", "/opt/softseg")
    with pytest.raises(SoftsegError, match="not a host"):
        _cfg(high={"host": "-oProxyCommand=x"})
    seen = []

    def fake_run(cmd, **kw):
        seen.append(cmd)
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(remote.subprocess, "run", fake_run)
    h = remote.Host("high", "pi-high.local", "/opt/softseg", user="pi")
    remote.Remote(h, remote.DeployLog(None)).sh("true")
    cmd = seen[0]
    assert cmd[0] == "ssh" and cmd[cmd.index("--") + 1] == "pi@pi-high.local"


def test_rewritten_rig_toml_is_valid_toml_for_every_accepted_name():
    import tomllib

    for name in ['quote " and \\ back', "tab-free ünïcode ✓", "50% $HOME"]:
        cfg = _cfg(name=name)
        assert tomllib.loads(rig_config_toml(cfg))["name"] == name
    with pytest.raises(SoftsegError, match="U\\+000D"):
        _cfg(name="a\rb")


