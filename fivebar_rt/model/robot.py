"""`FiveBar`: frozen parameters plus the kinematics and dynamics as methods.

A thin facade over the pure functions in `kinematics` and `dynamics`, holding
the parameters as plain float tuples so each call avoids attribute lookups.
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

from . import dynamics, kinematics
from .kinematics import KinematicsError
from .params import TABLE1, WORKING_MODE_SIDES, RobotParams, load_robot_config

_ASSEMBLY_SIGN = {"left": 1, "right": -1}


class FiveBar:
    def __init__(self, params: RobotParams, friction=None):
        self.params = params
        # MotorFriction the control laws feed forward; None = none (their paper forms exactly)
        self.friction = friction if friction is not None and friction.active else None
        p = params
        self.geometry = kinematics.Geometry(p.l1_m, p.l2_m, p.l3_m, p.l4_m, p.l5_m)
        self.inertia = dynamics.lumped(p)
        self.assembly = _ASSEMBLY_SIGN[p.assembly_mode]
        self.working_sides = WORKING_MODE_SIDES[p.working_mode]
        # mass_and_bias_at(links, w2, w5): `mass_and_bias` for an already computed link state (the
        # control step computes it once). A partial, not a method: the laws call it every cycle.
        self.mass_and_bias_at = functools.partial(dynamics.mass_and_bias, self.geometry, self.inertia)

    @classmethod
    def table1(cls) -> FiveBar:
        return cls(TABLE1)

    @classmethod
    def from_yaml(cls, path: str | Path) -> FiveBar:
        return cls.from_config(load_robot_config(path))

    @classmethod
    def from_config(cls, config) -> FiveBar:
        """The robot of a `RobotConfig`, with its motor friction."""
        return cls(config.robot, config.friction)

    def replaced(self, **changes) -> FiveBar:
        """The same robot with some parameters changed (e.g. a perturbed plant)."""
        return FiveBar(dataclasses.replace(self.params, **changes), self.friction)

    # --- kinematics -----------------------------------------------------------
    def forward_kinematics(self, th2, th5, assembly=None):
        """(x, y, th3, th4): end-effector (m) and absolute passive angles (rad)."""
        return kinematics.forward(self.geometry, th2, th5, assembly or self.assembly)

    def inverse_kinematics(self, x, y, working_mode=None):
        """(th2, th5) placing the end-effector at (x, y) in the configured working mode."""
        side_a, side_b = WORKING_MODE_SIDES[working_mode] if working_mode else self.working_sides
        return kinematics.inverse(self.geometry, x, y, side_a, side_b)

    def link_state(self, th2, th5, assembly=None) -> kinematics.LinkState:
        return kinematics.link_state(self.geometry, th2, th5, assembly or self.assembly)

    def jacobian(self, th2, th5, assembly=None):
        """Task Jacobian ((dx/dth2, dx/dth5), (dy/dth2, dy/dth5))."""
        return kinematics.jacobian(self.geometry, self.link_state(th2, th5, assembly))

    def singularity_measures(self, th2, th5, assembly=None):
        """(serial 2, serial 5, parallel), each |sin| of a link-pair angle: 0 = singular."""
        return kinematics.singularity_measures(self.link_state(th2, th5, assembly))

    # --- dynamics -------------------------------------------------------------
    def mass_and_bias(self, th2, th5, w2, w5, assembly=None) -> tuple[float, float, float, float, float]:
        """(m11, m12, m22, h2, h5) with M·[a2, a5] + h = [T2, T5]."""
        ls = kinematics.link_state(self.geometry, th2, th5, assembly or self.assembly)
        return dynamics.mass_and_bias(self.geometry, self.inertia, ls, w2, w5)


    def forward_dynamics(self, th2, th5, w2, w5, t2, t5, assembly=None):
        """(a2, a5): motor angular accelerations (rad/s²) under torques (N·m)."""
        return dynamics.accelerations(*self.mass_and_bias(th2, th5, w2, w5, assembly), t2, t5)

    def affine(self, th2, th5, w2, w5, assembly=None):
        """The paper's eq. (1) for the motors: ((f2, f5), ((h2, g2), (h5, g5))) with a = F + H·T."""
        m11, m12, m22, b2, b5 = self.mass_and_bias(th2, th5, w2, w5, assembly)
        det = m11 * m22 - m12 * m12
        h11, h12, h22 = m22 / det, -m12 / det, m11 / det
        return (-(h11 * b2 + h12 * b5), -(h12 * b2 + h22 * b5)), ((h11, h12), (h12, h22))

    def link_accelerations(self, th2, th5, w2, w5, t2, t5, assembly=None):
        """(a2, a3, a4, a5): angular accelerations of all four links (rad/s²)."""
        ls = kinematics.link_state(self.geometry, th2, th5, assembly or self.assembly)
        a2, a5 = dynamics.accelerations(*dynamics.mass_and_bias(self.geometry, self.inertia, ls, w2, w5), t2, t5)
        _, _, c3, c4 = kinematics.convective(self.geometry, ls, w2, w5)
        return a2, ls.d32 * a2 + ls.d35 * a5 + c3, ls.d42 * a2 + ls.d45 * a5 + c4, a5

    def kinetic_energy(self, th2, th5, w2, w5, assembly=None):
        ls = kinematics.link_state(self.geometry, th2, th5, assembly or self.assembly)
        return dynamics.kinetic_energy(self.geometry, self.inertia, ls, w2, w5)


__all__ = ["FiveBar", "KinematicsError"]
