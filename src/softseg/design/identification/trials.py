"""Identification trials: the rig's telemetry read and checked, synthetic trials played through the FMU.

One CSV per trial (the columns of :data:`TELEMETRY_COLUMNS`, the one angle column of docs/rig.md), the rig's
own trial files with their ``state`` column and gaps (:func:`read_rig_trial`), and the same made from a plan
with the segment FMU (:func:`synthetic_trials`); what is refused and why is in docs/design.md, "Data".
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softseg import __version__
from softseg.design.identification.excitation import ExcitationPlan, load_plan
from softseg.design.identification.numeric_csv import MIN_TRIAL_ROWS, MIN_TRIAL_S, read_numeric_csv
from softseg.design.simulation.fmu_instance import FmuInstance
from softseg.errors import SoftsegError
from softseg.files import atomic_dir, csv_rows, csv_text, decode_utf8, read_bytes, read_toml, toml_table
from softseg.plant_fmu import Parameters, segment_math
from softseg.realtime.columns import SYNTHETIC_COLUMNS, TELEMETRY_COLUMNS

__all__ = ["LEGACY_THETA", "SYNTHETIC_COLUMNS", "SAMPLE_RATE_RANGE_HZ", "MAX_TRIAL_BYTES",
           "MAX_TRIAL_ROWS", "RIG_DROPPED_STATES", "MAX_GAP_PERIODS", "MIN_PIECE_ROWS", "Trial", "trial_label",
           "read_rig_trial", "load_trials", "check_trial", "write_trials", "provenance", "FmuPlayer",
           "synthetic_trials"]

# TELEMETRY_COLUMNS: the columns every telemetry file must have (others are ignored; softseg.realtime.columns).
# The bend is in degrees, as in trace.csv and the draft's tables (docs/rig.md, "The angle column");
# :data:`LEGACY_THETA` files are read in radians.  SYNTHETIC_COLUMNS: the synthetic files' (then the commands).
#: The angle column of the files softseg 0.x wrote before one angle column was chosen (radians).
LEGACY_THETA = "theta_rad"
_SYNTHETIC_TOML = "synthetic.toml"
_THETA_LIMIT = {"theta_deg": (-180.0, 180.0, "not a bend in degrees"),
                LEGACY_THETA: (-math.pi, math.pi, "degrees instead of radians?")}
#: Plausible sample rates of a trial [Hz] (the rig logs at 120 Hz, plans are written at 100 Hz): outside,
#: ``t_s`` is in other units (milliseconds give 0.12 Hz) or the file is not a trial.
SAMPLE_RATE_RANGE_HZ = (5.0, 10_000.0)
#: The largest trial file read [bytes] and the most rows fitted: the fit solves the model at every sample
#: (a 108 MB file gave no result in 120 s).  A 60 s trial at 120 Hz is ~7200 rows and ~2 MB of telemetry.
MAX_TRIAL_BYTES = 64 * 1024 * 1024
MAX_TRIAL_ROWS = 200_000
_WHY_ROWS = "the fit solves the model at every sample: split it into trials or decimate it"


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


def _header_of(path: Path, text: str) -> list[str] | None:
    for _, cells in csv_rows(path, text):
        if not cells or all(not c.strip() for c in cells) or cells[0].lstrip().startswith("#"):
            continue
        return [c.strip() for c in cells]
    return None


_WHY_BYTES = ("the fit solves the model at every sample: split it into trials or keep only the columns t_s, "
              "p_1..3_psi, theta_deg")


def _read_trial_bytes(path: Path) -> bytes:
    """A trial file, bounded: a regular file of at most :data:`MAX_TRIAL_BYTES` (softseg.files.read_bytes)."""
    return read_bytes(path, "trial file", MAX_TRIAL_BYTES, _WHY_BYTES)


def read_rig_trial(path: str | os.PathLike, data: bytes | None = None) -> Trial:
    """One trial file of the rig (a ``state`` column): rows not in state ``run`` dropped, gaps split.

    Rows the rig marked ``hold``, ``invalid``, ``safe`` (or ``wait``) are left out and counted
    (:attr:`Trial.dropped`); the remaining rows are read as strictly as :func:`load_trials` reads any
    telemetry (a NaN or non-number in them, or ``t_s`` not increasing, is refused with the file and
    line).  A step of ``t_s`` longer than :data:`MAX_GAP_PERIODS` median steps (dropped rows, lost
    frames) splits the trial into pieces (:attr:`Trial.pieces`) that the fit treats as one trial with
    an initial bend per piece; pieces shorter than :data:`MIN_PIECE_ROWS` rows are left out.
    """
    path = Path(path)
    raw = _read_trial_bytes(path) if data is None else data
    text = decode_utf8(path, raw)
    header = _header_of(path, text)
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
        cells = next((c for _, c in csv_rows(path, line, first_line=n)), [])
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
                               max_gap_factor=math.inf, min_rows=2, min_duration_s=0.0, max_rows=MAX_TRIAL_ROWS,
                               why_max_rows=_WHY_ROWS)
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
        raw = _read_trial_bytes(f)    # once, bounded: a FIFO or a 200 MB file is refused here, not read
        header = _header_of(f, decode_utf8(f, raw))
        if header is not None and "state" in header:
            tr = read_rig_trial(f, raw)            # the rig's own telemetry: marked rows dropped, gaps split
            check_trial(tr)
            trials.append(tr)
            continue
        if header is not None and "theta_meas_deg" in header:
            raise SoftsegError(f"{f}:1: a co-simulation or virtual-rig result (trace.csv: the plant's true bend), "
                               "not rig data; identify from the trial files of softseg rig excite (docs/rig.md)")
        required, theta_of = _angle_column(header)
        cols, digest = read_numeric_csv(f, required, data=raw, limits=_THETA_LIMIT, max_rows=MAX_TRIAL_ROWS,
                                        why_max_rows=_WHY_ROWS)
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
            raise SoftsegError(f"{trial_label(tr)}: t_s steps by {step:.6g} (median), a sample rate of {rate:.6g} Hz, "
                               f"outside the plausible {lo:g}..{hi:g} Hz{hint}")
    if t.size > MAX_TRIAL_ROWS:
        raise SoftsegError(f"{trial_label(tr)}: {t.size} rows is more than the {MAX_TRIAL_ROWS} a trial may have "
                           "(the fit solves the model at every sample): split it into trials or decimate it")


def trial_label(tr: Trial) -> str:
    """How messages name a trial: its file, or its name marked synthetic before it is written."""
    return tr.source if tr.source != "synthetic" else f"{tr.name} (synthetic)"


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
        head = {"noise_deg": float(tr.noise_deg or 0.0), "provenance": provenance("synthetic_trials")}
        if tr.truth_source:
            head["truth_source"] = tr.truth_source
        text += toml_table(head)
        text += "\n[truth]  # overrides of Parameters() in the FMU (units: docs/model.md)\n" + toml_table(tr.truth)
        files[_SYNTHETIC_TOML] = text
    return atomic_dir(Path(out_dir), files, overwrite)


def provenance(what: str) -> str:
    """``softseg <version> <what>, <UTC time>``: the line every file identification writes starts from."""
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return f"softseg {__version__} {what}, {now}"


class FmuPlayer:
    """Plays pressure commands into the Co-Simulation FMU (a
    :class:`~softseg.design.simulation.fmu_instance.FmuInstance`)."""

    _READ = ("theta", "p_1_psi", "p_2_psi", "p_3_psi")
    _WRITE = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")

    def __init__(self, fmu: str | os.PathLike | None):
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
        The plan, or its folder (:func:`~softseg.design.identification.excitation.load_plan`).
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
        draw from the lab fabric, :func:`softseg.design.simulation.scenario.lab_fabric`, unless told otherwise).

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
    player = FmuPlayer(fmu)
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
