"""The logger process: takes records off the ring, writes them with McapSink.

A separate process (a fresh interpreter started by LogWriter.start), SCHED_OTHER,
ignoring SIGINT (a Ctrl-C to the process group must not cut the log short): it
finishes when the producer closes the ring, when the producer dies
(re-parenting noticed via getppid), or a few seconds after a SIGTERM of its
own. Every path ends with a finalised file.
"""
from __future__ import annotations

import os
import pickle
import signal
import sys
import time

from .record import CYCLE_SIZE
from .ring import (
    CDR_TAG,
    CLOSED,
    CYC_T,
    DROPPED,
    DURABLE,
    EVT,
    EVT_TAG,
    EVT_TEXT_MAX,
    FAILED,
    FINISHED,
    HEADER_BYTES,
    LIVE_PORT,
    PART,
    RUNNING,
    SLOT,
    STATE,
    TAG,
    WRITTEN,
    R,
    W,
    attach,
    set_error,
)
from .sink import LogError, LogSettings, McapSink

_TERM_GRACE_S = 3.0
_POLL_S = 0.004
_BATCH = 512


def main() -> None:
    """Entry point of the logger process: parameters arrive pickled on stdin."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # past RLIMIT_FSIZE: an EFBIG error to report, not a silent death
    term = []
    signal.signal(signal.SIGTERM, lambda *_: term.append(time.monotonic()))
    params = pickle.load(sys.stdin.buffer)
    region = attach(params["shm_name"])   # not shared_memory: its tracker would unlink the producer's segment
    buf = memoryview(region)
    hdr = buf[:HEADER_BYTES].cast("Q")
    try:
        _run_logger(buf, hdr, params, term)
    finally:
        hdr.release()
        buf.release()
        region.close()


def _run_logger(buf, hdr, params: dict, term: list) -> None:
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if params["cpu_affinity"]:
            os.sched_setaffinity(0, params["cpu_affinity"])
    except OSError:
        pass
    settings = LogSettings(**params["settings"])
    sink = McapSink(params["path"], config_yaml=params["config_yaml"], metadata=params["metadata"],
                    rate_hz=params["rate_hz"], settings=settings, run_id=params["run_id"],
                    overwrite=params["overwrite"], linkage=params["linkage"])
    try:
        sink.open()
    except (LogError, OSError) as exc:
        set_error(buf, hdr, str(exc))
        hdr[STATE] = FAILED
        return
    _start_live_view(sink, settings, params["rate_hz"], hdr)
    hdr[STATE] = RUNNING
    cap = params["capacity"]
    parent = params["parent_pid"]
    base = HEADER_BYTES
    unpack_tag = TAG.unpack_from
    unpack_ct = CYC_T.unpack_from
    unpack_evt = EVT.unpack_from
    r = hdr[R]
    reason = "closed"
    stop_at = None  # once the end is decided: the last index to write
    try:
        while True:
            w = hdr[W] if stop_at is None else stop_at
            if w > r:
                end = min(w, r + _BATCH)
                while r < end:
                    off = base + (r % cap) * SLOT
                    tag = unpack_tag(buf, off)[0]
                    if tag == CDR_TAG:
                        cycle, t = unpack_ct(buf, off + 4)
                        sink.cycle(bytes(buf[off:off + CYCLE_SIZE]), cycle, t, hdr[DROPPED])
                    elif tag == EVT_TAG:
                        _, cycle, t, code, nk, nt, kb, tb = unpack_evt(buf, off)
                        text = tb[:min(nt, EVT_TEXT_MAX)].decode("utf-8", "ignore")
                        if nt > EVT_TEXT_MAX:
                            text += f" ...[truncated, {nt} bytes]"
                        sink.event(cycle, t, kb[:nk].decode("utf-8", "ignore"), text, code)
                    else:
                        sink.event(0, float("nan"), "log_error", f"corrupt ring slot {r} (tag {tag!r})", 0)
                    r += 1
                hdr[R] = r
                hdr[WRITTEN] = sink.cycles_total
                hdr[DURABLE] = sink.durable_cycles
                if sink.part != hdr[PART]:
                    hdr[PART] = sink.part
                now = time.monotonic()
                sink.maybe_flush(now)  # also under a standing backlog
                if w > r:
                    continue
            if stop_at is not None:
                break  # everything up to stop_at is written
            now = time.monotonic()
            sink.maybe_flush(now)
            hdr[DURABLE] = sink.durable_cycles
            # The producer publishes its last index before the flag, and a dead
            # producer writes no more: in each case hdr[W] read now is final.
            # After a SIGTERM the producer may still be writing: stop there anyway.
            if hdr[CLOSED]:
                reason, stop_at = "closed", hdr[W]
            elif os.getppid() != parent:
                reason, stop_at = "producer died", hdr[W]
            elif term and now - term[0] >= _TERM_GRACE_S:
                reason, stop_at = "SIGTERM", hdr[W]
            else:
                time.sleep(_POLL_S)
        sink.close(reason, int(hdr[DROPPED]))
    except BaseException as exc:  # disk full, ...: report, leave a salvageable file
        set_error(buf, hdr, f"{sink.paths[-1] if sink.paths else params['path']}: logger failed: "
                             f"{type(exc).__name__}: {exc}")
        hdr[DURABLE] = sink.durable_cycles
        hdr[STATE] = FAILED
        try:
            sink.close(f"error: {type(exc).__name__}", int(hdr[DROPPED]))
        except BaseException:
            pass
        return
    hdr[WRITTEN] = hdr[DURABLE] = sink.cycles_total
    hdr[PART] = sink.part
    hdr[STATE] = FINISHED


def _start_live_view(sink: McapSink, settings: LogSettings, rate_hz: float, hdr) -> None:
    """Serve the live view from this process if log.live_port is set; one that cannot start is an event,
    not a failed log."""
    port = settings.live_port
    if port is None:
        return
    from .live import LiveView, LiveViewError
    try:
        live = sink.live = LiveView(settings.live_host, port, settings.live_hz, rate_hz)
    except LiveViewError as exc:
        sink.event(0, float("nan"), "info", f"live view not started: {exc}", 0)
        return
    hdr[LIVE_PORT] = live.port
