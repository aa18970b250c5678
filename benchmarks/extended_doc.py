"""docs/extended-benchmark.md from a run of `paper_benchmark.py --matrix extended|both` (its writer, apart
so the paper page's writer stays as it was)."""
from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
from collections import Counter
from pathlib import Path

from fivebar_rt import matrix
from fivebar_rt.control.build import with_overrides
from fivebar_rt.extended import CHOICES, KEYS, Case, parse_case
from fivebar_rt.replay import plot_run
from fivebar_rt.scenario import load_scenario
from fivebar_rt.simulate import SimulationDiverged, simulate

DOCS = Path(__file__).resolve().parent.parent / "docs"
WORST_PLOTS = 3     # FSMC's worst extended cases by RMS, each plotted for every controller
GROUPS = (("dt 1–3 ms", lambda c: c.dt_ms <= 3), ("dt 4–6 ms", lambda c: 3 < c.dt_ms <= 6),
          ("dt 7–10 ms", lambda c: c.dt_ms > 6), ("speed < 2×", lambda c: c.speed < 2), ("speed ≥ 2×", lambda c: c.speed >= 2),
          ("payload < 1 kg", lambda c: c.payload_kg < 1), ("payload ≥ 1 kg", lambda c: c.payload_kg >= 1),
          ("start on the path (fig4)", lambda c: c.start == "fig4"), ("13 cm start (fig5, fig6)", lambda c: c.start != "fig4"),
          ("path circle", lambda c: c.path == "circle"), ("path line", lambda c: c.path == "line"),
          ("path lemniscate", lambda c: c.path == "lemniscate"), ("path rectangle", lambda c: c.path == "rectangle"))


def _ranges() -> list[str]:
    rows = ["| key | field | range | default |", "|---|---|---|---|"]
    choices = dict(CHOICES)
    for key, (name, _) in KEYS.items():
        f = next(f for f in dataclasses.fields(Case) if f.name == name)
        text = str(f.metadata["check"][0]) if "check" in f.metadata else ", ".join(choices[name])
        rows.append(f"| `{key}` | `{name}` | {text} | {f.default} |")
    return rows


def write(results, names, labels, checks, left_out, wall, where, load, which) -> None:
    img = DOCS / "img"
    img.mkdir(parents=True, exist_ok=True)
    extended = [n for n in names if "path=" in n]
    paper = [n for n in names if "path=" not in n]
    fsmc = {n: results[(n, "fsmc")] for n in extended if (n, "fsmc") in results}
    worst = sorted(fsmc, key=lambda n: -(fsmc[n].metrics.converged_rms_mm if fsmc[n].metrics else math.inf))[:WORST_PLOTS]
    robot, gains = matrix.robot_config(), matrix.controllers_config()
    plots = []
    for i, name in enumerate(worst, 1):
        for label, (controller, overrides) in labels.items():
            if label == "fsmc-paper":
                continue
            g = with_overrides(gains, controller, overrides) if overrides else gains
            try:
                run = simulate(robot, g, load_scenario(name), controller)
            except SimulationDiverged:
                continue
            target = img / f"extended-worst{i}.{label}.png"
            plot_run(run.data, target, title=f"FSMC's #{i} worst extended case — {label}")
            plots.append((i, name, label, target.name))
    reasons = Counter(s.reason.split(":")[0] for s in left_out)
    command = f"    .venv/bin/python benchmarks/paper_benchmark.py --matrix {which}"
    lines = [
        "# Extended benchmark: one gain set per controller beyond the paper's matrix",
        "",
        f"Generated {datetime.date.today()} on {platform.node()} ({os.cpu_count()} cores, Python "
        f"{platform.python_version()}, load average {load:.1f} at the start) by",
        "",
        command,
        "",
        f"{len(results)} runs: {len(extended)} extended cases" + (f" and the {len(paper)} paper scenarios" if paper else "")
        + f" × {len(labels)} controllers ({', '.join(labels)}), gains from `config/controllers.yaml`, "
        f"{wall:.0f} s wall on {where}. `fsmc-paper` is the fuzzy SMC with every add-on off "
        f"(`matrix.paper_law_overrides`: {', '.join(f'{k} = {v}' for k, v in matrix.paper_law_overrides(gains).items())}), "
        "the issue's \"paper's FSMC\". Each run simulates 4 s as the paper benchmark does (one-period torque delay, "
        "17-bit quantisation, speed observer); converged window: the second half of the run. The cases run as "
        "independent tasks through `fivebar_rt/sweep.py` (add `--scheduler tcp://HOST:PORT` for a Dask cluster: "
        "the same numbers; wall time local vs a LocalCluster: [sweep.md](sweep.md)).",
        "",
        "## The matrix",
        "",
        "Defined in `fivebar_rt/extended.py` from issue 12's ranges; any case in them runs with "
        "`paper_benchmark.py --case 'path=circle,dt=7ms,speed=2.3,payload=1.7kg'` (or `--cases FILE.yaml`, or "
        "`fivebar-rt simulate --scenario '...'`), and one outside is refused with the key and its range (exit 2).",
        "",
        *_ranges(),
        "",
        f"The public matrix is a deterministic sample: a Latin hypercube of {matrix.CANDIDATES} candidates "
        f"(`extended.sample({matrix.CANDIDATES}, seed={matrix.SEED})`: each range cut into {matrix.CANDIDATES} strata, "
        "each stratum drawn once, numpy's seeded generator; values rounded to a readable grid, keys a path kind or "
        "start does not use left at their default). Each candidate is screened (`matrix.screen`): the path and the "
        "13 cm start must keep the singularity margin (a start direction the workspace refuses is turned, in 15° "
        "steps, to the nearest it allows) and the motors must carry it: the reference's torque on the true plant "
        f"(inverse dynamics of the scaled robot with the payload, plus its friction) peaks at ≤ "
        f"{matrix.CARRY_FRACTION:.0%} of the torque limit. The first {matrix.RATE_PAIRS} kept cases also run at "
        "1 ms and at 10 ms (the limit-cycle target compares the pairs). Held-back cases come from the same ranges: "
        "nothing here was tuned on this sample. `paper_benchmark.py --draw N --seed S` draws and screens N more "
        "the same way, with a seed of one's own, and judges them.",
        "",
        f"Of the {matrix.CANDIDATES} candidates, {matrix.CANDIDATES - len(left_out)} are kept; "
        f"{len(left_out)} are left out ({', '.join(f'{v} by the {k}' for k, v in reasons.items())}), listed at the end.",
        "",
        "## Results",
        "",
        "Extended matrix:",
        "",
        *matrix.summary(results, extended, labels),
        "",
    ]
    if paper:
        lines += ["Paper matrix (the same runs as docs/paper-benchmark.md's, judged by issue 12's targets):", "",
                  *matrix.summary(results, paper, labels), ""]
    lines += [
        "## Issue 12's targets for FSMC" + (" over both matrices" if paper else " over the extended matrix"),
        "",
        *[f"- {'n/a' if ok is None else 'PASS' if ok else 'FAIL'} — {text}: {detail}" for text, ok, detail in checks],
        "- not measured here — control step p99 ≤ 20 µs and FSMC median ≤ 1.3× today's: "
        "`benchmarks/bench_control.py` (docs/performance.md); offline simulation ≥ 100× real time: `benchmarks/bench_sim.py`",
        "",
        "Per-case targets: converged (≤ 1 mm over the second half), RMS ≤ 0.5 mm, within 1 mm and staying there in "
        "≤ 1 s (≤ 0.4 s for the paper's 13 cm starts), torque clipped in ≤ 2 % of the cycles after that.",
        "",
    ]
    lines += ["### Where the misses are (extended cases missing a per-case target / cases in the group)", "",
              "| group | cases | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
    for group, test in GROUPS:
        members = [n for n in extended if test(parse_case(n))]
        if members:
            lines.append(f"| {group} | {len(members)} | " + " | ".join(
                str(sum(bool(matrix.per_case_misses(n, results[(n, label)])) for n in members if (n, label) in results))
                for label in labels) + " |")
    lines.append("")
    if "fsmc" in labels:
        rates = []
        for group, test in GROUPS:
            members = [n for n in extended if test(parse_case(n)) and (n, "fsmc") in results]
            if members:
                rates.append((sum(bool(matrix.per_case_misses(n, results[(n, "fsmc")])) for n in members) / len(members),
                              group))
        rates.sort(reverse=True)
        lines += ["FSMC misses most often in: " + ", ".join(f"{g} ({r:.0%} of them)" for r, g in rates[:3])
                  + "; least often in: " + ", ".join(f"{g} ({r:.0%})" for r, g in rates[-2:]) + ".", ""]
    for label in labels:
        misses = [(n, matrix.per_case_misses(n, results[(n, label)])) for n in names if (n, label) in results]
        misses = [(n, m) for n, m in misses if m]
        lines += [f"### Where {label} misses a per-case target ({len(misses)} of {len(names)})", ""]
        lines += [f"- `{n}`: {'; '.join(m)}" for n, m in misses[:40]] or ["- nowhere"]
        if len(misses) > 40:
            lines.append(f"- … and {len(misses) - 40} more (every case is in the table below)")
        lines.append("")
    lines += ["## Plots: FSMC's worst extended cases", ""]
    for i, name in enumerate(worst, 1):
        lines += [f"{i}. `{name}`", ""]
        lines += [f"![#{i} {label}](img/{file})" for j, _, label, file in plots if j == i]
        lines.append("")
    lines += ["## Every extended case", "",
              "| case | " + " | ".join(f"{c} RMS (mm) | {c} t→1 mm (s) | {c} TV" for c in labels) + " |",
              "|---|" + "---|---|---|" * len(labels)]
    for n in extended:
        cells = []
        for c in labels:
            r = results.get((n, c))
            m = r.metrics if r else None
            cells += (["diverged", "", ""] if m is None else
                      [f"{m.converged_rms_mm:.3f}", f"{m.time_to_1mm_s:.3f}", f"{m.chattering_nm_per_s:.1f}"])
        lines.append(f"| `{n}` | " + " | ".join(cells) + " |")
    lines += ["", "## Left out", "",
              f"Candidates the robot cannot run: the motors (the reference's peak torque on the true plant above "
              f"{matrix.CARRY_FRACTION:.0%} of the limit) or the workspace (the path, the 13 cm start in every "
              "direction, or the way from it, within the singularity margin).", ""]
    lines += [f"- `{s.name}`: {s.reason}" for s in sorted(left_out, key=lambda s: s.reason.split(":")[0])]
    (DOCS / "extended-benchmark.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {DOCS / 'extended-benchmark.md'}")
