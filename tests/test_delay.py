"""Issue 12 §1 and §6: the one-step predictor (`delay_compensation`) and the loop rates the gains hold.

The torque computed from the sample of SYNC k acts from SYNC k+1 (the simulator and the simulated
drives both hold it back a period). With `delay_compensation` a law controls the state one period
on; off, it is the paper's law bit for bit.
"""
import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from support import REPEATED_CASE, STALLED_CASE, code_as_of, daemon_config_copy, torque_digest, torque_digests

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.base import ControlOutput, JointReference, JointState
from fivebar_rt.control.build import CONTROLLER_NAMES, build_controller, load_controllers
from fivebar_rt.control.predict import HoldAcceleration, HoldModel, ahead
from fivebar_rt.cycle import ControlStep
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.replay import tracking_metrics
from fivebar_rt.scenario import load_scenario, named_scenario, with_changes
from fivebar_rt.simulate import simulate
from fivebar_rt.trajectory import Path as TaskPath
from fivebar_rt.trajectory import joint_trajectory

REPO = CONFIG_DIR.parent
CLI = [sys.executable, "-m", "fivebar_rt.cli"]
BEFORE = "922cbc4"   # main before the predictor
ROBOT = load_robot_config(CONFIG_DIR / "robot.yaml")
SHIPPED = load_controllers(CONFIG_DIR / "controllers.yaml")


def predictor(controllers, on: bool, **changes):
    return dataclasses.replace(controllers, **{
        n: dataclasses.replace(getattr(controllers, n), delay_compensation=on, **changes.get(n, {}))
        for n in CONTROLLER_NAMES})


# The same cases, run by this tree with the predictor off and by the code before it (a subprocess on
# `git archive BEFORE`), both on the old tree's gains.
CASES = [("fig5-circle", "ctc", {}), ("fig5-circle", "smc", {}), ("fig5-circle", "fsmc", {}),
         ("fig6-lemniscate-2x-dt5-mismatch-payload", "smc", {}),
         ("fig6-lemniscate-2x-dt5-mismatch-payload", "fsmc", {"disturbance_observer_hz": 20.0}),
         ("fig4-line-dt2-mismatch", "ctc", {})]
CASES = [(name, law, {"delay_compensation": False, **changes}) for name, law, changes in CASES]


def digests(source: Path, config: Path, cwd: Path) -> list[str]:
    return torque_digests(source, config, CASES, cwd)


def test_off_gives_the_torques_of_the_code_before_the_predictor_bit_for_bit(tmp_path):
    before = code_as_of(BEFORE, tmp_path, "the code before the predictor")
    old, new = digests(before, before / "config", tmp_path), digests(REPO, before / "config", tmp_path)
    assert len(old) == len(CASES) and old == new
    # ... and the predictor does change them: the comparison can fail
    on = predictor(SHIPPED, True)
    run = simulate(ROBOT, on, with_changes(named_scenario("fig5-circle"), duration_s=1.5), "fsmc", compiled=False)
    assert torque_digest(run.data) != new[2]


def test_prediction_is_where_the_model_takes_the_robot_in_one_period():
    """Against an adaptive Runge–Kutta integration (scipy) of the model under the torque in flight:
    a constant acceleration over the period leaves errors of order dt³ in the angle and dt² in the speed."""
    robot = FiveBar(ROBOT.robot)
    th2, th5 = robot.inverse_kinematics(0.17, 0.36)
    w2, w5, t2, t5 = 1.3, -0.8, 0.6, -0.4
    state = JointState(th2, th5, w2, w5, robot.link_state(th2, th5))

    def f(_t, y):
        return [y[2], y[3], *robot.forward_dynamics(y[0], y[1], y[2], y[3], t2, t5)]

    errors = {}
    for dt in (0.001, 0.01):
        true = solve_ivp(f, (0.0, dt), [th2, th5, w2, w5], rtol=1e-12, atol=1e-14).y[:, -1]
        got = np.array(ahead(dt, state, JointReference(), t2, t5, *robot.mass_and_bias_at(state.links, w2, w5))[:4])
        errors[dt] = np.abs(got[:2] - true[:2]).max(), np.abs(got[2:] - true[2:]).max()
        # the sample itself is a period behind: the prediction is > 500× nearer
        assert np.abs(np.array([th2, th5]) - true[:2]).max() > 500 * errors[dt][0]
    assert errors[0.01][0] / errors[0.001][0] > 500      # ≈ 1000: third order in dt
    assert errors[0.01][1] / errors[0.001][1] > 50       # ≈ 100: second order
    assert errors[0.001][0] < 1e-7 and errors[0.001][1] < 1e-3   # rad, rad/s at 1 ms


def test_the_reference_is_taken_one_period_on():
    robot = FiveBar(ROBOT.robot)
    scenario = named_scenario("fig4-lemniscate-2x")
    dt = 0.01
    trajectory = joint_trajectory(robot, TaskPath(scenario.path), dt)
    now, later = trajectory.reference(1.0, JointReference()), trajectory.reference(1.0 + dt, JointReference())
    state = JointState(0.0, 0.0, 0.0, 0.0, robot.link_state(*robot.inverse_kinematics(0.155, 0.37)))
    got = ahead(dt, state, now, 0.0, 0.0, *robot.mass_and_bias_at(state.links, 0.0, 0.0))[4:]
    want = (later.th2, later.th5, later.w2, later.w5)
    assert max(abs(g - w) for g, w in zip(got[:2], want[:2])) < 5e-5       # rad: ≤ 15 µm at the tool
    assert max(abs(g - w) for g, w in zip(got[2:], want[2:])) < 0.02 * max(abs(now.w2), abs(now.w5))
    assert max(abs(now.th2 - later.th2), abs(now.th5 - later.th5)) > 1e-3  # the step is not trivial


@pytest.mark.parametrize("law", CONTROLLER_NAMES)
def test_at_10_ms_the_predictor_removes_the_limit_cycle(law):
    """The issue's finding: at 10 ms every law limit-cycled at 5–8.5 mm; with the predictor, < 1 mm."""
    scenario = with_changes(named_scenario("fig4-circle-mismatch"), dt_s=0.01)
    off = tracking_metrics(simulate(ROBOT, predictor(SHIPPED, False), scenario, law).data)
    on = tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True), scenario, law).data)
    at_1ms = tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True), named_scenario("fig4-circle-mismatch"), law).data)
    assert off.converged_rms_mm > 2.0, off
    assert on.converged_rms_mm < 1.0, on
    assert on.chattering_nm_per_s < 2.0 * at_1ms.chattering_nm_per_s     # no limit cycle (issue 12's criterion)


def test_hold_feedforward_is_the_mean_reference_acceleration_over_the_period_the_torque_acts():
    """The torque from sample k acts from k+1 to k+2: its feedforward is the reference's mean acceleration
    there, which the trajectory itself gives as (w_d(k+2) − w_d(k+1))/dt."""
    robot = FiveBar(ROBOT.robot)
    dt = 0.01
    path = with_changes(named_scenario("fig4-lemniscate-2x"), dt_s=dt).path
    trajectory = joint_trajectory(robot, TaskPath(path), dt)
    hold = HoldAcceleration()
    worst_hold = worst_instant = 0.0
    for k in range(100, 160):
        ref = [trajectory.reference((k + i) * dt, JointReference()) for i in (0, 1, 2)]
        got = hold.at(ref[0].a2, ref[0].a5)
        if k == 100:
            continue
        want = [(ref[2].w2 - ref[1].w2) / dt, (ref[2].w5 - ref[1].w5) / dt]
        worst_hold = max(worst_hold, abs(got[0] - want[0]), abs(got[1] - want[1]))
        worst_instant = max(worst_instant, abs(ref[0].a2 - want[0]), abs(ref[0].a5 - want[1]))
    assert worst_hold < 0.15 * worst_instant, (worst_hold, worst_instant)   # 0.31 vs 2.6 rad/s²


@pytest.mark.parametrize("law", CONTROLLER_NAMES)
def test_hold_feedforward_off_feeds_the_instants_acceleration_and_on_the_holds(law):
    """The law's T̂ with the option on is the same law fed a + 1.5·Δa: run both on the same two samples."""
    robot = FiveBar(ROBOT.robot)
    th2, th5 = robot.inverse_kinematics(0.16, 0.37)
    state = JointState(th2 + 0.002, th5 - 0.001, 0.3, -0.2, robot.link_state(th2 + 0.002, th5 - 0.001))
    refs = [JointReference(th2, th5, 0.2, 0.1, 1.0, -2.0), JointReference(th2, th5, 0.2, 0.1, 4.0, -1.0)]
    on = build_controller(law, robot, predictor(SHIPPED, False, **{law: {"hold_feedforward": True}}), 0.005)
    off = build_controller(law, robot, predictor(SHIPPED, False, **{law: {"hold_feedforward": False}}), 0.005)
    out_on = [on.update(state, r, ControlOutput()).tau_hat2 for r in refs]
    fed = [refs[0], JointReference(th2, th5, 0.2, 0.1, 4.0 + 1.5 * 3.0, -1.0 + 1.5 * 1.0)]
    out_off = [off.update(state, r, ControlOutput()).tau_hat2 for r in fed]
    assert out_on[0] == pytest.approx(out_off[0], abs=1e-12)     # no last sample yet: the instant's
    assert out_on[1] == pytest.approx(out_off[1], rel=1e-9)
    plain = build_controller(law, robot, predictor(SHIPPED, False, **{law: {"hold_feedforward": False}}), 0.005)
    assert abs([plain.update(state, r, ControlOutput()).tau_hat2 for r in refs][1] - out_on[1]) > 1e-3


def test_hold_feedforward_halves_the_corner_error_at_10_ms():
    """A 5 mm corner at 2.1× and 10 ms (a case of the extended matrix): the instant's acceleration is
    the wrong one for most of the hold."""
    scenario = load_scenario("path=rectangle,x=151mm,y=391mm,size=29mm,aspect=0.85,angle=30deg,corner=5mm,"
                             "turn=cw,start=fig6,dir=195deg,dt=10ms,speed=2.1x,mass=1.4x,inertia=0.85x,"
                             "coulomb=0.15Nm,viscous=0.004Nms")
    base = {"payload_adaptation": 0.0, "model_adaptation_per_s": 10.0}
    off = tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True, fsmc={**base, "hold_feedforward": False}),
                                    scenario, "fsmc").data)
    on = tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True, fsmc={**base, "hold_feedforward": True}),
                                   scenario, "fsmc").data)
    assert on.converged_rms_mm < 0.6 * off.converged_rms_mm, (on, off)


LEMNISCATE_10MS = "path=lemniscate,x=186mm,y=337mm,size=53mm,aspect=1.15,dt=10ms,speed=2.1x"


def test_hold_model_is_the_mean_model_over_the_period_the_torque_acts():
    """Along the 2.1× lemniscate at 10 ms: M and h extrapolated from samples k−1 and k against their mean
    over [k+1, k+2], integrated on a fine grid of the reference itself (the model's own mass_and_bias)."""
    robot = FiveBar(ROBOT.robot)
    dt = 0.01
    trajectory = joint_trajectory(robot, TaskPath(load_scenario(LEMNISCATE_10MS).path), dt)

    def model_at(t):
        r = trajectory.reference(t, JointReference())
        return np.array(robot.mass_and_bias_at(robot.link_state(r.th2, r.th5), r.w2, r.w5))

    hold = HoldModel()
    off_hold, off_sample = [], []
    for k in range(100, 160):
        sampled = model_at(k * dt)
        got = np.array(hold.at(*sampled, True))
        if k == 100:
            assert np.array_equal(got, sampled)   # no last sample yet: the sample's
            continue
        mean = np.mean([model_at((k + 1 + (i + 0.5) / 50) * dt) for i in range(50)], axis=0)
        off_hold.append(got - mean)
        off_sample.append(sampled - mean)
    rms_hold, rms_sample = (np.sqrt(np.mean(np.square(e), axis=0)) for e in (off_hold, off_sample))
    assert np.all(rms_hold < 0.4 * rms_sample), (rms_hold, rms_sample)   # M 0.22×, h 0.34×
    hold.at(*model_at(0.0), True)
    assert hold.at(*model_at(dt), False) == tuple(model_at(dt))   # not valid: the sample's


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_hold_model_on_the_exact_model_cuts_the_10_ms_lemniscate_error(law):
    """The model known exactly (the daemon's nominal plant, no tool, no friction): what is left at 10 ms
    is sampling. Off: 0.85 mm RMS over the second half (FSMC), on: 0.28 (the options that came after it off,
    so this is the hold model's own effect)."""
    scenario = load_scenario(LEMNISCATE_10MS)
    later = {"reference_preview": False, "approach_fit": False, "mass_scaled_switching": False}
    runs = {on: tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True, **{law: {"hold_model": on, **later}}),
                                          scenario, law).data) for on in (False, True)}
    assert runs[True].converged_rms_mm < 0.5 * runs[False].converged_rms_mm, runs
    assert runs[True].converged_max_mm < 1.0 < runs[False].converged_max_mm, runs


CORNER_10MS = ("path=rectangle,x=151mm,y=391mm,size=29mm,aspect=0.85,angle=30deg,corner=5mm,turn=cw,start=fig6,"
               "dir=195deg,dt=10ms,speed=2.1x,mass=1.4x,inertia=0.85x,coulomb=0.15Nm,viscous=0.004Nms")


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_reference_preview_gives_the_law_the_planned_reference_one_and_two_periods_on(law):
    """The control step looks the plan up at t + dt and t + 2·dt for a law with `reference_preview`
    (and not for one without: it would be two lookups a cycle for nothing)."""
    robot = FiveBar(ROBOT.robot)
    dt = 0.01
    trajectory = joint_trajectory(robot, TaskPath(load_scenario(CORNER_10MS).path), dt)
    step = ControlStep(robot, build_controller(law, robot, SHIPPED, dt), trajectory, dt,
                       SHIPPED.estimator.velocity_bandwidth_hz, ROBOT.motors.torque_limit_nm)
    names = JointReference.__slots__
    for k in (0, 1, 57, 233):
        ref = trajectory.reference(k * dt, JointReference())
        step.compute(k * dt, ref.th2, ref.th5)
        assert step.controller.planned is None   # given, and used this cycle
        for ahead_k, got in ((k + 1, step.next_ref), (k + 2, step.after_ref)):
            want = trajectory.reference(ahead_k * dt, JointReference())
            assert [getattr(got, n) for n in names] == [getattr(want, n) for n in names]
    off = build_controller(law, robot, predictor(SHIPPED, True, **{law: {"reference_preview": False}}), dt)
    assert ControlStep(robot, off, trajectory, dt, 40.0, 3.8)._preview is None


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_reference_preview_cuts_the_5_mm_corner_error_at_10_ms(law):
    """At 2.1× a 5 mm corner takes a few 10 ms periods: a + 1.5·Δa and the Taylor step miss the plan
    there, the plan itself does not. FSMC 0.58 → 0.33 mm RMS over the second half, SMC 0.60 → 0.36."""
    scenario = load_scenario(CORNER_10MS)
    runs = {on: tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True, **{law: {"reference_preview": on}}),
                                          scenario, law).data) for on in (False, True)}
    assert runs[True].converged_rms_mm < 0.75 * runs[False].converged_rms_mm, runs
    assert runs[True].converged_rms_mm < 0.5, runs


@pytest.mark.parametrize("law", CONTROLLER_NAMES)
def test_observer_hold_mean_tracks_the_motion_a_held_torque_gives_without_a_lag(law):
    """A torque held over a period, computed for the reference's mean acceleration over it, gives that
    constant acceleration. The observer fed that mean follows such a motion exactly; fed the sample's
    acceleration (option off) it lags wherever the acceleration turns: by up to 11 mrad/s on the 2.1×
    lemniscate at 10 ms."""
    robot = FiveBar(ROBOT.robot)
    dt = 0.01
    trajectory = joint_trajectory(robot, TaskPath(load_scenario(LEMNISCATE_10MS).path), dt)
    refs = [trajectory.reference(k * dt, JointReference()) for k in range(300)]
    th, w = [refs[0].th2], [refs[0].w2]
    for k in range(1, len(refs)):
        mean_a = 0.5 * (refs[k - 1].a2 + refs[k].a2)
        th.append(th[-1] + dt * w[-1] + 0.5 * dt * dt * mean_a)
        w.append(w[-1] + dt * mean_a)
    errors = {}
    for on in (False, True):
        controllers = predictor(SHIPPED, law != "ctc", **{law: {"observer_hold_mean": on}})
        step = ControlStep(robot, build_controller(law, robot, controllers, dt), trajectory, dt,
                           SHIPPED.estimator.velocity_bandwidth_hz, ROBOT.motors.torque_limit_nm)
        assert step._hold_mean is on
        speeds = [step.compute(k * dt, th[k], refs[k].th5) and step.state.w2 for k in range(len(refs))]
        errors[on] = np.abs(np.array(speeds[50:]) - np.array(w[50:])).max()   # past the start from rest
    assert errors[True] < 1e-9, errors
    assert errors[False] > 5e-3, errors   # rad/s: the lag the option removes


LEMNISCATE_10MS_PLANT = LEMNISCATE_10MS + ",payload=0.1kg,mass=1.35x,inertia=1.25x,coulomb=0.13Nm,viscous=0.018Nms"


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_observer_hold_mean_cuts_the_10_ms_lemniscate_error(law):
    """The extended matrix's worst case for both sliding laws before the option (0.37 mm RMS over the
    second half): on, FSMC 0.371 → 0.327 mm, SMC 0.372 → 0.319, and the largest error falls with it."""
    scenario = load_scenario(LEMNISCATE_10MS_PLANT)
    later = {"hold_friction": False, "start_wait": False, "planned_model": False}   # (options after it: its own effect)
    runs = {on: tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True, **{law: {"observer_hold_mean": on, **later}}),
                                          scenario, law).data) for on in (False, True)}
    assert runs[True].converged_rms_mm < 0.92 * runs[False].converged_rms_mm, runs
    assert runs[True].converged_max_mm < 0.97 * runs[False].converged_max_mm, runs


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_planned_model_cuts_the_10_ms_lemniscate_error(law):
    """The extended matrix's worst case for both sliding laws before the option: M̂ and ĥ at the plan's pose
    over the period the torque acts, not extrapolated from the samples. FSMC 0.302 → 0.221 mm RMS over the
    second half, SMC 0.310 → 0.223; the largest error 0.92 → 0.55–0.57 mm."""
    scenario = load_scenario(LEMNISCATE_10MS_PLANT)
    runs = {on: tracking_metrics(simulate(ROBOT, predictor(SHIPPED, True, **{law: {"planned_model": on}}),
                                          scenario, law).data) for on in (False, True)}
    assert runs[True].converged_rms_mm < 0.8 * runs[False].converged_rms_mm, runs
    assert runs[True].converged_max_mm < 0.7 * runs[False].converged_max_mm, runs


def test_planned_model_is_the_estimates_model_at_the_plans_pose_and_leaves_its_pose():
    """`model_at` is `model` at another link state, and the pose `learn` and `model_mass` read stays the sample's."""
    robot = FiveBar(ROBOT.robot)
    law = build_controller("fsmc", robot, SHIPPED, 0.01)
    estimate = law.estimate
    estimate.beta = [b * f for b, f in zip(estimate.beta, (1.1, 0.9, 1.3, 0.8, 2.0))]   # not the model's robot
    th2, th5 = robot.inverse_kinematics(0.16, 0.37)
    sample, plan = robot.link_state(th2, th5), robot.link_state(th2 + 0.03, th5 - 0.02)
    at_sample = estimate.model(sample, 0.4, -0.3)
    pose = estimate.pose
    at_plan = estimate.model_at(plan, 0.5, -0.2)
    assert estimate.pose == pose
    assert at_plan == estimate.model(plan, 0.5, -0.2) != at_sample


SHIPPED_CASES = [("fig5-circle", "smc", {}), ("fig6-lemniscate-2x-dt5-mismatch-payload", "fsmc", {}),
                 ("fig4-lemniscate-2x-dt5-mismatch", "smc", {})]
# an approach that stalls: what approach_refit_s acts on, which the cases above never do
# and one that leaves its path several times: what approach_fit_carry acts on
CASES_OF = {"approach_refit_s": [(STALLED_CASE, "fsmc", {}), (STALLED_CASE, "smc", {})],
            "approach_fit_carry": [(REPEATED_CASE, "fsmc", {})]}


@pytest.mark.parametrize("before, option", [("5dc05ac", "hold_model"), ("4189f62", "reference_preview"),
                                            ("0b71133", "observer_hold_mean"), ("4c6b5a6", "approach_decel_radps2"),
                                            ("fe9ccdf", "hold_friction and start_wait"), ("0ffd18f", "planned_model"),
                                            ("6d14f95", "approach_refit_s"), ("045b7d5", "approach_fit_carry")])
def test_off_gives_the_torques_of_the_code_before_the_option_bit_for_bit(tmp_path, before, option):
    """The old tree's shipped gains (which do not have the option: off) in both trees."""
    tree = code_as_of(before, tmp_path, f"the code before {option}")
    cases = CASES_OF.get(option, SHIPPED_CASES)
    old = torque_digests(tree, tree / "config", cases, tmp_path)
    new = torque_digests(REPO, tree / "config", cases, tmp_path)
    assert len(old) == len(cases) and old == new
    on = torque_digests(REPO, CONFIG_DIR, cases, tmp_path)   # ... and the shipped gains change them
    assert all(a != b for a, b in zip(on, new))


# --- §6: a rate the gains cannot hold is refused ----------------------------------------------
def narrowed(tmp_path, rates, *replacements, predict: bool | None = None) -> Path:
    """A daemon config whose fsmc gains claim `rates` (text of stable_rate_hz), `predict` its delay_compensation."""
    controllers = tmp_path / "controllers.yaml"
    text = (CONFIG_DIR / "controllers.yaml").read_text()
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("fsmc:"))
    for i in range(at, len(lines)):
        if lines[i].strip().startswith("stable_rate_hz:"):
            lines[i] = f"  stable_rate_hz: {rates}"
        if lines[i].strip().startswith("delay_compensation:") and predict is not None:
            lines[i] = f"  delay_compensation: {str(predict).lower()}"
    controllers.write_text("\n".join(lines) + "\n")
    return daemon_config_copy(tmp_path, ("controllers: " + str(CONFIG_DIR / "controllers.yaml"),
                                         f"controllers: {controllers}"), *replacements)


def test_check_config_refuses_a_rate_outside_the_gains_range(tmp_path):
    config = narrowed(tmp_path, "[250.0, 900.0]")
    out = subprocess.run([*CLI, "check-config", str(config)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    line = out.stderr.strip()
    assert line.count("\n") == 0 and "Traceback" not in line
    assert "loop.rate_hz" in line and "250..900 Hz" in line and "fsmc.stable_rate_hz" in line and "got 1000" in line
    # inside the range it loads; an ill-ordered range is refused where it is written
    assert load_daemon_config(narrowed(tmp_path, "[250.0, 1000.0]")).loop.rate_hz == 1000.0
    with pytest.raises(ConfigError) as err:
        load_daemon_config(narrowed(tmp_path, "[900.0, 250.0]"))
    assert "fsmc.stable_rate_hz" in str(err.value) and "min ≤ max" in str(err.value)


def test_run_refuses_a_rate_outside_the_range_at_start_up(tmp_path):
    config = narrowed(tmp_path, "[250.0, 1000.0]")
    out = subprocess.run([*CLI, "run", "--sim", "--config", str(config), "--rate", "200", "--duration", "3",
                          "--socket", str(tmp_path / "s.sock")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    assert "loop.rate_hz" in out.stderr and "250..1000 Hz" in out.stderr and "got 200" in out.stderr
    assert "tracking" not in out.stdout and "FOLLOWING_ERROR" not in out.stdout + out.stderr


@pytest.mark.parametrize("rate", ["100", "200", "500"])
def test_run_sim_at_a_low_rate_tracks_or_is_refused_at_start_up(tmp_path, rate):
    """`run --sim --rate 100|200|500` with the shipped gains: RMS ≤ 1 mm or exit 2 before the drives
    enable, never a FOLLOWING_ERROR as tracking begins. (overrun_streak raised: a busy test machine's
    stalls are not what this is about.)"""
    config = daemon_config_copy(tmp_path, ("overrun_streak: 5", "overrun_streak: 10000"))
    cmd = [*CLI, "run", "--sim", "--config", str(config), "--rate", rate, "--duration", "3",
           "--socket", str(tmp_path / "s.sock")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert "FOLLOWING_ERROR" not in out.stdout + out.stderr
    if out.returncode == 2:      # refused: one line naming the key, nothing ran
        assert "enabled" not in out.stdout and out.stderr.count("\n") == 1, out
        assert "loop.rate_hz" in out.stderr or "safety.tpdo_missing_cycles" in out.stderr, out.stderr
        return
    assert out.returncode == 0, out
    assert float(out.stdout.split("tracking error: RMS ")[1].split(" mm")[0]) <= 1.0


def test_the_predictor_lets_the_daemon_track_at_100_hz(tmp_path):
    """At 100 Hz the shipped watchdog count is too long; with it at 2 cycles the shipped FSMC (predictor on,
    range measured [100, 4000] Hz, docs/control-rates.md) tracks. The same law with the predictor off
    and the range it was measured to hold then ([200, 4000]) is refused at start-up by that range."""
    fixes = (("overrun_streak: 5", "overrun_streak: 10000"), ("tpdo_missing_cycles: 3 ", "tpdo_missing_cycles: 2 "))
    cmd = [*CLI, "run", "--sim", "--rate", "100", "--duration", "3", "--socket", str(tmp_path / "s.sock"), "--config"]
    shipped = subprocess.run([*cmd, str(daemon_config_copy(tmp_path, *fixes))], capture_output=True, text=True,
                             timeout=300)
    assert shipped.returncode == 0, shipped
    assert float(shipped.stdout.split("tracking error: RMS ")[1].split(" mm")[0]) <= 1.0
    off = subprocess.run([*cmd, str(narrowed(tmp_path, "[200.0, 4000.0]", *fixes, predict=False))],
                         capture_output=True, text=True, timeout=300)
    assert off.returncode == 2 and "loop.rate_hz" in off.stderr and "200..4000 Hz" in off.stderr, off
