"""The five-bar's dynamics linear in its base parameters: τ = Y(q, q̇, q̈)·β + friction.

Derived from the Lagrangian, not from `dynamics.mass_and_bias` (a test holds the two equal).
A rigid link of mass m, centre of mass at lg from its first joint and inertia J about the
centre is, for kinetic energy, the same as m·(1 − lg/l) at its first joint, m·lg/l at its
second and a rotational inertia J − m·lg·(l − lg). Links 3 and 4 both end at P, where the
payload sits, so their end masses and the payload merge into one mass at P, and link 3's mass
at A rides on motor 2's link (link 4's at B on motor 5's):

    T = ½·(β₁ ω₂² + β₂ ω₅² + β₃ ω₃² + β₄ ω₄² + β₅ |ṗ|²)

Each term is ½·β·ẋ² of a quantity x(q) (an angle, or P), whose Lagrange force is β·ẍ·∂x/∂q;
so the columns of Y are (q̈₂, 0), (0, q̈₅), θ̈₃·∂θ₃/∂q, θ̈₄·∂θ₄/∂q and Jᵀ·p̈. With gravity g
in the plane the potential −g·(γ₂ e₂ + γ₅ e₅ + β₅ p) adds −Jᵀg to β₅'s column and two first
moments γ₂, γ₅. Nothing else in the mass properties changes the motion (docs/identification.md).
"""
from __future__ import annotations

import numpy as np

from . import kinematics

#: base parameters, in the order of Y's columns
BASE_NAMES = ("beta1_kgm2", "beta2_kgm2", "beta3_kgm2", "beta4_kgm2", "beta5_kg")
GRAVITY_NAMES = ("gamma2_kgm", "gamma5_kgm")
BASE_MEANING = {
    "beta1_kgm2": "motor 2's inertia with link 3's share at A: Jo2 + m3·(1 − lg3/l3)·l2²",
    "beta2_kgm2": "motor 5's inertia with link 4's share at B: Jo5 + m4·(1 − lg4/l4)·l5²",
    "beta3_kgm2": "link 3's residual inertia: J3 − m3·lg3·(l3 − lg3)",
    "beta4_kgm2": "link 4's residual inertia: J4 − m4·lg4·(l4 − lg4)",
    "beta5_kg": "the mass at P: payload + m3·lg3/l3 + m4·lg4/l4",
    "gamma2_kgm": "motor 2's first moment with link 3's share at A: m2·lg2 + m3·(1 − lg3/l3)·l2",
    "gamma5_kgm": "motor 5's first moment with link 4's share at B: m5·lg5 + m4·(1 − lg4/l4)·l5",
}


def base_parameters(p) -> np.ndarray:
    """β₁..β₅ (and γ₂, γ₅ when the robot has gravity) of a `RobotParams`."""
    mp = p.payload_kg
    b = [p.jo2_kgm2 + p.m3_kg * (1.0 - p.lg3_m / p.l3_m) * p.l2_m ** 2,
         p.jo5_kgm2 + p.m4_kg * (1.0 - p.lg4_m / p.l4_m) * p.l5_m ** 2,
         p.j3_kgm2 - p.m3_kg * p.lg3_m * (p.l3_m - p.lg3_m),
         p.j4_kgm2 - p.m4_kg * p.lg4_m * (p.l4_m - p.lg4_m),
         mp + p.m3_kg * p.lg3_m / p.l3_m + p.m4_kg * p.lg4_m / p.l4_m]
    if has_gravity(p):
        b += [p.m2_kg * p.lg2_m + p.m3_kg * (1.0 - p.lg3_m / p.l3_m) * p.l2_m,
              p.m5_kg * p.lg5_m + p.m4_kg * (1.0 - p.lg4_m / p.l4_m) * p.l5_m]
    return np.array(b)


def has_gravity(p) -> bool:
    return bool(p.gravity_mps2[0] or p.gravity_mps2[1])


def links(g: kinematics.Geometry, assembly: int, th2, th5):
    """(c2, s2, c3, s3, c4, s4, c5, s5, px, py, det) over arrays: `kinematics.link_state`'s
    unit vectors, P and sin(th4 − th3), for a fixed assembly mode (NaN where P is out of reach)."""
    l1, l2, l3, l4, l5 = g
    th2, th5 = np.asarray(th2, dtype=float), np.asarray(th5, dtype=float)
    c2, s2, c5, s5 = np.cos(th2), np.sin(th2), np.cos(th5), np.sin(th5)
    ax, ay, bx, by = l2 * c2, l2 * s2, l1 + l5 * c5, l5 * s5
    dx, dy = bx - ax, by - ay
    d2 = dx * dx + dy * dy
    d = np.sqrt(d2)
    a = (l3 * l3 - l4 * l4 + d2) / (2.0 * d)
    with np.errstate(invalid="ignore"):
        h = assembly * np.sqrt(l3 * l3 - a * a)
    ux, uy = dx / d, dy / d
    px, py = ax + a * ux - h * uy, ay + a * uy + h * ux
    c3, s3, c4, s4 = (px - ax) / l3, (py - ay) / l3, (px - bx) / l4, (py - by) / l4
    return c2, s2, c3, s3, c4, s4, c5, s5, px, py, c3 * s4 - s3 * c4


def regressor(g: kinematics.Geometry, assembly: int, th2, th5, w2, w5, a2, a5, gravity=(0.0, 0.0)) -> np.ndarray:
    """Y over arrays of states: shape (n, 2, 5), or (n, 2, 7) with gravity.

    Y[k, 0] is motor 2's torque per unit of each parameter at sample k, Y[k, 1] motor 5's.
    Vectorised with numpy: the kinematics are those of `kinematics.link_state`, written out.
    """
    l1, l2, l3, l4, l5 = g
    th2, th5, w2, w5, a2, a5 = (np.asarray(v, dtype=float) for v in (th2, th5, w2, w5, a2, a5))
    c2, s2, c3, s3, c4, s4, c5, s5, _, _, det = links(g, assembly, th2, th5)
    # ∂θ₃/∂q and ∂θ₄/∂q from the velocity loop closure (as kinematics.link_state)
    d32 = -l2 * (c2 * s4 - s2 * c4) / (l3 * det)
    d35 = l5 * (c5 * s4 - s5 * c4) / (l3 * det)
    d42 = -l2 * (c2 * s3 - s2 * c3) / (l4 * det)
    d45 = l5 * (c5 * s3 - s5 * c3) / (l4 * det)
    w3, w4 = d32 * w2 + d35 * w5, d42 * w2 + d45 * w5
    # θ̈₃, θ̈₄: the second derivative of the loop closure projected on e4 and e3
    rx = l2 * w2 * w2 * c2 + l3 * w3 * w3 * c3 - l5 * w5 * w5 * c5 - l4 * w4 * w4 * c4
    ry = l2 * w2 * w2 * s2 + l3 * w3 * w3 * s3 - l5 * w5 * w5 * s5 - l4 * w4 * w4 * s4
    b3 = d32 * a2 + d35 * a5 + (rx * c4 + ry * s4) / (l3 * det)
    b4 = d42 * a2 + d45 * a5 + (rx * c3 + ry * s3) / (l4 * det)
    # P = l2·e2 + l3·e3: its Jacobian and acceleration
    j11, j12 = -l2 * s2 - l3 * s3 * d32, -l3 * s3 * d35
    j21, j22 = l2 * c2 + l3 * c3 * d32, l3 * c3 * d35
    pax = -l2 * (s2 * a2 + c2 * w2 * w2) - l3 * (s3 * b3 + c3 * w3 * w3)
    pay = l2 * (c2 * a2 - s2 * w2 * w2) + l3 * (c3 * b3 - s3 * w3 * w3)
    gx, gy = gravity
    pax, pay = pax - gx, pay - gy
    zero = np.zeros_like(th2)
    cols2 = [a2, zero, b3 * d32, b4 * d42, j11 * pax + j21 * pay]
    cols5 = [zero, a5, b3 * d35, b4 * d45, j12 * pax + j22 * pay]
    if gx or gy:
        # −∂/∂q of γ₂ g·e₂ and γ₅ g·e₅
        cols2 += [-(gy * c2 - gx * s2), zero]
        cols5 += [zero, -(gy * c5 - gx * s5)]
    return np.stack([np.stack(cols2, axis=-1), np.stack(cols5, axis=-1)], axis=1)


def friction_regressor(w2, w5, smoothing_radps: float) -> np.ndarray:
    """Columns of viscous 2, viscous 5, Coulomb 2, Coulomb 5 (N·m per unit), shape (n, 2, 4):
    the friction torque the motors must overcome, v·w + c·tanh(w/ε), as the plant models it."""
    w2, w5 = np.asarray(w2, dtype=float), np.asarray(w5, dtype=float)
    zero = np.zeros_like(w2)
    t2, t5 = np.tanh(w2 / smoothing_radps), np.tanh(w5 / smoothing_radps)
    return np.stack([np.stack([w2, zero, t2, zero], axis=-1), np.stack([zero, w5, zero, t5], axis=-1)], axis=1)


def momentum_columns(g: kinematics.Geometry, assembly: int, th2, th5, w2, w5, dt: float, gravity=(0.0, 0.0)):
    """The Lagrangian's terms for the integrated form of τ = Y·β, over one contiguous run of samples.

    Each term ½·β·ẋ² of the kinetic energy has the momentum β·ẋ·∂x/∂q (= ∂T/∂q̇) and the force
    β·ẋ·d/dt(∂x/∂q) (= ∂T/∂q, by the symmetry of ∂²x/∂q²), so over any time window

        ∫τ dt = Σ β·([ẋ·∂x/∂q] − ∫ẋ·d/dt(∂x/∂q) dt)

    which needs no accelerations. Returns (G, K) of shape (n, 2, 5) (7 with gravity): G the
    momentum per unit of each parameter at each sample, K the integrand (with gravity's force);
    d/dt(∂x/∂q) is differenced along the samples (`derivative`, fourth order).
    """
    th2, th5, w2, w5 = (np.asarray(v, dtype=float) for v in (th2, th5, w2, w5))
    l1, l2, l3, l4, l5 = g
    c2, s2, c3, s3, c4, s4, c5, s5, _, _, det = links(g, assembly, th2, th5)
    d32 = -l2 * (c2 * s4 - s2 * c4) / (l3 * det)
    d35 = l5 * (c5 * s4 - s5 * c4) / (l3 * det)
    d42 = -l2 * (c2 * s3 - s2 * c3) / (l4 * det)
    d45 = l5 * (c5 * s3 - s5 * c3) / (l4 * det)
    j11, j12 = -l2 * s2 - l3 * s3 * d32, -l3 * s3 * d35
    j21, j22 = l2 * c2 + l3 * c3 * d32, l3 * c3 * d35
    w3, w4 = d32 * w2 + d35 * w5, d42 * w2 + d45 * w5
    vx, vy = j11 * w2 + j12 * w5, j21 * w2 + j22 * w5

    def rate(x):
        return derivative(x, dt)

    gx, gy = gravity
    zero = np.zeros_like(th2)
    G2 = [w2, zero, w3 * d32, w4 * d42, j11 * vx + j21 * vy]
    G5 = [zero, w5, w3 * d35, w4 * d45, j12 * vx + j22 * vy]
    K2 = [zero, zero, w3 * rate(d32), w4 * rate(d42), rate(j11) * vx + rate(j21) * vy + j11 * gx + j21 * gy]
    K5 = [zero, zero, w3 * rate(d35), w4 * rate(d45), rate(j12) * vx + rate(j22) * vy + j12 * gx + j22 * gy]
    if gx or gy:
        G2 += [zero, zero]
        G5 += [zero, zero]
        K2 += [gy * c2 - gx * s2, zero]
        K5 += [zero, gy * c5 - gx * s5]
    return (np.stack([np.stack(G2, axis=-1), np.stack(G5, axis=-1)], axis=1),
            np.stack([np.stack(K2, axis=-1), np.stack(K5, axis=-1)], axis=1))


def derivative(x, dt: float) -> np.ndarray:
    """d/dt of samples x along axis 0: fourth-order central differences (second order at the two
    samples at each end, which `identify` leaves out of its windows)."""
    d = np.gradient(x, dt, axis=0, edge_order=2)
    if len(x) > 4:
        d[2:-2] = (x[:-4] - 8.0 * x[1:-3] + 8.0 * x[3:-1] - x[4:]) / (12.0 * dt)
    return d
