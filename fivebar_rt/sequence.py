"""The phases of a run and their timing: enabling → approach → track → stop.

One `PhaseSequencer` per run, shared by the daemon (loop.Daemon, live) and
`replay --rerun` (on the logged cycles), so a re-run switches from the
approach to the path at the very cycle the daemon did and hands the control
step the same time `t`: the two can never drift apart. It counts cycles and
knows nothing of drives, logs or the control law. Transitions are decided
after a cycle ran, for the next one (`cycle` below is the next cycle's number).
"""
from __future__ import annotations

import math

from .log import Phase

STATE_NAMES = {Phase.NONE: "enabling", Phase.APPROACH: "approach", Phase.TRACK: "track", Phase.STOP: "stopping"}
_NONE, _APPROACH, _TRACK, _STOP = Phase.NONE, Phase.APPROACH, Phase.TRACK, Phase.STOP


class PhaseSequencer:
    def __init__(self, period_s: float, duration_s: float | None = None, enable_timeout_cycles: int = 0):
        self.period_s = period_s
        self.duration_s = duration_s             # tracking time, then stop (None: until asked)
        self.enable_timeout_cycles = enable_timeout_cycles
        self.phase = _NONE
        self.phase_start_cycle = 0
        self.motion_start_cycle: int | None = None   # first approach cycle: cycle 0 of the log
        self.track_start_cycle = 0                   # t = 0 of the log (planned when the approach starts)
        self.approach_cycles = 0
        self.stop_started_cycle: int | None = None

    def enter(self, phase: Phase, cycle: int) -> None:
        self.phase, self.phase_start_cycle = phase, cycle

    def begin_approach(self, cycle: int, approach_duration_s: float) -> None:
        self.approach_cycles = math.ceil(approach_duration_s / self.period_s)
        self.motion_start_cycle = cycle
        self.track_start_cycle = cycle + self.approach_cycles
        self.enter(_APPROACH, cycle)

    def begin_tracking(self, cycle: int) -> None:
        self.enter(_TRACK, cycle)

    def begin_stop(self, cycle: int) -> None:
        self.enter(_STOP, cycle)
        self.stop_started_cycle = cycle

    # --- timing -------------------------------------------------------------------------------
    def t(self, cycle: int) -> float:
        """The control step's time in the moving phase (from the phase's first cycle)."""
        return (cycle - self.phase_start_cycle) * self.period_s

    def enable_timed_out(self, cycle: int) -> bool:
        return self.phase == _NONE and cycle - self.phase_start_cycle > self.enable_timeout_cycles

    def approach_over(self, cycle: int) -> bool:
        return self.phase == _APPROACH and cycle - self.phase_start_cycle >= self.approach_cycles

    def duration_reached(self, cycle: int) -> bool:
        return self.phase == _TRACK and self.duration_s is not None \
            and (cycle - self.track_start_cycle) * self.period_s >= self.duration_s

    def stop_timed_out(self, cycle: int, timeout_cycles: int) -> bool:
        return self.phase == _STOP and cycle - self.phase_start_cycle >= timeout_cycles
