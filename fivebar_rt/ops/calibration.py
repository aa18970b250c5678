"""Zero offsets of incremental encoders, measured in a reference posture and kept in a state file.

An incremental encoder counts from wherever the motor was at power-on, so
the link angle `angle = zero_offset + direction · counts · 2π / counts_per_rev`
needs a zero offset measured after every power-up of the drive. `calibrate`
boots and configures the drives (no enable, no torque), reads 0x6064 of both
with the robot held in the reference posture (th2 = 100°, th5 = 80° by
default), and writes

    zero_offset = reference − direction · counts · 2π / counts_per_rev

with a timestamp, the node ids, directions and counts, atomically, to
`operator.calibration_file`. `run` on a real bus loads it (and refuses to
enable without a valid one, naming why); a drive that sends a boot-up frame
while the daemon runs was power-cycled and its count restarted, so the file
is marked invalid, with the reason, until the next `calibrate`.

The YAML file (all angles in radians unless the key says otherwise):

    valid: true
    timestamp: '2025-01-31T14:02:11+0100'
    reference_posture_deg: [100.0, 80.0]
    counts_per_rev: 131072
    simulated: false
    source: "{'interface': 'socketcan', 'channel': 'can0', 'bitrate': 1000000}"
    motor2: {node_id: 1, direction: 1, counts: 5, zero_offset_rad: 1.745089...}
    motor5: {node_id: 2, direction: 1, counts: -3, zero_offset_rad: 1.396407...}
    invalidated_at: null
    invalid_reason: null
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from ..config import ConfigError, from_mapping, load_yaml

POSITION_ACTUAL = 0x6064
HEADER = ("# fivebar_rt calibration state: written by `fivebar-rt calibrate`, read by `fivebar-rt run`.\n"
          "# Do not edit: recalibrate instead (docs/operator.md, Calibration).\n")


class CalibrationError(Exception):
    """No usable calibration, or calibrating failed; one line saying why and what to do."""


@dataclass(frozen=True, kw_only=True)
class AxisCalibration:
    node_id: int
    direction: int
    counts: int
    zero_offset_rad: float


@dataclass(frozen=True, kw_only=True)
class Calibration:
    valid: bool
    timestamp: str
    reference_posture_deg: tuple[float, float]
    counts_per_rev: int
    motor2: AxisCalibration
    motor5: AxisCalibration
    simulated: bool = False
    source: str = ""
    invalidated_at: str | None = None
    invalid_reason: str | None = None


def now_text() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def zero_offset(reference_rad: float, counts: int, direction: int, rad_per_count: float) -> float:
    """The offset that maps `counts` to `reference_rad` (inverse of the profile's counts → angle)."""
    return reference_rad - direction * counts * rad_per_count


def angle(axis_calibration_or_config, counts: int, rad_per_count: float) -> float:
    a = axis_calibration_or_config
    return a.zero_offset_rad + a.direction * counts * rad_per_count


# --- the file ----------------------------------------------------------------------------------
def write_calibration(path: str | os.PathLike, calibration: Calibration) -> None:
    """Write atomically: a temporary file in the same folder, fsync, rename over the old one, fsync the folder."""
    path = Path(path)
    data = dataclasses.asdict(calibration)
    data["reference_posture_deg"] = list(calibration.reference_posture_deg)
    text = HEADER + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        try:
            os.write(fd, text.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        dir_fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError as exc:
        raise CalibrationError(f"cannot write the calibration file {path}: {exc.strerror or exc}") from None


def read_calibration(path: str | os.PathLike) -> Calibration:
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"no calibration file {path}")
    try:
        return from_mapping(Calibration, load_yaml(path), path)
    except ConfigError as exc:
        raise CalibrationError(f"calibration file unusable: {exc}") from None


def invalidate(path: str | os.PathLike, reason: str) -> bool:
    """Mark the file invalid (keeping its data for diagnosis); False if there was none to invalidate."""
    try:
        calibration = read_calibration(path)
    except CalibrationError:
        return False
    if not calibration.valid:
        return False
    write_calibration(path, dataclasses.replace(calibration, valid=False, invalidated_at=now_text(),
                                                invalid_reason=reason))
    return True


def calibrated_axes(config, *, sim: bool):
    """The config's axes with the zero offsets run should use, and a line saying where they come from.

    `--sim` and drives the profile marks absolute: the config's own offsets.
    Otherwise the calibration file, which must be valid and made for these
    drives (node ids, directions, counts per revolution) on a real bus;
    CalibrationError says why not and what to do.
    """
    if sim:
        return config.axes, "simulated drives: zero offsets from the config"
    if config.profile.position.absolute:
        return config.axes, f"{config.profile.name}: absolute encoders, zero offsets from the config"
    path = config.operator.calibration_file
    todo = (f"hold the robot at th2 = {config.operator.reference_posture_deg[0]:g}°, "
            f"th5 = {config.operator.reference_posture_deg[1]:g}° and run `fivebar-rt calibrate --config "
            f"{config.source}`")
    try:
        cal = read_calibration(path)
    except CalibrationError as exc:
        raise CalibrationError(f"{exc} (incremental encoders lose their zero at power-off): {todo}") from None
    if not cal.valid:
        raise CalibrationError(f"calibration {path} was invalidated at {cal.invalidated_at}: {cal.invalid_reason}; "
                               f"{todo}")
    if cal.simulated:
        raise CalibrationError(f"calibration {path} was made against simulated drives: {todo}")
    found = [(cal.motor2.node_id, cal.motor2.direction), (cal.motor5.node_id, cal.motor5.direction)]
    wanted = [(config.axes.motor2.node_id, config.axes.motor2.direction),
              (config.axes.motor5.node_id, config.axes.motor5.direction)]
    if found != wanted:
        raise CalibrationError(f"calibration {path} is for (node id, direction) {found}, the config has {wanted}: "
                               f"{todo}")
    if cal.counts_per_rev != config.profile.position.counts_per_rev:
        raise CalibrationError(f"calibration {path} was made with {cal.counts_per_rev} counts/rev, the profile has "
                               f"{config.profile.position.counts_per_rev}: {todo}")
    axes = dataclasses.replace(
        config.axes,
        motor2=dataclasses.replace(config.axes.motor2, zero_offset_rad=cal.motor2.zero_offset_rad),
        motor5=dataclasses.replace(config.axes.motor5, zero_offset_rad=cal.motor5.zero_offset_rad))
    return axes, f"calibration {path} of {cal.timestamp}"


# --- on the bus (set-up phase only: SDO reads, no enable, no torque) --------------------------
def read_counts(master, node_ids, samples: int = 5, interval_s: float = 0.02) -> list[list[int]]:
    """0x6064 of each node, `samples` times `interval_s` apart (for a stillness check)."""
    readings: list[list[int]] = [[] for _ in node_ids]
    for k in range(samples):
        if k:
            time.sleep(interval_s)
        for i, node in enumerate(node_ids):
            readings[i].append(master.sdo_read(node, POSITION_ACTUAL, 0))
    return readings


def check_positions(master, axes, profile, safety) -> str | None:
    """Before enabling: both motor angles (from 0x6064 and the zero offsets in use) inside the joint limits.

    A zero lost without the daemon seeing it (drives power-cycled while it
    was not running) usually shows here; returns the reason to refuse, or None.
    """
    rpc = profile.rad_per_count
    for name, axis, limits in (("th2", axes.motor2, safety.th2_limits_deg), ("th5", axes.motor5, safety.th5_limits_deg)):
        counts = master.sdo_read(axis.node_id, POSITION_ACTUAL, 0)
        deg = math.degrees(angle(axis, counts, rpc))
        if not limits[0] <= deg <= limits[1]:
            return (f"{name} = {deg:.1f}° (node {axis.node_id}, {counts} counts) is outside its limits "
                    f"[{limits[0]:g}, {limits[1]:g}]°: the encoder zero is probably lost (drive power-cycled "
                    "since the calibration?)")
    return None


def calibrate(config, bus, *, source: str, simulated: bool, samples: int = 5, interval_s: float = 0.02,
              max_spread_deg: float = 0.05) -> Calibration:
    """Boot and configure the drives, read both counts in the reference posture, return the calibration."""
    from ..fieldbus import Master

    axes = (config.axes.motor2, config.axes.motor5)
    profile = config.profile
    master = Master(bus, profile, axes, 1.0 / config.loop.rate_hz)
    try:                      # a FieldbusError (no boot-up, SDO abort) goes to the caller as it is
        master.boot(config.loop.boot_timeout_s)
        master.configure()
        readings = read_counts(master, [a.node_id for a in axes], samples, interval_s)
    finally:
        master.shutdown()
    rpc = profile.rad_per_count
    for name, axis, values in zip(("motor 2", "motor 5"), axes, readings):
        spread = max(values) - min(values)
        if math.degrees(spread * rpc) > max_spread_deg:
            raise CalibrationError(f"{name} (node {axis.node_id}) moved {spread} counts "
                                   f"({math.degrees(spread * rpc):.3f}°) while being read: hold the robot still in "
                                   "the reference posture and calibrate again")
    ref2, ref5 = config.operator.reference_posture_deg
    per_axis = []
    for axis, values, ref_deg in zip(axes, readings, (ref2, ref5)):
        counts = values[-1]
        per_axis.append(AxisCalibration(node_id=axis.node_id, direction=axis.direction, counts=counts,
                                        zero_offset_rad=zero_offset(math.radians(ref_deg), counts, axis.direction,
                                                                    rpc)))
    return Calibration(valid=True, timestamp=now_text(), reference_posture_deg=(float(ref2), float(ref5)),
                       counts_per_rev=profile.position.counts_per_rev, motor2=per_axis[0], motor5=per_axis[1],
                       simulated=simulated, source=source)


def daemon_answering(socket_path) -> str | None:
    """Why not to calibrate now, if a daemon answers on its socket (two masters on one bus: never)."""
    from .client import OperatorError, request, socket_candidates

    for path in socket_candidates(socket_path, None):
        try:
            reply = request(path, "status", 0.5)
        except OperatorError:
            continue
        return (f"a fivebar-rt daemon answers on {path} (pid {reply.get('pid')}, state "
                f"{reply.get('state')}): stop it first (`fivebar-rt stop`)")
    return None


def calibrate_and_save(config, bus, *, source: str, simulated: bool, output=None, say=print) -> Calibration:
    """`calibrate`, say the offsets, write them where they belong: `output`, else (not simulated) the config's
    operator.calibration_file. A simulated calibration is written only where `output` names."""
    calibration = calibrate(config, bus, source=source, simulated=simulated)
    ref2, ref5 = calibration.reference_posture_deg
    say(f"reference posture th2 = {ref2:g}°, th5 = {ref5:g}° ({source})")
    for name, a in (("motor 2", calibration.motor2), ("motor 5", calibration.motor5)):
        say(f"  {name}: node {a.node_id}, {a.counts} counts -> zero_offset_rad {a.zero_offset_rad:.9f} "
            f"({math.degrees(a.zero_offset_rad):.4f}°)")
    output = output or (None if simulated else config.operator.calibration_file)
    if output is None:
        say("not written: with --sim only to a file named by --output (a simulated calibration must not "
            "replace the robot's)")
        return calibration
    write_calibration(output, calibration)
    say(f"calibration written to {output} ({calibration.timestamp})")
    if config.profile.position.absolute:
        say(f"note: {config.profile.name} marks its encoders absolute: `run` uses the config's zero_offset_rad; "
            "copy the offsets above there")
    return calibration


__all__ = ["AxisCalibration", "Calibration", "CalibrationError", "calibrate", "calibrate_and_save", "calibrated_axes",
           "check_positions", "daemon_answering", "invalidate", "read_calibration", "read_counts",
           "write_calibration", "zero_offset"]
