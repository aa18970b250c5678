"""The whole test suite on a busy machine: --runs full pytest runs with --burners CPU-bound processes beside them.

    .venv/bin/python benchmarks/bench_loaded_suite.py [--runs 3] [--burners 2] [--stall-ms 0 [--stall-every 3]]
                                                      [-- PYTEST-ARGS...]

Each run is the README's test command with the CI's environment
(`FIVEBAR_HYPOTHESIS_PROFILE=ci`, as .ci/run sets it); the burners spin for
the whole measurement, so on a 2-core machine the suite's daemons and their
simulated drives share both cores with them. --stall-ms freezes the suite's
whole process tree (SIGSTOP, then SIGCONT: pytest, its daemons, drives and
bridges) for that long every --stall-every s (× 0.6–1.4, seeded): what a host
that deschedules the VM does to it. Prints one Markdown row per run
(passed, failed, skipped, wall time, the load average at its end) and the
failures' names (--output keeps each run's whole output). Exit 1 if any run failed.
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def burn():
    while True:
        pass


def process_tree(pid: int) -> list[int]:
    """`pid` and its descendants (the kernel's children lists)."""
    pids, found = [pid], 0
    while found < len(pids):
        try:
            with open(f"/proc/{pids[found]}/task/{pids[found]}/children") as f:
                pids += [int(child) for child in f.read().split()]
        except OSError:   # gone meanwhile
            pass
        found += 1
    return pids


def stopped(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in "tT"
    except OSError:
        return False


def stall_while(proc: subprocess.Popen, stall_s: float, every_s: float, rng: random.Random, done: threading.Event,
                count: list[int]) -> None:
    """Freeze `proc`'s process tree for `stall_s` every `every_s` × 0.6–1.4 until it ends. A process already
    stopped is left alone: a test that stopped one (a logger, to overflow its ring) resumes it itself."""
    while not done.wait(every_s * rng.uniform(0.6, 1.4)):
        frozen = [pid for pid in process_tree(proc.pid) if not stopped(pid)]
        for pid in frozen:
            try:
                os.kill(pid, signal.SIGSTOP)
            except ProcessLookupError:
                pass
        time.sleep(stall_s)
        for pid in frozen:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        count[0] += 1


def tally(text: str, word: str) -> int:
    found = re.search(rf"(\d+) {word}", text.splitlines()[-1] if text.strip() else "")
    return int(found.group(1)) if found else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--burners", type=int, default=2)
    parser.add_argument("--stall-ms", type=float, default=0.0, help="freeze the suite this long (0: never)")
    parser.add_argument("--stall-every", type=float, default=3.0, metavar="S", help="mean time between stalls")
    parser.add_argument("--seed", type=int, default=1, help="of the stalls' timing")
    parser.add_argument("--output", type=Path, help="keep each run's full pytest output in this folder (run-N.txt)")
    parser.add_argument("pytest_args", nargs="*", help="after --: passed to pytest")
    args = parser.parse_args(argv)
    burners = [multiprocessing.Process(target=burn, daemon=True) for _ in range(args.burners)]
    for b in burners:
        b.start()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    env = {**os.environ, "FIVEBAR_HYPOTHESIS_PROFILE": "ci"}
    bad = 0
    try:
        stalls = (f", the suite frozen for {args.stall_ms:g} ms every {args.stall_every:g} s (× 0.6–1.4)"
                  if args.stall_ms else "")
        print(f"{time.strftime('%Y-%m-%d %H:%M')}, commit {commit}, {os.cpu_count()} CPUs, {args.burners} CPU-bound "
              f"processes beside `python -m pytest {' '.join(args.pytest_args)}`{stalls}\n")
        print("| run | passed | failed | skipped | wall (s) | stalls | load average at the end |")
        print("|---|---|---|---|---|---|---|")
        rng = random.Random(args.seed)
        for k in range(args.runs):
            started = time.monotonic()
            proc = subprocess.Popen([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args.pytest_args],
                                    cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            finished, count = threading.Event(), [0]
            staller = threading.Thread(target=stall_while, daemon=True,
                                       args=(proc, args.stall_ms / 1e3, args.stall_every, rng, finished, count))
            if args.stall_ms:
                staller.start()
            stdout, stderr = proc.communicate()
            finished.set()
            if staller.is_alive():
                staller.join()
            wall = time.monotonic() - started
            if args.output:
                args.output.mkdir(parents=True, exist_ok=True)
                (args.output / f"run-{k + 1}.txt").write_text(stdout + stderr)
            failed = tally(stdout, "failed") + tally(stdout, "error")
            bad += proc.returncode != 0
            print(f"| {k + 1} | {tally(stdout, 'passed')} | {failed} | {tally(stdout, 'skipped')} | "
                  f"{wall:.0f} | {count[0]} | {os.getloadavg()[0]:.1f} |", flush=True)
            for line in stdout.splitlines():
                if line.startswith(("FAILED", "ERROR")):
                    print(f"  {line}", flush=True)
        return 1 if bad else 0
    finally:
        for b in burners:
            b.terminate()


if __name__ == "__main__":
    sys.exit(main())
