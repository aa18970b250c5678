"""The cycle/event record layout, checked against a decoder this project did not write."""
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fivebar_rt.log import CYCLE_FIELDS, CYCLE_SIZE, Flag, Phase, pack_cycle, phase_flags, phase_of, unpack_cycle
from fivebar_rt.log.record import (
    CYCLE_SCHEMA,
    CYCLE_SCHEMA_NAME,
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    cdr_layout,
    decode_event,
    encode_event,
    parse_ros2msg,
)

mcap_ros2 = pytest.importorskip("mcap_ros2._dynamic")

BRIEF_ORDER = (
    "cycle t th2 th5 w2 w5 th2_ref th5_ref w2_ref w5_ref a2_ref a5_ref x y x_ref y_ref tau2 tau5 "
    "tau2_actual tau5_actual s2 s5 sdot2 sdot5 statusword2 statusword5 wake_late_us wait_us "
    "compute_us cycle_us flags"
).split()


def test_fields_in_the_agreed_order_and_types():
    assert [n for n, _ in CYCLE_FIELDS] == BRIEF_ORDER
    kinds = dict(CYCLE_FIELDS)
    assert kinds["cycle"] == "uint64" and kinds["flags"] == "uint32"
    assert kinds["statusword2"] == kinds["statusword5"] == "uint16"
    # format 2: float64 where `replay --rerun` needs the bits, float32 where it holds the source's resolution
    assert [n for n in BRIEF_ORDER if kinds[n] == "float64"] == ["t", "th2", "th5", "tau2", "tau5"]
    assert all(kinds[n] == "float32" for n in BRIEF_ORDER
               if n not in ("cycle", "flags", "statusword2", "statusword5", "t", "th2", "th5", "tau2", "tau5"))
    assert all(n == n.lower() for n in BRIEF_ORDER)


def test_layout_is_naturally_aligned_after_the_cdr_header():
    _, offsets, size = cdr_layout(CYCLE_FIELDS)
    for (name, kind), off in zip(CYCLE_FIELDS, offsets):
        width = struct.calcsize("<" + {"uint64": "Q", "float64": "d", "float32": "f", "uint16": "H", "uint32": "I"}[kind])
        assert (off - 4) % width == 0, name
    assert size == CYCLE_SIZE == 148   # 240 in format 1 (every float a float64)


def test_schema_text_parses_back_to_the_fields():
    assert parse_ros2msg(CYCLE_SCHEMA) == list(CYCLE_FIELDS)


def test_flag_bits_are_distinct_and_phase_has_two_bits():
    singles = [f for f in Flag if f not in (Flag.PHASE_MASK,)]
    values = [int(f) for f in singles]
    assert len(set(values)) == len(values) and all(v & (v - 1) == 0 for v in values)
    assert int(Flag.PHASE_MASK) == 0b11 << 6
    for phase in Phase:
        flags = int(Flag.SATURATED_5 | Flag.FAULT) | phase_flags(phase)
        assert phase_of(flags) is phase
        assert flags & ~int(Flag.PHASE_MASK) == int(Flag.SATURATED_5 | Flag.FAULT)
    assert Flag.SATURATED_2 == 1 and Flag.LOG_OVERFLOW == 1 << 9


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
floats32 = st.floats(allow_nan=True, allow_infinity=True, width=32)
_STRATEGY = {"uint64": st.integers(0, 2**64 - 1), "uint16": st.integers(0, 2**16 - 1),
             "uint32": st.integers(0, 2**32 - 1), "float64": floats, "float32": floats32}
cycle_values = st.tuples(*[_STRATEGY[kind] for _, kind in CYCLE_FIELDS])


def _bits(x):
    return struct.pack("<d", x) if isinstance(x, float) else x


@settings(max_examples=200, deadline=None)
@given(cycle_values)
def test_cycle_record_decodes_with_mcap_ros2(values):
    decode = mcap_ros2.generate_dynamic(CYCLE_SCHEMA_NAME, CYCLE_SCHEMA)[CYCLE_SCHEMA_NAME]
    data = pack_cycle(values)
    assert len(data) == CYCLE_SIZE and data[:4] == b"\x00\x01\x00\x00"
    msg = decode(data)
    for (name, _), value in zip(CYCLE_FIELDS, values):
        assert _bits(getattr(msg, name)) == _bits(value), name
    assert [_bits(v) for v in unpack_cycle(data)] == [_bits(v) for v in values]


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**64 - 1), floats, st.text(max_size=40), st.text(max_size=300), st.integers(-2**63, 2**63 - 1))
def test_event_record_decodes_with_mcap_ros2(cycle, t, kind, text, code):
    kind = kind.replace("\x00", "")
    text = text.replace("\x00", "")
    data = encode_event(cycle, t, kind, text, code)
    msg = mcap_ros2.generate_dynamic(EVENT_SCHEMA_NAME, EVENT_SCHEMA)[EVENT_SCHEMA_NAME](data)
    expect_kind = kind.encode("utf-8", "replace").decode("utf-8")
    expect_text = text.encode("utf-8", "replace").decode("utf-8")
    assert (msg.cycle, msg.kind, msg.text, msg.code) == (cycle, expect_kind, expect_text, code)
    assert _bits(msg.t) == _bits(t)
    c, tt, k, x, n = decode_event(data)
    assert (c, k, x, n) == (cycle, expect_kind, expect_text, code) and _bits(tt) == _bits(t)


def test_unpack_rejects_wrong_size():
    with pytest.raises(ValueError):
        unpack_cycle(b"\x00\x01\x00\x00" + bytes(10))
    assert math.isnan(unpack_cycle(pack_cycle([0] + [math.nan] * 23 + [0, 0] + [0.0] * 4 + [0]))[5])


def test_a_value_beyond_float32_is_stored_as_inf_not_a_crash():
    """A diverging estimate (finite, > 3.4e38) in a float32 field: struct would raise; stored as ±inf."""
    values = [7, 0.5] + [1e39] * 22 + [1, 2] + [-1e300] * 4 + [3]
    got = unpack_cycle(pack_cycle(values))
    kinds = [k for _, k in CYCLE_FIELDS]
    for value, back, kind in zip(values, got, kinds):
        if kind == "float32":
            assert back == math.copysign(math.inf, value)
        else:
            assert back == value   # float64 keeps 1e39 as it is
