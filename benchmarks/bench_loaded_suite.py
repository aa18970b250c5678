"""The whole test suite on a busy machine: --runs full pytest runs with --burners CPU-bound processes beside them.

    .venv/bin/python benchmarks/bench_loaded_suite.py [--runs 3] [--burners 2] [-- PYTEST-ARGS...]

Each run is the README's test command with the CI's environment
(`FIVEBAR_HYPOTHESIS_PROFILE=ci`, as .ci/run sets it); the burners spin for
the whole measurement, so on a 2-core machine the suite's daemons and their
simulated drives share both cores with them. Prints one Markdown row per run
(passed, failed, skipped, wall time, the load average at its end) and the
failures' names (--output keeps each run's whole output). Exit 1 if any run failed.
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def burn():
    while True:
        pass


def tally(text: str, word: str) -> int:
    found = re.search(rf"(\d+) {word}", text.splitlines()[-1] if text.strip() else "")
    return int(found.group(1)) if found else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--burners", type=int, default=2)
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
        print(f"{time.strftime('%Y-%m-%d %H:%M')}, commit {commit}, {os.cpu_count()} CPUs, {args.burners} CPU-bound "
              f"processes beside `python -m pytest {' '.join(args.pytest_args)}`\n")
        print("| run | passed | failed | skipped | wall (s) | load average at the end |")
        print("|---|---|---|---|---|---|")
        for k in range(args.runs):
            started = time.monotonic()
            done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args.pytest_args],
                                  cwd=ROOT, env=env, capture_output=True, text=True)
            wall = time.monotonic() - started
            if args.output:
                args.output.mkdir(parents=True, exist_ok=True)
                (args.output / f"run-{k + 1}.txt").write_text(done.stdout + done.stderr)
            failed = tally(done.stdout, "failed") + tally(done.stdout, "error")
            bad += done.returncode != 0
            print(f"| {k + 1} | {tally(done.stdout, 'passed')} | {failed} | {tally(done.stdout, 'skipped')} | "
                  f"{wall:.0f} | {os.getloadavg()[0]:.1f} |", flush=True)
            for line in done.stdout.splitlines():
                if line.startswith(("FAILED", "ERROR")):
                    print(f"  {line}", flush=True)
        return 1 if bad else 0
    finally:
        for b in burners:
            b.terminate()


if __name__ == "__main__":
    sys.exit(main())
