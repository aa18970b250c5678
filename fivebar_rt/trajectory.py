"""Task-space paths, their timing, and the joint references they give.

A path is a curve p(φ) with analytic dp/dφ and d²p/dφ² (a `polyline`: a closed polygon
whose corners are blended so the acceleration stays continuous); the phase φ(t)
advances at the path's rate times `speed`, optionally ramped up from rest
with a smoothstep so the reference starts with zero velocity. Joint
references come from inverse kinematics with analytic derivatives:
q̇ = J⁻¹ṗ and q̈ = J⁻¹(p̈ − J̇q̇). Before a path runs, `check_workspace`
samples it and refuses it with the time and point where it leaves the
workspace or comes closer to a singularity than the configured margin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from .config import Invalid, Range, checked
from .control.base import JointReference
from .model import FiveBar, KinematicsError, kinematics

PathKind = Literal["circle", "line", "lemniscate", "point-to-point", "excite", "polyline"]


class TrajectoryError(ValueError):
    """A path that cannot run: it leaves the workspace or nears a singularity."""


# The robot reaches at most l2 + l3 (0.5 m shipped, 4 m with the longest links); beyond 10 m is a typo.
# Whether a path is reachable is `check_workspace`'s job (exit 4 with the time and the point).
_POINT = Range(-10.0, 10.0, "m")
_SIZE = Range(0.0, 10.0, "m", low_open=True)
MAX_TABLE_CYCLES = 1 << 16   # SampledTrajectory rows (≈ 400 bytes each, 26 MB locked at most): 65 s at 1 kHz


@dataclass(frozen=True, kw_only=True)
class PathConfig:
    kind: PathKind
    center_m: tuple[float, float] = checked((0.155, 0.35), _POINT, "a point (x, y), each")     # circle, lemniscate
    radius_m: float = checked(0.05, _SIZE, "a positive radius")                                 # circle
    start_angle_deg: float = checked(0.0, Range(-360.0, 360.0, "°"), "an angle")    # circle: where t = 0 is
    half_width_m: float = checked(0.08, _SIZE, "a positive half-width")                         # lemniscate, along x
    half_height_m: float = checked(0.05, _SIZE, "a positive half-height")                       # lemniscate, along y
    start_m: tuple[float, float] = checked((0.08, 0.33), _POINT, "a point (x, y), each")   # line, point-to-point
    end_m: tuple[float, float] = checked((0.23, 0.33), _POINT, "a point (x, y), each")     # line, point-to-point
    # one lap / one back-and-forth at speed 1
    period_s: float = checked(2.0, Range(0.05, 600.0, "s"), "a period")
    speed: float = checked(1.0, Range(0.0, 10.0, low_open=True), "a positive speed factor")     # multiplies the path rate
    ramp_s: float = checked(0.0, Range(0.0, 60.0, "s"), "a ramp time")     # speed ramps from rest over this time
    # excite: a band-limited Fourier series in joint space, harmonic k of the path rate per row
    # entry (docs/identification.md); the task path is its forward kinematics on `geometry_m`
    joint_center_deg: tuple[float, float] = checked((100.0, 80.0), Range(-360.0, 360.0, "°"), "an angle, each")
    joint_sin_deg: tuple[tuple[float, ...], tuple[float, ...]] = checked(((), ()), Range(-90.0, 90.0, "°"),
                                                                          "an amplitude, each")
    joint_cos_deg: tuple[tuple[float, ...], tuple[float, ...]] = checked(((), ()), Range(-90.0, 90.0, "°"),
                                                                          "an amplitude, each")
    geometry_m: tuple[float, float, float, float, float] = checked((0.310, 0.250, 0.250, 0.250, 0.250),
                                                                   Range(0.0, 2.0, "m", low_open=True),
                                                                   "a positive length, each")
    # polyline: a closed polygon through these corners, its corners blended (see Path._polyline)
    waypoints_m: tuple[tuple[float, float], ...] = checked((), _POINT, "a point (x, y), each")
    corner_blend_m: float = checked(0.01, _SIZE, "a positive blend distance")   # polyline: from each corner

    def __post_init__(self):
        if self.kind == "polyline":
            _check_polyline(self.waypoints_m, self.corner_blend_m)
        if self.kind == "excite":
            if len(self.joint_sin_deg[0]) != len(self.joint_sin_deg[1]) or \
                    len(self.joint_cos_deg[0]) != len(self.joint_cos_deg[1]):
                raise ValueError("joint_sin_deg and joint_cos_deg need as many harmonics for each motor")
            if not (any(self.joint_sin_deg[0] + self.joint_sin_deg[1] + self.joint_cos_deg[0] + self.joint_cos_deg[1])):
                raise ValueError("an excite path needs joint_sin_deg or joint_cos_deg amplitudes")


class Path:
    """p(t), ṗ(t), p̈(t) of one configured path."""

    def __init__(self, config: PathConfig):
        self.config = config
        self.rate = 2.0 * math.pi * config.speed / config.period_s  # dφ/dt at full speed
        self._curve = {
            "circle": self._circle,
            "line": self._line,
            "lemniscate": self._lemniscate,
            "point-to-point": self._min_jerk,
            "excite": self._excite,
            "polyline": self._polyline,
        }[config.kind]
        if config.kind == "polyline":
            self._corners = _polygon(config.waypoints_m)
            self._perimeter = sum(length for _, _, length, _ in self._corners)
        if config.kind == "excite":
            self._geometry = kinematics.Geometry(*config.geometry_m)
            rad = math.radians
            n = max(len(config.joint_sin_deg[0]), len(config.joint_cos_deg[0]))
            rows = [tuple(r) + (0.0,) * (n - len(r)) for r in (*config.joint_sin_deg, *config.joint_cos_deg)]
            self._harmonics = [(k + 1, rad(a2), rad(a5), rad(b2), rad(b5))
                               for k, (a2, a5, b2, b5) in enumerate(zip(*rows))]

    @property
    def duration_s(self) -> float | None:
        """Point-to-point ends after its period (divided by speed); the others repeat."""
        c = self.config
        return c.period_s / c.speed if c.kind == "point-to-point" else None

    def phase(self, t):
        """(φ, φ̇, φ̈): a smoothstep speed ramp when ramp_s > 0, constant rate after it."""
        ramp, rate = self.config.ramp_s, self.rate
        if ramp <= 0.0 or t >= ramp:
            offset = 0.5 * ramp * rate  # the ramp covers half the phase a full-speed start would
            return rate * t - offset, rate, 0.0
        if t <= 0.0:
            return 0.0, 0.0, 0.0
        u = t / ramp
        # φ̇ = rate·(3u² − 2u³): φ = rate·ramp·(u³ − u⁴/2)
        return rate * ramp * (u ** 3 - 0.5 * u ** 4), rate * (3 * u * u - 2 * u ** 3), rate * (6 * u - 6 * u * u) / ramp

    def sample(self, t):
        """(x, y, vx, vy, ax, ay) at time t (s since the path started)."""
        if self.config.kind == "point-to-point":
            return self._min_jerk(t)
        phi, dphi, ddphi = self.phase(t)
        x, y, dx, dy, ddx, ddy = self._curve(phi)
        return (x, y, dx * dphi, dy * dphi,
                ddx * dphi * dphi + dx * ddphi, ddy * dphi * dphi + dy * ddphi)

    def _circle(self, phi):
        c = self.config
        a = phi + math.radians(c.start_angle_deg)
        r, ca, sa = c.radius_m, math.cos(a), math.sin(a)
        return c.center_m[0] + r * ca, c.center_m[1] + r * sa, -r * sa, r * ca, -r * ca, -r * sa

    def _line(self, phi):
        # Back and forth with a cosine so velocity is continuous at both ends.
        c = self.config
        (x0, y0), (x1, y1) = c.start_m, c.end_m
        u, du, ddu = 0.5 * (1.0 - math.cos(phi)), 0.5 * math.sin(phi), 0.5 * math.cos(phi)
        dx, dy = x1 - x0, y1 - y0
        return x0 + dx * u, y0 + dy * u, dx * du, dy * du, dx * ddu, dy * ddu

    def _lemniscate(self, phi):
        # Lemniscate of Gerono: a figure eight through the centre at t = 0.
        c = self.config
        a, b = c.half_width_m, c.half_height_m
        s, co, s2, c2 = math.sin(phi), math.cos(phi), math.sin(2 * phi), math.cos(2 * phi)
        return (c.center_m[0] + a * s, c.center_m[1] + b * s2,
                a * co, 2 * b * c2, -a * s, -4 * b * s2)

    def _excite(self, phi):
        # q(φ) = c + Σₖ aₖ·sin(kφ) + bₖ·cos(kφ) per motor, then P = FK(q) with ṗ = J·q', p̈ = J·q'' + J̇q'
        c = self.config
        q2, q5 = math.radians(c.joint_center_deg[0]), math.radians(c.joint_center_deg[1])
        d2 = d5 = dd2 = dd5 = 0.0
        for k, a2, a5, b2, b5 in self._harmonics:
            s, co = math.sin(k * phi), math.cos(k * phi)
            q2 += a2 * s + b2 * co
            q5 += a5 * s + b5 * co
            d2 += k * (a2 * co - b2 * s)
            d5 += k * (a5 * co - b5 * s)
            dd2 -= k * k * (a2 * s + b2 * co)
            dd5 -= k * k * (a5 * s + b5 * co)
        g = self._geometry
        ls = kinematics.link_state(g, q2, q5, 1)
        (j11, j12), (j21, j22) = kinematics.jacobian(g, ls)
        cx, cy = kinematics.task_convective(g, ls, d2, d5)
        return (ls.px, ls.py, j11 * d2 + j12 * d5, j21 * d2 + j22 * d5,
                j11 * dd2 + j12 * dd5 + cx, j21 * dd2 + j22 * dd5 + cy)

    def _polyline(self, phi):
        # Arc length σ along the closed polygon, from the middle of its first side (a straight piece).
        # Within corner_blend_m d of a corner the velocity turns from e_in to e_out along a smoothstep in
        # u ∈ [0, 1]: dp/dσ = e_in + (e_out − e_in)·(3u² − 2u³), so the path is C2 (its acceleration
        # is continuous, 0 at both ends of a blend and at most 1.5·|e_out − e_in|/(2d)·σ̇² inside it),
        # and leaves the blend at the corner + d·e_out, where the sharp polygon would be at that σ.
        corners, d, scale = self._corners, self.config.corner_blend_m, self._perimeter / (2.0 * math.pi)
        sigma = (phi * scale + 0.5 * corners[0][2]) % self._perimeter
        n = len(corners)
        i = next((k for k, side in enumerate(corners) if sigma < side[3] + side[2]), n - 1)
        (x0, y0), (ex, ey), length, start = corners[i]
        along = sigma - start
        if d <= along <= length - d:
            return x0 + ex * along, y0 + ey * along, ex * scale, ey * scale, 0.0, 0.0
        if along < d:     # the blend of this side's first corner: from the previous side
            (ix, iy), (cx, cy), (ox, oy) = corners[i - 1][1], (x0, y0), (ex, ey)
            u = (along + d) / (2.0 * d)
        else:             # the blend of this side's last corner: into the next side
            (ix, iy), (cx, cy), (ox, oy) = (ex, ey), corners[(i + 1) % n][0], corners[(i + 1) % n][1]
            u = (along - length + d) / (2.0 * d)
        kx, ky = ox - ix, oy - iy
        shape, dshape, ddshape = u ** 3 - 0.5 * u ** 4, 3 * u * u - 2 * u ** 3, (6 * u - 6 * u * u) / (2.0 * d)
        bx, by = cx - d * ix, cy - d * iy
        return (bx + 2.0 * d * (ix * u + kx * shape), by + 2.0 * d * (iy * u + ky * shape),
                (ix + kx * dshape) * scale, (iy + ky * dshape) * scale,
                kx * ddshape * scale * scale, ky * ddshape * scale * scale)

    def _min_jerk(self, t):
        c = self.config
        (x0, y0), (x1, y1) = c.start_m, c.end_m
        T = c.period_s / c.speed   # duration_s, never None for this kind
        u = min(max(t / T, 0.0), 1.0)
        shape = u ** 3 * (10 - 15 * u + 6 * u * u)
        dshape = 30 * u * u * (1 - u) ** 2 / T if 0.0 < u < 1.0 else 0.0
        ddshape = 60 * u * (1 - 3 * u + 2 * u * u) / (T * T) if 0.0 < u < 1.0 else 0.0
        dx, dy = x1 - x0, y1 - y0
        return x0 + dx * shape, y0 + dy * shape, dx * dshape, dy * dshape, dx * ddshape, dy * ddshape


def _polygon(points) -> list[tuple[tuple[float, float], tuple[float, float], float, float]]:
    """Each side of the closed polygon: (its first corner, unit direction, length, arc length at its start)."""
    sides, start = [], 0.0
    for (x0, y0), (x1, y1) in zip(points, points[1:] + points[:1]):
        length = math.hypot(x1 - x0, y1 - y0)
        sides.append(((x0, y0), ((x1 - x0) / length, (y1 - y0) / length), length, start))
        start += length
    return sides


def _check_polyline(points, blend: float) -> None:
    if len(points) < 3:
        raise Invalid("waypoints_m", f"a polyline needs at least 3 corners (a closed polygon), got {len(points)}")
    lengths = [math.hypot(x1 - x0, y1 - y0) for (x0, y0), (x1, y1) in zip(points, points[1:] + points[:1])]
    if min(lengths) < 1e-4:
        i = lengths.index(min(lengths))
        raise Invalid("waypoints_m", f"corners {i} and {(i + 1) % len(points)} are less than 0.1 mm apart")
    if 2.0 * blend > min(lengths) * (1.0 + 1e-9):   # a rotated polygon's sides carry rounding
        raise Invalid("corner_blend_m", f"expected at most half the shortest side ({0.5 * min(lengths):.4g} m), "
                                        f"got {blend:g}: the blends of two corners would overlap")
    sides = _polygon(points)
    for (_, e_in, _, _), (_, e_out, _, _) in zip(sides[-1:] + sides[:-1], sides):
        if e_in[0] * e_out[0] + e_in[1] * e_out[1] < -0.99:     # turns by more than ≈ 172°
            raise Invalid("waypoints_m", "a corner turns back on its side (more than 172°): not a corner to blend")


class Move(Path):
    """A point-to-point path: it ends, so its duration is a number."""

    @property
    def duration_s(self) -> float:
        c = self.config
        return c.period_s / c.speed


def point_to_point(start, end, speed_mps: float) -> Move:
    """Minimum-jerk move whose mean speed is `speed_mps` (peak is 1.875× that)."""
    distance = math.hypot(end[0] - start[0], end[1] - start[1])
    return Move(PathConfig(kind="point-to-point", start_m=tuple(start), end_m=tuple(end),
                           period_s=max(distance / speed_mps, 0.05)))


def approach_path(robot: FiveBar, path: Path, speed_mps: float, th2: float, th5: float) -> Move:
    """The minimum-jerk move from where the motors are to the path's start (the daemon's approach; replay re-derives it)."""
    x, y, _, _ = robot.forward_kinematics(th2, th5)
    return point_to_point((x, y), path.sample(0.0)[:2], speed_mps)


class JointTrajectory:
    """Joint references of a path through the robot's inverse kinematics."""

    def __init__(self, robot: FiveBar, path: Path):
        self.robot, self.path = robot, path
        self.geometry = robot.geometry
        self.side_a, self.side_b = robot.working_sides

    def reference(self, t, out: JointReference) -> JointReference:
        g = self.geometry
        x, y, vx, vy, ax, ay = self.path.sample(t)
        th2, th5, ls = kinematics.inverse_state(g, x, y, self.side_a, self.side_b)
        (j11, j12), (j21, j22) = kinematics.jacobian(g, ls)
        det = j11 * j22 - j12 * j21
        w2, w5 = (j22 * vx - j12 * vy) / det, (j11 * vy - j21 * vx) / det
        cx, cy = kinematics.task_convective(g, ls, w2, w5)
        rx, ry = ax - cx, ay - cy
        out.th2, out.th5, out.w2, out.w5, out.x, out.y = th2, th5, w2, w5, x, y
        out.a2, out.a5 = (j22 * rx - j12 * ry) / det, (j11 * ry - j21 * rx) / det
        # A point mass at P needs the force m·p̈_d, which takes the motor torques m·Jᵀp̈_d.
        out.payload2, out.payload5 = j11 * ax + j21 * ay, j12 * ax + j22 * ay
        return out


def check_point(robot: FiveBar, x, y, margin: float) -> str | None:
    """Why (x, y) is not a safe pose for the configured modes, or None."""
    try:
        th2, th5 = robot.inverse_kinematics(x, y)
        px, py, _, _ = robot.forward_kinematics(th2, th5)
    except KinematicsError as exc:
        return f"out of reach ({exc})"
    if math.hypot(px - x, py - y) > 1e-9:
        return f"not reachable in the {robot.params.assembly_mode} assembly mode"
    serial_2, serial_5, parallel = robot.singularity_measures(th2, th5)
    if min(serial_2, serial_5) < margin:
        return f"within the serial-singularity margin ({min(serial_2, serial_5):.3f} < {margin})"
    if parallel < margin:
        return f"within the parallel-singularity margin ({parallel:.3f} < {margin})"
    return None


def check_workspace(robot: FiveBar, path: Path, margin: float, duration_s: float, step_s: float = 0.005):
    """Raise TrajectoryError at the first sampled time the path is unsafe."""
    steps = int(math.ceil(duration_s / step_s))
    for i in range(steps + 1):
        t = min(i * step_s, duration_s)
        x, y = path.sample(t)[:2]
        reason = check_point(robot, x, y, margin)
        if reason:
            raise TrajectoryError(f"path leaves the workspace at t = {t:.3f} s, point ({x:.4f}, {y:.4f}) m: {reason}")


class SampledTrajectory:
    """A repeating path's joint references, computed once per control period before the loop.

    After its ramp a repeating path is periodic in time (period_s / speed); when
    that period is a whole number of control periods, the ramp plus one period
    is tabulated and every later cycle reads the table (≈ 1 µs instead of the
    ≈ 5 µs of inverse kinematics with derivatives). Times off the grid, and
    paths whose period does not fit the grid, are computed live.
    """

    def __init__(self, trajectory: JointTrajectory, dt: float, ramp_cycles: int, period_cycles: int):
        self.trajectory, self.path, self.dt = trajectory, trajectory.path, dt
        self.ramp_cycles, self.period_cycles = ramp_cycles, period_cycles
        self.off_grid = 1e-9 * dt     # |t - k·dt| beyond which t is computed live
        ref, names = JointReference(), JointReference.__slots__
        self.table = []
        for k in range(ramp_cycles + period_cycles):
            trajectory.reference(k * dt, ref)
            self.table.append(tuple(getattr(ref, name) for name in names))

    def reference(self, t, out: JointReference) -> JointReference:
        dt = self.dt
        k = round(t / dt)
        if k < 0 or abs(k * dt - t) > self.off_grid:
            return self.trajectory.reference(t, out)
        ramp = self.ramp_cycles
        if k >= ramp:
            k = ramp + (k - ramp) % self.period_cycles
        out.th2, out.th5, out.w2, out.w5, out.a2, out.a5, out.x, out.y, out.payload2, out.payload5 = self.table[k]
        return out


def table_cycles(config: PathConfig, dt: float) -> float:
    """Rows a table of the path's ramp and one period takes at period `dt` (the daemon refuses more
    than MAX_TABLE_CYCLES: the table is built and locked in memory before the drives enable)."""
    return (config.ramp_s + config.period_s / config.speed) / dt


def joint_trajectory(robot: FiveBar, path: Path, dt: float):
    """The joint references of `path` for a loop of period `dt`: tabulated when the path repeats
    on the control grid, computed live otherwise (point-to-point moves, odd periods, and paths
    whose table would exceed MAX_TABLE_CYCLES rows)."""
    live = JointTrajectory(robot, path)
    if path.duration_s is not None or table_cycles(path.config, dt) > MAX_TABLE_CYCLES:
        return live
    period_cycles = path.config.period_s / path.config.speed / dt
    if abs(period_cycles - round(period_cycles)) > 1e-9 * period_cycles:
        return live
    return SampledTrajectory(live, dt, math.ceil(path.config.ramp_s / dt - 1e-9), round(period_cycles))
