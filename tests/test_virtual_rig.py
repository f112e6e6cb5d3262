"""The virtual rig: FMU + emulated I2C + NatNet server, the unchanged high level (a process) and low level.

Real time: each test lasts as long as its scenario (20 s, 6 s, 6 s).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from softseg.design.scenario import load_scenario
from softseg.design.virtual_rig import run_virtual_rig
from softseg.realtime.telemetry import read_telemetry

pytestmark = pytest.mark.slow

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


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    p = tmp_path_factory.mktemp("scenario") / "object_short.toml"
    p.write_text(SHORT)
    return load_scenario(p)


def _states(path, col="state"):
    header, rows, _ = read_telemetry(path)
    i, t = header.index(col), header.index("t_s")
    return [(float(r[t]), r[i]) for r in rows]


def test_virtual_rig_agrees_with_the_offline_cosimulation(sim, short, tmp_path):
    offline = sim.run("smcwndos", short)
    res = run_virtual_rig(short, out_dir=tmp_path, sim=sim)
    m_off, m_vr = offline.metrics, res["metrics"]
    print(f"rmse offline {m_off['rmse_deg']:.4f} deg, virtual rig {m_vr['rmse_deg']:.4f} deg")
    assert abs(m_vr["rmse_deg"] - m_off["rmse_deg"]) <= 0.5
    # the same story: contact, compliance, recovery after the plate goes
    modes = set(res["result"].trace["mode"])
    assert {"normal", "compliant", "recovery"} <= modes
    assert (tmp_path / "trace.csv").exists() and "rmse_deg" in json.loads((tmp_path / "metrics.json").read_text())
    low = res["low"]
    assert low["stopped_by"] == "SIGTERM" and low["returncode"] == 0 and low["safe_written"]
    assert low["states"]["fault_i2c"] == low["states"]["fault_nonfinite"] == 0 and res["faults"]["dacs_at_safe_at_exit"]
    assert low["states"]["watchdog"] <= 0.01 * low["periods"]
    trace = res["result"].trace
    assert max(trace[f"p_cmd_{i}_psi"].max() for i in (1, 2, 3)) <= 25.0 + 1e-9
    assert res["high"]["counts"]["frames"] >= 0.98 * 20 * 120


def test_mocap_dropout_then_killed_high_level(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=6.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, faults={"mocap_dropout": (2.0, 2.5), "kill_high_at_s": 4.5})
    # dropout: the high level holds, then (after mocap_timeout_ms = 100) asks for safe, then resumes
    high = _states(tmp_path / "high.csv")
    during = [s for t, s in high if 2.0 < t < 2.5]
    assert "hold" in during and "safe" in during
    assert any(s == "run" for t, s in high if 2.6 < t < 4.4)
    low = _states(tmp_path / "low.csv")
    assert "safe_request" in {s for _, s in low}
    i_safe = max(i for i, (_, s) in enumerate(low) if s == "safe_request")
    assert any(s == "run" for _, s in low[i_safe:])        # back to run after the dropout
    # SIGKILL of the high level: the low level's watchdog takes it to p_safe
    ms = res["faults"]["safe_after_ms"]
    print(f"high level killed at t = {res['faults']['killed_at_s']:.3f} s: low level at p_safe after {ms:.1f} ms "
          f"(watchdog {res['faults']['watchdog_ms']:g} ms)")
    assert ms is not None and ms < 50.0
    assert res["low"]["states"]["watchdog"] > 0


def test_packet_loss_and_forged_and_replayed_commands(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=6.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim,
                          faults={"command_loss": 0.10, "inject_every": 25, "seed": 1})
    proxy = res["faults"]["proxy"]
    link = res["low"]["link"]
    n = proxy["forwarded"] + proxy["dropped"]
    assert 0.06 < proxy["dropped"] / n < 0.14
    assert proxy["forged"] > 20 and link["bad_mac"] == proxy["forged"]
    assert link["replayed"] + link["out_of_order"] == proxy["replayed"]
    assert link["accepted"] <= proxy["forwarded"]
    # the forged p_max commands never reached the DACs
    header, rows, _ = read_telemetry(tmp_path / "low.csv")
    i = header.index("p_cmd_1_psi")
    assert max(float(r[i]) for r in rows) < 25.0
    # 10 % loss: three lost in a row (0.1 %) trips the 25 ms watchdog only rarely; tracking is still good
    assert res["low"]["states"]["watchdog"] <= 0.02 * res["low"]["periods"]
    e = res["result"].trace["theta_deg"] - res["result"].trace["theta_ref_deg"]
    assert np.sqrt(np.mean(e[res["result"].trace["t_s"] < 5.0] ** 2)) < 1.0


def test_low_level_in_a_thread(sim, short, tmp_path):
    """The fallback: the low level in a thread of the virtual rig, on the emulated bus directly."""
    sc = dataclasses.replace(short, duration_s=3.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, low_process=False)
    assert res["low"]["stopped_by"] == "stop" and res["low"]["states"]["run"] > 300
    assert res["faults"]["dacs_at_safe_at_exit"] and res["metrics"]["rmse_deg"] < 0.5


# ---- more faults on the virtual rig (short runs) ---------------------------------------------------------
def _rmse(res, t_max=None):
    tr = res["result"].trace
    keep = tr["t_s"] <= (t_max if t_max is not None else tr["t_s"][-1])
    e = tr["theta_deg"][keep] - tr["theta_ref_deg"][keep]
    return float(np.sqrt(np.mean(e**2)))


@pytest.fixture(scope="module")
def clean(sim, short, tmp_path_factory):
    """A clean 3.5 s run of the virtual rig, for the fault runs to compare with."""
    sc = dataclasses.replace(short, duration_s=3.5)
    return sc, run_virtual_rig(sc, out_dir=tmp_path_factory.mktemp("clean"), sim=sim)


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
            elif msg_id == natnet.NAT_SERVERINFO:
                natnet.parse_server_info(pkt)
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


def test_malformed_natnet_packets(sim, clean, tmp_path):
    sc, ref = clean
    junk, left_out = _junk_packets()
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, faults={"natnet_junk": junk})
    sent = res["faults"]["natnet_junk_sent"]
    high = res["high"]
    malformed = high["natnet"]["malformed"]
    rm_clean, rm = _rmse(ref), _rmse(res)
    print(f"junk: {sent} sent ({left_out} candidates left out as parseable), high level counted {malformed} "
          f"malformed, {high['counts']['frames']} frames (clean {ref['high']['counts']['frames']}); "
          f"rmse {rm:.4f} deg (clean {rm_clean:.4f})")
    assert sent == len(junk) == 200
    assert high["stopped_by"] == "duration" and high["t_s"] >= sc.duration_s - 0.05     # it kept running
    assert sent - 3 <= malformed <= sent
    assert high["counts"]["frames"] >= 0.98 * sc.duration_s * 120
    assert abs(rm - rm_clean) <= 0.2 and abs(res["metrics"]["rmse_deg"] - ref["metrics"]["rmse_deg"]) <= 0.2


def test_low_level_telemetry_after_sigkill(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=3.0)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, faults={"kill_low_at_s": 2.0})
    f = res["faults"]
    assert f["low_returncode"] == -9 and res["low"]["returncode"] == -9
    t_kill = f["killed_low_at_low_clock_s"]
    header, rows, truncated = read_telemetry(tmp_path / "low.csv")
    assert all(len(r) == len(header) for r in rows)            # no partial row (a truncated last one is cut)
    t = np.array([float(r[header.index("t_s")]) for r in rows])
    period = 1.0 / 120.0
    gaps = np.diff(t)
    k = np.round((t - t[0]) / period).astype(int)
    skipped = [round(float(x), 3) for x in t[1:][np.diff(k) != 1]]
    print(f"low level SIGKILLed at FMU t = {f['killed_low_at_s']:.3f} s (low clock {t_kill:.3f} s): {len(rows)} rows, "
          f"last at {t[-1]:.3f} s ({(t_kill - t[-1]) * 1e3:.0f} ms before the kill), truncated={truncated}, "
          f"max gap {gaps.max() * 1e3:.1f} ms, deadlines skipped at t = {skipped} s")
    assert t[0] < 0.1 and t[-1] >= t_kill - 1.0 and t[-1] <= t_kill + 0.01
    # consecutive: no lost rows (a lost write would be a whole batch, ~flush_interval_s = 12 rows); a gap of
    # two periods is the loop skipping one deadline after an overrun (it keeps its grid: k stays an integer),
    # which --no-realtime does now and then, mostly while the high level's process starts (seen: 1-12 % of the
    # periods on this shared 2-core machine, alike before and after the deploy work; a lost write would show
    # as a gap of ~12 periods instead, which the gap bound catches)
    assert gaps.min() > 0.5 * period and gaps.max() < 2.5 * period
    assert np.all(np.abs((t - t[0]) / period - k) < 0.4) and np.sum(np.diff(k) == 2) <= 0.25 * len(rows)


def test_i2c_error_bursts_absorbed_by_retries(sim, clean, tmp_path):
    sc, ref = clean
    bursts = [(0.5 + 0.5 * i, 2) for i in range(6)]             # 2 failures every 0.5 s: retries (3 attempts)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, faults={"i2c_bursts": bursts})
    low = res["low"]
    rm_clean, rm = _rmse(ref), _rmse(res)
    print(f"i2c bursts {res['faults']['i2c_bursts_done']}: retries {low['i2c_retries']}, "
          f"rmse {rm:.4f} deg (clean {rm_clean:.4f})")
    assert len(res["faults"]["i2c_bursts_done"]) == len(bursts)
    assert low["stopped_by"] == "SIGTERM" and low["returncode"] == 0 and low["i2c_fault"] is None
    assert low["i2c_retries"] == 2 * len(bursts) and low["states"]["fault_i2c"] == 0
    assert low["states"]["watchdog"] <= 0.01 * low["periods"] and res["faults"]["dacs_at_safe_at_exit"]
    assert abs(rm - rm_clean) <= 0.2


def test_i2c_error_burst_beyond_the_retries(sim, short, tmp_path):
    sc = dataclasses.replace(short, duration_s=2.5)
    res = run_virtual_rig(sc, out_dir=tmp_path, sim=sim, faults={"i2c_bursts": [(1.5, 8)]})
    low = res["low"]
    t_fmu, _, _, t_low = res["faults"]["i2c_bursts_done"][0]
    print(f"i2c burst of 8 at FMU t = {t_fmu:.3f} s (low clock {t_low:.3f} s): {low['i2c_fault']}; "
          f"stopped_by {low['stopped_by']}, retries {low['i2c_retries']}")
    assert low["stopped_by"] == "i2c_fault" and low["final_state"] == "fault_i2c" and low["returncode"] == 1
    assert "failed after 3 attempt" in low["i2c_fault"] and low["states"]["fault_i2c"] == 1
    assert low["safe_written"] and res["faults"]["dacs_at_safe_at_exit"]
    assert low["states"]["run"] > 100                              # it was running before the burst
    header, rows, _ = read_telemetry(tmp_path / "low.csv")
    t_last = float(rows[-1][header.index("t_s")])
    assert t_low - 0.2 < t_last < t_low + 0.05                      # and stopped at the burst
