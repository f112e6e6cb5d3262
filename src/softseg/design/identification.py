"""Grey-box identification of k, d and alpha from sum-of-sines trials (draft section 3, Fig 5).

The geometry (masses, lengths, offset r, gravity) is known; the stiffness
k [N.m/rad], damping d [N.m.s/rad] and gain alpha [N.m/psi] are estimated per
trial by simulating the model driven by the *measured* chamber pressures
(so the regulators' lag need not be modelled) and fitting the measured bend
with :func:`scipy.optimize.least_squares` (the draft's lsqnonlin).  The
nominal values are the means over the trials and the bounds Delta the
largest deviation of a trial from the mean, as in the draft (absolute, in
the units of docs/model.md; ``delta_alpha`` too).

The reduced model
-----------------
The full model (eq 7) is M(theta) theta'' + c theta'^2 + g(theta) + k theta +
d theta' = alpha R(psi) p.  It is stiff (d/M ~ 1150 1/s) while the excitation
stays below 0.1 Hz: at omega = 2 pi 0.1 rad/s the inertia term is
M omega^2 / k ~ 6e-4 of the stiffness term and M omega / d ~ 5e-4 of the
damping term, and the Coriolis term (~ theta'^2) is smaller still.  The fit
therefore uses the first-order model

    d theta' = alpha u(t) - k theta - g(theta),     u = R(psi) . p_measured,

with g(theta) the known gravity torque (``segment_numpy.gravity``).  It is
discretised by the trapezoidal rule on the data's own sample grid, the
pressures linear between samples; the implicit equations of all samples are
solved at once by Newton's method (a bidiagonal system per iteration,
``scipy.linalg.solve_banded``), which keeps the time loop in LAPACK.  Against
the full model (the FMU, regulators included) the bend differs by about 1e-4
of its range on the draft's excitation (tests/test_identification.py).

The Jacobian handed to least_squares is exact for the discrete model: by the
implicit function theorem the sensitivities of all samples to (log k, log d,
log alpha, theta0) are one more solve with the same bidiagonal matrix.  The
search is in log k, log d, log alpha (so k, d, alpha > 0) within a box
(:data:`DEFAULT_SEARCH_BOX`), plus the initial bend theta0 of each trial as a
nuisance parameter.

Identifiability.  Without gravity the model would fix only alpha/d and k/d;
the known torque g(theta) -- its offset across theta = 0 from the smooth sign
of eq 2 and its curvature -- is what separates k, d and alpha.  A trial whose
Jacobian is numerically rank deficient is refused.

Data
----
:func:`load_trials` reads the rig's telemetry (one CSV per trial, columns
``t_s, p_1_psi, p_2_psi, p_3_psi, theta_deg`` at least; the one angle column of every file, docs/rig.md);
:func:`synthetic_trials` makes the same from a plan with the FMU.

Examples
--------
>>> from softseg.design.excitation import make_plan
>>> from softseg.design.identification import identify, synthetic_trials
>>> plan = make_plan("draft")                                          # doctest: +SKIP
>>> trials = synthetic_trials(plan, truth={"k": 0.6}, noise_deg=0.03)  # doctest: +SKIP
>>> result = identify(trials)                                          # doctest: +SKIP
>>> result.nominal["k"], result.bounds["delta_k"]                      # doctest: +SKIP
>>> result.plot().savefig("fig5.png")                                  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import math
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softseg.design.excitation import (
    TASK_RANGE_DEG,
    Coverage,
    ExcitationPlan,
    count_covering,
    load_plan,
    read_numeric_csv,
)
from softseg.design.reduced_model import ReducedModel, simulate_reduced, uniform_grid
from softseg.errors import SoftsegError
from softseg.files import atomic_dir, csv_text, read_toml, toml_table, toml_value
from softseg.plant_fmu import Parameters, segment_math, static_theta, variables

__all__ = [
    "TELEMETRY_COLUMNS",
    "ESTIMATED",
    "DEFAULT_SEARCH_BOX",
    "Trial",
    "IdentificationResult",
    "load_trials",
    "read_rig_trial",
    "RIG_DROPPED_STATES",
    "MAX_GAP_PERIODS",
    "write_trials",
    "synthetic_trials",
    "simulate_reduced",
    "identify",
    "check_trial",
    "fit_problems",
    "PoorFitError",
    "MAX_NRMSE",
    "PLANT_BOX_METHOD",
    "CONFIDENCE_METHOD",
    "write_params",
    "load_params",
]

#: Columns every telemetry file must have (others are ignored).  The bend is in degrees, as in trace.csv and
#: the draft's tables (docs/rig.md, "The angle column"); :data:`LEGACY_THETA` files are read in radians.
TELEMETRY_COLUMNS = ("t_s", "p_1_psi", "p_2_psi", "p_3_psi", "theta_deg")
#: The angle column of the files softseg 0.x wrote before one angle column was chosen (radians).
LEGACY_THETA = "theta_rad"
#: Columns of the synthetic telemetry files (the required ones, then the commands).
SYNTHETIC_COLUMNS = TELEMETRY_COLUMNS + ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi")
#: The estimated parameters, in the order of :attr:`IdentificationResult.estimates`.
ESTIMATED = ("k", "d", "alpha")
#: Units of the estimated parameters (docs/model.md).
UNITS = {"k": "N.m/rad", "d": "N.m.s/rad", "alpha": "N.m/psi"}
#: The box the search stays in (lower, upper), in the units of :data:`UNITS`; all > 0.
DEFAULT_SEARCH_BOX: dict[str, tuple[float, float]] = {"k": (1e-3, 20.0), "d": (1e-3, 50.0), "alpha": (1e-5, 1.0)}
_SYNTHETIC_TOML = "synthetic.toml"
_THETA_LIMIT = {"theta_deg": (-180.0, 180.0, "not a bend in degrees"),
                LEGACY_THETA: (-math.pi, math.pi, "degrees instead of radians?")}
_COND_MAX = 1e8  # condition number of the column-scaled Jacobian above which a trial is refused
#: Plausible sample rates of a trial [Hz] (the rig logs at 120 Hz, plans are written at 100 Hz): outside,
#: ``t_s`` is in other units (milliseconds give 0.12 Hz) or the file is not a trial.
SAMPLE_RATE_RANGE_HZ = (5.0, 10_000.0)
#: The largest trial file read [bytes] and the most rows fitted: the fit solves the model at every sample
#: (a 108 MB file gave no result in 120 s).  A 60 s trial at 120 Hz is ~7200 rows and ~2 MB of telemetry.
MAX_TRIAL_BYTES = 64 * 1024 * 1024
MAX_TRIAL_ROWS = 200_000
#: A trial fitted worse than this NRMSE (fit below 80 %) is a failed identification unless allowed.
#: The same for rig data and for synthetic trials on the lab fabric (NRMSE 0.03 to 0.05 there, docs/model.md):
#: the model error the fabric effects leave is well inside it, so no check is relaxed for them.
MAX_NRMSE = 0.2
#: How the plant box (``delta_*``) is made: what a design must hold over.
PLANT_BOX_METHOD = ("largest |trial - mean| of the per-trial estimates (the draft's method): how much the plant "
                    "the reduced model stands for changes from one excitation to the next")
#: How the estimator confidence (``conf_*``) is made: what the measurement noise alone allows.
CONFIDENCE_METHOD = ("2 sigma of one trial's estimate, the largest over the trials, from the Gauss-Newton "
                     "covariance sigma^2 (J^T J)^-1 with sigma^2 the residual variance (an upper bound on the "
                     "noise's share when the residual holds model error)")


class PoorFitError(SoftsegError):
    """The fit ended on a search bound or explains the data poorly: a failed identification (exit status 1)."""


# ---------------------------------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class Trial:
    """One identification trial: measured (or synthetic) pressures and bend.

    Attributes
    ----------
    name : str
        File name (``trial_01.csv``).
    t_s : ndarray
        Sample times [s], increasing.
    p_psi : ndarray, shape (n, 3)
        Measured chamber pressures [psi].
    theta_rad : ndarray
        Measured bend [rad].
    source : str
        The file read, or ``"synthetic"`` before it is written.
    sha256 : str
        SHA-256 of the CSV file (for synthetic trials: of the CSV they write).
    truth : dict or None
        Synthetic only: the parameters that override ``Parameters()`` in the FMU.
    noise_deg : float or None
        Synthetic only: standard deviation of the Gaussian noise on theta [deg].
    p_cmd_psi : ndarray or None
        Synthetic only: the commands played.
    pieces : tuple of (start, stop)
        Rig trials split at gaps: row ranges fitted as separate pieces of one trial (one initial bend
        each, the same k, d, alpha); empty = one piece.
    dropped : dict or None
        Rig trials: the rows left out, by the state the rig marked them with (``hold``, ``invalid``,
        ``safe``), and ``short_pieces``.
    truth_source : str or None
        Synthetic only: where the truth came from (the lab fabric, a ``--plant`` file, ``--truth``).
    """

    name: str
    t_s: np.ndarray
    p_psi: np.ndarray
    theta_rad: np.ndarray
    source: str
    sha256: str
    truth: dict | None = None
    noise_deg: float | None = None
    p_cmd_psi: np.ndarray | None = None
    pieces: tuple[tuple[int, int], ...] = ()
    dropped: dict | None = None
    truth_source: str | None = None

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def u_psi(self, params: Parameters | None = None) -> np.ndarray:
        """Net actuation R(psi) . p of the measured pressures [psi]."""
        return self.p_psi @ np.array(segment_math.actuation_row(params or Parameters()))

    def csv_text(self) -> str:
        """The trial as a telemetry CSV (what :func:`write_trials` writes)."""
        cols = [self.t_s, *self.p_psi.T, np.degrees(self.theta_rad)]
        names = TELEMETRY_COLUMNS
        if self.p_cmd_psi is not None:
            cols += list(self.p_cmd_psi.T)
            names = SYNTHETIC_COLUMNS
        return csv_text(names, cols)


_SYN_KEYS = {"noise_deg", "seed", "plan", "fmu", "provenance", "truth", "truth_source"}


def _read_synthetic_toml(path: Path) -> tuple[dict, float, str | None]:
    d = read_toml(path, "synthetic data")
    unknown = sorted(set(d) - _SYN_KEYS)
    if unknown:
        raise SoftsegError(f"{path}: unknown key {unknown[0]!r}")
    truth = d.get("truth", {})
    if not isinstance(truth, dict):
        raise SoftsegError(f"{path}: [truth] must be a table")
    Parameters.from_mapping(truth, f"{path}: [truth]")
    noise = d.get("noise_deg", 0.0)
    if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not noise >= 0:
        raise SoftsegError(f"{path}: noise_deg = {noise!r} must be a number >= 0")
    source = d.get("truth_source")
    if source is not None and not isinstance(source, str):
        raise SoftsegError(f"{path}: truth_source = {source!r} must be a string")
    return {k: float(v) for k, v in truth.items()}, float(noise), source


#: The states (column ``state``) of the rig's rows that are not data: dropped and counted.
RIG_DROPPED_STATES = ("hold", "invalid", "safe", "wait")
#: A step of more than this many median steps splits a rig trial into pieces.
MAX_GAP_PERIODS = 3.0
#: Pieces with fewer rows than this are left out (counted as ``short_pieces``).
MIN_PIECE_ROWS = 20
_EXCITE_SUMMARY = "excite.toml"


def _rig_summary(folder: Path, allow_cut: bool) -> list[Path]:
    """The trial files an ``excite.toml`` lists; refuses a trial cut short (unless ``allow_cut``) by name."""
    path = folder / _EXCITE_SUMMARY
    d = read_toml(path, "excite summary")
    tables = d.get("trial")
    if not isinstance(tables, list) or not tables:
        raise SoftsegError(f"{path}: no [[trial]] tables (no trial was recorded)")
    files = []
    for td in tables:
        file, status = str(td.get("file", "")), str(td.get("status", ""))
        if not file or Path(file).name != file:
            raise SoftsegError(f"{path}: a [[trial]] has no plain file name ({file!r})")
        if status == "running":
            raise SoftsegError(f"{folder / file}: did not finish (excite.toml says status = \"running\": the "
                               "program stopped during it); record it again")
        if status == "cut" and not allow_cut:
            raise SoftsegError(f"{folder / file}: cut short ({td.get('reason', 'no reason given')}); excite.toml "
                               "flags it: record it again, or pass --allow-cut to use it")
        if status not in ("complete", "cut"):
            raise SoftsegError(f"{path}: trial {file}: status = {status!r} must be complete or cut")
        files.append(folder / file)
    return files


def _header_of(text: str) -> list[str] | None:
    import csv
    import io

    for cells in csv.reader(io.StringIO(text)):
        if not cells or all(not c.strip() for c in cells) or cells[0].lstrip().startswith("#"):
            continue
        return [c.strip() for c in cells]
    return None


def read_rig_trial(path: str | os.PathLike) -> Trial:
    """One trial file of the rig (a ``state`` column): rows not in state ``run`` dropped, gaps split.

    Rows the rig marked ``hold``, ``invalid``, ``safe`` (or ``wait``) are left out and counted
    (:attr:`Trial.dropped`); the remaining rows are read as strictly as :func:`load_trials` reads any
    telemetry (a NaN or non-number in them, or ``t_s`` not increasing, is refused with the file and
    line).  A step of ``t_s`` longer than :data:`MAX_GAP_PERIODS` median steps (dropped rows, lost
    frames) splits the trial into pieces (:attr:`Trial.pieces`) that the fit treats as one trial with
    an initial bend per piece; pieces shorter than :data:`MIN_PIECE_ROWS` rows are left out.
    """
    import csv
    import io

    from softseg.design.excitation import MIN_TRIAL_ROWS, MIN_TRIAL_S

    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise SoftsegError(f"{path}: not UTF-8 text") from None
    header = _header_of(text)
    if header is None or "state" not in header:
        raise SoftsegError(f"{path}:1: no state column: not a trial file of softseg rig excite")
    j = header.index("state")
    if "theta_ref_deg" in header or "theta_ref_rad" in header:
        raise SoftsegError(f"{path}:1: the controller's telemetry (its p_1..3_psi are the commands, not measured): "
                           "identify from the trial files of softseg rig excite")
    if "p_target_1_psi" in header:
        raise SoftsegError(f"{path}:1: the low level's telemetry (measured pressures, no bend): identify from the "
                           "trial files of softseg rig excite")
    dropped = dict.fromkeys(RIG_DROPPED_STATES, 0)
    kept_lines = []
    seen_header = False
    for n, line in enumerate(text.splitlines(), start=1):
        cells = next(csv.reader(io.StringIO(line)), [])
        blank = not cells or all(not c.strip() for c in cells) or cells[0].lstrip().startswith("#")
        if blank or not seen_header:
            seen_header = seen_header or not blank
            kept_lines.append(line)
            continue
        state = cells[j].strip() if j < len(cells) else ""
        if state in dropped:
            dropped[state] += 1
            kept_lines.append("")            # a blank line: the reader skips it and keeps the line numbers
            continue
        if state != "run":
            raise SoftsegError(f"{path}:{n}: state = {state!r} (a row is run, {', '.join(RIG_DROPPED_STATES)})")
        kept_lines.append(line)
    required, theta_of = _angle_column(header)
    cols, _ = read_numeric_csv(path, required, data="\n".join(kept_lines).encode(), limits=_THETA_LIMIT,
                               max_gap_factor=math.inf, min_rows=2, min_duration_s=0.0)
    t = cols["t_s"]
    dt = np.diff(t)
    cuts = [0] + [int(i) + 1 for i in np.flatnonzero(dt > MAX_GAP_PERIODS * float(np.median(dt)))] + [t.size]
    pieces = [(a, b) for a, b in zip(cuts, cuts[1:]) if b - a >= MIN_PIECE_ROWS]
    dropped["short_pieces"] = len(cuts) - 1 - len(pieces)
    rows = sum(b - a for a, b in pieces)
    span = sum(float(t[b - 1] - t[a]) for a, b in pieces)
    if rows < MIN_TRIAL_ROWS or span < MIN_TRIAL_S:
        raise SoftsegError(f"{path}: {rows} usable rows over {span:.4g} s (after dropping {sum(dropped.values())} "
                           f"rows/pieces), a trial needs at least {MIN_TRIAL_ROWS} rows and {MIN_TRIAL_S:g} s")
    p = np.column_stack([cols["p_1_psi"], cols["p_2_psi"], cols["p_3_psi"]])
    return Trial(path.name, t, p, theta_of(cols), str(path), hashlib.sha256(raw).hexdigest(),
                 pieces=tuple(pieces) if len(pieces) > 1 or pieces[0] != (0, t.size) else (),
                 dropped={k: v for k, v in dropped.items() if v})


def load_trials(path: str | os.PathLike | Sequence[str | os.PathLike], *, allow_cut: bool = False) -> list[Trial]:
    """Read the rig's telemetry: one CSV per trial.

    Parameters
    ----------
    path : path or sequence of paths
        A folder (every ``*.csv`` in it, by name), one file or several.  A
        ``synthetic.toml`` in the folder (written by :func:`write_trials`)
        attaches the truth and the noise to the trials.  A folder of
        ``softseg rig excite`` (its ``excite.toml``) gives the trials it lists,
        each read by :func:`read_rig_trial`; so does any file with a ``state`` column.
    allow_cut : bool, optional
        Use the trials ``excite.toml`` flags as cut short (default: refused by name).

    Returns
    -------
    list of Trial

    Raises
    ------
    SoftsegError
        One line naming the file and the line: unreadable file, missing
        column, non-numeric, empty, NaN or infinite cell, ``t_s`` not
        increasing or with a gap, fewer than 100 rows or less than 10 s,
        |theta_rad| > pi (degrees?); or a folder without CSV files.

    Examples
    --------
    >>> trials = load_trials("rig-data/")                    # doctest: +SKIP
    >>> [t.name for t in trials]                             # doctest: +SKIP
    ['trial_01.csv', ...]
    """
    truth, noise, truth_source = None, None, None
    if isinstance(path, (str, os.PathLike)) and (Path(path) / _EXCITE_SUMMARY).is_file():
        return [read_rig_trial(f) for f in _rig_summary(Path(path), allow_cut)]
    if isinstance(path, (str, os.PathLike)):
        p = Path(path)
        if p.is_dir():
            files = sorted(p.glob("*.csv"))
            if not files:
                raise SoftsegError(f"{p}: no *.csv telemetry files in this folder")
            if (p / _SYNTHETIC_TOML).is_file():
                truth, noise, truth_source = _read_synthetic_toml(p / _SYNTHETIC_TOML)
        else:
            files = [p]
    else:
        files = [Path(f) for f in path]
        if not files:
            raise SoftsegError("load_trials: no files given")
    trials = []
    for f in files:
        _check_file_size(f)
        header = _header_of(f.read_text(errors="replace")) if f.is_file() else None
        if header is not None and "state" in header:
            tr = read_rig_trial(f)                 # the rig's own telemetry: marked rows dropped, gaps split
            check_trial(tr)
            trials.append(tr)
            continue
        if header is not None and "theta_meas_deg" in header:
            raise SoftsegError(f"{f}:1: a co-simulation or virtual-rig result (trace.csv: the plant's true bend), "
                               "not rig data; identify from the trial files of softseg rig excite (docs/rig.md)")
        required, theta_of = _angle_column(header)
        cols, digest = read_numeric_csv(f, required, limits=_THETA_LIMIT)
        th = theta_of(cols)
        p = np.column_stack([cols["p_1_psi"], cols["p_2_psi"], cols["p_3_psi"]])
        tr = Trial(f.name, cols["t_s"], p, th, str(f), digest, None if truth is None else dict(truth), noise,
                   truth_source=truth_source)
        check_trial(tr)
        trials.append(tr)
    return trials


def _angle_column(header: Sequence[str] | None):
    """The columns to require and how to get the bend [rad] from them: ``theta_deg``, or the legacy
    ``theta_rad`` of older files (radians; the column name says which, so nothing is guessed)."""
    if header is not None and LEGACY_THETA in header and "theta_deg" not in header:
        return TELEMETRY_COLUMNS[:-1] + (LEGACY_THETA,), lambda cols: cols[LEGACY_THETA]
    return TELEMETRY_COLUMNS, lambda cols: np.radians(cols["theta_deg"])


def _check_file_size(path: Path) -> None:
    """Refuse a file larger than :data:`MAX_TRIAL_BYTES` before reading it (the reason in the message)."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise SoftsegError(f"{path}: cannot read the file: {exc.strerror or exc}") from None
    if size > MAX_TRIAL_BYTES:
        raise SoftsegError(f"{path}: {size / 2**20:.0f} MiB is more than the {MAX_TRIAL_BYTES / 2**20:.0f} MiB a trial "
                           "may have (the fit solves the model at every sample): split it into trials or keep "
                           "only the columns t_s, p_1..3_psi, theta_deg")


def check_trial(tr: Trial) -> None:
    """Refuse a trial whose sample rate is implausible (``t_s`` in ms?) or that has too many rows to fit.

    Raises
    ------
    SoftsegError
        One line naming the trial, the median step and the rate it means, or the row count.
    """
    lo, hi = SAMPLE_RATE_RANGE_HZ
    t = np.asarray(tr.t_s, dtype=float)
    if t.size >= 2:
        step = float(np.median(np.diff(t)))
        rate = 1.0 / step if step > 0 else math.inf
        if not lo <= rate <= hi:
            hint = " (is t_s in milliseconds?)" if 1e-3 * lo <= rate < lo else ""
            raise SoftsegError(f"{_label(tr)}: t_s steps by {step:.6g} (median), a sample rate of {rate:.6g} Hz, "
                               f"outside the plausible {lo:g}..{hi:g} Hz{hint}")
    if t.size > MAX_TRIAL_ROWS:
        raise SoftsegError(f"{_label(tr)}: {t.size} rows is more than the {MAX_TRIAL_ROWS} a trial may have (the fit "
                           "solves the model at every sample): split it into trials or decimate it")


def fit_problems(result: IdentificationResult, max_nrmse: float = MAX_NRMSE) -> list[str]:
    """What makes ``result`` a failed identification: estimates on the search box's bound, poor fits.

    An estimate on a bound is the box's value, not the data's; a poor fit (NRMSE above ``max_nrmse``)
    is data the model does not explain (units, a wrong column, a different plant).
    """
    out = []
    for name, active, q in zip(result.names, result.active, result.nrmse):
        if active:
            out.append(f"{name}: {', '.join(active)} ended on the search box bound "
                       f"({', '.join(f'{a} in {result.search_box[a]}' for a in active)})")
        if not q <= max_nrmse:
            out.append(f"{name}: NRMSE {q:.3g} is above {max_nrmse:g} (fit {100 * (1 - q):.0f} %)")
    return out


def write_trials(out_dir: str | os.PathLike, trials: Sequence[Trial], *, overwrite: bool = False) -> Path:
    """Write trials as telemetry CSVs (and ``synthetic.toml`` with the truth) into a new folder.

    Written to a temporary folder and renamed into place: on error nothing is left.

    Returns
    -------
    Path
        ``out_dir``.
    """
    files = {}
    for tr in trials:
        if tr.name in files or Path(tr.name).name != tr.name or not tr.name.endswith(".csv"):
            raise SoftsegError(f"write_trials: bad or repeated file name {tr.name!r}")
        files[tr.name] = tr.csv_text()
    syn = [tr for tr in trials if tr.truth is not None]
    if syn:
        tr = syn[0]
        text = "# softseg synthetic telemetry: FMU runs of an identification plan\n"
        head = {"noise_deg": float(tr.noise_deg or 0.0), "provenance": _provenance("synthetic_trials")}
        if tr.truth_source:
            head["truth_source"] = tr.truth_source
        text += toml_table(head)
        text += "\n[truth]  # overrides of Parameters() in the FMU (units: docs/model.md)\n" + toml_table(tr.truth)
        files[_SYNTHETIC_TOML] = text
    return atomic_dir(Path(out_dir), files, overwrite)


def _provenance(what: str) -> str:
    from softseg import __version__

    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return f"softseg {__version__} {what}, {now}"


class _FmuPlayer:
    """Plays pressure commands into the Co-Simulation FMU (an :class:`~softseg.design.fmu_instance.FmuInstance`)."""

    _READ = ("theta", "p_1_psi", "p_2_psi", "p_3_psi")
    _WRITE = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")

    def __init__(self, fmu: str | os.PathLike | None):
        from softseg.design.fmu_instance import FmuInstance

        self._inst = FmuInstance(fmu, name="identification")
        self.path = self._inst.fmu_path
        self._read = self._inst.port(self._READ)
        self._write = self._inst.port(self._WRITE)

    def close(self) -> None:
        self._inst.close()

    def play(self, P: Parameters, t: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Rows (theta, p_1, p_2, p_3) at the sample times; command n is held over [t_n, t_n+1)."""
        inst = self._inst
        inst.initialize(P, stop_time=float(t[-1]) + 1.0, start_time=float(t[0]))
        n = len(t)
        out = np.empty((n, 4))
        read, write, step = self._read.get, self._write.write, inst.do_step
        wv = self._write.values
        cmds = cmd.tolist()
        ts = t.tolist()
        wv[3] = 0.0
        for i in range(n):
            rv = read()
            out[i] = rv[0], rv[1], rv[2], rv[3]
            if i == n - 1:
                break
            wv[0], wv[1], wv[2] = cmds[i]
            write()
            step(ts[i], ts[i + 1] - ts[i])
        if not np.all(np.isfinite(out)):
            raise SoftsegError("the FMU produced NaN or infinity while playing the plan")
        return out


def synthetic_trials(plan: ExcitationPlan | str | os.PathLike, truth: Mapping[str, float] | None = None, *,
                     noise_deg: float = 0.0, seed: int = 0, fmu: str | os.PathLike | None = None,
                     out_dir: str | os.PathLike | None = None, overwrite: bool = False,
                     truth_source: str | None = None) -> list[Trial]:
    """Synthetic telemetry: a plan's commands played through the segment FMU.

    Parameters
    ----------
    plan : ExcitationPlan or path
        The plan, or its folder (:func:`~softseg.design.excitation.load_plan`).
    truth : dict, optional
        Parameters overriding ``Parameters()`` in the FMU, e.g.
        ``{"k": 0.6, "d": 1.0, "alpha": 0.0243}`` (units: docs/model.md).
    noise_deg : float, optional
        Standard deviation of Gaussian noise added to theta [deg] (default 0).
    seed : int, optional
        Seed of the noise.
    fmu : path, optional
        FMI 2 Co-Simulation FMU of the segment; built (cached) under
        the user cache folder (``fmu_cache_dir``) when omitted.
    out_dir : path, optional
        Also write the trials there (:func:`write_trials`).
    overwrite : bool, optional
        Replace an existing ``out_dir``.
    truth_source : str, optional
        Where ``truth`` came from, for the provenance (``softseg identify --synthetic`` and the report
        draw from the lab fabric, :func:`softseg.design.scenario.lab_fabric`, unless told otherwise).

    Returns
    -------
    list of Trial
        As :func:`load_trials` returns them: theta and the chamber pressures
        (the regulators' outputs) at the plan's sample times, with the truth
        and the noise attached.

    Notes
    -----
    The FMU starts straight and at rest with the chambers at the 1 psi
    pre-inflation; command n is held from sample n to n + 1 (RK4 substeps of
    ``h_max_s`` inside the FMU).
    """
    if not isinstance(plan, ExcitationPlan):
        plan = load_plan(plan)
    truth = {k: float(v) for k, v in (truth or {}).items()}
    P = Parameters.from_mapping(truth, "synthetic_trials: truth")
    if isinstance(noise_deg, bool) or not isinstance(noise_deg, (int, float)) or not noise_deg >= 0:
        raise SoftsegError(f"synthetic_trials: noise_deg = {noise_deg!r} must be a number >= 0")
    rng = np.random.default_rng(seed)
    player = _FmuPlayer(fmu)
    trials = []
    try:
        for tr in plan.trials:
            out = player.play(P, tr.t_s, tr.p_cmd_psi)
            theta = out[:, 0]
            if noise_deg > 0:
                theta = theta + math.radians(noise_deg) * rng.standard_normal(theta.shape)
            t = Trial(tr.file, tr.t_s.copy(), out[:, 1:].copy(), theta, "synthetic", "", dict(truth),
                      float(noise_deg), tr.p_cmd_psi.copy(), truth_source=truth_source)
            trials.append(dataclasses.replace(t, sha256=hashlib.sha256(t.csv_text().encode()).hexdigest()))
    finally:
        player.close()
    if out_dir is not None:
        write_trials(out_dir, trials, overwrite=overwrite)
        trials = [dataclasses.replace(t, source=str(Path(out_dir) / t.name)) for t in trials]
    return trials


# ---------------------------------------------------------------------------------------------------- identification


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """Per-trial estimates of k, d, alpha, their nominal values and bounds (draft Fig 5).

    Attributes
    ----------
    names : tuple of str
        The trials, in order.
    estimates : ndarray, shape (n_trials, 3)
        k [N.m/rad], d [N.m.s/rad], alpha [N.m/psi] per trial (columns :data:`ESTIMATED`).
    theta0_rad : ndarray
        The fitted initial bend of every trial [rad].
    nrmse : ndarray
        Fit quality per trial: ||theta_meas - theta_sim|| / ||theta_meas - mean(theta_meas)||
        (MATLAB's NRMSE; the fit in percent is 100 (1 - nrmse)).
    std_rel : ndarray, shape (n_trials, 3)
        Relative standard errors of the estimates from the Gauss-Newton covariance.
    nominal : dict
        k, d, alpha: the means over the trials.
    bounds : dict
        delta_k, delta_d, delta_alpha: largest |trial - nominal| (absolute).
    params : Parameters
        The known plant with the nominal k, d, alpha.
    coverage : Coverage
        The bend and actuation the data explore, against the task.
    fits : tuple of (t_s, theta_meas_rad, theta_sim_rad)
        Per trial, on the uniform grid the fit used.
    trials : tuple of Trial
    start, search_box : dict
        Where the search started and the box it stayed in.
    nfev : tuple of int
        Model evaluations per trial.
    elapsed_s : float
        Wall time of the identification.
    active : tuple of tuple of str
        Per trial, the estimates that ended on the search box's bound (:func:`fit_problems`).
    notes : tuple of str
        Things to know (estimates on the box, resampled data, one trial only, ...).
    model : str
        The model fitted.
    """

    names: tuple[str, ...]
    estimates: np.ndarray
    theta0_rad: np.ndarray
    nrmse: np.ndarray
    std_rel: np.ndarray
    nominal: dict
    bounds: dict
    params: Parameters
    coverage: Coverage
    fits: tuple
    trials: tuple[Trial, ...]
    start: dict
    search_box: dict
    nfev: tuple[int, ...]
    elapsed_s: float
    notes: tuple[str, ...] = ()
    model: str = ""
    active: tuple[tuple[str, ...], ...] = ()   # per trial: the estimates that ended on the search box's bound

    @property
    def n_trials(self) -> int:
        return len(self.names)

    @property
    def truth(self) -> dict | None:
        """The synthetic truth (None for rig data)."""
        return self.trials[0].truth if self.trials and self.trials[0].truth is not None else None

    @property
    def noise_deg(self) -> float | None:
        return self.trials[0].noise_deg if self.trials else None

    @property
    def truth_source(self) -> str | None:
        """Where the synthetic truth came from (None for rig data or when not said)."""
        return self.trials[0].truth_source if self.trials else None

    @property
    def truth_plant(self) -> Parameters | None:
        """The synthetic trials' plant: ``Parameters()`` with the truth's overrides (None for rig data).

        Its k, d, alpha are the reduced model's part; the fabric effects (stiffening, hysteresis, the
        regulator) add to them, so the identified mean need not equal them (docs/model.md)."""
        return None if self.truth is None else Parameters.from_mapping(self.truth, "truth")

    @property
    def confidence(self) -> dict[str, float]:
        """The estimator confidence ``conf_k, conf_d, conf_alpha`` (absolute, units of :data:`UNITS`).

        :data:`CONFIDENCE_METHOD`: what the noise alone allows, kept apart from the plant box
        (:attr:`bounds`, :data:`PLANT_BOX_METHOD`), which is what a design must hold over."""
        absolute = 2.0 * self.std_rel * self.estimates
        return {f"conf_{n}": float(np.max(absolute[:, j])) for j, n in enumerate(ESTIMATED)}

    def relative_pct(self, half_widths: Mapping[str, float], prefix: str) -> dict[str, float]:
        """Half-widths ``{prefix + name: value}`` as percentages of the nominal."""
        return {n: 100.0 * half_widths[prefix + n] / self.nominal[n] for n in ESTIMATED}

    def box_lines(self) -> list[str]:
        """The plant box and the estimator confidence, on two lines with units and percentages."""
        def fmt(values, prefix):
            pct = self.relative_pct(values, prefix)
            return ", ".join(f"{n} +/- {values[prefix + n]:.3g} {UNITS[n]} ({pct[n]:.1f} %)" for n in ESTIMATED)

        return [f"plant box (largest |trial - mean|: what the design must hold over): {fmt(self.bounds, 'delta_')}",
                f"estimator confidence (2 sigma of one trial's fit: what the noise allows): "
                f"{fmt(self.confidence, 'conf_')}"]

    def nrmse_line(self) -> str:
        """The fit quality of every trial on one line."""
        q = self.nrmse
        return (f"NRMSE per trial {', '.join(f'{x:.3f}' for x in q)} (fit {100 * (1 - q.max()):.1f} to "
                f"{100 * (1 - q.min()):.1f} %; a trial above {MAX_NRMSE:g} fails)")

    @property
    def per_trial(self) -> list[dict]:
        """One row per trial: name, k, d, alpha, theta0_rad, nrmse, the bend range and the data hash."""
        rows = []
        for i, name in enumerate(self.names):
            t, th, _ = self.fits[i]
            rows.append({"name": name, "k": float(self.estimates[i, 0]), "d": float(self.estimates[i, 1]),
                         "alpha": float(self.estimates[i, 2]), "theta0_rad": float(self.theta0_rad[i]),
                         "nrmse": float(self.nrmse[i]), "std_rel_k": float(self.std_rel[i, 0]),
                         "std_rel_d": float(self.std_rel[i, 1]), "std_rel_alpha": float(self.std_rel[i, 2]),
                         "theta_min_deg": float(np.degrees(th.min())), "theta_max_deg": float(np.degrees(th.max())),
                         "n_samples": int(t.size), "duration_s": float(t[-1] - t[0]),
                         "sha256": self.trials[i].sha256, "file": self.trials[i].source})
        return rows

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``summary()`` is the old name)."""
        return self.summary()

    def __str__(self) -> str:
        return self.to_text()

    def to_pandas(self):
        """The per-trial estimates as a pandas DataFrame (pandas imported here: optional)."""
        from softseg.design.plotting import to_frame

        return to_frame(self.per_trial)

    def summary(self) -> str:
        """A plain-text table of the estimates, the nominal values and the bounds."""
        lines = [f"{'trial':<16} {'k [N.m/rad]':>12} {'d [N.m.s/rad]':>14} {'alpha [N.m/psi]':>16} {'NRMSE':>8}"]
        for row in self.per_trial:
            lines.append(f"{row['name']:<16} {row['k']:12.5g} {row['d']:14.5g} {row['alpha']:16.5g} "
                         f"{row['nrmse']:8.2e}")
        nom, b = self.nominal, self.bounds
        lines.append(f"{'nominal':<16} {nom['k']:12.5g} {nom['d']:14.5g} {nom['alpha']:16.5g}")
        lines.append(f"{'bound (+/-)':<16} {b['delta_k']:12.5g} {b['delta_d']:14.5g} {b['delta_alpha']:16.5g}")
        if self.truth is not None:
            tr = self.truth_plant
            effects = sorted(set(self.truth) & set(variables.EFFECT_PARAMETERS))
            lines.append(f"{'truth':<16} {tr.k:12.5g} {tr.d:14.5g} {tr.alpha:16.5g}   "
                         f"(noise {self.noise_deg or 0:g} deg"
                         + (f"; plus {len(effects)} fabric effects the reduced model leaves out" if effects else "")
                         + (f"; from {self.truth_source}" if self.truth_source else "") + ")")
        lines += self.box_lines()
        lines.append(self.nrmse_line())
        lines.append(self.coverage.text)
        lines += list(self.notes)
        lines.append(f"{self.n_trials} trials identified in {self.elapsed_s:.2f} s")
        return "\n".join(lines)

    def plot(self, fig=None):
        """Draw the draft's Fig 5 analogue; returns the matplotlib Figure.

        Left: measured and simulated bend of every trial.  Right: the
        estimates of k, d, alpha per trial with the nominal value, the band
        nominal +/- Delta and (synthetic data) the truth.
        """
        from matplotlib.figure import Figure

        n = self.n_trials
        fig = fig or Figure(figsize=(13, 7.5), layout="constrained")
        left, right = fig.subfigures(1, 2, width_ratios=[2.3, 1.0])
        cols = max(1, math.ceil(math.sqrt(n)))
        rows = math.ceil(n / cols)
        axes = np.atleast_1d(left.subplots(rows, cols, sharex=True, squeeze=False)).ravel()
        for i, ax in enumerate(axes):
            if i >= n:
                ax.set_visible(False)
                continue
            t, meas, sim = self.fits[i]
            ax.plot(t, np.degrees(meas), color="0.6", lw=0.8, label="measured")
            ax.plot(t, np.degrees(sim), color="C0", lw=1.0, label="model")
            ax.set_title(f"{self.names[i]}  fit {100 * (1 - self.nrmse[i]):.1f} %", fontsize="small")
            if i % cols == 0:
                ax.set_ylabel("theta [deg]")
            if i >= n - cols:
                ax.set_xlabel("t [s]")
        axes[0].legend(fontsize="x-small")
        left.suptitle("Fit per trial (reduced model driven by the measured pressures)")
        truth = self.truth_plant
        idx = np.arange(1, n + 1)
        for j, (ax, name) in enumerate(zip(right.subplots(3, 1, sharex=True), ESTIMATED)):
            nom, dl = self.nominal[name], self.bounds[f"delta_{name}"]
            ax.axhspan(nom - dl, nom + dl, color="C1", alpha=0.2, label="plant box: nominal +/- Delta")
            ax.axhline(nom, color="C1", lw=1.2, label="nominal")
            # the estimator confidence of each trial (2 sigma, what the noise allows): apart from the box
            ax.errorbar(idx, self.estimates[:, j], yerr=2.0 * self.std_rel[:, j] * self.estimates[:, j], fmt="o",
                        color="C0", capsize=2, label="trial +/- 2 sigma (noise)")
            if truth is not None:
                ax.axhline(getattr(truth, name), color="k", ls="--", lw=1.0, label="truth (reduced part)")
            ax.set_ylabel(f"{name} [{UNITS[name]}]")
            if j == 0:
                ax.legend(fontsize="x-small")
        ax.set_xlabel("trial")
        ax.set_xticks(idx)
        right.suptitle("Estimates, plant box and confidence")
        return fig


def _check_box(box: Mapping[str, Sequence[float]]) -> dict[str, tuple[float, float]]:
    out = dict(DEFAULT_SEARCH_BOX)
    for name, pair in box.items():
        if name not in ESTIMATED:
            raise SoftsegError(f"identify: search_box has unknown parameter {name!r} (known: {', '.join(ESTIMATED)})")
        lo, hi = (float(x) for x in pair)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise SoftsegError(f"identify: search_box {name} = {tuple(pair)!r} must satisfy 0 < lower < upper")
        out[name] = (lo, hi)
    return out


def _label(tr: Trial) -> str:
    return tr.source if tr.source != "synthetic" else f"{tr.name} (synthetic)"


def _fit_trial(tr: Trial, P: Parameters, row: np.ndarray, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Fit one trial; a trial in pieces (gaps) shares k, d, alpha and has an initial bend per piece."""
    from scipy.optimize import least_squares

    pieces = []
    resampled = False
    for a, b in tr.pieces or ((0, tr.t_s.size),):
        h, grid, (p, meas), res = uniform_grid(tr.t_s[a:b], tr.p_psi[a:b], tr.theta_rad[a:b])
        pieces.append((ReducedModel(h, p @ row, P), grid, meas))
        resampled = resampled or res
    m = len(pieces)
    meas = np.concatenate([pc[2] for pc in pieces])
    at = np.cumsum([0] + [pc[2].size for pc in pieces])
    lo = np.concatenate([lo[:3], np.full(m, lo[3])])
    hi = np.concatenate([hi[:3], np.full(m, hi[3])])
    cache: dict = {}
    invalid = (np.full(meas.size, np.nan), np.zeros((meas.size, 3 + m)))

    def evaluate(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            k, d, a = np.exp(x[:3])
            th, jac = np.empty(meas.size), np.zeros((meas.size, 3 + m))
            for i, (model, _, _) in enumerate(pieces):
                sol = model.solve(k, d, a, x[3 + i], jacobian=True)
                if sol is None:
                    cache[key] = invalid
                    return invalid
                th[at[i]:at[i + 1]] = sol[0]
                jac[at[i]:at[i + 1], :3] = sol[1][:, :3]
                jac[at[i]:at[i + 1], 3 + i] = sol[1][:, 3]
            cache[key] = (th, jac)
        return cache[key]

    x0 = np.concatenate([x0[:3], [float(np.clip(pc[2][0], lo[3], hi[3])) for pc in pieces]])
    # a start whose bend leaves |theta| <= pi (alpha far too large for k) is brought back by lowering alpha
    while not np.isfinite(evaluate(x0)[0][-1]) and x0[2] > lo[2]:
        x0[2] = max(lo[2], x0[2] - math.log(10.0))
    if not np.isfinite(evaluate(x0)[0][-1]):
        raise SoftsegError(f"{_label(tr)}: the model leaves |theta| <= pi from the start values; give other start "
                           "values")
    sol = least_squares(lambda x: evaluate(x)[0] - meas, x0, jac=lambda x: evaluate(x)[1], bounds=(lo, hi),
                        method="trf", x_scale=1.0, ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=300)
    theta_sim = [model.solve(*np.exp(sol.x[:3]), sol.x[3 + i]) for i, (model, _, _) in enumerate(pieces)]
    if any(th is None for th in theta_sim) or not np.all(np.isfinite(sol.x)):
        raise SoftsegError(f"{_label(tr)}: the fit diverged")
    theta_sim = np.concatenate(theta_sim)
    resid = theta_sim - meas
    spread = np.linalg.norm(meas - meas.mean())
    nrmse = float(np.linalg.norm(resid) / spread) if spread > 0 else math.inf
    J = sol.jac
    scale = np.linalg.norm(J, axis=0)
    if np.any(scale == 0) or np.linalg.cond(J / np.where(scale == 0, 1.0, scale)) > _COND_MAX:
        raise SoftsegError(f"{_label(tr)}: k, d and alpha are not separately identifiable from this trial (the model "
                           "fixes only alpha/d and k/d without a gravity torque g(theta); is g = 0?)")
    dof = max(1, meas.size - 3 - m)
    sigma2 = float(resid @ resid) / dof
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
        std = np.sqrt(np.clip(np.diag(cov)[:3], 0.0, None))
    except np.linalg.LinAlgError:
        std = np.full(3, np.inf)
    active = [ESTIMATED[i] for i in range(3) if sol.active_mask[i] != 0]
    grid = np.concatenate([pc[1] for pc in pieces])
    return (np.exp(sol.x[:3]), float(sol.x[3]), nrmse, std, sol.nfev, (grid, meas, theta_sim), resampled, active,
            sol.status, sum(pc[0].fallbacks for pc in pieces))


def identify(trials: Sequence[Trial] | str | os.PathLike, params: Parameters | None = None, *,
             start: Mapping[str, float] | None = None, search_box: Mapping[str, Sequence[float]] | None = None,
             task_deg: tuple[float, float] = TASK_RANGE_DEG, allow_poor_fit: bool = False,
             max_nrmse: float = MAX_NRMSE) -> IdentificationResult:
    """Estimate k, d, alpha per trial and their nominal values and bounds.

    Parameters
    ----------
    trials : sequence of Trial or path
        From :func:`load_trials` or :func:`synthetic_trials`, or a folder /
        file to load.
    params : Parameters, optional
        The known plant: geometry, masses, gravity, psi (default
        ``Parameters()``); its k, d, alpha are the default start.
    start : dict, optional
        Start values of k, d, alpha (inside the box).
    search_box : dict, optional
        ``{name: (lower, upper)}`` overriding :data:`DEFAULT_SEARCH_BOX`.
    task_deg : (float, float), optional
        The bend range the controller will use, for the coverage report.
    allow_poor_fit : bool, optional
        Return a result whose estimates ended on the search box's bound or
        whose NRMSE is above ``max_nrmse`` (:func:`fit_problems`) instead of
        raising :class:`PoorFitError`; the problems are in its notes.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    SoftsegError
        Bad data (see :func:`load_trials`, :func:`check_trial`), a start
        outside the box, or a trial from which k, d and alpha cannot be told
        apart.
    PoorFitError
        The fit ended on a search bound or fits poorly (unless
        ``allow_poor_fit``).

    Notes
    -----
    Each trial is fitted on its own (least_squares, trust-region reflective,
    in log k, log d, log alpha and the initial bend) with the reduced model
    and its exact sensitivity Jacobian (see the module's docstring).
    Telemetry with jittered time stamps is interpolated onto a uniform grid.
    """
    wall0 = time.perf_counter()
    if isinstance(trials, (str, os.PathLike)):
        trials = load_trials(trials)
    trials = tuple(trials)
    if not trials:
        raise SoftsegError("identify: no trials")
    for tr in trials:
        check_trial(tr)
    P = params if params is not None else Parameters()
    box = _check_box(search_box or {})
    st = {name: float(getattr(P, name)) for name in ESTIMATED}
    for name, v in (start or {}).items():
        if name not in ESTIMATED:
            raise SoftsegError(f"identify: start has unknown parameter {name!r} (known: {', '.join(ESTIMATED)})")
        st[name] = float(v)
    for name in ESTIMATED:
        lo_, hi_ = box[name]
        if not lo_ <= st[name] <= hi_:
            raise SoftsegError(f"identify: start {name} = {st[name]:g} is outside the search box [{lo_:g}, {hi_:g}]")
    row = np.array(segment_math.actuation_row(P))
    lo = np.array([math.log(box[n][0]) for n in ESTIMATED] + [-math.pi / 2])
    hi = np.array([math.log(box[n][1]) for n in ESTIMATED] + [math.pi / 2])
    x0 = np.clip(np.array([math.log(st[n]) for n in ESTIMATED] + [0.0]), lo, hi)

    est, th0, nrmse, std, nfev, fits, notes, on_bound = [], [], [], [], [], [], [], []
    for tr in trials:
        e, t0, q, s, nf, fit, resampled, active, status, fallbacks = _fit_trial(tr, P, row, x0, lo, hi)
        on_bound.append(tuple(active))
        est.append(e)
        th0.append(t0)
        nrmse.append(q)
        std.append(s)
        nfev.append(int(nf))
        fits.append(fit)
        if resampled:
            notes.append(f"{tr.name}: time stamps not uniform; interpolated onto a uniform grid")
        if tr.dropped:
            notes.append(f"{tr.name}: rows left out: " + ", ".join(f"{v} {k}" for k, v in tr.dropped.items()))
        if tr.pieces:
            notes.append(f"{tr.name}: split at gaps into {len(tr.pieces)} pieces, fitted together")
        if active:
            notes.append(f"{tr.name}: {', '.join(active)} on the search box boundary")
        if status == 0:
            notes.append(f"{tr.name}: least_squares stopped at its evaluation limit")
        if fallbacks:
            notes.append(f"{tr.name}: {fallbacks} model solves needed the sample-by-sample fallback")
    E = np.array(est)
    mean = E.mean(axis=0)
    delta = np.abs(E - mean).max(axis=0)
    if len(trials) == 1:
        notes.append("one trial only: the bounds are zero")
    nominal = {n: float(v) for n, v in zip(ESTIMATED, mean)}
    bounds = {f"delta_{n}": float(v) for n, v in zip(ESTIMATED, delta)}
    Pn = P.replace(**nominal)

    # coverage of the data: measured bend, actuation, and its static bend with the nominal plant
    u_all = [tr.u_psi(P) for tr in trials]
    i_lo = int(np.argmin([u.min() for u in u_all]))
    i_hi = int(np.argmax([u.max() for u in u_all]))
    p_lo = trials[i_lo].p_psi[int(np.argmin(u_all[i_lo]))]
    p_hi = trials[i_hi].p_psi[int(np.argmax(u_all[i_hi]))]
    try:
        s_lo, s_hi = math.degrees(static_theta(p_lo, Pn)), math.degrees(static_theta(p_hi, Pn))
    except SoftsegError:
        s_lo = s_hi = math.nan
    ranges = [(float(np.degrees(tr.theta_rad.min())), float(np.degrees(tr.theta_rad.max()))) for tr in trials]
    task = tuple(float(x) for x in task_deg)
    cov = Coverage("data", float(min(u.min() for u in u_all)), float(max(u.max() for u in u_all)), s_lo, s_hi,
                   min(r[0] for r in ranges), max(r[1] for r in ranges), task, "measured", len(ranges),
                   count_covering(ranges, task))
    model = ("reduced first-order model d theta' = alpha R(psi) p - k theta - g(theta) driven by the measured "
             "pressures (inertia and Coriolis neglected), trapezoidal rule at the data's sample rate")
    result = IdentificationResult(
        tuple(tr.name for tr in trials), E, np.array(th0), np.array(nrmse), np.array(std), nominal, bounds, Pn, cov,
        tuple(fits), trials, st, box, tuple(nfev), time.perf_counter() - wall0, tuple(notes), model,
        tuple(on_bound))
    problems = fit_problems(result, max_nrmse)
    if problems and not allow_poor_fit:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise PoorFitError(f"identify: {problems[0]}{more}; no parameters written (--allow-poor-fit keeps them)")
    if problems:
        result = dataclasses.replace(result, notes=result.notes + tuple(f"accepted: {p}" for p in problems))
    return result


# ---------------------------------------------------------------------------------------------------- params.toml

_TOP_KEYS = ("k", "d", "alpha", "delta_k", "delta_d", "delta_alpha")
_TOP_OPTIONAL = {"provenance", "fit", "model", "truth", "trial", "plant_box", "confidence"}
_FIT_KEYS = {"model", "method", "n_trials", "nrmse_max", "nrmse_min", "elapsed_s", "coverage", "covers_task",
             "task_deg", "theta_min_deg", "theta_max_deg", "u_min_psi", "u_max_psi", "theta_static_min_deg",
             "theta_static_max_deg", "start", "search_box_k", "search_box_d", "search_box_alpha", "notes"}
# the two tables that keep the plant box and the estimator confidence apart (older files have neither)
_PLANT_BOX_KEYS = {"method", "units", "delta_k_pct", "delta_d_pct", "delta_alpha_pct"}
_CONFIDENCE_KEYS = {"method", "units", "conf_k", "conf_d", "conf_alpha", "conf_k_pct", "conf_d_pct", "conf_alpha_pct"}
_TRIAL_KEYS = {"name", "file", "sha256", "k", "d", "alpha", "theta0_rad", "nrmse", "std_rel_k", "std_rel_d",
               "std_rel_alpha", "theta_min_deg", "theta_max_deg", "n_samples", "duration_s"}


def write_params(path: str | os.PathLike, result: IdentificationResult) -> Path:
    """Write ``params.toml``: nominal k, d, alpha, their bounds, the per-trial table and the provenance.

    Keys at the top: ``k`` [N.m/rad], ``d`` [N.m.s/rad], ``alpha`` [N.m/psi]
    and ``delta_k``, ``delta_d``, ``delta_alpha`` (absolute, same units: the
    plant box); tables ``[plant_box]`` (how it was made, the half-widths in %),
    ``[confidence]`` (the estimator confidence ``conf_k``, ``conf_d``,
    ``conf_alpha``: what the noise alone allows, kept apart from the box),
    ``[fit]`` (model, method, coverage), ``[model]`` (the known plant
    parameters the fit assumed), ``[truth]`` (synthetic data: the truth and
    ``noise_deg``) and ``[[trial]]`` (estimates, NRMSE, data SHA-256).  The
    file is written beside ``path`` and renamed into place (an existing file
    is replaced; on error nothing changes).

    Returns
    -------
    Path
    """
    path = Path(path)
    r = result
    nom, b = r.nominal, r.bounds
    cov = r.coverage
    files = ", ".join(r.names)
    prov = _provenance(f"identify: {r.n_trials} trials ({files})")
    text = "# softseg identified plant parameters (units: docs/model.md); read with load_params\n"
    text += f"provenance = {toml_value(prov)}\n"
    text += f"k = {toml_value(nom['k'])}  # N.m/rad, mean over the trials\n"
    text += f"d = {toml_value(nom['d'])}  # N.m.s/rad\n"
    text += f"alpha = {toml_value(nom['alpha'])}  # N.m/psi\n"
    text += f"delta_k = {toml_value(b['delta_k'])}  # N.m/rad, the plant box: largest |trial - mean|\n"
    text += f"delta_d = {toml_value(b['delta_d'])}  # N.m.s/rad\n"
    text += f"delta_alpha = {toml_value(b['delta_alpha'])}  # N.m/psi, absolute (not relative to alpha)\n"
    box_pct, conf = r.relative_pct(b, "delta_"), r.confidence
    text += ("\n[plant_box]  # what a design must hold over: the half-widths delta_* above (softseg design, sweep "
             "and report --box identified)\n")
    text += toml_table({"method": PLANT_BOX_METHOD, "units": "delta_k N.m/rad, delta_d N.m.s/rad, delta_alpha N.m/psi",
                        **{f"delta_{n}_pct": box_pct[n] for n in ESTIMATED}})
    text += "\n[confidence]  # what the noise alone allows (not a box to design for)\n"
    conf_pct = r.relative_pct(conf, "conf_")
    text += toml_table({"method": CONFIDENCE_METHOD, "units": "conf_k N.m/rad, conf_d N.m.s/rad, conf_alpha N.m/psi",
                        **conf, **{f"conf_{n}_pct": conf_pct[n] for n in ESTIMATED}})
    fit = {"model": r.model,
           "method": "scipy.optimize.least_squares (trf) per trial in log k, log d, log alpha and theta0; "
                     "exact sensitivity Jacobian",
           "n_trials": r.n_trials, "nrmse_max": float(np.max(r.nrmse)), "nrmse_min": float(np.min(r.nrmse)),
           "elapsed_s": float(r.elapsed_s),
           "coverage": cov.text, "covers_task": bool(cov.covers_task), "task_deg": list(cov.task_deg),
           "theta_min_deg": cov.theta_min_deg, "theta_max_deg": cov.theta_max_deg, "u_min_psi": cov.u_min_psi,
           "u_max_psi": cov.u_max_psi,
           "start": [r.start[n] for n in ESTIMATED]}
    if math.isfinite(cov.theta_static_min_deg):
        fit.update(theta_static_min_deg=cov.theta_static_min_deg, theta_static_max_deg=cov.theta_static_max_deg)
    for n in ESTIMATED:
        fit[f"search_box_{n}"] = list(r.search_box[n])
    fit["notes"] = list(r.notes)
    text += "\n[fit]\n" + toml_table(fit)
    text += "\n[model]  # the known plant parameters the fit assumed\n"
    text += toml_table({k: v for k, v in r.params.as_dict().items() if k not in ESTIMATED})
    if r.truth is not None:
        text += "\n[truth]  # synthetic data: the FMU's overrides of Parameters() and the noise on theta\n"
        text += toml_table({**r.truth, "noise_deg": float(r.noise_deg or 0.0),
                            **({"source": r.truth_source} if r.truth_source else {})})
    for row in r.per_trial:
        text += "\n[[trial]]\n" + toml_table(row)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        raise SoftsegError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


def _number(src, where, key, v, positive: bool):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SoftsegError(f"{src}: {where}{key} = {v!r} is not a finite number")
    if positive and not v > 0 or not positive and not v >= 0:
        raise SoftsegError(f"{src}: {where}{key} = {v!r} must be {'> 0' if positive else '>= 0'}")
    return float(v)


def load_params(path: str | os.PathLike) -> tuple[Parameters, dict[str, float]]:
    """Read ``params.toml`` (:func:`write_params`) back.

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
    vals = {k: _number(src, "", k, d[k], k in ESTIMATED) for k in _TOP_KEYS}
    for table, known in (("fit", _FIT_KEYS), ("truth", set(variables.DEFAULT_PARAMETERS) | {"noise_deg", "source"}),
                         ("plant_box", _PLANT_BOX_KEYS), ("confidence", _CONFIDENCE_KEYS)):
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
    model = d.get("model", {})
    if not isinstance(model, dict):
        raise SoftsegError(f"{src}: [model] must be a table")
    for key in ESTIMATED:
        if key in model:
            raise SoftsegError(f"{src}: [model] {key} belongs at the top level (the identified value)")
    P = Parameters.from_mapping({**model, **{k: vals[k] for k in ESTIMATED}}, f"{src}: [model]")
    return P, {k: vals[k] for k in _TOP_KEYS[3:]}
