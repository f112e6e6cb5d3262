"""Experiment scenarios: the reference path, the plate, plant overrides and the sensor.

A :class:`Scenario` is everything a closed-loop run needs besides the controller: duration, controller rate,
the trapezoid reference (:class:`Reference`), the plate (:class:`Obstacle` or None), the true plant's deviations
(:class:`PlantOverride`) and the motion-capture sensor (:class:`Sensor`, :data:`OPTITRACK` by default: 5 ms,
0.01 deg).  The draft's ``"free"`` and ``"object"`` are built in; :func:`load_scenario` reads the same from a
TOML file, every key optional (the keys and an example: docs/controllers.md, "Scenarios and metrics").

Examples
--------
>>> from softseg.design.simulation.scenario import load_scenario
>>> sc = load_scenario("object")
>>> sc.reference.at(12.0)
(10.0, 1.0, 0.0)
>>> sc.reference.t_peak_s, sc.reference.t_hold_end_s, sc.reference.t_end_s
(17.0, 32.0, 47.0)
"""

from __future__ import annotations

import dataclasses
import math
import unicodedata
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from softseg.errors import SoftsegError
from softseg.files import read_toml
from softseg.plant_fmu import variables
from softseg.plant_fmu.limits import RANGES as PLANT_RANGES
from softseg.realtime.reference import (
    check_points,
    read_points_csv,
    trapezoid,
    trapezoid_deg,
    waypoints,
    waypoints_deg,
)

__all__ = [
    "Reference",
    "Waypoints",
    "Obstacle",
    "PlantOverride",
    "Sensor",
    "Scenario",
    "OPTITRACK",
    "FREE",
    "OBJECT",
    "BUILTIN_SCENARIOS",
    "load_scenario",
    "scenario_to_dict",
    "load_plant_file",
    "with_plant",
    "plant_overridden",
    "LAB_FABRIC_FILE",
    "LAB_FABRIC_NAME",
    "lab_fabric",
]

# --------------------------------------------------------------------------- checks
# One rule table for the dataclasses and the TOML loader: key -> (kind, rule, upper bound).
# kind: "float" (int or float, not bool), "int" (not bool), "str"; a trailing "?" allows None.
# rule: None (finite), ">0" or ">=0" (and finite); "name" for the scenario's name (it becomes a folder name).
# upper bound: the largest value (inclusive), or None; what keeps a run's memory and time bounded (a 1e9 s
# latency is a delay line of 1e11 samples) -- docs/rig.md "Threat model and limits" lists them.
MAX_DURATION_S = 3600.0
MAX_RATE_HZ = 2000.0
#: duration_s * controller_rate_hz: the controller periods of one run (a trace row each).
MAX_PERIODS = 2_000_000
_RULES: dict[str, dict[str, tuple[str, str | None, float | None]]] = {
    "": {"name": ("str", "name", None), "duration_s": ("float", ">0", MAX_DURATION_S),
         "controller_rate_hz": ("float", ">0", MAX_RATE_HZ), "seed": ("int", ">=0", 2**32 - 1)},
    "reference": {"start_deg": ("float", None, 180.0), "peak_deg": ("float", None, 180.0),
                  "rate_deg_s": ("float", ">0", 1000.0), "t_start_s": ("float", ">=0", MAX_DURATION_S),
                  "hold_s": ("float", ">=0", MAX_DURATION_S)},
    "obstacle": {"angle_deg": ("float", None, 180.0), "remove_at_s": ("float", ">=0", MAX_DURATION_S),
                 # the plate's penalty contact (the FMU's contact_stiffness, contact_damping): foam to wood
                 "stiffness_n_m": ("float", ">0", 1e6), "damping_n_s_m": ("float", ">=0", 1e4)},
    "plant": {"k": ("float?", ">=0", 100.0), "d": ("float?", ">=0", 100.0), "alpha": ("float?", ">0", 10.0),
              # the unmodelled fabric effects, with the variable table's lower bounds (docs/model.md)
              **{name: ("float?", variables.by_name(name)[1].lower or None, None)
                 for name in variables.EFFECT_PARAMETERS}},
    "sensor": {"latency_s": ("float", ">=0", 1.0), "noise_deg": ("float", ">=0", 10.0)},
}
# (a "finite" rule with an upper bound hi is the range -hi..hi: the angles)
_TABLES = ("reference", "obstacle", "plant", "sensor")


def _show(value: Any) -> str:
    """A value as the user wrote it, on one short line."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = '"' + value.encode("unicode_escape").decode("ascii").replace('"', '\\"') + '"'
    else:
        text = repr(value).replace("\n", " ")
    return text if len(text) <= 40 else text[:37] + "..."


def _check(value: Any, kind: str, rule: str | None, where: str, hi: float | None = None) -> Any:
    """Check one value against its rule and upper bound; returns it (ints as floats for "float")."""
    optional = kind.endswith("?")
    kind = kind.rstrip("?")
    if value is None and optional:
        return None
    raw = value
    if kind == "str":
        if not isinstance(value, str):
            raise SoftsegError(f"{where} = {_show(value)} must be a string")
        if not value.strip():
            raise SoftsegError(f"{where} = {_show(value)} must not be empty")
        if rule == "name":
            _check_name(value, where)
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise SoftsegError(f"{where} = {_show(value)} must be an integer")
        value = int(value)
    else:
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            raise SoftsegError(f"{where} = {_show(value)} must be a number")
        value = float(value)
        if not math.isfinite(value):
            raise SoftsegError(f"{where} = {_show(value)} must be finite")
    if rule == ">0" and not value > 0:
        raise SoftsegError(f"{where} = {_show(raw)} must be > 0")
    if rule == ">=0" and not value >= 0:
        raise SoftsegError(f"{where} = {_show(raw)} must be >= 0")
    if rule is None and hi is not None and not value >= -hi:
        raise SoftsegError(f"{where} = {_show(raw)} must be >= {-hi:g}")
    if hi is not None and not value <= hi:
        raise SoftsegError(f"{where} = {_show(raw)} must be <= {hi:g}")
    return value


def _check_name(value: str, where: str) -> None:
    """A scenario name becomes a folder name (``<controller>_<name>``): one plain path component."""
    bad = next((c for c in value if unicodedata.category(c) in ("Cc", "Zl", "Zp")), None)
    if bad is not None:
        raise SoftsegError(f"{where} = {_show(value)} contains the control character U+{ord(bad):04X}")
    if "/" in value or "\\" in value or value.strip() in (".", ".."):
        raise SoftsegError(f"{where} = {_show(value)} must not hold '/', '\\' or be '.' or '..' "
                           "(it names the output folder)")
    if len(value) > 100:
        raise SoftsegError(f"{where} = {_show(value)} is longer than 100 characters")


def _check_fields(obj: Any, table: str) -> None:
    """``__post_init__`` of the frozen dataclasses: check and normalise every field."""
    for key, (kind, rule, hi) in _RULES[table].items():
        where = f"{type(obj).__name__}: {key}"
        object.__setattr__(obj, key, _check(getattr(obj, key), kind, rule, where, hi))
        if table == "plant":
            _check_plant_range(key, getattr(obj, key), where)


def _check_plant_range(key: str, value: Any, where: str) -> None:
    """A ``[plant]`` value within the plant's documented range, both ends (plant_fmu.limits.RANGES: a positive
    alpha of 1e-300 is no actuator, a dead band of 1e308 a regulator that never opens); after the sign above."""
    if value is not None:
        PLANT_RANGES[key].check(value, where)


# --------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class Reference:
    """The trapezoid reference path of the bending angle.

    Holds `start_deg` until `t_start_s`, ramps at `rate_deg_s` to `peak_deg`,
    holds the peak for `hold_s`, ramps back at the same rate and then holds
    `start_deg` for good (also before t = 0).

    Parameters
    ----------
    start_deg : float
        Start (and end) angle [deg].
    peak_deg : float
        Peak angle [deg]; may lie below `start_deg` (a negative bend).
    rate_deg_s : float
        Ramp rate [deg/s], > 0, the same up and down.
    t_start_s : float
        Start of the first ramp [s], >= 0.
    hold_s : float
        Time at the peak [s], >= 0.
    """

    start_deg: float = 0.0
    peak_deg: float = 15.0
    rate_deg_s: float = 1.0
    t_start_s: float = 2.0
    hold_s: float = 15.0

    def __post_init__(self):
        _check_fields(self, "reference")

    @property
    def ramp_s(self) -> float:
        """Duration of one ramp [s]."""
        return abs(self.peak_deg - self.start_deg) / self.rate_deg_s

    @property
    def t_peak_s(self) -> float:
        """Time the reference reaches the peak [s]."""
        return self.t_start_s + self.ramp_s

    @property
    def t_hold_end_s(self) -> float:
        """Time the reference leaves the peak [s]."""
        return self.t_peak_s + self.hold_s

    @property
    def t_end_s(self) -> float:
        """Time the reference is back at the start [s]."""
        return self.t_hold_end_s + self.ramp_s

    def at(self, t):
        """Reference angle and its first two derivatives at time `t`.

        Parameters
        ----------
        t : float or array_like
            Time [s]. A plain float (or numpy scalar) takes a fast scalar path.

        Returns
        -------
        theta_deg, dtheta_deg_s, ddtheta_deg_s2 : float or ndarray
            Angle [deg], rate [deg/s] and acceleration [deg/s^2], floats for a
            scalar `t`, arrays of the shape of `t` otherwise.

        Notes
        -----
        The derivatives are analytic and piecewise constant. At the four
        corners the rate is taken from the right (it is ``+-rate_deg_s`` at the
        start of a ramp and 0 at its end). The acceleration is a Dirac impulse
        at each corner and 0 elsewhere; it is returned as 0 everywhere,
        corners included, so a feed-forward term never sees an impulse.
        """
        s = 1.0 if self.peak_deg >= self.start_deg else -1.0
        span = abs(self.peak_deg - self.start_deg)
        rate = self.rate_deg_s
        t0, t1, t2, t3 = self.t_start_s, self.t_peak_s, self.t_hold_end_s, self.t_end_s
        if isinstance(t, int | float) and not isinstance(t, bool):  # the Pi's plain-float path, shared
            return trapezoid_deg(float(t), self.start_deg, self.peak_deg, rate, t0, self.hold_s)
        t = np.asarray(t, dtype=float)
        up = np.clip((t - t0) * rate, 0.0, span)
        down = np.clip((t - t2) * rate, 0.0, span)
        dtheta = s * rate * (((t >= t0) & (t < t1)).astype(float) - ((t >= t2) & (t < t3)).astype(float))
        return self.start_deg + s * (up - down), dtheta + 0.0, np.zeros_like(t)

    def realtime(self):
        """The path as the Pi's controllers take it: ``ref(t) -> (rad, rad/s, rad/s^2)`` in plain floats."""
        return trapezoid(self.start_deg, self.peak_deg, self.rate_deg_s, self.t_start_s, self.hold_s)

    def mpo_window_end_s(self, t0: float) -> float:
        """End [s] of the overshoot window that starts at ``t0``: the end of the hold at the peak."""
        return self.t_hold_end_s

    def as_table(self) -> dict[str, float]:
        """The ``[reference]`` table of a scenario file that gives this path back."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class Waypoints:
    """A reference path through ``(t_s, deg)`` points: straight lines between them, held before and after.

    The general reference of a scenario (``[reference] waypoints = [[t_s, deg], ...]`` or ``csv = "path.csv"``):
    any path a lab runs, such as a plate touched twice or a path that retreats below a plate.  It offers what the
    trapezoid does, so that the metrics and tools need not know which one they have: :meth:`at`, the start
    angle, the peak (the angle farthest from the start) and when it is first reached and left.

    Parameters
    ----------
    points : sequence of (t_s, deg)
        At least two points, times strictly increasing and >= 0 [s], angles in -180..180 [deg], no segment
        faster than :data:`MAX_PATH_RATE_DEG_S`.
    source : str
        Where the points came from (the CSV file's name, or ``""`` for a list in the scenario file): provenance.

    Examples
    --------
    >>> w = Waypoints(((0.0, 0.0), (2.0, 0.0), (7.0, 15.0), (12.0, 15.0), (17.0, 0.0)))
    >>> w.at(4.5), w.peak_deg, w.t_peak_s, w.t_hold_end_s, w.rate_deg_s
    ((7.5, 3.0, 0.0), 15.0, 7.0, 12.0, 3.0)
    """

    points: tuple[tuple[float, float], ...]
    source: str = ""

    def __post_init__(self):
        pts = check_points(self.points, "Waypoints: points")
        object.__setattr__(self, "points", pts)
        if not isinstance(self.source, str):
            raise SoftsegError(f"Waypoints: source = {_show(self.source)} must be a string")

    @property
    def times_s(self) -> tuple[float, ...]:
        return tuple(p[0] for p in self.points)

    @property
    def angles_deg(self) -> tuple[float, ...]:
        return tuple(p[1] for p in self.points)

    @property
    def start_deg(self) -> float:
        """The first angle [deg] (held before the first point)."""
        return self.points[0][1]

    @property
    def peak_deg(self) -> float:
        """The angle farthest from the start [deg] (the first such, if several)."""
        start = self.start_deg
        return max(self.angles_deg, key=lambda a: abs(a - start))

    @property
    def t_start_s(self) -> float:
        """When the path first moves [s]."""
        a = self.angles_deg
        i = next((i for i in range(1, len(a)) if a[i] != a[0]), len(a) - 1)
        return self.points[i - 1][0]

    @property
    def t_peak_s(self) -> float:
        """When the path first reaches its peak [s]."""
        peak = self.peak_deg
        return next(t for t, a in self.points if a == peak)

    @property
    def t_hold_end_s(self) -> float:
        """When the path leaves its peak after first reaching it [s] (its last point if it never does): the end of
        the run of points at the peak angle (the peak's time itself when the path turns there)."""
        pts, peak = self.points, self.peak_deg
        j = next(i for i, (_, a) in enumerate(pts) if a == peak)
        while j < len(pts) - 1 and pts[j + 1][1] == peak:
            j += 1
        return pts[j][0]

    @property
    def t_end_s(self) -> float:
        """The last point's time [s]; the path holds from there."""
        return self.points[-1][0]

    @property
    def rate_deg_s(self) -> float:
        """The fastest segment's rate [deg/s]."""
        return max(abs(a1 - a0) / (t1 - t0) for (t0, a0), (t1, a1) in zip(self.points, self.points[1:]))

    def _hold_end(self, t0: float) -> float:
        """End [s] of the first hold that ends after ``t0`` (a run of equal points), or inf: the final hold."""
        pts = self.points
        j = 0
        while j < len(pts) - 1:
            if pts[j + 1][1] == pts[j][1] and pts[j + 1][0] > t0:
                while j < len(pts) - 1 and pts[j + 1][1] == pts[j][1]:
                    j += 1
                return math.inf if j == len(pts) - 1 else pts[j][0]
            j += 1
        return math.inf    # no hold ends after t0: the path's final hold, to the end of the run

    def mpo_window_end_s(self, t0: float) -> float:
        """End [s] of the overshoot window that starts at ``t0``: the end of the first hold that ends after
        ``t0`` (inf: the final hold, to the end of the run)."""
        return self._hold_end(t0)

    def at(self, t):
        """Angle [deg], rate [deg/s] and acceleration [deg/s^2] at time ``t`` (as :meth:`Reference.at`)."""
        if isinstance(t, int | float) and not isinstance(t, bool):
            return waypoints_deg(float(t), self.times_s, self.angles_deg)
        t = np.asarray(t, dtype=float)
        times, angles = np.array(self.times_s), np.array(self.angles_deg)
        value = np.interp(t, times, angles)
        slopes = np.append(np.diff(angles) / np.diff(times), 0.0)
        i = np.searchsorted(times, t, side="right") - 1
        rate = np.where(i < 0, 0.0, slopes[np.clip(i, 0, len(slopes) - 1)])
        return value, rate + 0.0, np.zeros_like(t)

    def realtime(self):
        """The path as the Pi's controllers take it: ``ref(t) -> (rad, rad/s, rad/s^2)`` in plain floats."""
        return waypoints(self.times_s, self.angles_deg)

    def as_table(self) -> dict[str, Any]:
        """The ``[reference]`` table of a scenario file that gives this path back (the points inline)."""
        return {"waypoints": [list(p) for p in self.points]}




@dataclass(frozen=True)
class Obstacle:
    """The plate in the bending path.

    Parameters
    ----------
    angle_deg : float
        Bending angle [deg] at which the tip meets the plate (the plant's
        ``obstacle_deg``).
    remove_at_s : float
        Time [s], >= 0, at which the plate is taken away (the plant's
        ``obstacle_present`` goes to 0); at or after the run's end, the plate
        stays.
    stiffness_n_m : float
        The plate's contact stiffness [N/m] at the tip (the plant's
        ``contact_stiffness``), > 0: 10 000 N/m is the wooden plate (250x the
        segment's own stiffness at the tip), a few hundred N/m foam.
    damping_n_s_m : float
        The plate's contact damping [N.s/m] (the plant's ``contact_damping``),
        >= 0; it pushes only.
    """

    angle_deg: float
    remove_at_s: float
    stiffness_n_m: float = 10000.0
    damping_n_s_m: float = 5.0

    def __post_init__(self):
        _check_fields(self, "obstacle")


@dataclass(frozen=True)
class PlantOverride:
    """Plant parameters that differ from the nominal ones (None = nominal).

    Parameters
    ----------
    k : float or None
        Stiffness [N.m/rad], >= 0.
    d : float or None
        Damping [N.m.s/rad], >= 0.
    alpha : float or None
        Actuation gain [N.m/psi], > 0 (a non-positive gain bends the wrong
        way or not at all).
    fabric_hyst_torque, fabric_hyst_theta, k_bend, k_press_per_psi, reg_deadband_psi, reg_rate_psi_s, \
reg_hyst_psi, reg_hyst_memory_psi : float or None
        The unmodelled fabric effects (units and ranges in docs/model.md,
        "Unmodelled fabric effects"; ``examples/lab_fabric.toml`` is one set).
        None = the plant's value (off by default).
    """

    k: float | None = None
    d: float | None = None
    alpha: float | None = None
    fabric_hyst_torque: float | None = None
    fabric_hyst_theta: float | None = None
    k_bend: float | None = None
    k_press_per_psi: float | None = None
    reg_deadband_psi: float | None = None
    reg_rate_psi_s: float | None = None
    reg_hyst_psi: float | None = None
    reg_hyst_memory_psi: float | None = None

    def __post_init__(self):
        _check_fields(self, "plant")

    def as_dict(self) -> dict[str, float]:
        """The overridden parameters only, by plant parameter name."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class Sensor:
    """The angle sensor between the plant and the controller.

    Parameters
    ----------
    latency_s : float
        Transport delay [s], >= 0.
    noise_deg : float
        Standard deviation of white measurement noise [deg], >= 0.
    """

    latency_s: float = 0.0
    noise_deg: float = 0.0

    def __post_init__(self):
        _check_fields(self, "sensor")


#: OptiTrack-like motion capture, the built-ins' sensor (the draft states none).
OPTITRACK = Sensor(latency_s=0.005, noise_deg=0.01)


@dataclass(frozen=True)
class Scenario:
    """One experiment: duration, controller rate, reference, plate, plant and sensor.

    Parameters
    ----------
    name : str
        Label for reports.
    duration_s : float
        Length of the run [s], > 0.
    controller_rate_hz : float
        Controller sample rate [Hz], > 0.
    seed : int
        Seed of the sensor noise, >= 0.
    reference : Reference or Waypoints
        The path: the draft's trapezoid, or waypoints.
    obstacle : Obstacle or None
        The plate, None for a free run.
    plant : PlantOverride
        Deviations from the nominal plant.
    sensor : Sensor
        The angle sensor; default :data:`OPTITRACK`, as in the built-ins.
    """

    name: str
    duration_s: float
    controller_rate_hz: float = 120.0
    seed: int = 0
    reference: Reference | Waypoints = field(default_factory=Reference)
    obstacle: Obstacle | None = None
    plant: PlantOverride = field(default_factory=PlantOverride)
    sensor: Sensor = OPTITRACK

    def __post_init__(self):
        _check_fields(self, "")
        if self.duration_s * self.controller_rate_hz > MAX_PERIODS:
            raise SoftsegError(f"Scenario {self.name!r}: duration_s * controller_rate_hz = "
                               f"{self.duration_s * self.controller_rate_hz:.4g} controller periods, more than "
                               f"{MAX_PERIODS} (shorten the run or lower the rate)")
        for key, cls in (("reference", (Reference, Waypoints)), ("plant", PlantOverride), ("sensor", Sensor)):
            if not isinstance(getattr(self, key), cls):
                names = " or a ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
                raise SoftsegError(f"Scenario: {key} must be a {names}")
        if self.obstacle is not None and not isinstance(self.obstacle, Obstacle):
            raise SoftsegError("Scenario: obstacle must be an Obstacle or None")

    @property
    def controller_period_s(self) -> float:
        """Controller sample period [s]."""
        return 1.0 / self.controller_rate_hz


FREE = Scenario(name="free", duration_s=50.0, reference=Reference(), obstacle=None, sensor=OPTITRACK)
OBJECT = Scenario(name="object", duration_s=50.0, reference=Reference(),
                  obstacle=Obstacle(angle_deg=10.0, remove_at_s=22.0), sensor=OPTITRACK)
#: The draft's two experiments by name.
BUILTIN_SCENARIOS: dict[str, Scenario] = {"free": FREE, "object": OBJECT}


# --------------------------------------------------------------------------- TOML
def _table_defaults(table: str) -> dict[str, Any]:
    source = {"reference": OBJECT.reference, "obstacle": OBJECT.obstacle, "plant": OBJECT.plant,
              "sensor": OBJECT.sensor}[table]
    return {f.name: getattr(source, f.name) for f in fields(source)}


def _from_mapping(data: dict[str, Any], label: str, default_name: str, base: Path | None = None) -> Scenario:
    top = {"name": default_name, "duration_s": FREE.duration_s, "controller_rate_hz": FREE.controller_rate_hz,
           "seed": FREE.seed}
    tables: dict[str, dict[str, Any] | None] = {"reference": _table_defaults("reference"), "obstacle": None,
                                                "plant": _table_defaults("plant"),
                                                "sensor": _table_defaults("sensor")}
    path_table = None
    for key, value in data.items():
        if key == "reference" and isinstance(value, dict) and set(value) & set(_PATH_KEYS):
            path_table = value     # a general path: read below, once the scenario file's folder is known
            continue
        if key in _TABLES:
            if not isinstance(value, dict):
                raise SoftsegError(f"{label}: {key} = {_show(value)} must be a table ([{key}])")
            merged = _table_defaults(key)
            for sub, subvalue in value.items():
                if sub not in _RULES[key]:
                    raise SoftsegError(f"{label}: unknown key {sub!r} in [{key}] "
                                       f"(expected one of {', '.join(_RULES[key])})")
                kind, rule, hi = _RULES[key][sub]
                merged[sub] = _check(subvalue, kind.rstrip("?"), rule, f"{label}: [{key}] {sub}", hi)
                if key == "plant":
                    _check_plant_range(sub, merged[sub], f"{label}: [{key}] {sub}")
            tables[key] = merged
        elif key in _RULES[""]:
            kind, rule, hi = _RULES[""][key]
            top[key] = _check(value, kind, rule, f"{label}: {key}", hi)
        else:
            raise SoftsegError(f"{label}: unknown key {key!r} at top level "
                               f"(expected one of {', '.join([*_RULES[''], *_TABLES])})")
    obstacle = tables["obstacle"]
    reference = Reference(**tables["reference"]) if path_table is None else _path_from_table(path_table, label, base)
    return Scenario(**top, reference=reference,
                    obstacle=None if obstacle is None else Obstacle(**obstacle),
                    plant=PlantOverride(**tables["plant"]), sensor=Sensor(**tables["sensor"]))


#: The keys of a general ``[reference]`` table (instead of the trapezoid's): exactly one of them.
_PATH_KEYS = ("waypoints", "csv")


def _path_from_table(table: dict[str, Any], label: str, base: Path | None) -> Waypoints:
    """A ``[reference]`` table with ``waypoints = [[t_s, deg], ...]`` or ``csv = "file"`` (relative to the
    scenario file), and no trapezoid key."""
    extra = sorted(set(table) - set(_PATH_KEYS))
    if extra:
        raise SoftsegError(f"{label}: [reference] {extra[0]} cannot be combined with "
                           f"{' or '.join(k for k in _PATH_KEYS if k in table)} (a path is a trapezoid or "
                           "waypoints, not both)")
    if len(set(table) & set(_PATH_KEYS)) != 1:
        raise SoftsegError(f"{label}: [reference] needs one of waypoints and csv, not both")
    if "waypoints" in table:
        return Waypoints(check_points(table["waypoints"], f"{label}: [reference] waypoints"))
    value = table["csv"]
    if not isinstance(value, str) or not value.strip():
        raise SoftsegError(f"{label}: [reference] csv = {_show(value)} must be the path of a CSV file")
    csv_path = Path(value) if Path(value).is_absolute() or base is None else base / value
    return Waypoints(read_points_csv(csv_path, f"{label}: [reference] csv"), source=Path(value).name)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or one read from a TOML file.

    Parameters
    ----------
    name_or_path : str or path-like
        ``"free"`` or ``"object"`` (a string equal to a built-in name is
        never read as a file; write ``./free`` for a file of that name), or
        the path of a TOML file (layout in the module docstring).

    Returns
    -------
    Scenario

    Raises
    ------
    SoftsegError
        The file cannot be read or is not valid TOML; a key is unknown, has
        the wrong type or an invalid value. The one-line message names the
        file and the key, e.g. ``scenario.toml: [reference] rate_deg_s = -1
        must be > 0``.
    """
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[name_or_path]
    path = Path(name_or_path)
    label = str(name_or_path)
    if not path.exists():
        raise SoftsegError(f"{label}: cannot read scenario file (No such file or directory); built-in scenarios: "
                           f"{', '.join(BUILTIN_SCENARIOS)}")
    data = read_toml(path, "scenario file")   # the one bounded reader (softseg.files)
    return _from_mapping(data, label, default_name=path.stem or label, base=path.parent)


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The scenario as plain data, laid out like the TOML file (for provenance).

    Parameters
    ----------
    scenario : Scenario

    Returns
    -------
    dict
        Top-level keys ``name``, ``duration_s``, ``controller_rate_hz``,
        ``seed`` and the tables ``reference``, ``plant`` (only the overridden
        keys), ``sensor`` and -- only when there is a plate -- ``obstacle``,
        so that writing it as TOML and reading it with :func:`load_scenario`
        gives the same scenario back. JSON-ready.
    """
    out: dict[str, Any] = {"name": scenario.name, "duration_s": scenario.duration_s,
                           "controller_rate_hz": scenario.controller_rate_hz, "seed": scenario.seed}
    out["reference"] = scenario.reference.as_table()
    if scenario.obstacle is not None:
        out["obstacle"] = {f.name: getattr(scenario.obstacle, f.name) for f in fields(Obstacle)}
    out["plant"] = scenario.plant.as_dict()
    out["sensor"] = {f.name: getattr(scenario.sensor, f.name) for f in fields(Sensor)}
    return out


# --------------------------------------------------------------------------- --plant FILE
#: The lab fabric shipped with the package (a copy of ``examples/lab_fabric.toml``, kept identical by
#: tests/tuning/test_plant_box.py): the true plant of synthetic identification unless ``--plant FILE`` names another.
LAB_FABRIC_FILE = Path(__file__).resolve().parents[1] / "data" / "lab_fabric.toml"
#: How the tools name it in their provenance (no absolute path: the same on every machine).
LAB_FABRIC_NAME = "the lab fabric (softseg/design/data/lab_fabric.toml = examples/lab_fabric.toml)"


def lab_fabric() -> PlantOverride:
    """The lab fabric's ``[plant]`` table (:data:`LAB_FABRIC_FILE`; docs/model.md, "Unmodelled fabric effects").

    Examples
    --------
    >>> lab_fabric().fabric_hyst_torque
    0.006
    """
    return load_plant_file(LAB_FABRIC_FILE)


def load_plant_file(path: str | Path) -> PlantOverride:
    """The ``[plant]`` table of a TOML file: the true plant of ``--plant FILE`` (cosim, sweep, rig virtual,
    identify --synthetic).

    The file is read as a scenario file (:func:`load_scenario`: the same schema, the same one-line errors
    naming the file and the key), so ``examples/lab_fabric.toml`` serves both as a scenario and as a plant;
    only its ``[plant]`` table is used, and a file without one is refused (an empty table is the documented
    plant itself).

    Raises
    ------
    SoftsegError
        One line naming the file and the key: unreadable or invalid TOML, no ``[plant]`` table, an unknown key
        or a bad value.

    Examples
    --------
    >>> load_plant_file("examples/lab_fabric.toml").k_bend     # doctest: +SKIP
    0.5
    """
    if isinstance(path, str) and path in BUILTIN_SCENARIOS:
        path = Path(path)   # --plant names a file, never a built-in scenario
    sc = load_scenario(Path(path))
    data = read_toml(path, "plant file")      # load_scenario read it: valid TOML
    if "plant" not in data:
        raise SoftsegError(f"{path}: no [plant] table (a plant file is a scenario file with a [plant] table, "
                           "e.g. examples/lab_fabric.toml)")
    return sc.plant


def with_plant(scenario: Scenario, plant: PlantOverride) -> Scenario:
    """``scenario`` on the plant of a ``--plant`` file: the file's keys win, key by key.

    The scenario's own ``[plant]`` keys that the file does not set stay (a scenario's ``k = 0.9`` with the lab
    fabric's effects is the stiff plant with the lab fabric's effects); docs/design.md, "The true plant".

    Examples
    --------
    >>> sc = with_plant(FREE, PlantOverride(k=0.9))
    >>> sc.plant.k, sc.name
    (0.9, 'free')
    """
    return dataclasses.replace(scenario, plant=dataclasses.replace(scenario.plant, **plant.as_dict()))


def plant_overridden(scenario: Scenario, plant: PlantOverride) -> list[str]:
    """The scenario's own ``[plant]`` keys a ``--plant`` file replaces with a different value (for the note)."""
    own, new = scenario.plant.as_dict(), plant.as_dict()
    return [k for k in own if k in new and new[k] != own[k]]
