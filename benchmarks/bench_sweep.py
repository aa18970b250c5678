"""Wall time of one sub-matrix through fivebar_rt/sweep.py: local worker processes vs a Dask LocalCluster
with as many worker processes (127.0.0.1 only, no dashboard), and whether both give the same numbers.

    .venv/bin/python benchmarks/bench_sweep.py --workers 2            # paper matrix, fig5 × 3 controllers

Writes docs/sweep.md unless --no-write.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

from fivebar_rt import matrix, sweep

DOCS = Path(__file__).resolve().parent.parent / "docs"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--filter", default="fig5", help="paper scenarios whose name contains all these parts")
    parser.add_argument("--controllers", default="ctc,smc,fsmc")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--rounds", type=int, default=2, help="local, then cluster, this many times")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    try:
        from distributed import LocalCluster
    except ImportError:
        print(f"bench_sweep: error: needs the cluster extra ({sweep.CLUSTER_HINT})", file=sys.stderr)
        return 2
    names = matrix.paper_names([p for p in args.filter.split(",") if p])
    tasks = matrix.tasks(names, matrix.labels_for(args.controllers.split(","), {}, paper_fsmc=False))
    load = os.getloadavg()[0]
    rows, same = [], True
    for round_ in range(1, args.rounds + 1):     # alternated: the machine's other load drifts
        started = time.perf_counter()
        with sweep.Sweep(args.workers) as pool:
            local = pool.map(matrix.run_task, tasks, desc="local processes")
        local_wall = time.perf_counter() - started
        started = time.perf_counter()
        with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster:
            with sweep.Sweep(scheduler=cluster.scheduler_address) as pool:
                ready = time.perf_counter()
                remote = pool.map(matrix.run_task, tasks, desc="LocalCluster")
            cluster_wall, cluster_start = time.perf_counter() - ready, ready - started
        same = same and local == remote
        rows += [f"| {round_} | local processes (`--workers {args.workers}`) | — | {local_wall:.1f} | "
                 f"{local_wall / len(tasks) * 1e3:.0f} |",
                 f"| {round_} | Dask LocalCluster, {args.workers} worker processes × 1 thread (`--scheduler`) | "
                 f"{cluster_start:.1f} | {cluster_wall:.1f} | {cluster_wall / len(tasks) * 1e3:.0f} |"]
    print("\n".join(rows))
    print(f"{len(tasks)} tasks; identical results: {same}")
    if not args.no_write:
        (DOCS / "sweep.md").write_text("\n".join([
            "# Sweeps: local processes and a Dask cluster",
            "",
            "`fivebar_rt/sweep.py` runs a benchmark's cases (and a gain search's cases × candidate gain sets) as "
            "independent tasks: local worker processes by default, the workers of a Dask `distributed` cluster "
            "with `--scheduler tcp://HOST:PORT` (the `cluster` extra). Results come back in task order and are the "
            "same numbers either way (the simulation is deterministic; tests/test_sweep.py asserts it on a "
            "LocalCluster).",
            "",
            f"Measured {datetime.date.today()} on {platform.node()} ({os.cpu_count()} cores, Python "
            f"{platform.python_version()}, load average {load:.1f} at the start, other work on the machine) by",
            "",
            f"    .venv/bin/python benchmarks/bench_sweep.py --workers {args.workers} --filter {args.filter}",
            "",
            f"The same sub-matrix: the paper scenarios matching `{args.filter}` ({len(names)}) × "
            f"{args.controllers.replace(',', ', ')} = {len(tasks)} tasks.",
            "",
            "| round | where | cluster start-up (s) | sweep wall (s) | per task (ms) |",
            "|---|---|---|---|---|",
            *rows,
            "",
            f"Identical results (every metric, exactly): {'yes' if same else 'NO'}. The local sweep's wall includes "
            "starting its worker processes (the executor spawns them at the first task: interpreters importing numpy "
            "and the package); the cluster's start-up (scheduler, nannies, workers) is counted apart, before its "
            "sweep. The first task of each worker also loads the compiled plant. The machine runs other work, so "
            "the rounds differ by its load as much as by where the tasks ran. Beyond one machine, start "
            "`dask scheduler` and `dask worker tcp://HOST:8786` on each machine (same Python and package) and "
            "pass `--scheduler tcp://HOST:8786` to paper_benchmark.py or gain_search.py.",
            "",
        ]))
        print(f"wrote {DOCS / 'sweep.md'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
