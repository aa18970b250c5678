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
import re
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any

CLUSTER_HINT = "pip install 'fivebar_rt[cluster]'"
CONNECT_TIMEOUT_S = 10.0
MAX_WORKERS_PER_CPU = 8        # local processes beyond this many per CPU are a typo, not a sweep
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")    # the transports a Dask scheduler listens on
SCHEDULER_EXAMPLE = "tcp://127.0.0.1:8786"


class SweepError(Exception):
    """A sweep that cannot start (bad --workers, --set, no cluster extra, a bad or unreachable scheduler): one
    line for the user."""


class Sweep:
    """`with Sweep(workers, scheduler) as sweep: results = sweep.map(fn, tasks)`: the workers stay up
    between maps (a gain search maps once per candidate set)."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None, progress: bool = True):
        check_workers(workers)
        check_scheduler(scheduler)
        self.workers = workers or os.cpu_count() or 1
        self.scheduler, self.progress = scheduler, progress
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._client: Any = None

    def __enter__(self) -> Sweep:
        if self.scheduler is not None:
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
    check_scheduler(address)
    try:
        _probe(address)
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if isinstance(exc, (OSError, TimeoutError)):
            raise SweepError(f"--scheduler {address}: cannot reach a Dask scheduler there "
                             f"within {CONNECT_TIMEOUT_S:g} s ({reason[:160]})") from None
        raise SweepError(f"--scheduler {address}: cannot connect to a Dask scheduler there ({reason[:160]})") from None


def _probe(address: str) -> None:
    """One connection to the scheduler (with the client's TLS settings from the Dask config), closed: a Client
    whose start fails (no TLS context, no UCX, ...) leaves a half-made object whose `__del__` waits 20 s on its
    loop and prints "Exception ignored in Client.__del__"; this raises the same error cleanly."""
    import asyncio
    try:
        asyncio.get_running_loop()
        return                  # called from a running loop (a notebook): the Client alone
    except RuntimeError:
        pass
    from distributed.comm import connect
    from distributed.security import Security

    async def once():
        comm = await connect(address, timeout=CONNECT_TIMEOUT_S, **Security().get_connection_args("client"))
        await comm.close()
    asyncio.run(once())


def max_workers() -> int:
    return MAX_WORKERS_PER_CPU * (os.cpu_count() or 1)


def check_workers(workers: int | None, flag: str = "--workers") -> int | None:
    """A local worker count (None: the default) in [1, `max_workers()`], else SweepError naming `flag`."""
    if workers is None:
        return None
    if workers < 1:
        raise SweepError(f"{flag}: expected at least 1, got {workers}")
    if workers > max_workers():
        raise SweepError(f"{flag}: expected at most {max_workers()} ({MAX_WORKERS_PER_CPU} × the {os.cpu_count() or 1} "
                         f"CPUs), got {workers}")
    return workers


_HOST = re.compile(r"\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+")     # a name, an IPv4 address or a bracketed IPv6 one


def check_scheduler(address: str | None) -> str | None:
    """A scheduler address of the form SCHEME://HOST:PORT (None: no cluster), else SweepError at once: a
    malformed one would otherwise wait out the connect timeout, or worse, run locally (an empty one)."""
    if address is None:
        return None
    expected = f"--scheduler {address!r}: expected a scheduler address such as {SCHEDULER_EXAMPLE}"
    scheme, sep, rest = address.partition("://")
    if not sep or not rest:
        raise SweepError(expected)
    expected += f", i.e. SCHEME://HOST:PORT (SCHEME {', '.join(SCHEDULER_SCHEMES[:-1])} or {SCHEDULER_SCHEMES[-1]})"
    if scheme not in SCHEDULER_SCHEMES:
        raise SweepError(f"{expected}: not {scheme}://")
    host, colon, port = rest.rpartition(":")
    if not colon or not port:
        raise SweepError(f"{expected}: no port")
    if not _HOST.fullmatch(host):
        raise SweepError(f"{expected}: the host {host!r} is not a name or an address")
    if not re.fullmatch(r"[0-9]{1,5}", port) or not 1 <= int(port) <= 65535:
        raise SweepError(f"{expected}: the port {port!r} is not a number in 1–65535")
    return address


def add_arguments(parser) -> None:
    """`--workers N` and `--scheduler ADDRESS`, as every sweep script takes them."""
    parser.add_argument("--workers", type=int, default=None,
                        help=f"local worker processes, 1 to {max_workers()} (default: the CPU count, {os.cpu_count()})")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run the tasks on this Dask scheduler, SCHEME://HOST:PORT, e.g. tcp://127.0.0.1:8786 "
                             f"(needs the cluster extra: {CLUSTER_HINT})")


def check_arguments(args) -> None:
    """`--workers` and `--scheduler` of `add_arguments`, checked before anything runs."""
    check_workers(args.workers)
    check_scheduler(args.scheduler)
