"""The task verdict (design.simulation.verdict) against the bounds documented in docs/design.md, "The task verdict".

Every trace here is built by hand with numpy: the scenario's own reference path (``Scenario.reference.at``), an
arm placed explicitly (on the path, resting on the plate, or off by a set amount for a set time), and the mode,
contact and saturation columns set sample by sample.  The expected verdict follows from the documented numbers
(2 deg + 0.5 s of the path's rate, for at most 1 s, never 5 deg more; the band between plate and path; 2 s pinned;
10 s + the gap at 1 deg/s; 1 s of contact grace; detection 3 s after the path passes the touch by 0.5 deg; 2 % of
the rig's periods) by arithmetic in the test, with one trace just inside each bound and one just outside.  The
end-to-end tests run the real co-simulation and the CLI and check the verdict against a reduction of the trace.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from softseg.design.simulation.scenario import FREE, OBJECT, Obstacle, Reference, Scenario, load_scenario
from softseg.design.simulation.verdict import (
    STATUSES,
    TASK_BOUNDS,
    TaskBounds,
    rig_failures,
    run_status,
    task_failures,
)
from softseg.errors import SoftsegError

# the documented bounds, written out here (not read from TASK_BOUNDS): a changed bound fails these tests
PATH_DEG, PATH_LAG_S, PATH_S, SWING_DEG = 2.0, 0.5, 1.0, 5.0
RETURN_S, RETURN_DEG_S, GRACE_S, DETECT_DEG, DETECT_S, SATURATION_S = 10.0, 1.0, 1.0, 0.5, 3.0, 2.0
RIG_FAULTS = 0.02

FREE_MSG = "left the path in free motion"
BAND_MSG = "left the path around the contact"


# --------------------------------------------------------------------------- hand-built traces
def _grid(sc: Scenario) -> np.ndarray:
    """The controller's sample times, as the co-simulation makes them (n = duration * rate + 1)."""
    T = 1.0 / sc.controller_rate_hz
    return np.arange(int(round(sc.duration_s / T)) + 1) * T


def _ref(sc: Scenario, t: np.ndarray) -> np.ndarray:
    return np.asarray(sc.reference.at(t)[0], dtype=float)


def _free(sc: Scenario = FREE) -> dict:
    """An arm exactly on the path, Normal all along, never touching, never saturated."""
    t = _grid(sc)
    ref = _ref(sc, t)
    n = len(t)
    return {"t_s": t, "theta_ref_deg": ref, "theta_deg": ref.copy(), "mode": np.full(n, "normal", dtype="<U9"),
            "in_contact": np.zeros(n), "saturated": np.zeros(n), "u": np.zeros(n), "u_applied": np.zeros(n),
            "obstacle_present": np.zeros(n)}


def _plate(sc: Scenario, detect_after_s: float | None = 1.0, stay_until_s: float | None = None) -> dict:
    """An arm that does the task on a scenario with a plate above the start (hand-built): on the path, resting on
    the plate while it is there and the path is beyond it, back to the path at 1 deg/s once it is removed (or,
    with ``stay_until_s``, left on the plate until then and on the path after).  Modes (``detect_after_s`` not
    None): Compliant from ``detect_after_s`` after the touch until the removal, Recovery until back on the path,
    then Normal; None: Normal all along (no detector)."""
    ob = sc.obstacle
    tr = _free(sc)
    t, ref = tr["t_s"], tr["theta_ref_deg"]
    assert ob is not None and ob.angle_deg > ref[0]      # the plate above the start: side +1
    present = t < ob.remove_at_s
    if stay_until_s is None:
        limit = np.where(present, ob.angle_deg, ob.angle_deg + (t - ob.remove_at_s) * RETURN_DEG_S)
    else:
        limit = np.where(t < stay_until_s, ob.angle_deg, np.inf)
    theta = np.minimum(ref, limit)
    contact = present & (ref >= ob.angle_deg)
    tr.update(theta_deg=theta, in_contact=contact.astype(float), obstacle_present=present.astype(float))
    if detect_after_s is not None and contact.any():
        t_touch = t[np.argmax(contact)]
        mode = tr["mode"]
        mode[(t >= t_touch + detect_after_s) & present] = "compliant"
        back = np.nonzero(~present & (np.abs(theta - ref) < 1e-9))[0]
        mode[~present & (t < t[back[0]])] = "recovery"
    return tr


def _deadline(tr: dict, sc: Scenario) -> tuple[float, float, float]:
    """(t of the last sample the plate held the arm, the gap then [deg], the documented return deadline [s])."""
    t = tr["t_s"]
    held = (tr["obstacle_present"] > 0.5) & (tr["theta_ref_deg"] > sc.obstacle.angle_deg) | (tr["in_contact"] > 0.5)
    last = np.nonzero(held)[0][-1]
    gap = abs(tr["theta_deg"][last] - tr["theta_ref_deg"][last])
    return float(t[last]), float(gap), float(t[last] + RETURN_S + gap / RETURN_DEG_S)


def _window(tr: dict, t0: float, dur: float) -> np.ndarray:
    """The samples of [t0, t0 + dur): round(dur * rate) of them."""
    t = tr["t_s"]
    i0 = int(np.searchsorted(t, t0 - 1e-9))
    k = int(round(dur / (t[1] - t[0])))
    mask = np.zeros(len(t), dtype=bool)
    mask[i0:i0 + k] = True
    return mask


def _num(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in {text!r}"
    return float(m.group(1))


def _one(failures: list[str], prefix: str) -> str:
    """The one failure line, which starts with ``prefix`` and is one line."""
    assert len(failures) == 1, failures
    assert failures[0].startswith(prefix), failures
    assert "\n" not in failures[0]
    return failures[0]


DT = 1.0 / 120.0


# --------------------------------------------------------------------------- TaskBounds
def test_bounds_are_the_documented_numbers():
    """TASK_BOUNDS against the numbers of docs/design.md, written out in this file."""
    assert TASK_BOUNDS == TaskBounds(path_deg=PATH_DEG, path_lag_s=PATH_LAG_S, path_s=PATH_S, swing_deg=SWING_DEG,
                                     return_s=RETURN_S, return_deg_s=RETURN_DEG_S, contact_grace_s=GRACE_S,
                                     detect_deg=DETECT_DEG, detect_s=DETECT_S, saturation_s=SATURATION_S,
                                     rig_faults=RIG_FAULTS)
    assert TaskBounds() == TASK_BOUNDS
    assert STATUSES == ("ok", "failed", "diverged")


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(TaskBounds)])
@pytest.mark.parametrize("value", [-0.1, -math.inf, math.inf, math.nan, True, "1"])
def test_bounds_refuse_negative_or_non_finite(field, value):
    """Every bound: a negative, infinite, NaN, bool or string value is a SoftsegError naming the field."""
    with pytest.raises(SoftsegError, match=rf"TaskBounds: {field} = .* must be a finite number >= 0"):
        TaskBounds(**{field: value})
    if field == "return_deg_s":   # a zero rate would make the return window endless: the rule off
        with pytest.raises(SoftsegError, match=r"TaskBounds: return_deg_s = 0.0 must be > 0"):
            TaskBounds(return_deg_s=0.0)
    else:
        assert getattr(TaskBounds(**{field: 0.0}), field) == 0.0      # zero is allowed (>= 0)


def test_a_share_of_rig_faults_above_one_is_refused():
    with pytest.raises(SoftsegError, match=r"rig_faults = 1.5 is a share: at most 1"):
        TaskBounds(rig_faults=1.5)
    assert TaskBounds(rig_faults=1.0).rig_faults == 1.0


# --------------------------------------------------------------------------- ideal arms
@pytest.mark.parametrize("sc", [FREE, OBJECT], ids=["free", "object"])
@pytest.mark.parametrize("detector", [False, True])
def test_an_arm_that_does_the_task_passes(sc, detector):
    """The hand-built arm that follows the path (and rests on the plate, detects it, recovers at 1 deg/s): []."""
    tr = _free(sc) if sc.obstacle is None else _plate(sc)
    assert task_failures(tr, sc, detector=detector) == []


def test_a_trace_of_one_sample_is_not_judged():
    """Fewer than two samples: no rate, no duration; nothing to judge."""
    tr = {k: v[:1] for k, v in _free().items()}
    tr["theta_deg"] = tr["theta_deg"] + 100.0
    assert task_failures(tr, FREE, detector=True) == []


# --------------------------------------------------------------------------- 1. free motion
@pytest.mark.parametrize("dur, fails", [(0.9, False), (1.0, False), (1.2, True)])
def test_free_motion_off_a_static_path_for_at_most_1_s(dur, fails):
    """2.4 deg off the static peak (bound 2 deg + 0 s x 0 deg/s) from t = 20 s: at most 1 s passes, 1.2 s fails."""
    tr = _free()
    w = _window(tr, 20.0, dur)
    assert np.all(np.gradient(tr["theta_ref_deg"], tr["t_s"])[w] == 0.0)       # the static hold at 15 deg
    tr["theta_deg"] = tr["theta_deg"] + np.where(w, 2.4, 0.0)
    assert 2.4 > PATH_DEG
    failures = task_failures(tr, FREE, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, FREE_MSG)
    assert "up to 2.4 deg (bound 2 deg + 0.5 s of the path's motion, for at most 1 s and never by 5 deg more)" in msg
    assert msg.endswith("for 1.2 s from t = 20 s")


@pytest.mark.parametrize("lag, dur, fails", [(2.4, 9.0, False), (2.6, 0.9, False), (2.6, 1.2, True)])
def test_free_motion_on_a_ramp_may_trail_by_half_a_second(lag, dur, fails):
    """On the 1 deg/s ramp the bound is 2 + 0.5 x 1 = 2.5 deg: trailing 2.4 deg for 9 s passes (it would not on a
    static path), 2.6 deg passes for 0.9 s and fails for 1.2 s."""
    tr = _free()
    w = _window(tr, 5.0, dur)
    rate = FREE.reference.at(tr["t_s"])[1]
    assert np.all(rate[w] == 1.0)
    bound = PATH_DEG + PATH_LAG_S * 1.0
    assert (lag > bound) == (lag == 2.6) and lag > PATH_DEG
    tr["theta_deg"] = tr["theta_deg"] - np.where(w, lag, 0.0)
    failures = task_failures(tr, FREE, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, FREE_MSG)
    assert "up to 2.6 deg" in msg and msg.endswith("for 1.2 s from t = 5 s")


@pytest.mark.parametrize("excess, fails", [(4.9, False), (5.1, True)])
def test_free_motion_never_5_deg_beyond_the_bound(excess, fails):
    """One sample at 2 + excess deg off the static path: 2 + 4.9 passes, 2 + 5.1 fails, however brief."""
    tr = _free()
    i = int(np.searchsorted(tr["t_s"], 20.0 - 1e-9))
    tr["theta_deg"][i] += PATH_DEG + excess
    failures = task_failures(tr, FREE, detector=False)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, FREE_MSG)
    assert f"up to {PATH_DEG + excess:.3g} deg" in msg and msg.endswith(f"for {DT:.3g} s from t = 20 s")


# --------------------------------------------------------------------------- 2. around a contact
@pytest.mark.parametrize("where", ["above after the removal", "below during the contact"])
@pytest.mark.parametrize("beyond", [1.0, 0.2])
@pytest.mark.parametrize("dur, fails", [(0.9, False), (1.2, True)])
def test_band_between_plate_and_path_for_at_most_1_s(where, beyond, dur, fails):
    """1 or 0.2 deg beyond the band [min(ref, plate) - 2, max(ref, plate) + 2] (ref 15 static, plate 10: [8, 17]):
    above it (e.g. 18 deg) after the removal at 22 s, or below it (e.g. 7 deg, off the plate) during the contact at
    the peak (18 s); 0.9 s passes, 1.2 s fails, reported as around the contact (not as free motion)."""
    tr = _plate(OBJECT)
    plate = OBJECT.obstacle.angle_deg
    t0 = 23.0 if where.startswith("above") else 18.0
    w = _window(tr, t0, dur)
    assert np.all(tr["theta_ref_deg"][w] == 15.0)
    if where.startswith("above"):
        tr["theta_deg"] = np.where(w, 15.0 + PATH_DEG + beyond, tr["theta_deg"])
    else:
        tr["theta_deg"] = np.where(w, plate - PATH_DEG - beyond, tr["theta_deg"])
        tr["in_contact"] = np.where(w, 0.0, tr["in_contact"])
    failures = task_failures(tr, OBJECT, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, BAND_MSG)
    assert msg == (f"{BAND_MSG}: {beyond:.3g} deg beyond the band between the plate and the path for 1.2 s from "
                   f"t = {t0:g} s")


@pytest.mark.parametrize("excess, fails", [(4.9, False), (5.1, True)])
def test_band_never_5_deg_beyond(excess, fails):
    """One sample after the removal at 17 + excess deg (the band's top is 15 + 2): 4.9 passes, 5.1 fails."""
    tr = _plate(OBJECT)
    i = int(np.searchsorted(tr["t_s"], 23.0 - 1e-9))
    tr["theta_deg"][i] = 15.0 + PATH_DEG + excess
    failures = task_failures(tr, OBJECT, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, BAND_MSG)
    assert msg == f"{BAND_MSG}: 5.1 deg beyond the band between the plate and the path for {DT:.3g} s from t = 23 s"


# --------------------------------------------------------------------------- back on the path
LONG_HOLD = {plate: Scenario(name="long-hold", duration_s=60.0, reference=Reference(hold_s=30.0),
                             obstacle=Obstacle(angle_deg=plate, remove_at_s=22.0)) for plate in (10.0, 5.0)}


@pytest.mark.parametrize("column", [True, False], ids=["obstacle_present", "remove_at_s"])
@pytest.mark.parametrize("plate", [10.0, 5.0])
@pytest.mark.parametrize("late", [-0.5, 0.9, 1.2])
def test_back_on_the_path_within_10_s_plus_the_gap(plate, late, column):
    """The arm stays on the plate after its removal at 22 s and jumps back onto the path (15 deg, held to 47 s)
    ``late`` s after the deadline: the last held sample + 10 s + the gap (15 - plate) at 1 deg/s, i.e. ~37 s for
    the plate at 10 deg and ~42 s at 5 deg.  Back before it passes.  After it the arm is in free motion, off the
    path by the gap: 5 deg (< 2 + 5) may last the 1 s allowance (0.9 s passes, 1.2 s fails), 10 deg (> 2 + 5) is a
    swing, failing at its first sample.  The removal time comes from the obstacle_present column or, without it,
    from the scenario's remove_at_s."""
    sc = LONG_HOLD[plate]
    tr = _plate(sc, detect_after_s=None)
    t_last, gap, deadline = _deadline(tr, sc)
    assert t_last == pytest.approx(22.0 - DT) and gap == 15.0 - plate
    assert deadline == pytest.approx(22.0 - DT + RETURN_S + (15.0 - plate) / RETURN_DEG_S)
    tr = _plate(sc, detect_after_s=None, stay_until_s=deadline + late)
    if not column:
        del tr["obstacle_present"]
    failures = task_failures(tr, sc, detector=False)
    swing = gap > PATH_DEG + SWING_DEG
    if late < 0 or (late <= PATH_S and not swing):
        assert failures == []
        return
    msg = _one(failures, FREE_MSG)
    assert f"up to {gap:.3g} deg" in msg
    dur = late if late > PATH_S else DT
    assert _num(r"for (\S+) s from", msg) == pytest.approx(dur, abs=1.5 * DT)
    assert _num(r"from t = (\S+) s$", msg) == pytest.approx(deadline, abs=1.5 * DT)


def test_the_plate_removed_earlier_in_the_scenario_moves_the_deadline():
    """Without the obstacle_present column the scenario's remove_at_s is the removal: the arm left on the plate
    until 0.5 s after the ~37 s deadline of a removal at 22 s passes; the same arm judged against a scenario that
    removes the plate at 20 s (deadline 19.99 + 10 + 5 = ~35 s) is 2.5 s late, off the path from ~35 s."""
    sc = LONG_HOLD[10.0]
    tr = _plate(sc, detect_after_s=None)
    _, _, deadline = _deadline(tr, sc)
    tr = _plate(sc, detect_after_s=None, stay_until_s=deadline + 0.5)
    del tr["obstacle_present"]
    assert task_failures(tr, sc, detector=False) == []
    early = dataclasses.replace(sc, obstacle=Obstacle(angle_deg=10.0, remove_at_s=20.0))
    tr["in_contact"] = tr["in_contact"] * (tr["t_s"] < 20.0)
    msg = _one(task_failures(tr, early, detector=False), FREE_MSG)
    assert _num(r"from t = (\S+) s$", msg) == pytest.approx(20.0 - DT + RETURN_S + 5.0, abs=1.5 * DT)


# --------------------------------------------------------------------------- 3. pinned saturation
@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["above", "below"])
@pytest.mark.parametrize("dur, fails", [(1.9, False), (2.1, True)])
def test_pinned_saturation_for_at_most_2_s(sign, dur, fails):
    """Saturated with the command beyond the limit the same way (u - u_applied of one sign) from t = 20 s in free
    motion: 1.9 s passes, 2.1 s fails."""
    tr = _free()
    w = _window(tr, 20.0, dur)
    tr["saturated"] = w.astype(float)
    tr["u"] = np.where(w, 5.0 * sign, 0.0)
    tr["u_applied"] = np.where(w, 4.0 * sign, 0.0)
    failures = task_failures(tr, FREE, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, "saturat")
    assert msg == "saturated for 2.1 s without contact from t = 20 s (pinned at a pressure limit; bound 2 s)"


@pytest.mark.parametrize("period", [1, 180], ids=["every sample", "every 1.5 s"])
def test_saturation_at_both_limits_in_turn_is_not_pinned(period):
    """5 s saturated, the command beyond the upper and the lower limit in turn (every sample: SMC's chatter, or
    every 1.5 s < 2 s): never pinned one way for more than 2 s, so no failure."""
    tr = _free()
    w = _window(tr, 20.0, 5.0)
    k = np.cumsum(w) - 1
    sign = np.where((k // period) % 2 == 0, 1.0, -1.0)
    tr["saturated"] = w.astype(float)
    tr["u"] = np.where(w, 5.0 * sign, 0.0)
    tr["u_applied"] = np.where(w, 4.0 * sign, 0.0)
    assert task_failures(tr, FREE, detector=True) == []


def test_saturation_pressing_on_the_plate_is_allowed():
    """Pinned for 9 s (12.5 to 21.5 s) while the tip presses on the plate: contact, not a failure."""
    tr = _plate(OBJECT)
    w = _window(tr, 12.5, 9.0)
    assert np.all(tr["in_contact"][w] > 0.5)
    tr["saturated"] = w.astype(float)
    tr["u"] = np.where(w, 5.0, 0.0)
    tr["u_applied"] = np.where(w, 4.0, 0.0)
    assert task_failures(tr, OBJECT, detector=True) == []


# --------------------------------------------------------------------------- 4. false contact
@pytest.mark.parametrize("after, fails", [(0.9, False), (1.1, True)])
def test_compliant_only_within_1_s_of_a_contact(after, fails):
    """A second switch to Compliant (for 0.5 s, during the Recovery) ``after`` s after the last contact sample:
    0.9 s is the observer's lag (passes), 1.1 s a false contact."""
    tr = _plate(OBJECT)
    t = tr["t_s"]
    i_end = int(np.nonzero(tr["in_contact"] > 0.5)[0][-1])
    i = i_end + int(round(after * 120))
    assert tr["mode"][i - 1] == "recovery"
    tr["mode"][i:i + 60] = "compliant"
    failures = task_failures(tr, OBJECT, detector=True)
    if not fails:
        assert failures == []
        return
    assert _one(failures, "false contact") == f"false contact: Compliant at t = {t[i]:.4g} s with no contact"


def test_false_contacts_are_counted():
    """Two switches to Compliant 2 s and 4 s after the contact: one line, the first time and "(2 times)"."""
    tr = _plate(OBJECT)
    t = tr["t_s"]
    i_end = int(np.nonzero(tr["in_contact"] > 0.5)[0][-1])
    for s in (2.0, 4.0):
        i = i_end + int(round(s * 120))
        tr["mode"][i:i + 60] = "compliant"
    msg = _one(task_failures(tr, OBJECT, detector=True), "false contact")
    assert msg == f"false contact: Compliant at t = {t[i_end + 240]:.4g} s with no contact (2 times)"


# --------------------------------------------------------------------------- 5. missed contact
@pytest.mark.parametrize("detect_after, fails", [(3.4, False), (3.6, True)])
def test_contact_detected_within_3_s_of_the_path_passing_the_touch_by_half_a_degree(detect_after, fails):
    """The tip touches the plate (10 deg) at 12 s; the path (0 + 1 deg/s from 2 s) passes 10.5 deg at 12.5 s, so
    Compliant is due by 15.5 s: Compliant from 15.4 s passes, from 15.6 s fails."""
    ref = OBJECT.reference
    plate = OBJECT.obstacle.angle_deg
    t_touch = ref.t_start_s + (plate - ref.start_deg) / ref.rate_deg_s
    t_due = ref.t_start_s + (plate + DETECT_DEG - ref.start_deg) / ref.rate_deg_s + DETECT_S
    assert (t_touch, t_due) == (12.0, 15.5)
    tr = _plate(OBJECT, detect_after_s=detect_after)
    assert tr["t_s"][np.argmax(tr["in_contact"] > 0.5)] == pytest.approx(t_touch)
    failures = task_failures(tr, OBJECT, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, "contact not detected")
    assert msg == ("contact not detected: the tip touched the plate at t = 12 s and the machine was not Compliant "
                   "by t = 15.5 s")


@pytest.mark.parametrize("peak, fails", [(10.0 + 0.3, False), (10.0 + 0.6, True)])
def test_a_plate_within_half_a_degree_of_the_path_does_not_push(peak, fails):
    """The path peaks 0.3 deg (passes undetected) or 0.6 deg (must be detected) beyond the plate at 10 deg; the
    arm rests on the plate and the machine stays Normal."""
    sc = Scenario(name="graze", duration_s=50.0, reference=Reference(peak_deg=peak),
                  obstacle=Obstacle(angle_deg=10.0, remove_at_s=22.0))
    tr = _plate(sc, detect_after_s=None)
    assert (tr["in_contact"] > 0.5).any()
    failures = task_failures(tr, sc, detector=True)
    if not fails:
        assert failures == []
        return
    assert _one(failures, "contact not detected").endswith("not Compliant by t = 15.5 s")


@pytest.mark.parametrize("remove_at, fails", [(14.0, False), (16.0, True)])
def test_a_contact_that_ends_before_the_detection_is_due_need_not_be_detected(remove_at, fails):
    """Compliant is due by 15.5 s (touch at 12 s); with the plate removed at 14 s the contact ended before
    (passes undetected), removed at 16 s it lasted past 15.5 s (fails). The machine stays Normal."""
    sc = dataclasses.replace(OBJECT, obstacle=Obstacle(angle_deg=10.0, remove_at_s=remove_at))
    tr = _plate(sc, detect_after_s=None)
    failures = task_failures(tr, sc, detector=True)
    if not fails:
        assert failures == []
        return
    _one(failures, "contact not detected")


def test_without_a_detector_the_mode_rules_do_not_apply():
    """The same undetected contact and a Compliant with no contact, judged with detector=False: no failure."""
    tr = _plate(OBJECT, detect_after_s=None)
    tr["mode"][_window(tr, 3.0, 0.5)] = "compliant"
    assert len(task_failures(tr, OBJECT, detector=True)) == 3       # false contact, not detected, out of Normal
    assert task_failures(tr, OBJECT, detector=False) == []


# --------------------------------------------------------------------------- 6. back in Normal
@pytest.mark.parametrize("late, fails", [(-0.2, False), (0.2, True)])
def test_back_in_normal_within_the_return_time(late, fails):
    """Recovery kept until ``late`` s after the deadline (the last held sample, 21.99 s, + 10 s + the 5 deg gap at
    1 deg/s = ~37 s), the arm back on the path at 27 s: before it passes, after it fails with the numbers."""
    tr = _plate(OBJECT)
    t_last, gap, deadline = _deadline(tr, OBJECT)
    assert gap == 5.0 and deadline == pytest.approx(22.0 - DT + 15.0)
    t = tr["t_s"]
    tr["mode"][(t >= 22.0) & (t < deadline + late)] = "recovery"
    failures = task_failures(tr, OBJECT, detector=True)
    if not fails:
        assert failures == []
        return
    msg = _one(failures, "out of Normal")
    assert msg.startswith("out of Normal: recovery at t = ")
    assert _num(r"at t = (\S+) s ", msg) == pytest.approx(deadline, abs=1.5 * DT)
    assert _num(r" (\S+) s after the plate let go", msg) == pytest.approx(RETURN_S + gap, abs=1.5 * DT)
    assert msg.endswith(f"(t = {t_last:.4g} s; bound 10 s + the 5 deg gap at 1 deg/s)")


def test_out_of_normal_with_no_plate():
    """A free run with one sample of Recovery (no Compliant: no false contact): out of Normal, no plate."""
    tr = _free()
    i = int(np.searchsorted(tr["t_s"], 20.0 - 1e-9))
    tr["mode"][i] = "recovery"
    msg = _one(task_failures(tr, FREE, detector=True), "out of Normal")
    assert msg == "out of Normal: recovery at t = 20 s with no plate holding the arm"


# --------------------------------------------------------------------------- all rules
def test_every_rule_broken_once_in_the_documented_order_one_line_each():
    """One OBJECT trace that breaks each rule once: 3 deg behind the ramp (bound 2.5) for 1.5 s, 2 deg above the
    band for 1.5 s after the removal, pinned 3 s at 40 s (past the ~37 s return deadline), Compliant at 3 s with
    no contact (also out of Normal) and the contact never detected: six lines in the order of the rules; without a
    detector the first three."""
    tr = _plate(OBJECT, detect_after_s=None)
    tr["theta_deg"] = tr["theta_deg"] - np.where(_window(tr, 5.0, 1.5), 3.0, 0.0)
    tr["theta_deg"] = np.where(_window(tr, 23.0, 1.5), 15.0 + PATH_DEG + 2.0, tr["theta_deg"])
    w = _window(tr, 40.0, 3.0)
    tr["saturated"], tr["u"], tr["u_applied"] = w.astype(float), np.where(w, 2.0, 0.0), np.zeros(len(w))
    tr["mode"][_window(tr, 3.0, 0.5)] = "compliant"
    failures = task_failures(tr, OBJECT, detector=True)
    prefixes = [FREE_MSG, BAND_MSG, "saturated for", "false contact", "contact not detected", "out of Normal"]
    assert len(failures) == len(prefixes), failures
    assert all(f.startswith(p) for f, p in zip(failures, prefixes)), failures
    assert all("\n" not in f and f.strip() == f for f in failures)
    assert failures[-1] == "out of Normal: compliant at t = 3 s with no plate holding the arm"
    assert task_failures(tr, OBJECT, detector=False) == failures[:3]


# --------------------------------------------------------------------------- run_status, rig_failures
def test_run_status_combines_divergence_and_failures():
    """Divergence wins over failures; failures give "failed"; none give "ok"."""
    assert run_status("tracking error 61 deg at t = 3 s", []) == "diverged"
    assert run_status("tracking error 61 deg at t = 3 s", ["false contact: ..."]) == "diverged"
    assert run_status(None, ["false contact: Compliant at t = 3 s with no contact"]) == "failed"
    assert run_status(None, []) == "ok"
    assert run_status(None, ()) == "ok"


@pytest.mark.parametrize("high, low, expected", [
    ({"hold": 19}, {}, None),                      # 1.9 %
    ({"hold": 10, "safe": 10}, {"watchdog": 20}, None),   # 2.0 %: at most 2 % passes
    ({"hold": 11, "safe": 10}, {}, "the high level was not in control for 2.1 % of its periods (11 hold, 10 safe "
                                   "of 1000; bound 2 %)"),
    ({"wait": 500}, {"watchdog": 21}, "the low level was not in control for 2.1 % of its periods (21 watchdog of "
                                      "1000; bound 2 %)"),
])
def test_rig_failures_at_most_2_percent_of_the_periods(high, low, expected):
    """1000 periods per level, the rest "run": 19 or 20 periods held/safe pass, 21 fail (21 / 1000 = 2.1 % > 2 %);
    "wait" is not a fault."""
    def states(counts):
        out = [s for s, k in counts.items() for _ in range(k)]
        return out + ["run"] * (1000 - len(out))

    got = rig_failures(states(high), states(low))
    assert got == ([] if expected is None else [expected])


def test_rig_failures_need_a_logged_high_level():
    """No high-level period at all is a failure; an empty low level is not judged."""
    assert rig_failures([], ["run"] * 10) == ["the high level logged no period"]
    assert rig_failures(["run"] * 10) == []


# --------------------------------------------------------------------------- the real co-simulation and CLI
def test_cosim_smcwndos_on_object_is_ok(sim):
    """SMCWNDOS on the draft's object scenario does its task: status ok, no failure, and its own trace agrees by
    a reduction written here: within 2 deg + 0.5 s x |ref rate| of the path before the touch and after the return
    deadline (last held sample + 10 s + the gap at 1 deg/s), inside the band between plate and path in between,
    Compliant within 3 s of the path passing the touch by 0.5 deg, Normal again before the deadline."""
    sc = load_scenario("object")
    r = sim.run("smcwndos", sc)
    assert r.metrics["status"] == "ok" and r.status == "ok"
    assert r.failures == [] and r.metrics["failures"] == [] and r.diverged_reason is None
    tr = r.trace
    t, theta, ref, mode = tr["t_s"], tr["theta_deg"], tr["theta_ref_deg"], tr["mode"]
    plate = sc.obstacle.angle_deg
    contact = tr["in_contact"] > 0.5
    held = contact | ((tr["obstacle_present"] > 0.5) & (ref > plate))
    last = np.nonzero(held)[0][-1]
    deadline = t[last] + RETURN_S + abs(theta[last] - ref[last]) / RETURN_DEG_S
    rate = np.abs(sc.reference.at(t)[1])
    allowed = PATH_DEG + PATH_LAG_S * rate
    t_touch = t[np.argmax(contact)]
    free = (t < t_touch) | (t > deadline)
    assert np.all(np.abs(theta - ref)[free] <= allowed[free])
    band = ~free
    past = np.maximum(theta - np.maximum(ref, plate) - allowed, np.minimum(ref, plate) - allowed - theta)
    assert np.all(past[band] <= 0.0)
    t_pass = t[np.argmax(contact & (ref - theta[np.argmax(contact)] >= DETECT_DEG))]
    assert np.any((mode == "compliant") & (t >= t_touch) & (t <= t_pass + DETECT_S))
    assert np.all(mode[t > deadline] == "normal")


def test_cosim_smcndo_on_object_fails_on_its_overshoot(sim):
    """SMCNDO on object overshoots after the plate's removal at 22 s: status failed (not diverged), the band rule
    named, and the trace's own overshoot past the band's top (max(ref, plate) + 2 + 0.5 |ref rate|, from the
    reference's analytic rate) is more than the 5 deg swing and is the number the failure reports."""
    sc = load_scenario("object")
    r = sim.run("smcndo", sc)
    assert r.metrics["status"] == "failed" and r.diverged_reason is None
    assert r.failures and all("\n" not in f for f in r.failures)
    band = [f for f in r.failures if f.startswith(BAND_MSG)]
    assert len(band) == 1, r.failures
    t, theta, ref = r.trace["t_s"], r.trace["theta_deg"], r.trace["theta_ref_deg"]
    after = t >= sc.obstacle.remove_at_s
    assert np.max(theta[after] - ref[after]) > PATH_DEG + SWING_DEG
    rate = np.abs(sc.reference.at(t)[1])
    past = theta - (np.maximum(ref, sc.obstacle.angle_deg) + PATH_DEG + PATH_LAG_S * rate)
    assert np.max(past[after]) > SWING_DEG
    assert f": {np.max(past[after]):.3g} deg beyond the band" in band[0]


def test_cli_cosim_exit_status_follows_the_verdict(tmp_path, fmu2, capsys):
    """`softseg cosim`: SMCNDO on object exits 1 and prints FAILED with each reason of its metrics.json; SMCWNDOS
    exits 0 and prints no FAILED."""
    from softseg.cli import main

    out = tmp_path / "r"
    assert main(["cosim", "--controller", "smcndo", "--scenario", "object", "--out", str(out), "--fmu", str(fmu2),
                 "--no-workspace"]) == 1
    printed = capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "failed" and m["failures"]
    assert "FAILED: smcndo on object: the task was not done" in printed
    assert all(f"  - {line}" in printed for line in m["failures"])
    assert any(line.startswith(BAND_MSG) for line in m["failures"])

    out = tmp_path / "ok"
    assert main(["cosim", "--controller", "smcwndos", "--scenario", "object", "--out", str(out), "--fmu", str(fmu2),
                 "--no-workspace"]) == 0
    printed = capsys.readouterr().out
    assert "FAILED: smcwndos" not in printed and "DIVERGED: smcwndos" not in printed
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["failures"] == []


def test_saturation_without_the_command_columns_counts_every_saturated_sample():
    """A trace without u and u_applied cannot say which way a saturation pushed: every saturated sample counts
    (stricter, never silent); 50 s saturated on a free path fails the 2 s bound."""
    t = np.arange(0.0, 50.0, 1 / 120)
    ref = FREE.reference.at(t)[0]
    tr = {"t_s": t, "theta_ref_deg": ref, "theta_deg": ref, "mode": np.full(t.shape, "normal"),
          "in_contact": np.zeros_like(t), "saturated": np.ones_like(t), "obstacle_present": np.zeros_like(t)}
    out = task_failures(tr, FREE, detector=False)
    assert len(out) == 1 and out[0].startswith("saturated for 50 s without contact from t = 0 s")
