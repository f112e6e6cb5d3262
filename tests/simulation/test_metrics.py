"""Metrics on synthetic traces built by hand, with answers known in closed form."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softseg import SoftsegError
from softseg.design.simulation.metrics import compute_metrics, metrics_table
from softseg.design.simulation.scenario import FREE, OBJECT, Obstacle, Reference, Scenario

RATE_HZ = 120.0
DT = 1.0 / RATE_HZ
P_MAX = 25.0


def make_trace(sc: Scenario, error=None, modes=None, p=(1.0, 1.0, 1.0), contact=None, saturated=None):
    """A trace on the controller grid: theta = reference + error(t); other columns from callables of t."""
    t = np.arange(int(round(sc.duration_s * RATE_HZ)) + 1) / RATE_HZ
    ref = np.array([sc.reference.at(float(x))[0] for x in t])  # scalar path: independent of the array path
    err = np.zeros_like(t) if error is None else error(t)

    def col(v, dtype=float):
        return (v(t) if callable(v) else np.full(t.shape, v)).astype(dtype)

    return {
        "t_s": t, "theta_ref_deg": ref, "theta_deg": ref + err,
        "mode": np.array(["normal"] * len(t), dtype=object) if modes is None else modes(t),
        "p_1_psi": col(p[0]), "p_2_psi": col(p[1]), "p_3_psi": col(p[2]),
        "in_contact": col(0.0 if contact is None else contact, int),
        "saturated": col(0.0 if saturated is None else saturated, int),
    }


def plate_error(t):
    """The plate holds theta at 10 deg from 12 s until its removal at 22 s (a shortfall, never overshoot)."""
    ref = np.array([OBJECT.reference.at(float(x))[0] for x in t])
    return np.where((t >= 12.0) & (t < 22.0), np.minimum(10.0 - ref, 0.0), 0.0)


def in_contact(t):
    return (t >= 12.0) & (t < 22.0)


# --------------------------------------------------------------------------- MPO
def test_overshoot_after_removal_is_exactly_0p7():
    def error(t):
        e = plate_error(t)
        # after removal: 22-23 s still short of the path (up to -5 deg), then a bump peaking at +0.7 deg at 25 s
        e = e + np.where((t >= 22.0) & (t < 23.0), -5.0 * (23.0 - t), 0.0)
        e = e + np.where((t >= 23.0) & (t <= 27.0), 0.7 * np.sin(np.pi * (t - 23.0) / 4.0) ** 2, 0.0)
        # passing beyond the path before removal or after the hold does not count
        e = e + np.where((t > 4.0) & (t < 5.0), 3.0, 0.0) + np.where((t > 40.0) & (t < 41.0), 2.0, 0.0)
        return e

    m = compute_metrics(make_trace(OBJECT, error, contact=in_contact), OBJECT, P_MAX)
    assert m["mpo_deg"] == pytest.approx(0.7, abs=1e-12)
    assert m["mpo_window_s"] == [22.0, 32.0]


def test_shortfall_before_reaching_the_path_is_not_overshoot():
    # after removal theta creeps up to the path from below and stays below: large error, no overshoot
    def error(t):
        return plate_error(t) + np.where(t >= 22.0, -5.0 * np.exp(-(t - 22.0) / 3.0), 0.0)

    m = compute_metrics(make_trace(OBJECT, error, contact=in_contact), OBJECT, P_MAX)
    assert m["mpo_deg"] == 0.0
    assert m["rmse_deg"] > 1.0


def test_overshoot_direction_for_a_negative_bend():
    sc = Scenario(name="neg", duration_s=50.0, reference=Reference(peak_deg=-15.0),
                  obstacle=Obstacle(angle_deg=-10.0, remove_at_s=22.0))
    # beyond the path = more negative; the positive error (short of the path) does not count
    e = lambda t: np.where((t > 24.0) & (t < 25.0), -0.7, 0.0) + np.where((t > 26.0) & (t < 27.0), 3.0, 0.0)  # noqa: E731
    assert compute_metrics(make_trace(sc, e), sc, P_MAX)["mpo_deg"] == pytest.approx(0.7)


def test_free_scenario_overshoot_counts_after_reaching_the_peak():
    e = lambda t: np.where((t > 10.0) & (t < 11.0), 2.0, 0.0) + np.where((t > 18.0) & (t < 18.5), 0.4, 0.0)  # noqa: E731
    m = compute_metrics(make_trace(FREE, e), FREE, P_MAX)
    assert m["mpo_window_s"] == [17.0, 32.0]
    assert m["mpo_deg"] == pytest.approx(0.4)
    assert m["np"] is None and m["recovered_s"] is None and m["contact_onset_s"] is None


# --------------------------------------------------------------------------- NP and pressures
def test_np_is_the_mean_pressure_ratio_during_contact():
    # before the touch the controller saturates (must not count), after the removal too
    p3 = lambda t: np.where(t < 12.0, 25.0, np.where(t < 22.0, 20.0, 24.0))  # noqa: E731
    m = compute_metrics(make_trace(OBJECT, plate_error, p=(1.0, 1.0, p3), contact=in_contact), OBJECT, P_MAX)
    assert m["np"] == pytest.approx(20.0 / 25.0, abs=1e-12)
    assert m["max_pressure_psi"] == 25.0


def test_np_takes_the_largest_chamber_in_closed_form():
    # p_1 = 10 psi, p_3 ramps 5 -> 15 psi over the contact: mean of max(10, 5 + s) over s in [0, 10) = 11.25
    p1 = lambda t: np.where(in_contact(t), 10.0, 1.0)  # noqa: E731
    p3 = lambda t: np.where(in_contact(t), 5.0 + (t - 12.0), 1.0)  # noqa: E731
    m = compute_metrics(make_trace(OBJECT, plate_error, p=(p1, 2.0, p3), contact=in_contact), OBJECT, P_MAX)
    assert m["np"] == pytest.approx(11.25 / 25.0, rel=2e-3)
    assert m["max_pressure_psi"] == pytest.approx(15.0 - DT)


def test_np_is_none_without_a_touch():
    m = compute_metrics(make_trace(OBJECT, p=(1.0, 1.0, 9.0)), OBJECT, P_MAX)
    assert m["np"] is None and m["contact_onset_s"] is None and m["contact_end_s"] is None


# --------------------------------------------------------------------------- contact and modes
def test_contact_times_and_mode_switches():
    def modes(t):
        return np.where(t < 12.5, "normal", np.where(t < 22.5, "compliant", np.where(t < 25.0, "recovery",
                                                                                      "normal")))

    m = compute_metrics(make_trace(OBJECT, plate_error, modes=modes, contact=in_contact), OBJECT, P_MAX)
    assert m["contact_onset_s"] == pytest.approx(12.0)
    assert m["contact_end_s"] == pytest.approx(22.0 - DT)
    assert m["contact_detected_s"] == pytest.approx(12.5)
    assert [mode for _, mode in m["mode_switches"]] == ["normal", "compliant", "recovery", "normal"]
    np.testing.assert_allclose([t for t, _ in m["mode_switches"]], [0.0, 12.5, 22.5, 25.0])
    table = metrics_table([{"controller": "smcwndos", "scenario": "object", **m},
                           {"controller": "smc", "scenario": "free", "metrics": {"np": None, "mpo_deg": 0.1}}])
    lines = table.splitlines()
    assert len(lines) == 5 and "NP" in lines[0] and "MPO [deg]" in lines[0] and "sat [-]" in lines[0]
    assert lines[2].split()[:2] == ["smcwndos", "object"] and lines[2].split()[-3] == "0.500"
    assert lines[3].split() == ["smc", "free", "-", "0.100", "-", "-", "-", "-"]
    assert lines[4].startswith('"-": no value')


def test_controller_without_modes_and_saturation_fraction():
    sat = lambda t: (t >= 10.0) & (t < 22.5)  # noqa: E731  # 1500 of 6001 samples
    m = compute_metrics(make_trace(FREE, saturated=sat), FREE, P_MAX)
    assert m["mode_switches"] == [[0.0, "normal"]] and m["contact_detected_s"] is None
    assert m["saturation_fraction"] == pytest.approx(1500 / 6001)
    assert m["rmse_deg"] == 0.0


def test_rmse_in_closed_form():
    m = compute_metrics(make_trace(FREE, lambda t: np.full_like(t, -0.3)), FREE, P_MAX)
    assert m["rmse_deg"] == pytest.approx(0.3)
    m = compute_metrics(make_trace(FREE, lambda t: 0.8 * np.sin(2 * np.pi * t)), FREE, P_MAX)
    assert m["rmse_deg"] == pytest.approx(0.8 / math.sqrt(2), rel=1e-3)


# --------------------------------------------------------------------------- recovery
def test_recovered_within_the_band_in_closed_form():
    # 2 deg above the path at removal, decaying with 2 s: inside 0.5 deg from 22 + 2 ln 4 s
    def error(t):
        return plate_error(t) + np.where(t >= 22.0, 2.0 * np.exp(-(t - 22.0) / 2.0), 0.0)

    m = compute_metrics(make_trace(OBJECT, error, contact=in_contact), OBJECT, P_MAX)
    expected = 22.0 + 2.0 * math.log(4.0)
    assert expected <= m["recovered_s"] < expected + DT
    assert m["recovered_s"] <= OBJECT.obstacle.remove_at_s + 10.0  # "back within 0.5 deg within 10 s"
    assert m["mpo_deg"] == pytest.approx(2.0)


def test_recovery_restarts_when_the_error_leaves_the_band_again():
    def error(t):
        return plate_error(t) + np.where((t >= 28.0) & (t < 29.0), 0.8, 0.0)

    m = compute_metrics(make_trace(OBJECT, error, contact=in_contact), OBJECT, P_MAX)
    assert m["recovered_s"] == pytest.approx(29.0)


def test_recovered_at_removal_and_never():
    m = compute_metrics(make_trace(OBJECT, contact=in_contact), OBJECT, P_MAX)
    assert m["recovered_s"] == pytest.approx(22.0)
    never = lambda t: np.where(t >= 22.0, -0.6, 0.0)  # noqa: E731
    m = compute_metrics(make_trace(OBJECT, never), OBJECT, P_MAX)
    assert m["recovered_s"] is None and m["mpo_deg"] == 0.0


# --------------------------------------------------------------------------- chatter
def test_chatter_of_a_known_sinusoid():
    def error(t):
        hold = (t >= 17.0) & (t <= 32.0)
        return np.where(hold, 0.1 + 0.2 * np.sin(2 * np.pi * 3.3 * t + 0.4), 5.0 * (t > 40))

    c = compute_metrics(make_trace(FREE, error), FREE, P_MAX)["chatter"]
    assert c["amplitude_deg"] == pytest.approx(0.2, rel=1e-3)  # the mean offset is removed
    assert c["frequency_hz"] == pytest.approx(3.3, abs=0.01)
    assert c["window_s"] == [17.0, 32.0]


def test_chatter_ignores_slow_drift_and_tiny_amplitudes():
    slow_and_fast = lambda t: 0.05 * np.sin(2 * np.pi * 0.2 * t) + 0.03 * np.sin(2 * np.pi * 4.0 * t)  # noqa: E731
    c = compute_metrics(make_trace(FREE, slow_and_fast), FREE, P_MAX)["chatter"]
    assert c["frequency_hz"] == pytest.approx(4.0, abs=0.01)
    tiny = lambda t: 0.004 * np.sin(2 * np.pi * 3.0 * t)  # noqa: E731
    c = compute_metrics(make_trace(FREE, tiny), FREE, P_MAX)["chatter"]
    assert c["amplitude_deg"] == pytest.approx(0.004, rel=1e-3) and c["frequency_hz"] is None


def test_chatter_with_a_plate_starts_after_recovery():
    def error(t):
        e = plate_error(t) + np.where((t >= 22.0) & (t < 24.0), 3.0, 0.0)  # off the path until 24 s
        return e + np.where(t >= 24.0, 0.1 * np.sin(2 * np.pi * 2.0 * t), 0.0)

    m = compute_metrics(make_trace(OBJECT, error, contact=in_contact), OBJECT, P_MAX)
    assert m["recovered_s"] == pytest.approx(24.0)
    assert m["chatter"]["window_s"] == [m["recovered_s"], 32.0]
    assert m["chatter"]["amplitude_deg"] == pytest.approx(0.1, rel=2e-3)
    assert m["chatter"]["frequency_hz"] == pytest.approx(2.0, abs=0.01)


# --------------------------------------------------------------------------- output and errors
def test_result_is_json_ready():
    m = compute_metrics(make_trace(OBJECT, plate_error, contact=in_contact), OBJECT, P_MAX)
    assert json.loads(json.dumps(m)) == m
    for k, v in m.items():
        assert v is None or type(v) in (float, list, dict), k
    assert "wall_time_s" not in m


def test_bad_traces():
    good = make_trace(OBJECT)
    with pytest.raises(SoftsegError, match="missing key 'saturated'"):
        compute_metrics({k: v for k, v in good.items() if k != "saturated"}, OBJECT, P_MAX)
    with pytest.raises(SoftsegError, match="p_2_psi has shape"):
        compute_metrics({**good, "p_2_psi": good["p_2_psi"][:-1]}, OBJECT, P_MAX)
    with pytest.raises(SoftsegError, match="unknown mode 'contact'"):
        compute_metrics({**good, "mode": np.array(["contact"] * len(good["t_s"]))}, OBJECT, P_MAX)
    augmented = good["theta_ref_deg"].copy()
    augmented[1500:2000] = 10.0  # the compliant mode's path, not the original
    with pytest.raises(SoftsegError, match="not the augmented one"):
        compute_metrics({**good, "theta_ref_deg": augmented}, OBJECT, P_MAX)
    with pytest.raises(SoftsegError, match="p_max_psi"):
        compute_metrics(good, OBJECT, 0.0)
    with pytest.raises(SoftsegError, match="increasing"):
        compute_metrics({k: v[::-1] for k, v in good.items()}, OBJECT, P_MAX)


# --------------------------------------------------------------------------- the divergence rule
def _hand_trace(theta_deg, ref_deg, dt=0.01):
    """t, theta and ref as given, pressures at 1 psi: only what divergence() reads."""
    theta = np.asarray(theta_deg, dtype=float)
    n = len(theta)
    return {"t_s": np.arange(n) * dt, "theta_deg": theta, "theta_ref_deg": np.broadcast_to(ref_deg, n).astype(float),
            "mode": np.array(["normal"] * n), "p_1_psi": np.ones(n), "p_2_psi": np.ones(n), "p_3_psi": np.ones(n)}


@pytest.mark.parametrize("peak", [15.0, 0.0, 30.0])
def test_divergence_tracking_error_bound_at_plus_minus_epsilon(peak):
    from softseg.design.simulation.metrics import divergence

    # the bound is max|theta_ref| + 45 deg: 60 deg for the draft's 15 deg references
    bound, eps = peak + 45.0, 1e-6
    ref = np.full(200, peak)
    below = ref.copy()
    below[120] = peak - (bound - eps)                # passing the path by just under the bound, either side
    below[130] = peak + (bound - eps) if peak + bound - eps <= 90.0 else peak
    assert divergence(_hand_trace(below, ref)) is None
    above = ref.copy()
    above[150] = peak - (bound + eps)
    why = divergence(_hand_trace(above, ref))
    assert why is not None and "tracking error" in why and "t = 1.5 s" in why


def test_divergence_theta_bound_at_plus_minus_epsilon():
    from softseg.design.simulation.metrics import divergence

    # a reference at 50 deg puts the error bound at 95 deg, so |theta| = 90 deg binds first
    ref = np.full(100, 50.0)
    th = ref.copy()
    th[40] = 90.0 - 1e-9
    th[41] = -(90.0 - 1e-9) + 100.0          # 10 deg: an error of 40 deg, inside its bound
    assert divergence(_hand_trace(th, ref)) is None
    th[60] = 90.0 + 1e-9
    why = divergence(_hand_trace(th, ref))
    assert why is not None and why.startswith("|theta| = 90 deg > 90 deg at t = 0.6 s")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_divergence_non_finite_values_and_the_earliest_reason(bad):
    from softseg.design.simulation.metrics import divergence

    ref = np.full(100, 15.0)
    tr = _hand_trace(ref.copy(), ref)
    tr["p_2_psi"][70] = bad
    why = divergence(tr)
    assert why is not None and why.startswith("p_2_psi is not finite at t = 0.7 s")
    tr["theta_deg"][30] = 15.0 + 60.0 + 1e-6   # an earlier violation wins
    assert "tracking error" in divergence(tr) and "t = 0.3 s" in divergence(tr)
