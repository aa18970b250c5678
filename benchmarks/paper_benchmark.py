"""The paper's claim as a benchmark: ONE gain set per controller over the whole scenario matrix.

    .venv/bin/python benchmarks/paper_benchmark.py            # all 216 scenarios × 3 controllers
    .venv/bin/python benchmarks/paper_benchmark.py --filter fig5 --controllers fsmc --set fsmc.kf_nm=3.5
    .venv/bin/python benchmarks/paper_benchmark.py --matrix both         # + the extended matrix: issue 12's targets
    .venv/bin/python benchmarks/paper_benchmark.py --case 'path=rectangle,dt=7ms,speed=2.3,payload=1.7kg'
    .venv/bin/python benchmarks/paper_benchmark.py --matrix extended --scheduler tcp://127.0.0.1:8786

Cases run as independent tasks through fivebar_rt/sweep.py: local processes (--workers, default the CPU
count) or a Dask cluster (--scheduler). Writes docs/paper-benchmark.md (--matrix paper) or
docs/extended-benchmark.md (extended, both), with plots in docs/img/, unless --no-write, --filter or --case.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import pickle
import platform
import sys
import time
from pathlib import Path

import extended_doc
import numpy as np

from fivebar_rt import matrix, sweep
from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.build import load_controllers
from fivebar_rt.extended import load_cases
from fivebar_rt.model import load_robot_config
from fivebar_rt.replay import plot_run
from fivebar_rt.scenario import load_scenario, named_scenario, scenario_names
from fivebar_rt.simulate import simulate

DOCS = Path(__file__).resolve().parent.parent / "docs"
PLOTS = ("fig5-circle-mismatch", "fig6-lemniscate-2x-dt5-mismatch-payload", "fig4-line-2x-mismatch")


def _overrides(pairs):
    by_controller = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        name, _, gain = key.partition(".")
        by_controller.setdefault(name, {})[gain] = value
    return by_controller


def is_offset(name):
    return not name.startswith("fig4")


def check_targets(results, torque_limit):
    """The issue's FSMC targets, each as (description, passed, detail)."""
    fsmc = {s: m for (s, c), m in results.items() if c == "fsmc"}
    smc = {s: m for (s, c), m in results.items() if c == "smc"}
    checks = []
    failed = [s for s, m in fsmc.items() if m is None or not math.isfinite(m.time_to_1mm_s)]
    checks.append(("every case converges (within 1 mm and stays)", not failed, f"{len(fsmc) - len(failed)}/{len(fsmc)}"))
    base = [m.converged_rms_mm for s, m in fsmc.items() if m and s.endswith("-mismatch") and "-2x" not in s and "-dt" not in s]
    checks.append(("converged RMS ≤ 0.2 mm, base speed, mismatched plant, 1 ms",
                   bool(base) and max(base) <= 0.2, f"worst {max(base, default=math.nan):.3f} mm"))
    rms = [m.converged_rms_mm for m in fsmc.values() if m]
    checks.append(("converged RMS ≤ 1 mm in every case", len(rms) == len(fsmc) and max(rms) <= 1.0,
                   f"worst {max(rms, default=math.nan):.3f} mm"))
    reach = [m.time_to_1mm_s for s, m in fsmc.items() if m and is_offset(s)]
    checks.append(("13 cm off the path → within 1 mm in ≤ 0.6 s", bool(reach) and max(reach) <= 0.6,
                   f"worst {max(reach, default=math.nan):.3f} s"))
    peak = [m.peak_torque_nm for m in fsmc.values() if m]
    checks.append((f"torque within the configured limit ({torque_limit} N·m)",
                   bool(peak) and max(peak) <= torque_limit + 1e-9, f"max {max(peak, default=math.nan):.3f} N·m"))
    ratios = [fsmc[s].chattering_nm_per_s / smc[s].chattering_nm_per_s
              for s in fsmc if fsmc[s] and smc.get(s) and smc[s].chattering_nm_per_s > 0]
    if ratios:
        checks.append(("chattering (torque total variation) no worse than SMC's",
                       float(np.median(ratios)) <= 1.0,
                       f"FSMC/SMC median {np.median(ratios):.2f}, worst {max(ratios):.2f}"))
    return checks


def summarise(results, controllers):
    rows = []
    for c in controllers:
        ms = {s: m for (s, cc), m in results.items() if cc == c}
        ok = [m for m in ms.values() if m and math.isfinite(m.time_to_1mm_s)]
        rms = [m.converged_rms_mm for m in ms.values() if m]
        reach = [m.time_to_1mm_s for s, m in ms.items() if m and is_offset(s)]
        chat = [m.chattering_nm_per_s for m in ms.values() if m]
        sat = [m.saturated_pct for m in ms.values() if m]
        rows.append(f"| {c} | {len(ok)}/{len(ms)} | {np.median(rms):.3f} | {max(rms):.3f} | "
                    f"{np.median(reach):.3f} | {max(reach):.3f} | {np.median(chat):.1f} | {np.median(sat):.2f} |")
    return ["| controller | converged | median RMS (mm) | worst RMS (mm) | median time to 1 mm (s) | "
            "worst time to 1 mm (s) | median torque TV (N·m/s) | median % saturated |",
            "|---|---|---|---|---|---|---|---|", *rows]


def shortfalls(results, controller):
    """Where a controller misses the FSMC targets with its single gain set."""
    out = []
    for (s, c), m in sorted(results.items()):
        if c != controller:
            continue
        if m is None:
            out.append(f"{s}: diverged")
        elif not math.isfinite(m.time_to_1mm_s):
            out.append(f"{s}: never stays within 1 mm (RMS {m.converged_rms_mm:.3f} mm)")
        elif m.converged_rms_mm > 1.0:
            out.append(f"{s}: RMS {m.converged_rms_mm:.3f} mm > 1 mm")
        elif is_offset(s) and m.time_to_1mm_s > 0.6:
            out.append(f"{s}: {m.time_to_1mm_s:.3f} s to within 1 mm > 0.6 s")
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matrix", choices=("paper", "extended", "both"), default="paper",
                        help="the paper's 216 scenarios, the extended matrix (fivebar_rt/extended.py), or both")
    parser.add_argument("--filter", default="", help="only scenarios whose name contains all these comma-separated parts")
    parser.add_argument("--case", action="append", default=[], metavar="KEY=VALUE,...",
                        help="run this extended case (any in the ranges, e.g. 'dt=7ms,speed=2.3,payload=1.7kg'); repeatable")
    parser.add_argument("--cases", metavar="FILE.yaml", help="run the extended cases listed in this YAML file")
    parser.add_argument("--controllers", default="ctc,smc,fsmc")
    parser.add_argument("--set", action="append", default=[], metavar="CTL.KEY=VALUE", help="gain override")
    sweep.add_arguments(parser)
    parser.add_argument("--jobs", type=int, help="the same as --workers (kept for old scripts)")
    parser.add_argument("--no-write", action="store_true", help="print only; don't write docs/")
    parser.add_argument("--save", metavar="FILE.pickle", help="keep the extended run's results here (for --load)")
    parser.add_argument("--load", metavar="FILE.pickle", help="judge and write the results --save kept: no run")
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, sweep.SweepError) as exc:
        print(f"paper_benchmark: error: {exc}", file=sys.stderr)
        return 2


def run(args) -> int:
    parts = [p for p in args.filter.split(",") if p]
    controllers = args.controllers.split(",")
    overrides = _overrides(args.set)
    given = list(args.case) + (load_cases(args.cases) if args.cases else [])
    extended = args.matrix != "paper" or bool(given)
    labels = matrix.labels_for(controllers, overrides, paper_fsmc=extended and "fsmc" in controllers)
    if args.load:
        with open(args.load, "rb") as f:
            done, names, left_out, wall, where, load = pickle.load(f)
        return judge(args, labels, done, names, left_out, wall, where, load, parts, given)
    load = os.getloadavg()[0]
    with sweep.Sweep(args.workers or args.jobs, args.scheduler) as pool:
        left_out: list = []
        if given:
            names = matrix.check_cases(given, "--cases" if args.cases and not args.case else "--case")
        else:
            names = matrix.paper_names(parts) if args.matrix in ("paper", "both") else []
            if args.matrix in ("extended", "both"):
                kept, left_out = matrix.extended_matrix(pool)
                names += [n for n in kept if all(p in n for p in parts)]
        jobs = matrix.tasks(names, labels)
        started = time.perf_counter()
        done = pool.map(matrix.run_task, jobs, desc=f"{len(names)} scenarios × {len(labels)}")
        wall, where = time.perf_counter() - started, pool.where
    if args.save:
        with open(args.save, "wb") as f:
            pickle.dump((done, names, left_out, wall, where, load), f)
    return judge(args, labels, done, names, left_out, wall, where, load, parts, given)


def judge(args, labels, done, names, left_out, wall, where, load, parts, given) -> int:
    controllers = [c for c in labels if c != "fsmc-paper"]
    extended = args.matrix != "paper" or bool(given)
    results = {(r.scenario, r.label): r for r in done}
    speeds = {c: [r.realtime for r in done if r.label == c and r.metrics and math.isfinite(r.realtime)
                  and load_scenario(r.scenario).dt_s == 0.001] for c in labels}

    if not extended:
        metrics = {k: r.metrics for k, r in results.items()}
        torque_limit = load_robot_config(CONFIG_DIR / "robot.yaml").motors.torque_limit_nm
        table = summarise(metrics, controllers)
        checks = check_targets(metrics, torque_limit) if {"fsmc", "smc"} <= set(controllers) else []
        print("\n".join(table))
        for text, ok, detail in checks:
            print(f"[{'PASS' if ok else 'FAIL'}] {text}: {detail}")
        for c in controllers:
            misses = shortfalls(metrics, c)
            print(f"{c}: {len(misses)} shortfalls" + "".join(f"\n    {m}" for m in misses[:8]))
        print(f"{len(done)} runs in {wall:.0f} s on {where}; 1 ms runs at median "
              + ", ".join(f"{c} {np.median(v):.0f}×" for c, v in speeds.items() if v) + " real time per process")
        if not args.no_write and not parts:
            write_doc(metrics, controllers, table, checks, speeds, wall, where, load)
        return 0

    checks = matrix.targets(results, names)
    extended_names = [n for n in names if "path=" in n]
    print("\n".join(matrix.summary(results, names, labels)))
    for text, ok, detail in checks:
        print(f"[{'n/a ' if ok is None else 'PASS' if ok else 'FAIL'}] {text}: {detail}")
    for label in labels:
        misses = [(n, matrix.per_case_misses(n, results[(n, label)])) for n in names]
        misses = [(n, m) for n, m in misses if m]
        print(f"{label}: misses a per-case target in {len(misses)} of {len(names)}"
              + "".join(f"\n    {n}: {'; '.join(m)}" for n, m in misses[:6]))
    print(f"{len(done)} runs ({len(extended_names)} extended, {len(names) - len(extended_names)} paper scenarios) "
          f"in {wall:.0f} s on {where}; {len(left_out)} candidates left out")
    if not args.no_write and not parts and not given:
        extended_doc.write(results, names, labels, checks, left_out, wall, where, load, args.matrix)
    return 0


def _gain_text(value) -> str:
    """A gain as the YAML has it: numbers short, booleans and ranges (stable_rate_hz) as written."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return f"{value:g}"


def write_doc(results, controllers, table, checks, speeds, wall, where, load):
    img = DOCS / "img"
    img.mkdir(parents=True, exist_ok=True)
    robot = load_robot_config(CONFIG_DIR / "robot.yaml")
    gains = load_controllers(CONFIG_DIR / "controllers.yaml")
    for name in PLOTS:
        for c in controllers:
            run = simulate(robot, gains, named_scenario(name), c)
            plot_run(run.data, img / f"{name}.{c}.png", title=f"{name} — {c}")
    lines = [
        "# Paper benchmark: one gain set per controller over the whole scenario matrix",
        "",
        f"Generated {datetime.date.today()} on {platform.node()} ({os.cpu_count()} cores, Python "
        f"{platform.python_version()}) by",
        "",
        "    .venv/bin/python benchmarks/paper_benchmark.py",
        "",
        f"{len(results)} runs ({len(results) // len(controllers)} scenarios × {len(controllers)} controllers), "
        f"gains from `config/controllers.yaml`, {wall:.0f} s wall on {where}. Each run simulates "
        "4 s with the one-period torque delay, 17-bit encoder quantisation and velocity estimated from the "
        "quantised angles. Converged window: the second half of each run. Chattering: torque total variation "
        "per second over that window.",
        "",
        *table,
        "",
        "## The issue's FSMC targets",
        "",
        *[f"- {'PASS' if ok else 'FAIL'} — {text}: {detail}" for text, ok, detail in checks],
        "",
        "Offline simulation speed of these runs at 1 ms, real time per process, median (p10): "
        + ", ".join(f"{c} {np.median(v):.0f}× ({np.percentile(v, 10):.0f}×)" for c, v in speeds.items() if v)
        + f" (load average {load:.1f} when the runs began). The workers ({where}) share {os.cpu_count()} vCPUs "
        "with whatever else runs, so this is throughput under contention; the speed of one simulation on a core "
        "of its own is `benchmarks/bench_sim.py`'s (docs/performance.md, \"Offline simulation speed\").",
        "",
        "## The gain sets, and what the sweeps behind them showed",
        "",
        *[f"- {name}: " + ", ".join(f"{k} = {_gain_text(v)}" for k, v in dataclasses.asdict(getattr(gains, name)).items())
          for name in controllers],
        "",
        "Why the earlier gain set (λ = 40, disturbance observer at 4 Hz, no estimates) missed, from the "
        "error and torque traces of the worst cases:",
        "",
        "- Payload at 2× speed (lemniscate peaks of 2.3 mm, 3.6–3.9 s to stay within 1 mm): the 0.5 kg payload "
        "is ≈ 0.85 N·m the model does not know, varying with the path at 0.7–1.3 Hz; a 4 Hz low-pass of the "
        "residual lags it, and a boundary-layer gain that is stable at 5 ms cannot hold it under 1 mm. Fix: an "
        "adaptive payload mass (Slotine–Li, `payload_adaptation`): the payload torque is m·J(q_d)ᵀ·p̈_d, "
        "linear in m, so once m is learned it is fed forward with no lag. Worst payload RMS 1.15 → 0.27 mm. "
        "The regressor is on the reference pose and motion (desired compensation, tabulated with the path: "
        "≈ 1.6 µs less per cycle than with the Jacobian at the measured pose, which learned a better mass on "
        "the 13 cm approach: with the gains of 1d1133d the lemniscate at 2× with payload took 0.57 s instead of "
        "0.44 s; docs/model.md).",
        "- 13 cm off, the line (0.60 s): the disturbance observer slowed the approach (0.555 s without it), and "
        "with s = ė + λe the −Mλė term of T̂ brakes the robot to k/(Mλ) rad/s far from the path. Fix: the "
        "approach surface s = ė + v·tanh(λe/v) (`approach_speed_radps`; the paper's surface near the path), and "
        "the estimates freeze outside the boundary layer and while a clipped torque acts (the torque limit, not "
        "the model, then explains s: without the freeze the payload estimate overshot to 1.8 kg after an approach).",
        "- The 5 ms nominal cases limit-cycled (torque TV ≈ 88 N·m/s, 0.3 mm): the fuzzy surface's slope at s = 0 is "
        "1.44, so k_f/S = 1.52 was 2.2 N·m per rad/s there, with the observer's lagging difference of speeds in "
        "the loop. Without the observer and with λ = 30 they are gone (TV 4–6 N·m/s).",
        "- Without the observer the Coulomb friction of the mismatched plant (0.05 N·m) left 0.28 mm at base speed; "
        "an adaptive Coulomb term per motor (`friction_adaptation`, on the estimated speed, learning only on the "
        "path) brings it to 0.04 mm.",
        "- Chattering: FSMC and SMC share T̂ and the estimates; with SMC tuned for its own best on the same targets "
        "(λ = 30, k = 3.8, Φ = 1.9: all 216 pass) its torque TV is lower than FSMC's. At equal accuracy the fuzzy "
        "term is the noisier one: its small-signal slope is 1.44·k_f/S = 2.2 N·m per rad/s (SMC: k/Φ = 2.0), and "
        "its ṡ input adds the noise of a differenced s (a 10 Hz filter instead of 25 Hz took FSMC's median TV from "
        "8.4 to 7.9 N·m/s). With Ṡ = 1000 rad/s², that filter and the approach at 2 rad/s, larger S lowered it "
        "(S = 3.5: 6.7 N·m/s, below SMC) but then 9 cases (lemniscate at 2× with payload, 13 cm off) took 0.6–0.78 s "
        "to come within 1 mm. The gain set above (5cd4f2e) meets both: S = 3.0 (slope 1.5·k_f/S = 1.9 N·m per rad/s, "
        "below SMC's 2.0), Ṡ = 3000 rad/s², a 3 Hz ṡ filter, the approach at 3 rad/s and the payload estimate "
        "bounded at 1 kg (it overshot at the end of an approach).",
        "- Until issue 12, Ṡ ≤ 200 rad/s² amplified the noise of ṡ into torque (median TV ×1.8, and limit cycles at "
        "5 ms), so Ṡ stayed at 3000 rad/s² and |ṡ/Ṡ| under 1 % of its range: in effect the rule table's ṡ = 0 "
        "row. Since, `sdot_rate_scale` c normalises ṡ per axis by the reaching rate c·k_f/M_ii(q) (docs/fuzzy.md). "
        "With the estimate, the approach fit and the mass-scaled switching (docs/model.md), S = 2.5 and c = 4: "
        "with ṡ removed the worst approach here is 0.390 s instead of 0.402, the worst RMS 0.103 mm instead of "
        "0.095, and the torque variation 15 % lower (FSMC/SMC median 1.27 above); over both matrices ṡ does not "
        "pay at issue 12's limits (docs/fuzzy.md).",
        "- Payload up to 2 kg (issue 12 §3): the bound is 2.5 kg, and the payload estimate takes a normalised "
        "gradient step γ·dt·sᵀY/(1 + |Y|²/Y₀²) (γ = 150, Y₀ = 1 N·m/kg: the plain γ = 50's rate on the 2× paths, "
        "3× it on slow ones) and learns only on the path (docs/model.md).",
        "",
    ]
    for c in controllers:
        misses = shortfalls(results, c)
        groups = {"with payload and 2× speed": lambda m: "-payload" in m and "-2x" in m,
                  "with payload, base speed": lambda m: "-payload" in m and "-2x" not in m,
                  "2× speed, no payload": lambda m: "-payload" not in m and "-2x" in m,
                  "base speed, no payload": lambda m: "-payload" not in m and "-2x" not in m}
        counts = ", ".join(f"{sum(1 for m in misses if test(m.split(':')[0]))} {label}"
                           for label, test in groups.items())
        lines += [f"## Where {c} falls short ({len(misses)} of {len(results) // len(controllers)}: {counts})", ""]
        lines += [f"- {m}" for m in misses] or ["- nowhere"]
        lines.append("")
    lines += ["## Plots", ""]
    for name in PLOTS:
        for c in controllers:
            lines.append(f"![{name} {c}](img/{name}.{c}.png)")
        lines.append("")
    lines += ["## Every case", "", "| scenario | " + " | ".join(f"{c} RMS (mm) | {c} t→1 mm (s) | {c} TV" for c in controllers) + " |",
              "|---|" + "---|---|---|" * len(controllers)]
    for s in scenario_names():
        cells = []
        for c in controllers:
            m = results.get((s, c))
            cells += (["diverged", "", ""] if m is None else
                      [f"{m.converged_rms_mm:.3f}", f"{m.time_to_1mm_s:.3f}", f"{m.chattering_nm_per_s:.1f}"])
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    (DOCS / "paper-benchmark.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {DOCS / 'paper-benchmark.md'}")


if __name__ == "__main__":
    sys.exit(main())
