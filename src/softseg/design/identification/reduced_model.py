"""The reduced model of the identification: d theta' = alpha u - k theta - g(theta), trapezoidal.

The full model (eq 7) is stiff while the identification's excitation is slow,
so the fit uses the first-order model above (the reasoning and its error
against the FMU: docs/design.md, "Model fitted").  It lives in its own
module because the excitation plan's coverage
(:func:`softseg.design.identification.coverage.plan_coverage`) simulates it too: both
import it from here, and neither imports the other back.
"""

from __future__ import annotations

import math

import numpy as np

from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters, segment_math, segment_numpy

__all__ = ["ReducedModel", "simulate_reduced", "uniform_grid"]


class ReducedModel:
    """d theta' = alpha u - k theta - g(theta), trapezoidal on a uniform grid, for one trial.

    ``solve`` returns theta at every sample and, on request, its exact
    derivatives with respect to (log k, log d, log alpha, theta0).
    """

    def __init__(self, h: float, u: np.ndarray, P: Parameters, eps: float = 1e-6):
        self.h, self.u, self.P, self.eps = float(h), np.asarray(u, dtype=float), P, eps
        self.n = len(self.u)
        self.ubar = 0.5 * (self.u[1:] + self.u[:-1])
        self._warm: np.ndarray | None = None
        self.newton_iterations = 0
        self.fallbacks = 0

    def _g(self, th: np.ndarray):
        n, e = th.size, self.eps
        g = segment_numpy.gravity(np.concatenate([th, th + e, th - e]), self.P)
        return g[:n], (g[n:2 * n] - g[2 * n:]) / (2 * e)

    def _matrix(self, k, d, gp):
        ab = np.empty((2, self.n - 1))
        ab[0] = d / self.h + 0.5 * (k + gp[1:])
        ab[1, :-1] = -d / self.h + 0.5 * (k + gp[1:-1])
        ab[1, -1] = 0.0
        return ab

    def _newton(self, k, d, alpha, theta0, tol, max_iter):
        from scipy.linalg import LinAlgError, solve_banded

        h, n = self.h, self.n
        th = np.full(n, float(theta0)) if self._warm is None else self._warm.copy()
        th[0] = theta0
        au = alpha * self.ubar
        for _ in range(max_iter):
            g, gp = self._g(th)
            r = d * np.diff(th) / h + 0.5 * (k * (th[1:] + th[:-1]) + g[1:] + g[:-1]) - au
            try:
                step = solve_banded((1, 0), self._matrix(k, d, gp), -r, check_finite=False)
            except (LinAlgError, ValueError):
                return None
            self.newton_iterations += 1
            if not np.all(np.isfinite(step)):
                return None
            th[1:] += step
            if np.max(np.abs(th)) > 4.0 * math.pi:
                return None
            if np.max(np.abs(step)) < tol:
                return th
        return None

    def solve(self, k: float, d: float, alpha: float, theta0: float, jacobian: bool = False,
              tol: float = 1e-12, max_iter: int = 40):
        """theta at every sample (and the Jacobian), or None when the bend leaves |theta| <= pi."""
        from scipy.linalg import solve_banded

        h, n = self.h, self.n
        with np.errstate(all="ignore"):
            th = self._newton(k, d, alpha, theta0, tol, max_iter)
            if th is None:
                self.fallbacks += 1
                th = self._sequential(k, d, alpha, theta0)
        if th is None or not np.all(np.isfinite(th)) or np.max(np.abs(th)) > math.pi:
            return None
        self._warm = th.copy()
        if not jacobian:
            return th
        _, gp = self._g(th)
        ab = self._matrix(k, d, gp)
        rhs = np.empty((n - 1, 4))
        rhs[:, 0] = -0.5 * (th[1:] + th[:-1]) * k          # -dR/dlog k
        rhs[:, 1] = -np.diff(th) / h * d                    # -dR/dlog d
        rhs[:, 2] = self.ubar * alpha                       # -dR/dlog alpha
        rhs[:, 3] = 0.0
        rhs[0, 3] = d / h - 0.5 * (k + gp[0])               # -dR_0/dtheta_0
        sens = solve_banded((1, 0), ab, rhs, check_finite=False)
        jac = np.empty((n, 4))
        jac[0] = (0.0, 0.0, 0.0, 1.0)
        jac[1:] = sens
        return th, jac

    def _sequential(self, k, d, alpha, theta0):
        """Sample by sample (safeguarded scalar Newton), the fallback of the global Newton; None past |theta| = pi."""
        h, P, grav = self.h, self.P, segment_math.gravity
        th = np.empty(self.n)
        x = th[0] = float(theta0)
        gx = grav(x, P)
        for i in range(self.n - 1):
            c = d * x / h - 0.5 * (k * x + gx) + alpha * self.ubar[i]

            def res(y, c=c):
                return d * y / h + 0.5 * (k * y + grav(y, P)) - c

            lo, hi = x - 0.05, x + 0.05
            while res(lo) > 0 and lo > -2 * math.pi:
                lo -= 2 * (hi - lo)
            while res(hi) < 0 and hi < 2 * math.pi:
                hi += 2 * (hi - lo)
            y = x
            for _ in range(100):
                ry = res(y)
                if ry > 0:
                    hi = min(hi, y)
                else:
                    lo = max(lo, y)
                e = 1e-7
                dr = (res(y + e) - res(y - e)) / (2 * e)
                y_new = y - ry / dr if dr > 0 else 0.5 * (lo + hi)
                if not lo < y_new < hi:
                    y_new = 0.5 * (lo + hi)
                if abs(y_new - y) < 1e-14 or hi - lo < 1e-14:
                    y = y_new
                    break
                y = y_new
            if not abs(y) <= math.pi:
                return None
            x = th[i + 1] = y
            gx = grav(x, P)
        return th


def uniform_grid(t: np.ndarray, *arrays: np.ndarray):
    """The data on the uniform grid t0 + i h, h = (t_end - t0)/(n - 1) (linear interpolation if jittered)."""
    n = len(t)
    h = (t[-1] - t[0]) / (n - 1)
    grid = t[0] + h * np.arange(n)
    if np.max(np.abs(t - grid)) <= 1e-6 * h:
        return h, grid, arrays, False
    return h, grid, tuple(np.column_stack([np.interp(grid, t, a[:, j]) for j in range(a.shape[1])]) if a.ndim == 2
                          else np.interp(grid, t, a) for a in arrays), True


def simulate_reduced(t_s, p_psi, params: Parameters | None = None, theta0_rad: float = 0.0) -> np.ndarray:
    """The bend of the reduced model driven by chamber pressures.

    Solves d theta' = alpha R(psi) p - k theta - g(theta) with the trapezoidal
    rule on the grid ``t_s`` (uniform; jittered grids are interpolated onto
    a uniform one), p linear between samples.

    Parameters
    ----------
    t_s : array_like
        Sample times [s].
    p_psi : array_like, shape (n, 3)
        Chamber pressures at those times [psi].
    params : Parameters, optional
        k, d, alpha and the geometry (default ``Parameters()``).
    theta0_rad : float, optional
        Bend at the first sample [rad].

    Returns
    -------
    ndarray
        theta [rad] at the (uniform) sample times.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0.0, 10.0, 1001)
    >>> p = np.tile([1.0, 1.0, 6.0], (t.size, 1))   # u = 5 psi from t = 0
    >>> theta = simulate_reduced(t, p)
    >>> from softseg.plant_fmu import Parameters, static_theta
    >>> bool(abs(theta[-1] - static_theta((1.0, 1.0, 6.0), Parameters())) < 1e-3)
    True
    """
    P = params if params is not None else Parameters()
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(p_psi, dtype=float)
    if t.ndim != 1 or p.shape != (t.size, 3) or t.size < 2:
        raise SoftsegError(f"simulate_reduced: need t_s of shape (n,) and p_psi of shape (n, 3), got {t.shape} "
                           f"and {p.shape}")
    if not np.all(np.diff(t) > 0):
        raise SoftsegError("simulate_reduced: t_s must increase")
    h, _, (p,), _ = uniform_grid(t, p)
    return ReducedModel(h, p @ np.array(segment_math.actuation_row(P)), P).solve(P.k, P.d, P.alpha, theta0_rad)
