"""Identification (issue 13): the regressor against the model and an independent Lagrangian,
exact recovery from noise-free motion, refusal of a poorly exciting log, the written robot file,
the friction feed-forward, the excite path and the closed-loop what-if of a log."""
import dataclasses
import math

import numpy as np
import pytest

pytest.importorskip("scipy")

from test_model import lagrangian_accelerations  # the finite-difference Lagrangian (positions only)

from fivebar_rt import cli
from fivebar_rt import identify as ident
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.base import ControlOutput, JointReference, JointState
from fivebar_rt.control.build import build_controller, load_controllers, with_overrides
from fivebar_rt.model import TABLE1, FiveBar, MotorFriction, RobotConfig, kinematics, load_robot_config
from fivebar_rt.model import regressor as reg
from fivebar_rt.replay import closed_loop, load_log, logged_closed_loop_metrics, run_config
from fivebar_rt.scenario import load_scenario, with_changes
from fivebar_rt.sim.plant import Plant, PlantConfig
from fivebar_rt.simulate import simulate, write_log
from fivebar_rt.trajectory import Path, check_workspace

ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
CONTROLLERS = load_controllers(CONFIG_DIR / "controllers.yaml")
GRAVITY_PARAMS = dataclasses.replace(TABLE1, payload_kg=0.3, m2_kg=0.2, lg2_m=0.1, m5_kg=0.3, lg5_m=0.12,
                                     gravity_mps2=(1.0, -9.81))


def random_states(rng, n, spread=0.2):
    th2 = math.radians(100) + rng.uniform(-spread, spread, n)
    th5 = math.radians(80) + rng.uniform(-spread, spread, n)
    w2, w5, a2, a5 = rng.normal(0.0, 3.0, (4, n))
    return th2, th5, w2, w5, a2, a5


@pytest.mark.parametrize("params", [TABLE1, TABLE1.scaled(1.3, 1.2, payload_kg=0.7), GRAVITY_PARAMS],
                         ids=["table1", "scaled-payload", "gravity"])
def test_regressor_times_base_parameters_is_the_models_inverse_dynamics(params):
    robot = FiveBar(params)
    rng = np.random.default_rng(3)
    states = random_states(rng, 300)
    tau = reg.regressor(robot.geometry, robot.assembly, *states, params.gravity_mps2) @ reg.base_parameters(params)
    for k in range(300):
        th2, th5, w2, w5, a2, a5 = (s[k] for s in states)
        m11, m12, m22, h2, h5 = robot.mass_and_bias(th2, th5, w2, w5)
        assert tau[k, 0] == pytest.approx(m11 * a2 + m12 * a5 + h2, abs=1e-9)
        assert tau[k, 1] == pytest.approx(m12 * a2 + m22 * a5 + h5, abs=1e-9)


def test_regressor_agrees_with_the_finite_difference_lagrangian():
    params = TABLE1.scaled(1.2, 1.35, payload_kg=0.4)
    robot = FiveBar(params)
    rng = np.random.default_rng(7)
    for th2, th5, w2, w5, a2, a5 in zip(*random_states(rng, 12, spread=0.15)):
        if min(robot.singularity_measures(th2, th5)) < 0.4:
            continue
        tau = reg.regressor(robot.geometry, robot.assembly, [th2], [th5], [w2], [w5], [a2], [a5])[0] \
            @ reg.base_parameters(params)
        acc = lagrangian_accelerations(robot, np.array([th2, th5]), np.array([w2, w5]), tau)
        assert acc == pytest.approx([a2, a5], rel=1e-5, abs=1e-4)


def test_the_models_six_lumped_constants_span_five_directions():
    # the model's torque per unit of each `Inertia` constant (jm2, jm5, i3, i4, k3, k4): rank 5, the
    # null direction a point mass moved between the tips of links 3 and 4 (l² weights, opposite signs)
    from fivebar_rt.model import dynamics
    robot = FiveBar(TABLE1)
    rng = np.random.default_rng(5)
    rows = []
    for th2, th5, w2, w5, a2, a5 in zip(*random_states(rng, 200, spread=0.15)):
        links = kinematics.link_state(robot.geometry, th2, th5, robot.assembly)
        for axis in (0, 1):
            row = []
            for j in range(6):
                m11, m12, m22, h2, h5 = dynamics.mass_and_bias(
                    robot.geometry, dynamics.Inertia(*np.eye(12)[j]), links, w2, w5)
                row.append((m11 * a2 + m12 * a5 + h2, m12 * a2 + m22 * a5 + h5)[axis])
            rows.append(row)
    _, sv, vt = np.linalg.svd(np.array(rows))
    assert sv[4] > 1e-3 * sv[0] and sv[5] < 1e-12 * sv[0]
    l2 = 0.25 ** 2
    null = np.array([l2, -l2, l2, -l2, l2, -l2]) / np.sqrt(6 * l2 * l2)
    assert abs(vt[5] @ null) == pytest.approx(1.0, abs=1e-9)


def test_the_base_parameters_are_all_the_dynamics_depend_on():
    # A point mass at P moved from the payload onto link 4 (its mass, centre and inertia change)
    # leaves the base parameters and the dynamics unchanged: the payload is not identifiable alone.
    a = TABLE1.scaled(1.0, 1.0, payload_kg=0.5)
    share = 0.1
    m4 = a.m4_kg + share
    lg4 = (a.m4_kg * a.lg4_m + share * a.l4_m) / m4
    j4 = a.j4_kgm2 + a.m4_kg * a.lg4_m ** 2 + share * a.l4_m ** 2 - m4 * lg4 ** 2
    b = dataclasses.replace(a, payload_kg=a.payload_kg - share, m4_kg=m4, lg4_m=lg4, j4_kgm2=j4)
    assert reg.base_parameters(b) == pytest.approx(reg.base_parameters(a), rel=1e-12)
    ra, rb = FiveBar(a), FiveBar(b)
    for q in ((1.7, 1.4, 1.0, -2.0), (1.9, 1.2, -0.5, 0.7)):
        assert rb.mass_and_bias(*q) == pytest.approx(ra.mass_and_bias(*q), rel=1e-12)
    assert ra.mass_and_bias(1.7, 1.4, 1.0, -2.0) != pytest.approx(FiveBar(TABLE1).mass_and_bias(1.7, 1.4, 1.0, -2.0))


def test_momentum_columns_differentiate_to_the_regressor():
    # ∫τ dt = [G] − ∫K dt  <=>  Ġ − K = Y, along a smooth motion
    robot = FiveBar(GRAVITY_PARAMS)
    dt = 1e-4
    t = np.arange(0.0, 0.5, dt)
    th2, th5 = 1.75 + 0.2 * np.sin(3 * t), 1.40 + 0.15 * np.sin(5 * t + 1)
    w2, w5 = 0.6 * np.cos(3 * t), 0.75 * np.cos(5 * t + 1)
    a2, a5 = -1.8 * np.sin(3 * t), -3.75 * np.sin(5 * t + 1)
    G, K = reg.momentum_columns(robot.geometry, robot.assembly, th2, th5, w2, w5, dt, GRAVITY_PARAMS.gravity_mps2)
    Y = reg.regressor(robot.geometry, robot.assembly, th2, th5, w2, w5, a2, a5, GRAVITY_PARAMS.gravity_mps2)
    inner = slice(2, -2)
    assert np.abs((reg.derivative(G, dt) - K - Y)[inner]).max() < 1e-8 * np.abs(Y).max()


def exact_run(params, friction: PlantConfig, seconds=10.0, dt=1e-3):
    """Samples with exact states: the plant's own angles and speeds under computed torque on the
    excite path (no encoder, no filter), the torque of each period as applied."""
    model = FiveBar(TABLE1)
    plant_robot = FiveBar(params)
    path = Path(load_scenario("excite").path)
    from fivebar_rt.cycle import ControlStep
    from fivebar_rt.trajectory import joint_trajectory
    traj = joint_trajectory(model, path, dt)
    law = build_controller("ctc", model, CONTROLLERS, dt)
    step = ControlStep(model, law, traj, dt, 40.0, 3.8)
    ref = traj.reference(0.0, JointReference())
    plant = Plant(plant_robot, dataclasses.replace(friction, max_substep_s=1e-4), dt, 3.82, 2 ** 40, ref.th2, ref.th5)
    n = int(seconds / dt)
    rows = np.zeros((n, 6))
    for k in range(n):
        out = step.compute(k * dt, plant.th2, plant.th5)
        rows[k] = plant.th2, plant.th5, plant.w2, plant.w5, out.tau2, out.tau5
        plant.step(out.tau2, out.tau5)   # no transport delay here: u[k] acts over [t_k, t_k+1]
    run = {"th2": rows[:, 0], "th5": rows[:, 1], "w2": rows[:, 2], "w5": rows[:, 3],
           "u2": rows[:-1, 4], "u5": rows[:-1, 5]}
    return ident.Samples("exact", dt, [run])


def test_noise_free_motion_recovers_the_truth():
    params = TABLE1.scaled(1.3, 1.25, payload_kg=0.6)
    friction = PlantConfig(viscous_nms=0.012, coulomb_nm=0.07)
    # at 2 kHz: the torque's steps put kinks in the integrand, a dt² error (1.3e-6 at 1 kHz, 3e-7 here)
    result = ident.fit([exact_run(params, friction, dt=5e-4)], FiveBar(TABLE1))
    truth = np.concatenate([reg.base_parameters(params), [0.012, 0.012, 0.07, 0.07]])
    assert result.values == pytest.approx(truth, rel=1e-6)
    assert result.condition < ident.COND_LIMIT


def simulated_log(tmp_path, scenario, plant, seconds, controller="ctc", name="run.mcap"):
    run = simulate(ROBOT_CONFIG, CONTROLLERS, with_changes(load_scenario(scenario), plant=plant, duration_s=seconds),
                   controller)
    path = tmp_path / name
    write_log(run, ROBOT_CONFIG, CONTROLLERS, path)
    return path, run


PLANT = PlantConfig(mass_scale=1.3, inertia_scale=1.25, payload_kg=0.35, viscous_nms=0.01, coulomb_nm=0.08)


def test_identify_writes_a_robot_the_tools_accept(tmp_path, capsys):
    log, _ = simulated_log(tmp_path, "excite", PLANT, 12.0)
    out = tmp_path / "identified.yaml"
    assert cli.main(["identify", str(log), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "condition number" in text and "cross-validation" in text and "beta5_kg" in text
    config = load_robot_config(out)
    assert cli.main(["check-config", str(out)]) == 0
    truth = reg.base_parameters(TABLE1.scaled(1.3, 1.25, payload_kg=0.35))
    assert reg.base_parameters(config.robot) == pytest.approx(truth, rel=0.05)
    assert config.friction.coulomb_nm == pytest.approx((0.08, 0.08), rel=0.1)
    assert config.friction.viscous_nms == pytest.approx((0.01, 0.01), abs=0.002)
    # the model built from the file has the identified dynamics exactly
    result, _ = ident.identify_logs([log])
    assert reg.base_parameters(config.robot) == pytest.approx(result.base, rel=1e-9)


def test_no_log_is_refused_by_name_with_or_without_a_prior():
    # without a prior, the robot came from the first log's attachment: none was an AttributeError on None
    with pytest.raises(ident.IdentificationError, match="no log to identify from"):
        ident.identify_logs([])
    with pytest.raises(ident.IdentificationError, match="no samples"):
        ident.identify_logs([], prior=ROBOT_CONFIG)


@pytest.mark.parametrize("scenario, seconds, why", [("fig4-circle", 8.0, "condition number"),
                                                   ("fig4-line", 8.0, "condition number"),
                                                   ("fig4-lemniscate", 2.0, "barely moves")])
def test_a_poorly_exciting_log_is_refused_with_one_line(tmp_path, capsys, scenario, seconds, why):
    # a circle or a line moves the motors along one curve (condition 46, 35); 2 s is too little motion
    log, _ = simulated_log(tmp_path, scenario, PLANT, seconds)
    assert cli.main(["identify", str(log)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and "--scenario excite" in err[0]


def test_payload_is_separated_with_a_tool_free_baseline(tmp_path):
    free, _ = simulated_log(tmp_path, "excite", dataclasses.replace(PLANT, payload_kg=0.0), 12.0, name="free.mcap")
    tool, _ = simulated_log(tmp_path, "excite", PLANT, 12.0, name="tool.mcap")
    _, baseline = ident.identify_logs([free])
    result, config = ident.identify_logs([tool], baseline=baseline)
    mass, _ = ident.payload_from_baseline(result, baseline.robot)
    assert mass == pytest.approx(0.35, abs=0.01)
    assert config.robot.payload_kg == pytest.approx(mass)


def law_torques(name, friction):
    model = FiveBar(TABLE1, friction)
    # the predictor off: with it the feed-forward is taken at the predicted speeds (docs/model.md)
    config = with_overrides(CONTROLLERS, name, {"delay_compensation": "false"})
    law = build_controller(name, model, config, 1e-3)
    state = JointState(1.75, 1.39, 0.8, -1.1)
    state.links = kinematics.link_state(model.geometry, state.th2, state.th5, model.assembly)
    ref = JointReference(1.74, 1.40, 0.7, -1.0, 2.0, 1.0)
    out = law.update(state, ref, ControlOutput())
    return out.tau2, out.tau5


@pytest.mark.parametrize("name", ["ctc", "smc", "fsmc"])
def test_friction_feed_forward_off_is_todays_law_and_on_adds_the_friction(name):
    today = law_torques(name, None)
    assert law_torques(name, MotorFriction()) == today            # all zero: exactly the law without it
    f = MotorFriction(viscous_nms=(0.01, 0.02), coulomb_nm=(0.05, 0.09))
    with_friction = law_torques(name, f)
    expected = (0.01 * 0.8 + 0.05 * math.tanh(0.8 / 0.01), 0.02 * -1.1 + 0.09 * math.tanh(-1.1 / 0.01))
    assert np.subtract(with_friction, today) == pytest.approx(expected, abs=1e-12)


def test_excite_path_stays_inside_the_workspace_and_is_well_conditioned():
    scenario = load_scenario("excite")
    robot = FiveBar(TABLE1)
    check_workspace(robot, Path(scenario.path), 0.35, scenario.duration_s)
    result = ident.fit([exact_run(TABLE1, PlantConfig())], robot)
    assert result.condition < 10.0


def plant_robot(plant: PlantConfig) -> RobotConfig:
    return dataclasses.replace(ROBOT_CONFIG, robot=TABLE1.scaled(plant.mass_scale, plant.inertia_scale,
                                                                 payload_kg=plant.payload_kg),
                               friction=MotorFriction(viscous_nms=(plant.viscous_nms,) * 2,
                                                      coulomb_nm=(plant.coulomb_nm,) * 2))


@pytest.mark.parametrize("controller", ["ctc", "fsmc"])
def test_closed_loop_rerun_predicts_the_logged_rms_error(tmp_path, controller):
    log_path, _ = simulated_log(tmp_path, "fig5-circle", PLANT, 3.0, controller)
    log = load_log([log_path])
    logged = logged_closed_loop_metrics(log).converged_rms_mm
    predicted = closed_loop(log, run_config(log), plant_robot(PLANT)).metrics.converged_rms_mm
    assert predicted == pytest.approx(logged, rel=0.2)


def test_replay_closed_loop_cli_on_an_identified_plant(tmp_path, capsys):
    log, _ = simulated_log(tmp_path, "excite", PLANT, 10.0)
    assert cli.main(["replay", str(log), "--closed-loop", "--controller", "ctc", "--controller", "smc"]) == 0
    text = capsys.readouterr().out
    assert "closed-loop what-if" in text and "ctc (sim)" in text and "smc (sim)" in text
    rows = {line.split("  ")[0]: line.split() for line in text.splitlines() if line.startswith("converged RMS")}
    cells = rows["converged RMS error (mm)"]
    logged, ctc = float(cells[-3]), float(cells[-2])
    assert ctc == pytest.approx(logged, rel=0.2)
