"""The workstation's design work, by concept.

``simulation`` (the draft's experiments, the one FMU driver, the co-simulation, metrics and the task verdict),
``identification`` (eq 21's excitation, the reduced model, the grey-box fit, params.toml), ``tuning`` (the box,
the linear loop and its margins, the describing function, gain and threshold selection, verification),
``sweep`` (robustness sweeps on Dask and the operating envelope), ``virtual`` (the rig's programs against the
FMU), ``pipeline`` (everything the report shows, computed apart from its drawing), ``plotting`` (the figures of
one run, metrics file or sweep) and ``localweb`` (the local web servers' guard).
"""

__all__: list[str] = []
