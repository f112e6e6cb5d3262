"""softseg: an open design tool for pneumatic fabric soft-arm segments.

Subpackages, with dependencies pointing one way only
(``plant_fmu`` <- ``realtime`` <- ``design`` <- ``reports``):

* :mod:`softseg.plant_fmu` -- the segment model (written once, symbolically)
  and the portable plant FMU built from it;
* :mod:`softseg.realtime` -- what runs on the rig's Raspberry Pis;
* :mod:`softseg.design` -- identification, gain design, co-simulation;
* :mod:`softseg.reports` -- the PDF report;
* :mod:`softseg.workflows` -- one library call per command, which the command line (:mod:`softseg.cli`) and
  :mod:`softseg.api` stand on.
"""

from softseg import accel as _accel
from softseg.errors import SoftsegError

_accel.install_finder()   # the compiled controllers when built (softseg.accel); a no-op on the Pi

__version__ = "0.1.0"
__all__ = ["SoftsegError", "__version__"]
