"""softseg rig excite: the low level's reports, the open-loop trials on the lockstep rig, the rig's trial files.

Everything runs on simulated clocks (the lockstep rig) or on loopback sockets without timing bounds.
"""

from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest

from softseg import SoftsegError
from softseg.realtime.link import (
    PACKET_SIZE,
    REPORT_STATES,
    CommandReceiver,
    CommandSender,
    ReportReceiver,
    ReportSender,
    pack_report,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


# ---------------------------------------------------------------------------------------------------- the report link


@pytest.fixture
def report_rx():
    r = ReportReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.5)
    yield r
    r.close()


def _poll_until(rx, n_counted, timeout_s=5.0):
    """Poll until ``n_counted`` datagrams are in the counters (no timing assertion: only a bound on waiting)."""
    end = time.monotonic() + timeout_s
    while sum(v for k, v in rx.counters.items() if k != "superseded") < n_counted and time.monotonic() < end:
        rx.poll(0.05)


def test_report_layout_by_hand():
    data = pack_report(KEY, 7, 1234.5, "safe_request", 42, (1.5, 2.25, 3.0), 6.5)
    assert len(data) == PACKET_SIZE == 78
    magic, version, state, seq, t, cmd_seq, p1, p2, p3, age = struct.unpack("!4sBBQdQ3ff", data[:46])
    assert (magic, version, REPORT_STATES[state], seq, t, cmd_seq) == (b"SSGR", 1, "safe_request", 7, 1234.5, 42)
    assert (p1, p2, p3, age) == (1.5, 2.25, 3.0, 6.5)       # exact in float32


def test_report_round_trip_and_domain_separation(report_rx):
    cmd_rx = CommandReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.5)
    try:
        with ReportSender(KEY, report_rx.address, start_seq=10) as tx, \
                CommandSender(KEY, report_rx.address, start_seq=100) as cmd_to_report_port, \
                ReportSender(KEY, cmd_rx.address, start_seq=10) as report_to_command_port, \
                ReportSender(OTHER_KEY, report_rx.address, start_seq=50) as forger:
            assert tx.send_report("run", 1001, (1.0, 2.0, 3.0), 6.25) == 11
            _poll_until(report_rx, 1)
            rep, age = report_rx.latest()
            assert (rep.seq, rep.state, rep.command_seq, rep.pressures_psi, rep.command_age_ms) == \
                (11, "run", 1001, (1.0, 2.0, 3.0), 6.25)
            cmd_to_report_port.send((1.0, 1.0, 1.0))          # a command is never a report ...
            forger.send_report("run", 1, (9.0, 9.0, 9.0))
            _poll_until(report_rx, 3)
            assert report_rx.counters["bad_magic"] == 1 and report_rx.counters["bad_mac"] == 1
            report_to_command_port.send_report("run", 1, (1.0, 1.0, 1.0))   # ... nor a report a command
            _poll_until(cmd_rx, 1)
            assert cmd_rx.counters["bad_magic"] == 1 and cmd_rx.latest() is None
            with pytest.raises(Exception, match="reports"):
                tx.send((1.0, 1.0, 1.0))
    finally:
        cmd_rx.close()


def test_report_replay_order_and_staleness():
    now = [1000.0]
    rx = ReportReceiver(KEY, ("127.0.0.1", 0), max_age_s=0.05, clock=lambda: now[0])
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with ReportSender(KEY, rx.address, start_seq=0, clock=lambda: now[0]) as tx:
            tx.send_report("run", 5, (1.0, 1.0, 1.0))
            _poll_until(rx, 1)
            raw.sendto(pack_report(KEY, 1, now[0], "run", 5, (1.0, 1.0, 1.0)), rx.address)   # a replay
            raw.sendto(pack_report(KEY, 0, now[0], "run", 5, (1.0, 1.0, 1.0)), rx.address)   # older
            raw.sendto(pack_report(KEY, 9, now[0] - 1.0, "run", 5, (1.0, 1.0, 1.0)), rx.address)  # 1 s old
            _poll_until(rx, 4)
    finally:
        raw.close()
        rx.close()
    c = rx.counters
    assert (c["accepted"], c["replayed"], c["out_of_order"], c["stale"]) == (1, 1, 1, 1)


def test_rig_toml_excite_defaults_and_a_bad_value_in_one_line(tmp_path):
    from softseg.design.virtual.virtual_rig import CALIBRATION
    from softseg.realtime.rigconfig import load_rig_config

    base = tmp_path / "rig.toml"
    cal = "".join(f"{k} = {v!r}\n" for k, v in CALIBRATION.items())
    text = f"[i2c.calibration]\n{cal}[safety]\np_max_psi = 25.0\n"
    base.write_text(text)
    cfg = load_rig_config(base)
    assert (cfg.excite.bend_limit_deg, cfg.excite.rest_s, cfg.high.report_port, cfg.high.bind) == \
        (60.0, 30.0, 9871, "0.0.0.0")
    base.write_text(text + "[excite]\nbend_limit_deg = 120.0\n")
    with pytest.raises(SoftsegError, match=r"rig.toml: excite.bend_limit_deg = 120.0 must be in 0..90") as e:
        load_rig_config(base)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------------------------------------- the rig's files


def _write_rig_csv(path, t, theta, states, p=(1.0, 1.0, 5.0)):
    """A trial file as the rig writes it; ``theta`` in radians, written in degrees (docs/rig.md)."""
    lines = ["t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg,p_cmd_1_psi,p_cmd_2_psi,p_cmd_3_psi,state,seq"]
    for i, (ti, th, st) in enumerate(zip(t, theta, states)):
        pp = p[i] if np.ndim(p) == 2 else p
        lines.append(",".join(repr(float(x)) for x in (ti, pp[0], pp[1], pp[2], math.degrees(th)))
                     + f",1,1,5,{st},{i}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_hold_rows_counted_reversed_time_refused_by_line_gap_split(tmp_path):
    from softseg.design.identification import MAX_GAP_PERIODS, read_rig_trial

    n = 2400                                     # 20 s at 120 Hz
    t = np.arange(n) / 120.0
    theta = 0.01 * np.sin(t)
    states = ["run"] * n
    for i in range(1000, 1012):                  # 12 hold rows (bend unknown: NaN), as the high level logs them
        states[i] = "hold"
        theta[i] = math.nan
    states[0] = "invalid"
    states[-1] = "safe"
    tr = read_rig_trial(_write_rig_csv(tmp_path / "trial_01.csv", t, theta, states))
    assert tr.dropped == {"hold": 12, "invalid": 1, "safe": 1}
    # the 12 hold rows leave a step of 13 periods > MAX_GAP_PERIODS: two pieces, split where the gap is
    assert 13 > MAX_GAP_PERIODS
    assert tr.pieces == ((0, 999), (999, n - 2 - 12))
    assert tr.t_s[999] == t[1012] and tr.t_s.size == n - 14

    t_bad = t.copy()
    t_bad[1500] = t_bad[1498]                    # time goes backwards at data row 1500 = line 1502
    bad = _write_rig_csv(tmp_path / "trial_02.csv", t_bad, np.where(np.isnan(theta), 0.0, theta), ["run"] * n)
    with pytest.raises(SoftsegError) as e:
        read_rig_trial(bad)
    assert str(e.value).startswith(f"{bad}:1502: t_s = ") and "does not increase" in str(e.value)

    nan_in_run = theta.copy()
    nan_in_run[5] = math.nan                     # a NaN in a row the rig calls valid is still refused by line
    with pytest.raises(SoftsegError, match=r"trial_03.csv:7: NaN in column theta_deg"):
        read_rig_trial(_write_rig_csv(tmp_path / "trial_03.csv", t, nan_in_run, ["run"] * n))


def test_the_fit_uses_the_pieces(tmp_path):
    """A trial with a gap, fitted as two pieces, recovers the truth of the model that made it."""
    from softseg.design.identification import identify, load_trials, simulate_reduced
    from softseg.plant_fmu import Parameters

    truth = Parameters().replace(k=0.62, d=1.05, alpha=0.0255)
    t = np.arange(0, 30.0, 1 / 120.0)
    u = 3.0 + 2.0 * np.sin(2 * np.pi * 0.05 * t) + 1.5 * np.sin(2 * np.pi * 0.013 * t + 1.0)
    p = np.column_stack([np.ones_like(t), np.ones_like(t), 1.0 + u])
    theta = simulate_reduced(t, p, truth)
    states = ["run"] * t.size
    for i in range(1500, 1800):                  # 2.5 s without the body: the fit must not bridge it
        states[i] = "hold"
    theta_w = theta.copy()
    theta_w[1500:1800] = math.nan
    _write_rig_csv(tmp_path / "trial_01.csv", t, theta_w, states, p=p)
    trials = load_trials([tmp_path / "trial_01.csv"])
    assert trials[0].pieces == ((0, 1500), (1500, t.size - 300))
    res = identify(trials)
    for name in ("k", "d", "alpha"):
        assert res.nominal[name] == pytest.approx(getattr(truth, name), rel=1e-6)
    assert any("2 pieces" in n for n in res.notes) and any("300 hold" in n for n in res.notes)


def test_low_level_telemetry_is_refused_with_what_to_use(tmp_path):
    from softseg.design.identification import load_trials

    f = tmp_path / "low.csv"
    f.write_text("t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg,p_cmd_1_psi,p_cmd_2_psi,p_cmd_3_psi,p_target_1_psi,"
                 "p_target_2_psi,p_target_3_psi,state,seq,cmd_age_ms,exec_us\n0.0,1,1,1,nan,1,1,1,1,1,1,wait,-1,nan,1\n")
    with pytest.raises(SoftsegError, match=r"low.csv:1: the low level's telemetry .* softseg rig excite"):
        load_trials([f])
    from softseg.realtime.highlevel import HIGH_COLUMNS

    f = tmp_path / "high.csv"
    f.write_text("t_s,p_1_psi,p_2_psi,p_3_psi,theta_deg," + ",".join(HIGH_COLUMNS) + "\n")
    with pytest.raises(SoftsegError, match=r"high.csv:1: the controller's telemetry \(its p_1..3_psi are the "):
        load_trials([f])


def test_trace_csv_is_refused_as_a_result_not_data(tmp_path):
    from softseg.design.identification import load_trials
    from softseg.realtime.columns import TRACE_COLUMNS

    f = tmp_path / "trace.csv"
    f.write_text(",".join(TRACE_COLUMNS) + "\n")
    with pytest.raises(SoftsegError, match=r"trace.csv:1: a co-simulation or virtual-rig result .*not rig data"):
        load_trials([f])


def test_cli_excite_errors_are_one_line(tmp_path, capsys):
    from softseg.cli import main
    from softseg.design.virtual.virtual_rig import CALIBRATION

    rig = tmp_path / "rig.toml"
    cal = "".join(f"{k} = {v!r}\n" for k, v in CALIBRATION.items())
    rig.write_text(f"[high]\nreport_port = 0\n[i2c.calibration]\n{cal}[safety]\np_max_psi = 25.0\n")
    assert main(["rig", "excite", "--plan", str(tmp_path / "nope"), "--rig", str(rig)]) == 2
    err = capsys.readouterr().err
    assert "nope/plan.toml: no such plan file" in err and len(err.strip().splitlines()) == 1
    assert main(["rig", "virtual", "--excite", str(tmp_path / "nope")]) == 2
    assert "needs --out DIR" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------- the lockstep rig


@pytest.fixture(scope="module")
def plan_dir(tmp_path_factory):
    from softseg.design.identification.excitation import write_plan

    return write_plan(tmp_path_factory.mktemp("plan") / "plan", kind="draft", n_trials=2, duration_s=12.0, seed=4)


@pytest.fixture(scope="module")
def clean_run(plan_dir, sim, tmp_path_factory):
    from softseg.design.virtual.lockstep import run_lockstep_excite

    return run_lockstep_excite(plan_dir, tmp_path_factory.mktemp("excite") / "out", sim=sim)


def _read(path):
    import csv

    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return rows


def test_played_plan_reproduces_the_commanded_pressures(clean_run, plan_dir):
    """Trial file = the plan's sample-and-hold commands; the low level applies them; the DACs to one code."""
    from softseg.design.identification.excitation import load_plan
    from softseg.design.virtual.virtual_rig import CALIBRATION

    plan = load_plan(plan_dir)
    out = clean_run["out"]
    assert [r["status"] for r in clean_run["trials"]] == ["complete", "complete"]
    low = _read(out / "rig" / "low.csv")
    low_by_seq = {}
    for r in low:
        if r["state"] == "run":
            low_by_seq.setdefault(int(r["seq"]), []).append(r)
    lsb_psi = CALIBRATION["dac_vref_v"] / 4096 * CALIBRATION["opamp_gain"] / CALIBRATION["reg_volts_per_psi"]
    dac_by_t = {round(row[0] * 120): row[8:11] for row in clean_run["rows"]}    # regulator commands at frames
    n_checked = 0
    for tr in plan.trials:
        rows = _read(out / tr.file)
        run = [r for r in rows if r["state"] == "run"]
        assert len(run) >= 12 * 120 - 1
        t_start = float(rows[0]["t_local_s"])
        for r in run:
            t = float(r["t_s"])
            i = int(np.searchsorted(tr.t_s, t + 1e-9, side="right")) - 1     # sample and hold of the plan
            sent = [float(r[f"p_cmd_{c}_psi"]) for c in (1, 2, 3)]
            assert sent == pytest.approx(tr.p_cmd_psi[i], abs=1e-11)       # written with 12 digits
            applied = low_by_seq[int(r["seq"])]
            for a in applied:                                               # the slew limit never binds here
                assert [float(a[f"p_cmd_{c}_psi"]) for c in (1, 2, 3)] == pytest.approx(sent, abs=1e-11)
            # the next frame's FMU step runs on the DAC codes of this command
            dac = dac_by_t.get(round((t_start + t) * 120) + 1)
            if dac is not None:
                assert np.max(np.abs(np.array(dac) - sent)) <= lsb_psi / 2 + 1e-9
                n_checked += 1
    assert n_checked >= 2 * 12 * 120 - 4


def test_rest_between_trials_at_the_safe_pressure(clean_run):
    low = _read(clean_run["out"] / "rig" / "low.csv")
    t_end_1 = 12.0 + 1 / 120.0
    rest = [r for r in low if t_end_1 + 0.1 < float(r["t_s"]) < t_end_1 + 1.9]
    assert rest and all(r["state"] == "safe_request" for r in rest)
    assert all(float(r[f"p_cmd_{c}_psi"]) == 1.0 for r in rest for c in (1, 2, 3))


def test_bend_limit_ends_the_trial_at_the_safe_pressure_flagged_and_refused(plan_dir, sim, tmp_path):
    from softseg.design.identification import load_trials
    from softseg.design.virtual.lockstep import LOW_PHASE_S, run_lockstep_excite

    limit = 3.0
    res = run_lockstep_excite(plan_dir, tmp_path / "out", sim=sim, trials="2", excite={"bend_limit_deg": limit})
    (rec,) = res["trials"]
    assert rec["status"] == "cut" and rec["reason"].startswith("bend limit: |theta| = ")
    rows = _read(tmp_path / "out" / "trial_02.csv")
    theta = [math.radians(float(r["theta_deg"])) for r in rows if r["state"] == "run"]
    assert max(abs(x) for x in theta) <= math.radians(limit) <= math.radians(
        float(rec["reason"].split("= ")[1].split()[0]) + 5e-5)          # the frame beyond the limit: not a run row
    assert rows[-1]["state"] == "safe" and rec["rows"]["safe"] == 1
    # the low level: FLAG_SAFE in its next period, then the safe slew (1000 psi/s) to p_safe = 1 psi
    t_cut = rec["t_cut_local_s"]
    low = _read(tmp_path / "out" / "rig" / "low.csv")
    before = [r for r in low if float(r["t_s"]) < t_cut][-1]
    p_before = max(float(before[f"p_cmd_{c}_psi"]) for c in (1, 2, 3))
    n_ramp = math.ceil((p_before - 1.0) / (1000.0 / 120.0) - 1e-12)
    safe = next(r for r in low if float(r["t_s"]) > t_cut and all(float(r[f"p_cmd_{c}_psi"]) == 1.0 for c in (1, 2, 3)))
    t_safe_expected = t_cut + LOW_PHASE_S + (n_ramp - 1) / 120.0
    assert float(safe["t_s"]) == pytest.approx(t_safe_expected, abs=1e-9)
    assert (float(safe["t_s"]) - t_cut) * 1e3 <= 25.0            # within the watchdog time
    assert res["faults"]["dacs_at_safe_at_exit"]
    with pytest.raises(SoftsegError) as e:
        load_trials(tmp_path / "out")
    assert "trial_02.csv: cut short (bend limit" in str(e.value) and "--allow-cut" in str(e.value)
    assert load_trials(tmp_path / "out", allow_cut=True)[0].name == "trial_02.csv"


def test_mocap_loss_holds_then_cuts_and_a_short_dropout_is_split(plan_dir, sim, tmp_path):
    from softseg.design.identification import identify, load_trials
    from softseg.design.virtual.lockstep import run_lockstep_excite
    from softseg.plant_fmu import Parameters

    # no body for 50 ms (< the 95 ms timeout): 6 hold rows, the trial goes on and is split at the gap
    res = run_lockstep_excite(plan_dir, tmp_path / "short", sim=sim, trials="1", safety={"mocap_timeout_ms": 95.0},
                              faults={"mocap_dropout": (5.0, 5.05)})
    (rec,) = res["trials"]
    assert rec["status"] == "complete" and rec["rows"]["hold"] == 6
    (tr,) = load_trials(tmp_path / "short")
    assert tr.dropped["hold"] == 6 and len(tr.pieces) == 2
    fit = identify([tr])
    for name in ("k", "d", "alpha"):                              # the FMU's Parameters(), the documented plant
        assert fit.nominal[name] == pytest.approx(getattr(Parameters(), name), rel=0.02)
    # no body for 0.5 s: holds while within 95 ms (11 frames of 1/120 s), then FLAG_SAFE and the trial is cut
    res = run_lockstep_excite(plan_dir, tmp_path / "long", sim=sim, trials="1", safety={"mocap_timeout_ms": 95.0},
                              faults={"mocap_dropout": (5.0, 5.5)})
    (rec,) = res["trials"]
    assert rec["status"] == "cut" and rec["reason"].startswith("motion capture lost for more than 95 ms")
    assert rec["rows"]["hold"] == math.floor(0.095 * 120)
    with pytest.raises(SoftsegError, match="trial_01.csv: cut short \\(motion capture lost"):
        load_trials(tmp_path / "long")


def test_run_excite_with_injected_client_sender_and_reports(plan_dir, tmp_path):
    """run_excite's loop (the Pi's entry point) on a simulated clock with stand-ins for the network."""
    from softseg.design.virtual.virtual_rig import CALIBRATION
    from softseg.realtime import natnet
    from softseg.realtime.excite import run_excite
    from softseg.realtime.link import Report
    from softseg.realtime.rigconfig import rig_config_from_dict

    cfg = rig_config_from_dict({"i2c": {"calibration": dict(CALIBRATION)}, "safety": {"p_max_psi": 25.0},
                                "excite": {"rest_s": 0.5}}, base=tmp_path)
    clock = [0.0]

    class Client:
        n = 0

        def receive(self, timeout_s):
            clock[0] += 1 / 120.0
            self.n += 1
            rb = natnet.RigidBody(1, (0.0, 0.0, 0.22), (0.0, 0.0, 0.0, 1.0), 0.0, True)
            return natnet.Frame(self.n, clock[0], [rb])

    class Sender:
        sent = []

        def send(self, p, flags=0):
            self.sent.append((tuple(p), flags))
            return len(self.sent)

    class Reports:
        counters = {}

        def poll(self, timeout_s=0.0):
            return 0

        def latest(self):
            return Report(1, 0.0, "run", 1, (1.0, 1.0, 1.0), 0.0, 0.0), 0.001

    res = run_excite(cfg, plan_dir, tmp_path / "out", client=Client(), sender=Sender(), reports=Reports(),
                     clock=lambda: clock[0], realtime=False, handle_signals=False, log=lambda m: None)
    assert [t["status"] for t in res["trials"]] == ["complete", "complete"] and res["stopped_by"] == "done"
    assert res["trials"][0]["rows"] == {"run": 12 * 120 + 1, "invalid": 0, "hold": 0, "safe": 0}
    assert Sender.sent[-1][1] == 1 and Sender.sent[-3:] == [((0.0, 0.0, 0.0), 1)] * 3   # FLAG_SAFE, p_safe 0
    with pytest.raises(SoftsegError, match="trial_01.csv: already exists"):
        run_excite(cfg, plan_dir, tmp_path / "out", client=Client(), sender=Sender(), reports=Reports(),
                   clock=lambda: clock[0], realtime=False, handle_signals=False, log=lambda m: None)


def test_run_low_reports_every_period_over_loopback(tmp_path):
    """The low level's real path: one authenticated report per period to [high] host:report_port."""
    from softseg.design.virtual.i2c_emulator import RigDevices
    from softseg.design.virtual.virtual_rig import CALIBRATION
    from softseg.realtime.lowlevel import run_low
    from softseg.realtime.rigconfig import rig_config_from_dict

    rx = ReportReceiver(KEY, ("127.0.0.1", 0), max_age_s=60.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        cmd_port = s.getsockname()[1]
    cfg = rig_config_from_dict({"high": {"host": "127.0.0.1", "report_port": rx.address[1]},
                                "low": {"bind": "127.0.0.1", "command_port": cmd_port},
                                "i2c": {"calibration": dict(CALIBRATION)}, "safety": {"p_max_psi": 25.0}},
                               base=tmp_path)
    try:
        stats = run_low(cfg, RigDevices(cfg.calibration).bus, key=KEY, telemetry_path="", n_periods=20,
                        realtime=False, handle_signals=False, log=lambda m: None)
        _poll_until(rx, 20)
        rep, _ = rx.latest()
    finally:
        rx.close()
    assert stats["report_errors"] == 0 and stats["periods"] == 20
    assert rx.counters["accepted"] == 20 and rx.counters["bad_mac"] == 0
    assert rep.state == "wait" and rep.command_seq == 0           # no command yet: at the safe output
