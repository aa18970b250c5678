"""Writing the log: the hand-off on the real-time thread and the logger process.

    RT thread ──write_cycle──▶ shared-memory ring (fixed slots, SPSC) ──▶ logger process
                                                                          (MCAP encode, zstd,
                                                                           flush, rotate)

* `LogWriter` is the daemon's writer. `write_cycle` packs the record with one
  precompiled `struct.Struct.pack_into` straight into a ring slot (the bytes in
  the slot ARE the final CDR message) and then publishes the write index. It
  never blocks, never allocates on the normal path; a full ring drops the
  record and counts it, and the count goes into the log as a `log_overflow`
  event as soon as space returns.
* The logger is a separate process (logger.py) that encodes with McapSink
  (sink.py); the ring's layout is in ring.py.
* `DirectLogWriter` (direct.py) has the same API and writes synchronously in the calling
  thread: for the offline simulator and tools (it never drops). `LogWriter`'s
  `write_cycle(values, block=True)` is the other offline option: it waits for
  ring space instead of dropping, so a faster-than-real-time run keeps the
  encoding on the other core.
"""
from __future__ import annotations

import atexit
import dataclasses
import os
import pickle
import resource
import signal
import subprocess
import sys
import time
import uuid
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .record import CYCLE_STRUCT, saturated
from .ring import (
    CDR_TAG,
    CLOSED,
    DROPPED,
    DURABLE,
    EVT,
    FINISHED,
    HEADER_BYTES,
    LIVE_PORT,
    PART,
    RUNNING,
    SLOT,
    STARTING,
    STATE,
    WRITTEN,
    R,
    W,
    read_error,
    slot_event,
)
from .sink import LogError, checked_settings, config_yaml, part_path

if TYPE_CHECKING:   # annotations only: start() imports it
    from multiprocessing import shared_memory


SHM_DIR = "/dev/shm"


def _why_the_ring_cannot_fit(size: int) -> str | None:
    """Why a ring of `size` bytes cannot be made, before trying: CPython 3.11's SharedMemory, when its
    ftruncate fails (a file-size limit), unregisters the segment it never registered and the resource
    tracker prints a KeyError traceback; a full tmpfs gives SIGBUS only when a page is first touched."""
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if soft != resource.RLIM_INFINITY and size > soft:
        return f"File too large (the file-size limit is {soft} bytes)"
    try:
        st = os.statvfs(SHM_DIR)
    except OSError:
        return None   # no such mount: SharedMemory reports what the platform says
    free = st.f_bavail * st.f_frsize
    return f"No space left on device ({free} bytes free)" if free < size else None


class LogWriter:
    """Hands cycle records to a logger process through a shared-memory ring.

    Single producer: call `write_cycle` and `event` from the one real-time
    thread only. `capacity` is the ring size in records (256 bytes each).
    """

    def __init__(self, path, config: Mapping | Any, metadata: Mapping[str, str], rate_hz: float,
                 flush_interval_s: float = 1.0, rotate_mb: float | None = None,
                 rotate_s: float | None = None, capacity: int = 16384, *, keep_mb: float | None = None,
                 compression: str = "zstd", chunk_kib: int = 1024, fsync: bool = False,
                 scene_hz: float = 20.0, live_port: int | None = None, live_host: str = "127.0.0.1",
                 live_hz: float = 50.0, linkage=None, overwrite: bool = False, cpu_affinity=None,
                 start_timeout_s: float = 20.0):
        self.settings = checked_settings("LogWriter", rate_hz, flush_interval_s=flush_interval_s,
                                          rotate_mb=rotate_mb, rotate_s=rotate_s, keep_mb=keep_mb, capacity=capacity,
                                          compression=compression, chunk_kib=chunk_kib, fsync=fsync,
                                          scene_hz=scene_hz, live_port=live_port, live_host=live_host,
                                          live_hz=live_hz)
        self.path = Path(path)
        self.linkage = linkage
        self._config_yaml = config_yaml(config)
        self._metadata = {str(k): str(v) for k, v in dict(metadata or {}).items()}
        self.rate_hz = float(rate_hz)
        self.overwrite = overwrite
        self.cpu_affinity = None if cpu_affinity is None else sorted(int(c) for c in cpu_affinity)
        self.start_timeout_s = start_timeout_s
        self.run_id = uuid.uuid4().hex
        self._cap = -1  # write_cycle takes the slow path (LogError) until start()
        self._r = 0     # the logger's read index as last seen
        self._capacity = self.settings.capacity
        self._w = 0
        self._dropped = 0
        self._unreported = 0
        self._offered = 0          # cycle records handed to write_cycle, dropped ones included
        self._cycles_dropped = 0
        self._failure: str | None = None   # why the logger stopped mid-run (check())
        self._in_file: int | None = None   # after close() of a failed run: cycles read back from the file
        self._shm: shared_memory.SharedMemory | None = None
        self._proc: subprocess.Popen | None = None
        self._closed = False
        self._part = 0
        self._on_disk = self._written = 0
        self._pack = CYCLE_STRUCT.pack_into
        self._error: str | None = None
        self._hdr = _dummy_header()  # so that write_cycle before start() reaches _drop()
        self._buf = _NO_RING         # never packed into: _cap < 0 sends every record to _drop() first

    # -- lifecycle
    def start(self) -> LogWriter:
        from multiprocessing import shared_memory

        if self._shm is not None or self._closed:
            raise LogError(f"{self.path}: writer already {'closed' if self._closed else 'started'}")
        if not self.path.parent.is_dir():
            raise LogError(f"{self.path}: directory {self.path.parent} does not exist")
        if not self.overwrite and self.path.exists():
            raise LogError(f"{self.path}: file exists; a log is never overwritten: choose another path or move the old run away")
        size = HEADER_BYTES + self._capacity * SLOT
        why = _why_the_ring_cannot_fit(size)
        if why:
            raise LogError(f"{self.path}: cannot create the log ring ({size} bytes in {SHM_DIR}): {why}")
        try:
            shm = shared_memory.SharedMemory(create=True, size=size)
        except OSError as exc:   # what the checks above cannot see (e.g. no permission in /dev/shm)
            raise LogError(f"{self.path}: cannot create the log ring ({size} bytes in /dev/shm): "
                           f"{exc.strerror or exc}") from None
        self._shm = shm
        buf = shm.buf
        assert buf is not None   # typeshed's Optional: None only after shm.close()
        step = 1 << 20
        for off in range(0, size, step):  # touch every page now, not in the loop
            n = min(step, size - off)
            buf[off:off + n] = bytes(n)
        self._buf = buf
        self._hdr = buf[:HEADER_BYTES].cast("Q")
        self._base = HEADER_BYTES
        params = dict(
            path=str(self.path), config_yaml=self._config_yaml, metadata=self._metadata,
            rate_hz=self.rate_hz, settings=dataclasses.asdict(self.settings), run_id=self.run_id,
            overwrite=self.overwrite, capacity=self._capacity, parent_pid=os.getpid(),
            cpu_affinity=self.cpu_affinity, linkage=self.linkage,
        )
        params["shm_name"] = shm.name
        # A fresh interpreter (exec, as multiprocessing's 'spawn' does, so safe in a
        # process with threads) that imports only this package, not the caller's
        # __main__; in its own session, so a Ctrl-C or a kill of the caller's
        # process group does not reach it: it finishes after the producer.
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([_PACKAGE_ROOT, *filter(None, [env.get("PYTHONPATH")])])
        try:
            proc = self._proc = subprocess.Popen(
                [sys.executable, "-c", "from fivebar_rt.log.logger import main; main()"],
                stdin=subprocess.PIPE, env=env, start_new_session=True, close_fds=True)
            assert proc.stdin is not None   # stdin=PIPE
            proc.stdin.write(pickle.dumps(params))
            proc.stdin.close()
        except OSError as exc:
            self._teardown(kill=True)
            raise LogError(f"{self.path}: cannot start the logger process ({exc})") from None
        deadline = time.monotonic() + self.start_timeout_s
        while self._hdr[STATE] == STARTING:
            if proc.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.002)
        state = self._hdr[STATE]
        if state != RUNNING:
            err = self._read_error() or (
                f"logger process did not start (exit code {proc.returncode})"
                if proc.poll() is not None else f"logger process not ready after {self.start_timeout_s} s")
            self._teardown(kill=True)
            raise LogError(err if err.startswith(str(self.path)) else f"{self.path}: {err}")
        self._cap = self._capacity
        atexit.register(_close_at_exit, weakref.ref(self))
        return self

    def __enter__(self):
        return self if self._shm is not None else self.start()

    def __exit__(self, *exc):
        self.close()

    # -- the hot path
    def write_cycle(self, values: Sequence, block: bool = False) -> bool:
        """Hand one record (values in CYCLE_FIELDS order) to the logger.
        Returns False if the ring was full and the record was dropped (counted).
        `block=True` (offline use only) waits for space instead of dropping."""
        w = self._w
        self._offered += 1
        # The logger's read index lives on a cache line the other core writes: read it only when the
        # last value seen says the ring is full (once per lap), not every cycle.
        if w - self._r >= self._cap and w - self._read_index() >= self._cap:
            if not block:
                return self._drop_cycle()
            self._wait_for_space(1)
        if self._unreported:
            if not self._report_drops(values):
                return self._drop_cycle()
            w = self._w
        try:
            self._pack(self._buf, self._base + (w % self._cap) * SLOT, CDR_TAG, *values)
        except OverflowError:   # a finite value beyond a float32 field's range (a diverging estimate)
            self._pack(self._buf, self._base + (w % self._cap) * SLOT, CDR_TAG, *saturated(values))
        w += 1
        self._w = w
        self._hdr[W] = w
        return True

    def event(self, cycle: int, t: float, kind: str, text: str, code: int = 0, block: bool = False) -> bool:
        """Log an event (state change, fault, EMCY, command). Text beyond 192
        UTF-8 bytes is truncated (marked in the file). Same thread as write_cycle."""
        w = self._w
        if w - self._r >= self._cap and w - self._read_index() >= self._cap:
            if not block:
                return self._drop()
            self._wait_for_space(1)
        EVT.pack_into(self._buf, self._base + (w % self._cap) * SLOT, *slot_event(cycle, t, kind, text, code))
        self._w = w + 1
        self._hdr[W] = w + 1
        return True

    def _read_index(self) -> int:
        self._r = self._hdr[R]
        return self._r

    def _drop(self) -> bool:
        if self._cap < 0:
            raise LogError(f"{self.path}: writer is {'closed' if self._closed else 'not started'}")
        self._dropped += 1
        self._unreported += 1
        self._hdr[DROPPED] = self._dropped
        return False

    def _drop_cycle(self) -> bool:
        self._cycles_dropped += 1
        return self._drop()

    def _report_drops(self, values) -> bool:
        """Before the first record after an overflow: one log_overflow event."""
        w = self._w
        if w + 2 - self._hdr[R] > self._cap:
            return False
        n = self._unreported
        text = f"{n} record(s) dropped: log ring full ({self._cap} slots); {self._dropped} dropped in total"
        EVT.pack_into(self._buf, self._base + (w % self._cap) * SLOT,
                       *slot_event(values[0], values[1], "log_overflow", text, n))
        self._w = w + 1
        self._hdr[W] = w + 1
        self._unreported = 0
        return True

    def _wait_for_space(self, n: int) -> None:
        proc = self._proc
        if self._cap < 0 or proc is None:   # _cap >= 0 only between start() and close(): proc is set then
            raise LogError(f"{self.path}: writer is {'closed' if self._closed else 'not started'}")
        while self._w + n - self._hdr[R] > self._cap:
            if self._hdr[STATE] != RUNNING or proc.poll() is not None:
                raise LogError(f"{self.path}: logger process stopped: {self._read_error() or 'no reason given'}")
            time.sleep(0.0005)

    # -- status
    @property
    def dropped(self) -> int:
        """Records (cycles and events) dropped because the ring was full."""
        return self._dropped

    @property
    def capacity(self) -> int:
        return self._capacity

    @property
    def pending(self) -> int:
        """Records in the ring not yet taken by the logger."""
        return 0 if self._shm is None else self._w - self._hdr[R]

    @property
    def paths(self) -> list[Path]:
        """Files of this run so far (more than one after rotation; without those log.keep_mb deleted)."""
        last = self._last_part()
        return [part_path(self.path, k) for k in range(last + 1) if k == last or part_path(self.path, k).exists()]

    def _last_part(self) -> int:
        return int(self._hdr[PART]) if self._shm is not None else self._part

    def healthy(self) -> bool:
        """True while the logger process runs (poll it at a low rate, not per cycle)."""
        proc = self._proc
        return (self._shm is not None and proc is not None and not self._closed and self._failure is None
                and self._hdr[STATE] == RUNNING and proc.poll() is None)

    def check(self) -> str | None:
        """None while the logger runs; the first call after it died or failed (disk full, file
        size limit, path gone) returns why, once. From then on every record counts as dropped.

        Non-blocking (a waitpid with WNOHANG and two header reads, a few µs): call it from the loop
        at a low cadence (the daemon: every 100 ms), never per cycle."""
        proc = self._proc
        if self._failure is not None or self._shm is None or proc is None or self._closed:
            return None
        code = proc.poll()
        if code is None and self._hdr[STATE] == RUNNING:
            return None
        reason = self._read_error()
        if not reason:
            if code is not None and code < 0:
                try:
                    how = f"killed by {signal.Signals(-code).name}"
                except ValueError:
                    how = f"killed by signal {-code}"
            else:
                how = f"exited with code {code}" if code is not None else "stopped writing"
            reason = f"{self.path}: logger process (pid {proc.pid}) {how}"
        self._failure = reason
        self._cap = 0   # the slow path of write_cycle/event: each record dropped and counted
        return reason

    @property
    def failure(self) -> str | None:
        """Why the logger stopped before the end of the run (after check() found it), or None."""
        return self._failure

    def counts(self) -> dict:
        """What was logged and lost so far, in cycle records. `on_disk`: cycles in chunks the logger
        handed to the OS (they survive its death); `lost`: once the logger failed, every cycle offered
        and not on disk (in the ring, in the chunk being built, dropped); before that, the dropped ones.
        After close() of a failed run, `in_file` is what reading the file back found."""
        live = self._shm is not None
        on_disk = int(self._hdr[DURABLE]) if live else self._on_disk
        failed = self._failure or self._error
        return {"cycles": self._offered, "written": int(self._hdr[WRITTEN]) if live else self._written,
                "on_disk": on_disk, "pending": self.pending, "dropped": self._dropped,
                "lost": self._offered - (self._in_file if self._in_file is not None else on_disk)
                if failed else self._cycles_dropped,
                "failed": failed, "in_file": self._in_file}

    def summary_text(self) -> str:
        """The `log:` line of the daemon's summary."""
        c = self.counts()
        text = f"{c['dropped']} records dropped"
        if c["failed"]:
            text = (f"FAILED: {c['failed']}; {c['cycles'] - c['lost']} of {c['cycles']} cycles in the file, "
                    f"{c['lost']} lost; " + text)
        return text

    @property
    def live_url(self) -> str | None:
        """ws://HOST:PORT of the live view the logger serves (log.live_port), None if it serves none."""
        port = int(self._hdr[LIVE_PORT]) if self._shm is not None else 0
        return f"ws://{self.settings.live_host}:{port}" if port else None

    @property
    def logger_pid(self) -> int | None:
        """Process id of the logger (None before start())."""
        return None if self._proc is None else self._proc.pid

    def _read_error(self) -> str:
        return read_error(self._buf, self._hdr)

    def close(self, timeout: float = 60.0) -> None:
        """Drain the ring, finalise the file, join the logger. Idempotent.
        Raises LogError if the logger failed or the file could not be finalised."""
        if self._closed:
            return
        self._closed = True
        self._cap = -1
        proc = self._proc
        if self._shm is None or proc is None:   # not started, or start() failed before the logger existed
            self._teardown()
            return
        self._hdr[CLOSED] = 1
        problem = None
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            problem = f"logger did not finish within {timeout} s; killed (file may need salvage)"
            proc.kill()
            proc.wait(5)
        state = self._hdr[STATE]
        if problem is None and state != FINISHED:
            err = self._read_error()
            problem = err or (f"logger process ended without finalising (exit code {proc.returncode}); "
                              "file needs salvage")
        self._error = problem = self._failure or problem
        self._on_disk, self._written = int(self._hdr[DURABLE]), int(self._hdr[WRITTEN])
        self._teardown()
        if problem:
            self._in_file = self._cycles_in_files()
            counted = "" if self._in_file is None else (
                f"; {self._in_file} of {self._offered} cycles in the file (read back), "
                f"{self._offered - self._in_file} lost")
            raise LogError((problem if problem.startswith(str(self.path)) else f"{self.path}: {problem}") + counted)

    def _cycles_in_files(self) -> int | None:
        """After a failure: the cycle records the run's files really hold (salvage read, off the loop)."""
        from .reader import read_log

        total = 0
        for path in self.paths:
            try:
                total += len(read_log(path, fields=("cycle",)))
            except LogError:   # nothing recoverable in this part
                pass
        return total

    def _teardown(self, kill: bool = False) -> None:
        if self._proc is not None and kill and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
        if self._shm is not None:
            self._part = int(self._hdr[PART])
            self._hdr.release()
            self._hdr = _dummy_header()
            self._buf = _NO_RING   # the ring's memoryview released: shm.close() needs no export left
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
        self._shm = None
        self._cap = -1


def _dummy_header():
    return memoryview(bytearray(HEADER_BYTES)).cast("Q")


_NO_RING = memoryview(b"")   # the ring's place before start() and after close()


def _close_at_exit(ref) -> None:
    writer = ref()
    if writer is not None:
        try:
            writer.close()
        except LogError:
            pass


_PACKAGE_ROOT = str(Path(__file__).resolve().parent.parent.parent)
