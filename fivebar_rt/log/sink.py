"""The MCAP sink: encodes finished records into MCAP files (flushing, rotation,
finalising), and the `log:` settings both writers share.

Used by the logger process (logger.py) and by `DirectLogWriter` (direct.py).
"""
from __future__ import annotations

import dataclasses
import datetime
import enum
import math
import os
import socket
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Literal

from ..config import ConfigError, Invalid, Range, checked, from_mapping, positive
from .record import (
    CYCLE_FIELDS,
    CYCLE_INDEX,
    CYCLE_OFFSETS,
    CYCLE_SCHEMA,
    CYCLE_SCHEMA_NAME,
    CYCLE_TOPIC,
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    EVENT_TOPIC,
    FORMAT,
    PRIMITIVES,
    encode_event,
)
from .scene import SCENE_SCHEMA, SCENE_SCHEMA_NAME, SCENE_TOPIC, linkage_points, scene_update

if TYPE_CHECKING:   # annotations only: mcap is imported when a part opens, the live view in the logger process
    from mcap.writer import Writer

    from ..model.kinematics import Geometry
    from .live import LiveView


def _field_reader(*names: str) -> struct.Struct:
    """Unpacks the named fields (in record order) from one CDR cycle record."""
    fmt, at = "<", 0
    for name in names:
        offset = CYCLE_OFFSETS[CYCLE_INDEX[name]]
        code, size = PRIMITIVES[CYCLE_FIELDS[CYCLE_INDEX[name]][1]]
        fmt += "x" * (offset - at) + code
        at = offset + size
    return struct.Struct(fmt)


_SCENE_FIELDS = _field_reader("th2", "th5", "x_ref", "y_ref")


_MESSAGE_OVERHEAD = 31  # an MCAP message record around its data: opcode, length, channel, sequence, 2 times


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
    # Past this total, the oldest finished parts of the run are deleted at each rotation (an `info` event each).
    keep_mb: float | None = checked(None, Range(1.0, 1e9, "MB", nullable=True),
                                    "the disk the run's finished parts may use (MB, 1e6 bytes)")
    capacity: int = checked(16384, lambda v: 16 <= v <= 1 << 18, "16..262144 records (the ring: 256 B each, locked)")
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_kib: int = checked(1024, lambda v: 16 <= v <= 1 << 16, "16..65536 KiB (held in memory until written)")
    fsync: bool = False
    scene_hz: float = checked(20.0, lambda v: v >= 0, "a rate ≥ 0 (Hz) for /fivebar/scene; 0: no scene channel")
    # The live view (log/live.py): Foxglove connects to ws://live_host:live_port while the daemon runs.
    live_port: int | None = checked(None, Range(0, 65535, nullable=True), "a TCP port (0: any free one)")
    live_host: str = "127.0.0.1"          # loopback unless configured otherwise: the view has no authentication
    live_hz: float = checked(50.0, Range(0.0, 1000.0, "Hz", low_open=True), "a rate of /fivebar/cycle messages")

    def __post_init__(self):
        if self.keep_mb is not None:
            if self.rotate_mb is None and self.rotate_s is None:
                raise Invalid("keep_mb", "needs rotate_mb or rotate_s: only finished parts are deleted")
            if self.rotate_mb is not None and self.keep_mb < self.rotate_mb:
                raise Invalid("keep_mb", f"at least rotate_mb ({self.rotate_mb:g} MB): else every part "
                                         f"would be deleted as soon as it is finished, got {self.keep_mb:g}")

    @classmethod
    def from_mapping(cls, data: Mapping | None, source: str, key: str = "log") -> LogSettings:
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


def checked_settings(owner: str, rate_hz, **settings) -> LogSettings:
    """Both writers' arguments, checked alike: ConfigError naming the writer and the argument."""
    if not (isinstance(rate_hz, (int, float)) and rate_hz > 0 and math.isfinite(rate_hz)):
        raise ConfigError(owner, "rate_hz", f"expected a positive rate (Hz), got {rate_hz!r}")
    return LogSettings.from_mapping(settings, owner, "")



# ---------------------------------------------------------------------- sink

class McapSink:
    """Encodes records into MCAP files: flushing, rotation, finalising.

    Used by the logger process and by `DirectLogWriter`; not thread-safe.
    `cycle()` takes the finished CDR bytes of one cycle record.
    """

    def __init__(self, path, *, config_yaml: bytes, metadata: Mapping[str, str], rate_hz: float,
                 settings: LogSettings, run_id: str, overwrite: bool = False,
                 linkage: tuple[Geometry, int] | None = None):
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
        self.origin_ns: int | None = None  # Unix ns at t = 0 (estimated at the first record with a finite t)
        self._clock_ns: int | None = None  # Unix ns at cycle 0 (estimated at the first record)
        self.cycles_total = 0
        self.events_total = 0
        self.durable_cycles = 0  # cycles in chunks handed to the OS: what a kill of this process leaves
        self._writer: Writer | None = None
        self._file: BinaryIO | None = None
        self._next_flush = 0.0
        self._dirty = False
        self.live: LiveView | None = None   # attached by the logger process (log.live_port): gets every message too
        self.deleted: list[Path] = []   # finished parts removed under log.keep_mb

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

    def _not_open(self) -> LogError:
        return LogError(f"{part_path(self.base, max(self.part, 0))}: no log part is open "
                        "(not opened yet, closed, or a rotation failed)")

    def _open_part(self) -> tuple[Writer, BinaryIO]:
        """Start the next part: its writer and file (self._writer, self._file)."""
        from mcap.writer import CompressionType, Writer

        self.part += 1
        path = part_path(self.base, self.part)
        try:
            f = self._file = open(path, "wb" if self.overwrite or self.part > 0 else "xb")
        except OSError as exc:
            raise LogError(f"{path}: cannot create log file ({exc.strerror or exc})") from None
        self.paths.append(path)
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[self.settings.compression]
        # Chunks are cut here (_add), not by the mcap writer, so the sink knows which cycles are on disk.
        w = Writer(f, chunk_size=1 << 62, compression=compression)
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
            "start_time": datetime.datetime.fromtimestamp(now / 1e9, datetime.UTC).isoformat(),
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
        f.flush()
        self._part_cycles = 0
        self._part_events = 0
        self._part_first: tuple[int, float] | None = None  # (cycle, t)
        self._part_t0: float | None = None
        self._part_last: tuple[int, float] | None = None
        self._part_opened = time.monotonic()
        self._next_flush = time.monotonic() + self.settings.flush_interval_s
        self._dirty = False
        self._chunk_bytes = 0
        self._rotate_due = False
        return w, f

    def _close_part(self, reason: str, dropped: int) -> None:
        w, self._writer = self._writer, None
        f = self._file
        if w is None or f is None:   # f is set whenever w is: open() and a rotation set both
            return
        w.flush()
        self.durable_cycles = self.cycles_total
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
        self._sync(f)
        f.close()
        self._file = None

    def _sync(self, f: BinaryIO) -> None:
        f.flush()
        if self.settings.fsync:
            os.fsync(f.fileno())

    # -- records
    def _log_time(self, t: float, cycle: int) -> int:
        """Unix ns of a record. The daemon's cycles before the approach (t = NaN: no path time yet)
        are placed by their cycle number on the clock of the first record; t = 0 is fixed at the
        first record with a finite t, on that same clock, so log times never go backwards."""
        period_ns = 1e9 / self.rate_hz
        if self._clock_ns is None:   # Unix ns of cycle 0, estimated once
            self._clock_ns = time.time_ns() - int(round(cycle * period_ns))
        if math.isfinite(t):
            if self.origin_ns is None:
                self.origin_ns = self._clock_ns + int(round(cycle * period_ns - t * 1e9))
            ns = self.origin_ns + int(round(t * 1e9))
        else:
            ns = self._clock_ns + int(round(cycle * period_ns))
        return max(ns, 0)

    def cycle(self, data: bytes, cycle: int, t: float, dropped: int = 0) -> None:
        w, f = self._writer, self._file
        if w is None or f is None:
            raise self._not_open()
        limit = self.settings.rotate_mb
        if limit is not None and not (self._part_cycles & 255) and f.tell() >= limit * 1e6:
            self._rotate_due = True  # the file grows a chunk at a time: look every 256 records
        if self._part_first is not None and (
            self._rotate_due or (self.settings.rotate_s is not None and self._part_t0 is not None
                                 and t - self._part_t0 >= self.settings.rotate_s)
        ):
            self._close_part("rotated", dropped)
            w, f = self._open_part()
            if self.settings.keep_mb is not None:
                self._trim(cycle, t, self.settings.keep_mb, f)
        ns = self._log_time(t, cycle)
        w.add_message(self.cycle_channel, ns, data, ns, cycle & 0xFFFFFFFF)
        self._chunk_bytes += _MESSAGE_OVERHEAD + len(data)
        if self.live is not None:
            self.live.cycle(data, cycle, ns)
        if self.linkage is not None and cycle % self._scene_every == 0:   # _scene_every > 0 with a linkage
            self._scene(w, self.linkage, data, ns)
        if self._part_first is None:
            self._part_first = (cycle, t)
        if self._part_t0 is None and math.isfinite(t):
            self._part_t0 = t   # rotation by duration counts from the part's first finite t
        self._part_last = (cycle, t)
        self._part_cycles += 1
        self.cycles_total += 1
        self._dirty = True
        if self._chunk_bytes > self.settings.chunk_kib * 1024:
            self._flush_chunk(w)

    def _trim(self, cycle: int, t: float, keep_mb: float, f: BinaryIO) -> None:
        """Delete the oldest finished parts of this run while all its parts use more than keep_mb;
        the part being written (just opened) is never deleted. Each deletion is an `info` event in it."""
        limit = keep_mb * 1e6
        finished = [p for p in self.paths[:-1] if p not in self.deleted]
        sizes = {}
        for p in finished:
            try:
                sizes[p] = p.stat().st_size
            except FileNotFoundError:   # removed by someone else: it no longer uses the disk
                self.deleted.append(p)
        total = sum(sizes.values()) + f.tell()
        for p in finished:
            if total <= limit:
                break
            if p not in sizes:
                continue
            try:
                p.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:   # not ours to delete after all: say so, keep logging
                self.event(cycle, t, "info", f"{p}: not deleted under log.keep_mb ({exc.strerror or exc})", 0)
                continue
            total -= sizes[p]
            self.deleted.append(p)
            self.event(cycle, t, "info", f"{p}: deleted, {sizes[p]} bytes (log.keep_mb = {keep_mb:g} MB:"
                       f" the run's parts use {total} bytes now)", sizes[p])

    def _flush_chunk(self, w: Writer) -> None:
        """Write the chunk in progress and hand it to the OS: from here on its cycles survive a kill."""
        w.flush()
        self.durable_cycles = self.cycles_total
        self._chunk_bytes = 0

    def _scene(self, w: Writer, linkage: tuple[Geometry, int], data: bytes, ns: int) -> None:
        th2, th5, x_ref, y_ref = _SCENE_FIELDS.unpack_from(data, 0)
        points = linkage_points(*linkage, th2, th5)
        if points is not None:
            scene = scene_update(ns, points, x_ref, y_ref)
            w.add_message(self.scene_channel, ns, scene, ns, self._scenes & 0xFFFFFFFF)
            self._chunk_bytes += _MESSAGE_OVERHEAD + len(scene)
            if self.live is not None:
                self.live.scene(scene, ns)
            self._scenes += 1

    def event(self, cycle: int, t: float, kind: str, text: str, code: int = 0) -> None:
        w = self._writer
        if w is None:
            raise self._not_open()
        ns = self._log_time(t, cycle)
        data = encode_event(cycle, t, kind, text, code)
        w.add_message(self.event_channel, ns, data, ns, self.events_total & 0xFFFFFFFF)
        if self.live is not None:
            self.live.event(data, ns)
        self._part_events += 1
        self.events_total += 1
        self._dirty = True
        self._chunk_bytes += _MESSAGE_OVERHEAD + len(data)
        if self._chunk_bytes > self.settings.chunk_kib * 1024:
            self._flush_chunk(w)

    def maybe_flush(self, now: float) -> None:
        """Write the chunk in progress if the flush interval has passed; the
        size limit for rotation is checked here (the file grows by chunks)."""
        if now >= self._next_flush:
            self._next_flush = now + self.settings.flush_interval_s
            w, f = self._writer, self._file
            if self._dirty and w is not None and f is not None:
                self._flush_chunk(w)
                self._sync(f)
                self._dirty = False
                limit = self.settings.rotate_mb
                if limit is not None and f.tell() >= limit * 1e6:
                    self._rotate_due = True

    def close(self, reason: str = "closed", dropped: int = 0) -> None:
        if self.live is not None:   # first: clients see the run end; the file is finalised below
            self.live.close()
            self.live = None
        self._close_part(reason, dropped)
