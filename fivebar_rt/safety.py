"""Limits and watchdogs checked every cycle, and what each fault means.

`Guard.check` runs after the control law and before the torques are sent; it
returns the first fault it finds (or None) without allocating. The loop then
runs the stop sequence: zero torque, quick stop, disable, each confirmed by
the drives' statuswords, within `stop_timeout_cycles`. Each class of fault
ends the daemon with its own exit code so scripts and systemd can tell them
apart.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from .config import checked, positive
from .fieldbus.cia402 import CiA402State
from .model.kinematics import singularity_measures


class FaultClass(enum.IntEnum):
    """Exit codes of `fivebar-rt run`, one per class of fault (0 = normal stop)."""
    NONE = 0
    USAGE = 2            # bad config or command line
    SETUP = 3            # the bus or a drive failed during boot/configure/enable
    TRAJECTORY = 4       # the path was refused before motion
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
    BAD_TORQUE = (FaultClass.MOTION, "the control law produced a non-finite torque")
    OVERRUN_STREAK = (FaultClass.TIMING, "too many consecutive slow cycles: the loop cannot keep its deadline")
    ESTOP = (FaultClass.ESTOP, "operator emergency stop")
    LOG_FAILED = (FaultClass.LOG, "the logger stopped writing: every cycle logged is part of the contract")

    @property
    def fault_class(self) -> FaultClass:
        return self.value[0]

    @property
    def meaning(self) -> str:
        return self.value[1]


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    th2_limits_deg: tuple[float, float] = (40.0, 200.0)
    th5_limits_deg: tuple[float, float] = (-20.0, 140.0)
    following_error_m: float = checked(0.005, positive, "a positive distance (m)")            # while tracking
    approach_following_error_m: float = checked(0.02, positive, "a positive distance (m)")   # during the approach
    singularity_margin: float = checked(0.15, positive, "a positive |sin| margin")   # below the path check's
    tpdo_missing_cycles: int = checked(3, positive, "a positive number of cycles")
    encoder_jump_rad: float = checked(0.05, positive, "a positive angle per cycle (rad)")
    overrun_streak: int = checked(5, positive, "a positive number of consecutive slow cycles")
    stop_timeout_cycles: int = checked(100, positive, "a positive number of cycles")

    def __post_init__(self):
        for name in ("th2_limits_deg", "th5_limits_deg"):
            low, high = getattr(self, name)
            if not low < high:
                raise ValueError(f"{name}: expected [min, max] with min < max, got [{low}, {high}]")


class Guard:
    """Per-cycle checks; `detail` holds a human-readable account of the last fault."""

    def __init__(self, config: SafetyConfig):
        self.config = config
        self.th2_min, self.th2_max = (math.radians(v) for v in config.th2_limits_deg)
        self.th5_min, self.th5_max = (math.radians(v) for v in config.th5_limits_deg)
        self.following_limit = config.approach_following_error_m
        self.prev_th2 = self.prev_th5 = None
        self.detail = ""

    def set_tracking(self, tracking: bool) -> None:
        c = self.config
        self.following_limit = c.following_error_m if tracking else c.approach_following_error_m

    def check_drives(self, feedback) -> Fault | None:
        """The drives' and the bus's health: what matters even before motion."""
        c = self.config
        for axis in feedback.axes:
            if axis.state == CiA402State.FAULT or axis.state == CiA402State.FAULT_REACTION_ACTIVE:
                self.detail = f"node {axis.node_id}: statusword 0x{axis.statusword:04X} ({axis.state.name})"
                return Fault.DRIVE_FAULT
            if axis.emcy_code:
                self.detail = (f"node {axis.node_id}: EMCY code 0x{axis.emcy_code:04X}, "
                               f"error register 0x{axis.emcy_register:02X}")
                return Fault.EMCY
            if axis.booted_unexpectedly:
                self.detail = f"node {axis.node_id} sent a boot-up frame while running"
                return Fault.DRIVE_REBOOTED
            if axis.heartbeat_lost:
                self.detail = f"node {axis.node_id}: no heartbeat"
                return Fault.HEARTBEAT_LOST
            if axis.missed_streak >= c.tpdo_missing_cycles:
                self.detail = f"node {axis.node_id}: no TPDO for {axis.missed_streak} cycles"
                return Fault.TPDO_MISSING
        return None

    def check(self, feedback, th2, th5, links, x_ref, y_ref, tau2, tau5, slow_streak) -> Fault | None:
        """Everything, while the robot moves under control."""
        fault = self.check_drives(feedback)
        if fault is not None:
            return fault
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
        if not (math.isfinite(tau2) and math.isfinite(tau5)):
            self.detail = f"T2 = {tau2}, T5 = {tau5}"
            return Fault.BAD_TORQUE
        if slow_streak >= c.overrun_streak:
            self.detail = f"{slow_streak} consecutive slow cycles"
            return Fault.OVERRUN_STREAK
        return None
