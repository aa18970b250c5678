"""Issue 12 §3: the approach fit (control/adapt.py ApproachFit) and the mass-scaled switching term.

The fit's rows are checked against the Lagrangian regressor `model.regressor` (numpy, derived separately)
on the same second differences, its estimate against the base parameters of the plant it ran on, and the
closed loop against the same law without the options.
"""
import numpy as np
import pytest
from support import REPEATED_CASE, STALLED_CASE

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.adapt import FIT_MIN_ROWS, ApproachFit, BaseParameterEstimate
from fivebar_rt.control.base import ControlOutput, JointReference, JointState
from fivebar_rt.control.build import build_controller, load_controllers, with_overrides
from fivebar_rt.control.smc import FIT_HOLDOFF_S
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.model.regressor import base_parameters, friction_regressor, regressor
from fivebar_rt.replay import tracking_metrics
from fivebar_rt.scenario import load_scenario
from fivebar_rt.simulate import simulate

ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
ROBOT = FiveBar(ROBOT_CONFIG.robot)
SHIPPED = load_controllers(CONFIG_DIR / "controllers.yaml")
GRAVITY_ROBOT = ROBOT.replaced(payload_kg=0.7, gravity_mps2=(1.0, -9.81), m2_kg=0.3, lg2_m=0.1, m5_kg=0.2, lg5_m=0.12)
# a 1.7 kg tool, heavier links, 2.4× speed, 13 cm off: FSMC took 1.77 s to stay within 1 mm without the options
HEAVY_LINE = ("path=line,x=197mm,y=345mm,size=41mm,angle=90deg,start=fig6,dir=195deg,dt=4ms,speed=2.4x,"
              "payload=1.7kg,mass=1.3x,inertia=0.85x,coulomb=0.04Nm,viscous=0.014Nms")
BOTH_OFF = {"approach_fit": "false", "mass_scaled_switching": "false"}


def _plant_beta(scenario) -> np.ndarray:
    plant = load_scenario(scenario).plant
    return base_parameters(ROBOT.params.scaled(plant.mass_scale, plant.inertia_scale, payload_kg=plant.payload_kg))[:5]


def _approach_log(scenario: str, law: str = "smc"):
    """A closed-loop run with the options off: the encoder angles and the torques sent, cycle by cycle."""
    controllers = with_overrides(SHIPPED, law, BOTH_OFF)
    return simulate(ROBOT_CONFIG, controllers, load_scenario(scenario), law).data


def _feed(fit: ApproachFit, robot: FiveBar, d, cycles: int) -> None:
    """The fit's inputs as the law gives them: at sample k, the torque sent at k − 2 acted since k − 1."""
    for k in range(cycles):
        th2, th5 = d["th2"][k], d["th5"][k]
        acting = (d["tau2"][k - 2], d["tau5"][k - 2]) if k >= 2 else (0.0, 0.0)
        fit.observe(th2, th5, robot.link_state(th2, th5), *acting)


@pytest.mark.parametrize("robot", [ROBOT, GRAVITY_ROBOT], ids=["horizontal", "gravity-and-payload"])
def test_the_fit_rows_are_the_lagrangian_regressor_on_the_second_differences(robot):
    """Σ YᵀY and Σ Yᵀτ of the fit equal those of the numpy regressor (and the friction columns) at each row's
    middle sample, with speeds and accelerations from the angles' differences over ±H and the torque from the
    same second difference of its double integral (the gravity robot's first moments taken off τ)."""
    d = _approach_log(HEAVY_LINE)
    dt = load_scenario(HEAVY_LINE).dt_s
    estimate = BaseParameterEstimate(robot, 15.0, 0.3, 2.5, dt, 1.6, 1.0)
    fit = ApproachFit(estimate, dt)
    cycles = int(0.3 / dt)
    _feed(fit, robot, d, cycles)

    h, every, H = fit.h, fit.every, fit.h * dt
    th = np.stack([d["th2"][:cycles], d["th5"][:cycles]], axis=1)
    acting = np.zeros((cycles, 2))
    acting[2:] = np.stack([d["tau2"], d["tau5"]], axis=1)[:cycles - 2]
    # ∫∫τ at each sample, exactly, for a torque constant over each period
    i1 = np.concatenate([[[0.0, 0.0]], np.cumsum(acting[1:] * dt, axis=0)])
    i2 = np.zeros_like(i1)
    for k in range(1, cycles):
        i2[k] = i2[k - 1] + dt * (i1[k - 1] + 0.5 * dt * acting[k])
    mids = np.arange(h, cycles - h, every)
    w = (th[mids + h] - th[mids - h]) / (2 * H)
    a = (th[mids + h] - 2 * th[mids] + th[mids - h]) / H ** 2
    tau = (i2[mids + h] - 2 * i2[mids] + i2[mids - h]) / H ** 2
    Y = regressor(robot.geometry, robot.assembly, th[mids, 0], th[mids, 1], w[:, 0], w[:, 1], a[:, 0], a[:, 1],
                  robot.params.gravity_mps2)
    if Y.shape[2] > 5:   # the first moments are the model's: off the torque, as the fit does
        tau = tau - np.einsum("nij,j->ni", Y[:, :, 5:], base_parameters(robot.params)[5:7])
    A = np.concatenate([Y[:, :, :5], friction_regressor(w[:, 0], w[:, 1], 0.05)], axis=2)
    assert fit.rows == len(mids) >= FIT_MIN_ROWS
    np.testing.assert_allclose(fit.info, np.einsum("nij,nik->jk", A, A), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fit.rhs, np.einsum("nij,ni->j", A, tau), rtol=1e-9, atol=1e-9)


def test_the_fit_of_an_approach_finds_the_plants_tool_and_inertias():
    """The first 0.6 s of a 13 cm approach with a 1.7 kg tool: the mass at P within 3 % of the plant's (the
    model says 0.49 kg, the plant 2.34), the motors' inertias within 10 %, its Coulomb friction within 0.02 N·m."""
    d = _approach_log(HEAVY_LINE)
    dt = load_scenario(HEAVY_LINE).dt_s
    estimate = BaseParameterEstimate(ROBOT, 15.0, 0.3, 2.5, dt, 1.6, 1.0)
    fit = ApproachFit(estimate, dt)
    _feed(fit, ROBOT, d, int(0.6 / dt))
    coulomb = fit.apply()
    truth = _plant_beta(HEAVY_LINE)
    beta = np.array(estimate.beta)
    assert abs(beta[4] - truth[4]) < 0.03 * truth[4], (beta, truth)
    assert np.all(np.abs(beta[:2] - truth[:2]) < 0.1 * truth[:2]), (beta, truth)
    assert coulomb is not None and np.all(np.abs(np.array(coulomb) - 0.04) < 0.02), coulomb
    assert fit.rows == 0 and fit.k == 0   # a new fit starts


def test_a_fit_taken_on_the_way_goes_on_to_the_fit_of_the_whole_approach():
    """`take` moves the estimate and keeps the rows; `apply` at the approach's end then gives what one fit of
    all its rows around the estimate the approach began with gives: taking on the way loses nothing."""
    d = _approach_log(HEAVY_LINE)
    dt = load_scenario(HEAVY_LINE).dt_s
    once, twice = (BaseParameterEstimate(ROBOT, 15.0, 0.3, 2.5, dt, 1.6, 1.0) for _ in range(2))
    whole, on_the_way = ApproachFit(once, dt), ApproachFit(twice, dt)
    _feed(whole, ROBOT, d, int(0.6 / dt))
    _feed(on_the_way, ROBOT, d, int(0.3 / dt))
    rows = on_the_way.rows
    assert on_the_way.take() is not None and on_the_way.rows == rows
    taken = list(twice.beta)
    assert abs(taken[4] - once.nominal[4]) > 0.5   # it moved: the tool's 1.7 kg
    for k in range(int(0.3 / dt), int(0.6 / dt)):   # the rest of the approach
        th2, th5 = d["th2"][k], d["th5"][k]
        on_the_way.observe(th2, th5, ROBOT.link_state(th2, th5), d["tau2"][k - 2], d["tau5"][k - 2])
    assert on_the_way.apply() == pytest.approx(whole.apply(), rel=1e-9)
    assert twice.beta == pytest.approx(once.beta, rel=1e-9) and twice.beta != taken


def test_too_few_rows_leave_the_estimate_as_it_was():
    d = _approach_log(HEAVY_LINE)
    dt = load_scenario(HEAVY_LINE).dt_s
    estimate = BaseParameterEstimate(ROBOT, 15.0, 0.3, 2.5, dt, 1.6, 1.0)
    fit = ApproachFit(estimate, dt)
    _feed(fit, ROBOT, d, 2 * fit.h + FIT_MIN_ROWS - 1)
    assert fit.rows == FIT_MIN_ROWS - 1
    assert fit.apply() is None and list(estimate.beta) == list(estimate.nominal)


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_the_law_takes_the_fit_at_the_path_and_then_waits_before_its_gradient(law):
    """In the closed loop the estimate stays the model's through the approach, jumps to the fit on the cycle
    after the joint errors come within model_learn_error_rad (the mass at P within 10 % of the plant's, the
    Coulomb estimates the fit's), then holds both for FIT_HOLDOFF_S of learning cycles."""
    trace = []

    def on_cycle(k, step):
        law_ = step.controller
        trace.append((tuple(law_.estimate.beta), law_.coulomb2, law_.coulomb5))
    scenario = load_scenario(HEAVY_LINE)
    simulate(ROBOT_CONFIG, with_overrides(SHIPPED, law, {"mass_scaled_switching": "false"}), scenario, law,
             on_cycle=on_cycle)
    betas = [beta for beta, _, _ in trace]
    changes = [k for k in range(1, len(trace)) if betas[k] != betas[k - 1]]
    first = changes[0]
    assert betas[first - 1] == pytest.approx(tuple(base_parameters(ROBOT.params)[:5]))
    assert 0.2 < first * scenario.dt_s < 0.6
    truth = _plant_beta(HEAVY_LINE)
    assert abs(betas[first][4] - truth[4]) < 0.1 * truth[4], (betas[first], truth)
    wait = round(FIT_HOLDOFF_S / scenario.dt_s)
    assert changes[1] - first >= wait
    assert len({(c2, c5) for _, c2, c5 in trace[first:first + wait]}) == 1   # the fit's, held
    assert trace[first][1:] != trace[first - 1][1:]


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_with_both_options_a_heavy_tool_is_within_1_mm_in_half_the_time(law):
    """The heavy line: 1.77 s (FSMC) and 1.68 s (SMC) to stay within 1 mm without the options, 0.62 and 0.64 s
    with both; the error over the second half falls too (0.22 → 0.017 mm, FSMC; 0.13 → 0.018, SMC)."""
    scenario = load_scenario(HEAVY_LINE)
    later = {"planned_model": "false"}   # (an option after them, which shortens both: their own effect)
    runs = {on: tracking_metrics(simulate(ROBOT_CONFIG, with_overrides(SHIPPED, law, later if on else {**BOTH_OFF, **later}),
                                          scenario, law).data) for on in (False, True)}
    assert runs[False].time_to_1mm_s > 1.2 and runs[True].time_to_1mm_s < 0.5 * runs[False].time_to_1mm_s, runs
    assert runs[True].converged_rms_mm < 0.5 * runs[False].converged_rms_mm, runs


def _first_update(law: str, scaled: bool, beta5: float):
    """One update from reset at a pose near the path (ṡ is 0 on a first update), the estimate holding β₅."""
    controllers = with_overrides(SHIPPED, law, {"mass_scaled_switching": str(scaled).lower()})
    controller = build_controller(law, ROBOT, controllers, 0.001)
    controller.estimate.beta = list(controller.estimate.nominal[:4]) + [beta5]
    th2, th5 = ROBOT.inverse_kinematics(0.15, 0.36)
    state = JointState(th2, th5, 0.4, -0.3, ROBOT.link_state(th2, th5))
    out = controller.update(state, JointReference(th2 + 0.002, th5 - 0.001, 0.2, 0.1, 1.0, -2.0), ControlOutput())
    return controller, out


@pytest.mark.parametrize("law", ["smc", "fsmc"])
@pytest.mark.parametrize("extra_kg", [0.0, 1.5])
def test_the_switching_term_grows_by_how_much_heavier_the_estimate_is_in_every_direction(law, extra_kg):
    """The switching torque is the law's times the smallest eigenvalue of M⁻¹M̂ (numpy), M the model's mass
    matrix at the pose (`mass_and_bias`), and never less than the law's: at the model's β it is the law's own."""
    beta5 = base_parameters(ROBOT.params)[4] + extra_kg
    on, out_on = _first_update(law, True, beta5)
    _, out_off = _first_update(law, False, beta5)
    m11, m12, m22 = ROBOT.mass_and_bias_at(ROBOT.link_state(*ROBOT.inverse_kinematics(0.15, 0.36)), 0.0, 0.0)[:3]
    estimated = np.array([[on.m11, on.m12], [on.m12, on.m22]])
    factor = max(1.0, min(np.linalg.eigvals(np.linalg.solve([[m11, m12], [m12, m22]], estimated)).real))
    assert (factor > 1.5) == (extra_kg > 0.0), factor
    assert abs(out_off.switch2) + abs(out_off.switch5) > 0.05
    assert (out_on.switch2, out_on.switch5) == pytest.approx((factor * out_off.switch2, factor * out_off.switch5),
                                                             rel=1e-9)


@pytest.mark.parametrize("law", ["smc", "fsmc"])
def test_a_stalled_approach_takes_the_fit_so_far_and_reaches_the_path(law):
    """Without approach_refit_s FSMC never reaches the path (≈ 19 mm RMS) and SMC takes ≈ 1.5 s; with it both are
    within 1 mm in ≤ 1.1 s (FSMC ≈ 0.53 s, SMC ≈ 1.03 s). The first take comes off the path, after the error has not
    fallen for approach_refit_s, with the mass at P within 10 % of the plant's (≈ 1 % FSMC, 4 % SMC)."""
    scenario = load_scenario(STALLED_CASE)
    wait = SHIPPED.fsmc.approach_refit_s if law == "fsmc" else SHIPPED.smc.approach_refit_s
    assert wait > 0
    betas = []

    def on_cycle(k, step):
        betas.append(step.controller.estimate.beta[4])
    alone = {"approach_fit_carry": "false"}   # (which also reaches the path here, from its short excursions)
    runs = {on: simulate(ROBOT_CONFIG, with_overrides(SHIPPED, law, alone if on else {**alone, "approach_refit_s": "0"}),
                         scenario, law, on_cycle=on_cycle if on else None) for on in (False, True)}
    off, on = (tracking_metrics(runs[k].data) for k in (False, True))
    assert on.time_to_1mm_s < 1.1 and on.converged_rms_mm < 0.1, on
    assert off.time_to_1mm_s > 1.4 and on.time_to_1mm_s < 0.75 * off.time_to_1mm_s, (off, on)
    first = next(k for k in range(1, len(betas)) if betas[k] != betas[k - 1])
    assert wait < first * scenario.dt_s < on.time_to_1mm_s   # (FSMC ≈ 0.30 s, SMC ≈ 0.77 s)
    truth = _plant_beta(STALLED_CASE)[4]
    assert abs(betas[first] - truth) < 0.1 * truth, (betas[first], truth)


def test_an_approach_refit_below_the_period_waits_one_cycle_and_is_not_off():
    scenario = load_scenario(STALLED_CASE)   # 8 ms
    runs = [tracking_metrics(simulate(ROBOT_CONFIG, with_overrides(SHIPPED, "fsmc", {"approach_refit_s": wait,
                                                                                     "approach_fit_carry": "false"}),
                                      scenario, "fsmc").data) for wait in ("0", "0.001")]
    assert runs[0].converged_rms_mm > 5.0 and runs[1].converged_rms_mm < 0.1, runs


@pytest.mark.parametrize("carry", [False, True])
def test_a_carried_fit_keeps_its_rows_and_prior_over_the_next_approach(carry):
    """At an approach's end a carried fit keeps Σ YᵀY, Σ Yᵀτ and its prior, and the next approach's rows add to
    them (the rows of each approach's own samples: those of a fresh fit fed the same samples); without carry the
    next approach's fit is that fresh one."""
    d = _approach_log(HEAVY_LINE)
    dt = load_scenario(HEAVY_LINE).dt_s
    cycles = int(0.15 / dt)
    estimate = BaseParameterEstimate(ROBOT, 15.0, 0.3, 2.5, dt, 1.6, 1.0)
    fit = ApproachFit(estimate, dt, carry)
    _feed(fit, ROBOT, d, cycles)
    first_info, first_rhs, first_rows, prior = fit.info.copy(), fit.rhs.copy(), fit.rows, fit.prior_mean.copy()
    assert first_rows >= FIT_MIN_ROWS
    fit.apply()   # β̂ takes the first approach's fit
    assert estimate.beta != prior[:5].tolist()
    second = {k: d[k][cycles:] for k in ("th2", "th5", "tau2", "tau5")}
    _feed(fit, ROBOT, second, cycles)
    fresh = ApproachFit(BaseParameterEstimate(ROBOT, 15.0, 0.3, 2.5, dt, 1.6, 1.0), dt)
    _feed(fresh, ROBOT, second, cycles)
    if carry:
        assert fit.rows == first_rows + fresh.rows
        np.testing.assert_allclose(fit.info, first_info + fresh.info, rtol=1e-12)
        np.testing.assert_allclose(fit.rhs, first_rhs + fresh.rhs, rtol=1e-12)
        assert (fit.prior_mean == prior).all()
    else:
        assert fit.rows == fresh.rows
        np.testing.assert_allclose(fit.info, fresh.info, rtol=1e-12)
        assert (fit.prior_mean[:5] == np.array(estimate.beta)).all()


def test_a_carried_fit_brings_a_heavy_tool_that_keeps_leaving_its_path_onto_it():
    """A 2 kg tool at 10 ms from rest on a 2.7× lemniscate: off its path and back several times. FSMC fitting each
    excursion alone stays within 1 mm only after ≈ 1.36 s; with the fit carried over them, ≈ 0.77 s."""
    scenario = load_scenario(REPEATED_CASE)
    assert SHIPPED.fsmc.approach_fit_carry and SHIPPED.smc.approach_fit_carry
    ends = []

    def on_cycle(k, step):
        fit = step.controller.fit
        ends.append(fit.k == 0 and fit.rows > 0)   # an approach ended and its rows were kept
    runs = {on: simulate(ROBOT_CONFIG, with_overrides(SHIPPED, "fsmc", {"approach_fit_carry": str(on).lower()}),
                         scenario, "fsmc", on_cycle=on_cycle if on else None) for on in (False, True)}
    off, on = (tracking_metrics(runs[k].data) for k in (False, True))
    assert off.time_to_1mm_s > 1.2 and on.time_to_1mm_s < 1.0 and on.converged_rms_mm < 0.1, (off, on)
    assert sum(1 for a, b in zip(ends, ends[1:]) if b and not a) >= 2   # the rows were carried more than once


@pytest.mark.parametrize("key", ["approach_fit", "mass_scaled_switching"])
def test_the_options_are_config_keys_that_take_a_boolean(key):
    assert getattr(SHIPPED.fsmc, key) is True and getattr(SHIPPED.smc, key) is True
    with pytest.raises(ConfigError, match=key):
        with_overrides(SHIPPED, "fsmc", {key: "sometimes"})
