"""The FMU from a plain C host (tests/plant_fmu/c_host/fmu_host.c), as a C importer on the rig would load it.

The host is compiled here with the system compiler and loads the FMU binary with
dlopen(RTLD_NOW) from a process that does not link libm, so a library that
forgot -lm fails to load (inside Python it would not: Python itself links libm).
"""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, rk4_step, segment_math
from softseg.plant_fmu.build import CFLAGS, binary_platform, find_compiler
from softseg.plant_fmu.model_description import MODEL_IDENTIFIER
from softseg.plant_fmu.variables import STATES, by_name

HOST_SOURCE = Path(__file__).resolve().parent / "c_host" / "fmu_host.c"
FMI_INCLUDE = Path(__file__).resolve().parents[2] / "src" / "softseg" / "plant_fmu" / "c" / "include"


def _compiler() -> str | None:
    try:
        return find_compiler()
    except SoftsegError:
        return None


CC = _compiler()
pytestmark = [
    pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or clang on PATH, or $CC)"),
    pytest.mark.skipif(not sys.platform.startswith("linux"),
                       reason="the host reads /proc/self/statm and the FMU's linux binary"),
]


@pytest.fixture(scope="module")
def host(tmp_path_factory) -> Path:
    """The host, compiled with the value references of variables.py."""
    out = tmp_path_factory.mktemp("c_host") / "fmu_host"
    vrs = {"VR_THETA": "theta", "VR_P_CMD_1": "p_cmd_1_psi", "VR_P_CMD_2": "p_cmd_2_psi",
           "VR_P_CMD_3": "p_cmd_3_psi", "VR_TIP_Z": "tip_z"}
    defines = [f"-D{macro}={by_name(name)[0]}" for macro, name in vrs.items()]
    cmd = [CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", *defines, f"-I{FMI_INCLUDE}",
           str(HOST_SOURCE), "-o", str(out), "-ldl"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stderr}"
    return out


@pytest.fixture(scope="module")
def binary(fmu2, tmp_path_factory) -> tuple[Path, str]:
    """(the FMU's shared library extracted from the zip, its instantiation token)."""
    plat, ext = binary_platform(2)
    out = tmp_path_factory.mktemp("fmu2_binary") / f"{MODEL_IDENTIFIER}{ext}"
    with zipfile.ZipFile(fmu2) as z:
        out.write_bytes(z.read(f"binaries/{plat}/{MODEL_IDENTIFIER}{ext}"))
        token = ET.fromstring(z.read("modelDescription.xml")).attrib["guid"]
    return out, token


def run_host(host: Path, *args) -> dict[str, float]:
    proc = subprocess.run([str(host), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"fmu_host {' '.join(map(str, args))} failed:\n{proc.stderr}"
    return {key: float(value) for key, value in (line.split() for line in proc.stdout.splitlines())}


# (theta0 [rad], p_cmd [psi], steps, h [s]); h = 5 ms takes 5 RK4 substeps of h_max_s = 1 ms
CASES = [
    (0.1, (0.0, 0.0, 8.0), 1000, 1e-3),
    (-0.3, (6.0, 2.0, 0.0), 200, 5e-3),
]


@pytest.mark.parametrize(("theta0", "p_cmd", "steps", "h"), CASES)
def test_c_host_matches_fmpy_and_python_rk4(host, binary, fmu2, theta0, p_cmd, steps, h):
    import fmpy

    lib, token = binary
    c = run_host(host, "step", lib, token, repr(theta0), *map(repr, p_cmd), steps, repr(h))

    start = {"theta": theta0, "p_cmd_1_psi": p_cmd[0], "p_cmd_2_psi": p_cmd[1], "p_cmd_3_psi": p_cmd[2]}
    res = fmpy.simulate_fmu(str(fmu2), fmi_type="CoSimulation", start_values=start, stop_time=steps * h,
                            output_interval=h, output=["theta", "tip_z"])
    assert len(res) == steps + 1 and math.isclose(res["time"][-1], steps * h)
    # fmpy steps by (n+1)h - nh, which may differ from h in the last bit: equality is not guaranteed
    assert c["theta"] == pytest.approx(res["theta"][-1], rel=0, abs=1e-12)
    assert c["tip_z"] == pytest.approx(res["tip_z"][-1], rel=0, abs=1e-12)

    P = Parameters()
    x = (theta0, *(v.start for v in STATES[1:]))
    inputs = (*p_cmd, 0.0)
    for _ in range(steps):
        x = rk4_step(x, inputs, h, P)
    assert c["theta"] == pytest.approx(x[0], rel=0, abs=1e-10)
    assert c["tip_z"] == pytest.approx(segment_math.tip_position(x[0], P)[2], rel=0, abs=1e-10)
    assert abs(c["theta"] - theta0) > 0.05  # the commands really moved the segment


def test_instantiate_free_cycles_do_not_leak(host, binary):
    lib, token = binary
    cycles = 10_000
    out = run_host(host, "cycles", lib, token, cycles)
    assert out["cycles"] == cycles
    # a leaked instance (about 700 bytes with malloc's overhead) would grow it by about 7 MB
    assert out["rss_growth"] < 5 * 2**20, out


def test_binary_without_libm_is_refused_at_load(host, binary, fmu2, tmp_path):
    """RTLD_NOW catches the fmpy-template pitfall (no -lm) that a Python host would hide."""
    lib, token = binary
    with zipfile.ZipFile(fmu2) as z:
        z.extractall(tmp_path, [n for n in z.namelist() if n.startswith("sources/")])
    src = tmp_path / "sources"
    cmd = [CC, *CFLAGS, "-I.", *sorted(str(p.relative_to(src)) for p in src.rglob("*.c")), "-o", "nolibm.so"]  # no -lm
    proc = subprocess.run(cmd, cwd=src, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    bad = subprocess.run([str(host), "step", str(src / "nolibm.so"), token, "0", "1", "1", "1", "1", "1e-3"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "undefined symbol" in bad.stderr, bad.stderr


@pytest.mark.parametrize("case", ["release", "step3", "negative"])
def test_c_host_with_the_effects_at_their_defaults_reproduces_the_pre_effects_plant(host, binary, case):
    """The effects "off by default", from the C host: the FMU (every effect parameter left at its default) gives the
    trajectories tests/plant_fmu/golden/default_trajectories.csv recorded from main before the effects existed."""
    import csv

    golden = Path(__file__).resolve().parent / "golden" / "default_trajectories.csv"
    rows = [r for r in csv.DictReader(line for line in golden.read_text().splitlines() if not line.startswith("#"))
            if r["case"] == case]
    # make_default_trajectories.CASES (constant inputs); what a case leaves out keeps its start value
    given = {"release": {"theta": 0.3}, "step3": {"p_cmd_3_psi": 9.0},
             "negative": {"theta": -0.1, "p_cmd_1_psi": 4.0, "p_cmd_2_psi": 6.0}}[case]
    start = tuple(given.get(n, by_name(n)[1].start) for n in ("theta", "p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi"))
    steps, h = len(rows) - 1, 0.01
    lib, token = binary
    c = run_host(host, "step", lib, token, *map(repr, start), steps, repr(h))
    last = rows[-1]
    assert float(last["time"]) == pytest.approx(steps * h)
    assert c["theta"] == pytest.approx(float(last["theta"]), rel=0, abs=1e-12)
    assert c["tip_z"] == pytest.approx(float(last["tip_z"]), rel=0, abs=1e-12)
    assert abs(float(last["theta"]) - start[0]) > 0.01   # the plant moved
