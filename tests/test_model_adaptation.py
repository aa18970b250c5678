"""Issue 12 §3: the adaptive base parameters of the sliding laws (control/adapt.py).

The estimate's model is checked against the Kane-derived `mass_and_bias`, its gradient step against
the Lagrangian regressor `model.regressor.regressor` (numpy, derived separately), its bounds against
the plants of the extended matrix, and the closed loop against the same law without it.
"""
import dataclasses
import itertools
import math

import numpy as np
import pytest
from support import code_as_of, torque_digests

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.adapt import MASS_RANGE, METRIC_NOISE_SCALE, BaseParameterEstimate, base_parameter_bounds
from fivebar_rt.control.build import build_controller, load_controllers, with_overrides
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.model.regressor import base_parameters, regressor
from fivebar_rt.replay import tracking_metrics
from fivebar_rt.scenario import load_scenario
from fivebar_rt.simulate import simulate

ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
ROBOT = FiveBar(ROBOT_CONFIG.robot)
SHIPPED = load_controllers(CONFIG_DIR / "controllers.yaml")
GRAVITY_ROBOT = ROBOT.replaced(payload_kg=0.7, gravity_mps2=(1.0, -9.81), m2_kg=0.3, lg2_m=0.1, m5_kg=0.2, lg5_m=0.12)


def _pose(robot, x=0.14, y=0.37):
    th2, th5 = robot.inverse_kinematics(x, y)
    return th2, th5, robot.link_state(th2, th5)


@pytest.mark.parametrize("robot", [ROBOT, GRAVITY_ROBOT], ids=["horizontal", "gravity-and-payload"])
@pytest.mark.parametrize("x, y, w2, w5", [(0.14, 0.37, 1.3, -2.1), (0.19, 0.34, -3.0, 0.4), (0.12, 0.39, 0.0, 0.0)])
def test_the_nominal_estimate_is_the_models_mass_matrix_and_bias(robot, x, y, w2, w5):
    th2, th5, ls = _pose(robot, x, y)
    estimate = BaseParameterEstimate(robot, 10.0, 0.1, 2.0, 0.001, 2.0)
    mine = np.array(estimate.model(ls, w2, w5))
    kane = np.array(robot.mass_and_bias(th2, th5, w2, w5))
    assert np.allclose(mine, kane, rtol=1e-12, atol=1e-12)
    # and a different β gives another robot: the comparison can fail
    estimate.beta[4] += 0.5
    assert abs(estimate.model(ls, w2, w5)[0] - kane[0]) > 0.01


@pytest.mark.parametrize("robot", [ROBOT, GRAVITY_ROBOT], ids=["horizontal", "gravity-and-payload"])
def test_one_step_is_the_normalised_gradient_on_the_regressor_at_the_reference_motion(robot):
    th2, th5, ls = _pose(robot)
    rate, floor, slope, dt = 7.0, 0.2, 1.6, 0.004
    estimate = BaseParameterEstimate(robot, rate, floor, 2.0, dt, slope)
    estimate.model(ls, 5.0, -4.0)       # the measured speeds do not enter the step
    w2, w5, a2, a5, s = 1.3, -2.1, 20.0, -35.0, np.array([2e-4, -3e-4])
    before = np.array(estimate.beta)
    estimate.learn(w2, w5, a2, a5, *s)
    Y = regressor(robot.geometry, robot.assembly, [th2], [th5], [w2], [w5], [a2], [a5], robot.params.gravity_mps2)[0][:, :5]
    q = np.array(estimate.scale2)
    want = -rate * dt * slope * q * (Y.T @ s) / (floor ** 2 + (q * (Y ** 2).sum(axis=0)).sum())
    assert np.allclose(np.array(estimate.beta) - before, want, rtol=1e-9, atol=1e-15)
    assert np.all(np.abs(want) > 0)


def test_the_bounds_hold_every_plant_of_the_extended_ranges_and_clip_the_estimate():
    low, high = base_parameter_bounds(ROBOT, 2.5)
    p = ROBOT.params
    # the extended matrix's plants: masses and inertias ×0.8–1.4, payload 0–2 kg
    for mass, inertia, payload in itertools.product((0.8, 1.4), (0.8, 1.4), (0.0, 2.0)):
        beta = base_parameters(p.scaled(mass, inertia, payload))[:5]
        assert np.all(low < beta) and np.all(beta < high), (mass, inertia, payload)
    # a robot with twice the model's masses and inertias and the largest payload is the upper corner of β₅
    heavy = dataclasses.replace(p, payload_kg=2.5, **{f: getattr(p, f) * MASS_RANGE[1] for f in ("m3_kg", "m4_kg")})
    assert base_parameters(heavy)[4] == pytest.approx(high[4])
    estimate = BaseParameterEstimate(ROBOT, 200.0, 1e-3, 2.5, 0.01, 2.0)
    estimate.model(_pose(ROBOT)[2], 0.0, 0.0)
    for _ in range(50):
        estimate.learn(1.0, -1.0, 40.0, -40.0, -5.0, 5.0)
    assert all(lo <= b <= hi for b, lo, hi in zip(estimate.beta, low, high))
    assert any(b in (lo, hi) for b, lo, hi in zip(estimate.beta, low, high))


def test_a_step_takes_at_most_a_tenth_of_the_missing_torque_a_period():
    """r·dt is the fraction of the missing torque one step removes; above 0.1 (r = 20 at 10 ms) it diverged."""
    for rate, dt, fraction in ((10.0, 0.001, 0.01), (10.0, 0.01, 0.1), (20.0, 0.008, 0.1), (20.0, 0.004, 0.08)):
        estimate = BaseParameterEstimate(ROBOT, rate, 0.3, 2.5, dt, 1.6)
        assert estimate.step == pytest.approx(fraction * 1.6, rel=1e-12), (rate, dt)


def test_the_rate_and_floor_are_config_keys_with_ranges():
    with pytest.raises(ConfigError, match="model_adaptation_per_s"):
        with_overrides(SHIPPED, "fsmc", {"model_adaptation_per_s": "-1"})
    with pytest.raises(ConfigError, match="model_floor_nm"):
        with_overrides(SHIPPED, "smc", {"model_floor_nm": "0"})


def _run(law: str, scenario: str, on_cycle=None, **gains):
    c = with_overrides(SHIPPED, law, {k: str(v) for k, v in gains.items()})
    run = simulate(ROBOT_CONFIG, c, load_scenario(scenario), law, compiled=False, on_cycle=on_cycle)
    return tracking_metrics(run.data)


def _beta_trace(trace: list):
    """An `on_cycle` that appends the estimate's β after each cycle to `trace`."""
    return lambda k, step: trace.append(list(step.controller.estimate.beta))


# the options that came after the residual and the metric, off: their tests measure each alone
LATER_OFF = {"approach_fit": False, "mass_scaled_switching": False, "planned_model": False}

HEAVY = "path=circle,start=fig4,dt=8ms,speed=1.5,payload=1.8kg,mass=1.3x,inertia=1.2x,coulomb=0.05Nm"


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_the_estimate_takes_the_unknown_masses_out_of_the_error_at_8_ms(law):
    """A 1.8 kg tool on a plant with heavier links at 8 ms, the payload estimate off in both runs: the
    learned model cuts the error over the second half at least in half."""
    off = _run(law, HEAVY, delay_compensation="true", payload_adaptation=0, model_adaptation_per_s=0)
    on = _run(law, HEAVY, delay_compensation="true", payload_adaptation=0, model_adaptation_per_s=10)
    assert on.converged_rms_mm < 0.5 * off.converged_rms_mm
    assert on.converged_max_mm < 1.0


def test_the_estimate_learns_the_payload_mass(monkeypatch):
    """The same run: β₅ (the mass at P, the tool's included) ends within 25 % of the plant's."""
    from fivebar_rt import simulate as simulate_module
    laws = []

    def keep(*args, **kwargs):
        laws.append(build_controller(*args, **kwargs))
        return laws[-1]
    monkeypatch.setattr(simulate_module, "build_controller", keep)
    gains = {"delay_compensation": "true", "payload_adaptation": "0", "model_adaptation_per_s": "10"}
    simulate(ROBOT_CONFIG, with_overrides(SHIPPED, "fsmc", gains), load_scenario(HEAVY), "fsmc", compiled=False)
    nominal, truth = base_parameters(ROBOT.params)[4], base_parameters(ROBOT.params.scaled(1.3, 1.2, 1.8))[4]
    assert truth > 4 * nominal
    assert laws[0].estimate.beta[4] == pytest.approx(truth, rel=0.25)


TOOL_AFTER_APPROACH = "path=line,start=fig5,dt=2ms,speed=1.5,payload=1.5kg,mass=1.2x,inertia=1.3x"


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_learning_on_the_residual_torque_does_not_overshoot_the_tool_mass(law):
    """A 1.5 kg tool found at the end of a 13 cm approach. Learning on slope·s, the mass at P keeps rising
    while s decays after the model is right (half as much again as the plant's); learning on the residual
    of M·ṡ = switch − Δ (model_residual_hz) it stops at the plant's, and the error over the second half
    is less than half."""
    peaks, metrics = {}, {}
    for hz in (0, 10):
        trace: list = []
        metrics[hz] = _run(law, TOOL_AFTER_APPROACH, _beta_trace(trace), model_residual_hz=hz, **LATER_OFF)
        peaks[hz] = max(beta[4] for beta in trace)
    plant = load_scenario(TOOL_AFTER_APPROACH).plant
    truth = base_parameters(ROBOT.params.scaled(plant.mass_scale, plant.inertia_scale, plant.payload_kg))[4]
    assert peaks[0] > 1.3 * truth
    assert truth < peaks[10] < 1.1 * truth
    assert metrics[10].converged_rms_mm < 0.5 * metrics[0].converged_rms_mm


def test_the_residual_cut_off_is_a_config_key_with_a_range():
    with pytest.raises(ConfigError, match="model_residual_hz"):
        with_overrides(SHIPPED, "fsmc", {"model_residual_hz": "-1"})


# the old tree's shipped gains in both trees (they do not have the option: off); the shipped gains change them
CASES = [("fig5-circle", "smc", {}), ("fig5-circle", "fsmc", {}), ("fig6-lemniscate-2x-dt5-mismatch-payload", "fsmc", {})]


@pytest.mark.parametrize("before, option", [("8400b12", "model_residual_hz"), ("0d67a37", "model_metric_window_s"),
                                            ("d01f051", "approach_fit and mass_scaled_switching")])
def test_off_gives_the_torques_of_the_code_before_the_option_bit_for_bit(tmp_path, before, option):
    tree = code_as_of(before, tmp_path, f"the code before {option}")
    repo = CONFIG_DIR.parent
    old = torque_digests(tree, tree / "config", CASES, tmp_path)
    new = torque_digests(repo, tree / "config", CASES, tmp_path)
    assert len(old) == 3 and old == new
    on = torque_digests(repo, CONFIG_DIR, CASES, tmp_path)   # ... so the comparison can fail
    assert all(a != b for a, b in zip(on, new))


# --- the metric (model_metric_window_s): the step along a least-squares covariance ----------------------
def _regressor_rows(robot, th2, th5, w2, w5, a2, a5):
    return regressor(robot.geometry, robot.assembly, [th2], [th5], [w2], [w5], [a2], [a5],
                     robot.params.gravity_mps2)[0][:, :5]


def _metric(estimate) -> np.ndarray:
    P = np.zeros((5, 5))
    P[np.triu_indices(5)] = estimate.metric
    return P + np.triu(P, 1).T


@pytest.mark.parametrize("robot", [ROBOT, GRAVITY_ROBOT], ids=["horizontal", "gravity-and-payload"])
def test_the_metric_is_the_least_squares_covariance_and_the_step_goes_along_it(robot):
    """Without forgetting, P after n cycles is (P0⁻¹ + Σ YᵀY/N)⁻¹, N = METRIC_NOISE_SCALE·floor²/(rate·dt), with Y the
    Lagrangian regressor (numpy, derived separately) at each cycle's pose and reference motion; each step is
    the fixed-scale step with σ² replaced by c·P, c = 5/tr(P0⁻¹P)."""
    rate, floor, slope, dt = 10.0, 0.3, 1.6, 0.004
    estimate = BaseParameterEstimate(robot, rate, floor, 2.5, dt, slope, metric_window_s=1e12)   # forgets nothing
    P0 = np.diag(estimate.scale2)
    information = np.linalg.inv(P0)
    rng = np.random.default_rng(7)
    for k in range(60):
        x, y = 0.15 + 0.04 * math.sin(0.3 * k), 0.36 + 0.03 * math.cos(0.2 * k)
        th2, th5, ls = _pose(robot, x, y)
        w2, w5, a2, a5 = (float(v) for v in rng.normal(size=4) * (2.0, 2.0, 30.0, 30.0))
        s = rng.normal(size=2) * 1e-4
        P, before = _metric(estimate), np.array(estimate.beta)
        Y = _regressor_rows(robot, th2, th5, w2, w5, a2, a5)
        estimate.model(ls, 0.0, 0.0)
        estimate.learn(w2, w5, a2, a5, *s)
        c = 5.0 / np.trace(np.linalg.solve(P0, P))
        want = -rate * dt * slope * c * (P @ Y.T @ s) / (floor ** 2 + c * np.trace(Y @ P @ Y.T))
        assert np.allclose(np.array(estimate.beta) - before, want, rtol=1e-8, atol=1e-16)
        information += Y.T @ Y / (METRIC_NOISE_SCALE * floor ** 2 / (rate * dt))
    want = np.linalg.inv(information)
    assert np.allclose(_metric(estimate), want, rtol=1e-7, atol=1e-9 * np.abs(want).max())
    # the path told the parameters apart: P is no longer the prior's shape
    whitened = np.linalg.eigvalsh(np.linalg.solve(np.sqrt(P0), np.linalg.solve(np.sqrt(P0), want).T))
    assert whitened.max() / whitened.min() > 10


def test_a_metric_window_shorter_than_the_period_is_the_fixed_scale_step():
    """dt/window is capped at 1: P is the prior again every cycle, so the step is the fixed-scale one."""
    fixed = BaseParameterEstimate(ROBOT, 10.0, 0.3, 2.5, 0.004, 1.6)
    short = BaseParameterEstimate(ROBOT, 10.0, 0.3, 2.5, 0.004, 1.6, metric_window_s=1e-4)
    for estimate in (fixed, short):
        estimate.model(_pose(ROBOT)[2], 0.0, 0.0)
        for k in range(200):
            estimate.learn(1.0, -0.5, 30.0 * math.sin(0.1 * k), 20.0 * math.cos(0.07 * k), 2e-3, -1e-3)
    assert np.allclose(short.beta, fixed.beta, rtol=1e-9, atol=0.0)
    assert not np.allclose(fixed.beta, fixed.nominal, rtol=1e-3)   # ... and both did learn
    assert np.allclose(_metric(short), np.diag(short.scale2), rtol=1e-12)


def test_the_metric_stays_between_zero_and_its_prior_at_10_ms():
    """Forgetting towards P0 keeps P ≤ P0 (whitened eigenvalues in (0, 1]) on a path that excites one
    direction only, for as long as it runs: no wind-up."""
    estimate = BaseParameterEstimate(ROBOT, 10.0, 0.3, 2.5, 0.01, 1.6, metric_window_s=1.0)
    root = np.sqrt(np.diag(estimate.scale2))
    estimate.model(_pose(ROBOT)[2], 0.0, 0.0)
    for k in range(3000):
        estimate.learn(0.0, 0.0, 30.0 * math.sin(0.05 * k), 0.0, 1e-6, 0.0)   # motor 2 accelerating alone
        if k % 500 == 499:
            whitened = np.linalg.eigvalsh(np.linalg.solve(root, np.linalg.solve(root, _metric(estimate)).T))
            assert 0.0 < whitened.min() and whitened.max() <= 1.0 + 1e-12
    assert whitened.min() < 0.1   # and the excited direction did shrink


LINKS_AT_10_MS = "path=lemniscate,x=170mm,y=345mm,size=45mm,dt=10ms,speed=2x,payload=0.3kg,mass=1.3x,inertia=1.3x,coulomb=0.1Nm"


def test_the_metric_learns_the_heavier_links_at_10_ms():
    """Links ×1.3 and a light tool at 10 ms, where the error is what the model does not know: with the metric
    the estimate ends at most 0.75× as far from the plant's β (in units of σ; measured 0.32 against 0.47) and
    the error over the second half is lower (0.185 against 0.214 mm)."""
    traces: dict = {}
    metrics = {}
    for window in (0.0, 1.0):
        trace = traces[window] = []
        metrics[window] = _run("fsmc", LINKS_AT_10_MS, _beta_trace(trace), model_metric_window_s=window, **LATER_OFF)
    plant = load_scenario(LINKS_AT_10_MS).plant
    truth = base_parameters(ROBOT.params.scaled(plant.mass_scale, plant.inertia_scale, plant.payload_kg))[:5]
    sigma = np.sqrt(BaseParameterEstimate(ROBOT, 10.0, 0.3, SHIPPED.fsmc.payload_max_kg, 0.01, 1.6).scale2)
    off, on = (np.linalg.norm((np.array(traces[w][-1]) - truth) / sigma) for w in (0.0, 1.0))
    assert on < 0.75 * off
    assert metrics[1.0].converged_rms_mm < 0.9 * metrics[0.0].converged_rms_mm


def test_the_metric_window_is_a_config_key_with_a_range():
    with pytest.raises(ConfigError, match="model_metric_window_s"):
        with_overrides(SHIPPED, "smc", {"model_metric_window_s": "-1"})
