"""Control laws, estimator, trajectories, plant and scenarios, with numbers."""
import math
import subprocess
import sys

import numpy as np
import pytest

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.base import ControlOutput, JointReference, JointState
from fivebar_rt.control.build import build_controller, load_controllers, with_overrides
from fivebar_rt.control.estimator import VelocityObserver
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.replay import tracking_metrics
from fivebar_rt.scenario import load_scenario, named_scenario, scenario_names
from fivebar_rt.sim.plant import Plant, PlantConfig
from fivebar_rt.simulate import simulate
from fivebar_rt.trajectory import JointTrajectory, Path, PathConfig, TrajectoryError, check_workspace

ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
CONTROLLERS = load_controllers(CONFIG_DIR / "controllers.yaml")
ROBOT = FiveBar(ROBOT_CONFIG.robot)


@pytest.mark.parametrize("controller", ["ctc", "smc", "fsmc"])
@pytest.mark.parametrize("start", ["fig4", "fig5", "fig6"])
def test_each_law_converges_on_the_nominal_plant_from_each_paper_start(controller, start):
    run = simulate(ROBOT_CONFIG, CONTROLLERS, named_scenario(f"{start}-circle"), controller)
    m = tracking_metrics(run.data)
    assert m.time_to_1mm_s < 1.0
    assert m.converged_rms_mm < 0.05
    assert m.peak_torque_nm <= ROBOT_CONFIG.motors.torque_limit_nm


def test_fsmc_meets_the_mismatched_plant_target():
    run = simulate(ROBOT_CONFIG, CONTROLLERS, named_scenario("fig5-circle-mismatch"), "fsmc")
    m = tracking_metrics(run.data)
    assert m.converged_rms_mm <= 0.2
    assert m.time_to_1mm_s <= 0.6


def _state_and_ref():
    th2, th5 = ROBOT.inverse_kinematics(0.16, 0.37)
    state = JointState(th2 + 0.01, th5 - 0.02, 0.3, -0.1)
    state.links = ROBOT.link_state(state.th2, state.th5)
    return state, JointReference(th2, th5, 0.2, 0.1, 1.0, -2.0)


def test_ctc_makes_the_model_follow_the_prescribed_error_dynamics():
    """With the nominal model, CTC's torque gives ë = −2λė − λ²e exactly."""
    state, ref = _state_and_ref()
    lam = CONTROLLERS.ctc.lambda_per_s
    out = build_controller("ctc", ROBOT, CONTROLLERS, 0.001).update(state, ref, ControlOutput())
    a2, a5 = ROBOT.forward_dynamics(state.th2, state.th5, state.w2, state.w5, out.tau2, out.tau5)
    for a, ar, e, ed in ((a2, ref.a2, state.th2 - ref.th2, state.w2 - ref.w2),
                         (a5, ref.a5, state.th5 - ref.th5, state.w5 - ref.w5)):
        assert a - ar == pytest.approx(-2 * lam * ed - lam * lam * e, rel=1e-9)


PAPER_LAW = {"disturbance_observer_hz": "0", "payload_adaptation": "0", "friction_adaptation": "0",
             "approach_speed_radps": "0"}   # the options beyond the paper, all off


def _paper(controller):
    return with_overrides(CONTROLLERS, controller, PAPER_LAW)


@pytest.mark.parametrize("controller", ["smc", "fsmc"])
def test_sliding_laws_equivalent_part_holds_s_constant(controller):
    """T̂ alone gives ṡ = ë + λė = 0 on the model; the switching term is reported separately."""
    state, ref = _state_and_ref()
    law = build_controller(controller, ROBOT, _paper(controller), 0.001)
    out = law.update(state, ref, ControlOutput())
    lam = getattr(CONTROLLERS, controller).lambda_per_s
    assert out.s2 == pytest.approx((state.w2 - ref.w2) + lam * (state.th2 - ref.th2))
    a2, a5 = ROBOT.forward_dynamics(state.th2, state.th5, state.w2, state.w5, out.tau_hat2, out.tau_hat5)
    assert (a2 - ref.a2) + lam * (state.w2 - ref.w2) == pytest.approx(0, abs=1e-9)
    assert (a5 - ref.a5) + lam * (state.w5 - ref.w5) == pytest.approx(0, abs=1e-9)
    assert out.tau2 == pytest.approx(out.tau_hat2 + out.switch2)
    assert out.switch2 < 0 < out.s2 or out.switch2 > 0 > out.s2  # pushes s towards zero


def test_smc_switching_term_is_minus_k_tanh():
    state, ref = _state_and_ref()
    out = build_controller("smc", ROBOT, CONTROLLERS, 0.001).update(state, ref, ControlOutput())
    g = CONTROLLERS.smc
    assert out.switch5 == pytest.approx(-g.k_nm * math.tanh(out.s5 / g.phi_radps))


@pytest.mark.parametrize("controller", ["smc", "fsmc"])
def test_approach_surface_is_the_papers_near_the_path_and_bounds_the_speed_far_off(controller):
    config = with_overrides(_paper(controller), controller, {"approach_speed_radps": "2"})
    lam, v = getattr(config, controller).lambda_per_s, 2.0
    state, ref = _state_and_ref()
    th5 = state.th5
    for offset, paper_like in ((1e-4, True), (0.2, False)):
        state.th2, state.th5 = ref.th2 + offset, th5
        state.links = ROBOT.link_state(state.th2, state.th5)
        out = build_controller(controller, ROBOT, config, 0.001).update(state, ref, ControlOutput())
        e2, ed2 = state.th2 - ref.th2, state.w2 - ref.w2
        assert out.s2 == pytest.approx(ed2 + v * math.tanh(lam * e2 / v))
        if paper_like:
            assert out.s2 == pytest.approx(ed2 + lam * e2, rel=1e-5)
        else:
            assert abs(out.s2 - ed2) <= v          # on s = 0 the error closes at speed ≤ v
        # T̂ still holds s constant on the model: ë + λ·(1 − tanh²)·ė = 0.
        a2, _ = ROBOT.forward_dynamics(state.th2, state.th5, state.w2, state.w5, out.tau_hat2, out.tau_hat5)
        slope = lam * (1 - math.tanh(lam * e2 / v) ** 2)
        assert (a2 - ref.a2) + slope * ed2 == pytest.approx(0, abs=1e-9)


def _payload_estimates(scenario, controller="fsmc", config=CONTROLLERS):
    estimates = []
    run = simulate(ROBOT_CONFIG, config, named_scenario(scenario), controller,
                   on_cycle=lambda k, step: estimates.append(step.controller.payload))
    return tracking_metrics(run.data), np.array(estimates)


@pytest.mark.parametrize("controller", ["smc", "fsmc"])
def test_payload_estimate_converges_to_the_unmodelled_payload(controller):
    """On the nominal plant with the 0.5 kg tool payload the model does not know."""
    assert getattr(CONTROLLERS, controller).payload_adaptation > 0
    m, estimates = _payload_estimates("fig4-lemniscate-2x-payload", controller)
    assert np.mean(estimates[-1000:]) == pytest.approx(0.5, rel=0.1)
    assert m.converged_rms_mm < 0.1
    paper, _ = _payload_estimates("fig4-lemniscate-2x-payload", controller, _paper(controller))
    assert paper.converged_rms_mm > 5 * m.converged_rms_mm


def test_payload_cases_within_1mm_and_the_approach_within_0_6s():
    m, _ = _payload_estimates("fig6-lemniscate-2x-dt5-mismatch-payload")
    assert m.converged_rms_mm < 0.5 and m.time_to_1mm_s <= 0.6
    m, _ = _payload_estimates("fig6-line-payload")
    assert m.time_to_1mm_s <= 0.6


def test_estimates_freeze_while_reaching_and_while_the_torque_is_clipped():
    state, ref = _state_and_ref()
    law = build_controller("fsmc", ROBOT, CONTROLLERS, 0.001)
    ref.payload2 = -5.0                 # a large regressor (N·m/kg), of the sign that raises the estimate
    w2, state.w2 = state.w2, ref.w2 + 5.0   # s far outside the boundary layer (S = 2.5 rad/s)
    law.update(state, ref, ControlOutput())
    assert law.payload == 0.0 and law.coulomb2 == 0.0
    state.w2 = w2                           # inside it: the estimate moves
    out = law.update(state, ref, ControlOutput())
    law.torque_applied(out.tau2, out.tau5)
    moved = law.payload
    assert moved > 0.0
    out = law.update(state, ref, ControlOutput())
    law.torque_applied(3.8 if out.tau2 > 0 else -3.8, out.tau5)   # clipped by the limit
    before = law.payload
    law.update(state, ref, ControlOutput())
    assert law.payload == before


def test_observer_tracks_a_ramp_without_lag_and_smooths_quantisation():
    dt, speed, counts = 0.001, 2.5, 131072
    obs = VelocityObserver(dt, 40.0)
    estimates = []
    for k in range(2000):
        angle = round(speed * k * dt * counts / (2 * math.pi)) * 2 * math.pi / counts
        estimates.append(obs.update(angle))
    tail = np.array(estimates[1000:])
    raw_step = 2 * math.pi / counts / dt  # one count per cycle of a raw difference: 0.048 rad/s
    assert abs(tail.mean() - speed) < 1e-4
    assert tail.std() < 0.1 * raw_step


def test_observer_with_acceleration_feedforward_has_no_lag_on_a_parabola():
    dt, accel = 0.001, 3.0
    with_ff, without = VelocityObserver(dt, 40.0), VelocityObserver(dt, 40.0)
    for k in range(1500):
        angle = 0.5 * accel * (k * dt) ** 2
        w_ff, w_plain = with_ff.update(angle, accel), without.update(angle)
    true = accel * 1499 * dt
    assert abs(w_ff - true) < 1e-6
    assert abs(w_plain - true) > 1e-3  # the plain observer lags: the feedforward matters


@pytest.mark.parametrize("kind", ["circle", "line", "lemniscate", "point-to-point"])
def test_joint_references_have_consistent_analytic_derivatives(kind):
    path = Path(PathConfig(kind=kind, ramp_s=0.4 if kind != "point-to-point" else 0.0, period_s=1.5))
    traj = JointTrajectory(ROBOT, path)
    ts = np.arange(0.0, 1.4, 1e-4)
    ref = JointReference()
    q = np.array([[r.th2, r.th5, r.w2, r.w5, r.a2, r.a5] for r in (traj.reference(t, ref) for t in ts)])
    # Compare the analytic derivatives with numerical ones, away from the ends.
    assert np.abs(np.gradient(q[:, 0], ts) - q[:, 2])[5:-5].max() < 1e-5
    assert np.abs(np.gradient(q[:, 3], ts) - q[:, 5])[5:-5].max() < 2e-3 * max(1.0, np.abs(q[:, 5]).max())
    if kind != "point-to-point":
        assert q[0, 2] == 0.0 and q[0, 3] == 0.0  # the ramp starts from rest


@pytest.mark.parametrize("kind", ["circle", "lemniscate", "point-to-point"])
def test_reference_payload_regressor_is_the_torque_a_point_mass_at_the_end_effector_needs(kind):
    """m·(payload2, payload5) is what a model with an m kg end-effector payload adds on the reference motion."""
    import dataclasses
    heavy = FiveBar(dataclasses.replace(ROBOT.params, payload_kg=0.5))
    traj = JointTrajectory(ROBOT, Path(PathConfig(kind=kind, ramp_s=0.3 if kind != "point-to-point" else 0.0,
                                                  period_s=1.2)))
    ref = JointReference()
    for t in (0.05, 0.2, 0.45, 0.9):
        traj.reference(t, ref)
        torques = []
        for robot in (heavy, ROBOT):
            m11, m12, m22, h2, h5 = robot.mass_and_bias(ref.th2, ref.th5, ref.w2, ref.w5)
            torques.append((m11 * ref.a2 + m12 * ref.a5 + h2, m12 * ref.a2 + m22 * ref.a5 + h5))
        added = (torques[0][0] - torques[1][0], torques[0][1] - torques[1][1])
        assert added == pytest.approx((0.5 * ref.payload2, 0.5 * ref.payload5), rel=1e-9, abs=1e-12)
        assert max(map(abs, added)) > 1e-3      # the path really accelerates here


def test_min_jerk_ends_at_rest_on_target():
    path = Path(PathConfig(kind="point-to-point", start_m=(0.1, 0.35), end_m=(0.2, 0.4), period_s=0.8))
    x, y, vx, vy, ax, ay = path.sample(0.8)
    assert (x, y, vx, vy, ax, ay) == pytest.approx((0.2, 0.4, 0, 0, 0, 0), abs=1e-12)
    assert path.sample(0.4)[:2] == pytest.approx((0.15, 0.375))


def test_path_leaving_the_workspace_is_refused_with_time_and_point():
    path = Path(PathConfig(kind="line", start_m=(0.155, 0.37), end_m=(0.155, 0.20), period_s=2.0))
    with pytest.raises(TrajectoryError) as err:
        check_workspace(ROBOT, path, 0.3, 2.0)
    message = str(err.value)
    assert message.startswith("path leaves the workspace at t = ")
    t = float(message.split("t = ")[1].split(" s")[0])
    x, y = path.sample(t)[:2]
    assert f"({x:.4f}, {y:.4f}) m" in message
    assert 0.2 < t < 1.0


def _plant(**changes):
    th2, th5 = ROBOT.inverse_kinematics(0.155, 0.37)
    return Plant(ROBOT, PlantConfig(**changes), 0.001, 3.82, 131072, th2, th5)


def test_plant_saturates_and_quantises():
    plant = _plant()
    plant.step(10.0, -10.0)
    assert (plant.tau2, plant.tau5) == (3.82, -3.82)
    counts = np.array(plant.encoder_angles()) * 131072 / (2 * math.pi)
    assert np.abs(counts - np.round(counts)).max() < 1e-6


def test_friction_dissipates_and_mismatch_changes_the_response():
    free, rubbing = _plant(), _plant(viscous_nms=0.01, coulomb_nm=0.05)
    for p in (free, rubbing):
        p.w2 = 2.0
        for _ in range(200):
            p.step(0.0, 0.0)
    energy = [ROBOT.kinetic_energy(p.th2, p.th5, p.w2, p.w5) for p in (free, rubbing)]
    assert energy[1] < 0.8 * energy[0]
    light, heavy = _plant(), _plant(mass_scale=1.2, inertia_scale=1.2)
    for p in (light, heavy):
        for _ in range(100):
            p.step(0.5, 0.0)
    assert heavy.w2 < 0.9 * light.w2


def test_scenario_names_compose():
    names = scenario_names()
    assert len(names) == 3 * 3 * 2 * 3 * 2 * 2
    s = named_scenario("fig6-lemniscate-2x-dt5-mismatch-payload")
    assert (s.path.kind, s.path.speed, s.dt_s, s.plant.mass_scale, s.plant.payload_kg) == ("lemniscate", 2.0, 0.005, 1.2, 0.5)
    assert named_scenario("fig5-circle").start.offset_m == pytest.approx((-0.13, 0.0))
    assert math.hypot(*named_scenario("fig5-line").start.offset_m) == pytest.approx(0.13, abs=1e-4)
    assert named_scenario("fig4-line").start.at_rest is False


@pytest.mark.parametrize("name", ["fig7-circle", "fig5-square", "fig5-circle-mismatch-2x", "fig5-circle-dt2-dt5"])
def test_bad_scenario_names_are_refused(name):
    with pytest.raises(ConfigError):
        named_scenario(name)


def test_scenario_from_yaml_file(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("name: mine\npath: {kind: circle, radius_m: 0.03}\ndt_s: 0.002\nduration_s: 1.0\n")
    s = load_scenario(str(f))
    assert (s.name, s.path.radius_m, s.dt_s) == ("mine", 0.03, 0.002)
    f.write_text("name: mine\npath: {kind: circle, radius_m: -1}\n")
    with pytest.raises(ConfigError, match=r"path.radius_m: expected a positive radius"):
        load_scenario(str(f))


def test_gain_override_is_checked():
    assert with_overrides(CONTROLLERS, "smc", {"k_nm": "3.5"}).smc.k_nm == 3.5
    with pytest.raises(ConfigError, match="smc.k_nm: expected a positive switching gain"):
        with_overrides(CONTROLLERS, "smc", {"k_nm": "-1"})
    with pytest.raises(ConfigError, match="unknown gain"):
        with_overrides(CONTROLLERS, "smc", {"kp": "1"})


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *args], capture_output=True, text=True, timeout=120)


def test_simulate_cli_prints_the_metrics_table_and_plots(tmp_path):
    result = _cli("simulate", "--controller", "smc", "--scenario", "fig4-line", "--plot", str(tmp_path / "p.png"))
    assert result.returncode == 0, result.stderr
    rms_line = next(line for line in result.stdout.splitlines() if line.startswith("converged RMS error"))
    assert float(rms_line.split()[-1]) < 0.05
    assert (tmp_path / "p.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, expected", [
    (("simulate", "--scenario", "fig9-circle"), "unknown scenario 'fig9-circle'"),
    (("check-config", "/nonexistent.yaml"), "/nonexistent.yaml: cannot read file"),
    (("simulate", "--controller", "pid"), "invalid choice: 'pid'"),
])
def test_cli_user_errors_are_one_line_without_traceback(args, expected):
    result = _cli(*args)
    assert result.returncode == 2
    assert expected in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_check_config_reports_a_bad_key(tmp_path):
    bad = tmp_path / "controllers.yaml"
    bad.write_text((CONFIG_DIR / "controllers.yaml").read_text().replace("k_nm: 3.8", "k_nm: fast"))
    result = _cli("check-config", str(CONFIG_DIR / "robot.yaml"), str(bad))
    assert result.returncode == 2
    assert result.stdout.startswith(f"{CONFIG_DIR / 'robot.yaml'}: ok")
    assert result.stderr.strip() == f"fivebar-rt: error: {bad}: smc.k_nm: expected a number, got 'fast'"


def test_disturbance_observer_removes_most_of_the_unmodelled_payload_error():
    scenario = named_scenario("fig4-circle-2x-payload")
    observer = with_overrides(_paper("fsmc"), "fsmc", {"disturbance_observer_hz": "4"})
    with_dob = tracking_metrics(simulate(ROBOT_CONFIG, observer, scenario, "fsmc").data)
    paper_law = tracking_metrics(simulate(ROBOT_CONFIG, _paper("fsmc"), scenario, "fsmc").data)
    assert with_dob.converged_rms_mm < 0.5 * paper_law.converged_rms_mm
    assert with_dob.converged_rms_mm < 1.0


def test_sampled_trajectory_matches_the_live_one_across_periods():
    from fivebar_rt.trajectory import SampledTrajectory, joint_trajectory
    path = Path(PathConfig(kind="lemniscate", center_m=(0.155, 0.37), period_s=1.5, speed=2.0, ramp_s=0.5))
    sampled = joint_trajectory(ROBOT, path, 0.001)
    assert isinstance(sampled, SampledTrajectory) and sampled.period_cycles == 750 and sampled.ramp_cycles == 500
    live = JointTrajectory(ROBOT, path)
    a, b = JointReference(), JointReference()
    for k in (0, 1, 499, 500, 1249, 1250, 1251, 4321, 100_003):
        sampled.reference(k * 0.001, a)
        live.reference(k * 0.001, b)
        assert [getattr(a, n) for n in JointReference.__slots__] == pytest.approx(
            [getattr(b, n) for n in JointReference.__slots__], rel=1e-9, abs=1e-9)
    sampled.reference(0.0123456, a)          # off the grid: computed live, exactly
    live.reference(0.0123456, b)
    assert a.th2 == b.th2 and a.a5 == b.a5
    odd = Path(PathConfig(kind="circle", period_s=2.0005))
    assert isinstance(joint_trajectory(ROBOT, odd, 0.001), JointTrajectory)
