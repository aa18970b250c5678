"""Fuzzy inference: time per call of exact `infer`, the fast path and scikit-fuzzy, and the
fast path's size and error, all measured in one run.

    .venv/bin/python benchmarks/bench_fuzzy.py            # print, and update docs/fuzzy.md
    .venv/bin/python benchmarks/bench_fuzzy.py --no-write # print only

The tables replace the text between the bench markers in docs/fuzzy.md.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from fivebar_rt.control.fuzzy import DEFAULT_STEPS_BETWEEN_PEAKS, ERROR_CHECK_SUBDIVISIONS, FuzzySurface, paper_fuzzy

DOC = Path(__file__).resolve().parent.parent / "docs" / "fuzzy.md"
BEGIN, END = "<!-- bench_fuzzy:begin -->", "<!-- bench_fuzzy:end -->"
COMMAND = ".venv/bin/python benchmarks/bench_fuzzy.py"


def per_call_us(engine, inputs) -> tuple[float, float]:
    """Median and p99 of single calls, in µs, each timed on its own as the loop would see it."""
    clock = time.perf_counter_ns
    for s, sdot in inputs[: max(1, len(inputs) // 100)]:  # warm up caches and the specialising interpreter
        engine(s, sdot)
    samples = []
    for s, sdot in inputs:
        start = clock()
        engine(s, sdot)
        samples.append(clock() - start)
    return statistics.median(samples) / 1e3, float(np.percentile(samples, 99)) / 1e3


def timer_overhead_us() -> float:
    clock = time.perf_counter_ns
    samples = []
    for _ in range(20000):
        start = clock()
        samples.append(clock() - start)
    return statistics.median(samples) / 1e3


def skfuzzy_engine(system):
    """The paper's system built in scikit-fuzzy (min AND/implication, max aggregation, centroid)."""
    import skfuzzy
    from skfuzzy import control

    universe = np.linspace(-1.0, 1.0, 2401)  # every peak on a sample (step 1/1200)
    labels, peaks = system.labels, system.peaks

    def variable(var):
        for k, label in enumerate(labels):
            var[label] = skfuzzy.trimf(universe, [peaks[max(k - 1, 0)], peaks[k], peaks[min(k + 1, len(peaks) - 1)]])
        return var

    s, sdot = variable(control.Antecedent(universe, "s")), variable(control.Antecedent(universe, "sdot"))
    out = variable(control.Consequent(universe, "tf", defuzzify_method="centroid"))
    rules = [control.Rule(sdot[r] & s[c], out[system.rules[i][j]])
             for i, r in enumerate(labels) for j, c in enumerate(labels)]
    # Without cache=False it replays stored answers for inputs it has seen, and times nothing.
    simulation = control.ControlSystemSimulation(control.ControlSystem(rules), cache=False)

    def infer(s_value, sdot_value):
        simulation.input["s"], simulation.input["sdot"] = s_value, sdot_value
        simulation.compute()
        return simulation.output["tf"]

    return infer


def timing_table(rng) -> str:
    system = paper_fuzzy()
    surface = system.surface()
    inputs = rng.uniform(-1.2, 1.2, (100_000, 2))  # a little beyond [-1, 1], so clipping runs too
    floats = inputs.tolist()
    warnings.filterwarnings("ignore", "Passing more than 2 positional", DeprecationWarning)  # skfuzzy vs numpy 2
    rows = [
        ("exact `FuzzySystem.infer`", system.infer, floats[:20_000]),
        ("fast path `surface(s, sdot)`", surface, floats),
        ("fast path, numpy.float64 inputs", surface, [tuple(p) for p in inputs[:20_000]]),
        ("scikit-fuzzy 0.5 `ControlSystemSimulation`", skfuzzy_engine(system), floats[:30]),
    ]
    lines = ["| engine | calls | median (µs) | p99 (µs) |", "|---|---:|---:|---:|"]
    for name, engine, args in rows:
        median, p99 = per_call_us(engine, args)
        lines.append(f"| {name} | {len(args)} | {median:,.2f} | {p99:,.2f} |")
    lines.append("")
    lines.append(f"Each call is timed alone with `perf_counter_ns`; the timer itself adds "
                 f"{timer_overhead_us():.2f} µs (median), included above. Inputs uniform in [-1.2, 1.2].")
    return "\n".join(lines)


def error_table(rng) -> str:
    system = paper_fuzzy()
    s, sdot = rng.uniform(-1, 1, (2, 100_000))
    exact = system.infer_array(s, sdot)
    pairs = list(zip(s.tolist(), sdot.tolist()))
    lines = [
        "| steps between peaks | nodes per axis | table entries (moment, area) | build (s) | measure `max_error` (s) | "
        "`max_error` | largest error at 100k random points |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for steps in (16, 24, DEFAULT_STEPS_BETWEEN_PEAKS, 48):
        start = time.perf_counter()
        surface = FuzzySurface(system, steps)
        build = time.perf_counter() - start
        start = time.perf_counter()
        max_error = surface.max_error     # measured on first read
        measure = time.perf_counter() - start
        nodes = steps * (len(system.peaks) - 1) + 1
        random_error = np.abs(np.array([surface(a, b) for a, b in pairs]) - exact).max()
        mark = " (default)" if steps == DEFAULT_STEPS_BETWEEN_PEAKS else ""
        lines.append(f"| {steps}{mark} | {nodes} | {2 * nodes * nodes} | {build:.3f} | {measure:.2f} | "
                     f"{max_error:.2e} | {random_error:.2e} |")
    return "\n".join(lines)


def alternatives_table() -> str:
    """Other ways to interpolate the same table, on the default grid, measured the same way."""
    system = paper_fuzzy()
    steps = DEFAULT_STEPS_BETWEEN_PEAKS
    nodes = np.linspace(-1.0, 1.0, steps * (len(system.peaks) - 1) + 1)  # the paper's peaks are even
    moment, area = system.moment_and_area_array(nodes[None, :], nodes[:, None])
    check = np.linspace(-1.0, 1.0, ERROR_CHECK_SUBDIVISIONS * (nodes.size - 1) + 1)
    cells = nodes.size - 1
    fraction = (check + 1.0) / 2.0 * cells
    cell = np.minimum(fraction.astype(int), cells - 1)
    u, v = (fraction - cell)[None, :], (fraction - cell)[:, None]
    col, row = cell[None, :], cell[:, None]
    exact = system.infer_array(check[None, :], check[:, None])

    def bilinear(z):
        return ((1 - u) * (1 - v) * z[row, col] + u * (1 - v) * z[row, col + 1]
                + (1 - u) * v * z[row + 1, col] + u * v * z[row + 1, col + 1])

    def crease_triangles(z):  # as FuzzySurface: split along the crease of each half-interval square
        z00, z10, z01, z11 = z[row, col], z[row, col + 1], z[row + 1, col], z[row + 1, col + 1]
        along = ((col // (steps // 2)) & 1) == ((row // (steps // 2)) & 1)
        main = np.where(u >= v, (1 - u) * z00 + (u - v) * z10 + v * z11, (1 - v) * z00 + (v - u) * z01 + u * z11)
        anti = np.where(u + v <= 1, (1 - u - v) * z00 + u * z10 + v * z01,
                        (u + v - 1) * z11 + (1 - v) * z10 + (1 - u) * z01)
        return np.where(along, main, anti)

    t_f = moment / area
    rows = [
        ("bilinear on T_f", bilinear(t_f)),
        ("crease-aligned triangles on T_f", crease_triangles(t_f)),
        ("bilinear on moment and area, then divide", bilinear(moment) / bilinear(area)),
        ("crease-aligned triangles on moment and area, then divide (`FuzzySurface`)",
         crease_triangles(moment) / crease_triangles(area)),
    ]
    lines = [f"| interpolation, {nodes.size}×{nodes.size} nodes | largest error |", "|---|---:|"]
    lines += [f"| {name} | {np.abs(value - exact).max():.2e} |" for name, value in rows]
    lines.append("")
    lines.append(f"Errors on the grid of every cell cut {ERROR_CHECK_SUBDIVISIONS}×{ERROR_CHECK_SUBDIVISIONS}.")
    return "\n".join(lines)


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import skfuzzy

    return (f"{cpu}, {os.cpu_count()} CPUs, Linux {platform.release()}; Python {platform.python_version()}, "
            f"numpy {np.__version__}, scikit-fuzzy {skfuzzy.__version__}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/fuzzy.md alone")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    report = "\n\n".join([
        f"Measured {datetime.datetime.now(datetime.UTC):%Y-%m-%d} on {machine()}, with `{COMMAND}`.",
        "### Time per call\n\n" + timing_table(rng),
        "### Fast path: size and error against exact inference\n\n" + error_table(rng),
        "### Why this interpolation\n\n" + alternatives_table(),
    ])
    print(report)
    if not args.no_write:
        text = DOC.read_text(encoding="utf-8")
        if BEGIN not in text or END not in text:
            print(f"{DOC}: bench markers missing, not written", file=sys.stderr)
            return 1
        head, rest = text.split(BEGIN, 1)
        DOC.write_text(f"{head}{BEGIN}\n{report}\n{END}{rest.split(END, 1)[1]}", encoding="utf-8")
        print(f"\nwritten to {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
