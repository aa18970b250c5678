"""What a person reads of a running or finished daemon: `fivebar-rt status` and the summary.

Formatting only, from the daemon's state (loop.Daemon) and its hardware's own account of itself; built
on the loop's thread when asked (status: ≈ 50–100 µs, in the cycle's slack) or after the loop (summary).
"""
from __future__ import annotations

import math
import os
import time

from . import __version__
from .log import Phase
from .sequence import STATE_NAMES

STATUS_WINDOW_CYCLES = 1000        # `status` percentiles: the last second at 1 kHz (≈ 50 µs to compute)


def status(daemon) -> dict:
    """What `fivebar-rt status` shows."""
    d = daemon
    stats, hardware, step, ref, phase = d.stats, d.hardware, d.step, d.step.ref, d.seq.phase
    timing: dict = {"window_cycles": min(STATUS_WINDOW_CYCLES, stats.cycles, stats.capacity)}
    for metric, figures in stats.recent_summary(STATUS_WINDOW_CYCLES).items():
        timing[metric] = {k: v / 1e3 for k, v in figures.items()}
    moving = phase == Phase.APPROACH or phase == Phase.TRACK
    tracking = phase == Phase.TRACK
    axis2, axis5 = hardware.feedback.axes
    fault = None
    if d.fault is not None:
        fault = {"name": d.fault.name, "class": d.fault.fault_class.name,
                 "exit_code": int(d.fault.fault_class), "reason": d.stop_request, "detail": d.fault_detail}
    elif d.refused is not None:
        fault = {"name": d.refused.name, "class": d.refused.name, "exit_code": int(d.refused),
                 "reason": d.stop_request, "detail": ""}
    return {
        "state": STATE_NAMES[phase], "pid": os.getpid(), "version": __version__,
        "uptime_s": (time.monotonic_ns() - d.started_ns) / 1e9, "rate_hz": d.config.loop.rate_hz,
        "config": d.config.source, "bus": d.bus_text,
        "controller": d.config.controller,
        "trajectory": {"kind": d.path.config.kind, "phase": STATE_NAMES[phase],
                       "t_s": (d.cycle - d.seq.track_start_cycle) * d.period_s if tracking else None,
                       "duration_s": d.duration_s},
        "cycle": d.cycle, "cycles": stats.cycles, "missed_deadlines": d.clock.missed,
        "overruns": {"late_wake": stats.overruns["late_wake"], "slow_cycle": stats.overruns["slow_cycle"],
                     "streak": stats.overrun_streak},
        "timing_us": timing,
        "tracking": {"error_mm": math.hypot(step.x - ref.x, step.y - ref.y) * 1e3 if moving else None,
                     "rms_mm": d.tracking_rms_mm, "max_mm": d.error_max * 1e3 if d.error_n else None,
                     "tracked_s": d.tracked_s},
        "joints": {"th2_deg": math.degrees(axis2.angle_rad), "th5_deg": math.degrees(axis5.angle_rad),
                   "tau2_nm": d.tau2, "tau5_nm": d.tau5},
        "drives": hardware.drive_status(),
        "bus_frames": hardware.traffic(),
        "fault": fault, "stop_request": d.stop_request,
        "calibration": d.calibration_note,
        "log": None if d.log is None else d.log.counts(),   # dropped, lost, failed, ...
        "socket": None if d.server is None else {
            "path": d.server.path, "requests": d.server.requests, "errors": d.server.errors,
            "busiest_us": d.server.busiest_ns / 1e3},
    }


def summary_text(daemon, outcome) -> str:
    """The lines `fivebar-rt run` prints when it ends: outcome, cycles, timing, tracking, bus, log."""
    d = daemon
    s = d.stats.summary()
    us = lambda m, q: s[m][q] / 1e3  # noqa: E731
    rms = d.tracking_rms_mm
    lines = [
        f"stopped: {outcome.reason} (exit code {outcome.exit_code})",
        f"cycles: {s['cycles']} at {d.config.loop.rate_hz:g} Hz, tracked {d.tracked_s:.2f} s; "
        f"overruns: {s['overruns']['late_wake']} late wake, {s['overruns']['slow_cycle']} slow cycle; "
        f"missed deadlines: {d.clock.missed}",
        "timing (µs)" + "".join(f" {q:>9}" for q in ("median", "p99", "p99.9", "max")),
    ]
    for metric in ("wake_late", "wait", "compute", "total") + (("log",) if d.log is not None else ()):
        if not s["cycles"]:
            lines.append("  no cycles timed yet")
            break
        # a space before each column: a value past 1 s (7 digits) widens its column, never joins the next
        lines.append(f"  {metric:<9}" + "".join(f" {us(metric, q):9.1f}" for q in ("median", "p99", "p999", "max")))
    lines.append("tracking error: no tracking yet" if rms is None else
                 f"tracking error: RMS {rms:.4f} mm, max {d.error_max * 1e3:.4f} mm")
    lines.append(d.hardware.traffic_text())
    if d.log is not None:
        lines.append(f"log: {d.log.summary_text()}")
    return "\n".join(lines)
