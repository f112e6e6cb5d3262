"""Co-simulation of the real-time controllers against the segment FMU (fmpy).

The master steps the Co-Simulation FMU at the controller period (RK4
substeps inside the FMU) and runs, between steps, exactly what the rig's
high-level Pi runs: the motion-capture sample (delayed by the latency, with
seeded noise), inverse kinematics and the filtered rate
(:mod:`softseg.realtime.sensing`), the controller and the pressure
allocation (:mod:`softseg.realtime.controllers`).  The FMU is loaded and
instantiated once per :class:`CoSimulation` (a
:class:`~softseg.design.simulation.fmu_instance.FmuInstance`) and reset between runs;
the loop reads and writes through its preallocated ports.

Examples
--------
>>> from softseg.design.simulation.cosim import CoSimulation
>>> from softseg.design.simulation.scenario import load_scenario
>>> sim = CoSimulation()                                   # doctest: +SKIP
>>> result = sim.run("smcwndos", load_scenario("object"))  # doctest: +SKIP
>>> result.metrics["np"]                                    # doctest: +SKIP
"""

from __future__ import annotations

import array
import collections
import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softseg.design.plotting import plot_trace, to_frame
from softseg.design.simulation.closed_loop import run_periods
from softseg.design.simulation.fmu_instance import FmuInstance
from softseg.design.simulation.metrics import compute_metrics, detector_metrics, divergence, metrics_table
from softseg.design.simulation.scenario import Scenario, load_scenario, scenario_to_dict
from softseg.design.simulation.verdict import DETECTOR_CONTROLLERS, run_status, task_failures
from softseg.errors import SoftsegError
from softseg.files import check_output_dir, default_out
from softseg.plant_fmu import Parameters
from softseg.realtime.columns import STEP_COLUMNS, TRACE_COLUMNS, TRACE_DEGREE_COLUMNS
from softseg.realtime.controllers import CONTROLLERS, make_controller, mismatch_box
from softseg.realtime.gains import Gains, gains_hash, load_gains
from softseg.realtime.params import load_params
from softseg.realtime.sensing import ThetaEstimator

__all__ = ["CoSimulation", "CosimResult", "TABLE_RUNS", "plant_parameters", "run_cosim", "run_table",
           "default_cosim_dir"]

_READ = ("theta", "theta_dot", "p_1_psi", "p_2_psi", "p_3_psi", "tip_x", "tip_y", "tip_z", "in_contact", "tau_ext")
_WRITE = ("p_cmd_1_psi", "p_cmd_2_psi", "p_cmd_3_psi", "obstacle_present")

def plant_parameters(nominal: Parameters, scenario: Scenario) -> Parameters:
    """The true plant of a scenario: the nominal one with its [plant] overrides and the plate (its angle,
    stiffness and damping)."""
    changes = {k: v for k, v in dataclasses.asdict(scenario.plant).items() if v is not None}
    if scenario.obstacle is not None:
        ob = scenario.obstacle
        changes.update(obstacle_deg=ob.angle_deg, contact_stiffness=ob.stiffness_n_m, contact_damping=ob.damping_n_s_m)
    return nominal.replace(**changes)


@dataclass
class CosimResult:
    """One closed-loop run: the trace (numpy arrays by column), its metrics and provenance."""

    controller: str
    scenario: Scenario
    trace: dict
    metrics: dict
    provenance: dict

    @property
    def status(self) -> str:
        """``"ok"`` (the task was done), ``"failed"`` (:attr:`failures` say why: :mod:`.verdict`) or
        ``"diverged"`` (:func:`softseg.design.simulation.metrics.divergence`, or the FMU refused a step)."""
        return self.metrics.get("status", "ok")

    @property
    def diverged_reason(self) -> str | None:
        """One line: why the run diverged; None when it did not."""
        return self.metrics.get("diverged_reason")

    @property
    def failures(self) -> list[str]:
        """The task rules the run broke, one line each (empty when ok or diverged)."""
        return list(self.metrics.get("failures") or [])

    @property
    def reason(self) -> str | None:
        """One line: why the run is not ok (the divergence, else the first broken task rule), or None."""
        return self.diverged_reason or (self.failures[0] if self.failures else None)

    def to_text(self) -> str:
        """The run's row of the Table 2 analogue (:func:`.metrics.metrics_table`); ``str(result)``."""

        return metrics_table([{"controller": self.controller, "scenario": self.scenario.name,
                               "metrics": self.metrics}])

    def __str__(self) -> str:
        return self.to_text()

    def to_pandas(self):
        """The trace as a pandas DataFrame, one row per controller step (pandas imported here: optional)."""

        return to_frame({c: np.asarray(v) for c, v in self.trace.items()})

    def plot(self, fig=None):
        """theta, the pressures and Delta_hat of this run (:func:`softseg.design.plotting.plot_trace`)."""

        ob = self.scenario.obstacle
        return plot_trace(self.trace, title=f"{self.controller} on {self.scenario.name}"
                          + ("  DIVERGED" if self.status != "ok" else ""),
                          obstacle_deg=ob.angle_deg if ob else None, remove_at_s=ob.remove_at_s if ob else None,
                          p_max_psi=(self.provenance.get("plant") or {}).get("p_max_psi"), fig=fig)

    def write(self, out_dir: str | Path) -> tuple[Path, Path]:
        """Write ``trace.csv`` and ``metrics.json`` into ``out_dir``; return both paths."""
        out = check_output_dir(out_dir, "run")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SoftsegError(f"{out}: cannot create the run folder: {exc.strerror or exc}") from None
        trace_path, metrics_path = out / "trace.csv", out / "metrics.json"
        cols = [self.trace[c] for c in TRACE_COLUMNS]
        with open(trace_path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(TRACE_COLUMNS)
            for row in zip(*cols):
                w.writerow([x if isinstance(x, str) else f"{x:.9g}" for x in row])
        metrics_path.write_text(json.dumps({**self.metrics, "provenance": self.provenance}, indent=2) + "\n")
        return trace_path, metrics_path


class CoSimulation:
    """Closed-loop runs of the rig's controllers against one loaded FMU.

    Parameters
    ----------
    fmu : path, optional
        FMI 2 Co-Simulation FMU of the segment; built (cached) under
        the user cache folder (``softseg.plant_fmu.build.fmu_cache_dir``) when omitted.

    Attributes
    ----------
    fmu_path : Path
        The FMU file.
    fmu_messages : collections.deque of str
        The FMU's latest messages (kept for the error they explain, not printed).
    instance : FmuInstance
        The one instance every run resets and reuses (:meth:`start` initialises it).
    """

    def __init__(self, fmu: str | Path | None = None):
        self.instance = FmuInstance(fmu, name="segment")
        self.fmu_path = self.instance.fmu_path
        # the FMU's messages are kept for the error they explain, not printed (sweep workers share stdout)
        self.fmu_messages: collections.deque[str] = self.instance.messages
        self._read = self.instance.port(_READ)
        self._tip = self.instance.port(("tip_x", "tip_y", "tip_z"))
        self._write = self.instance.port(_WRITE)

    def close(self) -> None:
        """Free the FMU instance and delete its extracted folder (idempotent)."""
        self.instance.close()

    def start(self, plant: Parameters, duration_s: float) -> FmuInstance:
        """The instance reset and initialised for a run of ``duration_s`` [s] on ``plant``; returned.

        The experiment's stop time is ``duration_s + 1`` s, a margin for the last step's rounding.
        """
        self.instance.initialize(plant, stop_time=duration_s + 1.0)
        return self.instance

    def run(self, controller: str, scenario: Scenario, gains: Gains | None = None,
            nominal: Parameters | None = None, observer_input: str | None = None) -> CosimResult:
        """Run one controller on one scenario.

        Parameters
        ----------
        controller : {"smc", "smcndo", "smcwndos"}
        scenario : Scenario
            Reference, plate, true plant and sensor (:mod:`softseg.design.simulation.scenario`).
        gains : Gains, optional
            Controller file contents; the documented defaults when omitted.
        nominal : Parameters, optional
            The controller's model of the plant (the table's defaults when omitted).
        observer_input : {"commanded", "applied"}, optional
            Override the observer's input (the saturation-aware variant is "applied").

        Returns
        -------
        CosimResult
            Always a result, also for a run that diverged: then ``metrics["status"]`` is
            ``"diverged"`` and ``metrics["diverged_reason"]`` says why (the rule of
            :func:`softseg.design.simulation.metrics.divergence`, or the FMU's refusal of a step, whose trace
            ends at that step); the other metrics are of the trace up to its first non-finite row.

        Raises
        ------
        SoftsegError
            Bad input only: the FMU refuses to initialise on this plant, or the gains/scenario are
            inconsistent.
        """
        wall0 = time.perf_counter()
        gains = gains or Gains()
        if gains.controller_rate_hz != scenario.controller_rate_hz:
            gains = dataclasses.replace(gains, controller_rate_hz=scenario.controller_rate_hz)
        nominal = nominal or Parameters()
        plant = plant_parameters(nominal, scenario)
        ctrl = make_controller(controller, nominal, gains, observer_input)
        est = ThetaEstimator(nominal, scenario.controller_rate_hz, gains.sensing.velocity_cutoff_hz)

        T = 1.0 / scenario.controller_rate_hz
        n = int(round(scenario.duration_s / T)) + 1
        latency = scenario.sensor.latency_s
        delay_steps = int(latency // T)
        frac = latency - delay_steps * T
        if frac < 1e-12:
            frac = 0.0
        rng = np.random.default_rng(scenario.seed)
        # the noise acts on the tip position, scaled so that theta's noise has the asked standard deviation
        pos_sd = math.radians(scenario.sensor.noise_deg) * nominal.L / 2.0
        noise = rng.standard_normal((n + delay_steps + 2, 3)) * pos_sd
        nx, ny, nz = (array.array("d", noise[:n, i].tolist()) for i in range(3))   # made once, not per step
        # the reference is known in advance: evaluate it once, vectorised, in radians
        times = np.arange(n) * T
        ref_deg = scenario.reference.at(times)
        refs = list(zip(*(np.radians(r).tolist() for r in ref_deg)))
        remove_at = scenario.obstacle.remove_at_s if scenario.obstacle else -1.0
        present_col = array.array("d", (times < remove_at).astype(float).tobytes())   # 1.0 while t_k < remove_at

        self.start(plant, scenario.duration_s)
        period = self.instance.period(self._write, self._tip, self._read, T, frac)
        v = self._read.values
        self._read.get()
        # the latency buffer: a ring of the last delay_steps + 1 tip samples (sample j in slot j % size),
        # primed with the sample at t = 0, which stands for every sample before it
        size = delay_steps + 1
        ring_x, ring_y, ring_z = (array.array("d", [v[i]]) * size for i in (5, 6, 7))
        # the trace: one preallocated buffer of W doubles per step, viewed as a (n, W) array at the end
        W = len(STEP_COLUMNS)
        flat = array.array("d", bytes(8 * n * W))
        modes = [""] * n
        k, refused = run_periods(ctrl, est, period, self._write.write, v, self._write.values, self._tip.values, n,
                                 T, frac, delay_steps, nx, ny, nz, refs, present_col, ring_x, ring_y, ring_z, flat,
                                 modes, W)

        rows = k + 1
        table = np.frombuffer(flat, dtype=float)[:rows * W].reshape(rows, W)
        trace = {"t_s": times[:rows], "theta_ref_deg": np.asarray(ref_deg[0], dtype=float)[:rows].copy()}
        for i, c in enumerate(STEP_COLUMNS):
            trace[c] = table[:, i].copy()
        trace["mode"] = np.array(modes[:rows], dtype=str)
        trace["obstacle_present"] = np.frombuffer(present_col, dtype=float)[:rows].copy()
        trace = {c: trace[c] for c in TRACE_COLUMNS}
        for c in TRACE_DEGREE_COLUMNS:
            trace[c] = np.degrees(trace[c])
        reason = refused or divergence(trace)
        finite = _finite_prefix(trace)
        metrics = compute_metrics(finite, scenario, plant.p_max_psi)
        failures = [] if reason else task_failures(finite, scenario, detector=controller in DETECTOR_CONTROLLERS)
        metrics["status"] = run_status(reason, failures)
        metrics["diverged_reason"] = reason
        metrics["failures"] = failures
        if controller in DETECTOR_CONTROLLERS:
            metrics.update(detector_metrics(finite, gains.modes.e_th_deg, mismatch_box(nominal, gains.bounds)))
        metrics["wall_time_s"] = time.perf_counter() - wall0
        provenance = {"controller": controller, "observer_input": observer_input or getattr(
            getattr(gains, controller, None), "observer_input", None), "scenario": scenario_to_dict(scenario),
            "gains_sha256": gains_hash(gains), "fmu": str(self.fmu_path), "plant": plant.as_dict()}
        return CosimResult(controller, scenario, trace, metrics, provenance)


def _finite_prefix(trace: dict) -> dict:
    """The trace's rows before the first non-finite value (all of it when finite): what metrics can use."""
    numeric = np.array([trace[c] for c in TRACE_COLUMNS if c != "mode"], dtype=float)
    bad = ~np.all(np.isfinite(numeric), axis=0)
    n = int(np.argmax(bad)) if bad.any() else numeric.shape[1]
    return {c: v[:max(n, 1)] for c, v in trace.items()}


#: The rows of the Table 2 analogue: (label, controller, observer input).
TABLE_RUNS = (("smc", "smc", None), ("smcndo", "smcndo", "commanded"),
              ("smcndo-sat", "smcndo", "applied"), ("smcwndos", "smcwndos", None))


def default_cosim_dir() -> Path:
    """``./softseg-out/cosim``."""
    return default_out("cosim")


def run_cosim(controller: str, scenario: str | Path | Scenario, gains: str | Path | Gains | None = None,
              out_dir: str | Path | None = None, fmu: str | Path | None = None,
              observer_input: str | None = None, sim: CoSimulation | None = None,
              params: str | Path | Parameters | None = None) -> tuple[CosimResult, Path]:
    """Run one controller on one scenario and write ``trace.csv`` and ``metrics.json``.

    Parameters
    ----------
    controller : {"smc", "smcndo", "smcwndos"}
    scenario : "free", "object", a TOML path or a Scenario
    gains : controller.toml path or Gains, optional
    out_dir : path, optional
        Default ``./softseg-out/cosim/<controller>_<scenario>``.
    fmu : path, optional
        The segment FMU; built (cached) when omitted.
    observer_input : {"commanded", "applied"}, optional
    params : params.toml path or Parameters, optional
        The controller's nominal model (and, with [plant] overrides, the true plant's base);
        the documented defaults when omitted.

    Returns
    -------
    (CosimResult, Path)
        The result and the folder written.
    """

    if controller not in CONTROLLERS:
        raise SoftsegError(f"unknown controller {controller!r}; choose one of {', '.join(CONTROLLERS)}")
    if observer_input not in (None, "commanded", "applied"):
        raise SoftsegError(f"observer input must be 'commanded' or 'applied', not {observer_input!r}")
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    nominal = _nominal(params)
    label = controller + ("-sat" if observer_input == "applied" else "")
    out = check_output_dir(Path(out_dir) if out_dir is not None else default_cosim_dir() / f"{label}_{sc.name}",
                           "run")   # before the run: a file of that name is a one-line refusal, not a traceback
    sim = sim or CoSimulation(fmu)
    result = sim.run(controller, sc, g, nominal=nominal, observer_input=observer_input)
    result.write(out)
    return result, out


def _nominal(params) -> Parameters | None:
    if params is None or isinstance(params, Parameters):
        return params
    return load_params(params)[0]


def run_table(out_dir: str | Path | None = None, gains: str | Path | Gains | None = None,
              fmu: str | Path | None = None, scenarios=("free", "object"), progress=None,
              params: str | Path | Parameters | None = None) -> list[dict]:
    """Every controller (and the saturation-aware SMCNDO) on every scenario: the Table 2 analogue.

    Writes one folder per run under ``out_dir`` (default ``./softseg-out/cosim``) and
    ``table2.json``; returns the rows (label, controller, scenario, metrics, folder).
    """

    root = check_output_dir(Path(out_dir) if out_dir is not None else default_cosim_dir(), "runs")
    g = gains if isinstance(gains, Gains) else load_gains(gains)
    loaded = [s if isinstance(s, Scenario) else load_scenario(s) for s in scenarios]  # bad files: before any run
    nominal = _nominal(params)
    sim = CoSimulation(fmu)
    rows = []
    for sc in loaded:
        for label, controller, observer in TABLE_RUNS:
            result, folder = run_cosim(controller, sc, g, root / f"{label}_{sc.name}", observer_input=observer,
                                       sim=sim, params=nominal)
            rows.append({"controller": label, "scenario": sc.name, "metrics": result.metrics,
                         "folder": str(folder), "status": result.status})
            if progress:
                verdict = {"ok": "done", "failed": "FAILED", "diverged": "DIVERGED"}[result.status]
                progress(f"{label:<11} {sc.name:<8} {verdict} in {result.metrics['wall_time_s']:.2f} s -> {folder}"
                         + (f" ({result.reason})" if result.reason else ""))
    sim.close()
    (root / "table2.json").write_text(json.dumps(rows, indent=2) + "\n")
    return rows
