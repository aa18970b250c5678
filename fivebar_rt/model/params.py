"""Robot parameters (the paper's Table 1) and motor data as frozen dataclasses."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..config import ConfigError, checked, from_mapping, load_yaml, non_negative, positive, required

AssemblyMode = Literal["left", "right"]
WorkingMode = Literal["elbows-out", "elbows-in", "left-left", "right-right"]

# Which side of O2->P joint A lies on, and which side of O5->P joint B lies on (+1 left).
WORKING_MODE_SIDES = {
    "elbows-out": (1, -1),
    "elbows-in": (-1, 1),
    "left-left": (1, 1),
    "right-right": (-1, -1),
}

_LENGTH = "a positive length (m)"
_MASS = "a positive mass (kg)"
_INERTIA = "a positive inertia (kg·m²)"


@dataclass(frozen=True, kw_only=True)
class RobotParams:
    l1_m: float = required(positive, _LENGTH)
    l2_m: float = required(positive, _LENGTH)
    l3_m: float = required(positive, _LENGTH)
    l4_m: float = required(positive, _LENGTH)
    l5_m: float = required(positive, _LENGTH)
    m3_kg: float = required(positive, _MASS)
    m4_kg: float = required(positive, _MASS)
    jo2_kgm2: float = required(positive, _INERTIA)
    jo5_kgm2: float = required(positive, _INERTIA)
    j3_kgm2: float = required(positive, _INERTIA)
    j4_kgm2: float = required(positive, _INERTIA)
    lg3_m: float = required(non_negative, "a length ≥ 0 (m)")
    lg4_m: float = required(non_negative, "a length ≥ 0 (m)")
    m2_kg: float = checked(0.0, non_negative, "a mass ≥ 0 (kg)")
    lg2_m: float = checked(0.0, non_negative, "a length ≥ 0 (m)")
    m5_kg: float = checked(0.0, non_negative, "a mass ≥ 0 (kg)")
    lg5_m: float = checked(0.0, non_negative, "a length ≥ 0 (m)")
    payload_kg: float = checked(0.0, non_negative, "a mass ≥ 0 (kg)")
    gravity_mps2: tuple[float, float] = (0.0, 0.0)
    assembly_mode: AssemblyMode = "left"
    working_mode: WorkingMode = "elbows-out"

    def __post_init__(self):
        # A closed five-bar polygon exists only if every side is shorter than
        # the sum of the other four.
        sides = {"l1_m": self.l1_m, "l2_m": self.l2_m, "l3_m": self.l3_m, "l4_m": self.l4_m, "l5_m": self.l5_m}
        total = sum(sides.values())
        for name, length in sides.items():
            if length >= total - length:
                raise ValueError(
                    f"geometry cannot close: {name} = {length:g} m must be shorter than "
                    f"the sum of the other four links ({total - length:g} m)"
                )

    def scaled(self, mass_scale: float = 1.0, inertia_scale: float = 1.0, payload_kg: float | None = None):
        """A perturbed copy (model mismatch): masses and inertias scaled."""
        return dataclasses.replace(
            self,
            m3_kg=self.m3_kg * mass_scale,
            m4_kg=self.m4_kg * mass_scale,
            m2_kg=self.m2_kg * mass_scale,
            m5_kg=self.m5_kg * mass_scale,
            jo2_kgm2=self.jo2_kgm2 * inertia_scale,
            jo5_kgm2=self.jo5_kgm2 * inertia_scale,
            j3_kgm2=self.j3_kgm2 * inertia_scale,
            j4_kgm2=self.j4_kgm2 * inertia_scale,
            payload_kg=self.payload_kg if payload_kg is None else payload_kg,
        )


@dataclass(frozen=True, kw_only=True)
class MotorParams:
    model: str = "Delta ECMA-C20604RS"
    rated_torque_nm: float = required(positive, "a positive torque (N·m)")
    peak_torque_nm: float = required(positive, "a positive torque (N·m)")
    torque_limit_nm: float = required(positive, "a positive torque (N·m)")
    encoder_counts_per_rev: int = required(positive, "a positive integer (counts per revolution)")

    def __post_init__(self):
        if self.peak_torque_nm < self.rated_torque_nm:
            raise ValueError("peak_torque_nm must be at least rated_torque_nm")
        if self.torque_limit_nm > self.peak_torque_nm:
            raise ValueError("torque_limit_nm must not exceed peak_torque_nm")


@dataclass(frozen=True, kw_only=True)
class MotorFriction:
    """Friction at the motors (axis 2, axis 5): v·w + c·tanh(w/ε), as `fivebar-rt identify` writes it.
    All zero (the default) = no friction in the model: the control laws are then exactly the paper's."""
    viscous_nms: tuple[float, float] = (0.0, 0.0)
    coulomb_nm: tuple[float, float] = (0.0, 0.0)
    coulomb_smoothing_radps: float = checked(0.01, positive, "a positive speed (rad/s) over which friction changes sign")

    def __post_init__(self):
        for name in ("viscous_nms", "coulomb_nm"):
            if min(getattr(self, name)) < 0.0:
                raise ValueError(f"friction.{name} must be ≥ 0 on both axes, got {list(getattr(self, name))}")

    @property
    def active(self) -> bool:
        return any(self.viscous_nms) or any(self.coulomb_nm)


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    robot: RobotParams
    motors: MotorParams
    friction: MotorFriction = MotorFriction()   # optional section; identified robots have one


def load_robot_config(path: str | Path) -> RobotConfig:
    return from_mapping(RobotConfig, load_yaml(path), path)


__all__ = ["TABLE1", "RobotParams", "MotorParams", "MotorFriction", "RobotConfig", "load_robot_config", "ConfigError",
           "WORKING_MODE_SIDES"]


# The seed paper's Table 1; config/robot.yaml ships the same values (a test holds them equal).
TABLE1 = RobotParams(
    l1_m=0.310, l2_m=0.250, l3_m=0.250, l4_m=0.250, l5_m=0.250,
    m3_kg=0.495, m4_kg=0.449,
    jo2_kgm2=11.7e-3, jo5_kgm2=12.0e-3, j3_kgm2=4.49e-3, j4_kgm2=5.51e-3,
    lg3_m=0.134, lg4_m=0.126,
)
