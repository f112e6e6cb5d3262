"""A run's task judged from its trace by the tests themselves (not by softseg.design.simulation.verdict): the bounds of
docs/design.md, "The task verdict", written out on the reference path, the plate, the contact flag and the mode."""

from __future__ import annotations

import numpy as np


def free_motion_done(tr, sc, still_deg: float = 0.5):
    """Free motion: never out of Normal; within 2 deg of where the path was at some moment of the last half
    second (the arm may trail the path by 0.5 s), beyond it for at most 1 s at a time and never by 5 deg
    (docs/design.md, "The task verdict"); within ``still_deg`` of the path once it has been still for 2 s (0.5 deg
    by default: stricter than the verdict's 2 deg)."""
    t, th, ref = tr["t_s"], tr["theta_deg"], tr["theta_ref_deg"]
    e = th - ref
    rate = np.abs(sc.reference.at(t)[1])
    assert np.all(tr["mode"] == "normal"), f"left Normal at t = {t[np.argmax(tr['mode'] != 'normal')]:.2f} s"
    n = int(round(0.5 / (t[1] - t[0])))
    lo = np.array([ref[max(0, i - n):i + 1].min() for i in range(len(t))]) - 2.0
    hi = np.array([ref[max(0, i - n):i + 1].max() for i in range(len(t))]) + 2.0
    beyond = np.maximum(lo - th, th - hi)
    assert float(beyond.max()) < 5.0, f"{beyond.max():.2f} deg beyond 2 deg of the last half second's path"
    longest, run = 0, 0
    for b in beyond > 0.0:
        run = run + 1 if b else 0
        longest = max(longest, run)
    assert longest * (t[1] - t[0]) <= 1.0, f"beyond the path's bound for {longest * (t[1] - t[0]):.2f} s"
    still = np.array([np.all(rate[(t > ti - 2.0) & (t <= ti)] == 0.0) for ti in t]) & (t > 2.0)
    assert np.all(np.abs(e[still]) < still_deg), f"|e| up to {np.abs(e[still]).max():.3f} deg on a still path"


def contact_done(tr, sc):
    """A plate: Compliant never before the first touch, and within 3 s of the path having passed the touch
    point by 0.5 deg (a plate closer to the path than that does not push; docs/design.md "The task verdict");
    back on the path (0.5 deg) and in Normal within 10 s of the path becoming free (the plate removed or the
    path back below it) plus the gap left then at 1 deg/s, and to the end; no overshoot past the path by more
    than 1 deg after it.  Returns the number of Compliant episodes."""
    t, th, ref, mode = tr["t_s"], tr["theta_deg"], tr["theta_ref_deg"], tr["mode"]
    ob = sc.obstacle
    side = 1.0 if ob.angle_deg > 0 else -1.0
    touch = np.nonzero(tr["in_contact"] > 0.5)[0]
    assert len(touch), "the tip never touched the plate"
    comp = np.nonzero(mode == "compliant")[0]
    assert len(comp), "never Compliant"
    assert t[comp[0]] >= t[touch[0]] - 1e-9, "Compliant before the touch"
    passed = np.nonzero((t >= t[touch[0]]) & (side * (ref - th[touch[0]]) >= 0.5))[0]
    assert len(passed), "the path never passes the touch point"
    assert t[comp[0]] <= t[passed[0]] + 3.0, (f"detected {t[comp[0]] - t[touch[0]]:.2f} s after the touch, "
                                             f"{t[comp[0]] - t[passed[0]]:.2f} s after the path passed it by 0.5 deg")
    blocked = (side * (ref - ob.angle_deg) > 0) & (t < ob.remove_at_s)
    i_free = np.nonzero(blocked)[0][-1] if blocked.any() else touch[0]
    free_from = t[i_free]
    gap = abs(float(th[i_free] - ref[i_free]))
    back_by = free_from + 10.0 + gap / 1.0
    after = t >= back_by
    assert after.any(), "the run ends before the arm is due back"
    assert np.all(np.abs(th - ref)[after] < 0.5), f"|e| up to {np.abs(th - ref)[after].max():.2f} deg at the end"
    assert np.all(mode[after] == "normal"), "not back in Normal"
    later = t > free_from
    assert float(np.max(side * (th - ref)[later])) < 1.0, "overshoot after the plate"
    return int(np.sum((mode[1:] == "compliant") & (mode[:-1] != "compliant")))
