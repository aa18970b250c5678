"""LogWriter through the real logger process: round trip, events, ring overflow, rotation."""
import math
import os
import signal
import time

import numpy as np
import pytest

from fivebar_rt.config import ConfigError
from fivebar_rt.log import (
    CYCLE_FIELDS,
    DirectLogWriter,
    Flag,
    LogError,
    LogWriter,
    Phase,
    log_parts,
    phase_flags,
    read_log,
)
from fivebar_rt.log.record import CYCLE_TOPIC, EVENT_TOPIC

NAMES = [n for n, _ in CYCLE_FIELDS]
KINDS = dict(CYCLE_FIELDS)
CONFIG = {"robot": {"l1_m": 0.31, "links_m": (0.25, 0.25, 0.25, 0.25)}, "controller": {"name": "fsmc", "k": 2.5}}


def make_rows(n, seed=0, start=0):
    """n rows of awkward but valid values: NaN, inf, -0.0, extremes, noise."""
    rng = np.random.default_rng(seed)
    rows = []
    specials = [math.nan, math.inf, -math.inf, -0.0, 5e-324, 1.7976931348623157e308]
    specials32 = [math.nan, math.inf, -math.inf, -0.0, float(np.float32(1e-45)), float(np.finfo(np.float32).max)]
    for i in range(start, start + n):
        row = []
        for name, kind in CYCLE_FIELDS:
            if name == "cycle":
                row.append(i)
            elif name == "t":
                row.append(i * 1e-3)
            elif kind == "float64":
                r = rng.random()
                row.append(specials[int(rng.integers(len(specials)))] if r < 0.02 else float(rng.normal(0, 10)))
            elif kind == "float32":   # values a float32 holds: they must come back bit for bit
                r = rng.random()
                row.append(specials32[int(rng.integers(len(specials32)))] if r < 0.02
                           else float(np.float32(rng.normal(0, 10))))
            elif kind == "uint16":
                row.append(int(rng.integers(0, 2**16)))
            else:
                row.append(int(rng.integers(0, 2**32)))
        rows.append(row)
    return rows


def assert_rows_equal(cycles, rows):
    assert len(cycles) == len(rows)
    for j, name in enumerate(NAMES):
        col = [r[j] for r in rows]
        if KINDS[name] in ("float64", "float32"):
            code = {"float64": ("<f8", "<u8"), "float32": ("<f4", "<u4")}[KINDS[name]]
            want = np.array(col, dtype=code[0]).view(code[1])
            got = np.ascontiguousarray(cycles[name]).view(code[1])
        else:
            want = np.array(col, dtype=np.uint64)
            got = cycles[name].astype(np.uint64)
        assert np.array_equal(got, want), name


def write_all(w, rows, block=False):
    vals = [0] * len(NAMES)  # the loop reuses one list
    ok = 0
    for row in rows:
        vals[:] = row
        ok += w.write_cycle(vals, block=block)
    return ok


def test_round_trip_through_the_logger_process(tmp_path):
    path = tmp_path / "run.mcap"
    rows = make_rows(5000)
    w = LogWriter(path, CONFIG, {"git": "deadbeef"}, 1000.0, capacity=1024)
    w.start()
    w.event(0, 0.0, "state", "approach", 0)
    assert write_all(w, rows, block=True) == len(rows)
    # blocking as the writes before it: after them the ring may be full still, and this test drops nothing
    assert w.event(4999, 4.999, "fault", "following error axis 2 " + "é" * 200, 0x8611, block=True)
    w.close()
    w.close()  # idempotent
    assert w.dropped == 0

    log = read_log(path, strict=True)
    assert log.salvage.ok and log.salvage.cycles == 5000 and log.salvage.cycle_gaps == 0
    assert np.array_equal(log["cycle"], np.arange(5000))
    assert_rows_equal(log.cycles, rows)
    assert [e.kind for e in log.events] == ["state", "fault"]
    assert log.events[1].code == 0x8611 and log.events[1].cycle == 4999
    assert "truncated" in log.events[1].text  # 400 bytes of text > 192-byte slot
    assert log.config == {"robot": {"l1_m": 0.31, "links_m": [0.25] * 4}, "controller": {"name": "fsmc", "k": 2.5}}
    meta = log.metadata["fivebar_rt"]
    assert meta["git"] == "deadbeef" and float(meta["rate_hz"]) == 1000.0
    assert {"version", "host", "start_time", "run_id"} <= set(meta)
    assert log.metadata["fivebar_rt.end"]["reason"] == "closed"
    assert log.metadata["fivebar_rt.end"]["dropped_total"] == "0"


def test_file_reads_with_the_mcap_library_and_ros2_decoder(tmp_path):
    """Test-only cross-check with code this project did not write."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "x.mcap"
    rows = make_rows(1500, seed=3)
    with LogWriter(path, CONFIG, {}, 1000.0) as w:
        write_all(w, rows, block=True)
        w.event(1499, 1.499, "command", "stop", 0)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 1501
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {CYCLE_TOPIC, EVENT_TOPIC}
        got, events = [], []
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic == CYCLE_TOPIC:
                got.append([getattr(decoded, n) for n in NAMES])
                assert message.sequence == decoded.cycle
            else:
                events.append((decoded.cycle, decoded.kind, decoded.text))
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert events == [(1499, "command", "stop")]
    assert len(got) == len(rows)
    for g, r in zip(got, rows):
        for (name, kind), a, b in zip(CYCLE_FIELDS, g, r):
            assert (np.float64(a).tobytes() == np.float64(b).tobytes()) if kind.startswith("float") else a == b, name
    assert b"fsmc" in attachments["config.yaml"]
    assert metadata["fivebar_rt"]["rate_hz"] == "1000.0"


def test_ring_full_counts_drops_never_blocks_and_reports_an_event(tmp_path):
    path = tmp_path / "full.mcap"
    rows = make_rows(300)
    w = LogWriter(path, CONFIG, {}, 1000.0, capacity=16)
    w.start()
    logger = w.logger_pid
    os.kill(logger, signal.SIGSTOP)  # the logger cannot drain: the ring must fill
    try:
        results = [w.write_cycle(r) for r in rows[:100]]
    finally:
        os.kill(logger, signal.SIGCONT)
    assert results == [True] * 16 + [False] * 84
    assert w.dropped == 84
    while w.pending:  # wait for the logger to catch up, then write on
        time.sleep(0.005)
    assert all(w.write_cycle(r, block=True) for r in rows[100:])  # 16 slots: pace with block
    w.close()
    log = read_log(path)
    cycles = log["cycle"]
    assert list(cycles[:16]) == list(range(16)) and list(cycles[16:]) == list(range(100, 300))
    overflow = [e for e in log.events if e.kind == "log_overflow"]
    assert len(overflow) == 1 and overflow[0].code == 84 and overflow[0].cycle == 100
    assert log.salvage.dropped == 84 and log.salvage.cycle_gaps == 1 and log.salvage.missing_cycles == 84
    assert "dropped 84" in log.salvage.text


def test_overflow_event_waits_until_there_is_room(tmp_path):
    """With one slot free the record is dropped too: the event never displaces it."""
    path = tmp_path / "edge.mcap"
    w = LogWriter(path, CONFIG, {}, 1000.0, capacity=16)
    w.start()
    os.kill(w.logger_pid, signal.SIGSTOP)
    rows = make_rows(40)
    try:
        for r in rows[:17]:
            w.write_cycle(r)
        assert w.dropped == 1
    finally:
        os.kill(w.logger_pid, signal.SIGCONT)
    while w.pending:
        time.sleep(0.005)
    for r in rows[17:]:
        assert w.write_cycle(r, block=True)
    w.close()
    log = read_log(path)
    assert log.salvage.dropped == 1 and len(log) == 39
    assert [e.code for e in log.events if e.kind == "log_overflow"] == [1]


def test_rotation_by_duration_keeps_cycles_contiguous(tmp_path):
    path = tmp_path / "run.mcap"
    rows = make_rows(3500)
    with LogWriter(path, CONFIG, {}, 1000.0, rotate_s=1.0, capacity=512) as w:
        write_all(w, rows, block=True)
    parts = log_parts(path)
    assert [p.name for p in parts] == ["run.mcap", "run.001.mcap", "run.002.mcap", "run.003.mcap"]
    assert w.paths == parts
    previous = -1
    for p in parts:
        part = read_log(p, strict=True)  # every part is a complete file on its own
        assert part.config["controller"]["name"] == "fsmc"
        assert int(part["cycle"][0]) == previous + 1
        assert np.all(np.diff(part["cycle"].astype(np.int64)) == 1)
        assert part["t"][-1] - part["t"][0] < 1.0
        previous = int(part["cycle"][-1])
    assert previous == 3499
    joined = read_log(path, all_parts=True, strict=True)
    assert_rows_equal(joined.cycles, rows)
    assert joined.salvage.ok and len(joined.reports) == 4


def test_rotation_by_size(tmp_path):
    path = tmp_path / "big.mcap"
    rows = make_rows(4000, seed=9)
    with LogWriter(path, CONFIG, {}, 1000.0, rotate_mb=0.2, chunk_kib=64, capacity=512) as w:
        write_all(w, rows, block=True)
    parts = log_parts(path)
    assert len(parts) >= 3
    assert all(p.stat().st_size < 0.2e6 + 100_000 for p in parts)
    joined = read_log(path, all_parts=True, strict=True)
    assert_rows_equal(joined.cycles, rows)


def test_sigint_to_the_logger_is_ignored(tmp_path):
    path = tmp_path / "int.mcap"
    rows = make_rows(1000)
    w = LogWriter(path, CONFIG, {}, 1000.0)
    w.start()
    write_all(w, rows[:500], block=True)
    os.kill(w.logger_pid, signal.SIGINT)
    time.sleep(0.2)
    assert w.healthy()
    write_all(w, rows[500:], block=True)
    w.close()
    assert read_log(path, strict=True).salvage.cycles == 1000


def test_errors_are_log_errors_or_config_errors(tmp_path):
    with pytest.raises(LogError, match="does not exist"):
        LogWriter(tmp_path / "no" / "x.mcap", {}, {}, 1000.0).start()
    with pytest.raises(ConfigError, match="flush_interval_s"):
        LogWriter(tmp_path / "x.mcap", {}, {}, 1000.0, flush_interval_s=0)
    with pytest.raises(ConfigError, match="rate_hz"):
        LogWriter(tmp_path / "x.mcap", {}, {}, -1)
    with pytest.raises(ConfigError, match="compression"):
        LogWriter(tmp_path / "x.mcap", {}, {}, 1000.0, compression="gzip")
    w = LogWriter(tmp_path / "x.mcap", {}, {}, 1000.0)
    with pytest.raises(LogError, match="not started"):
        w.write_cycle(make_rows(1)[0])
    w.start()
    w.close()
    with pytest.raises(LogError, match="closed"):
        w.write_cycle(make_rows(1)[0])
    with pytest.raises(LogError, match="exists"):
        LogWriter(tmp_path / "x.mcap", {}, {}, 1000.0).start()
    LogWriter(tmp_path / "x.mcap", {}, {}, 1000.0, overwrite=True).start().close()


def test_logger_killed_makes_close_raise_and_the_file_salvages(tmp_path):
    path = tmp_path / "dead.mcap"
    rows = make_rows(2000)
    w = LogWriter(path, CONFIG, {}, 1000.0, flush_interval_s=0.05)
    w.start()
    write_all(w, rows[:1000], block=True)
    deadline = time.monotonic() + 60   # wait for the state (all 1000 flushed to the OS), not for a time
    while w.counts()["on_disk"] < 1000 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.counts()["on_disk"] == 1000
    pid = w.logger_pid
    assert w.check() is None
    os.kill(pid, signal.SIGKILL)
    w._proc.wait(30)
    reason = w.check()
    assert reason == f"{path}: logger process (pid {pid}) killed by SIGKILL"
    assert w.check() is None and not w.healthy()           # reported once
    assert write_all(w, rows[1000:]) == 0                   # from now on each record is counted as lost
    c = w.counts()
    assert (c["cycles"], c["on_disk"], c["lost"], c["dropped"]) == (2000, 1000, 1000, 1000)
    assert w.summary_text().startswith(f"FAILED: {reason}; 1000 of 2000 cycles in the file, 1000 lost")
    with pytest.raises(LogError, match=r"killed by SIGKILL; 1000 of 2000 cycles in the file \(read back\), 1000 lost"):
        w.close()
    assert w.counts()["in_file"] == 1000
    log = read_log(path)
    assert not log.salvage.finalised and log.salvage.cycles == 1000
    assert "not finalised" in log.salvage.text
    with pytest.raises(LogError, match="not finalised"):
        read_log(path, strict=True)


def test_direct_writer_for_offline_use(tmp_path):
    path = tmp_path / "sim.mcap"
    rows = make_rows(3000, seed=5)
    with DirectLogWriter(path, CONFIG, {"mode": "simulate"}, 1000.0, rotate_s=2.0) as w:
        w.event(0, 0.0, "state", "track")
        assert write_all(w, rows) == 3000
    assert w.dropped == 0
    assert [p.name for p in w.paths] == ["sim.mcap", "sim.001.mcap"]
    log = read_log(path, all_parts=True, strict=True)
    assert_rows_equal(log.cycles, rows)
    assert log.events[0].text == "track" and log.metadata["fivebar_rt"]["mode"] == "simulate"


def test_config_from_frozen_dataclasses_becomes_yaml(tmp_path):
    import dataclasses
    import enum
    import types

    class Mode(enum.Enum):
        A = "a"

    @dataclasses.dataclass(frozen=True)
    class Gains:
        lam: tuple = (1.0, 2.0)
        table: types.MappingProxyType = dataclasses.field(
            default_factory=lambda: types.MappingProxyType({"k": np.float64(0.5)}))
        mode: Mode = Mode.A
        where: object = tmp_path

    path = tmp_path / "cfg.mcap"
    with DirectLogWriter(path, {"gains": Gains(), "fn": len, "arr": np.arange(3)}, {}, 1000.0) as w:
        write_all(w, make_rows(2))
    cfg = read_log(path).config
    assert cfg["gains"] == {"lam": [1.0, 2.0], "table": {"k": 0.5}, "mode": "a", "where": str(tmp_path)}
    assert cfg["arr"] == [0, 1, 2] and cfg["fn"].startswith("<builtin_function_or_method>")


def test_flags_survive_round_trip(tmp_path):
    path = tmp_path / "flags.mcap"
    rows = make_rows(4)
    flags = [0, int(Flag.SATURATED_2 | Flag.FAULT) | phase_flags(Phase.TRACK),
             phase_flags(Phase.STOP) | int(Flag.LOG_OVERFLOW), int(Flag.TPDO_MISSING_5)]
    for r, f in zip(rows, flags):
        r[-1] = f
    with DirectLogWriter(path, {}, {}, 1000.0) as w:
        write_all(w, rows)
    got = read_log(path)["flags"]
    assert list(got) == flags
    from fivebar_rt.log import phase_of

    assert list(phase_of(got)) == [0, Phase.TRACK, Phase.STOP, 0]


def test_a_failed_rotation_leaves_the_sink_failed_and_the_parts_before_it_intact(tmp_path):
    # The part after next cannot be created (a directory holds its name): that rotation is a LogError naming
    # the file, and so is every record after it, never an AttributeError or a part written past the gap.
    path = tmp_path / "sim.mcap"
    (tmp_path / "sim.002.mcap").mkdir()
    rows = make_rows(2100, seed=3)
    w = DirectLogWriter(path, CONFIG, {}, 1000.0, rotate_s=1.0).start()
    assert write_all(w, rows[:2000]) == 2000          # cycles 0..1999: parts 0 and 1
    for row in rows[2000:2003]:                       # t = 2.0 s rotates into sim.002.mcap
        with pytest.raises(LogError, match="sim.002.mcap"):
            w.write_cycle(row)
    w.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim.001.mcap", "sim.002.mcap", "sim.mcap"]
    (tmp_path / "sim.002.mcap").rmdir()
    log = read_log(path, all_parts=True, strict=True)
    assert_rows_equal(log.cycles, rows[:2000])
