"""The operating envelope: the scenarios a lab runs every day, by class, each over its documented range.

The draft's two experiments are one point each of a space a lab works in: faster and slower references,
higher peaks, long holds, plates at other angles, softer plates, slower approaches, a plate touched twice, a
plate that stays while the path retreats below it, early and late removal, and the arm as it really is (the lab
fabric, every plant of the identified box).  :class:`Envelope` holds the classes and their ranges (the built-in
:data:`DEFAULT` or an ``envelope.toml``: :func:`load_envelope`) and expands them into scenarios
(:meth:`Envelope.cases`); :mod:`softseg.design.sweep.envelope_run` runs them over a box's plants.  Every class, its
range and why: docs/design.md, "The operating envelope".

Examples
--------
>>> from softseg.design.sweep.envelope import load_envelope
>>> env = load_envelope(None)
>>> sorted({c.klass for c in env.cases()})  # doctest: +NORMALIZE_WHITESPACE
['approach', 'free_rate', 'hold', 'plate_angle', 'plate_stiffness', 'removal', 'retreat', 'touched_twice']
>>> c = env.case("plate_stiffness", "stiffness 300 N/m")
>>> c.scenario.obstacle.stiffness_n_m
300.0
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softseg.design.simulation.scenario import (
    BUILTIN_SCENARIOS,
    OBJECT,
    OPTITRACK,
    Obstacle,
    Reference,
    Scenario,
    Sensor,
    Waypoints,
    load_scenario,
)
from softseg.errors import SoftsegError
from softseg.files import read_toml
from softseg.ranges import Range, check_work

__all__ = ["EnvelopeCase", "EnvelopePlants", "Envelope", "DEFAULT", "DRAFT_EXPERIMENTS", "CLASSES",
           "ENVELOPE_RANGES", "MAX_CASES", "load_envelope"]

#: Where every path starts moving [s] (the draft's trapezoid starts at 2 s).
T_START_S = 2.0
#: The plate is removed this long after the path reaches its peak (the draft's object: peak 17 s, removal 22 s).
REMOVE_AFTER_PEAK_S = 5.0
#: Free time at the end of every run [s]: the arm settles on the final hold.
TAIL_S = 3.0
#: After the removal the run goes on at least this long [s] (the task verdict's return time).
AFTER_REMOVAL_S = 12.0

#: The classes, in the order of the table, with what each varies (docs/design.md, "The operating envelope").
CLASSES = {
    "free_rate": "free motion, a trapezoid at a reference rate [deg/s] to a peak [deg]",
    "hold": "free motion, a long hold at the peak [s]",
    "plate_angle": "a plate at an angle [deg] under a 20 deg path",
    "plate_stiffness": "a plate from foam to wood [N/m]",
    "approach": "the path crossing the plate at an approach speed [deg/s]",
    "touched_twice": "the path into the plate, back out of it and into it again",
    "retreat": "a plate that stays while the path retreats below it",
    "removal": "the plate removed early (after the touch) or late (before the hold ends)",
    "custom": "scenario files given by the user (e.g. waypoints or a CSV path)",
}


@dataclass(frozen=True)
class EnvelopeCase:
    """One scenario of the envelope: its class, a name unique in the class, and the scenario."""

    klass: str
    name: str
    scenario: Scenario

    @property
    def id(self) -> str:
        """``class/name``: how files and tables name the case."""
        return f"{self.klass}/{self.name}"


@dataclass(frozen=True)
class EnvelopePlants:
    """The true plants every case runs on: the box's nominal, the lab fabric, the box's corners, random samples."""

    nominal: bool = True
    lab_fabric: bool = True
    corners: bool = True
    samples: int = 0
    seed: int = 0


@dataclass(frozen=True)
class Envelope:
    """The classes and their ranges (the keys of an ``envelope.toml``; defaults: :data:`DEFAULT`).

    Attributes
    ----------
    free_rate : tuple of (rate_deg_s, peak_deg)
        Free-motion trapezoids.
    hold_s : tuple of float
        Long holds at 15 deg [s] (1 deg/s ramps).
    plate_angle_deg : tuple of float
        Plates under a 20 deg path at 1 deg/s.
    plate_stiffness_n_m : tuple of float
        The draft's plate at 10 deg, from foam to wood.
    approach_deg_s : tuple of float
        The path crossing a (wooden) plate at 10 deg at this speed.
    soft_approach : tuple of (stiffness_n_m, speed_deg_s)
        The same onto a softer plate.
    touched_twice, retreat : bool
        Whether the class is in.
    early_removal_s, late_removal_s : tuple of float
        The plate removed this long after the touch / before the hold at the peak ends.
    custom : tuple of str
        Scenario files (paths relative to the envelope file).
    plants : EnvelopePlants
    sensor : Sensor
        The motion capture of every built-in case (default: the built-ins' OptiTrack, 5 ms, 0.01 deg); a custom
        scenario keeps its own file's ``[sensor]``.
    source : str
        Where it came from (provenance).
    """

    free_rate: tuple[tuple[float, float], ...] = ((0.1, 5.0), (1.0, 20.0), (3.0, 15.0), (10.0, 5.0), (10.0, 20.0))
    hold_s: tuple[float, ...] = (120.0,)
    plate_angle_deg: tuple[float, ...] = (2.0, 8.0, 16.0)
    plate_stiffness_n_m: tuple[float, ...] = (300.0, 1000.0, 10000.0)
    approach_deg_s: tuple[float, ...] = (0.05, 0.3, 3.0)
    soft_approach: tuple[tuple[float, float], ...] = ((1000.0, 0.1),)
    touched_twice: bool = True
    retreat: bool = True
    early_removal_s: tuple[float, ...] = (1.0,)
    late_removal_s: tuple[float, ...] = (1.0,)
    custom: tuple[str, ...] = ()
    plants: EnvelopePlants = field(default_factory=EnvelopePlants)
    sensor: Sensor = OPTITRACK
    source: str = "the built-in envelope (docs/design.md)"

    def cases(self) -> list[EnvelopeCase]:
        """Every case, class by class in the order of :data:`CLASSES`."""
        out: list[EnvelopeCase] = []
        for rate, peak in self.free_rate:
            out.append(self._case("free_rate", f"{rate:g} deg/s to {peak:g} deg", _trapezoid(rate, peak), None))
        for hold in self.hold_s:
            out.append(self._case("hold", f"hold {hold:g} s", _trapezoid(1.0, 15.0, hold_s=hold), None))
        for angle in self.plate_angle_deg:
            ref = _trapezoid(1.0, 20.0, hold_s=15.0)
            out.append(self._case("plate_angle", f"plate at {angle:g} deg", ref,
                                  Obstacle(angle, ref.t_peak_s + REMOVE_AFTER_PEAK_S)))
        for k in self.plate_stiffness_n_m:
            ob = dataclasses.replace(OBJECT.obstacle, stiffness_n_m=k)
            out.append(self._case("plate_stiffness", f"stiffness {k:g} N/m", OBJECT.reference, ob))
        for v in self.approach_deg_s:
            ref, remove = _approach(10.0, v)
            out.append(self._case("approach", f"approach {v:g} deg/s", ref, Obstacle(10.0, remove)))
        for k, v in self.soft_approach:
            ref, remove = _approach(10.0, v)
            out.append(self._case("approach", f"approach {v:g} deg/s onto {k:g} N/m", ref,
                                  Obstacle(10.0, remove, stiffness_n_m=k)))
        if self.touched_twice:
            ref = Waypoints(((0.0, 0.0), (T_START_S, 0.0), (17.0, 15.0), (22.0, 15.0), (32.0, 5.0), (35.0, 5.0),
                             (45.0, 15.0), (50.0, 15.0), (65.0, 0.0)))
            out.append(self._case("touched_twice", "into the plate twice", ref, Obstacle(10.0, 48.0)))
        if self.retreat:
            ref = _trapezoid(1.0, 15.0, hold_s=5.0)
            out.append(self._case("retreat", "path back below a plate that stays", ref, Obstacle(10.0, 1e3)))
        touch_s = T_START_S + OBJECT.obstacle.angle_deg / OBJECT.reference.rate_deg_s
        for s in self.early_removal_s:
            ob = dataclasses.replace(OBJECT.obstacle, remove_at_s=touch_s + s)
            out.append(self._case("removal", f"removed {s:g} s after the touch", OBJECT.reference, ob))
        for s in self.late_removal_s:
            ob = dataclasses.replace(OBJECT.obstacle, remove_at_s=OBJECT.reference.t_hold_end_s - s)
            out.append(self._case("removal", f"removed {s:g} s before the hold ends", OBJECT.reference, ob))
        for path in self.custom:
            sc = load_scenario(path if path in BUILTIN_SCENARIOS else Path(path))
            out.append(EnvelopeCase("custom", sc.name, sc))
        names = [c.id for c in out]
        dup = next((n for n in names if names.count(n) > 1), None)
        if dup:
            raise SoftsegError(f"{self.source}: two cases are called {dup!r}")
        return out

    def only(self, classes) -> Envelope:
        """This envelope with only the classes named (the others emptied)."""
        keep = set(classes)
        unknown = keep - set(CLASSES)
        if unknown:
            raise SoftsegError(f"unknown envelope class {sorted(unknown)[0]!r} (known: {', '.join(CLASSES)})")
        empty = {attr: (False if attr in ("touched_twice", "retreat") else ())
                 for attr, klass in _CLASS_OF.items() if klass not in keep}
        return dataclasses.replace(self, **empty)

    def case(self, klass: str, name: str) -> EnvelopeCase:
        """The case ``name`` of class ``klass``."""
        for c in self.cases():
            if c.klass == klass and c.name == name:
                return c
        raise SoftsegError(f"no case {klass}/{name} in {self.source}")

    def _case(self, klass: str, name: str, ref, obstacle: Obstacle | None) -> EnvelopeCase:
        end = ref.t_end_s
        if obstacle is not None and obstacle.remove_at_s < 1e3:
            end = max(end, obstacle.remove_at_s + AFTER_REMOVAL_S)
        scenario = Scenario(name=_folder(f"{klass}-{name}"), duration_s=round(end + TAIL_S, 6), reference=ref,
                            obstacle=obstacle, sensor=self.sensor)
        return EnvelopeCase(klass, name, scenario)


def _folder(text: str) -> str:
    """A case's scenario name: one plain path component (it names the run's folder)."""
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text.replace(" deg/s", "dps")
                   .replace(" N/m", "Npm").replace(" deg", "deg").replace(" s ", "s_")).strip("_")


def _trapezoid(rate: float, peak: float, hold_s: float = 5.0) -> Reference:
    return Reference(start_deg=0.0, peak_deg=peak, rate_deg_s=rate, t_start_s=T_START_S, hold_s=hold_s)


def _approach(plate_deg: float, speed: float) -> tuple[Waypoints, float]:
    """The path at 1 deg/s to 1 deg short of the plate, across it at ``speed`` to 1.5 deg past it, a 5 s hold,
    back at 1 deg/s; the plate removed in the middle of the hold.  Returns (path, removal time)."""
    a0, a1 = plate_deg - 1.0, plate_deg + 1.5
    t0 = T_START_S + a0
    t1 = t0 + (a1 - a0) / speed
    t2 = t1 + 5.0
    ref = Waypoints(((0.0, 0.0), (T_START_S, 0.0), (t0, a0), (t1, a1), (t2, a1), (t2 + a1, 0.0)))
    return ref, t1 + 2.5


#: The most cases an envelope file may hold (each runs on every plant: 100 cases x 18 plants is some 40 min).
MAX_CASES = 100
#: The built-in envelope.
DEFAULT = Envelope()
#: The draft's two experiments alone (``free`` and ``object``, as custom cases): the setting the draft tuned for.
DRAFT_EXPERIMENTS = Envelope(free_rate=(), hold_s=(), plate_angle_deg=(), plate_stiffness_n_m=(), approach_deg_s=(),
                             soft_approach=(), touched_twice=False, retreat=False, early_removal_s=(),
                             late_removal_s=(), custom=("free", "object"),
                             source="the draft's two experiments (free, object)")
#: Which class each field of :class:`Envelope` belongs to.
_CLASS_OF = {"free_rate": "free_rate", "hold_s": "hold", "plate_angle_deg": "plate_angle",
             "plate_stiffness_n_m": "plate_stiffness", "approach_deg_s": "approach", "soft_approach": "approach",
             "touched_twice": "touched_twice", "retreat": "retreat", "early_removal_s": "removal",
             "late_removal_s": "removal", "custom": "custom"}

_KEYS: dict[str, dict[str, str]] = {
    "free_rate": {"cases": "free_rate"}, "hold": {"hold_s": "hold_s"},
    "plate_angle": {"angle_deg": "plate_angle_deg"}, "plate_stiffness": {"stiffness_n_m": "plate_stiffness_n_m"},
    "approach": {"rate_deg_s": "approach_deg_s", "soft": "soft_approach"},
    "touched_twice": {"enabled": "touched_twice"},
    "retreat": {"enabled": "retreat"}, "removal": {"early_s": "early_removal_s", "late_s": "late_removal_s"},
    "custom": {"scenarios": "custom"},
}
#: The ranges a value of envelope.toml must lie in (docs/rig.md's table of every number): the documented
#: envelope's outer limits, wider than the defaults.
ENVELOPE_RANGES: dict[str, Range] = {
    "[free_rate] cases rate_deg_s": Range(0.01, 100.0, "deg/s"),
    "[free_rate] cases peak_deg": Range(-90.0, 90.0, "deg"),
    "[hold] hold_s": Range(0.0, 600.0, "s"), "[plate_angle] angle_deg": Range(-90.0, 90.0, "deg"),
    "[plate_stiffness] stiffness_n_m": Range(1.0, 1e6, "N/m"), "[approach] rate_deg_s": Range(0.01, 100.0, "deg/s"),
    "[approach] soft stiffness_n_m": Range(1.0, 1e6, "N/m"), "[approach] soft speed_deg_s": Range(0.01, 100.0, "deg/s"),
    "[removal] early_s": Range(0.0, 60.0, "s"), "[removal] late_s": Range(0.0, 14.0, "s"),
    "[sensor] latency_s": Range(0.0, 1.0, "s"), "[sensor] noise_deg": Range(0.0, 1.0, "deg"),
    "[plants] samples": Range(0, 1000, integer=True), "[plants] seed": Range(0, 2**32 - 1, integer=True),
}


def _numbers(path: Path, where: str, value: Any, rng: Range) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise SoftsegError(f"{path}: {where} = {value!r:.60} must be a list of numbers (an empty one: none)")
    return tuple(float(rng.check(v, f"{path}: {where}")) for v in value)


def load_envelope(path: str | os.PathLike | None) -> Envelope:
    """The envelope of an ``envelope.toml`` (each table replaces the built-in class's values), or the built-in
    one (``None``).

    Raises
    ------
    SoftsegError
        One line naming the file and the key: an unknown table or key, a value of the wrong kind or outside
        its range, a custom scenario that does not load.
    """
    if path is None:
        return DEFAULT
    path = Path(path)
    data = read_toml(path, "envelope")
    changes: dict[str, Any] = {"source": str(path)}
    for table, values in data.items():
        if table in ("plants", "sensor"):
            continue
        if table not in _KEYS:
            raise SoftsegError(f"{path}: unknown table [{table}] (known: {', '.join([*_KEYS, 'plants', 'sensor'])})")
        if not isinstance(values, dict):
            raise SoftsegError(f"{path}: {table} must be a table [{table}]")
        for key, value in values.items():
            if key not in _KEYS[table]:
                raise SoftsegError(f"{path}: unknown key {key!r} in [{table}] (known: {', '.join(_KEYS[table])})")
            attr, where = _KEYS[table][key], f"[{table}] {key}"
            if attr in ("touched_twice", "retreat"):
                if not isinstance(value, bool):
                    raise SoftsegError(f"{path}: {where} = {value!r} must be true or false")
                changes[attr] = value
            elif attr == "custom":
                if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
                    raise SoftsegError(f"{path}: {where} must be a list of scenario file paths")
                changes[attr] = tuple(v if v in BUILTIN_SCENARIOS else str(Path(v) if Path(v).is_absolute()
                                                                           else path.parent / v) for v in value)
            elif attr in ("free_rate", "soft_approach"):
                what = "[rate_deg_s, peak_deg]" if attr == "free_rate" else "[stiffness_n_m, speed_deg_s]"
                if not isinstance(value, list) or not all(isinstance(v, list) and len(v) == 2 for v in value):
                    raise SoftsegError(f"{path}: {where} must be a list of {what} pairs")
                first, second = what[1:-1].split(", ")
                changes[attr] = tuple(zip(
                    _numbers(path, f"{where} {first}", [v[0] for v in value], ENVELOPE_RANGES[f"{where} {first}"]),
                    _numbers(path, f"{where} {second}", [v[1] for v in value], ENVELOPE_RANGES[f"{where} {second}"])))
            else:
                changes[attr] = _numbers(path, where, value, ENVELOPE_RANGES[where])
    if "plants" in data:
        changes["plants"] = _plants(path, data["plants"])
    if "sensor" in data:
        s = data["sensor"]
        if not isinstance(s, dict) or set(s) - {"latency_s", "noise_deg"}:
            raise SoftsegError(f"{path}: [sensor] holds latency_s and noise_deg only")
        changes["sensor"] = dataclasses.replace(OPTITRACK, **{
            k: _numbers(path, f"[sensor] {k}", [v], ENVELOPE_RANGES[f"[sensor] {k}"])[0] for k, v in s.items()})
    for attr, value in changes.items():
        if isinstance(value, tuple):
            check_work(len(value), MAX_CASES, f"{path}: [{_table_of(attr)}]", "cases")
    env = dataclasses.replace(DEFAULT, **changes)
    # a custom scenario that does not load, or a duplicate name: now, before any run
    for custom in env.custom:      # a scenario that does not load: named with the file and the key
        try:
            load_scenario(custom if custom in BUILTIN_SCENARIOS else Path(custom))
        except SoftsegError as exc:
            raise SoftsegError(f"{path}: [custom] scenarios: {exc}") from None
    check_work(len(env.cases()), MAX_CASES, str(path), "cases")
    return env


def _table_of(attr: str) -> str:
    return next((t for t, keys in _KEYS.items() if attr in keys.values()), attr)


def _plants(path: Path, table: Any) -> EnvelopePlants:
    if not isinstance(table, dict):
        raise SoftsegError(f"{path}: plants must be a table [plants]")
    known = {f.name for f in dataclasses.fields(EnvelopePlants)}
    out = {}
    for key, value in table.items():
        if key not in known:
            raise SoftsegError(f"{path}: unknown key {key!r} in [plants] (known: {', '.join(sorted(known))})")
        if key in ("samples", "seed"):
            value = ENVELOPE_RANGES[f"[plants] {key}"].check(value, f"{path}: [plants] {key}")
        elif not isinstance(value, bool):
            raise SoftsegError(f"{path}: [plants] {key} = {value!r} must be true or false")
        out[key] = value
    return EnvelopePlants(**out)
