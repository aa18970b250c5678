"""log.keep_mb: the oldest finished parts of a run are deleted at rotation, each deletion an `info` event."""
import re

import numpy as np
import pytest

from fivebar_rt.config import ConfigError
from fivebar_rt.log import CYCLE_FIELDS, DirectLogWriter, LogWriter, read_log
from fivebar_rt.log.reader import log_parts
from fivebar_rt.log.sink import LogSettings

KEEP_MB, ROTATE_MB = 1.0, 0.2
N = 24_000    # ≈ 3 MB of noisy records: a dozen parts of 0.2 MB


def noisy_rows(n):
    rng = np.random.default_rng(7)
    noise = rng.normal(0, 1, (n, len(CYCLE_FIELDS))).tolist()
    rows = []
    for i in range(n):
        row = [float(np.float32(v)) for v in noise[i]]   # float32-representable, incompressible
        row[0], row[1] = i, i * 1e-3
        row[24] = row[25] = 0x1237
        row[30] = 0
        rows.append(row)
    return rows


@pytest.mark.parametrize("writer", [DirectLogWriter, LogWriter])
def test_oldest_parts_deleted_past_keep_mb_with_an_event_each(tmp_path, writer):
    path = tmp_path / "run.mcap"
    rows = noisy_rows(N)
    with writer(path, {"log": "keep"}, {}, 1000.0, rotate_mb=ROTATE_MB, keep_mb=KEEP_MB, chunk_kib=32) as w:
        for row in rows:
            w.write_cycle(row, block=True)
    parts = log_parts(path)
    assert w.paths == parts            # the writer lists the files still there
    first = 0 if parts[0] == path else int(parts[0].name.split(".")[1])
    assert first >= 3, f"only parts from {first} on should be left of ≈ 12"
    assert not path.exists() and all(not (tmp_path / f"run.{k:03d}.mcap").exists() for k in range(1, first))
    finished = parts[:-1]
    kept = sum(p.stat().st_size for p in finished)
    assert kept <= KEEP_MB * 1e6

    log = read_log(path, all_parts=True, strict=True)
    deletions = [e for e in log.events if e.kind == "info" and "deleted" in e.text]
    # one event per deleted part, oldest first, naming the file and its size in bytes; each is written
    # to the part opened at that rotation, so the parts kept hold the events of the latest deletions
    named = [re.match(r"(\S+): deleted, (\d+) bytes", e.text) for e in deletions]
    gone = [str(tmp_path / ("run.mcap" if k == 0 else f"run.{k:03d}.mcap")) for k in range(first)]
    assert named and [m.group(1) for m in named] == gone[len(gone) - len(named):]
    sizes = [int(m.group(2)) for m in named]
    assert [e.code for e in deletions] == sizes and all(0.15e6 < s < 0.4e6 for s in sizes)
    # no more than needed: the last part deleted did not fit beside those kept then (a subset of those
    # kept now) and the new part (a header and the config: < 10 kB)
    assert kept + sizes[-1] > KEEP_MB * 1e6 - 10_000
    # what is left reads back exactly, from the first cycle of the first part kept
    start = int(log["cycle"][0])
    assert np.array_equal(log["cycle"], np.arange(start, N))
    assert np.array_equal(log["th2"], np.array([r[2] for r in rows[start:]]))
    assert log.salvage.ok and log.salvage.cycle_gaps == 0


def test_keep_mb_is_checked_against_the_rotation():
    with pytest.raises(ConfigError, match=r"fivebar.yaml: log.keep_mb: needs rotate_mb or rotate_s"):
        LogSettings.from_mapping({"keep_mb": 100}, "fivebar.yaml")
    with pytest.raises(ConfigError, match=r"log.keep_mb: at least rotate_mb \(50 MB\).*got 10"):
        LogSettings.from_mapping({"keep_mb": 10, "rotate_mb": 50}, "fivebar.yaml")
    with pytest.raises(ConfigError, match=r"log.keep_mb: expected .* in \[1, 1e\+09\] MB or null, got 0.5"):
        LogSettings.from_mapping({"keep_mb": 0.5, "rotate_s": 60}, "fivebar.yaml")
    assert LogSettings.from_mapping({"keep_mb": 2000, "rotate_s": 600}, "fivebar.yaml").keep_mb == 2000
