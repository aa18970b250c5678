"""The simulated robot: the five-bar's own dynamics plus the non-idealities of real hardware.

The plant may differ from the controllers' nominal model (scaled masses and
inertias, a payload the model does not know) and adds torque saturation,
viscous + Coulomb friction at the motors and an optional sinusoidal torque
disturbance. It is integrated with fixed-step RK4, sub-stepped so no step
exceeds `max_substep_s`. Torque timing is the caller's: `step` holds the
given torques for one period; the one-period transport delay of docs/architecture.md §5 is
produced by whoever calls it (the offline loop, or the simulated drives that
apply an RPDO at the next SYNC).
"""
from __future__ import annotations

import functools
import importlib.util
import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

from ..config import checked, non_negative, positive
from ..model import FiveBar
from ..model import dynamics, kinematics


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    mass_scale: float = checked(1.0, positive, "a positive scale factor")
    inertia_scale: float = checked(1.0, positive, "a positive scale factor")
    payload_kg: float = checked(0.0, non_negative, "a mass ≥ 0 (kg) at the end-effector, unknown to the controllers")
    viscous_nms: float = checked(0.0, non_negative, "a viscous friction ≥ 0 (N·m·s/rad)")
    coulomb_nm: float = checked(0.0, non_negative, "a Coulomb friction ≥ 0 (N·m)")
    coulomb_smoothing_radps: float = checked(0.01, positive, "a positive speed (rad/s) over which friction changes sign")
    disturbance_nm: float = checked(0.0, non_negative, "a disturbance amplitude ≥ 0 (N·m)")
    disturbance_hz: float = checked(1.0, positive, "a positive disturbance frequency (Hz)")
    max_substep_s: float = checked(0.001, positive, "a positive integration step (s)")


class Forces(NamedTuple):
    """Motor torques the controllers' model does not know: friction and a disturbance."""
    viscous_nms: float
    coulomb_nm: float
    coulomb_smoothing_radps: float
    disturbance_nm: float
    disturbance_radps: float     # 2π·frequency


def motor_accelerations(g, k, assembly, f: Forces, th2, th5, w2, w5, t2, t5, time):
    """(a2, a5) of the plant under the motor torques (t2, t5) at `time` (s)."""
    if f.viscous_nms or f.coulomb_nm:
        eps = f.coulomb_smoothing_radps
        t2 -= f.viscous_nms * w2 + f.coulomb_nm * math.tanh(w2 / eps)
        t5 -= f.viscous_nms * w5 + f.coulomb_nm * math.tanh(w5 / eps)
    if f.disturbance_nm:
        d = f.disturbance_nm * math.sin(f.disturbance_radps * time)
        t2, t5 = t2 + d, t5 - d
    ls = kinematics.link_state(g, th2, th5, assembly)
    return dynamics.accelerations(*dynamics.mass_and_bias(g, k, ls, w2, w5), t2, t5)


def rk4(g, k, assembly, f: Forces, q2, q5, v2, v5, time, t2, t5, h, substeps):
    """(q2, q5, v2, v5, time) after `substeps` RK4 steps of h seconds with the torques held.

    Pure floats: `fivebar_rt.sim.compiled` compiles this same source with numba."""
    for _ in range(substeps):
        a2, a5 = motor_accelerations(g, k, assembly, f, q2, q5, v2, v5, t2, t5, time)
        b2, b5 = motor_accelerations(g, k, assembly, f, q2 + 0.5 * h * v2, q5 + 0.5 * h * v5,
                                     v2 + 0.5 * h * a2, v5 + 0.5 * h * a5, t2, t5, time + 0.5 * h)
        c2, c5 = motor_accelerations(g, k, assembly, f, q2 + 0.5 * h * (v2 + 0.5 * h * a2),
                                     q5 + 0.5 * h * (v5 + 0.5 * h * a5),
                                     v2 + 0.5 * h * b2, v5 + 0.5 * h * b5, t2, t5, time + 0.5 * h)
        d2, d5 = motor_accelerations(g, k, assembly, f, q2 + h * (v2 + 0.5 * h * b2), q5 + h * (v5 + 0.5 * h * b5),
                                     v2 + h * c2, v5 + h * c5, t2, t5, time + h)
        q2 += h * (v2 + h * (a2 + b2 + c2) / 6.0)
        q5 += h * (v5 + h * (a5 + b5 + c5) / 6.0)
        v2 += h * (a2 + 2.0 * b2 + 2.0 * c2 + d2) / 6.0
        v5 += h * (a5 + 2.0 * b5 + 2.0 * c5 + d5) / 6.0
        time += h
    return q2, q5, v2, v5, time


@functools.cache
def compiled_available() -> bool:
    """Whether the compiled integrator loads: numba installed (the `fast` extra) and able to compile
    or load its cache. If numba is there but fails (no writable cache directory, say), say so once
    and use the pure-Python plant."""
    if importlib.util.find_spec("numba") is None:
        return False
    try:
        from . import compiled  # noqa: F401
    except Exception as exc:   # numba raises a variety (RuntimeError, its own errors, OSError)
        warnings.warn(f"compiled plant unavailable, integrating in pure Python: {exc}", RuntimeWarning, 2)
        return False
    return True


class Plant:
    """True state of the linkage; `step(T2, T5)` advances one control period.

    `compiled`: integrate with the numba-compiled `rk4` (same source, same
    floats to ≤ 1e-12); None = whenever `compiled_available()`. numba is
    imported here, on the first compiled plant, never by `import fivebar_rt`.
    """

    def __init__(self, nominal: FiveBar, config: PlantConfig, dt: float, torque_limit_nm: float,
                 counts_per_rev: int, th2: float, th5: float, w2: float = 0.0, w5: float = 0.0,
                 compiled: bool | None = None):
        self.robot = FiveBar(nominal.params.scaled(
            config.mass_scale, config.inertia_scale, payload_kg=nominal.params.payload_kg + config.payload_kg))
        self.config, self.dt, self.torque_limit_nm = config, dt, torque_limit_nm
        self.substeps = max(1, math.ceil(dt / config.max_substep_s - 1e-9))
        self.counts_per_rad = counts_per_rev / (2.0 * math.pi)
        self.th2, self.th5, self.w2, self.w5 = th2, th5, w2, w5
        self.tau2 = self.tau5 = 0.0
        self.time = 0.0
        self.forces = Forces(config.viscous_nms, config.coulomb_nm, config.coulomb_smoothing_radps,
                             config.disturbance_nm, 2.0 * math.pi * config.disturbance_hz)
        self.compiled = compiled_available() if compiled is None else compiled
        if self.compiled:
            from . import compiled as fast
            self._fast = fast.rk4_packed
            self._packed = fast.pack(self.robot, self.forces, dt / self.substeps, self.substeps, self.counts_per_rad)

    def step(self, t2_nm: float, t5_nm: float) -> None:
        self.step_and_read(t2_nm, t5_nm)

    def step_and_read(self, t2_nm: float, t5_nm: float):
        """`step`, then `encoder_angles()`: the compiled plant does both in one call (the offline
        loop's, a call and a quarter microsecond less per cycle)."""
        limit = self.torque_limit_nm
        t2 = limit if t2_nm > limit else -limit if t2_nm < -limit else t2_nm
        t5 = limit if t5_nm > limit else -limit if t5_nm < -limit else t5_nm
        self.tau2, self.tau5 = t2, t5
        if self.compiled:
            self.th2, self.th5, self.w2, self.w5, self.time, enc2, enc5 = self._fast(
                self._packed, self.th2, self.th5, self.w2, self.w5, self.time, t2, t5)
            return enc2, enc5
        r = self.robot
        self.th2, self.th5, self.w2, self.w5, self.time = rk4(
            r.geometry, r.inertia, r.assembly, self.forces, self.th2, self.th5, self.w2, self.w5,
            self.time, t2, t5, self.dt / self.substeps, self.substeps)
        return self.encoder_angles()

    def encoder_angles(self):
        """Motor angles as an encoder of `counts_per_rev` reports them (quantised)."""
        k = self.counts_per_rad
        return round(self.th2 * k) / k, round(self.th5 * k) / k


def make_plant(config_path, plant: PlantConfig | None = None) -> Plant:
    """The plant a daemon config implies: its robot, rate and zero posture, at rest.

    The robot starts where every drive's position reads 0 (the axes' zero
    offsets: the reference posture th2 = 100°, th5 = 80° in the shipped config).
    `plant` defaults to the config's `sim.plant` section, else the nominal robot.
    """
    from pathlib import Path

    from ..config import ConfigError, from_mapping, load_yaml
    from ..model import load_robot_config

    path = Path(config_path)
    data = load_yaml(path)
    try:
        robot = load_robot_config(path.parent / data["robot"])
        rate_hz = float((data.get("loop") or {}).get("rate_hz", 1000.0))
        zero2 = float(data["axes"]["motor2"].get("zero_offset_rad", 0.0))
        zero5 = float(data["axes"]["motor5"].get("zero_offset_rad", 0.0))
        if plant is None:
            plant = from_mapping(PlantConfig, (data.get("sim") or {}).get("plant") or {}, path, "sim.plant")
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ConfigError(str(path), "", f"expected a daemon config with robot, axes.motor2/motor5 and loop "
                          f"sections ({exc})") from None
    motors = robot.motors
    return Plant(FiveBar(robot.robot), plant, 1.0 / rate_hz, motors.peak_torque_nm, motors.encoder_counts_per_rev,
                 zero2, zero5)
