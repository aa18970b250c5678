"""Adaptive base parameters: the sliding laws' model M̂(q; β̂), ĥ(q, q̇; β̂) learned on line.

The five-bar's dynamics are linear in five base parameters β (model/regressor.py): τ = Y(q, q̇, q̈)·β,
and every mass property (link masses and inertias, a tool payload at P) enters only through them.
So one estimate β̂ covers all of it where the payload estimate covers one mass at P. Per cycle:

    M̂ = Σ βⱼ·Jⱼᵀ Jⱼ,   ĥ = Σ βⱼ·Jⱼᵀ cⱼ   (xⱼ = θ₂, θ₅, θ₃, θ₄, P;  Jⱼ = ∂xⱼ/∂q,  cⱼ = ẍⱼ at q̈ = 0)

and, after the law has its s, one normalised Slotine–Li gradient step on the columns Yⱼ of the
regressor at the measured pose with the reference's speeds and accelerations (desired compensation),
along s or, with the law's `model_residual_hz`, along the residual torque it computes (control/smc.py).
Each parameter steps in its own scale σⱼ (half the width of its bounds), so the payload mass and the
link inertias, 2 kg and 0.01 kg·m², learn in the same time.
The bounds are what masses and inertias from `MASS_RANGE` of the model's, with a payload from 0 to
payload_max_kg, can give: M̂ stays a physical robot's.

Away from the path, with the laws' `approach_fit`, `ApproachFit` fits β (and the motors' friction) by least
squares to the torque sent and the motion it gave; the estimate takes that fit as the law reaches the path,
and the gradient refines it from there (docs/model.md, "Approach fit").

With a metric window (the laws' `model_metric_window_s` > 0) the step is taken along P instead of the fixed
σⱼ²: P is the covariance of a least-squares estimate of β over the last window of the path, P0 = diag(σⱼ²) its
prior, so parameters the path excites together are told apart (docs/model.md, "Metric").
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from ..model import FiveBar
from ..model.regressor import base_parameters

#: each link mass and inertia of the true robot is assumed within this factor of the model's
MASS_RANGE = (0.5, 2.0)
#: a step removes at most this fraction of the missing torque a period (r = 20 1/s diverged at 10 ms)
MAX_STEP_FRACTION = 0.1
#: the metric takes each cycle's regressor as a measurement of noise this × floor²/fraction (docs/model.md, "Metric")
METRIC_NOISE_SCALE = 10.0
_MASS_FIELDS = ("m3_kg", "m4_kg", "jo2_kgm2", "jo5_kgm2", "j3_kgm2", "j4_kgm2")


def base_parameter_bounds(robot: FiveBar, payload_max_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of β₁..β₅ over every robot with its masses and inertias in MASS_RANGE × the model's
    and a payload in [0, payload_max_kg] (β is linear in each, so the corners bound it)."""
    p = robot.params
    low, high = MASS_RANGE
    rows = []
    for factors in itertools.product((low, high), repeat=len(_MASS_FIELDS)):
        for payload in (0.0, payload_max_kg):
            changes = {f: getattr(p, f) * k for f, k in zip(_MASS_FIELDS, factors)}
            rows.append(base_parameters(dataclasses.replace(p, payload_kg=payload, **changes))[:5])
    corners = np.array(rows)
    return corners.min(axis=0), corners.max(axis=0)


class BaseParameterEstimate:
    """β̂ and the model it gives; `model` then `learn` once per cycle, in that order."""

    def __init__(self, robot: FiveBar, rate_per_s: float, floor_nm: float, payload_max_kg: float, dt: float,
                 slope_nm_per_radps: float, metric_window_s: float = 0.0):
        p = robot.params
        _, l2, l3, l4, l5 = robot.geometry
        self.lengths = (l2, l3, l4, l5)
        self.nominal = tuple(float(b) for b in base_parameters(p)[:5])
        low, high = base_parameter_bounds(robot, payload_max_kg)
        self.low, self.high = tuple(low.tolist()), tuple(high.tolist())
        self.bounds = self.low + self.high
        self.scale2 = tuple((0.5 * (h - lo)) ** 2 for lo, h in zip(self.low, self.high))
        # s ≈ −(torque the model misses)/slope near s = 0: the step takes the fraction rate·dt of it
        # (at most MAX_STEP_FRACTION; docs/model.md)
        fraction = min(rate_per_s * dt, MAX_STEP_FRACTION)
        self.step = fraction * slope_nm_per_radps
        self.floor2 = floor_nm * floor_nm
        # The metric forgets towards its prior at dt/window a cycle; the noise ∝ 1/fraction makes its information
        # grow in proportion to what the step learns, at any period (with floor² alone the direction the path
        # excites first stopped learning within tens of ms; with 1 × floor²/fraction what the end of an approach
        # taught it stayed in P for the window: docs/model.md).
        # (a window shorter than the period forgets everything each cycle: P stays P0, the fixed-scale step)
        self.metric_mix = min(dt / metric_window_s, 1.0) if metric_window_s else 0.0
        self.metric_noise2 = METRIC_NOISE_SCALE * self.floor2 / fraction
        self.inv_scale2 = tuple(1.0 / q for q in self.scale2)
        (self.gx, self.gy), self.gamma2, self.gamma5 = p.gravity_mps2, 0.0, 0.0
        if self.gx or self.gy:
            self.gamma2, self.gamma5 = (float(b) for b in base_parameters(p)[5:7])
        self.reset()

    def reset(self) -> None:
        self.beta = list(self.nominal)
        self.pose = (0.0,) * 17
        if self.metric_mix:   # P's upper triangle, row by row: p11 p12 p13 p14 p15 p22 … p55
            q1, q2, q3, q4, q5 = self.scale2
            self.metric = [q1, 0.0, 0.0, 0.0, 0.0, q2, 0.0, 0.0, 0.0, q3, 0.0, 0.0, q4, 0.0, q5]

    def model(self, ls, w2: float, w5: float) -> tuple[float, float, float, float, float]:
        """(m11, m12, m22, h2, h5) of the estimated robot at this link state and speed."""
        l2, l3, l4, l5 = self.lengths
        c2, s2, c3, s3, c4, s4, c5, s5, _, _, det, d32, d35, d42, d45 = ls
        b1, b2, b3, b4, b5 = self.beta
        # ẍ at q̈ = 0: θ̈₃, θ̈₄ from the loop closure's second derivative, P̈ from P = A + l3·e3 (and −g).
        # `kinematics.convective` and `task_convective` written in, as `dynamics.mass_and_bias` does:
        # a call costs 0.1–0.25 µs (docs/model.md, "Few calls on the hot path") and the step is over its budget.
        w3, w4 = d32 * w2 + d35 * w5, d42 * w2 + d45 * w5
        u2, u3, u4, u5 = l2 * w2 * w2, l3 * w3 * w3, l4 * w4 * w4, l5 * w5 * w5
        rx = u2 * c2 + u3 * c3 - u5 * c5 - u4 * c4
        ry = u2 * s2 + u3 * s3 - u5 * s5 - u4 * s4
        a3, a4 = (rx * c4 + ry * s4) / (l3 * det), (rx * c3 + ry * s3) / (l4 * det)
        pax = -u2 * c2 - l3 * (s3 * a3 + c3 * w3 * w3) - self.gx
        pay = -u2 * s2 + l3 * (c3 * a3 - s3 * w3 * w3) - self.gy
        j11, j12 = -l2 * s2 - l3 * s3 * d32, -l3 * s3 * d35
        j21, j22 = l2 * c2 + l3 * c3 * d32, l3 * c3 * d35
        self.pose = (c2, s2, c3, s3, c4, s4, c5, s5, det, d32, d35, d42, d45, j11, j12, j21, j22)
        m11 = b1 + b3 * d32 * d32 + b4 * d42 * d42 + b5 * (j11 * j11 + j21 * j21)
        m12 = b3 * d32 * d35 + b4 * d42 * d45 + b5 * (j11 * j12 + j21 * j22)
        m22 = b2 + b3 * d35 * d35 + b4 * d45 * d45 + b5 * (j12 * j12 + j22 * j22)
        h2 = b3 * d32 * a3 + b4 * d42 * a4 + b5 * (j11 * pax + j21 * pay)
        h5 = b3 * d35 * a3 + b4 * d45 * a4 + b5 * (j12 * pax + j22 * pay)
        if self.gamma2 or self.gamma5:
            gx, gy = self.gx, self.gy
            h2 -= self.gamma2 * (gy * c2 - gx * s2)
            h5 -= self.gamma5 * (gy * c5 - gx * s5)
        return m11, m12, m22, h2, h5

    def model_at(self, ls, w2: float, w5: float) -> tuple[float, float, float, float, float]:
        """`model` at another link state (the plan's), leaving the pose `learn` and `model_mass` read as it was."""
        pose = self.pose
        model = self.model(ls, w2, w5)
        self.pose = pose
        return model

    def learn(self, w2: float, w5: float, a2: float, a5: float, s2: float, s5: float) -> None:
        """One normalised gradient step: βⱼ ← βⱼ − rate·dt·slope·σⱼ²·Yⱼᵀs / (Y₀² + Σ σₖ²|Yₖ|²), clipped
        to the bounds. With slope·s the torque the model misses, the step removes the fraction rate·dt of
        it along Y (NLMS, stable for rate·dt < 2); Y₀ keeps a path that excites nothing from stepping far.

        Y is taken at the pose `model` last saw with the reference's speeds and accelerations (w, a):
        desired compensation (Sadegh–Horowitz). Y(q, q̇, q̈_d − λė) would hold −λė, which correlates with
        s = ė + λe itself and drove the payload mass to its bound at 10 ms."""
        acc3, acc4, y52, y55 = self.motion(self.pose, w2, w5, a2, a5)
        _, _, _, _, _, _, _, _, _, d32, d35, d42, d45, _, _, _, _ = self.pose
        if self.metric_mix:
            self._metric_step(a2, acc3 * d32, acc4 * d42, y52, a5, acc3 * d35, acc4 * d45, y55, s2, s5)
            return
        q1, q2, q3, q4, q5 = self.scale2
        step = self.step / (self.floor2 + q1 * a2 * a2 + q2 * a5 * a5 + q3 * acc3 * acc3 * (d32 * d32 + d35 * d35)
                            + q4 * acc4 * acc4 * (d42 * d42 + d45 * d45) + q5 * (y52 * y52 + y55 * y55))
        b1, b2, b3, b4, b5 = self.beta
        lo1, lo2, lo3, lo4, lo5, hi1, hi2, hi3, hi4, hi5 = self.bounds
        # written out, as the step's budget is a few µs: a loop, or min() and max(), cost a microsecond here
        b1 -= step * q1 * a2 * s2
        b2 -= step * q2 * a5 * s5
        b3 -= step * q3 * acc3 * (d32 * s2 + d35 * s5)
        b4 -= step * q4 * acc4 * (d42 * s2 + d45 * s5)
        b5 -= step * q5 * (y52 * s2 + y55 * s5)
        self.beta = [lo1 if b1 < lo1 else (hi1 if b1 > hi1 else b1), lo2 if b2 < lo2 else (hi2 if b2 > hi2 else b2),
                     lo3 if b3 < lo3 else (hi3 if b3 > hi3 else b3), lo4 if b4 < lo4 else (hi4 if b4 > hi4 else b4),
                     lo5 if b5 < lo5 else (hi5 if b5 > hi5 else b5)]

    def model_mass(self) -> tuple[float, float, float]:
        """(m11, m12, m22) of the model's own robot (β of the model) at the pose `model` last saw."""
        b1, b2, b3, b4, b5 = self.nominal
        _, _, _, _, _, _, _, _, _, d32, d35, d42, d45, j11, j12, j21, j22 = self.pose
        return (b1 + b3 * d32 * d32 + b4 * d42 * d42 + b5 * (j11 * j11 + j21 * j21),
                b3 * d32 * d35 + b4 * d42 * d45 + b5 * (j11 * j12 + j21 * j22),
                b2 + b3 * d35 * d35 + b4 * d45 * d45 + b5 * (j12 * j12 + j22 * j22))

    def pose_of(self, ls) -> tuple:
        """`model`'s pose tuple of a link state (for a sample other than the one `model` saw)."""
        l2, l3 = self.lengths[0], self.lengths[1]
        c2, s2, c3, s3, c4, s4, c5, s5, _, _, det, d32, d35, d42, d45 = ls
        return (c2, s2, c3, s3, c4, s4, c5, s5, det, d32, d35, d42, d45, -l2 * s2 - l3 * s3 * d32, -l3 * s3 * d35,
                l2 * c2 + l3 * c3 * d32, l3 * c3 * d35)

    def motion(self, pose, w2: float, w5: float, a2: float, a5: float) -> tuple[float, float, float, float]:
        """(θ̈₃, θ̈₄, Y₅₂, Y₅₅) at this pose and these motor speeds and accelerations: the regressor's columns
        are (a₂, 0), (0, a₅), θ̈₃·(d32, d35), θ̈₄·(d42, d45) and (Y₅₂, Y₅₅)."""
        l2, l3, l4, l5 = self.lengths
        c2, sin2, c3, s3, c4, s4, c5, sin5, det, d32, d35, d42, d45, j11, j12, j21, j22 = pose
        # `model`'s convective terms again, at these speeds (written in for the same reason)
        w3, w4 = d32 * w2 + d35 * w5, d42 * w2 + d45 * w5
        u2, u3, u4, u5 = l2 * w2 * w2, l3 * w3 * w3, l4 * w4 * w4, l5 * w5 * w5
        rx = u2 * c2 + u3 * c3 - u5 * c5 - u4 * c4
        ry = u2 * sin2 + u3 * s3 - u5 * sin5 - u4 * s4
        acc3 = d32 * a2 + d35 * a5 + (rx * c4 + ry * s4) / (l3 * det)
        acc4 = d42 * a2 + d45 * a5 + (rx * c3 + ry * s3) / (l4 * det)
        px = -l2 * sin2 * a2 - u2 * c2 - l3 * (s3 * acc3 + c3 * w3 * w3) - self.gx
        py = l2 * c2 * a2 - u2 * sin2 + l3 * (c3 * acc3 - s3 * w3 * w3) - self.gy
        return acc3, acc4, j11 * px + j21 * py, j12 * px + j22 * py

    def _metric_step(self, x1, x3, x4, x5, z2, z3, z4, z5, s2, s5) -> None:
        """`learn`'s step along the metric P, then P's update by this cycle's regressor Y (rows x = motor 2's,
        z = motor 5's; x₂ = z₁ = 0). The step is the fixed-scale step with σⱼ² replaced by c·P, c = 5/tr(P0⁻¹P)
        (P's mean eigenvalue in the prior's units held at 1: only its shape changes the step, the fraction of
        the missing torque a step removes stays the rate's). P ← (1 − m)·(P − PYᵀ(N + YPYᵀ)⁻¹YP) + m·P0, a
        least-squares update with the measurement noise N = METRIC_NOISE_SCALE·floor²/fraction that forgets
        towards the prior at m = dt/window. Written out, as `learn` is: the same in numpy arrays took 14× as long
        (106 against 7.8 µs a call, one loaded core)."""
        p11, p12, p13, p14, p15, p22, p23, p24, p25, p33, p34, p35, p44, p45, p55 = self.metric
        u1 = p11 * x1 + p13 * x3 + p14 * x4 + p15 * x5   # u = P·x, v = P·z
        u2 = p12 * x1 + p23 * x3 + p24 * x4 + p25 * x5
        u3 = p13 * x1 + p33 * x3 + p34 * x4 + p35 * x5
        u4 = p14 * x1 + p34 * x3 + p44 * x4 + p45 * x5
        u5 = p15 * x1 + p35 * x3 + p45 * x4 + p55 * x5
        v1 = p12 * z2 + p13 * z3 + p14 * z4 + p15 * z5
        v2 = p22 * z2 + p23 * z3 + p24 * z4 + p25 * z5
        v3 = p23 * z2 + p33 * z3 + p34 * z4 + p35 * z5
        v4 = p24 * z2 + p34 * z3 + p44 * z4 + p45 * z5
        v5 = p25 * z2 + p35 * z3 + p45 * z4 + p55 * z5
        sxx = x1 * u1 + x3 * u3 + x4 * u4 + x5 * u5   # Y·P·Yᵀ
        sxz = z2 * u2 + z3 * u3 + z4 * u4 + z5 * u5
        szz = z2 * v2 + z3 * v3 + z4 * v4 + z5 * v5
        r1, r2, r3, r4, r5 = self.inv_scale2
        c = 5.0 / (p11 * r1 + p22 * r2 + p33 * r3 + p44 * r4 + p55 * r5)
        step = self.step * c / (self.floor2 + c * (sxx + szz))
        b1, b2, b3, b4, b5 = self.beta
        b1 -= step * (u1 * s2 + v1 * s5)
        b2 -= step * (u2 * s2 + v2 * s5)
        b3 -= step * (u3 * s2 + v3 * s5)
        b4 -= step * (u4 * s2 + v4 * s5)
        b5 -= step * (u5 * s2 + v5 * s5)
        lo1, lo2, lo3, lo4, lo5, hi1, hi2, hi3, hi4, hi5 = self.bounds
        self.beta = [lo1 if b1 < lo1 else (hi1 if b1 > hi1 else b1), lo2 if b2 < lo2 else (hi2 if b2 > hi2 else b2),
                     lo3 if b3 < lo3 else (hi3 if b3 > hi3 else b3), lo4 if b4 < lo4 else (hi4 if b4 > hi4 else b4),
                     lo5 if b5 < lo5 else (hi5 if b5 > hi5 else b5)]
        noise = self.metric_noise2
        sxx, szz = sxx + noise, szz + noise
        det = sxx * szz - sxz * sxz
        a00, a01, a11 = szz / det, -sxz / det, sxx / det   # (N + YPYᵀ)⁻¹
        g1, g2, g3, g4, g5 = a00 * u1 + a01 * v1, a00 * u2 + a01 * v2, a00 * u3 + a01 * v3, a00 * u4 + a01 * v4, \
            a00 * u5 + a01 * v5
        h1, h2, h3, h4, h5 = a01 * u1 + a11 * v1, a01 * u2 + a11 * v2, a01 * u3 + a11 * v3, a01 * u4 + a11 * v4, \
            a01 * u5 + a11 * v5
        mix = self.metric_mix
        keep = 1.0 - mix
        q1, q2, q3, q4, q5 = self.scale2
        self.metric = [
            keep * (p11 - u1 * g1 - v1 * h1) + mix * q1, keep * (p12 - u1 * g2 - v1 * h2),
            keep * (p13 - u1 * g3 - v1 * h3), keep * (p14 - u1 * g4 - v1 * h4), keep * (p15 - u1 * g5 - v1 * h5),
            keep * (p22 - u2 * g2 - v2 * h2) + mix * q2, keep * (p23 - u2 * g3 - v2 * h3),
            keep * (p24 - u2 * g4 - v2 * h4), keep * (p25 - u2 * g5 - v2 * h5),
            keep * (p33 - u3 * g3 - v3 * h3) + mix * q3, keep * (p34 - u3 * g4 - v3 * h4),
            keep * (p35 - u3 * g5 - v3 * h5),
            keep * (p44 - u4 * g4 - v4 * h4) + mix * q4, keep * (p45 - u4 * g5 - v4 * h5),
            keep * (p55 - u5 * g5 - v5 * h5) + mix * q5]


#: rows of the approach fit are second differences over ±this: with 17-bit angles, one count over
#: (4 ms)² is 3 rad/s², too coarse for an approach's 20 rad/s²; over (20 ms)² it is 0.12
FIT_HALF_WIDTH_S = 0.02
#: and one row is taken every this (at least every period)
FIT_ROW_EVERY_S = 0.005
#: the fit's prior on the motors' viscous and Coulomb friction (N·m·s/rad, N·m): what the robot may have
FIT_FRICTION_SCALE = (0.02, 0.02, 0.15, 0.15)
#: the friction's sign changes over this speed in the fit's columns (rad/s)
FIT_FRICTION_SMOOTHING_RADPS = 0.05
#: what a row's torque misses of the model's (N·m): sampling, the second difference's approximation
FIT_NOISE_NM = 0.05
#: fewer rows than this leave the estimate as it was (two per unknown)
FIT_MIN_ROWS = 18


class ApproachFit:
    """A least-squares fit of β and the motors' friction to the torque sent on an approach, where the
    estimate's gradient cannot learn (the error is the approach's, the torque often clipped).

    The torque that acts is known exactly, clipped or not, so the robot's own equation τ = Y(q, q̇, q̈)·β
    + friction can be fitted directly. Its accelerations come from the encoder angles: the second difference
    θ(t+H) − 2θ(t) + θ(t−H) is the integral of q̈ against the triangle of half-width H around t, and the same
    difference of the torque's double integral is τ's against the same triangle, so both sides of each row
    see one filter (and the torque delay is in the integral: the torque integrated over [t_{k−1}, t_k] is
    the one sent at k−2). A row per axis every FIT_ROW_EVERY_S, at the pose of its middle sample (in numpy:
    rows come on approaches only, at most one a cycle and every 5 ms at 1 kHz); the fit is Bayesian
    around the estimate's β with σⱼ (and FIT_FRICTION_SCALE) as its prior, so a path that excites a
    direction little leaves it where it was. Each approach's end starts a new fit, or with `carry` keeps the sums
    and the prior, so that the next approach's end takes the fit of all the run's approaches."""

    def __init__(self, estimate: BaseParameterEstimate, dt: float, carry: bool = False):
        self.estimate, self.dt = estimate, dt
        self.carry = carry   # an approach's end keeps the rows: the next approach's fit is of all the run's
        self.h = max(1, round(FIT_HALF_WIDTH_S / dt))
        self.every = max(1, round(FIT_ROW_EVERY_S / dt))
        self.span = 2 * self.h + 1
        self.inv_h2 = 1.0 / (self.h * dt) ** 2
        self.inv_2h = 0.5 / (self.h * dt)
        self.prior = np.diag([1.0 / q for q in estimate.scale2] + [1.0 / (s * s) for s in FIT_FRICTION_SCALE])
        # rows overlap: each sample is in 2h/every of them, so the rows hold that many times less information
        # than as many independent ones would
        self.inv_noise2 = self.every / (2 * self.h * FIT_NOISE_NM * FIT_NOISE_NM)
        self.reset()

    def reset(self) -> None:
        self.info = np.zeros((9, 9))
        self.rhs = np.zeros(9)
        self.rows = 0
        self.prior_mean: np.ndarray | None = None
        self._restart()

    def _restart(self) -> None:
        """A new approach: its rows' samples start over (an approach's samples are not the last one's)."""
        self.k = 0
        n = self.span
        self.angles = [(0.0, 0.0)] * n
        self.integrals = [(0.0, 0.0)] * n
        self.poses: list = [None] * n
        self.i1 = [0.0, 0.0]   # ∫τ and ∫∫τ since the approach started
        self.i2 = [0.0, 0.0]

    def observe(self, th2: float, th5: float, ls, acting2: float, acting5: float) -> None:
        """This sample (the encoder angles, their link state) and the torque that acted since the last one."""
        dt = self.dt
        i1, i2 = self.i1, self.i2
        i2[0] += dt * (i1[0] + 0.5 * dt * acting2)
        i2[1] += dt * (i1[1] + 0.5 * dt * acting5)
        i1[0] += dt * acting2
        i1[1] += dt * acting5
        k, n = self.k, self.span
        slot = k % n
        self.angles[slot], self.integrals[slot], self.poses[slot] = (th2, th5), (i2[0], i2[1]), ls
        self.k = k + 1
        if self.prior_mean is None:   # the prior: the estimate the fit began with, whatever is taken on the way
            self.prior_mean = np.array(list(self.estimate.beta) + [0.0] * 4)
        if k >= 2 * self.h and (k - 2 * self.h) % self.every == 0:
            self._row(slot, (k - self.h) % n, (k - 2 * self.h) % n)

    def _row(self, now: int, mid: int, first: int) -> None:
        (a2n, a5n), (a2m, a5m), (a2f, a5f) = self.angles[now], self.angles[mid], self.angles[first]
        (t2n, t5n), (t2m, t5m), (t2f, t5f) = self.integrals[now], self.integrals[mid], self.integrals[first]
        inv_h2, inv_2h = self.inv_h2, self.inv_2h
        w2, w5 = (a2n - a2f) * inv_2h, (a5n - a5f) * inv_2h
        acc2, acc5 = (a2n - 2.0 * a2m + a2f) * inv_h2, (a5n - 2.0 * a5m + a5f) * inv_h2
        est = self.estimate
        pose = est.pose_of(self.poses[mid])
        acc3, acc4, y52, y55 = est.motion(pose, w2, w5, acc2, acc5)
        d32, d35, d42, d45 = pose[9:13]
        eps = FIT_FRICTION_SMOOTHING_RADPS
        rows = np.array([[acc2, 0.0, acc3 * d32, acc4 * d42, y52, w2, 0.0, math.tanh(w2 / eps), 0.0],
                         [0.0, acc5, acc3 * d35, acc4 * d45, y55, 0.0, w5, 0.0, math.tanh(w5 / eps)]])
        tau2, tau5 = (t2n - 2.0 * t2m + t2f) * inv_h2, (t5n - 2.0 * t5m + t5f) * inv_h2
        if est.gamma2 or est.gamma5:   # the links' first moments are the model's, not fitted
            c2, s2, c5, s5 = pose[0], pose[1], pose[6], pose[7]
            tau2 += est.gamma2 * (est.gy * c2 - est.gx * s2)
            tau5 += est.gamma5 * (est.gy * c5 - est.gx * s5)
        self.info += rows.T @ rows
        self.rhs += rows.T @ np.array([tau2, tau5])
        self.rows += 1

    def apply(self) -> tuple[float, float] | None:
        """`take` at an approach's end; then a new fit, or with `carry` the same one for the next approach."""
        found = self.take()
        if self.carry:
            self._restart()
        else:
            self.reset()
        return found

    def take(self) -> tuple[float, float] | None:
        """Move the estimate's β to the fit so far (within its bounds), which goes on; the motors' Coulomb
        friction it found, or None when there were too few rows to fit (the estimate is then unchanged)."""
        if self.rows < FIT_MIN_ROWS:
            return None
        est = self.estimate
        w = self.inv_noise2
        x = np.linalg.solve(self.prior + w * self.info, self.prior @ self.prior_mean + w * self.rhs)
        est.beta = np.clip(x[:5], est.low, est.high).tolist()
        return max(float(x[7]), 0.0), max(float(x[8]), 0.0)
