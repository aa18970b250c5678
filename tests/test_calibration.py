"""Calibration: offsets from the reference posture, the state file, refusing to enable, invalidation on a reboot.

The real-bus path is exercised honestly without hardware: `run(config,
sim=False)` opens the bus the config names (a python-can `virtual` channel)
exactly as it would open `socketcan:can0`, and simulated CiA 402 drives sit
on the far side of that channel, served by their own thread (as a drive on
a cable would be, not through the loop's service hook that `--sim` uses).
At 200 Hz, so the drives' thread answers within the TPDO deadline.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
import yaml

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.fieldbus import AxisConfig, CiA402State, load_profile, open_bus
from fivebar_rt.fieldbus.cia402 import STOPPED_STATES
from fivebar_rt.loop import run
from fivebar_rt.model import FiveBar
from fivebar_rt.ops.calibration import (
    Calibration,
    CalibrationError,
    calibrate,
    calibrated_axes,
    invalidate,
    read_calibration,
    write_calibration,
)
from fivebar_rt.safety import FaultClass
from fivebar_rt.sim.drives import SimDriveSet
from fivebar_rt.sim.plant import Plant
from fivebar_rt.sim.states import NMT_PRE_OPERATIONAL

BASE = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
TH2, TH5 = math.radians(100.0), math.radians(80.0)          # the reference posture
ENCODER_ZERO = (math.radians(93.0), math.radians(86.5))      # where these drives' counts read 0 (power-on)


def real_bus_config(tmp_path, **operator):
    """The shipped config on a private `virtual` channel, 200 Hz, pytest kept off SCHED_FIFO."""
    channel = f"fb-cal-{uuid.uuid4().hex[:8]}"
    return BASE.replace(
        bus={"interface": "virtual", "channel": channel},
        loop=dataclasses.replace(BASE.loop, rate_hz=200.0, rt_priority=None, cpus=None, lock_memory=False),
        safety=dataclasses.replace(BASE.safety, overrun_streak=10_000),
        operator=dataclasses.replace(BASE.operator, socket=None,
                                     calibration_file=str(tmp_path / "calibration.yaml"), **operator))


class DrivesOnTheBus:
    """Two simulated drives on the config's channel, their encoders zeroed at ENCODER_ZERO, robot at rest in the
    reference posture."""

    def __init__(self, config, encoder_zero=ENCODER_ZERO):
        self.bus = open_bus(dict(config.bus), "test")
        period = 1.0 / config.loop.rate_hz
        motors = config.robot.motors
        self.plant = Plant(FiveBar(config.robot.robot), config.sim.plant, period, motors.peak_torque_nm,
                           motors.encoder_counts_per_rev, TH2, TH5)
        axes = (AxisConfig(node_id=config.axes.motor2.node_id, direction=1, zero_offset_rad=encoder_zero[0]),
                AxisConfig(node_id=config.axes.motor5.node_id, direction=1, zero_offset_rad=encoder_zero[1]))
        # Simulated time, as in `run --sim`: a stall of this whole pytest process is no time for the drives
        # (with the wall clock their heartbeat consumer would fault them before the daemon's checks ran).
        self.set = SimDriveSet(self.bus, config.profile, config.profile.eds_path, axes, self.plant, clock="sync")
        self.set.start_thread()
        try:   # they stand in for hardware, which the PC's other load does not starve: SCHED_FIFO where permitted
            os.sched_setscheduler(self.set.thread_id, os.SCHED_FIFO, os.sched_param(40))
        except OSError:
            pass

    def close(self):
        self.set.close()
        self.bus.shutdown()


@pytest.fixture
def drives():
    made = []

    def make(config, **kwargs):
        d = DrivesOnTheBus(config, **kwargs)
        made.append(d)
        return d
    yield make
    for d in made:
        d.close()


@pytest.fixture(autouse=True)
def keep_signal_handlers():
    """run() installs SIGINT/SIGTERM handlers for its daemon; give pytest its own back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


def calibrate_on(config) -> Calibration:
    bus = open_bus(dict(config.bus), "test")
    try:
        return calibrate(config, bus, source="test", simulated=False)
    finally:
        bus.shutdown()


def quiet(lines):
    return lambda text: lines.append(text)


def test_calibration_records_the_offsets_of_the_reference_posture(tmp_path, drives):
    config = real_bus_config(tmp_path)
    d = drives(config)
    cal = calibrate_on(config)
    rpc = config.profile.rad_per_count
    for axis, zero, ref in ((cal.motor2, ENCODER_ZERO[0], TH2), (cal.motor5, ENCODER_ZERO[1], TH5)):
        assert axis.counts == round((ref - zero) / rpc)
        assert abs(axis.zero_offset_rad - zero) <= rpc / 2 + 1e-12
    assert (cal.motor2.node_id, cal.motor5.node_id) == (1, 2) and cal.valid and not cal.simulated
    assert cal.reference_posture_deg == (100.0, 80.0) and cal.counts_per_rev == 131072
    for drive in d.set.drives.values():                                # booted and configured, never enabled
        assert drive.nmt == NMT_PRE_OPERATIONAL and drive.state == CiA402State.SWITCH_ON_DISABLED

    write_calibration(config.operator.calibration_file, cal)
    assert read_calibration(config.operator.calibration_file) == cal
    text = open(config.operator.calibration_file).read()
    assert text.startswith("# fivebar_rt calibration state") and "timestamp:" in text
    axes, note = calibrated_axes(config, sim=False)
    assert (axes.motor2.zero_offset_rad, axes.motor5.zero_offset_rad) == (cal.motor2.zero_offset_rad,
                                                                          cal.motor5.zero_offset_rad)
    assert config.operator.calibration_file in note


def test_calibration_refuses_a_robot_that_moves(tmp_path, drives):
    config = real_bus_config(tmp_path)
    d = drives(config)
    stop = threading.Event()

    def wobble():
        while not stop.is_set():
            d.plant.th2 += 0.002
            d.set.sample_now(d.set.drive(1))
            time.sleep(0.005)
    mover = threading.Thread(target=wobble, daemon=True)
    mover.start()
    try:
        with pytest.raises(CalibrationError, match="motor 2 .node 1. moved .* hold the robot still"):
            calibrate_on(config)
    finally:
        stop.set()
        mover.join(2)


def test_run_on_a_real_bus_refuses_to_enable_without_calibration(tmp_path, drives):
    config = real_bus_config(tmp_path)
    d = drives(config)
    lines = []
    outcome, summary = run(config, duration_s=1.0, out=quiet(lines))
    assert outcome.exit_code == FaultClass.CALIBRATION == 5
    assert "not enabling the drives: no calibration file" in outcome.reason
    assert "fivebar-rt calibrate --config" in outcome.reason
    assert summary.startswith("stopped: not enabling the drives") and len(summary.splitlines()) == 1
    assert [line for line in lines if "not enabling" in line] == [f"fivebar-rt: {outcome.reason}"]
    assert not any("enabling drives" in line for line in lines)
    for drive in d.set.drives.values():                                # nothing moved: never operational
        assert drive.nmt == NMT_PRE_OPERATIONAL and drive.state == CiA402State.SWITCH_ON_DISABLED
        assert drive.applied_units == 0
    assert (d.plant.th2, d.plant.th5) == (TH2, TH5)


def test_run_with_calibration_tracks_and_a_power_cycle_invalidates_it(tmp_path, drives):
    config = real_bus_config(tmp_path)
    # The drives here answer from a thread of this process, which a busy host starves as it does the
    # loop: let a 200 ms pause pass the TPDO and heartbeat checks (their detection is test_fieldbus_master's),
    # so the fault reported is the power cycle's.
    source = Path(config.profile.source)
    patient = tmp_path / "profile.yaml"
    patient.write_text(source.read_text().replace("master_consumer_ms: 60", "master_consumer_ms: 500")
                       .replace(f"eds: {config.profile.eds}", f"eds: {source.parent / config.profile.eds}"))
    # (TPDO loss at the config's bound in time, 20 ms: docs/config.md)
    config = config.replace(safety=dataclasses.replace(config.safety,
                                                       tpdo_missing_cycles=round(0.020 * config.loop.rate_hz)),
                            profile=load_profile(patient))

    def power_cycle_while_tracking(d, lines):
        end = time.monotonic() + 60
        while time.monotonic() < end and not any("tracking circle" in line for line in lines):
            time.sleep(0.01)                                           # the approach is over: tracking
        d.set.power_cycle(2)

    # Even so, a longer stall of this process can cost 20 ms of TPDOs (or a heartbeat) before the power
    # cycle's boot-up frame is seen: that run must end in its safe stop, and a fresh set of drives,
    # calibrated again, must then show the power cycle's fault. A stall shorter than the TPDO bound leaves
    # the loop up to 3 cycles on stale angles instead, and the guard may stop that run on its following
    # error (as test_daemon's bridge run): the same safe stop, of the motion class.
    stall_stops = {FaultClass.COMMUNICATION: ("TPDO_MISSING", "HEARTBEAT_LOST"),
                   FaultClass.MOTION: ("FOLLOWING_ERROR",)}
    for _attempt in range(3):
        d = drives(config)
        cal = calibrate_on(config)
        write_calibration(config.operator.calibration_file, cal)
        lines = []
        threading.Thread(target=power_cycle_while_tracking, args=(d, lines), daemon=True).start()
        outcome, summary = run(config, duration_s=30.0, out=quiet(lines))
        assert all(s in STOPPED_STATES for s in (dr.state for dr in d.set.drives.values()))
        if outcome.reason.startswith("DRIVE_REBOOTED"):
            assert outcome.exit_code == FaultClass.COMMUNICATION, (outcome.reason, lines)
            break
        assert outcome.exit_code in stall_stops, (outcome.reason, lines)
        assert outcome.reason.startswith(stall_stops[outcome.exit_code]), outcome.reason
        d.close()
    assert outcome.reason.startswith("DRIVE_REBOOTED"), outcome.reason
    assert any("tracking circle" in line for line in lines), lines   # the calibrated angles were right
    assert any(f"zero offsets: calibration {config.operator.calibration_file}" in line for line in lines)

    after = read_calibration(config.operator.calibration_file)
    assert after.valid is False and after.invalidated_at
    assert after.invalid_reason.startswith("node 2 sent a boot-up frame while the daemon ran (power cycle")
    assert after.motor2 == cal.motor2                                  # the data stays for diagnosis
    assert any("invalidated" in line for line in lines)

    outcome, _ = run(config, duration_s=1.0, out=quiet(lines))        # refused until recalibrated
    assert outcome.exit_code == FaultClass.CALIBRATION
    assert "was invalidated at" in outcome.reason and "node 2 sent a boot-up frame" in outcome.reason


def test_a_zero_far_off_is_refused_before_enabling(tmp_path, drives):
    """A calibration older than a power cycle the daemon did not see: the angles are implausible."""
    config = real_bus_config(tmp_path)
    d = drives(config, encoder_zero=(math.radians(100.0 - 150.0), ENCODER_ZERO[1]))  # counts ≈ +150° at rest
    cal = calibrate_on(config)
    stale = dataclasses.replace(cal, motor2=dataclasses.replace(cal.motor2, zero_offset_rad=math.radians(100.0)))
    write_calibration(config.operator.calibration_file, stale)
    outcome, _ = run(config, duration_s=1.0, out=quiet([]))
    assert outcome.exit_code == FaultClass.CALIBRATION
    assert "th2 = 250.0° (node 1" in outcome.reason and "outside its limits [40, 200]°" in outcome.reason
    assert all(dr.nmt == NMT_PRE_OPERATIONAL for dr in d.set.drives.values())


def _calibration(**changes) -> Calibration:
    from fivebar_rt.ops.calibration import AxisCalibration
    base = Calibration(valid=True, timestamp="2025-01-01T00:00:00+0000", reference_posture_deg=(100.0, 80.0),
                       counts_per_rev=131072,
                       motor2=AxisCalibration(node_id=1, direction=1, counts=0, zero_offset_rad=TH2),
                       motor5=AxisCalibration(node_id=2, direction=1, counts=0, zero_offset_rad=TH5))
    return dataclasses.replace(base, **changes)


@pytest.mark.parametrize("changes, message", [
    ({"simulated": True}, "made against simulated drives"),
    ({"counts_per_rev": 4096}, "4096 counts/rev, the profile has 131072"),
    ({"valid": False, "invalidated_at": "then", "invalid_reason": "node 1 rebooted"}, "invalidated at then: node 1"),
])
def test_a_calibration_that_does_not_fit_is_refused(tmp_path, changes, message):
    config = real_bus_config(tmp_path)
    write_calibration(config.operator.calibration_file, _calibration(**changes))
    with pytest.raises(CalibrationError, match=message):
        calibrated_axes(config, sim=False)


def test_calibration_for_other_nodes_and_broken_files_are_refused(tmp_path):
    from fivebar_rt.ops.calibration import AxisCalibration
    config = real_bus_config(tmp_path)
    write_calibration(config.operator.calibration_file,
                      _calibration(motor5=AxisCalibration(node_id=3, direction=1, counts=0, zero_offset_rad=TH5)))
    with pytest.raises(CalibrationError, match=r"for \(node id, direction\) \[\(1, 1\), \(3, 1\)\]"):
        calibrated_axes(config, sim=False)
    open(config.operator.calibration_file, "w").write("valid: [\n")
    with pytest.raises(CalibrationError, match="calibration file unusable: .*invalid YAML"):
        calibrated_axes(config, sim=False)
    assert invalidate(tmp_path / "none.yaml", "x") is False


def test_sim_and_absolute_encoders_need_no_calibration(tmp_path):
    config = real_bus_config(tmp_path)
    assert calibrated_axes(config, sim=True)[0] == config.axes
    absolute = config.replace(profile=dataclasses.replace(
        config.profile, position=dataclasses.replace(config.profile.position, absolute=True)))
    axes, note = calibrated_axes(absolute, sim=False)
    assert axes == config.axes and "absolute encoders" in note


def test_calibrate_command_with_simulated_drives(tmp_path):
    out = tmp_path / "cal.yaml"
    done = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "calibrate", "--sim", "--output", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "motor 2: node 1, 0 counts -> zero_offset_rad 1.745329252" in done.stdout
    data = yaml.safe_load(out.read_text())
    assert data["valid"] is True and data["simulated"] is True and data["source"] == "simulated drives"
    assert data["motor2"] == {"node_id": 1, "direction": 1, "counts": 0, "zero_offset_rad": pytest.approx(TH2)}
    assert data["motor5"]["zero_offset_rad"] == pytest.approx(TH5)
    nothing = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "calibrate", "--sim"], capture_output=True,
                             text=True, timeout=60)
    assert nothing.returncode == 0 and "not written" in nothing.stdout
