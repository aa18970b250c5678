"""Replay speed: `fivebar-rt replay` summary and `--rerun` against real time.

    .venv/bin/python benchmarks/bench_replay.py [--minutes 10] [--hours 1] [--repeat 3] [--dir DIR] [--regen]

Targets (issue 4): summary ≥ 300× real time (a 1 h log in ≤ 12 s), `--rerun`
≥ 20× real time.

The logs: a `simulate` closed loop of fig4-circle (on the path at path speed,
FSMC, 1 kHz) for `--minutes`, written in the daemon's record layout with every
field populated — the simulator's columns, plus realistic timing fields
(lognormal wake lateness around 40 µs, TPDO wait, compute, cycle period with a
rare 1–7 ms VM pause), statuswords and drive torque (per mille of rated,
one cycle late) — and the simulate config attachment, so `--rerun` reproduces
it exactly. The `--hours` log repeats that run end to end with `cycle` and `t`
continued (the circle's 2 s period divides 10 min, so the seams are where the
path already is); it times the summary; its re-run is exact for the first
repetition only and is timed on the short log.

Each figure is the median of `--repeat` runs of the command, as a user runs it
(a fresh process: interpreter start, imports, reading, output to /dev/null),
next to the in-process time of the reading and of the re-run loop alone.
Logs are kept in --dir and reused (--regen rewrites them).
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from fivebar_rt import __version__  # noqa: E402
from fivebar_rt.config import CONFIG_DIR  # noqa: E402
from fivebar_rt.control.build import load_controllers  # noqa: E402
from fivebar_rt.log import CYCLE_FIELD_NAMES, DirectLogWriter, Phase, phase_flags  # noqa: E402
from fivebar_rt.model import FiveBar, load_robot_config  # noqa: E402
from fivebar_rt.scenario import named_scenario, with_changes  # noqa: E402
from fivebar_rt.simulate import log_config, simulate  # noqa: E402

SCENARIO = "fig4-circle"


def _synthetic_fields(n: int, tau2, tau5, rated_nm: float, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    wake = rng.lognormal(math.log(40.0), 0.35, n)
    pauses = rng.random(n) < 1.0 / 15000.0          # a VM host pause every ≈ 15 s
    wake[pauses] += rng.uniform(1000.0, 7000.0, int(pauses.sum()))
    wait = 230.0 + rng.gamma(4.0, 10.0, n)
    compute = 45.0 + rng.gamma(2.0, 6.0, n)
    actual2 = np.round(np.concatenate([[0.0], tau2[:-1]]) / rated_nm * 1000.0) * rated_nm / 1000.0
    actual5 = np.round(np.concatenate([[0.0], tau5[:-1]]) / rated_nm * 1000.0) * rated_nm / 1000.0
    return {"wake_late_us": np.round(wake, 3), "wait_us": np.round(wait, 3), "compute_us": np.round(compute, 3),
            "cycle_us": np.round(1000.0 + wake - np.concatenate([[wake[0]], wake[:-1]]), 3),
            "tau2_actual": actual2, "tau5_actual": actual5, "pauses": pauses}


def make_logs(directory: Path, minutes: float, hours: float, regen: bool) -> tuple[Path, Path]:
    short, long = directory / f"replay_{minutes:g}min.mcap", directory / f"replay_{hours:g}h.mcap"
    if short.exists() and long.exists() and not regen:
        return short, long
    directory.mkdir(parents=True, exist_ok=True)
    robot = load_robot_config(CONFIG_DIR / "robot.yaml")
    model = FiveBar(robot.robot)
    controllers = load_controllers(CONFIG_DIR / "controllers.yaml")
    scenario = with_changes(named_scenario(SCENARIO), duration_s=minutes * 60.0)
    t0 = time.perf_counter()
    run = simulate(robot, controllers, scenario, "fsmc")
    print(f"simulated {scenario.duration_s:g} s of {SCENARIO} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    d = run.data
    n = len(d["t"])
    base = {f: np.asarray(d[f], dtype=float) for f in CYCLE_FIELD_NAMES if f in d}
    base.update({k: v for k, v in _synthetic_fields(n, base["tau2"], base["tau5"],
                                                     robot.motors.rated_torque_nm).items() if k != "pauses"})
    track = phase_flags(Phase.TRACK)
    base_flags = track | np.asarray(d["saturated"], dtype=np.int64)
    dt = scenario.dt_s
    config = log_config(run, robot, controllers)
    for path, total in ((short, n), (long, int(round(hours * 3600.0 / dt)))):
        meta = {"version": __version__, "host": platform.node(), "rate_hz": f"{1.0 / dt:g}", "controller": "fsmc",
                "scenario": SCENARIO, "source": "benchmarks/bench_replay.py"}
        t0 = time.perf_counter()
        linkage = (model.geometry, model.assembly)   # /fivebar/scene at its default rate, as the daemon writes
        with DirectLogWriter(path, config, meta, 1.0 / dt, overwrite=True, linkage=linkage) as w:
            w.event(0, 0.0, "state", "tracking circle")
            k = 0
            while k < total:           # the run, repeated end to end with cycle and t continued
                m = min(n, total - k)
                cols = []
                for f in CYCLE_FIELD_NAMES:
                    if f == "cycle":
                        cols.append(range(k, k + m))
                    elif f == "t":
                        cols.append((np.arange(k, k + m) * dt).tolist())
                    elif f == "flags":
                        cols.append(base_flags[:m].tolist())
                    elif f in ("statusword2", "statusword5"):
                        cols.append([0x1237] * m)
                    else:
                        cols.append(base[f][:m].tolist())
                write = w.write_cycle
                for values in zip(*cols):
                    write(values)
                k += m
        print(f"wrote {path} ({k} cycles, {path.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)
    return short, long


def run_cli(args: list[str], repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "replay", *args],
                              capture_output=True, text=True, cwd=ROOT)
        times.append(time.perf_counter() - t0)
        if proc.returncode != 0:
            raise SystemExit(f"replay {' '.join(args)} exited {proc.returncode}: {proc.stderr.strip()}\n{proc.stdout[-2000:]}")
        last = proc.stdout
    return times, last


def in_process(path: Path, repeat: int, rerun_too: bool) -> dict[str, float]:
    from fivebar_rt.replay import SUMMARY_FIELDS, load_log, rerun, run_config, summarize
    read, summ, loop = [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        log = load_log([path], fields=SUMMARY_FIELDS)
        t1 = time.perf_counter()
        summarize(log)
        t2 = time.perf_counter()
        read.append(t1 - t0)
        summ.append(t2 - t1)
        if rerun_too:
            result = rerun(log, run_config(log))
            loop.append(result.wall_s)
            diff = result.max_difference(log)
        del log
    out = {"read": statistics.median(read), "summarize": statistics.median(summ)}
    if rerun_too:
        out["rerun_loop"] = statistics.median(loop)
        out["rerun_diff"] = diff
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="length of the simulated (re-run) log")
    p.add_argument("--hours", type=float, default=1.0, help="length of the long (summary) log")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--dir", type=Path, default=Path("/tmp/fivebar_bench_replay"))
    p.add_argument("--regen", action="store_true")
    args = p.parse_args(argv)
    short, long = make_logs(args.dir, args.minutes, args.hours, args.regen)
    rows = []
    for label, path, real_s in ((f"{args.minutes:g} min", short, args.minutes * 60.0),
                                (f"{args.hours:g} h", long, args.hours * 3600.0)):
        times, out = run_cli([str(path)], args.repeat)
        inner = in_process(path, args.repeat, rerun_too=False)
        med = statistics.median(times)
        rows.append((f"summary, {label} log ({path.stat().st_size / 1e6:.0f} MB)", f"replay {path.name}", med,
                     real_s / med, f"read {inner['read']:.2f} s, summarize {inner['summarize']:.2f} s"))
    times, out = run_cli([str(short), "--rerun"], args.repeat)
    inner = in_process(short, 1, rerun_too=True)
    med = statistics.median(times)
    diff_line = next((line for line in out.splitlines() if "max |Δτ|" in line), "").strip()
    cli_loop = re.search(r"^re-run: \d+ cycles .*?, ([\d.]+) s \(", out, re.M)
    rows.append((f"--rerun, {args.minutes:g} min log", f"replay {short.name} --rerun", med, args.minutes * 60.0 / med,
                 f"re-run loop {inner['rerun_loop']:.1f} s = {inner['rerun_loop'] / (args.minutes * 60e3) * 1e6:.1f} µs/cycle "
                 f"(in the command: {cli_loop.group(1) if cli_loop else '?'} s); "
                 f"{diff_line}"))
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    print(f"{stamp}, {platform.node()}: {os.cpu_count()} CPUs, {platform.platform()}, Python {platform.python_version()}; "
          f"median of {args.repeat} runs")
    print("| what | command | wall (s) | × real time | in-process |")
    print("|---|---|---|---|---|")
    for what, cmd, wall, factor, detail in rows:
        print(f"| {what} | `fivebar-rt {cmd}` | {wall:.2f} | {factor:.0f}× | {detail} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
