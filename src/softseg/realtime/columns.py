"""The one table of softseg's file columns and datagram fields (stdlib only: it runs on the Pi).

Everything that writes or reads a trace, a telemetry file or the watch datagram takes its names from here:
the co-simulation's ``trace.csv`` (:data:`TRACE`), the columns every rig telemetry and identification trial file
starts with (:data:`TELEMETRY`), the columns the high level (``high.csv``), the low level (``low.csv``) and the
exciter (the trial files) write after them (:data:`HIGH`, :data:`LOW`, :data:`EXCITE`), the excitation plan's
CSV (:data:`PLAN`) and the high level's watch datagram (:data:`WATCH`, with struct codes).  The name tuples the
code uses (:data:`TRACE_COLUMNS`, :data:`TELEMETRY_COLUMNS`, ...) are derived from the tables; a new controller
output is one line in a table here plus the controller.  Column names are an interface that users and later
tools script against (and every file's header bytes): change them only with care.

Units as in :mod:`softseg.plant_fmu.variables` ("N.m", "psi", "deg", "s"; "1" a flag or count, "" text).  A
name carries its unit as a suffix (``theta_deg`` deg, ``p_1_psi`` psi, ``t_s`` s, ``evidence_nm`` N.m,
``step_us`` µs); names without a suffix say their unit here.  Angles are in degrees in every file (docs/rig.md,
"The angle column") and in radians in the datagram.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "Column",
    "TRACE",
    "TELEMETRY",
    "SYNTHETIC",
    "HIGH",
    "LOW",
    "EXCITE",
    "PLAN",
    "WATCH",
    "WATCH_COUNTERS",
    "TABLES",
    "TRACE_COLUMNS",
    "STEP_COLUMNS",
    "TRACE_DEGREE_COLUMNS",
    "TELEMETRY_COLUMNS",
    "SYNTHETIC_COLUMNS",
    "HIGH_COLUMNS",
    "LOW_COLUMNS",
    "EXCITE_COLUMNS",
    "PLAN_COLUMNS",
    "WATCH_FIELDS",
    "WEIGHT_COLUMNS",
    "MISMATCH_COLUMNS",
    "PRESSURE_COLUMNS",
    "COMMAND_COLUMNS",
    "TIP_COLUMNS",
    "METRICS_COLUMNS",
    "DRAWN_COLUMNS",
    "DIVERGENCE_COLUMNS",
    "WATCH_TRACE_COLUMNS",
    "names",
]


@dataclass(frozen=True)
class Column:
    """One column of a file (or field of a datagram): its name, unit and a one-line description.

    ``code`` is the :mod:`struct` code of a datagram field ("" for a file's column).
    """

    name: str
    unit: str
    description: str
    code: str = ""


def names(table: tuple[Column, ...]) -> tuple[str, ...]:
    """The names of a table's columns, in order."""
    return tuple(c.name for c in table)


def _c(name: str, unit: str, description: str) -> Column:
    return Column(name, unit, description)


def _pressures(stem: str, what: str) -> tuple[Column, ...]:
    return tuple(_c(f"{stem}_{i}_psi" if stem == "p" else f"p_{stem}_{i}_psi", "psi", f"chamber {i} {what}")
                 for i in (1, 2, 3))


def _tip(what: str) -> tuple[Column, ...]:
    return tuple(_c(f"tip_{a}", "m", f"top-plate centre, base frame {a} ({what})") for a in "xyz")


_MISMATCH = (
    _c("w_theta_nm_rad", "N.m/rad", "SMCWNDOS's mismatch model: the weight of theta (0 for SMC and SMCNDO)"),
    _c("w_rate_nm_s_rad", "N.m.s/rad", "SMCWNDOS's mismatch model: the weight of theta_dot"),
    _c("w_one_nm", "N.m", "SMCWNDOS's mismatch model: its constant"),
    _c("path_speed_deg_s", "deg/s", "SMCWNDOS's memory of the path's speed, its thresholds' scale (0 otherwise)"),
)

#: Columns of the co-simulation's trace.csv, one row per controller step (docs/controllers.md).
TRACE: tuple[Column, ...] = (
    _c("t_s", "s", "controller time"),
    _c("theta_ref_deg", "deg", "the scenario's original reference (not a path the controller augmented)"),
    _c("theta_target_deg", "deg", "the path the control law tracked this step"),
    _c("theta_deg", "deg", "bending angle, plant truth (not the sensor reading)"),
    _c("theta_meas_deg", "deg", "bending angle, the sensor reading the controller saw"),
    _c("mode", "", "the controller's mode: normal, compliant or recovery"),
    _c("delta_hat", "N.m", "the observer's disturbance estimate as a torque"),
    _c("evidence_nm", "N.m", "SMCWNDOS's contact evidence D, net of the doubt (0 for SMC and SMCNDO)"),
    _c("u", "psi", "requested actuation R(psi).p"),
    _c("u_applied", "psi", "the actuation the allocation could apply"),
    _c("saturated", "1", "1 while a pressure command was clamped"),
    *_pressures("cmd", "pressure command"),
    *_pressures("p", "pressure, plant truth"),
    _c("in_contact", "1", "1 while the tip presses on the plate in place (plant truth)"),
    _c("tau_ext", "N.m", "contact torque on the bending joint (plant truth)"),
    _c("obstacle_present", "1", "1 while the plate is in place"),
    *_MISMATCH,
)

#: The columns every telemetry and identification trial file starts with (others are ignored by identify).
TELEMETRY: tuple[Column, ...] = (
    _c("t_s", "s", "time of the row"),
    *_pressures("p", "pressure (measured by the low level; the commands in high.csv)"),
    _c("theta_deg", "deg", "bending angle (motion capture; NaN where not known)"),
)

#: The synthetic telemetry files' columns: :data:`TELEMETRY`, then the commands.
SYNTHETIC: tuple[Column, ...] = TELEMETRY + _pressures("cmd", "pressure command")

#: The columns the high level writes to high.csv after :data:`TELEMETRY` (docs/rig.md, "The programs").
HIGH: tuple[Column, ...] = (
    _c("theta_dot_deg_s", "deg/s", "estimated bending rate"),
    _c("theta_ref_deg", "deg", "the reference"),
    _c("theta_target_deg", "deg", "the path the control law tracked this step"),
    _c("mode", "", "the controller's mode: normal, compliant or recovery"),
    _c("delta_hat", "N.m", "the observer's disturbance estimate as a torque"),
    _c("evidence_nm", "N.m", "SMCWNDOS's contact evidence D (0 for SMC and SMCNDO)"),
    _c("u", "psi", "requested actuation R(psi).p"),
    _c("u_applied", "psi", "the actuation the allocation could apply"),
    _c("saturated", "1", "1 while a pressure command was clamped"),
    _c("state", "", "the high level's state: wait, run, hold or safe"),
    _c("seq", "1", "the command's link sequence number"),
    _c("frame", "1", "the NatNet frame number (-1: no frame, a held period)"),
    _c("t_local_s", "s", "the motion capture's timestamp of the frame"),
    *_tip("as the motion capture sees it"),
    _c("step_us", "us", "the controller's step"),
    *_MISMATCH,
)

#: The columns the low level writes to low.csv after :data:`TELEMETRY` (theta_deg not known there: NaN).
LOW: tuple[Column, ...] = (
    *_pressures("cmd", "pressure command received"),
    *_pressures("target", "pressure target (slewed and clamped)"),
    _c("state", "", "the low level's state"),
    _c("seq", "1", "the sequence number of the command in use"),
    _c("cmd_age_ms", "ms", "the age of the command in use"),
    _c("exec_us", "us", "the period's execution time"),
)

#: The columns of an excite trial file after :data:`TELEMETRY` (pressures measured, theta_deg motion capture).
EXCITE: tuple[Column, ...] = (
    *_pressures("cmd", "pressure command of the plan"),
    _c("state", "", "the row's state: run, invalid, hold or safe"),
    _c("seq", "1", "the command's link sequence number"),
    _c("applied_seq", "1", "the sequence number the low level reported applied"),
    _c("low_state", "", "the low level's state it reported"),
    _c("report_age_ms", "ms", "the age of the low level's report"),
    _c("frame", "1", "the NatNet frame number"),
    _c("t_local_s", "s", "the motion capture's timestamp of the frame"),
    *_tip("as the motion capture sees it"),
)

#: The columns of an excitation plan's CSV (what the rig plays).
PLAN: tuple[Column, ...] = (
    _c("t_s", "s", "time from the start of the trial"),
    *_pressures("cmd", "pressure command"),
    _c("u_psi", "psi", "the actuation the commands apply"),
)

#: The high level's counters the watch datagram carries (uint64 each, as fields ``n_<counter>``).
WATCH_COUNTERS: tuple[str, ...] = ("frames", "invalid", "sent", "hold", "safe", "nonfinite", "send_errors",
                                   "bad_timestamp", "implausible")


def _f(name: str, code: str, unit: str, description: str) -> Column:
    return Column(name, unit, description, code)


#: The watch datagram's fields, in datagram order (angles in radians here, as the loop works).
WATCH: tuple[Column, ...] = (
    _f("magic", "4s", "", "the datagram's magic bytes"),
    _f("version", "H", "1", "the datagram format's version"),
    _f("seq", "Q", "1", "the publisher's datagram number (gaps = datagrams lost on the way)"),
    _f("t_s", "d", "s", "controller time"),
    _f("frame", "q", "1", "NatNet frame number (-1: no frame, a held period)"),
    _f("theta_rad", "d", "rad", "bending angle (measured)"),
    _f("theta_ref_rad", "d", "rad", "the reference"),
    _f("theta_target_rad", "d", "rad", "the path the control law tracked"),
    _f("delta_hat_nm", "d", "N.m", "the observer's disturbance estimate as a torque"),
    _f("evidence_nm", "d", "N.m", "SMCWNDOS's contact evidence D, what delta_th1/th2 are compared with"),
    *(_f(f"p_cmd_{i}_psi", "d", "psi", f"chamber {i} pressure command") for i in (1, 2, 3)),
    *(_f(f"p_{i}_psi", "d", "psi", f"chamber {i} pressure measured (the low level's report); NaN: none")
      for i in (1, 2, 3)),
    _f("u", "d", "psi", "requested actuation"),
    _f("u_applied", "d", "psi", "the actuation the allocation could apply"),
    _f("p_max_psi", "d", "psi", "the chamber pressure limit"),
    _f("delta_th1_nm", "d", "N.m", "SMCWNDOS's first evidence threshold"),
    _f("delta_th2_nm", "d", "N.m", "SMCWNDOS's second evidence threshold"),
    _f("step_us", "d", "us", "the controller's step in this period"),
    _f("link_seq", "q", "1", "the command's link sequence number (-1: the send failed)"),
    *(_f(f"n_{c}", "Q", "1", f"the high level's counter {c}") for c in WATCH_COUNTERS),
    _f("n_reports", "Q", "1", "reports accepted from the low level"),
    _f("publish_errors", "Q", "1", "earlier datagrams this publisher could not hand to the kernel"),
    _f("mode", "B", "", "the controller's mode (an index of the modes; 255 unknown)"),
    _f("state", "B", "", "the high level's state (an index of its states; 255 unknown)"),
    _f("low_state", "B", "", "the low level's state (an index of its states; 255 unknown)"),
    _f("saturated", "B", "1", "1 while a pressure command was clamped"),
)

#: Every table by the name of its file (the schema's tests check each).
TABLES: dict[str, tuple[Column, ...]] = {
    "trace.csv": TRACE, "telemetry": TELEMETRY, "synthetic": SYNTHETIC, "high.csv": HIGH, "low.csv": LOW,
    "excite": EXCITE, "plan.csv": PLAN, "watch": WATCH,
}

TRACE_COLUMNS = names(TRACE)
TELEMETRY_COLUMNS = names(TELEMETRY)
SYNTHETIC_COLUMNS = names(SYNTHETIC)
HIGH_COLUMNS = names(HIGH)
LOW_COLUMNS = names(LOW)
EXCITE_COLUMNS = names(EXCITE)
PLAN_COLUMNS = names(PLAN)
#: (name, struct code) of the watch datagram, in datagram order.
WATCH_FIELDS: tuple[tuple[str, str], ...] = tuple((c.name, c.code) for c in WATCH)

#: The trace columns the co-simulation's compiled loop writes per step, in this order (softseg.design.simulation.
#: closed_loop), in radians where the trace has degrees (:data:`TRACE_DEGREE_COLUMNS`, converted once at the end).
STEP_COLUMNS: tuple[str, ...] = (
    "theta_target_deg", "theta_deg", "theta_meas_deg", "delta_hat", "u", "u_applied", "saturated",
    *names(_pressures("cmd", "")), *names(_pressures("p", "")), "in_contact", "tau_ext", "evidence_nm",
    *names(_MISMATCH))
#: The step columns the loop writes in radians (per second) that the trace holds in degrees.
TRACE_DEGREE_COLUMNS: tuple[str, ...] = tuple(c for c in STEP_COLUMNS if c.endswith(("_deg", "_deg_s")))
#: SMCWNDOS's mismatch weights, in the order of softseg.realtime.controllers.mismatch_box.
WEIGHT_COLUMNS: tuple[str, ...] = names(_MISMATCH[:3])
#: The weights and the path's remembered speed (the trace's last four columns).
MISMATCH_COLUMNS: tuple[str, ...] = names(_MISMATCH)
#: The three chamber pressures (plant truth in the trace, measured in telemetry).
PRESSURE_COLUMNS: tuple[str, ...] = names(_pressures("p", ""))
#: The three chamber pressure commands.
COMMAND_COLUMNS: tuple[str, ...] = names(_pressures("cmd", ""))
#: The tip's position columns.
TIP_COLUMNS: tuple[str, ...] = names(_tip(""))
#: The trace columns softseg.design.simulation.metrics.compute_metrics needs.
METRICS_COLUMNS: tuple[str, ...] = ("t_s", "theta_ref_deg", "theta_deg", "mode", *PRESSURE_COLUMNS, "in_contact",
                                    "saturated")
#: The trace columns a trace's figure draws (each numeric).
DRAWN_COLUMNS: tuple[str, ...] = ("t_s", "theta_deg", "theta_ref_deg", *PRESSURE_COLUMNS, "delta_hat")
#: The trace columns softseg.design.simulation.metrics.divergence needs.
DIVERGENCE_COLUMNS: tuple[str, ...] = ("t_s", "theta_deg", "theta_ref_deg")
#: The trace columns a trace replayed to the watch page needs.
WATCH_TRACE_COLUMNS: tuple[str, ...] = ("t_s", "theta_deg", "theta_ref_deg", "theta_target_deg", "delta_hat", "u",
                                        "u_applied")

for _sub in (STEP_COLUMNS, METRICS_COLUMNS, DIVERGENCE_COLUMNS, DRAWN_COLUMNS, WATCH_TRACE_COLUMNS):
    if not set(_sub) <= set(TRACE_COLUMNS):   # pragma: no cover - a typo here fails at import
        raise AssertionError(f"not trace columns: {sorted(set(_sub) - set(TRACE_COLUMNS))}")
