"""A producer process writing at ~1 kHz, then killed: what the file keeps."""
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from fivebar_rt.log import LogError, read_log

REPO = Path(__file__).resolve().parent.parent
RATE = 1000.0

PRODUCER = textwrap.dedent("""
    import math, os, signal, struct, sys, time
    from fivebar_rt.log import CYCLE_FIELDS, LogWriter
    # a shell's background job inherits SIGINT ignored. As the daemon's, this handler asks the loop to stop
    # between cycles: an exception raised mid-cycle could land after a record is handed over, before it is counted
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(True))
    path, flush, progress = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    w = LogWriter(path, {"test": "crash"}, {}, 1000.0, flush_interval_s=flush)
    w.start()
    fd = os.open(progress, os.O_RDWR | os.O_CREAT)
    print(w.logger_pid, flush=True)
    vals = [0.0] * len(CYCLE_FIELDS)
    vals[24] = vals[25] = 0x1237
    vals[30] = 0
    i = 0
    start = time.monotonic()
    try:
        while not stop:
            vals[0] = i
            vals[1] = i * 1e-3
            vals[2] = math.sin(i * 1e-3)
            w.write_cycle(vals)
            os.pwrite(fd, struct.pack("<q", i), 0)  # last cycle handed over
            i += 1
            delay = start + i * 1e-3 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.01:   # after a host stall, as the daemon's clock: no burst of the cycles missed
                start -= delay
    finally:
        w.close()
        os.pwrite(fd, struct.pack("<q", -(i + 1)), 8)  # closed cleanly after i records
""")


class Producer:
    def __init__(self, tmp_path, flush=0.25):
        self.path = tmp_path / "crash.mcap"
        self.progress = tmp_path / "progress"
        self.progress.write_bytes(bytes(16))
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen([sys.executable, "-c", PRODUCER, str(self.path), str(flush), str(self.progress)],
                                     stdout=subprocess.PIPE, cwd=REPO, env=env, start_new_session=True)
        line = self.proc.stdout.readline()
        assert line.strip(), "producer did not start"
        self.logger = int(line)

    def last(self) -> int:
        return struct.unpack("<q", self.progress.read_bytes()[:8])[0]

    def closed_after(self) -> int:
        return -struct.unpack("<q", self.progress.read_bytes()[8:16])[0] - 1

    def wait_for(self, cycles: int, timeout=30.0):
        deadline = time.monotonic() + timeout
        while self.last() < cycles:
            assert time.monotonic() < deadline, "producer too slow"
            assert self.proc.poll() is None, "producer died"
            time.sleep(0.02)

    def wait_logger_gone(self, timeout=30.0):
        deadline = time.monotonic() + timeout
        while _alive(self.logger):
            assert time.monotonic() < deadline, "logger did not finish"
            time.sleep(0.02)

    def cleanup(self):
        for pid in (self.proc.pid, self.logger):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(10)


def _state(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return None


def _alive(pid: int) -> bool:
    return _state(pid) not in (None, "Z")  # a zombie has finished


def _stop(pid: int, timeout=10.0) -> None:
    """SIGSTOP, returning once the process is stopped (kill() returns before a process on another core has stopped)."""
    os.kill(pid, signal.SIGSTOP)
    deadline = time.monotonic() + timeout
    while _state(pid) not in ("T", "t"):
        assert time.monotonic() < deadline, f"process {pid} did not stop"
        time.sleep(0.001)


@pytest.fixture
def producer(tmp_path):
    made = []

    def make(**kw):
        made.append(Producer(tmp_path, **kw))
        return made[-1]

    yield make
    for p in made:
        p.cleanup()


def _check_prefix(log, upto=None):
    cycles = log["cycle"]
    assert np.array_equal(cycles, np.arange(len(cycles)))
    assert np.allclose(log["th2"], np.sin(cycles * 1e-3))
    if upto is not None:
        assert len(cycles) == upto


def test_kill9_of_producer_and_logger_salvages_to_within_the_flush_interval(producer):
    flush = 0.25
    p = producer(flush=flush)
    p.wait_for(1500)
    # stopped first, `last` is what the producer handed over by the logger's kill, however long this process
    # stalls between the steps (killed first, the logger would leave the producer writing on until `last` is read)
    _stop(p.proc.pid)
    last = p.last()
    os.kill(p.logger, signal.SIGKILL)
    os.kill(p.proc.pid, signal.SIGKILL)
    p.proc.wait(10)
    log = read_log(p.path)
    rep = log.salvage
    assert not rep.finalised
    # records still in the ring / the logger's poll interval (150), and a logger starved for 250 ms while the
    # producer runs on (at 1 kHz)
    slack = 150 + 250
    assert rep.cycles >= last + 1 - flush * RATE - slack, rep.text
    assert rep.cycles <= last + 2  # the record in flight (stopped between write_cycle and its progress write)
    _check_prefix(log)
    assert "file not finalised: recovered" in rep.text and "up to t=" in rep.text
    assert log.config == {"test": "crash"}


def test_kill9_of_producer_only_the_logger_drains_and_finalises(producer):
    p = producer()
    p.wait_for(1200)
    os.kill(p.proc.pid, signal.SIGKILL)
    p.proc.wait(10)
    last = p.last()
    p.wait_logger_gone()
    log = read_log(p.path, strict=True)
    assert log.salvage.end_reason == "producer died"
    assert last + 1 <= len(log) <= last + 2  # the record in flight may or may not be published
    _check_prefix(log)


def test_sigterm_of_producer_finalises(producer):
    p = producer()
    p.wait_for(800)
    os.kill(p.proc.pid, signal.SIGTERM)  # default action: the producer dies without close()
    p.proc.wait(10)
    p.wait_logger_gone()
    log = read_log(p.path, strict=True)
    assert log.salvage.ok and len(log) >= p.last() + 1
    _check_prefix(log)


def test_sigint_to_the_process_group_finishes_cleanly(producer):
    """Ctrl-C reaches producer and logger: the logger ignores it, the producer closes."""
    p = producer()
    p.wait_for(800)
    os.killpg(p.proc.pid, signal.SIGINT)
    p.proc.wait(30)
    assert not _alive(p.logger)
    n = p.closed_after()
    log = read_log(p.path, strict=True)
    assert log.salvage.end_reason == "closed"
    _check_prefix(log, upto=n)


def test_sigterm_of_logger_alone_finalises_after_its_grace(producer):
    p = producer()
    p.wait_for(500)
    os.kill(p.logger, signal.SIGTERM)
    p.wait_logger_gone()
    log = read_log(p.path, strict=True)
    assert log.salvage.end_reason == "SIGTERM" and len(log) >= 500
    _check_prefix(log)
    # the producer keeps running; its writes are dropped once the ring is full
    assert p.proc.poll() is None


def test_unreadable_partial_file_from_a_fresh_kill_is_a_log_error(tmp_path):
    path = tmp_path / "early.mcap"
    path.write_bytes(b"\x89MCAP0\r\n\x01")
    with pytest.raises(LogError, match="early.mcap"):
        read_log(path)
