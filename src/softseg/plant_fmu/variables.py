"""The one table of the segment FMU's variables.

Everything that names a plant variable is generated from :data:`VARIABLES`:
the FMU's ``modelDescription.xml`` (FMI 2.0 and 3.0), the C value-reference
table (``c/generated/model_config.[ch]``), and the Python defaults
(:data:`DEFAULT_PARAMETERS`).  Variable names are an interface that users and
later modules script against; change them only with care.

Units: SI and radians inside; chamber pressures in psi.  Names of variables
whose unit is not SI carry the unit (``p_max_psi``, ``obstacle_deg``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "Variable",
    "VARIABLES",
    "PARAMETERS",
    "RELATIONS",
    "STATES",
    "INPUTS",
    "OUTPUTS",
    "DEFAULT_PARAMETERS",
    "EFFECT_PARAMETERS",
    "EFFECT_STATES",
    "by_name",
]


@dataclass(frozen=True)
class Variable:
    """One FMU variable.

    ``causality`` is one of independent, parameter, input, output, local;
    ``variability`` one of fixed, continuous; ``initial`` one of exact,
    calculated or "" (none); ``derivative_of`` names the state a derivative
    variable belongs to.  ``provenance`` says where a default comes from
    (draft / literature / assumed), with the reasoning in docs/model.md.
    """

    name: str
    causality: str
    variability: str
    initial: str
    unit: str
    start: float | None
    description: str
    provenance: str = ""
    derivative_of: str = ""
    lower: str = ""  # "", ">0" or ">=0": checked by the FMU and by Parameters
    nominal: float | None = None  # magnitude for the importer's error control (states)
    maximum: float | None = None  # declared max in the model description (min comes from lower)
    minimum: float | None = None  # declared min where there is no checked lower bound
    type: str = "Real"  # "Real" (FMI 3 Float64) or "Boolean" (stored as 0.0/1.0 in the C value table)

    @property
    def is_state(self) -> bool:
        return self.causality == "output" and self.initial == "exact"

    @property
    def declared_min(self) -> float | None:
        """The model description's ``min``: 0 for a checked lower bound (FMI min is inclusive)."""
        return 0.0 if self.lower else self.minimum


def _p(name, unit, start, description, provenance, lower=""):
    return Variable(name, "parameter", "fixed", "exact", unit, float(start), description, provenance,
                    lower=lower)


def _state(name, unit, start, description, provenance, lower="", nominal=None):
    return Variable(name, "output", "continuous", "exact", unit, float(start), description, provenance,
                    lower=lower, nominal=nominal)


def _out(name, unit, description, minimum=None, maximum=None):
    return Variable(name, "output", "continuous", "calculated", unit, None, description,
                    minimum=minimum, maximum=maximum)


def _in(name, unit, start, description, minimum=None, maximum=None, type="Real"):
    # FMI: only a Real may be continuous; a Boolean input changes at discrete instants (between steps)
    return Variable(name, "input", "continuous" if type == "Real" else "discrete", "", unit, float(start),
                    description, minimum=minimum, maximum=maximum, type=type)


def _der(state, unit):
    return Variable(f"der({state})", "local", "continuous", "calculated", unit, None,
                    f"time derivative of {state}", derivative_of=state)


#: Value reference = position in this tuple.  VR 0 must stay "time".
VARIABLES: tuple[Variable, ...] = (
    Variable("time", "independent", "continuous", "", "s", None, "simulation time"),
    # -- states (outputs whose start values the user may set) --------------
    _state("theta", "rad", 0.0, "bending angle in the bending plane", "assumed: straight start",
           nominal=0.2),
    _state("theta_dot", "rad/s", 0.0, "bending rate", "assumed: at rest", nominal=1.0),
    _state("p_1_psi", "psi", 1.0, "chamber 1 pressure (regulator output)", "draft: 1 psi pre-inflation", ">=0",
           nominal=10.0),
    _state("p_2_psi", "psi", 1.0, "chamber 2 pressure (regulator output)", "draft: 1 psi pre-inflation", ">=0",
           nominal=10.0),
    _state("p_3_psi", "psi", 1.0, "chamber 3 pressure (regulator output)", "draft: 1 psi pre-inflation", ">=0",
           nominal=10.0),
    # -- inputs -------------------------------------------------------------
    _in("p_cmd_1_psi", "psi", 1.0, "chamber 1 pressure command to the regulator"),
    _in("p_cmd_2_psi", "psi", 1.0, "chamber 2 pressure command to the regulator"),
    _in("p_cmd_3_psi", "psi", 1.0, "chamber 3 pressure command to the regulator"),
    _in("obstacle_present", "1", 0.0, "true = the plate is in place, false = removed", type="Boolean"),
    # -- calculated outputs ---------------------------------------------------
    _out("tip_x", "m", "top-plate centre, base frame x (as the motion capture sees it)"),
    _out("tip_y", "m", "top-plate centre, base frame y"),
    _out("tip_z", "m", "top-plate centre, base frame z (segment axis, base to tip)"),
    _out("tau_ext", "N.m", "contact torque on the bending joint, J^T f_ext (eq 4)"),
    _out("in_contact", "1", "1 while the tip penetrates the plate in place, else 0",
         minimum=0.0, maximum=1.0),
    # -- parameters -------------------------------------------------------------
    _p("L", "m", 0.22, "length of the inextensible arc", "assumed: fabric segments 0.2-0.25 m", ">0"),
    _p("m", "kg", 0.08, "segment mass, a point at the chord midpoint",
       "assumed: segment 0.1-0.15 kg with plate", ">=0"),
    _p("m_tip", "kg", 0.04, "top plate and markers, a point at the tip", "assumed", ">=0"),
    _p("I_tip", "kg.m2", 2.5e-5, "top-plate inertia about the bending axis",
       "assumed: disc r=0.05 m, m_tip r^2/4", ">=0"),
    _p("l_rect", "m", 0.06, "side of the triangle the inextensible arc moves on (eq 1)", "assumed", ">=0"),
    _p("k", "N.m/rad", 0.4897, "bending stiffness", "draft: k0", ">=0"),
    _p("d", "N.m.s/rad", 0.8616, "bending damping", "draft: d0", ">=0"),
    _p("alpha", "N.m/psi", 1.2634 * math.pi / 180.0, "pressure-to-torque gain (eqs 5-6)",
       "draft: alpha0 = 1.2634 read with theta in degrees"),
    _p("psi", "rad", math.pi / 2.0, "bending plane: azimuth of the convex side (eq 6)",
       "assumed: chamber 3 drives positive bends"),
    _p("g", "m/s2", 9.81, "magnitude of gravity", "literature", ">=0"),
    _p("gravity_angle_deg", "deg", 0.0,
       "gravity direction in the bending plane; 0 = hanging (base to tip), 180 = upright", "assumed: hanging"),
    _p("tau_reg_s", "s", 0.1, "time constant of each pressure regulator", "assumed: proportional regulator", ">0"),
    _p("p_max_psi", "psi", 25.0, "chamber pressure limit (regulator output clamp)", "assumed", ">0"),
    _p("obstacle_deg", "deg", 10.0, "bending angle at which the tip first touches the plate", "assumed"),
    _p("contact_stiffness", "N/m", 10000.0, "plate penalty stiffness",
       "assumed: a wooden plate, 250x the segment", ">=0"),
    _p("contact_damping", "N.s/m", 5.0, "plate penalty damping (pushes only)", "assumed", ">=0"),
    _p("theta_s", "rad", 0.01, "width of the smooth sign tanh(theta/theta_s)", "assumed", ">0"),
    _p("h_max_s", "s", 1.0e-3, "largest RK4 substep inside a co-simulation step", "assumed: < 2.78 M/d", ">0"),
    # -- derivatives of the states (Model Exchange) ----------------------------
    _der("theta", "rad/s"),
    _der("theta_dot", "rad/s2"),
    _der("p_1_psi", "psi/s"),
    _der("p_2_psi", "psi/s"),
    _der("p_3_psi", "psi/s"),
    # -- unmodelled fabric effects (docs/model.md): every default switches its effect off exactly ----
    _state("tau_hyst", "N.m", 0.0, "fabric hysteresis torque (Dahl state), opposes the bending motion",
           "assumed: relaxed fabric", nominal=0.01),
    _state("p_hyst_1_psi", "psi", 0.0, "chamber 1 regulator: hysteresis of its pressure sensing (Dahl state)",
           "assumed: relaxed", nominal=0.1),
    _state("p_hyst_2_psi", "psi", 0.0, "chamber 2 regulator: hysteresis of its pressure sensing (Dahl state)",
           "assumed: relaxed", nominal=0.1),
    _state("p_hyst_3_psi", "psi", 0.0, "chamber 3 regulator: hysteresis of its pressure sensing (Dahl state)",
           "assumed: relaxed", nominal=0.1),
    _p("fabric_hyst_torque", "N.m", 0.0, "fabric hysteresis: torque amplitude of the Dahl loop (0 = off)",
       "assumed: off; lab fabric 0.02 N.m", ">=0"),
    _p("fabric_hyst_theta", "rad", 0.05, "fabric hysteresis: bend over which the loop torque builds up",
       "assumed: 3 deg", ">0"),
    _p("k_bend", "N.m/rad3", 0.0,
       "stiffening with bend: k_eff = k + k_bend theta^2 + k_press_per_psi pbar (pbar the mean chamber pressure)",
       "assumed: off; lab fabric 0.5", ">=0"),
    _p("k_press_per_psi", "N.m/rad/psi", 0.0, "stiffening with the mean chamber pressure (inflated fabric stiffens)",
       "assumed: off; lab fabric 0.015", ">=0"),
    _p("reg_deadband_psi", "psi", 0.0, "regulator dead band (sensitivity) on its error, C1 corners (0 = off)",
       "assumed: off; ITV sensitivity 0.2 % F.S.", ">=0"),
    _p("reg_rate_psi_s", "psi/s", 0.0, "regulator rate limit, smooth R tanh(rate/R) (0 = no limit)",
       "assumed: off", ">=0"),
    _p("reg_hyst_psi", "psi", 0.0, "regulator hysteresis: half-width of its command-to-pressure loop (0 = off)",
       "assumed: off; ITV hysteresis 0.5 % F.S.", ">=0"),
    _p("reg_hyst_memory_psi", "psi", 0.1, "regulator hysteresis: pressure change over which the loop reverses",
       "assumed", ">0"),
    _der("tau_hyst", "N.m/s"),
    _der("p_hyst_1_psi", "psi/s"),
    _der("p_hyst_2_psi", "psi/s"),
    _der("p_hyst_3_psi", "psi/s"),
)

#: Parameters of the unmodelled effects (all off at their defaults).
EFFECT_PARAMETERS: tuple[str, ...] = ("fabric_hyst_torque", "fabric_hyst_theta", "k_bend", "k_press_per_psi",
                                      "reg_deadband_psi", "reg_rate_psi_s", "reg_hyst_psi", "reg_hyst_memory_psi")
#: States of the unmodelled effects (start 0; they stay 0 while their effect is off).
EFFECT_STATES: tuple[str, ...] = ("tau_hyst", "p_hyst_1_psi", "p_hyst_2_psi", "p_hyst_3_psi")

if VARIABLES[0].name != "time":  # the C glue keeps v[0] equal to the instance time
    raise AssertionError("value reference 0 must be time")

#: Relations between parameters, as expressions valid in both C and Python.
RELATIONS: tuple[tuple[str, str], ...] = (
    ("m * L * L / 16 + m_tip * L * L / 4 + I_tip > 0", "the inertia m(0) must be positive"),
    ("l_rect / 1.7320508075688772 < L / 3.141592653589793",
     "the offset r = l_rect/sqrt(3) must stay below the arc radius L/theta up to theta = pi"),
)

PARAMETERS = tuple(v for v in VARIABLES if v.causality == "parameter")
STATES = tuple(v for v in VARIABLES if v.is_state)
INPUTS = tuple(v for v in VARIABLES if v.causality == "input")
OUTPUTS = tuple(v for v in VARIABLES if v.causality == "output")

#: Default parameter values by name (SI, radians, psi as the names say).
DEFAULT_PARAMETERS: dict[str, float] = {v.name: v.start for v in PARAMETERS}

_BY_NAME = {v.name: (i, v) for i, v in enumerate(VARIABLES)}


def by_name(name: str) -> tuple[int, Variable]:
    """Return ``(value_reference, variable)`` for a variable name.

    Raises
    ------
    KeyError
        With the unknown name and the known ones.
    """
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown FMU variable {name!r}; known: {', '.join(_BY_NAME)}") from None
