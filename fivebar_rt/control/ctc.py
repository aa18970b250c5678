"""Computed torque (paper eq. 3–4, with H⁻¹ and ė where the paper prints a transpose and θ̇).

T = H⁻¹(n − F) with n = q̈_d − 2λė − λ²e, which is M·n + h in the model's terms; plus the
model's motor friction v·w + c·tanh(w/ε) at the estimated speed when it has one (identified
robots, docs/identification.md; none = the paper's law exactly).
"""
from __future__ import annotations

from dataclasses import dataclass
from math import tanh

from ..config import Range, required
from ..model import FiveBar
from .base import ControlOutput, JointReference, JointState


@dataclass(frozen=True, kw_only=True)
class CTCGains:
    lambda_per_s: float = required(Range(0.0, 500.0, "1/s", low_open=True), "a positive bandwidth")


class ComputedTorque:
    name = "ctc"

    def __init__(self, robot: FiveBar, gains: CTCGains):
        self.robot, self.gains = robot, gains
        lam = gains.lambda_per_s
        self.kd, self.kp = 2.0 * lam, lam * lam      # critically damped error dynamics
        self.mass_and_bias = robot.mass_and_bias_at
        self.friction = robot.friction

    def reset(self) -> None:
        pass

    def torque_applied(self, tau2: float, tau5: float) -> None:
        pass

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        kd, kp = self.kd, self.kp
        w2, w5 = state.w2, state.w5
        n2 = ref.a2 - kd * (w2 - ref.w2) - kp * (state.th2 - ref.th2)
        n5 = ref.a5 - kd * (w5 - ref.w5) - kp * (state.th5 - ref.th5)
        m11, m12, m22, h2, h5 = self.mass_and_bias(state.links, w2, w5)
        t2, t5 = m11 * n2 + m12 * n5 + h2, m12 * n2 + m22 * n5 + h5
        f = self.friction
        if f is not None:
            (v2, v5), (c2, c5), eps = f.viscous_nms, f.coulomb_nm, f.coulomb_smoothing_radps
            t2 += v2 * w2 + c2 * tanh(w2 / eps)
            t5 += v5 * w5 + c5 * tanh(w5 / eps)
        out.tau2 = out.tau_hat2 = t2
        out.tau5 = out.tau_hat5 = t5
        return out
