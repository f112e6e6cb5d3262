"""Physical plausibility of the plant parameters, beyond the bounds of the variable table.

The variable table (:mod:`softseg.plant_fmu.variables`) gives each parameter
a sign (``>0``, ``>=0``); some values that pass it still describe no segment:
a non-positive pressure-to-torque gain bends the wrong way, a massless
segment or a plate without inertia make the inertia vanish somewhere and the
model stiff beyond any substep.  :data:`PHYSICAL` is the list; the FMU holds
the same table by hand (``c/model.c``, ``model_check_physical``) and a test
checks that both refuse exactly these.

:data:`RANGES` bounds every parameter on both sides, wide around anything a
fabric segment of this kind can be (docs/rig.md, "Threat model and limits",
lists them with their reasons): ``alpha = 1e308`` made the allocator's
command infinite, ``alpha = 1e-300`` or ``reg_rate_psi_s = 1e-300`` an arm
that never moves, ``reg_deadband_psi = 1e308`` a regulator that never opens.
:class:`~softseg.plant_fmu.Parameters` checks them, so every way a plant is
read (params.toml, a scenario's ``[plant]``, a box's nominal, ``--truth``)
refuses them in one line.  Stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from softseg.errors import SoftsegError
from softseg.ranges import Range

__all__ = ["PHYSICAL", "check_physical", "RANGES", "check_ranges"]

#: (parameter, why it must be > 0): the FMU's message reads "parameter 'NAME' = VALUE must be > 0 (WHY)".
PHYSICAL: tuple[tuple[str, str], ...] = (
    ("alpha", "the chambers must bend the segment towards their side"),
    ("m", "a fabric segment has mass"),
    ("I_tip", "the top plate has rotational inertia"),
)


def check_physical(values: Mapping[str, float], source: str) -> None:
    """Raise :class:`~softseg.SoftsegError` (one line: ``source``, the parameter, its value) if one is not > 0."""
    for name, why in PHYSICAL:
        x = values[name]
        if not (isinstance(x, int | float) and math.isfinite(x) and x > 0):
            shown = f"{x:.17g}" if isinstance(x, int | float) else repr(x)   # as the FMU prints it
            raise SoftsegError(f"{source}: parameter '{name}' = {shown} must be > 0 ({why})")


#: The range of every plant parameter (units of docs/model.md).  The lower bounds above a parameter's sign
#: are the identification's search box (alpha >= 1e-5 N.m/psi) or what keeps a stage from freezing the arm
#: (a rate limit below 1 psi/s, a loop width below 1e-3 psi); the upper ones leave a factor of 10 to 100
#: over the plausible ranges of docs/model.md ("Provenance of the ranges").
RANGES: dict[str, Range] = {
    "L": Range(0.01, 2.0, "m"), "m": Range(0.0, 10.0, "kg"), "m_tip": Range(0.0, 10.0, "kg"),
    "I_tip": Range(0.0, 1.0, "kg.m2"), "l_rect": Range(0.0, 1.0, "m"),
    "k": Range(0.0, 100.0, "N.m/rad"), "d": Range(0.0, 100.0, "N.m.s/rad"), "alpha": Range(1e-5, 10.0, "N.m/psi"),
    "psi": Range(-6.3, 6.3, "rad"), "g": Range(0.0, 100.0, "m/s2"), "gravity_angle_deg": Range(-360.0, 360.0, "deg"),
    "tau_reg_s": Range(1e-4, 10.0, "s"), "p_max_psi": Range(0.1, 200.0, "psi"),
    "obstacle_deg": Range(-180.0, 180.0, "deg"), "contact_stiffness": Range(0.0, 1e10, "N/m"),
    "contact_damping": Range(0.0, 1e4, "N.s/m"), "theta_s": Range(1e-6, 1.0, "rad"), "h_max_s": Range(1e-6, 1.0, "s"),
    "fabric_hyst_torque": Range(0.0, 1.0, "N.m"), "fabric_hyst_theta": Range(1e-4, 1.0, "rad"),
    "k_bend": Range(0.0, 100.0, "N.m/rad3"), "k_press_per_psi": Range(0.0, 4.0, "N.m/rad/psi"),
    "reg_deadband_psi": Range(0.0, 5.0, "psi"), "reg_rate_psi_s": Range(1.0, 1e5, "psi/s", off=0.0),
    "reg_hyst_psi": Range(0.0, 5.0, "psi"), "reg_hyst_memory_psi": Range(1e-3, 10.0, "psi"),
}


def check_ranges(values: Mapping[str, float], source: str) -> None:
    """Raise :class:`~softseg.SoftsegError` (one line: ``source``, the parameter, its value, the range) for the
    first parameter of ``values`` outside :data:`RANGES`."""
    for name, x in values.items():
        if name in RANGES:
            RANGES[name].check(x, f"{source}: parameter '{name}'")
