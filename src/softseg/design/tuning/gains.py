"""Gain selection for SMCNDO / SMCWNDOS with margins over the uncertainty box (`softseg design`).

Why one module of this size: the tuning rule (the candidate search, its corner checks and the SMCWNDOS
thresholds) and the one result object it returns; the loop itself is :mod:`softseg.design.tuning.loop`.

:func:`design_gains` searches the candidates (lambda, K = k_sf + eta/mu, k_w) whose sampled loop meets the
:class:`Spec` at every corner of the box and operating point, keeps, widest nominal crossover first, the first
that passes the nonlinear verification, and sets the SMCWNDOS thresholds from free-motion co-simulations at the
corners.  The spec, the rule, the thresholds and the exit status: docs/design.md, "Gain selection".

Examples
--------
>>> from softseg.design.tuning.gains import design_gains, Spec
>>> result = design_gains(Spec())            # doctest: +SKIP
>>> print(result.table())                    # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softseg.design.plotting import plot_margins, to_frame
from softseg.design.simulation.cosim import CoSimulation
from softseg.design.simulation.metrics import SPEED_EDGES_DEG_S, speed_bin_key
from softseg.design.simulation.scenario import load_scenario
from softseg.design.sweep.envelope import DEFAULT
from softseg.design.sweep.envelope_run import local_client, run_envelope
from softseg.design.tuning.box import Box, draft_box
from softseg.design.tuning.loop import controller_coefficients, linear_loop, loop_margins, uncertainty_corners
from softseg.design.tuning.verify import Criteria, command_noise, lab_fabric_plant, verify_gains
from softseg.errors import SoftsegError
from softseg.files import file_sha256, read_toml, toml_value, write_atomic
from softseg.plant_fmu import Parameters, segment_math
from softseg.ranges import MAX_SPEC_ANGLES, MAX_SPEC_SAMPLES, MAX_SPEC_VERIFIED, SEED, Range, check_work, show
from softseg.realtime.gains import RANGES, Bounds, Gains, ModeGains, NDOGains, check_gains, gains_hash

__all__ = ["Spec", "load_spec", "DesignInfeasibleError", "DesignResult", "design_gains", "write_controller",
           "eta_bound_along", "free_motion_thresholds", "RELAX", "E_TH_FLOOR_DEG", "TH1_FLOOR_NM"]

# candidate grid: K = k_sf + eta/mu [1/s], lambda [1/s], k_w [1/s]; eta/mu : k_sf = 2 : 1 as the hand-tuned set
# wide enough that the answer lies inside (docs/design.md): the command noise bounds K from above, the
# margins and the detection delay from below; the chosen point is reported when it sits on an edge
K_GRID = tuple(float(k) for k in np.round(np.geomspace(100.0, 12000.0, 13), 0))
LAMBDA_GRID = (0.5, 1.0, 2.0, 4.0, 8.0)
KW_GRID = (1.0, 2.0, 4.0, 8.0, 15.0, 30.0)
MU = 0.05  # boundary layer [rad/s]: about 10x the rate noise of 0.03 deg at 120 Hz through the 12 Hz filter
SPLIT = 1.0 / 3.0  # k_sf share of K
PROBE_PUSH_NM = 0.03  # Compliant push against the plate: 2.5x delta_th2 of the hand-tuned set


@dataclass(frozen=True)
class Spec:
    """What the design must meet: the linear margins at every feasible corner and operating point, and the
    co-simulated acceptance criteria over the box (docs/design.md, "Verification"; every key is a spec file
    key)."""

    phase_margin_deg: float = 45.0
    gain_margin_db: float = 6.0
    delay_margin_periods: float = 2.0
    angles_deg: tuple[float, ...] = (5.0, 10.0, 15.0)
    threshold_margin: float = 2.0  # SMCWNDOS thresholds = this x what free motion shows
    # the co-simulated acceptance criteria (softseg.design.tuning.verify.Criteria)
    free_rmse_deg: float = 0.5
    detect_s: float = 1.0
    np_ratio: float = 0.5
    presses_np: float = 0.8
    mpo_deg: float = 0.5
    recover_s: float = 10.0
    command_noise_psi: float = 0.5
    # how the verification samples the box, and how many margin-passing candidates it may co-simulate
    n_samples: int = 32
    seed: int = 0
    max_verified: int = 4

    def criteria(self):
        return Criteria(**{f.name: getattr(self, f.name) for f in dataclasses.fields(Criteria)})

    def check(self, source: str = "spec") -> None:
        """Every value within :data:`SPEC_RANGES`, the angles' count too (the work-size rule: each angle is a
        linearisation at every corner, each sample a co-simulated plant); SoftsegError naming the key."""
        for name, rng in SPEC_RANGES.items():
            if name != "angles_deg":
                rng.check(getattr(self, name), f"{source}: {name}")
        check_work(len(self.angles_deg), MAX_SPEC_ANGLES, f"{source}: angles_deg", "angles",
                   "each is a linearisation at every corner of the box")
        if not self.angles_deg:
            raise SoftsegError(f"{source}: angles_deg = [] must hold at least one angle")
        for a in self.angles_deg:
            SPEC_RANGES["angles_deg"].check(a, f"{source}: angles_deg = {list(self.angles_deg)}: an angle "
                                               "(0 sits in the smooth-sign band, docs/design.md)")


#: The range of every key of a spec file (docs/rig.md, "Threat model and limits"): margins and criteria as a
#: design can meet them, the counts by the work-size rule (softseg.ranges).
SPEC_RANGES: dict[str, Range] = {
    "phase_margin_deg": Range(0.0, 90.0, "deg"), "gain_margin_db": Range(0.0, 200.0, "dB"),
    "delay_margin_periods": Range(0.0, 100.0, "periods"),
    "angles_deg": Range(0.0, 90.0, "deg", lo_open=True, hi_open=True),
    "threshold_margin": Range(0.0, 100.0), "free_rmse_deg": Range(0.0, 90.0, "deg"),
    "detect_s": Range(0.0, 3600.0, "s"),
    "np_ratio": Range(0.0, 10.0), "presses_np": Range(0.0, 10.0), "mpo_deg": Range(0.0, 90.0, "deg"),
    "recover_s": Range(0.0, 3600.0, "s"), "command_noise_psi": Range(0.0, 200.0, "psi"),
    "n_samples": Range(0, MAX_SPEC_SAMPLES, "plants", integer=True), "seed": SEED,
    "max_verified": Range(1, MAX_SPEC_VERIFIED, "candidates", integer=True),
}
__all__ += ["SPEC_RANGES"]


class DesignInfeasibleError(SoftsegError):
    """No gains meet the spec over the box: a failed check (``softseg design`` exits 1), not bad input."""


def load_spec(path: str | os.PathLike | None) -> Spec:
    """Read a spec TOML (keys of :class:`Spec`); ``None`` gives the default spec."""
    if path is None:
        return Spec()
    path = Path(path)
    data = read_toml(path, "spec")
    known = {f.name for f in dataclasses.fields(Spec)}
    for key in data:
        if key not in known:
            raise SoftsegError(f"{path}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    if "angles_deg" in data:
        if not isinstance(data["angles_deg"], list) or not all(
                isinstance(a, (int, float)) and not isinstance(a, bool) for a in data["angles_deg"]):
            raise SoftsegError(f"{path}: angles_deg = {show(data['angles_deg'])} must be a list of angles [deg]")
        data["angles_deg"] = tuple(float(a) for a in data["angles_deg"])
    spec = Spec(**data)
    spec.check(str(path))
    return spec


@dataclass
class CornerCheck:
    plant: str
    theta0_deg: float
    status: str
    phase_margin_deg: float | None
    gain_margin_db: float | None
    delay_margin_s: float | None
    crossover_hz: float | None

    def shortfall(self, spec: Spec, T: float) -> tuple[str, float]:
        """The worst (margin name, normalised deficit > 0) or ("", 0) when met."""
        if self.status == "infeasible":
            return "", 0.0
        if self.status != "stable":
            return "stability (closed loop unstable)", math.inf
        gm = math.inf if self.gain_margin_db is None else self.gain_margin_db
        deficits = [
            ("phase margin", (spec.phase_margin_deg - self.phase_margin_deg) / max(spec.phase_margin_deg, 1e-9)),
            ("gain margin", (spec.gain_margin_db - gm) / max(spec.gain_margin_db, 1e-9)),
            ("delay margin", (spec.delay_margin_periods * T - self.delay_margin_s) / max(spec.delay_margin_periods * T,
                                                                                          1e-12)),
        ]
        name, worst = max(deficits, key=lambda x: x[1])
        return (name, worst) if worst > 0 else ("", 0.0)


@dataclass
class DesignResult:
    """The chosen gains, the margin table per corner, and the co-simulated verification."""

    gains: Gains
    spec: Spec
    checks: list[CornerCheck]
    free_motion: dict
    verification: list[dict] = field(default_factory=list)
    eta_check: dict = field(default_factory=dict)
    candidates_tried: int = 0
    elapsed_s: float = 0.0
    box: object = None                  # the declared box (softseg.design.tuning.box.Box)
    command_noise_psi: list = field(default_factory=list)
    grid_edges: list = field(default_factory=list)
    candidates_verified: int = 0
    verify: object = None               # softseg.design.tuning.verify.Verification, None without verification

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``table()`` is the old name)."""
        return self.table()

    def __str__(self) -> str:
        return self.to_text()

    def to_pandas(self):
        """The margins at every corner and angle as a pandas DataFrame (pandas imported here: optional)."""

        return to_frame([dataclasses.asdict(c) for c in self.checks])

    def plot(self, fig=None):
        """Phase margin at every corner against the bend, the spec's bound dashed; a matplotlib Figure."""

        return plot_margins([dataclasses.asdict(c) for c in self.checks], self.spec.phase_margin_deg, fig=fig)

    def table(self) -> str:
        lines = [f"{'plant':<20} {'deg':>4} {'status':<10} {'PM deg':>7} {'GM dB':>6} {'DM ms':>6} {'wc Hz':>6}"]
        for c in self.checks:
            def f(x, spec):
                return "-" if x is None else format(x, spec)
            dm_ms = None if c.delay_margin_s is None else 1e3 * c.delay_margin_s
            lines.append(f"{c.plant:<20} {c.theta0_deg:>4g} {c.status:<10} {f(c.phase_margin_deg, '7.1f')} "
                         f"{f(c.gain_margin_db, '6.1f')} {f(dm_ms, '6.1f')} {f(c.crossover_hz, '6.2f')}")
        return "\n".join(lines)

    @property
    def failures(self) -> list[dict]:
        """The failed criteria of the verification (``plant``, ``scenario``, ``controller``, ``criterion``,
        ``status``, ``error``), in run order; empty without verification."""
        return list(self.verify.failures) if self.verify is not None else []

    def binding(self) -> list[str]:
        """What binds when the verification failed, and what would relax it: one line per criterion (most failures
        first; the envelope's by class), then the box (empty when nothing failed)."""
        bad = self.failures
        if not bad:
            return []
        groups: dict[str, list[dict]] = {}
        for f in bad:
            key = f["criterion"] + (f" ({f['scenario'].split('/')[0]})" if f["criterion"].startswith("envelope")
                                    else "")
            groups.setdefault(key, []).append(f)
        lines = []
        for key, items in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            first = items[0]
            relax = RELAX.get(first["criterion"], "a narrower box")
            lines.append(f"binding: {key} failed at {len(items)} run(s), e.g. {first['plant']} on "
                         f"{first['scenario']}; to relax: {relax}")
        if any("detected" in f.get("error", "") or "false contact" in f.get("error", "") for f in bad):
            lines.append(f"the detector's thresholds: {self.thresholds_line()}")
        if self.box is not None:
            pct = self.box.relative_pct()
            lines.append(f"the box: {self.box.kind}, k +- {pct['k']:g} %, d +- {pct['d']:g} %, alpha +- "
                         f"{pct['alpha']:g} % ({self.box.bounds.shape}); a narrower box relaxes every criterion at "
                         "once: identify the arm on the rig (softseg identify --data; docs/design.md, 'The box')")
        return lines

    def thresholds_line(self) -> str:
        """SMCWNDOS's thresholds and what set them, one line: e_th, th1 and Delta_push as lines in the path's
        speed, and the free-motion run of the largest evidence (docs/design.md, "Thresholds")."""
        m, fm = self.gains.modes, self.free_motion or {}
        where = fm.get("evidence_case") or fm.get("evidence_anywhere_case")
        origin = (f"; the largest free-motion evidence {fm.get('max_evidence_anywhere_nm', 0.0):.3g} N.m in {where}"
                  if where else "")
        return (f"e_th = {m.e_th_deg:g} deg, th1 = {m.delta_th1_nm:g} + {m.delta_th1_nm_s_deg:g} x speed, Delta_push = "
                f"{m.delta_push_nm:g} + {m.delta_push_nm_s_deg:g} x speed [N.m; speed in deg/s], th2 = "
                f"{m.delta_th2_nm / m.delta_th1_nm:.2g} th1{origin}")

    @property
    def baseline_divergences(self) -> list[dict]:
        """The baseline runs (SMC, SMCNDO) that diverged in the verification: reported, not criteria."""
        return list(self.verify.baseline_divergences) if self.verify is not None else []

    def as_dict(self) -> dict:
        v = self.verify
        return {"spec": dataclasses.asdict(self.spec), "gains": self.gains.as_dict(),
                "box": None if self.box is None else self.box.as_dict(),
                "margins": [dataclasses.asdict(c) for c in self.checks], "free_motion": self.free_motion,
                "eta_check": self.eta_check, "verification": self.verification, "failures": self.failures,
                "baseline_divergences": self.baseline_divergences, "excluded": {} if v is None else v.excluded,
                "command_noise_psi": self.command_noise_psi,
                "grid_edges": self.grid_edges, "candidates_tried": self.candidates_tried,
                "candidates_verified": self.candidates_verified, "elapsed_s": self.elapsed_s}


#: What relaxes each criterion of the verification (the spec file's key, or what else).
RELAX = {
    "free RMSE [deg]": "spec key free_rmse_deg",
    "no false contact": "a narrower box (the thresholds cover the free motion the box's plants show)",
    "detection delay [s]": "spec key detect_s",
    "NP ratio": "spec key np_ratio",
    "MPO [deg]": "spec key mpo_deg",
    "back within 0.5 deg after removal [s]": "spec key recover_s",
    "command noise [psi RMS]": "spec key command_noise_psi",
    "no divergence": "a narrower box",
    "task done": "a narrower box",
    "envelope: task done": "a narrower envelope (envelope.toml: that class's range) or a narrower box",
}


def _ndo(K: float, lam: float, kw: float, base: NDOGains) -> NDOGains:
    return dataclasses.replace(base, lambda_s=lam, k_sf=SPLIT * K, eta=(1 - SPLIT) * K * MU, mu=MU, k_w=kw)


class _Loops:
    """The plant-side loops at every corner and angle, built once; controllers swapped per candidate."""

    def __init__(self, nominal: Parameters, bounds: Bounds, gains: Gains, spec: Spec):
        self.nominal = nominal
        self.loops = {}
        for name, plant in uncertainty_corners(nominal, bounds).items():
            for deg in spec.angles_deg:
                self.loops[name, deg] = linear_loop(math.radians(deg), plant, nominal=nominal, gains=gains,
                                                    controller="smcwndos")
        T = 1.0 / gains.controller_rate_hz
        self.omega = np.logspace(-2, math.log10(0.999 * math.pi / T), 400)
        self.exact_omega = np.logspace(-2, math.log10(0.999 * math.pi / T), 1000)
        self.order = list(self.loops)  # the corner that failed last is tried first

    def one(self, key, ndo: NDOGains, exact: bool = False) -> CornerCheck:
        """Margins of one corner: python-control's (``exact``) or the search's quick grid reading."""

        loop = self.loops[key]
        if not loop.op.feasible:
            return CornerCheck(key[0], key[1], "infeasible", None, None, None, None)
        coeffs = controller_coefficients(loop.op.theta0, loop.op.u_applied, self.nominal, ndo)
        loop = dataclasses.replace(loop, coefficients=coeffs)
        if not exact:
            return _quick_margins(key, loop, self.omega)
        m = loop_margins(loop, "discrete", omega=self.exact_omega)
        return CornerCheck(key[0], key[1], m.status, m.phase_margin_deg, m.gain_margin_db, m.delay_margin_s,
                           m.crossover_hz)

    def check(self, ndo: NDOGains, spec: Spec, T: float, stop_early: bool = True, exact: bool = False):
        results = []
        for key in list(self.order):
            c = self.one(key, ndo, exact)
            results.append(c)
            if stop_early and c.shortfall(spec, T)[1] > 0:
                self.order.remove(key)
                self.order.insert(0, key)
                break
        return results


def _quick_margins(key, loop, omega) -> CornerCheck:
    """Stability from the closed-loop poles, then GM, PM, delay margin and crossover read off a dense
    grid of the sampled loop's frequency response (numpy, batched): the search's fast estimate.
    The chosen gains are re-checked with python-control's stability_margins."""
    if not loop.is_stable("discrete"):
        return CornerCheck(key[0], key[1], "unstable", None, None, None, None)
    L = loop.loop("discrete")
    A, B, C, D = (np.asarray(M, dtype=float) for M in (L.A, L.B, L.C, L.D))
    z = np.exp(1j * omega * L.dt)
    X = np.linalg.solve(z[:, None, None] * np.eye(A.shape[0]) - A, np.broadcast_to(B, (len(z),) + B.shape))
    Ljw = (C @ X)[:, 0, 0] + D[0, 0]
    mag, ph = np.abs(Ljw), np.unwrap(np.angle(Ljw))
    pm, wc, dm = math.inf, None, math.inf
    for i in np.nonzero(np.diff(np.sign(mag - 1.0)))[0]:  # gain crossovers
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        w = omega[i] + f * (omega[i + 1] - omega[i])
        phase = ph[i] + f * (ph[i + 1] - ph[i])
        margin = math.degrees((phase + math.pi) % (2 * math.pi))
        margin = margin - 360.0 if margin > 180.0 else margin
        if abs(margin) < abs(pm):
            pm, wc = margin, w
        dm = min(dm, math.radians(margin % 360.0) / w)
    gm = math.inf
    shifted = (ph + math.pi) / (2 * math.pi)  # phase crossovers: phase = -180 deg (mod 360)
    for i in np.nonzero(np.floor(shifted[1:]) != np.floor(shifted[:-1]))[0]:
        if mag[i] < 1.0:
            gm = min(gm, 1.0 / mag[i])
    return CornerCheck(key[0], key[1], "stable", pm, 20 * math.log10(gm) if math.isfinite(gm) else None, dm,
                       None if wc is None else wc / (2 * math.pi))


def eta_bound_along(reference, nominal: Parameters, bounds: Bounds, duration_s: float,
                    tau_m_nm: float, epsilon: float = 0.0, n: int = 2000) -> np.ndarray:
    """The corrected eq 14 bound on eta along a reference, with the state on the reference (e = 0, so
    lambda drops out) [rad/s^2]."""
    t = np.linspace(0.0, duration_s, n)
    out = np.empty(n)
    alpha_m = bounds.delta_alpha / nominal.alpha
    for i, ti in enumerate(t):
        th_deg, thd_deg, thdd_deg = reference.at(float(ti))
        th, thd, thdd = math.radians(th_deg), math.radians(thd_deg), math.radians(thdd_deg)
        f, b = segment_math.drift_and_gain(th, thd, nominal)
        m = nominal.alpha / b
        out[i] = (alpha_m * abs(-thdd + f) + (bounds.delta_k * abs(th) + bounds.delta_d * abs(thd) + tau_m_nm) / m
                  + epsilon) / (1.0 - alpha_m)
    return out


#: The floors of the thresholds: e_th 8x the largest motion-capture noise considered (0.03 deg); Delta_th1 what
#: the hand-tuned set's probe push (0.03 N.m) leaves room for.
E_TH_FLOOR_DEG = 8 * 0.03
TH1_FLOOR_NM = 0.02


def free_motion_thresholds(gains: Gains, box, spec: Spec, sim, fabric=None, *, envelope=None, client=None,
                           workers: int | None = 0) -> tuple[ModeGains, dict]:
    """SMCWNDOS thresholds from free motion, with the machine that runs on the rig and its switch off.

    SMCWNDOS runs with Delta_th1 and Delta_push at the top of their range (it never leaves Normal; its mismatch
    model learns exactly as deployed, on the path only), so its trace has the evidence it would have compared:

    * e_th = ``threshold_margin`` x the nominal plant's tracking error in the draft's ``free`` (at least
      :data:`E_TH_FLOOR_DEG`);
    * th1(s) = Delta_th1 + delta_th1_nm_s_deg x s, a line in the path's remembered speed s, ``threshold_margin``
      x above the largest evidence seen while the error was above e_th (where a switch can fire) in every speed
      bin of :data:`~softseg.design.simulation.metrics.SPEED_EDGES_DEG_S`
      at the bin's slow end, over the envelope's cases
      without a plate on the nominal, the lab fabric and the box's corners; Delta_th1 at least
      :data:`TH1_FLOOR_NM`, the slope the least that does it; th2 = 0.4 th1;
    * Delta_push(s) likewise from the largest evidence seen anywhere in those runs (at least 2 th1 at every
      speed): the evidence that is a contact whatever the error.

    Fast motion shows evidence slow motion does not (the regulators' slew and lag, the arm's inertia): one
    constant threshold is set by the fastest ramp and misses a slow push into foam; the line keeps the slow
    thresholds as low as slow motion allows.

    Runs that do not do their task with the switch off (the loop itself fails there) are left out and listed;
    the envelope's verification judges them.  docs/design.md, "Thresholds".
    """
    off = dataclasses.replace(gains, modes=dataclasses.replace(
        gains.modes, delta_th1_nm=RANGES[("modes", "delta_th1_nm")][1],
        delta_push_nm=RANGES[("modes", "delta_push_nm")][1]))
    nominal = box.nominal
    res = sim.run("smcwndos", load_scenario("free"), off, nominal=nominal)
    if res.status != "ok":
        raise DesignInfeasibleError(f"the nominal plant does not do the draft's free experiment with these gains "
                                    f"and the switch off ({res.reason}): no thresholds can be set")
    tr = res.trace
    settled = tr["t_s"] > 1.0
    nominal_e = float(np.max(np.abs(tr["theta_meas_deg"] - tr["theta_ref_deg"])[settled]))
    e_th = round(max(spec.threshold_margin * nominal_e, E_TH_FLOOR_DEG), 4)
    off = dataclasses.replace(off, modes=dataclasses.replace(off.modes, e_th_deg=e_th))
    free_env = envelope or DEFAULT
    run = run_envelope(off, box, free_env, fabric=fabric if fabric is not None else False, client=client,
                       workers=workers if client is None else None, sim=sim if client is None else None,
                       free_only=True, fmu=sim.fmu_path)
    used = [r for r in run.records if r["status"] == "ok"]
    left_out = [f"{r['case']} at {r['id']}: {r['status']}: {r.get('error')}" for r in run.records
                if r["status"] not in ("ok", "infeasible")]

    def worst(key):
        best = max(used, key=lambda r: r["metrics"][key], default=None)
        return (0.0, None) if best is None else (max(best["metrics"][key], 0.0), f"{best['case']} at {best['id']}")

    off_path, off_where = worst("evidence_off_path_max_nm")
    anywhere, any_where = worst("evidence_max_nm")
    margin = spec.threshold_margin
    speeds = SPEED_EDGES_DEG_S
    # each speed bin's largest evidence over every run; the thresholds are lines in the path's speed that stay
    # margin x above every bin's largest at its slow end (docs/design.md, "Thresholds")
    off_bins = [max([r["metrics"][speed_bin_key("off_path_max", i)] for r in used], default=0.0)
                for i in range(len(speeds))]
    any_bins = [max([r["metrics"][speed_bin_key("max", i)] for r in used], default=0.0) for i in range(len(speeds))]
    th1 = round(max(margin * off_bins[0], TH1_FLOOR_NM), 4)
    th1_slope = round(_slope(th1, [margin * x for x in off_bins], speeds), 5)
    push = round(max(margin * any_bins[0], 2.0 * th1), 4)
    push_slope = round(max(_slope(push, [margin * x for x in any_bins], speeds), 2.0 * th1_slope), 5)
    modes = dataclasses.replace(gains.modes, e_th_deg=e_th, delta_th1_nm=th1, delta_th2_nm=round(0.4 * th1, 4),
                                delta_push_nm=push, delta_th1_nm_s_deg=th1_slope, delta_push_nm_s_deg=push_slope)
    return modes, {"nominal_error_deg": nominal_e, "max_evidence_nm": off_path, "evidence_case": off_where,
                   "max_evidence_anywhere_nm": anywhere, "evidence_anywhere_case": any_where,
                   "by_speed": {"speed_deg_s": list(speeds), "off_path_max_nm": off_bins, "max_nm": any_bins},
                   "n_runs": len(used), "left_out": left_out,
                   "cases": sorted({f"{r['klass']}/{r['case']}" for r in run.records})}


def _slope(at_rest: float, needed: list[float], speeds) -> float:
    """The least slope [N.m per deg/s] of a line from ``at_rest`` that reaches each ``needed`` value at its
    speed (0 when none is above ``at_rest``)."""
    return max([(n - at_rest) / v for n, v in zip(needed, speeds) if v > 0.0 and n > at_rest], default=0.0)


def _grid_edges(K: float, lam: float, kw: float) -> list[str]:
    out = []
    for name, v, grid in (("K", K, K_GRID), ("lambda", lam, LAMBDA_GRID), ("k_w", kw, KW_GRID)):
        if v <= min(grid) or v >= max(grid):
            out.append(f"{name} = {v:g} is at the edge of its search grid [{min(grid):g}, {max(grid):g}]")
    return out


def _dominated(cand, failed) -> bool:
    """A candidate at least as aggressive as one whose command noise failed: the noise grows with K, lambda and
    k_w (the loop's gain from the sensor to the command), so it fails too."""
    return any(all(c >= f for c, f in zip(cand, bad)) for bad in failed)


def design_gains(spec: Spec | None = None, box: Box | None = None, base: Gains | None = None, fmu=None,
                 verify: bool = True, progress=None, *,
                 workers: int | None = 0, lab_fabric=True, envelope=None) -> DesignResult:
    """Choose lambda, k_sf, eta, mu, k_w and the SMCWNDOS thresholds, verified by co-simulation over the box.

    The candidates of the grid (:data:`K_GRID` x :data:`LAMBDA_GRID` x :data:`KW_GRID`) are ranked by their
    nominal crossover, widest first; the linear margins at every corner and angle filter them; the pressure
    command's noise at the scenario's sensor noise (nominal plant) filters them again; then up to
    ``spec.max_verified`` of them are co-simulated over the box (:func:`softseg.design.tuning.verify.verify_gains`)
    and the first that meets every criterion wins.  When none does, the one with the fewest failures is
    returned with its failures (``result.failures``: ``softseg design`` exits 1 and writes nothing unless
    ``--allow-partial``).

    Parameters
    ----------
    spec : Spec, optional
        Margins and acceptance criteria (defaults: docs/design.md).
    box : softseg.design.tuning.box.Box, optional
        The declared box (:func:`softseg.design.tuning.box.load_box`; a centre and half-widths of the caller's:
        :func:`softseg.design.tuning.box.given_box`); default the draft's box around the documented plant.
    base : Gains, optional
        Gains not chosen here (SMC's epsilon, sensing, rate) are taken from it; its bounds are replaced by
        the box's, so SMC's eta (eq 14) is the draft's over the declared box.
    fmu : path, optional
        For the co-simulations.
    verify : bool
        Co-simulate over the box (False: margins and command noise only; the thresholds still come from
        free motion).
    workers : int or None
        Dask worker processes for the verification sweeps: 0 in this process (default), None one per core.
    lab_fabric : PlantOverride, True or False
        The lab-fabric plant to verify on (True: examples/lab_fabric.toml's [plant]).
    envelope : Envelope, optional
        The operating envelope the thresholds are set from (its free-motion classes) and the verification runs
        (:mod:`softseg.design.sweep.envelope`; default the built-in one).

    Raises
    ------
    DesignInfeasibleError
        When no candidate meets the margins (names the binding corner, angle and margin) or the command
        noise (names the nominal plant and the criterion).
    SoftsegError
        Bad input (spec, gains).
    """

    t0 = time.perf_counter()
    spec = spec or Spec()
    spec.check()
    box = box if box is not None else draft_box()
    nominal, bounds = box.nominal, box.bounds
    base = dataclasses.replace(base or Gains(), bounds=bounds)
    T = 1.0 / base.controller_rate_hz
    loops = _Loops(nominal, bounds, base, spec)
    fabric = lab_fabric_plant() if lab_fabric is True else (lab_fabric or None)
    say = progress or (lambda _msg: None)

    ref_key = ("nominal", spec.angles_deg[len(spec.angles_deg) // 2])
    ranked = []
    for cand in itertools.product(K_GRID, LAMBDA_GRID, KW_GRID):
        if cand[2] * T >= 2.0:
            continue
        c = loops.one(ref_key, _ndo(*cand, base.smcwndos))
        if c.status == "stable" and c.crossover_hz is not None:
            ranked.append((c.crossover_hz, cand))
    ranked.sort(reverse=True)
    nearest = [math.inf, None, None, ""]  # worst deficit, candidate, check, margin: for the infeasible message
    tried = screened = margins_ok = 0
    n_verified = None   # candidates co-simulated, when the list below is cut to the one fully verified
    noisy: list[tuple] = []
    noise_fail = None
    tried_verify: list[tuple] = []   # (n failures, order, candidate, gains, free, checks, verification, noise)
    sim = CoSimulation(fmu)
    try:
        with local_client(workers) as client:   # the verification sweeps' cluster
            for wc, cand in ranked:
                if _dominated(cand, noisy):
                    continue
                tried += 1
                ndo = _ndo(*cand, base.smcwndos)
                checks = loops.check(ndo, spec, T)
                deficits = [c.shortfall(spec, T) for c in checks]
                worst = max(range(len(checks)), key=lambda i: deficits[i][1])
                if deficits[worst][1] > 0:
                    if deficits[worst][1] < nearest[0]:
                        nearest[:] = [deficits[worst][1], cand, checks[worst], deficits[worst][0]]
                    continue
                screened += 1
                K, lam, kw = cand
                gains = dataclasses.replace(base, smcndo=dataclasses.replace(
                    ndo, observer_input=base.smcndo.observer_input), smcwndos=ndo,
                    smc=dataclasses.replace(base.smc, lambda_s=lam))
                # the command noise before python-control's margins: two short runs cost a twentieth of the
                # exact margins at every corner and angle, and most candidates the screen passes are too noisy
                noise = command_noise(dataclasses.replace(gains, smcndo=gains.smcwndos), nominal, sim,
                                      controller="smcndo")
                if max(noise) > spec.command_noise_psi:
                    noisy.append(cand)
                    if noise_fail is None or max(noise) < noise_fail[1]:
                        noise_fail = (cand, max(noise))
                    continue
                checks = loops.check(ndo, spec, T, stop_early=False, exact=True)  # python-control's margins
                failing = [c for c in checks if c.shortfall(spec, T)[1] > 0]
                if failing:
                    if nearest[1] is None:
                        nearest[:] = [0.0, cand, failing[0], failing[0].shortfall(spec, T)[0]]
                    continue
                margins_ok += 1
                say(f"candidate K = {K:g} 1/s, lambda = {lam:g} 1/s, k_w = {kw:g} 1/s (nominal crossover "
                    f"{wc:.2f} Hz): margins met at every feasible corner, command noise "
                    f"{max(noise):.3g} psi RMS")
                modes, free = free_motion_thresholds(gains, box, spec, sim, fabric, envelope=envelope, client=client,
                                                     workers=0)
                m0 = nominal.alpha / segment_math.input_gain(math.radians(spec.angles_deg[0]), nominal)
                probe_rad = PROBE_PUSH_NM / (m0 * lam * K)  # the Compliant probe pushes with about PROBE_PUSH_NM
                modes = dataclasses.replace(modes, probe_deg=round(math.degrees(probe_rad), 4))
                gains = dataclasses.replace(gains, modes=modes)
                check_gains(gains, "designed gains")
                ver = None
                if verify:
                    ver = verify_gains(gains, box, spec.criteria(), n_samples=spec.n_samples, seed=spec.seed,
                                       sim=sim, fmu=fmu, client=client, lab_fabric=fabric if fabric else False,
                                       envelope=envelope or True, progress=say, stop_early=True)
                tried_verify.append((0 if ver is None or ver.ok else 1, len(tried_verify), cand, gains, free,
                                     checks, ver, noise, wc))
                if ver is None or ver.ok or len(tried_verify) >= spec.max_verified:
                    break
            best = min(tried_verify, key=lambda x: (x[0], x[1])) if tried_verify else None
            if best is not None and best[6] is not None and not best[6].ok:
                # none passed: the widest candidate's whole verification, every failure recorded
                say("no candidate met every criterion; the widest one's full verification:")
                full = verify_gains(best[3], box, spec.criteria(), n_samples=spec.n_samples, seed=spec.seed,
                                    sim=sim, fmu=fmu, client=client, lab_fabric=fabric if fabric else False,
                                    envelope=envelope or True, progress=say)
                n_verified = len(tried_verify)
                tried_verify = [best[:6] + (full,) + best[7:]]
    finally:
        sim.close()
    if not tried_verify:
        if noise_fail is not None and len(noisy) == screened:   # every screened candidate was too noisy
            cand, worst = noise_fail
            raise DesignInfeasibleError(
                f"no gains meet the margins and the command noise over this box: of {screened} candidates that "
                f"pass the margin screen the quietest (K = {cand[0]:g}, lambda = {cand[1]:g}, k_w = {cand[2]:g}) "
                "fails "
                f"criterion 'command noise' at the nominal plant ({worst:.3g} psi RMS against "
                f"{spec.command_noise_psi:g}); relax command_noise_psi or narrow the box")
        _, cand, check, margin = nearest
        if cand is None:
            raise DesignInfeasibleError("no candidate of the search grid has a stable nominal loop")
        raise DesignInfeasibleError(
            f"no gains meet the spec (PM >= {spec.phase_margin_deg:g} deg, GM >= {spec.gain_margin_db:g} dB, "
            f"delay margin >= {spec.delay_margin_periods:g} periods) over this uncertainty box: the closest "
            f"candidate (K = {cand[0]:g}, lambda = {cand[1]:g}, k_w = {cand[2]:g}) fails the {margin} at corner "
            f"{check.plant}, {check.theta0_deg:g} deg ({_describe(check)}); narrow the bounds (identify on more "
            "data) or relax the spec")
    _, _, cand, gains, free, checks, ver, noise, wc = min(tried_verify, key=lambda x: (x[0], x[1]))
    K, lam, kw = cand
    n_verified = len(tried_verify) if n_verified is None else n_verified
    say(f"margins: {tried} candidates checked, {screened} passed the margin screen, {len(noisy)} of them too "
        f"noisy, {margins_ok} met python-control's margins, {n_verified} co-simulated; chose K = {K:g} 1/s, "
        f"lambda = {lam:g} 1/s, k_w = {kw:g} 1/s (nominal crossover {wc:.2f} Hz)")

    free_sc = load_scenario("free")
    eta14 = eta_bound_along(free_sc.reference, nominal, bounds, free_sc.duration_s, bounds.tau_m_nm)
    ndo = gains.smcwndos
    eta_check = {"eta": ndo.eta, "eq14_bound_max": float(eta14.max()), "eq14_bound_median": float(np.median(eta14)),
                 "covers_bound": bool(ndo.eta >= eta14.max()),
                 "note": "inside the boundary layer the observer carries the disturbance; eta covers only "
                         "what it has not estimated yet (docs/design.md)"}
    result = DesignResult(gains, spec, checks, free, eta_check=eta_check, candidates_tried=tried)
    result.box = box
    result.command_noise_psi = noise
    result.grid_edges = _grid_edges(K, lam, kw)
    result.candidates_verified = n_verified
    if ver is not None:
        result.verify = ver
        result.verification = ver.runs
    result.elapsed_s = time.perf_counter() - t0
    return result


def _describe(c: CornerCheck) -> str:
    if c.status != "stable":
        return f"closed loop {c.status}"
    return (f"PM {c.phase_margin_deg:.1f} deg, GM {c.gain_margin_db if c.gain_margin_db is not None else math.inf:.1f}"
            f" dB, delay margin {1e3 * c.delay_margin_s:.1f} ms")


def write_controller(path: str | os.PathLike, result: DesignResult,
                     params_file: str | os.PathLike | None = None) -> Path:
    """Write ``controller.toml``: every gain, the spec, the params file hash and its own hash (atomic)."""
    path = Path(path)
    g = result.gains.as_dict()
    lines = ["# softseg controller gains (softseg design); read with softseg.realtime.gains.load_gains", ""]
    lines.append(f"controller_rate_hz = {toml_value(g.pop('controller_rate_hz'))}")
    for table, values in g.items():
        lines += ["", f"[{table}]"] + [f"{k} = {toml_value(v)}" for k, v in values.items()]
    body = "\n".join(lines) + "\n"
    params_hash = file_sha256(params_file) if params_file else "defaults"
    design = {"spec_" + k: v for k, v in dataclasses.asdict(result.spec).items()}
    design.update({"params_sha256": params_hash, "gains_sha256": gains_hash(result.gains),
                   "content_sha256": hashlib.sha256(body.encode()).hexdigest()})
    body += "\n[design]  # provenance: not read as gains\n" + "".join(f"{k} = {toml_value(v)}\n"
                                                                       for k, v in design.items())
    if result.failures:  # written only with --allow-partial: the record of what did not pass
        failed = [f"{r['controller']} at {r['plant']} on {r['scenario']}: {r['status']}: {r['criterion']} "
                  f"({r.get('error')})" for r in result.failures]
        body += ("\n[verification]  # FAILED: these gains did not pass the co-simulated verification\n"
                 f"status = \"failed\"\nn_runs = {len(result.verification)}\nn_failed = {len(failed)}\n"
                 f"failures = {toml_value(failed)}\n")
    return write_atomic(path, body, "controller file")   # a folder or a failed write leaves nothing behind
