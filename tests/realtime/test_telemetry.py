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

from softseg.realtime.columns import TELEMETRY_COLUMNS as COLUMNS
from softseg.realtime.telemetry import TelemetryError, TelemetryWriter, read_telemetry, recover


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
    from softseg.design.identification.excitation import read_numeric_csv
    from softseg.realtime.columns import TELEMETRY_COLUMNS

    cols, _ = read_numeric_csv(p, TELEMETRY_COLUMNS, min_rows=1, min_duration_s=0.0)
    assert len(cols["t_s"]) == n and cols["p_1_psi"][3] == 4.0
    w.log((0.0,) * 7)  # after close: dropped, not raised
    assert w.dropped == 1
    with pytest.raises(TelemetryError, match="already exists"):
        TelemetryWriter(p)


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


BATCH, BATCHES = 20, 10
CHILD = textwrap.dedent(f"""
    import os, signal, sys, time
    from softseg.realtime.telemetry import TelemetryWriter
    w = TelemetryWriter(sys.argv[1], extra_columns=("i",), flush_interval_s=0.05, fsync_interval_s=1.0)
    guard = time.monotonic() + 60.0          # against a hang only; nothing below depends on timing
    i = 0
    for b in range({BATCHES}):
        for _ in range({BATCH}):
            w.log((i * 0.005, 1.0, 2.0, 3.0, 0.1, i))
            i += 1
        while w.rows_written < i:            # this batch has been handed to the kernel
            assert time.monotonic() < guard
            time.sleep(0.001)
    for _ in range({BATCH}):                  # the last batch: logged, then the process dies at once
        w.log((i * 0.005, 1.0, 2.0, 3.0, 0.1, i))
        i += 1
    print(w.rows_written, i, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_sigkill_loses_at_most_the_rows_of_the_last_flush(tmp_path):
    """Durability counted in rows: everything the writer handed to the kernel survives a SIGKILL, as a
    contiguous prefix without a partial row; what is lost is at most the rows logged since the last flush."""
    p = tmp_path / "killed.csv"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    r = subprocess.run([sys.executable, "-c", CHILD, str(p)], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == -signal.SIGKILL, r.stderr
    written_before, logged = map(int, r.stdout.split())
    header, rows, truncated = read_telemetry(p)
    assert header == list(COLUMNS) + ["i"]
    assert all(len(row) == len(header) for row in rows)                 # a cut-off last line is not a row
    idx = [int(row[5]) for row in rows]
    assert idx == list(range(len(idx)))                                 # contiguous: no gap, no duplicate
    print(f"\nSIGKILL: {logged} rows logged, {written_before} handed to the kernel before the last batch, "
          f"{len(rows)} in the file (truncated last line: {truncated})")
    assert BATCH * BATCHES <= written_before <= len(rows) <= logged
    assert logged - len(rows) <= BATCH


def test_periodic_flush_and_fsync_while_running(tmp_path):
    p = tmp_path / "t.csv"
    with TelemetryWriter(p, flush_interval_s=0.05, fsync_interval_s=0.2) as w:
        for i in range(60):
            w.log((i * 0.01, 1.0, 2.0, 3.0, 0.1))
        guard = time.monotonic() + 60.0     # against a hang only: the writer flushes and syncs on its own
        while not (w.rows_written == 60 and w.fsyncs >= 1) and time.monotonic() < guard:
            time.sleep(0.01)
        during = w.stats()
        on_disk = len(read_telemetry(p)[1])
    assert during["rows_written"] == on_disk == 60 and during["flushes"] >= 1 and during["fsyncs"] >= 1
    with pytest.raises(ValueError):
        TelemetryWriter(tmp_path / "u.csv", flush_interval_s=2.0, fsync_interval_s=1.0)
