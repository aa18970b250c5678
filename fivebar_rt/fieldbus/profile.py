"""Drive profile YAML -> frozen dataclasses, and the unit conversions at the
fieldbus edge (counts <-> rad, per mille <-> N·m, drive velocity units <-> rad/s).

A drive model is data (`drivers/<model>/profile.yaml` + its EDS); this module
checks it against the EDS once, when it is loaded, so a wrong object name,
an unmappable object or a PDO that the EDS does not have is a `ConfigError`
naming the file and key, not a surprise on the bus.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from fivebar_rt.config import ConfigError, Range, checked, from_mapping, load_yaml, required

from .codec import DATA_TYPES, OBJECTS, PdoLayout

TWO_PI = 2.0 * math.pi
INT16_MAX = 32767


def _node_id(v: int) -> bool:
    return 1 <= v <= 127


@dataclass(frozen=True)
class AxisConfig:
    """One motor axis: its drive's node id and how counts map to the link angle.

    angle_rad = zero_offset_rad + direction * counts * 2π / counts_per_rev;
    torque in the drive's frame = direction * torque in the model's frame.
    """

    node_id: int = required(_node_id, "a CANopen node id 1..127")
    direction: int = checked(1, lambda v: v in (1, -1), "1 or -1")
    zero_offset_rad: float = checked(0.0, Range(-TWO_PI, TWO_PI, "rad"), "an angle within one revolution")


@dataclass(frozen=True)
class PositionUnits:
    # 2**30 at most: ±1 revolution stays inside INTEGER32 (0x6064)
    counts_per_rev: int = required(Range(16, 2**30, "units per motor revolution"), "a positive integer")
    # Multi-turn absolute encoders keep their zero over a power cycle: `run` takes the zero offsets from the
    # daemon config. Incremental (the default) need `fivebar-rt calibrate` after every power-up.
    absolute: bool = False


@dataclass(frozen=True)
class VelocityUnits:
    units_per_rpm: float = checked(10.0, Range(0.0, 1e6, "0x606C units per rpm", low_open=True), "a positive number (10 = 0.1 rpm)")


@dataclass(frozen=True)
class TorqueUnits:
    rated_nm: float = required(Range(0.0, 100.0, "N·m", low_open=True), "a positive torque")
    max_nm: float = required(Range(0.0, 300.0, "N·m", low_open=True), "a positive torque (0x6072)")
    units_per_rated: int = checked(1000, Range(1, 10000), "a positive integer (1000 = per mille)")
    check_rated_torque: bool = True     # read 0x6076 (mN·m) at set-up and compare with rated_nm

    def __post_init__(self):
        units = self.max_nm / self.rated_nm * self.units_per_rated
        if units > INT16_MAX:
            raise ValueError("max_nm exceeds what INTEGER16 torque units can carry")
        if units < 1:   # the drive could be commanded nothing but zero
            raise ValueError(f"max_nm = {self.max_nm:g} N·m is less than one torque unit "
                             f"(rated_nm / units_per_rated = {self.rated_nm / self.units_per_rated:g} N·m)")


@dataclass(frozen=True)
class PdoConfig:
    number: int = required(lambda v: 1 <= v <= 4, "a PDO number 1..4 (predefined connection set)")
    entries: tuple[str, ...] = required(
        lambda v: len(v) > 0 and all(e in OBJECTS for e in v),
        "a non-empty list of object names, each one of: " + ", ".join(sorted(OBJECTS)),
    )
    transmission_type: int = checked(1, lambda v: 1 <= v <= 240, "a synchronous transmission type 1..240")


@dataclass(frozen=True)
class PdoSet:
    rpdo: PdoConfig
    tpdo: PdoConfig
    disable_unused: bool = True          # switch off the EDS's other PDOs (bus budget)

    def __post_init__(self):
        for key, pdo, needed in (("rpdo", self.rpdo, ("controlword", "target_torque")),
                                 ("tpdo", self.tpdo, ("statusword", "position_actual"))):
            missing = [n for n in needed if n not in pdo.entries]
            if missing:
                raise ValueError(f"{key}.entries must contain {', '.join(needed)} (missing {', '.join(missing)})")
            try:
                PdoLayout.of(pdo.entries)
            except ValueError as exc:
                raise ValueError(f"{key}.entries: {exc}") from None


@dataclass(frozen=True)
class HeartbeatTimes:
    # 0x1016/0x1017 take up to 65535 ms; a silent master or drive must be noticed within a second
    drive_producer_ms: int = required(Range(1, 500, "ms"), "a period (0x1017 on the drive)")
    drive_consumer_ms: int = required(Range(1, 1000, "ms"), "a timeout (0x1016 on the drive, watching the master)")
    master_producer_ms: int = required(Range(1, 500, "ms"), "a period (the master's own heartbeat)")
    master_consumer_ms: int = required(Range(1, 1000, "ms"), "a timeout (the master declares a drive lost)")

    def __post_init__(self):
        if self.drive_consumer_ms < 2 * self.master_producer_ms:
            raise ValueError("drive_consumer_ms must be at least 2 × master_producer_ms")
        if self.master_consumer_ms < 2 * self.drive_producer_ms:
            raise ValueError("master_consumer_ms must be at least 2 × drive_producer_ms")


@dataclass(frozen=True)
class StartupSdo:
    index: int = required(lambda v: 0 <= v <= 0xFFFF, "an object index 0x0000..0xFFFF")
    value: int = required(lambda v: True, "an integer")
    subindex: int = checked(0, lambda v: 0 <= v <= 0xFF, "a sub-index 0..255")
    name: str = ""


@dataclass(frozen=True)
class DriveProfile:
    name: str
    eds: str                                   # relative to the profile file
    position: PositionUnits
    torque: TorqueUnits
    pdo: PdoSet
    heartbeat: HeartbeatTimes
    description: str = ""
    mode_of_operation: int = checked(10, lambda v: v in (10, 4), "10 (cyclic synchronous torque) or 4 (profile torque)")
    mode_timeout_s: float = checked(0.5, Range(0.0, 10.0, "s", low_open=True), "a time to wait for 0x6061 to follow 0x6060")
    velocity: VelocityUnits = VelocityUnits()
    startup_sdo: tuple[StartupSdo, ...] = ()
    # derived in __post_init__ / load_profile
    eds_path: Path = field(init=False, default=Path())
    source: str = field(init=False, default="")
    rpdo_layout: PdoLayout = field(init=False)
    tpdo_layout: PdoLayout = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "rpdo_layout", PdoLayout.of(self.pdo.rpdo.entries))
        object.__setattr__(self, "tpdo_layout", PdoLayout.of(self.pdo.tpdo.entries))

    # --- units at the fieldbus edge -------------------------------------------------
    @property
    def rad_per_count(self) -> float:
        return TWO_PI / self.position.counts_per_rev

    @property
    def nm_per_unit(self) -> float:
        return self.torque.rated_nm / self.torque.units_per_rated

    @property
    def rad_s_per_velocity_unit(self) -> float:
        return TWO_PI / 60.0 / self.velocity.units_per_rpm

    @property
    def max_torque_units(self) -> int:
        """0x6072 and the master's clamp, in torque units (per mille of rated)."""
        return min(INT16_MAX, round(self.torque.max_nm / self.nm_per_unit))

    def counts_to_rad(self, counts: int) -> float:
        return counts * self.rad_per_count

    def rad_to_counts(self, rad: float) -> int:
        return round(rad / self.rad_per_count)

    def units_to_nm(self, units: int) -> float:
        return units * self.nm_per_unit

    def nm_to_units(self, nm: float) -> int:
        """Round to torque units and clamp to ± max torque (NaN -> 0)."""
        x = nm / self.nm_per_unit
        m = self.max_torque_units
        if x != x:
            return 0
        if x > m:
            return m
        if x < -m:
            return -m
        return round(x)


def load_profile(path: str | Path) -> DriveProfile:
    """Load and check a drive profile (and the EDS it names)."""
    path = Path(path)
    data = load_yaml(path)
    profile = from_mapping(DriveProfile, data, path)
    eds_path = (path.parent / profile.eds).resolve()
    object.__setattr__(profile, "eds_path", eds_path)
    object.__setattr__(profile, "source", str(path))
    check_against_eds(profile, load_eds(eds_path, source=str(path), key="eds"), str(path))
    return profile


def load_eds(eds_path: str | Path, node_id: int = 1, *, source: str = "", key: str = ""):
    """canopen ObjectDictionary of an EDS file; a missing or broken file is a ConfigError."""
    import canopen

    eds_path = Path(eds_path)
    if not eds_path.is_file():
        raise ConfigError(source or str(eds_path), key, f"EDS file {eds_path} not found")
    try:
        return canopen.import_od(str(eds_path), node_id)
    except Exception as exc:  # configparser / canopen errors of every kind
        raise ConfigError(source or str(eds_path), key, f"cannot parse EDS {eds_path}: {exc}") from None


def od_variable(od, index: int, subindex: int):
    """The ODVariable at index:subindex, or None."""
    import canopen.objectdictionary as cod

    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, cod.ODVariable):
        return obj if subindex == 0 else None
    return obj[subindex] if subindex in obj else None


def check_against_eds(profile: DriveProfile, od, source: str) -> None:
    """Every object the profile uses must exist in the EDS with the right type."""
    for key, pdo, comm_base, map_base in (("pdo.rpdo", profile.pdo.rpdo, 0x1400, 0x1600),
                                          ("pdo.tpdo", profile.pdo.tpdo, 0x1800, 0x1A00)):
        n = pdo.number - 1
        for idx in (comm_base + n, map_base + n):
            if idx not in od:
                raise ConfigError(source, f"{key}.number", f"the EDS has no object 0x{idx:04X} for PDO {pdo.number}")
        slots = [s for s in range(1, 9) if od_variable(od, map_base + n, s) is not None]
        if len(slots) < len(pdo.entries):
            raise ConfigError(source, f"{key}.entries",
                              f"0x{map_base + n:04X} has {len(slots)} mapping entries, {len(pdo.entries)} needed")
        for name in pdo.entries:
            index, sub, code = OBJECTS[name]
            var = od_variable(od, index, sub)
            if var is None:
                raise ConfigError(source, f"{key}.entries", f"{name} (0x{index:04X}:{sub:02X}) is not in the EDS")
            if not var.pdo_mappable:
                raise ConfigError(source, f"{key}.entries", f"{name} (0x{index:04X}) is not PDO-mappable in the EDS")
            if var.data_type != DATA_TYPES[code]:
                raise ConfigError(source, f"{key}.entries",
                                  f"{name} (0x{index:04X}) has data type 0x{var.data_type:04X} in the EDS, "
                                  f"expected 0x{DATA_TYPES[code]:04X}")
    for i, sdo in enumerate(profile.startup_sdo):
        var = od_variable(od, sdo.index, sdo.subindex)
        if var is None:
            raise ConfigError(source, f"startup_sdo[{i}]",
                              f"object 0x{sdo.index:04X}:{sdo.subindex:02X} is not in the EDS")
        if not var.writable:
            raise ConfigError(source, f"startup_sdo[{i}]",
                              f"object 0x{sdo.index:04X}:{sdo.subindex:02X} is read-only in the EDS")
    for idx in (0x1017, 0x1016, 0x6060, 0x6061, 0x6072):
        if idx not in od:
            raise ConfigError(source, "eds", f"the EDS lacks 0x{idx:04X}, which set-up writes or checks")


__all__ = [
    "AxisConfig", "DriveProfile", "HeartbeatTimes", "PdoConfig", "PdoSet", "PositionUnits", "StartupSdo",
    "TorqueUnits", "VelocityUnits", "load_eds", "load_profile", "od_variable",
]
