"""softseg.realtime.scheduler: fixed-rate loop and best-effort real-time set-up.

What overruns and what is skipped is tested on a simulated clock (exact); on the real clock only the
relations between the counters are asserted, never the timing (``benchmarks/rig.py`` has the figures).
"""

from __future__ import annotations

import gc
import json
import subprocess
import sys
import threading

import pytest

from softseg.realtime.scheduler import FixedRateLoop, try_realtime


@pytest.mark.parametrize("rate_hz, n", [(500.0, 200), (120.0, 120)])
def test_fixed_rate_counts_and_jitter(rate_hz, n):
    calls = []
    loop = FixedRateLoop(rate_hz)
    st = loop.run(calls.append, n_periods=n)
    print(f"\n{rate_hz:g} Hz x {n}: jitter p50 {st['jitter_us_p50']:.1f} us, p99 {st['jitter_us_p99']:.1f} us, "
          f"max {st['jitter_us_max']:.1f} us, overruns {st['overruns']}")
    assert st["periods"] == n and len(calls) == n
    # how many periods overran depends on the machine's load: measured (benchmarks), not asserted
    assert calls[0] == 0 and calls == sorted(calls)
    assert st["skipped_periods"] == calls[-1] - (n - 1)
    assert st["jitter_us_p50"] >= 0 and st["jitter_us_max"] >= st["jitter_us_p99"] >= st["jitter_us_p50"]
    # absolute deadlines: the run takes n periods, not n periods plus the accumulated jitter


class SimNs:
    """A simulated monotonic clock [ns]: every read takes 1 µs, ``sleep`` (and a slow ``fn``) moves it on."""

    def __init__(self):
        self.t = 10**12

    def __call__(self) -> int:
        self.t += 1000
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(0, round(s * 1e9))


def test_overrun_skips_instead_of_bursting():
    rate = 500.0
    period_ns = round(1e9 / rate)
    slow_k = 10
    clk = SimNs()

    def fn(k):
        if k == slow_k:
            clk.sleep(3.5 / rate)  # spans the next three deadlines

    loop = FixedRateLoop(rate, clock_ns=clk, sleep=clk.sleep)
    st = loop.run(fn, n_periods=30, record=True)
    starts, deadlines = loop.starts_ns, loop.deadlines_ns
    i = next(i for i, d in enumerate(deadlines) if (d - deadlines[0]) // period_ns == slow_k)
    slow_end = starts[i] + round(3.5e9 / rate)
    # the next period starts on a deadline after the slow call ended, not immediately on a passed one
    assert deadlines[i + 1] >= slow_end
    assert deadlines[i + 1] - deadlines[i] == 4 * period_ns
    # every deadline is on the original grid, and only the slow call overran
    assert all((d - deadlines[0]) % period_ns == 0 for d in deadlines)
    assert st["overruns"] == 1 and st["skipped_periods"] == 3 and st["periods"] == 30
    assert all(0 <= s - d <= 5_000 for s, d in zip(starts, deadlines))    # a few clock reads late at most


@pytest.mark.parametrize("exec_periods, overruns, skipped", [(0.5, 0, 0), (1.0, 10, 10), (2.5, 10, 20)])
def test_overruns_and_skipped_periods_by_hand(exec_periods, overruns, skipped):
    """Every call takes ``exec_periods`` = x periods: by hand, it misses floor(x) deadlines (a whole x too: the
    µs of the clock reads put its end just past a deadline), one overrun per call when x >= 1."""
    rate, n = 120.0, 10
    clk = SimNs()
    loop = FixedRateLoop(rate, clock_ns=clk, sleep=clk.sleep)
    calls = []

    def fn(k):
        calls.append(k)
        clk.sleep(exec_periods / rate)

    st = loop.run(fn, n_periods=n)
    assert (st["overruns"], st["skipped_periods"]) == (overruns, skipped)
    step = 1 + skipped // n
    assert calls == list(range(0, n * step, step))


def test_gc_frozen_and_disabled_inside_restored_after():
    inside = []
    was = gc.isenabled()
    gc.enable()
    try:
        st = FixedRateLoop(1000.0).run(lambda k: inside.append((gc.isenabled(), gc.get_freeze_count() > 0)),
                                       n_periods=3)
        assert st["periods"] == 3
        assert inside == [(False, True)] * 3
        assert gc.isenabled() and gc.get_freeze_count() == 0
        gc.disable()
        FixedRateLoop(1000.0).run(lambda k: None, n_periods=2)
        assert not gc.isenabled()
        gc.enable()

        def boom(k):
            raise RuntimeError("x")

        with pytest.raises(RuntimeError):
            FixedRateLoop(1000.0).run(boom, n_periods=5)
        assert gc.isenabled() and gc.get_freeze_count() == 0
    finally:
        gc.enable() if was else gc.disable()


def test_stops_on_flag():
    # on the simulated clock: on a busy machine the real one skips deadlines, and k == 4 might never come
    clk = SimNs()
    ev = threading.Event()
    loop = FixedRateLoop(1000.0, clock_ns=clk, sleep=clk.sleep)

    def fn(k):
        if k == 4:
            ev.set()

    assert loop.run(fn, stop=ev)["periods"] == 5
    loop2 = FixedRateLoop(1000.0, clock_ns=clk, sleep=clk.sleep)
    assert loop2.run(lambda k: k == 2 and loop2.stop(), n_periods=100)["periods"] == 3


def test_try_realtime_returns_messages_without_raising():
    # in a child: SCHED_FIFO and mlockall would otherwise stay on the test process (we may be root)
    code = ("import json, os; from softseg.realtime.scheduler import try_realtime; "
            "m = try_realtime(priority=10, cpu=0); m2 = try_realtime(priority=10, cpu=[9999]); "
            "print(json.dumps([m, m2]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20, check=True)
    msgs, msgs_bad_cpu = json.loads(out.stdout)
    print("\ntry_realtime here:", msgs or "all granted")
    assert isinstance(msgs, list) and all(isinstance(m, str) and "\n" not in m for m in msgs)
    assert any(m.startswith("CPU affinity [9999]") for m in msgs_bad_cpu)


def test_try_realtime_refusals_become_messages(monkeypatch):
    """What an unprivileged user on the Pi gets: every refusal is a message, nothing raises."""
    from softseg.realtime import scheduler

    def refuse(*a, **k):
        raise PermissionError(1, "Operation not permitted")

    class NoLock:
        def mlockall(self, flags):
            return -1

    monkeypatch.setattr(scheduler.os, "sched_setscheduler", refuse, raising=False)
    monkeypatch.setattr(scheduler.os, "sched_setaffinity", refuse, raising=False)
    monkeypatch.setattr(scheduler.ctypes, "CDLL", lambda *a, **k: NoLock())
    monkeypatch.setattr(scheduler.ctypes, "get_errno", lambda: 12)
    msgs = try_realtime(priority=50, cpu=1)
    print("\nunprivileged try_realtime:", msgs)
    assert len(msgs) == 3
    assert msgs[0].startswith("SCHED_FIFO priority 50: not permitted")
    assert msgs[1].startswith("mlockall: not permitted") and "memlock" in msgs[1]
    assert msgs[2].startswith("CPU affinity [1]: not permitted")
