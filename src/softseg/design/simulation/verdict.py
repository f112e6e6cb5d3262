"""The task verdict of one run: ``ok`` only when the arm did the task, ``failed`` with the reasons, or ``diverged``.

A run's task (docs/design.md, "The task verdict"): follow the reference path; where a plate obstructs it, rest
against the plate, and be back on the path within :attr:`TaskBounds.return_s` once it is free again.  For the
controller with a contact detector (SMCWNDOS) also: switch to Compliant only in contact, detect every contact
that pushes, and come back to Normal.  :func:`task_failures` judges a trace against these rules, from the plant
truth (the bend, the plate contact, the original reference) and the mode column only, whatever the controller
believed; :func:`run_status` combines them with the divergence rule (:func:`.metrics.divergence`).
:func:`rig_failures` adds the virtual rig's own rule (the share of periods held or in the safe state).

Examples
--------
>>> import numpy as np
>>> from softseg.design.simulation.scenario import FREE
>>> t = np.arange(0.0, 50.0, 1 / 120)
>>> ref = FREE.reference.at(t)[0]
>>> trace = {"t_s": t, "theta_ref_deg": ref, "theta_deg": ref + 0.1, "mode": np.full(t.shape, "normal"),
...          "in_contact": np.zeros_like(t), "saturated": np.zeros_like(t), "obstacle_present": np.zeros_like(t)}
>>> task_failures(trace, FREE, detector=True)
[]
>>> trace["theta_deg"] = np.zeros_like(t)          # an arm that never moves
>>> print(task_failures(trace, FREE, detector=True)[0])   # doctest: +ELLIPSIS
left the path in free motion: |theta - theta_ref| up to 15 deg (bound 2 deg ...) for 40 s from t = 4.508 s
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from softseg.design.simulation.scenario import Scenario
from softseg.errors import SoftsegError

__all__ = ["TaskBounds", "TASK_BOUNDS", "STATUSES", "task_failures", "rig_failures", "run_status",
           "DETECTOR_CONTROLLERS", "HIGH_FAULT_STATES", "LOW_FAULT_STATES"]

#: What a run ends as: the task was done, it was not (with reasons), or the run left every bound.
STATUSES = ("ok", "failed", "diverged")
#: The controllers with a contact detector, judged on the mode rules too.
DETECTOR_CONTROLLERS = ("smcwndos",)


@dataclass(frozen=True)
class TaskBounds:
    """The documented bounds of the task verdict (docs/design.md, "The task verdict").

    Attributes
    ----------
    path_deg : float
        Free motion: the arm may be off the path by this [deg] ...
    path_lag_s : float
        ... plus this much of the path's own motion [s] (|e| <= path_deg + |d theta_ref/dt| path_lag_s: on a
        ramp the arm may trail the path by this time) ...
    path_s : float
        ... and beyond that for at most this long [s] at a time,
    swing_deg : float
        ... and never by more than this [deg], however briefly (a swing past the path or past the band around a
        contact: the overshoot a runaway starts with).
    return_s, return_deg_s : float
        Once the path is free again (the plate removed, or the path back on the free side of it), the arm has
        this long [s] to be back on the path and (with a detector) in Normal mode, plus the time to close the
        gap it was left with at the draft's path rate ``return_deg_s`` [deg/s] (the draft's Recovery ramp:
        back from a plate 18 deg under the path takes 18 s at 1 deg/s).
    contact_grace_s : float
        A switch to Compliant counts as a detection when the tip touches the plate, or touched it at most
        this long [s] before (the observer's lag).
    detect_deg, detect_s : float
        A contact must be detected (Compliant) within ``detect_s`` [s] of the moment the reference has
        passed the point of the touch by ``detect_deg`` [deg]: a plate within detect_deg of the path is not
        an obstacle that pushes.
    saturation_s : float
        The pressures may stay pinned at a limit (the command beyond it, the same way) for at most this long [s] at
        a time without contact.
    rig_faults : float
        The virtual rig: the largest share of high-level periods held (no valid frame) or in the safe state.
    """

    path_deg: float = 2.0
    path_lag_s: float = 0.5
    path_s: float = 1.0
    swing_deg: float = 5.0
    return_s: float = 10.0
    return_deg_s: float = 1.0
    contact_grace_s: float = 1.0
    detect_deg: float = 0.5
    detect_s: float = 3.0
    saturation_s: float = 2.0
    rig_faults: float = 0.02

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
                raise SoftsegError(f"TaskBounds: {f.name} = {v!r} must be a finite number >= 0")
        # a zero rate would make the return window endless (the rule off); a share is at most 1
        if not self.return_deg_s > 0:
            raise SoftsegError(f"TaskBounds: return_deg_s = {self.return_deg_s!r} must be > 0")
        if self.rig_faults > 1:
            raise SoftsegError(f"TaskBounds: rig_faults = {self.rig_faults!r} is a share: at most 1")


#: The bounds every tool judges with.
TASK_BOUNDS = TaskBounds()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True stretches of ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def _longest(t: np.ndarray, mask: np.ndarray, dt: float) -> tuple[float, float, int, int]:
    """(duration [s], start time [s], i0, i1) of the longest True stretch of ``mask`` (0, nan, 0, 0: none)."""
    best = (0.0, math.nan, 0, 0)
    for i0, i1 in _runs(mask):
        dur = float(t[i1 - 1] - t[i0]) + dt
        if dur > best[0]:
            best = (dur, float(t[i0]), i0, i1)
    return best


def _latest(mark: np.ndarray) -> np.ndarray:
    """Per sample, the index of the latest sample at or before it where ``mark`` holds (-1 before any)."""
    return np.maximum.accumulate(np.where(mark, np.arange(len(mark)), -1))


def _since(t: np.ndarray, mark: np.ndarray) -> np.ndarray:
    """Per sample, the time [s] since the latest sample (at or before it) where ``mark`` holds; inf before any."""
    last = _latest(mark)
    out = np.full(len(t), math.inf)
    seen = last >= 0
    out[seen] = t[seen] - t[last[seen]]
    return out


def _column(trace: Mapping[str, Any], key: str, n: int, default: float = 0.0) -> np.ndarray:
    if key not in trace:
        return np.full(n, default)
    return np.asarray(trace[key], dtype=float)


def task_failures(trace: Mapping[str, Any], scenario: Scenario, *, detector: bool,
                  bounds: TaskBounds = TASK_BOUNDS) -> list[str]:
    """The rules of the task the run broke, one line each (empty: the task was done).

    Parameters
    ----------
    trace : mapping of str to array_like
        One row per controller step: ``t_s``, ``theta_ref_deg`` (the original path), ``theta_deg`` (plant
        truth), ``mode``, ``in_contact``, ``saturated`` with ``u`` and ``u_applied`` (which way), and
        ``obstacle_present`` when there is a plate (else the scenario's ``remove_at_s`` says when it went).
        Finite (the caller cuts a diverged run's trace).
    scenario : Scenario
        The scenario run (its plate).
    detector : bool
        The controller has a contact detector (SMCWNDOS): judge the mode rules too.
    bounds : TaskBounds

    Returns
    -------
    list of str
        In the order of the rules: free motion off the path, off the path after a contact, saturation without
        contact, and with a detector: a false contact, a missed contact, a mode that did not come back.
    """
    t = np.asarray(trace["t_s"], dtype=float)
    n = len(t)
    if n < 2:
        return []
    dt = float(np.median(np.diff(t)))
    theta = np.asarray(trace["theta_deg"], dtype=float)
    ref = np.asarray(trace["theta_ref_deg"], dtype=float)
    e = theta - ref
    contact = _column(trace, "in_contact", n) > 0.5
    saturated = _column(trace, "saturated", n) > 0.5
    mode = np.asarray(trace["mode"]).astype(str) if "mode" in trace else np.full(n, "normal")
    ob = scenario.obstacle
    b = bounds
    out: list[str] = []

    # where the plate obstructs the path: in place, and the path beyond it (seen from the start)
    if ob is not None:
        present = (_column(trace, "obstacle_present", n, math.nan) > 0.5) if "obstacle_present" in trace \
            else t < ob.remove_at_s
        side = math.copysign(1.0, ob.angle_deg - float(ref[0])) if ob.angle_deg != ref[0] else 1.0
        obstructed = present & (side * (ref - ob.angle_deg) > 0.0)
        plate = ob.angle_deg
    else:
        obstructed = np.zeros(n, dtype=bool)
        plate = math.nan
    held = obstructed | contact                       # the plate holds the arm, or may
    after = _since(t, held)                           # time since the plate last held it
    last = _latest(held)
    # the gap the plate left the arm with, closed at the draft's path rate, and return_s on top
    gap = np.where(last >= 0, np.abs(e[np.maximum(last, 0)]), 0.0)
    excused = after <= b.return_s + gap / max(b.return_deg_s, 1e-9)

    # 1. free motion: on the path, within its lag allowance
    rate = np.abs(np.gradient(ref, t))
    allowed = b.path_deg + rate * b.path_lag_s
    off = ~excused & (np.abs(e) > allowed)
    dur, t0, i0, i1 = _longest(t, off, dt)
    swing = ~excused & (np.abs(e) > allowed + b.swing_deg)
    if dur > b.path_s or swing.any():
        if dur <= b.path_s:   # only a swing: report it
            i0 = int(np.argmax(swing))
            i1, t0, dur = i0 + 1, float(t[i0]), dt
        worst = float(np.max(np.abs(e[i0:i1])))
        out.append(f"left the path in free motion: |theta - theta_ref| up to {worst:.3g} deg (bound "
                   f"{b.path_deg:g} deg + {b.path_lag_s:g} s of the path's motion, for at most {b.path_s:g} s and "
                   f"never by {b.swing_deg:g} deg more) for {dur:.3g} s from t = {t0:.4g} s")

    # 2. around a contact: between the plate and the path, no further (an overshoot after the release)
    if ob is not None:
        lo = np.minimum(ref, plate) - b.path_deg - rate * b.path_lag_s
        hi = np.maximum(ref, plate) + b.path_deg + rate * b.path_lag_s
        past = np.maximum(theta - hi, lo - theta)
        outside = excused & (past > 0.0)
        dur, t0, i0, i1 = _longest(t, outside, dt)
        swing = excused & (past > b.swing_deg)
        if dur > b.path_s or swing.any():
            if dur <= b.path_s:
                i0 = int(np.argmax(swing))
                i1, t0, dur = i0 + 1, float(t[i0]), dt
            out.append(f"left the path around the contact: {float(np.max(past[i0:i1])):.3g} deg beyond the band "
                       f"between the plate and the path for {dur:.3g} s from t = {t0:.4g} s")

    # 3. saturation without contact: pinned at one limit (a command beyond it, the same way, all along); a
    # switching controller that touches both limits in turn (SMC's chatter) is not pinned
    if "u" in trace and "u_applied" in trace:
        ask = _column(trace, "u", n) - _column(trace, "u_applied", n)
        sides = (saturated & (ask > 0) & ~excused, saturated & (ask < 0) & ~excused)
    else:   # which way is not known: every saturated sample counts (stricter, never silent)
        sides = (saturated & ~excused,)
    for pinned in sides:
        dur, t0, _, _ = _longest(t, pinned, dt)
        if dur > b.saturation_s:
            out.append(f"saturated for {dur:.3g} s without contact from t = {t0:.4g} s (pinned at a pressure "
                       f"limit; bound {b.saturation_s:g} s)")
            break

    if not detector:
        return out

    # 4. a switch to Compliant must be a contact (or the end of one, seen through the observer's lag)
    touched = _since(t, contact)
    entries = [i for i in range(n) if mode[i] == "compliant" and (i == 0 or mode[i - 1] != "compliant")]
    false = [i for i in entries if touched[i] > b.contact_grace_s]
    if false:
        out.append(f"false contact: Compliant at t = {t[false[0]]:.4g} s with no contact"
                   + (f" ({len(false)} times)" if len(false) > 1 else ""))

    # 5. every contact that pushes is detected
    episodes = _merge(_runs(contact), t, b.contact_grace_s)
    compliant = mode == "compliant"
    for i0, i1 in episodes:
        touch = float(theta[i0])
        ahead = np.nonzero(side * (ref[i0:i1] - touch) >= b.detect_deg)[0] if ob is not None else []
        if len(ahead) == 0:
            continue        # the path never went detect_deg beyond the touch: nothing pushed
        t_due = float(t[i0 + ahead[0]]) + b.detect_s
        if t_due > t[i1 - 1]:
            continue        # the contact ended before it had to be detected
        due = int(np.searchsorted(t, t_due, side="right"))
        if not compliant[i0:due].any():
            out.append(f"contact not detected: the tip touched the plate at t = {t[i0]:.4g} s and the machine "
                       f"was not Compliant by t = {t_due:.4g} s")
            break

    # 6. every excursion out of Normal ends once the plate has let go
    late = (mode != "normal") & ~excused
    if late.any():
        i = int(np.argmax(late))
        when = ("with no plate holding the arm" if not held[:i + 1].any() else
                f"{after[i]:.3g} s after the plate let go (t = {t[i] - after[i]:.4g} s; bound {b.return_s:g} s + "
                f"the {gap[i]:.3g} deg gap at {b.return_deg_s:g} deg/s)")
        out.append(f"out of Normal: {mode[i]} at t = {t[i]:.4g} s {when}")
    return out


def _merge(runs: Sequence[tuple[int, int]], t: np.ndarray, gap_s: float) -> list[tuple[int, int]]:
    """Contact stretches closer than ``gap_s`` [s] joined (a tip bouncing on the plate is one contact)."""
    out: list[tuple[int, int]] = []
    for i0, i1 in runs:
        if out and t[i0] - t[out[-1][1] - 1] <= gap_s:
            out[-1] = (out[-1][0], i1)
        else:
            out.append((i0, i1))
    return out


#: The high level's states that are not control: the last command held (no valid frame), or the safe flag.
HIGH_FAULT_STATES = ("hold", "safe")
#: The low level's states that are not the high level's command: the watchdog, a safe request, a link flood, a
#: latched fault.
LOW_FAULT_STATES = ("watchdog", "safe_request", "flood", "fault_nonfinite", "fault_i2c")


def rig_failures(high_states: Sequence[str], low_states: Sequence[str] = (),
                 bounds: TaskBounds = TASK_BOUNDS) -> list[str]:
    """The virtual rig's rule: the share of each level's periods that were not control.

    ``high_states``: the high level's ``state`` column, one per period (``run``, ``hold``, ``safe``, ``wait``);
    ``low_states``: the low level's over the same time (``run``, ``watchdog``, ``safe_request``, ...).  Each
    level's share of :data:`HIGH_FAULT_STATES` / :data:`LOW_FAULT_STATES` periods must stay within
    ``bounds.rig_faults``.
    """
    out = []
    for level, states, bad in (("high", high_states, HIGH_FAULT_STATES), ("low", low_states, LOW_FAULT_STATES)):
        s = np.asarray(list(states), dtype=str)
        if s.size == 0:
            if level == "high":
                out.append("the high level logged no period")
            continue
        share = float(np.mean(np.isin(s, bad)))
        if share > bounds.rig_faults:
            listed = ", ".join(f"{int(np.sum(s == k))} {k}" for k in bad if np.any(s == k))
            out.append(f"the {level} level was not in control for {100 * share:.3g} % of its periods ({listed} "
                       f"of {s.size}; bound {100 * bounds.rig_faults:g} %)")
    return out


def run_status(diverged_reason: str | None, failures: Sequence[str]) -> str:
    """``"diverged"`` when the divergence rule fired, else ``"failed"`` when a task rule did, else ``"ok"``."""
    if diverged_reason is not None:
        return "diverged"
    return "failed" if failures else "ok"
