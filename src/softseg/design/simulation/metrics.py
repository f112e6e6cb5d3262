"""Performance metrics of one closed-loop run, after the paper draft's Table 2.

:func:`compute_metrics` reduces a trace sampled at every controller step (a mapping of equal-length arrays:
time, reference, plant-truth bend and pressures, mode, contact, saturation) to NP and MPO plus tracking error,
contact timing, mode switches, saturation, recovery and chatter; :func:`metrics_table` prints several runs side
by side.  The metrics: docs/controllers.md, "Scenarios and metrics"; the trace's keys: "The trace the metrics
read"; the divergence rule: docs/design.md, "Divergence".

Examples
--------
>>> from softseg.design.simulation.metrics import compute_metrics, metrics_table
>>> m = compute_metrics(trace, scenario, p_max_psi=25.0)        # doctest: +SKIP
>>> print(metrics_table([{"controller": "smc", "scenario": "object", **m}]))  # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from softseg.design.simulation.scenario import Scenario
from softseg.errors import SoftsegError
from softseg.realtime.columns import DIVERGENCE_COLUMNS, METRICS_COLUMNS
from softseg.realtime.columns import WEIGHT_COLUMNS as _WEIGHT_COLUMNS

__all__ = ["MODES", "TRACE_KEYS", "DIVERGED_THETA_DEG", "DIVERGED_OVERSHOOT_DEG",
           "TABLE_FOOTNOTE", "compute_metrics", "divergence", "metrics_table",
           "measure_chatter", "detector_metrics", "WEIGHT_COLUMNS", "SPEED_EDGES_DEG_S",
           "speed_bin_key", "speed_bin_metrics"]

#: The modes of the switching controller.
MODES = ("normal", "compliant", "recovery")
#: The keys :func:`compute_metrics` needs in a trace.
TRACE_KEYS = METRICS_COLUMNS

#: |theta| beyond this [deg] is a diverged run: a quarter turn, six times the draft's 15 deg references.
DIVERGED_THETA_DEG = 90.0
#: |theta - theta_ref| beyond max|theta_ref| + this [deg] is a diverged run: 60 deg for the draft's
#: references (peak 15 deg).  Not smaller: SMCNDO's wind-up after the plate -- the draft's own Table 2
#: result, a bounded run -- passes the path by 30.5 deg on the nominal plant and up to 48 deg at the
#: feasible corners of the box; the runs that ran away reached 72 deg, 117 deg or NaN (docs/design.md).
DIVERGED_OVERSHOOT_DEG = 45.0
_REF_TOLERANCE_DEG = 1e-3  # theta_ref_deg must be the scenario's reference to this
_CHATTER_MIN_DEG = 0.01  # below this amplitude there is no chatter frequency
_CHATTER_MIN_HZ = 0.5  # slowest frequency counted as chatter
_CHATTER_MIN_SAMPLES = 8


def _f(x) -> float | None:
    return None if x is None else float(x)


def _arrays(trace: Mapping[str, Any], scenario: Scenario) -> dict[str, np.ndarray]:
    missing = [k for k in TRACE_KEYS if k not in trace]
    if missing:
        raise SoftsegError(f"trace: missing key {missing[0]!r} (needs {', '.join(TRACE_KEYS)})")
    a = {k: np.asarray(trace[k]) for k in TRACE_KEYS}
    n = a["t_s"].shape
    if len(n) != 1 or n[0] == 0:
        raise SoftsegError("trace: t_s must be a non-empty 1-d array")
    for k in TRACE_KEYS:
        if a[k].shape != n:
            raise SoftsegError(f"trace: {k} has shape {a[k].shape}, t_s has {n}")
    for k in TRACE_KEYS:
        if k != "mode":
            a[k] = a[k].astype(float)
            if not np.all(np.isfinite(a[k])):
                raise SoftsegError(f"trace: {k} has non-finite values")
    if np.any(np.diff(a["t_s"]) <= 0):
        raise SoftsegError("trace: t_s must be strictly increasing")
    a["mode"] = a["mode"].astype(str)
    bad = sorted({str(m) for m in np.unique(a["mode"])} - set(MODES))
    if bad:
        raise SoftsegError(f"trace: unknown mode {bad[0]!r} (expected one of {', '.join(MODES)})")
    ref = scenario.reference.at(a["t_s"])[0]
    diff = np.abs(a["theta_ref_deg"] - ref)
    i = int(np.argmax(diff))
    if diff[i] > _REF_TOLERANCE_DEG:
        raise SoftsegError(f"trace: theta_ref_deg differs from scenario {scenario.name!r}'s reference by "
                           f"{diff[i]:.3g} deg at t = {a['t_s'][i]:g} s; pass the original path, not the "
                           f"augmented one")
    a["in_contact"] = a["in_contact"] > 0.5
    a["saturated"] = a["saturated"] > 0.5
    return a


def _first_time(t: np.ndarray, bad: np.ndarray) -> float | None:
    return float(t[int(np.argmax(bad))]) if bad.any() else None


def divergence(trace: Mapping[str, Any]) -> str | None:
    """Why a run diverged, or None: the one rule every caller applies (docs/design.md, "Divergence").

    A run has diverged at the first sample where any of these holds:

    * a numeric column of the trace is NaN or infinite;
    * ``|theta_deg| > DIVERGED_THETA_DEG`` (90 deg);
    * ``|theta_deg - theta_ref_deg|`` exceeds max|theta_ref_deg| + ``DIVERGED_OVERSHOOT_DEG``, i.e.
      60 deg for the draft's references (peak 15 deg): the arm is 45 deg beyond the whole path.

    Parameters
    ----------
    trace : mapping of str to array_like
        Needs ``t_s``, ``theta_deg`` and ``theta_ref_deg``; every other column except ``mode`` is
        checked for non-finite values too.

    Returns
    -------
    str or None
        One line naming the criterion, the value and the time [s] of the first violation; None if
        the run stayed inside every bound.  (An FMU that refuses a step is the fourth way to
        diverge; :class:`~softseg.design.simulation.cosim.CoSimulation` reports that itself.)
    """
    missing = [k for k in DIVERGENCE_COLUMNS if k not in trace]
    if missing:
        raise SoftsegError(f"trace: missing key {missing[0]!r} (divergence needs t_s, theta_deg, theta_ref_deg)")
    t = np.asarray(trace["t_s"], dtype=float)
    found: list[tuple[float, str]] = []
    for key, col in trace.items():
        if key == "mode":
            continue
        try:
            x = np.asarray(col, dtype=float)
        except (TypeError, ValueError):  # a text column: nothing to be non-finite
            continue
        when = _first_time(t, ~np.isfinite(x)) if x.shape == t.shape else None
        if when is not None:
            found.append((when, f"{key} is not finite at t = {when:.4g} s"))
    theta = np.asarray(trace["theta_deg"], dtype=float)
    ref = np.asarray(trace["theta_ref_deg"], dtype=float)
    with np.errstate(invalid="ignore"):
        big = np.abs(theta) > DIVERGED_THETA_DEG
        when = _first_time(t, big)
        if when is not None:
            i = int(np.argmax(big))
            found.append((when, f"|theta| = {abs(theta[i]):.4g} deg > {DIVERGED_THETA_DEG:g} deg at t = {when:.4g} s"))
        finite_ref = ref[np.isfinite(ref)]
        bound = (float(np.max(np.abs(finite_ref))) if finite_ref.size else 0.0) + DIVERGED_OVERSHOOT_DEG
        off = np.abs(theta - ref) > bound
        when = _first_time(t, off)
        if when is not None:
            i = int(np.argmax(off))
            found.append((when, f"tracking error |theta - theta_ref| = {abs(theta[i] - ref[i]):.4g} deg > "
                                f"{bound:g} deg at t = {when:.4g} s"))
    return min(found, key=lambda f: f[0])[1] if found else None


def measure_chatter(t: np.ndarray, e: np.ndarray, window: tuple[float, float]) -> dict[str, Any]:
    """The chattering of the signal ``e`` [deg] over ``window`` [s]: the co-simulation's chatter metric.

    Returns ``{"amplitude_deg", "frequency_hz", "window_s"}``: half the 1-99 percentile spread of ``e``
    about its mean in the window, and the frequency of its largest spectral peak (None when there are
    too few samples, or the amplitude is too small to have a frequency).  Shared with
    :mod:`softseg.design.tuning.describing`, whose predictions are measured the same way.
    """
    sel = (t >= window[0]) & (t <= window[1])
    out: dict[str, Any] = {"amplitude_deg": None, "frequency_hz": None, "window_s": [window[0], window[1]]}
    if np.count_nonzero(sel) < _CHATTER_MIN_SAMPLES:
        return out
    ts, x = t[sel], e[sel] - np.mean(e[sel])
    p1, p99 = np.percentile(x, [1.0, 99.0])
    amplitude = 0.5 * float(p99 - p1)
    out["amplitude_deg"] = amplitude
    if amplitude < _CHATTER_MIN_DEG:
        return out
    dt = float(np.median(np.diff(ts)))
    n = len(x)
    nfft = 8 * (1 << (n - 1).bit_length())  # zero padding: a fine frequency grid
    spectrum = np.abs(np.fft.rfft(x * np.hanning(n), nfft))
    freqs = np.fft.rfftfreq(nfft, dt)
    above = np.nonzero(freqs > _CHATTER_MIN_HZ)[0]
    if len(above) == 0:
        return out
    k = int(above[np.argmax(spectrum[above])])
    f = freqs[k]
    if 0 < k < len(spectrum) - 1:  # parabolic interpolation of the peak
        y0, y1, y2 = spectrum[k - 1], spectrum[k], spectrum[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            f += 0.5 * (y0 - y2) / den * (freqs[1] - freqs[0])
    out["frequency_hz"] = float(f)
    return out


def compute_metrics(trace: Mapping[str, Any], scenario: Scenario, p_max_psi: float, *,
                    recovery_band_deg: float = 0.5) -> dict[str, Any]:
    """Metrics of one run.

    Parameters
    ----------
    trace : mapping of str to array_like
        Equal-length arrays sampled at every controller step (keys in the
        module docstring).
    scenario : Scenario
        The scenario that was run; its reference must equal
        ``trace["theta_ref_deg"]`` (to 1e-3 deg).
    p_max_psi : float
        The chamber pressure limit [psi] NP is normalised by, > 0.
    recovery_band_deg : float
        Band [deg] around the reference for ``recovered_s``.

    Returns
    -------
    dict
        JSON-ready (floats, None, lists, dicts):

        ``np``
            Mean over the samples from the first touch (first ``in_contact``)
            until the plate's removal (``t < remove_at_s``) of
            max(p_1, p_2, p_3)/`p_max_psi`; None without a plate or a touch.
        ``mpo_deg``
            Maximum position overshoot: over the window ``mpo_window_s`` =
            [``remove_at_s``, ``t_hold_end_s``], the largest amount by which
            theta passes *beyond* the reference, in the direction from the
            plate towards the peak (for a peak above the plate
            max(theta - theta_ref, 0)); 0 if it never passes it: the error
            while theta is still short of the path does not count. Without a
            plate the window starts at ``t_peak_s`` instead (overshoot after
            reaching the peak) and the direction is from the start towards
            the peak. None if no sample lies in the window.
        ``mpo_window_s``
            That window, [t0, t1] in s.
        ``rmse_deg``
            RMS of theta - theta_ref over the whole run.
        ``max_pressure_psi``
            Largest chamber pressure of the run.
        ``contact_onset_s``, ``contact_end_s``
            First and last sample with ``in_contact``; None without contact.
        ``contact_detected_s``
            First sample in "compliant" mode; None if never.
        ``mode_switches``
            [[t_s, mode], ...]: the first sample's mode, then every change.
        ``saturation_fraction``
            Fraction of samples with a clamped command.
        ``recovered_s``
            First sample time at or after ``remove_at_s`` from which
            |theta - theta_ref| <= `recovery_band_deg` at every sample up to
            ``t_hold_end_s`` (or the end of the trace if that comes first);
            None without a plate or if never.
        ``chatter``
            ``{"amplitude_deg", "frequency_hz", "window_s"}`` of
            theta - theta_ref (minus its mean) during the hold at the peak:
            amplitude = half the range between the 1st and 99th percentiles;
            frequency = the dominant peak above 0.5 Hz of the (Hann-windowed,
            zero-padded) spectrum, None when the amplitude is below 0.01 deg.
            The window is [``t_peak_s``, ``t_hold_end_s``]; with a plate it
            starts at ``recovered_s`` (or at ``remove_at_s`` if the run never
            recovers), if later than ``t_peak_s``, so that the contact and
            recovery do not count as chatter. Both None with fewer than 8
            samples in the window.

        ``wall_time_s`` is not computed here; the caller adds it.

    Raises
    ------
    SoftsegError
        A trace key is missing, the arrays differ in length, hold non-finite
        values or unknown modes, t_s is not increasing, or theta_ref_deg is
        not the scenario's reference.
    """
    if isinstance(p_max_psi, bool) or not (isinstance(p_max_psi, int | float | np.integer) and math.isfinite(p_max_psi)
                                           and p_max_psi > 0):
        raise SoftsegError(f"compute_metrics: p_max_psi = {p_max_psi!r} must be a finite number > 0")
    a = _arrays(trace, scenario)
    t, theta, ref = a["t_s"], a["theta_deg"], a["theta_ref_deg"]
    e = theta - ref
    p = np.maximum(np.maximum(a["p_1_psi"], a["p_2_psi"]), a["p_3_psi"])
    contact, mode = a["in_contact"], a["mode"]
    r, ob = scenario.reference, scenario.obstacle

    onset = t[np.argmax(contact)] if contact.any() else None
    end = t[len(contact) - 1 - np.argmax(contact[::-1])] if contact.any() else None
    compliant = mode == "compliant"
    detected = t[np.argmax(compliant)] if compliant.any() else None

    np_value = None
    if ob is not None and onset is not None:
        sel = (t >= onset) & (t < ob.remove_at_s)
        if sel.any():
            np_value = float(np.mean(p[sel])) / p_max_psi

    def _sign(x: float) -> float:
        return 1.0 if x > 0 else -1.0 if x < 0 else 0.0

    if ob is not None:
        t0 = ob.remove_at_s
        direction = _sign(r.peak_deg - ob.angle_deg) or _sign(r.peak_deg - r.start_deg) or 1.0
    else:
        t0 = r.t_peak_s
        direction = _sign(r.peak_deg - r.start_deg) or 1.0
    # the trapezoid's hold at the peak; a waypoint path's next hold after t0 (its final one: to the end)
    t1 = r.mpo_window_end_s(t0)
    t1 = float(t[-1]) if t1 == math.inf else t1
    window = (t >= t0) & (t <= t1)
    mpo = float(max(np.max(direction * e[window]), 0.0)) if window.any() else None

    recovered = None
    if ob is not None and window.any():
        idx = np.nonzero(window)[0]
        outside = np.nonzero(np.abs(e[idx]) > recovery_band_deg)[0]
        if len(outside) == 0:
            recovered = t[idx[0]]
        elif outside[-1] + 1 < len(idx):
            recovered = t[idx[outside[-1] + 1]]

    chatter_start = r.t_peak_s
    if ob is not None:
        chatter_start = max(chatter_start, recovered if recovered is not None else ob.remove_at_s)
    chatter = measure_chatter(t, e, (float(chatter_start), float(min(r.t_hold_end_s, t[-1]))))

    changes = np.nonzero(mode[1:] != mode[:-1])[0] + 1
    switches = [[float(t[0]), str(mode[0])]] + [[float(t[i]), str(mode[i])] for i in changes]

    return {
        "np": np_value,
        "mpo_deg": mpo,
        "mpo_window_s": [float(t0), float(t1)],
        "rmse_deg": float(np.sqrt(np.mean(e**2))),
        "max_pressure_psi": float(np.max(p)),
        "contact_onset_s": _f(onset),
        "contact_detected_s": _f(detected),
        "contact_end_s": _f(end),
        "mode_switches": switches,
        "saturation_fraction": float(np.mean(a["saturated"])),
        "recovered_s": _f(recovered),
        "chatter": chatter,
    }


#: The trace columns of SMCWNDOS's mismatch weights, in the order of :func:`softseg.realtime.controllers.mismatch_box`.
WEIGHT_COLUMNS = _WEIGHT_COLUMNS


#: The slow ends [deg/s] of the path-speed bins in which :func:`detector_metrics` reports the largest evidence
#: (the path's remembered speed, trace column ``path_speed_deg_s``; the last bin has no upper end).
SPEED_EDGES_DEG_S = (0.0, 0.3, 1.0, 2.0, 3.0, 5.0, 7.0, 9.5, 15.0)


def detector_metrics(trace: Mapping[str, Any], e_th_deg: float, weight_box, settle_s: float = 1.0) -> dict[str, Any]:
    """What SMCWNDOS's contact detector saw in a run: the evidence, and its mismatch model against the box.

    Returns ``evidence_max_nm`` (the largest evidence D after ``settle_s``), ``evidence_off_path_max_nm`` (the
    largest while the measured bend was more than ``e_th_deg`` off the path, where a switch can fire: what the
    thresholds are set from, docs/design.md), ``evidence_by_speed`` (both, among the samples whose remembered path
    speed lay in each bin from one of :data:`SPEED_EDGES_DEG_S` to the next: ``{"speed_deg_s", "max_nm",
    "off_path_max_nm"}``, the bins' slow ends and their maxima) and
    ``mismatch_excess`` (how far the weights of the trace's
    :data:`WEIGHT_COLUMNS` ever went outside ``weight_box``, ``((lo, hi), ...)`` in their units; 0 inside).
    """
    t = np.asarray(trace["t_s"], dtype=float)
    settled = t > settle_s
    d = np.asarray(trace["evidence_nm"], dtype=float)
    off = settled & (np.abs(np.asarray(trace["theta_meas_deg"], dtype=float)
                            - np.asarray(trace["theta_ref_deg"], dtype=float)) > e_th_deg)
    excess = 0.0
    for col, (lo, hi) in zip(WEIGHT_COLUMNS, weight_box):
        w = np.asarray(trace[col], dtype=float)
        excess = max(excess, float(np.max(np.maximum(lo - w, w - hi), initial=0.0)))
    speed = np.asarray(trace["path_speed_deg_s"], dtype=float)

    def by_speed(sel):
        # the largest evidence among the samples whose remembered path speed lies in each bin [edge, next edge):
        # at the bin's slow end a threshold growing with the speed must stay above it (docs/design.md, "Thresholds")
        edges = (*SPEED_EDGES_DEG_S, math.inf)
        out = []
        for lo, hi in zip(edges, edges[1:]):
            b = sel & (speed >= lo) & (speed < hi)
            out.append(float(d[b].max()) if b.any() else 0.0)
        return out

    return {"evidence_max_nm": float(d[settled].max()) if settled.any() else 0.0,
            "evidence_off_path_max_nm": float(d[off].max()) if off.any() else 0.0,
            "evidence_by_speed": {"speed_deg_s": list(SPEED_EDGES_DEG_S), "max_nm": by_speed(settled),
                                  "off_path_max_nm": by_speed(off)},
            "mismatch_excess": max(excess, 0.0)}


def speed_bin_key(kind: str, i: int) -> str:
    """The scalar metric of a sweep line for bin ``i`` of :data:`SPEED_EDGES_DEG_S` (``kind``: "max" or
    "off_path_max"): ``evidence_<kind>_nm_bin<i>``."""
    return f"evidence_{kind}_nm_bin{i}"


def speed_bin_metrics(by_speed: Mapping[str, Any] | None) -> dict[str, float]:
    """:func:`detector_metrics`'s ``evidence_by_speed`` as scalar metrics (:func:`speed_bin_key`); {} for None."""
    if not by_speed:
        return {}
    return {speed_bin_key(kind, i): float(x) for kind in ("max", "off_path_max")
            for i, x in enumerate(by_speed[f"{kind}_nm"])}


def _cell(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


#: The footnote under :func:`metrics_table`: what "-" and DIVERGED mean.
TABLE_FOOTNOTE = ('"-": no value (NP: no plate or no touch; detect delay: no contact or no compliant mode; '
                  'MPO: no sample after the plate/peak). FAILED: the run did not do its task (the reasons are listed; '
                  'docs/design.md, "The task verdict"). DIVERGED means the run left the bounds of docs/design.md; '
                  'its numbers are of the trace up to there and mean nothing as performance.')


def metrics_table(rows: Iterable[Mapping[str, Any]]) -> str:
    """A Table-2-like text table: one line per controller and scenario, and a footnote line.

    Parameters
    ----------
    rows : iterable of mappings
        Each with ``controller`` and ``scenario`` (names) and the keys of
        :func:`compute_metrics`, either flat or under ``metrics``; ``status``
        ("ok" or "diverged", from the co-simulation) when known.

    Returns
    -------
    str
        Columns: controller, scenario, NP (fraction of the pressure limit),
        MPO [deg], RMSE [deg], the detection delay
        ``contact_detected_s - contact_onset_s`` [s], the saturation fraction
        and the status ("ok", "DIVERGED", "-" when not given); "-" where a
        value is None (no plate, no contact, no compliant mode). Rows are
        grouped by scenario in order of first appearance. The last line is
        :data:`TABLE_FOOTNOTE`.
    """
    rows = [{**row, **row.get("metrics", {})} for row in rows]
    scenarios = list(dict.fromkeys(str(row["scenario"]) for row in rows))
    head = ("controller", "scenario", "NP [-]", "MPO [deg]", "RMSE [deg]", "detect delay [s]", "sat [-]", "status")
    body = []
    for sc in scenarios:
        for row in rows:
            if str(row["scenario"]) != sc:
                continue
            onset, detected = row.get("contact_onset_s"), row.get("contact_detected_s")
            delay = None if onset is None or detected is None else detected - onset
            status = row.get("status")
            body.append((str(row["controller"]), sc, _cell(row.get("np"), ".3f"), _cell(row.get("mpo_deg"), ".3f"),
                         _cell(row.get("rmse_deg"), ".3f"), _cell(delay, ".3f"),
                         _cell(row.get("saturation_fraction"), ".3f"),
                         "-" if status is None else "DIVERGED" if status == "diverged" else str(status)))
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]

    def line(cells):
        return "  ".join(c.ljust(w) if i < 2 or i == len(cells) - 1 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(head), "  ".join("-" * w for w in widths), *(line(r) for r in body), TABLE_FOOTNOTE])
