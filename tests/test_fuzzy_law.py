"""Issue 12 §2 and §3: the normalised ṡ input of the fuzzy law and the payload estimate up to 2 kg.

Each new option at 0/off gives the laws of before bit for bit (the torques of main before them,
run from `git archive`); on, each does what docs/fuzzy.md and docs/model.md say, checked against
the model's M and the regressor computed here independently.
"""
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from support import code_as_of, torque_digest, torque_digests

from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.base import ControlOutput, JointReference, JointState
from fivebar_rt.control.build import build_controller, load_controllers, with_overrides
from fivebar_rt.control.fuzzy import paper_fuzzy
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.replay import tracking_metrics
from fivebar_rt.scenario import named_scenario, with_changes
from fivebar_rt.simulate import simulate

REPO = CONFIG_DIR.parent
BEFORE = "742556e"   # main before the options of this file
ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
ROBOT = FiveBar(ROBOT_CONFIG.robot)
SHIPPED = load_controllers(CONFIG_DIR / "controllers.yaml")
NEW_OFF = {"sdot_rate_scale": 0.0, "payload_norm_nm_per_kg": 0.0, "payload_on_path": False}

# Both trees run the gains of the old tree (the new options absent there, set off here).
CASES = [("fig5-circle-payload", "fsmc", {}), ("fig6-lemniscate-2x-dt5-mismatch-payload", "fsmc", {}),
         ("fig6-lemniscate-2x-dt5-mismatch-payload", "fsmc", {"delay_compensation": True}),
         ("fig5-line-mismatch-payload", "smc", {}),
         ("fig4-circle-2x-payload", "fsmc", {"payload_adaptation": 0.0, "friction_adaptation": 0.0,
                                              "approach_speed_radps": 0.0})]   # the paper's FSMC


def digests(source: Path, config: Path, cwd: Path) -> list[str]:
    return torque_digests(source, config, [(name, law, {**NEW_OFF, **changes}) for name, law, changes in CASES], cwd)


def test_every_new_option_off_gives_the_torques_of_before_bit_for_bit(tmp_path):
    before = code_as_of(BEFORE, tmp_path, "the code before these options")
    old, new = digests(before, before / "config", tmp_path), digests(REPO, before / "config", tmp_path)
    assert len(old) == len(CASES) and old == new
    # ... and each option, on, changes them: the comparison can fail
    base = load_controllers(before / "config" / "controllers.yaml")
    for change in ({"sdot_rate_scale": 3.0}, {"payload_norm_nm_per_kg": 0.3}, {"payload_on_path": True}):
        c = dataclasses.replace(base, fsmc=dataclasses.replace(base.fsmc, **{**NEW_OFF, **change}))
        run = simulate(ROBOT_CONFIG, c, with_changes(named_scenario(CASES[0][0]), duration_s=1.5), "fsmc",
                       compiled=False)
        assert torque_digest(run.data) != new[0], change


def _state_and_ref():
    th2, th5 = ROBOT.inverse_kinematics(0.16, 0.37)
    state = JointState(th2 + 0.004, th5 - 0.003, 0.3, -0.1)
    state.links = ROBOT.link_state(state.th2, state.th5)
    return state, JointReference(th2, th5, 0.2, 0.1, 1.0, -2.0, payload2=-0.4, payload5=0.7)


# the options of later issues off: these tests read the step at the measured state with the model's M
LATER_OFF = {"delay_compensation": False, "model_adaptation_per_s": 0, "hold_feedforward": False,
             "hold_model": False}


def _law(name="fsmc", dt=0.001, **gains):
    gains = {**LATER_OFF, **gains}
    return build_controller(name, ROBOT, with_overrides(SHIPPED, name, {k: str(v) for k, v in gains.items()}), dt)


@pytest.mark.parametrize("dt, knee", [(0.001, 1.0), (0.005, 1.0), (0.01, 4.0)])
def test_normalised_sdot_is_divided_by_the_reaching_rate_of_each_axis(dt, knee):
    """ṡ/Ṡᵢ with Ṡᵢ = c·k_f/Mᵢᵢ(q)·max(1, dt/5 ms)²: M from the model's own mass matrix at the measured
    pose, T_f from the exact Mamdani inference, independent of the law's fast path."""
    c = 2.0 * knee
    law = _law(dt=dt, sdot_rate_scale=2.0, payload_adaptation=0, friction_adaptation=0)
    g = law.gains
    state, ref = _state_and_ref()
    out = ControlOutput()
    law.update(state, ref, out)
    state.w2, state.w5 = state.w2 + 0.4 * knee, state.w5 - 0.6 * knee   # s moves: ṡ (filtered) far from 0
    law.update(state, ref, out)
    m11, _, m22, _, _ = ROBOT.mass_and_bias(state.th2, state.th5, state.w2, state.w5)
    fuzzy = paper_fuzzy()
    for sw, s, sdot, m in ((out.switch2, out.s2, out.sdot2, m11), (out.switch5, out.s5, out.sdot5, m22)):
        x = sdot / (c * g.kf_nm / m)
        assert 0.05 < abs(x) < 1.0                      # the input is in range and not negligible
        assert sw == pytest.approx(g.kf_nm * fuzzy.infer(s / g.s_range_radps, x), abs=2e-3 * g.kf_nm)
    # and the fixed Ṡ (at 10 ms: Ṡ without the dt scaling) would have given another torque: the comparison can fail
    other = out.sdot2 / g.sdot_range_radps2 if knee == 1.0 else out.sdot2 * m11 / (2.0 * g.kf_nm)
    assert abs(g.kf_nm * fuzzy.infer(out.s2 / g.s_range_radps, other) - out.switch2) > 2 * 2e-3 * g.kf_nm


PAYLOAD_GAMMA = 150.0   # the payload estimate's gain as shipped before the base-parameter estimate replaced it


def _one_payload_step(**gains):
    law = _law(payload_adaptation=PAYLOAD_GAMMA, **gains)
    state, ref = _state_and_ref()
    out = law.update(state, ref, ControlOutput())
    return law.payload, out, ref


def test_normalised_payload_step_is_the_gradient_over_one_plus_the_regressor_energy():
    plain, out, ref = _one_payload_step(payload_norm_nm_per_kg=0)
    norm = 0.3
    scaled, _, _ = _one_payload_step(payload_norm_nm_per_kg=norm)
    grad = -(out.s2 * ref.payload2 + out.s5 * ref.payload5)
    assert grad > 0                                   # this state raises the estimate (not clipped at 0)
    assert plain == pytest.approx(PAYLOAD_GAMMA * 0.001 * grad, rel=1e-12)
    energy = ref.payload2 ** 2 + ref.payload5 ** 2
    assert scaled == pytest.approx(plain / (1 + energy / norm ** 2), rel=1e-12)


def test_payload_on_path_freezes_the_estimate_off_the_path_only():
    state, ref = _state_and_ref()
    v = SHIPPED.fsmc.approach_speed_radps / SHIPPED.fsmc.lambda_per_s   # the error band |e| < v/λ
    for offset, learns in ((0.5 * v, True), (2.0 * v, False)):
        law = _law(payload_on_path=True, payload_adaptation=PAYLOAD_GAMMA)
        state.th2 = ref.th2 + offset
        speed = SHIPPED.fsmc.approach_speed_radps   # s = ė + v·tanh(λe/v): keep it inside the boundary layer
        state.w2 = ref.w2 - 0.99 * speed * math.tanh(SHIPPED.fsmc.lambda_per_s * offset / speed)
        state.links = ROBOT.link_state(state.th2, state.th5)
        s2 = ControlOutput()
        _law(payload_adaptation=0).update(state, ref, s2)
        ref.payload2, ref.payload5 = (-1.0 if s2.s2 > 0 else 1.0), 0.0   # a regressor that raises the estimate
        out = law.update(state, ref, ControlOutput())
        assert abs(out.s2) < SHIPPED.fsmc.s_range_radps and out.s2 == s2.s2
        assert (law.payload > 0.0) == learns, offset


def test_shipped_payload_bound_covers_a_2kg_tool_and_is_configurable(tmp_path):
    for name in ("smc", "fsmc"):
        assert getattr(SHIPPED, name).payload_max_kg >= 2.0
    with pytest.raises(ConfigError, match=r"fsmc.payload_norm_nm_per_kg.*\[0, 100\] N·m/kg"):
        with_overrides(SHIPPED, "fsmc", {"payload_norm_nm_per_kg": "-1"})
    with pytest.raises(ConfigError, match=r"fsmc.sdot_rate_scale.*\[0, 100\]"):
        with_overrides(SHIPPED, "fsmc", {"sdot_rate_scale": "1e3"})


def test_a_2kg_tool_is_learned_and_tracked_at_base_speed():
    """The 2 kg tool the model does not know, on the base-speed circle from rest 13 cm off (the issue's
    ranges: the reference torque on the true plant stays under 80 % of the limit). The shipped FSMC learns
    it as the base parameters' mass at P (control/adapt.py): its rise over the model's is the tool."""
    estimates = []
    scenario = with_changes(named_scenario("fig5-circle-payload"),
                            plant=dataclasses.replace(named_scenario("fig5-circle-payload").plant, payload_kg=2.0))

    bound = []

    def keep(_k, step):
        estimate = step.controller.estimate
        estimates.append(estimate.beta[4] - estimate.nominal[4])
        bound[:] = [estimate.high[4] - estimate.nominal[4]]
    run = simulate(ROBOT_CONFIG, SHIPPED, scenario, "fsmc", on_cycle=keep)
    m = tracking_metrics(run.data)
    assert m.converged_rms_mm < 0.5 and m.time_to_1mm_s <= 1.0
    assert np.mean(estimates[-1000:]) == pytest.approx(2.0, rel=0.15)
    assert max(estimates) < bound[0] - 0.1        # never held at the bound (it overshoots to 2.8 kg: docs/model.md)


@pytest.mark.parametrize("name", ["smc", "fsmc"])
def test_the_shipped_sliding_laws_keep_nothing_per_cycle(name):
    """The hot path with the new options on (ṡ normalised, normalised payload on the path): no object kept
    per cycle and nothing for the garbage collector (the measure of tests/test_rt.py)."""
    import gc

    from fivebar_rt import rt
    law = build_controller(name, ROBOT, SHIPPED, 0.001)
    state, ref = _state_and_ref()
    out = ControlOutput()

    def cycles(n):
        for i in range(n):
            state.w2 = 0.3 + 1e-4 * (i % 13)          # s and ṡ move, the estimates learn
            law.update(state, ref, out)
            law.torque_applied(out.tau2, out.tau5)

    with rt.gc_frozen():
        cycles(300)   # past the start wait (0.1 s): every path of the step has run once
        blocks, tracked = sys.getallocatedblocks(), gc.get_count()[0]
        cycles(10_000)
        assert sys.getallocatedblocks() - blocks < 20
        assert gc.get_count()[0] - tracked < 5
    assert law.estimate.beta != list(law.estimate.nominal) if law.estimate else law.payload > 0.0   # it learned
