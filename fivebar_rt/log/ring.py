"""The shared-memory ring between the real-time thread and the logger process.

A header (one cache line per writer, u64 words) and fixed 256-byte slots,
single producer, single consumer. A cycle slot holds the finished CDR message
(it starts with the CDR header); an event slot starts with EVT_TAG.

The producer creates the segment with multiprocessing.shared_memory (its
resource tracker removes the segment if the producer is killed); the logger
maps the same file under /dev/shm directly, so that no second tracker unlinks
it when the logger exits.

The ring relies on x86-64 store ordering (TSO): a slot is written before the
index that publishes it, and the consumer reads the index before the slot.
"""
from __future__ import annotations

import mmap
import os
import struct

from .record import CDR_HEADER, CYCLE_SIZE

# Header: one cache line per writer. u64 slots (native, single 8-byte stores).
W = 0            # write index, producer
R = 8            # read index, consumer
DROPPED = 16     # producer: records dropped so far
CLOSED = 17      # producer: 1 once the last record is published
STATE = 24       # consumer: STARTING / RUNNING / FINISHED / FAILED
WRITTEN = 25     # consumer: cycle records written to the file
PART = 26        # consumer: current part number
ERRLEN = 27      # consumer: bytes of error text at ERR_OFF
DURABLE = 28     # consumer: cycle records in chunks handed to the OS (what survives the logger's death)
LIVE_PORT = 29   # consumer: the live view's bound TCP port (0: none)
ERR_OFF = 256
ERR_MAX = 768
HEADER_BYTES = 1024
STARTING, RUNNING, FINISHED, FAILED = 0, 1, 2, 3

SLOT = 256
EVT_TAG = b"EVT1"
# event slot: tag, cycle, t, code, stored kind bytes, original text bytes, kind, text
EVT = struct.Struct("<4s4xQdqHH28s192s")
EVT_KIND_MAX = 28
EVT_TEXT_MAX = 192
assert EVT.size == SLOT and CYCLE_SIZE <= SLOT
TAG = struct.Struct("<4s")
CYC_T = struct.Struct("<Qd")
CDR_TAG = CDR_HEADER


def slot_event(cycle, t, kind, text, code):
    kb = str(kind).encode("utf-8", "replace")[:EVT_KIND_MAX]
    tb = str(text).encode("utf-8", "replace")
    return (EVT_TAG, int(cycle), float(t), int(code), len(kb), min(len(tb), 0xFFFF), kb, tb[:EVT_TEXT_MAX])



def read_error(buf, hdr) -> str:
    n = int(hdr[ERRLEN])
    return bytes(buf[ERR_OFF:ERR_OFF + min(n, ERR_MAX)]).decode("utf-8", "replace") if n else ""


def set_error(buf, hdr, text: str) -> None:
    raw = text.encode("utf-8", "replace")[:ERR_MAX]
    buf[ERR_OFF:ERR_OFF + len(raw)] = raw
    hdr[ERRLEN] = len(raw)


def attach(name: str) -> mmap.mmap:
    """The consumer's mapping of the producer's segment (Linux: POSIX shared memory lives in /dev/shm)."""
    fd = os.open("/dev/shm/" + name.lstrip("/"), os.O_RDWR)
    try:
        return mmap.mmap(fd, os.fstat(fd).st_size)
    finally:
        os.close(fd)
