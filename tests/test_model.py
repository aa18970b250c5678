"""Kinematics and dynamics against independent references (finite differences
of positions only, a finite-difference Lagrangian, energy balance)."""
import math

import numpy as np
import pytest

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.model import TABLE1, FiveBar, KinematicsError, load_robot_config

ROBOT = FiveBar.table1()
REF = (math.radians(100), math.radians(80))


def workspace_grid(n=15, margin=0.15):
    """Reachable points with margin from singularities, over the useful workspace."""
    points = []
    for x in np.linspace(-0.05, 0.36, n):
        for y in np.linspace(0.15, 0.47, n):
            try:
                th2, th5 = ROBOT.inverse_kinematics(x, y)
            except KinematicsError:
                continue
            # Keep poses in the configured assembly mode: P left of A -> B.
            ax, ay = 0.25 * math.cos(th2), 0.25 * math.sin(th2)
            bx, by = 0.31 + 0.25 * math.cos(th5), 0.25 * math.sin(th5)
            left = (bx - ax) * (y - ay) - (by - ay) * (x - ax) > 0
            try:
                if left and min(ROBOT.singularity_measures(th2, th5)) > margin:
                    points.append((x, y, th2, th5))
            except KinematicsError:
                pass
    return points


def test_reference_posture_matches_the_issue():
    x, y, th3, th4 = ROBOT.forward_kinematics(*REF)
    assert (x, y) == pytest.approx((0.155, 0.3983), abs=1e-4)
    # P left of A -> B (assembly), A left of O2 -> P and B right of O5 -> P (elbows out).
    ax, ay = 0.25 * math.cos(REF[0]), 0.25 * math.sin(REF[0])
    bx, by = 0.31 + 0.25 * math.cos(REF[1]), 0.25 * math.sin(REF[1])
    assert (bx - ax) * (y - ay) - (by - ay) * (x - ax) > 0
    assert x * ay - y * ax > 0
    assert (x - 0.31) * by - y * (bx - 0.31) < 0


def test_shipped_robot_yaml_is_table1():
    config = load_robot_config(CONFIG_DIR / "robot.yaml")
    assert config.robot == TABLE1
    assert config.motors.rated_torque_nm == 1.27


def test_fk_of_ik_is_identity_over_the_workspace():
    points = workspace_grid()
    assert len(points) > 100
    for x, y, th2, th5 in points:
        fx, fy, _, _ = ROBOT.forward_kinematics(th2, th5)
        assert (fx, fy) == pytest.approx((x, y), abs=1e-12)


@pytest.mark.parametrize("mode", ["elbows-out", "elbows-in", "left-left", "right-right"])
def test_each_working_mode_reaches_the_point_with_its_elbows(mode):
    x, y = 0.155, 0.30
    th2, th5 = ROBOT.inverse_kinematics(x, y, working_mode=mode)
    ax, ay = 0.25 * math.cos(th2), 0.25 * math.sin(th2)
    bx, by = 0.31 + 0.25 * math.cos(th5), 0.25 * math.sin(th5)
    side_a = math.copysign(1, x * ay - y * ax)
    side_b = math.copysign(1, (x - 0.31) * by - y * (bx - 0.31))
    expected = {"elbows-out": (1, -1), "elbows-in": (-1, 1), "left-left": (1, 1), "right-right": (-1, -1)}
    assert (side_a, side_b) == expected[mode]
    assert math.hypot(x - ax, y - ay) == pytest.approx(0.25, abs=1e-12)
    assert math.hypot(x - bx, y - by) == pytest.approx(0.25, abs=1e-12)


def test_unreachable_point_raises():
    with pytest.raises(KinematicsError):
        ROBOT.inverse_kinematics(0.155, 0.9)


def test_jacobian_matches_finite_differences_of_fk():
    eps = 1e-6
    for _x, _y, th2, th5 in workspace_grid(8):
        jac = ROBOT.jacobian(th2, th5)
        for col, (d2, d5) in enumerate(((eps, 0), (0, eps))):
            xp, yp, _, _ = ROBOT.forward_kinematics(th2 + d2, th5 + d5)
            xm, ym, _, _ = ROBOT.forward_kinematics(th2 - d2, th5 - d5)
            assert jac[0][col] == pytest.approx((xp - xm) / (2 * eps), abs=1e-7)
            assert jac[1][col] == pytest.approx((yp - ym) / (2 * eps), abs=1e-7)


def test_link_accelerations_match_second_differences_of_fk():
    """th3, th4 along a path th(t) = th0 + w t + a t²/2 differentiated twice numerically."""
    th2, th5, w2, w5 = 1.7, 1.3, 1.5, -2.0
    a2, a3, a4, a5 = ROBOT.link_accelerations(th2, th5, w2, w5, 0.4, -0.2)

    def passive(t):
        _, _, th3, th4 = ROBOT.forward_kinematics(th2 + w2 * t + a2 * t * t / 2, th5 + w5 * t + a5 * t * t / 2)
        return np.array([th3, th4])

    h = 1e-4
    second = (passive(h) - 2 * passive(0) + passive(-h)) / h**2
    assert second == pytest.approx([a3, a4], rel=1e-5, abs=1e-4)


# --- dynamics against a finite-difference Lagrangian --------------------------------------
def five_point(f, h):
    """Derivative at 0 by the fourth-order central stencil (error ~h⁴, not h²)."""
    return (-f(2 * h) + 8 * f(h) - 8 * f(-h) + f(-2 * h)) / (12 * h)


def kinetic_energy_from_positions(robot, q, qdot, h=1e-4):
    """T from body positions only: centre-of-mass speeds and link rates by central differences."""
    p = robot.params

    def bodies(q):
        th2, th5 = q
        x, y, th3, th4 = robot.forward_kinematics(th2, th5)
        ax, ay = p.l2_m * math.cos(th2), p.l2_m * math.sin(th2)
        bx, by = p.l1_m + p.l5_m * math.cos(th5), p.l5_m * math.sin(th5)
        g3 = (ax + p.lg3_m * math.cos(th3), ay + p.lg3_m * math.sin(th3))
        g4 = (bx + p.lg4_m * math.cos(th4), by + p.lg4_m * math.sin(th4))
        return np.array([th2, th3, th4, th5, *g3, *g4, x, y])

    rate = five_point(lambda t: bodies(q + t * qdot), h)
    w2, w3, w4, w5 = rate[:4]
    v3, v4, vp = rate[4:6], rate[6:8], rate[8:10]
    return 0.5 * (p.jo2_kgm2 * w2**2 + p.jo5_kgm2 * w5**2 + p.j3_kgm2 * w3**2 + p.j4_kgm2 * w4**2
                  + p.m3_kg * v3 @ v3 + p.m4_kg * v4 @ v4 + p.payload_kg * vp @ vp)


def lagrangian_accelerations(robot, q, qdot, tau):
    """Solve d/dt(∂T/∂q̇) - ∂T/∂q = τ with every derivative taken numerically."""
    def mass(q):  # T is quadratic in q̇: M from polarisation of T
        e = np.eye(2)
        m = np.empty((2, 2))
        for i in range(2):
            for j in range(2):
                m[i, j] = (kinetic_energy_from_positions(robot, q, e[i] + e[j])
                           - kinetic_energy_from_positions(robot, q, e[i] - e[j])) / 2
        return m

    h = 1e-3
    m = mass(q)
    mdot = sum(five_point(lambda t, e=e: mass(q + t * e), h) * qd for e, qd in zip(np.eye(2), qdot))
    dT_dq = np.array([five_point(lambda t, e=e: kinetic_energy_from_positions(robot, q + t * e, qdot), h)
                      for e in np.eye(2)])
    return np.linalg.solve(m, tau - mdot @ qdot + dT_dq)


@pytest.mark.parametrize("payload", [0.0, 0.5])
def test_dynamics_match_finite_difference_lagrangian(payload):
    robot = ROBOT.replaced(payload_kg=payload)
    rng = np.random.default_rng(1)
    # Away from singularities, where the finite differences' truncation error is small.
    points = workspace_grid(8, margin=0.4)
    assert len(points) > 20
    for _x, _y, th2, th5 in points:
        qdot = rng.uniform(-3, 3, 2)
        tau = rng.uniform(-2, 2, 2)
        expected = lagrangian_accelerations(robot, np.array([th2, th5]), qdot, tau)
        got = robot.forward_dynamics(th2, th5, qdot[0], qdot[1], tau[0], tau[1])
        # The nested differences are good to ~1e-6 relative here; a 1 % error in any
        # parameter moves the accelerations by ~1e-3 relative.
        assert np.abs(np.array(got) - expected).max() <= 1e-5 * np.abs(expected).max()


def test_affine_form_reproduces_forward_dynamics():
    (f2, f5), ((h11, h12), (h21, h22)) = ROBOT.affine(1.6, 1.2, 0.7, -1.1)
    a2, a5 = ROBOT.forward_dynamics(1.6, 1.2, 0.7, -1.1, 0.9, -0.4)
    assert (f2 + h11 * 0.9 + h12 * -0.4, f5 + h21 * 0.9 + h22 * -0.4) == pytest.approx((a2, a5), rel=1e-12)
    assert h12 == h21


def _rk4(robot, state, torque, dt):
    def deriv(s):
        a2, a5 = robot.forward_dynamics(s[0], s[1], s[2], s[3], *torque)
        return np.array([s[2], s[3], a2, a5])
    k1 = deriv(state)
    k2 = deriv(state + dt / 2 * k1)
    k3 = deriv(state + dt / 2 * k2)
    k4 = deriv(state + dt * k3)
    return state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_kinetic_energy_is_conserved_without_torque():
    state = np.array([*REF, 1.5, 1.2])
    energy0 = ROBOT.kinetic_energy(*state)
    energies = []
    for _ in range(400):  # 0.2 s of free motion through a wide range of poses
        state = _rk4(ROBOT, state, (0.0, 0.0), 5e-4)
        energies.append(ROBOT.kinetic_energy(*state))
    assert abs(state[0] - REF[0]) > 0.2  # it really moved
    assert max(abs(e - energy0) for e in energies) < 1e-7 * max(energy0, 1.0)


def potential_energy(robot, th2, th5):
    """-g·(first moment of every body), from the body positions of forward kinematics."""
    p = robot.params
    x, y, th3, th4 = robot.forward_kinematics(th2, th5)
    e2, e5 = np.array([math.cos(th2), math.sin(th2)]), np.array([math.cos(th5), math.sin(th5)])
    a, b = p.l2_m * e2, np.array([p.l1_m, 0.0]) + p.l5_m * e5
    g3 = a + p.lg3_m * np.array([math.cos(th3), math.sin(th3)])
    g4 = b + p.lg4_m * np.array([math.cos(th4), math.sin(th4)])
    moment = (p.m2_kg * p.lg2_m * e2 + p.m5_kg * p.lg5_m * e5 + p.m3_kg * g3 + p.m4_kg * g4
              + p.payload_kg * np.array([x, y]))
    return -np.array(p.gravity_mps2) @ moment


def test_energy_is_conserved_under_gravity_without_torque():
    # Stood upright, with masses on the motor links and a payload: every gravity term acts.
    robot = ROBOT.replaced(gravity_mps2=(1.5, -9.81), m2_kg=0.3, lg2_m=0.1, m5_kg=0.35, lg5_m=0.12, payload_kg=0.5)
    state = np.array([*REF, 0.5, -0.4])

    def energy(s):
        return robot.kinetic_energy(*s) + potential_energy(robot, s[0], s[1])
    energy0, swing = energy(state), 0.0
    for _ in range(100):  # 50 ms of falling (it leaves the workspace soon after)
        state = _rk4(robot, state, (0.0, 0.0), 5e-4)
        swing = max(swing, abs(state[0] - REF[0]))
        assert energy(state) == pytest.approx(energy0, abs=1e-10)   # RK4's error here: ~1e-12
    assert swing > 0.03 and robot.kinetic_energy(*state) > 0.1    # gravity did work: it started at 5 mJ


def test_power_balance_with_torque():
    state = np.array([*REF, 0.5, 0.8])
    torque = (0.7, -0.4)
    dt, work = 2e-4, 0.0
    energy0 = ROBOT.kinetic_energy(*state)
    for _ in range(500):
        w_before = state[2:].copy()
        state = _rk4(ROBOT, state, torque, dt)
        work += dt * (torque[0] * (w_before[0] + state[2]) + torque[1] * (w_before[1] + state[3])) / 2
    assert ROBOT.kinetic_energy(*state) - energy0 == pytest.approx(work, rel=1e-5)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("l2_m", -0.25, "robot.l2_m: expected a length in [0.01, 2] m, got -0.25"),
        ("m3_kg", 0, "robot.m3_kg: expected a mass in (0, 20] kg, got 0"),
        ("j3_kgm2", "heavy", "robot.j3_kgm2: expected a number, got 'heavy'"),
        ("l1_m", 1.5, "robot.l1_m: geometry cannot close: l1_m = 1.5 m must be shorter than the sum"),
        ("working_mode", "sideways", "robot.working_mode: expected one of 'elbows-out'"),
        ("mass", 1.0, "robot.mass: unknown key"),
    ],
)
def test_bad_robot_config_names_file_and_key(tmp_path, key, value, message):
    import yaml
    data = yaml.safe_load((CONFIG_DIR / "robot.yaml").read_text())
    data["robot"][key] = value
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        load_robot_config(path)
    assert str(err.value).startswith(f"{path}: {message}")


def test_link_state_is_a_link_state_named_tuple():
    from fivebar_rt.model.kinematics import LinkState
    ls = ROBOT.link_state(*REF)          # built with tuple.__new__, not the NamedTuple constructor
    assert type(ls) is LinkState and ls == LinkState(*ls) and ls._asdict()["px"] == ls.px == ls[8]
    assert repr(ls).startswith("LinkState(c2=")


def test_link_state_from_angles_matches_the_one_from_inverse_kinematics():
    """`link_state` (angles, its own copy of the circle intersection) and `inverse_state` (points)
    give the same link state over the workspace."""
    from fivebar_rt.model.kinematics import inverse_state, link_state
    g, (side_a, side_b) = ROBOT.geometry, ROBOT.working_sides
    for x in np.linspace(0.06, 0.25, 9):
        for y in np.linspace(0.25, 0.42, 9):
            th2, th5, from_points = inverse_state(g, x, y, side_a, side_b)
            from_angles = link_state(g, th2, th5, ROBOT.assembly)
            assert from_angles == pytest.approx(from_points, rel=1e-9, abs=1e-12)
            assert (from_angles.px, from_angles.py) == pytest.approx((x, y), abs=1e-12)


def test_assembly_tracker_keeps_the_mode_it_is_in():
    """The tracker starts in the configured mode and then follows whichever
    solution is nearer the previous point: seeded near the mirror solution it
    stays in that mode; moved to the stretched singularity and back it stays continuous."""
    from fivebar_rt.model.kinematics import AssemblyTracker, link_state
    g, th5 = ROBOT.geometry, math.radians(80)
    tracker = AssemblyTracker(g, ROBOT.assembly)
    first = tracker.update(math.radians(100), th5)
    left = link_state(g, math.radians(100), th5, 1)
    assert (first.px, first.py) == (left.px, left.py)

    right = link_state(g, math.radians(100), th5, -1)
    tracker.near = (right.px, right.py)
    mirrored = tracker.update(math.radians(100.5), th5)
    expected = link_state(g, math.radians(100.5), th5, -1)
    assert (mirrored.px, mirrored.py) == pytest.approx((expected.px, expected.py), abs=1e-12)

    tracker.reset()
    reach = lambda th2: math.hypot(0.31 + 0.25 * math.cos(th5) - 0.25 * math.cos(th2),  # noqa: E731
                                   0.25 * math.sin(th5) - 0.25 * math.sin(th2))
    out_and_back = [t for t in np.concatenate([np.linspace(1.7, 2.6, 400), np.linspace(2.6, 1.7, 400)])
                    if reach(t) < 0.5]
    points = [(ls.px, ls.py) for ls in (tracker.update(th2, th5) for th2 in out_and_back)]
    assert max(math.dist(a, b) for a, b in zip(points, points[1:])) < 0.01
    assert points[-1] == pytest.approx(points[0], abs=1e-9)
