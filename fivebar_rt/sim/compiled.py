"""The plant's integrator compiled with numba from the model's own Python source.

Nothing here restates the physics: `register_jitable` lets compiled code call
the pure-float functions of `model.kinematics`, `model.dynamics` and
`sim.integrator` as they are, so there is one source of the dynamics and the
compiled plant agrees with the pure one to rounding (tests hold it to 1e-12).
Only `Plant` imports this module (numba is the optional `fast` extra; the
daemon's control path never imports it).

The compiled entry point takes its parameters packed in one float array:
numba's dispatcher types floats and arrays in C but NamedTuples in Python,
which would cost more than the whole step.

numba compiles Python source, and `model.kinematics` and `model.dynamics` may run as C extensions
(fivebar_rt/native.py): so the functions compiled here are those of their `.py` files, executed afresh
for numba (`_source_copy`), with the package's own NamedTuple and exception classes.

`cache=True` keeps the machine code between runs, but numba checks only the
file holding the entry point (a hash of its content), not the files of the
functions it calls; so the entry point's name carries a digest of the model
sources, and an edit there compiles afresh instead of loading stale physics.
"""
from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path

import numba
import numpy as np
from numba import types
from numba.extending import overload, register_jitable

from .. import native
from ..model import FiveBar
from ..model import dynamics as package_dynamics
from ..model import kinematics as package_kinematics
from . import integrator as package_integrator


def _source_copy(module, **names):
    """`module` executed again from its `.py` under a private name, `names` (the package's objects) in place of
    its own: numba compiles from source, and the package's module may be its C extension."""
    name = module.__name__
    path = native.source_path(name) if name in native.COMPILED else Path(module.__file__)
    spec = importlib.util.spec_from_file_location(f"{name}_for_numba", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path} for numba")
    copy = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = copy   # where numba's cache finds the globals of what it compiled
    spec.loader.exec_module(copy)
    for key, value in names.items():
        setattr(copy, key, value)
    return copy


kinematics = _source_copy(package_kinematics, **{n: getattr(package_kinematics, n)
                                                 for n in ("Geometry", "LinkState", "KinematicsError")})
dynamics = _source_copy(package_dynamics, Inertia=package_dynamics.Inertia)
integrator = _source_copy(package_integrator, kinematics=kinematics, dynamics=dynamics,
                          Forces=package_integrator.Forces)


@overload(tuple.__new__)
def _tuple_new(cls, values):
    """`tuple.__new__(SomeNamedTuple, values)`, which numba lacks: `model.kinematics` builds its
    LinkState that way (cheaper in CPython than the NamedTuple's constructor)."""
    if isinstance(cls, types.NamedTupleClass) and isinstance(values, types.BaseTuple):
        named = cls.instance_class

        def build(cls, values):
            return named(*values)
        return build
    return None


for _fn in (kinematics.link_state,
            dynamics.mass_and_bias, dynamics.accelerations, integrator.motor_accelerations, integrator.rk4):
    register_jitable(_fn)


def pack(robot: FiveBar, forces: package_integrator.Forces, h: float, substeps: int, counts_per_rad: float) -> np.ndarray:
    """The float array `rk4_packed` reads: geometry, inertia, forces in field order, then the
    assembly mode, the RK4 step h (s), the sub-steps per call and the encoder's counts per radian."""
    return np.array([*robot.geometry, *robot.inertia, *forces, robot.assembly, h, substeps, counts_per_rad],
                    dtype=np.float64)


def _rk4_packed(p, q2, q5, v2, v5, time, t2, t5):
    """`integrator.rk4`, then the encoder angles of the new state as `Plant.encoder_angles` quantises them
    (numba's round() is Python's, half to even)."""
    g = kinematics.Geometry(p[0], p[1], p[2], p[3], p[4])
    k = dynamics.Inertia(p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12], p[13], p[14], p[15], p[16])
    f = integrator.Forces(p[17], p[18], p[19], p[20], p[21])
    q2, q5, v2, v5, time = integrator.rk4(g, k, int(p[22]), f, q2, q5, v2, v5, time, t2, t5, p[23], int(p[24]))
    counts = p[25]
    return q2, q5, v2, v5, time, round(q2 * counts) / counts, round(q5 * counts) / counts


def _model_digest() -> str:
    sources = (kinematics.__spec__.origin, dynamics.__spec__.origin, integrator.__spec__.origin, __file__)
    return hashlib.sha256(b"".join(Path(s).read_bytes() for s in sources)).hexdigest()[:16]


assert tuple(len(t._fields) for t in (kinematics.Geometry, dynamics.Inertia, integrator.Forces)) == (5, 12, 5), \
    "the fields changed: update pack and _rk4_packed"
_rk4_packed.__qualname__ = f"_rk4_packed_{_model_digest()}"
# Compiled (or loaded from the cache) now, at import, not in the first step of a run.
rk4_packed = numba.njit(
    "UniTuple(float64, 7)(float64[::1], float64, float64, float64, float64, float64, float64, float64)",
    cache=True)(_rk4_packed)
