"""Check an FMU: fmpy's validation, its binary's symbols, a short free response.

Examples
--------
>>> from softseg.plant_fmu.check import check_fmu
>>> report = check_fmu("softseg-out/softseg_segment.fmu")   # doctest: +SKIP
>>> report.ok, print(report.format())                        # doctest: +SKIP
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from softseg.errors import SoftsegError
from softseg.plant_fmu.build import fmu_file
from softseg.plant_fmu.free_response import free_response
from softseg.ranges import CHECK_S

__all__ = ["CheckReport", "check_fmu", "binary_symbols", "ALLOWED_LIBRARIES"]

ALLOWED_LIBRARIES = {"libc.so.6", "libm.so.6"}
# weak references every gcc shared object carries (resolved to NULL when absent)
_WEAK_OK = {"__gmon_start__", "_ITM_deregisterTMCloneTable", "_ITM_registerTMCloneTable", "__cxa_finalize"}


@dataclass
class CheckReport:
    """What :func:`check_fmu` found; ``ok`` is False on any problem."""

    path: Path
    fmi_version: str = ""
    platforms: list[str] = field(default_factory=list)
    validation_problems: list[str] = field(default_factory=list)
    exported: list[str] = field(default_factory=list)
    undefined: list[str] = field(default_factory=list)
    needed: list[str] = field(default_factory=list)
    symbol_problems: list[str] = field(default_factory=list)
    free_response: str = ""
    run_problems: list[str] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        return [*self.validation_problems, *self.symbol_problems, *self.run_problems]

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_text(self) -> str:
        """The plain-text rendering, also ``str(result)`` (``format()`` is the old name)."""
        return self.format()

    def __str__(self) -> str:
        return self.to_text()

    def format(self) -> str:
        lines = [f"FMU {self.path}: FMI {self.fmi_version}, platforms {', '.join(self.platforms) or 'none'}"]
        lines.append(f"  fmpy validation: {'passed' if not self.validation_problems else 'FAILED'}")
        lines += [f"    - {p}" for p in self.validation_problems]
        lines.append(f"  exported symbols ({len(self.exported)}): {', '.join(self.exported)}")
        lines.append(f"  undefined symbols ({len(self.undefined)}): {', '.join(self.undefined)}")
        lines.append(f"  needed libraries: {', '.join(self.needed) or 'none'}")
        lines += [f"    - {p}" for p in self.symbol_problems]
        if self.free_response:
            lines += ["  " + s for s in self.free_response.splitlines()]
        lines += [f"    - {p}" for p in self.run_problems]
        lines.append("  result: " + ("OK" if self.ok else f"{len(self.problems)} problem(s)"))
        return "\n".join(lines)


def _tool(name: str) -> str:
    path = shutil.which(name)
    if not path:
        raise SoftsegError(f"'{name}' (binutils) is needed to list the FMU's symbols: apt-get install binutils")
    return path


def binary_symbols(binary: Path) -> tuple[list[str], list[str], list[str]]:
    """(exported, undefined, needed libraries) of a shared library, via nm/readelf."""
    nm = _tool("nm")
    exported = subprocess.run([nm, "-D", "--defined-only", str(binary)], capture_output=True, text=True,
                              check=True).stdout
    undefined = subprocess.run([nm, "-D", "--undefined-only", str(binary)], capture_output=True, text=True,
                               check=True).stdout
    dyn = subprocess.run([_tool("readelf"), "-d", str(binary)], capture_output=True, text=True, check=True).stdout
    exp = sorted(line.split()[-1] for line in exported.splitlines() if line.split()[-2:-1] in (["T"], ["W"]))
    und = sorted(" ".join(line.split()[-2:]) for line in undefined.splitlines() if line.strip())
    needed = re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", dyn)
    return exp, und, needed


def _symbol_problems(prefix: str, exported, undefined, needed) -> list[str]:
    problems = [f"exports {s}, which is not part of the {prefix} API" for s in exported if not s.startswith(prefix)]
    if not any(s == f"{prefix}GetVersion" for s in exported):
        problems.append(f"does not export {prefix}GetVersion")
    for entry in undefined:
        kind, name = entry.split(" ", 1) if " " in entry else ("U", entry)
        base = name.split("@")[0]
        if kind.lower() == "w" and base in _WEAK_OK:
            continue
        if "@GLIBC_" not in name:
            problems.append(f"undefined symbol {name} does not come from libc/libm")
    problems += [f"needs {lib}, beyond libc and libm" for lib in needed if lib not in ALLOWED_LIBRARIES]
    return problems


def check_fmu(path, run_seconds: float = 2.0) -> CheckReport:
    """Validate the FMU and run a short free response.

    Parameters
    ----------
    path : path
        The ``.fmu`` file.
    run_seconds : float
        Length of the free response [s], 0..600 (softseg.ranges.CHECK_S); 0 skips it.
    """
    import fmpy
    from fmpy.validation import validate_fmu

    CHECK_S.check(run_seconds, "check_fmu: run_seconds")   # -1 and NaN used to be taken as "skip"
    path = fmu_file(path)
    report = CheckReport(path)
    try:
        md = fmpy.read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises several types for broken XML
        raise SoftsegError(f"{path}: unreadable modelDescription.xml: {exc}") from None
    report.fmi_version = md.fmiVersion
    report.platforms = fmpy.supported_platforms(str(path))
    report.validation_problems = [str(p) for p in validate_fmu(str(path))]

    prefix = "fmi2" if md.fmiVersion.startswith("2") else "fmi3"
    identifier = (md.coSimulation or md.modelExchange).modelIdentifier
    with zipfile.ZipFile(path) as z, tempfile.TemporaryDirectory() as tmp:
        binaries = [n for n in z.namelist() if n.startswith("binaries/") and n.endswith((".so", ".dylib"))
                    and Path(n).stem == identifier]
        if not binaries:
            report.symbol_problems.append("no Linux/macOS binary for the model identifier")
        for name in binaries[:1]:
            binary = Path(z.extract(name, tmp))
            exp, und, needed = binary_symbols(binary)
            report.exported, report.undefined, report.needed = exp, und, needed
            report.symbol_problems += _symbol_problems(prefix, exp, und, needed)

    if run_seconds > 0 and not report.symbol_problems:
        try:
            r = free_response(path, stop_time_s=run_seconds)
        except Exception as exc:  # a check reports, it does not crash
            report.run_problems.append(f"free response failed: {exc}")
        else:
            report.free_response = r.summary()
            if not r.max_difference_rad < 1e-6:
                report.run_problems.append(f"FMU and Python model differ by {r.max_difference_rad:.3g} rad")
    return report
