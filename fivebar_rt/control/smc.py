"""Sliding mode (paper eq. 5–6) and the fuzzy sliding mode built on it.

s = ė + λe;  T̂ = H⁻¹(q̈_d − λė − F) = M(q̈_d − λė) + h;  T = T̂ + switching term.
SMC's switching term is −k·tanh(s/Φ); FSMC's is k_f·T_f(s/S, ṡ/Ṡ) from the
paper's fuzzy system. ṡ comes from a first-order low-pass of the difference
of s: a raw difference of quantised encoder data is mostly noise.

Beyond the paper, each optional with 0 = the paper's laws exactly (docs/model.md):
an adaptive tool-payload mass and adaptive Coulomb friction (Slotine–Li
gradients on s) added to T̂, an approach surface s = ė + v·tanh(λe/v) that
closes a large error at speed v, and a disturbance observer that adds the
low-passed torque nothing else explains. A boundary-layer term alone leaves an
error in proportion to what the model does not know, and its gain cannot grow
without limit-cycling at 5 ms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import checked, non_negative, positive, required
from ..model import FiveBar
from ..model.kinematics import task_convective
from .base import ControlOutput, JointReference, JointState
from .fuzzy import paper_fuzzy

FRICTION_SMOOTHING_RADPS = 0.05   # the Coulomb estimate changes sign over this speed
CLIP_TOL_NM = 1e-4   # a torque the limit cut by more than this (the drives' unit is 1.27e-3 N·m) was clipped


@dataclass(frozen=True, kw_only=True)
class SMCGains:
    lambda_per_s: float = required(positive, "a positive sliding-surface slope (1/s)")
    k_nm: float = required(positive, "a positive switching gain (N·m)")
    phi_radps: float = required(positive, "a positive boundary-layer width (rad/s)")
    sdot_filter_hz: float = checked(50.0, positive, "a positive cut-off frequency (Hz)")
    disturbance_observer_hz: float = checked(0.0, non_negative, "a cut-off frequency ≥ 0 (Hz; 0 = off)")
    payload_adaptation: float = checked(0.0, non_negative, "an adaptation gain ≥ 0 (0 = off)")
    payload_max_kg: float = checked(2.0, positive, "a positive bound on the payload estimate (kg)")
    approach_speed_radps: float = checked(0.0, non_negative, "a speed ≥ 0 (rad/s; 0 = the paper's surface)")
    friction_adaptation: float = checked(0.0, non_negative, "an adaptation gain ≥ 0 (0 = off)")


@dataclass(frozen=True, kw_only=True)
class FSMCGains:
    lambda_per_s: float = required(positive, "a positive sliding-surface slope (1/s)")
    kf_nm: float = required(positive, "a positive fuzzy output gain (N·m)")
    s_range_radps: float = required(positive, "a positive normalisation range of s (rad/s)")
    sdot_range_radps2: float = required(positive, "a positive normalisation range of ṡ (rad/s²)")
    sdot_filter_hz: float = checked(50.0, positive, "a positive cut-off frequency (Hz)")
    disturbance_observer_hz: float = checked(0.0, non_negative, "a cut-off frequency ≥ 0 (Hz; 0 = off)")
    payload_adaptation: float = checked(0.0, non_negative, "an adaptation gain ≥ 0 (0 = off)")
    payload_max_kg: float = checked(2.0, positive, "a positive bound on the payload estimate (kg)")
    approach_speed_radps: float = checked(0.0, non_negative, "a speed ≥ 0 (rad/s; 0 = the paper's surface)")
    friction_adaptation: float = checked(0.0, non_negative, "an adaptation gain ≥ 0 (0 = off)")


class _SlidingBase:
    def __init__(self, robot: FiveBar, gains, dt: float):
        self.robot, self.gains, self.dt = robot, gains, dt
        # Discrete first-order low-passes with the configured cut-offs.
        self.sdot_alpha = 1.0 - math.exp(-2.0 * math.pi * gains.sdot_filter_hz * dt)
        self.dob_alpha = 1.0 - math.exp(-2.0 * math.pi * min(gains.disturbance_observer_hz, 0.05 / dt) * dt)
        self.gamma, self.payload_max = gains.payload_adaptation, gains.payload_max_kg
        self.gamma_f = gains.friction_adaptation
        speed = gains.approach_speed_radps
        self.error_band = speed / gains.lambda_per_s if speed else math.inf
        self.reset()

    def reset(self) -> None:
        self.prev_s2 = self.prev_s5 = None
        self.sdot2 = self.sdot5 = 0.0
        self.prev_w2 = self.prev_w5 = None
        self.disturbance2 = self.disturbance5 = 0.0
        self.payload = self.coulomb2 = self.coulomb5 = 0.0
        self.commanded2 = self.commanded5 = 0.0
        self.applied = [0.0, 0.0, 0.0, 0.0]   # torques of the last two cycles: (T2, T5)[k-1], (T2, T5)[k-2]
        self.clipped = 0   # cycles until no clipped torque is acting any more

    def torque_applied(self, tau2: float, tau5: float) -> None:
        """The torques this cycle actually sent (after limits); they act one period later."""
        a = self.applied
        a[2], a[3], a[0], a[1] = a[0], a[1], tau2, tau5
        if abs(tau2 - self.commanded2) > CLIP_TOL_NM or abs(tau5 - self.commanded5) > CLIP_TOL_NM:
            self.clipped = 2
        elif self.clipped:
            self.clipped -= 1

    def _surface(self, state: JointState, ref: JointReference, out: ControlOutput):
        lam = self.gains.lambda_per_s
        ed2, ed5 = state.w2 - ref.w2, state.w5 - ref.w5
        e2, e5 = state.th2 - ref.th2, state.th5 - ref.th5
        speed = self.gains.approach_speed_radps
        if speed:
            # s = ė + v·tanh(λe/v): the paper's surface near e = 0, an approach at speed v far off.
            z2, z5 = math.tanh(lam * e2 / speed), math.tanh(lam * e5 / speed)
            s2, s5 = ed2 + speed * z2, ed5 + speed * z5
            lam2, lam5 = lam * (1.0 - z2 * z2), lam * (1.0 - z5 * z5)
        else:
            s2, s5 = ed2 + lam * e2, ed5 + lam * e5
            lam2 = lam5 = lam
        if self.prev_s2 is not None:
            alpha, dt = self.sdot_alpha, self.dt
            self.sdot2 += alpha * ((s2 - self.prev_s2) / dt - self.sdot2)
            self.sdot5 += alpha * ((s5 - self.prev_s5) / dt - self.sdot5)
        self.prev_s2, self.prev_s5 = s2, s5
        v2, v5 = ref.a2 - lam2 * ed2, ref.a5 - lam5 * ed5
        m11, m12, m22, h2, h5 = self.robot.mass_and_bias_at(state.links, state.w2, state.w5)
        p2 = p5 = 0.0
        if self.gamma or self.gamma_f:
            # Adapt only inside the boundary layer (outside it the law is still reaching) and with
            # no clipped torque acting (the residual in s is then the limit's, not the model's). The
            # friction estimate, the smallest term, learns only on the path (not on the approach,
            # whose accelerations leave residuals in s that it would mistake for friction).
            band, eb = self.band, self.error_band
            adapt = not self.clipped and -band < s2 < band and -band < s5 < band
            if self.gamma:
                p2, p5 = self._payload(state, ref, s2, s5, adapt)
            if self.gamma_f:
                f2, f5 = self._coulomb(state, s2, s5, adapt and -eb < e2 < eb and -eb < e5 < eb)
                p2, p5 = p2 + f2, p5 + f5
        if self.dob_alpha and self.prev_w2 is not None:
            # What neither the model nor the payload estimate explains.
            dt, a = self.dt, self.applied
            acc2, acc5 = (state.w2 - self.prev_w2) / dt, (state.w5 - self.prev_w5) / dt
            self.disturbance2 += self.dob_alpha * (a[2] - (m11 * acc2 + m12 * acc5 + h2 + p2) - self.disturbance2)
            self.disturbance5 += self.dob_alpha * (a[3] - (m12 * acc2 + m22 * acc5 + h5 + p5) - self.disturbance5)
        self.prev_w2, self.prev_w5 = state.w2, state.w5
        out.tau_hat2 = m11 * v2 + m12 * v5 + h2 + p2 + self.disturbance2
        out.tau_hat5 = m12 * v2 + m22 * v5 + h5 + p5 + self.disturbance5
        out.s2, out.s5, out.sdot2, out.sdot5 = s2, s5, self.sdot2, self.sdot5

    def _payload(self, state: JointState, ref: JointReference, s2: float, s5: float, adapt: bool):
        """Torque (T2, T5) of the estimated tool payload on the reference motion, after one
        adaptation step of the estimate (Slotine–Li gradient) if `adapt`."""
        ls, g = state.links, self.robot.geometry
        l2, l3 = g.l2, g.l3
        # Payload torque = m·Jᵀ·(J·q̈_d + J̇·q̇_d): linear in m, on the reference (desired compensation).
        jx2, jy2 = -l2 * ls.s2 - l3 * ls.s3 * ls.d32, l2 * ls.c2 + l3 * ls.c3 * ls.d32
        jx5, jy5 = -l3 * ls.s3 * ls.d35, l3 * ls.c3 * ls.d35
        ax, ay = task_convective(g, ls, ref.w2, ref.w5)
        ax += jx2 * ref.a2 + jx5 * ref.a5
        ay += jy2 * ref.a2 + jy5 * ref.a5
        y2, y5 = jx2 * ax + jy2 * ay, jx5 * ax + jy5 * ay
        m = self.payload
        if adapt:
            m -= self.gamma * self.dt * (s2 * y2 + s5 * y5)
            m = 0.0 if m < 0.0 else (self.payload_max if m > self.payload_max else m)
            self.payload = m
        return m * y2, m * y5

    def _coulomb(self, state: JointState, s2: float, s5: float, adapt: bool):
        """Estimated Coulomb friction torque (T2, T5) at the estimated speed, after one adaptation
        step if `adapt`. The measured speed, not the reference's: friction opposes the actual
        motion, which on the approach is not the reference's."""
        r2, r5 = math.tanh(state.w2 / FRICTION_SMOOTHING_RADPS), math.tanh(state.w5 / FRICTION_SMOOTHING_RADPS)
        c2, c5 = self.coulomb2, self.coulomb5
        if adapt:
            step = self.gamma_f * self.dt
            c2, c5 = max(0.0, c2 - step * s2 * r2), max(0.0, c5 - step * s5 * r5)
            self.coulomb2, self.coulomb5 = c2, c5
        return c2 * r2, c5 * r5


class SlidingMode(_SlidingBase):
    name = "smc"

    def __init__(self, robot: FiveBar, gains: SMCGains, dt: float):
        super().__init__(robot, gains, dt)
        self.band = gains.phi_radps

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        self._surface(state, ref, out)
        k, phi = self.gains.k_nm, self.gains.phi_radps
        out.switch2 = -k * math.tanh(out.s2 / phi)
        out.switch5 = -k * math.tanh(out.s5 / phi)
        out.tau2 = self.commanded2 = out.tau_hat2 + out.switch2
        out.tau5 = self.commanded5 = out.tau_hat5 + out.switch5
        return out


class FuzzySlidingMode(_SlidingBase):
    name = "fsmc"

    def __init__(self, robot: FiveBar, gains: FSMCGains, dt: float, fuzzy=None):
        super().__init__(robot, gains, dt)
        self.band = gains.s_range_radps
        self.fuzzy = (fuzzy or paper_fuzzy()).surface()

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        self._surface(state, ref, out)
        g, fuzzy = self.gains, self.fuzzy
        out.switch2 = g.kf_nm * fuzzy(out.s2 / g.s_range_radps, out.sdot2 / g.sdot_range_radps2)
        out.switch5 = g.kf_nm * fuzzy(out.s5 / g.s_range_radps, out.sdot5 / g.sdot_range_radps2)
        out.tau2 = self.commanded2 = out.tau_hat2 + out.switch2
        out.tau5 = self.commanded5 = out.tau_hat5 + out.switch5
        return out
