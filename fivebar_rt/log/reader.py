"""Reading logs, including files that were never finalised.

The reader walks the file's records from the start (it needs neither the
summary section nor the indexes), so a file whose writer was killed reads the
same way as a finalised one: every complete chunk whose CRC checks is
recovered, the rest is reported. After corrupt bytes it resynchronises on the
next valid chunk. It never lets an exception from the mcap format out: a file
that cannot be read at all raises one `LogError` naming the file and the
problem.

    log = read_log("run.mcap")
    log["th2"], log.t, log.cycles        # numpy arrays (structured: log.cycles)
    log.events, log.config, log.metadata, log.attachments
    print(log.salvage)                  # "complete: 60000 cycles, t = 0 .. 59.999 s"
"""
from __future__ import annotations

import glob
import mmap
import os
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .record import (
    CYCLE_FIELDS,
    CYCLE_TOPIC,
    EVENT_TOPIC,
    cdr_layout,
    decode_event,
    numpy_dtype,
    parse_ros2msg,
)
from .sink import LogError, part_path

MAGIC = b"\x89MCAP0\r\n"
_OPS = {1: "header", 2: "footer", 3: "schema", 4: "channel", 5: "message", 6: "chunk",
        7: "message index", 8: "chunk index", 9: "attachment", 10: "attachment index",
        11: "statistics", 12: "metadata", 13: "metadata index", 14: "summary offset", 15: "data end"}
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_CHUNK = struct.Struct("<QQQI")
_RUN = 512   # at most this many cycle records compared per numpy call (a chunk holds thousands)
_MSG = struct.Struct("<HIQQ")
_MSG_HEAD = 9 + _MSG.size  # opcode + length + message fields before the data


class Event(NamedTuple):
    cycle: int
    t: float
    kind: str
    text: str
    code: int


def _size(n: int) -> str:
    if n < 10_000:
        return f"{n} B"
    if n < 10_000_000:
        return f"{n / 1e3:.1f} kB"
    return f"{n / 1e6:.1f} MB"


@dataclass
class SalvageReport:
    """What reading found. `ok` is True for a finalised file with no problems."""

    path: str
    finalised: bool = False
    cycles: int = 0
    events: int = 0
    t_first: float | None = None
    t_last: float | None = None
    chunks: int = 0
    bad_chunks: int = 0
    discarded_bytes: int = 0
    file_bytes: int = 0
    cycle_gaps: int = 0
    missing_cycles: int = 0
    dropped: int | None = None  # from the writer's end record, when present
    end_reason: str | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.finalised and not self.problems

    @property
    def text(self) -> str:
        span = "" if self.t_last is None else f" up to t={self.t_last:.3f} s"
        if self.ok and self.end_reason not in (None, "closed", "rotated"):   # the logger closed it: the run was cut short
            head = f"complete file, run cut short ({self.end_reason}): {self.cycles} cycles{span}"
        elif self.ok:
            head = f"complete: {self.cycles} cycles{span}"
        elif self.finalised:
            head = f"finalised but damaged: recovered {self.cycles} cycles{span}"
        else:
            head = f"file not finalised: recovered {self.cycles} cycles{span}"
        parts = [head]
        if self.events:
            parts.append(f"{self.events} events")
        if self.dropped:
            parts.append(f"writer dropped {self.dropped} records (ring full)")
        if self.cycle_gaps:
            parts.append(f"{self.cycle_gaps} gaps in cycle ({self.missing_cycles} cycles missing)")
        parts.extend(self.problems)
        return "; ".join(parts)

    def __str__(self) -> str:
        return f"{self.path}: {self.text}"


@dataclass
class Log:
    """One log (one file, or the parts of a rotated run joined)."""

    paths: list[str]
    cycles: np.ndarray  # structured (packed), one row per cycle record, fields as in the file's schema
    events: list[Event]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    salvage: SalvageReport
    reports: list[SalvageReport] = field(default_factory=list)  # one per part

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.cycles.dtype.names or ())

    def __getitem__(self, name: str) -> np.ndarray:
        return self.cycles[name]

    def __len__(self) -> int:
        return len(self.cycles)

    def __getattr__(self, name: str):
        cycles = self.__dict__.get("cycles")
        if cycles is not None and cycles.dtype.names and name in cycles.dtype.names:
            return cycles[name]
        raise AttributeError(name)

    @property
    def config(self) -> Any:
        """The resolved configuration (config.yaml attachment) as plain data, or None."""
        raw = self.attachments.get("config.yaml")
        if raw is None:
            return None
        import yaml

        try:
            return yaml.safe_load(raw.decode("utf-8"))
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise LogError(f"{self.paths[0]}: config.yaml attachment is not valid YAML ({exc})") from None

    @property
    def rate_hz(self) -> float | None:
        value = self.metadata.get("fivebar_rt", {}).get("rate_hz")
        try:
            return float(value) if value is not None else None
        except ValueError:
            return None


class _Bad(Exception):
    """A malformed record (internal)."""


def _string(buf, pos: int, end: int) -> tuple[str, int]:
    if pos + 4 > end:
        raise _Bad("string length beyond record")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end:
        raise _Bad("string beyond record")
    return bytes(buf[pos:pos + n]).decode("utf-8", "replace"), pos + n


def _bytes32(buf, pos: int, end: int) -> tuple[bytes, int]:
    if pos + 4 > end:
        raise _Bad("byte array length beyond record")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end:
        raise _Bad("byte array beyond record")
    return bytes(buf[pos:pos + n]), pos + n


class LogReader:
    """Reads one MCAP file written by this package (or any MCAP with the same
    channels). `read()` returns a `Log`; `strict=True` turns any problem
    (not finalised, damaged chunk) into a LogError."""

    def __init__(self, path: str | os.PathLike, *, fields: Sequence[str] | None = None, strict: bool = False):
        self.path = Path(path)
        self.fields = None if fields is None else tuple(fields)
        self.strict = strict

    # -- public
    def read(self) -> Log:
        path = self.path
        try:
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size == 0:
                    raise LogError(f"{path}: empty file (0 bytes): not an MCAP log")
                data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except LogError:
            raise
        except OSError as exc:
            raise LogError(f"{path}: cannot read ({exc.strerror or exc})") from None
        try:
            return self._read(data, size)
        except LogError:
            raise
        except (MemoryError, RecursionError):
            raise
        except Exception as exc:  # a bug or a case not foreseen: still one line
            raise LogError(f"{path}: unreadable log ({type(exc).__name__}: {exc})") from None
        finally:
            try:
                data.close()
            except BufferError:  # a view still referenced by a traceback: closed when collected
                pass

    # -- internals
    def _read(self, buf, size: int) -> Log:
        path = self.path
        rep = SalvageReport(str(path), file_bytes=size)
        if size < len(MAGIC):
            if MAGIC.startswith(bytes(buf[:size])):
                raise LogError(f"{path}: truncated to {size} bytes: no MCAP data")
            raise LogError(f"{path}: not an MCAP file (bad magic)")
        if bytes(buf[:8]) != MAGIC:
            raise LogError(f"{path}: not an MCAP file (bad magic {bytes(buf[:8])!r})")
        if size == len(MAGIC):
            raise LogError(f"{path}: truncated right after the MCAP magic: no records")
        self._rep = rep
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._channels: dict[int, tuple[str, int]] = {}
        self._cycle_channel: int | None = None
        self._cycle_len: int | None = None
        self._event_channel: int | None = None
        self._cycle_fields: list[tuple[str, str]] | None = None
        self._cycle_parts: list[np.ndarray] = []
        self._pending: list[bytes] = []
        self._events: list[Event] = []
        self._metadata: dict[str, dict[str, str]] = {}
        self._attachments: dict[str, bytes] = {}
        self._other_messages = 0
        self._framed: np.dtype | None = None
        self._missing: list[str] = []
        self._summary_channels(buf, size)
        saw_header = False
        pos = 8
        while pos < size:
            if size - pos < 9:
                self._lost(pos, size, f"trailing {_size(size - pos)} partial record header discarded")
                break
            op, length = _REC.unpack_from(buf, pos)
            end = pos + 9 + length
            if op == 0 or 0x10 <= op < 0x80 or (op == 1 and saw_header):
                nxt = self._resync(buf, pos + 1, size)
                self._lost(pos, nxt, f"{_size(nxt - pos)} of corrupt data at offset {pos} "
                           + ("skipped" if nxt < size else "discarded (nothing valid after it)"))
                pos = nxt
                continue
            if end > size:
                nxt = self._resync(buf, pos + 1, size)
                what = _OPS.get(op, f"opcode 0x{op:02x}")
                if nxt >= size:
                    self._lost(pos, size, f"trailing {_size(size - pos)} partial {what} discarded")
                    break
                self._lost(pos, nxt, f"{_size(nxt - pos)} at offset {pos} skipped (bad {what} length)")
                pos = nxt
                continue
            body = memoryview(buf)[pos + 9:end]
            try:
                if op == 1:
                    saw_header = True
                elif op == 6:
                    self._chunk(body, pos)
                elif op in (3, 4, 5):
                    self._inner(op, body, 0, len(body))
                elif op == 9:
                    self._attachment(body, pos)
                elif op == 12:
                    self._meta(body)
            except (_Bad, struct.error, UnicodeDecodeError, ValueError) as exc:
                what = _OPS.get(op, f"opcode 0x{op:02x}")
                if op == 6:
                    rep.bad_chunks += 1
                self._lost(pos, end, f"damaged {what} at offset {pos} ({_size(end - pos)}) discarded: {exc}")
            finally:
                body.release()
            pos = end
            if op == 2:  # footer: the file must end with the magic
                if bytes(buf[pos:pos + 8]) == MAGIC:
                    rep.finalised = True
                    pos += 8
                    if pos < size:
                        rep.problems.append(f"{_size(size - pos)} of trailing data after the closing magic ignored")
                else:
                    rep.problems.append("footer not followed by the closing magic")
                break
        if not saw_header:
            rep.problems.append("no MCAP header record")
        self._flush_pending()
        return self._finish(rep)

    def _summary_channels(self, buf, size: int) -> None:
        """Schemas and channels from the summary section of a finalised file, before the data is
        walked: the writer puts them only in the first chunk, and a damaged first chunk must not
        cost the cycles of every later one. A summary that does not parse is ignored."""
        foot = size - 8 - 29   # footer record: opcode, length 20, summary start, summary offset start, CRC
        if foot < 8 or bytes(buf[size - 8:size]) != MAGIC or buf[foot] != 2 or _U64.unpack_from(buf, foot + 1)[0] != 20:
            return
        (pos,) = _U64.unpack_from(buf, foot + 9)
        if not 8 < pos < foot:
            return
        found = []
        try:
            while pos < foot:
                op, length = _REC.unpack_from(buf, pos)
                end = pos + 9 + length
                if end > foot:
                    raise _Bad("record beyond the footer")
                if op in (3, 4):
                    found.append((op, pos + 9, end))
                pos = end
        except (_Bad, struct.error):
            return
        for op, start, end in sorted(found, key=lambda item: item[0]):   # schemas before channels
            try:
                self._inner(op, buf, start, end)
            except (_Bad, struct.error, UnicodeDecodeError, ValueError):
                pass

    def _lost(self, start: int, end: int, text: str) -> None:
        self._rep.discarded_bytes += max(0, end - start)
        self._rep.problems.append(text)

    def _resync(self, buf, pos: int, size: int) -> int:
        """Offset of the next record that is a structurally valid chunk (or the
        footer + magic), searching from `pos`; `size` if there is none."""
        while True:
            pos = buf.find(b"\x06", pos)
            if pos < 0 or pos + 9 + 40 > size:
                tail = buf.rfind(MAGIC)
                if tail - 29 >= pos and buf[tail - 29] == 2 and tail + 8 == size:
                    return tail - 29  # footer record: opcode + length + 20 bytes
                return size
            (length,) = _U64.unpack_from(buf, pos + 1)
            end = pos + 9 + length
            if 40 <= length and end <= size:
                clen = _U32.unpack_from(buf, pos + 9 + 28)[0]
                if clen <= 8 and pos + 9 + 32 + clen + 8 <= end:
                    comp = bytes(buf[pos + 41:pos + 41 + clen])
                    (rlen,) = _U64.unpack_from(buf, pos + 41 + clen)
                    if comp in (b"", b"zstd", b"lz4") and 32 + clen + 8 + rlen == length:
                        if end == size or (end < size and (buf[end] in _OPS or buf[end] >= 0x80)):
                            return pos
            pos += 1

    def _chunk(self, body, pos: int) -> None:
        start, end_t, usize, crc = _CHUNK.unpack_from(body, 0)
        comp, p = _string(body, 28, len(body))
        (rlen,) = _U64.unpack_from(body, p)
        p += 8
        if p + rlen != len(body):
            raise _Bad("records length does not match the chunk length")
        raw = body[p:p + rlen]
        if comp == "zstd":
            import zstandard

            try:
                data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize)
            except zstandard.ZstdError as exc:
                raise _Bad(f"zstd: {exc}") from None
        elif comp == "lz4":
            import lz4.frame

            try:
                data = lz4.frame.decompress(bytes(raw))
            except RuntimeError as exc:
                raise _Bad(f"lz4: {exc}") from None
        elif comp == "":
            data = bytes(raw)
        else:
            raise _Bad(f"unsupported compression {comp!r}")
        if len(data) != usize:
            raise _Bad(f"decompressed to {len(data)} bytes, expected {usize}")
        if crc and zlib.crc32(data) != crc:
            raise _Bad("CRC mismatch")
        self._rep.chunks += 1
        self._flush_pending()                  # what came before this chunk stays whatever happens to it
        events = len(self._events)
        try:
            self._records(data)
        except (_Bad, struct.error, UnicodeDecodeError, ValueError):   # a damaged chunk is discarded whole
            self._pending = []
            del self._events[events:]
            raise

    def _records(self, data: bytes) -> None:
        """Every record of a decompressed chunk, in order. Runs of cycle messages (all the same size)
        are viewed with numpy and kept once per chunk; anything else (events, scene updates) is
        parsed one record at a time."""
        n, q = len(data), 0
        framed = self._framed
        stride = 0 if framed is None else framed.itemsize
        runs = []
        window = _RUN
        odd_next = False       # the record at q is known not to be a cycle message
        while q < n:
            if stride and not odd_next and n - q >= stride:
                view = np.frombuffer(data, dtype=framed, count=min((n - q) // stride, window), offset=q)
                ok = (view["op"] == 5) & (view["len"] == stride - 9) & (view["ch"] == self._cycle_channel)
                run = len(ok) if ok.all() else int(ok.argmin())
                odd_next = run < len(ok)
                # Other records (the scene at a few tens of Hz) come at a steady pace: look a little
                # past where the last run ended, not through the whole chunk each time.
                window = min(_RUN, 2 * window if not odd_next else max(16, run + run // 2 + 1))
                if run:
                    if self._pending:        # cycles that came the slow way, before this run
                        runs.append(np.frombuffer(b"".join(self._pending), dtype=f"V{self._cycle_len}"))
                        self._pending = []
                    runs.append(view["payload"][:run])
                    q += run * stride
                    continue
            odd_next = False
            if q + 9 > n:
                raise _Bad("record header cut inside chunk")
            op, length = _REC.unpack_from(data, q)
            e = q + 9 + length
            if e > n:
                raise _Bad("record runs past the end of its chunk")
            if op in (3, 4, 5):
                self._inner(op, data, q + 9, e)
            q = e
        if runs:
            self._cycle_parts.append(self._select(np.concatenate(runs) if len(runs) > 1 else runs[0]))

    def _inner(self, op: int, buf, pos: int, end: int) -> None:
        if op == 5:
            if end - pos < _MSG.size:
                raise _Bad("message record too short")
            (channel,) = _U16.unpack_from(buf, pos)
            if channel == self._cycle_channel:
                if end - pos - _MSG.size != self._cycle_len:
                    raise _Bad(f"cycle message of {end - pos - _MSG.size} bytes, schema says {self._cycle_len}")
                self._pending.append(bytes(buf[pos + _MSG.size:end]))
            elif channel == self._event_channel:
                try:
                    self._events.append(Event(*decode_event(buf[pos + _MSG.size:end])))
                except ValueError as exc:
                    raise _Bad(f"event message: {exc}") from None
            else:
                self._other_messages += 1
        elif op == 3:
            (sid,) = _U16.unpack_from(buf, pos)
            name, p = _string(buf, pos + 2, end)
            enc, p = _string(buf, p, end)
            data, p = _bytes32(buf, p, end)
            self._schemas[sid] = (name, enc, data)
        elif op == 4:
            cid, sid = struct.unpack_from("<HH", buf, pos)
            topic, p = _string(buf, pos + 4, end)
            enc, p = _string(buf, p, end)
            self._channels[cid] = (topic, sid)
            if topic == CYCLE_TOPIC and self._cycle_channel is None:
                self._set_cycle_channel(cid, sid, enc)
            elif topic == EVENT_TOPIC and self._event_channel is None:
                if enc == "cdr":
                    self._event_channel = cid

    def _set_cycle_channel(self, cid: int, sid: int, enc: str) -> None:
        if enc != "cdr":
            self._rep.problems.append(f"{CYCLE_TOPIC} has message encoding {enc!r}, expected 'cdr': ignored")
            return
        schema = self._schemas.get(sid)
        fields = None
        if schema is not None and schema[1] == "ros2msg":
            try:
                fields = parse_ros2msg(schema[2].decode("utf-8"))
                cdr_layout(fields)
            except (ValueError, UnicodeDecodeError) as exc:
                self._rep.problems.append(f"cycle schema unreadable ({exc}); using the built-in layout")
                fields = None
        else:
            self._rep.problems.append("cycle schema missing; using the built-in layout")
        self._cycle_channel = cid
        self._set_layout(fields or CYCLE_FIELDS)

    def _set_layout(self, fields) -> None:
        self._cycle_fields = list(fields)
        dtype = numpy_dtype(self._cycle_fields)
        self._cycle_dtype = dtype
        self._cycle_len = dtype.itemsize
        self._framed = np.dtype({
            "names": ["op", "len", "ch", "payload"],
            "formats": ["u1", "<u8", "<u2", f"V{dtype.itemsize}"],
            "offsets": [0, 1, 9, _MSG_HEAD],
            "itemsize": _MSG_HEAD + dtype.itemsize,
        })
        keep = dtype.names if self.fields is None else self.fields
        self._missing = [f for f in keep if f not in dtype.names]
        self._keep = tuple(f for f in keep if f in dtype.names)
        self._out_dtype = np.dtype([(f, dtype.fields[f][0]) for f in self._keep])

    def _select(self, payload: np.ndarray) -> np.ndarray:
        """Raw payload rows (void) -> the structured rows to keep."""
        rows = payload.view(self._cycle_dtype)
        out = np.empty(len(rows), dtype=self._out_dtype)  # packed: same dtype whatever the path
        for f in self._keep:
            out[f] = rows[f]
        return out

    def _flush_pending(self) -> None:
        if self._pending:
            raw = np.frombuffer(b"".join(self._pending), dtype=f"V{self._cycle_len}")
            self._pending = []
            self._cycle_parts.append(self._select(raw))

    def _attachment(self, body, pos: int) -> None:
        end = len(body)
        p = 16
        name, p = _string(body, p, end)
        _media, p = _string(body, p, end)
        (n,) = _U64.unpack_from(body, p)
        p += 8
        if p + n + 4 > end:
            raise _Bad("attachment data beyond record")
        data = bytes(body[p:p + n])
        (crc,) = _U32.unpack_from(body, p + n)
        if crc and zlib.crc32(body[:p + n]) != crc:
            raise _Bad(f"attachment {name!r}: CRC mismatch")
        self._attachments[name] = data

    def _meta(self, body) -> None:
        end = len(body)
        name, p = _string(body, 0, end)
        (n,) = _U32.unpack_from(body, p)
        p += 4
        stop = p + n
        if stop > end:
            raise _Bad("metadata map beyond record")
        values = {}
        while p < stop:
            k, p = _string(body, p, stop)
            v, p = _string(body, p, stop)
            values[k] = v
        self._metadata[name] = values

    def _finish(self, rep: SalvageReport) -> Log:
        if self._cycle_channel is None:
            if "fivebar_rt" not in self._metadata:
                if not rep.problems:
                    raise LogError(f"{self.path}: no {CYCLE_TOPIC} channel: not a fivebar_rt log")
                raise LogError(f"{self.path}: no cycle data recoverable: " + "; ".join(rep.problems[:3]))
            # our header and metadata are there, the first chunk is not (killed in the first second)
            self._set_layout(CYCLE_FIELDS)
            rep.problems.insert(0, "no complete chunk: the cycle channel was never seen")
        if self._missing:
            raise LogError(f"{self.path}: no field(s) {', '.join(self._missing)} in the cycle record "
                           f"(it has: {', '.join(self._cycle_dtype.names)})")
        if self._cycle_parts:
            cycles = np.concatenate(self._cycle_parts) if len(self._cycle_parts) > 1 else self._cycle_parts[0]
        else:
            cycles = np.empty(0, dtype=self._out_dtype)
        self._cycle_parts = []
        rep.cycles = len(cycles)
        rep.events = len(self._events)
        names = cycles.dtype.names or ()   # a structured dtype's: numpy types them None for a plain one
        if rep.cycles and "t" in names:
            rep.t_first, rep.t_last = _t_span(cycles["t"])
        if rep.cycles > 1 and "cycle" in names:
            step = np.diff(cycles["cycle"].astype(np.int64))
            bad = step != 1
            rep.cycle_gaps = int(np.count_nonzero(bad))
            rep.missing_cycles = int(np.sum(step[bad & (step > 1)] - 1))
        end = self._metadata.get("fivebar_rt.end")
        if end is not None:
            rep.end_reason = end.get("reason")
            try:
                rep.dropped = int(end.get("dropped_total", ""))
            except ValueError:
                pass
        elif self._events:
            overflow = [e.code for e in self._events if e.kind == "log_overflow"]
            rep.dropped = sum(overflow) if overflow else None
        if self.strict and not rep.ok:
            raise LogError(str(rep))
        return Log([str(self.path)], cycles, self._events, self._metadata, self._attachments, rep, [rep])


def _t_span(t: np.ndarray) -> tuple[float | None, float | None]:
    """First and last finite t (the daemon's enable cycles have none: t = NaN)."""
    finite = np.nonzero(np.isfinite(t))[0]
    return (float(t[finite[0]]), float(t[finite[-1]])) if len(finite) else (None, None)


def log_parts(path: str | os.PathLike) -> list[Path]:
    """The files of a rotated run, in order: run.mcap, run.001.mcap, ... When log.keep_mb deleted
    the oldest parts, the run starts at the first part still there."""
    path = Path(path)
    k = 0
    if not path.exists():
        suffix = path.suffix
        stem = path.name[: len(path.name) - len(suffix)]
        found = [int(p.name[len(stem) + 1:len(p.name) - len(suffix)])
                 for p in path.parent.glob(f"{glob.escape(stem)}.[0-9][0-9][0-9]*{glob.escape(suffix)}")
                 if p.name[len(stem) + 1:len(p.name) - len(suffix)].isdigit()]
        if not found:
            return []
        k = min(found)
    parts = []
    while part_path(path, k).exists():
        parts.append(part_path(path, k))
        k += 1
    return parts


def read_log(path: str | os.PathLike | Sequence, *, fields: Sequence[str] | None = None,
             strict: bool = False, all_parts: bool = False) -> Log:
    """Read a log file. `all_parts=True` (or a list of paths) joins the parts
    of a rotated run, checking they belong to the same run and follow on.
    `fields` keeps only those cycle fields (less memory on long logs)."""
    if isinstance(path, (str, os.PathLike)):
        paths = log_parts(path) if all_parts else [Path(path)]
        if not paths:
            raise LogError(f"{path}: no such file")
    else:
        paths = [Path(p) for p in path]
        if not paths:
            raise LogError("read_log: no paths given")
    logs = [LogReader(p, fields=fields, strict=strict).read() for p in paths]
    if len(logs) == 1:
        return logs[0]
    return _join(logs)


def _join(logs: list[Log]) -> Log:
    first = logs[0]
    run = first.metadata.get("fivebar_rt", {}).get("run_id")
    problems = []
    for log in logs[1:]:
        other = log.metadata.get("fivebar_rt", {}).get("run_id")
        if run and other and other != run:
            raise LogError(f"{log.paths[0]}: belongs to run {other}, not {run} of {first.paths[0]}")
    dtypes = {log.cycles.dtype for log in logs}
    if len(dtypes) != 1:
        raise LogError(f"{first.paths[0]}: parts have different cycle records; read them one by one")
    cycles = np.concatenate([log.cycles for log in logs])
    names = cycles.dtype.names or ()   # a structured dtype's: numpy types them None for a plain one
    for a, b in zip(logs, logs[1:]):
        if len(a.cycles) and len(b.cycles) and "cycle" in names:
            if int(b.cycles["cycle"][0]) != int(a.cycles["cycle"][-1]) + 1:
                problems.append(f"{b.paths[0]} starts at cycle {int(b.cycles['cycle'][0])}, "
                                f"previous part ended at {int(a.cycles['cycle'][-1])}")
    rep = SalvageReport(
        path=f"{first.paths[0]} (+{len(logs) - 1} parts)",
        finalised=all(log.salvage.finalised for log in logs),
        file_bytes=sum(log.salvage.file_bytes for log in logs),
        chunks=sum(log.salvage.chunks for log in logs),
        bad_chunks=sum(log.salvage.bad_chunks for log in logs),
        discarded_bytes=sum(log.salvage.discarded_bytes for log in logs),
        problems=[f"{Path(log.paths[0]).name}: {p}" for log in logs for p in log.salvage.problems] + problems,
    )
    rep.cycles = len(cycles)
    events = [e for log in logs for e in log.events]
    rep.events = len(events)
    if rep.cycles and "t" in names:
        rep.t_first, rep.t_last = _t_span(cycles["t"])
    if rep.cycles > 1 and "cycle" in names:
        step = np.diff(cycles["cycle"].astype(np.int64))
        bad = step != 1
        rep.cycle_gaps = int(np.count_nonzero(bad))
        rep.missing_cycles = int(np.sum(step[bad & (step > 1)] - 1))
    last = logs[-1].salvage
    rep.dropped, rep.end_reason = last.dropped, last.end_reason
    metadata = dict(first.metadata)
    if "fivebar_rt.end" in logs[-1].metadata:
        metadata["fivebar_rt.end"] = logs[-1].metadata["fivebar_rt.end"]
    return Log([p for log in logs for p in log.paths], cycles, events, metadata,
               dict(first.attachments), rep, [log.salvage for log in logs])
