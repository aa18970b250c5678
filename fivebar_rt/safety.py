"""Limits and watchdogs checked every cycle, and what each fault means.

`Guard.check` runs after the control law and before the torques are sent; it
returns the first fault it finds (or None) without allocating. The drives'
health comes from `hardware.Hardware.health()` in neutral words (no fieldbus
here). The loop then runs the stop sequence: zero torque, quick stop,
disable, each confirmed by the hardware's `power()`, within
`stop_timeout_cycles`. Each class of fault
ends the daemon with its own exit code so scripts and systemd can tell them
apart.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from .config import Invalid, Range, checked
from .hardware import Condition
from .model.kinematics import singularity_measures


class FaultClass(enum.IntEnum):
    """Exit codes of `fivebar-rt run`, one per class of fault (0 = normal stop)."""
    NONE = 0
    USAGE = 2            # bad config or command line
    SETUP = 3            # the bus or a drive failed during boot/configure/enable
    TRAJECTORY = 4       # the path was refused before motion, or its reference became NaN/infinite
    CALIBRATION = 5      # not enabled: no valid encoder calibration (run `fivebar-rt calibrate`)
    DRIVE = 10           # a drive reported Fault or an EMCY
    COMMUNICATION = 11   # TPDOs missing, heartbeat lost, a drive rebooted
    MOTION = 12          # joint limit, following error, singularity margin, encoder jump
    TIMING = 13          # overrun streak: the loop cannot keep its deadline
    ESTOP = 14           # operator emergency stop
    LOG = 15             # the logger died or cannot write (log.on_failure: stop)


class Fault(enum.Enum):
    """(class, what it means). The loop reports the name, the text and the details."""
    DRIVE_FAULT = (FaultClass.DRIVE, "a drive is in Fault")
    EMCY = (FaultClass.DRIVE, "a drive sent an emergency (EMCY) frame")
    TPDO_MISSING = (FaultClass.COMMUNICATION, "no TPDO from a drive for too many cycles")
    HEARTBEAT_LOST = (FaultClass.COMMUNICATION, "a drive's heartbeat timed out")
    DRIVE_REBOOTED = (FaultClass.COMMUNICATION, "a drive booted while running (power cycle)")
    ENCODER_JUMP = (FaultClass.MOTION, "implausible encoder jump between two cycles")
    JOINT_LIMIT = (FaultClass.MOTION, "a motor angle left its limits")
    FOLLOWING_ERROR = (FaultClass.MOTION, "task-space following error above the limit")
    SINGULARITY = (FaultClass.MOTION, "the linkage came within the singularity margin")
    BAD_FEEDBACK = (FaultClass.MOTION, "a measured motor angle is NaN or infinite")
    BAD_REFERENCE = (FaultClass.TRAJECTORY, "the reference is NaN or infinite")
    BAD_TORQUE = (FaultClass.MOTION, "the control law produced a NaN or infinite torque")
    TORQUE_SATURATION = (FaultClass.MOTION, "torque held at the limit while tracking (blocked, overloaded or "
                                            "unable to follow the path)")
    OVERRUN_STREAK = (FaultClass.TIMING, "too many consecutive slow cycles: the loop cannot keep its deadline")
    ESTOP = (FaultClass.ESTOP, "operator emergency stop")
    LOG_FAILED = (FaultClass.LOG, "the logger stopped writing: every cycle logged is part of the contract")

    @property
    def fault_class(self) -> FaultClass:
        return self.value[0]

    @property
    def meaning(self) -> str:
        return self.value[1]


# An axis's condition as a fault; OK with too many stale cycles is missing feedback.
_FAULT_OF = {Condition.OK: Fault.TPDO_MISSING, Condition.FAULT: Fault.DRIVE_FAULT, Condition.EMERGENCY: Fault.EMCY,
             Condition.REBOOTED: Fault.DRIVE_REBOOTED, Condition.HEARTBEAT_LOST: Fault.HEARTBEAT_LOST}
# Bounds in time of the counts below, at the configured rate (daemon_config.check_daemon_config):
TPDO_LOSS_MAX_S = 0.020      # 20 ms without a drive's position is control on stale data
STOP_TIMEOUT_MAX_S = 2.0     # quick stop and disable confirmed within 2 s, or the stop is reported unconfirmed
ENCODER_SPEED_MAX_RADPS = 2 * math.pi * 6000 / 60   # a jump per cycle above 6000 rpm is no real motion
_DISTANCE = Range(0.0, 0.05, "m", low_open=True)
_MARGIN = Range(0.0, 1.0, "|sin|", low_open=True)


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    # [min, max]: within one revolution and around operator.reference_posture_deg (checked with it)
    th2_limits_deg: tuple[float, float] = checked((40.0, 200.0), Range(-360.0, 360.0, "°"), "[min, max], each")
    th5_limits_deg: tuple[float, float] = checked((-20.0, 140.0), Range(-360.0, 360.0, "°"), "[min, max], each")
    following_error_m: float = checked(0.005, _DISTANCE, "a distance")                     # while tracking
    approach_following_error_m: float = checked(0.02, Range(0.0, 0.1, "m", low_open=True), "a distance")
    singularity_margin: float = checked(0.15, _MARGIN, "a margin")      # below trajectory.singularity_margin
    tpdo_missing_cycles: int = checked(3, Range(1, 1000, "cycles"), "a count (≤ 20 ms at the loop rate)")
    encoder_jump_rad: float = checked(0.05, Range(0.0, 1.0, "rad", low_open=True),
                                      "an angle per cycle (≤ 6000 rpm at the loop rate)")
    overrun_streak: int = checked(5, Range(1, 10**6, "cycles"), "a count of consecutive slow cycles")
    stop_timeout_cycles: int = checked(100, Range(1, 100000, "cycles"), "a count (≤ 2 s at the loop rate)")
    # 0.5 s: a tracking transient saturates for tens of ms (the shipped runs: 0 cycles); the motor's peak
    # torque (3× rated) is allowed for seconds, so half a second stops a blocked or overloaded arm well before
    # the motor or the drive overheats, yet never trips on a reachable path.
    torque_saturation_s: float = checked(0.5, Range(0.005, 2.0, "s"), "a time at the torque limit while tracking")

    def __post_init__(self):
        for name in ("th2_limits_deg", "th5_limits_deg"):
            low, high = getattr(self, name)
            if not low < high:
                raise Invalid(name, f"expected [min, max] with min < max, got [{low:g}, {high:g}]")
            if high - low >= 360.0:
                raise Invalid(name, f"expected limits within one revolution (max − min < 360°), got "
                                    f"[{low:g}, {high:g}]")


REFERENCE_FIELDS = ("th2", "th5", "w2", "w5", "a2", "a5", "x", "y", "payload2", "payload5")   # control.base


class Guard:
    """Per-cycle checks; `detail` holds a human-readable account of the last fault."""

    def __init__(self, config: SafetyConfig, *, torque_limit_nm: float | None = None, period_s: float = 0.001):
        self.config = config
        self.th2_min, self.th2_max = (math.radians(v) for v in config.th2_limits_deg)
        self.th5_min, self.th5_max = (math.radians(v) for v in config.th5_limits_deg)
        self.following_limit = config.approach_following_error_m
        self.prev_th2 = self.prev_th5 = None
        self.detail = ""
        # Torque saturation: |T| at the limit (within the drives' unit) for this many tracking cycles.
        # None: no limit known (unit tests of the other checks).
        self.saturation_nm = None if torque_limit_nm is None else torque_limit_nm - 1e-4
        self.saturation_cycles = max(1, math.ceil(config.torque_saturation_s / period_s - 1e-9))
        self.tracking = False
        self.saturated2 = self.saturated5 = 0   # consecutive tracking cycles at the limit, per motor

    def set_tracking(self, tracking: bool) -> None:
        c = self.config
        self.tracking = tracking
        self.saturated2 = self.saturated5 = 0
        self.following_limit = c.following_error_m if tracking else c.approach_following_error_m

    def check_drives(self, health) -> Fault | None:
        """The drives' and the bus's health (`Hardware.health()`): what matters even before motion."""
        limit = self.config.tpdo_missing_cycles
        for axis in health:
            condition = axis.condition
            if condition or axis.stale_cycles >= limit:
                self.detail = axis.detail
                return _FAULT_OF[condition]
        return None

    def check(self, health, th2, th5, links, x_ref, y_ref, tau2, tau5, slow_streak) -> Fault | None:
        """Everything, while the robot moves under control."""
        fault = self.check_drives(health)
        if fault is not None:
            return fault
        # NaN or ±inf before any comparison: each one below is False for NaN, so it would pass them all.
        if (th2 + th5 + x_ref + y_ref + tau2 + tau5) * 0.0 != 0.0:
            return self._not_finite(th2, th5, (("x", x_ref), ("y", y_ref)), tau2, tau5)
        c = self.config
        if self.prev_th2 is not None:
            jump = max(abs(th2 - self.prev_th2), abs(th5 - self.prev_th5))
            if jump > c.encoder_jump_rad:
                self.detail = f"motor angle jumped {jump:.4f} rad in one cycle (limit {c.encoder_jump_rad})"
                return Fault.ENCODER_JUMP
        self.prev_th2, self.prev_th5 = th2, th5
        if not (self.th2_min <= th2 <= self.th2_max and self.th5_min <= th5 <= self.th5_max):
            self.detail = (f"th2 = {math.degrees(th2):.2f}° (limits {c.th2_limits_deg}), "
                           f"th5 = {math.degrees(th5):.2f}° (limits {c.th5_limits_deg})")
            return Fault.JOINT_LIMIT
        error = math.hypot(links.px - x_ref, links.py - y_ref)
        if error > self.following_limit:
            self.detail = f"{error * 1e3:.2f} mm (limit {self.following_limit * 1e3:g} mm)"
            return Fault.FOLLOWING_ERROR
        margin = min(singularity_measures(links))
        if margin < c.singularity_margin:
            self.detail = f"|sin| = {margin:.3f} < {c.singularity_margin}"
            return Fault.SINGULARITY
        if self.tracking and self.saturation_nm is not None:
            limit = self.saturation_nm
            self.saturated2 = self.saturated2 + 1 if (tau2 >= limit or tau2 <= -limit) else 0
            self.saturated5 = self.saturated5 + 1 if (tau5 >= limit or tau5 <= -limit) else 0
            if self.saturated2 >= self.saturation_cycles or self.saturated5 >= self.saturation_cycles:
                motor, tau = ("T2", tau2) if self.saturated2 >= self.saturation_cycles else ("T5", tau5)
                self.detail = (f"{motor} = {tau:+.3f} N·m at the limit for {self.saturation_cycles} cycles "
                               f"(safety.torque_saturation_s = {c.torque_saturation_s:g} s)")
                return Fault.TORQUE_SATURATION
        if slow_streak >= c.overrun_streak:
            self.detail = f"{slow_streak} consecutive slow cycles"
            return Fault.OVERRUN_STREAK
        return None

    def check_finite(self, th2, th5, ref, tau2, tau5) -> Fault:
        """The fault of a cycle whose control step saw or made a NaN or ±inf (`ControlStep.finite`
        False): the angles first, then every value of the reference, then the law's torques."""
        return self._not_finite(th2, th5, tuple((name, getattr(ref, name)) for name in REFERENCE_FIELDS),
                                tau2, tau5)

    def _not_finite(self, th2, th5, reference, tau2, tau5) -> Fault:
        # Only on the way to a stop: builds its text.
        if not (math.isfinite(th2) and math.isfinite(th5)):
            self.detail = f"th2 = {th2}, th5 = {th5} rad"
            return Fault.BAD_FEEDBACK
        bad = ", ".join(f"{name} = {value}" for name, value in reference if not math.isfinite(value))
        if bad:
            self.detail = f"reference {bad}"
            return Fault.BAD_REFERENCE
        self.detail = f"T2 = {tau2}, T5 = {tau5}"
        return Fault.BAD_TORQUE
