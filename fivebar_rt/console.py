"""Printing that cannot fail: the one place a closed stdout/stderr is handled.

`fivebar-rt run ... | head -5` closes the daemon's stdout (and with `2>&1` its
stderr) while the robot moves; nothing in the stop sequence may depend on
being able to print. A write to a closed pipe or a gone terminal (EPIPE,
EIO, ...) is dropped and the stream's descriptor is pointed at /dev/null, so
later writes and the interpreter's final flush are quiet too (the usual
convention of a Unix tool whose reader went away).
"""
from __future__ import annotations

import os
import sys
from typing import TextIO


def write(text: str, stream: TextIO | None = None) -> bool:
    """`text` and a newline to `stream` (default stdout), flushed; False if the reader is gone."""
    stream = sys.stdout if stream is None else stream
    try:
        stream.write(text + "\n")
        stream.flush()
        return True
    except (OSError, ValueError):      # BrokenPipeError, EIO from a hung-up tty; ValueError: stream closed
        silence(stream)
        return False


def out(text: str) -> bool:
    """A line of results on stdout."""
    return write(text, sys.stdout)


def err(text: str) -> bool:
    """A line of diagnostics on stderr (the daemon's `say`)."""
    return write(text, sys.stderr)


def silence(stream: TextIO) -> None:
    """Point `stream`'s descriptor at /dev/null: its buffered rest and every later write go nowhere."""
    try:
        fd = stream.fileno()
    except (OSError, ValueError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)
