"""Simulation: the draft's experiments as scenarios, the one FMU driver, the co-simulation and its verdict.

``scenario`` (the experiments and plant files), ``fmu_instance`` (the one FMU driver), ``closed_loop`` (the
co-simulation's compiled master loop, part of ``cosim``), ``cosim`` (one closed-loop run and Table 2),
``metrics`` (NP, MPO, tracking, chattering) and ``verdict`` (ok / failed / diverged: did the run do its task).
"""

__all__: list[str] = []
