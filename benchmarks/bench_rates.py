"""The loop rates each law's shipped gains hold on the daemon's path (issue 12 §6).

    .venv/bin/python benchmarks/bench_rates.py [--laws ctc,smc,fsmc] [--rates 100,125,...] [--predictor on|off|config]
    .venv/bin/python benchmarks/bench_rates.py --cost [--samples 20000]   # the predictor's cost per step

For each law and loop rate, the offline closed loop (`fivebar_rt.simulate`, dt = 1/rate, the
one-period torque delay and encoder quantisation of the daemon) tracks config/fivebar.yaml's path
from its start, at rest, through its ramp, for 4 s on two plants: the daemon's `sim.plant`
(nominal) and the paper's mismatch (masses and inertias ×1.2, viscous 0.005 N·m·s, Coulomb
0.05 N·m). A rate passes when, on both, the error over the second half has RMS ≤ 1 mm, the error
never exceeds safety.following_error_m (what the daemon would trip on), and there is no limit cycle:
the torque variation (Σ|ΔT| per second, second half) is within 2× of the same law's at 1 kHz.
The stable range is the run of passing rates around 1 kHz; config/controllers.yaml's
`stable_rate_hz` records it and the daemon refuses a loop.rate_hz outside it.
"""
from __future__ import annotations

import argparse
import dataclasses

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.build import CONTROLLER_NAMES, load_controllers
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.model import load_robot_config
from fivebar_rt.replay import task_error_m, tracking_metrics
from fivebar_rt.scenario import ScenarioConfig, StartConfig
from fivebar_rt.sim.plant import PlantConfig
from fivebar_rt.simulate import SimulationDiverged, simulate

RATES = (100, 125, 150, 175, 200, 250, 300, 400, 500, 667, 1000, 2000, 4000)
MISMATCH = PlantConfig(mass_scale=1.2, inertia_scale=1.2, viscous_nms=0.005, coulomb_nm=0.05)
RMS_MAX_MM, VARIATION_MAX = 1.0, 2.0


def case(controllers, robot, daemon, law, rate, plant):
    """(rms mm, max mm, torque variation N·m/s) of one run; inf for a diverged one."""
    scenario = ScenarioConfig(name=f"daemon-path-{rate:g}Hz", path=daemon.trajectory.path, start=StartConfig(),
                              dt_s=1.0 / rate, duration_s=4.0, plant=plant)
    try:
        run = simulate(robot, controllers, scenario, law)
    except SimulationDiverged:
        return float("inf"), float("inf"), float("inf")
    m = tracking_metrics(run.data)
    return m.converged_rms_mm, float(task_error_m(run.data).max() * 1e3), m.chattering_nm_per_s


def with_predictor(controllers, mode):
    if mode == "config":
        return controllers
    on = mode == "on"
    return dataclasses.replace(controllers, **{law: dataclasses.replace(getattr(controllers, law), delay_compensation=on)
                                               for law in CONTROLLER_NAMES})


def sweep(controllers, robot, daemon, laws, rates):
    """{law: [(rate, passed, worst rms, worst max, variation ratio)]} and {law: (min, max) stable range}."""
    table, ranges = {}, {}
    limit_mm = daemon.safety.following_error_m * 1e3
    plants = (daemon.sim.plant, MISMATCH)
    for law in laws:
        base = [case(controllers, robot, daemon, law, 1000, p)[2] for p in plants]
        rows = []
        for rate in rates:
            runs = [case(controllers, robot, daemon, law, rate, p) for p in plants]
            rms, peak = max(r[0] for r in runs), max(r[1] for r in runs)
            ratio = max(r[2] / b for r, b in zip(runs, base))
            passed = rms <= RMS_MAX_MM and peak <= limit_mm and ratio <= VARIATION_MAX
            rows.append((rate, passed, rms, peak, ratio))
        table[law] = rows
        ok = [r[0] for r in rows if r[1]]
        if 1000 in ok:   # the contiguous run of passing rates that holds the default 1 kHz
            i = [r[0] for r in rows].index(1000)
            lo = hi = i
            while lo > 0 and rows[lo - 1][1]:
                lo -= 1
            while hi < len(rows) - 1 and rows[hi + 1][1]:
                hi += 1
            ranges[law] = (rows[lo][0], rows[hi][0])
        else:
            ranges[law] = None
    return table, ranges


def cost(controllers, robot_config, samples):
    """Control step µs (median, p99) per law with the predictor off and on, timed in the same rounds
    (bench_control.py's method and inputs: the measured angles of a closed loop on fig4-circle-mismatch)."""
    from bench_control import replayed_step, timed

    from fivebar_rt.scenario import named_scenario

    scenario = named_scenario("fig4-circle-mismatch")
    rows = []
    for law in CONTROLLER_NAMES:
        for mode in ("off", "on"):
            one = replayed_step(robot_config, with_predictor(controllers, mode), scenario, law)
            rows.append((f"{law}, predictor {mode}", one))
    results = timed(rows, samples, 5)
    print("| control step | median (µs) | p99 (µs) |\n|---|---|---|")
    for name, _ in rows:
        print(f"| {name} | {results[name][0]:.2f} | {results[name][1]:.2f} |")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--laws", default=",".join(CONTROLLER_NAMES))
    parser.add_argument("--rates", default=",".join(str(r) for r in RATES))
    parser.add_argument("--predictor", choices=("config", "on", "off"), default="config",
                        help="delay_compensation as configured, or on/off for every law")
    parser.add_argument("--cost", action="store_true", help="time the control step with the predictor off and on")
    parser.add_argument("--samples", type=int, default=20000)
    args = parser.parse_args(argv)
    if args.cost:
        return cost(load_controllers(CONFIG_DIR / "controllers.yaml"), load_robot_config(CONFIG_DIR / "robot.yaml"),
                    args.samples)
    daemon = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    controllers = with_predictor(load_controllers(CONFIG_DIR / "controllers.yaml"), args.predictor)
    robot = load_robot_config(CONFIG_DIR / "robot.yaml")
    laws, rates = args.laws.split(","), [float(r) for r in args.rates.split(",")]
    table, ranges = sweep(controllers, robot, daemon, laws, rates)
    print(f"predictor: {args.predictor}; pass = RMS ≤ {RMS_MAX_MM:g} mm and max ≤ "
          f"{daemon.safety.following_error_m * 1e3:g} mm on both plants, torque variation ≤ {VARIATION_MAX:g}× 1 kHz's")
    print("| law | rate (Hz) | dt (ms) | worst RMS (mm) | worst max (mm) | variation / 1 kHz | pass |")
    print("|---|---|---|---|---|---|---|")
    for law, rows in table.items():
        for rate, passed, rms, peak, ratio in rows:
            print(f"| {law} | {rate:g} | {1e3 / rate:.3g} | {rms:.3f} | {peak:.2f} | {ratio:.2f} | {'yes' if passed else 'no'} |")
    for law, r in ranges.items():
        print(f"{law}: stable_rate_hz: " + (f"[{r[0]:g}, {r[1]:g}]" if r else "none (fails at 1 kHz)"))


if __name__ == "__main__":
    main()
