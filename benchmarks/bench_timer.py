"""Timing baseline: wake lateness at a fixed rate for the sleeps the loop could use.

    sudo .venv/bin/python benchmarks/bench_timer.py [--duration 30] [--rate 1000]

Cases, each for --duration seconds in a fresh child process (so one case's
scheduling settings never leak into the next), in one run:

  sleep            bare `time.sleep(period)` loop (relative sleep), default scheduler
  deadline         rt.DeadlineClock, default scheduler
  deadline_rt      rt.DeadlineClock after rt.apply_realtime (SCHED_FIFO, mlockall,
                   timer slack 1 ns) when permitted
  deadline_rt_pmqos  as deadline_rt, inside rt.cpu_latency_limit(0) (no slow idle states)
  cyclictest       Debian rt-tests' cyclictest at the same rate and priority (it also
                   holds /dev/cpu_dma_latency at 0 by default)
  deadline_thief   as deadline, with a second Python thread busy-looping in the process
  deadline_rt_thief  as deadline_rt, with the busy thread

Prints a markdown table and writes docs/timing.md (--doc) with the figures,
the command, the date and the machine. Root (or CAP_SYS_NICE + CAP_IPC_LOCK)
is needed for the real-time cases and cyclictest; without it they report why.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from fivebar_rt import rt  # noqa: E402

CASES = {
    "sleep": "bare `time.sleep(period)` loop, default scheduler",
    "deadline": "`DeadlineClock`, default scheduler",
    "deadline_rt": "`DeadlineClock`, SCHED_FIFO + mlockall + timer slack 1 ns",
    "deadline_rt_pmqos": "`DeadlineClock`, as deadline_rt + CPU latency limit 0 µs",
    "cyclictest": "`cyclictest` (rt-tests), SCHED_FIFO, mlockall, CPU latency limit 0 µs",
    "deadline_thief": "`DeadlineClock`, default scheduler, + busy Python thread",
    "deadline_rt_thief": "`DeadlineClock`, SCHED_FIFO etc., + busy Python thread",
}
CYCLICTEST_HISTOGRAM_US = 20_000  # covers the VM's multi-millisecond host pauses


def measure_sleep_loop(period_s: float, duration_s: float) -> rt.WakeLateness:
    """Lateness of each `time.sleep(period)` against its own request (relative sleep)."""
    period_ns = round(period_s * rt.NS_PER_S)
    cycles = max(1, round(duration_s / period_s))
    lateness = np.zeros(cycles, dtype=np.int64)
    with rt.gc_frozen():
        for i in range(cycles):
            asleep = time.monotonic_ns()
            time.sleep(period_s)
            lateness[i] = time.monotonic_ns() - asleep - period_ns
    return rt.WakeLateness(period_ns, lateness, 0)


def busy_python_thread() -> threading.Event:
    """Start a pure-Python busy loop (holds the GIL but for the switch interval); set to stop."""
    stop = threading.Event()
    running = [True]

    def spin() -> None:
        count = 0
        while running[0]:
            count += 1

    def stopper() -> None:
        stop.wait()
        running[0] = False

    threading.Thread(target=spin, daemon=True).start()
    threading.Thread(target=stopper, daemon=True).start()
    return stop


def run_case_here(case: str, period_s: float, duration_s: float, priority: int) -> dict:
    """Run one Python case in this process; the child side of `run_case`."""
    # The busy thread starts before apply_realtime: a thread inherits its creator's
    # policy, and a SCHED_FIFO busy loop would take a whole CPU.
    with contextlib.ExitStack() as stack:
        warnings = []
        if case.endswith("_thief"):
            stack.callback(busy_python_thread().set)
        if "_rt" in case:
            warnings += rt.apply_realtime(priority, None, True)
        if "_pmqos" in case:
            warning = stack.enter_context(rt.cpu_latency_limit(0))
            warnings += [warning] if warning else []
        started = time.monotonic()
        if case == "sleep":
            result = measure_sleep_loop(period_s, duration_s)
        else:
            result = rt.measure_wake_lateness(period_s, duration_s)
        elapsed_s = time.monotonic() - started
    return {"summary_ns": result.summary(), "samples": int(result.lateness_ns.size),
            "missed": result.missed, "elapsed_s": elapsed_s, "warnings": warnings}


def run_case(case: str, period_s: float, duration_s: float, priority: int) -> dict:
    if case == "cyclictest":
        return run_cyclictest(period_s, duration_s, priority)
    command = [sys.executable, __file__, "--child", case, "--rate", str(1 / period_s),
               "--duration", str(duration_s), "--priority", str(priority)]
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


def run_cyclictest(period_s: float, duration_s: float, priority: int) -> dict:
    if shutil.which("cyclictest") is None:
        return {"skipped": "cyclictest not installed (apt-get install rt-tests)"}
    interval_us = round(period_s * 1e6)
    loops = max(1, round(duration_s / period_s))
    command = ["cyclictest", "-m", "-p", str(priority), "-i", str(interval_us), "-l", str(loops),
               "-q", "-h", str(CYCLICTEST_HISTOGRAM_US)]
    started = time.monotonic()
    done = subprocess.run(command, capture_output=True, text=True)
    elapsed_s = time.monotonic() - started
    if done.returncode != 0:
        return {"skipped": f"cyclictest failed ({done.returncode}): {done.stderr.strip()[:200]}"}
    result = parse_cyclictest(done.stdout)
    result.update(command=shlex.join(command), elapsed_s=elapsed_s)
    return result


def parse_cyclictest(text: str) -> dict:
    """Percentiles from cyclictest's histogram (1 µs buckets; overflow counted as the max)."""
    buckets, counts = [], []
    overflows = max_us = 0
    for line in text.splitlines():
        bucket = re.match(r"^(\d+) (\d+)$", line)
        if bucket:
            buckets.append(int(bucket.group(1)))
            counts.append(int(bucket.group(2)))
        elif line.startswith("# Histogram Overflows:"):
            overflows = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            max_us = int(line.split(":")[1].split()[0])
    values = np.array(buckets + [max_us], dtype=np.int64)
    cumulative = np.cumsum(np.array(counts + [overflows], dtype=np.int64))
    total = int(cumulative[-1])

    def at(fraction: float) -> float:
        return float(values[np.searchsorted(cumulative, fraction * total)]) * 1000

    summary = {"median": at(0.5), "p99": at(0.99), "p999": at(0.999), "max": max_us * 1000.0}
    # cyclictest runs late cycles back to back instead of skipping them: no missed count.
    return {"summary_ns": summary, "samples": total, "missed": None, "warnings": [],
            "histogram_overflows": overflows}


def wait_overhead_ns(calls: int = 100_000) -> dict[str, float]:
    """Median per-call cost of DeadlineClock.wait() without sleeping, and of
    entering clock_nanosleep for a deadline already past."""
    clock = rt.DeadlineClock(1.0)
    clock.start()
    # Wound back one period, the next deadline is the start: reached, under a period ago.
    past = clock.deadline_ns - clock.period_ns
    started = time.perf_counter_ns()
    for _ in range(calls):
        clock.deadline_ns = past
        clock.wait()
    wait_ns = (time.perf_counter_ns() - started) / calls
    started = time.perf_counter_ns()
    for _ in range(calls):
        clock.deadline_ns = past
    wait_ns -= (time.perf_counter_ns() - started) / calls
    syscall_calls = calls // 20
    started = time.perf_counter_ns()
    for _ in range(syscall_calls):
        clock._clock_nanosleep_until(0)
    syscall_ns = (time.perf_counter_ns() - started) / syscall_calls
    return {"wait_no_sleep": wait_ns, "clock_nanosleep_past_deadline": syscall_ns}


def us(value_ns: float) -> str:
    return f"{value_ns / 1000:.0f}" if value_ns >= 10_000 else f"{value_ns / 1000:.1f}"


def table(results: dict[str, dict]) -> str:
    lines = ["| case | how | median µs | p99 µs | p99.9 µs | max µs | missed periods | wakes | cycles/s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for case, result in results.items():
        if "skipped" in result:
            lines.append(f"| {case} | {CASES[case]} | skipped: {result['skipped']} | | | | | | |")
            continue
        s = result["summary_ns"]
        lines.append(f"| {case} | {CASES[case]} | {us(s['median'])} | {us(s['p99'])} | "
                     f"{us(s['p999'])} | {us(s['max'])} | {'–' if result['missed'] is None else result['missed']} | "
                     f"{result['samples']} | "
                     f"{result['samples'] / result['elapsed_s']:.0f} |")
    return "\n".join(lines)


def machine() -> dict[str, str]:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    clocksource = Path("/sys/devices/system/clocksource/clocksource0/current_clocksource")
    return {"nproc": str(os.cpu_count()), "kernel": platform.release(), "cpu": model,
            "python": platform.python_version(),
            "clocksource": clocksource.read_text().strip() if clocksource.exists() else "?",
            "loadavg": " ".join(f"{x:.2f}" for x in os.getloadavg())}


def p99(results: dict, case: str) -> float | None:
    """This case's p99 in ns, or None when it was skipped or not run."""
    result = results.get(case, {})
    return result["summary_ns"]["p99"] if "summary_ns" in result else None


def findings(results: dict) -> list[str]:
    """Sentences comparing the cases, from this run's figures."""
    out = []

    def compare(before: str, after: str, text: str) -> None:
        if p99(results, before) is not None and p99(results, after) is not None:
            b, a = results[before]["summary_ns"], results[after]["summary_ns"]
            out.append(f"- {text}: median {us(b['median'])} → {us(a['median'])} µs, "
                       f"p99 {us(b['p99'])} → {us(a['p99'])} µs.")

    if p99(results, "sleep") is not None and p99(results, "deadline") is not None:
        rate = {case: results[case]["samples"] / results[case]["elapsed_s"] for case in ("sleep", "deadline")}
        out.append(f"- The relative `time.sleep` loop ran {rate['sleep']:.0f} cycles/s where "
                   f"{results['deadline']['samples'] + results['deadline']['missed']} deadlines fell due in "
                   f"{results['deadline']['elapsed_s']:.0f} s: every period is stretched by its own lateness. "
                   f"DeadlineClock ran {rate['deadline']:.0f} cycles/s on its grid; its late wakes do not add up.")
    compare("deadline", "deadline_rt", "SCHED_FIFO + mlockall + timer slack 1 ns")
    compare("deadline_rt", "deadline_rt_pmqos", "Adding the CPU latency limit of 0 µs")
    best = p99(results, "deadline_rt_pmqos")
    if best is not None and p99(results, "cyclictest") is not None:
        out.append(f"- The real-time Python DeadlineClock's p99 is {us(best - p99(results, 'cyclictest'))} µs "
                   f"above cyclictest's (C, same settings): the interpreter's share of a wake-up, plus "
                   f"run-to-run noise, since the cases run one after another.")
    switch = f"busy Python thread in the process (switch interval {sys.getswitchinterval() * 1e3:g} ms)"
    compare("deadline", "deadline_thief", f"Default scheduler, a {switch}")
    compare("deadline_rt", "deadline_rt_thief", f"SCHED_FIFO, a {switch}")
    return out


def overhead_lines(overhead: dict[str, float]) -> list[str]:
    return [f"- `DeadlineClock.wait()` when no sleep is needed (its Python side: one clock read, "
            f"int arithmetic): {overhead['wait_no_sleep'] / 1000:.2f} µs per call.",
            f"- Entering `clock_nanosleep` through ctypes for a deadline already past: "
            f"{overhead['clock_nanosleep_past_deadline'] / 1000:.1f} µs per call (the kernel still arms "
            f"and fires a timer; on this VM that exits to the hypervisor), so `wait()` skips it."]


def document(results: dict, overhead: dict, args: argparse.Namespace, command: str) -> str:
    m = machine()
    warnings = sorted({w for r in results.values() for w in r.get("warnings", [])})
    cyclic = results.get("cyclictest", {}).get("command", "not run")
    parts = [
        "# Timing baseline: wake lateness at a fixed rate",
        "",
        f"Generated by `{command}` on {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC.",
        f"Machine: {m['nproc']} CPUs ({m['cpu']}), kernel {m['kernel']}, clocksource {m['clocksource']}, "
        f"Python {m['python']}, load average before the run {m['loadavg']}.",
        f"Rate {args.rate:g} Hz, {args.duration:g} s per case, cases run one after another, each in its own "
        f"process; SCHED_FIFO priority {args.priority}. cyclictest: `{cyclic}`.",
        "",
        "Wake lateness = time the loop runs again minus the deadline it slept for "
        "(for the relative `time.sleep` loop: minus the time it asked to wake). "
        "Missed periods: deadlines skipped because a wake came more than a period late. "
        "cycles/s: wakes per second of wall time.",
        "",
        table(results),
        "",
        *([f"Not applied: {w}" for w in warnings] + [""] if warnings else []),
        "## What it shows",
        "",
        *findings(results),
        "",
        "## Cost of a wait",
        "",
        *overhead_lines(overhead),
        "",
        "## Reading the figures",
        "",
        "- This is a 2-core VM: the host pauses a vCPU for milliseconds every so often "
        "(docs/architecture.md §5), which sets the max column for every case, cyclictest included. "
        "Compare cases within one run; the absolute values move from run to run.",
        "- A relative `time.sleep` loop also drifts: each period is the sleep plus the lateness "
        "plus the loop's work. `DeadlineClock` sleeps to absolute deadlines on one grid, so "
        "lateness never accumulates, and after a pause longer than a period it counts the missed "
        "periods and re-phases instead of running a burst of catch-up cycles.",
        "- Under the default scheduler every sleep gets the 50 µs default timer slack and "
        "competes with other tasks; SCHED_FIFO with timer slack 1 ns removes both.",
        "- Every wake-up also pays the way out of the CPU's idle state. This guest idles with "
        "the `haltpoll` cpuidle driver, where a halted vCPU has to be rescheduled by the host. "
        "cyclictest holds `/dev/cpu_dma_latency` at 0 µs by default, which keeps the CPUs out of "
        "such states; `rt.cpu_latency_limit(0)` does the same for the daemon (root's device by "
        "default: give the service user access with a udev rule, or go without it).",
        "- The busy thread is the \"GIL thief\": the loop's thread wakes on time in the kernel, "
        "then waits for the GIL until the busy thread is forced to drop it after the switch "
        "interval. So simulated drives and log writers must never run Python on another thread "
        "of the real-time process: they answer on the loop's own thread or live in another process.",
        "- Other benchmarks take their own baseline in the same run with "
        "`fivebar_rt.rt.measure_wake_lateness(period_s, duration_s)`.",
        "",
    ]
    return "\n".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per case (default 30)")
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate in Hz (default 1000)")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (default 80)")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of: " + ", ".join(CASES))
    parser.add_argument("--doc", type=Path, default=REPO_ROOT / "docs" / "timing.md",
                        help="markdown file to write (default docs/timing.md)")
    parser.add_argument("--no-doc", action="store_true", help="print only")
    parser.add_argument("--child", choices=[c for c in CASES if c != "cyclictest"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    period_s = 1.0 / args.rate
    if args.child:
        print(json.dumps(run_case_here(args.child, period_s, args.duration, args.priority)))
        return 0

    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = set(cases) - set(CASES)
    if unknown:
        parser.error(f"unknown case(s): {', '.join(sorted(unknown))}")
    results = {}
    for case in cases:
        print(f"running {case} for {args.duration:g} s ...", file=sys.stderr, flush=True)
        results[case] = run_case(case, period_s, args.duration, args.priority)
    overhead = wait_overhead_ns()
    print(table(results))
    print()
    print("\n".join(findings(results) + overhead_lines(overhead)))
    if not args.no_doc:
        command = "sudo .venv/bin/python benchmarks/bench_timer.py " + shlex.join(sys.argv[1:])
        args.doc.parent.mkdir(parents=True, exist_ok=True)
        args.doc.write_text(document(results, overhead, args, command.strip()), encoding="utf-8")
        print(f"\nwrote {args.doc}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
