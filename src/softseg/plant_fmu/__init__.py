"""The segment model and the portable plant FMU.

* :mod:`~softseg.plant_fmu.variables` -- the one table of FMU variables;
* :mod:`~softseg.plant_fmu.symbolic` -- the physics, written once (sympy; only
  for code generation);
* ``generated.segment_math`` / ``generated.segment_numpy`` -- the model as
  Python functions (scalar and vectorised);
* :mod:`~softseg.plant_fmu.model` -- parameters, right-hand side, reference RK4;
* :mod:`~softseg.plant_fmu.build` / :mod:`~softseg.plant_fmu.check` -- the FMU.

Importing this package needs only numpy (no sympy, fmpy or scipy).
"""

from softseg.plant_fmu.generated import segment_math, segment_numpy
from softseg.plant_fmu.model import Parameters, rhs, rk4_step, static_theta

__all__ = ["Parameters", "segment_math", "segment_numpy", "rhs", "rk4_step", "static_theta"]
