"""Computed torque (paper eq. 3–4, with H⁻¹ and ė where the paper prints a transpose and θ̇).

T = H⁻¹(n − F) with n = q̈_d − 2λė − λ²e, which is M·n + h in the model's terms; plus the
model's motor friction v·w + c·tanh(w/ε) at the estimated speed when it has one (identified
robots, docs/identification.md; none = the paper's law exactly).
"""
from __future__ import annotations

from dataclasses import dataclass
from math import tanh

from ..config import Range, checked, required
from ..model import FiveBar
from .base import RATE_RANGE, RATE_TEXT, RATES, ControlOutput, JointReference, JointState
from .predict import HoldAcceleration, ahead


@dataclass(frozen=True, kw_only=True)
class CTCGains:
    lambda_per_s: float = required(Range(0.0, 500.0, "1/s", low_open=True), "a positive bandwidth")
    delay_compensation: bool = False      # control the state one period on (control/predict.py)
    hold_feedforward: bool = False        # feed forward the reference's mean acceleration over the torque's period
    observer_hold_mean: bool = False      # the speed observer carries that period's mean acceleration (cycle.py)
    stable_rate_hz: tuple[float, float] = checked(RATES, RATE_RANGE, RATE_TEXT)


class ComputedTorque:
    name = "ctc"

    def __init__(self, robot: FiveBar, gains: CTCGains, dt: float = 0.001):
        self.robot, self.gains, self.dt = robot, gains, dt
        self.predict = gains.delay_compensation
        self.hold = HoldAcceleration() if gains.hold_feedforward else None
        self.observer_hold_mean = gains.observer_hold_mean
        lam = gains.lambda_per_s
        self.kd, self.kp = 2.0 * lam, lam * lam      # critically damped error dynamics
        self.mass_and_bias = robot.mass_and_bias_at
        self.friction = robot.friction
        self.reset()

    def reset(self) -> None:
        self.flight2 = self.flight5 = self.extra2 = self.extra5 = 0.0   # the predictor's (delay_compensation)
        if self.hold is not None:
            self.hold.reset()

    def torque_applied(self, tau2: float, tau5: float) -> None:
        self.flight2, self.flight5 = tau2, tau5

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        kd, kp = self.kd, self.kp
        w2, w5 = state.w2, state.w5
        m11, m12, m22, h2, h5 = self.mass_and_bias(state.links, w2, w5)
        a2, a5 = ref.a2, ref.a5
        if self.hold is not None:
            a2, a5 = self.hold.at(a2, a5)
        if self.predict:   # the state and reference one period on, when this torque starts acting
            th2, th5, w2, w5, rth2, rth5, rw2, rw5 = ahead(self.dt, state, ref, self.flight2 - self.extra2,
                                                           self.flight5 - self.extra5, m11, m12, m22, h2, h5)
            n2 = a2 - kd * (w2 - rw2) - kp * (th2 - rth2)
            n5 = a5 - kd * (w5 - rw5) - kp * (th5 - rth5)
        else:
            n2 = a2 - kd * (w2 - ref.w2) - kp * (state.th2 - ref.th2)
            n5 = a5 - kd * (w5 - ref.w5) - kp * (state.th5 - ref.th5)
        t2, t5 = m11 * n2 + m12 * n5 + h2, m12 * n2 + m22 * n5 + h5
        f = self.friction
        if f is not None:
            (v2, v5), (c2, c5), eps = f.viscous_nms, f.coulomb_nm, f.coulomb_smoothing_radps
            f2, f5 = v2 * w2 + c2 * tanh(w2 / eps), v5 * w5 + c5 * tanh(w5 / eps)
            t2 += f2
            t5 += f5
            self.extra2, self.extra5 = f2, f5
        out.tau2 = out.tau_hat2 = t2
        out.tau5 = out.tau_hat5 = t5
        return out
