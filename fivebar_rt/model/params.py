"""Robot parameters (the paper's Table 1) and motor data as frozen dataclasses."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..config import ConfigError, Invalid, Range, checked, from_mapping, load_yaml, required

AssemblyMode = Literal["left", "right"]
WorkingMode = Literal["elbows-out", "elbows-in", "left-left", "right-right"]

# Which side of O2->P joint A lies on, and which side of O5->P joint B lies on (+1 left).
WORKING_MODE_SIDES = {
    "elbows-out": (1, -1),
    "elbows-in": (-1, 1),
    "left-left": (1, 1),
    "right-right": (-1, -1),
}

# Ranges: a table-top five-bar (links from 1 cm to 2 m, link masses up to 20 kg); the dynamics
# hold for any values, the ranges catch a typo's order of magnitude.
_LINK = Range(0.01, 2.0, "m")
_MASS = Range(0.0, 20.0, "kg", low_open=True)
_MASS0 = Range(0.0, 20.0, "kg")
_INERTIA = Range(0.0, 1.0, "kg·m²", low_open=True)
_COM = Range(0.0, 2.0, "m")
G_MAX_MPS2 = 10.0    # gravity in the robot's plane: at most all of it (the plane vertical; 9.78..9.83 on Earth)


@dataclass(frozen=True, kw_only=True)
class RobotParams:
    l1_m: float = required(_LINK, "a length")
    l2_m: float = required(_LINK, "a length")
    l3_m: float = required(_LINK, "a length")
    l4_m: float = required(_LINK, "a length")
    l5_m: float = required(_LINK, "a length")
    m3_kg: float = required(_MASS, "a mass")
    m4_kg: float = required(_MASS, "a mass")
    jo2_kgm2: float = required(_INERTIA, "an inertia")
    jo5_kgm2: float = required(_INERTIA, "an inertia")
    j3_kgm2: float = required(_INERTIA, "an inertia")
    j4_kgm2: float = required(_INERTIA, "an inertia")
    lg3_m: float = required(_COM, "a distance along the link (at most l3_m)")
    lg4_m: float = required(_COM, "a distance along the link (at most l4_m)")
    m2_kg: float = checked(0.0, _MASS0, "a mass")
    lg2_m: float = checked(0.0, _COM, "a distance along the link (at most l2_m)")
    m5_kg: float = checked(0.0, _MASS0, "a mass")
    lg5_m: float = checked(0.0, _COM, "a distance along the link (at most l5_m)")
    payload_kg: float = checked(0.0, Range(0.0, 10.0, "kg"), "a point mass at the end-effector")
    gravity_mps2: tuple[float, float] = checked(
        (0.0, 0.0), Range(-G_MAX_MPS2, G_MAX_MPS2, "m/s²"), "gravity in the robot's plane (x, y; magnitude ≤ 10),")
    assembly_mode: AssemblyMode = "left"
    working_mode: WorkingMode = "elbows-out"

    def __post_init__(self):
        # A closed five-bar polygon exists only if every side is shorter than
        # the sum of the other four.
        sides = {"l1_m": self.l1_m, "l2_m": self.l2_m, "l3_m": self.l3_m, "l4_m": self.l4_m, "l5_m": self.l5_m}
        total = sum(sides.values())
        for name, length in sides.items():
            if length >= total - length:
                raise Invalid(name, f"geometry cannot close: {name} = {length:g} m must be shorter than "
                                    f"the sum of the other four links ({total - length:g} m)")
        for com, link in (("lg2_m", "l2_m"), ("lg3_m", "l3_m"), ("lg4_m", "l4_m"), ("lg5_m", "l5_m")):
            if getattr(self, com) > getattr(self, link):
                raise Invalid(com, f"expected a centre of mass within its link (0 to {link} = "
                                   f"{getattr(self, link):g} m), got {getattr(self, com):g}")
        if math.hypot(*self.gravity_mps2) > G_MAX_MPS2 * (1 + 1e-9):
            raise Invalid("gravity_mps2", f"expected gravity of magnitude ≤ {G_MAX_MPS2:g} m/s², got "
                                          f"{math.hypot(*self.gravity_mps2):g}")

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


_TORQUE = Range(0.0, 100.0, "N·m", low_open=True)   # servo motors for a table-top linkage: well below 100 N·m


@dataclass(frozen=True, kw_only=True)
class MotorParams:
    model: str = "Delta ECMA-C20604RS"
    rated_torque_nm: float = required(_TORQUE, "a torque")
    peak_torque_nm: float = required(_TORQUE, "a torque (at least rated_torque_nm)")
    torque_limit_nm: float = required(_TORQUE, "a torque (at most peak_torque_nm)")
    # 2**30 at most: ±1 revolution stays inside the drives' INTEGER32 position
    encoder_counts_per_rev: int = required(Range(16, 2**30, "counts per revolution"), "an integer")

    def __post_init__(self):
        if self.peak_torque_nm < self.rated_torque_nm:
            raise Invalid("peak_torque_nm", f"expected at least rated_torque_nm ({self.rated_torque_nm:g} N·m), "
                                            f"got {self.peak_torque_nm:g}")
        if self.torque_limit_nm > self.peak_torque_nm:
            raise Invalid("torque_limit_nm", f"expected at most peak_torque_nm ({self.peak_torque_nm:g} N·m), "
                                             f"got {self.torque_limit_nm:g}")


@dataclass(frozen=True, kw_only=True)
class MotorFriction:
    """Friction at the motors (axis 2, axis 5): v·w + c·tanh(w/ε), as `fivebar-rt identify` writes it.
    All zero (the default) = no friction in the model: the control laws are then exactly the paper's."""
    viscous_nms: tuple[float, float] = checked((0.0, 0.0), Range(0.0, 1.0, "N·m·s/rad"), "a viscous coefficient, each")
    coulomb_nm: tuple[float, float] = checked((0.0, 0.0), Range(0.0, 3.0, "N·m"), "a Coulomb torque, each")
    coulomb_smoothing_radps: float = checked(0.01, Range(0.0, 1.0, "rad/s", low_open=True),
                                             "a speed over which friction changes sign")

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
