"""The operating envelope (design.sweep.envelope, envelope_run, ``softseg envelope``) and the scenario features it
uses: waypoint and CSV paths, the plate's contact stiffness and damping.

Every expected value is independent of the code under test: the table of docs/design.md ("The operating
envelope"), the ranges of docs/rig.md's table of every number, the scenario file's layout and defaults in
docs/controllers.md ("A scenario file"), arithmetic on the documented paths written out here, and reductions of
closed-loop runs made here with numpy (RMSE, NP, the missed-contact rule, the penalty contact law).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from softseg import cli
from softseg.design.simulation.cosim import plant_parameters
from softseg.design.simulation.scenario import OBJECT, Obstacle, Scenario, Sensor, Waypoints, load_scenario
from softseg.design.sweep.envelope import (
    CLASSES,
    DEFAULT,
    DRAFT_EXPERIMENTS,
    ENVELOPE_RANGES,
    MAX_CASES,
    EnvelopePlants,
    load_envelope,
)
from softseg.design.sweep.envelope_run import EnvelopeResult, run_envelope
from softseg.design.tuning.box import load_box
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters
from softseg.realtime.reference import waypoints, waypoints_deg

DOCS = Path(__file__).resolve().parents[2] / "docs"
P = Parameters()

# ---------------------------------------------------------------------------------------------- the documented table
# docs/design.md, "The operating envelope": the built-in cases, class by class, as the table writes them
DOC_FREE_RATE = [(0.1, 5.0), (1.0, 20.0), (3.0, 15.0), (10.0, 5.0), (10.0, 20.0)]    # trapezoids rate deg/s to peak
DOC_HOLD_S = [120.0]                                                                 # 1 deg/s to 15 deg, held 120 s
DOC_PLATE_ANGLES = [2.0, 8.0, 16.0]                                                  # under a 20 deg path at 1 deg/s
DOC_STIFFNESS = [300.0, 1000.0, 10000.0]                                             # the draft's plate at 10 deg
DOC_APPROACH = [0.05, 0.3, 3.0]                                                      # across a wooden plate at 10 deg
DOC_SOFT_APPROACH = [(1000.0, 0.1)]                                                  # 0.1 deg/s onto 1000 N/m
DOC_COUNTS = {"free_rate": 5, "hold": 1, "plate_angle": 3, "plate_stiffness": 3, "approach": 4, "touched_twice": 1,
              "retreat": 1, "removal": 2}
# the draft's experiments (docs/controllers.md): a trapezoid from 0 at 1 deg/s starting at 2 s, held 15 s; the
# object's plate at 10 deg, removed at 22 s, 10 000 N/m and 5 N.s/m by default; OptiTrack: 5 ms, 0.01 deg
T0, PLATE, REMOVE, WOOD, DAMPING = 2.0, 10.0, 22.0, 10000.0, 5.0
OPTITRACK_DOC = Sensor(latency_s=0.005, noise_deg=0.01)
AFTER_REMOVAL = 12.0      # the brief: every case runs on at least 12 s after its plate goes

# every class emptied: an envelope.toml that holds only what a test adds (docs/design.md: "an empty list or
# enabled = false removes a class")
EMPTY = {"free_rate": "cases = []", "hold": "hold_s = []", "plate_angle": "angle_deg = []",
         "plate_stiffness": "stiffness_n_m = []", "approach": "rate_deg_s = []\nsoft = []",
         "touched_twice": "enabled = false", "retreat": "enabled = false", "removal": "early_s = []\nlate_s = []"}


def envelope_toml(**tables: str) -> str:
    """An envelope.toml: every built-in class emptied unless given, then the other tables given."""
    text = [f"[{name}]\n{tables.pop(name, body)}\n" for name, body in EMPTY.items()]
    text += [f"[{name}]\n{body}\n" for name, body in tables.items()]
    return "".join(text)


def trapezoid_by_hand(t: float, rate: float, peak: float, hold: float, start: float = T0) -> float:
    """The draft's trapezoid from 0, written out: flat, up at ``rate``, ``hold`` s at ``peak``, down, flat."""
    up_end = start + peak / rate
    down_start = up_end + hold
    if t <= start:
        return 0.0
    if t <= up_end:
        return rate * (t - start)
    if t <= down_start:
        return peak
    return max(peak - rate * (t - down_start), 0.0)


def lerp_by_hand(t: float, points) -> float:
    """Straight lines between (t, deg) points; the first angle before the first point, the last after the last."""
    if t <= points[0][0]:
        return points[0][1]
    for (t0, a0), (t1, a1) in zip(points, points[1:]):
        if t0 <= t <= t1:
            return a0 + (a1 - a0) * (t - t0) / (t1 - t0)
    return points[-1][1]


def one_line_error(fn, *args) -> str:
    with pytest.raises(SoftsegError) as err:
        fn(*args)
    msg = str(err.value)
    assert "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------- DEFAULT.cases()
def test_the_classes_and_their_counts_are_the_documented_table():
    """The classes (and their order) are the rows of docs/design.md's table; the cases per class are the ones the
    table lists (custom is empty by default); the plants are the documented nominal, lab fabric and corners."""
    text = (DOCS / "design.md").read_text()
    section = text[text.index("## The operating envelope"):]
    rows = re.findall(r"^\| `(\w+)` \|", section, flags=re.M)
    assert rows[:len(CLASSES)] == list(CLASSES)
    cases = DEFAULT.cases()
    counts = {k: sum(c.klass == k for c in cases) for k in CLASSES if any(c.klass == k for c in cases)}
    assert counts == DOC_COUNTS
    assert [c.klass for c in cases] == sorted((c.klass for c in cases), key=list(CLASSES).index)  # table order
    assert len({c.id for c in cases}) == len(cases) == sum(DOC_COUNTS.values()) == 20
    assert len({c.scenario.name for c in cases}) == len(cases)      # one folder per case
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", c.scenario.name) for c in cases)
    # "the box's nominal plant, the lab fabric and the box's eight corners (10 plants; [plants] adds samples)"
    assert DEFAULT.plants == EnvelopePlants(nominal=True, lab_fabric=True, corners=True, samples=0)
    assert MAX_CASES == 100                                         # "at most MAX_CASES = 100 cases"


def test_free_rate_and_hold_paths_by_hand():
    """Each documented trapezoid starts at 2 s, reaches its peak at 2 s + peak / rate (e.g. 10 deg/s to 20 deg at
    4 s), and is back at 0 before the run ends: reference.at(t) against the trapezoid written out here."""
    free = [c for c in DEFAULT.cases() if c.klass == "free_rate"]
    assert [(c.scenario.reference.rate_deg_s, c.scenario.reference.peak_deg) for c in free] == DOC_FREE_RATE
    for c, (rate, peak) in zip(free, DOC_FREE_RATE):
        ref, sc = c.scenario.reference, c.scenario
        assert c.name == f"{rate:g} deg/s to {peak:g} deg" and sc.obstacle is None
        t_peak = T0 + peak / rate
        assert ref.at(T0) == (0.0, rate, 0.0)                                   # the rate from the right
        assert ref.at(T0 + 0.5 * peak / rate)[0] == pytest.approx(peak / 2, abs=1e-12)
        assert ref.at(t_peak)[0] == pytest.approx(peak, abs=1e-12)
        assert ref.at(1.0)[0] == 0.0 and ref.at(sc.duration_s)[0] == 0.0       # flat before, back at 0 at the end
        hold = ref.t_hold_end_s - t_peak
        t = np.linspace(0.0, sc.duration_s, 997)
        np.testing.assert_allclose(ref.at(t)[0], [trapezoid_by_hand(x, rate, peak, hold) for x in t], atol=1e-9)
    (h,) = [c for c in DEFAULT.cases() if c.klass == "hold"]
    ref = h.scenario.reference
    assert h.name == "hold 120 s" and h.scenario.obstacle is None
    assert ref.at(T0 + 15.0)[0] == pytest.approx(15.0) and ref.at(T0 + 15.0 + 120.0)[0] == pytest.approx(15.0)
    assert ref.at(T0 + 15.0 + 120.0 + 7.5)[0] == pytest.approx(7.5)         # on the way down at 1 deg/s
    assert h.scenario.duration_s >= T0 + 15.0 + 120.0 + 15.0 and ref.at(h.scenario.duration_s)[0] == 0.0


def test_plate_angle_and_stiffness_cases():
    """Plates at 2, 8, 16 deg of 10 000 N/m under a 20 deg path at 1 deg/s (peak at 2 + 20 = 22 s), removed while
    the path holds its peak; the draft's plate (10 deg, removed at 22 s, on the draft's path) at 300, 1000 and
    10 000 N/m."""
    angle = [c for c in DEFAULT.cases() if c.klass == "plate_angle"]
    assert [c.scenario.obstacle.angle_deg for c in angle] == DOC_PLATE_ANGLES
    for c in angle:
        ref, ob = c.scenario.reference, c.scenario.obstacle
        assert ref.at(22.0)[0] == pytest.approx(20.0) and ref.at(12.0)[0] == pytest.approx(10.0)
        assert ob.stiffness_n_m == WOOD and ob.damping_n_s_m == DAMPING
        # the draft's object: removal 22 - 17 = 5 s after the peak, here 22 + 5 s, inside the hold at 20 deg
        assert ob.remove_at_s == pytest.approx(22.0 + 5.0) and ref.at(ob.remove_at_s)[0] == pytest.approx(20.0)
    stiff = [c for c in DEFAULT.cases() if c.klass == "plate_stiffness"]
    assert [c.scenario.obstacle.stiffness_n_m for c in stiff] == DOC_STIFFNESS
    for c in stiff:
        ob, ref = c.scenario.obstacle, c.scenario.reference
        assert (ob.angle_deg, ob.remove_at_s, ob.damping_n_s_m) == (PLATE, REMOVE, DAMPING)
        for t in (0.0, 7.0, 12.0, 17.0, 32.0, 40.0, 47.0):
            assert ref.at(t)[0] == pytest.approx(trapezoid_by_hand(t, 1.0, 15.0, 15.0), abs=1e-12)
    assert DEFAULT.case("plate_stiffness", "stiffness 300 N/m").scenario.obstacle.stiffness_n_m == 300.0


@pytest.mark.parametrize(("speed", "stiffness"), [*((v, WOOD) for v in DOC_APPROACH),
                                                  *((v, k) for k, v in DOC_SOFT_APPROACH)])
def test_approach_cases_by_hand(speed, stiffness):
    """1 deg/s from 0 at 2 s to 1 deg short of the plate (9 deg at 11 s), across it at the speed to 1.5 deg past
    it (11.5 deg at 11 + 2.5 / speed), a 5 s hold, back at 1 deg/s (0 at 11.5 s later); the plate at 10 deg
    removed in the middle of the hold; the tip reaches the plate at 11 + 1 / speed."""
    name = f"approach {speed:g} deg/s" + ("" if stiffness == WOOD else f" onto {stiffness:g} N/m")
    sc = DEFAULT.case("approach", name).scenario
    t1 = 11.0 + 2.5 / speed
    expect = ((0.0, 0.0), (2.0, 0.0), (11.0, 9.0), (t1, 11.5), (t1 + 5.0, 11.5), (t1 + 5.0 + 11.5, 0.0))
    assert isinstance(sc.reference, Waypoints)
    np.testing.assert_allclose(np.array(sc.reference.points), np.array(expect), rtol=0, atol=1e-9)
    ref = sc.reference
    assert ref.at(11.0 + 1.0 / speed)[0] == pytest.approx(PLATE, abs=1e-9)
    assert ref.at(11.0 + 0.5 / speed)[1] == pytest.approx(speed)                 # across the plate at the speed
    assert ref.at(6.5) == pytest.approx((4.5, 1.0, 0.0))                         # 1 deg/s before
    assert ref.at(t1 + 5.0 + 1.0)[1] == pytest.approx(-1.0)                      # 1 deg/s back
    ob = sc.obstacle
    assert (ob.angle_deg, ob.stiffness_n_m) == (PLATE, stiffness)
    assert ob.remove_at_s == pytest.approx(t1 + 2.5)
    assert sc.duration_s >= max(t1 + 5.0 + 11.5, t1 + 2.5 + AFTER_REMOVAL)


def test_touched_twice_retreat_and_removal_cases_by_hand():
    """touched_twice: the path passes the plate at 10 deg upwards twice while the plate is there and below it in
    between; retreat: the plate stays for the whole run while the path ends below it; removal: 1 s after the
    touch = 2 s + 10 deg / (1 deg/s) + 1 s = 13 s, and 1 s before the hold ends = 2 + 15 + 15 - 1 = 31 s."""
    tw = DEFAULT.case("touched_twice", "into the plate twice").scenario
    t = np.arange(0.0, tw.duration_s, 0.01)
    above = tw.reference.at(t)[0] > PLATE
    ups = t[1:][above[1:] & ~above[:-1]]       # upward crossings of the plate angle
    downs = t[1:][~above[1:] & above[:-1]]
    assert len(ups) == 2 and len(downs) == 2
    assert downs[0] < ups[1] and np.all(ups < tw.obstacle.remove_at_s)       # back out of it, into it again
    assert tw.obstacle.angle_deg == PLATE and tw.reference.at(tw.duration_s)[0] == 0.0
    assert tw.duration_s >= tw.obstacle.remove_at_s + AFTER_REMOVAL

    rt = DEFAULT.case("retreat", "path back below a plate that stays").scenario
    assert rt.obstacle.angle_deg == PLATE and rt.obstacle.remove_at_s >= rt.duration_s     # it stays
    assert max(rt.reference.at(np.linspace(0, rt.duration_s, 500))[0]) > PLATE
    assert rt.reference.at(rt.duration_s)[0] < PLATE

    early = DEFAULT.case("removal", "removed 1 s after the touch").scenario
    late = DEFAULT.case("removal", "removed 1 s before the hold ends").scenario
    assert early.obstacle.remove_at_s == pytest.approx(T0 + PLATE / 1.0 + 1.0) == 13.0
    assert late.obstacle.remove_at_s == pytest.approx(T0 + 15.0 + 15.0 - 1.0) == 31.0
    for sc in (early, late):
        assert (sc.obstacle.angle_deg, sc.obstacle.stiffness_n_m) == (PLATE, WOOD)
        assert sc.reference == OBJECT.reference


def test_every_case_runs_past_its_path_and_its_removal_with_the_optitrack_sensor():
    """Every case: the run covers the path's end and (a plate removed during the run) removal + 12 s, and the
    last second of the path is flat; the sensor is the documented OptiTrack model (5 ms, 0.01 deg)."""
    for c in DEFAULT.cases():
        sc = c.scenario
        assert sc.sensor == OPTITRACK_DOC, c.id
        assert sc.duration_s >= sc.reference.t_end_s + 1.0, c.id
        t_end = np.linspace(sc.duration_s - 1.0, sc.duration_s, 11)
        assert np.all(sc.reference.at(t_end)[1] == 0.0), c.id
        if sc.obstacle is not None and sc.obstacle.remove_at_s < sc.duration_s:
            assert sc.duration_s >= sc.obstacle.remove_at_s + AFTER_REMOVAL, c.id


def test_draft_experiments_and_only():
    """DRAFT_EXPERIMENTS is the draft's two experiments (docs/controllers.md's free and object) as custom cases;
    only() keeps the classes named and refuses an unknown one."""
    cases = DRAFT_EXPERIMENTS.cases()
    assert [c.id for c in cases] == ["custom/free", "custom/object"]
    free, obj = (c.scenario for c in cases)
    assert free.obstacle is None and free.duration_s == 50.0
    assert (obj.obstacle.angle_deg, obj.obstacle.remove_at_s) == (PLATE, REMOVE)
    for sc in (free, obj):
        assert sc.reference.at(17.0)[0] == 15.0 and sc.reference.at(32.0)[0] == 15.0 and sc.reference.at(47.0)[0] == 0
    only = DEFAULT.only(["free_rate", "removal"])
    assert {c.klass for c in only.cases()} == {"free_rate", "removal"} and len(only.cases()) == 5 + 2
    msg = one_line_error(DEFAULT.only, ["free_rate", "nonsense"])
    assert "'nonsense'" in msg


# ---------------------------------------------------------------------------------------------- load_envelope
def test_load_envelope_none_is_the_default_and_a_table_replaces_one_class(tmp_path):
    """No file: the built-in envelope.  A file with [free_rate] cases: free_rate is exactly those cases, every
    other class keeps its documented cases."""
    assert load_envelope(None) is DEFAULT
    path = tmp_path / "envelope.toml"
    path.write_text("[free_rate]\ncases = [[2.0, 12.0], [0.5, -4.0]]\n")
    env = load_envelope(path)
    assert env.source == str(path)
    free = [c for c in env.cases() if c.klass == "free_rate"]
    assert [c.name for c in free] == ["2 deg/s to 12 deg", "0.5 deg/s to -4 deg"]
    assert free[0].scenario.reference.at(T0 + 6.0)[0] == pytest.approx(12.0)
    assert free[1].scenario.reference.at(T0 + 4.0)[0] == pytest.approx(-2.0)       # a negative bend
    rest = {k: sum(c.klass == k for c in env.cases()) for k in DOC_COUNTS if k != "free_rate"}
    assert rest == {k: v for k, v in DOC_COUNTS.items() if k != "free_rate"}


def test_empty_lists_and_enabled_false_remove_classes(tmp_path):
    """Every class emptied but [hold] hold_s = [30]: one case, 1 deg/s to 15 deg held 30 s (15 deg until
    2 + 15 + 30 = 47 s)."""
    path = tmp_path / "envelope.toml"
    path.write_text(envelope_toml(hold="hold_s = [30.0]"))
    (case,) = load_envelope(path).cases()
    assert case.id == "hold/hold 30 s"
    ref = case.scenario.reference
    assert ref.at(47.0)[0] == pytest.approx(15.0) and ref.at(50.0)[0] == pytest.approx(12.0)
    path.write_text(envelope_toml())
    assert load_envelope(path).cases() == []


def test_plants_sensor_and_custom_tables(tmp_path):
    """[plants] sets the plants key by key (the others documented defaults); [sensor] replaces one key of the
    OptiTrack model in every built-in case; [custom] paths are relative to the envelope file, built-in names stay."""
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "twice.toml").write_text("duration_s = 20.0\n[reference]\n"
                                                 "waypoints = [[0, 0], [2, 0], [7, 12], [12, 12], [17, 0]]\n")
    path = tmp_path / "envelope.toml"
    path.write_text(envelope_toml(free_rate="cases = [[1.0, 5.0]]", plants="nominal = false\nsamples = 3\nseed = 7",
                                  sensor="noise_deg = 0.0", custom='scenarios = ["lab/twice.toml", "object"]'))
    env = load_envelope(path)
    assert env.plants == EnvelopePlants(nominal=False, lab_fabric=True, corners=True, samples=3, seed=7)
    free, twice, obj = env.cases()
    assert free.scenario.sensor == Sensor(latency_s=0.005, noise_deg=0.0)
    assert (twice.id, obj.id) == ("custom/twice", "custom/object")
    assert twice.scenario.reference.points[2] == (7.0, 12.0) and twice.scenario.duration_s == 20.0
    assert obj.scenario.obstacle.remove_at_s == REMOVE


def _doc_ranges() -> dict[str, str]:
    """docs/rig.md's rows for envelope.toml: key -> the range as a message says it ("in 0..600 s")."""
    out = {}
    for key, lo, hi, unit in re.findall(r"^\| envelope\.toml \| `([^`]+)` \| \[(\S+) \.\. (\S+)\] \| ([^|]*)\|",
                                        (DOCS / "rig.md").read_text(), flags=re.M):
        out[key] = f"in {lo}..{hi}" + (f" {unit.strip()}" if unit.strip() else "")
    return out


def _toml_with(key: str, value: float) -> str:
    """An envelope.toml that sets the ENVELOPE_RANGES key ``[table] key [part]`` to ``value``."""
    table, rest = key[1:].split("] ")
    name, _, part = rest.partition(" ")
    if table in ("plants", "sensor"):
        return f"[{table}]\n{name} = {value}\n"
    if not part:
        return f"[{table}]\n{name} = [{value}]\n"
    pair = {"rate_deg_s": f"[{value}, 5.0]", "peak_deg": f"[1.0, {value}]",
            "stiffness_n_m": f"[{value}, 0.1]", "speed_deg_s": f"[300.0, {value}]"}[part]
    return f"[{table}]\n{name} = [{pair}]\n"


@pytest.mark.parametrize("key", sorted(ENVELOPE_RANGES))
def test_a_number_outside_its_documented_range_is_a_one_line_error(tmp_path, key):
    """Just outside either end of docs/rig.md's range (its table, not ENVELOPE_RANGES): refused in one line
    naming the file, the key and the documented range; the two ends themselves load."""
    doc = _doc_ranges()
    assert set(doc) == set(ENVELOPE_RANGES)
    lo, hi = (float(x) for x in re.match(r"in (\S+)\.\.(\S+)", doc[key]).groups())
    integer = key.startswith("[plants]")
    path = tmp_path / "envelope.toml"
    for bad in (hi + 1.0, lo - 1.0 if lo <= 0 else lo / 2):
        path.write_text(_toml_with(key, int(bad) if integer else bad))
        msg = one_line_error(load_envelope, path)
        assert msg.startswith(f"{path}: {key} = ") and doc[key] in msg, msg
    for good in (lo, hi):
        path.write_text(_toml_with(key, int(good) if integer else good))
        load_envelope(path)


@pytest.mark.parametrize(("text", "expect"), [
    ("[nonsense]\nx = 1\n", ["unknown table [nonsense]", "free_rate"]),
    ("[hold]\nhold = [1.0]\n", ["unknown key 'hold' in [hold]", "hold_s"]),
    ("[plants]\nworkers = 2\n", ["unknown key 'workers' in [plants]"]),
    ("[hold]\nhold_s = 10.0\n", ["[hold] hold_s", "list"]),
    ("[hold]\nhold_s = [\"ten\"]\n", ["[hold] hold_s", "number"]),
    ("[free_rate]\ncases = [[1.0, 5.0, 3.0]]\n", ["[free_rate] cases", "[rate_deg_s, peak_deg] pairs"]),
    ("[touched_twice]\nenabled = 1\n", ["[touched_twice] enabled", "true or false"]),
    ("[plants]\ncorners = \"yes\"\n", ["[plants] corners", "true or false"]),
    ("[plants]\nsamples = 1.5\n", ["[plants] samples", "integer"]),
    ("[sensor]\ndelay_s = 0.1\n", ["[sensor]", "latency_s and noise_deg"]),
    ("[custom]\nscenarios = [3]\n", ["[custom] scenarios", "scenario file paths"]),
    ("hold = 3\n", ["[hold]", "table"]),
    ("[hold]\nhold_s = [5.0, 5.0]\n", ["two cases are called 'hold/hold 5 s'"]),
    ("[hold]\nhold_s = [", ["envelope"]),                                    # not TOML
])
def test_bad_envelope_files_are_one_line_errors_naming_file_and_key(tmp_path, text, expect):
    """Unknown table or key, a wrong type, a duplicate case, invalid TOML: one line naming the file and what."""
    path = tmp_path / "envelope.toml"
    path.write_text(text)
    msg = one_line_error(load_envelope, path)
    assert str(path) in msg, msg
    for part in expect:
        assert part in msg, msg


def test_more_than_max_cases_is_refused(tmp_path):
    """101 values in one table: refused naming the table; 90 holds + the 19 other built-in cases = 109 > 100:
    refused naming the file; 81 + 19 = 100 loads."""
    path = tmp_path / "envelope.toml"
    path.write_text("[hold]\nhold_s = [" + ", ".join(str(float(i)) for i in range(MAX_CASES + 1)) + "]\n")
    msg = one_line_error(load_envelope, path)
    assert f"{path}: [hold]: 101 cases is more than the 100" in msg
    path.write_text("[hold]\nhold_s = [" + ", ".join(str(float(i)) for i in range(90)) + "]\n")
    msg = one_line_error(load_envelope, path)
    assert msg.startswith(f"{path}: 109 cases is more than the 100"), msg
    path.write_text("[hold]\nhold_s = [" + ", ".join(str(float(i)) for i in range(81)) + "]\n")
    assert len(load_envelope(path).cases()) == 100


def test_a_missing_custom_scenario_is_a_one_line_error_naming_it(tmp_path):
    """A custom scenario that does not exist: one line, before any run, naming the missing file (resolved beside
    the envelope file)."""
    path = tmp_path / "envelope.toml"
    path.write_text('[custom]\nscenarios = ["missing.toml"]\n')
    msg = one_line_error(load_envelope, path)
    assert str(tmp_path / "missing.toml") in msg and "No such file" in msg, msg


def test_a_missing_custom_scenario_error_names_the_envelope_file_and_key(tmp_path):
    """load_envelope's contract (one line naming the file and the key) for a custom scenario that does not load."""
    path = tmp_path / "envelope.toml"
    path.write_text('[custom]\nscenarios = ["missing.toml"]\n')
    msg = one_line_error(load_envelope, path)
    assert f"{path}:" in msg and "[custom] scenarios" in msg, msg


# ---------------------------------------------------------------------------------------------- run_envelope
# a free ramp and the foam plate (both done by the default gains on the nominal plant), and the slow approach onto
# foam, which the default gains miss (measured: "contact not detected"); the nominal plant only
TINY = dataclasses.replace(DEFAULT.only(["free_rate", "plate_stiffness", "approach"]), free_rate=((3.0, 15.0),),
                           plate_stiffness_n_m=(300.0,), approach_deg_s=(), soft_approach=((300.0, 0.1),),
                           plants=EnvelopePlants(nominal=True, lab_fabric=False, corners=False), source="tiny")


@pytest.fixture(scope="module")
def tiny(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("envelope")
    lines: list[str] = []
    result = run_envelope(None, load_box("draft"), TINY, workers=0, sim=sim, out_dir=out, progress=lines.append)
    return result, out, lines


def _by_case(result: EnvelopeResult) -> dict[str, dict]:
    return {f"{r['klass']}/{r['case']}": r for r in result.records}


def test_run_envelope_records_statuses_and_verdict(tiny):
    """One record per (case, plant) on the nominal plant (the documented plant's k, d, alpha); the ramp and the
    foam plate ok, the slow approach onto foam failed; ok / failures / counts follow."""
    result, _, lines = tiny
    recs = _by_case(result)
    assert set(recs) == {"free_rate/3 deg/s to 15 deg", "plate_stiffness/stiffness 300 N/m",
                         "approach/approach 0.1 deg/s onto 300 N/m"}
    for r in recs.values():
        assert r["id"] == "nominal" and (r["k"], r["d"], r["alpha"]) == (P.k, P.d, P.alpha)
    assert [recs[k]["status"] for k in sorted(recs)] == ["failed", "ok", "ok"]
    assert not result.ok and result.counts == {"ok": 2, "failed": 1}
    assert [f["case"] for f in result.failures] == ["approach 0.1 deg/s onto 300 N/m"]
    assert "contact not detected" in result.failures[0]["error"]
    assert [(c.klass, c.ok, c.n_cases, c.n_judged) for c in result.classes] == [
        ("free_rate", True, 1, 1), ("plate_stiffness", True, 1, 1), ("approach", False, 1, 1)]
    assert lines == ["free_rate/3 deg/s to 15 deg: 1 plants, all done",
                     "plate_stiffness/stiffness 300 N/m: 1 plants, all done",
                     "approach/approach 0.1 deg/s onto 300 N/m: 1 plants, 1 not done"]


def test_records_agree_with_own_runs_and_reductions(tiny, sim):
    """Each case re-run here with sim.run: the record's RMSE is numpy's RMS of theta - theta_ref, the plate's NP is
    the mean of max(p)/p_max from the first touch to the removal, and the failure is the missed-contact rule
    reduced here: the reference passes 10.5 deg at 11 + 1.5 / 0.1 = 26 s and no Compliant sample by 26 + 3 s."""
    result, _, _ = tiny
    recs = _by_case(result)
    for case in TINY.cases():
        rec = recs[case.id]
        run = sim.run("smcwndos", case.scenario)
        tr = run.trace
        rmse = float(np.sqrt(np.mean((tr["theta_deg"] - tr["theta_ref_deg"]) ** 2)))
        assert rec["metrics"]["rmse_deg"] == pytest.approx(rmse, rel=0, abs=1e-9)
        assert rec["status"] == run.status
        t = tr["t_s"]
        if case.klass == "plate_stiffness":
            touch = t[np.argmax(tr["in_contact"] > 0.5)]
            sel = (t >= touch) & (t < case.scenario.obstacle.remove_at_s)
            p = np.max([tr["p_1_psi"], tr["p_2_psi"], tr["p_3_psi"]], axis=0)
            assert rec["metrics"]["np"] == pytest.approx(float(np.mean(p[sel])) / P.p_max_psi, abs=1e-9)
            assert np.any(tr["mode"][sel] == "compliant")
        if case.klass == "approach":
            touch = t[np.argmax(tr["in_contact"] > 0.5)]
            assert touch == pytest.approx(11.0 + 1.0 / 0.1, abs=0.1)            # the path reaches 10 deg at 21 s
            assert not np.any(tr["mode"][t <= 26.0 + 3.0] == "compliant")


def test_table_and_summary(tiny):
    """The table: one row per class with cases, runs, ok, failed, diverged, infeasible, verdict and the worst case
    (the failure, or the largest RMSE, computed here from the record); the failure line; the summary line."""
    result, _, _ = tiny
    lines = result.table().splitlines()
    assert lines[0].split()[:8] == ["class", "cases", "runs", "ok", "failed", "diverged", "infeasible", "verdict"]
    assert set(lines[1]) <= {"-", " "}
    rows = {ln.split()[0]: ln for ln in lines[2:5]}
    assert rows["free_rate"].split()[1:8] == ["1", "1", "1", "0", "0", "0", "pass"]
    assert rows["plate_stiffness"].split()[1:8] == ["1", "1", "1", "0", "0", "0", "pass"]
    assert rows["approach"].split()[1:8] == ["1", "1", "0", "1", "0", "0", "FAIL"]
    free = _by_case(result)["free_rate/3 deg/s to 15 deg"]
    assert f"RMSE {free['metrics']['rmse_deg']:.3g} deg: 3 deg/s to 15 deg at nominal" in rows["free_rate"]
    assert "approach 0.1 deg/s onto 300 N/m at nominal: failed: contact not detected" in rows["approach"]
    assert any(ln.startswith(f"  FAILED: approach/approach 0.1 deg/s onto 300 N/m at nominal (k = {P.k:.4g}, "
                             f"d = {P.d:.4g}, alpha = {P.alpha:.4g}): contact not detected") for ln in lines)
    assert lines[-1] == "envelope: 3 classes, 3 cases, 3 runs: 1 of 3 runs did not do their task"
    assert result.summary() == lines[-1] and str(result) == result.table()


def test_as_dict_and_write(tiny, tmp_path):
    """as_dict is JSON-ready and holds the verdict, the classes and every run; write() puts exactly that in the
    file (read back with json)."""
    result, _, _ = tiny
    d = result.as_dict()
    assert d["ok"] is False and d["source"] == "tiny" and re.fullmatch(r"[0-9a-f]{64}", d["gains_sha256"])
    assert [(c["klass"], c["ok"], c["counts"]) for c in d["classes"]] == [
        ("free_rate", True, {"ok": 1}), ("plate_stiffness", True, {"ok": 1}), ("approach", False, {"failed": 1})]
    assert sorted(r["status"] for r in d["runs"]) == ["failed", "ok", "ok"]
    path = result.write(tmp_path / "sub" / "envelope.json")
    data = json.loads(path.read_text())
    assert data["ok"] is False and data["summary"] == result.summary()
    assert [r["case"] for r in data["runs"]] == [r["case"] for r in result.records]
    assert data["runs"][0]["metrics"]["rmse_deg"] == result.records[0]["metrics"]["rmse_deg"]


def test_out_dir_holds_one_sweep_file_per_case(tiny):
    """out_dir/<class>/<case's scenario name>.jsonl per case: a header naming the scenario, one line per plant."""
    result, out, _ = tiny
    assert result.out_dir == out
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.jsonl"))
    assert files == sorted(f"{c.klass}/{c.scenario.name}.jsonl" for c in TINY.cases())
    for c in TINY.cases():
        head, *recs = (json.loads(x) for x in (out / c.klass / f"{c.scenario.name}.jsonl").read_text().splitlines())
        assert head["scenario"]["name"] == c.scenario.name and head["controller"] == "smcwndos"
        assert [r["id"] for r in recs] == ["nominal"]


def test_free_only_stop_early_and_no_plant(sim):
    """free_only: the free case alone; stop_early: the plate cases first, nothing after the first failure (the
    free ramp is not run); [plants] with every plant off: refused before any run."""
    box = load_box("draft")
    r = run_envelope(None, box, TINY, workers=0, sim=sim, free_only=True)
    assert [x["case"] for x in r.records] == ["3 deg/s to 15 deg"] and r.ok and r.out_dir is None
    r = run_envelope(None, box, TINY, workers=0, sim=sim, stop_early=True)
    assert [x["klass"] for x in r.records] == ["plate_stiffness", "approach"] and not r.ok
    none = dataclasses.replace(TINY, plants=EnvelopePlants(nominal=False, lab_fabric=False, corners=False))
    msg = one_line_error(lambda: run_envelope(None, box, none, workers=0, sim=sim))
    assert "tiny" in msg and "[plants]" in msg


# ---------------------------------------------------------------------------------------------- softseg envelope
def _cli(argv, capsys):
    code = cli.main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_cli_envelope_passes_on_the_draft_free_experiment(tmp_path, fmu2, capsys, monkeypatch):
    """The draft's free experiment on the nominal plant: exit 0, the table printed with the class passing,
    envelope.json (ok) and custom/free.jsonl written."""
    monkeypatch.chdir(tmp_path)
    env = tmp_path / "tiny.toml"
    env.write_text(envelope_toml(custom='scenarios = ["free"]', plants="lab_fabric = false\ncorners = false"))
    out = tmp_path / "env"
    code, stdout, stderr = _cli(["envelope", "--envelope", str(env), "--workers", "0", "--out", str(out),
                                 "--fmu", str(fmu2), "--no-workspace"], capsys)
    assert code == 0, stderr
    assert f"envelope: {env}; 1 cases" in stdout
    assert re.search(r"^custom\s+1\s+1\s+1\s+0\s+0\s+0\s+pass\s+RMSE", stdout, flags=re.M), stdout
    assert "envelope: 1 classes, 1 cases, 1 runs: every run did its task" in stdout
    data = json.loads((out / "envelope.json").read_text())
    assert data["ok"] is True and [r["status"] for r in data["runs"]] == ["ok"]
    assert (out / "custom" / "free.jsonl").is_file()


def test_cli_envelope_exits_1_naming_the_count_when_a_run_fails(tmp_path, fmu2, capsys, monkeypatch):
    """The slow approach onto foam with the default gains (missed: see the run_envelope tests): exit 1, stderr
    names 1 of 1 runs, the files are still written."""
    monkeypatch.chdir(tmp_path)
    env = tmp_path / "tiny.toml"
    env.write_text(envelope_toml(approach="rate_deg_s = []\nsoft = [[300.0, 0.1]]",
                                 plants="lab_fabric = false\ncorners = false"))
    out = tmp_path / "env"
    code, stdout, stderr = _cli(["envelope", "--envelope", str(env), "--workers", "0", "--out", str(out),
                                 "--fmu", str(fmu2), "--no-workspace"], capsys)
    assert code == 1
    assert stderr.strip() == "softseg: envelope: 1 classes, 1 cases, 1 runs: 1 of 1 runs did not do their task"
    assert "FAILED: approach/approach 0.1 deg/s onto 300 N/m at nominal" in stdout
    assert json.loads((out / "envelope.json").read_text())["ok"] is False
    assert (out / "approach" / "approach-approach_0.1dps_onto_300Npm.jsonl").is_file()


def test_cli_envelope_bad_file_exits_2_before_any_run(tmp_path, fmu2, capsys, monkeypatch):
    """An unknown table: exit 2, one stderr line 'softseg: error: <file>: unknown table [...]', nothing written."""
    monkeypatch.chdir(tmp_path)
    env = tmp_path / "bad.toml"
    env.write_text("[free_rates]\ncases = [[1.0, 5.0]]\n")
    out = tmp_path / "env"
    code, _, stderr = _cli(["envelope", "--envelope", str(env), "--workers", "0", "--out", str(out),
                            "--fmu", str(fmu2), "--no-workspace"], capsys)
    assert code == 2
    assert stderr.startswith(f"softseg: error: {env}: unknown table [free_rates]") and stderr.count("\n") == 1
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- waypoints and CSV
POINTS = [[1.0, 0.0], [3.0, 0.0], [8.0, 10.0], [12.0, 10.0], [14.0, 4.0]]
# by hand: (t, angle, rate) -- before the first point, on the flat, at a point (the next segment's rate), inside
# the ramps (slopes 10 / 5 = 2 and -6 / 2 = -3 deg/s), at the last point and after it (held)
BY_HAND = [(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (3.0, 0.0, 2.0), (5.5, 5.0, 2.0), (8.0, 10.0, 0.0), (10.0, 10.0, 0.0),
           (12.0, 10.0, -3.0), (13.0, 7.0, -3.0), (13.5, 5.5, -3.0), (14.0, 4.0, 0.0), (20.0, 4.0, 0.0)]


def _scenario_file(tmp_path, reference: str, **files: str) -> Path:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    path = tmp_path / "path.toml"
    path.write_text(f"duration_s = 20.0\n[reference]\n{reference}\n")
    return path


def test_waypoints_interpolate_linearly_and_hold(tmp_path):
    """[reference] waypoints: reference.at(t) is the hand interpolation (angle and slope) inside segments, at the
    points, before the first and after the last; scalar and array forms agree; the Pi's path is the same in rad."""
    sc = load_scenario(_scenario_file(tmp_path, f"waypoints = {POINTS}"))
    ref = sc.reference
    assert isinstance(ref, Waypoints) and ref.points == tuple(tuple(p) for p in POINTS) and ref.source == ""
    for t, angle, rate in BY_HAND:
        assert ref.at(t) == pytest.approx((angle, rate, 0.0), abs=1e-12), t
        assert waypoints_deg(t, ref.times_s, ref.angles_deg) == pytest.approx((angle, rate, 0.0), abs=1e-12)
        assert waypoints([p[0] for p in POINTS], [p[1] for p in POINTS])(t) == pytest.approx(
            (math.radians(angle), math.radians(rate), 0.0), abs=1e-12)
    th, rate, acc = ref.at(np.array([x[0] for x in BY_HAND]))
    np.testing.assert_allclose(th, [x[1] for x in BY_HAND], atol=1e-12)
    np.testing.assert_allclose(rate, [x[2] for x in BY_HAND], atol=1e-12)
    assert not acc.any()
    assert (ref.start_deg, ref.peak_deg, ref.t_start_s, ref.t_peak_s, ref.t_hold_end_s, ref.t_end_s) == (
        0.0, 10.0, 3.0, 8.0, 12.0, 14.0)
    assert ref.rate_deg_s == 3.0                                 # the fastest segment


def test_a_csv_path_is_the_same_path_as_the_inline_waypoints(tmp_path):
    """A CSV beside the scenario (columns in either order, '#' comments and blank lines skipped) gives the same
    points and the same reference.at(t) as the inline waypoints."""
    rows = "\n".join(f"{a},{t}" for t, a in POINTS)
    csv = f"# a reference path\ntheta_deg,t_s\n{rows}\n\n# end\n"
    from_csv = load_scenario(_scenario_file(tmp_path, 'csv = "ref.csv"', **{"ref.csv": csv})).reference
    inline = Waypoints(tuple(tuple(p) for p in POINTS))
    assert from_csv.points == inline.points and from_csv.source == "ref.csv"
    t = np.linspace(-1.0, 21.0, 661)
    for a, b in zip(from_csv.at(t), inline.at(t)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("reference", "files", "expect"), [
    ("waypoints = [[0, 0], [2, 1], [2, 3]]", {}, ["[reference] waypoints[2]", "later"]),
    ("waypoints = [[0, 0], [3, 1], [1, 3]]", {}, ["[reference] waypoints[2]", "later"]),
    ("waypoints = [[0, 0]]", {}, ["[reference] waypoints", "at least two"]),
    ("waypoints = [[0, 0], [0.01, 11]]", {}, ["[reference] waypoints[1]", "faster than 1000 deg/s"]),  # 1100 deg/s
    ("waypoints = [[0, 0], [2, 200]]", {}, ["[reference] waypoints[1] deg", "-180..180"]),
    ("waypoints = [[0, 0], [2, 5]]\npeak_deg = 5.0", {}, ["[reference] peak_deg", "waypoints"]),
    ('waypoints = [[0, 0], [2, 5]]\ncsv = "p.csv"', {}, ["[reference]", "not both"]),
    ('csv = "p.csv"', {"p.csv": "0,0\n2,5\n"}, ["[reference] csv", "p.csv", "header", "t_s", "theta_deg"]),
    ('csv = "p.csv"', {"p.csv": "t_s,theta_deg\n0,0\n2,five\n"}, ["[reference] csv", "p.csv", "row 3"]),
    ('csv = "p.csv"', {"p.csv": "t_s,theta_deg\n0,0\n0,5\n"}, ["[reference] csv", "p.csv", "later"]),
    ('csv = "p.csv"', {"p.csv": "t_s,theta_deg\n0,0\n"}, ["[reference] csv", "p.csv", "at least two"]),
    ('csv = "nowhere.csv"', {}, ["[reference] csv", "nowhere.csv", "No such file"]),
])
def test_bad_paths_are_one_line_errors_naming_the_file(tmp_path, reference, files, expect):
    """Times not increasing, too few points, a stretch faster than 1000 deg/s, an angle beyond 180 deg, a path
    mixed with trapezoid keys, a CSV without the header, with a non-number or missing: one line naming the
    scenario file (and the CSV)."""
    path = _scenario_file(tmp_path, reference, **files)
    msg = one_line_error(load_scenario, path)
    assert str(path) in msg, msg
    for part in expect:
        assert part in msg, msg


def test_the_rate_limit_itself_is_allowed(tmp_path):
    """docs/controllers.md: every stretch at most 1000 deg/s: 125 deg in 0.125 s (exactly 1000 deg/s) loads."""
    sc = load_scenario(_scenario_file(tmp_path, "waypoints = [[0, 0], [0.125, 125], [1.0, 125]]"))
    assert sc.reference.rate_deg_s == 1000.0


def test_a_closed_loop_run_follows_a_waypoint_path(sim, tmp_path):
    """SMCWNDOS on a waypoint path (up at 2 deg/s, a hold, down at 2 deg/s): its trace's reference is the hand
    interpolation at every sample, and numpy's RMS of theta - theta_ref is below 0.5 deg; the run is ok."""
    pts = [[0.0, 0.0], [2.0, 0.0], [7.0, 10.0], [12.0, 10.0], [15.0, 4.0], [18.0, 4.0]]
    sc = load_scenario(_scenario_file(tmp_path, f"waypoints = {pts}"))
    run = sim.run("smcwndos", sc)
    tr = run.trace
    assert tr["t_s"][-1] == pytest.approx(20.0)
    np.testing.assert_allclose(tr["theta_ref_deg"], [lerp_by_hand(t, pts) for t in tr["t_s"]], rtol=0, atol=1e-9)
    assert float(np.sqrt(np.mean((tr["theta_deg"] - tr["theta_ref_deg"]) ** 2))) < 0.5
    assert run.status == "ok", run.reason


# ---------------------------------------------------------------------------------------------- the plate's contact
def test_plant_parameters_maps_the_obstacle_keys(tmp_path):
    """[obstacle] stiffness_n_m / damping_n_s_m become the FMU's contact_stiffness / contact_damping (and angle_deg
    its obstacle_deg); an empty [obstacle] is the draft's plate: 10 000 N/m and 5 N.s/m (docs/controllers.md)."""
    path = tmp_path / "foam.toml"
    path.write_text("[obstacle]\nangle_deg = 7.5\nstiffness_n_m = 300.0\ndamping_n_s_m = 2.5\n")
    p = plant_parameters(Parameters(), load_scenario(path))
    assert (p.obstacle_deg, p.contact_stiffness, p.contact_damping) == (7.5, 300.0, 2.5)
    assert (p.k, p.d, p.alpha) == (P.k, P.d, P.alpha)
    path.write_text("[obstacle]\n")
    p = plant_parameters(Parameters(), load_scenario(path))
    assert (p.obstacle_deg, p.contact_stiffness, p.contact_damping) == (PLATE, WOOD, DAMPING)
    sc = Scenario("x", 10.0, obstacle=Obstacle(10.0, 5.0, stiffness_n_m=1234.0, damping_n_s_m=0.0))
    p = plant_parameters(Parameters(), sc)
    assert (p.contact_stiffness, p.contact_damping) == (1234.0, 0.0)


@pytest.mark.parametrize(("line", "ok"), [
    # docs/rig.md: stiffness_n_m in (0 .. 1000000] N/m, damping_n_s_m in [0 .. 10000] N.s/m
    ("stiffness_n_m = 1000000.0", True), ("stiffness_n_m = 0.001", True), ("damping_n_s_m = 0.0", True),
    ("damping_n_s_m = 10000.0", True), ("stiffness_n_m = 0.0", False), ("stiffness_n_m = -300.0", False),
    ("stiffness_n_m = 1000001.0", False), ("damping_n_s_m = -0.5", False), ("damping_n_s_m = 10000.5", False),
    ('stiffness_n_m = "foam"', False), ("damping_n_s_m = true", False), ("stiffness_n_m = nan", False),
])
def test_obstacle_key_ranges(tmp_path, line, ok):
    """The documented ranges of the plate's keys: the ends load, beyond them (or not a number) is one line naming
    the file and the key."""
    path = tmp_path / "plate.toml"
    path.write_text(f"[obstacle]\n{line}\n")
    if ok:
        load_scenario(path)
        return
    msg = one_line_error(load_scenario, path)
    assert msg.startswith(f"{path}: [obstacle] {line.split(' =')[0]} = "), msg


def test_a_softer_plate_lets_the_tip_in_deeper_by_the_penalty_law(sim):
    """The draft's object up to the removal on a 300 N/m and a 10 000 N/m plate: during the hold in contact the
    soft plate's theta is larger; and the penalty law F = k_c * penetration of a tip that moves about L/2 per
    radian gives |tau_ext| / (theta - theta_plate) = k_c * (L/2)^2 for both plates (within 3 %, reduced here)."""
    theta_max, per_k = {}, {}
    for k in (300.0, WOOD):
        sc = dataclasses.replace(OBJECT, duration_s=REMOVE, obstacle=dataclasses.replace(OBJECT.obstacle,
                                                                                       stiffness_n_m=k))
        tr = sim.run("smcwndos", sc).trace
        t = tr["t_s"]
        hold = (t >= 18.0) & (t < REMOVE - 0.1)                 # the path at 15 deg, past the plate, plate present
        assert np.all(tr["in_contact"][hold] > 0.5)
        theta_max[k] = float(np.max(tr["theta_deg"][hold]))
        pen = np.radians(tr["theta_deg"][hold] - PLATE)
        assert np.all(pen > 0)
        per_k[k] = float(np.median(np.abs(tr["tau_ext"][hold]) / pen)) / k
    assert theta_max[300.0] > theta_max[WOOD] + 0.5
    assert theta_max[WOOD] - PLATE < 0.05                       # wood: hardly in
    for k, g in per_k.items():
        assert g == pytest.approx((P.L / 2) ** 2, rel=0.03), k


def test_a_waypoint_path_leaves_its_peak_where_its_points_say():
    """t_hold_end_s: the end of the run of points at the peak angle, read off the points by hand (a path that
    turns at its peak leaves it at once; a later hold at another angle is not the peak's)."""
    from softseg.design.simulation.scenario import Waypoints

    assert Waypoints(((0, 0), (5, 10), (10, 0), (12, 0), (15, 5))).t_hold_end_s == 5.0
    assert Waypoints(((0, 0), (5, 10), (8, 10), (9, 10), (15, 0))).t_hold_end_s == 9.0
    assert Waypoints(((0, 0), (5, 10))).t_hold_end_s == 5.0
