"""The virtual rig: the unchanged high- and low-level logic against the FMU.

Every fault test runs the lockstep rig (one simulated clock, in-memory network: exact counts, the same
trace for the same seed); one smoke test runs the real programs as processes over loopback with loose,
scheduling-independent assertions.  Timing figures of the real-time rig are in ``benchmarks/rig.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from softseg.design.simulation.scenario import load_scenario
from softseg.design.virtual.lockstep import LOW_PHASE_S, run_lockstep_rig
from softseg.design.virtual.virtual_rig import run_virtual_rig
from softseg.realtime.link import COUNTERS
from softseg.realtime.telemetry import read_telemetry

# object-like, shortened: the tip meets the plate at 8 deg on the way up (~6.3 s), the plate goes at 12 s
# while the reference holds its 12 deg peak (9..17 s), then the way down begins.
SHORT = """
name = "object-short"
duration_s = 20.0
[reference]
start_deg = 0.0
peak_deg = 12.0
rate_deg_s = 1.5
t_start_s = 1.0
hold_s = 8.0
[obstacle]
angle_deg = 8.0
remove_at_s = 12.0
"""
TIMING_COLUMNS = ("exec_us", "step_us")       # the programs' own CPU time per period: not simulated


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("scenario") / "object_short.toml"
    p.write_text(SHORT)
    return load_scenario(p)


def _telemetry(path):
    header, rows, truncated = read_telemetry(path)
    assert not truncated
    return header, rows


def _column(path, name, conv=float):
    header, rows = _telemetry(path)
    i = header.index(name)
    return [conv(r[i]) for r in rows]


def _states(path):
    return list(zip(_column(path, "t_s"), _column(path, "state", str)))


def _without_timing(path):
    header, rows = _telemetry(path)
    keep = [i for i, c in enumerate(header) if c not in TIMING_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


def _rmse(res, t_max=None):
    tr = res["result"].trace
    keep = tr["t_s"] <= (t_max if t_max is not None else tr["t_s"][-1])
    e = tr["theta_deg"][keep] - tr["theta_ref_deg"][keep]
    return float(np.sqrt(np.mean(e**2)))


def _receiver_model(delivered):
    """The receiver's sequence rules applied by hand to the network's log: (accepted, replayed, out_of_order).

    ``delivered`` is [(seq, arrival)] of the sender's own packets in sending order, read in arrival order
    (ties in sending order); the forged packets and the injected replays are counted apart by the tests.
    """
    order = sorted(range(len(delivered)), key=lambda i: (delivered[i][1], i))
    last, acc, rep, ooo = -1, 0, 0, 0
    for i in order:
        seq = delivered[i][0]
        if seq > last:
            last, acc = seq, acc + 1
        elif seq == last:
            rep += 1
        else:
            ooo += 1
    return acc, rep, ooo


# ---- lockstep: the clean run --------------------------------------------------------------------------

def test_lockstep_rig_agrees_with_the_offline_cosimulation(sim, short, tmp_path):
    offline = sim.run("smcwndos", short)
    res = run_lockstep_rig(short, out_dir=tmp_path, sim=sim)
    m_off, m_vr = offline.metrics, res["metrics"]
    print(f"rmse offline {m_off['rmse_deg']:.4f} deg, lockstep rig {m_vr['rmse_deg']:.4f} deg; NP {m_off['np']:.3f} "
          f"vs {m_vr['np']:.3f}")
    # the rig adds the link and the low level's half-step phase (~4 ms more delay than the offline loop)
    assert abs(m_vr["rmse_deg"] - m_off["rmse_deg"]) <= 0.05 and abs(m_vr["np"] - m_off["np"]) <= 0.02
    assert {"normal", "compliant", "recovery"} <= set(res["result"].trace["mode"])
    assert (tmp_path / "trace.csv").exists() and "rmse_deg" in json.loads((tmp_path / "metrics.json").read_text())
    low, high = res["low"], res["high"]
    n_frames = round(short.duration_s * 120) + 1
    assert high["counts"]["frames"] == n_frames == high["natnet"]["frames"] and high["counts"]["hold"] == 0
    assert low["stopped_by"] == "SIGTERM" and low["returncode"] == 0 and low["safe_written"]
    assert res["faults"]["dacs_at_safe_at_exit"]
    # every command of the run was taken (3 FLAG_SAFE at the end arrive together: two are superseded)
    assert low["link"]["accepted"] == high["counts"]["sent"] == n_frames + 3 and low["link"]["superseded"] == 2
    assert all(s == "run" for t, s in _states(tmp_path / "low.csv") if t < short.duration_s)
    assert max(res["result"].trace[f"p_cmd_{i}_psi"].max() for i in (1, 2, 3)) <= 25.0 + 1e-9


def test_lockstep_same_seed_same_trace(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=4.0)
    faults = {"command_loss": 0.2, "link_jitter_s": 0.012, "inject_every": 7, "seed": 5}
    a = run_lockstep_rig(sc, out_dir=tmp_path / "a", sim=sim, faults=faults)
    b = run_lockstep_rig(sc, out_dir=tmp_path / "b", sim=sim, faults=faults)
    c = run_lockstep_rig(sc, out_dir=tmp_path / "c", sim=sim, faults={**faults, "seed": 6})
    assert (tmp_path / "a" / "trace.csv").read_bytes() == (tmp_path / "b" / "trace.csv").read_bytes()
    for name in ("low.csv", "high.csv"):
        assert _without_timing(tmp_path / "a" / name) == _without_timing(tmp_path / "b" / name)
    assert a["low"]["link"] == b["low"]["link"] and a["faults"]["proxy"] == b["faults"]["proxy"]
    # another seed: another loss pattern, another trace
    assert c["faults"]["proxy"] != a["faults"]["proxy"]
    assert (tmp_path / "c" / "trace.csv").read_bytes() != (tmp_path / "a" / "trace.csv").read_bytes()


# ---- lockstep: the link under loss, forgery, replay and reordering ----------------------------------------

def test_lost_forged_and_replayed_commands_are_counted_exactly(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=6.0)
    res = run_lockstep_rig(sc, out_dir=tmp_path, sim=sim, faults={"command_loss": 0.10, "inject_every": 25, "seed": 1})
    proxy, link = res["faults"]["proxy"], res["low"]["link"]
    delivered = res["faults"]["link_delivered"]
    n = proxy["forwarded"] + proxy["dropped"]
    assert n == res["high"]["counts"]["sent"] and 0.06 < proxy["dropped"] / n < 0.14
    assert proxy["forged"] == n // 25 and link["bad_mac"] == proxy["forged"]          # every forgery refused
    assert link["replayed"] == proxy["replayed"] > 20                                  # every replay refused
    acc, rep, ooo = _receiver_model(delivered)
    assert (link["accepted"], link["out_of_order"]) == (acc, ooo) == (proxy["forwarded"], 0)
    # every datagram that reached the low level is in exactly one counter
    reached = proxy["forwarded"] + proxy["forged"] + proxy["replayed"]
    assert sum(link[c] for c in COUNTERS if c != "superseded") == reached
    # no sequence number taken twice: the low level's seq column only grows, and only with the sender's numbers
    seqs = _column(tmp_path / "low.csv", "seq", int)
    assert all(b >= a for a, b in zip(seqs, seqs[1:]))
    assert set(seqs) - {-1} <= {s for s, _ in delivered}
    # the forged 25 psi commands never reached the DACs
    assert max(_column(tmp_path / "low.csv", "p_cmd_1_psi")) < 25.0
    # three commands lost in a row (0.1 %) trip the 25 ms watchdog only rarely; tracking is still good
    assert res["low"]["states"]["watchdog"] <= 0.02 * res["low"]["periods"]
    assert _rmse(res, 5.0) < 1.0


def test_reordered_commands_are_refused_as_out_of_order_exactly(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=3.0)
    # up to 20 ms extra delay against 8.3 ms between commands: many arrive after a newer one
    res = run_lockstep_rig(sc, out_dir=tmp_path, sim=sim, faults={"link_jitter_s": 0.020, "seed": 3})
    link, delivered = res["low"]["link"], res["faults"]["link_delivered"]
    acc, rep, ooo = _receiver_model(delivered)
    print(f"reordering: {len(delivered)} delivered, {ooo} out of order by hand; receiver {link}")
    assert ooo > 50 and (link["accepted"], link["replayed"], link["out_of_order"]) == (acc, rep, ooo)
    assert link["stale"] == 0          # 20 ms < max_age_ms = 50


# ---- lockstep: motion capture and the high level ---------------------------------------------------------

def test_mocap_dropout_then_killed_high_level(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=6.0)
    res = run_lockstep_rig(sc, out_dir=tmp_path, sim=sim, faults={"mocap_dropout": (2.0, 2.5), "kill_high_at_s": 4.5})
    cfg_timeout_s, watchdog_ms = 0.1, res["faults"]["watchdog_ms"]
    # dropout: the high level holds the last command for mocap_timeout_ms (100), then asks for safe, then resumes
    high = _states(tmp_path / "high.csv")
    during = [(t, s) for t, s in high if 2.0 <= t < 2.5]
    holds = [t for t, s in during if s == "hold"]
    safes = [t for t, s in during if s == "safe"]
    assert holds and safes and max(holds) < min(safes) and max(holds) <= 2.0 + cfg_timeout_s + 1e-9
    assert min(safes) <= 2.0 + cfg_timeout_s + 1.0 / 120 + 1e-9
    assert any(s == "run" for t, s in high if 2.5 <= t < 2.6)
    low = _states(tmp_path / "low.csv")
    i_safe = max(i for i, (_, s) in enumerate(low) if s == "safe_request")
    assert any(s == "run" for _, s in low[i_safe:])                     # back to run after the dropout
    # the high level stops without a word at 4.5 s: the watchdog, then the safe slew, take the DACs to p_safe
    t_kill, ms = res["faults"]["killed_at_s"], res["faults"]["safe_after_ms"]
    header, rows = _telemetry(tmp_path / "low.csv")
    t_col, st_col = header.index("t_s"), header.index("state")
    last_run = [r for r in rows if r[st_col] == "run"][-1]
    p_last = [float(last_run[header.index(f"p_cmd_{i}_psi")]) for i in (1, 2, 3)]
    period_ms, step_psi = 1e3 / 120, 1000.0 / 120              # safe_slew_psi_s = 1000 per period of 1/120 s
    n_slew = math.ceil(max(abs(p - 1.0) for p in p_last) / step_psi)
    # by hand: the last command left at the last frame before the kill; the watchdog trips at the first period
    # more than watchdog_ms after it was taken, and the slew needs n_slew periods (the last lands on p_safe)
    t_taken = float(last_run[t_col])
    bound_ms = (t_taken - t_kill) * 1e3 + watchdog_ms + period_ms + (n_slew - 1) * period_ms + 1e-6
    print(f"high level stopped at {t_kill:.4f} s: DACs at p_safe after {ms:.2f} ms (by hand at most {bound_ms:.2f} "
          f"ms: watchdog {watchdog_ms:g} ms + {n_slew} slew periods from {max(p_last):.2f} psi)")
    assert ms is not None and watchdog_ms - period_ms <= ms <= bound_ms
    assert res["low"]["states"]["watchdog"] > 0 and res["high"]["stopped_by"] == "killed"


def _junk_packets(n=200, seed=7):
    """``n`` datagrams the NatNet client must count as malformed: truncated real frames, real headers with
    too short or garbled payloads, random bytes (candidates that would parse are left out, and counted)."""
    import random

    from softseg.realtime import natnet

    rng = random.Random(seed)

    def malformed(pkt):
        try:
            msg_id, _ = natnet.parse_header(pkt)
            if msg_id == natnet.NAT_FRAMEOFDATA:
                natnet.parse_frame(pkt, (4, 1))
            else:
                return False        # "ignored", not malformed
        except natnet.NatNetError:
            return True
        return False

    out, left_out = [], 0
    while len(out) < n:
        rb = natnet.RigidBody(1, (rng.uniform(-0.1, 0.1), rng.uniform(0.0, 0.2), rng.uniform(-0.1, 0.1)),
                              (0.0, 0.0, 0.0, 1.0), 0.0, True)
        real = natnet.build_frame(natnet.Frame(rng.randrange(10**6), rng.uniform(0, 10), [rb]), (4, 1))
        kind = rng.randrange(4)
        if kind == 0:                                   # a real frame cut short
            pkt = real[:rng.randrange(len(real))]
        elif kind == 1:                                 # a real frame's header, payload garbled
            pkt = real[:4] + bytes(rng.randrange(256) for _ in range(len(real) - 4))
        elif kind == 2:                                 # a real frame, header announcing more than there is
            pkt = real[:2] + (len(real) + rng.randrange(1, 1000)).to_bytes(2, "little") + real[4:]
        else:                                           # random bytes
            pkt = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        if malformed(pkt):
            out.append(pkt)
        else:
            left_out += 1
    return out, left_out


@pytest.fixture(scope="module")
def clean(sim, short, tmp_path_factory):
    """A clean 3.5 s lockstep run, for the fault runs to compare with."""
    sc = dataclasses.replace(short, duration_s=3.5)
    out = tmp_path_factory.mktemp("clean")
    return sc, run_lockstep_rig(sc, out_dir=out, sim=sim), out


def test_malformed_natnet_packets_change_nothing(sim, clean, tmp_path):
    sc, ref, ref_out = clean
    junk, left_out = _junk_packets()
    res = run_lockstep_rig(sc, out_dir=tmp_path, sim=sim, faults={"natnet_junk": junk})
    high = res["high"]
    print(f"junk: {res['faults']['natnet_junk_sent']} sent ({left_out} parseable candidates left out), "
          f"{high['natnet']['malformed']} counted malformed")
    assert res["faults"]["natnet_junk_sent"] == high["natnet"]["malformed"] == len(junk) == 200
    assert high["counts"] == ref["high"]["counts"] and high["stopped_by"] == "duration"
    assert (tmp_path / "trace.csv").read_bytes() == (ref_out / "trace.csv").read_bytes()


# ---- lockstep: the I2C bus -----------------------------------------------------------------------------

def test_i2c_error_bursts_absorbed_by_retries(sim, clean, tmp_path):
    sc, ref, ref_out = clean
    bursts = [(0.5 + 0.5 * i, 2) for i in range(6)]             # 2 failures every 0.5 s: retries (3 attempts)
    res = run_lockstep_rig(sc, out_dir=tmp_path, sim=sim, faults={"i2c_bursts": bursts})
    low = res["low"]
    assert len(res["faults"]["i2c_bursts_done"]) == len(bursts)
    assert low["stopped_by"] == "SIGTERM" and low["returncode"] == 0 and low["i2c_fault"] is None
    assert low["i2c_retries"] == 2 * len(bursts) and low["states"] == ref["low"]["states"]
    assert res["faults"]["dacs_at_safe_at_exit"]
    # a failed call has no effect on the devices and is retried at once: the plant sees the same commands
    assert (tmp_path / "trace.csv").read_bytes() == (ref_out / "trace.csv").read_bytes()


def test_i2c_error_burst_beyond_the_retries(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=2.5)
    res = run_lockstep_rig(sc, out_dir=tmp_path, sim=sim, faults={"i2c_bursts": [(1.5, 8)]})
    low = res["low"]
    t_burst = res["faults"]["i2c_bursts_done"][0][0]
    assert low["stopped_by"] == "i2c_fault" and low["final_state"] == "fault_i2c" and low["returncode"] == 1
    assert "failed after 3 attempt" in low["i2c_fault"] and low["states"]["fault_i2c"] == 1
    assert low["safe_written"] and res["faults"]["dacs_at_safe_at_exit"]
    # it ran every period up to the burst, then stopped in the first period after it
    t_fault = res["faults"]["i2c_fault_at_s"]
    assert t_burst < t_fault <= t_burst + 1.0 / 120
    t_low = _column(tmp_path / "low.csv", "t_s")
    assert len(t_low) == low["states"]["run"] and t_low[-1] < t_fault
    assert np.allclose(np.diff(t_low), 1.0 / 120) and abs(t_low[0] - LOW_PHASE_S) < 1e-12


# ---- the real programs as processes over loopback (smoke test) -----------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("signal_name", ["SIGKILL", "SIGTERM"])
def test_processes_over_loopback_reach_the_safe_output_when_the_high_level_ends(sim, short, tmp_path, signal_name):
    """``softseg rig low`` and ``softseg rig high`` as processes: they start, exchange commands, and the DACs go
    to p_safe after the high level is killed or terminated; the low level leaves them there on SIGTERM.
    Nothing here depends on how promptly the machine runs them (benchmarks/rig.py has the timing)."""
    sc = dataclasses.replace(short, duration_s=3.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim,
                          faults={"kill_high_at_s": 2.0, "kill_high_signal": signal_name})
    low, f = res["low"], res["faults"]
    assert low["link"]["accepted"] > 0 and low["link"]["bad_mac"] == 0 and low["states"]["run"] > 0
    assert f["safe_after_ms"] is not None, "the DACs did not reach p_safe after the high level ended"
    assert low["stopped_by"] == "SIGTERM" and low["returncode"] == 0 and low["safe_written"]
    assert f["dacs_at_safe_at_exit"]
    states = {s for _, s in _states(tmp_path / "low.csv")}
    assert ("watchdog" if signal_name == "SIGKILL" else "safe_request") in states
    if signal_name == "SIGTERM":
        assert res["high"].get("stopped_by") == "SIGTERM"
