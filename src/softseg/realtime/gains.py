"""Controller gains and thresholds: one TOML file (``controller.toml``).

Every gain and threshold of the three controllers lives in :class:`Gains`;
:func:`load_gains` reads a TOML file whose tables mirror its groups and
refuses unknown keys, wrong types and out-of-range values with a one-line
error naming the file and the key.  The defaults are the documented
hand-tuned set (docs/controllers.md) until the design issue tunes them.

Examples
--------
>>> from softseg.realtime.gains import Gains
>>> g = Gains()
>>> g.smcndo.observer_input
'commanded'
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.files import read_toml
from softseg.plant_fmu import Parameters
from softseg.realtime.params import load_params

__all__ = ["Bounds", "BOX_SHAPES", "CORNER_NAMES", "box_corners", "box_point", "ratio_bounds", "SMCGains", "NDOGains",
           "ModeGains", "SensingGains", "Gains", "load_gains", "gains_hash",
           "check_gains", "load_nominal", "designed_params_sha256", "RANGES"]


#: The shapes of a box (:class:`Bounds`): the draft's k, d, alpha each in its own range, or alpha in its range and
#: the ratios k/alpha and d/alpha in theirs (what an identification's trials pin down: docs/design.md, "The box").
BOX_SHAPES = ("independent", "ratios")


@dataclass(frozen=True)
class Bounds:
    """Uncertainty bounds of eq 8 (absolute, in the plant's units; docs/model.md), and the box's shape.

    ``shape = "independent"`` is the draft's box: k0 +- delta_k, d0 +- delta_d, alpha0 +- delta_alpha.
    ``shape = "ratios"``: alpha0 +- delta_alpha with k/alpha in (k0/alpha0) +- delta_k_per_alpha and d/alpha in
    (d0/alpha0) +- delta_d_per_alpha; delta_k and delta_d are then the box's largest |k - k0|, |d - d0| (its hull,
    what eq 14's bound reads).  :func:`box_corners` gives the corners of either.
    """

    delta_k: float = 0.4345                            # N.m/rad (draft)
    delta_d: float = 0.6600                            # N.m.s/rad (draft)
    delta_alpha: float = 1.0183 * math.pi / 180.0      # N.m/psi (draft, read as absolute)
    tau_m_nm: float = 0.05                             # bound on tau_ext in free motion [N.m] (assumed)
    shape: str = "independent"                         # one of BOX_SHAPES
    delta_k_per_alpha: float = 0.0                     # "ratios": half-width of k/alpha [psi/rad]
    delta_d_per_alpha: float = 0.0                     # "ratios": half-width of d/alpha [psi.s/rad]


#: The corners' names, in order: k (or k/alpha) soft/stiff, d (or d/alpha) light/damped, alpha weak/strong.
CORNER_NAMES = tuple(f"{kn}-{dn}-{an}" for kn in ("soft", "stiff") for dn in ("light", "damped")
                     for an in ("weak", "strong"))


def box_corners(params, bounds: Bounds) -> dict[str, tuple[float, float, float]]:
    """The eight corners ``(k, d, alpha)`` of the box around ``params`` (:data:`CORNER_NAMES` order).

    Examples
    --------
    >>> from softseg.plant_fmu import Parameters
    >>> P = Parameters(k=0.5, d=1.0, alpha=0.02)
    >>> box_corners(P, Bounds(0.1, 0.2, 0.01))["soft-light-weak"]
    (0.4, 0.8, 0.01)
    >>> c = box_corners(P, Bounds(0.0, 0.0, 0.01, shape="ratios"))["stiff-damped-strong"]
    >>> [round(x, 6) for x in c]          # k/alpha and d/alpha held, the scale moved
    [0.75, 1.5, 0.03]
    """
    k0, d0, a0 = params.k, params.d, params.alpha
    out = {}
    for name in CORNER_NAMES:
        kn, dn, an = name.split("-")
        sk, sd, sa = (-1.0 if kn == "soft" else 1.0), (-1.0 if dn == "light" else 1.0), (-1.0 if an == "weak" else 1.0)
        a = a0 + sa * bounds.delta_alpha
        if bounds.shape == "ratios":
            out[name] = (a * (k0 / a0 + sk * bounds.delta_k_per_alpha), a * (d0 / a0 + sd * bounds.delta_d_per_alpha),
                         a)
        else:
            out[name] = (k0 + sk * bounds.delta_k, d0 + sd * bounds.delta_d, a)
    return out


def box_point(params, bounds: Bounds, unit: tuple[float, float, float]) -> tuple[float, float, float]:
    """The plant ``(k, d, alpha)`` at ``unit`` in [-1, 1]^3 of the box (the corners at +-1; the sweep draws it)."""
    k0, d0, a0 = params.k, params.d, params.alpha
    sk, sd, sa = unit
    a = a0 + sa * bounds.delta_alpha
    if bounds.shape == "ratios":
        return a * (k0 / a0 + sk * bounds.delta_k_per_alpha), a * (d0 / a0 + sd * bounds.delta_d_per_alpha), a
    return k0 + sk * bounds.delta_k, d0 + sd * bounds.delta_d, a


def ratio_bounds(params, delta_alpha: float, delta_k_per_alpha: float, delta_d_per_alpha: float,
                 tau_m_nm: float = Bounds.tau_m_nm) -> Bounds:
    """A ``"ratios"`` box around ``params`` with its hull in delta_k and delta_d (for eq 14)."""
    b = Bounds(0.0, 0.0, delta_alpha, tau_m_nm, "ratios", delta_k_per_alpha, delta_d_per_alpha)
    corners = box_corners(params, b).values()
    return dataclasses.replace(b, delta_k=max(abs(c[0] - params.k) for c in corners),
                               delta_d=max(abs(c[1] - params.d) for c in corners))


@dataclass(frozen=True)
class SMCGains:
    """Conventional SMC, eq 14: u = m/alpha0 (xdd_d - lambda e_dot - f - eta sign(sigma))."""

    lambda_s: float = 4.0      # sliding-surface slope [1/s]
    epsilon: float = 20.0      # margin of the eta bound [rad/s^2]


@dataclass(frozen=True)
class NDOGains:
    """SMC with the nonlinear disturbance observer, eqs 15-20."""

    lambda_s: float = 4.0          # [1/s]
    k_sf: float = 600.0            # sigma feedback [1/s]
    eta: float = 60.0              # switching gain [rad/s^2]
    mu: float = 0.05               # boundary layer [rad/s]
    k_w: float = 15.0              # observer gain [1/s] (eq 20 pole; k_w T < 2)
    observer_input: str = "commanded"  # "commanded" (the draft) or "applied" (after the pressure limits)


@dataclass(frozen=True)
class ModeGains:
    """SMCWNDOS's three-mode machine (section 2.5 and docs/controllers.md)."""

    e_th_deg: float = 0.25            # tracking-error threshold Normal -> Compliant
    delta_th1_nm: float = 0.04        # contact evidence to enter Compliant [N.m]
    delta_th2_nm: float = 0.015       # contact evidence below which the plate is gone [N.m]
    delta_push_nm: float = 0.08       # contact evidence that is a contact whatever the tracking error [N.m]
    # how the thresholds grow with the path's recent speed [N.m per deg/s]: th1 = delta_th1_nm + this x speed
    # (th2 in proportion), Delta_push likewise with its own; 0 keeps them constant (the draft)
    delta_th1_nm_s_deg: float = 0.0
    delta_push_nm_s_deg: float = 0.0
    dwell_s: float = 0.4              # least time in a mode before the next switch
    probe_deg: float = 0.3            # Compliant target: the current position plus this, towards the path
    recovery_rate_deg_s: float = 1.0  # Recovery ramp rate
    baseline_tau_s: float = 2.0       # forgetting time of the mismatch model (the contact evidence's baseline)


@dataclass(frozen=True)
class SensingGains:
    """What the high-level loop makes of the motion capture."""

    velocity_cutoff_hz: float = 12.0  # first-order low-pass on the backward difference of theta
    p_pre_psi: float = 1.0            # pre-inflation floor of the allocation (draft: 1 psi)


@dataclass(frozen=True)
class Gains:
    """Every gain and threshold, grouped as the TOML tables are."""

    bounds: Bounds = field(default_factory=Bounds)
    smc: SMCGains = field(default_factory=SMCGains)
    smcndo: NDOGains = field(default_factory=NDOGains)
    smcwndos: NDOGains = field(default_factory=NDOGains)
    modes: ModeGains = field(default_factory=ModeGains)
    sensing: SensingGains = field(default_factory=SensingGains)
    controller_rate_hz: float = 120.0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: (table or "" for the top level, key) -> inclusive (low, high) range; docs/rig.md "Threat model and limits".
#: Wide enough for any tuning of this segment, narrow enough that no product in the control law overflows
#: (k_sf = 1e308 made u infinite) and that the pre-inflation stays a small floor under p_max_psi.
RANGES: dict[tuple[str, str], tuple[float, float]] = {
    ("bounds", "delta_k"): (0.0, 100.0), ("bounds", "delta_d"): (0.0, 100.0),
    ("bounds", "delta_alpha"): (0.0, 1.0), ("bounds", "tau_m_nm"): (0.0, 100.0),
    ("bounds", "delta_k_per_alpha"): (0.0, 1e5), ("bounds", "delta_d_per_alpha"): (0.0, 1e5),
    ("smc", "lambda_s"): (1e-3, 1000.0), ("smc", "epsilon"): (0.0, 1e5),
    **{(t, k): r for t in ("smcndo", "smcwndos") for k, r in (
        ("lambda_s", (1e-3, 1000.0)), ("k_sf", (0.0, 1e5)), ("eta", (0.0, 1e5)), ("mu", (1e-6, 100.0)),
        ("k_w", (1e-3, 1e4)))},
    ("modes", "e_th_deg"): (1e-3, 90.0), ("modes", "delta_th1_nm"): (1e-6, 100.0),
    ("modes", "delta_th2_nm"): (0.0, 100.0), ("modes", "delta_push_nm"): (1e-6, 100.0),
    ("modes", "delta_th1_nm_s_deg"): (0.0, 10.0), ("modes", "delta_push_nm_s_deg"): (0.0, 10.0),
    ("modes", "dwell_s"): (0.0, 3600.0),
    ("modes", "probe_deg"): (0.0, 90.0), ("modes", "recovery_rate_deg_s"): (1e-3, 1000.0),
    ("modes", "baseline_tau_s"): (1e-3, 3600.0),
    ("sensing", "velocity_cutoff_hz"): (1e-3, 1e4), ("sensing", "p_pre_psi"): (0.0, 10.0),
    ("", "controller_rate_hz"): (1.0, 2000.0),
}


def _check_number(source, where, key, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SoftsegError(f"{source}: {where}{key} = {value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise SoftsegError(f"{source}: {where}{key} = {value!r} is not finite")
    lo, hi = RANGES[(where.strip().strip("[]"), key)]
    if not lo <= value <= hi:
        raise SoftsegError(f"{source}: {where}{key} = {value!r} must be in {lo:g}..{hi:g}")
    return value


def _build(cls, data, source, where):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise SoftsegError(f"{source}: unknown key {key!r} in {where or 'the top level'}".rstrip())
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            if not isinstance(value, dict):
                raise SoftsegError(f"{source}: [{key}] must be a table")
            kwargs[key] = _build(type(default), value, source, f"[{key}] ")
        elif isinstance(default, str):
            allowed = BOX_SHAPES if key == "shape" else ("commanded", "applied")
            if value not in allowed:
                raise SoftsegError(f"{source}: {where}{key} = {value!r} must be one of "
                                   + ", ".join(repr(a) for a in allowed))
            kwargs[key] = value
        else:
            kwargs[key] = _check_number(source, where, key, value)
    return cls(**kwargs)


def check_gains(g: Gains, source: str = "gains") -> None:
    """Relations between gains that single values cannot show (raises SoftsegError naming ``source``)."""
    for name in ("smcndo", "smcwndos"):
        value = getattr(g, name).observer_input
        if value not in ("commanded", "applied"):
            raise SoftsegError(f"{source}: [{name}] observer_input = {value!r} must be 'commanded' or 'applied'")
    _check_relations(g, source)


def _check_relations(g: Gains, source: str) -> None:
    if g.modes.delta_th2_nm >= g.modes.delta_th1_nm:
        raise SoftsegError(f"{source}: [modes] delta_th2_nm = {g.modes.delta_th2_nm} must be below "
                           f"delta_th1_nm = {g.modes.delta_th1_nm} (hysteresis)")
    if g.modes.delta_push_nm < g.modes.delta_th1_nm:
        raise SoftsegError(f"{source}: [modes] delta_push_nm = {g.modes.delta_push_nm} must be at least "
                           f"delta_th1_nm = {g.modes.delta_th1_nm} (it switches without the tracking error)")
    if g.modes.delta_push_nm_s_deg < g.modes.delta_th1_nm_s_deg:
        raise SoftsegError(f"{source}: [modes] delta_push_nm_s_deg = {g.modes.delta_push_nm_s_deg} must be at least "
                           f"delta_th1_nm_s_deg = {g.modes.delta_th1_nm_s_deg} (Delta_push stays above th1 at "
                           f"every speed)")
    for name in ("smcndo", "smcwndos"):
        ndo = getattr(g, name)
        if ndo.k_w / g.controller_rate_hz >= 2.0:
            raise SoftsegError(f"{source}: [{name}] k_w = {ndo.k_w} makes the discrete observer unstable at "
                               f"{g.controller_rate_hz} Hz (needs k_w / rate < 2)")


def load_gains(path: str | Path | None = None) -> Gains:
    """Read ``controller.toml``; ``None`` gives the documented defaults.

    Raises
    ------
    SoftsegError
        Unreadable file, invalid TOML, unknown key, wrong type or range.
    """
    if path is None:
        return Gains()
    path = Path(path)
    data = read_toml(path, "controller file")
    for table in ("design", "verification"):  # provenance written by softseg design, not gains
        if isinstance(data.get(table), dict):
            data.pop(table)
    gains: Gains = _build(Gains, data, str(path), "")
    _check_relations(gains, str(path))
    return gains


def gains_hash(gains: Gains) -> str:
    """SHA-256 of the gains' canonical form (what the rig reports it runs)."""
    return hashlib.sha256(repr(sorted(_flatten(gains.as_dict()).items())).encode()).hexdigest()


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def load_nominal(path: str | Path | None = None):
    """The controller's model of the plant from a ``params.toml`` (``softseg identify``); None: the defaults.

    The identified k, d, alpha over the ``[model]`` table's known plant, read (and checked) by
    :func:`softseg.realtime.params.load_params`, the one reader of the file.
    """
    if path is None:
        return Parameters()
    return load_params(path)[0]


def designed_params_sha256(controller_file: str | Path) -> str | None:
    """``[design] params_sha256`` of a controller.toml: the params file it was designed for ("defaults"), or None."""
    data = read_toml(Path(controller_file), "controller file")
    design = data.get("design")
    value = design.get("params_sha256") if isinstance(design, dict) else None
    return value if isinstance(value, str) else None
