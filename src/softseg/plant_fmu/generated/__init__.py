"""Code generated from :mod:`softseg.plant_fmu.symbolic` -- do not edit.

``segment_math`` (scalar, ``math``) and ``segment_numpy`` (vectorised) hold
the same functions; regenerate both with
``PYTHONPATH=src python -m softseg.plant_fmu.codegen``.
"""
