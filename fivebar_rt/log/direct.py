"""`DirectLogWriter`: LogWriter's API, writing synchronously in the calling thread."""
from __future__ import annotations

import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .record import CDR_HEADER, CYCLE_STRUCT, saturated
from .sink import LogError, McapSink, checked_settings, config_yaml


class DirectLogWriter:
    """Same API as LogWriter, writing synchronously in the calling thread.

    For the offline simulator and tools: never drops, no process, deterministic.
    Never use it in the real-time loop (chunk compression stalls for ms).
    """

    def __init__(self, path, config: Mapping | Any, metadata: Mapping[str, str], rate_hz: float,
                 flush_interval_s: float = 1.0, rotate_mb: float | None = None,
                 rotate_s: float | None = None, capacity: int = 16384, *, keep_mb: float | None = None,
                 compression: str = "zstd", chunk_kib: int = 1024, fsync: bool = False,
                 scene_hz: float = 20.0, linkage=None, overwrite: bool = False, **_ignored):
        self.settings = checked_settings("DirectLogWriter", rate_hz, flush_interval_s=flush_interval_s,
                                          rotate_mb=rotate_mb, rotate_s=rotate_s, keep_mb=keep_mb, capacity=capacity,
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

    def start(self) -> DirectLogWriter:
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
        try:
            data = self._pack(CDR_HEADER, *values)
        except OverflowError:   # a finite value beyond a float32 field's range
            data = self._pack(CDR_HEADER, *saturated(values))
        self._sink.cycle(data, int(values[0]), float(values[1]))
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
        return [p for p in self._sink.paths if p not in self._sink.deleted] or [self.path]

    def healthy(self) -> bool:
        return self._started and not self._closed

    def check(self) -> str | None:
        return None   # writes in the caller's thread: a failure raises there

    @property
    def failure(self) -> str | None:
        return None

    def counts(self) -> dict:
        n = self._sink.cycles_total
        return {"cycles": n, "written": n, "on_disk": self._sink.durable_cycles, "pending": 0, "dropped": 0,
                "lost": 0, "failed": None, "in_file": None}

    def summary_text(self) -> str:
        return "0 records dropped"

    def close(self) -> None:
        if self._closed or not self._started:
            self._closed = True
            return
        self._closed = True
        self._sink.close("closed", 0)
