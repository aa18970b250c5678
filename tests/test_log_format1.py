"""Logs written before format 2 (fivebar_rt.log/1: every float a float64, 240-byte records) still read.

The file is written here the way the previous code wrote it: its own schema text (copied from
docs/log-format.md §2.1 of format 1, not derived from record.py) and records packed with its layout,
chunked and zstd-compressed by the mcap library.
"""
import math
import struct

import numpy as np
from mcap.writer import CompressionType, Writer

from fivebar_rt.log import CYCLE_FIELD_NAMES, read_log
from fivebar_rt.log.record import encode_event
from fivebar_rt.replay import summarize

FLOATS_A = "t th2 th5 w2 w5 th2_ref th5_ref w2_ref w5_ref a2_ref a5_ref x y x_ref y_ref tau2 tau5 " \
           "tau2_actual tau5_actual s2 s5 sdot2 sdot5".split()
FLOATS_B = "wake_late_us wait_us compute_us cycle_us".split()
SCHEMA_1 = "\n".join(
    ["# fivebar_rt: one record per control cycle (fivebar_rt.log/1). SI units; angles in rad.",
     "uint32 FLAG_SATURATED_2=1", "uint8 PHASE_TRACK=2", "uint64 cycle  # cycle number"]
    + [f"float64 {n}" for n in FLOATS_A] + ["uint16 statusword2", "uint16 statusword5"]
    + [f"float64 {n}" for n in FLOATS_B] + ["uint32 flags  # bit field"]) + "\n"
RECORD_1 = struct.Struct("<4sQ" + "d" * 23 + "HH4x" + "dddd" + "I")   # 240 bytes: 4 of padding (alignment)
EVENT_SCHEMA_1 = "uint64 cycle\nfloat64 t\nstring kind\nstring text\nint64 code\n"


def rows(n):
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        floats = (rng.normal(0, 1, 27) * 1e-3 + 0.3).tolist()   # full float64 mantissas: must survive
        floats[0] = i * 1e-3
        out.append([i, *floats[:23], 0x1237, 0x0237, *floats[23:], (2 << 6) | (i & 1)])
    return out


def write_format1(path, data):
    assert RECORD_1.size == 240
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="fivebar_rt/0.9")
        cycle = w.register_channel("/fivebar/cycle", "cdr",
                                   w.register_schema("fivebar_rt/msg/Cycle", "ros2msg", SCHEMA_1.encode()))
        event = w.register_channel("/fivebar/event", "cdr",
                                   w.register_schema("fivebar_rt/msg/Event", "ros2msg", EVENT_SCHEMA_1.encode()))
        w.add_metadata("fivebar_rt", {"format": "fivebar_rt.log/1", "rate_hz": "1000.0", "run_id": "old"})
        for row in data:
            ns = 1_700_000_000_000_000_000 + row[0] * 1_000_000
            w.add_message(cycle, ns, RECORD_1.pack(b"\x00\x01\x00\x00", *row), ns, row[0])
        w.add_message(event, ns, encode_event(len(data) - 1, data[-1][1], "state", "stop"), ns, 0)
        w.add_metadata("fivebar_rt.end", {"reason": "closed", "dropped_total": "0"})
        w.finish()


def test_a_format1_file_reads_bit_for_bit_as_float64(tmp_path):
    path = tmp_path / "old.mcap"
    data = rows(5000)
    write_format1(path, data)
    log = read_log(path, strict=True)
    assert log.metadata["fivebar_rt"]["format"] == "fivebar_rt.log/1"
    assert log.fields == CYCLE_FIELD_NAMES and len(log) == 5000 and log.salvage.ok
    for j, name in enumerate(CYCLE_FIELD_NAMES):
        want = np.array([r[j] for r in data])
        got = log[name]
        if name in FLOATS_A or name in FLOATS_B:
            assert got.dtype == np.float64, name
            assert np.array_equal(got.view("<u8"), want.astype("<f8").view("<u8")), name
        else:
            assert np.array_equal(got.astype(np.int64), want.astype(np.int64)), name
    assert [e.kind for e in log.events] == ["state"]
    # the tools on top read it too
    s = summarize(log)
    assert s.cycles == 5000 and s.gaps == 0 and math.isfinite(s.task_rms_m)
