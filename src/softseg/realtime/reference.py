"""The trapezoid reference of the bending angle, in plain floats (the high level needs it on the Pi).

Hold ``start`` until ``t_start``, ramp at ``rate`` to ``peak``, hold for ``hold_s``, ramp back, hold
``start``.  The rate is taken from the right at the corners; the acceleration is returned as 0 everywhere
(at the corners it is an impulse a feed-forward term should not see).  :class:`softseg.design.scenario.Reference`
is the same path with its checks and a vectorised form.

Examples
--------
>>> trapezoid_deg(12.0, 0.0, 15.0, 1.0, 2.0, 15.0)
(10.0, 1.0, 0.0)
"""

from __future__ import annotations

import math

__all__ = ["trapezoid_deg", "trapezoid"]


def trapezoid_deg(t: float, start_deg: float, peak_deg: float, rate_deg_s: float, t_start_s: float,
                  hold_s: float) -> tuple[float, float, float]:
    """(angle [deg], rate [deg/s], acceleration [deg/s^2]) of the trapezoid at time ``t`` [s]."""
    s = 1.0 if peak_deg >= start_deg else -1.0
    span = abs(peak_deg - start_deg)
    t1 = t_start_s + span / rate_deg_s
    t2 = t1 + hold_s
    t3 = t2 + span / rate_deg_s
    up = min(max((t - t_start_s) * rate_deg_s, 0.0), span)
    down = min(max((t - t2) * rate_deg_s, 0.0), span)
    if t_start_s <= t < t1:
        rate = s * rate_deg_s
    elif t2 <= t < t3:
        rate = -s * rate_deg_s
    else:
        rate = 0.0
    return start_deg + s * (up - down), rate, 0.0


def trapezoid(start_deg=0.0, peak_deg=15.0, rate_deg_s=1.0, t_start_s=2.0, hold_s=15.0, **_ignored):
    """``ref(t) -> (theta, theta_dot, theta_ddot)`` [rad, rad/s, rad/s^2]: what the controllers take."""
    d2r = math.pi / 180.0

    def ref(t: float):
        th, thd, thdd = trapezoid_deg(t, start_deg, peak_deg, rate_deg_s, t_start_s, hold_s)
        return th * d2r, thd * d2r, thdd * d2r

    return ref
