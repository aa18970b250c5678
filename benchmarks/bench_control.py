"""Cost of one control step (estimate + reference + law, no I/O).

    .venv/bin/python benchmarks/bench_control.py [--samples 20000] [--rounds 5] [--cpu N] [--no-write]

Reports median and p99 per call, next to baselines measured in the same run
(the machine is shared and noisy: the ratios matter more than the absolutes):
a bare Python call doing 60 float multiply-adds, and numpy's 2×2 solve, which
is what a numpy implementation of the law would pay at least twice per cycle.
The rows are timed in rounds (a slice of every row per round), so a burst of
other work hits every row alike. Each control step is fed the measured angles
of a closed-loop simulation of its own law (fig4-circle-mismatch), cycle by
cycle: the step on the path, estimates learning, as in the loop.
When the control path runs compiled (fivebar_rt/native.py), the control step rows are timed again in a
child process running its Python source (FIVEBAR_PURE_PYTHON=1), each form against its own process's
baseline. Writes docs/performance.md up to its "Offline simulation speed" section, which
benchmarks/bench_sim.py writes, unless --no-write.
"""
from __future__ import annotations

import argparse
import datetime
import gc
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from fivebar_rt import native
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.base import JointReference
from fivebar_rt.control.build import build_controller, load_controllers
from fivebar_rt.control.fuzzy import paper_fuzzy
from fivebar_rt.cycle import ControlStep
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.scenario import named_scenario
from fivebar_rt.simulate import simulate
from fivebar_rt.trajectory import Path as TaskPath
from fivebar_rt.trajectory import joint_trajectory

DOC = Path(__file__).resolve().parent.parent / "docs" / "performance.md"
SIM_SECTION = "## Offline simulation speed"     # bench_sim.py's part of the page, kept as it is



def replayed_step(robot_config, controllers, scenario, name):
    """`one(i)`: law `name`'s control step on cycle i of the measured angles of its own closed loop on
    `scenario` (on the path, estimates learning), rewound at the end of the run."""
    robot = FiveBar(robot_config.robot)
    run = simulate(robot_config, controllers, scenario, name, compiled=False)   # no numba here
    angles = list(zip(run.data["th2"].tolist(), run.data["th5"].tolist()))
    law = build_controller(name, robot, controllers, scenario.dt_s)
    step = ControlStep(robot, law, joint_trajectory(robot, TaskPath(scenario.path), scenario.dt_s), scenario.dt_s,
                       controllers.estimator.velocity_bandwidth_hz, robot_config.motors.torque_limit_nm)
    cycles = len(angles)

    def one(i):
        k = i % cycles
        if k == 0:
            step.reset()
        step.compute(k * 0.001, *angles[k])
    return one

def timed(rows, samples, rounds):
    """{name: (median, p99) µs per call} of each (name, fn) row, `fn(i)` called `samples` times in
    `rounds` rounds over all rows."""
    per_round = samples // rounds
    times = {name: np.empty(per_round * rounds) for name, _ in rows}
    clock = time.perf_counter_ns
    for r in range(rounds):
        for name, fn in rows:
            out = times[name]
            gc.disable()
            for i in range(r * per_round, (r + 1) * per_round):
                t0 = clock()
                fn(i)
                out[i] = clock() - t0
            gc.enable()
    return {name: (np.median(t) / 1e3, np.percentile(t, 99) / 1e3) for name, t in times.items()}


def _calls_as_long(short, long, samples=3000) -> int:
    """How many calls of `short` take as long as one of `long` (medians of a short warm-up run)."""
    medians = timed([("short", short), ("long", long)], samples, 3)
    return max(1, round(medians["long"][0] / medians["short"][0]))


def _source_rows(args) -> list[tuple[str, float, float]]:
    """The rows timed by a child process running the control path's Python source."""
    cmd = [sys.executable, __file__, "--json", "--samples", str(args.samples), "--rounds", str(args.rounds)]
    if args.cpu is not None:
        cmd += ["--cpu", str(args.cpu)]
    out = subprocess.run(cmd, env={**os.environ, native.PURE_ENV: "1"}, capture_output=True, text=True, check=True)
    return [tuple(row) for row in json.loads(out.stdout)]


def bare_python(_i, a=1.0001, b=0.9999):
    x = 0.0
    for _ in range(6):
        x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b  # noqa: E702
        x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b  # noqa: E702
    return x


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--cpu", type=int, help="run on this CPU only (away from a real-time process on another)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON (the source rows' child process)")
    args = parser.parse_args(argv)
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    robot_config = load_robot_config(CONFIG_DIR / "robot.yaml")
    controllers = load_controllers(CONFIG_DIR / "controllers.yaml")
    robot = FiveBar(robot_config.robot)
    scenario = named_scenario("fig4-circle-mismatch")
    path = TaskPath(scenario.path)
    m = np.array([[0.03, 0.01], [0.01, 0.03]])
    v = np.array([0.1, 0.2])
    surface = paper_fuzzy().surface()
    th2, th5 = robot.inverse_kinematics(0.2, 0.37)
    step = ControlStep(robot, build_controller("ctc", robot, controllers, 0.001), joint_trajectory(robot, path, 0.001),
                       0.001, controllers.estimator.velocity_bandwidth_hz, robot_config.motors.torque_limit_nm)
    reference, ref = step.trajectory.reference, JointReference()
    observe, track = step.observer2.update, step.assembly.update
    links = robot.link_state(th2, th5)
    rows = [
        ("baseline: bare Python, 60 multiply-adds", bare_python),
        ("baseline: numpy.linalg.solve of one 2×2", lambda i: np.linalg.solve(m, v)),
        ("fuzzy fast path (one axis)", lambda i: surface(0.3 * math.sin(i), 0.2)),
        ("part: joint reference (SampledTrajectory)", lambda i: reference(i * 0.001, ref)),
        ("part: one velocity observer", lambda i: observe(th2 + 1e-5 * (i % 7), 0.1)),
        ("part: link state with assembly tracking", lambda i: track(th2 + 1e-5 * (i % 7), th5)),
        ("part: mass matrix and bias", lambda i: robot.mass_and_bias_at(links, 0.3, -0.2)),
    ]
    for name in ("ctc", "smc", "fsmc"):
        rows.append((f"control step, {name} (estimate + reference + law + limits)",
                     replayed_step(robot_config, controllers, scenario, name)))
    # The host's tail for any work of the FSMC step's length (a VM's timer interrupts and steal hit a longer
    # call more often): the baseline called as many times as fit in that step, its p99 beside the step's.
    calls = _calls_as_long(bare_python, rows[-1][1])
    rows.insert(1, (f"baseline: bare Python ×{calls} (as long as the FSMC step)",
                    lambda i: [bare_python(i) for _ in range(calls)]))
    results = timed(rows, args.samples, args.rounds)
    rows = [(what, *results[what]) for what, _ in rows]
    if args.json:
        print(json.dumps(rows))
        return
    form = native.status()
    source = _source_rows(args) if native.USED else []

    base = rows[0][1]
    lines = ["| what | median (µs) | p99 (µs) | median / bare-Python baseline |", "|---|---|---|---|"]
    lines += [f"| {what} | {med:.2f} | {p99:.2f} | {med / base:.1f}× |" for what, med, p99 in rows]
    if source:
        source_base = source[0][1]
        lines += [f"| {what}, Python source (its process's baseline {source_base:.2f} µs) | {med:.2f} | {p99:.2f} "
                  f"| {med / source_base:.1f}× |" for what, med, p99 in source if what.startswith("control step")]
    text = "\n".join(lines)
    print(f"control path: {form}")
    print(text)
    if not args.no_write:
        old = DOC.read_text() if DOC.exists() else ""
        kept = old[old.find(SIM_SECTION):] if SIM_SECTION in old else ""
        DOC.write_text("\n".join([
            "# Performance of the control path",
            "",
            f"Measured {datetime.date.today()} on {platform.node()} ({os.cpu_count()} vCPUs, "
            f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f} from other work) with",
            "",
            f"    .venv/bin/python benchmarks/bench_control.py --samples {args.samples} --rounds {args.rounds}"
            + (f" --cpu {args.cpu}" if args.cpu is not None else ""),
            "",
            f"The control path ran {form}, as fivebar_rt/native.py chose"
            + ("; the rows marked \"Python source\" ran its source in a child process after the others, each "
               "against its own process's baseline." if source else ".") + " "
            f"{args.samples} calls per row in {args.rounds} rounds over all rows (a burst of other work hits "
            "every row alike), gc disabled during timing, median and p99 per call. Each control step row "
            "replays, cycle by cycle, the measured angles of a closed-loop simulation of its own law on "
            "fig4-circle-mismatch (on the path, the estimates learning: the loop's common case). The baselines "
            "(first three rows) are measured in the same run: a bare Python function of 60 float multiply-adds "
            "(how fast this interpreter is right now), the same called as often as fits in one FSMC step, and "
            "one numpy 2×2 solve (a numpy version of the law would pay at least two of those per cycle: "
            "docs/architecture.md §5).",
            "",
            text,
            "",
            "Targets (issue 2): control step p99 ≤ 20 µs, fuzzy inference p99 ≤ 3 µs; issue 12: the FSMC "
            "step's median ≤ 1.3× that of the code before its add-ons (a5b7e86: docs/control-rates.md, "
            "\"The control path compiled\"). The control step "
            "includes the joint reference (tabulated before the loop for a repeating path: "
            "`trajectory.SampledTrajectory`), both speed observers, the link state (passive angles, "
            "computed once and shared by the law, the logger and the guard), the law and the torque limits. "
            "The \"part\" rows time the shared pieces of a step alone (the mass matrix and bias with the "
            "lumped constants of `model.dynamics.Inertia`); the rest of a step is the law's own arithmetic "
            "and the calls between. The p99 on this shared VM is dominated by scheduling noise; "
            "compare it with the p99 of the baseline as long as the FSMC step, measured in the same rounds: "
            "what the host does to any work of that length.",
            "",
        ]) + ("\n" + kept if kept else ""))
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
