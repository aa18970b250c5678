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
    # The torques in run.data are after the limit (the clamp has its own test below); what the law
    # asked for shows in `saturated`, set whenever its unclamped torque was beyond the limit.
    asked_beyond = run.data["t"][run.data["saturated"] != 0]
    if controller == "ctc" and start != "fig4":   # 13 cm off the path: the first ~90 ms at the limit
        assert 0 < len(asked_beyond) <= 100 and asked_beyond.max() < 0.1
    else:
        assert len(asked_beyond) == 0


class FixedLaw:
    """A test-only control law: returns the torques it is given; records what it was told was applied."""
    name = "fixed"

    def __init__(self, tau2=0.0, tau5=0.0):
        self.tau2, self.tau5, self.calls, self.applied = tau2, tau5, 0, []

    def reset(self):
        pass

    def update(self, state, ref, out):
        self.calls += 1
        out.tau2, out.tau5 = self.tau2, self.tau5
        return out

    def torque_applied(self, tau2, tau5):
        self.applied.append((tau2, tau5))


class SpoiledReference:
    """A real joint trajectory with one reference value replaced."""

    def __init__(self, field, value):
        self.inner = JointTrajectory(ROBOT, Path(PathConfig(kind="circle")))
        self.field, self.value = field, value

    def reference(self, t, out):
        self.inner.reference(t, out)
        setattr(out, self.field, self.value)
        return out


def _step(law, trajectory=None, limit=3.8):
    from fivebar_rt.cycle import ControlStep
    return ControlStep(ROBOT, law, trajectory or JointTrajectory(ROBOT, Path(PathConfig(kind="circle"))), 0.001,
                       CONTROLLERS.estimator.velocity_bandwidth_hz, limit)


TH2, TH5 = ROBOT.inverse_kinematics(0.155, 0.32)


@pytest.mark.parametrize("asked, sent, bits", [
    ((1.0, -2.0), (1.0, -2.0), 0),
    ((3.8, -3.8), (3.8, -3.8), 0),
    ((3.81, 0.0), (3.8, 0.0), 1),
    ((0.0, -10.0), (0.0, -3.8), 2),
    ((1e300, -1e300), (3.8, -3.8), 3),
])
def test_the_torque_limit_clamps_each_axis_and_says_which(asked, sent, bits):
    from fivebar_rt.cycle import SATURATED_2, SATURATED_5
    law = FixedLaw(*asked)
    step = _step(law)
    out = step.compute(0.0, TH2, TH5)
    assert (out.tau2, out.tau5) == sent and law.applied == [sent]
    assert step.saturated == bits == (SATURATED_2 if bits & 1 else 0) | (SATURATED_5 if bits & 2 else 0)
    assert step.finite


@pytest.mark.parametrize("asked", [(math.nan, 0.5), (0.5, math.inf), (-math.inf, 1.0), (9.0, math.nan)])
def test_a_nan_or_infinite_torque_is_never_clamped_into_a_torque(asked):
    """Before: NaN became -3.8 N·m (every comparison with NaN is False) and inf the limit."""
    law = FixedLaw(*asked)
    step = _step(law)
    out = step.compute(0.0, TH2, TH5)
    assert not step.finite and step.saturated == 0
    assert not (math.isfinite(out.tau2) and math.isfinite(out.tau5))
    assert law.applied == []                 # a law with memory is not told a torque was applied
    law.tau2, law.tau5 = 0.5, 0.5            # the next finite cycle is a normal one again
    out = step.compute(0.001, TH2, TH5)
    assert step.finite and (out.tau2, out.tau5) == (0.5, 0.5)


@pytest.mark.parametrize("th2, th5, field, value", [
    (math.nan, TH5, None, None), (TH2, math.inf, None, None),
    (TH2, TH5, "th2", math.nan), (TH2, TH5, "w5", math.inf), (TH2, TH5, "a2", -math.inf),
    (TH2, TH5, "x", math.nan), (TH2, TH5, "payload5", math.nan),
])
def test_a_nan_angle_or_reference_reaches_neither_the_filters_nor_the_law(th2, th5, field, value):
    law = FixedLaw(1.0, 1.0)
    step = _step(law, SpoiledReference(field, value) if field else None)
    out = step.compute(0.0, th2, th5)
    assert not step.finite and law.calls == 0 and law.applied == []
    assert math.isnan(out.tau2) and math.isnan(out.tau5)
    assert math.isfinite(step.observer2.update(TH2)) and math.isfinite(step.observer5.update(TH5))   # no NaN kept


def test_simulate_stops_on_a_non_finite_torque(monkeypatch):
    """The offline loop has no guard: it ends where the daemon's would, instead of integrating a NaN."""
    import fivebar_rt.simulate as sim
    from fivebar_rt.simulate import SimulationDiverged
    monkeypatch.setattr(sim, "build_controller", lambda *a, **k: FixedLaw(math.nan, 0.0))
    with pytest.raises(SimulationDiverged, match=r"NaN or infinite angle, reference or torque at t = 0\.000 s"):
        simulate(ROBOT_CONFIG, CONTROLLERS, named_scenario("fig5-circle"), "ctc")


def _signals(t0=0.0):
    """Hand-made run, 1 ms over [t0, t0 + 2] s, every figure known in closed form:
    error 2 mm until 0.3 s, 0.5 mm after, one 1.2 mm excursion at 0.6 s and one 0.9 mm at 1.5 s (inside
    the converged window, the second half); T2 3 N·m at 0.1 s, then 0 / 0.1 N·m alternating each cycle
    from 1.0 s; T5 0.2·sin(2π·2·(t − t0)); 250 cycles saturated."""
    k = np.arange(2001)
    t = t0 + k * 1e-3
    err = np.where(k < 300, 2e-3, 0.5e-3)
    err[600], err[1500] = 1.2e-3, 0.9e-3
    tau2 = np.zeros_like(t)
    tau2[100] = 3.0
    tau2[1000:] = 0.1 * (k[1000:] % 2)
    tau5 = 0.2 * np.sin(2 * np.pi * 2 * k * 1e-3)
    # the error split 3-4-5 between x and y, around a moving reference
    x_ref, y_ref = 0.15 + 0.01 * np.sin(t), 0.37 + 0.0 * t
    saturated = (k % 8 == 0).astype(np.int64)                      # 251 of 2001 ...
    saturated[2000] = 0                                            # ... 250
    return {"t": t, "x": x_ref + 0.6 * err, "y": y_ref - 0.8 * err, "x_ref": x_ref, "y_ref": y_ref,
            "tau2": tau2, "tau5": tau5, "saturated": saturated}


@pytest.mark.parametrize("t0", [0.0, 10.0])
def test_tracking_metrics_of_hand_computed_signals(t0):
    """`tracking_metrics` gates every convergence figure of the paper benchmark; here each figure
    against its value worked out by hand (the window t ≥ t0 + 1 holds 1001 samples)."""
    m = tracking_metrics(_signals(t0))
    assert m.converged_from_s == pytest.approx(t0 + 1.0)
    assert m.converged_rms_mm == pytest.approx(math.sqrt((1000 * 0.5 ** 2 + 0.9 ** 2) / 1001), rel=1e-9)
    assert m.converged_max_mm == pytest.approx(0.9, rel=1e-9)
    assert m.time_to_1mm_s == pytest.approx(0.601, abs=1e-9)        # after the last excursion, not the first entry
    assert m.peak_torque_nm == 3.0
    # T2: 1000 steps of 0.1 N·m; T5 over two full periods: 0.2 + 3 × 0.4 + 0.2 = 1.6 N·m; over 1.0 s.
    assert m.chattering_nm_per_s == pytest.approx(100.0 + 1.6, rel=1e-9)
    assert m.saturated_pct == pytest.approx(100 * 250 / 2001, rel=1e-12)


def test_tracking_metrics_settling_time_edges():
    data = _signals()
    data["x"], data["y"] = data["x_ref"] + 0.3e-3, data["y_ref"]   # within 1 mm from the first sample
    assert tracking_metrics(data).time_to_1mm_s == 0.0
    late = _signals(10.0)                                          # the same run, its clock started at 10 s
    late["x"], late["y"] = late["x_ref"] + 0.3e-3, late["y_ref"]
    assert tracking_metrics(late).time_to_1mm_s == 0.0             # a duration, as when it settles later (0.601)
    data["x"][-1] = data["x_ref"][-1] + 1.5e-3                     # out at the very end: never settled
    assert tracking_metrics(data).time_to_1mm_s == math.inf
    window = tracking_metrics(_signals(), converged_from_s=1.5)    # an explicit window: [1.5, 2] s, 501 samples
    assert window.converged_rms_mm == pytest.approx(math.sqrt((500 * 0.5 ** 2 + 0.9 ** 2) / 501), rel=1e-9)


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
             "approach_speed_radps": "0", "model_adaptation_per_s": "0", "delay_compensation": "false",
             "hold_feedforward": "false"}   # the options beyond the paper, all off
# the payload estimate as shipped until the base-parameter estimate replaced it (each law's gain then)
PAYLOAD_ON = {"smc": {"payload_adaptation": "50", "model_adaptation_per_s": "0"},
              "fsmc": {"payload_adaptation": "150", "model_adaptation_per_s": "0"}}


def _payload_on(controller):
    return with_overrides(CONTROLLERS, controller, PAYLOAD_ON[controller])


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
    m, estimates = _payload_estimates("fig4-lemniscate-2x-payload", controller, _payload_on(controller))
    assert np.mean(estimates[-1000:]) == pytest.approx(0.5, rel=0.1)
    assert m.converged_rms_mm < 0.1
    paper, _ = _payload_estimates("fig4-lemniscate-2x-payload", controller, _paper(controller))
    assert paper.converged_rms_mm > 5 * m.converged_rms_mm


def test_payload_cases_within_1mm_and_the_approach_within_0_6s():
    m, _ = _payload_estimates("fig6-lemniscate-2x-dt5-mismatch-payload")
    assert m.converged_rms_mm < 0.5 and m.time_to_1mm_s <= 0.6
    m, _ = _payload_estimates("fig6-line-payload")
    assert m.time_to_1mm_s <= 0.6


@pytest.mark.parametrize("estimate", ["payload", "base parameters"])
def test_estimates_freeze_while_reaching_and_while_the_torque_is_clipped(estimate):
    state, ref = _state_and_ref()
    # learning on slope·s (model_residual_hz 0): the residual would see this test's jumps of s as transients
    config = _payload_on("fsmc") if estimate == "payload" else with_overrides(
        CONTROLLERS, "fsmc", {"delay_compensation": "false", "model_learn_error_rad": "1", "model_residual_hz": "0",
                              "start_wait": "false"})   # (learning from the first cycle after reset)
    law = build_controller("fsmc", ROBOT, config, 0.001)

    def learned():
        return law.payload if estimate == "payload" else abs(law.estimate.beta[4] - law.estimate.nominal[4])
    ref.payload2 = -5.0                 # a large regressor (N·m/kg), of the sign that raises the estimate
    w2, state.w2 = state.w2, ref.w2 + 5.0   # s far outside the boundary layer (S = 2.5 rad/s)
    law.update(state, ref, ControlOutput())
    assert learned() == 0.0 and law.coulomb2 == 0.0
    state.w2 = w2                           # inside it: the estimate moves
    out = law.update(state, ref, ControlOutput())
    law.torque_applied(out.tau2, out.tau5)
    moved = learned()
    assert moved > 0.0
    out = law.update(state, ref, ControlOutput())
    law.torque_applied(3.8 if out.tau2 > 0 else -3.8, out.tau5)   # clipped by the limit
    before = learned()
    law.update(state, ref, ControlOutput())
    assert learned() == before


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
