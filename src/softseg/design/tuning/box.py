"""The uncertainty box a design must hold over: a nominal plant, half-widths, and where they came from.

A :class:`Box` is the nominal k, d, alpha and the half-widths Delta of eq 8 (absolute, in the units of
docs/model.md), with its provenance.  :func:`load_box` reads the user's choice: ``identified`` (the plant box
of a ``params.toml`` from ``softseg identify``: the spread of the per-trial estimates), ``draft`` (the draft's
Delta k = 0.4345, Delta d = 0.6600, Delta alpha = 1.0183 as docs/model.md reads them, around the identified or
documented nominal) or a TOML file (:data:`BOX_KEYS`).  :func:`corner_feasibility` says which plants of a box
cannot do a scenario's task at all (the reference's peak or the plate out of the chambers' reach), so that the
tools that iterate corners can exclude them with a count and a reason rather than fail on them (docs/design.md).

Examples
--------
>>> from softseg.design.tuning.box import load_box, corner_feasibility
>>> from softseg.design.simulation.scenario import OBJECT
>>> box = load_box("draft")
>>> sorted(box.relative_pct().items())
[('alpha', 80.6), ('d', 76.6), ('k', 88.7)]
>>> reasons = corner_feasibility(box.corners(), OBJECT)
>>> sorted(name for name, why in reasons.items() if why)
['stiff-damped-weak', 'stiff-light-weak']
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from softseg.design.simulation.scenario import Scenario, Waypoints
from softseg.design.simulation.verdict import TASK_BOUNDS
from softseg.design.tuning.loop import uncertainty_corners
from softseg.errors import SoftsegError
from softseg.files import read_toml
from softseg.plant_fmu import Parameters, segment_math, static_theta
from softseg.plant_fmu.limits import RANGES as PLANT_RANGES
from softseg.ranges import Range
from softseg.realtime.allocation import PressureAllocator
from softseg.realtime.gains import Bounds
from softseg.realtime.params import BOUND_RANGES, load_params

__all__ = ["Box", "load_box", "draft_box", "given_box", "BOX_KEYS", "BOX_RANGES", "BOX_CHOICES", "corner_feasibility",
           "infeasible_reason", "check_reach"]

#: What ``--box`` accepts besides a file path.
BOX_CHOICES = ("identified", "draft")

#: Keys of a box file's ``[box]`` table: (unit, required).  Each half-width is given absolute (``delta_k``)
#: or relative to the nominal (``delta_k_pct``), not both; ``k``, ``d``, ``alpha`` set the nominal
#: (default: the identified one when a params.toml is given, else the documented plant).
BOX_KEYS: dict[str, str] = {
    "k": "N.m/rad", "d": "N.m.s/rad", "alpha": "N.m/psi",
    "delta_k": "N.m/rad", "delta_d": "N.m.s/rad", "delta_alpha": "N.m/psi",
    "delta_k_pct": "%", "delta_d_pct": "%", "delta_alpha_pct": "%",
    "tau_m_nm": "N.m", "provenance": "text",
}
_ESTIMATED = ("k", "d", "alpha")
#: The range of every number of ``[box]``: the nominal takes the plant's, a half-width the ones controller.toml's
#: ``[bounds]`` takes (a design writes them there: ``tau_m_nm = 1e308`` wrote a file ``cosim --gains``
#: refused), a relative half-width at most 100 % (the box's reach is checked too: :func:`check_reach`).
BOX_RANGES: dict[str, Range] = {
    **{n: PLANT_RANGES[n] for n in _ESTIMATED}, **BOUND_RANGES, "tau_m_nm": Range(0.0, 100.0, "N.m"),
    **{f"delta_{n}_pct": Range(0.0, 100.0, "%") for n in _ESTIMATED}}


@dataclass(frozen=True)
class Box:
    """An uncertainty box: the nominal plant, the half-widths and their provenance.

    Attributes
    ----------
    nominal : Parameters
        The centre (k, d, alpha; every other parameter as documented or identified).
    bounds : Bounds
        Half-widths delta_k [N.m/rad], delta_d [N.m.s/rad], delta_alpha [N.m/psi] and tau_m_nm [N.m].
    kind : str
        ``"identified"``, ``"draft"`` or ``"file"``.
    source : str
        Where the half-widths came from (a file path, or the draft's eq 8).
    nominal_source : str
        Where the nominal came from (a params.toml, a box file, or the documented plant).
    provenance : str
        One line for the report's title page.
    """

    nominal: Parameters
    bounds: Bounds
    kind: str
    source: str
    nominal_source: str
    provenance: str

    def __post_init__(self):
        # every box, however made, holds only plants within the plant's ranges (docs/rig.md, "Threat model")
        check_reach(self.nominal, self.bounds, f"{self.source} (the {self.kind} box)")

    def corners(self) -> dict[str, Parameters]:
        """The eight corners (:func:`softseg.design.tuning.loop.uncertainty_corners`, without the nominal)."""
        out = uncertainty_corners(self.nominal, self.bounds)
        del out["nominal"]
        return out

    def relative_pct(self) -> dict[str, float]:
        """Each half-width as a percentage of its nominal, to 0.1 %."""
        b, P = self.bounds, self.nominal
        return {"k": round(100 * b.delta_k / P.k, 1), "d": round(100 * b.delta_d / P.d, 1),
                "alpha": round(100 * b.delta_alpha / P.alpha, 1)}

    def ratios_pct(self) -> dict[str, float] | None:
        """A ``"ratios"`` box's half-widths of k/alpha and d/alpha in % of their nominal (None: independent)."""
        b, P = self.bounds, self.nominal
        if b.shape != "ratios":
            return None
        return {"k/alpha": round(100 * b.delta_k_per_alpha * P.alpha / P.k, 1),
                "d/alpha": round(100 * b.delta_d_per_alpha * P.alpha / P.d, 1)}

    def describe(self) -> str:
        """One line: which box, its half-widths with units and percentages, and where it came from."""
        b, r, q = self.bounds, self.relative_pct(), self.ratios_pct()
        shape = "" if q is None else (f" (its hull: alpha +- {r['alpha']:g} % with k/alpha +- {q['k/alpha']:g} % "
                                      f"and d/alpha +- {q['d/alpha']:g} %)")
        return (f"{self.kind} box: delta_k = {b.delta_k:.4g} N.m/rad ({r['k']:g} %), delta_d = {b.delta_d:.4g} "
                f"N.m.s/rad ({r['d']:g} %), delta_alpha = {b.delta_alpha:.4g} N.m/psi ({r['alpha']:g} %){shape} around "
                f"k = {self.nominal.k:.4g}, d = {self.nominal.d:.4g}, alpha = {self.nominal.alpha:.4g} "
                f"(nominal from {self.nominal_source}); {self.provenance}")

    def as_dict(self) -> dict:
        """Plain values for metrics.json and params/controller files."""
        b = self.bounds
        return {"kind": self.kind, "source": self.source, "nominal_source": self.nominal_source,
                "provenance": self.provenance, "k": self.nominal.k, "d": self.nominal.d,
                "alpha": self.nominal.alpha, "delta_k": b.delta_k, "delta_d": b.delta_d,
                "delta_alpha": b.delta_alpha, "tau_m_nm": b.tau_m_nm, "shape": b.shape,
                "delta_k_per_alpha": b.delta_k_per_alpha, "delta_d_per_alpha": b.delta_d_per_alpha,
                "relative_pct": self.relative_pct(), "ratios_pct": self.ratios_pct()}


def draft_box(nominal: Parameters | None = None, nominal_source: str = "the documented plant") -> Box:
    """The draft's box (eq 8, docs/model.md) around ``nominal`` (default: the documented plant)."""
    return Box(nominal or Parameters(), Bounds(), "draft", "the draft's eq 8", nominal_source,
               "the draft's bounds from its fabric arm (docs/model.md reads delta_alpha = 1.0183 deg as rad)")


def given_box(nominal: Parameters | None = None, bounds: Bounds | None = None) -> Box:
    """The box of a caller's centre and half-widths: the draft's half-widths without ``bounds``, the documented
    plant without ``nominal``."""
    if bounds is None:
        return draft_box(nominal, "the caller's nominal" if nominal is not None else "the documented plant")
    return Box(nominal or Parameters(), bounds, "file", "given by the caller", "given by the caller",
               "bounds given by the caller")


def load_box(choice: str, params: str | os.PathLike | None = None) -> Box:
    """The box ``--box`` names.

    Parameters
    ----------
    choice : str
        ``"identified"`` (needs ``params``), ``"draft"`` or the path of a box TOML file (:data:`BOX_KEYS`).
    params : path, optional
        A params.toml from ``softseg identify``: the identified nominal, and for ``identified`` its plant box.

    Returns
    -------
    Box

    Raises
    ------
    SoftsegError
        One line naming the file and the key: ``identified`` without a params.toml, an unreadable or invalid
        box file, an unknown or missing key, a non-number, a negative half-width or a nominal not > 0.

    Examples
    --------
    >>> load_box("draft").bounds.delta_k
    0.4345
    >>> load_box("identified")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    softseg.errors.SoftsegError: --box identified needs a params.toml from `softseg identify` (--params FILE)...
    """
    nominal, identified, nominal_source = Parameters(), None, "the documented plant"
    if params is not None:
        nominal, identified = load_params(params)
        nominal_source = str(params)
    if choice == "draft":
        return draft_box(nominal, nominal_source)
    if choice == "identified":
        if identified is None:
            raise SoftsegError("--box identified needs a params.toml from `softseg identify` (--params FILE); "
                               "or use --box draft")
        how = ("of alpha, k/alpha and d/alpha" if identified.get("shape") == "ratios" else "of k, d and alpha")
        return Box(nominal, Bounds(**identified), "identified", str(params), nominal_source,
                   f"the spread of the per-trial estimates (largest |trial - mean| {how}, the draft's method)")
    return _read_box_file(Path(choice), nominal, nominal_source)


def _read_box_file(path: Path, nominal: Parameters, nominal_source: str) -> Box:
    if not path.is_file():
        raise SoftsegError(f"--box {str(path)!r}: neither {' nor '.join(BOX_CHOICES)} nor a readable file")
    data = read_toml(path, "box")
    extra = sorted(set(data) - {"box"})
    if extra:
        raise SoftsegError(f"{path}: unknown key {extra[0]!r} (a box file holds one [box] table)")
    table = data.get("box")
    if not isinstance(table, dict):
        raise SoftsegError(f"{path}: missing table [box]")
    for key in table:
        if key not in BOX_KEYS:
            raise SoftsegError(f"{path}: unknown key {key!r} in [box] (known: {', '.join(BOX_KEYS)})")
    values = {k: _number(path, k, v) for k, v in table.items() if k != "provenance"}
    provenance = table.get("provenance", f"declared in {path}")
    if not isinstance(provenance, str):
        raise SoftsegError(f"{path}: [box] provenance = {provenance!r} must be a string")
    centre = {n: values.get(n, getattr(nominal, n)) for n in _ESTIMATED}
    for n in _ESTIMATED:
        if not centre[n] > 0:
            raise SoftsegError(f"{path}: [box] {n} = {centre[n]!r} must be > 0")
    if any(n in values for n in _ESTIMATED):
        nominal_source = str(path)
    nominal = nominal.replace(**centre)
    deltas = {}
    for n in _ESTIMATED:
        absolute, relative = f"delta_{n}", f"delta_{n}_pct"
        if (absolute in values) == (relative in values):
            raise SoftsegError(f"{path}: [box] needs exactly one of {absolute} ({BOX_KEYS[absolute]}) "
                               f"and {relative} (%)")
        key = absolute if absolute in values else relative
        if values[key] < 0:
            raise SoftsegError(f"{path}: [box] {key} = {values[key]!r} must be >= 0")
        deltas[absolute] = values[key] if key == absolute else values[key] / 100.0 * centre[n]
    if "tau_m_nm" in values:
        if values["tau_m_nm"] < 0:
            raise SoftsegError(f"{path}: [box] tau_m_nm = {values['tau_m_nm']!r} must be >= 0")
        deltas["tau_m_nm"] = values["tau_m_nm"]
    bounds = Bounds(**deltas)
    check_reach(nominal, bounds, f"{path}: [box]",
                {n: f"delta_{n}" if f"delta_{n}" in values else f"delta_{n}_pct (as delta_{n})" for n in _ESTIMATED})
    return Box(nominal, bounds, "file", str(path), nominal_source, provenance)


def _number(path: Path, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SoftsegError(f"{path}: [box] {key} = {value!r} is not a finite number ({BOX_KEYS[key]})")
    return float(BOX_RANGES[key].check(value, f"{path}: [box] {key}"))


def check_reach(nominal: Parameters, bounds: Bounds, source: str, names: dict[str, str] | None = None) -> None:
    """Refuse a box whose corners leave the plant's ranges (``k - delta_k < 0``, ``alpha + delta_alpha > 10``).

    Parameters
    ----------
    nominal, bounds : Parameters, Bounds
    source : str
        Where the box came from, for the message (a box file, a params.toml).
    names : dict, optional
        The key that set each half-width (``delta_k_pct``), for the message; default ``delta_<name>``.

    Raises
    ------
    SoftsegError
        ``<source>: [box] delta_k = ... reaches k = ..., outside ...``: one line, before any corner is made.
    """
    for n in _ESTIMATED:
        centre, delta = getattr(nominal, n), getattr(bounds, f"delta_{n}")
        rng = PLANT_RANGES[n]
        for sign, corner in (("-", centre - delta), ("+", centre + delta)):
            if not rng.contains(corner):
                key = (names or {}).get(n, f"delta_{n}")
                raise SoftsegError(f"{source}: {key}: {n} {sign} delta_{n} = {centre:.6g} {sign} {delta:.6g} = "
                                   f"{corner:.6g}, outside the plant's range ({rng.text()}): narrow the box")


# ---------------------------------------------------------------------------------------------------- feasibility
def _reach_rad(plant: Parameters, p_pre_psi: float, sign: float) -> float:
    """The static bend [rad] with the chambers at their limit towards ``sign`` (pi/2 when no equilibrium short
    of it: the arm then reaches anything the scenarios ask for)."""
    alloc = PressureAllocator(segment_math.actuation_row(plant), p_pre_psi=p_pre_psi, p_max_psi=plant.p_max_psi)
    p = alloc.allocate(alloc.u_max if sign > 0 else alloc.u_min).p_psi
    try:
        return abs(static_theta(p, plant))
    except SoftsegError:   # no equilibrium within +-90 deg: the chambers bend it further than that
        return math.pi / 2


def _outward_ramps(ref) -> list[tuple[float, float, float]]:
    """(start angle [deg], end angle [deg], rate [deg/s]) of every stretch of the path that moves away from its
    start."""
    if isinstance(ref, Waypoints):
        start = ref.start_deg
        out = []
        for (t0, a0), (t1, a1) in zip(ref.points, ref.points[1:]):
            if abs(a1 - start) > abs(a0 - start):
                out.append((a0, a1, abs(a1 - a0) / (t1 - t0)))
        return out
    return [(ref.start_deg, ref.peak_deg, ref.rate_deg_s)] if ref.peak_deg != ref.start_deg else []


def _last_on_path_deg(start_deg: float, end_deg: float, rate_deg_s: float) -> float:
    """The angle [deg] up to which the arm must move as fast as the path on a stretch from ``start_deg`` to
    ``end_deg``: the task's path bound (TASK_BOUNDS.path_deg + path_lag_s of the path's motion) short of its end,
    never before its start.  Past it the arm may lag within the bound."""
    allowance = TASK_BOUNDS.path_deg + TASK_BOUNDS.path_lag_s * rate_deg_s
    sign = 1.0 if end_deg >= start_deg else -1.0
    return end_deg - sign * min(allowance, abs(end_deg - start_deg))


def _fastest_deg_s(plant: Parameters, theta_deg: float, p_pre_psi: float) -> float:
    """How fast [deg/s] the chambers at their limit bend the arm on at ``theta_deg`` (outwards, away from 0):
    the torque they give less the spring's and gravity's, over the damping (the arm's inertia is small)."""
    sign = 1.0 if theta_deg >= 0 else -1.0
    alloc = PressureAllocator(segment_math.actuation_row(plant), p_pre_psi=p_pre_psi, p_max_psi=plant.p_max_psi)
    u = alloc.u_max if sign > 0 else alloc.u_min
    p1, p2, p3 = alloc.allocate(u).p_psi
    th = math.radians(theta_deg)
    net = plant.alpha * u - segment_math.elastic_torque(th, p1, p2, p3, plant) - segment_math.gravity(th, plant)
    return math.inf if plant.d <= 0 else math.degrees(sign * net / plant.d)


def infeasible_reason(plant: Parameters, scenario: Scenario, p_pre_psi: float = 1.0) -> str | None:
    """Why ``plant`` cannot do ``scenario``'s task at all, or None when it can.

    The task is infeasible when the chambers at p_max (the antagonists at 0 psi) hold the arm short of the
    reference's peak, or short of the plate; or when, on a stretch of the path that moves away from its start,
    they cannot bend the arm on as fast as the path moves up to the task's path bound short of its end (the
    torque left over the spring and gravity, over the damping: the quasi-static speed limit; the regulators' lag
    and slew come on top).  The
    checks are static (gravity, stiffening and pressure included through :func:`softseg.plant_fmu.static_theta`;
    hysteresis relaxed): a plant that passes them may still be hard to control, one that fails them cannot track
    whatever the gains.

    Examples
    --------
    >>> from softseg.design.simulation.scenario import OBJECT
    >>> infeasible_reason(Parameters(), OBJECT) is None
    True
    >>> print(infeasible_reason(Parameters(alpha=0.004), OBJECT))
    the chambers at p_max = 25 psi hold it at 8.85 deg, short of the plate at 10 deg
    """
    ref = scenario.reference
    peak = max(ref.start_deg, ref.peak_deg, key=abs)
    sign = 1.0 if peak >= 0 else -1.0
    reach_deg = math.degrees(_reach_rad(plant, p_pre_psi, sign))
    where = f"the chambers at p_max = {plant.p_max_psi:g} psi hold it at {reach_deg:.3g} deg"
    plate = scenario.obstacle
    if plate is not None and plate.angle_deg * sign > 0 and abs(plate.angle_deg) <= abs(peak) \
            and reach_deg < abs(plate.angle_deg):
        return f"{where}, short of the plate at {plate.angle_deg:g} deg"
    if reach_deg < abs(peak):
        return f"{where}, short of the reference's peak {peak:g} deg"
    for start_deg, end_deg, rate in _outward_ramps(ref):
        at_deg = _last_on_path_deg(start_deg, end_deg, rate)
        fastest = _fastest_deg_s(plant, at_deg, p_pre_psi)
        if fastest < rate:
            return (f"the chambers at p_max = {plant.p_max_psi:g} psi bend it at {fastest:.3g} deg/s at "
                    f"{at_deg:.3g} deg, slower than the path's {rate:g} deg/s there (the task's bound short of "
                    f"its {end_deg:g} deg)")
    return None


def corner_feasibility(plants: dict[str, Parameters], scenario: Scenario,
                       p_pre_psi: float = 1.0) -> dict[str, str | None]:
    """:func:`infeasible_reason` for each named plant, in the same order (None: feasible)."""
    return {name: infeasible_reason(P, scenario, p_pre_psi) for name, P in plants.items()}
