"""What the daemon sees of the drives: a hardware interface after ros2_control's SystemInterface.

The loop talks to `Hardware` only, in its own words, never a fieldbus's:

    per cycle        read(deadline_ns) -> Feedback, write(tau2, tau5)
    between cycles   enable(), quick_stop(), disable()   (each a target the drives walk to, one step per write)
                     health() -> the axes' Condition and stale count, power() -> Power
    set-up / end     boot(timeout_s), configure(), start(); shutdown()  (blocking; before and after the loop)
    for people       drain_events(), state_text(), drive_status(), traffic(), traffic_text()  (allocate: not per cycle
                     except drain_events, which runs only when `Feedback.events` holds something)

`fieldbus.Master` (CANopen CiA 402) is one implementation; tests/test_hardware.py drives the daemon through a
pure-Python fake. A second fieldbus (EtherCAT CiA 402, say) is a new module behind the same interface.
This module imports nothing from the package: the loop and the fieldbus both stand on it.
"""
from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from typing import Protocol


class Condition(enum.IntEnum):
    """An axis's health in neutral words; OK is 0 so `if condition:` means trouble."""
    OK = 0
    FAULT = 1            # the drive reports a fault (or is reacting to one)
    EMERGENCY = 2        # the drive sent an emergency message
    REBOOTED = 3         # the drive restarted while running (power cycle: its position count restarted)
    HEARTBEAT_LOST = 4   # the drive stopped saying it is alive


class Power(enum.IntEnum):
    """Where the drives' power stages are, all axes together."""
    CHANGING = 0         # not all in one of the states below (on the way, or mixed)
    ENABLED = 1          # every axis applies the torque written
    QUICK_STOPPED = 2    # every axis quick-stopped (braked, holding) or already disabled: ready for disable()
    DISABLED = 3         # every axis disabled or in fault: no torque


# Members are read-only properties: the daemon only reads them, and an implementation may hold each
# as a plain attribute or compute it (the master's AxisFeedback.condition).
class AxisHealth(Protocol):
    """One axis as `health()` reports it (the same objects every call: nothing allocated)."""
    @property
    def condition(self) -> Condition: ...      # checked first, in this priority
    @property
    def stale_cycles(self) -> int: ...         # consecutive cycles without fresh feedback
    @property
    def detail(self) -> str: ...               # a person's account of condition (or of the staleness), e.g. "node 2: no heartbeat"


class AxisReading(Protocol):
    @property
    def angle_rad(self) -> float: ...          # the motor angle, calibrated (absolute link angle)
    @property
    def torque_actual_nm(self) -> float: ...   # the drive's measured torque (0 if the drive does not report it)
    @property
    def statusword(self) -> int: ...           # the drive's raw status word, logged as it came
    @property
    def fresh(self) -> bool: ...               # this cycle's sample arrived before the deadline


class Feedback(Protocol):
    """What `read` returns: the same object every cycle."""
    @property
    def axes(self) -> Sequence[AxisReading]: ...
    @property
    def events(self) -> object: ...            # truthy while events wait for drain_events()


class Hardware(Protocol):
    def boot(self, timeout_s: float) -> None: ...
    def configure(self) -> None: ...
    def start(self) -> None: ...
    def shutdown(self) -> str | None: ...      # what the bus refused while stopping, one line; None: all taken

    def read(self, deadline_ns: int) -> Feedback: ...
    def write(self, *torques_nm: float) -> None: ...
    def enable(self) -> None: ...
    def quick_stop(self) -> None: ...
    def disable(self) -> None: ...
    def health(self) -> Sequence[AxisHealth]: ...
    def power(self) -> Power: ...

    @property
    def feedback(self) -> Feedback: ...
    def drain_events(self) -> Iterable[tuple[int, str]]: ...
    def state_text(self) -> str: ...
    def drive_status(self) -> list[dict]: ...
    def traffic(self) -> dict[str, int]: ...
    def traffic_text(self) -> str: ...
