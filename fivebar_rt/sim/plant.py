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

from ..config import Range, checked
from ..model import FiveBar
from .integrator import Forces, rk4


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    """The simulated robot's departures from the model (ranges: a plausible mismatch, not a different robot)."""
    mass_scale: float = checked(1.0, Range(0.1, 10.0), "a scale factor")
    inertia_scale: float = checked(1.0, Range(0.1, 10.0), "a scale factor")
    payload_kg: float = checked(0.0, Range(0.0, 10.0, "kg"), "a mass at the end-effector, unknown to the controllers,")
    viscous_nms: float = checked(0.0, Range(0.0, 1.0, "N·m·s/rad"), "a viscous friction")
    coulomb_nm: float = checked(0.0, Range(0.0, 10.0, "N·m"), "a Coulomb friction")
    coulomb_smoothing_radps: float = checked(0.01, Range(1e-4, 10.0, "rad/s"),
                                             "a speed over which friction changes sign")
    disturbance_nm: float = checked(0.0, Range(0.0, 10.0, "N·m"), "a disturbance amplitude")
    disturbance_hz: float = checked(1.0, Range(0.0, 500.0, "Hz", low_open=True), "a disturbance frequency")
    # the integration runs period / max_substep_s steps per cycle: 10 µs at least bounds that work
    max_substep_s: float = checked(0.001, Range(1e-5, 0.01, "s"), "an integration step")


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


class StandInPlant:
    """Two independent rigid axes with inertia (kg·m²), semi-implicit Euler.

    Same attributes and `step` as `Plant`; used by tests,
    benchmarks and the `simdrive` fallback when no plant is provided.
    """

    def __init__(self, dt: float = 0.001, th2: float = math.radians(100), th5: float = math.radians(80),
                 j2: float = 11.7e-3, j5: float = 12.0e-3):
        self.dt = dt
        self.th2, self.th5 = th2, th5
        self.w2 = self.w5 = 0.0
        self.tau2 = self.tau5 = 0.0
        self.j2, self.j5 = j2, j5
        self.steps = 0

    def step(self, t2_nm: float, t5_nm: float) -> None:
        self.tau2, self.tau5 = t2_nm, t5_nm
        self.w2 += t2_nm / self.j2 * self.dt
        self.w5 += t5_nm / self.j5 * self.dt
        self.th2 += self.w2 * self.dt
        self.th5 += self.w5 * self.dt
        self.steps += 1
