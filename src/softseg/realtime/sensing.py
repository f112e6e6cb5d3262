"""From a motion-capture tip position to the controller's theta and theta_dot.

The rig sees the top plate's centre; the model's inverse kinematics turns it
into the bending angle in the plane psi (and an estimate of psi itself), and
a filtered backward difference gives the rate.  Plain floats throughout:
this runs in the 120 Hz loop on a Raspberry Pi.

Examples
--------
>>> from softseg.plant_fmu import Parameters, segment_math
>>> from softseg.realtime.sensing import ThetaEstimator
>>> P = Parameters()
>>> est = ThetaEstimator(P, rate_hz=120.0, cutoff_hz=12.0)
>>> theta, theta_dot = est.update(*segment_math.tip_position(0.1, P))
>>> round(theta, 12)
0.1
"""

from __future__ import annotations

import math

from softseg.plant_fmu.generated import segment_math

__all__ = ["ThetaEstimator"]


class ThetaEstimator:
    """theta by inverse kinematics, theta_dot by a first-order filtered difference.

    Parameters
    ----------
    params : object with attribute ``psi``
        The nominal plant (only the bending plane is used).
    rate_hz : float
        Sampling rate of the motion capture [Hz].
    cutoff_hz : float
        Corner frequency of the rate filter [Hz].
    """

    __slots__ = ("params", "dt", "a", "theta", "theta_dot", "_primed")

    def __init__(self, params, rate_hz: float, cutoff_hz: float):
        if not (rate_hz > 0 and cutoff_hz > 0):
            raise ValueError(f"rate_hz and cutoff_hz must be > 0 (got {rate_hz}, {cutoff_hz})")
        self.params = params
        self.dt = 1.0 / rate_hz
        self.a = math.exp(-2.0 * math.pi * cutoff_hz * self.dt)  # exact discretisation of the pole
        self.reset()

    def reset(self) -> None:
        self.theta = 0.0
        self.theta_dot = 0.0
        self._primed = False

    def update(self, x: float, y: float, z: float) -> tuple[float, float]:
        """Take one tip sample [m]; return (theta [rad], theta_dot [rad/s])."""
        theta = segment_math.theta_from_tip(x, y, z, self.params)
        if self._primed:
            raw = (theta - self.theta) / self.dt
            self.theta_dot = self.a * self.theta_dot + (1.0 - self.a) * raw
        self._primed = True
        self.theta = theta
        return theta, self.theta_dot
