"""Tuning: the linearised loop, its margins over the box, and the gains ``softseg design`` chooses.

``box`` (the uncertainty box and its corners), ``linearize`` and ``loop`` (the python-control loop at an
operating point), ``describing`` (the sliding mode's chattering by describing function), ``gains`` (gain and
threshold selection, ``controller.toml``) and ``verify`` (co-simulation over the box and the envelope).
"""

__all__: list[str] = []
