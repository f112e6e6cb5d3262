"""The documented range of every numeric input, and the one rule for the size of work (stdlib only).

Every number the tools read -- a key of a file, a command-line flag -- has an inclusive range, listed in
docs/rig.md ("Threat model and limits"), whose rows ``tests/test_limits.py`` compares with the tables of
the code: rig.toml's (:data:`softseg.realtime.rigconfig.SCHEMA`), controller.toml's
(:data:`softseg.realtime.gains.RANGES`), the plant's (:data:`softseg.plant_fmu.limits.RANGES`: params.toml,
a scenario's ``[plant]``, a box's nominal), the scenario's, the box file's, the spec's, the plan's and the
command line's.  :class:`Range` is one such range and its check, so that every refusal reads the same:
one line naming the file, key or flag, the value and the range.

**The work-size rule.** Every count and duration that sizes an allocation or a loop (samples, trials,
periods, steps, angles) is bounded *before* the allocation, and the message gives the bound
(:func:`check_work`): a spec with ``n_samples = 1000000000`` or ``identify --plan --duration-s 1e9`` is a
one-line refusal, not a ``MemoryError`` minutes later.  The bounds are the constants below, one place for
the library and the command line.

Examples
--------
>>> Range(0.0, 10.0, "N.m/psi", lo_open=True).check(0.5, "alpha")
0.5
>>> Range(0.0, 10.0, "N.m/psi", lo_open=True).check(1e308, "params.toml: alpha")
Traceback (most recent call last):
    ...
softseg.errors.SoftsegError: params.toml: alpha = 1e+308 must be > 0 and <= 10 N.m/psi
>>> check_work(10**9, 100_000, "sweep --samples", "samples")
Traceback (most recent call last):
    ...
softseg.errors.SoftsegError: sweep --samples: 1000000000 samples is more than the 100000 softseg runs at once
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from softseg.errors import SoftsegError

__all__ = ["Range", "check_work", "show", "SEED", "SEED_MAX", "MAX_RUN_S", "MAX_SWEEP_SAMPLES", "MAX_WORKERS",
           "MAX_BATCH", "MAX_PLAN_TRIALS", "MAX_PLAN_TRIAL_S", "MIN_PLAN_TRIAL_S", "MAX_PLAN_SAMPLES",
           "MAX_FREE_RESPONSE_S", "MAX_FREE_RESPONSE_POINTS", "MAX_CHECK_S", "MAX_SPEC_SAMPLES", "MAX_SPEC_ANGLES",
           "MAX_SPEC_VERIFIED", "RUN_S", "CHECK_S", "FREE_RESPONSE_THETA0", "FREE_RESPONSE_S", "FREE_RESPONSE_STEP",
           "PLAN_TRIALS", "PLAN_TRIAL_S", "NOISE_DEG", "SWEEP_SAMPLES", "WORKERS", "BATCH", "PORT", "SPEED",
           "TIME_ORIGIN"]

#: A seed of numpy's default_rng as softseg takes it: a 32-bit unsigned integer.
SEED_MAX = 2**32 - 1
#: The longest run of the rig's programs [s] (a day): ``--duration-s`` of ``rig high`` / ``rig virtual``,
#: rig.toml's ``[reference] duration_s``.
MAX_RUN_S = 86400.0
#: The most samples one ``sweep`` draws (at ~5 runs/s per core, 100 000 are days of a cluster).
MAX_SWEEP_SAMPLES = 100_000
#: The most worker processes ``--workers`` starts on this machine.
MAX_WORKERS = 256
#: The most runs in one Dask task (``--batch-size``).
MAX_BATCH = 1000
#: The most trials of one identification plan, the longest trial [s], and the most command samples of the
#: whole plan (trials x samples per trial: 2 000 000 rows are ~100 MB of commands, 5.6 h of rig time at 100 Hz).
MAX_PLAN_TRIALS = 100
MAX_PLAN_TRIAL_S = 3600.0
#: The shortest trial of a plan [s]: the identification's 10 s (``design.numeric_csv.MIN_TRIAL_S``) and a
#: margin, because the rig records a trial from its first frame to its last, a frame period or two short of
#: the plan (a 10 s plan gave 9.992 s of data, which ``identify --data`` refused).
MIN_PLAN_TRIAL_S = 11.0
MAX_PLAN_SAMPLES = 2_000_000
#: ``free-response``: the longest release [s] and the most recorded points (duration / step).
MAX_FREE_RESPONSE_S = 600.0
MAX_FREE_RESPONSE_POINTS = 1_000_000
#: ``fmu check --duration-s``: the longest free response it compares [s] (0 skips it).
MAX_CHECK_S = 600.0
#: The spec: verification samples, margin angles and margin-passing candidates co-simulated.
MAX_SPEC_SAMPLES = 1000
MAX_SPEC_ANGLES = 16
MAX_SPEC_VERIFIED = 100


def show(value: Any) -> str:
    """A value as a message shows it: on one short line (a 5001-digit integer is not printed whole)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and abs(value) >= 10**20:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value).replace("\n", " ")
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class Range:
    """An inclusive range ``lo .. hi`` of one input, in ``unit``.

    Attributes
    ----------
    lo, hi : float
        The bounds; ``hi`` inclusive, ``lo`` inclusive unless ``lo_open``.
    unit : str
        The unit the value is in (shown in the message and the docs' table).
    integer : bool
        The value must be an integer (not a float, not a bool).
    lo_open, hi_open : bool
        ``lo`` (a duration > 0) or ``hi`` itself is excluded.
    off : float or None
        One value outside ``lo .. hi`` that means "off" (a rate limit of 0 is no limit).
    """

    lo: float
    hi: float
    unit: str = ""
    integer: bool = False
    lo_open: bool = False
    off: float | None = None
    hi_open: bool = False

    def contains(self, x: float) -> bool:
        """``x`` in the range (or the "off" value)."""
        if self.off is not None and x == self.off:
            return True
        return (x > self.lo if self.lo_open else x >= self.lo) and (x < self.hi if self.hi_open else x <= self.hi)

    def text(self) -> str:
        """The range as a message says it: ``in 1..100 psi``, ``> 0 and <= 3600 s``, ``0 (off) or in ...``."""
        unit = f" {self.unit}" if self.unit else ""
        lo, hi = _num(self.lo), _num(self.hi)
        if self.lo_open or self.hi_open:
            body = f"{'>' if self.lo_open else '>='} {lo} and {'<' if self.hi_open else '<='} {hi}{unit}"
        else:
            body = f"in {lo}..{hi}{unit}"
        return f"{_num(self.off)} (off) or {body}" if self.off is not None else body

    def doc(self) -> str:
        """The range as docs/rig.md's table writes it: ``[1 .. 100]``, ``(0 .. 3600]``, ``0 (off) or [1 .. 10]``."""
        body = f"{'(' if self.lo_open else '['}{_num(self.lo)} .. {_num(self.hi)}{')' if self.hi_open else ']'}"
        return f"{_num(self.off)} (off) or {body}" if self.off is not None else body

    def check(self, value: Any, where: str) -> Any:
        """``value`` if it is a number in the range (an int for ``integer``, else a float).

        Raises
        ------
        SoftsegError
            ``<where> = <value> must be ...``: not a number (a bool is none), not an integer, not finite,
            or outside the range.
        """
        number = _as_number(value, self.integer)
        if number is None:
            raise SoftsegError(f"{where} = {show(value)} must be {'an integer' if self.integer else 'a number'} "
                               f"{self.text()}")
        if not math.isfinite(number):
            raise SoftsegError(f"{where} = {show(value)} must be a finite number {self.text()}")
        if not self.contains(number):
            raise SoftsegError(f"{where} = {show(value)} must be {self.text()}")
        return number


def _num(x: float) -> str:
    """A bound as the messages and the docs write it: an integer in full (4294967295), else the shortest form."""
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else f"{x:g}"


def _as_number(value: Any, integer: bool) -> float | int | None:
    """``value`` as a plain int (``integer``) or float, or None when it is not one; a bool is not a number.

    numpy's scalars count (recognised by their module, so that this module needs no numpy).
    """
    if isinstance(value, bool):
        return None
    numpy_scalar = type(value).__module__ == "numpy"
    if integer:
        return int(value) if isinstance(value, int) or (numpy_scalar and hasattr(value, "__index__")) else None
    if isinstance(value, int | float) or (numpy_scalar and hasattr(value, "__float__")):
        return float(value)
    return None


#: The range of a seed.
SEED = Range(0, SEED_MAX, integer=True)
#: The ranges the library functions and the command line share (``softseg.cli.FLAG_RANGES`` maps the flags).
RUN_S = Range(0.0, MAX_RUN_S, "s", lo_open=True)
CHECK_S = Range(0.0, MAX_CHECK_S, "s")                      # fmu check: 0 skips the free response
FREE_RESPONSE_THETA0 = Range(-90.0, 90.0, "deg")
FREE_RESPONSE_S = Range(0.0, MAX_FREE_RESPONSE_S, "s", lo_open=True)
FREE_RESPONSE_STEP = Range(1e-4, 1.0, "s")
PLAN_TRIALS = Range(1, MAX_PLAN_TRIALS, "trials", integer=True)
PLAN_TRIAL_S = Range(MIN_PLAN_TRIAL_S, MAX_PLAN_TRIAL_S, "s")
NOISE_DEG = Range(0.0, 10.0, "deg")                          # a scenario's [sensor] noise_deg too
SWEEP_SAMPLES = Range(0, MAX_SWEEP_SAMPLES, "samples", integer=True)
WORKERS = Range(0, MAX_WORKERS, "workers", integer=True)
BATCH = Range(1, MAX_BATCH, "runs", integer=True)
PORT = Range(1, 65535, integer=True)
SPEED = Range(0.0, 1000.0, "x real time", lo_open=True)
TIME_ORIGIN = Range(-1e12, 1e12, "s")


def check_work(n: float, bound: float, where: str, what: str, why: str = "") -> None:
    """The work-size rule: refuse ``n`` units of work (samples, periods, rows) above ``bound`` before allocating.

    Raises
    ------
    SoftsegError
        ``<where>: <n> <what> is more than the <bound> softseg runs at once`` (and ``why``).
    """
    if not n <= bound:
        raise SoftsegError(f"{where}: {_amount(n)} {what} is more than the {_amount(bound)} softseg runs at once"
                           + (f" ({why})" if why else ""))


def _amount(x: float) -> str:
    """A count as an integer when it is one (``1000000000``), else with 6 digits."""
    return str(int(x)) if isinstance(x, int) or (math.isfinite(x) and float(x).is_integer() and abs(x) < 1e15) \
        else f"{x:.6g}"
