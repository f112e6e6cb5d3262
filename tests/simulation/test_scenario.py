"""Scenarios: the trapezoid against hand values and finite differences, the built-ins, TOML files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softseg import SoftsegError
from softseg.design.simulation.scenario import (
    FREE,
    OBJECT,
    OPTITRACK,
    Obstacle,
    PlantOverride,
    Reference,
    Scenario,
    Sensor,
    load_scenario,
    scenario_to_dict,
)


def to_toml(data: dict) -> str:
    """A minimal TOML writer (scalars and one level of tables), independent of the code under test."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        return repr(v)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]", *(f"{kk} = {value(vv)}" for kk, vv in v.items())]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the trapezoid
@pytest.mark.parametrize("t, theta, rate", [
    (-5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.9, 0.0, 0.0), (2.0, 0.0, 1.0), (2.5, 0.5, 1.0),
    (12.0, 10.0, 1.0), (16.5, 14.5, 1.0), (17.0, 15.0, 0.0), (25.0, 15.0, 0.0), (32.0, 15.0, -1.0),
    (40.0, 7.0, -1.0), (47.0, 0.0, 0.0), (60.0, 0.0, 0.0),
])
def test_reference_hand_values(t, theta, rate):
    r = Reference()
    th, dth, ddth = r.at(t)
    assert th == pytest.approx(theta, abs=1e-12)
    assert dth == rate and ddth == 0.0
    assert all(type(x) is float for x in (th, dth, ddth))


def test_reference_times_of_the_draft():
    r = Reference()
    assert (r.t_peak_s, r.t_hold_end_s, r.t_end_s) == (17.0, 32.0, 47.0)
    assert r.ramp_s == 15.0


@pytest.mark.parametrize("ref", [
    Reference(),
    Reference(start_deg=-3.0, peak_deg=-20.0, rate_deg_s=2.5, t_start_s=0.0, hold_s=4.0),
    Reference(start_deg=5.0, peak_deg=12.0, rate_deg_s=0.3, t_start_s=1.0, hold_s=0.0),
])
def test_reference_derivatives_against_finite_differences(ref):
    corners = np.array([ref.t_start_s, ref.t_peak_s, ref.t_hold_end_s, ref.t_end_s])
    t = np.linspace(-1.0, ref.t_end_s + 3.0, 997)
    t = t[np.min(np.abs(t[:, None] - corners[None, :]), axis=1) > 1e-3]
    h = 1e-5
    th, dth, ddth = ref.at(t)
    fd1 = (ref.at(t + h)[0] - ref.at(t - h)[0]) / (2 * h)
    fd2 = (ref.at(t + h)[0] - 2 * th + ref.at(t - h)[0]) / h**2
    np.testing.assert_allclose(dth, fd1, atol=1e-6)
    np.testing.assert_allclose(ddth, 0.0)
    np.testing.assert_allclose(fd2, 0.0, atol=1e-3)
    # the path is continuous through the corners, the rate taken from the right
    for c in corners:
        assert ref.at(c - 1e-9)[0] == pytest.approx(ref.at(c + 1e-9)[0], abs=1e-6)
        assert ref.at(c)[1] == ref.at(c + 1e-9)[1]
    assert ref.at(ref.t_peak_s)[0] == pytest.approx(ref.peak_deg)
    assert ref.at(ref.t_end_s + 1.0)[0] == ref.start_deg


def test_reference_scalar_and_array_agree():
    r = Reference(start_deg=1.0, peak_deg=-9.0, rate_deg_s=2.0, t_start_s=3.0, hold_s=2.0)
    t = np.linspace(0.0, 20.0, 401)
    arrays = r.at(t)
    assert all(a.shape == t.shape for a in arrays)
    for i in range(0, len(t), 7):
        assert tuple(a[i] for a in arrays) == pytest.approx(r.at(float(t[i])))
    assert r.at(t[:400].reshape(20, 20))[0].shape == (20, 20)


def test_reference_of_zero_amplitude_is_constant():
    r = Reference(start_deg=4.0, peak_deg=4.0)
    assert r.t_peak_s == r.t_start_s
    for t in (0.0, 2.0, 10.0, 100.0):
        assert r.at(t) == (4.0, 0.0, 0.0)


# --------------------------------------------------------------------------- the built-ins
def test_builtins_follow_the_draft():
    for sc in (FREE, OBJECT):
        r = sc.reference
        assert (r.start_deg, r.peak_deg, r.rate_deg_s, r.t_start_s, r.hold_s) == (0.0, 15.0, 1.0, 2.0, 15.0)
        assert sc.duration_s == 50.0 >= r.t_end_s
        assert sc.seed == 0 and sc.controller_rate_hz == 120.0
        assert sc.sensor == OPTITRACK == Sensor(latency_s=0.005, noise_deg=0.01)
        assert sc.plant == PlantOverride()
    assert FREE.obstacle is None
    assert OBJECT.obstacle == Obstacle(angle_deg=10.0, remove_at_s=22.0)
    assert load_scenario("free") is FREE and load_scenario("object") is OBJECT


def test_object_contact_on_the_way_up_and_removal_during_the_hold():
    r, ob = OBJECT.reference, OBJECT.obstacle
    t = np.arange(0.0, OBJECT.duration_s, 1e-3)
    theta, rate, _ = r.at(t)
    reach = t[np.argmax(theta >= ob.angle_deg)]  # the reference reaches the plate
    assert reach == pytest.approx(12.0, abs=2e-3)
    assert rate[np.argmax(theta >= ob.angle_deg)] > 0  # on the way up
    assert r.t_start_s < reach < r.t_peak_s <= ob.remove_at_s < r.t_hold_end_s
    assert r.at(ob.remove_at_s) == (15.0, 0.0, 0.0)


def test_dataclasses_are_frozen_and_check_their_fields():
    with pytest.raises(AttributeError):
        FREE.duration_s = 3.0
    with pytest.raises(SoftsegError, match=r"^Reference: rate_deg_s = 0 must be > 0$"):
        Reference(rate_deg_s=0)
    with pytest.raises(SoftsegError, match="Scenario: seed"):
        Scenario(name="x", duration_s=1.0, seed=1.5)
    with pytest.raises(SoftsegError, match="Scenario: obstacle"):
        Scenario(name="x", duration_s=1.0, obstacle=(10.0, 22.0))
    assert type(Reference(peak_deg=20).peak_deg) is float


# --------------------------------------------------------------------------- TOML
@pytest.mark.parametrize("sc", [
    FREE,
    OBJECT,
    Scenario(name="stiff, fast", duration_s=12.5, controller_rate_hz=500.0, seed=7,
             reference=Reference(start_deg=2.0, peak_deg=-12.0, rate_deg_s=3.0, t_start_s=0.5, hold_s=1.0),
             obstacle=Obstacle(angle_deg=-8.0, remove_at_s=4.0), plant=PlantOverride(k=0.9, alpha=0.03),
             sensor=Sensor(latency_s=0.0, noise_deg=0.0)),
])
def test_toml_round_trip(tmp_path, sc):
    d = scenario_to_dict(sc)
    json.dumps(d)  # JSON-ready for provenance
    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(d))
    assert load_scenario(path) == sc
    assert load_scenario(str(path)) == sc


def test_missing_keys_take_the_builtin_values(tmp_path):
    empty = tmp_path / "nothing.toml"
    empty.write_text("")
    sc = load_scenario(empty)
    assert sc.name == "nothing" and sc.obstacle is None
    assert sc == Scenario(**{**FREE.__dict__, "name": "nothing"})
    plate = tmp_path / "plate.toml"
    plate.write_text("duration_s = 40\n[reference]\npeak_deg = 20\n[obstacle]\n[plant]\nd = 1\n")
    sc = load_scenario(plate)
    assert sc.obstacle == OBJECT.obstacle
    assert sc.duration_s == 40.0 and type(sc.duration_s) is float  # ints are fine for floats
    assert sc.reference == Reference(peak_deg=20.0)
    assert sc.plant == PlantOverride(d=1.0) and sc.sensor == OPTITRACK


BAD = [
    # (file text, expected message after "scenario.toml: ")
    ("duration_s = -1", "duration_s = -1 must be > 0"),
    ("duration_s = 0", "duration_s = 0 must be > 0"),
    ("duration_s = inf", "duration_s = inf must be finite"),
    ("duration_s = nan", "duration_s = nan must be finite"),
    ("duration_s = true", "duration_s = true must be a number"),
    ("duration_s = \"50\"", "duration_s = \"50\" must be a number"),
    ("duration_s = [1, 2]", "duration_s = [1, 2] must be a number"),
    ("controller_rate_hz = 0", "controller_rate_hz = 0 must be > 0"),
    ("controller_rate_hz = -120.0", "controller_rate_hz = -120.0 must be > 0"),
    ("seed = 1.5", "seed = 1.5 must be an integer"),
    ("seed = 2.0", "seed = 2.0 must be an integer"),
    ("seed = false", "seed = false must be an integer"),
    ("seed = -1", "seed = -1 must be >= 0"),
    ("name = 3", "name = 3 must be a string"),
    ("name = \"\"", "name = \"\" must not be empty"),
    ("foo = 1", "unknown key 'foo' at top level"),
    ("reference = 3", "reference = 3 must be a table"),
    ("[reference]\nrate_deg_s = -1", "[reference] rate_deg_s = -1 must be > 0"),
    ("[reference]\nrate_deg_s = 0", "[reference] rate_deg_s = 0 must be > 0"),
    ("[reference]\nrate_deg_s = true", "[reference] rate_deg_s = true must be a number"),
    ("[reference]\nhold_s = -1", "[reference] hold_s = -1 must be >= 0"),
    ("[reference]\nt_start_s = -0.5", "[reference] t_start_s = -0.5 must be >= 0"),
    ("[reference]\npeak_deg = inf", "[reference] peak_deg = inf must be finite"),
    ("[reference]\nstart_deg = -nan", "[reference] start_deg = nan must be finite"),
    ("[reference]\npeak_deg = \"15\"", "[reference] peak_deg = \"15\" must be a number"),
    ("[reference]\nfoo = 1", "unknown key 'foo' in [reference]"),
    ("[reference.foo]\nbar = 1", "unknown key 'foo' in [reference]"),
    ("[obstacle]\nremove_at_s = -1", "[obstacle] remove_at_s = -1 must be >= 0"),
    ("[obstacle]\nangle_deg = nan", "[obstacle] angle_deg = nan must be finite"),
    ("[obstacle]\nangle_deg = false", "[obstacle] angle_deg = false must be a number"),
    ("[obstacle]\nwhen = 3", "unknown key 'when' in [obstacle]"),
    ("[plant]\nk = -1", "[plant] k = -1 must be >= 0"),
    ("[plant]\nd = true", "[plant] d = true must be a number"),
    ("[plant]\nalpha = 0", "[plant] alpha = 0 must be > 0"),
    ("[plant]\nm = 0.1", "unknown key 'm' in [plant]"),
    ("[sensor]\nlatency_s = -0.001", "[sensor] latency_s = -0.001 must be >= 0"),
    ("[sensor]\nnoise_deg = -1", "[sensor] noise_deg = -1 must be >= 0"),
    ("[sensor]\nnoise_deg = inf", "[sensor] noise_deg = inf must be finite"),
    ("[sensor]\nfoo = 1", "unknown key 'foo' in [sensor]"),
]


@pytest.mark.parametrize("text, message", BAD, ids=[b[1] for b in BAD])
def test_bad_input_is_one_line_naming_file_and_key(tmp_path, monkeypatch, text, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scenario.toml").write_text(text + "\n")
    with pytest.raises(SoftsegError) as info:
        load_scenario("scenario.toml")
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith("scenario.toml: " + message), msg


@pytest.mark.parametrize("text", ["duration_s = ", "[reference\n", "a = 1\na = 2\n", "x = 'unterminated\n"])
def test_invalid_toml(tmp_path, text):
    path = tmp_path / "broken.toml"
    path.write_text(text)
    with pytest.raises(SoftsegError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{path}: invalid TOML")


def test_unreadable_files(tmp_path):
    with pytest.raises(SoftsegError, match=r"missing\.toml: cannot read scenario file .*built-in scenarios: "
                                            r"free, object"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(SoftsegError, match="cannot read the scenario file: a folder, not a regular file"):
        load_scenario(tmp_path)  # a directory
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"name = \"\xff\xfe\"\n")
    with pytest.raises(SoftsegError) as info:
        load_scenario(binary)
    assert str(info.value).startswith(f"{binary}:1: not UTF-8 text") and "\n" not in str(info.value)


def test_scenario_to_dict_layout():
    d = scenario_to_dict(OBJECT)
    assert d == {
        "name": "object", "duration_s": 50.0, "controller_rate_hz": 120.0, "seed": 0,
        "reference": {"start_deg": 0.0, "peak_deg": 15.0, "rate_deg_s": 1.0, "t_start_s": 2.0, "hold_s": 15.0},
        "obstacle": {"angle_deg": 10.0, "remove_at_s": 22.0, "stiffness_n_m": 10000.0, "damping_n_s_m": 5.0},
        "plant": {},
        "sensor": {"latency_s": 0.005, "noise_deg": 0.01},
    }
    assert "obstacle" not in scenario_to_dict(FREE)
    assert scenario_to_dict(Scenario("p", 1.0, plant=PlantOverride(alpha=0.02)))["plant"] == {"alpha": 0.02}
    assert math.isclose(Scenario("p", 1.0, controller_rate_hz=200).controller_period_s, 0.005)
