"""Real-time plumbing for the control loop: scheduling, memory locking,
absolute-deadline sleep, garbage-collector policy and per-cycle timing stats.

Everything here is applied to, and meant to be called from, the loop's own
thread (scheduling policy, affinity and timer slack are per thread on Linux;
mlockall is per process). Figures quoted in docstrings come from
`benchmarks/bench_timer.py` on the 2-core development VM (docs/timing.md).
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import gc
import os
import resource
import struct
import time
from array import array
from collections.abc import Callable, Iterator

import numpy as np

NS_PER_S = 1_000_000_000

# <time.h>, <sys/mman.h>, <sys/prctl.h> constants (Linux, all architectures).
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


# dlopen(NULL): the symbols already loaded into the interpreter, libc among
# them; avoids find_library, which shells out to ldconfig.
_libc = ctypes.CDLL(None, use_errno=True)


def _libc_function(name: str, argtypes: list, restype=ctypes.c_int):
    function = getattr(_libc, name, None)
    if function is not None:
        function.argtypes = argtypes
        function.restype = restype
    return function


# A CDLL call releases the GIL, so other threads run while the loop sleeps.
_clock_nanosleep = _libc_function(
    "clock_nanosleep", [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p])
_mlockall = _libc_function("mlockall", [ctypes.c_int])
_prctl = _libc_function(
    "prctl", [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong])


def apply_realtime(priority: int | None, cpus: tuple[int, ...] | None,
                   lock_memory: bool) -> list[str]:
    """Make the calling thread real-time as far as it is permitted.

    - `cpus`: pin the calling thread to these CPUs (None: leave as is).
    - `priority`: SCHED_FIFO at this priority (None: leave as is), clamped
      to SCHED_FIFO's range (1..99) and to RLIMIT_RTPRIO when that is set
      (> 0): with CAP_SYS_NICE the kernel would not hold us to the limit, so
      the code does (a warning says so).
    - `lock_memory`: mlockall(MCL_CURRENT | MCL_FUTURE), so no page fault
      stalls a cycle (needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK).
    - Always: timer slack 1 ns (the default 50 µs slack is added to every
      sleep of a SCHED_OTHER thread).

    Returns one line per setting that was not applied (the caller prints
    them); never raises for a refused or impossible setting.
    """
    warnings: list[str] = []
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, ValueError, OverflowError) as exc:
            warnings.append(f"CPU affinity {sorted(cpus)} not applied: {_reason(exc)}")
    if lock_memory:  # before SCHED_FIFO: faulting every page in is slow, let others run meanwhile
        failure = _call_libc(_mlockall, "mlockall", MCL_CURRENT | MCL_FUTURE)
        if failure:
            warnings.append(f"memory not locked (mlockall): {failure} "
                            "(needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)")
    failure = _call_libc(_prctl, "prctl", PR_SET_TIMERSLACK, 1, 0, 0, 0)
    if failure:
        warnings.append(f"timer slack not reduced to 1 ns: {failure}")
    if priority is not None:
        priority = _clamped_priority(priority, warnings)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            warnings.append(f"SCHED_FIFO priority {priority} not applied: {_reason(exc)} "
                            "(needs CAP_SYS_NICE or LimitRTPRIO)")
    return warnings


def _clamped_priority(priority: int, warnings: list[str]) -> int:
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    limit, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    bound, why = high, f"SCHED_FIFO's range {low}..{high}"
    if limit != resource.RLIM_INFINITY and 0 < limit < high:
        bound, why = limit, f"RLIMIT_RTPRIO {limit} (LimitRTPRIO=)"
    clamped = min(max(priority, low), bound)
    if clamped != priority:
        warnings.append(f"SCHED_FIFO priority {priority} clamped to {clamped}: {why}")
    return clamped


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


@contextlib.contextmanager
def cpu_latency_limit(max_us: int = 0) -> Iterator[str | None]:
    """While open, ask the kernel (PM QoS) to keep every CPU out of idle
    states that take longer than `max_us` to leave; yields a warning line
    when that is not permitted (the device is root's by default), else None.

    Waking from idle is part of every wake-up: on the development VM the
    guest idles in haltpoll, and 0 µs cuts a SCHED_FIFO DeadlineClock's
    median wake lateness by about half and its p99 by about a third
    (docs/timing.md); cyclictest asks for the same by default. The request
    is system-wide and ends when the file is closed, i.e. on exit from the
    context or of the process.
    """
    try:
        fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        yield f"CPU latency limit {max_us} µs not applied: {CPU_LATENCY_DEVICE}: {_reason(exc)}"
        return
    try:
        os.write(fd, struct.pack("=i", max_us))
        yield None
    finally:
        os.close(fd)


def _reason(exc: Exception) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)


def _call_libc(function, name: str, *args: int) -> str | None:
    """Call a libc function returning -1/errno; the error text, or None on success."""
    if function is None:
        return f"{name} is not available on this system"
    if function(*args) == 0:
        return None
    return os.strerror(ctypes.get_errno())


class DeadlineClock:
    """Sleeps to absolute deadlines on a fixed grid `origin_ns + k * period_ns`.

    `deadline_ns` is the deadline of the current cycle: `start(t0_ns)`
    anchors the grid at t0 (default: now) as cycle 0, and each `wait()`
    sleeps to the next deadline and moves `deadline_ns` on by exactly one
    period, so sleep and wake-up errors never accumulate into drift. The
    loop's time within the run is `deadline_ns - origin_ns`.

    `wait()` returns the wake lateness in ns: time of return minus the
    deadline waited for (>= 0). A deadline already past by at most one
    period is not slept for: the cycle runs at once and the lateness says
    how late it starts. A deadline past by more than one period is not run
    in a burst: it and every later deadline already gone are added to
    `missed`, and the clock sleeps to the first future deadline on the same
    grid.

    Sleeping uses clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) through
    ctypes, retried on EINTR (an absolute deadline makes the retry exact);
    without it, a time.sleep loop that never returns before the deadline.
    Per call on the development VM (docs/timing.md): the Python side of
    `wait()` costs ≈ 0.2 µs; entering clock_nanosleep costs ≈ 30–36 µs even
    for a deadline already past (arming the timer exits to the hypervisor),
    which is why `wait()` does not call it for a past deadline.

    Nothing gc-tracked is allocated per call: the timespec is preallocated
    and the arithmetic is on ints.
    """

    def __init__(self, period_s: float, *, use_clock_nanosleep: bool = True):
        self.period_ns = round(period_s * NS_PER_S)
        if self.period_ns <= 0:
            raise ValueError(f"period must be positive, got {period_s!r} s")
        self.origin_ns = 0
        self.deadline_ns = 0
        self.missed = 0
        self._timespec = _Timespec()
        self._timespec_ref = ctypes.byref(self._timespec)
        if use_clock_nanosleep and _clock_nanosleep is not None:
            self._sleep_until = self._clock_nanosleep_until
        else:
            self._sleep_until = _time_sleep_until

    def start(self, t0_ns: int | None = None) -> None:
        """Anchor the grid at t0_ns (CLOCK_MONOTONIC, default now) and reset `missed`."""
        self.origin_ns = time.monotonic_ns() if t0_ns is None else int(t0_ns)
        self.deadline_ns = self.origin_ns
        self.missed = 0

    def wait(self) -> int:
        """Sleep to the next deadline; return the wake lateness in ns."""
        period = self.period_ns
        deadline = self.deadline_ns + period
        behind = time.monotonic_ns() - deadline
        if behind >= 0:
            if behind <= period:
                self.deadline_ns = deadline
                return behind
            # deadline, deadline + period, ..., deadline + (skipped - 1) * period are past.
            skipped = behind // period + 1
            self.missed += skipped
            deadline += skipped * period
        self._sleep_until(deadline)
        late = time.monotonic_ns() - deadline
        self.deadline_ns = deadline
        return late

    def _clock_nanosleep_until(self, deadline_ns: int) -> None:
        timespec = self._timespec
        timespec.tv_sec = deadline_ns // NS_PER_S
        timespec.tv_nsec = deadline_ns % NS_PER_S
        result = _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._timespec_ref, None)
        while result == errno.EINTR:  # a signal: Python handlers run between retries
            result = _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._timespec_ref, None)
        if result:
            raise OSError(result, f"clock_nanosleep: {os.strerror(result)}")


def _time_sleep_until(deadline_ns: int) -> None:
    remaining = deadline_ns - time.monotonic_ns()
    while remaining > 0:
        time.sleep(remaining / NS_PER_S)
        remaining = deadline_ns - time.monotonic_ns()


@contextlib.contextmanager
def gc_frozen() -> Iterator[None]:
    """Keep the cyclic garbage collector out of the loop.

    On enter: collect once, move every surviving object to the permanent
    generation (gc.freeze, so a later collection never scans them) and
    disable automatic collection. On exit: unfreeze and re-enable it if it
    was enabled. Reference counting still frees acyclic garbage at once; the
    hot path must not create reference cycles, which would pile up here.
    """
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


LATE_WAKE = "late_wake"
SLOW_CYCLE = "slow_cycle"
METRICS = ("wake_late", "wait", "compute", "total", "log")


def percentiles(values_ns) -> dict[str, float]:
    """median, p99, p999 (linear interpolation, as numpy.percentile) and max, in ns."""
    data = np.asarray(values_ns)
    if data.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "p999": float("nan"),
                "max": float("nan")}
    median, p99, p999 = np.percentile(data, (50.0, 99.0, 99.9))
    return {"median": float(median), "p99": float(p99), "p999": float(p999),
            "max": float(data.max())}


class TimingStats:
    """Per-cycle timings in preallocated rings, and overrun counts.

    One cycle is up to five durations in ns, all measured from the loop's clock:
    - wake_late: wake-up minus the cycle's deadline (`DeadlineClock.wait()`),
    - wait: waiting for the drives' TPDOs after SYNC,
    - compute: the code's own share (decode + control + encode),
    - total: the cycle's deadline (`DeadlineClock.deadline_ns`) to the end
      of its work;
    and, stored by `record_log()` after the cycle is timed:
    - log: handing the cycle's record to the logger (0 when nothing is logged).

    The rings hold the last `capacity` cycles (default 120 000, two minutes
    at 1 kHz, 4.8 MB); percentiles and max in `summary()` cover those, the
    counts cover every recorded cycle. `record()` stores four ints and
    compares one; it allocates nothing gc-tracked.

    Overrun attribution: a cycle overruns when `total` exceeds the period.
    It is a late wake when the cycle's own time (`total - wake_late`) would
    have fitted in the period had it woken on time, i.e. the lateness ate
    the budget (VM host pauses, a thread holding the GIL); otherwise it is a
    slow cycle: the TPDO wait plus the code took more than a period alone.
    `overrun_streak` counts consecutive overruns for the safety policy.
    """

    def __init__(self, period_s: float, capacity: int = 120_000):
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.period_ns = round(period_s * NS_PER_S)
        self.capacity = capacity
        self.cycles = 0
        self.overruns = {LATE_WAKE: 0, SLOW_CYCLE: 0}
        self.overrun_streak = 0
        self._next = 0
        self._rings = {metric: array("q", bytes(8 * capacity)) for metric in METRICS}
        # Bound once: record() stores through these without a dict lookup.
        self._wake_late, self._wait, self._compute, self._total, self._log = self._rings.values()

    def record(self, wake_late_ns: int, wait_ns: int, compute_ns: int, total_ns: int) -> str | None:
        """Store one cycle; return its overrun kind, or None when it fitted."""
        i = self._next
        self._wake_late[i] = wake_late_ns
        self._wait[i] = wait_ns
        self._compute[i] = compute_ns
        self._total[i] = total_ns
        self._log[i] = 0
        self._next = 0 if i + 1 == self.capacity else i + 1
        self.cycles += 1
        if total_ns <= self.period_ns:
            self.overrun_streak = 0
            return None
        kind = LATE_WAKE if total_ns - wake_late_ns <= self.period_ns else SLOW_CYCLE
        self.overrun(kind)
        return kind

    def record_log(self, log_ns: int) -> None:
        """The log hand-off's duration for the cycle `record()` stored last (it happens after timing)."""
        self._log[self._next - 1] = log_ns

    def overrun(self, kind: str) -> None:
        """Count one overrun of `kind` ('late_wake' or 'slow_cycle').

        `record()` calls it for the cycles it times; the loop calls it for a
        cycle it abandons before it can be timed.
        """
        if kind not in self.overruns:
            raise ValueError(f"overrun kind must be {LATE_WAKE!r} or {SLOW_CYCLE!r}, got {kind!r}")
        self.overruns[kind] += 1
        self.overrun_streak += 1

    def window(self, metric: str) -> np.ndarray:
        """The stored samples of one metric, oldest first (a copy)."""
        ring = np.frombuffer(self._rings[metric], dtype=np.int64)
        if self.cycles <= self.capacity:
            return ring[:self.cycles].copy()
        return np.concatenate((ring[self._next:], ring[:self._next]))

    def recent(self, metric: str, n: int) -> np.ndarray:
        """The last `n` samples of one metric (fewer if fewer were recorded), oldest first (a copy).

        For a live view (the operator's `status`): percentiles over a small
        recent window cost tens of µs, over the whole ring milliseconds.
        """
        n = min(n, self.cycles, self.capacity)
        ring = np.frombuffer(self._rings[metric], dtype=np.int64)
        end = self._next
        if n <= end:
            return ring[end - n:end].copy()
        return np.concatenate((ring[self.capacity - (n - end):], ring[:end]))

    def recent_summary(self, n: int) -> dict[str, dict[str, float]]:
        """{metric: {'median', 'p99', 'max'}} in ns over the last `n` cycles (empty dict before the first).

        Copies the window into a work buffer allocated once, for the largest
        `n` asked (call it once before the loop: a fresh allocation costs
        page faults under mlockall), sorts it in place and interpolates
        linearly, as numpy.percentile does: for n = 1000 on the development
        VM ≈ 15–20 µs in a tight loop and ≈ 60–85 µs between the daemon's
        cycles (cold caches), against ≈ 140 µs hot for np.percentile (and
        ≈ 10 ms for its first call, which imports lazily); cheap enough for
        the loop's thread to answer `status` in a cycle's slack.
        """
        work = getattr(self, "_work", None)
        if work is None or work.shape[1] < n:
            work = self._work = np.empty((len(METRICS), max(1, n)), dtype=np.int64)
            self._ring_views = [np.frombuffer(self._rings[m], dtype=np.int64) for m in METRICS]
        n = min(n, self.cycles, self.capacity)
        if n <= 0:
            return {}
        view = work[:, :n]
        end = self._next
        for row, ring in enumerate(self._ring_views):
            if n <= end:
                view[row] = ring[end - n:end]
            else:
                k = n - end
                view[row, :k] = ring[self.capacity - k:]
                view[row, k:] = ring[:end]
        view.sort(axis=1)
        # The few order statistics needed, in one indexing operation; the rest in plain floats.
        p50, p99 = 0.5 * (n - 1), 0.99 * (n - 1)
        i50, i99 = int(p50), int(p99)
        picks = view[:, [i50, min(i50 + 1, n - 1), i99, min(i99 + 1, n - 1), n - 1]].tolist()
        f50, f99 = p50 - i50, p99 - i99
        return {metric: {"median": a + (b - a) * f50, "p99": c + (d - c) * f99, "max": float(top)}
                for metric, (a, b, c, d, top) in zip(METRICS, picks)}

    def summary(self) -> dict:
        """{'cycles', 'window', 'overruns': {kind: n}, 'overrun_streak',
        metric: {'median', 'p99', 'p999', 'max'} in ns for each of METRICS}."""
        result = {"cycles": self.cycles, "window": min(self.cycles, self.capacity),
                  "overruns": dict(self.overruns), "overrun_streak": self.overrun_streak}
        for metric in METRICS:
            result[metric] = percentiles(self.window(metric))
        return result


class OwnSlowness:
    """Which slow cycles are the loop's own doing: the count behind the overrun-streak fault.

    A slow cycle (`TimingStats.record`) is the code's when the loop thread
    used more than half a period of CPU in it. Thread CPU time already leaves
    out the time the guest kernel ran other tasks (run-queue delay), but on a
    VM it includes the hypervisor's steal and a vCPU slowed by its host, and
    the kernel shows steal only in 10 ms ticks (/proc/stat), too coarse for
    a 1 ms cycle: over a run with hundreds of slow cycles it moved a few
    ticks, and reading /proc costs tens of µs (`benchmarks/bench_rt_attribution.py`).
    So the judgement is over a window instead: slow cycles of our own making
    are a fault only while they are at least half of the last `window`
    cycles (default 1000: a second at 1 kHz). A host pause is a burst of such
    cycles among many fine ones (on this 2-core VM under a load of 10 from
    other processes, at most 41 of any 100 and 91 of any 1000 cycles: caches
    and cores shared with the others inflate our own CPU time too); code
    that is too slow makes nearly every cycle slow and fills the window
    within `window / 2` cycles.

    `elsewhere_ns`, when set, returns the cumulative ns this thread spent on
    work that is not the loop's (the in-process simulated drives, which on a
    robot are hardware): that share of a cycle is not held against the loop.

    `update()` (once per cycle, a few integer operations, no allocation)
    returns the current streak of consecutive own slow cycles while the
    window is that full, else 0.
    """

    def __init__(self, period_ns: int, window: int = 1000, elsewhere_ns: Callable[[], int] | None = None):
        if window <= 0:
            raise ValueError(f"window must be positive, got {window}")
        self.cpu_limit_ns = period_ns // 2
        self.window = window
        self.elsewhere_ns = elsewhere_ns
        self._elsewhere_last = 0
        self.in_window = 0           # own slow cycles among the last `window`
        self.streak = 0              # consecutive own slow cycles
        self._ring = bytearray(window)
        self._i = 0

    def update(self, slow: bool, cpu_ns: int) -> int:
        if self.elsewhere_ns is not None:
            elsewhere = self.elsewhere_ns()
            cpu_ns -= elsewhere - self._elsewhere_last
            self._elsewhere_last = elsewhere
        own = 1 if slow and cpu_ns > self.cpu_limit_ns else 0
        i = self._i
        self.in_window += own - self._ring[i]
        self._ring[i] = own
        self._i = i + 1 if i + 1 < self.window else 0
        self.streak = self.streak + 1 if own else 0
        return self.streak if 2 * self.in_window >= self.window else 0


@dataclasses.dataclass(frozen=True)
class WakeLateness:
    """Wake lateness of a bare DeadlineClock loop (see `measure_wake_lateness`)."""

    period_ns: int
    lateness_ns: np.ndarray
    missed: int

    def summary(self) -> dict[str, float]:
        return percentiles(self.lateness_ns)


def measure_wake_lateness(period_s: float, duration_s: float) -> WakeLateness:
    """Run a DeadlineClock loop that does nothing, on the calling thread with
    its current scheduling, for `duration_s` of deadlines; record each wake's lateness.

    The baseline other benchmarks compare their loop against in the same run
    (a loop is judged by its margin over the bare timer on the same machine,
    whatever that machine's own jitter is). Deadlines skipped after a late
    wake are in `missed`, not in the samples.
    """
    clock = DeadlineClock(period_s)
    lateness = array("q", bytes(8 * max(1, round(duration_s / period_s))))
    wakes = 0
    with gc_frozen():
        clock.start()
        end_ns = clock.origin_ns + len(lateness) * clock.period_ns
        while clock.deadline_ns < end_ns:
            lateness[wakes] = clock.wait()
            wakes += 1
    return WakeLateness(clock.period_ns, np.frombuffer(lateness, dtype=np.int64)[:wakes].copy(),
                        clock.missed)
