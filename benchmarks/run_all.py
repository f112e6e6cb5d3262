"""Run every benchmark in this folder and collect their figures into ``benchmarks/results.json``.

Every ``benchmarks/*.py`` except this one (and files starting with ``_``) is a benchmark; each runs as
its own process, ``python SCRIPT --json TMP`` (with its default arguments, or lighter ones with
``--quick``), one after the other so that they do not disturb each other.  Their JSON files differ; each
is reduced to a list of figures::

    {"benchmark", "name", "value", "unit", "target", "baseline", "baseline_name", "ratio", "pass"}

``target`` is a condition as text (">= 1000", "<= 60", "ratio <= 1") or None; ``baseline`` is the
figure's baseline measured in the same run, in the same unit, and ``ratio = value / baseline``; ``pass``
is the benchmark's own verdict (None without a target).  A benchmark whose JSON has a top-level
``figures`` list in that layout is taken as it is (the convention for new benchmarks, e.g.
``benchmarks/sweep.py``); for the older ones an extractor below knows their layout; for an unknown
layout every number becomes a figure without target.  ``results.json`` also holds each benchmark's
exit status, wall time and its own JSON (``details``).

    python benchmarks/run_all.py [--only NAME ...] [--skip NAME ...] [--quick] [--out PATH]

Exit status 1 if a benchmark failed to run (a missed target is not a failure), else 0.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SRC = HERE.parent / "src"
#: Lighter arguments for --quick (figures for a smoke test, not the official ones).
QUICK_ARGS = {"fmu_step.py": ["--repeats", "2"], "cosim.py": ["--repeats", "2"], "report.py": ["--quick"],
              "accel_calls.py": ["--repeats", "1"],
              "rig.py": ["--seconds", "10"], "sweep.py": ["--runs", "20", "--rounds", "1"], "envelope.py": ["--quick"]}
TIMEOUT_S = 1800


def discover(only=(), skip=()) -> list[Path]:
    """The benchmark scripts, by name; `only` / `skip` by file name with or without ``.py``."""
    def norm(names):
        return {n if n.endswith(".py") else f"{n}.py" for n in names}

    only, skip = norm(only), norm(skip)
    scripts = [p for p in sorted(HERE.glob("*.py")) if p.name != Path(__file__).name and not p.name.startswith("_")]
    unknown = (only | skip) - {p.name for p in scripts}
    if unknown:
        raise SystemExit(f"run_all.py: no benchmark named {', '.join(sorted(unknown))} in {HERE}")
    return [p for p in scripts if (not only or p.name in only) and p.name not in skip]


def has_json_option(script: Path) -> bool:
    """Whether the script takes ``--json`` (all of ours do; a new one might not)."""
    return '"--json"' in script.read_text()


# --------------------------------------------------------------------------- figures from each layout
def fig(bench, name, value, unit, target=None, baseline=None, baseline_name=None, passed=None, ratio=None):
    if ratio is None and baseline not in (None, 0) and value is not None:
        ratio = value / baseline
    return {"benchmark": bench, "name": name, "value": value, "unit": unit, "target": target, "baseline": baseline,
            "baseline_name": baseline_name, "ratio": ratio, "pass": passed}


def from_fmu_step(d: dict) -> list[dict]:
    us, tg, ok = d["us_per_step"], d["targets_us"], d["pass"]
    base = ("python", "Python rk4_step on the generated model")
    return [
        fig("fmu_step", "FMU 1 ms step, fmpy raw ctypes", us["fmpy"], "us/step", f"<= {tg['fmpy']:g}", us[base[0]],
            base[1], ok["fmpy"]),
        fig("fmu_step", "FMU 1 ms step, C host", us["c"], "us/step", f"<= {tg['c']:g}", us[base[0]], base[1], ok["c"]),
        fig("fmu_step", "FMU 1 ms step, fmpy FMU2Slave methods", us["fmpy_methods"], "us/step", None, us[base[0]],
            base[1]),
        fig("fmu_step", "FMU 1 ms step, fmpy list API", us["fmpy_lists"], "us/step", None, us[base[0]], base[1]),
        fig("fmu_step", "Python rk4_step (baseline)", us["python"], "us/step"),
    ]


def from_cosim(d: dict) -> list[dict]:
    cl, ol, tg, ok = d["closed_loop"], d["open_loop"], d["targets"], d["pass"]
    p99 = d["controller_step_us"]["best_round"]["p99"]
    return [
        fig("cosim", "closed-loop co-simulation, real-time factor", cl["real_time_factor"], "x real time",
            f">= {tg['real_time_factor_min']:g}", d["duration_s"] / ol["loaded_wall_s"],
            "open loop, simulate_fmu with the instance reused", ok["rtf"]),
        fig("cosim", "closed-loop co-simulation wall time", cl["wall_s"], "s", f"ratio <= {tg['ratio_max']:g}",
            ol["loaded_wall_s"], "open loop, simulate_fmu with the instance reused", ok["ratio"]),
        fig("cosim", "SMCWNDOS controller step p99", p99, "us", f"<= {tg['p99_us_max']:g}", None, None, ok["p99"]),
    ]


def from_identify_design(d: dict) -> list[dict]:
    cosim_name = next((k for k in d if k.startswith("one co-simulation")), None)
    base = d[cosim_name]["seconds"] if cosim_name else None
    out = []
    for name, row in d.items():
        target = row.get("target_s")
        out.append(fig("identify_design", name, row["seconds"], "s", None if target is None else f"<= {target:g}",
                       None if name == cosim_name else base, None if name == cosim_name else cosim_name,
                       None if target is None else row["seconds"] <= target,
                       ratio=None if name == cosim_name else row.get("ratio_to_cosim")))
    return out


def from_report(d: dict) -> list[dict]:
    out = [fig("report", "report wall time", d["total_s"], "s", f"<= {d['target_s']:g}", d["cosim_s"],
               "one co-simulation (smcwndos, object)", d["total_s"] <= d["target_s"])]
    # the stage labels are the pipeline's progress lines, whose numbers change: keep "[i/7] first-word"
    out += [fig("report", f"report stage {' '.join(s['stage'].split()[:2])}", s["seconds"], "s", None, d["cosim_s"],
                "one co-simulation (smcwndos, object)") for s in d.get("stages", [])]
    return out


def from_rig(d: dict) -> list[dict]:
    c, lo, hi, lat = d["controller_step"], d["low_level_120hz"], d["high_level_120hz"], d["frame_to_dac"]
    return [
        fig("rig", "controller + allocation step p99", c["p99_us"], "us", "<= 30", None, None, c["p99_us"] <= 30),
        fig("rig", "low level at 120 Hz, jitter p99", lo["jitter_us_p99"], "us", "<= 200", None, None,
            lo["jitter_us_p99"] <= 200),
        fig("rig", "low level at 120 Hz, overruns", lo["overruns"], "periods", "== 0", None, None, lo["overruns"] == 0),
        fig("rig", "low level at 120 Hz, skipped periods", lo["skipped_periods"], "periods"),
        fig("rig", "high level work at 120 Hz, jitter p99", hi["jitter_us_p99"], "us", "<= 200", None, None,
            hi["jitter_us_p99"] <= 200),
        fig("rig", "high level work at 120 Hz, overruns", hi["overruns"], "periods", "== 0", None, None,
            hi["overruns"] == 0),
        fig("rig", "NatNet frame -> DAC write, median", lat["median_ms"], "ms"),
        fig("rig", "NatNet frame -> DAC write, p99", lat["p99_ms"], "ms"),
    ]


EXTRACTORS = {"fmu_step": from_fmu_step, "cosim": from_cosim, "identify_design": from_identify_design,
              "report": from_report, "rig": from_rig}


def leaves(bench: str, d, prefix: str = "") -> list[dict]:
    """Every number of an unknown layout as a figure without unit or target."""
    if isinstance(d, dict):
        return [f for k, v in d.items() for f in leaves(bench, v, f"{prefix}{k}.")]
    if isinstance(d, bool) or not isinstance(d, int | float):
        return []
    return [fig(bench, prefix.rstrip("."), d, "")]


def figures_of(bench: str, d) -> list[dict]:
    if isinstance(d, dict) and isinstance(d.get("figures"), list):
        return [{"benchmark": bench, **{k: f.get(k) for k in ("name", "value", "unit", "target", "baseline",
                                                                "baseline_name", "ratio", "pass")}}
                for f in d["figures"]]
    if bench in EXTRACTORS:
        try:
            return EXTRACTORS[bench](d)
        except (KeyError, TypeError, ZeroDivisionError) as exc:  # the layout changed: keep the numbers anyway
            print(f"  {bench}: unexpected JSON layout ({type(exc).__name__}: {exc}); taking every number",
                  file=sys.stderr)
    return leaves(bench, d)


# --------------------------------------------------------------------------- running
def run_one(script: Path, quick: bool, tmp: Path) -> dict:
    bench = script.stem
    out = tmp / f"{bench}.json"
    args = [sys.executable, str(script)]
    if has_json_option(script):
        args += ["--json", str(out)]
    if quick:
        args += QUICK_ARGS.get(script.name, [])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(SRC), env.get("PYTHONPATH", "")) if p)  # a source checkout
    print(f"== {script.name}: {' '.join(args[1:])}", flush=True)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(args, cwd=tmp, env=env, timeout=TIMEOUT_S, text=True, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT)
        rc, output = proc.returncode, proc.stdout
    except subprocess.TimeoutExpired as exc:
        output = exc.stdout or ""
        rc, output = None, output.decode(errors="replace") if isinstance(output, bytes) else output
    seconds = time.perf_counter() - t0
    print(output.rstrip())
    details = None
    if out.is_file():
        try:
            details = json.loads(out.read_text())
        except json.JSONDecodeError as exc:
            print(f"  {script.name}: its JSON is not valid ({exc})", file=sys.stderr)
    status = "ok" if rc == 0 and (details is not None or not has_json_option(script)) else \
        ("timeout" if rc is None else "failed")
    return {"script": script.name, "status": status, "returncode": rc, "seconds": seconds,
            "args": args[2:], "figures": figures_of(bench, details) if details is not None else [],
            "details": details, "output_tail": output.splitlines()[-20:] if status != "ok" else []}


def table(figures: list[dict]) -> str:
    def num(x):
        return "-" if x is None else (f"{x:.4g}" if isinstance(x, float) else str(x))

    head = ("benchmark", "figure", "value", "unit", "target", "ratio", "")
    rows = [(f["benchmark"], f["name"][:58], num(f["value"]), f["unit"] or "", f["target"] or "", num(f["ratio"]),
             {True: "PASS", False: "MISS", None: ""}[f["pass"]]) for f in figures]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) if i in (2, 5) else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
                     for r in [head, *rows])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", default=(), metavar="NAME", help="run only these (e.g. sweep cosim)")
    ap.add_argument("--skip", nargs="+", default=(), metavar="NAME", help="do not run these")
    ap.add_argument("--quick", action="store_true", help="lighter arguments: a smoke test, not the official figures")
    ap.add_argument("--out", type=Path, default=HERE / "results.json", help="default benchmarks/results.json")
    args = ap.parse_args(argv)

    scripts = discover(args.only, args.skip)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="softseg-bench-all-") as tmp:
        runs = [run_one(s, args.quick, Path(tmp)) for s in scripts]
    figures = [f for r in runs for f in r["figures"]]
    results = {
        "generated_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "quick": args.quick, "seconds": time.perf_counter() - started,
        "environment": {"machine": platform.machine(), "python": platform.python_version(),
                        "cores": os.cpu_count(), "platform": platform.platform()},
        "figures": figures,
        "benchmarks": {r["script"]: {k: v for k, v in r.items() if k != "figures"} for r in runs},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print()
    print(table(figures))
    failed = [r["script"] for r in runs if r["status"] != "ok"]
    print(f"\n{len(runs)} benchmarks in {results['seconds']:.0f} s, {len(figures)} figures -> {args.out}"
          + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
