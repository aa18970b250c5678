"""Design the `excite` path: the joint-space Fourier coefficients of config/scenarios/excite.yaml.

    python benchmarks/design_excite.py            # prints the coefficients and their figures

Minimises the condition number of the column-scaled regressor [Y F] (base parameters and
friction, `fivebar_rt.model.regressor`) over one period of exact joint motion, subject to:
every pose reachable in the elbows-out mode with every singularity |sin| ≥ MARGIN, the torque of
the heaviest plant the identification is built for (masses and inertias ×1.4, 1 kg tool,
Coulomb 0.15 N·m, viscous 0.02 N·m·s/rad) ≤ TORQUE_NM, and the motors moving faster than
identify's 0.2 rad/s floor most of the time (so friction's sign is known). Penalties plus
Nelder–Mead from a few seeded starts; deterministic.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize

from fivebar_rt.model import TABLE1, FiveBar
from fivebar_rt.model import regressor as reg

PERIOD_S, HARMONICS = 5.0, 5
CENTER_DEG = (100.0, 80.0)
MARGIN = 0.38              # the scenarios refuse below 0.3; headroom for the tracking error
TORQUE_NM = 2.6            # of the 3.8 N·m limit: headroom for the controller's feedback
SAMPLES = 500
ROBOT = FiveBar(TABLE1)
HEAVY = reg.base_parameters(TABLE1.scaled(1.4, 1.4, payload_kg=1.0))


def joint_motion(x, t):
    """q, q̇, q̈ (2, n) of the Fourier series with coefficients x (sin then cos, deg, per harmonic)."""
    a = np.radians(x.reshape(2, 2, HARMONICS))       # [sin|cos][motor][harmonic]
    w0 = 2 * math.pi / PERIOD_S
    k = np.arange(1, HARMONICS + 1)[:, None]
    s, c = np.sin(k * w0 * t), np.cos(k * w0 * t)
    q = np.radians(CENTER_DEG)[:, None] + a[0] @ s + a[1] @ c
    qd = a[0] @ (k * w0 * c) - a[1] @ (k * w0 * s)
    qdd = -(a[0] @ ((k * w0) ** 2 * s) + a[1] @ ((k * w0) ** 2 * c))
    return q, qd, qdd


def figures(x):
    t = np.linspace(0, PERIOD_S, SAMPLES, endpoint=False)
    q, qd, qdd = joint_motion(x, t)
    c2, s2, c3, s3, c4, s4, c5, s5, px, py, det = reg.links(ROBOT.geometry, 1, q[0], q[1])
    if not np.all(np.isfinite(det)):
        return None
    margin = np.min([np.abs(c2 * s3 - s2 * c3), np.abs(c5 * s4 - s5 * c4), np.abs(det)])
    ax, ay, bx, by = 0.25 * c2, 0.25 * s2, 0.31 + 0.25 * c5, 0.25 * s5
    modes = np.all(px * ay - py * ax > 0) and np.all((px - 0.31) * by - py * (bx - 0.31) < 0)
    Y = reg.regressor(ROBOT.geometry, 1, q[0], q[1], qd[0], qd[1], qdd[0], qdd[1])
    F = reg.friction_regressor(qd[0], qd[1], 0.01)
    tau = Y @ HEAVY + F @ np.array([0.02, 0.02, 0.15, 0.15])
    A = np.concatenate([Y, F], axis=2).reshape(-1, 9)
    A = A / np.sqrt(np.sum(A * A, axis=0))
    sv = np.linalg.svd(A, compute_uv=False)
    moving = np.mean((np.abs(qd[0]) > 0.2) & (np.abs(qd[1]) > 0.2))
    return dict(cond=sv[0] / sv[-1], margin=margin, torque=np.abs(tau).max(), modes=modes, moving=moving)


def cost(x):
    f = figures(x)
    if f is None or not f["modes"]:
        return 1e6
    penalty = 1e3 * max(0.0, MARGIN - f["margin"]) + 1e2 * max(0.0, f["torque"] - TORQUE_NM) \
        + 1e2 * max(0.0, 0.7 - f["moving"])
    return math.log(f["cond"]) + penalty


def main():
    rng = np.random.default_rng(13)
    best = None
    for _ in range(4):
        x0 = rng.normal(0.0, 4.0, 4 * HARMONICS) / np.tile(np.arange(1, HARMONICS + 1), 4)
        for _ in range(2):
            r = minimize(cost, x0, method="Powell", options=dict(maxiter=3000, xtol=1e-3, ftol=1e-6))
            x0 = r.x
        if best is None or r.fun < best.fun:
            best = r
    x = np.round(best.x, 2)
    f = figures(x)
    a = x.reshape(2, 2, HARMONICS)
    print(f"cond {f['cond']:.2f}, min |sin| {f['margin']:.3f}, heaviest-plant torque {f['torque']:.2f} N·m, "
          f"both motors > 0.2 rad/s {f['moving']:.0%} of the time")
    print(f"joint_sin_deg: {a[0].tolist()}")
    print(f"joint_cos_deg: {a[1].tolist()}")


if __name__ == "__main__":
    main()
