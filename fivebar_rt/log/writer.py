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
* The logger is a separate process (spawn context, so a daemon with threads is
  safe), SCHED_OTHER, ignoring SIGINT (a Ctrl-C to the process group must not
  cut the log short): it finishes when the producer closes the ring, when the
  producer dies (re-parenting noticed via getppid), or a few seconds after a
  SIGTERM of its own. Every path ends with a finalised file.
* `DirectLogWriter` has the same API and writes synchronously in the calling
  thread: for the offline simulator and tools (it never drops). `LogWriter`'s
  `write_cycle(values, block=True)` is the other offline option: it waits for
  ring space instead of dropping, so a faster-than-real-time run keeps the
  encoding on the other core.

The ring relies on x86-64 store ordering (TSO): a slot is written before the
index that publishes it, and the consumer reads the index before the slot.
"""
from __future__ import annotations

import atexit
import dataclasses
import datetime
import enum
import math
import os
import pickle
import signal
import socket
import struct
import subprocess
import sys
import time
import uuid
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

from ..config import ConfigError, checked, from_mapping, positive
from .record import (
    CDR_HEADER,
    CYCLE_SCHEMA,
    CYCLE_SCHEMA_NAME,
    CYCLE_SIZE,
    CYCLE_STRUCT,
    CYCLE_TOPIC,
    CYCLE_INDEX,
    CYCLE_OFFSETS,
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    FORMAT,
    encode_event,
)
from .scene import SCENE_SCHEMA, SCENE_SCHEMA_NAME, SCENE_TOPIC, linkage_points, scene_update


def _field_reader(*names: str) -> struct.Struct:
    """Unpacks the named float64 fields (in record order) from one CDR cycle record."""
    fmt, at = "<", 0
    for name in names:
        offset = CYCLE_OFFSETS[CYCLE_INDEX[name]]
        fmt += "x" * (offset - at) + "d"
        at = offset + 8
    return struct.Struct(fmt)


_SCENE_FIELDS = _field_reader("th2", "th5", "x_ref", "y_ref")


def _package_version() -> str:
    try:
        from .. import __version__  # absent if the editable install maps fivebar_rt as a namespace

        return __version__
    except ImportError:
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("fivebar_rt")
        except PackageNotFoundError:
            return "unknown"


__version__ = _package_version()


class LogError(Exception):
    """A log file or the logger could not do its job; the message names the file."""


# ------------------------------------------------------------------ settings

def _opt_positive(value) -> bool:
    return value is None or value > 0


@dataclass(frozen=True)
class LogSettings:
    """The `log:` section of a daemon config (all keys optional)."""

    flush_interval_s: float = checked(1.0, positive, "a positive interval (s)")
    rotate_mb: float | None = checked(None, _opt_positive, "a positive file size (MB, 1e6 bytes) or null")
    rotate_s: float | None = checked(None, _opt_positive, "a positive duration (s) or null")
    capacity: int = checked(16384, lambda v: 16 <= v <= 1 << 18, "16..262144 records (the ring: 256 B each, locked)")
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_kib: int = checked(1024, lambda v: 16 <= v <= 1 << 16, "16..65536 KiB (held in memory until written)")
    fsync: bool = False
    scene_hz: float = checked(20.0, lambda v: v >= 0, "a rate ≥ 0 (Hz) for /fivebar/scene; 0: no scene channel")

    @classmethod
    def from_mapping(cls, data: Mapping | None, source: str, key: str = "log") -> "LogSettings":
        return from_mapping(cls, {} if data is None else data, source, key)


def part_path(path: str | os.PathLike, part: int) -> Path:
    """File name of rotated part `part`: run.mcap, run.001.mcap, run.002.mcap, ..."""
    path = Path(path)
    if part == 0:
        return path
    suffix = path.suffix or ""
    stem = path.name[: len(path.name) - len(suffix)] if suffix else path.name
    return path.with_name(f"{stem}.{part:03d}{suffix}")


def plain(value: Any, key: str = "config"):
    """A resolved configuration (dataclasses, mapping proxies, tuples, enums,
    paths, numpy values) as plain YAML-safe data; other objects become their repr."""
    if value is None or isinstance(value, bool):
        return value
    for kind in (int, float, str):  # also their subclasses (np.float64, IntEnum...) as the base type
        if isinstance(value, kind) and not isinstance(value, enum.Enum):
            return kind(value)
    if isinstance(value, enum.Enum):
        return plain(value.value, key)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name), f"{key}.{f.name}") for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): plain(v, f"{key}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, (set, frozenset)):
        return [plain(v, f"{key}[]") for v in sorted(value, key=repr)]
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return plain(tolist(), key)
    # anything else (a callable, a handle): keep a readable trace rather than refuse to log
    return f"<{type(value).__name__}> {value!r}"


def config_yaml(config: Mapping | Any) -> bytes:
    import yaml

    return yaml.safe_dump(plain(config), sort_keys=False, allow_unicode=True).encode("utf-8")


# ---------------------------------------------------------------------- sink

class McapSink:
    """Encodes records into MCAP files: flushing, rotation, finalising.

    Used by the logger process and by `DirectLogWriter`; not thread-safe.
    `cycle()` takes the finished CDR bytes of one cycle record.
    """

    def __init__(self, path, *, config_yaml: bytes, metadata: Mapping[str, str], rate_hz: float,
                 settings: LogSettings, run_id: str, overwrite: bool = False, linkage=None):
        self.base = Path(path)
        # (Geometry, assembly sign): draw /fivebar/scene every `_scene_every` cycles from the records' angles
        self.linkage = linkage if settings.scene_hz > 0 else None
        self._scene_every = max(1, round(rate_hz / settings.scene_hz)) if self.linkage else 0
        self.settings = settings
        self.config_yaml = config_yaml
        self.user_metadata = {str(k): str(v) for k, v in metadata.items()}
        self.rate_hz = float(rate_hz)
        self.run_id = run_id
        self.overwrite = overwrite
        self.part = -1
        self.paths: list[Path] = []
        self.origin_ns: int | None = None  # Unix ns at t = 0 (estimated at the first record)
        self.cycles_total = 0
        self.events_total = 0
        self._writer = None
        self._file = None
        self._next_flush = 0.0
        self._dirty = False

    # -- files
    def open(self) -> None:
        if not self.base.parent.is_dir():
            raise LogError(f"{self.base}: directory {self.base.parent} does not exist")
        if not self.overwrite:
            for p in (self.base, part_path(self.base, 1)):
                if p.exists():
                    raise LogError(f"{p}: file exists; a log is never overwritten: choose another path or move the old run away")
        else:  # stale parts of an earlier run with the same name would look like ours
            k = 1
            while part_path(self.base, k).exists():
                part_path(self.base, k).unlink()
                k += 1
        self._open_part()

    def _open_part(self) -> None:
        from mcap.writer import CompressionType, Writer

        self.part += 1
        path = part_path(self.base, self.part)
        try:
            self._file = open(path, "wb" if self.overwrite or self.part > 0 else "xb")
        except OSError as exc:
            raise LogError(f"{path}: cannot create log file ({exc.strerror or exc})") from None
        self.paths.append(path)
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[self.settings.compression]
        w = Writer(self._file, chunk_size=self.settings.chunk_kib * 1024, compression=compression)
        w.start(profile="", library=f"fivebar_rt/{__version__}")
        sid = w.register_schema(CYCLE_SCHEMA_NAME, "ros2msg", CYCLE_SCHEMA.encode())
        self.cycle_channel = w.register_channel(CYCLE_TOPIC, "cdr", sid)
        sid = w.register_schema(EVENT_SCHEMA_NAME, "ros2msg", EVENT_SCHEMA.encode())
        self.event_channel = w.register_channel(EVENT_TOPIC, "cdr", sid)
        if self.linkage:
            sid = w.register_schema(SCENE_SCHEMA_NAME, "jsonschema", SCENE_SCHEMA)
            self.scene_channel = w.register_channel(SCENE_TOPIC, "json", sid)
            self._scenes = 0
        now = time.time_ns()
        meta = {
            "version": __version__,
            "host": socket.gethostname(),
            "start_time": datetime.datetime.fromtimestamp(now / 1e9, datetime.timezone.utc).isoformat(),
        }
        meta.update(self.user_metadata)
        meta.update({
            "format": FORMAT,
            "rate_hz": repr(self.rate_hz),
            "run_id": self.run_id,
            "part": str(self.part),
            "base_name": self.base.name,
            "start_time_unix_ns": str(now),
            "flush_interval_s": repr(self.settings.flush_interval_s),
            "compression": self.settings.compression,
        })
        w.add_metadata("fivebar_rt", meta)
        w.add_attachment(create_time=now, log_time=now, name="config.yaml",
                         media_type="application/yaml", data=self.config_yaml)
        self._writer = w
        self._file.flush()
        self._part_cycles = 0
        self._part_events = 0
        self._part_first = None  # (cycle, t)
        self._part_last = None
        self._part_opened = time.monotonic()
        self._next_flush = time.monotonic() + self.settings.flush_interval_s
        self._dirty = False
        self._rotate_due = False

    def _close_part(self, reason: str, dropped: int) -> None:
        w, self._writer = self._writer, None
        if w is None:
            return
        w.flush()
        first, last = self._part_first, self._part_last
        w.add_metadata("fivebar_rt.end", {
            "reason": reason,
            "cycles": str(self._part_cycles),
            "events": str(self._part_events),
            "first_cycle": "" if first is None else str(first[0]),
            "last_cycle": "" if last is None else str(last[0]),
            "t_first": "" if first is None else repr(first[1]),
            "t_last": "" if last is None else repr(last[1]),
            "dropped_total": str(dropped),
            "time_origin_unix_ns": "" if self.origin_ns is None else str(self.origin_ns),
            "end_time_unix_ns": str(time.time_ns()),
        })
        w.finish()
        self._sync()
        self._file.close()
        self._file = None

    def _sync(self) -> None:
        self._file.flush()
        if self.settings.fsync:
            os.fsync(self._file.fileno())

    # -- records
    def _log_time(self, t: float) -> int:
        finite = math.isfinite(t)
        if self.origin_ns is None:
            self.origin_ns = time.time_ns() - (int(round(t * 1e9)) if finite else 0)
        ns = self.origin_ns + int(round(t * 1e9)) if finite else self.origin_ns
        return max(ns, 0)

    def cycle(self, data: bytes, cycle: int, t: float, dropped: int = 0) -> None:
        limit = self.settings.rotate_mb
        if limit is not None and not (self._part_cycles & 255) and self._file.tell() >= limit * 1e6:
            self._rotate_due = True  # the file grows a chunk at a time: look every 256 records
        if self._part_first is not None and (
            self._rotate_due or (self.settings.rotate_s is not None
                                 and t - self._part_first[1] >= self.settings.rotate_s)
        ):
            self._close_part("rotated", dropped)
            self._open_part()
        ns = self._log_time(t)
        self._writer.add_message(self.cycle_channel, ns, data, ns, cycle & 0xFFFFFFFF)
        if self._scene_every and cycle % self._scene_every == 0:
            self._scene(data, ns)
        if self._part_first is None:
            self._part_first = (cycle, t)
        self._part_last = (cycle, t)
        self._part_cycles += 1
        self.cycles_total += 1
        self._dirty = True

    def _scene(self, data: bytes, ns: int) -> None:
        th2, th5, x_ref, y_ref = _SCENE_FIELDS.unpack_from(data, 0)
        points = linkage_points(*self.linkage, th2, th5)
        if points is not None:
            self._writer.add_message(self.scene_channel, ns, scene_update(ns, points, x_ref, y_ref), ns,
                                     self._scenes & 0xFFFFFFFF)
            self._scenes += 1

    def event(self, cycle: int, t: float, kind: str, text: str, code: int = 0) -> None:
        ns = self._log_time(t)
        self._writer.add_message(self.event_channel, ns, encode_event(cycle, t, kind, text, code), ns,
                                 self.events_total & 0xFFFFFFFF)
        self._part_events += 1
        self.events_total += 1
        self._dirty = True

    def maybe_flush(self, now: float) -> None:
        """Write the chunk in progress if the flush interval has passed; the
        size limit for rotation is checked here (the file grows by chunks)."""
        if now >= self._next_flush:
            self._next_flush = now + self.settings.flush_interval_s
            if self._dirty and self._writer is not None:
                self._writer.flush()
                self._sync()
                self._dirty = False
                limit = self.settings.rotate_mb
                if limit is not None and self._file.tell() >= limit * 1e6:
                    self._rotate_due = True

    def close(self, reason: str = "closed", dropped: int = 0) -> None:
        self._close_part(reason, dropped)


# ---------------------------------------------------------------- the ring

# Header: one cache line per writer. u64 slots (native, single 8-byte stores).
_W = 0            # write index, producer
_R = 8            # read index, consumer
_DROPPED = 16     # producer: records dropped so far
_CLOSED = 17      # producer: 1 once the last record is published
_STATE = 24       # consumer: _STARTING / _RUNNING / _FINISHED / _FAILED
_WRITTEN = 25     # consumer: cycle records written to the file
_PART = 26        # consumer: current part number
_ERRLEN = 27      # consumer: bytes of error text at _ERR_OFF
_ERR_OFF = 256
_ERR_MAX = 768
_HEADER_BYTES = 1024
_STARTING, _RUNNING, _FINISHED, _FAILED = 0, 1, 2, 3

SLOT = 256
_EVT_TAG = b"EVT1"
# event slot: tag, cycle, t, code, stored kind bytes, original text bytes, kind, text
_EVT = struct.Struct("<4s4xQdqHH28s192s")
_EVT_KIND_MAX = 28
_EVT_TEXT_MAX = 192
assert _EVT.size == SLOT and CYCLE_SIZE <= SLOT
_TAG = struct.Struct("<4s")
_CYC_T = struct.Struct("<Qd")
_CDR_TAG = CDR_HEADER

_TERM_GRACE_S = 3.0
_POLL_S = 0.004
_BATCH = 512


def _slot_event(cycle, t, kind, text, code):
    kb = str(kind).encode("utf-8", "replace")[:_EVT_KIND_MAX]
    tb = str(text).encode("utf-8", "replace")
    return (_EVT_TAG, int(cycle), float(t), int(code), len(kb), min(len(tb), 0xFFFF), kb, tb[:_EVT_TEXT_MAX])


def _checked_settings(owner: str, rate_hz, **settings) -> LogSettings:
    """Both writers' arguments, checked alike: ConfigError naming the writer and the argument."""
    if not (isinstance(rate_hz, (int, float)) and rate_hz > 0 and math.isfinite(rate_hz)):
        raise ConfigError(owner, "rate_hz", f"expected a positive rate (Hz), got {rate_hz!r}")
    return LogSettings.from_mapping(settings, owner, "")


class LogWriter:
    """Hands cycle records to a logger process through a shared-memory ring.

    Single producer: call `write_cycle` and `event` from the one real-time
    thread only. `capacity` is the ring size in records (256 bytes each).
    """

    def __init__(self, path, config: Mapping | Any, metadata: Mapping[str, str], rate_hz: float,
                 flush_interval_s: float = 1.0, rotate_mb: float | None = None,
                 rotate_s: float | None = None, capacity: int = 16384, *,
                 compression: str = "zstd", chunk_kib: int = 1024, fsync: bool = False,
                 scene_hz: float = 20.0, linkage=None, overwrite: bool = False, cpu_affinity=None,
                 start_timeout_s: float = 20.0):
        self.settings = _checked_settings("LogWriter", rate_hz, flush_interval_s=flush_interval_s,
                                          rotate_mb=rotate_mb, rotate_s=rotate_s, capacity=capacity,
                                          compression=compression, chunk_kib=chunk_kib, fsync=fsync,
                                          scene_hz=scene_hz)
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
        self._shm = None
        self._proc = None
        self._closed = False
        self._part = 0
        self._pack = CYCLE_STRUCT.pack_into
        self._error: str | None = None
        self._hdr = _dummy_header()  # so that write_cycle before start() reaches _drop()
        self._buf = None

    # -- lifecycle
    def start(self) -> "LogWriter":
        from multiprocessing import shared_memory

        if self._shm is not None or self._closed:
            raise LogError(f"{self.path}: writer already {'closed' if self._closed else 'started'}")
        if not self.path.parent.is_dir():
            raise LogError(f"{self.path}: directory {self.path.parent} does not exist")
        if not self.overwrite and self.path.exists():
            raise LogError(f"{self.path}: file exists; a log is never overwritten: choose another path or move the old run away")
        size = _HEADER_BYTES + self._capacity * SLOT
        shm = shared_memory.SharedMemory(create=True, size=size)
        self._shm = shm
        buf = shm.buf
        step = 1 << 20
        for off in range(0, size, step):  # touch every page now, not in the loop
            n = min(step, size - off)
            buf[off:off + n] = bytes(n)
        self._buf = buf
        self._hdr = buf[:_HEADER_BYTES].cast("Q")
        self._base = _HEADER_BYTES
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
            self._proc = subprocess.Popen(
                [sys.executable, "-c", "from fivebar_rt.log.writer import _logger_entry; _logger_entry()"],
                stdin=subprocess.PIPE, env=env, start_new_session=True, close_fds=True)
            self._proc.stdin.write(pickle.dumps(params))
            self._proc.stdin.close()
        except OSError as exc:
            self._teardown(kill=True)
            raise LogError(f"{self.path}: cannot start the logger process ({exc})") from None
        deadline = time.monotonic() + self.start_timeout_s
        while self._hdr[_STATE] == _STARTING:
            if self._proc.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.002)
        state = self._hdr[_STATE]
        if state != _RUNNING:
            err = self._read_error() or (
                f"logger process did not start (exit code {self._proc.returncode})"
                if self._proc.poll() is not None else f"logger process not ready after {self.start_timeout_s} s")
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
        # The logger's read index lives on a cache line the other core writes: read it only when the
        # last value seen says the ring is full (once per lap), not every cycle.
        if w - self._r >= self._cap and w - self._read_index() >= self._cap:
            if not block:
                return self._drop()
            self._wait_for_space(1)
        if self._unreported:
            if not self._report_drops(values):
                return self._drop()
            w = self._w
        self._pack(self._buf, self._base + (w % self._cap) * SLOT, _CDR_TAG, *values)
        w += 1
        self._w = w
        self._hdr[_W] = w
        return True

    def event(self, cycle: int, t: float, kind: str, text: str, code: int = 0, block: bool = False) -> bool:
        """Log an event (state change, fault, EMCY, command). Text beyond 192
        UTF-8 bytes is truncated (marked in the file). Same thread as write_cycle."""
        w = self._w
        if w - self._r >= self._cap and w - self._read_index() >= self._cap:
            if not block:
                return self._drop()
            self._wait_for_space(1)
        _EVT.pack_into(self._buf, self._base + (w % self._cap) * SLOT, *_slot_event(cycle, t, kind, text, code))
        self._w = w + 1
        self._hdr[_W] = w + 1
        return True

    def _read_index(self) -> int:
        self._r = self._hdr[_R]
        return self._r

    def _drop(self) -> bool:
        if self._cap < 0:
            raise LogError(f"{self.path}: writer is {'closed' if self._closed else 'not started'}")
        self._dropped += 1
        self._unreported += 1
        self._hdr[_DROPPED] = self._dropped
        return False

    def _report_drops(self, values) -> bool:
        """Before the first record after an overflow: one log_overflow event."""
        w = self._w
        if w + 2 - self._hdr[_R] > self._cap:
            return False
        n = self._unreported
        text = f"{n} record(s) dropped: log ring full ({self._cap} slots); {self._dropped} dropped in total"
        _EVT.pack_into(self._buf, self._base + (w % self._cap) * SLOT,
                       *_slot_event(values[0], values[1], "log_overflow", text, n))
        self._w = w + 1
        self._hdr[_W] = w + 1
        self._unreported = 0
        return True

    def _wait_for_space(self, n: int) -> None:
        if self._cap < 0:
            raise LogError(f"{self.path}: writer is {'closed' if self._closed else 'not started'}")
        while self._w + n - self._hdr[_R] > self._cap:
            if self._hdr[_STATE] != _RUNNING or self._proc.poll() is not None:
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
        return 0 if self._shm is None else self._w - self._hdr[_R]

    @property
    def paths(self) -> list[Path]:
        """Files of this run so far (more than one after rotation)."""
        return [part_path(self.path, k) for k in range(self._last_part() + 1)]

    def _last_part(self) -> int:
        return int(self._hdr[_PART]) if self._shm is not None else self._part

    def healthy(self) -> bool:
        """True while the logger process runs (poll it at a low rate, not per cycle)."""
        return (self._shm is not None and not self._closed and self._hdr[_STATE] == _RUNNING
                and self._proc.poll() is None)

    @property
    def logger_pid(self) -> int | None:
        """Process id of the logger (None before start())."""
        return None if self._proc is None else self._proc.pid

    def _read_error(self) -> str:
        n = int(self._hdr[_ERRLEN])
        return bytes(self._buf[_ERR_OFF:_ERR_OFF + min(n, _ERR_MAX)]).decode("utf-8", "replace") if n else ""

    def close(self, timeout: float = 60.0) -> None:
        """Drain the ring, finalise the file, join the logger. Idempotent.
        Raises LogError if the logger failed or the file could not be finalised."""
        if self._closed:
            return
        self._closed = True
        self._cap = -1
        if self._shm is None:
            return
        self._hdr[_CLOSED] = 1
        proc = self._proc
        problem = None
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            problem = f"logger did not finish within {timeout} s; killed (file may need salvage)"
            proc.kill()
            proc.wait(5)
        state = self._hdr[_STATE]
        if problem is None and state != _FINISHED:
            err = self._read_error()
            problem = err or (f"logger process ended without finalising (exit code {proc.returncode}); "
                              "file needs salvage")
        self._error = problem
        self._teardown()
        if problem:
            raise LogError(problem if problem.startswith(str(self.path)) else f"{self.path}: {problem}")

    def _teardown(self, kill: bool = False) -> None:
        if self._proc is not None and kill and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
        if self._shm is not None:
            self._part = int(self._hdr[_PART])
            self._hdr.release()
            self._hdr = _dummy_header()
            self._buf = None
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
        self._shm = None
        self._cap = -1


def _dummy_header():
    return memoryview(bytearray(_HEADER_BYTES)).cast("Q")


def _close_at_exit(ref) -> None:
    writer = ref()
    if writer is not None:
        try:
            writer.close()
        except LogError:
            pass


# ------------------------------------------------------- the logger process

_PACKAGE_ROOT = str(Path(__file__).resolve().parent.parent.parent)


def _logger_entry() -> None:
    """Entry point of the logger process: parameters arrive pickled on stdin."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    term = []
    signal.signal(signal.SIGTERM, lambda *_: term.append(time.monotonic()))
    params = pickle.load(sys.stdin.buffer)
    # Map the producer's segment directly: multiprocessing.shared_memory would
    # start a resource tracker here that unlinks the segment when we exit; the
    # producer owns it (and the producer's tracker removes it if it is killed).
    import _posixshmem
    import mmap

    fd = _posixshmem.shm_open("/" + params["shm_name"].lstrip("/"), os.O_RDWR, mode=0o600)
    try:
        region = mmap.mmap(fd, os.fstat(fd).st_size)
    finally:
        os.close(fd)
    buf = memoryview(region)
    hdr = buf[:_HEADER_BYTES].cast("Q")
    try:
        _run_logger(buf, hdr, params, term)
    finally:
        hdr.release()
        buf.release()
        region.close()


def _set_error(buf, hdr, text: str) -> None:
    raw = text.encode("utf-8", "replace")[:_ERR_MAX]
    buf[_ERR_OFF:_ERR_OFF + len(raw)] = raw
    hdr[_ERRLEN] = len(raw)


def _run_logger(buf, hdr, params: dict, term: list) -> None:
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if params["cpu_affinity"]:
            os.sched_setaffinity(0, params["cpu_affinity"])
    except OSError:
        pass
    settings = LogSettings(**params["settings"])
    sink = McapSink(params["path"], config_yaml=params["config_yaml"], metadata=params["metadata"],
                    rate_hz=params["rate_hz"], settings=settings, run_id=params["run_id"],
                    overwrite=params["overwrite"], linkage=params["linkage"])
    try:
        sink.open()
    except (LogError, OSError) as exc:
        _set_error(buf, hdr, str(exc))
        hdr[_STATE] = _FAILED
        return
    hdr[_STATE] = _RUNNING
    cap = params["capacity"]
    parent = params["parent_pid"]
    base = _HEADER_BYTES
    unpack_tag = _TAG.unpack_from
    unpack_ct = _CYC_T.unpack_from
    unpack_evt = _EVT.unpack_from
    r = hdr[_R]
    reason = "closed"
    stop_at = None  # once the end is decided: the last index to write
    try:
        while True:
            w = hdr[_W] if stop_at is None else stop_at
            if w > r:
                end = min(w, r + _BATCH)
                while r < end:
                    off = base + (r % cap) * SLOT
                    tag = unpack_tag(buf, off)[0]
                    if tag == _CDR_TAG:
                        cycle, t = unpack_ct(buf, off + 4)
                        sink.cycle(bytes(buf[off:off + CYCLE_SIZE]), cycle, t, hdr[_DROPPED])
                    elif tag == _EVT_TAG:
                        _, cycle, t, code, nk, nt, kb, tb = unpack_evt(buf, off)
                        text = tb[:min(nt, _EVT_TEXT_MAX)].decode("utf-8", "ignore")
                        if nt > _EVT_TEXT_MAX:
                            text += f" ...[truncated, {nt} bytes]"
                        sink.event(cycle, t, kb[:nk].decode("utf-8", "ignore"), text, code)
                    else:
                        sink.event(0, float("nan"), "log_error", f"corrupt ring slot {r} (tag {tag!r})", 0)
                    r += 1
                hdr[_R] = r
                hdr[_WRITTEN] = sink.cycles_total
                if sink.part != hdr[_PART]:
                    hdr[_PART] = sink.part
                now = time.monotonic()
                sink.maybe_flush(now)  # also under a standing backlog
                if w > r:
                    continue
            if stop_at is not None:
                break  # everything up to stop_at is written
            now = time.monotonic()
            sink.maybe_flush(now)
            # The producer publishes its last index before the flag, and a dead
            # producer writes no more: in each case hdr[_W] read now is final.
            # After a SIGTERM the producer may still be writing: stop there anyway.
            if hdr[_CLOSED]:
                reason, stop_at = "closed", hdr[_W]
            elif os.getppid() != parent:
                reason, stop_at = "producer died", hdr[_W]
            elif term and now - term[0] >= _TERM_GRACE_S:
                reason, stop_at = "SIGTERM", hdr[_W]
            else:
                time.sleep(_POLL_S)
        sink.close(reason, int(hdr[_DROPPED]))
    except BaseException as exc:  # disk full, ...: report, leave a salvageable file
        _set_error(buf, hdr, f"{sink.paths[-1] if sink.paths else params['path']}: logger failed: "
                             f"{type(exc).__name__}: {exc}")
        hdr[_STATE] = _FAILED
        try:
            sink.close(f"error: {type(exc).__name__}", int(hdr[_DROPPED]))
        except BaseException:
            pass
        return
    hdr[_WRITTEN] = sink.cycles_total
    hdr[_PART] = sink.part
    hdr[_STATE] = _FINISHED


# ---------------------------------------------------------- direct (offline)

class DirectLogWriter:
    """Same API as LogWriter, writing synchronously in the calling thread.

    For the offline simulator and tools: never drops, no process, deterministic.
    Never use it in the real-time loop (chunk compression stalls for ms).
    """

    def __init__(self, path, config: Mapping | Any, metadata: Mapping[str, str], rate_hz: float,
                 flush_interval_s: float = 1.0, rotate_mb: float | None = None,
                 rotate_s: float | None = None, capacity: int = 16384, *,
                 compression: str = "zstd", chunk_kib: int = 1024, fsync: bool = False,
                 scene_hz: float = 20.0, linkage=None, overwrite: bool = False, **_ignored):
        self.settings = _checked_settings("DirectLogWriter", rate_hz, flush_interval_s=flush_interval_s,
                                          rotate_mb=rotate_mb, rotate_s=rotate_s, capacity=capacity,
                                          compression=compression, chunk_kib=chunk_kib, fsync=fsync,
                                          scene_hz=scene_hz)
        self.path = Path(path)
        self.rate_hz = float(rate_hz)
        self.run_id = uuid.uuid4().hex
        self._sink = McapSink(path, config_yaml=config_yaml(config),
                              metadata={str(k): str(v) for k, v in dict(metadata or {}).items()},
                              rate_hz=rate_hz, settings=self.settings, run_id=self.run_id,
                              overwrite=overwrite, linkage=linkage)
        self._started = False
        self._closed = False
        self._pack = CYCLE_STRUCT.pack

    def start(self) -> "DirectLogWriter":
        if self._started:
            raise LogError(f"{self.path}: writer already started")
        self._sink.open()
        self._started = True
        return self

    def __enter__(self):
        return self if self._started else self.start()

    def __exit__(self, *exc):
        self.close()

    def _check(self) -> None:
        if not self._started or self._closed:
            raise LogError(f"{self.path}: writer is {'closed' if self._closed else 'not started'}")

    def write_cycle(self, values: Sequence, block: bool = True) -> bool:
        self._check()
        self._sink.cycle(self._pack(CDR_HEADER, *values), int(values[0]), float(values[1]))
        self._sink.maybe_flush(time.monotonic())
        return True

    def event(self, cycle: int, t: float, kind: str, text: str, code: int = 0, block: bool = True) -> bool:
        self._check()
        self._sink.event(int(cycle), float(t), str(kind), str(text), int(code))
        return True

    @property
    def dropped(self) -> int:
        return 0

    @property
    def paths(self) -> list[Path]:
        return list(self._sink.paths) or [self.path]

    def healthy(self) -> bool:
        return self._started and not self._closed

    def close(self) -> None:
        if self._closed or not self._started:
            self._closed = True
            return
        self._closed = True
        self._sink.close("closed", 0)
