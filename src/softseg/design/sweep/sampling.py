"""What a sweep draws and what defines it: the samples of the uncertainty box and the identity header.

Part of :mod:`softseg.design.sweep` (the package docstring and docs/sweeps.md say how a sweep works).
"""

from __future__ import annotations

import datetime
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from softseg import __version__
from softseg.design.simulation.scenario import PlantOverride, Scenario, load_scenario, scenario_to_dict
from softseg.errors import SoftsegError
from softseg.files import default_out
from softseg.plant_fmu import Parameters
from softseg.ranges import MAX_SWEEP_SAMPLES, check_work
from softseg.realtime.controllers import CONTROLLERS
from softseg.realtime.gains import CORNER_NAMES, Bounds, Gains, box_corners, box_point, gains_hash, load_gains
from softseg.realtime.params import load_params

__all__ = ["FORMAT_VERSION", "METRICS", "SUMMARY_METRICS", "STATUSES", "IDENTITY_KEYS", "CORNERS", "Sample",
           "named_plants", "SweepSpec", "box_samples", "default_sweep_path", "check_int"]

#: Version of the file layout (the header's ``softseg_sweep``).
FORMAT_VERSION = 1
#: The metrics of an "ok" line, from :func:`softseg.design.simulation.metrics.compute_metrics`
#: (``detection_delay_s`` = contact_detected_s - contact_onset_s, ``chatter_*`` from its ``chatter``).
METRICS = ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "saturation_fraction", "contact_onset_s",
           "contact_detected_s", "detection_delay_s", "recovered_s", "chatter_deg", "chatter_hz",
           "evidence_max_nm", "evidence_off_path_max_nm", "mismatch_excess")
#: The metrics :func:`summarize` reports, larger being worse for each (``wall_time_s`` from the line itself).
SUMMARY_METRICS = ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "saturation_fraction", "contact_detected_s",
                   "detection_delay_s", "recovered_s", "chatter_deg", "wall_time_s")
#: What a sample's ``status`` can be: the run's verdict (:data:`softseg.design.simulation.verdict.STATUSES`: ``ok``,
#: ``failed`` with its reasons in ``error`` and its metrics kept, ``diverged``), ``error`` (the run raised), or
#: ``infeasible`` (not run: the task cannot be done on that plant).
STATUSES = ("ok", "failed", "diverged", "error", "infeasible")
#: Header keys that must match for a file to be resumed.
IDENTITY_KEYS = ("softseg_sweep", "controller", "observer_input", "scenario", "gains_sha256", "nominal", "box",
                 "seed", "fmu_sha256")

CORNERS = CORNER_NAMES


# --------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class Sample:
    """One plant of the box.

    Attributes
    ----------
    id : str
        ``"random:<index>"``, ``"corner:<name>"`` or a named plant's name (``"nominal"``, ``"lab-fabric"``:
        :func:`named_plants`); stable across runs.
    index : int or None
        Row of the seeded draw; None for a corner or a named plant.
    k, d, alpha : float
        The true plant's stiffness [N.m/rad], damping [N.m.s/rad] and actuation gain [N.m/psi].
    effects : tuple of (str, float)
        The unmodelled fabric effects of a named plant (``PlantOverride`` keys, docs/model.md); empty: the
        scenario's own.
    """

    id: str
    index: int | None
    k: float
    d: float
    alpha: float
    effects: tuple[tuple[str, float], ...] = ()

    def plant(self) -> PlantOverride:
        """The scenario's ``[plant]`` table for this sample (its effects, when it has them, replace the table's)."""
        return PlantOverride(k=self.k, d=self.d, alpha=self.alpha, **dict(self.effects))

    def as_dict(self) -> dict[str, Any]:
        out = {"id": self.id, "index": self.index, "k": self.k, "d": self.d, "alpha": self.alpha}
        if self.effects:
            out["effects"] = dict(self.effects)
        return out


def named_plants(nominal: Parameters, fabric: PlantOverride | None = None) -> list[Sample]:
    """The box's nominal plant (``"nominal"``) and, given its ``[plant]`` table, the lab fabric (``"lab-fabric"``:
    the nominal k, d, alpha with the fabric's unmodelled effects): the plants every verification runs besides the
    box's corners and samples."""
    out = [Sample("nominal", None, nominal.k, nominal.d, nominal.alpha)]
    if fabric is not None:
        effects = tuple(sorted((k, v) for k, v in fabric.as_dict().items() if k not in ("k", "d", "alpha")))
        out.append(Sample("lab-fabric", None, nominal.k, nominal.d, nominal.alpha, effects))
    return out


def check_int(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise SoftsegError(f"{name} = {value!r} must be an integer")
    if value < minimum:
        raise SoftsegError(f"{name} = {value!r} must be >= {minimum}")
    return int(value)


def box_samples(n: int, seed: int = 0, nominal: Parameters | None = None, bounds: Bounds | None = None,
                corners: bool = False) -> list[Sample]:
    """The plants of a sweep: ``n`` drawn uniformly from the box, then (optionally) its 8 corners.

    Parameters
    ----------
    n : int
        Number of random plants, >= 0.
    seed : int
        Seed of ``numpy.random.default_rng``, >= 0.
    nominal : Parameters, optional
        Centre of the box (default: the documented plant).
    bounds : Bounds, optional
        Half-widths of the box (default: the draft's bounds).
    corners : bool
        Also the eight corners (k0 -+ dk, d0 -+ dd, alpha0 -+ dalpha).

    Returns
    -------
    list of Sample
        Random samples by index, then the corners in the order of
        :func:`softseg.design.tuning.loop.uncertainty_corners`.

    Examples
    --------
    >>> from softseg.design.sweep import box_samples
    >>> s = box_samples(3, seed=0, corners=True)
    >>> [x.id for x in s][:4], len(s)
    (['random:0', 'random:1', 'random:2', 'corner:soft-light-weak'], 11)
    >>> box_samples(5)[:3] == box_samples(3)   # sample i does not depend on n
    True
    """
    n = check_int(n, "samples", 0)
    check_work(n, MAX_SWEEP_SAMPLES, "samples", "samples", "one line of the sweep file each: bounded before the draw")
    seed = check_int(seed, "seed", 0)
    P, B = nominal or Parameters(), bounds or Bounds()
    # one array, drawn row by row: row i is the same whatever n is (and as the report's historical loop); each
    # row a point of the box's unit cube (k, d, alpha; or k/alpha, d/alpha, alpha for a "ratios" box)
    u = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3))
    out = [Sample(f"random:{i}", i, *box_point(P, B, (a, b, c))) for i, (a, b, c) in enumerate(u.tolist())]
    if corners:
        out += [Sample(f"corner:{name}", None, *kda) for name, kda in box_corners(P, B).items()]
    return out


# --------------------------------------------------------------------------- what defines a sweep
@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs: controller, scenario, gains, the box (nominal plant and bounds) and the seed.

    Build it with :meth:`create`, which loads names and files and checks every value.
    """

    controller: str
    scenario: Scenario
    gains: Gains
    nominal: Parameters
    bounds: Bounds
    seed: int = 0
    observer_input: str | None = None
    box_source: str | None = None   # Box.describe() of a declared box, for the header (not its identity)

    @classmethod
    def create(cls, controller: str, scenario: str | os.PathLike | Scenario, *,
               gains: str | os.PathLike | Gains | None = None, params: str | os.PathLike | None = None,
               nominal: Parameters | None = None, bounds: Bounds | None = None, seed: int = 0,
               observer_input: str | None = None, box=None) -> SweepSpec:
        """Load and check a sweep's definition.

        Parameters
        ----------
        controller : {"smc", "smcndo", "smcwndos"}
        scenario : "free", "object", a scenario TOML path or a Scenario
        gains : controller.toml path or Gains, optional
            Default: the documented gains.
        params : params.toml path, optional
            ``softseg identify``'s output: the nominal plant and the bounds.
        nominal, bounds : Parameters, Bounds, optional
            Override the centre and half-widths (default: from `params`, else
            the documented plant and the draft's bounds, as ``softseg design``).
        seed : int
        observer_input : {"commanded", "applied"}, optional
        box : softseg.design.tuning.box.Box, optional
            The declared box (``--box``): its nominal and half-widths unless
            `nominal` / `bounds` are given; its description goes into the header.

        Raises
        ------
        SoftsegError
            Unknown controller, unreadable or invalid file, a negative seed, a
            box reaching non-physical plants (k or d < 0, alpha <= 0).
        """

        if controller not in CONTROLLERS:
            raise SoftsegError(f"unknown controller {controller!r}; choose one of {', '.join(CONTROLLERS)}")
        if observer_input not in (None, "commanded", "applied"):
            raise SoftsegError(f"observer input must be 'commanded' or 'applied', not {observer_input!r}")
        seed = check_int(seed, "seed", 0)
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        g = gains if isinstance(gains, Gains) else load_gains(gains)
        if box is not None:
            nominal, bounds = nominal or box.nominal, bounds or box.bounds
        if params is not None:
            p_nominal, b = load_params(params)
            nominal = nominal or p_nominal
            bounds = bounds or Bounds(**b)
        spec = cls(controller, sc, g, nominal or Parameters(), bounds or Bounds(), seed, observer_input,
                   None if box is None else box.describe())
        spec._check_box()
        return spec

    def _check_box(self) -> None:
        P, B = self.nominal, self.bounds
        for key in ("delta_k", "delta_d", "delta_alpha", "delta_k_per_alpha", "delta_d_per_alpha"):
            delta = getattr(B, key)
            if not (math.isfinite(delta) and delta >= 0):
                raise SoftsegError(f"box: {key} = {delta!r} must be a finite number >= 0")
        for name, (k, d, alpha) in box_corners(P, B).items():
            for key, v, low in (("k", k, 0.0), ("d", d, 0.0), ("alpha", alpha, None)):
                if (low is not None and v < low) or (low is None and v <= 0):
                    rule = "< 0" if low is not None else "<= 0"
                    raise SoftsegError(f"box: {key} = {v:.6g} {rule} at its corner {name} ({B.shape} box): the box "
                                       "holds non-physical plants (narrow the bounds)")

    def box(self) -> dict[str, float]:
        """Centre and half-widths: ``k, d, alpha, delta_k, delta_d, delta_alpha``."""
        P, B = self.nominal, self.bounds
        out = {"k": P.k, "d": P.d, "alpha": P.alpha, "delta_k": B.delta_k, "delta_d": B.delta_d,
               "delta_alpha": B.delta_alpha}
        if B.shape != "independent":   # the draft's box keeps the header it always had (resume of older files)
            out.update(shape=B.shape, delta_k_per_alpha=B.delta_k_per_alpha, delta_d_per_alpha=B.delta_d_per_alpha)
        return out

    def samples(self, n: int, corners: bool = False, named: Sequence[Sample] = ()) -> list[Sample]:
        """The ``named`` plants, then :func:`box_samples` of this box and seed."""
        ids = [s.id for s in named]
        if len(set(ids)) != len(ids) or any(i.startswith(("random:", "corner:")) for i in ids):
            raise SoftsegError(f"named plants {ids}: each needs its own name, not random:... or corner:...")
        return [*named, *box_samples(n, self.seed, self.nominal, self.bounds, corners)]

    def header(self, fmu_sha256: str | None) -> dict[str, Any]:
        """The file's first line (the :data:`IDENTITY_KEYS` and provenance)."""

        return {"softseg_sweep": FORMAT_VERSION, "controller": self.controller, "observer_input": self.observer_input,
                "scenario": scenario_to_dict(self.scenario), "gains_sha256": gains_hash(self.gains),
                "nominal": self.nominal.as_dict(), "box": self.box(), "seed": self.seed, "fmu_sha256": fmu_sha256,
                "sampling": "random:i = row i of numpy default_rng(seed).uniform(-1, 1, (n, 3)) scaled into the box",
                "box_source": self.box_source or "the draft's bounds around the documented plant, or params.toml's",
                "feasibility": "corners at which the task cannot be done are recorded as infeasible, not run "
                               "(softseg.design.tuning.box.infeasible_reason)",
                "softseg_version": __version__,
                "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}


def default_sweep_path(spec: SweepSpec) -> Path:
    """``./softseg-out/sweep/<controller>_<scenario>.jsonl``."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", spec.scenario.name).strip("-") or "scenario"
    return default_out("sweep", f"{spec.controller}_{name}.jsonl")
