"""The ``params.toml`` file: what ``softseg identify`` writes and every controller reads back.

One reader for the workstation and the Pi: the identified k, d, alpha and their plant box at the top, the
known plant in ``[model]``, and the fit, confidence and per-trial tables the identification adds (the writer
is :func:`softseg.design.identification.write_params`; the keys and units are in docs/design.md, "Output").
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from softseg.errors import SoftsegError
from softseg.files import read_toml
from softseg.plant_fmu import Parameters, variables
from softseg.plant_fmu.limits import RANGES as PLANT_RANGES
from softseg.ranges import Range

__all__ = ["ESTIMATED", "UNITS", "BOUND_KEYS", "BOUND_RANGES", "load_params"]

#: The estimated parameters, in the order of the identification's estimates.
ESTIMATED = ("k", "d", "alpha")
#: Units of the estimated parameters (docs/model.md).
UNITS = {"k": "N.m/rad", "d": "N.m.s/rad", "alpha": "N.m/psi"}
#: The plant box's half-widths at the top of the file (absolute, in :data:`UNITS`).
BOUND_KEYS = ("delta_k", "delta_d", "delta_alpha")
#: Their ranges: those of controller.toml's ``[bounds]`` (softseg.realtime.gains.RANGES, which a design over this
#: box writes; tests/test_limits.py checks they are the same); k, d and alpha take the plant's
#: (plant_fmu.limits.RANGES).
BOUND_RANGES: dict[str, Range] = {"delta_k": Range(0.0, 100.0, UNITS["k"]), "delta_d": Range(0.0, 100.0, UNITS["d"]),
                                  "delta_alpha": Range(0.0, 1.0, UNITS["alpha"])}

_TOP_KEYS = ESTIMATED + BOUND_KEYS
_TOP_OPTIONAL = {"provenance", "fit", "model", "truth", "trial", "plant_box", "confidence"}
_FIT_KEYS = {"model", "method", "n_trials", "nrmse_max", "nrmse_min", "elapsed_s", "coverage", "covers_task",
             "task_deg", "theta_min_deg", "theta_max_deg", "u_min_psi", "u_max_psi", "theta_static_min_deg",
             "theta_static_max_deg", "start", "search_box_k", "search_box_d", "search_box_alpha", "notes"}
# the two tables that keep the plant box and the estimator confidence apart (older files have neither)
_PLANT_BOX_KEYS = {"method", "units", "delta_k_pct", "delta_d_pct", "delta_alpha_pct", "shape", "delta_k_per_alpha",
                   "delta_d_per_alpha"}
#: The box's shape (``[plant_box] shape``; a file without it holds the draft's independent box).
_SHAPES = ("independent", "ratios")
_CONFIDENCE_KEYS = {"method", "units", "conf_k", "conf_d", "conf_alpha", "conf_k_pct", "conf_d_pct", "conf_alpha_pct"}
_TRIAL_KEYS = {"name", "file", "sha256", "k", "d", "alpha", "theta0_rad", "nrmse", "std_rel_k", "std_rel_d",
               "std_rel_alpha", "theta_min_deg", "theta_max_deg", "n_samples", "duration_s"}


def _number(src: str, key: str, v: object, positive: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SoftsegError(f"{src}: {key} = {v!r} is not a finite number")
    if positive and not v > 0 or not positive and not v >= 0:
        raise SoftsegError(f"{src}: {key} = {v!r} must be {'> 0' if positive else '>= 0'}")
    # then the documented range of the key, when it has one (alpha = 1e308 made the allocator's command infinite)
    rng = PLANT_RANGES.get(key) or BOUND_RANGES.get(key)
    return float(v) if rng is None else float(rng.check(v, f"{src}: {key}"))


def _check_tables(src: str, d: dict) -> None:
    known_truth = set(variables.DEFAULT_PARAMETERS) | {"noise_deg", "source"}
    for table, known in (("fit", _FIT_KEYS), ("truth", known_truth), ("plant_box", _PLANT_BOX_KEYS),
                         ("confidence", _CONFIDENCE_KEYS)):
        if table in d:
            if not isinstance(d[table], dict):
                raise SoftsegError(f"{src}: [{table}] must be a table")
            for key in d[table]:
                if key not in known:
                    raise SoftsegError(f"{src}: unknown key {key!r} in [{table}]")
    trials = d.get("trial", [])
    if not isinstance(trials, list):
        raise SoftsegError(f"{src}: trial must be an array of tables [[trial]]")
    for i, t in enumerate(trials, start=1):
        if not isinstance(t, dict):
            raise SoftsegError(f"{src}: [[trial]] {i} must be a table")
        for key in t:
            if key not in _TRIAL_KEYS:
                raise SoftsegError(f"{src}: unknown key {key!r} in [[trial]] {i}")


# Any: Parameters is a dataclass made at import time, which mypy cannot use as a type
def load_params(path: str | os.PathLike) -> tuple[Any, dict[str, float]]:
    """Read ``params.toml`` back.

    Returns
    -------
    (Parameters, dict)
        The plant: ``[model]`` with the nominal k, d, alpha; and the bounds
        ``{"delta_k", "delta_d", "delta_alpha"}`` (absolute, docs/model.md units).

    Raises
    ------
    SoftsegError
        One line naming the file and the key: unreadable file, invalid TOML,
        missing or unknown key, non-number, k, d, alpha not > 0 or a bound < 0.

    Examples
    --------
    >>> P, bounds = load_params("params.toml")      # doctest: +SKIP
    >>> P.k, bounds["delta_k"]                       # doctest: +SKIP
    """
    path = Path(path)
    src = str(path)
    d = read_toml(path, "parameters")
    for key in d:
        if key not in _TOP_KEYS and key not in _TOP_OPTIONAL:
            raise SoftsegError(f"{src}: unknown key {key!r}")
    for key in _TOP_KEYS:
        if key not in d:
            raise SoftsegError(f"{src}: missing key {key!r}")
    vals = {k: _number(src, k, d[k], k in ESTIMATED) for k in _TOP_KEYS}
    _check_tables(src, d)
    model = d.get("model", {})
    if not isinstance(model, dict):
        raise SoftsegError(f"{src}: [model] must be a table")
    for key in ESTIMATED:
        if key in model:
            raise SoftsegError(f"{src}: [model] {key} belongs at the top level (the identified value)")
    # Parameters is a dataclass made at import time (make_dataclass): mypy does not see its methods
    P = Parameters.from_mapping({**model, **{k: vals[k] for k in ESTIMATED}}, f"{src}: [model]")  # type: ignore[attr-defined]
    return P, {k: vals[k] for k in BOUND_KEYS} | _shape(src, d.get("plant_box", {}))


def _shape(src: str, box: dict) -> dict[str, Any]:
    """The box's shape and, for ``"ratios"``, the half-widths of k/alpha and d/alpha (nothing: the draft's box)."""
    shape = box.get("shape", "independent")
    if shape not in _SHAPES:
        raise SoftsegError(f"{src}: [plant_box] shape = {shape!r} must be one of {', '.join(_SHAPES)}")
    if shape == "independent":
        return {}
    out: dict[str, Any] = {"shape": shape}
    for key in ("delta_k_per_alpha", "delta_d_per_alpha"):
        if key not in box:
            raise SoftsegError(f"{src}: [plant_box] {key} is missing (shape = \"ratios\" needs it)")
        out[key] = _number(src, f"[plant_box] {key}", box[key], False)
    return out
