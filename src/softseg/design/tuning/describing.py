"""Chattering of the conventional SMC: describing function and the sampled relay.

The SMC of eq 14 is a relay on sigma (clipped by the pressure limits or not: :func:`smc_relay`) around the
sampled loop of :mod:`softseg.design.tuning.loop`.  :func:`describing_function_chatter` predicts its first harmonic by
harmonic balance with a biased relay's describing function; :func:`sampled_relay_chatter` runs the same relay on
the exactly discretised loop in time and measures the chatter as the co-simulation does.  Why both, and the
regimes: docs/design.md, "Chattering of the conventional SMC".

Examples
--------
>>> import math
>>> from softseg.design.tuning.describing import describing_function_chatter
>>> p = describing_function_chatter(math.radians(15.0))
>>> p.relay.regime
'clipped'
>>> bool(5.0 < p.frequency_hz < 20.0)
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from softseg.design.simulation.metrics import measure_chatter
from softseg.design.simulation.scenario import OPTITRACK, PlantOverride, Sensor
from softseg.design.tuning.linearize import OperatingPoint, linearize_numpy, operating_point, reduce_to_net
from softseg.design.tuning.loop import sampled_plant
from softseg.plant_fmu import Parameters, segment_math
from softseg.realtime.gains import Gains

__all__ = ["SMCRelay", "smc_relay", "BiasedRelay", "ChatterPrediction", "describing_function_chatter",
           "sampled_relay_chatter", "first_harmonic"]


@dataclass(frozen=True)
class SMCRelay:
    """The SMC at an operating point as a relay and a linear part (:func:`smc_relay`).

    Attributes
    ----------
    op : OperatingPoint
        The true plant's equilibrium (u0 = ``op.u0``).
    plant : control.StateSpace
        Three-state continuous plant u -> theta.
    rate_hz, latency_s, velocity_cutoff_hz : float
    lambda_s : float
    eta : float
        Switching gain at the operating point at rest [rad/s^2] (eq 14, corrected bound).
    b0 : float
        Nominal input gain alpha0 / m(theta0).
    switch_psi : float
        eta / b0, the relay amplitude before the pressure limits [psi].
    u_lin0 : float
        Nominal equivalent control at the operating point [psi].
    g_theta, g_w : float
        Linearised equivalent control, ``u_lin = u_lin0 + g_theta dtheta_m + g_w w``.
    u_min, u_max : float
        The allocation's reachable range [psi].
    regime : str
        ``"clipped"``, ``"unclipped"`` or ``"mixed"`` (module docstring).
    """

    op: OperatingPoint
    plant: object = field(repr=False)
    rate_hz: float
    latency_s: float
    velocity_cutoff_hz: float
    lambda_s: float
    eta: float
    b0: float
    switch_psi: float
    u_lin0: float
    g_theta: float
    g_w: float
    u_min: float
    u_max: float
    regime: str

    @property
    def T(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def levels(self) -> tuple[float, float]:
        """(low, high) relay outputs [psi]: the pressure limits when clipped, u_lin0 -+ eta/b0 otherwise."""
        return (max(self.u_lin0 - self.switch_psi, self.u_min), min(self.u_lin0 + self.switch_psi, self.u_max))

    @property
    def linear_part_active(self) -> bool:
        """Whether u_lin reaches the plant (not drowned in the clipping)."""
        return self.regime == "unclipped"


def smc_relay(theta0: float, plant: Parameters | PlantOverride | None = None, *, nominal: Parameters | None = None,
              gains: Gains | None = None, sensor: Sensor | None = None, rate_hz: float | None = None) -> SMCRelay:
    """The SMC holding ``theta0`` [rad] on the true ``plant`` as a relay with a linear part.

    Parameters
    ----------
    theta0 : float
    plant : Parameters or PlantOverride, optional
        True plant (default nominal).
    nominal : Parameters, optional
        The controller's model.
    gains : Gains, optional
        ``[smc]``, ``[bounds]`` and ``[sensing]`` are used.
    sensor : Sensor, optional
        Latency (default OPTITRACK, 5 ms).
    rate_hz : float, optional
        Default ``gains.controller_rate_hz``.

    Returns
    -------
    SMCRelay
    """
    nominal = nominal or Parameters()
    gains = gains or Gains()
    sensor = sensor or OPTITRACK
    if plant is None:
        true = nominal
    elif isinstance(plant, PlantOverride):
        true = nominal.replace(**plant.as_dict())
    else:
        true = plant
    op = operating_point(theta0, true, p_pre_psi=gains.sensing.p_pre_psi)
    P = reduce_to_net(linearize_numpy(op), op)
    g, bnd = gains.smc, gains.bounds
    step = 1e-6

    def fb(th, om):
        return segment_math.drift_and_gain(th, om, nominal)

    f0, b0 = fb(theta0, 0.0)
    (fp, bp), (fm, bm) = fb(theta0 + step, 0.0), fb(theta0 - step, 0.0)
    f_theta, b_theta = (fp - fm) / (2 * step), (bp - bm) / (2 * step)
    f_w = (fb(theta0, step)[0] - fb(theta0, -step)[0]) / (2 * step)
    alpha_m = bnd.delta_alpha / nominal.alpha
    m0 = nominal.alpha / b0
    eta = (alpha_m * abs(f0) + (bnd.delta_k * abs(theta0) + bnd.tau_m_nm) / m0 + g.epsilon) / (1.0 - alpha_m)
    u_lin0 = -f0 / b0
    alloc = op.allocator()
    H = eta / b0
    if u_lin0 + H >= alloc.u_max and u_lin0 - H <= alloc.u_min:
        regime = "clipped"
    elif u_lin0 + H < alloc.u_max and u_lin0 - H > alloc.u_min:
        regime = "unclipped"
    else:
        regime = "mixed"
    return SMCRelay(op, P, rate_hz or gains.controller_rate_hz, sensor.latency_s, gains.sensing.velocity_cutoff_hz,
                    g.lambda_s, eta, b0, H, u_lin0, -f_theta / b0 - u_lin0 * b_theta / b0, -(f_w + g.lambda_s) / b0,
                    alloc.u_min, alloc.u_max, regime)


def _relay_linear_part(relay: SMCRelay, omega: np.ndarray):
    """(G_sigma, G_theta): relay output -> sigma (as the controller samples it) and -> true theta."""
    T, lam = relay.T, relay.lambda_s
    a = math.exp(-2 * math.pi * relay.velocity_cutoff_hz * T)
    jw = 1j * omega
    zi = np.exp(-jw * T)
    D = (1 - a) / T * (1 - zi) / (1 - a * zi)
    zoh = (1 - zi) / (jw * T)
    P = np.asarray(relay.plant.frequency_response(omega).complex).reshape(-1)
    Pm = np.exp(-jw * relay.latency_s) * zoh * P
    loop = 1.0 - (relay.g_theta + relay.g_w * D) * Pm if relay.linear_part_active else 1.0
    return (lam + D) * Pm / loop, zoh * P / loop


class BiasedRelay:
    """Describing function of the relay ``c - h sign(sigma)`` whose mean must hold the arm.

    With sigma = sigma_b + A sin(wt) and beta = sigma_b / A, the relay's mean is
    ``c - (2h/pi) asin(beta)`` and its first harmonic ``(4h/(pi A)) sqrt(1 - beta^2)``.
    The mean drives the DC loop: ``sigma_b / lambda = kappa (c - (2h/pi) asin(beta))``
    (kappa the DC gain from the relay's mean to theta, c the relay's centre
    relative to the equilibrium actuation), which fixes beta for each A.

    Parameters
    ----------
    h : float
        Half the distance between the relay levels [psi].
    c : float
        Relay centre minus the equilibrium actuation u0 [psi].
    kappa : float
        DC gain [rad/psi].
    lambda_s : float
        Sliding-surface slope [1/s].

    Notes
    -----
    Duck-types :class:`control.DescribingFunctionNonlinearity` (a call, ``_isstatic`` and an
    analytic ``describing_function``), so that this module imports python-control lazily.

    Examples
    --------
    >>> F = BiasedRelay(25.0, -7.18, 0.04, 4.0)
    >>> beta = F.bias(0.06)
    >>> bool(-1 < beta < 0)
    True
    """

    def __init__(self, h: float, c: float, kappa: float, lambda_s: float):
        self.h, self.c, self.kappa, self.lambda_s = float(h), float(c), float(kappa), float(lambda_s)

    def __call__(self, x):
        """The relay h sign(x), to be used in negative feedback (the loop's minus sign)."""
        return self.h * math.copysign(1.0, x) if x != 0 else 0.0

    def _isstatic(self):
        return True

    def bias(self, A: float) -> float:
        """beta(A) from the DC balance (clipped to (-1, 1) when no balance exists)."""
        from scipy.optimize import brentq

        h, c, k, lam = self.h, self.c, self.kappa, self.lambda_s

        def f(beta):
            return beta * A / lam - k * (c - 2 * h / math.pi * math.asin(beta))

        lo, hi = -1.0 + 1e-12, 1.0 - 1e-12
        if f(lo) >= 0:
            return lo
        if f(hi) <= 0:
            return hi
        return brentq(f, lo, hi, xtol=1e-14)

    def describing_function(self, A):
        """First-harmonic gain (real, >= 0) at sigma amplitude A (for negative feedback, -h sign)."""
        A = float(A)
        if A <= 0:
            return math.inf
        beta = self.bias(A)
        return 4 * self.h / (math.pi * A) * math.sqrt(max(0.0, 1 - beta * beta))


class _Scaled:
    """A describing-function nonlinearity times a constant (see describing_function_chatter)."""

    def __init__(self, F, k):
        self.F, self.k = F, k

    def __call__(self, x):
        return self.k * self.F(x)

    def _isstatic(self):
        return True

    def describing_function(self, A):
        return self.k * self.F.describing_function(A)


@dataclass
class ChatterPrediction:
    """A predicted SMC chatter (:func:`describing_function_chatter`, :func:`sampled_relay_chatter`).

    Attributes
    ----------
    method : str
        ``"describing_function"`` or ``"sampled_relay"``.
    amplitude_deg : float or None
        The chatter amplitude of theta [deg]: the first harmonic (describing
        function) or half the 1-99 % range (sampled relay, mean over the noise seeds).
    frequency_hz : float or None
    first_harmonic_deg : float or None
        First-harmonic amplitude of theta [deg].
    offset_deg : float or None
        Mean theta minus theta0 [deg] (the relay's bias).
    sigma_amplitude : float or None
        Amplitude of sigma's oscillation [rad/s] (describing function).
    beta : float or None
        sigma_b / A.
    relay : SMCRelay
    details : dict
        ``"response"`` (DescribingFunctionResponse), ``"omega"``, ``"G"``
        (describing function); ``"t"``, ``"theta_deg"``, ``"u"``,
        ``"noise_free"``, ``"amplitudes"`` (sampled relay).
    """

    method: str
    amplitude_deg: float | None
    frequency_hz: float | None
    first_harmonic_deg: float | None
    offset_deg: float | None
    sigma_amplitude: float | None
    beta: float | None
    relay: SMCRelay = field(repr=False)
    details: dict = field(default_factory=dict, repr=False)

    def plot(self, ax=None):
        """Describing function: Nyquist of the linear part with -1/N(A) and the limit cycle.
        Sampled relay: theta(t) and the applied u over 0.5 s.  Returns the axes."""
        import matplotlib.pyplot as plt

        if self.method == "describing_function":
            if ax is None:
                _, ax = plt.subplots(figsize=(6, 5))
            G = self.details["G"]
            ax.plot(G.real, G.imag, label="linear part G(jw): u -> sigma")
            A = np.logspace(-4, 1, 200)
            F = self.details["nonlinearity"]
            N = np.array([F.describing_function(a) for a in A])
            ax.plot(-1 / N, np.zeros_like(N), "r", lw=2, label="-1/N(A)")
            if self.sigma_amplitude is not None:
                x = -1 / F.describing_function(self.sigma_amplitude)
                ax.plot([x], [0.0], "ko")
                ax.annotate(f"{self.frequency_hz:.1f} Hz, {self.first_harmonic_deg:.3f} deg", (x, 0.0),
                            textcoords="offset points", xytext=(5, 8), fontsize=8)
            ax.set_xlabel("Re")
            ax.set_ylabel("Im")
            ax.set_title("SMC chatter: describing function")
            ax.legend(fontsize=8)
            lim = 4 * abs(self.details["G_cross"])
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            return ax
        if ax is None:
            _, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
        t, th, u = self.details["t"], self.details["theta_deg"], self.details["u"]
        sel = t < t[0] + 0.5
        ax[0].plot(t[sel], th[sel], ".-")
        ax[0].set_ylabel("theta - theta0 [deg]")
        ax[1].step(t[sel], u[sel], where="post")
        ax[1].set_ylabel("u applied [psi]")
        ax[1].set_xlabel("t [s]")
        ax[0].set_title(f"SMC chatter, sampled relay: {self.amplitude_deg:.3f} deg at {self.frequency_hz:.2f} Hz")
        return ax


def describing_function_chatter(theta0: float, plant=None, *, nominal: Parameters | None = None,
                                gains: Gains | None = None, sensor: Sensor | None = None,
                                rate_hz: float | None = None, omega=None) -> ChatterPrediction:
    """The SMC limit cycle at ``theta0`` [rad] by the describing function of the biased relay.

    Parameters
    ----------
    theta0 : float
    plant, nominal, gains, sensor, rate_hz
        As in :func:`smc_relay`.
    omega : array_like, optional
        Frequency grid [rad/s] of the linear part (default 0.5 rad/s up to
        just below the Nyquist frequency, 4000 points).

    Returns
    -------
    ChatterPrediction
        With ``amplitude_deg = first_harmonic_deg`` (theta's first harmonic);
        all None if the linear part never reaches -180 degrees (no limit cycle).
    """
    import warnings

    import control

    relay = smc_relay(theta0, plant, nominal=nominal, gains=gains, sensor=sensor, rate_hz=rate_hz)
    if omega is None:
        omega = np.logspace(math.log10(0.5), math.log10(0.999 * math.pi * relay.rate_hz), 4000)
    omega = np.asarray(omega, dtype=float)
    G, Gth = _relay_linear_part(relay, omega)
    lo, hi = relay.levels
    h, c = 0.5 * (hi - lo), 0.5 * (hi + lo) - relay.op.u0
    dc = float(relay.plant.dcgain())
    kappa = dc / (1 - relay.g_theta * dc) if relay.linear_part_active else dc
    F = BiasedRelay(h, c, kappa, relay.lambda_s)
    Hfrd = control.frd(G, omega, smooth=True)
    # python-control finds the intersections with an absolute threshold (1e-8) on the segments'
    # cross product: scale the linear part to |G| ~ 1 near the negative real axis, and N by the inverse
    # (G N, hence the limit cycle, is unchanged)
    left = np.abs(G[G.real < 0])
    scale = 1.0 / float(np.min(left)) if left.size else 1.0
    Fs = _Scaled(F, 1.0 / scale)
    amps = np.logspace(-5, 1, 61)
    coarse = omega[:: max(1, len(omega) // 800)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        resp = control.describing_function_response(control.frd(G * scale, omega, smooth=True), Fs, amps, coarse,
                                                    warn_nyquist=False)
    found = [(a, w) for a, w in resp.intersections if omega[0] <= w <= omega[-1] and a > 0]
    details = {"response": resp, "omega": omega, "G": G, "nonlinearity": F, "G_cross": 1.0}
    if not found:
        return ChatterPrediction("describing_function", None, None, None, None, None, None, relay, details)
    # a relay loop's limit cycle: the lowest-frequency crossing of the negative real axis
    A, w = min(found, key=lambda aw: aw[1])
    A, w = _polish(Hfrd, F, A, w, omega)
    beta = F.bias(A)
    first = 4 * h / math.pi * math.sqrt(max(0.0, 1 - beta * beta))
    gth = complex(np.interp(w, omega, Gth.real) + 1j * np.interp(w, omega, Gth.imag))
    details["G_cross"] = complex(Hfrd(1j * w))
    amp = math.degrees(first * abs(gth))
    return ChatterPrediction("describing_function", amp, w / (2 * math.pi), amp,
                             math.degrees(beta * A / relay.lambda_s), A, beta, relay, details)


def _polish(H, F, A, w, omega):
    """Refine the intersection: Im H(jw) = 0 near w, then 1 = N(A) |H(jw)|."""
    from scipy.optimize import brentq

    def im(x):
        return complex(H(1j * x)).imag

    i = int(np.searchsorted(omega, w))
    lo, hi = omega[max(i - 3, 0)], omega[min(i + 3, len(omega) - 1)]
    if im(lo) * im(hi) < 0:
        w = brentq(im, lo, hi, xtol=1e-10)
    g = abs(complex(H(1j * w)))

    def balance(a):
        return math.log(F.describing_function(a) * g)

    a_lo, a_hi = A / 10, A * 10
    if balance(a_lo) * balance(a_hi) < 0:
        A = brentq(balance, a_lo, a_hi, xtol=1e-14)
    return A, w


def first_harmonic(t, x, frequency_hz: float) -> float:
    """Amplitude of the sinusoid at ``frequency_hz`` fitted (least squares, with a mean) to x(t)."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    w = 2 * math.pi * frequency_hz
    M = np.column_stack([np.ones_like(t), np.cos(w * t), np.sin(w * t)])
    coef, *_ = np.linalg.lstsq(M, x, rcond=None)
    return float(math.hypot(coef[1], coef[2]))


def _simulate(relay: SMCRelay, n_steps: int, noise_rad: np.ndarray):
    """Run the sampled relay loop from the equilibrium; noise_rad shape (n_steps, S).  Returns theta, u (n_steps, S)."""
    Pd = sampled_plant(relay.plant, relay.rate_hz, relay.latency_s)
    A, B = np.asarray(Pd.A), np.asarray(Pd.B)[:, 0]
    Cm, Cy = np.asarray(Pd.C)[0], np.asarray(Pd.C)[1]
    S = noise_rad.shape[1]
    T, lam = relay.T, relay.lambda_s
    a = math.exp(-2 * math.pi * relay.velocity_cutoff_hz * T)
    cv = (1 - a) / T
    x = np.zeros((A.shape[0], S))
    x[0] = 1e-3  # a kick off the equilibrium (where sign(0) = 0 would hold the relay still)
    w = np.zeros(S)
    prev = None
    u0, H = relay.op.u0, relay.switch_psi
    th = np.empty((n_steps, S))
    us = np.empty((n_steps, S))
    for k in range(n_steps):
        m = Cm @ x + noise_rad[k]
        if prev is not None:
            w = a * w + cv * (m - prev)
        prev = m
        sigma = w + lam * m
        u = np.clip(relay.u_lin0 + relay.g_theta * m + relay.g_w * w - H * np.sign(sigma), relay.u_min, relay.u_max)
        th[k] = Cy @ x
        us[k] = u
        x = A @ x + np.outer(B, u - u0)
    return th, us


def sampled_relay_chatter(theta0: float, plant=None, *, nominal: Parameters | None = None,
                          gains: Gains | None = None, sensor: Sensor | None = None, rate_hz: float | None = None,
                          window_s: float = 15.0, settle_s: float = 2.0, seeds=(0, 1, 2)) -> ChatterPrediction:
    """The SMC chatter at ``theta0`` [rad]: the relay on the samples of the exactly discretised linear loop.

    The relay is the SMC's, ``clip(u_lin - (eta/b) sign(sigma), u_min, u_max)``, with u_lin
    linearised and eta at the operating point; the loop is the zero-order-hold
    discretisation with the fractional latency (:func:`softseg.design.tuning.loop.sampled_plant`)
    and the rig's rate estimator.  Started at the equilibrium, run ``settle_s``,
    then measured over ``window_s`` with the metric of
    :func:`softseg.design.simulation.metrics.compute_metrics`.

    Parameters
    ----------
    theta0 : float
    plant, nominal, gains, sensor, rate_hz
        As in :func:`smc_relay`; the sensor's noise (deg, white, on theta) is
        applied when > 0.
    window_s, settle_s : float
        The co-simulation's chatter window is the 15 s hold of the built-in scenarios.
    seeds : sequence of int
        Noise realisations (the amplitude is their mean); unused without noise.

    Returns
    -------
    ChatterPrediction
        ``amplitude_deg``: half the 1-99 % range of theta (noise included);
        ``frequency_hz``: the dominant frequency of the noise-free cycle
        (noise spreads the spectrum and can move the peak to the wander);
        ``first_harmonic_deg`` and ``offset_deg`` of the noise-free cycle.

    Examples
    --------
    >>> import math
    >>> p = sampled_relay_chatter(math.radians(15.0), sensor=Sensor(0.005, 0.0))
    >>> bool(10.0 < p.frequency_hz < 12.0)
    True
    """

    relay = smc_relay(theta0, plant, nominal=nominal, gains=gains, sensor=sensor, rate_hz=rate_hz)
    noise_deg = (sensor or OPTITRACK).noise_deg
    T = relay.T
    n = int(round((settle_s + window_s) / T))
    k0 = int(round(settle_s / T))
    seeds = tuple(seeds) if noise_deg > 0 else ()
    noise = np.zeros((n, 1 + len(seeds)))
    for j, s in enumerate(seeds):
        noise[:, 1 + j] = np.random.default_rng(s).standard_normal(n) * math.radians(noise_deg)
    th, us = _simulate(relay, n, noise)
    t = np.arange(n) * T
    th_deg = np.degrees(th)
    window = (t[k0], t[-1])
    clean = measure_chatter(t, th_deg[:, 0], window)
    amps = [measure_chatter(t, th_deg[:, j], window)["amplitude_deg"] for j in range(th.shape[1])]
    amplitude = float(np.mean(amps[1:])) if seeds else amps[0]
    f = clean["frequency_hz"]
    first = first_harmonic(t[k0:], th_deg[k0:, 0], f) if f else None
    details = {"t": t[k0:], "theta_deg": th_deg[k0:, 0], "u": us[k0:, 0], "noise_free": clean,
               "amplitudes": amps}
    return ChatterPrediction("sampled_relay", amplitude, f, first, float(np.mean(th_deg[k0:, 0])), None, None, relay,
                             details)
