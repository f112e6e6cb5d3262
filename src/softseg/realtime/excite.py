"""The high-level Pi plays an identification plan open loop and records the trials (``softseg rig excite``).

Each trial of the plan ``softseg identify --plan`` wrote (its SHA-256s checked) goes, sample and hold, through
the authenticated link to the low level; every motion-capture frame gives the bend and the low level's newest
report the measured pressures, one row per frame (``run``, ``invalid``, ``hold``, ``safe``) in
``OUT/trial_NN.csv``, and ``OUT/excite.toml`` says whether each trial ran to its end or was cut and why.  The
procedure, the safety cuts, the files and the report link: docs/rig.md, "Identifying the arm on the rig".
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softseg.errors import SoftsegError
from softseg.files import csv_rows, decode_utf8, read_bytes, read_toml, toml_value
from softseg.plant_fmu.limits import RANGES as PLANT_RANGES
from softseg.ranges import MAX_PLAN_SAMPLES, MAX_PLAN_TRIALS
from softseg.realtime.columns import EXCITE_COLUMNS, PLAN_COLUMNS
from softseg.realtime.gains import load_gains, load_nominal
from softseg.realtime.link import FLAG_SAFE, CommandSender, ReportReceiver, load_key
from softseg.realtime.natnet import NatNetClient
from softseg.realtime.scheduler import try_realtime
from softseg.realtime.sensing import ThetaEstimator
from softseg.realtime.telemetry import TelemetryWriter

__all__ = ["EXCITE_COLUMNS", "EXCITE_SUMMARY", "ROW_STATES", "PlanCommands", "TrialRecord", "Exciter",
           "read_plan_commands", "select_trials", "write_summary", "schedule_s", "estimator_from", "run_excite"]

# EXCITE_COLUMNS (softseg.realtime.columns.EXCITE): the columns of a trial file after t_s, p_1..3_psi (measured by
# the low level), theta_deg (motion capture).
#: The states of a row; identification keeps ``run`` only.
ROW_STATES = ("run", "invalid", "hold", "safe")
#: The summary file of an excite run (beside the trial files).
EXCITE_SUMMARY = "excite.toml"
_PLAN_COLUMNS = PLAN_COLUMNS


@dataclass(frozen=True, eq=False)
class PlanCommands:
    """One trial of a plan as the rig plays it: ``p_cmd_psi[i]`` from ``t_s[i]`` until ``t_s[i + 1]``."""

    index: int
    file: str
    sha256: str
    t_s: np.ndarray
    p_cmd_psi: np.ndarray   # shape (n, 3)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def command_at(self, t: float) -> tuple[float, float, float]:
        """The command held at trial time ``t`` [s] (sample and hold)."""
        i = int(np.searchsorted(self.t_s, t + 1e-9, side="right")) - 1
        row = self.p_cmd_psi[min(max(i, 0), len(self.t_s) - 1)]
        return float(row[0]), float(row[1]), float(row[2])


def _read_plan_csv(path: Path, raw: bytes, p_max_psi: float) -> tuple[np.ndarray, np.ndarray]:
    """A plan's trial file: the header, then rows of five finite numbers, ``t_s`` from 0 increasing, every
    command in [0, ``p_max_psi``] (refused, not clamped: 1e6 psi used to be played as p_max)."""
    text = decode_utf8(path, raw)
    rows: list[list[float]] = []
    header = None
    for n, cells in csv_rows(path, text):
        if not cells or cells[0].startswith("#"):
            continue
        if header is None:
            header = tuple(c.strip() for c in cells)
            if header != _PLAN_COLUMNS:
                raise SoftsegError(f"{path}:{n}: the header must be {','.join(_PLAN_COLUMNS)}")
            continue
        if len(rows) >= MAX_PLAN_SAMPLES:   # the work-size rule: bounded while it is read
            raise SoftsegError(f"{path}:{n}: more than the {MAX_PLAN_SAMPLES} rows a plan may have")
        rows.append(_plan_row(path, n, cells, p_max_psi))
    if header is None:
        raise SoftsegError(f"{path}:1: the header must be {','.join(_PLAN_COLUMNS)}")
    if len(rows) < 2:
        raise SoftsegError(f"{path}: needs at least two rows of five finite numbers")
    data = np.array(rows, dtype=float)
    if data[0, 0] != 0.0 or not np.all(np.diff(data[:, 0]) > 0):
        raise SoftsegError(f"{path}: t_s must start at 0 and increase")
    return data[:, 0].copy(), data[:, 1:4].copy()


def _plan_row(path: Path, n: int, cells: list[str], p_max_psi: float) -> list[float]:
    if len(cells) != len(_PLAN_COLUMNS):
        raise SoftsegError(f"{path}:{n}: {len(cells)} cells, the header has {len(_PLAN_COLUMNS)}")
    row = []
    for name, cell in zip(_PLAN_COLUMNS, cells):
        try:
            x = float(cell)
        except ValueError:
            raise SoftsegError(f"{path}:{n}: {name} = {cell.strip()[:40]!r} is not a number") from None
        if not math.isfinite(x):
            raise SoftsegError(f"{path}:{n}: {name} = {cell.strip()} is not finite")
        if name.startswith("p_cmd") and not 0.0 <= x <= p_max_psi:
            raise SoftsegError(f"{path}:{n}: {name} = {cell.strip()} is outside [0, {p_max_psi:g}] psi (the plan's "
                               "p_max_psi and the rig's safety.p_max_psi): a plan's commands are played as written")
        row.append(x)
    return row


def _plan_index(toml_path: Path, td: object, seen: dict) -> tuple[int, str, str]:
    """(index, file, sha256) of a ``[[trial]]`` table; each index and file once."""
    if not isinstance(td, dict) or not all(k in td for k in ("index", "file", "sha256")):
        raise SoftsegError(f"{toml_path}: a [[trial]] table needs index, file and sha256")
    index, file, sha = td["index"], td["file"], td["sha256"]
    if isinstance(index, bool) or not isinstance(index, int) or not 1 <= index <= MAX_PLAN_TRIALS:
        raise SoftsegError(f"{toml_path}: [[trial]] index = {index!r} must be an integer in 1..{MAX_PLAN_TRIALS}")
    if not isinstance(file, str) or not isinstance(sha, str):
        raise SoftsegError(f"{toml_path}: [[trial]] {index}: file and sha256 must be strings")
    if Path(file).name != file:
        raise SoftsegError(f"{toml_path}: trial file {file!r} must be a plain file name")
    for key, value in (("index", index), ("file", file)):
        if (key, value) in seen:   # a second index 1 made --trials 1 play another trial's file
            raise SoftsegError(f"{toml_path}: [[trial]] {key} = {value!r} appears twice")
        seen[key, value] = True
    return index, file, sha


def read_plan_commands(folder, p_max_psi: float | None = None) -> tuple[dict, list[PlanCommands]]:
    """(plan.toml's top-level values, the trials' commands) of a plan folder; every file's SHA-256 checked.

    Every file is read bounded (:func:`softseg.files.read_bytes`: a regular file, a FIFO or a link to
    ``/dev/zero`` refused without a read), every command must lie in [0, p_max] (plan.toml's ``p_max_psi``,
    and ``p_max_psi`` when given: the rig's), each ``index`` and ``file`` once.
    """
    folder = Path(folder)
    toml_path = folder / "plan.toml"
    if not toml_path.exists():
        raise SoftsegError(f"{toml_path}: no such plan file (write one with softseg identify --plan DIR)")
    plan = read_toml(toml_path, "plan")
    tables = plan.get("trial")
    if not isinstance(tables, list) or not tables:
        raise SoftsegError(f"{toml_path}: no [[trial]] tables")
    if len(tables) > MAX_PLAN_TRIALS:
        raise SoftsegError(f"{toml_path}: {len(tables)} [[trial]] tables, more than the {MAX_PLAN_TRIALS} a plan may "
                           "have")
    limit = PLANT_RANGES["p_max_psi"].check(plan.get("p_max_psi", PLANT_RANGES["p_max_psi"].hi),
                                            f"{toml_path}: p_max_psi")
    limit = min(limit, p_max_psi) if p_max_psi is not None else limit
    trials: list[PlanCommands] = []
    seen: dict[tuple[str, object], bool] = {}
    for td in tables:
        index, file, sha = _plan_index(toml_path, td, seen)
        path = folder / file
        raw = read_bytes(path, "trial file")
        if hashlib.sha256(raw).hexdigest() != sha:
            raise SoftsegError(f"{path}: SHA-256 differs from the one plan.toml records (edited?)")
        t, p = _read_plan_csv(path, raw, limit)
        trials.append(PlanCommands(index, file, sha, t, p))
    return {k: v for k, v in plan.items() if not isinstance(v, list | dict)}, trials


def select_trials(trials: list[PlanCommands], wanted) -> list[PlanCommands]:
    """The trials numbered in ``wanted`` (e.g. ``"1,3,5"`` or ``[1, 3]``), in that order; None = all."""
    if wanted is None or wanted == "":
        return list(trials)
    if isinstance(wanted, str):
        try:
            wanted = [int(x) for x in wanted.split(",") if x.strip()]
        except ValueError:
            raise SoftsegError(f"--trials {wanted!r}: give trial numbers like 1,3,5") from None
    by = {t.index: t for t in trials}
    missing = [i for i in wanted if i not in by]
    if missing:
        raise SoftsegError(f"--trials: the plan has no trial {missing[0]} (it has {', '.join(map(str, by))})")
    return [by[i] for i in wanted]


@dataclass
class TrialRecord:
    """What happened in one trial (a table of ``excite.toml``)."""

    index: int
    file: str
    plan_sha256: str
    status: str = "running"          # "complete", "cut" (or "running" while it plays)
    reason: str = ""
    duration_s: float = 0.0          # of the plan
    t_end_s: float = 0.0             # trial time of the last row
    t_cut_local_s: float | None = None
    rows: dict = field(default_factory=lambda: dict.fromkeys(ROW_STATES, 0))


def write_summary(out_dir, records: list[TrialRecord], head: dict) -> Path:
    """``OUT/excite.toml`` (written whole and renamed: never half a file)."""
    path = Path(out_dir) / EXCITE_SUMMARY
    lines = ["# softseg rig excite: one [[trial]] per trial file; identification refuses status = \"cut\""]
    lines += [f"{k} = {toml_value(v)}" for k, v in head.items()]
    for r in records:
        lines.append("\n[[trial]]")
        vals = {"index": r.index, "file": r.file, "plan_sha256": r.plan_sha256, "status": r.status,
                "reason": r.reason, "duration_s": r.duration_s, "t_end_s": r.t_end_s}
        lines += [f"{k} = {toml_value(v)}" for k, v in vals.items()]
        lines += [f"rows_{k} = {v}" for k, v in r.rows.items()]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.write("\n".join(lines) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


class Exciter:
    """Per-frame logic of ``softseg rig excite`` (no sockets of its own), like :class:`~.highlevel.HighLevel`.

    Parameters
    ----------
    config : RigConfig
    trials : list of PlanCommands
        Played in this order, ``[excite] rest_s`` apart (at the safe pressure).
    estimator : ThetaEstimator-like
        ``update(x, y, z) -> (theta, theta_dot)`` and ``reset()``.
    sender : CommandSender-like
        ``send(pressures, flags) -> seq``.
    reports : ReportReceiver-like
        ``poll(timeout_s)`` and ``latest() -> (Report, age_s) | None``.
    out_dir : path
        Where the trial files and ``excite.toml`` go (each trial file must not exist yet).
    clock : callable
        The loop's monotonic clock [s] (``now`` of :meth:`on_frame` / :meth:`on_idle` comes from it).
    """

    def __init__(self, config, trials, estimator, sender, reports, out_dir, *, clock=time.monotonic,
                 head: dict | None = None):
        self.cfg, self.trials, self.est, self.tx, self.rx = config, list(trials), estimator, sender, reports
        self.out = Path(out_dir)
        self.clock = clock
        self.body = config.mocap.rigid_body_id
        self.p_max = config.safety.p_max_psi
        self.p_safe = (config.safety.p_safe_psi,) * 3
        self.timeout_s = config.safety.mocap_timeout_ms / 1e3
        self.period_s = 1.0 / config.mocap.rate_hz
        self.max_report_age_s = config.link.max_age_ms / 1e3
        self.limit_rad = math.radians(config.excite.bend_limit_deg)
        self.rest_s = config.excite.rest_s
        self.head = dict(head or {})
        self.records = [TrialRecord(tr.index, tr.file, tr.sha256, duration_s=tr.duration_s) for tr in self.trials]
        self.i = 0                       # the current trial
        self.phase = "start"             # "start", "trial", "rest", "done"
        self.rest_until = -math.inf
        self.t = 0.0                     # trial time of the last row [s]
        self.state = "wait"
        self.tel: TelemetryWriter | None = None
        self.t0_frame: float | None = None   # frame timestamp of the trial's first frame
        self.last_valid: float | None = None  # local time of the last valid frame
        self.last_frame_t = 0.0
        self.last_send = -math.inf
        self.last_p: tuple[float, ...] = self.p_safe
        self.counts = {"frames": 0, "invalid_frames": 0, "sent": 0, "send_errors": 0, "safe": 0}
        self.t0_local = clock()

    @property
    def done(self) -> bool:
        return self.phase == "done"

    # ---- the link ----
    def _send(self, p, flags=0) -> int:
        try:
            seq: int = self.tx.send(p, flags)
        except OSError:
            self.counts["send_errors"] += 1
            return -1
        self.counts["sent"] += 1
        return seq

    def _measured(self, now):
        """(pressures, applied seq, low state, report age [ms], usable) from the newest report."""
        self.rx.poll(0.0)
        latest = self.rx.latest()
        if latest is None:
            return (math.nan,) * 3, -1, "none", math.nan, False
        rep, age = latest
        ok = (age <= self.max_report_age_s and rep.state == "run" and rep.command_seq > 0
              and all(math.isfinite(x) for x in rep.pressures_psi))
        return rep.pressures_psi, rep.command_seq, rep.state, age * 1e3, ok

    # ---- trial sequencing ----
    def _begin_trial(self, ts: float) -> None:
        tr = self.trials[self.i]
        tel = self.cfg.telemetry
        self.tel = TelemetryWriter(self.out / tr.file, EXCITE_COLUMNS, flush_interval_s=tel.flush_interval_s,
                                   fsync_interval_s=tel.fsync_interval_s)
        self.t0_frame, self.t = ts, 0.0
        self.phase = "trial"
        self.est.reset()
        self._write_summary()

    def _end_trial(self, now: float, status: str, reason: str = "") -> None:
        rec = self.records[self.i]
        rec.status, rec.reason, rec.t_end_s = status, reason, self.t
        if status == "cut":
            seq = self._send(self.p_safe, FLAG_SAFE)
            rec.t_cut_local_s = now - self.t0_local
            rec.rows["safe"] += 1
            self._log(now, self.p_safe, math.nan, "safe", seq, -1, (math.nan,) * 3)
        if self.tel is not None:
            self.tel.close()
            self.tel = None
        self.i += 1
        self.state = "safe"
        self.last_valid = None
        if self.i >= len(self.trials):
            self.phase = "done"
        else:
            self.phase, self.rest_until = "rest", now + self.rest_s
        self._write_summary()

    def _write_summary(self) -> None:
        write_summary(self.out, self.records[:self.i + (1 if self.phase == "trial" else 0)], self.head)

    def _log(self, now, p, theta, state, seq, frame_no, tip, meas=None) -> None:
        if meas is None:
            meas = ((math.nan,) * 3, -1, "none", math.nan, False)
        pm, applied, low_state, age_ms, _ = meas
        assert self.tel is not None   # rows are logged during a trial only
        self.tel.log((self.t, *pm, math.degrees(theta), *p, state, seq, applied, low_state, age_ms, frame_no,
                      now - self.t0_local, *tip))

    # ---- per frame ----
    def on_frame(self, frame, now: float) -> bool:
        """Handle one frame; True if it sent a command of the plan."""
        rb = frame.rigid_body(self.body)
        ok = rb is not None and rb.tracking_valid and all(math.isfinite(x) for x in rb.position) \
            and math.isfinite(frame.timestamp)
        if not ok:
            self.counts["invalid_frames"] += 1
            self.on_idle(now)
            return False
        self.counts["frames"] += 1
        if self.phase == "rest" and now >= self.rest_until:
            self.phase = "start"
        if self.phase == "start":
            self._begin_trial(frame.timestamp)
        if self.phase != "trial":
            self._rest(now)
            return False
        tr, rec = self.trials[self.i], self.records[self.i]
        t = frame.timestamp - self.t0_frame
        if t > tr.duration_s + 1e-9:
            self._end_trial(now, "complete")
            self._rest(now)
            return False
        self.t, self.last_frame_t = t, t
        theta, _ = self.est.update(*rb.position)
        meas = self._measured(now)
        if math.isfinite(theta) and abs(theta) > self.limit_rad:
            self._end_trial(now, "cut", f"bend limit: |theta| = {math.degrees(abs(theta)):.4f} deg > "
                                        f"{self.cfg.excite.bend_limit_deg:g} deg at t = {t:.3f} s")
            return False
        p = tuple(min(max(x, 0.0), self.p_max) for x in tr.command_at(t))
        seq = self._send(p)
        self.last_send, self.last_valid, self.last_p = now, now, p
        state = "run" if meas[4] and math.isfinite(theta) else "invalid"
        self.state = "run"
        rec.rows[state] += 1
        self._log(now, p, theta, state, seq, frame.frame_number, rb.position, meas)
        return True

    def _rest(self, now: float) -> None:
        """Between trials (and after the last): FLAG_SAFE at the frame rate; reports drained (not kept)."""
        self.rx.poll(0.0)
        if now - self.last_send >= self.period_s * 0.999:
            self._send(self.p_safe, FLAG_SAFE)
            self.counts["safe"] += 1
            self.last_send = now
        self.state = "safe"

    def on_idle(self, now: float) -> None:
        """No valid frame: within the mocap timeout hold the last command, then end the trial (cut)."""
        if self.phase != "trial":
            if self.phase == "rest" and now >= self.rest_until:
                self.phase = "start"         # the next trial starts on the next valid frame
            self._rest(now)
            return
        if now - self.last_send < self.period_s * 0.999 or self.last_valid is None:
            return
        if now - self.last_valid > self.timeout_s:
            self._end_trial(now, "cut", f"motion capture lost for more than {self.cfg.safety.mocap_timeout_ms:g} ms"
                                        f" at t = {self.t:.3f} s")
            return
        self.t = self.last_frame_t + (now - self.last_valid)
        seq = self._send(self.last_p)
        self.last_send = now
        self.state = "hold"
        self.records[self.i].rows["hold"] += 1
        self._log(now, self.last_p, math.nan, "hold", seq, -1, (math.nan,) * 3, self._measured(now))

    def finish(self, n: int = 3) -> None:
        """Stop: a trial still playing is cut (stopped), then a few FLAG_SAFE commands."""
        if self.phase == "trial":
            self._end_trial(self.clock(), "cut", f"stopped at t = {self.t:.3f} s before the end of the trial")
        for _ in range(n):
            self._send(self.p_safe, FLAG_SAFE)
        self.state = "safe"
        self.phase = "done"


def schedule_s(trials, rest_s: float) -> float:
    """How long playing ``trials`` takes: their durations plus the rests between them [s]."""
    return sum(t.duration_s for t in trials) + rest_s * max(0, len(trials) - 1)


def estimator_from(config):
    """The bend from motion capture: the ThetaEstimator of rig.toml's [controller] params (or the defaults)."""

    cutoff = load_gains(config.controller.file or None).sensing.velocity_cutoff_hz
    return ThetaEstimator(load_nominal(config.controller.params or None), config.mocap.rate_hz, cutoff)


def run_excite(config, plan_dir, out_dir, *, trials=None, stop: threading.Event | None = None, key=None,
               client=None, sender=None, reports=None, clock=time.monotonic, realtime: bool = True,
               handle_signals: bool = True, log=print) -> dict:
    """Play the plan's trials on the rig and record them (``softseg rig excite``); returns the summary.

    ``client`` (NatNetClient-like), ``sender`` (CommandSender-like) and ``reports`` (ReportReceiver-like)
    may be injected; by default a NatNet client to ``[mocap]``, a CommandSender to the low level and a
    ReportReceiver bound to ``[high] bind:report_port``.  Ends after the last trial, on SIGINT/SIGTERM or
    ``stop`` (the trial playing is cut), or at the schedule plus 30 s of wall time.
    """
    import signal

    head, plan_trials = read_plan_commands(plan_dir, config.safety.p_max_psi)
    chosen = select_trials(plan_trials, trials)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clash = [t.file for t in chosen if (out / t.file).exists()] + \
        ([EXCITE_SUMMARY] if (out / EXCITE_SUMMARY).exists() else [])
    if clash:
        raise SoftsegError(f"{out / clash[0]}: already exists; give another --out (recorded trials are never "
                           "overwritten)")
    if not config.high.report_port:
        raise SoftsegError(f"{config.source}: high.report_port = 0: the low level sends no measured pressures; "
                           "set it (default 9871) on both Pis")
    stop = stop or threading.Event()
    msgs = try_realtime(config.high.rt_priority, config.high.cpu if config.high.cpu >= 0 else None) if realtime \
        else []
    for m in msgs:
        log(f"softseg rig excite: {m}")
    own = []
    if key is None and (sender is None or reports is None):
        key = load_key(config.link.key_file)
    if sender is None:
        sender = CommandSender(key, (config.low.host, config.low.command_port))
        own.append(sender)
    if reports is None:
        reports = ReportReceiver(key, (config.high.bind, config.high.report_port),
                                 max_age_s=config.link.max_age_ms / 1e3,
                                 future_tolerance_s=config.link.future_tolerance_ms / 1e3)
        own.append(reports)
    if client is None:
        m = config.mocap
        client = NatNetClient(m.server, local_address=m.local_address, multicast=m.multicast,
                              multicast_group=m.multicast_group, command_port=m.command_port,
                              data_port=m.data_port, version=config.natnet_version if m.multicast else None)
        own.append(client)
        if not m.multicast:
            info = client.connect(timeout_s=m.connect_timeout_s)
            log(f"softseg rig excite: connected to {info.name}")
    summary_head = {"plan": str(Path(plan_dir).resolve()), "plan_seed": head.get("seed", -1),
                    "config": config.source, "bend_limit_deg": config.excite.bend_limit_deg,
                    "rest_s": config.excite.rest_s, "mocap_timeout_ms": config.safety.mocap_timeout_ms}
    ex = Exciter(config, chosen, estimator_from(config), sender, reports, out, clock=clock, head=summary_head)
    old, stopped_by = {}, None
    if handle_signals and threading.current_thread() is threading.main_thread():
        def _on_signal(signum, frame):
            nonlocal stopped_by
            stopped_by = signal.Signals(signum).name
            stop.set()
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _on_signal)
    wall_end = clock() + schedule_s(chosen, config.excite.rest_s) + 30.0
    log(f"softseg rig excite: {len(chosen)} trials, about {schedule_s(chosen, config.excite.rest_s):.0f} s")
    try:
        wait = min(0.5 * ex.period_s, 0.02)
        while not stop.is_set() and not ex.done and clock() < wall_end:
            frame = client.receive(timeout_s=wait)
            now = clock()
            if frame is not None:
                ex.on_frame(frame, now)
            else:
                ex.on_idle(now)
    finally:
        ex.finish()
        for sig, h in old.items():
            signal.signal(sig, h)
        for obj in own:
            obj.close()
    return {"trials": [{"index": r.index, "file": r.file, "status": r.status, "reason": r.reason,
                        "rows": dict(r.rows)} for r in ex.records],
            "counts": dict(ex.counts), "stopped_by": stopped_by or ("stop" if stop.is_set() else "done"),
            "report_link": dict(getattr(reports, "counters", {})), "out": str(out), "realtime_refused": msgs}
