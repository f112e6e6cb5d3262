"""Robustness sweeps over the uncertainty box on Dask (softseg.design.sweep, softseg sweep)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from softseg.cli import main
from softseg.design.simulation.scenario import PlantOverride, load_scenario
from softseg.design.sweep import (
    FORMAT_VERSION,
    METRICS,
    SUMMARY_METRICS,
    box_samples,
    read_sweep,
    run_sweep,
    summarize,
)
from softseg.design.sweep.execute import _FmuBlob, _local_fmu
from softseg.design.sweep.sampling import CORNERS as _CORNERS
from softseg.design.tuning.loop import uncertainty_corners
from softseg.errors import SoftsegError
from softseg.plant_fmu import Parameters
from softseg.realtime.gains import Bounds

SEED = 3
N_REF = 40           # random plants in the serial reference (the sweeps use prefixes of it)
CONTROLLER = "smcwndos"
# 8 s of the object experiment squeezed: touch at ~2.5 s, plate gone at 3.5 s; ~40 ms a run.  With the
# default gains the soft-light-strong corner of the draft's box diverges on it (the FMU refuses a step).
SHORT = """name = "short"
duration_s = 8.0
[reference]
peak_deg = 8.0
rate_deg_s = 2.0
t_start_s = 0.5
hold_s = 2.0
[obstacle]
angle_deg = 5.0
remove_at_s = 3.5
"""
DIRECT = ("np", "mpo_deg", "rmse_deg", "max_pressure_psi", "saturation_fraction", "contact_onset_s",
          "contact_detected_s", "recovered_s")


@pytest.fixture(scope="module")
def short(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scenario") / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture(scope="module")
def reference(sim, short):
    """id -> (k, d, alpha, status, raw metrics or error): a plain loop of CoSimulation.run, no sweep code.

    A corner the static reach rule (softseg.design.tuning.box, checked by hand in tuning/test_box.py) says cannot do
    the task is "infeasible" with that reason, not run (the draft's stiff-weak corners: 5.3 deg < the 8 deg
    peak)."""
    from softseg.design.simulation.cosim import plant_parameters
    from softseg.design.tuning.box import infeasible_reason

    sc = load_scenario(short)
    P, B = Parameters(), Bounds()
    u = np.random.default_rng(SEED).uniform(-1.0, 1.0, size=(N_REF, 3))
    plants = {f"random:{i}": (P.k + B.delta_k * a, P.d + B.delta_d * b, P.alpha + B.delta_alpha * c)
              for i, (a, b, c) in enumerate(u)}
    plants.update({f"corner:{name}": (q.k, q.d, q.alpha) for name, q in uncertainty_corners(P, B).items()
                   if name != "nominal"})
    out = {}
    for sid, (k, d, alpha) in plants.items():
        run_sc = PlantOverride(k=k, d=d, alpha=alpha)
        why = infeasible_reason(plant_parameters(P, _with_plant(sc, run_sc)), sc)
        if sid.startswith("corner:") and why:
            out[sid] = (k, d, alpha, "infeasible", why)
            continue
        res = sim.run(CONTROLLER, _with_plant(sc, run_sc))
        if res.status == "diverged":
            out[sid] = (k, d, alpha, "diverged", res.diverged_reason)
        else:                     # ok or failed (the task verdict: its metrics stay, its reasons the error)
            out[sid] = (k, d, alpha, res.status, res.metrics)
    return out


def _with_plant(sc, plant):
    import dataclasses

    return dataclasses.replace(sc, plant=plant)


def _counts(reference, ids, **changes):
    """The statuses the plain loop gave these samples, counted (with some replaced: an injected error)."""
    out = dict.fromkeys(("ok", "failed", "diverged", "error", "infeasible"), 0)
    for i in ids:
        out[changes.get(i, reference[i][3])] += 1
    return out


def _assert_matches(records, reference):
    """Every record equals its serial reference run: plant, status and metrics, bit for bit."""
    for rec in records:
        k, d, alpha, status, ref = reference[rec["id"]]
        assert (rec["k"], rec["d"], rec["alpha"]) == (k, d, alpha), rec["id"]
        assert rec["status"] == status, (rec["id"], rec["error"])
        if status in ("ok", "failed"):
            m = rec["metrics"]
            for key in DIRECT:
                assert m[key] == ref[key], (rec["id"], key)
            assert m["chatter_deg"] == ref["chatter"]["amplitude_deg"]
            assert m["chatter_hz"] == ref["chatter"]["frequency_hz"]
            assert rec["error"] == (None if status == "ok" else " ".join("; ".join(ref["failures"]).split()))
        else:
            assert rec["metrics"] is None and rec["error"] == ref


@pytest.fixture(scope="module")
def cluster_sweep(tmp_path_factory, fmu2, short):
    """6 random plants + the 8 corners on a LocalCluster of 2 worker processes."""
    out = tmp_path_factory.mktemp("sweep") / "sweep.jsonl"
    r = run_sweep(CONTROLLER, short, out, samples=6, corners=True, seed=SEED, workers=2, fmu=fmu2, progress=False)
    return r, out


# --------------------------------------------------------------------------- sampling
def test_samples_are_seeded_prefix_stable_and_inside_the_box():
    a, b = box_samples(50, seed=7), box_samples(20, seed=7)
    assert a[:20] == b
    assert box_samples(5, seed=8) != box_samples(5, seed=8 + 1)
    P, B = Parameters(), Bounds()
    for s in a:
        assert abs(s.k - P.k) <= B.delta_k and abs(s.d - P.d) <= B.delta_d and abs(s.alpha - P.alpha) <= B.delta_alpha
    # the report's historical loop: three scalar draws per plant from default_rng(seed)
    rng = np.random.default_rng(7)
    assert [(s.k, s.d, s.alpha) for s in a[:3]] == [
        (P.k + B.delta_k * rng.uniform(-1, 1), P.d + B.delta_d * rng.uniform(-1, 1),
         P.alpha + B.delta_alpha * rng.uniform(-1, 1)) for _ in range(3)]
    corners = box_samples(0, corners=True)
    assert [c.id for c in corners] == [f"corner:{n}" for n in _CORNERS]
    assert {c.id[7:]: (c.k, c.d, c.alpha) for c in corners} == {
        n: (q.k, q.d, q.alpha) for n, q in uncertainty_corners().items() if n != "nominal"}


# --------------------------------------------------------------------------- LocalCluster = serial
def test_local_cluster_gives_the_serial_metrics(cluster_sweep, reference):
    r, out = cluster_sweep
    assert r.workers == 2 and r.where == "LocalCluster" and r.n_run == 14 and r.n_skipped == 0
    f = read_sweep(out)
    assert f.header["controller"] == CONTROLLER and f.header["seed"] == SEED and f.n_cut == 0
    ids = [rec["id"] for rec in f.records]
    assert ids == [f"random:{i}" for i in range(6)] + [f"corner:{n}" for n in _CORNERS]
    _assert_matches(f.records, reference)
    assert r.counts == _counts(reference, ids) and r.counts["failed"] >= 1 and r.counts["infeasible"] == 2
    # every line is one JSON object: the header, then one per sample
    lines = out.read_text().splitlines()
    assert len(lines) == 15 and all(isinstance(json.loads(line), dict) for line in lines)


def test_a_sample_that_fails_its_task_is_recorded_not_fatal(cluster_sweep, reference):
    """Over the draft's wide box some plants do not do the short task with the hand-tuned gains: each is recorded
    "failed" with the verdict's reasons and its metrics (the evidence), and the sweep goes on."""
    _, out = cluster_sweep
    recs = {rec["id"]: rec for rec in read_sweep(out).records}
    bad = [rec for rec in recs.values() if rec["status"] == "failed"]
    assert bad and all(rec["error"] and rec["metrics"]["rmse_deg"] is not None for rec in bad)
    for rec in bad:
        assert rec["error"] == " ".join("; ".join(reference[rec["id"]][4]["failures"]).split())


def test_an_exception_is_recorded_and_the_sweep_goes_on(tmp_path, sim, short, reference):
    victim = box_samples(4, seed=SEED)[1]

    class Flaky:  # a CoSimulation that raises something unexpected on one plant
        fmu_path = sim.fmu_path

        def run(self, controller, scenario, *args, **kw):
            if scenario.plant.k == victim.k:
                raise RuntimeError("boom")
            return sim.run(controller, scenario, *args, **kw)

    out = tmp_path / "flaky.jsonl"
    r = run_sweep(CONTROLLER, short, out, samples=4, seed=SEED, workers=0, sim=Flaky(), progress=False)
    assert r.counts == _counts(reference, [f"random:{i}" for i in range(4)], **{victim.id: "error"})
    recs = {rec["id"]: rec for rec in read_sweep(out).records}
    assert recs[victim.id]["status"] == "error" and recs[victim.id]["error"] == "RuntimeError: boom"
    _assert_matches([rec for rid, rec in recs.items() if rid != victim.id], reference)


def test_an_existing_scheduler(tmp_path, fmu2, short, reference):
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        r = run_sweep(CONTROLLER, short, tmp_path / "remote.jsonl", samples=3, seed=SEED,
                      scheduler=cluster.scheduler_address, fmu=fmu2, progress=False)
    assert r.where == cluster.scheduler_address and r.workers == 1
    assert r.counts == _counts(reference, [f"random:{i}" for i in range(3)])
    _assert_matches(read_sweep(r.path).records, reference)


KILLER = """# Dask worker preload: the worker process dies (as on a segfault in the FMU) on random sample 1
import os

import softseg.design.sweep.execute as sweep

if not hasattr(sweep, "_undying_run_one"):  # the preload may be executed more than once
    sweep._undying_run_one = sweep._run_one


def _dying(job, sample, sim, worker):
    if sample.index == 1:
        os._exit(13)
    return sweep._undying_run_one(job, sample, sim, worker)


sweep._run_one = _dying
"""


def test_a_sample_that_kills_its_worker_is_recorded(tmp_path, fmu2, short, reference):
    import dask
    from distributed import Client, LocalCluster

    preload = tmp_path / "killer.py"
    preload.write_text(KILLER)
    # a task is declared lost at the first worker death (default: after 3), to keep the test short
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                          preload=[str(preload)]) as cluster, Client(cluster) as client:
            r = run_sweep(CONTROLLER, short, tmp_path / "killed.jsonl", samples=3, seed=SEED, client=client,
                          fmu=fmu2, batch_size=3, progress=False)
    assert r.counts == _counts(reference, [f"random:{i}" for i in range(3)], **{"random:1": "error"})
    recs = {rec["id"]: rec for rec in read_sweep(r.path).records}
    assert recs["random:1"]["status"] == "error" and "KilledWorker" in recs["random:1"]["error"]
    _assert_matches([recs["random:0"], recs["random:2"]], reference)  # the batch's other samples, rerun alone


def test_the_fmu_reaches_a_worker_without_the_file(tmp_path, fmu2, monkeypatch):
    import hashlib

    data = Path(fmu2).read_bytes()
    blob = _FmuBlob(str(tmp_path / "not-on-this-worker" / "segment.fmu"), hashlib.sha256(data).hexdigest(), data)
    monkeypatch.setattr("softseg.design.sweep.execute._worker_dir", lambda: tmp_path / "worker")
    path = _local_fmu(blob)
    assert path.parent == tmp_path / "worker" / "softseg-fmu" and path.read_bytes() == data
    assert _local_fmu(blob) == path  # written once, then reused
    same = _FmuBlob(str(fmu2), blob.sha256, data)
    assert _local_fmu(same) == Path(fmu2)  # the client's path when it holds the same file


# --------------------------------------------------------------------------- resume after a kill
def _cli(*args):
    return [sys.executable, "-m", "softseg.cli", *args]


def test_resume_after_a_kill_loses_nothing_and_duplicates_nothing(tmp_path, fmu2, short, reference):
    out = tmp_path / "killed.jsonl"
    n = N_REF
    args = ["sweep", "--controller", CONTROLLER, "--scenario", str(short), "--samples", str(n), "--corners",
            "--seed", str(SEED), "--workers", "1", "--batch-size", "1", "--fmu", str(fmu2), "--out-file", str(out)]
    # its own session, so that SIGKILL reaches the CLI and its worker processes
    proc = subprocess.Popen(_cli(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and out.read_bytes().count(b"\n") >= 1 + 5:
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the sweep finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
    lines = [line for line in out.read_bytes().splitlines(keepends=True) if line.endswith(b"\n")]
    assert 1 + 5 <= len(lines) < 1 + n + 8
    # a kill in the middle of a write: the last record cut short
    cut = lines[-1]
    out.write_bytes(b"".join(lines[:-1]) + cut[: len(cut) // 2])
    cut_id = json.loads(cut)["id"]
    assert read_sweep(out).n_cut == 1

    again = subprocess.run(_cli(*args), capture_output=True, text=True, timeout=300)
    # exit 1 with the count: over the draft's box some samples do not do the task (the reference's count)
    bad = sum(v[3] in ("failed", "diverged") for v in reference.values())
    assert again.returncode == (1 if bad else 0), again.stderr
    assert not bad or f"softseg: {bad} of {len(reference) - 2} samples did not do their task" in again.stderr
    done_before = len(lines) - 2
    assert f"{done_before} already in the file" in again.stdout
    records = [json.loads(line) for line in out.read_text().splitlines()[1:]]  # every line whole again
    ids = [rec["id"] for rec in records]
    assert len(ids) == len(set(ids)) == n + 8
    assert cut_id in ids
    assert set(ids) == set(reference)
    _assert_matches(records, reference)


# --------------------------------------------------------------------------- summary
def _canonical(records):
    order = {f"corner:{n}": i for i, n in enumerate(_CORNERS)}
    return sorted(records, key=lambda r: (0, r["index"]) if r["index"] is not None else (1, order[r["id"]]))


def test_summary_percentiles_and_worst_case(cluster_sweep, capsys):
    _, out = cluster_sweep
    records = [json.loads(line) for line in out.read_text().splitlines()[1:]]
    s = summarize(out)
    ok = [rec for rec in records if rec["status"] == "ok"]
    failed = [rec for rec in records if rec["status"] == "failed"]
    assert s.counts["infeasible"] == 2 == len(s.infeasible)  # the draft's stiff-weak corners, counted apart
    assert s.n_samples == 14 and s.counts["ok"] == len(ok) and s.counts["failed"] == len(failed)
    assert s.counts["diverged"] == 14 - len(ok) - len(failed) - 2
    ok = ok + failed    # the percentiles are over the runs that ran to the end, the failed ones' numbers kept
    for name in SUMMARY_METRICS:
        have = [(rec, rec["wall_time_s"] if name == "wall_time_s" else rec["metrics"][name]) for rec in ok]
        have = [(rec, v) for rec, v in have if v is not None]
        m = s.metrics[name]
        assert m.n == len(have) and m.n_none == len(ok) - len(have)
        vals = np.array([v for _, v in have])
        assert (m.p5, m.p50, m.p95) == tuple(float(x) for x in np.percentile(vals, [5, 50, 95])), name
        worst = max(v for _, v in have)
        assert m.worst == worst and m.worst_id in {rec["id"] for rec, v in have if v == worst}
        rec = next(rec for rec in ok if rec["id"] == m.worst_id)
        assert m.worst_plant == {"k": rec["k"], "d": rec["d"], "alpha": rec["alpha"]}
    assert [f["id"] for f in s.failures] == [rec["id"] for rec in _canonical(records)
                                             if rec["status"] not in ("ok", "infeasible")]
    assert [f["id"] for f in s.infeasible] == [rec["id"] for rec in _canonical(records)
                                               if rec["status"] == "infeasible"]

    assert main(["sweep", "--summary", str(out)]) == (1 if s.failures else 0)   # exit 1: samples failed
    text = capsys.readouterr().out
    assert "14 samples" in text and all(f["id"] in text for f in s.failures)
    assert format(s.metrics["mpo_deg"].p95, ".4g") in text


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("case", ["controller", "samples", "gains", "other-sweep", "workers-and-scheduler",
                                  "nothing", "summary-missing", "summary-not-a-sweep", "corrupt-line",
                                  "negative-workers", "box"])
def test_bad_input_is_a_one_line_error(case, tmp_path, capsys, fmu2, short, cluster_sweep):
    out = tmp_path / "out.jsonl"
    base = ["sweep", "--controller", CONTROLLER, "--scenario", str(short), "--fmu", str(fmu2), "--out-file", str(out),
            "--samples", "2", "--workers", "0", "--quiet"]
    argv, word = list(base), None
    if case == "controller":
        argv[argv.index(CONTROLLER)] = "pid"
        word = "'pid'"
    elif case == "samples":
        argv[argv.index("--samples") + 1] = "-1"
        word = "--samples -1: must be in 0..100000"
    elif case == "gains":
        argv += ["--gains", str(tmp_path / "missing.toml")]
        word = "missing.toml"
    elif case == "other-sweep":
        existing = cluster_sweep[1]
        out.write_bytes(existing.read_bytes())
        argv += ["--seed", str(SEED + 1)]
        word = f"seed = {SEED} there, {SEED + 1} now"
    elif case == "workers-and-scheduler":
        del argv[argv.index("--workers"):argv.index("--workers") + 2]
        argv += ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]
        word = "--workers"
    elif case == "nothing":
        argv[argv.index("--samples") + 1] = "0"
        word = "nothing to run"
    elif case == "summary-missing":
        argv = ["sweep", "--summary", str(tmp_path / "nope.jsonl")]
        word = "nope.jsonl"
    elif case == "summary-not-a-sweep":
        (tmp_path / "x.jsonl").write_text('{"a": 1}\n')
        argv = ["sweep", "--summary", str(tmp_path / "x.jsonl")]
        word = "not a softseg sweep file"
    elif case == "corrupt-line":
        lines = cluster_sweep[1].read_text().splitlines(keepends=True)
        out.write_text("".join(lines[:3]) + '{"id": "random:9", "sta\n' + "".join(lines[3:]))
        argv = ["sweep", "--summary", str(out)]
        word = "line 4 is not valid JSON"
    elif case == "negative-workers":
        del argv[argv.index("--workers"):argv.index("--workers") + 2]
        argv += ["--workers", "-1"]
        word = "--workers -1: must be in 0..256"
    elif case == "box":
        params = tmp_path / "params.toml"
        params.write_text("k = 0.5\nd = 0.8\nalpha = 0.02\ndelta_k = 0.6\ndelta_d = 0.1\ndelta_alpha = 0.001\n")
        argv += ["--params", str(params)]
        word = "k - delta_k = 0.5 - 0.6 = -0.1, outside the plant's range"
    before = out.read_bytes() if out.exists() else None
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("softseg: error: ") and err.count("\n") == 1, err
    assert word in err, err
    if before is None:
        assert not out.exists()  # nothing written on bad input
    else:
        assert out.read_bytes() == before


def test_a_file_being_written_is_refused(tmp_path, short, fmu2):
    import fcntl

    out = tmp_path / "busy.jsonl"
    run_sweep(CONTROLLER, short, out, samples=1, seed=SEED, workers=0, fmu=fmu2, progress=False)
    with open(out, "ab") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(SoftsegError, match="another sweep is writing"):
            run_sweep(CONTROLLER, short, out, samples=2, seed=SEED, workers=0, fmu=fmu2, progress=False)
    r = run_sweep(CONTROLLER, short, out, samples=2, seed=SEED, workers=0, fmu=fmu2, progress=False)
    assert (r.n_skipped, r.n_run) == (1, 1)  # extending a sweep: only the new sample runs


# ---------------------------------------------------------------------------------------------- hostile sweep files


def _hand_file(path: Path, n: int = 12) -> list[bytes]:
    """A sweep file written by hand: a header, n "ok" records; returns its lines."""
    lines = [json.dumps({"softseg_sweep": FORMAT_VERSION, "controller": "smc"})]
    for i in range(n):
        metrics = dict.fromkeys(METRICS, None) | {"mpo_deg": 0.1 * i, "rmse_deg": 1.0 + 0.01 * i, "np": i % 3}
        lines.append(json.dumps({"id": f"random:{i}", "index": i, "k": 0.5, "d": 0.9 + 0.01 * i, "alpha": 0.02,
                                 "status": "ok", "metrics": metrics, "error": None, "wall_time_s": 0.5,
                                 "worker": "w"}))
    data = [line.encode() for line in lines]
    path.write_bytes(b"".join(line + b"\n" for line in data))
    return data


def test_a_bad_record_is_a_one_line_error_and_repair_keeps_the_rest(tmp_path, capsys):
    from softseg import cli
    from softseg.design.sweep import repair_sweep

    f = tmp_path / "s.jsonl"
    lines = _hand_file(f)
    bad = json.loads(lines[5])
    bad["metrics"]["mpo_deg"] = "abc"            # the probe: a non-numeric metric
    corrupt = [*lines[:5], json.dumps(bad).encode(), *lines[6:9], b"{not json", *lines[9:]]
    cut = lines[-1][:30]                          # and a last line cut short by a kill
    original = b"".join(line + b"\n" for line in corrupt) + cut
    f.write_bytes(original)
    with pytest.raises(SoftsegError, match=r'line 6 is not a sample record \(metrics\.mpo_deg = "abc" is not a '
                                           r'number\); softseg sweep --repair') as e:
        summarize(f)                              # before: ValueError traceback from float('abc')
    assert "\n" not in str(e.value)
    assert cli.main(["sweep", "--summary", str(f)]) == 2
    assert "--repair" in capsys.readouterr().err
    r = repair_sweep(f)
    assert r.kept == 11 and [n for n, _ in r.rejected] == [6, 10, 15]
    assert "metrics.mpo_deg" in r.rejected[0][1] and "not valid JSON" in r.rejected[1][1]
    assert "cut short" in r.rejected[2][1]
    # nothing lost: the kept and the rejected lines are the original lines
    kept = f.read_bytes().split(b"\n")[:-1]
    rejected = (tmp_path / "s.jsonl.rejected").read_bytes().split(b"\n")[:-1]
    assert sorted(kept + rejected) == sorted([*corrupt, cut])
    assert rejected == [json.dumps(bad).encode(), b"{not json", cut]
    # the summary now works, and is that of the valid records
    valid = [json.loads(line) for line in lines[1:] if json.loads(line)["id"] != "random:4"]
    s, ref = summarize(f), summarize(valid)
    assert s.n_samples == 11 and s.metrics["mpo_deg"].p95 == ref.metrics["mpo_deg"].p95
    assert s.metrics["mpo_deg"].p95 == float(np.percentile([rec["metrics"]["mpo_deg"] for rec in valid], 95))
    assert len(read_sweep(f).records) == 11      # what a resume reads
    # a clean file is left as it is; the CLI says so
    before = f.read_bytes()
    assert cli.main(["sweep", "--repair", str(f)]) == 0
    assert "nothing to repair" in capsys.readouterr().out and f.read_bytes() == before


def test_repair_refuses_what_is_not_a_sweep_file(tmp_path):
    from softseg.design.sweep import repair_sweep

    f = tmp_path / "x.jsonl"
    f.write_bytes(b'{"hello": 1}\n{"id": "random:0"}\n')
    with pytest.raises(SoftsegError, match="not a sweep file softseg can repair"):
        repair_sweep(f)
    assert f.read_bytes() == b'{"hello": 1}\n{"id": "random:0"}\n' and not (tmp_path / "x.jsonl.rejected").exists()


def test_a_sample_breaking_the_divergence_rule_is_diverged_and_counted(tmp_path, sim):
    """SMCNDO on the object scenario at the corners of the draft's box: at soft-light-strong the arm runs
    away after the plate (no FMU error); the sweep must not count that as "ok", and the corners where it
    stays in bounds but overshoots (the draft's wind-up) as "failed", apart."""
    out = tmp_path / "smcndo.jsonl"
    r = run_sweep("smcndo", "object", out, samples=0, corners=True, workers=0, sim=sim, progress=False)
    recs = {rec["id"]: rec for rec in read_sweep(out).records}
    bad = recs["corner:soft-light-strong"]
    assert bad["status"] == "diverged" and bad["error"].startswith("tracking error") and bad["metrics"] is None
    # the reference: the raw traces of the same plants, with the rule's bound (15 deg peak + 45 deg) by hand
    sc = load_scenario("object")
    runaway = set()
    for name, q in uncertainty_corners(Parameters(), Bounds()).items():
        if f"corner:{name}" not in recs or recs[f"corner:{name}"]["status"] == "infeasible":
            continue
        tr = sim.run("smcndo", _with_plant(sc, PlantOverride(k=q.k, d=q.d, alpha=q.alpha))).trace
        if not np.all(np.isfinite(tr["theta_deg"])) or np.max(np.abs(tr["theta_deg"] - tr["theta_ref_deg"])) > 60.0:
            runaway.add(f"corner:{name}")
    assert runaway == {rid for rid, rec in recs.items() if rec["status"] == "diverged"}
    s = summarize(out)
    infeasible = {rid for rid, rec in recs.items() if rec["status"] == "infeasible"}
    assert infeasible == {"corner:stiff-light-weak", "corner:stiff-damped-weak"}   # tuning/test_box.py's hand rule
    assert s.counts["diverged"] == len(runaway) == r.counts["diverged"]
    assert s.counts["ok"] + s.counts["failed"] == len(recs) - len(runaway) - len(infeasible)
    failed = {rid for rid, rec in recs.items() if rec["status"] == "failed"}
    assert {f["id"] for f in s.failures} == runaway | failed and "diverged: tracking error" in s.format()
