"""softseg.realtime.telemetry: crash-safe CSV rows, readable by softseg identify --data."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from softseg.realtime.telemetry import COLUMNS, TelemetryError, TelemetryWriter, read_telemetry, recover


def test_rows_written_and_readable(tmp_path):
    p = tmp_path / "trial_01.csv"
    n = 500
    with TelemetryWriter(p, extra_columns=("p_cmd_1_psi", "mode")) as w:
        for i in range(n):
            w.log((i * 0.01, 1.0 + i, 2.0, 3.0, 0.001 * i, 0.5, "free"))
        with pytest.raises(ValueError):
            w.log((1.0, 2.0))
    assert w.stats()["rows_written"] == n and w.stats()["dropped"] == 0 and w.stats()["fsyncs"] >= 1
    with open(p, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == COLUMNS + ("p_cmd_1_psi", "mode")
    assert len(rows) == n + 1
    assert float(rows[-1][0]) == (n - 1) * 0.01 and float(rows[1][4]) == 0.0 and rows[5][6] == "free"
    # the strict reader behind softseg identify --data takes it as it is
    from softseg.design.excitation import read_numeric_csv
    from softseg.design.identification import TELEMETRY_COLUMNS

    cols, _ = read_numeric_csv(p, TELEMETRY_COLUMNS, min_rows=1, min_duration_s=0.0)
    assert len(cols["t_s"]) == n and cols["p_1_psi"][3] == 4.0
    w.log((0.0,) * 7)  # after close: dropped, not raised
    assert w.dropped == 1
    with pytest.raises(TelemetryError, match="already exists"):
        TelemetryWriter(p)


def test_log_is_cheap(tmp_path):
    with TelemetryWriter(tmp_path / "t.csv") as w:
        row = (0.0, 1.0, 2.0, 3.0, 0.1)
        t0 = time.perf_counter()
        for _ in range(2000):
            w.log(row)
        per_call_us = (time.perf_counter() - t0) / 2000 * 1e6
    print(f"\nlog(): {per_call_us:.1f} us per call")
    assert per_call_us < 200  # a queue put; generous for a shared machine


def test_truncated_last_line_is_ignored_and_recovered(tmp_path):
    p = tmp_path / "t.csv"
    with TelemetryWriter(p) as w:
        for i in range(3):
            w.log((float(i), 1.0, 2.0, 3.0, 0.1))
    with open(p, "ab") as f:
        f.write(b"3.0,1.0,2.")  # what a power cut mid-write could leave
    header, rows, truncated = read_telemetry(p)
    assert truncated and len(rows) == 3 and header == list(COLUMNS)
    assert recover(p) == len(b"3.0,1.0,2.")
    assert Path(p).read_bytes().endswith(b"0.1\n")
    assert recover(p) == 0 and read_telemetry(p)[2] is False


CHILD = textwrap.dedent("""
    import sys, time
    from softseg.realtime.telemetry import TelemetryWriter
    w = TelemetryWriter(sys.argv[1], extra_columns=("i", "wall_s"))
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < 20.0:  # bounded even if nobody kills it
        now = time.monotonic()
        w.log((now - t0, 1.0, 2.0, 3.0, 0.1, i, time.time()))
        i += 1
        time.sleep(max(0.0, t0 + i / 200.0 - time.monotonic()))
""")


def test_sigkill_keeps_rows_up_to_one_second_before(tmp_path):
    p = tmp_path / "killed.csv"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(p)], env=env)
    try:
        t_end = time.monotonic() + 15.0
        while not (p.exists() and p.stat().st_size > 0):  # header written: logging starts now
            assert time.monotonic() < t_end and proc.poll() is None, "child did not start"
            time.sleep(0.01)
        time.sleep(1.5)
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    header, rows, truncated = read_telemetry(p)
    assert header == list(COLUMNS) + ["i", "wall_s"]
    idx = [int(r[5]) for r in rows]
    assert idx == list(range(len(idx)))  # no gap, no partial row in the middle
    assert all(len(r) == len(header) for r in rows)
    last_wall = float(rows[-1][6])
    print(f"\nSIGKILL: {len(rows)} rows, last logged {t_kill - last_wall:.3f} s before the kill, "
          f"truncated last line: {truncated}")
    assert last_wall >= t_kill - 1.0
    assert len(rows) >= 100  # ~1.5 s at 200 Hz, less the last flush interval


def test_periodic_flush_and_fsync_while_running(tmp_path):
    p = tmp_path / "t.csv"
    with TelemetryWriter(p, flush_interval_s=0.05, fsync_interval_s=0.2) as w:
        for i in range(60):
            w.log((i * 0.01, 1.0, 2.0, 3.0, 0.1))
            time.sleep(0.01)
        time.sleep(0.1)
        during = w.stats()
        on_disk = len(read_telemetry(p)[1])
    assert during["fsyncs"] >= 2 and during["flushes"] >= 4 and on_disk == 60
    with pytest.raises(ValueError):
        TelemetryWriter(tmp_path / "u.csv", flush_interval_s=2.0, fsync_interval_s=1.0)
