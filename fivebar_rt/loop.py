"""The daemon: boot → configure → enable → approach → track → stop, at a fixed rate.

One thread does everything in the cycle (docs/architecture.md §1): sleep to the absolute
deadline, SYNC, read both TPDOs, estimate + reference + control, guard,
write both RPDOs, hand one record to the logger. In `--sim` the simulated
drives answer on this same thread (the master's service hook), so they never
hold the GIL when the loop should wake. Errors travel up as return values of
one cycle (a `Fault`), never as exceptions out of the cycle.

Between cycles, on the same thread, the loop serves the operator socket
(ops/server.py: bounded, non-blocking, a status reply only in the cycle's
slack) and pets the systemd watchdog. docs/architecture.md walks through it.

The daemon sees the drives through `hardware.Hardware` only (read, write,
enable, quick_stop, disable, health, power); `run()` builds the CANopen
master behind it. The phases and their timing are `sequence.PhaseSequencer`
(shared with replay --rerun), the operator's commands `commands.py`, the
status and the summary `report.py`.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass

from . import __version__, console, notify
from .commands import OperatorCommands, setup_handler
from .control.build import build_controller
from .control.fuzzy import FuzzySystem
from .cycle import SATURATED_2, SATURATED_5, ControlStep
from .daemon_config import DaemonConfig, check_daemon_config, check_path
from .fieldbus import FieldbusError, Master, open_bus
from .hardware import Hardware, Power
from .log import CYCLE_FIELD_NAMES, Flag, LogError, LogWriter, Phase, phase_flags
from .model import FiveBar
from .ops.protocol import encode_reply
from .report import STATUS_WINDOW_CYCLES, summary_text
from .rt import DeadlineClock, OwnSlowness, TimingStats, apply_realtime, cpu_latency_limit, gc_frozen
from .safety import Fault, FaultClass, Guard
from .sequence import PhaseSequencer
from .trajectory import JointTrajectory, Path, TrajectoryError, approach_path, check_workspace, joint_trajectory

# The order Daemon._record builds its tuple in; a record layout change must change both.
_RECORD_ORDER = ("cycle", "t", "th2", "th5", "w2", "w5", "th2_ref", "th5_ref", "w2_ref", "w5_ref", "a2_ref",
                 "a5_ref", "x", "y", "x_ref", "y_ref", "tau2", "tau5", "tau2_actual", "tau5_actual", "s2", "s5",
                 "sdot2", "sdot5", "statusword2", "statusword5", "wake_late_us", "wait_us", "compute_us",
                 "cycle_us", "flags")
assert _RECORD_ORDER == CYCLE_FIELD_NAMES, "Daemon._record is out of step with log.record's field order"
# Plain ints: IntFlag arithmetic builds enum objects, too slow for every cycle.
_SAT2, _SAT5, _MISS2, _MISS5 = (int(f) for f in (Flag.SATURATED_2, Flag.SATURATED_5,
                                                 Flag.TPDO_MISSING_2, Flag.TPDO_MISSING_5))
_LATE, _SLOW, _FAULT, _OVERFLOW = (int(f) for f in (Flag.OVERRUN_LATE_WAKE, Flag.OVERRUN_SLOW_CYCLE,
                                                    Flag.FAULT, Flag.LOG_OVERFLOW))
_PHASE_BITS = {phase: phase_flags(phase) for phase in Phase}
# Phase members as module globals: `Phase.TRACK` on Python 3.11 is an EnumType attribute lookup of
# ≈ 0.8 µs hot (more cold), three of them in every compute span (docs/loop-timing.md).
_NONE, _APPROACH, _TRACK = Phase.NONE, Phase.APPROACH, Phase.TRACK
LOG_CHECK_S = 0.1                  # the logger's liveness is looked at this often (death noticed within 1 s)


@dataclass
class Outcome:
    """How a run ended: exit code, reason, and the figures of the summary."""
    exit_code: int
    reason: str
    fault: Fault | None = None
    detail: str = ""


class Daemon:
    def __init__(self, config: DaemonConfig, hardware: Hardware, *, duration_s: float | None = None,
                 log: LogWriter | None = None, out=None, server=None, calibration_note: str = "",
                 bus_text: str | None = None):
        self.config, self.hardware, self.log = config, hardware, log
        self.server = server                     # the operator socket (ops.server.ControlServer), or None
        self.bus_text = bus_text or str(dict(config.bus))   # run() says "simulated drives" in --sim
        self.calibration_note = calibration_note
        self.started_ns = time.monotonic_ns()
        self.out = out or console.err
        self.period_s = 1.0 / config.loop.rate_hz
        self.duration_s = duration_s if duration_s is not None else config.trajectory.duration_s
        self.robot = FiveBar.from_config(config.robot)   # with the robot file's friction (fed forward by the laws)
        self.path = Path(config.trajectory.path)
        self.guard = Guard(config.safety, torque_limit_nm=config.robot.motors.torque_limit_nm, period_s=self.period_s)
        self.clock = DeadlineClock(self.period_s)
        self.stats = TimingStats(self.period_s)
        self.tpdo_wait_ns = round(config.loop.tpdo_wait_fraction * self.period_s * 1e9)
        controller = build_controller(config.controller, self.robot, config.controllers, self.period_s,
                                      FuzzySystem.from_mapping(config.fuzzy, config.source))
        # Tabulated now, before the loop: building it costs milliseconds.
        self.track_trajectory = joint_trajectory(self.robot, self.path, self.period_s)
        self.step = ControlStep(self.robot, controller, self.track_trajectory, self.period_s,
                                config.controllers.estimator.velocity_bandwidth_hz,
                                config.robot.motors.torque_limit_nm)
        self.seq = PhaseSequencer(self.period_s, self.duration_s,
                                  round(config.loop.enable_timeout_s * config.loop.rate_hz))
        self.stop_request: str | None = None     # set by a signal handler or an operator command
        self.fault: Fault | None = None
        self.fault_detail = ""
        self.refused: FaultClass | None = None   # a non-fault stop that still ends non-zero
        self.stop_unconfirmed = False
        self.cycle = 0
        self.stop_done_cycle: int | None = None
        self.slow_streak = 0                     # consecutive slow cycles of our own making (safety.overrun_streak)
        self.own_slowness = OwnSlowness(round(self.period_s * 1e9))
        self.error_sq_sum, self.error_max, self.error_n = 0.0, 0.0, 0
        self.tau2 = self.tau5 = 0.0              # last commanded torques (for `status`)
        # systemd: WATCHDOG=1 every 100 cycles (at most a quarter of WatchdogSec) while cycles are on time.
        watchdog_s = notify.watchdog_interval_s()
        self.watchdog_every = 0 if watchdog_s is None else \
            max(1, min(round(0.1 * config.loop.rate_hz), int(watchdog_s / 4 * config.loop.rate_hz)))
        self.watchdog_due = 0
        self.ready_sent = False
        self.log_check_every = max(1, round(LOG_CHECK_S * config.loop.rate_hz))   # logger alive? (non-blocking)
        self.log_check_due = 0
        self._operator = OperatorCommands(self)  # the socket's handler, served between cycles
        if server is not None:                   # first calls allocate and import (≈ 10 ms): not in the loop
            self.stats.recent_summary(STATUS_WINDOW_CYCLES)
            warm = TimingStats(self.period_s, capacity=4)
            warm.record(1, 1, 1, 1)
            warm.recent_summary(4)
            encode_reply({"warm": [1.0, None]})

    # --- the run, top to bottom ------------------------------------------------------------
    def run(self) -> Outcome:
        check_workspace(self.robot, self.path, self.config.trajectory.singularity_margin,
                        self.duration_s or self.path.config.period_s / self.path.config.speed)
        self._install_signal_handlers()
        for warning in apply_realtime(self.config.loop.rt_priority, self.config.loop.cpus,
                                      self.config.loop.lock_memory):
            self.out(f"fivebar-rt: warning: {warning}")
        seq = self.seq
        self.hardware.enable()
        seq.enter(Phase.NONE, self.cycle)
        self._event("state", "enabling drives")
        with gc_frozen(), cpu_latency_limit(0) as latency_refused:    # no slow idle states while running
            if latency_refused:
                self.out(f"fivebar-rt: warning: {latency_refused}")
            self.clock.start()
            while True:
                self._cycle()
                if self.server is not None:            # bounded, non-blocking, after the RPDOs: in the slack
                    self.server.poll(self._operator, 0, self.clock.deadline_ns + self.clock.period_ns)
                if self.watchdog_every and self.cycle >= self.watchdog_due and self.stats.overrun_streak == 0:
                    notify.watchdog()                  # only from a loop whose cycles are on time
                    self.watchdog_due = self.cycle + self.watchdog_every
                if self.log is not None and self.cycle >= self.log_check_due:
                    self._check_log(self.log)
                if seq.phase == Phase.NONE:
                    if self.hardware.power() == Power.ENABLED:
                        self._begin_approach()
                    elif seq.enable_timed_out(self.cycle):
                        return self._setup_failure("drives did not reach Operation enabled within "
                                                   f"{self.config.loop.enable_timeout_s} s (states: {self._states()})")
                elif seq.approach_over(self.cycle):
                    self._begin_tracking()
                elif seq.duration_reached(self.cycle):
                    self.stop_request = self.stop_request or "duration reached"
                if self.stop_request and seq.phase != Phase.STOP:
                    self._begin_stop()
                if seq.phase == Phase.STOP and self._stop_sequence_done():
                    self.stop_done_cycle = self.cycle
                    break
        return self._finish()

    def _cycle(self) -> None:
        hardware, seq = self.hardware, self.seq
        wake_late_ns = self.clock.wait()                           # sleep to the absolute deadline
        woke_ns = time.monotonic_ns()
        woke_cpu_ns = time.thread_time_ns()
        # SYNC (+ our heartbeat), then both TPDOs or the deadline
        feedback = hardware.read(self.clock.deadline_ns + self.tpdo_wait_ns)
        read_ns = time.monotonic_ns()
        axis2, axis5 = feedback.axes
        th2, th5 = axis2.angle_rad, axis5.angle_rad
        if feedback.events:                                        # rare: each EMCY frame becomes an event
            self._emcy_events()

        tau2 = tau5 = 0.0
        phase = seq.phase
        flags = _PHASE_BITS[phase]
        if phase == _APPROACH or phase == _TRACK:
            t = seq.t(self.cycle)
            out = self.step.compute(t, th2, th5)                   # estimate, reference, control
            tau2, tau5 = out.tau2, out.tau5
            ref = self.step.ref
            if self.step.finite:
                fault = self.guard.check(hardware.health(), th2, th5, self.step.state.links, ref.x, ref.y,
                                         tau2, tau5, self.slow_streak)   # limits, watchdogs
            else:                                                  # NaN/±inf: a fault, never a clamped torque
                fault = self.guard.check_finite(th2, th5, self.step.nonfinite_reference, tau2, tau5)
            if fault is not None:
                self._on_fault(fault)
                tau2 = tau5 = 0.0
            elif phase == _TRACK:
                self._accumulate_error()
            saturated = self.step.saturated
            flags |= (_SAT2 if saturated & SATURATED_2 else 0) | (_SAT5 if saturated & SATURATED_5 else 0)
        elif phase == _NONE:
            fault = self.guard.check_drives(hardware.health())
            if fault is not None:
                self._on_fault(fault)
        computed_ns = time.monotonic_ns()
        hardware.write(tau2, tau5)                                 # RPDOs: applied at the next SYNC
        done_ns = time.monotonic_ns()
        self.tau2, self.tau5 = tau2, tau5

        overrun = self.stats.record(wake_late_ns, read_ns - woke_ns, computed_ns - read_ns,
                                    done_ns - self.clock.deadline_ns)
        # Slow cycles of our own making (rt.OwnSlowness: half a period of this thread's CPU, sustained
        # over a window) mean the loop cannot keep its deadline. Late wakes and host pauses are counted
        # but not faulted: the drives' heartbeat and our TPDO checks catch a loop that stalls.
        self.slow_streak = self.own_slowness.update(overrun == "slow_cycle", time.thread_time_ns() - woke_cpu_ns)
        log = self.log
        if log is not None:                                        # one record to the logger, from the first SYNC
            handoff_ns = time.monotonic_ns()
            flags |= (0 if axis2.fresh else _MISS2) | (0 if axis5.fresh else _MISS5)
            if overrun is not None:
                flags |= _LATE if overrun == "late_wake" else _SLOW
            if self.fault is not None:
                flags |= _FAULT
            if log.dropped:                                        # records lost before this one
                flags |= _OVERFLOW
            log.write_cycle(self._record(th2, th5, tau2, tau5, axis2, axis5, wake_late_ns,
                                         read_ns - woke_ns, computed_ns - read_ns, flags))
            self.stats.record_log(time.monotonic_ns() - handoff_ns)
        self.cycle += 1

    # --- phases (their timing: sequence.PhaseSequencer) --------------------------------------
    def _begin_approach(self) -> None:
        if not self.ready_sent:                # systemd (Type=notify): the drives are enabled
            notify.ready()
            self.ready_sent = True
        axis2, axis5 = self.hardware.feedback.axes
        approach = approach_path(self.robot, self.path, self.config.trajectory.approach_speed_mps,
                                 axis2.angle_rad, axis5.angle_rad)
        x, y = approach.config.start_m
        start = approach.config.end_m
        try:
            check_workspace(self.robot, approach, self.config.safety.singularity_margin, approach.duration_s)
        except TrajectoryError as exc:
            self._event("fault", f"approach refused: {exc}")
            self.stop_request = f"approach refused: {exc}"
            self.refused = FaultClass.TRAJECTORY
            return
        self.seq.begin_approach(self.cycle, approach.duration_s)
        self.step.reset(JointTrajectory(self.robot, approach))
        self.guard.set_tracking(False)
        self._event("state", f"approach: {math.hypot(start[0] - x, start[1] - y) * 1e3:.1f} mm to the path's "
                             f"start in {approach.duration_s:.2f} s")

    def _begin_tracking(self) -> None:
        # Filters keep their state: the approach ends at rest where the path starts.
        self.step.trajectory = self.track_trajectory
        self.guard.set_tracking(True)
        self.seq.begin_tracking(self.cycle)
        self._event("state", f"tracking {self.path.config.kind}")

    def _begin_stop(self) -> None:
        self.seq.begin_stop(self.cycle)
        self.hardware.quick_stop()
        notify.stopping()
        self._event("state", f"stopping: {self.stop_request}")

    def _stop_sequence_done(self) -> bool:
        """Quick stop, then disable; done when every drive is disabled or the bound is reached."""
        power = self.hardware.power()
        if power == Power.DISABLED:
            return True
        if power == Power.QUICK_STOPPED:
            self.hardware.disable()
        if self.seq.stop_timed_out(self.cycle, self.config.safety.stop_timeout_cycles):
            self.stop_unconfirmed = True
            return True
        return False

    def _check_log(self, log: LogWriter) -> None:
        """A logger that died or cannot write: a safe stop (LOG_FAILED), or with log.on_failure: continue
        an event and tracking on; from then on each record counts as lost (and carries LOG_OVERFLOW)."""
        self.log_check_due = self.cycle + self.log_check_every
        problem = log.check()
        if problem is None:
            return
        if self.config.log.on_failure == "stop":
            self.guard.detail = problem
            self._on_fault(Fault.LOG_FAILED)
        else:
            self._event("fault", f"log failed, tracking continues unlogged (log.on_failure: continue): {problem}")

    def _on_fault(self, fault: Fault) -> None:
        if self.fault is None:
            self.fault = fault
            self.fault_detail = self.guard.detail
            self.stop_request = f"{fault.name}: {fault.meaning} ({self.guard.detail})"
            self._event("fault", self.stop_request, code=int(fault.fault_class))

    # --- bookkeeping (outside the control law; cheap, no allocation on the hot path) ----------
    @property
    def tracking_rms_mm(self) -> float | None:
        """None before the first tracked cycle (no samples: no number, not nan)."""
        return math.sqrt(self.error_sq_sum / self.error_n) * 1e3 if self.error_n else None

    @property
    def tracked_s(self) -> float:
        return self.error_n * self.period_s

    def _accumulate_error(self) -> None:
        ref = self.step.ref
        error = math.hypot(self.step.x - ref.x, self.step.y - ref.y)
        self.error_sq_sum += error * error
        self.error_n += 1
        if error > self.error_max:
            self.error_max = error

    def _record(self, th2, th5, tau2, tau5, axis2, axis5, wake_late_ns, wait_ns, compute_ns, flags) -> tuple:
        """The cycle's record, in CYCLE_FIELD_NAMES order (checked at import against _RECORD_ORDER).

        One tuple display: 1.17 µs against 1.47 µs for filling a list by field index (tight loop)."""
        step, ref, out, seq = self.step, self.step.ref, self.step.out, self.seq
        if seq.phase == Phase.APPROACH or seq.phase == Phase.TRACK:
            x, y, x_ref, y_ref = step.x, step.y, ref.x, ref.y
        else:
            x = y = x_ref = y_ref = math.nan
        wake_late_us = wake_late_ns / 1e3
        # t: s from the path's start; NaN while enabling (the approach, hence t = 0, is not planned yet)
        t = math.nan if seq.motion_start_cycle is None else (self.cycle - seq.track_start_cycle) * self.period_s
        return (self.cycle, t,
                th2, th5, step.state.w2, step.state.w5, ref.th2, ref.th5, ref.w2, ref.w5, ref.a2, ref.a5,
                x, y, x_ref, y_ref, tau2, tau5, axis2.torque_actual_nm, axis5.torque_actual_nm,
                out.s2, out.s5, out.sdot2, out.sdot5, axis2.statusword, axis5.statusword,
                wake_late_us, wait_ns / 1e3, compute_ns / 1e3, self.period_s * 1e6 + wake_late_us, flags)

    def _emcy_events(self) -> None:
        for code, text in self.hardware.drain_events():
            self._event("emcy", text, code)

    def _event(self, kind: str, text: str, code: int = 0) -> None:
        if self.log is not None:
            seq = self.seq
            if seq.motion_start_cycle is None:    # before the approach is planned: no log time yet
                self.log.event(self.cycle, math.nan, kind, text, code)
            else:
                self.log.event(self.cycle, (self.cycle - seq.track_start_cycle) * self.period_s, kind, text, code)
        if kind == "state" or kind == "fault":
            notify.status(text)                # `systemctl status` shows the phase (no-op outside systemd)
        self.out(f"fivebar-rt: {text}")

    def _states(self) -> str:
        return self.hardware.state_text()

    def _install_signal_handlers(self) -> None:
        def request_stop(signum, _frame):
            self.stop_request = self.stop_request or f"signal {signal.Signals(signum).name}"
        signal.signal(signal.SIGINT, request_stop)
        signal.signal(signal.SIGTERM, request_stop)

    def _setup_failure(self, text: str) -> Outcome:
        self._event("fault", text, code=int(FaultClass.SETUP))
        self.hardware.disable()
        return Outcome(int(FaultClass.SETUP), text)

    def _finish(self) -> Outcome:
        if self.stop_unconfirmed:
            self._event("fault", f"drives did not confirm the stop within {self.config.safety.stop_timeout_cycles} "
                                 f"cycles (states: {self._states()})")
        reason = self.stop_request or "stopped"   # a fault and a refusal always set stop_request
        if self.fault is not None:
            return Outcome(int(self.fault.fault_class), reason, self.fault, self.fault_detail)
        if self.refused is not None:
            return Outcome(int(self.refused), reason)
        return Outcome(0, reason)


def log_metadata(config: DaemonConfig, sim: bool) -> dict[str, str]:
    return {"version": __version__, "host": socket.gethostname(),
            "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "rate_hz": f"{config.loop.rate_hz:g}",
            "controller": config.controller, "bus": "simulated drives" if sim else str(dict(config.bus)),
            "config": config.source}


__all__ = ["Daemon", "Outcome", "FieldbusError", "log_metadata"]


CONFIGURED = "configured"     # run(socket_path=...): the config's operator.socket


def run(config: DaemonConfig, *, sim: bool = False, plant=None, duration_s: float | None = None,
        log_path: str | None = None, out=None, socket_path: str | None = CONFIGURED) -> tuple[Outcome, str]:
    """Bring the drives up, run the daemon, always end with the drives disabled.

    `sim`: two simulated CiA 402 drives in this process on a private `virtual`
    bus, physics from `plant` (default: the config's `sim.plant`).
    `socket_path`: the operator socket (default: the config's; None: none).
    On a real bus with incremental encoders, the zero offsets come from the
    calibration file, and the drives are not enabled without a valid one.
    Returns the outcome and the summary text.

    Each resource registers its clean-up on one ExitStack as it is acquired, so
    the stop undoes them in reverse: torque 0 and disable (the calibration
    invalidated if a drive rebooted), the drives and buses closed, the socket
    closed, the log finalised last.
    """
    from .ops.calibration import CalibrationError, calibrated_axes, check_positions

    say = out or console.err
    check_daemon_config(config)    # check-config's rules, after any override: ConfigError (exit 2)
    try:
        check_path(config)         # before anything opens: exit 4 with the time and the point
    except TrajectoryError as exc:
        return _refused(FaultClass.TRAJECTORY, str(exc), say)
    period_s = 1.0 / config.loop.rate_hz
    with contextlib.ExitStack() as stack:
        refusal = None
        try:
            calibrated, calibration_note = calibrated_axes(config, sim=sim)
            config = config.replace(axes=calibrated)
        except CalibrationError as exc:
            refusal, calibration_note = str(exc), "none"
        calibration_file = None if sim or config.profile.position.absolute else config.operator.calibration_file
        axes = (config.axes.motor2, config.axes.motor5)
        log = None
        if log_path:   # first: a log that cannot be written stops us before the drives are touched
            log = _start_log(stack, config, time.strftime(log_path), sim, say)   # one new file per start
        server, problem = open_control_socket(config, sim, socket_path, say)
        if server is not None:
            stack.callback(server.close)   # the daemon no longer answers: clients see it gone
        if problem:
            return _refused(FaultClass.SETUP, problem, say)
        early = _stop_requests_during_setup()   # stop/estop asked during set-up: the drives are not enabled
        if server is not None:
            server.start_thread(setup_handler(config, early))   # no deadline to protect yet
        notify.status("booting and configuring the drives")
        drives = None
        if sim:
            bus, drives = simulated_drives(config, plant, period_s)
            stack.callback(bus.shutdown)
            stack.callback(_close_drives, drives)
        else:
            bus = open_bus(config.bus, config.source, "bus")
            stack.callback(bus.shutdown)
        # Simulated drives answer inside read() through the master's service hook:
        # on the loop's thread, so they never hold the GIL when the loop should wake.
        master = Master(bus, config.profile, axes, period_s, service=drives.poll if drives is not None else None)
        stack.callback(_shutdown_drives, master, calibration_file, say)
        try:
            master.boot(config.loop.boot_timeout_s)
            master.configure()
            if refusal is None and not sim:
                problem = check_positions(master, config.axes, config.profile, config.safety)
                if problem:
                    refusal = f"{problem}; {calibration_note}"
            if refusal is not None:           # nothing moved: the drives stay pre-operational, disabled
                return _refused(FaultClass.CALIBRATION, f"not enabling the drives: {refusal}", say)
            if early:
                return _stopped_during_setup(early, say)
            master.start()
        except FieldbusError as exc:
            if early:              # asked to stop while waiting: that, not the timeout, is the outcome
                return _stopped_during_setup(early, say)
            return Outcome(int(FaultClass.SETUP), str(exc)), f"stopped: {exc}"
        if drives is not None:
            drives.stop_thread()   # from here on the loop's thread polls them (the shutdown frames too)
        if server is not None:
            server.stop_thread()   # from here on the loop's thread serves it, between cycles
        if early:                  # asked while the master started
            return _stopped_during_setup(early, say)
        say(f"fivebar-rt: zero offsets: {calibration_note}")
        daemon = Daemon(config, master, duration_s=duration_s, log=log, out=say, server=server,
                        calibration_note=calibration_note, bus_text="simulated drives" if sim else None)
        if drives is not None:     # --sim
            daemon.own_slowness.elsewhere_ns = lambda: drives.poll_ns   # the drives' work is not the loop's
        try:
            outcome = daemon.run()
        except TrajectoryError as exc:
            outcome = Outcome(int(FaultClass.TRAJECTORY), str(exc))
        return outcome, summary_text(daemon, outcome)


def _start_log(stack: contextlib.ExitStack, config: DaemonConfig, path: str, sim: bool, say) -> LogWriter:
    robot = FiveBar(config.robot.robot)
    log = LogWriter(path, config=config, metadata=log_metadata(config, sim), rate_hz=config.loop.rate_hz,
                    linkage=(robot.geometry, robot.assembly), **config.log.writer_settings())
    log.start()
    stack.callback(_close_log, log, say)
    if config.log.live_port is not None:
        say(f"fivebar-rt: live view: {log.live_url} (Foxglove: Open connection, Foxglove WebSocket)" if log.live_url
            else "fivebar-rt: warning: the live view did not start (the log's events say why)")
    return log


def _close_log(log: LogWriter, say) -> None:
    try:
        log.close()
    except LogError as exc:   # the drives are already stopped; say what the log lost
        say(f"fivebar-rt: error: log: {exc}")


def _stop_requests_during_setup() -> dict[str, str]:
    """SIGINT/SIGTERM noted as a stop until the Daemon installs its own handlers."""
    early: dict[str, str] = {}
    if threading.current_thread() is threading.main_thread():
        def stop_during_setup(signum, _frame):
            early.setdefault("stop", f"signal {signal.Signals(signum).name}")
        signal.signal(signal.SIGINT, stop_during_setup)
        signal.signal(signal.SIGTERM, stop_during_setup)
    return early


def _shutdown_drives(master: Master, calibration_file, say) -> None:
    """Torque 0 and disable (bounded); a drive that rebooted meanwhile lost its zero: the calibration goes."""
    from .ops.calibration import CalibrationError, invalidate, now_text

    problem = master.shutdown()
    if problem:
        say(f"fivebar-rt: warning: {problem}")
    rebooted = sorted(master.feedback.booted_unexpectedly)
    if rebooted and calibration_file:
        who = ", ".join(f"node {n}" for n in rebooted)
        reason = (f"{who} sent a boot-up frame while the daemon ran (power cycle, seen {now_text()}): "
                  "its encoder count restarted")
        try:
            if invalidate(calibration_file, reason):
                say(f"fivebar-rt: calibration {calibration_file} invalidated: {reason}")
        except CalibrationError as exc:
            say(f"fivebar-rt: warning: {exc}")


def _close_drives(drives) -> None:
    drives.close()
    drives.bus.shutdown()


def _stopped_during_setup(early: dict, say) -> tuple[Outcome, str]:
    """A stop or estop (operator or signal) before the loop started: the drives stay disabled."""
    kind = "estop" if "estop" in early else "stop"
    code = FaultClass.ESTOP if kind == "estop" else FaultClass.NONE
    return _refused(code, f"{kind} during set-up ({early[kind]}): drives not enabled", say)


def _refused(code: FaultClass, reason: str, say) -> tuple[Outcome, str]:
    """Stopped before enabling: one line on stderr, the summary line, the exit code."""
    say(f"fivebar-rt: {reason}")
    notify.status(reason)
    return Outcome(int(code), reason), f"stopped: {reason} (exit code {int(code)})"


def open_control_socket(config: DaemonConfig, sim: bool, socket_path: str | None, say):
    """(server or None, problem or None). The configured path, else in --sim the per-user fallback.

    On a real bus a socket that cannot be created is a problem (operators
    expect `fivebar-rt estop` to work); in --sim it is a warning.
    """
    from .ops.protocol import fallback_socket_path
    from .ops.server import ControlServer, OperatorSocketError

    explicit = socket_path is not CONFIGURED
    path = socket_path if explicit else config.operator.socket
    if path is None:
        return None, None
    candidates = [path] if explicit or not sim else [path, fallback_socket_path()]
    errors = []
    for candidate in candidates:
        try:
            server = ControlServer(candidate)
        except OperatorSocketError as exc:
            errors.append(str(exc))
            continue
        if errors:
            say(f"fivebar-rt: warning: {errors[0]}; using {candidate}")
        say(f"fivebar-rt: operator socket {candidate} (fivebar-rt status | stop | estop)")
        return server, None
    if sim and not explicit:
        say(f"fivebar-rt: warning: no operator socket: {'; '.join(errors)}")
        return None, None
    return None, errors[0] + " (set operator.socket or --socket)"


def simulated_drives(config: DaemonConfig, plant, period_s: float):
    """A private `virtual` bus with two simulated drives on it, started where position 0 is."""
    from .sim.drives import SimDriveSet
    from .sim.plant import Plant

    channel = f"fivebar-sim-{os.getpid()}-{time.monotonic_ns()}"
    bus = open_bus({"interface": "virtual", "channel": channel}, "--sim")
    drive_bus = open_bus({"interface": "virtual", "channel": channel}, "--sim")
    axes, motors = (config.axes.motor2, config.axes.motor5), config.robot.motors
    physics = Plant(FiveBar(config.robot.robot), plant or config.sim.plant, period_s, motors.peak_torque_nm,
                    motors.encoder_counts_per_rev, axes[0].zero_offset_rad, axes[1].zero_offset_rad)
    drives = SimDriveSet(drive_bus, config.profile, config.profile.eds_path, axes, physics, clock="sync")
    drives.start_thread()      # answers SDOs while the master's set-up blocks
    return bus, drives
