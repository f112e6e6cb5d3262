"""Workstation rig tooling: ``softseg deploy`` and ``softseg rig status`` (stdlib only; nothing here runs on a Pi).

The Pi-side programs are the rest of :mod:`softseg.realtime`, which never imports this package
(tests/test_architecture.py checks it).  Modules: :mod:`.steps` (the deploy as a list of steps),
:mod:`.bundle`, :mod:`.wheels`, :mod:`.units`, :mod:`.hostops` (the scripts run on a Pi over ssh),
:mod:`.health` (verify), :mod:`.rigstatus`, :mod:`.remote` (ssh, rsync, parallel probes).  See docs/rig.md,
"Deploying".
"""

from softseg.deploy.bundle import Bundle, build_bundle
from softseg.deploy.health import judge_status
from softseg.deploy.remote import DeployError, Host, hosts_of
from softseg.deploy.rigstatus import RigStatus, rig_status
from softseg.deploy.steps import STEPS, DeployResult, deploy
from softseg.deploy.units import UNITS, unit_text

__all__ = ["Bundle", "build_bundle", "judge_status", "DeployError", "Host", "hosts_of", "RigStatus", "rig_status",
           "STEPS", "DeployResult", "deploy", "UNITS", "unit_text"]
