"""Issue 12's approach and start options: the approach's braking curve (`approach_decel_radps2`), the gradient's
wait after every approach and at a run's start (`start_wait`), and the Coulomb friction's mean over the period the
torque acts (`hold_friction`).

The surface is checked against the curve written out here in numpy, the friction's mean against a trapezoidal
integral, and each closed loop against the same law without its option on the case that showed the fault.
"""
import numpy as np
import pytest

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.base import ControlOutput, JointReference, JointState
from fivebar_rt.control.build import build_controller, load_controllers, with_overrides
from fivebar_rt.control.smc import FIT_HOLDOFF_S
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.replay import tracking_metrics
from fivebar_rt.scenario import load_scenario
from fivebar_rt.simulate import simulate

ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
ROBOT = FiveBar(ROBOT_CONFIG.robot)
SHIPPED = load_controllers(CONFIG_DIR / "controllers.yaml")
# a 1.8 kg tool at 8 ms: the braking torque clipped, the law was carried past its surface, and it took
# 1.18 s (FSMC) to stay within 1 mm
HEAVY_LINE_8MS = ("path=line,x=206mm,y=339mm,size=65mm,angle=30deg,start=fig5,dir=75deg,dt=8ms,speed=2x,"
                  "payload=1.8kg,mass=1.3x,inertia=1.4x,coulomb=0.06Nm,viscous=0.008Nms")
# the surface alone: no look-ahead (it would move e), no estimate (it would learn between the calls)
SURFACE_ONLY = {"delay_compensation": "false", "model_adaptation_per_s": "0", "approach_fit": "false",
                "mass_scaled_switching": "false"}


def _surface_speeds(law: str, decel: float, errors) -> np.ndarray:
    """s on axis 2 for each joint error e at ė = 0: the speed at which the law closes e."""
    controllers = with_overrides(SHIPPED, law, {**SURFACE_ONLY, "approach_decel_radps2": str(decel)})
    controller = build_controller(law, ROBOT, controllers, 0.001)
    th2, th5 = ROBOT.inverse_kinematics(0.15, 0.36)
    ref = JointReference(th2, th5, 0.0, 0.0, 0.0, 0.0)
    speeds = []
    for e in errors:
        controller.reset()
        state = JointState(th2 + e, th5, 0.0, 0.0, ROBOT.link_state(th2 + e, th5))
        speeds.append(controller.update(state, ref, ControlOutput()).s2)
    return np.array(speeds)


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_far_off_the_surface_closes_no_faster_than_the_braking_curve(law):
    """s(e, ė = 0) = sign(e)·min(v·tanh(λ|e|/v), √(2a|e|)): the approach speed, then the speed deceleration a
    stops from at e = 0, and near the path the paper's λe (within 2a/λ² the tanh term is below the root)."""
    gains = getattr(SHIPPED, law)
    v, lam, a = gains.approach_speed_radps, gains.lambda_per_s, 20.0
    errors = np.concatenate([np.linspace(-0.15, -1e-4, 40), np.linspace(1e-4, 0.15, 40)])
    got = _surface_speeds(law, a, errors)
    curve = np.sign(errors) * np.minimum(v * np.tanh(lam * np.abs(errors) / v), np.sqrt(2 * a * np.abs(errors)))
    assert np.allclose(got, curve, rtol=1e-12, atol=1e-12)
    root = np.sqrt(2 * a * np.abs(errors))
    braked = root < v * np.tanh(lam * np.abs(errors) / v)
    assert braked.sum() > 20 and not np.any(braked[np.abs(errors) < 2 * a / lam**2])   # far off only
    assert np.allclose(np.abs(got[braked]), root[braked], rtol=1e-12)
    off = _surface_speeds(law, 0.0, errors)
    assert np.allclose(off, v * np.tanh(lam * errors / v), rtol=1e-12, atol=1e-12)
    assert np.array_equal(got[~braked], off[~braked])   # near the path: the surface without the curve, bit for bit


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_a_heavy_tool_braked_in_time_is_within_1_mm_sooner(law):
    """The 1.8 kg line at 8 ms: FSMC 1.184 → 0.992 s to stay within 1 mm with the shipped braking curve, SMC
    1.336 → 1.048 s; the approach clips less torque."""
    scenario = load_scenario(HEAVY_LINE_8MS)
    runs = {}
    for decel in (0.0, getattr(SHIPPED, law).approach_decel_radps2):
        data = simulate(ROBOT_CONFIG, with_overrides(SHIPPED, law, {"approach_decel_radps2": str(decel)}),
                        scenario, law).data
        runs[decel] = (tracking_metrics(data), int(np.count_nonzero(data["saturated"])))
    (off, clipped_off), (on, clipped_on) = runs.values()
    assert on.time_to_1mm_s < 0.88 * off.time_to_1mm_s, runs
    assert clipped_on < clipped_off, runs


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_the_gradient_waits_after_an_approach_too_short_to_fit(law):
    """Eight cycles off the path give the fit no row to take: the estimate stays the model's, and its gradient
    still waits FIT_HOLDOFF_S of the cycles it could learn in once the law is back (the approach's transient is in
    the residual's filters either way), then learns."""
    dt = 0.001
    controller = build_controller(law, ROBOT, with_overrides(SHIPPED, law, {"start_wait": "false"}), dt)
    th2, th5 = ROBOT.inverse_kinematics(0.15, 0.36)
    ref = JointReference(th2, th5, 0.3, -0.2, 2.0, -1.5)   # a moving reference: the regressor is not 0
    nominal = list(controller.estimate.beta)
    betas = []
    for k in range(8 + 3 * round(FIT_HOLDOFF_S / dt)):
        e = 0.2 if k < 8 else 2e-4   # off the path, then on it with a small error the gradient learns on
        state = JointState(th2 + e, th5, ref.w2, ref.w5, ROBOT.link_state(th2 + e, th5))
        out = controller.update(state, ref, ControlOutput())
        controller.torque_applied(out.tau2, out.tau5)
        betas.append(list(controller.estimate.beta))
    assert controller.fit.rows == 0 and betas[8] == nominal
    first_step = next(k for k, beta in enumerate(betas) if beta != nominal)
    assert first_step >= 8 + round(FIT_HOLDOFF_S / dt), first_step
    assert first_step < 8 + 3 * round(FIT_HOLDOFF_S / dt)


def test_the_deceleration_is_a_config_key_with_a_range():
    assert SHIPPED.fsmc.approach_decel_radps2 > 0 and SHIPPED.smc.approach_decel_radps2 > 0
    with pytest.raises(ConfigError, match="approach_decel_radps2"):
        with_overrides(SHIPPED, "smc", {"approach_decel_radps2": "-5"})


# --- hold_friction: the Coulomb friction's mean over the period the torque acts ---------------------------
LEMNISCATE_10MS_COULOMB = ("path=lemniscate,x=186mm,y=337mm,size=53mm,aspect=1.15,dt=10ms,speed=2.1x,payload=0.1kg,"
                           "mass=1.35x,inertia=1.25x,coulomb=0.13Nm,viscous=0.018Nms")


@pytest.mark.parametrize("start, end", [(-0.3, 0.2), (0.01, -0.04), (0.5, 0.7), (-2.0, -1.0), (0.02, 0.02 + 1e-6),
                                        (-40.0, 35.0), (1e-3, 2e-3)])
def test_the_mean_friction_sign_is_the_integral_of_tanh_over_the_period(start, end):
    """_mean_tanh against the trapezoidal mean of tanh(w/ε) on a fine grid of the ramp (numpy)."""
    from fivebar_rt.control.smc import FRICTION_SMOOTHING_RADPS as eps
    from fivebar_rt.control.smc import _mean_tanh
    w = np.linspace(start, end, 200_001)
    y = np.tanh(w / eps)
    want = np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(w)) / (end - start)
    assert _mean_tanh(start, end, eps) == pytest.approx(want, abs=1e-8)


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_the_held_friction_makes_the_10_ms_lemniscate_with_coulomb_friction_converge(law):
    """0.13 N·m Coulomb friction, 10 ms, 2.1×: the friction's sign taken at the speed the torque starts at misses
    each reversal by up to a period. FSMC 1.12 → 0.81 mm max over the second half, SMC 1.14 → 0.83 (without the
    start wait and the planned model, which move both: this is the friction's own effect)."""
    scenario = load_scenario(LEMNISCATE_10MS_COULOMB)
    later = {"start_wait": "false", "planned_model": "false"}
    runs = {on: tracking_metrics(simulate(ROBOT_CONFIG, with_overrides(SHIPPED, law, {"hold_friction": str(on).lower(),
                                                                                     **later}),
                                          scenario, law).data) for on in (False, True)}
    assert runs[True].converged_max_mm < 0.9 < 1.0 < runs[False].converged_max_mm, runs
    assert runs[True].converged_rms_mm < 0.93 * runs[False].converged_rms_mm, runs


# --- start_wait: a run's start counts as an approach's end ---------------------------------------------
# both start at rest on a moving reference: on the path (e ≈ 0) with s = 1.6–1.7 rad/s. The gradient learned that
# start's transient from the first cycles, swung the mass at P between 0.5 and 3 kg, and the mass-scaled switching
# then limit-cycled
START_AT_REST_7MS = ("path=lemniscate,x=184mm,y=372mm,size=43mm,aspect=1.35,dt=7ms,speed=1.6x,payload=0.1kg,"
                     "mass=0.85x,inertia=0.9x,coulomb=0.02Nm,viscous=0.016Nms")
START_AT_REST_9MS = ("path=lemniscate,x=167mm,y=386mm,size=67mm,aspect=0.6,dt=9ms,speed=1.4x,payload=0.2kg,"
                     "mass=1.3x,inertia=1.15x,coulomb=0.05Nm,viscous=0.012Nms")


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_the_gradient_waits_at_a_runs_start(law):
    """From reset the estimate learns nothing for FIT_HOLDOFF_S of the cycles it could learn in (on the path, with a
    small error), then learns; without the option it learns from the second (the first has no ṡ yet)."""
    dt = 0.001
    th2, th5 = ROBOT.inverse_kinematics(0.15, 0.36)
    ref = JointReference(th2, th5, 0.3, -0.2, 2.0, -1.5)
    first = {}
    for wait in ("true", "false"):
        controller = build_controller(law, ROBOT, with_overrides(SHIPPED, law, {"start_wait": wait}), dt)
        nominal = list(controller.estimate.beta)
        for k in range(3 * round(FIT_HOLDOFF_S / dt)):
            state = JointState(th2 + 2e-4, th5, ref.w2, ref.w5, ROBOT.link_state(th2 + 2e-4, th5))
            out = controller.update(state, ref, ControlOutput())
            controller.torque_applied(out.tau2, out.tau5)
            if list(controller.estimate.beta) != nominal:
                first[wait] = k
                break
    assert first["false"] <= 1 and round(FIT_HOLDOFF_S / dt) <= first["true"] < 2 * round(FIT_HOLDOFF_S / dt), first


@pytest.mark.parametrize("law, case", [("fsmc", START_AT_REST_7MS), ("smc", START_AT_REST_9MS)])
def test_a_start_at_rest_on_a_moving_reference_does_not_teach_the_estimate_its_transient(law, case):
    """Without the wait a limit cycle, the torque on the clip (FSMC at 7 ms 2.42 mm RMS, SMC at 9 ms 3.15 mm);
    with it 0.048 and 0.049 mm. (Without the planned model, which came after it: with that, these two starts no
    longer limit-cycle without the wait, 0.040 and 0.070 mm RMS, against 0.050 and 0.047 with it.)"""
    scenario = load_scenario(case)
    runs = {w: tracking_metrics(simulate(ROBOT_CONFIG, with_overrides(SHIPPED, law, {"start_wait": w,
                                                                                    "planned_model": "false"}),
                                         scenario, law).data) for w in ("false", "true")}
    assert runs["true"].converged_max_mm < 0.5, runs
    assert runs["true"].converged_rms_mm < 0.1 * runs["false"].converged_rms_mm, runs


@pytest.mark.parametrize("key", ["hold_friction", "start_wait"])
def test_the_new_options_are_config_keys_that_take_a_boolean(key):
    assert getattr(SHIPPED.fsmc, key) is True and getattr(SHIPPED.smc, key) is True
    with pytest.raises(ConfigError, match=key):
        with_overrides(SHIPPED, "fsmc", {key: "sometimes"})
