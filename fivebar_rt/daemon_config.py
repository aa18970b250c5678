"""The daemon's configuration (config/fivebar.yaml) and the files it points to."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from .config import ConfigError, checked, from_mapping, load_yaml, positive, required
from .control.build import ControllerName, ControllersConfig, load_controllers
from .fieldbus import AxisConfig, DriveProfile, check_bus_config, load_profile
from .log import LogSettings
from .model import RobotConfig, load_robot_config
from .ops.protocol import DEFAULT_SOCKET
from .safety import SafetyConfig
from .sim.plant import PlantConfig
from .trajectory import PathConfig


@dataclass(frozen=True, kw_only=True)
class Axes:
    motor2: AxisConfig
    motor5: AxisConfig

    def __post_init__(self):
        if self.motor2.node_id == self.motor5.node_id:
            raise ValueError(f"motor2 and motor5 share node id {self.motor2.node_id}")


@dataclass(frozen=True, kw_only=True)
class LoopConfig:
    rate_hz: float = checked(1000.0, positive, "a positive rate (Hz)")
    tpdo_wait_fraction: float = checked(0.6, lambda v: 0 < v < 1, "a fraction of the period in (0, 1)")
    rt_priority: int | None = 80
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = True
    boot_timeout_s: float = checked(3.0, positive, "a positive time (s)")
    enable_timeout_s: float = checked(1.0, positive, "a positive time (s)")


@dataclass(frozen=True, kw_only=True)
class TrajectoryConfig:
    path: PathConfig
    approach_speed_mps: float = checked(0.05, positive, "a positive speed (m/s)")
    singularity_margin: float = checked(0.3, positive, "a positive |sin| margin")
    duration_s: float | None = None      # tracking time; None: until stopped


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
    reference_posture_deg: tuple[float, float] = (100.0, 80.0)   # th2, th5 held during `calibrate`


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

    def replace(self, **changes) -> "DaemonConfig":
        return dataclasses.replace(self, **changes)


def load_daemon_config(path: str | Path) -> DaemonConfig:
    path = Path(path)
    raw = from_mapping(_DaemonFile, load_yaml(path), path)
    here = path.parent
    return DaemonConfig(
        source=str(path),
        robot=load_robot_config(here / raw.robot),
        controllers=load_controllers(here / raw.controllers),
        fuzzy=_fuzzy(here / raw.fuzzy),
        controller=raw.controller,
        profile=load_profile(here / raw.drive_profile),
        profile_path=(here / raw.drive_profile).resolve(),
        bus=check_bus_config(dict(raw.bus), str(path), "bus"),
        axes=raw.axes, loop=raw.loop, trajectory=raw.trajectory, safety=raw.safety, log=raw.log, sim=raw.sim,
        operator=_resolved(raw.operator, here),
    )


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


__all__ = ["DaemonConfig", "OperatorConfig", "load_daemon_config", "load_operator_config", "ConfigError"]
