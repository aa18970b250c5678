"""Offline simulation speed: real-time factor of `simulate()` with the compiled and the pure-Python plant,
and what the compiled plant costs to start.

    .venv/bin/python benchmarks/bench_sim.py [--scenario fig4-circle-mismatch] [--repeats 5] [--cpu N] [--no-write]

`repeats` rounds; each round runs every controller with the compiled and then the pure plant, each run
after a bare-Python baseline (the same 60 multiply-adds as bench_control.py), so a busy machine shows
as a slower baseline in the same run and a change of load hits every row alike. The real-time factor is
simulated time over the wall time of the loop (control step + plant + recording); one more run per
controller and round times every cycle for the median and p99. Start-up is measured in fresh processes: `import fivebar_rt`, numba's first compile
(an empty cache directory), a load from the cache, and the whole `fivebar-rt simulate` command.
Replaces the "Offline simulation speed" section of docs/performance.md unless --no-write.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fivebar_rt import native
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.build import load_controllers
from fivebar_rt.model import load_robot_config
from fivebar_rt.scenario import named_scenario
from fivebar_rt.simulate import simulate

DOC = Path(__file__).resolve().parent.parent / "docs" / "performance.md"
SECTION = "## Offline simulation speed"
CONTROLLERS = ("ctc", "smc", "fsmc")


def bare_python_us(calls=20000, a=1.0001, b=0.9999):
    """Mean µs of bench_control's baseline over `calls` calls: cheap enough to run before every simulation."""
    t0 = time.perf_counter_ns()
    for _ in range(calls):
        x = 0.0
        for _ in range(6):
            x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b  # noqa: E702
            x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b  # noqa: E702
    return (time.perf_counter_ns() - t0) / calls / 1e3


def cycle_times(robot, controllers, scenario, name):
    """(median, p99) µs of one cycle, from a run that stamps every cycle (the stamp costs ≈ 0.2 µs)."""
    cycles = int(round(scenario.duration_s / scenario.dt_s)) + 1
    stamps = [0] * cycles
    clock = time.perf_counter_ns

    def stamp(k, _step):
        stamps[k] = clock()
    simulate(robot, controllers, scenario, name, on_cycle=stamp)
    d = np.diff(np.asarray(stamps, dtype=np.float64)) / 1e3
    return float(np.median(d)), float(np.percentile(d, 99))


def in_fresh_process(code: str, env=None) -> dict:
    """Run `code` in a new interpreter; it prints a Python dict literal of its timings."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, **(env or {})}, timeout=600)
    return eval(out.stdout.strip().splitlines()[-1])   # noqa: S307 (our own child's output)


IMPORT_ONLY = """
import sys, time
t0 = time.perf_counter(); import fivebar_rt.cli, fivebar_rt.loop, fivebar_rt.simulate; t1 = time.perf_counter()
print({"import_s": t1 - t0, "numba_imported": "numba" in sys.modules})
"""
COMPILE = """
import time
t0 = time.perf_counter(); import numba; t1 = time.perf_counter()
import fivebar_rt.sim.compiled; t2 = time.perf_counter()
print({"numba_s": t1 - t0, "compile_s": t2 - t1})
"""
WHOLE_RUN = """
import time
t0 = time.perf_counter()
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.build import load_controllers
from fivebar_rt.model import load_robot_config
from fivebar_rt.scenario import named_scenario
from fivebar_rt.simulate import simulate
run = simulate(load_robot_config(CONFIG_DIR / "robot.yaml"), load_controllers(CONFIG_DIR / "controllers.yaml"),
               named_scenario({scenario!r}), "fsmc", compiled={compiled})
print({{"total_s": time.perf_counter() - t0, "loop_s": run.wall_s}})
"""


def startup(scenario: str) -> dict:
    imports = in_fresh_process(IMPORT_ONLY)
    with tempfile.TemporaryDirectory() as cache:
        cold = in_fresh_process(COMPILE, {"NUMBA_CACHE_DIR": cache})
        warm = in_fresh_process(COMPILE, {"NUMBA_CACHE_DIR": cache})
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "simulate", "--controller", "fsmc", "--scenario",
                    scenario], capture_output=True, check=True, timeout=600)
    command_s = time.perf_counter() - t0
    whole = {c: in_fresh_process(WHOLE_RUN.format(scenario=scenario, compiled=c)) for c in (True, False)}
    return {"imports": imports, "cold": cold, "warm": warm, "command_s": command_s, "whole": whole}


def replace_section(doc: Path, text: str) -> None:
    """Put `text` in place of the section from SECTION up to the next `## ` heading (or append it)."""
    old = doc.read_text() if doc.exists() else ""
    start = old.find(SECTION)
    if start < 0:
        doc.write_text(old.rstrip("\n") + "\n\n" + text)
        return
    end = old.find("\n## ", start + len(SECTION))
    doc.write_text(old[:start] + text + (old[end + 1:] if end >= 0 else ""))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="fig4-circle-mismatch")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--cpu", type=int, help="run on this CPU only (away from a real-time process on another)")
    args = parser.parse_args(argv)
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    robot, controllers = load_robot_config(CONFIG_DIR / "robot.yaml"), load_controllers(CONFIG_DIR / "controllers.yaml")
    scenario = named_scenario(args.scenario)
    cycles = int(round(scenario.duration_s / scenario.dt_s)) + 1
    simulate(robot, controllers, scenario, "ctc")          # the compiled plant loaded, caches warm
    load = os.getloadavg()[0]

    # Round-robin over controllers and plants, so a change in the machine's load hits every row alike.
    factors = {(name, compiled): [] for name in CONTROLLERS for compiled in (True, False)}
    timings = {name: [] for name in CONTROLLERS}
    baselines = []
    for _ in range(args.repeats):
        for name in CONTROLLERS:
            for compiled in (True, False):
                baselines.append(bare_python_us())
                factors[name, compiled].append(
                    simulate(robot, controllers, scenario, name, compiled=compiled).realtime_factor)
            timings[name].append(cycle_times(robot, controllers, scenario, name))   # compiled plant
    rows, unshared, mean = [], {}, {}
    for name in CONTROLLERS:
        med, p99 = min(timings[name])          # the least disturbed of the timed runs
        unshared[name] = scenario.dt_s * 1e6 / med
        mean[name] = float(np.median(factors[name, True]))
        timed = f"{med:.1f} / {p99:.1f} ({scenario.dt_s * 1e6 / med:.0f}×)"
        for compiled in (True, False):
            f = np.asarray(factors[name, compiled])
            rows.append((name, "compiled (numba)" if compiled else "pure Python", float(np.median(f)), f.min(), f.max(),
                         scenario.duration_s / float(np.median(f)) / cycles * 1e6, timed if compiled else "—"))
    base = float(np.median(baselines))
    s = startup(args.scenario)

    table = ["| controller | plant | real-time factor, median (min–max) | µs per cycle (mean) | "
             "per cycle / baseline | one cycle timed: median / p99 µs (dt / median) |", "|---|---|---|---|---|---|"]
    for name, plant, med_f, lo, hi, per_cycle, timed in rows:
        table.append(f"| {name} | {plant} | {med_f:.0f}× ({lo:.0f}–{hi:.0f}) | {per_cycle:.1f} | "
                     f"{per_cycle / base:.1f}× | {timed} |")
    w, c = s["whole"], s["cold"]
    text = "\n".join([
        SECTION,
        "",
        f"Measured {datetime.date.today()} on {platform.node()} ({os.cpu_count()} vCPUs, Python "
        f"{platform.python_version()}, numba {__import__('numba').__version__}, load average {load:.1f} "
        f"from other work; the control path {native.status()}: fivebar_rt/native.py) with",
        "",
        f"    .venv/bin/python benchmarks/bench_sim.py --scenario {args.scenario} --repeats {args.repeats}"
        + (f" --cpu {args.cpu}" if args.cpu is not None else ""),
        "",
        f"Scenario {args.scenario}: {scenario.duration_s:g} s at {scenario.dt_s * 1e3:g} ms ({cycles} cycles), "
        f"one process, one core. {args.repeats} runs per row, in rounds over every row; bare-Python "
        f"baseline (bench_control.py's 60 multiply-adds) median {base:.2f} µs over the runs "
        f"({min(baselines):.2f}–{max(baselines):.2f}). The real-time factor times the loop only (set-up is "
        "below); the last column comes from one more run per repeat with every cycle timed (the stamp adds "
        "≈ 0.2 µs), the one with the lowest median: the median leaves out the cycles in which another "
        "process had our core (they make the p99), so dt / median is the factor on an unshared core, and "
        "the gap to the loop's mean is the time other work took.",
        "",
        *table,
        "",
        "Target (issue 2): ≥ 100× real time at 1 ms. With the compiled plant, on an unshared core "
        "(dt / median cycle): " + ", ".join(f"{n} {unshared[n]:.0f}×" for n in CONTROLLERS)
        + f" ({'met by all three' if min(unshared.values()) >= 100 else 'not met by all three'}); the loop's "
        "mean on this shared VM: " + ", ".join(f"{n} {mean[n]:.0f}×" for n in CONTROLLERS) + ". The compiled plant is `fivebar_rt.sim.compiled`: the "
        "model's own pure-float functions (`model.kinematics`, `model.dynamics`, `sim.integrator.rk4`) compiled by "
        "numba through `register_jitable`, one source for both plants; tests hold them equal to 1e-12 "
        "(tests/test_plant_compiled.py; bitwise equal on this machine). It is used whenever numba is "
        "installed (`pip install -e '.[fast]'`; the test extra pulls it); `Plant(..., compiled=False)` and "
        "`simulate(..., compiled=False)` force the pure one. What is left per cycle is the control "
        "step (bench_control.py's rows) and one call into the compiled plant.",
        "",
        "Start-up, each in a fresh process:",
        "",
        "| what | seconds |",
        "|---|---|",
        f"| `import fivebar_rt.cli, fivebar_rt.loop, fivebar_rt.simulate` (numba imported: "
        f"{'yes' if s['imports']['numba_imported'] else 'no'}) | {s['imports']['import_s']:.2f} |",
        f"| `import numba` | {c['numba_s']:.2f} |",
        f"| first compile of the plant (empty cache) | {c['compile_s']:.2f} |",
        f"| later runs: load from numba's cache (`__pycache__`, kept across runs) | {s['warm']['compile_s']:.2f} |",
        f"| `fivebar-rt simulate --controller fsmc --scenario {args.scenario}`, whole command | "
        f"{s['command_s']:.2f} |",
        f"| same run as a script, compiled plant: whole process / loop | {w[True]['total_s']:.2f} / "
        f"{w[True]['loop_s']:.2f} |",
        f"| same run as a script, pure-Python plant: whole process / loop | {w[False]['total_s']:.2f} / "
        f"{w[False]['loop_s']:.2f} |",
        "",
        "numba is imported by the first compiled `Plant`, never by `import fivebar_rt` or the daemon's "
        "control path (a test holds that). For one short run the import and cache load cost more than "
        "the compiled plant saves; the gain is in long runs, many runs per process (the paper benchmark) "
        "and the simulated drives of `run --sim`, which step the plant every cycle. "
        "The cache is keyed by a digest of the model sources, so an edit there compiles afresh instead of "
        "loading stale physics.",
        "",
    ])
    print(text)
    if not args.no_write:
        replace_section(DOC, text)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
