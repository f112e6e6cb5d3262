"""Identification, gain design, co-simulation and robustness (later issues)."""

__all__: list[str] = []
