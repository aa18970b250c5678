"""Reduced 2-DOF dynamics in the motor angles (th2, th5).

Derived by virtual power (Kane): every body's velocity is a linear function of
(w2, w5) through the kinematic coefficients of `LinkState`, so

    M(q) q̈ + h(q, q̇) = τ,   M = Σ Jᵢᵀ mᵢ Jᵢ + Σ dᵢ Jᵢ dᵢᵀ,   h = Σ Jᵢᵀ mᵢ cᵢ - Q_gravity

where cᵢ is body i's acceleration at zero motor acceleration. The paper's
affine form (eq. 1) is F = -M⁻¹h, H = M⁻¹. Tests check it against a
finite-difference Lagrangian that only uses positions.
"""
from __future__ import annotations

from typing import NamedTuple

from .kinematics import Geometry, LinkState


class Inertia(NamedTuple):
    """The robot's mass properties lumped for the reduced dynamics (`lumped` builds them).

    Link 3 and the payload move with joint A, link 4 with joint B, so each
    enters through its inertia about that joint and its coupling to the
    motor link: six numbers (four more for gravity), with which M and h take
    a few dozen float operations.
    """
    jm2: float   # jo2 + (m3 + mp)·l2²: motor 2's axis carrying link 3 and the payload at A
    jm5: float   # jo5 + m4·l5²
    i3: float    # j3 + m3·lg3² + mp·l3²: link 3 and the payload about A
    i4: float    # j4 + m4·lg4²: link 4 about B
    k3: float    # (m3·lg3 + mp·l3)·l2: coupling of link 3 to link 2
    k4: float    # m4·lg4·l5: coupling of link 4 to link 5
    q2: float    # first moments (kg·m) for gravity: of what motor 2 carries at A and its own link,
    q3: float    # of link 3 and the payload about A,
    q4: float    # of link 4 about B,
    q5: float    # of what motor 5 carries at B and its own link
    gx: float
    gy: float


def lumped(p) -> Inertia:
    """`Inertia` of a `RobotParams`."""
    mp = p.payload_kg
    return Inertia(
        jm2=p.jo2_kgm2 + (p.m3_kg + mp) * p.l2_m ** 2, jm5=p.jo5_kgm2 + p.m4_kg * p.l5_m ** 2,
        i3=p.j3_kgm2 + p.m3_kg * p.lg3_m ** 2 + mp * p.l3_m ** 2, i4=p.j4_kgm2 + p.m4_kg * p.lg4_m ** 2,
        k3=(p.m3_kg * p.lg3_m + mp * p.l3_m) * p.l2_m, k4=p.m4_kg * p.lg4_m * p.l5_m,
        q2=p.m2_kg * p.lg2_m + (p.m3_kg + mp) * p.l2_m, q3=p.m3_kg * p.lg3_m + mp * p.l3_m,
        q4=p.m4_kg * p.lg4_m, q5=p.m5_kg * p.lg5_m + p.m4_kg * p.l5_m,
        gx=p.gravity_mps2[0], gy=p.gravity_mps2[1])


def mass_and_bias(g: Geometry, k: Inertia, ls: LinkState, w2, w5) -> tuple[float, float, float, float, float]:
    """(m11, m12, m22, h2, h5) of M q̈ + h = τ at this pose and speed.

    Written out per body (velocity of link 3's point at distance r from A:
    l2·w2·e2⊥ + r·w3·e3⊥, and alike for link 4 from B), then summed with
    the lumped constants; the products of unit vectors are the cosines and
    sines of th3 − th2 and th4 − th5.
    """
    _, l2, l3, l4, l5 = g
    c2, s2, c3, s3, c4, s4, c5, s5, _, _, det, d32, d35, d42, d45 = ls
    jm2, jm5, i3, i4, k3, k4, q2, q3, q4, q5, gx, gy = k
    # `kinematics.convective` written in: its call and second unpacking of the link state are a
    # seventh of this function's time on the control step.
    w3 = d32 * w2 + d35 * w5
    w4 = d42 * w2 + d45 * w5
    u2, u3, u4, u5 = l2 * w2 * w2, l3 * w3 * w3, l4 * w4 * w4, l5 * w5 * w5
    rx = u2 * c2 + u3 * c3 - u5 * c5 - u4 * c4
    ry = u2 * s2 + u3 * s3 - u5 * s5 - u4 * s4
    a3, a4 = (rx * c4 + ry * s4) / (l3 * det), (rx * c3 + ry * s3) / (l4 * det)
    c23, s23 = c2 * c3 + s2 * s3, c2 * s3 - s2 * c3
    c54, s54 = c5 * c4 + s5 * s4, c5 * s4 - s5 * c4
    k3c, k4c = k3 * c23, k4 * c54
    i3d32, i4d45 = i3 * d32, i4 * d45
    m11 = jm2 + d32 * (i3d32 + 2.0 * k3c) + i4 * d42 * d42
    m12 = d35 * (i3d32 + k3c) + d42 * (i4d45 + k4c)
    m22 = jm5 + d45 * (i4d45 + 2.0 * k4c) + i3 * d35 * d35
    # Generalised forces of the bodies' accelerations at zero motor acceleration.
    f3 = k3 * s23 * w2 * w2 + i3 * a3
    f4 = k4 * s54 * w5 * w5 + i4 * a4
    h2 = k3 * (a3 * c23 - w3 * w3 * s23) + d32 * f3 + d42 * f4
    h5 = k4 * (a4 * c54 - w4 * w4 * s54) + d35 * f3 + d45 * f4
    if gx or gy:
        # Potential -g·(first moments along e2, e3, e4, e5): its gradient, through the link rates.
        g3, g4 = q3 * (gy * c3 - gx * s3), q4 * (gy * c4 - gx * s4)
        h2 -= q2 * (gy * c2 - gx * s2) + d32 * g3 + d42 * g4
        h5 -= q5 * (gy * c5 - gx * s5) + d35 * g3 + d45 * g4
    return m11, m12, m22, h2, h5


def accelerations(m11, m12, m22, h2, h5, t2, t5):
    """Solve M q̈ = τ - h for the 2×2 symmetric M (Cramer: no allocation, no numpy)."""
    r2, r5 = t2 - h2, t5 - h5
    det = m11 * m22 - m12 * m12
    return (m22 * r2 - m12 * r5) / det, (m11 * r5 - m12 * r2) / det


def kinetic_energy(g: Geometry, k: Inertia, ls: LinkState, w2, w5):
    """Kinetic energy ½ q̇ᵀ M q̇ (J) at this pose; energy tests use it."""
    m11, m12, m22, _, _ = mass_and_bias(g, k, ls, 0.0, 0.0)
    return 0.5 * (m11 * w2 * w2 + 2.0 * m12 * w2 * w5 + m22 * w5 * w5)
