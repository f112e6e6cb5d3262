"""The policy every command shares: the workspace ``./softseg-out/`` (its ``params.toml`` and ``controller.toml``
picked up when present, ``no_workspace`` turns that off), the ``--plant`` merge, the box choice
(``identified|draft|FILE.toml``), where outputs go (``out``/``out_file``, the ``./softseg-out/`` defaults), the
"used" lines (which plant, box and gains file, with a short SHA-256, or which documented default), the range of
every numeric option, the old spellings and their one deprecation line, and the verdict: an :class:`Outcome` whose
``exit_code`` is 0 (success), 1 (a check or verification failed) or 2 (bad input, raised as a ``SoftsegError``).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softseg import accel
from softseg import ranges as R
from softseg.errors import SoftsegError
from softseg.files import OUT_ROOT, default_out, file_sha256
from softseg.ranges import Range

__all__ = ["WORKSPACE", "DEPRECATED", "FLAG_RANGES", "WARNED", "Outcome", "Say", "quiet", "say_to", "flushed",
           "stderr", "deprecation", "out_file", "need", "sha", "pick_up", "say_used", "choose_box",
           "true_plant_scenario", "print_verdict", "check_workers", "check_flags", "controller_names"]

#: The default output folder, and the workspace: design, cosim, sweep, envelope and rig virtual pick up
#: ``params.toml`` and ``controller.toml`` from it when present (``no_workspace=True`` turns that off).
WORKSPACE = OUT_ROOT   # ./softseg-out/: where every command writes unless told (softseg.files)

#: A "say" callable: one line of the command's output (stdout's ``print`` for the command line).
Say = Callable[[str], None]

#: The old spellings, kept for one release: (command, old option) -> (new option, the version that removes it).
DEPRECATED: dict[tuple[str, str], tuple[str, str]] = {
    ("rig low", "--config"): ("--rig", "0.2.0"),
    ("rig high", "--config"): ("--rig", "0.2.0"),
    ("rig safe", "--config"): ("--rig", "0.2.0"),
    ("rig status", "--config"): ("--rig", "0.2.0"),
    ("rig excite", "--config"): ("--rig", "0.2.0"),
    ("rig high", "--controller-file"): ("--gains", "0.2.0"),
    ("deploy", "--controller"): ("--gains", "0.2.0"),
    ("rig high", "--duration"): ("--duration-s", "0.2.0"),
    ("rig virtual", "--duration"): ("--duration-s", "0.2.0"),
    ("fmu check", "--run-seconds"): ("--duration-s", "0.2.0"),
    ("free-response", "--stop-time-s"): ("--duration-s", "0.2.0"),
    ("fmu build", "--force"): ("--overwrite", "0.2.0"),
    ("sweep", "--serial"): ("--workers 0", "0.2.0"),
    # --out FILE (a file where --out is now a folder): fmu build .fmu, identify/design .toml, report .pdf,
    # sweep .jsonl -- handled by out_file(), which names the file in its line
    ("*", "--out FILE"): ("--out-file FILE", "0.2.0"),
}

#: The range of every numeric option, checked before a command reads or writes anything (docs/rig.md, "Threat
#: model and limits", lists them): (command, flag) -> (keyword, range).  Counts and durations are the work-size
#: bounds of softseg.ranges, which the library functions check too.
FLAG_RANGES: dict[tuple[str, str], tuple[str, Range]] = {
    ("fmu check", "--duration-s"): ("duration_s", R.CHECK_S),
    ("free-response", "--theta0-deg"): ("theta0_deg", R.FREE_RESPONSE_THETA0),
    ("free-response", "--duration-s"): ("duration_s", R.FREE_RESPONSE_S),
    ("free-response", "--step-s"): ("step_s", R.FREE_RESPONSE_STEP),
    ("identify", "--trials"): ("trials", R.PLAN_TRIALS),
    ("identify", "--duration-s"): ("duration_s", R.PLAN_TRIAL_S),
    ("identify", "--seed"): ("seed", R.SEED),
    ("identify", "--noise-deg"): ("noise_deg", R.NOISE_DEG),
    ("design", "--workers"): ("workers", R.WORKERS),
    ("envelope", "--workers"): ("workers", R.WORKERS),
    ("cosim", "--port"): ("port", R.PORT),
    ("cosim", "--speed"): ("speed", R.SPEED),
    ("report", "--seed"): ("seed", R.SEED),
    ("sweep", "--samples"): ("samples", R.SWEEP_SAMPLES),
    ("sweep", "--seed"): ("seed", R.SEED),
    ("sweep", "--workers"): ("workers", R.WORKERS),
    ("sweep", "--batch-size"): ("batch_size", R.BATCH),
    ("rig high", "--duration-s"): ("duration_s", R.RUN_S),
    ("rig high", "--time-origin"): ("time_origin", R.TIME_ORIGIN),
    ("rig virtual", "--duration-s"): ("duration_s", R.RUN_S),
    ("rig virtual", "--port"): ("port", R.PORT),
    ("rig virtual", "--speed"): ("speed", R.SPEED),
    ("rig watch", "--port"): ("port", R.PORT),
}

#: The old spellings already warned about in this process (one line each).
WARNED: set[str] = set()

_DEFAULTS = {"plant": "the documented plant (docs/model.md)",
             "box": "the draft's bounds around the plant (docs/model.md)",
             "gains": "the documented hand-tuned gains (docs/controllers.md)"}


@dataclass
class Outcome:
    """What a workflow returns: its exit status and the library's result (whose attributes it forwards).

    ``exit_code`` is 0 when the command did its work, 1 when a check or verification failed (``error`` holds
    the failed check's exception when one was raised); bad input is a ``SoftsegError``, never an Outcome.
    """

    exit_code: int = 0
    result: Any = None
    paths: dict[str, Path] = field(default_factory=dict)
    error: BaseException | None = None

    @property
    def status(self) -> str:
        """``"ok"`` (exit 0), ``"failed"`` (exit 1) or ``"exit N"``."""
        return {0: "ok", 1: "failed"}.get(self.exit_code, f"exit {self.exit_code}")

    @property
    def ok(self) -> bool:
        return self.exit_code == 0

    def __getattr__(self, name: str):
        if name.startswith("__") or name in ("result", "exit_code", "paths", "error"):
            raise AttributeError(name)
        result = self.__dict__.get("result")
        if result is None:
            raise AttributeError(name)
        return getattr(result, name)

    def __str__(self) -> str:
        return str(self.result) if self.result is not None else f"exit status {self.exit_code}"


def quiet(line: str = "") -> None:
    """A ``say`` that drops every line (the library's default for silent calls)."""


def say_to(say: Say | None) -> Say:
    """``say``, or :func:`quiet` for None."""
    return quiet if say is None else say


def flushed(say: Say) -> Say:
    """``say``, then stdout flushed (lines other processes' output interleaves with)."""
    def out(line: str = "") -> None:
        say(line)
        sys.stdout.flush()
    return out


def stderr(line: str) -> None:
    """One line on stderr (the failure lines of exit status 1, ``softseg: ...``)."""
    print(line, file=sys.stderr)


def deprecation(old: str, new: str) -> None:
    """One stderr line per old spelling and process."""
    if old not in WARNED:
        WARNED.add(old)
        print(f"softseg: warning: {old} is deprecated and goes in the next release: use {new}", file=sys.stderr)


def out_file(out: str | None, out_file: str | None, suffix: str, name: str) -> Path:
    """The file a command writes: ``out_file``, else ``out``/``name``, else ./softseg-out/``name``.

    An ``out`` ending in ``suffix`` is the old spelling (``--out`` was a file for this command): it still
    names the file, with a deprecation line.
    """
    if out_file:
        if out:
            raise SoftsegError("give --out DIR or --out-file FILE, not both")
        return Path(out_file)
    if out:
        if Path(out).suffix.lower() == suffix:
            deprecation(f"--out {Path(out).name}", f"--out-file {Path(out).name} (--out is a folder)")
            return Path(out)
        return Path(out) / name
    return default_out(name)


def need(value, flag: str, command: str):
    """``value``, or a ``SoftsegError`` "``command`` needs ``flag``" when it is missing."""
    if value in (None, ""):
        raise SoftsegError(f"{command} needs {flag}")
    return value


def sha(path) -> str:
    """The first 12 hex digits of a file's SHA-256 (what the "used" lines print)."""
    return file_sha256(path)[:12]


def pick_up(params: str | None, gains: str | None, *, no_workspace: bool = False,
            kinds: tuple[str, ...] = ("params", "gains")) -> tuple[str | None, str | None, dict[str, str]]:
    """``params`` and ``gains``, each taken from ./softseg-out/ (params.toml, controller.toml) when not given.

    Returns ``(params, gains, used_from)``; ``used_from`` says which came from the workspace (for
    :func:`say_used`).
    """
    used_from: dict[str, str] = {}
    if no_workspace:
        return params, gains, used_from
    ws = Path.cwd() / WORKSPACE
    values = {"params": params, "gains": gains}
    for attr, name in (("params", "params.toml"), ("gains", "controller.toml")):
        if attr in kinds and values[attr] is None and (ws / name).is_file():
            values[attr] = str(Path(WORKSPACE) / name)
            used_from[attr] = "workspace"
    return values["params"], values["gains"], used_from


def say_used(say: Say, *what: str, params: str | None = None, gains: str | None = None,
             used_from: dict[str, str] | None = None) -> None:
    """The first lines of a command: the plant, box and gains files it uses, with short SHA-256s, and (with
    ``"controllers"``) whether the controllers run compiled or as pure Python (:func:`softseg.accel.describe`)."""
    src = {"plant": params, "box": params, "gains": gains}
    for key in what:
        if key == "controllers":
            say(f"controllers: {accel.describe()}")
            continue
        path = src[key]
        if not path:
            say(f"{key}: {_DEFAULTS[key]}")
            continue
        if not isinstance(path, str | os.PathLike):   # a library call's object (Parameters, Gains): no file
            continue
        if not Path(path).is_file():
            return  # the command's own check names the missing file (exit 2)
        how = " (from the workspace ./softseg-out/; --no-workspace ignores it)" if (
            (used_from or {}).get("params" if key != "gains" else "gains") == "workspace") else ""
        say(f"{key}: {path} (sha256 {sha(path)}){how}")


def choose_box(box: str | None, params: str | None):
    """The box: ``identified`` (the default with params), ``draft`` (the default without) or a box TOML."""
    from softseg.design.tuning.box import load_box

    return load_box(box or ("identified" if params else "draft"), params=params)


def true_plant_scenario(scenario, plant_file: str | None, say: Say = print):
    """The scenario, on the plant of ``plant_file`` when given: the file's [plant] keys win, the scenario's
    other [plant] keys stay (docs/design.md, "The true plant"); says which of its keys the file replaced."""
    from softseg.design.simulation import scenario as scenarios

    Scenario, load_scenario = scenarios.Scenario, scenarios.load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if not plant_file:
        return sc
    plant = scenarios.load_plant_file(plant_file)
    replaced = scenarios.plant_overridden(sc, plant)
    if replaced:
        say(f"note: --plant {plant_file} replaces the scenario's [plant] {', '.join(replaced)}")
    say(f"true plant: {sc.name} with the [plant] table of {plant_file}")
    return scenarios.with_plant(sc, plant)


def print_verdict(say: Say, what: str, metrics: dict) -> bool:
    """Say why a run is not ok (DIVERGED with the reason, or FAILED with each task rule it broke); True if ok."""
    status = metrics.get("status", "ok")
    if status == "diverged":
        say(f"DIVERGED: {what}: {metrics.get('diverged_reason')}")
    elif status == "failed":
        say(f"FAILED: {what}: the task was not done")
        for line in metrics.get("failures") or []:
            say(f"  - {line}")
    return status == "ok"


def controller_names() -> tuple[str, ...]:
    """The rig's controllers, by name (the choices of ``--controller``)."""
    from softseg.realtime import controllers

    return tuple(controllers.CONTROLLERS)


def check_workers(workers: int | None) -> None:
    if workers is not None and workers < 0:
        raise SoftsegError(f"--workers {workers}: must be >= 0 (0 runs in this process)")


def check_flags(command: str, values: dict[str, Any]) -> None:
    """Every numeric option of ``command`` within :data:`FLAG_RANGES`: ``--step-s 1e-09: must be in ...``."""
    for (cmd, flag), (dest, rng) in FLAG_RANGES.items():
        value = values.get(dest) if cmd == command else None
        if value is not None and not (isinstance(value, int | float) and math.isfinite(value)
                                      and rng.contains(value)):
            raise SoftsegError(f"{flag} {value!r}: must be {rng.text()}")
