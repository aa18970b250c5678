"""Offline closed loop: the robot's dynamics as the plant, no bus, no clock.

Timing matches the daemon (docs/architecture.md §5): the torque computed from the samples
of cycle k acts during cycle k+1, and the controller sees quantised encoder
angles only.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .control.build import ControllersConfig, build_controller
from .cycle import ControlStep
from .model import FiveBar, KinematicsError, RobotConfig
from .scenario import ScenarioConfig
from .sim.plant import Plant
from .trajectory import JointTrajectory, Path, TrajectoryError, check_point, check_workspace, joint_trajectory

RECORDED = ("t", "th2", "th5", "w2", "w5", "th2_ref", "th5_ref", "x", "y", "x_ref", "y_ref",
            "tau2", "tau5", "s2", "s5", "sdot2", "sdot5", "saturated",
            "w2_ref", "w5_ref", "a2_ref", "a5_ref")   # the reference derivatives: for write_log


class SimulationDiverged(RuntimeError):
    """The closed loop drove the simulated robot out of its workspace."""


@dataclass
class SimulationRun:
    scenario: ScenarioConfig
    controller: str
    data: dict[str, np.ndarray]
    wall_s: float

    @property
    def realtime_factor(self) -> float:
        return self.scenario.duration_s / self.wall_s


def start_state(robot: FiveBar, scenario: ScenarioConfig, trajectory: JointTrajectory) -> tuple[float, float, float, float]:
    """(th2, th5, w2, w5) the plant starts in, checked against the workspace."""
    from .control.base import JointReference
    ref = trajectory.reference(0.0, JointReference())
    x0, y0 = ref.x + scenario.start.offset_m[0], ref.y + scenario.start.offset_m[1]
    reason = check_point(robot, x0, y0, scenario.singularity_margin)
    if reason:
        raise TrajectoryError(f"scenario {scenario.name}: start point ({x0:.4f}, {y0:.4f}) m is {reason}")
    th2, th5 = robot.inverse_kinematics(x0, y0)
    if scenario.start.at_rest:
        return th2, th5, 0.0, 0.0
    return th2, th5, ref.w2, ref.w5


def simulate(robot_config: RobotConfig, controllers: ControllersConfig, scenario: ScenarioConfig,
             controller_name: str, progress=None, on_cycle=None, compiled: bool | None = None,
             model_config: RobotConfig | None = None) -> SimulationRun:
    """Run one scenario; `progress(fraction)` is called now and then, `on_cycle(k, step)` every cycle.

    `compiled`: the plant's integrator in numba (`Plant`'s default: when installed) or pure Python.
    `model_config`: the robot the controllers' model is (`simulate --model`, e.g. an identified one,
    with its friction); None = the plant's nominal robot `robot_config`, as before."""
    robot = FiveBar(robot_config.robot)
    model = FiveBar.from_config(model_config if model_config is not None else robot_config)
    motors, dt = robot_config.motors, scenario.dt_s
    path = Path(scenario.path)
    check_workspace(robot, path, scenario.singularity_margin, scenario.duration_s)
    trajectory = joint_trajectory(robot, path, dt)
    plant = Plant(robot, scenario.plant, dt, motors.peak_torque_nm, motors.encoder_counts_per_rev,
                  *start_state(robot, scenario, trajectory), compiled=compiled)
    controller = build_controller(controller_name, model, controllers, dt)
    step = ControlStep(model, controller, joint_trajectory(model, path, dt), dt, controllers.estimator.velocity_bandwidth_hz,
                       motors.torque_limit_nm)

    cycles = int(round(scenario.duration_s / dt)) + 1
    rows: list[tuple] = []   # one tuple per cycle in RECORDED's order: half the cost of a store per column
    record = rows.append
    state, ref = step.state, step.ref
    advance = plant.step_and_read
    th2, th5 = plant.encoder_angles()
    applied2 = applied5 = 0.0
    report_every = max(1, cycles // 20)
    started = time.perf_counter()
    t = 0.0
    try:
        for k in range(cycles):
            t = k * dt
            out = step.compute(t, th2, th5)   # (compiled, a C call: simulate.pxd)
            if not step.finite:                      # where the daemon's guard stops (BAD_TORQUE, ...)
                raise SimulationDiverged(f"scenario {scenario.name} with {controller_name}: NaN or infinite "
                                         f"angle, reference or torque at t = {t:.3f} s (T2 = {out.tau2}, "
                                         f"T5 = {out.tau5})")
            record((t, th2, th5, state.w2, state.w5, ref.th2, ref.th5, step.x, step.y, ref.x, ref.y,
                    out.tau2, out.tau5, out.s2, out.s5, out.sdot2, out.sdot5, step.saturated,
                    ref.w2, ref.w5, ref.a2, ref.a5))
            th2, th5 = advance(applied2, applied5)   # last cycle's torque acts now: one period of delay
            applied2, applied5 = out.tau2, out.tau5
            if on_cycle is not None:
                on_cycle(k, step)
            if progress is not None and k % report_every == 0:
                progress(k / cycles)
    except KinematicsError as exc:
        raise SimulationDiverged(f"scenario {scenario.name} with {controller_name}: the robot left the "
                                 f"workspace at t = {t:.3f} s ({exc})") from None
    wall = time.perf_counter() - started
    if progress is not None:
        progress(1.0)
    data = dict(zip(RECORDED, np.array(rows, dtype=float).reshape(-1, len(RECORDED)).T.copy()))
    data["saturated"] = data["saturated"].astype(np.int64)
    return SimulationRun(scenario, controller_name, data, wall)


def log_config(run: SimulationRun, robot_config: RobotConfig, controllers: ControllersConfig,
               plant_robot: RobotConfig | None = None) -> dict:
    """The resolved configuration a simulate log attaches (`replay --rerun` rebuilds the run from it).
    `robot` is the controllers' model; `plant_robot`, when the plant's nominal robot differs from it
    (`simulate --model`), that one (the scenario's plant section scales it)."""
    from .config import load_yaml
    from .control.fuzzy import PAPER_CONFIG
    # `fuzzy`: the sets and rules FSMC was built from (build_controller reads config/fuzzy.yaml)
    config = {"kind": "simulate", "controller": run.controller, "robot": robot_config,
              "controllers": controllers, "scenario": run.scenario, "fuzzy": load_yaml(PAPER_CONFIG)}
    if plant_robot is not None:
        config["plant_robot"] = plant_robot
    return config


def write_log(run: SimulationRun, robot_config: RobotConfig, controllers: ControllersConfig, path, *,
              overwrite: bool = False, plant_robot: RobotConfig | None = None, **writer_options) -> list:
    """Write the run's cycles to MCAP in the daemon's record layout (`fivebar_rt.log`), synchronously.

    Every cycle is phase TRACK, `cycle` = k, `t` from the run. What the simulator has no
    value for: drive torque and the timing fields NaN, statuswords 0; `flags` carries the
    phase and the saturation bits. The config attachment holds robot, controllers,
    scenario and controller name. Returns the file(s) written.
    """
    import math
    import socket

    from . import __version__
    from .log import CYCLE_FIELD_NAMES, DirectLogWriter, Phase, phase_flags

    d, dt = run.data, run.scenario.dt_s
    n = len(d["t"])
    nan, zero = [math.nan] * n, [0] * n
    track = phase_flags(Phase.TRACK)
    derived = {  # field -> its column (lists: struct.pack wants Python numbers)
        "cycle": range(n),
        "flags": [track | int(s) for s in np.asarray(d["saturated"], dtype=np.int64).tolist()],
        "statusword2": zero, "statusword5": zero,
        "tau2_actual": nan, "tau5_actual": nan,
        "wake_late_us": nan, "wait_us": nan, "compute_us": nan, "cycle_us": nan,
    }
    columns = [derived[f] if f in derived else np.asarray(d[f], dtype=float).tolist() for f in CYCLE_FIELD_NAMES]
    metadata = {"version": __version__, "host": socket.gethostname(),
                "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "rate_hz": f"{1.0 / dt:g}",
                "controller": run.controller, "scenario": run.scenario.name, "source": "fivebar-rt simulate"}
    robot = FiveBar(robot_config.robot)
    writer_options.setdefault("linkage", (robot.geometry, robot.assembly))   # /fivebar/scene, as the daemon's
    writer = DirectLogWriter(path, log_config(run, robot_config, controllers, plant_robot), metadata, 1.0 / dt,
                             overwrite=overwrite, **writer_options)
    with writer:
        writer.event(0, 0.0, "info", f"simulated: scenario {run.scenario.name}, controller {run.controller}, "
                                     f"dt = {dt * 1e3:g} ms, {run.scenario.duration_s:g} s")
        writer.event(0, 0.0, "state", f"tracking {run.scenario.path.kind}")
        write = writer.write_cycle
        for values in zip(*columns):
            write(values)
        if n:
            writer.event(n - 1, float(d["t"][-1]), "state", "stopped: duration reached")
    return writer.paths
