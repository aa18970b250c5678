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
        self.g, self.assembly = g, assembly
        self.near: tuple[float, float] | None = None

    def reset(self) -> None:
        self.near = None

    def update(self, th2, th5) -> LinkState:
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
    `near` = (x, y), in whichever mode puts P nearer that point (continuity).

    `passive_joint` and `_from_points` written in (the control step's and the plant's hottest
    function: the two calls were a sixth of its time); a test holds it equal to `inverse_state`.
    """
    l1, l2, l3, l4, l5 = g
    c2, s2, c5, s5 = math.cos(th2), math.sin(th2), math.cos(th5), math.sin(th5)
    ax, ay = l2 * c2, l2 * s2
    bx, by = l1 + l5 * c5, l5 * s5
    dx, dy = bx - ax, by - ay
    if near is not None:
        # The two modes' points mirror each other across the line A -> B, so the
        # nearer one is on near's side of it (a tie keeps the given mode).
        nx, ny = near
        if (dx * (ny - ay) - dy * (nx - ax)) * assembly < 0.0:
            assembly = -assembly
    # P: the circle of radius l3 about A meets that of radius l4 about B.
    d2 = dx * dx + dy * dy
    d = math.sqrt(d2)
    if d == 0.0:
        raise KinematicsError("coincident circle centres")
    a = (l3 * l3 - l4 * l4 + d2) / (2.0 * d)
    h2 = l3 * l3 - a * a
    if h2 < 0.0:
        raise KinematicsError("circles of radius {:g} and {:g} at distance {:g} m do not meet", l3, l4, d)
    h = assembly * math.sqrt(h2)
    ux, uy = dx / d, dy / d
    px, py = ax + a * ux - h * uy, ay + a * uy + h * ux
    c3, s3 = (px - ax) / l3, (py - ay) / l3
    c4, s4 = (px - bx) / l4, (py - by) / l4
    det = c3 * s4 - s3 * c4
    if det == 0.0:
        raise KinematicsError("parallel singularity: links 3 and 4 aligned")
    r3, r4 = 1.0 / (l3 * det), 1.0 / (l4 * det)
    d32 = -l2 * (c2 * s4 - s2 * c4) * r3
    d35 = l5 * (c5 * s4 - s5 * c4) * r3
    d42 = -l2 * (c2 * s3 - s2 * c3) * r4
    d45 = l5 * (c5 * s3 - s5 * c3) * r4
    return _new_tuple(LinkState, (c2, s2, c3, s3, c4, s4, c5, s5, px, py, det, d32, d35, d42, d45))


def inverse_state(g: Geometry, x, y, side_a, side_b):
    """(th2, th5, LinkState) for P at (x, y): the joints come out of the inverse
    kinematics as points, so the link state needs no further trigonometry."""
    l1, l2, l3, l4, l5 = g
    ax, ay = passive_joint(0.0, 0.0, x, y, l2, l3, side_a)
    bx, by = passive_joint(l1, 0.0, x, y, l5, l4, side_b)
    c2, s2, c5, s5 = ax / l2, ay / l2, (bx - l1) / l5, by / l5
    return math.atan2(ay, ax), math.atan2(by, bx - l1), _from_points(g, c2, s2, c5, s5, ax, ay, bx, by, x, y)


# LinkState(...) runs the NamedTuple's Python-level __new__: a fifth of link_state's time on the
# control step. tuple.__new__ builds the same object directly (sim.compiled teaches numba this call).
_new_tuple = tuple.__new__


def _from_points(g: Geometry, c2, s2, c5, s5, ax, ay, bx, by, px, py) -> LinkState:
    _, l2, l3, l4, l5 = g
    c3, s3 = (px - ax) / l3, (py - ay) / l3
    c4, s4 = (px - bx) / l4, (py - by) / l4
    det = c3 * s4 - s3 * c4
    if det == 0.0:
        raise KinematicsError("parallel singularity: links 3 and 4 aligned")
    # Velocity loop closure l2 e2' w2 + l3 e3' w3 = l5 e5' w5 + l4 e4' w4, projected on e4 and e3.
    r3, r4 = 1.0 / (l3 * det), 1.0 / (l4 * det)
    d32 = -l2 * (c2 * s4 - s2 * c4) * r3
    d35 = l5 * (c5 * s4 - s5 * c4) * r3
    d42 = -l2 * (c2 * s3 - s2 * c3) * r4
    d45 = l5 * (c5 * s3 - s5 * c3) * r4
    return _new_tuple(LinkState, (c2, s2, c3, s3, c4, s4, c5, s5, px, py, det, d32, d35, d42, d45))


def jacobian(g: Geometry, ls: LinkState):
    """Task Jacobian ((dx/dth2, dx/dth5), (dy/dth2, dy/dth5)) from P = A + l3 e3."""
    _, l2, l3, _, _ = g
    c2, s2, c3, s3, _, _, _, _, _, _, _, d32, d35, _, _ = ls
    return ((-l2 * s2 - l3 * s3 * d32, -l3 * s3 * d35),
            (l2 * c2 + l3 * c3 * d32, l3 * c3 * d35))


def convective(g: Geometry, ls: LinkState, w2, w5):
    """(w3, w4, c3, c4): passive rates and the passive accelerations at zero motor acceleration."""
    _, l2, l3, l4, l5 = g
    c2, s2, c3, s3, c4, s4, c5, s5, _, _, det, d32, d35, d42, d45 = ls
    w3 = d32 * w2 + d35 * w5
    w4 = d42 * w2 + d45 * w5
    # Centripetal terms of the loop closure, l·w² along each link.
    u2, u3, u4, u5 = l2 * w2 * w2, l3 * w3 * w3, l4 * w4 * w4, l5 * w5 * w5
    rx = u2 * c2 + u3 * c3 - u5 * c5 - u4 * c4
    ry = u2 * s2 + u3 * s3 - u5 * s5 - u4 * s4
    return w3, w4, (rx * c4 + ry * s4) / (l3 * det), (rx * c3 + ry * s3) / (l4 * det)


def task_convective(g: Geometry, ls: LinkState, w2, w5):
    """Acceleration of P when both motor accelerations are zero (J̇·q̇)."""
    w3, _, a3, _ = convective(g, ls, w2, w5)
    _, l2, l3, _, _ = g
    c2, s2, c3, s3 = ls.c2, ls.s2, ls.c3, ls.s3
    u2, u3 = l2 * w2 * w2, l3 * w3 * w3
    return -u2 * c2 - l3 * s3 * a3 - u3 * c3, -u2 * s2 + l3 * c3 * a3 - u3 * s3


def singularity_measures(ls: LinkState):
    """(serial at motor 2, serial at motor 5, parallel): |sin| of the angle between link pairs.

    Serial: link 2 aligned with 3, or 5 with 4 (a direction P cannot move in);
    parallel: links 3 and 4 aligned (a direction the motors cannot hold).
    """
    serial_2 = abs(ls.c2 * ls.s3 - ls.s2 * ls.c3)
    serial_5 = abs(ls.c5 * ls.s4 - ls.s5 * ls.c4)
    return serial_2, serial_5, abs(ls.det)
