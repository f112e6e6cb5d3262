"""Identification experiments: the sum-of-sines excitation of eq 21 and its plans.

:func:`make_plan` builds what the rig plays, per trial the three chamber-pressure commands (through the rig's
allocation) of a net actuation u of eq 21, as the draft wrote it (``"draft"``) or scaled so that the static
bend sweeps a chosen range (``"coverage"``); :func:`plan_coverage` and the strict CSV reader are re-exported
here.  Eq 21, the two kinds and the plan's files: docs/design.md, "Identification".

Examples
--------
>>> from softseg.design.identification.excitation import make_plan
>>> plan = make_plan("draft", n_trials=2, duration_s=20.0, seed=1)
>>> plan.n_trials, plan.trials[0].p_cmd_psi.shape
(2, (2001, 3))
>>> bool(plan.trials[0].u_psi.max() <= plan.u_max_floor_psi)
True
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softseg import __version__
from softseg.design.identification.coverage import (
    TASK_RANGE_DEG,
    Coverage,
    count_covering,
    plan_coverage,
    regulated_pressures,
)
from softseg.design.identification.numeric_csv import MIN_TRIAL_ROWS, MIN_TRIAL_S, read_numeric_csv
from softseg.design.plotting import no_mathtext
from softseg.errors import SoftsegError
from softseg.files import atomic_dir, csv_text, read_bytes, read_toml, toml_table
from softseg.plant_fmu import Parameters, segment_math
from softseg.ranges import (
    MAX_PLAN_SAMPLES,
    MIN_PLAN_TRIAL_S,
    PLAN_TRIAL_S,
    PLAN_TRIALS,
    SEED,
    Range,
    check_work,
)
from softseg.realtime.allocation import PressureAllocator
from softseg.realtime.columns import PLAN_COLUMNS

__all__ = [
    "FREQUENCIES_HZ",
    "TASK_RANGE_DEG",
    "PLAN_COLUMNS",
    "PlanTrial",
    "ExcitationPlan",
    "Coverage",
    "sum_of_sines",
    "make_plan",
    "write_plan",
    "load_plan",
    "plan_coverage",
    "count_covering",
    "static_u_psi",
    "regulated_pressures",
    "read_numeric_csv",
    "MIN_TRIAL_S",
    "MIN_TRIAL_ROWS",
    "MIN_PLAN_TRIAL_S",
    "PLAN_RANGES",
]

#: Eq 21's ten frequencies, evenly spaced in [0.001, 0.1] Hz.
FREQUENCIES_HZ: tuple[float, ...] = tuple(float(f) for f in np.linspace(0.001, 0.1, 10))

#: Columns of a plan's trial CSV.

_KINDS = ("draft", "coverage")
#: The ranges of make_plan's arguments and of plan.toml's keys (docs/rig.md, "Threat model and limits"); the
#: plan's total samples are bounded too (softseg.ranges.MAX_PLAN_SAMPLES, the work-size rule).
PLAN_RANGES: dict[str, Range] = {
    "n_trials": PLAN_TRIALS,
    "duration_s": PLAN_TRIAL_S,
    "sample_rate_hz": Range(5.0, 10_000.0, "Hz"),   # the identification's plausible sample rates
    "seed": SEED,
    "p_pre_psi": Range(0.0, 10.0, "psi"),           # controller.toml's [sensing] p_pre_psi
    "frequencies_hz": Range(0.0, 1000.0, "Hz", lo_open=True),
}
_DRAFT_AMP_PSI = 1.25
_DRAFT_OFFSET_PSI = 1.25


# ---------------------------------------------------------------------------------------------------- the signal


def sum_of_sines(t_s, amp_psi: float, offset_psi: float, frequencies_hz: Sequence[float],
                 phases_rad: Sequence[float]) -> np.ndarray:
    """Eq 21: ``sum_j amp sin(2 pi f_j t + phi_j) + offset`` [psi].

    Parameters
    ----------
    t_s : array_like
        Times [s].
    amp_psi, offset_psi : float
        Amplitude of every sine and the offset b_off [psi].
    frequencies_hz, phases_rad : sequence of float
        f_j [Hz] and phi_j [rad], of equal length.

    Returns
    -------
    ndarray
        u(t) [psi], the shape of ``t_s``.

    Examples
    --------
    >>> float(sum_of_sines(0.0, 1.0, 0.5, [0.1, 0.2], [0.0, 0.0]))
    0.5
    """
    t = np.asarray(t_s, dtype=float)
    f = np.asarray(frequencies_hz, dtype=float)
    ph = np.asarray(phases_rad, dtype=float)
    if f.shape != ph.shape:
        raise SoftsegError(f"sum_of_sines: {f.size} frequencies but {ph.size} phases")
    arg = 2.0 * np.pi * f.reshape((-1,) + (1,) * t.ndim) * t + ph.reshape((-1,) + (1,) * t.ndim)
    return offset_psi + amp_psi * np.sin(arg).sum(axis=0)


def static_u_psi(theta_rad: float, params: Parameters) -> float:
    """The net actuation u [psi] that holds the bend ``theta_rad`` at rest: (k theta + g(theta)) / alpha.

    Examples
    --------
    >>> from softseg.plant_fmu import Parameters
    >>> round(static_u_psi(0.0, Parameters()), 12)
    0.0
    """
    P = params
    if not P.alpha > 0:
        raise SoftsegError(f"static_u_psi: alpha = {P.alpha!r} must be > 0")
    return (P.k * theta_rad + segment_math.gravity(theta_rad, P)) / P.alpha


# ---------------------------------------------------------------------------------------------------- the plan


@dataclass(frozen=True, eq=False)
class PlanTrial:
    """One trial of a plan.

    Attributes
    ----------
    index : int
        1-based trial number.
    file : str
        Its CSV's name in the plan folder (``trial_01.csv``).
    amp_psi, offset_psi : float
        Amp and b_off of eq 21 [psi].
    phases_rad : tuple of float
        phi_j [rad], one per frequency.
    t_s : ndarray
        Sample times [s], from 0 to the duration inclusive.
    u_psi : ndarray
        Net actuation per sample [psi].
    p_cmd_psi : ndarray, shape (n, 3)
        The allocated chamber-pressure commands [psi].
    """

    index: int
    file: str
    amp_psi: float
    offset_psi: float
    phases_rad: tuple[float, ...]
    t_s: np.ndarray
    u_psi: np.ndarray
    p_cmd_psi: np.ndarray


@dataclass(frozen=True, eq=False)
class ExcitationPlan:
    """A set of eq-21 trials, ready to be written (:func:`write_plan`) and played.

    Attributes
    ----------
    kind : {"draft", "coverage"}
    seed : int
        Seed of the phases (``numpy.random.default_rng(seed)``, trial by trial).
    duration_s, sample_rate_hz : float
    frequencies_hz : tuple of float
    p_pre_psi : float
        Pre-inflation floor of the allocation [psi].
    params : Parameters
        The plant parameters the plan was made for (R(psi), p_max and, for
        ``"coverage"``, k, alpha and gravity).
    trials : tuple of PlanTrial
    theta_range_deg : (float, float) or None
        The static bend a ``"coverage"`` plan sweeps; None for ``"draft"``.
    provenance : str
    """

    kind: str
    seed: int
    duration_s: float
    sample_rate_hz: float
    frequencies_hz: tuple[float, ...]
    p_pre_psi: float
    params: Parameters
    trials: tuple[PlanTrial, ...]
    theta_range_deg: tuple[float, float] | None = None
    provenance: str = ""

    @property
    def n_trials(self) -> int:
        return len(self.trials)

    @property
    def p_max_psi(self) -> float:
        return self.params.p_max_psi

    @property
    def actuation_row(self) -> tuple[float, float, float]:
        """R(psi) [1]: u = R . p."""
        return tuple(float(r) for r in segment_math.actuation_row(self.params))

    @property
    def u_min_floor_psi(self) -> float:
        """The smallest u with every chamber in [p_pre, p_max] [psi]."""
        return self._allocator().u_min_floor

    @property
    def u_max_floor_psi(self) -> float:
        """The largest u with every chamber in [p_pre, p_max] [psi]."""
        return self._allocator().u_max_floor

    def _allocator(self) -> PressureAllocator:
        return _allocator(self.params, self.p_pre_psi)

    def coverage(self, params: Parameters | None = None, task_deg=TASK_RANGE_DEG) -> Coverage:
        """:func:`plan_coverage` of this plan."""
        return plan_coverage(self, params, task_deg)

    @no_mathtext
    def plot(self, fig=None):
        """Draw u(t) and the chamber commands of every trial; returns the matplotlib Figure."""
        from matplotlib.figure import Figure

        fig = fig or Figure(figsize=(10, 6), layout="constrained")
        ax_u, ax_p = fig.subplots(2, 1, sharex=True)
        for tr in self.trials:
            ax_u.plot(tr.t_s, tr.u_psi, lw=0.8, label=f"trial {tr.index}")
            ax_p.plot(tr.t_s, tr.p_cmd_psi, lw=0.6)
        ax_u.axhline(self.u_max_floor_psi, color="k", ls=":", lw=0.8)
        ax_u.axhline(self.u_min_floor_psi, color="k", ls=":", lw=0.8)
        ax_u.set_ylabel("u = R(psi) p [psi]")
        ax_u.set_title(f"{self.kind} plan (eq 21), seed {self.seed}")
        ax_p.set_ylabel("commands p_cmd [psi]")
        ax_p.set_xlabel("t [s]")
        if self.n_trials <= 10:
            ax_u.legend(fontsize="small", ncols=3)
        return fig


def _allocator(P: Parameters, p_pre_psi: float) -> PressureAllocator:
    try:
        return PressureAllocator(segment_math.actuation_row(P), p_pre_psi=p_pre_psi, p_max_psi=P.p_max_psi)
    except ValueError as exc:
        raise SoftsegError(str(exc)) from None


def _positive(name: str, x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or not x > 0:
        raise SoftsegError(f"make_plan: {name} = {x!r} must be a finite number > 0")
    return float(x)


def make_plan(kind: str = "draft", *, n_trials: int = 9, duration_s: float = 60.0, sample_rate_hz: float = 100.0,
              seed: int = 0, params: Parameters | None = None, theta_range_deg: tuple[float, float] = (0.0, 20.0),
              amp_psi: float | None = None, offset_psi: float | None = None, p_pre_psi: float = 1.0,
              frequencies_hz: Sequence[float] = FREQUENCIES_HZ) -> ExcitationPlan:
    """Make an identification plan (eq 21).

    Parameters
    ----------
    kind : {"draft", "coverage"}
        ``"draft"``: Amp = b_off = 1.25 psi (or ``amp_psi``, ``offset_psi``).
        ``"coverage"``: per trial, Amp and b_off such that the static bend of
        u sweeps ``theta_range_deg`` exactly on the sample grid.
    n_trials : int, optional
        Number of trials (default 9, as the draft).
    duration_s : float, optional
        Length of each trial [s] (default 60; at least 10).
    sample_rate_hz : float, optional
        Rate of the commands [Hz] (default 100; above twice the top frequency).
    seed : int, optional
        Seed of the phases, drawn uniformly in [0, 2 pi) trial by trial.
    params : Parameters, optional
        The plant (defaults: ``Parameters()``): R(psi) and p_max for the
        allocation; k, alpha and gravity for ``"coverage"``.
    theta_range_deg : (float, float), optional
        Static bend range of a ``"coverage"`` plan [deg] (default 0..20).
    amp_psi, offset_psi : float, optional
        Amp and b_off of a ``"draft"`` plan [psi] (default 1.25 each).
    p_pre_psi : float, optional
        Pre-inflation floor of the allocation [psi] (default 1, the draft's).
    frequencies_hz : sequence of float, optional
        f_j [Hz] (default :data:`FREQUENCIES_HZ`).

    Returns
    -------
    ExcitationPlan

    Raises
    ------
    SoftsegError
        A bad argument, or u leaving the range the allocation reaches with
        every chamber in [p_pre, p_max] (a one-line message with the numbers).

    Examples
    --------
    >>> plan = make_plan("coverage", n_trials=1, duration_s=30.0)
    >>> cov = plan.coverage()
    >>> round(cov.theta_static_max_deg, 6), cov.covers_task
    (20.0, True)
    """
    if kind not in _KINDS:
        raise SoftsegError(f"make_plan: kind must be one of {', '.join(_KINDS)}, not {kind!r}")
    n_trials = PLAN_RANGES["n_trials"].check(n_trials, "make_plan: n_trials")
    seed = PLAN_RANGES["seed"].check(seed, "make_plan: seed")
    duration_s = _positive("duration_s", duration_s)
    if duration_s < MIN_PLAN_TRIAL_S:
        raise SoftsegError(f"make_plan: duration_s = {duration_s:g}: a trial needs at least {MIN_PLAN_TRIAL_S:g} s "
                           f"(the {MIN_TRIAL_S:g} s identify needs, and the frames the rig loses at either end)")
    duration_s = PLAN_RANGES["duration_s"].check(duration_s, "make_plan: duration_s")
    fs = _positive("sample_rate_hz", sample_rate_hz)
    freqs = tuple(PLAN_RANGES["frequencies_hz"].check(_positive("frequency", float(f)), "make_plan: frequency")
                  for f in frequencies_hz)
    if not freqs:
        raise SoftsegError("make_plan: no frequencies")
    if fs <= 2.0 * max(freqs):
        raise SoftsegError(f"make_plan: sample_rate_hz = {fs:g} must exceed twice the top frequency {max(freqs):g} Hz")
    fs = PLAN_RANGES["sample_rate_hz"].check(fs, "make_plan: sample_rate_hz")
    n = int(round(duration_s * fs)) + 1
    # the work-size rule: every sample is a row of commands (and a model run in the coverage check)
    check_work(n_trials * n, MAX_PLAN_SAMPLES, f"make_plan: {n_trials} trials of {duration_s:g} s at {fs:g} Hz",
               "command samples", "fewer or shorter trials")
    if n < MIN_TRIAL_ROWS:
        raise SoftsegError(f"make_plan: a trial needs at least {MIN_TRIAL_S:g} s and {MIN_TRIAL_ROWS} samples, "
                           f"got {duration_s:g} s at {fs:g} Hz")
    P = params if params is not None else Parameters()
    alloc = _allocator(P, p_pre_psi)
    lo_ok, hi_ok = alloc.u_min_floor, alloc.u_max_floor
    t = np.arange(n) / fs
    rng = np.random.default_rng(seed)
    phases = [tuple(float(x) for x in rng.uniform(0.0, 2.0 * np.pi, len(freqs))) for _ in range(n_trials)]

    if kind == "draft":
        amp = _DRAFT_AMP_PSI if amp_psi is None else _positive("amp_psi", amp_psi)
        off = _DRAFT_OFFSET_PSI if offset_psi is None else float(offset_psi)
        if not math.isfinite(off):
            raise SoftsegError(f"make_plan: offset_psi = {offset_psi!r} is not finite")
        levels = [(amp, off)] * n_trials
        range_deg = None
    else:
        if amp_psi is not None or offset_psi is not None:
            raise SoftsegError("make_plan: a coverage plan chooses amp_psi and offset_psi itself; give theta_range_deg")
        lo_deg, hi_deg = (float(x) for x in theta_range_deg)
        if not (math.isfinite(lo_deg) and math.isfinite(hi_deg) and -90.0 < lo_deg < hi_deg < 90.0):
            raise SoftsegError(f"make_plan: theta_range_deg = {tuple(theta_range_deg)!r} must be increasing "
                               "within (-90, 90)")
        range_deg = (lo_deg, hi_deg)
        u_lo, u_hi = static_u_psi(math.radians(lo_deg), P), static_u_psi(math.radians(hi_deg), P)
        if u_hi < u_lo:
            raise SoftsegError(f"make_plan: the static u decreases over {lo_deg:g}..{hi_deg:g} deg "
                               "(k theta + g(theta) is not increasing there)")
        levels = []
        for ph in phases:
            s = sum_of_sines(t, 1.0, 0.0, freqs, ph)
            amp = (u_hi - u_lo) / (s.max() - s.min())
            levels.append((float(amp), float(u_lo - amp * s.min())))

    trials = []
    for i, ((amp, off), ph) in enumerate(zip(levels, phases), start=1):
        u = sum_of_sines(t, amp, off, freqs, ph)
        tol = 1e-9 * max(1.0, abs(hi_ok), abs(lo_ok))
        if u.max() > hi_ok + tol or u.min() < lo_ok - tol:
            raise SoftsegError(
                f"make_plan: trial {i}: u reaches [{u.min():.3f}, {u.max():.3f}] psi, beyond the "
                f"[{lo_ok:.3f}, {hi_ok:.3f}] psi the chambers give within [{p_pre_psi:g}, {P.p_max_psi:g}] psi"
                + (f" (theta_range_deg = {range_deg})" if range_deg else ""))
        u = np.clip(u, lo_ok, hi_ok)
        p = np.array([alloc.allocate(x).p_psi for x in u.tolist()])
        trials.append(PlanTrial(i, f"trial_{i:02d}.csv", float(amp), float(off), ph, t.copy(), u, p))

    prov = (f"softseg {__version__} make_plan(kind={kind!r}, n_trials={n_trials}, duration_s={duration_s:g}, "
            f"sample_rate_hz={fs:g}, seed={seed}" + (f", theta_range_deg={range_deg}" if range_deg else "") + ")")
    return ExcitationPlan(kind, seed, duration_s, fs, freqs, float(p_pre_psi), P, tuple(trials), range_deg, prov)


# ---------------------------------------------------------------------------------------------------- files


def _plan_csv(tr: PlanTrial) -> str:
    return csv_text(PLAN_COLUMNS, [tr.t_s, *tr.p_cmd_psi.T, tr.u_psi])


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def write_plan(out_dir: str | os.PathLike, plan: ExcitationPlan | None = None, *, overwrite: bool = False,
               **make_plan_kwargs) -> Path:
    """Write a plan folder: ``plan.toml`` and one ``trial_NN.csv`` of commands per trial.

    Parameters
    ----------
    out_dir : path
        The folder to create.  The files are written to a temporary folder
        beside it and renamed into place: on any error nothing is left.
    plan : ExcitationPlan, optional
        The plan; made with ``make_plan(**make_plan_kwargs)`` when omitted.
    overwrite : bool, optional
        Replace an existing ``out_dir`` (default: refuse).
    **make_plan_kwargs
        Passed to :func:`make_plan` when ``plan`` is None.

    Returns
    -------
    Path
        ``out_dir``.

    Raises
    ------
    SoftsegError
        ``out_dir`` exists, cannot be written, or the plan is invalid.

    Examples
    --------
    >>> write_plan("plan-draft", kind="draft")             # doctest: +SKIP
    PosixPath('plan-draft')
    """
    if plan is None:
        plan = make_plan(**make_plan_kwargs)
    elif make_plan_kwargs:
        raise SoftsegError(f"write_plan: give a plan or make_plan arguments, not both ({', '.join(make_plan_kwargs)})")
    files = {tr.file: _plan_csv(tr) for tr in plan.trials}
    head = {
        "kind": plan.kind,
        "equation": "u(t) = sum_j amp_psi sin(2 pi f_j t + phi_j) + offset_psi (draft eq 21); u = R(psi) . p",
        "seed": plan.seed,
        "n_trials": plan.n_trials,
        "duration_s": plan.duration_s,
        "sample_rate_hz": plan.sample_rate_hz,
        "frequencies_hz": list(plan.frequencies_hz),
        "p_pre_psi": plan.p_pre_psi,
        "p_max_psi": plan.p_max_psi,
        "actuation_row": list(plan.actuation_row),
        "u_min_floor_psi": plan.u_min_floor_psi,
        "u_max_floor_psi": plan.u_max_floor_psi,
        "columns": list(PLAN_COLUMNS),
    }
    if plan.theta_range_deg is not None:
        head["theta_range_deg"] = list(plan.theta_range_deg)
    head["provenance"] = plan.provenance
    text = "# softseg identification plan (softseg.design.identification.excitation); the rig plays trial_NN.csv\n"
    text += toml_table(head)
    text += "\n[parameters]  # the plant the plan was made for (units: docs/model.md)\n"
    text += toml_table(plan.params.as_dict())
    for tr in plan.trials:
        text += "\n[[trial]]\n" + toml_table({
            "index": tr.index, "file": tr.file, "amp_psi": tr.amp_psi, "offset_psi": tr.offset_psi,
            "phases_rad": list(tr.phases_rad), "u_min_psi": float(tr.u_psi.min()),
            "u_max_psi": float(tr.u_psi.max()), "sha256": _sha256(files[tr.file])})
    files["plan.toml"] = text
    return atomic_dir(Path(out_dir), files, overwrite)


# ---------------------------------------------------------------------------------------------------- reading


_PLAN_KEYS = {"kind", "equation", "seed", "n_trials", "duration_s", "sample_rate_hz", "frequencies_hz", "p_pre_psi",
              "p_max_psi", "actuation_row", "u_min_floor_psi", "u_max_floor_psi", "columns", "theta_range_deg",
              "provenance", "parameters", "trial"}
_PLAN_TRIAL_KEYS = {"index", "file", "amp_psi", "offset_psi", "phases_rad", "u_min_psi", "u_max_psi", "sha256"}


def _need(d: Mapping, key: str, source: str, types, where: str = ""):
    if key not in d:
        raise SoftsegError(f"{source}: missing key {where}{key}")
    v = d[key]
    if isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise SoftsegError(f"{source}: {where}{key} = {v!r} has the wrong type")
    if not isinstance(v, types):
        raise SoftsegError(f"{source}: {where}{key} = {v!r} has the wrong type")
    return v


def load_plan(path: str | os.PathLike) -> ExcitationPlan:
    """Read a plan folder written by :func:`write_plan` (``plan.toml`` and the trial CSVs).

    The commands come from the CSVs, which must match the SHA-256 that
    ``plan.toml`` records; unknown or missing keys, edited files and bad
    cells are one-line :class:`~softseg.SoftsegError` messages.

    Returns
    -------
    ExcitationPlan
    """
    folder = Path(path)
    toml_path = folder / "plan.toml" if folder.is_dir() or not folder.suffix else folder
    folder = toml_path.parent
    if not toml_path.is_file():
        raise SoftsegError(f"{toml_path}: no such plan file")
    d = read_toml(toml_path, "plan")
    src = str(toml_path)
    unknown = sorted(set(d) - _PLAN_KEYS)
    if unknown:
        raise SoftsegError(f"{src}: unknown key {unknown[0]!r}")
    kind = _need(d, "kind", src, str)
    if kind not in _KINDS:
        raise SoftsegError(f"{src}: kind = {kind!r} must be one of {', '.join(_KINDS)}")
    seed = PLAN_RANGES["seed"].check(_need(d, "seed", src, int), f"{src}: seed")
    duration = PLAN_RANGES["duration_s"].check(_need(d, "duration_s", src, (int, float)), f"{src}: duration_s")
    fs = PLAN_RANGES["sample_rate_hz"].check(_need(d, "sample_rate_hz", src, (int, float)), f"{src}: sample_rate_hz")
    freqs = tuple(PLAN_RANGES["frequencies_hz"].check(f, f"{src}: frequencies_hz")
                  for f in _need(d, "frequencies_hz", src, list))
    pre = PLAN_RANGES["p_pre_psi"].check(_need(d, "p_pre_psi", src, (int, float)), f"{src}: p_pre_psi")
    P = Parameters.from_mapping(_need(d, "parameters", src, dict), f"{src}: [parameters]")
    rng_deg = d.get("theta_range_deg")
    rng_deg = None if rng_deg is None else tuple(float(x) for x in rng_deg)
    tables = _need(d, "trial", src, list)
    PLAN_RANGES["n_trials"].check(len(tables), f"{src}: the number of [[trial]] tables")
    # commands outside what the regulators take are refused, not clamped (1e6 psi was played as p_max)
    limits = {c: (0.0, P.p_max_psi, f"the plan's p_max_psi is {P.p_max_psi:g}") for c in PLAN_COLUMNS[1:4]}
    trials, seen = [], {}
    for i, td in enumerate(tables, start=1):
        where = f"[[trial]] {i}: "
        if not isinstance(td, dict):
            raise SoftsegError(f"{src}: {where}must be a table")
        unknown = sorted(set(td) - _PLAN_TRIAL_KEYS)
        if unknown:
            raise SoftsegError(f"{src}: {where}unknown key {unknown[0]!r}")
        file = _need(td, "file", src, str, where)
        if Path(file).name != file:
            raise SoftsegError(f"{src}: {where}file = {file!r} must be a plain file name")
        index = PLAN_RANGES["n_trials"].check(_need(td, "index", src, int, where), f"{src}: {where}index")
        for key, value in (("index", index), ("file", file)):
            if (key, value) in seen:
                raise SoftsegError(f"{src}: {where}{key} = {value!r} is [[trial]] {seen[key, value]}'s too: each "
                                   "trial has its own number and file")
            seen[key, value] = i
        sha = _need(td, "sha256", src, str, where)
        csv_path = folder / file
        raw = read_bytes(csv_path, "plan's trial file")
        if hashlib.sha256(raw).hexdigest() != sha:     # an edited file is named as such, before its cells
            raise SoftsegError(f"{csv_path}: SHA-256 differs from the one {toml_path.name} records (edited?)")
        cols, _ = read_numeric_csv(csv_path, PLAN_COLUMNS, data=raw, limits=limits)
        phases = tuple(float(x) for x in _need(td, "phases_rad", src, list, where))
        if len(phases) != len(freqs):
            raise SoftsegError(f"{src}: {where}{len(phases)} phases for {len(freqs)} frequencies")
        p = np.column_stack([cols["p_cmd_1_psi"], cols["p_cmd_2_psi"], cols["p_cmd_3_psi"]])
        trials.append(PlanTrial(index, file,
                                float(_need(td, "amp_psi", src, (int, float), where)),
                                float(_need(td, "offset_psi", src, (int, float), where)), phases,
                                cols["t_s"], cols["u_psi"], p))
    if len(trials) != _need(d, "n_trials", src, int):
        raise SoftsegError(f"{src}: n_trials = {d['n_trials']} but {len(trials)} [[trial]] tables")
    return ExcitationPlan(kind, seed, duration, fs, freqs, pre, P, tuple(trials), rng_deg,
                          str(d.get("provenance", "")))
