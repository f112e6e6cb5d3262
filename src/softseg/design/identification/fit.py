"""The grey-box fit of k, d and alpha, one trial at a time, and its result (draft section 3, Fig 5).

Each trial is fitted by :func:`scipy.optimize.least_squares` on the reduced first-order model
(:mod:`.reduced_model`) driven by the measured pressures, with the exact sensitivity Jacobian;
the nominal values are the means over the trials, the plant box the largest deviation from the mean, the
estimator confidence the Gauss-Newton 2 sigma (docs/design.md, "Identification" and "The box").
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from softseg.design.identification.coverage import TASK_RANGE_DEG, Coverage, count_covering
from softseg.design.identification.reduced_model import ReducedModel, uniform_grid
from softseg.design.identification.trials import Trial, check_trial, load_trials, trial_label
from softseg.design.plotting import no_mathtext, to_frame
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, segment_math, static_theta, variables
from softseg.realtime.gains import ratio_bounds
from softseg.realtime.params import ESTIMATED, UNITS

__all__ = ["DEFAULT_SEARCH_BOX", "MAX_NRMSE", "PLANT_BOX_METHOD", "CONFIDENCE_METHOD", "PoorFitError",
           "IdentificationResult", "identify", "fit_problems", "plant_box"]

#: The most model solves (with the Jacobian) the search of one trial makes; well-excited trials need 10 to 40.
MAX_NFEV = 300
__all__ += ["MAX_NFEV"]
#: The box the search stays in (lower, upper), in the units of :data:`UNITS`; all > 0.
DEFAULT_SEARCH_BOX: dict[str, tuple[float, float]] = {"k": (1e-3, 20.0), "d": (1e-3, 50.0), "alpha": (1e-5, 1.0)}
_COND_MAX = 1e8  # condition number of the column-scaled Jacobian above which a trial is refused
#: A trial fitted worse than this NRMSE (fit below 80 %) is a failed identification unless allowed.
#: The same for rig data and for synthetic trials on the lab fabric (NRMSE 0.03 to 0.05 there, docs/model.md):
#: the model error the fabric effects leave is well inside it, so no check is relaxed for them.
MAX_NRMSE = 0.2
#: How the plant box (``delta_*``) is made: what a design must hold over.
PLANT_BOX_METHOD = ("largest |trial - mean| of the per-trial alpha, k/alpha and d/alpha (the draft's method, on the "
                    "quantities the trials pin down each: their k, d, alpha move together, by a scale only gravity "
                    "fixes): how much the plant the reduced model stands for changes from one excitation to the "
                    "next; delta_k and delta_d are the box's largest |k - k0|, |d - d0|")
#: How the estimator confidence (``conf_*``) is made: what the measurement noise alone allows.
CONFIDENCE_METHOD = ("2 sigma of one trial's estimate, the largest over the trials, from the Gauss-Newton "
                     "covariance sigma^2 (J^T J)^-1 with sigma^2 the residual variance (an upper bound on the "
                     "noise's share when the residual holds model error)")


class PoorFitError(SoftsegError):
    """The fit ended on a search bound or explains the data poorly: a failed identification (exit status 1)."""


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
    converged : tuple of bool
        Per trial, whether the search converged (False: it stopped at its evaluation limit, :data:`MAX_NFEV`,
        a failed fit, :func:`fit_problems`).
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
    converged: tuple[bool, ...] = ()           # per trial: False when the search stopped at its evaluation limit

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

        b, a0 = self.bounds, self.nominal["alpha"]
        ratios = ""
        if b.get("shape") == "ratios":
            kr, dr = self.nominal["k"] / a0, self.nominal["d"] / a0
            ratios = (f"; alpha +/- {100 * b['delta_alpha'] / a0:.1f} % with k/alpha {kr:.4g} +/- "
                      f"{b['delta_k_per_alpha']:.3g} psi/rad ({100 * b['delta_k_per_alpha'] / kr:.1f} %) and d/alpha "
                      f"{dr:.4g} +/- {b['delta_d_per_alpha']:.3g} psi.s/rad "
                      f"({100 * b['delta_d_per_alpha'] / dr:.1f} %)")
        return [f"plant box (largest |trial - mean| of alpha, k/alpha, d/alpha: what the design must hold over; its "
                f"hull) {fmt(self.bounds, 'delta_')}{ratios}",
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

    @no_mathtext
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
        raise SoftsegError(f"{trial_label(tr)}: the model leaves |theta| <= pi from the start values; give other start "
                           "values")
    sol = least_squares(lambda x: evaluate(x)[0] - meas, x0, jac=lambda x: evaluate(x)[1], bounds=(lo, hi),
                        method="trf", x_scale=1.0, ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=MAX_NFEV)
    theta_sim = [model.solve(*np.exp(sol.x[:3]), sol.x[3 + i]) for i, (model, _, _) in enumerate(pieces)]
    if any(th is None for th in theta_sim) or not np.all(np.isfinite(sol.x)):
        raise SoftsegError(f"{trial_label(tr)}: the fit diverged")
    theta_sim = np.concatenate(theta_sim)
    resid = theta_sim - meas
    spread = np.linalg.norm(meas - meas.mean())
    nrmse = float(np.linalg.norm(resid) / spread) if spread > 0 else math.inf
    J = sol.jac
    scale = np.linalg.norm(J, axis=0)
    if np.any(scale == 0) or np.linalg.cond(J / np.where(scale == 0, 1.0, scale)) > _COND_MAX:
        raise SoftsegError(f"{trial_label(tr)}: k, d and alpha are not separately identifiable from this trial "
                           "(the model fixes only alpha/d and k/d without a gravity torque g(theta); is g = 0?)")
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

    est, th0, nrmse, std, nfev, fits, notes, on_bound, stopped = [], [], [], [], [], [], [], [], []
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
        stopped.append(status == 0)
        if fallbacks:
            notes.append(f"{tr.name}: {fallbacks} model solves needed the sample-by-sample fallback")
    E = np.array(est)
    mean = E.mean(axis=0)
    if len(trials) == 1:
        notes.append("one trial only: the bounds are zero")
    nominal = {n: float(v) for n, v in zip(ESTIMATED, mean)}
    Pn = P.replace(**nominal)
    bounds = plant_box(E, Pn)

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
        tuple(on_bound), tuple(not x for x in stopped))
    problems = fit_problems(result, max_nrmse)
    if problems and not allow_poor_fit:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise PoorFitError(f"identify: {problems[0]}{more}; no parameters written (--allow-poor-fit keeps them)")
    if problems:
        result = dataclasses.replace(result, notes=result.notes + tuple(f"accepted: {p}" for p in problems))
    return result


def plant_box(estimates: np.ndarray, nominal: Parameters) -> dict:
    """The plant box of per-trial estimates (rows k, d, alpha) around ``nominal`` (their mean): ``Bounds`` keys.

    The box of ``alpha``, ``k/alpha`` and ``d/alpha``, each the largest |trial - mean| (:data:`PLANT_BOX_METHOD`):
    without gravity the data fix only the ratios, and a trial's k, d and alpha move together (on the lab fabric's
    nine trials the three correlate at 0.993-0.999, k/alpha spreads 8 %, d/alpha 2 %, alpha 54 %); the draft's box
    of each alone holds corners no trial is near (k/alpha four times the trials').  docs/design.md, "The box".
    """
    k, d, a = estimates[:, 0], estimates[:, 1], estimates[:, 2]
    k0, d0, a0 = nominal.k, nominal.d, nominal.alpha
    b = ratio_bounds(nominal, float(np.max(np.abs(a - a0))), float(np.max(np.abs(k / a - k0 / a0))),
                     float(np.max(np.abs(d / a - d0 / a0))))
    return {"delta_k": b.delta_k, "delta_d": b.delta_d, "delta_alpha": b.delta_alpha, "shape": b.shape,
            "delta_k_per_alpha": b.delta_k_per_alpha, "delta_d_per_alpha": b.delta_d_per_alpha}


def fit_problems(result: IdentificationResult, max_nrmse: float = MAX_NRMSE) -> list[str]:
    """What makes ``result`` a failed identification: estimates on the search box's bound, poor fits.

    An estimate on a bound is the box's value, not the data's; a poor fit (NRMSE above ``max_nrmse``)
    is data the model does not explain (units, a wrong column, a different plant); a search that stopped at
    its evaluation limit did not find the estimate at all (data that do not excite the arm).
    """
    out = []
    converged = result.converged or (True,) * len(result.names)
    for name, active, q, done in zip(result.names, result.active, result.nrmse, converged):
        if not done:   # k = 11.1 against a true 0.49 from a plan that held one chamber still, accepted before
            out.append(f"{name}: the fit stopped at its evaluation limit ({MAX_NFEV} model solves) without "
                       "converging: the data do not fix k, d and alpha (does the plan excite the arm?)")
        if active:
            out.append(f"{name}: {', '.join(active)} ended on the search box bound "
                       f"({', '.join(f'{a} in {result.search_box[a]}' for a in active)})")
        if not q <= max_nrmse:
            out.append(f"{name}: NRMSE {q:.3g} is above {max_nrmse:g} (fit {100 * (1 - q):.0f} %)")
    return out
