"""Options switched on without what they build on: reported, and truly without effect.

`SlidingGains.inert` names them (check-config and the daemon's start print the lines); each claim is
held here by a closed loop: with the option's dependency off, switching the option on or off gives
the same torques bit for bit, while with the dependency on it changes them (so the check can fail).
"""
import subprocess
import sys

import numpy as np
import pytest
from support import REPEATED_CASE, STALLED_CASE

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.build import inert_options, load_controllers, with_overrides
from fivebar_rt.model import load_robot_config
from fivebar_rt.scenario import load_scenario, named_scenario
from fivebar_rt.simulate import simulate

# the shipped options that need approach_fit, in the order check-config names them
WITH_THE_FIT = ("start_wait", "approach_refit_s", "approach_fit_carry")
ROBOT_CONFIG = load_robot_config(CONFIG_DIR / "robot.yaml")
CONTROLLERS = load_controllers(CONFIG_DIR / "controllers.yaml")
# a 13 cm start with a tool at 5 ms: an approach (the fit), the path (the estimate, the preview); and
# a start on the path at rest (what the start wait is for)
APPROACH = named_scenario("fig6-line-dt5-mismatch-payload")
ON_PATH = named_scenario("fig4-circle-mismatch-payload")
SCENARIO = {"start_wait": ON_PATH, "approach_refit_s": load_scenario(STALLED_CASE),
            "approach_fit_carry": load_scenario(REPEATED_CASE)}

# (option, its "on" and "off" values, the dependency's "off" overrides)
CASES = [
    ("approach_fit", "true", "false", {"model_adaptation_per_s": "0"}),
    ("start_wait", "true", "false", {"approach_fit": "false"}),
    ("approach_refit_s", "0.2", "0", {"approach_fit": "false"}),
    ("approach_fit_carry", "true", "false", {"approach_fit": "false"}),
    ("mass_scaled_switching", "true", "false", {"model_adaptation_per_s": "0"}),
    ("model_residual_hz", "10", "0", {"model_adaptation_per_s": "0"}),
    ("model_metric_window_s", "1", "0", {"model_adaptation_per_s": "0"}),
    ("approach_decel_radps2", "20", "0", {"approach_speed_radps": "0"}),
    ("reference_preview", "true", "false", {"delay_compensation": "false", "hold_feedforward": "false",
                                            "planned_model": "false"}),
    ("planned_model", "true", "false", {"hold_model": "false"}),
]


def _torques(law: str, overrides: dict[str, str], option: str) -> np.ndarray:
    scenario = SCENARIO.get(option, APPROACH)
    run = simulate(ROBOT_CONFIG, with_overrides(CONTROLLERS, law, overrides), scenario, law)
    return np.stack([run.data["tau2"], run.data["tau5"]])


def test_the_shipped_controllers_have_no_inert_option():
    assert inert_options(CONTROLLERS) == []


@pytest.mark.parametrize("law", ["smc", "fsmc"])
@pytest.mark.parametrize("option, on, off, without", CASES, ids=[c[0] for c in CASES])
def test_an_option_without_its_dependency_is_reported_and_changes_nothing(law, option, on, off, without):
    config = with_overrides(CONTROLLERS, law, {**without, option: on})
    lines = [line for line in inert_options(config) if line.startswith(f"{law}.{option}:")]
    assert len(lines) == 1 and "has no effect without" in lines[0]
    assert not [line for line in inert_options(with_overrides(CONTROLLERS, law, {**without, option: off}))
                if line.startswith(f"{law}.{option}:")]
    on_run = _torques(law, {**without, option: on}, option)
    assert np.array_equal(on_run, _torques(law, {**without, option: off}, option))


@pytest.mark.parametrize("option, on, off, without", CASES, ids=[c[0] for c in CASES])
def test_with_its_dependency_on_the_option_acts(option, on, off, without):
    # the shipped gains have every dependency on
    on_run, off_run = _torques("fsmc", {option: on}, option), _torques("fsmc", {option: off}, option)
    assert np.abs(on_run - off_run).max() > 1e-3


def _copy_config(tmp_path, edit):
    for f in CONFIG_DIR.glob("*.yaml"):
        (tmp_path / f.name).write_text(f.read_text())
    daemon = tmp_path / "fivebar.yaml"
    daemon.write_text(daemon.read_text().replace("drive_profile: ../drivers",
                                                 f"drive_profile: {CONFIG_DIR.parent / 'drivers'}"))
    controllers = tmp_path / "controllers.yaml"
    text = controllers.read_text()
    assert edit[0] in text
    controllers.write_text(text.replace(edit[0], edit[1]))
    return daemon, controllers


def test_check_config_and_run_name_an_inert_option_and_accept_the_file(tmp_path):
    daemon, controllers = _copy_config(tmp_path, ("  approach_fit: true", "  approach_fit: false"))
    cli = [sys.executable, "-m", "fivebar_rt.cli"]
    checked = subprocess.run([*cli, "check-config", str(controllers), str(daemon)], capture_output=True, text=True,
                             timeout=120)
    assert checked.returncode == 0, checked.stderr
    notes = [line for line in checked.stdout.splitlines() if ": note: " in line]
    assert notes == [f"{f}: note: {law}.{key}: has no effect without {law}.approach_fit"
                     for f in (controllers, daemon) for law in ("smc", "fsmc") for key in WITH_THE_FIT]
    ran = subprocess.run([*cli, "run", "--sim", "--config", str(daemon), "--duration", "0.2",
                          "--socket", str(tmp_path / "s.sock")], capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stderr
    assert ran.stderr.splitlines()[:3] == [f"fivebar-rt: note: fsmc.{key}: has no effect without fsmc.approach_fit"
                                           for key in WITH_THE_FIT]
