"""The daemon's configuration (config/fivebar.yaml) and the files it points to.

`load_daemon_config` checks each file on its own (types and each key's
declared range), then `check_daemon_config` the rules that tie keys together
across files (torque limits, rates and the bus, watchdog counts in time,
joint limits). `run` calls the same function again after its command-line
overrides, and `check-config` through `load_daemon_config`: both refuse alike.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from .config import ConfigError, Range, checked, declared, from_mapping, load_yaml, required, short
from .control.build import ControllerName, ControllersConfig, load_controllers
from .fieldbus import AxisConfig, DriveProfile, check_bus_config, load_profile
from .log import LogSettings
from .model import RobotConfig, load_robot_config
from .ops.protocol import DEFAULT_SOCKET
from .safety import ENCODER_SPEED_MAX_RADPS, STOP_TIMEOUT_MAX_S, TPDO_LOSS_MAX_S, SafetyConfig
from .sim.plant import PlantConfig
from .trajectory import MAX_TABLE_CYCLES, PathConfig, TrajectoryError, table_cycles


@dataclass(frozen=True, kw_only=True)
class Axes:
    motor2: AxisConfig
    motor5: AxisConfig

    def __post_init__(self):
        if self.motor2.node_id == self.motor5.node_id:
            raise ValueError(f"motor2 and motor5 share node id {self.motor2.node_id}")


@dataclass(frozen=True, kw_only=True)
class LoopConfig:
    # CiA 402 cyclic modes run at 0.1..4 kHz; the bus must also carry one cycle within the TPDO wait
    rate_hz: float = checked(1000.0, Range(100.0, 4000.0, "Hz"), "a rate")
    tpdo_wait_fraction: float = checked(0.6, lambda v: 0 < v < 1, "a fraction of the period in (0, 1)")
    rt_priority: int | None = checked(80, Range(1, 99, nullable=True), "a SCHED_FIFO priority")
    cpus: tuple[int, ...] | None = checked(None, lambda v: v is None or (0 < len(v) <= 1024 and all(
        0 <= c < 1024 for c in v)), "a list of 1..1024 CPU numbers, each in [0, 1023], or null")
    lock_memory: bool = True
    boot_timeout_s: float = checked(3.0, Range(0.0, 60.0, "s", low_open=True), "a time")
    enable_timeout_s: float = checked(1.0, Range(0.0, 10.0, "s", low_open=True), "a time")


@dataclass(frozen=True, kw_only=True)
class TrajectoryConfig:
    path: PathConfig
    # the approach is a minimum-jerk move (peak speed 1.875× this): 0.2 m/s is about the path's own speed
    approach_speed_mps: float = checked(0.05, Range(0.0, 0.2, "m/s", low_open=True), "a positive speed")
    singularity_margin: float = checked(0.3, Range(0.0, 1.0, "|sin|", low_open=True), "a margin")
    duration_s: float | None = checked(None, Range(0.0, 1e9, "s", low_open=True, nullable=True),
                                       "a tracking time (null: until stopped)")


@dataclass(frozen=True, kw_only=True)
class LogConfig(LogSettings):
    """`log:`: the file (strftime fields allowed; null: no log) and the writer's settings."""
    path: str | None = None
    # The logger died or cannot write (disk full, file size limit): stop safely (LOG_FAILED, exit 15),
    # or keep tracking unlogged with an event and the LOG_OVERFLOW flag.
    on_failure: Literal["stop", "continue"] = "stop"

    def writer_settings(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(LogSettings)}


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    plant: PlantConfig = PlantConfig()


@dataclass(frozen=True, kw_only=True)
class OperatorConfig:
    """`fivebar-rt status|stop|estop|calibrate` (docs/operator.md). Relative paths: to the config file."""
    socket: str | None = DEFAULT_SOCKET                           # UNIX socket, mode 0660; null: none
    calibration_file: str = "/var/lib/fivebar_rt/calibration.yaml"   # written by `calibrate`
    reference_posture_deg: tuple[float, float] = checked(      # th2, th5 held during `calibrate`
        (100.0, 80.0), Range(-360.0, 360.0, "°"), "two angles (th2, th5), each")


def _file_name(value: str) -> bool:
    return bool(value.strip())


_FILE = "a file name (relative to this config, or absolute)"


@dataclass(frozen=True, kw_only=True)
class _DaemonFile:
    robot: str = required(_file_name, _FILE)
    controllers: str = required(_file_name, _FILE)
    fuzzy: str = checked("fuzzy.yaml", _file_name, _FILE)          # the FSMC's sets and rules
    controller: ControllerName = "fsmc"
    drive_profile: str = required(_file_name, _FILE)
    bus: dict[str, Any]
    axes: Axes
    loop: LoopConfig = LoopConfig()
    trajectory: TrajectoryConfig
    safety: SafetyConfig = SafetyConfig()
    log: LogConfig = LogConfig()
    sim: SimConfig = SimConfig()
    operator: OperatorConfig = OperatorConfig()


@dataclass(frozen=True, kw_only=True)
class DaemonConfig:
    source: str
    robot: RobotConfig
    controllers: ControllersConfig
    fuzzy: dict[str, Any]              # the fuzzy system as its YAML (so the log's attachment carries it)
    controller: str
    profile: DriveProfile
    profile_path: Path
    bus: dict[str, Any]
    axes: Axes
    loop: LoopConfig
    trajectory: TrajectoryConfig
    safety: SafetyConfig
    log: LogConfig
    sim: SimConfig
    operator: OperatorConfig = OperatorConfig()
    robot_source: str = ""             # the files robot and controllers came from (for messages)
    controllers_source: str = ""

    def replace(self, **changes) -> DaemonConfig:
        return dataclasses.replace(self, **changes)


def load_daemon_config(path: str | Path, check: bool = True) -> DaemonConfig:
    """The daemon file with the files it names, each checked by its own rules; `check`: and by
    `check_daemon_config`'s rules between keys (`run` checks those itself, after its command-line overrides)."""
    path = Path(path)
    raw = from_mapping(_DaemonFile, load_yaml(path), path)
    here = path.parent
    profile = _referenced(path, "drive_profile", raw.drive_profile, load_profile)
    config = DaemonConfig(
        source=str(path),
        robot=_referenced(path, "robot", raw.robot, load_robot_config),
        controllers=_referenced(path, "controllers", raw.controllers, load_controllers),
        fuzzy=_referenced(path, "fuzzy", raw.fuzzy, _fuzzy),
        controller=raw.controller,
        profile=profile,
        profile_path=(here / raw.drive_profile).resolve(),
        bus=check_bus_config(dict(raw.bus), str(path), "bus"),
        axes=raw.axes, loop=raw.loop, trajectory=raw.trajectory, safety=raw.safety, log=raw.log, sim=raw.sim,
        operator=_resolved(raw.operator, here),
        robot_source=str(here / raw.robot), controllers_source=str(here / raw.controllers),
    )
    if check:
        check_daemon_config(config)
    return config


def _referenced(path: Path, key: str, name: str, load):
    """Load the file `key` names; one it cannot read is blamed on `key` (the file may well not exist)."""
    target = path.parent / name
    try:
        return load(target)
    except ConfigError as exc:
        if exc.source == str(target) and not exc.key:
            raise ConfigError(str(path), key, f"{short(name)}: {exc.expected}") from None
        raise


def check_daemon_config(config: DaemonConfig, law: bool = True) -> None:
    """The rules between keys (and files) of a loaded daemon config: ConfigError naming file:key.

    Each file's own keys were checked against their declared ranges when it was
    loaded; these need two or more of them. `load_daemon_config` runs this; `run`
    runs it on the config after its command-line overrides (--rate, --scenario, ...).
    `law=False`: without the rule between the loop rate and the law's stable range,
    for the commands that run no control law (calibrate, bus-budget).
    """
    src, motors, torque = config.source, config.robot.motors, config.profile.torque
    robot_src = config.robot_source or src
    ctl_src = config.controllers_source or src
    profile_src = str(config.profile_path)
    rate = config.loop.rate_hz
    if not declared(LoopConfig, "rate_hz")[0](rate):          # --rate comes in unchecked
        raise ConfigError(src, "loop.rate_hz", f"expected {declared(LoopConfig, 'rate_hz')[1]}, got {rate:g}")
    period_s = 1.0 / rate

    # Torque: what the law may ask ≤ what the drive delivers (0x6072) ≤ what the motor takes.
    if motors.torque_limit_nm > torque.max_nm:
        raise ConfigError(robot_src, "motors.torque_limit_nm",
                          f"expected at most the drive's torque.max_nm ({torque.max_nm:g} N·m, {profile_src}), "
                          f"got {motors.torque_limit_nm:g}")
    if torque.max_nm > motors.peak_torque_nm:
        raise ConfigError(profile_src, "torque.max_nm",
                          f"expected at most the motor's peak_torque_nm ({motors.peak_torque_nm:g} N·m, {robot_src}): "
                          f"0x6072 protects the motor, got {torque.max_nm:g}")
    if abs(torque.rated_nm - motors.rated_torque_nm) > 0.01 * motors.rated_torque_nm:
        raise ConfigError(profile_src, "torque.rated_nm",
                          f"expected the motor's rated_torque_nm ({motors.rated_torque_nm:g} N·m, {robot_src}) "
                          f"within 1 %: torque units are per mille of it, got {torque.rated_nm:g}")
    c = config.controllers
    for key, gain in (("smc.k_nm", c.smc.k_nm), ("fsmc.kf_nm", c.fsmc.kf_nm)):
        if gain > motors.torque_limit_nm:
            raise ConfigError(ctl_src, key, f"expected at most motors.torque_limit_nm ({motors.torque_limit_nm:g} "
                              f"N·m): a larger gain only saturates, got {gain:g}")
    low, high = getattr(c, config.controller).stable_rate_hz
    if law and not low <= rate <= high:
        raise ConfigError(src, "loop.rate_hz", f"expected {low:g}..{high:g} Hz, the rates at which {ctl_src}'s "
                          f"{config.controller} gains were shown to track ({config.controller}.stable_rate_hz, "
                          f"benchmarks/bench_rates.py), got {rate:g}")
    nyquist = rate / 2
    for key, hz in (("estimator.velocity_bandwidth_hz", c.estimator.velocity_bandwidth_hz),
                    ("smc.sdot_filter_hz", c.smc.sdot_filter_hz), ("fsmc.sdot_filter_hz", c.fsmc.sdot_filter_hz)):
        if hz > nyquist:
            raise ConfigError(ctl_src, key, f"expected at most half the loop rate ({nyquist:g} Hz at "
                              f"loop.rate_hz = {rate:g}), got {hz:g}")

    # The rate: one cycle's frames must fit in the TPDO wait, and the cycle sends the master's heartbeat.
    from .fieldbus import profile_budget
    bitrate = int(config.bus.get("bitrate", 1_000_000))
    budget = profile_budget(config.profile, 2, bitrate, rate)
    window_us = config.loop.tpdo_wait_fraction * period_s * 1e6
    if budget.time_worst_us > window_us:
        fastest = config.loop.tpdo_wait_fraction / budget.time_worst_us * 1e6
        raise ConfigError(src, "loop.rate_hz", f"expected at most {fastest:.0f} Hz: one cycle takes "
                          f"{budget.time_worst_us:.0f} µs of the bus at {bitrate} bit/s (worst case, "
                          f"`fivebar-rt bus-budget`), more than the TPDO wait ({window_us:.0f} µs), got {rate:g}")
    if period_s * 1e3 > config.profile.heartbeat.master_producer_ms:
        raise ConfigError(src, "loop.rate_hz", f"expected at least {1e3 / config.profile.heartbeat.master_producer_ms:g}"
                          f" Hz: the cycle sends the master's heartbeat every {config.profile.heartbeat.master_producer_ms}"
                          f" ms ({profile_src}), got {rate:g}")

    # Watchdogs: counts of cycles, bounded in time at this rate.
    s = config.safety
    for key, cycles, limit_s in (("safety.tpdo_missing_cycles", s.tpdo_missing_cycles, TPDO_LOSS_MAX_S),
                                 ("safety.stop_timeout_cycles", s.stop_timeout_cycles, STOP_TIMEOUT_MAX_S)):
        if cycles * period_s > limit_s * (1 + 1e-9):
            raise ConfigError(src, key, f"expected at most {math.floor(limit_s * rate + 1e-9)} cycles "
                              f"({limit_s * 1e3:g} ms at {rate:g} Hz), got {cycles}")
    if s.encoder_jump_rad * rate > ENCODER_SPEED_MAX_RADPS:
        raise ConfigError(src, "safety.encoder_jump_rad", f"expected at most {ENCODER_SPEED_MAX_RADPS / rate:.4g} rad "
                          f"per cycle (6000 rpm at {rate:g} Hz), got {s.encoder_jump_rad:g}")
    if s.singularity_margin >= config.trajectory.singularity_margin:
        raise ConfigError(src, "safety.singularity_margin", f"expected less than trajectory.singularity_margin "
                          f"({config.trajectory.singularity_margin:g}, what a path must keep), got {s.singularity_margin:g}")
    for i, key in enumerate(("safety.th2_limits_deg", "safety.th5_limits_deg")):
        low, high = (s.th2_limits_deg, s.th5_limits_deg)[i]
        ref = config.operator.reference_posture_deg[i]
        if not low < ref < high:
            raise ConfigError(src, key, f"expected limits around the reference posture ({ref:g}°, "
                              f"operator.reference_posture_deg), got [{low:g}, {high:g}]")

    # Memory: the tabulated path is built (and locked) before the drives enable.
    rows = table_cycles(config.trajectory.path, period_s)
    if rows > MAX_TABLE_CYCLES:
        p = config.trajectory.path
        raise ConfigError(src, "trajectory.path.period_s", f"expected (ramp_s + period_s / speed) × loop.rate_hz "
                          f"≤ {MAX_TABLE_CYCLES} cycles (the tabulated path), got ({p.ramp_s:g} + {p.period_s:g} / "
                          f"{p.speed:g}) × {rate:g} = {rows:.0f}")


def check_path(config: DaemonConfig) -> None:
    """TrajectoryError (exit 4) at the first time and point where the path leaves the workspace.

    Checks the ramp and one period: every point a repeating path ever takes,
    and all of the tabulated path (built before the loop).
    """
    from .model import FiveBar
    from .trajectory import Path as TaskPath
    from .trajectory import check_workspace

    path = config.trajectory.path
    span = path.period_s / path.speed + (0.0 if path.kind == "point-to-point" else path.ramp_s)
    check_workspace(FiveBar(config.robot.robot), TaskPath(path), config.trajectory.singularity_margin, span)


def _fuzzy(path: Path) -> dict[str, Any]:
    """The fuzzy file's mapping, checked by building the system from it."""
    from .control.fuzzy import FuzzySystem
    data = load_yaml(path)
    FuzzySystem.from_mapping(data, path)
    return data


def _resolved(operator: OperatorConfig, here: Path) -> OperatorConfig:
    return dataclasses.replace(
        operator, socket=None if operator.socket is None else str(here / operator.socket),
        calibration_file=str(here / operator.calibration_file))


def load_operator_config(path: str | Path) -> OperatorConfig:
    """Only the `operator` section (what a `status`/`stop`/`estop` client needs), without loading the rest."""
    path = Path(path)
    data = load_yaml(path)
    section = data.get("operator", {}) if isinstance(data, dict) else {}
    return _resolved(from_mapping(OperatorConfig, section if section is not None else {}, path, "operator"),
                     path.parent)


__all__ = ["DaemonConfig", "OperatorConfig", "check_daemon_config", "check_path", "load_daemon_config",
           "load_operator_config", "ConfigError", "TrajectoryError"]
