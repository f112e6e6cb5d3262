"""The master loop of one co-simulation run, period by period (called by :meth:`CoSimulation.run` only).

Per period: the newest tip sample into the latency ring, the delayed sample with its noise through the
estimator, the controller's step, its commands into the FMU's input array, the step's row into the trace's flat
list, then the period's FMU calls.  Plain Python; on a workstation :mod:`softseg.accel` compiles it with the
realtime modules (``closed_loop.pxd``: C doubles and ints, the estimator's ``update`` and the C period helper
called from C), with the same arithmetic in the same order (docs/performance.md, "The master loop compiled").

Examples
--------
>>> from softseg.design.simulation import closed_loop
>>> closed_loop.run_periods.__name__
'run_periods'
"""

from __future__ import annotations

from collections.abc import Callable, MutableSequence, Sequence

from softseg.design.simulation import fmu_instance
from softseg.design.simulation.fmu_instance import FmuPeriod
from softseg.errors import SoftsegError
from softseg.realtime.sensing import ThetaEstimator

__all__ = ["run_periods"]


def run_periods(ctrl, est: ThetaEstimator, period: FmuPeriod, write: Callable[[], None],
                v: MutableSequence[float], wv: MutableSequence[float], tip: MutableSequence[float],
                n: int, T: float, frac: float, delay_steps: int,
                nx: Sequence[float], ny: Sequence[float], nz: Sequence[float], refs: Sequence,
                present_col: Sequence[float], ring_x: MutableSequence[float], ring_y: MutableSequence[float],
                ring_z: MutableSequence[float],
                flat: MutableSequence[float], modes: list, W: int) -> tuple[int, str | None]:
    """Run the ``n`` periods of a run; return (the last period's index k, the FMU's refusal or None).

    ``v``, ``wv`` and ``tip`` are the FMU ports' value arrays (read, write, the mid-period tip); the rings
    hold ``delay_steps + 1`` samples, primed; ``flat`` (an ``array("d")`` of ``n * W``) takes the period's
    ``W == 20`` trace values (the order of cosim's step columns) per period and ``modes`` its mode.  The
    last period writes the commands (``write``) and makes no step; a refused step ends the run at its period.
    """
    size = delay_steps + 1
    address, state = period.address, period.state   # the C helper called by its address; 0: period.run
    run_period, step = period.run, ctrl.step
    last = n - 1
    j = 0
    k = 0
    refused = None
    for k in range(n):
        t = k * T
        if k > 0:   # the newest sample: at t_k (no fractional latency) or t_k - frac (read mid-period)
            slot = k % size
            if frac == 0.0:
                ring_x[slot], ring_y[slot], ring_z[slot] = v[5], v[6], v[7]
            else:
                ring_x[slot], ring_y[slot], ring_z[slot] = tip[0], tip[1], tip[2]
        slot = (k - delay_steps) % size if k >= delay_steps else 0
        theta_m, theta_dot_m = est.update(ring_x[slot] + nx[k], ring_y[slot] + ny[k], ring_z[slot] + nz[k])
        p_psi, u, u_applied, saturated, mode, delta_hat, theta_target, _, evidence, w0, w1, w2, speed = step(
            t, theta_m, theta_dot_m, refs[k])
        p1, p2, p3 = p_psi
        wv[0], wv[1], wv[2] = p1, p2, p3
        wv[3] = present_col[k]
        flat[j] = theta_target
        flat[j + 1] = v[0]
        flat[j + 2] = theta_m
        flat[j + 3] = delta_hat
        flat[j + 4] = u
        flat[j + 5] = u_applied
        flat[j + 6] = saturated
        flat[j + 7] = p1
        flat[j + 8] = p2
        flat[j + 9] = p3
        flat[j + 10] = v[2]
        flat[j + 11] = v[3]
        flat[j + 12] = v[4]
        flat[j + 13] = v[8]
        flat[j + 14] = v[9]
        flat[j + 15] = evidence
        flat[j + 16] = w0
        flat[j + 17] = w1
        flat[j + 18] = w2
        flat[j + 19] = speed
        j += W
        modes[k] = mode
        if k == last:
            write()
            break
        try:
            if address:
                code = fmu_instance.period_code(address, state, t)
                if code:
                    period.fail(code, t)
            else:
                run_period(t)
        except SoftsegError as exc:  # the FMU refused the step: a diverged run, its trace up to here
            refused = " ".join(str(exc).split())
            break
    return k, refused
