"""The high level's exit status and what the service managers make of it.

``softseg rig high`` exited 0 whatever its counters said.  Decision: 0 when it controlled the arm to the end,
3 (``EXIT_SAFE``) when it went to, or never left, the safe state; the high unit lists 3 in
``SuccessExitStatus=`` so that systemd (and softseg's supervisor, which reads the same unit) does not restart an
experiment that ended safe.  And deploy resets a failed unit before starting it under either manager (the
rollback after a crash loop).  References: the counters by hand, the unit text as systemd reads it, the
supervisor's own state file after a real child process exited.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from softseg import cli
from softseg.realtime import supervise
from softseg.realtime.highlevel import EXIT_SAFE, run_outcome

ROOT = Path(__file__).resolve().parents[2]
COUNTS = {"frames": 6000, "invalid": 0, "sent": 6000, "hold": 0, "safe": 0, "nonfinite": 0}


@pytest.mark.parametrize("counts, end, code", [
    ({}, "run", 0), ({"hold": 5}, "hold", 0),
    ({"safe": 1}, "run", EXIT_SAFE),                  # went safe and came back: the experiment was interrupted
    ({"safe": 12}, "safe", EXIT_SAFE), ({"nonfinite": 1}, "safe", EXIT_SAFE),
    ({"frames": 0, "sent": 0}, "wait", EXIT_SAFE),    # never a valid frame
])
def test_the_exit_status_of_a_run_by_hand(counts, end, code):
    got, why = run_outcome({"counts": {**COUNTS, **counts}, "state_at_end": end})
    assert got == code and (why == "") == (code == 0)
    if end == "wait":
        assert "never controlled" in why


def test_rig_high_exits_3_with_one_line_when_the_run_ended_safe(tmp_path, capsys, monkeypatch):
    from softseg.realtime import highlevel

    stats = {"counts": {**COUNTS, "safe": 40}, "state_at_end": "safe", "final_state": "safe"}
    monkeypatch.setattr(highlevel, "run_high", lambda *a, **k: stats)
    rc = cli.main(["rig", "high", "--rig", str(ROOT / "examples" / "rig.toml"), "--no-realtime"])
    err = capsys.readouterr().err.strip()
    assert rc == EXIT_SAFE == 3 and len(err.splitlines()) == 1 and "went to the safe state: 40 safe commands" in err
    monkeypatch.setattr(highlevel, "run_high", lambda *a, **k: {**stats, "counts": COUNTS, "state_at_end": "run"})
    assert cli.main(["rig", "high", "--rig", str(ROOT / "examples" / "rig.toml"), "--no-realtime"]) == 0


def test_the_high_unit_does_not_restart_a_run_that_ended_safe():
    from softseg.deploy.units import unit_text
    from softseg.realtime.rigconfig import load_rig_config

    cfg = load_rig_config(ROOT / "examples" / "rig.toml")
    high, low = unit_text("high", "/opt/softseg", cfg), unit_text("low", "/opt/softseg", cfg)
    assert "SuccessExitStatus=3" in high.splitlines() and "Restart=on-failure" in high.splitlines()
    assert "SuccessExitStatus" not in low


def _unit(tmp_path: Path, name: str, code: int) -> Path:
    u = tmp_path / f"{name}.service"
    u.write_text(textwrap.dedent(f"""\
        [Unit]
        StartLimitIntervalSec=30
        StartLimitBurst=2
        [Service]
        ExecStart={sys.executable} -c "raise SystemExit({code})"
        Restart=on-failure
        RestartSec=0.1
        SuccessExitStatus=3
        """))
    return u


@pytest.mark.parametrize("code, state, result, restarts", [(3, "inactive", "success", 0),
                                                            (1, "failed", "start-limit-hit", 2)])
def test_the_supervisor_honours_success_exit_status(tmp_path, code, state, result, restarts):
    unit = _unit(tmp_path, f"t{code}", code)
    (tmp_path / "state").mkdir()
    assert supervise.parse_unit(unit).success_exit_status == frozenset({3})
    assert supervise.supervise(unit, tmp_path / "state") == (0 if code == 3 else 1)   # runs to its end here
    st = supervise.status(f"t{code}", tmp_path / "state")
    assert (st["state"], st["result"], st["restarts"], st["last_exit"]) == (state, result, restarts, {"code": code})


def test_success_exit_status_other_than_exit_codes_is_refused(tmp_path):
    u = _unit(tmp_path, "t", 0)
    u.write_text(u.read_text().replace("SuccessExitStatus=3", "SuccessExitStatus=3 SIGUSR1"))
    with pytest.raises(ValueError, match="SuccessExitStatus = 'SIGUSR1': only exit codes"):
        supervise.parse_unit(u)


class _Remote:
    """A host that records the scripts deploy would run on it over ssh."""

    def __init__(self, role: str):
        from types import SimpleNamespace

        self.host = SimpleNamespace(root="/opt/softseg", role=role)
        self.scripts: list[str] = []

    def sh(self, script, timeout_s=60, check=True):
        from types import SimpleNamespace

        self.scripts.append(script)
        return SimpleNamespace(stdout='{"state": "inactive"}\n', stderr="", returncode=0)


@pytest.mark.parametrize("manager", ["systemd", "supervisor"])
def test_deploy_resets_a_failed_unit_before_starting_it(manager):
    from softseg.deploy.hostops import service
    from softseg.files import read_toml
    from softseg.realtime.rigconfig import rig_config_from_dict

    raw = read_toml(ROOT / "examples" / "rig.toml", "rig")
    raw.setdefault("deploy", {})["service_manager"] = manager
    cfg = rig_config_from_dict(raw, "rig.toml", ROOT / "examples")
    remote = _Remote("high")
    service(remote, cfg, "restart", "")
    script = "\n".join(remote.scripts)
    reset, start = script.index("reset-failed softseg-high"), script.rindex(" start ")
    assert reset < start, script
