"""A fixed-rate loop for the rig's control loops, and a best-effort real-time set-up.

:class:`FixedRateLoop` calls a function every period on absolute deadlines
``t0 + k * period`` of :func:`time.perf_counter_ns` (no drift): it sleeps
until ``spin_s`` before the deadline, then spins.  After an overrun (the
call ended at or past the next deadline) it does not burst to catch up: it
moves to the next deadline still in the future and counts the overrun and
the periods skipped.  Inside the loop the garbage collector is frozen
(:func:`gc.freeze`) and disabled; both are restored afterwards.

:func:`try_realtime` asks for SCHED_FIFO, locked memory and a CPU; it never
raises and returns one message per thing that was not granted.

Examples
--------
>>> from softseg.realtime.scheduler import FixedRateLoop
>>> loop = FixedRateLoop(rate_hz=500.0)
>>> st = loop.run(lambda k: None, n_periods=20)
>>> st["periods"]
20
"""

from __future__ import annotations

import array
import ctypes
import ctypes.util
import gc
import os
import threading
import time
from collections.abc import Callable, Iterable

__all__ = ["FixedRateLoop", "try_realtime", "percentile"]

_MCL_CURRENT = 1  # Linux values on arm, arm64 and x86 (asm-generic/mman-common.h)
_MCL_FUTURE = 2


def try_realtime(priority: int = 50, cpu: int | Iterable[int] | None = None) -> list[str]:
    """Best effort: SCHED_FIFO at ``priority``, mlockall(MCL_CURRENT | MCL_FUTURE), affinity to ``cpu``.

    Applies to the calling process (its main thread on Linux).  Returns one
    line for each step that was not permitted or not available (empty: all
    granted); never raises.
    """
    msgs: list[str] = []
    # scheduling policy
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        msgs.append("SCHED_FIFO: not available on this platform")
    else:
        try:
            lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
            prio = min(max(int(priority), lo), hi)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except PermissionError:
            msgs.append(f"SCHED_FIFO priority {priority}: not permitted (needs CAP_SYS_NICE or an 'rtprio' "
                        "limit in /etc/security/limits.conf)")
        except (OSError, ValueError, TypeError) as e:
            msgs.append(f"SCHED_FIFO priority {priority}: failed ({e})")
    # memory locking
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(ctypes.c_int(_MCL_CURRENT | _MCL_FUTURE)) != 0:
            err = ctypes.get_errno()
            msgs.append(f"mlockall: not permitted ({os.strerror(err)}; needs CAP_IPC_LOCK or a larger "
                        "'memlock' limit, ulimit -l)")
    except (OSError, AttributeError) as e:
        msgs.append(f"mlockall: not available ({e})")
    # CPU affinity
    if cpu is not None:
        cpus = {int(cpu)} if isinstance(cpu, int) else {int(c) for c in cpu}
        if not hasattr(os, "sched_setaffinity"):
            msgs.append("CPU affinity: not available on this platform")
        else:
            try:
                os.sched_setaffinity(0, cpus)
            except PermissionError:
                msgs.append(f"CPU affinity {sorted(cpus)}: not permitted")
            except (OSError, ValueError, TypeError) as e:
                msgs.append(f"CPU affinity {sorted(cpus)}: failed ({e})")
    return msgs


def percentile(sorted_vals, q: float) -> float:
    """Nearest-rank percentile of an already sorted sequence (q in [0, 100]; NaN when it is empty).

    Used for the loop timing here and in :mod:`softseg.realtime.status` (stdlib only: the Pi has no numpy
    in its hot path).

    Examples
    --------
    >>> percentile([1, 2, 3, 4], 50), percentile([1, 2, 3, 4], 99)
    (2.0, 4.0)
    """
    n = len(sorted_vals)
    if n == 0:
        return float("nan")
    k = min(n - 1, max(0, int(-(-q * n // 100)) - 1))
    return float(sorted_vals[k])


class FixedRateLoop:
    """Calls ``fn(k)`` every period; ``k`` is the index of the deadline (skipped ones included).

    Parameters
    ----------
    rate_hz
        Loop rate.
    spin_s
        How long before each deadline the sleep ends and the busy wait starts.
    history
        Jitter samples kept for the percentiles (the most recent ones); the
        maximum and the counters cover the whole run.
    clock_ns, sleep
        The monotonic clock [ns] and the sleep [s] (tests pass a simulated
        clock whose sleep advances it, so that what overruns is exact).
    """

    def __init__(self, rate_hz: float, *, spin_s: float = 300e-6, history: int = 65536,
                 clock_ns: Callable[[], int] = time.perf_counter_ns, sleep: Callable[[float], object] = time.sleep):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = max(0, round(spin_s * 1e9))
        self._cap = int(history)
        self._clock_ns, self._sleep = clock_ns, sleep
        self._stop = threading.Event()
        self._reset()

    def _reset(self) -> None:
        self._jit = array.array("q", bytes(8 * self._cap))
        self._exe = array.array("q", bytes(8 * self._cap))
        self.periods = 0
        self.overruns = 0
        self.skipped = 0
        self._jit_max = 0
        self._exe_max = 0
        self.starts_ns: list[int] | None = None
        self.deadlines_ns: list[int] | None = None

    def stop(self) -> None:
        """Ask the loop to stop after the current period (thread- and signal-safe)."""
        self._stop.set()

    def run(self, fn: Callable[[int], object], n_periods: int | None = None, *,
            stop: threading.Event | None = None, record: bool = False) -> dict:
        """Run until ``n_periods`` calls, :meth:`stop` or ``stop.set()``; returns :meth:`stats`.

        ``record=True`` also keeps every start and deadline (``starts_ns``,
        ``deadlines_ns``) for tests; leave it off for long runs.  An exception
        from ``fn`` ends the loop (the gc state is restored) and propagates.
        """
        self._reset()
        self._stop.clear()
        ext = stop if stop is not None else self._stop
        own = self._stop
        starts = self.starts_ns = [] if record else None
        deadlines = self.deadlines_ns = [] if record else None
        period, spin, cap = self.period_ns, self.spin_ns, self._cap
        jit, exe = self._jit, self._exe
        clock, sleep = self._clock_ns, self._sleep

        was_enabled = gc.isenabled()
        was_frozen = gc.get_freeze_count() > 0
        gc.collect()
        gc.freeze()
        gc.disable()
        t_begin = clock()
        try:
            k = 0
            deadline = t_begin + period
            n = 0
            while n_periods is None or n < n_periods:
                if own.is_set() or ext.is_set():
                    break
                wait = deadline - spin - clock()
                if wait > 0:
                    sleep(wait / 1e9)
                while clock() < deadline:
                    pass
                start = clock()
                fn(k)
                end = clock()
                j, e = start - deadline, end - start
                i = n % cap
                jit[i] = j
                exe[i] = e
                if j > self._jit_max:
                    self._jit_max = j
                if e > self._exe_max:
                    self._exe_max = e
                if starts is not None and deadlines is not None:   # both or neither (record)
                    starts.append(start)
                    deadlines.append(deadline)
                n += 1
                self.periods = n
                # next deadline; skip (never burst) the ones already past
                k += 1
                deadline += period
                now = clock()
                if now >= deadline:
                    missed = (now - deadline) // period + 1
                    self.overruns += 1
                    self.skipped += missed
                    k += missed
                    deadline += missed * period
        finally:
            self._run_s = (clock() - t_begin) / 1e9
            if not was_frozen:
                gc.unfreeze()
            if was_enabled:
                gc.enable()
        return self.stats()

    def samples(self, n_from: int, n_to: int | None = None) -> tuple[int, list[int], list[int]]:
        """(n_now, jitter_ns, exec_ns) of periods n_from .. n_to-1 still kept (another thread may call it)."""
        n_now = self.periods if n_to is None else min(n_to, self.periods)
        lo = max(n_from, n_now - self._cap, 0)
        idx = [k % self._cap for k in range(lo, n_now)]
        return n_now, [self._jit[i] for i in idx], [self._exe[i] for i in idx]

    def stats(self) -> dict:
        """Counters and timing of the last run.

        ``jitter_us_*`` is start - deadline [µs] (p50, p99 by nearest rank
        over the kept history; max over the run), ``exec_us_*`` the time in
        ``fn``.
        """
        n = min(self.periods, self._cap)
        js = sorted(self._jit[:n])
        es = sorted(self._exe[:n])
        return {
            "rate_hz": self.rate_hz,
            "periods": self.periods,
            "overruns": self.overruns,
            "skipped_periods": self.skipped,
            "jitter_us_p50": percentile(js, 50) / 1e3,
            "jitter_us_p99": percentile(js, 99) / 1e3,
            "jitter_us_max": self._jit_max / 1e3 if n else float("nan"),
            "exec_us_p50": percentile(es, 50) / 1e3,
            "exec_us_p99": percentile(es, 99) / 1e3,
            "exec_us_max": self._exe_max / 1e3 if n else float("nan"),
            "run_s": getattr(self, "_run_s", 0.0),
        }
