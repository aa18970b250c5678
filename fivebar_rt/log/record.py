"""The per-cycle record and the event record: field order, bits, CDR layout.

One control cycle produces one fixed-size record on channel `/fivebar/cycle`.
It is encoded as a ROS 2 message (schema encoding `ros2msg`, message encoding
`cdr`) because the real-time thread can then produce the final bytes with ONE
precompiled `struct.Struct.pack_into` (CDR = a 4-byte encapsulation header
followed by naturally aligned little-endian fields), and Foxglove plots
`ros2msg`/`cdr` with no plugin. See docs/log-benchmarks.md for the measurement
that chose it over jsonschema + json.

Everything here is pure data and pure functions: no I/O.
"""
from __future__ import annotations

import enum
import math
import re
import struct
from collections.abc import Iterable, Sequence

CYCLE_TOPIC = "/fivebar/cycle"
EVENT_TOPIC = "/fivebar/event"
CYCLE_SCHEMA_NAME = "fivebar_rt/msg/Cycle"
EVENT_SCHEMA_NAME = "fivebar_rt/msg/Event"
FORMAT = "fivebar_rt.log/2"  # bumped when the meaning or the type of a field changes

#: CDR encapsulation header: representation id CDR_LE (0x0001), options 0.
CDR_HEADER = b"\x00\x01\x00\x00"

# (name, ros2msg primitive type, unit / meaning) -- the order IS the wire order.
# float64 where `replay --rerun` needs the bits (t, th2, th5, tau2, tau5); float32 where it holds the
# source's resolution (encoder counts, per-mille drive torque, ns timing): docs/log-format.md §2.1.
_CYCLE = (
    ("cycle", "uint64", "cycle number, consecutive from 0 at the daemon's first SYNC (simulate: at t = 0)"),
    ("t", "float64", "s from the path's start (< 0 in the approach); NaN while the drives are enabling"),
    ("th2", "float64", "rad, measured motor angle axis 2"),
    ("th5", "float64", "rad, measured motor angle axis 5"),
    ("w2", "float32", "rad/s, estimated speed axis 2"),
    ("w5", "float32", "rad/s, estimated speed axis 5"),
    ("th2_ref", "float32", "rad, joint reference axis 2"),
    ("th5_ref", "float32", "rad, joint reference axis 5"),
    ("w2_ref", "float32", "rad/s, reference speed axis 2"),
    ("w5_ref", "float32", "rad/s, reference speed axis 5"),
    ("a2_ref", "float32", "rad/s^2, reference acceleration axis 2"),
    ("a5_ref", "float32", "rad/s^2, reference acceleration axis 5"),
    ("x", "float32", "m, end-effector x from forward kinematics"),
    ("y", "float32", "m, end-effector y from forward kinematics"),
    ("x_ref", "float32", "m, end-effector reference x"),
    ("y_ref", "float32", "m, end-effector reference y"),
    ("tau2", "float64", "N.m, commanded torque axis 2"),
    ("tau5", "float64", "N.m, commanded torque axis 5"),
    ("tau2_actual", "float32", "N.m, drive-reported torque axis 2 (NaN if not available)"),
    ("tau5_actual", "float32", "N.m, drive-reported torque axis 5 (NaN if not available)"),
    ("s2", "float32", "rad/s, sliding variable axis 2 (NaN without one)"),
    ("s5", "float32", "rad/s, sliding variable axis 5 (NaN without one)"),
    ("sdot2", "float32", "rad/s^2, filtered sliding-variable rate axis 2 (NaN without one)"),
    ("sdot5", "float32", "rad/s^2, filtered sliding-variable rate axis 5 (NaN without one)"),
    ("statusword2", "uint16", "CiA 402 statusword 0x6041 axis 2"),
    ("statusword5", "uint16", "CiA 402 statusword 0x6041 axis 5"),
    ("wake_late_us", "float32", "us, wake-up after the cycle deadline"),
    ("wait_us", "float32", "us, waiting for the TPDOs"),
    ("compute_us", "float32", "us, estimate + reference + control + guard"),
    ("cycle_us", "float32", "us, period measured from the previous wake-up"),
    ("flags", "uint32", "bit field, see Flag"),
)

#: The record's fields in wire order: ((name, kind), ...). `kind` is the ros2msg type.
CYCLE_FIELDS: tuple[tuple[str, str], ...] = tuple((n, k) for n, k, _ in _CYCLE)
CYCLE_FIELD_NAMES: tuple[str, ...] = tuple(n for n, _ in CYCLE_FIELDS)
CYCLE_UNITS: dict[str, str] = {n: u for n, _, u in _CYCLE}
#: index of each field in the values sequence given to `write_cycle`
CYCLE_INDEX: dict[str, int] = {n: i for i, n in enumerate(CYCLE_FIELD_NAMES)}


class Flag(enum.IntFlag):
    """Bits of the `flags` field (uint32). Bits 10..31 are reserved (zero)."""

    SATURATED_2 = 1 << 0  # commanded torque axis 2 was clipped to its limit
    SATURATED_5 = 1 << 1  # commanded torque axis 5 was clipped to its limit
    OVERRUN_LATE_WAKE = 1 << 2  # woke later than the configured lateness limit
    OVERRUN_SLOW_CYCLE = 1 << 3  # the cycle's work did not finish within its budget
    TPDO_MISSING_2 = 1 << 4  # no TPDO from drive 2 before the read deadline
    TPDO_MISSING_5 = 1 << 5  # no TPDO from drive 5 before the read deadline
    PHASE_BIT0 = 1 << 6  # phase, 2 bits: use phase_of() / phase_flags(), not `&`
    PHASE_BIT1 = 1 << 7
    FAULT = 1 << 8  # a fault is active (drive fault, watchdog, limit)
    LOG_OVERFLOW = 1 << 9  # the log ring has overflowed at least once (sticky)
    PHASE_MASK = PHASE_BIT0 | PHASE_BIT1


PHASE_SHIFT = 6


class Phase(enum.IntEnum):
    """Value of the 2-bit phase field in `flags` (bits 6..7)."""

    NONE = 0
    APPROACH = 1
    TRACK = 2
    STOP = 3


def phase_flags(phase: int) -> int:
    """The `flags` bits for `phase` (OR them with the other bits)."""
    return (int(phase) & 3) << PHASE_SHIFT


def phase_of(flags):
    """The phase from a flags value; works element-wise on numpy integer arrays."""
    value = (flags >> PHASE_SHIFT) & 3
    return Phase(value) if isinstance(value, int) else value


# ---------------------------------------------------------------- CDR layout

#: ros2msg primitive -> (struct code, size); CDR aligns each to its own size.
PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1),
    "byte": ("B", 1),
    "char": ("B", 1),
    "int8": ("b", 1),
    "uint8": ("B", 1),
    "int16": ("h", 2),
    "uint16": ("H", 2),
    "int32": ("i", 4),
    "uint32": ("I", 4),
    "int64": ("q", 8),
    "uint64": ("Q", 8),
    "float32": ("f", 4),
    "float64": ("d", 8),
}

NUMPY_CODES = {
    "bool": "?", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "int64": "<i8", "uint64": "<u8",
    "float32": "<f4", "float64": "<f8",
}


def cdr_layout(fields: Iterable[tuple[str, str]]) -> tuple[str, list[int], int]:
    """Struct format (header as '4s' then fields), byte offsets of each field
    within the whole record (header included) and the record size.

    Alignment is relative to the end of the 4-byte encapsulation header, as
    ROS 2 CDR (XCDR1) does; the record is not padded at its end.
    """
    fmt, offsets, body = ["<4s"], [], 0
    for name, kind in fields:
        if kind not in PRIMITIVES:
            raise ValueError(f"field {name!r}: unsupported type {kind!r} (fixed-size primitives only)")
        code, size = PRIMITIVES[kind]
        pad = -body % size
        if pad:
            fmt.append("x" * pad)
        body += pad
        offsets.append(4 + body)
        fmt.append(code)
        body += size
    return "".join(fmt), offsets, 4 + body


CYCLE_FORMAT, CYCLE_OFFSETS, CYCLE_SIZE = cdr_layout(CYCLE_FIELDS)
#: pack_into(buffer, offset, CDR_HEADER, *values) writes one complete message.
CYCLE_STRUCT = struct.Struct(CYCLE_FORMAT)
assert CYCLE_STRUCT.size == CYCLE_SIZE


def numpy_dtype(fields: Sequence[tuple[str, str]]):
    """A numpy structured dtype that views a CDR record of `fields` in place."""
    import numpy as np

    _, offsets, size = cdr_layout(fields)
    return np.dtype({
        "names": [n for n, _ in fields],
        "formats": [NUMPY_CODES[k] for _, k in fields],
        "offsets": offsets,
        "itemsize": size,
    })


_FLOAT32 = tuple(i for i, (_, kind) in enumerate(CYCLE_FIELDS) if kind == "float32")
_FLOAT32_MAX = 3.4028234663852886e38


def saturated(values: Sequence) -> list:
    """`values` with each finite value beyond a float32 field's range as ±inf (struct refuses to
    pack it). Only on the rare path where packing raised OverflowError."""
    out = list(values)
    for i in _FLOAT32:
        v = out[i]
        if abs(v) > _FLOAT32_MAX:
            out[i] = math.copysign(math.inf, v)
    return out


def pack_cycle(values: Sequence) -> bytes:
    """One cycle record as bytes (offline helper; the hot path uses pack_into)."""
    try:
        return CYCLE_STRUCT.pack(CDR_HEADER, *values)
    except OverflowError:
        return CYCLE_STRUCT.pack(CDR_HEADER, *saturated(values))


def unpack_cycle(data) -> tuple:
    """The field values of one CDR cycle record, in CYCLE_FIELDS order."""
    if len(data) != CYCLE_SIZE or bytes(data[:4]) != CDR_HEADER:
        raise ValueError(f"not a {CYCLE_SIZE}-byte little-endian CDR cycle record")
    return CYCLE_STRUCT.unpack(data)[1:]


# ------------------------------------------------------------- ros2msg text

def _schema_text() -> str:
    lines = [
        "# fivebar_rt: one record per control cycle (" + FORMAT + "). SI units; angles in rad.",
        "# flags bits (phase = (flags >> 6) & 3: 0 none, 1 approach, 2 track, 3 stop)",
    ]
    for member in Flag:
        if member is not Flag.PHASE_MASK:
            lines.append(f"uint32 FLAG_{member.name}={int(member)}")
    lines.append(f"uint32 FLAG_PHASE_MASK={int(Flag.PHASE_MASK)}")
    for phase in Phase:
        lines.append(f"uint8 PHASE_{phase.name}={int(phase)}")
    for name, kind, unit in _CYCLE:
        lines.append(f"{kind} {name}  # {unit}")
    return "\n".join(lines) + "\n"


CYCLE_SCHEMA = _schema_text()

EVENT_SCHEMA = """\
# fivebar_rt: state changes, faults and their reason, EMCY frames, operator commands,
# log queue overflow. kind is one short word (see docs/log-format.md).
uint64 cycle  # cycle number at which it happened (the current cycle)
float64 t  # s from the path's start, as in the cycle record; NaN before the approach is planned
string kind  # state | fault | emcy | command | log_overflow | info | ...
string text  # human-readable detail
int64 code  # numeric detail: EMCY error code, fault code, dropped-record count; else 0
"""

EVENT_KINDS = ("state", "fault", "emcy", "command", "log_overflow", "info")

_FIELD_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_/]*)\s+([A-Za-z][A-Za-z0-9_]*)\s*(=.*)?$")


def parse_ros2msg(text: str) -> list[tuple[str, str]]:
    """The (name, type) fields of a flat ros2msg definition; constants and
    comments are skipped. Raises ValueError on a line it does not understand.
    Only what this project writes is supported: no arrays, no nested types."""
    fields = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith("=" * 10):  # start of a dependent definition
            break
        match = _FIELD_RE.match(line)
        if match is None:
            raise ValueError(f"line {number}: cannot parse {raw.strip()!r}")
        kind, name, rest = match.groups()
        if rest is not None:
            continue  # a constant: TYPE NAME=value
        fields.append((name, kind))
    return fields


# ------------------------------------------------------------- event record

def _align(buf: bytearray, n: int) -> None:
    pad = -(len(buf) - 4) % n
    buf.extend(b"\x00" * pad)


def encode_event(cycle: int, t: float, kind: str, text: str, code: int = 0) -> bytes:
    """One `/fivebar/event` message as CDR bytes (not for the hot path)."""
    buf = bytearray(CDR_HEADER)
    buf += struct.pack("<Qd", cycle, t)
    for s in (kind, text):
        raw = s.encode("utf-8", "replace") + b"\x00"
        _align(buf, 4)
        buf += struct.pack("<I", len(raw)) + raw
    _align(buf, 8)
    buf += struct.pack("<q", code)
    return bytes(buf)


def decode_event(data) -> tuple[int, float, str, str, int]:
    """(cycle, t, kind, text, code) from CDR bytes; ValueError if malformed."""
    data = bytes(data)
    try:
        if data[:4] != CDR_HEADER:
            raise ValueError("not little-endian CDR")
        cycle, t = struct.unpack_from("<Qd", data, 4)
        pos = 20
        strings = []
        for _ in range(2):
            pos += -(pos - 4) % 4
            (n,) = struct.unpack_from("<I", data, pos)
            pos += 4
            if n < 1 or pos + n > len(data):
                raise ValueError("string length out of range")
            strings.append(data[pos:pos + n - 1].decode("utf-8", "replace"))
            pos += n
        pos += -(pos - 4) % 8
        (code,) = struct.unpack_from("<q", data, pos)
    except struct.error as exc:
        raise ValueError(f"truncated event record ({exc})") from None
    return cycle, t, strings[0], strings[1], code
