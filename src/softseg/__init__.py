"""softseg: an open design tool for pneumatic fabric soft-arm segments.

Subpackages, with dependencies pointing one way only (``plant_fmu`` <- ``realtime`` <- ``deploy`` <- ``design``
<- ``live`` <- ``reports`` <- ``workflows``; docs/architecture.md):

* :mod:`softseg.plant_fmu` -- the segment model (written once, symbolically) and the portable plant FMU built
  from it;
* :mod:`softseg.realtime` -- what runs on the rig's Raspberry Pis (the standard library, numpy, smbus2);
* :mod:`softseg.deploy` -- the workstation's rig tooling: ``softseg deploy`` and ``rig status``;
* :mod:`softseg.design` -- simulation, identification, tuning, sweeps and the envelope, the virtual rig, the
  report's pipeline;
* :mod:`softseg.live` -- the browser views (Bokeh);
* :mod:`softseg.reports` -- the PDF report;
* :mod:`softseg.workflows` -- one library call per command, which the command line (:mod:`softseg.cli`) and
  :mod:`softseg.api` stand on.

Shared by every layer (the standard library only): :mod:`softseg.errors`, :mod:`softseg.files`,
:mod:`softseg.ranges`, :mod:`softseg.native` (the one native build) and :mod:`softseg.accel` (the compiled
controllers' finder).
"""

from softseg import accel as _accel
from softseg.errors import SoftsegError

_accel.install_finder()   # the compiled controllers when built (softseg.accel); a no-op on the Pi

__version__ = "0.1.0"
__all__ = ["SoftsegError", "__version__"]
