"""Shared fixtures: FMUs built once per session into a temporary folder, the loopback rig (tests/support)."""

from __future__ import annotations

import pytest

from tests.support.loopback import loopback  # noqa: F401  (a fixture: sshd and two 'Pis' on 127.0.0.1)


@pytest.fixture(scope="session")
def fmu2(tmp_path_factory):
    from softseg.plant_fmu.build import build_fmu

    return build_fmu(tmp_path_factory.mktemp("fmu2") / "segment.fmu", fmi_version=2).path


@pytest.fixture(scope="session")
def sim(fmu2):
    """One co-simulation master on the session's FMU (loaded once, reset between runs)."""
    from softseg.design.simulation.cosim import CoSimulation

    s = CoSimulation(fmu2)
    yield s
    s.close()


@pytest.fixture(scope="session")
def fmu3(tmp_path_factory):
    from softseg.plant_fmu.build import build_fmu

    return build_fmu(tmp_path_factory.mktemp("fmu3") / "segment3.fmu", fmi_version=3).path
