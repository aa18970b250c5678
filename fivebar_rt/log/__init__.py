"""Per-cycle MCAP logging off the real-time thread, and reading/salvaging logs.

    from fivebar_rt.log import CYCLE_FIELDS, Flag, LogWriter, LogReader, read_log, LogError

See docs/log-format.md for the file format and the flag bits, docs/log-benchmarks.md for the measurements.
"""
from .direct import DirectLogWriter
from .reader import Event, Log, LogReader, SalvageReport, log_parts, read_log
from .record import (
    CYCLE_FIELD_NAMES,
    CYCLE_FIELDS,
    CYCLE_INDEX,
    CYCLE_SIZE,
    CYCLE_TOPIC,
    CYCLE_UNITS,
    EVENT_KINDS,
    EVENT_TOPIC,
    PHASE_SHIFT,
    Flag,
    Phase,
    pack_cycle,
    phase_flags,
    phase_of,
    unpack_cycle,
)
from .sink import LogError, LogSettings, part_path
from .writer import LogWriter

__all__ = [
    "CYCLE_FIELDS", "CYCLE_FIELD_NAMES", "CYCLE_INDEX", "CYCLE_SIZE", "CYCLE_TOPIC", "CYCLE_UNITS",
    "EVENT_KINDS", "EVENT_TOPIC", "PHASE_SHIFT", "DirectLogWriter", "Event", "Flag", "Log",
    "LogError", "LogReader", "LogSettings", "LogWriter", "Phase", "SalvageReport", "log_parts",
    "pack_cycle", "part_path", "phase_flags", "phase_of", "read_log", "unpack_cycle",
]
