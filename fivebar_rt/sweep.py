"""Run independent, picklable tasks and return their results in task order.

Local worker processes by default (`concurrent.futures`, spawned: each a fresh interpreter, as a Dask
worker is), or the workers of a Dask `distributed` cluster when given its scheduler address
(`tcp://HOST:PORT`; the optional `cluster` extra). A progress bar (tqdm) counts finished tasks on
stderr. Tasks must be deterministic for "same numbers either way" to hold; the function must be
importable by the workers (a module-level function of an installed package), its task and result
picklable. One local worker runs the tasks in this process: no interpreter to start.
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any

CLUSTER_HINT = "pip install 'fivebar_rt[cluster]'"
CONNECT_TIMEOUT_S = 10.0


class SweepError(Exception):
    """A sweep that cannot start (no cluster extra, a bad or unreachable scheduler): one line for the user."""


class Sweep:
    """`with Sweep(workers, scheduler) as sweep: results = sweep.map(fn, tasks)`: the workers stay up
    between maps (a gain search maps once per candidate set)."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None, progress: bool = True):
        if workers is not None and workers < 1:
            raise SweepError(f"--workers: expected at least 1, got {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.scheduler, self.progress = scheduler, progress
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._client: Any = None

    def __enter__(self) -> Sweep:
        if self.scheduler:
            self._client = _connect(self.scheduler)
        elif self.workers > 1:
            self._pool = concurrent.futures.ProcessPoolExecutor(self.workers,
                                                                mp_context=multiprocessing.get_context("spawn"))
        return self

    def __exit__(self, *exc) -> None:
        if self._client is not None:
            self._client.close()
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)

    @property
    def where(self) -> str:
        """For a report: where the tasks ran."""
        if self._client is not None:
            return f"Dask cluster {self.scheduler} ({len(self._client.scheduler_info()['workers'])} workers)"
        return f"{self.workers} local process{'es' if self.workers > 1 else ''}" if self._pool else "this process"

    def map(self, fn: Callable[[Any], Any], tasks: Iterable[Any], desc: str = "") -> list:
        tasks = list(tasks)
        from tqdm import tqdm
        bar = tqdm(total=len(tasks), desc=desc or None, file=sys.stderr, disable=not self.progress,
                   mininterval=0.5, dynamic_ncols=True)
        with bar:
            if self._client is not None:
                return self._map_cluster(fn, tasks, bar)
            if self._pool is None:
                results = []
                for task in tasks:
                    results.append(fn(task))
                    bar.update()
                return results
            futures = [self._pool.submit(fn, task) for task in tasks]
            for _ in concurrent.futures.as_completed(futures):
                bar.update()
            return [f.result() for f in futures]

    def _map_cluster(self, fn, tasks: Sequence, bar) -> list:
        from distributed import as_completed
        futures = self._client.map(fn, tasks, pure=False)
        with self._client.as_current():     # as_completed asks for the current client
            for _ in as_completed(futures):
                bar.update()
        return self._client.gather(futures)


def run(fn: Callable[[Any], Any], tasks: Iterable[Any], *, workers: int | None = None, scheduler: str | None = None,
        progress: bool = True, desc: str = "") -> list:
    """One sweep: `fn(task)` for every task, results in task order."""
    with Sweep(workers, scheduler, progress) as sweep:
        return sweep.map(fn, tasks, desc)


def _connect(address: str):
    try:
        from distributed import Client
    except ImportError:
        raise SweepError(f"--scheduler {address}: the Dask cluster needs the `cluster` extra ({CLUSTER_HINT})") from None
    if "://" not in address or not address.split("://", 1)[1]:
        raise SweepError(f"--scheduler {address!r}: expected a scheduler address such as tcp://127.0.0.1:8786")
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SweepError(f"--scheduler {address}: cannot reach a Dask scheduler there "
                         f"within {CONNECT_TIMEOUT_S:g} s ({reason[:160]})") from None


def add_arguments(parser) -> None:
    """`--workers N` and `--scheduler ADDRESS`, as every sweep script takes them."""
    parser.add_argument("--workers", type=int, default=None,
                        help=f"local worker processes (default: the CPU count, {os.cpu_count()})")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run the tasks on this Dask scheduler, e.g. tcp://127.0.0.1:8786 "
                             f"(needs the cluster extra: {CLUSTER_HINT})")
