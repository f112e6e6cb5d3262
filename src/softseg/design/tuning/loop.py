"""The equivalent linear loop of SMCNDO around a held angle, and its margins.

Why one module of this size: the controller's coefficients, the loop in its three representations, its margins
and the margin table are one derivation on the same symbols (below); splitting it would split the equations
from the code that states them.

The loop is broken at the net actuation u, in three representations (``kind``: ``"discrete"``, exact for the
sampled loop, the default; ``"frd"``, the continuous response with exact delays; ``"pade"``, a rational model);
:func:`loop_margins` checks the closed loop's poles before any margin, and :func:`margin_table` sweeps the
box's corners and operating points.  The derivation (the observer as integral action, the positive velocity
feedback of the model term) and what each representation keeps are in docs/design.md, "The linear loop".

Examples
--------
>>> import math
>>> from softseg.design.tuning.loop import linear_loop
>>> loop = linear_loop(math.radians(10.0))
>>> m = loop.margins()
>>> m.status
'stable'
>>> round(m.phase_margin_deg), round(m.crossover_hz, 1)   # the hand-tuned gains: a thin margin
(19, 2.5)
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from softseg.design.plotting import to_frame
from softseg.design.simulation.scenario import OPTITRACK, PlantOverride, Sensor
from softseg.design.tuning.linearize import OperatingPoint, linearize_numpy, operating_point, reduce_to_net
from softseg.plant_fmu import Parameters, segment_math
from softseg.realtime.gains import Bounds, Gains, NDOGains, box_corners

__all__ = ["KINDS", "ControllerCoefficients", "LinearLoop", "LoopMargins", "MarginTable", "controller_coefficients",
           "linear_loop", "loop_margins", "margin_table", "uncertainty_corners", "disk_margins_from_response",
           "sampled_plant"]

#: The loop representations (module docstring).
KINDS = ("discrete", "frd", "pade")


# --------------------------------------------------------------------------- the controller
@dataclass(frozen=True)
class ControllerCoefficients:
    """The linearised SMCNDO law around an operating point (deviation variables).

    ``u = g_theta theta_m + g_w w + g_sigma sigma + g_z z`` with
    ``sigma = w + lambda_s (theta_m - theta_d)`` and ``z' = k_i sigma``.

    Attributes
    ----------
    g_theta : float
        Model terms in theta: ``-(df/dtheta) / b0 - u0 (db/dtheta) / b0`` [psi/rad].
    g_w : float
        Rate terms outside sigma: ``-(df/dw + lambda) / b0`` [psi/(rad/s)]; contains
        the damping cancellation ``+d0 / alpha0``.
    g_sigma : float
        ``-(k_sf + eta/mu + k_w) / b0`` [psi/(rad/s)].
    g_z : float
        ``-1 / b0`` [psi/(rad/s^2)].
    k_i : float
        Observer integral gain ``k_w (k_sf + eta/mu)`` [1/s^2].
    lambda_s : float
        Sliding-surface slope [1/s].
    b0 : float
        Nominal input gain alpha0 / m(theta0) [rad/s^2 per psi].
    """

    g_theta: float
    g_w: float
    g_sigma: float
    g_z: float
    k_i: float
    lambda_s: float
    b0: float


def controller_coefficients(theta0: float, u0: float, nominal: Parameters, gains: NDOGains,
                            *, step: float = 1e-6) -> ControllerCoefficients:
    """Linearise the SMCNDO law (boundary layer) at ``theta0`` [rad], at rest, commanding ``u0`` [psi].

    ``u0`` is what the true plant needs to hold theta0; the observer holds the
    rest (``z0 = -b0 u0 - f0``), which is why u0 enters through db/dtheta.

    Parameters
    ----------
    theta0, u0 : float
    nominal : Parameters
        The controller's model.
    gains : NDOGains
        ``Gains().smcndo`` or ``Gains().smcwndos`` (Normal mode).
    step : float
        Central-difference step on theta [rad] and theta_dot [rad/s].

    Returns
    -------
    ControllerCoefficients
    """
    def fb(th, om):
        return segment_math.drift_and_gain(th, om, nominal)

    (fp, bp), (fm, bm) = fb(theta0 + step, 0.0), fb(theta0 - step, 0.0)
    f_theta, b_theta = (fp - fm) / (2 * step), (bp - bm) / (2 * step)
    f_w = (fb(theta0, step)[0] - fb(theta0, -step)[0]) / (2 * step)
    b0 = fb(theta0, 0.0)[1]
    lam = gains.lambda_s
    K = gains.k_sf + gains.eta / gains.mu
    return ControllerCoefficients(
        g_theta=-f_theta / b0 - u0 * b_theta / b0, g_w=-(f_w + lam) / b0, g_sigma=-(K + gains.k_w) / b0,
        g_z=-1.0 / b0, k_i=gains.k_w * K, lambda_s=lam, b0=b0)


def _discrete_controller(c: ControllerCoefficients, T: float, a: float):
    """(A, B, C, D) of the rig's difference equations; states (theta_prev, w_prev, z), inputs (theta_m, theta_d)."""
    cv = (1.0 - a) / T
    lam, gws = c.lambda_s, c.g_w + c.g_sigma
    w_x, w_u = np.array([-cv, a, 0.0]), np.array([cv, 0.0])
    s_x, s_u = w_x, w_u + np.array([lam, -lam])
    A = np.vstack([np.zeros(3), w_x, np.array([0.0, 0.0, 1.0]) + T * c.k_i * s_x])
    B = np.vstack([np.array([1.0, 0.0]), w_u, T * c.k_i * s_u])
    C = (gws * w_x + np.array([0.0, 0.0, c.g_z]))[None, :]
    D = (gws * w_u + c.g_sigma * np.array([lam, -lam]) + np.array([c.g_theta, 0.0]))[None, :]
    return A, B, C, D


def _continuous_controller(c: ControllerCoefficients, wc: float, T: float):
    """(A, B, C, D) of the continuous approximation; states (low-passed theta, z, lagged z).

    The observer's forward Euler ``T / (z - 1) = e^{-sT/2} (wT/2) / sin(wT/2) / s`` is an integrator
    with a half-period lag, here ``1 / (s (1 + sT/2))``: the integral path is as strong as the
    proportional one near the crossover, so the lag matters (about 2 deg of phase margin).
    """
    lam, gws = c.lambda_s, c.g_w + c.g_sigma
    w_x, w_u = np.array([-wc, 0.0, 0.0]), np.array([wc, 0.0])
    s_x, s_u = w_x, w_u + np.array([lam, -lam])
    h = 2.0 / T
    A = np.vstack([w_x, c.k_i * s_x, np.array([0.0, h, -h])])
    B = np.vstack([w_u, c.k_i * s_u, np.zeros(2)])
    C = (gws * w_x + np.array([0.0, 0.0, c.g_z]))[None, :]
    D = (gws * w_u + c.g_sigma * np.array([lam, -lam]) + np.array([c.g_theta, 0.0]))[None, :]
    return A, B, C, D


def _phi_gamma(A, B, h):
    """Zero-order-hold discretisation over h: (Phi, Gamma)."""
    from scipy.linalg import expm

    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * h)
    return E[:n, :n], E[:n, n:]


_SAMPLED_MEMO: dict = {}


def _sampled_matrices(plant, T: float, latency_s: float):
    """(A, B, Cm, Cy): the ZOH-sampled plant with the measurement theta_m,k = theta(t_k - latency).

    Memoised on the plant object: gain searches swap controllers on the same plants."""
    key = (id(plant), T, latency_s)
    hit = _SAMPLED_MEMO.get(key)
    if hit is not None and hit[0] is plant:
        return hit[1]
    if len(_SAMPLED_MEMO) > 256:
        _SAMPLED_MEMO.clear()
    out = _sampled_matrices_uncached(plant, T, latency_s)
    _SAMPLED_MEMO[key] = (plant, out)
    return out


def _sampled_matrices_uncached(plant, T: float, latency_s: float):
    Ap, Bp, Cp = (np.asarray(M, dtype=float) for M in (plant.A, plant.B, plant.C))
    nd = int(latency_s // T)
    f = latency_s - nd * T
    if f < 1e-12:
        f = 0.0
    PhiT, _ = _phi_gamma(Ap, Bp, T)
    Phi1, Gam1 = _phi_gamma(Ap, Bp, T - f)  # from t_k to t_{k+1} - f
    Phi2, Gam2 = _phi_gamma(Ap, Bp, f)      # from t_k - f to t_k
    n = Ap.shape[0]
    # states: m_k = x(t_k - f) (n), u_{k-1} (1), a delay line of theta_m (nd)
    N = n + 1 + nd
    A = np.zeros((N, N))
    B = np.zeros((N, 1))
    A[:n, :n] = PhiT
    A[:n, n:n + 1] = Phi1 @ Gam2
    B[:n] = Gam1
    B[n, 0] = 1.0
    Cm = np.zeros((1, N))
    if nd == 0:
        Cm[0, :n] = Cp[0]
    else:
        A[n + 1, :n] = Cp[0]
        for i in range(1, nd):
            A[n + 1 + i, n + i] = 1.0
        Cm[0, N - 1] = 1.0
    Cy = np.zeros((1, N))
    Cy[0, :n] = Cp[0] @ Phi2
    Cy[0, n] = (Cp @ Gam2)[0, 0]
    return A, B, Cm, Cy


def sampled_plant(plant, rate_hz: float, latency_s: float = 0.0):
    """The plant as the sampled controller sees it: exact zero-order-hold discretisation.

    The measurement at step k is theta(t_k - latency): whole periods of
    latency are unit delays, the fraction is handled by the modified
    z-transform (the state carries x(t_k - f) and u_{k-1}).

    Parameters
    ----------
    plant : control.StateSpace
        Continuous SISO plant u -> theta (e.g. :func:`softseg.design.tuning.linearize.reduce_to_net`).
    rate_hz : float
        Sample (controller) rate.
    latency_s : float
        Measurement latency >= 0.

    Returns
    -------
    control.StateSpace
        Discrete (dt = 1/rate_hz), input u, outputs theta_m (the delayed
        sample) and theta (the true angle at t_k).

    Examples
    --------
    >>> from softseg.design.tuning.linearize import net_plant
    >>> P, _ = net_plant(0.2)
    >>> Pd = sampled_plant(P, 120.0, 0.005)
    >>> Pd.noutputs, Pd.dt
    (2, 0.008333333333333333)
    """
    import control

    if latency_s < 0:
        raise ValueError(f"latency_s must be >= 0, got {latency_s}")
    A, B, Cm, Cy = _sampled_matrices(plant, 1.0 / rate_hz, latency_s)
    return control.ss(A, B, np.vstack([Cm, Cy]), np.zeros((2, 1)), 1.0 / rate_hz, inputs=["u"],
                      outputs=["theta_m", "theta"], name="plant_sampled")


def _close(Ap, Bp, Cm, Cy, Ac, Bc, Cc, Dc):
    """Closed loop theta_d -> theta of plant (Ap, Bp; theta_m = Cm x, theta = Cy x) and controller
    (inputs theta_m, theta_d).  Works for continuous and discrete systems alike."""
    Dt, Dr = Dc[:, :1], Dc[:, 1:]
    Bt, Br = Bc[:, :1], Bc[:, 1:]
    A = np.block([[Ap + Bp @ Dt @ Cm, Bp @ Cc], [Bt @ Cm, Ac]])
    B = np.vstack([Bp @ Dr, Br])
    C = np.hstack([Cy, np.zeros((1, Ac.shape[0]))])
    return A, B, C


# --------------------------------------------------------------------------- margins
@dataclass
class LoopMargins:
    """Stability and margins of one loop, broken at the net actuation u.

    All margins are None unless ``status == "stable"``.

    Attributes
    ----------
    kind : str
        ``"discrete"``, ``"frd"`` or ``"pade"``.
    status : str
        ``"stable"``, ``"unstable"`` (closed-loop poles outside the stability
        region) or ``"infeasible"`` (the pressures cannot hold the angle).
    closed_loop_poles : ndarray
        As continuous-time equivalents s = ln(z)/T for the discrete loop.
    gain_margin : float or None
        Factor by which the loop gain may grow (inf: no phase crossover above 1).
    gain_reduction_margin : float or None
        Factor (< 1) down to which it may shrink (0: none).
    phase_margin_deg, crossover_hz : float or None
        The smallest phase margin and its gain-crossover frequency.
    delay_margin_s : float or None
        Extra delay the loop tolerates: min over crossovers of PM / w.
    phase_crossover_hz : float or None
        Where the gain margin is read.
    stability_margin : float or None
        min |1 + L| (1 / peak sensitivity).
    disk_margin, disk_gain_margin_db, disk_phase_margin_deg : float or None
        Balanced (skew 0) disk margin and the gain (dB) and phase (deg)
        variations it guarantees together.
    """

    kind: str
    status: str
    closed_loop_poles: np.ndarray = field(repr=False)
    gain_margin: float | None = None
    gain_reduction_margin: float | None = None
    phase_margin_deg: float | None = None
    crossover_hz: float | None = None
    delay_margin_s: float | None = None
    phase_crossover_hz: float | None = None
    stability_margin: float | None = None
    disk_margin: float | None = None
    disk_gain_margin_db: float | None = None
    disk_phase_margin_deg: float | None = None

    @property
    def stable(self) -> bool:
        return self.status == "stable"

    @property
    def gain_margin_db(self) -> float | None:
        if self.gain_margin is None:
            return None
        return math.inf if math.isinf(self.gain_margin) else 20.0 * math.log10(self.gain_margin)

    def as_dict(self) -> dict:
        d = {k: v for k, v in dataclasses.asdict(self).items() if k != "closed_loop_poles"}
        d["gain_margin_db"] = self.gain_margin_db
        d["slowest_pole"] = float(np.max(self.closed_loop_poles.real)) if len(self.closed_loop_poles) else None
        return d


def disk_margins_from_response(Ljw, skew: float = 0.0):
    """Disk margin (alpha, gain margin [dB], phase margin [deg]) of a SISO loop from its frequency response.

    The formula of :func:`control.disk_margins` (SISO), for responses that
    are not state-space models (FRD with exact delays).  Only meaningful for
    a stable closed loop.

    Parameters
    ----------
    Ljw : array_like of complex
        L at the frequencies of interest.
    skew : float
        0 balanced, 1 sensitivity, -1 complementary sensitivity.

    Returns
    -------
    (float, float, float)
    """
    S = 1.0 / (1.0 + np.asarray(Ljw))
    alpha = float(np.min(1.0 / np.abs(S + 0.5 * (skew - 1.0))))
    g_min = (1 - 0.5 * alpha * (1 - skew)) / (1 + 0.5 * alpha * (1 + skew))
    g_max = (1 + 0.5 * alpha * (1 - skew)) / (1 - 0.5 * alpha * (1 + skew)) if 0.5 * alpha * (1 + skew) < 1 \
        else math.inf
    with np.errstate(divide="ignore"):
        dgm = 20.0 * math.log10(min(1.0 / g_min if g_min > 0 else math.inf, g_max))
    if math.isinf(g_max):
        dpm = 90.0
    else:
        cosp = (1 + g_min * g_max) / (g_min + g_max)
        dpm = math.inf if abs(cosp) >= 1 else math.degrees(math.acos(cosp))
    return alpha, dgm, dpm


def _margins(kind, poles, L, omega, Ljw, dt_is_discrete):
    import control

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if L is None:
            gm, pm, sm, wpc, wgc, wms = control.stability_margins(control.frd(Ljw, omega, smooth=True),
                                                                  returnall=True)
        else:
            gm, pm, sm, wpc, wgc, wms = control.stability_margins(L, returnall=True, method="frd"
                                                                  if dt_is_discrete else "best")
    gm, pm, sm = np.atleast_1d(gm), np.atleast_1d(pm), np.atleast_1d(sm)
    wpc, wgc, wms = np.atleast_1d(wpc), np.atleast_1d(wgc), np.atleast_1d(wms)
    up = gm > 1.0
    down = gm < 1.0
    gain_margin = float(np.min(gm[up])) if up.any() else math.inf
    wpc_up = float(wpc[up][np.argmin(gm[up])]) if up.any() else None
    gain_red = float(np.max(gm[down])) if down.any() else 0.0
    if len(pm):
        i = int(np.argmin(np.abs(pm)))
        pm_min, wc = float(pm[i]), float(wgc[i])
        lag = np.where(pm >= 0, pm, pm + 360.0)
        ok = wgc > 0
        dm = float(np.min(np.radians(lag[ok]) / wgc[ok])) if ok.any() else math.inf
    else:
        pm_min, wc, dm = math.inf, None, math.inf
    # the stability margin over the whole grid (the python-control search is local)
    smin = float(np.min(np.abs(1.0 + Ljw)))
    if len(sm):
        smin = min(smin, float(np.min(sm)))
    if L is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dmg, dgm, dpm = control.disk_margins(L, omega)
        dmg, dgm, dpm = float(dmg), float(dgm), float(dpm)
    else:
        dmg, dgm, dpm = disk_margins_from_response(Ljw)
    return LoopMargins(kind, "stable", poles, gain_margin, gain_red, pm_min,
                       None if wc is None else wc / (2 * math.pi), dm,
                       None if wpc_up is None else wpc_up / (2 * math.pi), smin, dmg, dgm, dpm)


# --------------------------------------------------------------------------- the loop
@dataclass
class LinearLoop:
    """SMCNDO (boundary layer) around the true plant at one operating point.

    Build with :func:`linear_loop`.  ``plant`` is the three-state continuous
    plant from u to theta (true parameters); the controller uses the nominal
    model.

    Attributes
    ----------
    name : str
    op : OperatingPoint
        The true plant's equilibrium.
    plant : control.StateSpace
    coefficients : ControllerCoefficients
    rate_hz, latency_s, velocity_cutoff_hz : float
    pade_order : int
    """

    name: str
    op: OperatingPoint
    plant: object
    coefficients: ControllerCoefficients
    rate_hz: float
    latency_s: float
    velocity_cutoff_hz: float
    pade_order: int = 4

    @property
    def T(self) -> float:
        """Controller period [s]."""
        return 1.0 / self.rate_hz

    @property
    def nyquist_rad_s(self) -> float:
        return math.pi * self.rate_hz

    def default_omega(self, kind: str = "discrete", n: int = 1000) -> np.ndarray:
        """Log-spaced frequencies [rad/s]: 1e-2 up to just below Nyquist (discrete, frd) or 1e4 (pade)."""
        top = 0.999 * self.nyquist_rad_s if kind in ("discrete", "frd") else 1e4
        return np.logspace(-2, math.log10(top), n)

    # -- pieces
    def controller(self, kind: str = "discrete"):
        """The linear controller, inputs (theta_m, theta_d), output u: discrete (dt = T) or continuous ("pade")."""
        import control

        c = self.coefficients
        if kind == "pade":
            a = math.exp(-2 * math.pi * self.velocity_cutoff_hz * self.T)
            # time constant matching the estimator to second order in s: a T / (1 - a) + T / 2
            A, B, C, D = _continuous_controller(c, 1.0 / (a * self.T / (1.0 - a) + 0.5 * self.T), self.T)
            return control.ss(A, B, C, D, inputs=["theta_m", "theta_d"], outputs=["u"], name="smcndo_lin")
        A, B, C, D = _discrete_controller(c, self.T, math.exp(-2 * math.pi * self.velocity_cutoff_hz * self.T))
        return control.ss(A, B, C, D, self.T, inputs=["theta_m", "theta_d"], outputs=["u"], name="smcndo_lin")

    def _discrete_plant(self):
        """(A, B, Cm, Cy) of the sampled plant: u_k -> theta_m,k = theta(t_k - tau) and theta(t_k)."""
        return _sampled_matrices(self.plant, self.T, self.latency_s)

    def _pade_plant(self):
        """(A, B, Cm, Cy): the plant with one Pade delay tau + T/2 on the measurement."""
        import control

        Ap, Bp, Cp = (np.asarray(M, dtype=float) for M in (self.plant.A, self.plant.B, self.plant.C))
        delay = self.latency_s + 0.5 * self.T
        n = Ap.shape[0]
        if delay > 0 and self.pade_order > 0:
            dl = control.ss(control.tf(*control.pade(delay, self.pade_order)))
            Ad, Bd, Cd, Dd = (np.asarray(M, dtype=float) for M in (dl.A, dl.B, dl.C, dl.D))
        else:
            Ad, Bd, Cd, Dd = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))
        nd = Ad.shape[0]
        A = np.block([[Ap, np.zeros((n, nd))], [Bd @ Cp, Ad]])
        B = np.vstack([Bp, np.zeros((nd, 1))])
        Cm = np.hstack([Dd @ Cp, Cd])
        Cy = np.hstack([Cp, np.zeros((1, nd))])
        return A, B, Cm, Cy

    def measured_plant(self, kind: str = "discrete"):
        """The plant as the controller sees it, u -> theta_m (discrete or Pade continuous)."""
        import control

        if kind == "pade":
            A, B, Cm, _ = self._pade_plant()
            return control.ss(A, B, Cm, 0.0, inputs=["u"], outputs=["theta_m"], name="plant_pade")
        if kind == "discrete":
            A, B, Cm, _ = self._discrete_plant()
            return control.ss(A, B, Cm, 0.0, self.T, inputs=["u"], outputs=["theta_m"], name="plant_zoh")
        raise ValueError(f"kind must be 'discrete' or 'pade' for a state-space plant, not {kind!r}")

    # -- the loop
    def loop(self, kind: str = "discrete"):
        """The loop transfer L = -C_theta P_meas as a state-space model ("discrete" or "pade")."""
        Cth = self.controller(kind)[0, 0]
        return -(Cth * self.measured_plant(kind))

    def frequency_response(self, omega=None, kind: str = "frd") -> tuple[np.ndarray, np.ndarray]:
        """(omega [rad/s], L(j omega)) of the loop in the representation ``kind``."""
        kind = _check_kind(kind)
        omega = self.default_omega(kind) if omega is None else np.asarray(omega, dtype=float)
        if kind == "frd":
            T = self.T
            z = np.exp(1j * omega * T)  # only evaluated directly above the Nyquist frequency
            C = self.controller("discrete")[0, 0]
            Cz = np.array([complex(C(zz)) for zz in z]) if np.any(omega >= self.nyquist_rad_s) else \
                np.asarray(C.frequency_response(omega).complex).reshape(-1)
            jw = 1j * omega
            zoh = np.where(omega * T > 1e-9, (1.0 - np.exp(-jw * T)) / np.where(omega > 0, jw * T, 1.0), 1.0)
            P = np.asarray(self.plant.frequency_response(omega).complex).reshape(-1)
            return omega, -Cz * np.exp(-jw * self.latency_s) * zoh * P
        L = self.loop(kind)
        resp = L.frequency_response(omega)
        return omega, np.asarray(resp.complex).reshape(-1)

    def closed_loop(self, kind: str = "discrete"):
        """Closed loop theta_d -> theta (true angle) as a state-space model ("discrete" or "pade")."""
        import control

        kind = "discrete" if kind == "frd" else kind
        if kind == "pade":
            Ap, Bp, Cm, Cy = self._pade_plant()
            dt = 0
        else:
            Ap, Bp, Cm, Cy = self._discrete_plant()
            dt = self.T
        Cs = self.controller(kind)
        Ac, Bc, Cc, Dc = (np.asarray(M, dtype=float) for M in (Cs.A, Cs.B, Cs.C, Cs.D))
        A, B, C = _close(Ap, Bp, Cm, Cy, Ac, Bc, Cc, Dc)
        return control.ss(A, B, C, 0.0, dt, inputs=["theta_d"], outputs=["theta"], name=f"closed_{kind}")

    def closed_loop_poles(self, kind: str = "discrete") -> np.ndarray:
        """Closed-loop poles as continuous-time equivalents (s = ln(z) / T for the sampled loop)."""
        kind = "discrete" if kind == "frd" else kind
        p = np.linalg.eigvals(np.asarray(self.closed_loop(kind).A))
        if kind == "discrete":
            p = p[np.abs(p) > 1e-12]  # pure delays (z = 0) have no continuous equivalent
            return np.log(p.astype(complex)) / self.T
        return p

    def is_stable(self, kind: str = "discrete") -> bool:
        """Closed-loop stability in the representation ``kind`` ("frd" uses the exact discrete loop)."""
        kind = "discrete" if kind == "frd" else kind
        p = np.linalg.eigvals(np.asarray(self.closed_loop(kind).A))
        return bool(np.all(np.abs(p) < 1.0)) if kind == "discrete" else bool(np.all(p.real < 0.0))

    def margins(self, kind: str = "discrete", omega=None) -> LoopMargins:
        """Closed-loop stability first, then gain, phase, delay and disk margins (:func:`loop_margins`)."""
        return loop_margins(self, kind, omega)

    def step_response(self, amplitude: float, duration_s: float, kind: str = "discrete", n: int = 2000):
        """Predicted theta(t) - theta0 [rad] after a reference step of ``amplitude`` [rad] at t = 0.

        Returns
        -------
        (t, dtheta) : ndarrays
            At the controller samples (discrete) or on ``n`` points (pade).
        """
        import control

        cl = self.closed_loop(kind)
        if kind == "pade":
            t = np.linspace(0.0, duration_s, n)
        else:
            t = np.arange(0.0, duration_s + 0.5 * self.T, self.T)
        r = control.step_response(cl, t)
        return np.asarray(r.time), amplitude * np.asarray(r.outputs).reshape(-1)

    def plot(self, kind: str = "frd", ax=None, label: str | None = None, omega=None):
        """Bode (magnitude, phase) and Nyquist of L with the margins marked; returns the axes."""
        return _plot_loops([(label or self.name, self, self.margins(kind, omega))], kind, ax, omega)


def _check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")
    return kind


def loop_margins(loop: LinearLoop, kind: str = "discrete", omega=None) -> LoopMargins:
    """Stability and margins of ``loop``, broken at the net actuation u.

    The closed loop is checked first (poles in the open left half plane, or
    inside the unit circle for the sampled loop; ``"frd"`` uses the exact
    sampled loop); unstable or infeasible loops return the status and no
    margins.

    Parameters
    ----------
    loop : LinearLoop
    kind : {"discrete", "frd", "pade"}
    omega : array_like, optional
        Frequency grid [rad/s] for the disk margin and the frd margins
        (default :meth:`LinearLoop.default_omega`).

    Returns
    -------
    LoopMargins

    Examples
    --------
    >>> loop = linear_loop(0.2)
    >>> m = loop_margins(loop, "pade")
    >>> m.status, bool(m.gain_margin > 1)
    ('stable', True)
    """
    kind = _check_kind(kind)
    if not loop.op.feasible:
        return LoopMargins(kind, "infeasible", np.array([]))
    poles = loop.closed_loop_poles(kind)
    if not loop.is_stable(kind):
        return LoopMargins(kind, "unstable", poles)
    omega = loop.default_omega(kind) if omega is None else np.asarray(omega, dtype=float)
    _, Ljw = loop.frequency_response(omega, kind)
    L = None if kind == "frd" else loop.loop(kind)
    return _margins(kind, poles, L, omega, Ljw, kind == "discrete")


def _true_plant(plant, nominal: Parameters) -> Parameters:
    if plant is None:
        return nominal
    if isinstance(plant, PlantOverride):
        return nominal.replace(**plant.as_dict())
    return plant


def linear_loop(theta0: float, plant: Parameters | PlantOverride | None = None, *,
                nominal: Parameters | None = None, gains: Gains | None = None, controller: str = "smcndo",
                sensor: Sensor | None = None, rate_hz: float | None = None, pade_order: int = 4,
                name: str | None = None, p_pre_psi: float | None = None) -> LinearLoop:
    """The equivalent linear loop of SMCNDO (or SMCWNDOS in Normal mode) holding ``theta0``.

    Parameters
    ----------
    theta0 : float
        Held angle [rad].
    plant : Parameters or PlantOverride, optional
        The true plant (default: the nominal one).
    nominal : Parameters, optional
        The controller's model (default: the table's defaults).
    gains : Gains, optional
        Default :class:`softseg.realtime.gains.Gains`.
    controller : {"smcndo", "smcwndos"}
        Which gain section.
    sensor : Sensor, optional
        Latency (noise is ignored); default the built-in scenarios' OPTITRACK (5 ms).
    rate_hz : float, optional
        Controller rate (default ``gains.controller_rate_hz``).
    pade_order : int
        Order of the Pade delay of the ``"pade"`` representation.
    name : str, optional
    p_pre_psi : float, optional
        The allocation floor (default ``gains.sensing.p_pre_psi``).

    Returns
    -------
    LinearLoop

    Examples
    --------
    >>> loop = linear_loop(0.2, PlantOverride(d=0.3))
    >>> loop.plant.nstates, loop.is_stable()
    (3, True)
    """
    nominal = nominal or Parameters()
    gains = gains or Gains()
    if controller not in ("smcndo", "smcwndos"):
        raise ValueError(f"controller must be 'smcndo' or 'smcwndos' (the linear ones), not {controller!r}")
    true = _true_plant(plant, nominal)
    sensor = sensor or OPTITRACK
    op = operating_point(theta0, true, p_pre_psi=gains.sensing.p_pre_psi if p_pre_psi is None else p_pre_psi)
    P = reduce_to_net(linearize_numpy(op), op)
    coeffs = controller_coefficients(theta0, op.u_applied, nominal, getattr(gains, controller))
    return LinearLoop(name or f"{math.degrees(theta0):g} deg", op, P, coeffs, rate_hz or gains.controller_rate_hz,
                      sensor.latency_s, gains.sensing.velocity_cutoff_hz, pade_order)


# --------------------------------------------------------------------------- the sweep
def uncertainty_corners(nominal: Parameters | None = None, bounds: Bounds | None = None) -> dict[str, Parameters]:
    """The nominal plant and the eight corners of the uncertainty box (eq 8;
    :func:`softseg.realtime.gains.box_corners`).

    Names: k soft/stiff (k0 -+ dk, or k/alpha's range in a ``"ratios"`` box), d light/damped (likewise), alpha
    weak/strong (alpha0 -+ dalpha), e.g. ``"soft-light-strong"``.

    Returns
    -------
    dict of str to Parameters
        ``"nominal"`` first.
    """
    P = nominal or Parameters()
    B = bounds or Bounds()
    out = {"nominal": P}
    for name, (k, d, alpha) in box_corners(P, B).items():
        out[name] = P.replace(k=k, d=d, alpha=alpha)
    return out


@dataclass
class MarginTable:
    """Margins over plants (uncertainty corners) and operating points (:func:`margin_table`).

    Attributes
    ----------
    kind : str
    rows : list of dict
        One per (plant, theta0): ``plant``, ``theta0_deg``, ``u0_psi`` and
        the fields of :meth:`LoopMargins.as_dict`.
    loops : dict
        ``(plant, theta0_deg) -> (LinearLoop, LoopMargins)``.
    """

    kind: str
    rows: list = field(default_factory=list)
    loops: dict = field(default_factory=dict, repr=False)

    def unstable(self) -> list[tuple[str, float]]:
        """(plant, theta0_deg) of every unstable loop."""
        return [(r["plant"], r["theta0_deg"]) for r in self.rows if r["status"] == "unstable"]

    def status(self, plant: str, theta0_deg: float) -> str:
        return self.loops[plant, theta0_deg][1].status

    def worst(self) -> dict:
        """Per margin, the smallest value over the stable rows (None without stable rows)."""
        keys = ("gain_margin_db", "phase_margin_deg", "delay_margin_s", "disk_margin", "stability_margin")
        stable = [r for r in self.rows if r["status"] == "stable"]
        return {k: (min(r[k] for r in stable) if stable else None) for k in keys}

    def __str__(self) -> str:
        return self.to_text()

    def to_pandas(self):
        """The table's rows as a pandas DataFrame (pandas imported here: optional)."""

        return to_frame(self.rows)

    def to_text(self) -> str:
        """A fixed-width table, one line per (plant, theta0)."""
        head = (f"{'plant':<20} {'th0':>4} {'u0':>6} {'status':<10} {'GM dB':>6} {'GMred':>6} {'PM deg':>6} "
                f"{'wc Hz':>6} {'DM ms':>6} {'|1+L|':>6} {'disk':>5} {'dGM dB':>6} {'dPM':>5} {'pole':>7}")
        lines = [head, "-" * len(head)]

        def fmt(x, spec):
            if x is None:
                return "-"
            if isinstance(x, float) and math.isinf(x):
                return "inf"
            return format(x, spec)

        for r in self.rows:
            gm_red = "none" if r["gain_reduction_margin"] == 0.0 else fmt(r["gain_reduction_margin"], "6.2f")
            lines.append(
                f"{r['plant']:<20} {r['theta0_deg']:>4g} {r['u0_psi']:>6.2f} {r['status']:<10} "
                f"{fmt(r['gain_margin_db'], '6.1f'):>6} {gm_red:>6} "
                f"{fmt(r['phase_margin_deg'], '6.1f'):>6} {fmt(r['crossover_hz'], '6.2f'):>6} "
                f"{fmt(None if r['delay_margin_s'] is None else 1e3 * r['delay_margin_s'], '6.1f'):>6} "
                f"{fmt(r['stability_margin'], '6.2f'):>6} {fmt(r['disk_margin'], '5.2f'):>5} "
                f"{fmt(r['disk_gain_margin_db'], '6.1f'):>6} {fmt(r['disk_phase_margin_deg'], '5.1f'):>5} "
                f"{fmt(r['slowest_pole'], '7.2f'):>7}")
        return "\n".join(lines)

    def plot(self, plants=None, theta0_deg=None, ax=None, omega=None):
        """Bode and Nyquist of the selected loops (default: every plant at the middle operating point),
        margins marked; returns the axes (mag, phase, nyquist)."""
        angles = sorted({t for _, t in self.loops})
        if theta0_deg is None:
            theta0_deg = angles[len(angles) // 2]
        sel = [(p, t) for (p, t) in self.loops if (plants is None or p in plants) and t == theta0_deg]
        items = [(f"{p} {t:g} deg", *self.loops[p, t]) for p, t in sel]
        return _plot_loops(items, self.kind, ax, omega)


def margin_table(theta0_deg=(0.0, 5.0, 10.0, 15.0, 20.0), plants: dict | None = None, *, kind: str = "discrete",
                 nominal: Parameters | None = None, gains: Gains | None = None, controller: str = "smcndo",
                 sensor: Sensor | None = None, pade_order: int = 4) -> MarginTable:
    """Margins of the linear loop at every plant and operating point.

    Parameters
    ----------
    theta0_deg : sequence of float
        Operating points [deg].
    plants : dict of str to Parameters, optional
        True plants; default :func:`uncertainty_corners` (nominal and the
        eight corners, controller nominal).
    kind : {"discrete", "frd", "pade"}
    nominal, gains, controller, sensor, pade_order
        As in :func:`linear_loop`.

    Returns
    -------
    MarginTable

    Examples
    --------
    >>> t = margin_table((10.0,), {"nominal": Parameters()})
    >>> t.rows[0]["status"]
    'stable'
    """
    kind = _check_kind(kind)
    nominal = nominal or Parameters()
    plants = uncertainty_corners(nominal) if plants is None else plants
    table = MarginTable(kind)
    for name, P in plants.items():
        for deg in theta0_deg:
            loop = linear_loop(math.radians(deg), P, nominal=nominal, gains=gains, controller=controller,
                               sensor=sensor, pade_order=pade_order, name=f"{name} {deg:g} deg")
            m = loop.margins(kind)
            table.rows.append({"plant": name, "theta0_deg": float(deg), "u0_psi": loop.op.u0, **m.as_dict()})
            table.loops[name, float(deg)] = (loop, m)
    return table


# --------------------------------------------------------------------------- drawing
def _plot_loops(items, kind, ax=None, omega=None):
    """items: [(label, LinearLoop, LoopMargins)].  Bode magnitude, phase and Nyquist; margins marked."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig = plt.figure(figsize=(11, 6.5))
        gs = fig.add_gridspec(2, 2)
        ax = (fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[:, 1]))
    a_mag, a_ph, a_ny = ax
    fkind = "frd" if kind == "frd" else kind
    for label, loop, m in items:
        w, L = loop.frequency_response(omega, fkind)
        f = w / (2 * math.pi)
        mag_db = 20 * np.log10(np.abs(L))
        phase = np.degrees(np.unwrap(np.angle(L)))
        phase -= 360.0 * np.round((phase[0] + 90.0) / 360.0)  # low frequencies near -90 (one integrator)
        (line,) = a_mag.semilogx(f, mag_db, label=f"{label} ({m.status})")
        colour = line.get_color()
        a_ph.semilogx(f, phase, color=colour)
        a_ny.plot(L.real, L.imag, color=colour, lw=1)
        a_ny.plot(L.real, -L.imag, color=colour, lw=0.5, ls=":")
        if m.stable:
            if m.crossover_hz:
                a_mag.plot([m.crossover_hz], [0.0], "o", color=colour)
                i = int(np.argmin(np.abs(f - m.crossover_hz)))
                a_ph.plot([m.crossover_hz], [phase[i]], "o", color=colour)
                a_ph.annotate(f"PM {m.phase_margin_deg:.0f}°", (m.crossover_hz, -180 + m.phase_margin_deg),
                              color=colour, fontsize=7)
            if m.phase_crossover_hz:
                a_mag.plot([m.phase_crossover_hz], [-m.gain_margin_db], "s", color=colour)
                a_mag.annotate(f"GM {m.gain_margin_db:.1f} dB", (m.phase_crossover_hz, -m.gain_margin_db),
                               color=colour, fontsize=7)
            if m.disk_margin:
                # L must avoid {-1/f : f in the balanced disk}: real intercepts -g and -1/g
                g = (1 - m.disk_margin / 2) / (1 + m.disk_margin / 2) if m.disk_margin < 2 else 0.0
                if g > 0:
                    c, r = -(g + 1 / g) / 2, (1 / g - g) / 2
                    th = np.linspace(0, 2 * np.pi, 200)
                    a_ny.plot(c + r * np.cos(th), r * np.sin(th), color=colour, lw=0.5, ls="--")
    a_mag.axhline(0.0, color="k", lw=0.5)
    a_ph.axhline(-180.0, color="k", lw=0.5)
    a_mag.set_ylabel("|L| [dB]")
    a_ph.set_ylabel("phase L [deg]")
    a_ph.set_xlabel("frequency [Hz]")
    a_mag.legend(fontsize=7)
    a_ny.plot([-1], [0], "k+", ms=12)
    a_ny.set_xlim(-3, 1.5)
    a_ny.set_ylim(-2.5, 2.5)
    a_ny.set_aspect("equal")
    a_ny.set_xlabel("Re L")
    a_ny.set_ylabel("Im L")
    a_ny.set_title(f"Nyquist ({kind}); dashed: disk margin")
    return a_mag, a_ph, a_ny
