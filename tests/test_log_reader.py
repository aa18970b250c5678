"""Salvage: truncated, cut, corrupted and foreign files give a report or one LogError."""
import math
import os
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fivebar_rt.log import CYCLE_FIELDS, DirectLogWriter, LogError, LogWriter, read_log
from fivebar_rt.log.reader import MAGIC

N = 6000


def _rows(n):
    rows = []
    for i in range(n):
        row = [i, i * 1e-3] + [math.sin(i * 1e-3 * (k + 1)) for k in range(22)] + [0x1237, 0x0637]
        row += [12.5, 900.0, 35.25, 1000.0, 0x80]
        rows.append(row)
    return rows


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A finalised file: small chunks so a cut lands between several of them."""
    path = tmp_path_factory.mktemp("good") / "good.mcap"
    rows = _rows(N)
    with DirectLogWriter(path, {"a": 1}, {}, 1000.0, chunk_kib=32) as w:
        w.event(0, 0.0, "state", "track")
        vals = [0] * len(CYCLE_FIELDS)
        for i, row in enumerate(rows):
            vals[:] = row
            w.write_cycle(vals)
            if i == 3000:
                w.event(i, i * 1e-3, "emcy", "axis 5: 0x7500 communication", 0x7500)
    ref = read_log(path, strict=True)
    assert ref.salvage.chunks > 10
    return path, path.read_bytes(), ref


def _consistent(log, ref):
    """Whatever was recovered is exactly what was written, in order."""
    cyc = log["cycle"].astype(np.int64)
    assert np.all(np.diff(cyc) > 0)
    assert np.all((0 <= cyc) & (cyc < N))
    want = ref.cycles[cyc]
    for name, _ in CYCLE_FIELDS:
        got, exp = np.ascontiguousarray(log[name]), np.ascontiguousarray(want[name])
        assert np.array_equal(got.view(np.uint8), exp.view(np.uint8)), name
    return cyc


def test_finalised_file_is_ok(good):
    path, _, ref = good
    assert ref.salvage.ok and ref.salvage.finalised and ref.salvage.cycles == N
    assert [e.kind for e in ref.events] == ["state", "emcy"] and ref.events[1].code == 0x7500
    assert ref.salvage.text.startswith("complete: 6000 cycles up to t=5.999 s")
    assert str(ref.salvage).startswith(str(path))


@pytest.mark.parametrize("cut", [9, 40, 300, 1000, 5000, 20000, 50000, 0.5, 0.8, 0.95, 0.999, -8, -1])
def test_truncated_files_recover_complete_chunks(good, tmp_path, cut):
    _, data, ref = good
    n = cut if isinstance(cut, int) and cut > 0 else (len(data) + cut if isinstance(cut, int) else int(len(data) * cut))
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:n])
    try:
        log = read_log(path)
    except LogError as exc:
        assert str(exc).startswith(str(path))
        assert n < 2000  # only a cut before any cycle data may be unreadable
        return
    rep = log.salvage
    assert not rep.finalised and not rep.ok
    cyc = _consistent(log, ref)
    assert np.array_equal(cyc, np.arange(len(cyc)))  # a prefix, no holes
    assert "file not finalised: recovered" in rep.text
    if n < len(data) * 0.9:
        assert "discarded" in rep.text
    with pytest.raises(LogError, match="not finalised"):
        read_log(path, strict=True)


def _summary_start(data: bytes) -> int:
    """Where the summary section begins: the footer (last 37 bytes before the magic) says."""
    foot = len(data) - 8 - 29
    assert data[foot] == 2 and data[-8:] == MAGIC
    return int.from_bytes(data[foot + 9:foot + 17], "little")


def test_a_cut_that_loses_only_the_summary_keeps_every_cycle(good, tmp_path):
    _, data, ref = good
    path = tmp_path / "nosummary.mcap"
    start = _summary_start(data)
    assert len(data) - start > 1000   # a real summary (chunk indexes, statistics) is cut away
    path.write_bytes(data[:start])
    log = read_log(path)
    assert not log.salvage.finalised
    assert np.array_equal(_consistent(log, ref), np.arange(N))   # every cycle, nothing else lost
    assert len(log.events) == 2


def test_a_damaged_first_chunk_costs_that_chunk_only(good, tmp_path):
    """The writer puts schemas and channels only in the first chunk: the summary section's copies
    let the later chunks be read (before, one flipped byte there lost every cycle)."""
    from mcap.reader import make_reader

    _, data, ref = good
    with open(ref.paths[0], "rb") as f:     # the stock reader's view of the first chunk
        reader = make_reader(f)
        first = reader.get_summary().chunk_indexes[0]
        in_first = sum(1 for _, channel, m in reader.iter_messages(topics=["/fivebar/cycle"])
                       if first.message_start_time <= m.log_time <= first.message_end_time)
    assert 0 < in_first < N // 5
    buf = bytearray(data)
    buf[first.chunk_start_offset + first.chunk_length // 2] ^= 0x01
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(buf))
    log = read_log(path)
    assert log.salvage.finalised and log.salvage.bad_chunks == 1
    assert np.array_equal(_consistent(log, ref), np.arange(in_first, N))
    assert "damaged chunk" in log.salvage.text


def test_hole_in_the_middle_resyncs_on_the_next_chunk(good, tmp_path):
    _, data, ref = good
    a, b = len(data) // 3, len(data) // 3 + 7777
    path = tmp_path / "hole.mcap"
    path.write_bytes(data[:a] + data[b:])
    log = read_log(path)
    cyc = _consistent(log, ref)
    assert len(cyc) > N // 2 and cyc[-1] == N - 1  # data after the hole is back
    assert log.salvage.cycle_gaps >= 1 and log.salvage.missing_cycles > 0
    assert "skipped" in log.salvage.text or "damaged" in log.salvage.text
    assert log.salvage.finalised  # the footer after the hole is intact


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_random_corruption_never_escapes_as_a_traceback(good, tmp_path, data):
    _, raw, ref = good
    buf = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 20))):
        pos = data.draw(st.integers(8, len(buf) - 1))
        buf[pos] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        start = data.draw(st.integers(8, len(buf) - 1))
        length = data.draw(st.integers(1, 5000))
        buf[start:start + length] = os.urandom(min(length, len(buf) - start))
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(buf))
    try:
        log = read_log(path)
    except LogError as exc:
        assert str(exc).startswith(str(path))
        return
    _consistent(log, ref)  # a CRC-checked chunk is either all right or discarded
    if bytes(buf) != raw and len(log) < N:
        assert log.salvage.problems


@pytest.mark.parametrize("content, message", [
    (b"", "empty file"),
    (MAGIC[:5], "truncated to 5 bytes"),
    (b"PK\x03\x04" + bytes(100), "not an MCAP file"),
    (bytes(random.Random(1).getrandbits(8) for _ in range(100_000)), "not an MCAP file"),
    (MAGIC + bytes(random.Random(2).getrandbits(8) for _ in range(100_000)), "no cycle data recoverable"),
    (MAGIC, "truncated right after the MCAP magic"),
])
def test_garbage_files_raise_one_clear_log_error(tmp_path, content, message):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogError) as err:
        read_log(path)
    text = str(err.value)
    assert text.startswith(str(path)) and message in text and "\n" not in text


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(LogError, match="cannot read"):
        read_log(tmp_path / "nope.mcap")
    with pytest.raises(LogError, match="cannot read"):
        read_log(tmp_path)


def test_foreign_mcap_without_our_channel(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        ch = w.register_channel("/other", "json", sid)
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    with pytest.raises(LogError, match="no /fivebar/cycle channel"):
        read_log(path)


def test_fields_selection_and_attribute_access(good):
    path, _, ref = good
    log = read_log(path, fields=["cycle", "t", "tau2"])
    assert log.fields == ("cycle", "t", "tau2")
    assert np.array_equal(log.tau2, ref["tau2"]) and np.array_equal(log.t, ref.t)
    with pytest.raises(LogError, match="no field"):
        read_log(path, fields=["nonsense"])


def test_logger_written_file_also_salvages_when_cut(tmp_path):
    path = tmp_path / "live.mcap"
    rows = _rows(3000)
    with LogWriter(path, {}, {}, 1000.0, chunk_kib=64) as w:
        vals = [0] * len(CYCLE_FIELDS)
        for r in rows:
            vals[:] = r
            w.write_cycle(vals, block=True)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    log = read_log(path)
    assert 0 < len(log) < 3000
    assert np.array_equal(log["cycle"], np.arange(len(log)))


def test_a_chunk_damaged_inside_is_discarded_whole_and_its_neighbours_kept(tmp_path):
    """Valid CRC, broken record framing in the middle: none of that chunk's cycles or events survive."""
    import struct
    import zlib
    path = tmp_path / "inner.mcap"
    with DirectLogWriter(path, {}, {}, 1000.0, chunk_kib=16, compression="none") as w:
        for row in _rows(600):
            w.write_cycle(row)
            if row[0] % 50 == 0:
                w.event(row[0], row[1], "info", f"at {row[0]}")
    data = bytearray(path.read_bytes())
    pos, chunks = 8, []
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 6:
            chunks.append(pos)
        pos += 9 + length
    # the first chunk with an event inside: break the record after that event, so cycles and the
    # event before the break have been parsed when the damage is found
    for victim in chunks[1:]:
        start, end, usize, crc = struct.unpack_from("<QQQI", data, victim + 9)
        (clen,) = struct.unpack_from("<I", data, victim + 9 + 28)
        records = victim + 9 + 32 + clen + 8
        q, lengths = records, []
        while q < records + usize:
            lengths.append((q, struct.unpack_from("<Q", data, q + 1)[0]))
            q += 9 + lengths[-1][1]
        sizes = [n for _, n in lengths]
        odd = [i for i, n in enumerate(sizes) if n != max(set(sizes), key=sizes.count)]
        if odd and 0 < odd[0] < len(lengths) - 2:
            break
    struct.pack_into("<Q", data, lengths[odd[0] + 1][0] + 1, 10**9)   # now runs past the chunk's end
    struct.pack_into("<I", data, victim + 9 + 24, zlib.crc32(bytes(data[records:records + usize])))
    path.write_bytes(bytes(data))
    log = read_log(path)
    kept = set(log["cycle"].tolist())
    assert log.salvage.bad_chunks == 1 and "damaged chunk" in log.salvage.text
    lost = set(range(600)) - kept
    assert lost and max(lost) - min(lost) + 1 == len(lost)        # one contiguous run: the victim chunk
    assert min(lost) > 0 and max(lost) < 599
    assert all(not (min(lost) <= e.cycle <= max(lost)) for e in log.events)
    assert [e.cycle for e in log.events] == [c for c in range(0, 600, 50) if c in kept]
