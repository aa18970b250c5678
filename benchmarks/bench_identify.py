"""Identification from simulated logs of plants drawn from the ranges identify is built for.

    python benchmarks/bench_identify.py [--cases 8] [--seed 13] [--controller fsmc]

Each case draws a plant off the nominal robot: masses ×U(1.2, 1.4), inertias ×U(1.2, 1.4),
Coulomb U(0.02, 0.15) N·m, viscous U(0, 0.02) N·m·s/rad, tool U(0, 1) kg. It logs 15 s of the
`excite` scenario without the tool and 15 s with it (30 s of motion in all), under the default
controller built on the nominal model, then:

- identifies the tool-free log (the baseline) and the tool log with `--baseline`: base
  parameters and friction of the tool log against the truth, the payload against the tool;
- runs computed torque on an unseen path of that plant (fig4-lemniscate-2x, 4 s) with the
  nominal model and with the identified one: the ratio of their converged RMS errors;
- times `identify_logs` of one 30 s log (CPU time of this process: one core).

Targets (issue 13): friction and payload within 10 % or 0.01 abs, base parameters within 5 %,
RMS ratio ≤ 0.2, identify of 30 s ≤ 10 s.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fivebar_rt import identify as ident  # noqa: E402
from fivebar_rt.config import CONFIG_DIR  # noqa: E402
from fivebar_rt.control.build import load_controllers  # noqa: E402
from fivebar_rt.model import load_robot_config  # noqa: E402
from fivebar_rt.model import regressor as reg  # noqa: E402
from fivebar_rt.replay import tracking_metrics  # noqa: E402
from fivebar_rt.scenario import load_scenario, with_changes  # noqa: E402
from fivebar_rt.sim.plant import PlantConfig  # noqa: E402
from fivebar_rt.simulate import simulate, write_log  # noqa: E402

ROBOT = load_robot_config(CONFIG_DIR / "robot.yaml")
CONTROLLERS = load_controllers(CONFIG_DIR / "controllers.yaml")


def draw(rng) -> PlantConfig:
    return PlantConfig(mass_scale=rng.uniform(1.2, 1.4), inertia_scale=rng.uniform(1.2, 1.4),
                       coulomb_nm=rng.uniform(0.02, 0.15), viscous_nms=rng.uniform(0.0, 0.02),
                       payload_kg=rng.uniform(0.0, 1.0))


def log_run(scenario, controller, path):
    run = simulate(ROBOT, CONTROLLERS, scenario, controller)
    write_log(run, ROBOT, CONTROLLERS, path, overwrite=True)


def close(estimate, truth, rel, abs_tol):
    return abs(estimate - truth) <= max(rel * abs(truth), abs_tol)


def case(plant: PlantConfig, controller: str, tmp: Path, seconds: float = 15.0):
    excite = load_scenario("excite")
    free = tmp / "free.mcap"
    tool = tmp / "tool.mcap"
    log_run(with_changes(excite, plant=dataclasses.replace(plant, payload_kg=0.0), duration_s=seconds), controller, free)
    log_run(with_changes(excite, plant=plant, duration_s=seconds), controller, tool)
    _, baseline = ident.identify_logs([free])
    result, identified = ident.identify_logs([tool], baseline=baseline)
    truth_params = ROBOT.robot.scaled(plant.mass_scale, plant.inertia_scale, payload_kg=plant.payload_kg)
    truth = reg.base_parameters(truth_params)
    base_err = np.abs(result.base - truth) / np.abs(truth)
    fr = result.friction
    friction = [(fr.viscous_nms[0], plant.viscous_nms), (fr.viscous_nms[1], plant.viscous_nms),
                (fr.coulomb_nm[0], plant.coulomb_nm), (fr.coulomb_nm[1], plant.coulomb_nm)]
    payload, _ = ident.payload_from_baseline(result, baseline.robot)
    unseen = with_changes(load_scenario("fig4-lemniscate-2x"), plant=plant)
    nominal = tracking_metrics(simulate(ROBOT, CONTROLLERS, unseen, "ctc").data).converged_rms_mm
    model = tracking_metrics(simulate(ROBOT, CONTROLLERS, unseen, "ctc", model_config=identified).data).converged_rms_mm
    return dict(base_err=base_err, friction=friction, payload=(payload, plant.payload_kg), cond=result.condition,
                cv=result.cv_rms_residual_nm, nominal_mm=nominal, identified_mm=model,
                ok_base=bool(np.all(base_err <= 0.05)),
                ok_friction=all(close(e, t, 0.10, 0.01) for e, t in friction),
                ok_payload=close(payload, plant.payload_kg, 0.10, 0.01),
                ok_ratio=model <= 0.2 * nominal)


def timing(tmp: Path, controller: str) -> tuple[float, float]:
    path = tmp / "30s.mcap"
    log_run(with_changes(load_scenario("excite"), plant=PlantConfig(mass_scale=1.3, inertia_scale=1.3,
                                                                     coulomb_nm=0.08, viscous_nms=0.01)),
            controller, path)
    cpu, wall = time.process_time(), time.perf_counter()
    ident.identify_logs([path])
    return time.process_time() - cpu, time.perf_counter() - wall


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=8)
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--controller", default=CONTROLLERS.default)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    print("| case | masses | inertias | Coulomb | viscous | tool | cond | worst base err | friction est. (v2 v5 c2 c5) "
          "| payload est. | CTC RMS nominal → identified (mm) | ok |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    passed, worst = 0, []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for i in range(args.cases):
            plant = draw(rng)
            r = case(plant, args.controller, tmp)
            ok = r["ok_base"] and r["ok_friction"] and r["ok_payload"] and r["ok_ratio"]
            passed += ok
            worst.append(r["base_err"])
            fr = " ".join(f"{e:.4f}" for e, _ in r["friction"])
            print(f"| {i} | {plant.mass_scale:.3f} | {plant.inertia_scale:.3f} | {plant.coulomb_nm:.4f} | "
                  f"{plant.viscous_nms:.4f} | {plant.payload_kg:.3f} | {r['cond']:.1f} | {r['base_err'].max():.2%} ({reg.BASE_NAMES[int(np.argmax(r['base_err']))].split('_')[0]}) | "
                  f"{fr} | {r['payload'][0]:.4f} | {r['nominal_mm']:.4f} → {r['identified_mm']:.4f} "
                  f"({r['identified_mm'] / r['nominal_mm']:.3f}×) | "
                  f"{'yes' if ok else 'NO: ' + ','.join(k[3:] for k in r if k.startswith('ok_') and not r[k])} |",
                  flush=True)
        cpu, wall = timing(tmp, args.controller)
    print(f"\n{passed}/{args.cases} cases meet every target; worst base-parameter error per parameter: "
          + ", ".join(f"{n.split('_')[0]} {e:.2%}" for n, e in zip(reg.BASE_NAMES, np.max(worst, axis=0))))
    print(f"identify of a 30 s, 1 kHz log: {cpu:.2f} s CPU ({wall:.2f} s wall)")
    return 0 if passed == args.cases else 1


if __name__ == "__main__":
    sys.exit(main())
