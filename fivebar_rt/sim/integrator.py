"""The plant's equations of motion and their RK4 integrator, in pure floats.

Shared by `fivebar_rt.sim.plant` (which calls them from Python) and
`fivebar_rt.sim.compiled` (which compiles this same source with numba); it
imports neither, so the two do not import each other.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from ..model import dynamics, kinematics


class Forces(NamedTuple):
    """Motor torques the controllers' model does not know: friction and a disturbance."""
    viscous_nms: float
    coulomb_nm: float
    coulomb_smoothing_radps: float
    disturbance_nm: float
    disturbance_radps: float     # 2π·frequency


def motor_accelerations(g, k, assembly, f: Forces, th2, th5, w2, w5, t2, t5, time):
    """(a2, a5) of the plant under the motor torques (t2, t5) at `time` (s)."""
    if f.viscous_nms or f.coulomb_nm:
        eps = f.coulomb_smoothing_radps
        t2 -= f.viscous_nms * w2 + f.coulomb_nm * math.tanh(w2 / eps)
        t5 -= f.viscous_nms * w5 + f.coulomb_nm * math.tanh(w5 / eps)
    if f.disturbance_nm:
        d = f.disturbance_nm * math.sin(f.disturbance_radps * time)
        t2, t5 = t2 + d, t5 - d
    ls = kinematics.link_state(g, th2, th5, assembly)
    return dynamics.accelerations(*dynamics.mass_and_bias(g, k, ls, w2, w5), t2, t5)


def rk4(g, k, assembly, f: Forces, q2, q5, v2, v5, time, t2, t5, h, substeps):
    """(q2, q5, v2, v5, time) after `substeps` RK4 steps of h seconds with the torques held.

    Pure floats: `fivebar_rt.sim.compiled` compiles this same source with numba."""
    for _ in range(substeps):
        a2, a5 = motor_accelerations(g, k, assembly, f, q2, q5, v2, v5, t2, t5, time)
        b2, b5 = motor_accelerations(g, k, assembly, f, q2 + 0.5 * h * v2, q5 + 0.5 * h * v5,
                                     v2 + 0.5 * h * a2, v5 + 0.5 * h * a5, t2, t5, time + 0.5 * h)
        c2, c5 = motor_accelerations(g, k, assembly, f, q2 + 0.5 * h * (v2 + 0.5 * h * a2),
                                     q5 + 0.5 * h * (v5 + 0.5 * h * a5),
                                     v2 + 0.5 * h * b2, v5 + 0.5 * h * b5, t2, t5, time + 0.5 * h)
        d2, d5 = motor_accelerations(g, k, assembly, f, q2 + h * (v2 + 0.5 * h * b2), q5 + h * (v5 + 0.5 * h * b5),
                                     v2 + h * c2, v5 + h * c5, t2, t5, time + h)
        q2 += h * (v2 + h * (a2 + b2 + c2) / 6.0)
        q5 += h * (v5 + h * (a5 + b5 + c5) / 6.0)
        v2 += h * (a2 + 2.0 * b2 + 2.0 * c2 + d2) / 6.0
        v5 += h * (a5 + 2.0 * b5 + 2.0 * c5 + d5) / 6.0
        time += h
    return q2, q5, v2, v5, time
