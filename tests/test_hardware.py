"""The daemon through `hardware.Hardware` alone: a pure-Python fake that integrates the plant, no bus at all.

The fake applies each written torque at the next read (one period of transport delay, as the drives do),
reports angles quantised like a 17-bit encoder, walks enable / quick stop / disable one step per write,
and can be told to fail. Nothing here knows CANopen: if the loop still needed CiA 402, these would fail.
"""
import dataclasses

import pytest

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.hardware import Condition, Power
from fivebar_rt.loop import Daemon
from fivebar_rt.model import FiveBar
from fivebar_rt.safety import Fault, FaultClass
from fivebar_rt.sim.plant import Plant

CONFIG = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
_DETAIL = {Condition.FAULT: "in fault", Condition.EMERGENCY: "sent an emergency",
           Condition.REBOOTED: "restarted", Condition.HEARTBEAT_LOST: "went silent"}


class FakeAxis:
    def __init__(self, name):
        self.name = name
        self.angle_rad = self.torque_actual_nm = 0.0
        self.statusword = 0
        self.fresh = False
        self.condition = Condition.OK
        self.stale_cycles = 0

    @property
    def detail(self):
        if self.condition:
            return f"{self.name} {_DETAIL[self.condition]}"
        return f"{self.name}: no sample for {self.stale_cycles} cycles"


class FakeFeedback:
    def __init__(self, axes):
        self.axes = axes
        self.events = []


class FakeHardware:
    """Two axes on the robot's own dynamics; `fail` and `stuck` say how it misbehaves."""

    def __init__(self, config, period_s, *, enable_steps=3, stop_steps=2, stuck=False):
        motors = config.robot.motors
        self.plant = Plant(FiveBar(config.robot.robot), config.sim.plant, period_s, motors.peak_torque_nm,
                           motors.encoder_counts_per_rev, config.axes.motor2.zero_offset_rad,
                           config.axes.motor5.zero_offset_rad, compiled=False)
        self.feedback = FakeFeedback((FakeAxis("axis 2"), FakeAxis("axis 5")))
        self.enable_steps, self.stop_steps = enable_steps, stop_steps
        self.target, self.state, self.steps = "disabled", "disabled", 0
        self.pending = (0.0, 0.0)          # written this cycle, applied at the next read
        self.reads = 0
        self.calls = []                    # (read count, "enable" | "quick_stop" | "disable")
        self.written = []                  # (read count, state, tau2, tau5) of every write
        self.fail = None                   # (read count, axis index, Condition or "stale")
        self.stuck = stuck                 # the drives ignore quick stop and disable

    # --- the interface ---------------------------------------------------------------------
    def read(self, deadline_ns):
        self.reads += 1
        th2, th5 = self.plant.step_and_read(*self.pending)
        for axis, angle, tau in zip(self.feedback.axes, (th2, th5), self.pending):
            axis.angle_rad, axis.torque_actual_nm, axis.fresh = angle, tau, True
            axis.stale_cycles = 0
        if self.fail is not None and self.reads >= self.fail[0]:
            axis = self.feedback.axes[self.fail[1]]
            if self.fail[2] == "stale":
                axis.fresh = False
                axis.stale_cycles = self.reads - self.fail[0] + 1
            else:
                axis.condition = self.fail[2]
        return self.feedback

    def write(self, tau2, tau5):
        self.written.append((self.reads, self.state, tau2, tau5))
        self.pending = (tau2, tau5) if self.state == "enabled" else (0.0, 0.0)
        if self.state != self.target and not (self.stuck and self.target != "enabled"):
            self.steps += 1
            needed = self.enable_steps if self.target == "enabled" else self.stop_steps
            if self.steps >= needed or self.target == "disabled" and self.state == "quick_stopped":
                self.state, self.steps = self.target, 0

    def _target(self, name, target):
        self.calls.append((self.reads, name))
        self.target, self.steps = target, 0

    def enable(self):
        self._target("enable", "enabled")

    def quick_stop(self):
        self._target("quick_stop", "quick_stopped")

    def disable(self):
        self._target("disable", "disabled")

    def health(self):
        return self.feedback.axes

    def power(self):
        return {"enabled": Power.ENABLED, "quick_stopped": Power.QUICK_STOPPED, "disabled": Power.DISABLED}[self.state]

    def drain_events(self):
        return ()

    def state_text(self):
        return f"both {self.state}"

    def drive_status(self):
        return [{"name": a.name, "state": self.state} for a in self.feedback.axes]

    def traffic(self):
        return {"reads": self.reads}

    def traffic_text(self):
        return f"hardware: {self.reads} reads"


def make(duration_s=1.0, **fake_options):
    safety = dataclasses.replace(CONFIG.safety, overrun_streak=10_000)   # host pauses are not the point here
    loop = dataclasses.replace(CONFIG.loop, rt_priority=None, cpus=None, lock_memory=False)
    config = CONFIG.replace(safety=safety, loop=loop)
    fake = FakeHardware(config, 1.0 / config.loop.rate_hz, **fake_options)
    messages = []
    return Daemon(config, fake, duration_s=duration_s, out=messages.append), fake, messages


def test_the_daemon_tracks_the_circle_through_the_fake_and_stops_in_order():
    daemon, fake, messages = make(duration_s=1.0)
    outcome = daemon.run()
    assert (outcome.exit_code, outcome.reason) == (0, "duration reached")
    assert daemon.tracked_s >= 1.0 - 1e-9
    assert daemon.tracking_rms_mm <= 0.2 and daemon.error_max * 1e3 <= 1.0
    # enable at the start; quick stop when the duration is reached; disable once quick-stopped; nothing else
    assert [name for _, name in fake.calls] == ["enable", "quick_stop", "disable"]
    enable_at, stop_at, disable_at = (at for at, _ in fake.calls)
    assert enable_at == 0
    assert stop_at == daemon.seq.stop_started_cycle == daemon.seq.track_start_cycle + 1000
    assert disable_at - stop_at == fake.stop_steps      # the drives confirmed the quick stop first
    assert fake.state == "disabled" and not daemon.stop_unconfirmed
    # no torque before the approach, none once the stop began; torque while moving
    moving = [(r, t2, t5) for r, state, t2, t5 in fake.written if state == "enabled" and r <= stop_at]
    assert all(t2 == t5 == 0.0 for r, _, t2, t5 in fake.written if r > stop_at)
    assert all(t2 == t5 == 0.0 for r, _, t2, t5 in fake.written if r <= daemon.seq.motion_start_cycle)
    assert max(abs(t2) + abs(t5) for _, t2, t5 in moving) > 0.1
    assert "hardware: " in daemon.hardware.traffic_text() and any("tracking circle" in m for m in messages)


@pytest.mark.parametrize("condition, fault", [
    (Condition.FAULT, Fault.DRIVE_FAULT),
    (Condition.EMERGENCY, Fault.EMCY),
    (Condition.REBOOTED, Fault.DRIVE_REBOOTED),
    (Condition.HEARTBEAT_LOST, Fault.HEARTBEAT_LOST),
    ("stale", Fault.TPDO_MISSING),
])
def test_a_fault_of_the_hardware_zeroes_torque_at_once_and_ends_with_its_exit_code(condition, fault):
    daemon, fake, messages = make(duration_s=5.0)
    begin_tracking = daemon._begin_tracking

    def arm():                           # axis 5 fails 300 cycles into tracking
        begin_tracking()
        fake.fail = (fake.reads + 300, 1, condition)
    daemon._begin_tracking = arm
    outcome = daemon.run()
    failed_at = fake.fail[0]
    assert daemon.fault is fault, outcome.reason
    assert outcome.exit_code == int(fault.fault_class) == (10 if fault in (Fault.DRIVE_FAULT, Fault.EMCY) else 11)
    assert outcome.reason.startswith(fault.name) and "axis 5" in outcome.reason
    detected_at = failed_at + (CONFIG.safety.tpdo_missing_cycles - 1 if condition == "stale" else 0)
    assert daemon.seq.stop_started_cycle == detected_at          # the stop begins after the cycle that saw it
    # the cycle that saw it already sends zero torque, and so does every one after
    assert all(t2 == t5 == 0.0 for r, _, t2, t5 in fake.written if r >= detected_at)
    assert any(t2 != 0.0 for r, _, t2, t5 in fake.written if r == detected_at - 1)
    assert [name for _, name in fake.calls] == ["enable", "quick_stop", "disable"]
    assert fake.state == "disabled"


def test_drives_that_never_confirm_the_stop_end_it_at_the_bound():
    daemon, fake, messages = make(duration_s=0.2, stuck=True)
    outcome = daemon.run()
    assert outcome.exit_code == 0 and daemon.stop_unconfirmed
    assert daemon.stop_done_cycle - daemon.seq.stop_started_cycle == CONFIG.safety.stop_timeout_cycles
    assert [name for _, name in fake.calls] == ["enable", "quick_stop"]     # never quick-stopped: never disabled
    assert all(t2 == t5 == 0.0 for r, _, t2, t5 in fake.written if r > daemon.seq.stop_started_cycle)
    assert "fivebar-rt: drives did not confirm the stop within 100 cycles (states: both enabled)" in messages


def test_drives_that_never_enable_are_a_setup_failure_after_the_timeout():
    daemon, fake, messages = make(enable_steps=10**9)
    outcome = daemon.run()
    assert outcome.exit_code == FaultClass.SETUP == 3
    assert daemon.cycle == round(CONFIG.loop.enable_timeout_s * CONFIG.loop.rate_hz) + 1
    assert "(states: both disabled)" in outcome.reason
    assert all(t2 == t5 == 0.0 for _, _, t2, t5 in fake.written)
    assert fake.calls[-1][1] == "disable"


def test_replay_rerun_of_a_run_through_the_fake_switches_to_the_path_where_the_daemon_did(tmp_path):
    """The phase sequence is one object (sequence.PhaseSequencer): the re-run reproduces every torque,
    the approach and the tracking alike, and hands over to the path at the daemon's cycle."""
    from fivebar_rt.log import LogWriter, Phase, phase_of
    from fivebar_rt.loop import log_metadata
    from fivebar_rt.replay import load_log, rerun, run_config

    daemon, fake, messages = make(duration_s=0.5)
    path = tmp_path / "fake.mcap"
    with LogWriter(path, daemon.config, log_metadata(daemon.config, sim=True), daemon.config.loop.rate_hz,
                   scene_hz=0.0) as log:
        daemon.log = log
        assert daemon.run().exit_code == 0
    logged = load_log([path])
    phase = phase_of(logged["flags"])
    switch = daemon.seq.track_start_cycle          # the log's cycle 0 is the first SYNC (enable cycles logged)
    assert int((phase == int(Phase.TRACK)).argmax()) == switch > 100        # logged: the daemon's switch
    result = rerun(logged, run_config(logged))
    assert result.first_difference(logged) is None and result.max_difference(logged) <= 1e-12
    assert int(result.compare.sum()) == int(((phase == int(Phase.APPROACH)) | (phase == int(Phase.TRACK))).sum())
    assert not any("different approach" in note for note in result.notes)


def test_records_after_the_ring_overflowed_carry_log_overflow(tmp_path):
    """The daemon sets LOG_OVERFLOW on every record once the log dropped one: the logger is stopped
    (SIGSTOP) from the start until tracking begins, so its 16-slot ring overflows during the approach."""
    import os
    import signal

    import numpy as np

    from fivebar_rt.log import Flag, LogWriter
    from fivebar_rt.loop import log_metadata
    from fivebar_rt.replay import load_log

    daemon, fake, messages = make(duration_s=0.2)
    path = tmp_path / "overflow.mcap"
    with LogWriter(path, daemon.config, log_metadata(daemon.config, sim=True), daemon.config.loop.rate_hz,
                   scene_hz=0.0, capacity=16) as log:
        os.kill(log.logger_pid, signal.SIGSTOP)
        resumed = []

        def out(text):
            messages.append(text)
            if "tracking " in text and not resumed:     # the logger runs again from here on
                os.kill(log.logger_pid, signal.SIGCONT)
                resumed.append(daemon.cycle)

        daemon.out, daemon.log = out, log
        try:
            assert daemon.run().exit_code == 0
        finally:
            os.kill(log.logger_pid, signal.SIGCONT)
        dropped = log.dropped
    logged = load_log([path])
    cycles = logged["cycle"].astype(np.int64)
    flagged = (logged["flags"] & int(Flag.LOG_OVERFLOW)) != 0
    first_gap = int(np.argmax(np.diff(cycles) > 1)) + 1     # the first record after records were dropped
    assert resumed and dropped > 100 and np.diff(cycles).max() > 100
    assert not flagged[:first_gap].any() and flagged[first_gap:].all()
    assert int(cycles[first_gap]) >= resumed[0]   # none while the logger was stopped
