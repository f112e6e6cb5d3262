"""Design on this machine: identification, the linear loop and its margins, gain selection, co-simulation.

Modules: ``scenario`` and ``metrics`` (the draft's experiments), ``fmu_instance`` (the one FMU driver),
``cosim`` (the co-simulation master), ``excitation``, ``reduced_model`` and ``identification`` (eq 21 and the
grey-box fit), ``linearize``, ``loop`` and
``describing`` (python-control analysis), ``tuning`` (``softseg design``).
"""

__all__: list[str] = []
