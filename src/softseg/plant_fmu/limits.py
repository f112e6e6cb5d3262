"""Physical plausibility of the plant parameters, beyond the bounds of the variable table.

The variable table (:mod:`softseg.plant_fmu.variables`) gives each parameter
a sign (``>0``, ``>=0``); some values that pass it still describe no segment:
a non-positive pressure-to-torque gain bends the wrong way, a massless
segment or a plate without inertia make the inertia vanish somewhere and the
model stiff beyond any substep.  :data:`PHYSICAL` is the list; the FMU holds
the same table by hand (``c/model.c``, ``model_check_physical``) and a test
checks that both refuse exactly these.  Stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from softseg.errors import SoftsegError

__all__ = ["PHYSICAL", "check_physical"]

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
