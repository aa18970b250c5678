"""Motor-speed estimation from quantised encoder angles.

An alpha-beta tracking observer per axis (the discrete twin of a servo drive's
position PLL) with both poles at exp(−2π·f·dt): quantisation steps are
smoothed, a constant speed is tracked with no lag, and the reference
acceleration fed forward removes the lag on curved paths.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import Range, required


@dataclass(frozen=True, kw_only=True)
class EstimatorConfig:
    # above 200 Hz the observer passes the encoder's quantisation noise into the speed
    velocity_bandwidth_hz: float = required(Range(0.0, 200.0, "Hz", low_open=True), "a positive observer bandwidth")


class VelocityObserver:
    """One axis. `update(angle, accel_ff)` returns the estimated speed (rad/s)."""
    __slots__ = ("dt", "alpha", "beta", "half_dt2", "angle", "speed", "primed")

    def __init__(self, dt: float, bandwidth_hz: float):
        # Nyquist caps the useful bandwidth; at long periods use a fifth of the sample rate.
        pole = math.exp(-2.0 * math.pi * min(bandwidth_hz, 0.2 / dt) * dt)
        self.dt, self.alpha, self.beta = dt, 1.0 - pole * pole, (1.0 - pole) ** 2
        self.half_dt2 = 0.5 * dt * dt
        self.reset()

    def reset(self, angle: float = 0.0, speed: float = 0.0) -> None:
        self.angle, self.speed, self.primed = angle, speed, False

    def update(self, measured: float, accel_ff: float = 0.0) -> float:
        if not self.primed:
            self.angle, self.primed = measured, True
        dt, speed = self.dt, self.speed
        predicted = self.angle + dt * speed + self.half_dt2 * accel_ff
        residual = measured - predicted
        self.angle = predicted + self.alpha * residual
        self.speed = speed = speed + (dt * accel_ff + self.beta * residual / dt)
        return speed
