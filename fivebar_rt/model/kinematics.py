"""Five-bar kinematics: pure functions of the geometry and the motor angles.

Unit vectors are used instead of angles wherever possible: sin(b - a) is the
cross product of e(a) and e(b), which saves trigonometric calls on the hot path.
"""
from __future__ import annotations

import math
from typing import NamedTuple


class KinematicsError(ValueError):
    """A pose the linkage cannot reach (or cannot assemble).

    Raised as `KinematicsError(template, *numbers)` and formatted by str():
    compiled callers (numba, `fivebar_rt.sim.compiled`) can raise it with
    runtime values but cannot format floats themselves.
    """

    def __str__(self):
        return self.args[0].format(*self.args[1:]) if len(self.args) > 1 else super().__str__()


class Geometry(NamedTuple):
    l1: float
    l2: float
    l3: float
    l4: float
    l5: float


def passive_joint(ax, ay, bx, by, la, lb, side):
    """Point at distance la from (ax, ay) and lb from (bx, by), on `side` (+1 left) of a -> b."""
    dx, dy = bx - ax, by - ay
    d2 = dx * dx + dy * dy
    d = math.sqrt(d2)
    if d == 0.0:
        raise KinematicsError("coincident circle centres")
    a = (la * la - lb * lb + d2) / (2.0 * d)
    h2 = la * la - a * a
    if h2 < 0.0:
        raise KinematicsError("circles of radius {:g} and {:g} at distance {:g} m do not meet", la, lb, d)
    h = side * math.sqrt(h2)
    ux, uy = dx / d, dy / d
    return ax + a * ux - h * uy, ay + a * uy + h * ux


def forward(g: Geometry, th2, th5, assembly):
    """(x, y, th3, th4) of the end-effector and the absolute passive angles."""
    ax, ay = g.l2 * math.cos(th2), g.l2 * math.sin(th2)
    bx, by = g.l1 + g.l5 * math.cos(th5), g.l5 * math.sin(th5)
    px, py = passive_joint(ax, ay, bx, by, g.l3, g.l4, assembly)
    return px, py, math.atan2(py - ay, px - ax), math.atan2(py - by, px - bx)


class AssemblyTracker:
    """Link states that keep the assembly mode continuous.

    Starts in the configured mode; afterwards takes whichever of the two
    circle intersections lies nearer the previous end-effector position, so
    passing through (or near) a parallel singularity does not jump modes.
    """

    def __init__(self, g: Geometry, assembly: int):
        self.g, self.assembly, self.near = g, assembly, None

    def reset(self) -> None:
        self.near = None

    def update(self, th2, th5) -> "LinkState":
        ls = link_state(self.g, th2, th5, self.assembly, self.near)
        self.near = (ls.px, ls.py)
        return ls


def inverse(g: Geometry, x, y, side_a, side_b):
    """Motor angles (th2, th5) putting P at (x, y); side_* = +1 puts the elbow left."""
    ax, ay = passive_joint(0.0, 0.0, x, y, g.l2, g.l3, side_a)
    bx, by = passive_joint(g.l1, 0.0, x, y, g.l5, g.l4, side_b)
    return math.atan2(ay, ax), math.atan2(by, bx - g.l1)


class LinkState(NamedTuple):
    """Unit vectors of all four links and the passive-rate coefficients at one pose.

    w3 = d32*w2 + d35*w5 and w4 = d42*w2 + d45*w5; `det` = sin(th4 - th3) is the
    parallel-singularity measure (zero when links 3 and 4 are aligned).
    """
    c2: float
    s2: float
    c3: float
    s3: float
    c4: float
    s4: float
    c5: float
    s5: float
    px: float
    py: float
    det: float
    d32: float
    d35: float
    d42: float
    d45: float


def link_state(g: Geometry, th2, th5, assembly, near=None) -> LinkState:
    """All link directions at (th2, th5) in the given assembly mode, or, with
    `near` = (x, y), in whichever mode puts P nearer that point (continuity)."""
    c2, s2, c5, s5 = math.cos(th2), math.sin(th2), math.cos(th5), math.sin(th5)
    ax, ay = g.l2 * c2, g.l2 * s2
    bx, by = g.l1 + g.l5 * c5, g.l5 * s5
    px, py = passive_joint(ax, ay, bx, by, g.l3, g.l4, assembly)
    if near is not None:
        # The other mode's P mirrors this one across the line A -> B.
        qx, qy = 2.0 * ax - px, 2.0 * ay - py
        ux, uy = bx - ax, by - ay
        k = 2.0 * ((px - ax) * ux + (py - ay) * uy) / (ux * ux + uy * uy)
        qx, qy = qx + k * ux, qy + k * uy
        if (qx - near[0]) ** 2 + (qy - near[1]) ** 2 < (px - near[0]) ** 2 + (py - near[1]) ** 2:
            px, py = qx, qy
    return _from_points(g, c2, s2, c5, s5, ax, ay, bx, by, px, py)


def inverse_state(g: Geometry, x, y, side_a, side_b):
    """(th2, th5, LinkState) for P at (x, y): the joints come out of the inverse
    kinematics as points, so the link state needs no further trigonometry."""
    ax, ay = passive_joint(0.0, 0.0, x, y, g.l2, g.l3, side_a)
    bx, by = passive_joint(g.l1, 0.0, x, y, g.l5, g.l4, side_b)
    c2, s2, c5, s5 = ax / g.l2, ay / g.l2, (bx - g.l1) / g.l5, by / g.l5
    return math.atan2(ay, ax), math.atan2(by, bx - g.l1), _from_points(g, c2, s2, c5, s5, ax, ay, bx, by, x, y)


def _from_points(g: Geometry, c2, s2, c5, s5, ax, ay, bx, by, px, py) -> LinkState:
    c3, s3 = (px - ax) / g.l3, (py - ay) / g.l3
    c4, s4 = (px - bx) / g.l4, (py - by) / g.l4
    det = c3 * s4 - s3 * c4
    if det == 0.0:
        raise KinematicsError("parallel singularity: links 3 and 4 aligned")
    # Velocity loop closure l2 e2' w2 + l3 e3' w3 = l5 e5' w5 + l4 e4' w4, projected on e4 and e3.
    d32 = -g.l2 * (c2 * s4 - s2 * c4) / (g.l3 * det)
    d35 = g.l5 * (c5 * s4 - s5 * c4) / (g.l3 * det)
    d42 = -g.l2 * (c2 * s3 - s2 * c3) / (g.l4 * det)
    d45 = g.l5 * (c5 * s3 - s5 * c3) / (g.l4 * det)
    return LinkState(c2, s2, c3, s3, c4, s4, c5, s5, px, py, det, d32, d35, d42, d45)


def jacobian(g: Geometry, ls: LinkState):
    """Task Jacobian ((dx/dth2, dx/dth5), (dy/dth2, dy/dth5)) from P = A + l3 e3."""
    return ((-g.l2 * ls.s2 - g.l3 * ls.s3 * ls.d32, -g.l3 * ls.s3 * ls.d35),
            (g.l2 * ls.c2 + g.l3 * ls.c3 * ls.d32, g.l3 * ls.c3 * ls.d35))


def convective(g: Geometry, ls: LinkState, w2, w5):
    """(w3, w4, c3, c4): passive rates and the passive accelerations at zero motor acceleration."""
    w3 = ls.d32 * w2 + ls.d35 * w5
    w4 = ls.d42 * w2 + ls.d45 * w5
    rx = g.l2 * ls.c2 * w2 * w2 + g.l3 * ls.c3 * w3 * w3 - g.l5 * ls.c5 * w5 * w5 - g.l4 * ls.c4 * w4 * w4
    ry = g.l2 * ls.s2 * w2 * w2 + g.l3 * ls.s3 * w3 * w3 - g.l5 * ls.s5 * w5 * w5 - g.l4 * ls.s4 * w4 * w4
    c3 = (rx * ls.c4 + ry * ls.s4) / (g.l3 * ls.det)
    c4 = (rx * ls.c3 + ry * ls.s3) / (g.l4 * ls.det)
    return w3, w4, c3, c4


def task_convective(g: Geometry, ls: LinkState, w2, w5):
    """Acceleration of P when both motor accelerations are zero (J̇·q̇)."""
    w3, _, c3, _ = convective(g, ls, w2, w5)
    return (-g.l2 * ls.c2 * w2 * w2 + g.l3 * (-ls.s3 * c3 - ls.c3 * w3 * w3),
            -g.l2 * ls.s2 * w2 * w2 + g.l3 * (ls.c3 * c3 - ls.s3 * w3 * w3))


def singularity_measures(ls: LinkState):
    """(serial at motor 2, serial at motor 5, parallel): |sin| of the angle between link pairs.

    Serial: link 2 aligned with 3, or 5 with 4 (a direction P cannot move in);
    parallel: links 3 and 4 aligned (a direction the motors cannot hold).
    """
    serial_2 = abs(ls.c2 * ls.s3 - ls.s2 * ls.c3)
    serial_5 = abs(ls.c5 * ls.s4 - ls.s5 * ls.c4)
    return serial_2, serial_5, abs(ls.det)
