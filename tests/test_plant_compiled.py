"""The numba-compiled plant against the pure-Python one it is compiled from."""
import dataclasses
import math
import subprocess
import sys

import pytest

from fivebar_rt.model import FiveBar, KinematicsError
from fivebar_rt.sim.plant import Plant, PlantConfig

pytest.importorskip("numba")

ROBOT = FiveBar.table1()
# Every term of the plant: scaled masses and inertias, payload, both frictions, the disturbance, sub-steps.
EVERYTHING = PlantConfig(mass_scale=1.2, inertia_scale=1.2, payload_kg=0.5, viscous_nms=0.02, coulomb_nm=0.03,
                         disturbance_nm=0.05, disturbance_hz=3.0, max_substep_s=0.0004)


def pair(config=EVERYTHING, dt=0.001):
    start = (math.radians(100), math.radians(80), 0.3, -0.2)
    return (Plant(ROBOT, config, dt, 3.82, 131072, *start, compiled=False),
            Plant(ROBOT, config, dt, 3.82, 131072, *start, compiled=True))


def pd_torques(plant, k):
    """A stiff PD around a slow wander of the reference posture: keeps the pose in the workspace."""
    r2 = math.radians(100) + 0.15 * math.sin(0.003 * k)
    r5 = math.radians(80) + 0.15 * math.cos(0.002 * k)
    return 5.0 * (r2 - plant.th2) - 0.3 * plant.w2, 5.0 * (r5 - plant.th5) - 0.3 * plant.w5


@pytest.mark.parametrize("dt", [0.001, 0.005])
def test_compiled_plant_agrees_with_pure_python_over_many_steps(dt):
    pure, fast = pair(dt=dt)
    assert pure.substeps == math.ceil(dt / 0.0004) and fast.compiled and not pure.compiled
    worst, travelled = 0.0, 0.0
    for k in range(3000):
        torques = pd_torques(pure, k)
        read = pure.step_and_read(*torques)
        assert read == pure.encoder_angles()
        read = fast.step_and_read(*torques)
        assert read == fast.encoder_angles()   # quantised inside the compiled call, as Python does
        for a, b in ((pure.th2, fast.th2), (pure.th5, fast.th5), (pure.w2, fast.w2), (pure.w5, fast.w5)):
            worst = max(worst, abs(a - b) / max(abs(a), 1e-9))
        travelled = max(travelled, abs(pure.th2 - math.radians(100)))
    assert worst <= 1e-12
    assert travelled > 0.05                       # it really moved
    assert fast.time == pytest.approx(pure.time, rel=1e-15) and fast.time == pytest.approx(3000 * dt)
    assert fast.encoder_angles() == pure.encoder_angles()


def test_compiled_plant_saturates_like_the_pure_one():
    pure, fast = pair()
    for plant in (pure, fast):
        plant.step(10.0, -10.0)
        assert (plant.tau2, plant.tau5) == (3.82, -3.82)
    assert (fast.th2, fast.w2, fast.th5, fast.w5) == pytest.approx((pure.th2, pure.w2, pure.th5, pure.w5), rel=1e-12)


def test_compiled_plant_raises_the_same_kinematics_error_when_it_leaves_the_workspace():
    messages = []
    for plant in pair(PlantConfig()):
        with pytest.raises(KinematicsError) as failure:
            for _ in range(5000):                 # full torque opens the linkage until the links cannot meet
                plant.step(3.82, -3.82)
        messages.append(str(failure.value))
    assert messages[0] == messages[1] and "do not meet" in messages[0]


def test_kinematics_error_formats_its_numbers():
    assert str(KinematicsError("circles of radius {:g} and {:g} do not meet", 0.25, 0.5)) == \
        "circles of radius 0.25 and 0.5 do not meet"
    assert str(KinematicsError("parallel singularity")) == "parallel singularity"


def test_plant_is_compiled_by_default_when_numba_is_installed():
    plant = Plant(ROBOT, PlantConfig(), 0.001, 3.82, 131072, math.radians(100), math.radians(80))
    assert plant.compiled


def test_a_compiled_plant_that_fails_to_load_falls_back_to_pure_python_with_a_warning(monkeypatch):
    import fivebar_rt.sim
    from fivebar_rt.sim import plant as plant_module

    monkeypatch.delattr(fivebar_rt.sim, "compiled")
    monkeypatch.setitem(sys.modules, "fivebar_rt.sim.compiled", None)   # its import now fails
    plant_module.compiled_available.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="compiled plant unavailable"):
            plant = Plant(ROBOT, PlantConfig(), 0.001, 3.82, 131072, math.radians(100), math.radians(80))
        assert not plant.compiled
        plant.step(0.1, -0.1)
        assert plant.w2 > 0.0
    finally:
        plant_module.compiled_available.cache_clear()


def test_simulation_runs_the_same_with_either_plant():
    from fivebar_rt.config import CONFIG_DIR
    from fivebar_rt.control.build import load_controllers
    from fivebar_rt.model import load_robot_config
    from fivebar_rt.scenario import named_scenario
    from fivebar_rt.simulate import simulate

    robot, controllers = load_robot_config(CONFIG_DIR / "robot.yaml"), load_controllers(CONFIG_DIR / "controllers.yaml")
    scenario = dataclasses.replace(named_scenario("fig5-circle-mismatch"), duration_s=0.5)
    pure = simulate(robot, controllers, scenario, "fsmc", compiled=False).data
    fast = simulate(robot, controllers, scenario, "fsmc", compiled=True).data
    for name in ("th2", "th5", "x", "y", "tau2", "tau5"):
        assert fast[name] == pytest.approx(pure[name], rel=1e-12, abs=1e-15), name
    assert abs(pure["x"][-1] - pure["x"][0]) > 1e-3     # the robot moved from its start


def test_the_daemon_path_does_not_import_numba():
    code = ("import sys, fivebar_rt, fivebar_rt.cli, fivebar_rt.loop, fivebar_rt.cycle, fivebar_rt.sim.plant, "
            "fivebar_rt.simulate; print('numba' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert result.stdout.strip() == "False"
