"""What judging the loop's own slowness costs, and why it does not read /proc every cycle.

    .venv/bin/python benchmarks/bench_rt_attribution.py [--n 100000]

Per call, thread CPU time, median of 5 repeats:
  own_slowness_update   rt.OwnSlowness.update (what the loop runs every cycle)
  thread_time_ns        time.thread_time_ns (the loop reads it once per cycle already)
  read_schedstat        open + read /proc/thread-self/schedstat (run-queue delay, ns)
  read_proc_stat_cpu    open + read the first lines of /proc/stat (per-CPU steal, 10 ms ticks)
Also the USER_HZ that /proc/stat's steal is counted in, and how far steal and
run-queue delay moved over a 2 s busy loop of this process (the resolution
an every-cycle attribution would have).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from fivebar_rt import rt  # noqa: E402


def per_call_ns(fn, n: int) -> float:
    runs = []
    for _ in range(5):
        t0 = time.thread_time_ns()
        for _ in range(n):
            fn()
        runs.append((time.thread_time_ns() - t0) / n)
    return statistics.median(runs)


def steal_ticks() -> int:
    with open("/proc/stat") as f:
        return int(f.readline().split()[8])


def run_delay_ns() -> int:
    with open("/proc/thread-self/schedstat") as f:
        return int(f.read().split()[1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    n = ap.parse_args().n
    judge = rt.OwnSlowness(1_000_000)
    rows = {
        "own_slowness_update": per_call_ns(lambda: judge.update(True, 600_000), n),
        "thread_time_ns": per_call_ns(time.thread_time_ns, n),
        "read_schedstat": per_call_ns(run_delay_ns, max(1, n // 20)),
        "read_proc_stat_cpu": per_call_ns(steal_ticks, max(1, n // 20)),
    }
    print("| call | thread CPU per call (µs) |\n|---|---|")
    for name, ns in rows.items():
        print(f"| {name} | {ns / 1e3:.2f} |")
    s0, d0, t0 = steal_ticks(), run_delay_ns(), time.monotonic()
    while time.monotonic() - t0 < 2.0:
        pass
    print(f"\nUSER_HZ {os.sysconf('SC_CLK_TCK')}; over 2 s busy: steal (all CPUs) +{steal_ticks() - s0} ticks, "
          f"this thread's run-queue delay +{(run_delay_ns() - d0) / 1e6:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
