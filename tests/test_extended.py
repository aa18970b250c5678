"""The extended matrix: its case syntax and ranges, its sample, the motors-can-carry screen, and the new
`polyline` path kind (C2-blended corners)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fivebar_rt import matrix
from fivebar_rt.config import ConfigError, from_mapping
from fivebar_rt.control.base import JointReference
from fivebar_rt.extended import Case, case_name, load_cases, parse_case, sample
from fivebar_rt.model import FiveBar
from fivebar_rt.scenario import case_scenario, load_scenario
from fivebar_rt.sim.integrator import Forces, motor_accelerations
from fivebar_rt.trajectory import JointTrajectory, PathConfig
from fivebar_rt.trajectory import Path as TaskPath

ROOT = Path(__file__).resolve().parents[1]
RECT = dict(kind="polyline", waypoints_m=[[0.10, 0.33], [0.20, 0.33], [0.20, 0.40], [0.10, 0.40]],
            corner_blend_m=0.015, period_s=3.0)


# --- the case syntax ------------------------------------------------------------------------------------
def test_a_case_reads_with_or_without_units_and_its_name_reads_back_to_it():
    case = parse_case("dt=7ms,speed=2.3,payload=1.7kg,path=rectangle,aspect=0.8,corner=12,start=fig6,dir=45deg")
    assert (case.dt_ms, case.speed, case.payload_kg, case.corner_mm, case.dir_deg) == (7.0, 2.3, 1.7, 12.0, 45.0)
    assert case_name(case) == ("path=rectangle,aspect=0.8,corner=12mm,start=fig6,dir=45deg,dt=7ms,speed=2.3x,"
                               "payload=1.7kg")
    assert parse_case(case_name(case)) == case
    for c in sample(40, 3):
        assert parse_case(case_name(c)) == c


@pytest.mark.parametrize("text, message", [
    ("dt=12ms", r"--case: dt: expected a control period in \[1, 10\] ms, got 12"),
    ("speed=0.5", r"--case: speed: expected a speed factor in \[1, 3\] ×, got 0.5"),
    ("payload=2.5kg", r"--case: payload: expected a payload in \[0, 2\] kg, got 2.5"),
    ("coulomb=0.2Nm", r"--case: coulomb: expected a Coulomb friction in \[0, 0.15\] N·m, got 0.2"),
    ("mass=1.5", r"--case: mass: expected a mass scale in \[0.8, 1.4\] ×, got 1.5"),
    ("path=circle,aspect=0.7", r"--case: aspect: not used by path=circle, start=fig4: leave it out"),
    ("path=square", r"--case: path: expected one of 'circle', 'line', 'lemniscate', 'rectangle', got 'square'"),
    ("path=rectangle,size=20mm,aspect=0.5,corner=11mm", r"--case: corner: expected at most half the shorter side \(10 mm\)"),
    ("payload_kg=2.5", r"--case: payload_kg: expected a payload"),   # a field's own name is named as given
    ("dt=", r"--case: dt: expected a value after '='"),
    ("path=line,corner=10", r"--case: corner: not used by path=line, start=fig4: leave it out"),   # at its default
    ("path=circle,dir=0deg", r"--case: dir: not used by path=circle, start=fig4: leave it out"),
    ("wind=3", r"--case: wind: expected key=value with a key among path, x, y"),
    ("dt=2ms,dt=3ms", r"--case: dt: given twice"),
])
def test_a_case_outside_the_ranges_is_one_line_naming_the_key(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_case(text)


def test_a_case_file_takes_texts_and_mappings(tmp_path):
    f = tmp_path / "cases.yaml"
    f.write_text("- dt=7ms,speed=2.3\n- {path: line, angle_deg: 90, payload_kg: 1.2}\n")
    assert [case_name(c) for c in load_cases(f)] == ["path=circle,dt=7ms,speed=2.3x",
                                                     "path=line,angle=90deg,payload=1.2kg"]
    f.write_text("- {path: line, dt_ms: 0.5}\n")
    with pytest.raises(ConfigError, match=r"cases\.yaml\[0\]: dt_ms: expected a control period in \[1, 10\] ms"):
        load_cases(f)


def test_the_sample_is_deterministic_and_covers_every_range_by_strata():
    a, b = sample(60, 12), sample(60, 12)
    assert a == b and a != sample(60, 13)
    dts = sorted(c.dt_ms for c in a)
    assert dts[0] == 1.0 and dts[-1] == 10.0 and len(set(dts)) == 10   # the integer periods, all of them
    speeds = np.array([c.speed for c in a])
    # a Latin hypercube puts one draw in each sixtieth of [1, 3], so 15 in each quarter (± the rounding to 0.1)
    quarters = np.histogram(speeds, bins=[0.0, 1.47, 1.97, 2.47, 4.0])[0]
    assert speeds.min() <= 1.05 and speeds.max() >= 2.95 and quarters.min() >= 12 and quarters.max() <= 18, quarters
    assert {c.path for c in a} == {"circle", "line", "lemniscate", "rectangle"}
    assert {c.start for c in a} == {"fig4", "fig5", "fig6"}


def test_a_case_is_a_scenario_and_uses_the_paper_mechanisms():
    s = load_scenario("path=line,angle=90deg,size=40mm,start=fig5,dir=180deg,dt=4ms,speed=2,payload=1.5kg,"
                      "mass=1.3,inertia=0.9,coulomb=0.1,viscous=0.01")
    assert s.name == ("path=line,size=40mm,angle=90deg,start=fig5,dir=180deg,dt=4ms,speed=2x,payload=1.5kg,mass=1.3x,"
                      "inertia=0.9x,coulomb=0.1Nm,viscous=0.01Nms")
    assert s.dt_s == pytest.approx(0.004) and s.duration_s == 4.0 and s.path.ramp_s == 0.5   # paper.yaml's fig5
    assert s.path.start_m == pytest.approx((0.155, 0.325)) and s.path.end_m == pytest.approx((0.155, 0.405))
    assert s.start.offset_m == pytest.approx((-0.13, 0.0)) and s.start.at_rest
    p = s.plant
    assert (p.payload_kg, p.mass_scale, p.inertia_scale, p.coulomb_nm, p.viscous_nms) == (1.5, 1.3, 0.9, 0.1, 0.01)


# --- what the motors can carry -------------------------------------------------------------------------
def test_the_reference_torque_makes_the_true_plant_follow_the_reference():
    """Independent of reference_torque_peak's sum: the plant's own equations of motion (with its friction),
    driven by that torque at the reference state, give the reference's acceleration."""
    case = parse_case("path=circle,size=40mm,speed=2,payload=1.2kg,mass=1.3,inertia=0.85,coulomb=0.12,viscous=0.02")
    scenario = case_scenario(case)
    config = matrix.robot_config()
    peak, when = matrix.reference_torque_peak(config, scenario)
    p = scenario.plant
    true = FiveBar(config.robot.scaled(p.mass_scale, p.inertia_scale, payload_kg=p.payload_kg))
    ref = JointTrajectory(true, TaskPath(scenario.path)).reference(when, JointReference())
    m11, m12, m22, h2, h5 = true.mass_and_bias(ref.th2, ref.th5, ref.w2, ref.w5)
    eps = p.coulomb_smoothing_radps
    t2 = m11 * ref.a2 + m12 * ref.a5 + h2 + p.viscous_nms * ref.w2 + p.coulomb_nm * math.tanh(ref.w2 / eps)
    t5 = m12 * ref.a2 + m22 * ref.a5 + h5 + p.viscous_nms * ref.w5 + p.coulomb_nm * math.tanh(ref.w5 / eps)
    assert max(abs(t2), abs(t5)) == pytest.approx(peak, rel=1e-12)
    forces = Forces(p.viscous_nms, p.coulomb_nm, eps, 0.0, 1.0)
    a2, a5 = motor_accelerations(true.geometry, true.inertia, true.assembly, forces, ref.th2, ref.th5, ref.w2, ref.w5,
                                 t2, t5, 0.0)
    assert (a2, a5) == pytest.approx((ref.a2, ref.a5), rel=1e-9, abs=1e-9)
    # and the payload raises it: the same path without one needs less
    light = matrix.reference_torque_peak(config, case_scenario(parse_case("path=circle,size=40mm,speed=2")))[0]
    assert light < peak - 0.3


def test_a_case_the_motors_cannot_carry_is_refused_and_one_they_can_is_kept():
    heavy = parse_case("path=circle,size=70mm,speed=3,payload=2kg,mass=1.4,inertia=1.4")
    with pytest.raises(ConfigError, match=r"left out of the matrix: motors: the reference needs [0-9.]+ N·m at "
                                          r"t = [0-9.]+ s > 3\.04 N·m \(80% of the limit\)"):
        matrix.check_cases([heavy])
    assert matrix.check_cases(["path=circle,size=40mm,speed=1.5,payload=0.5kg"]) == [
        "path=circle,size=40mm,speed=1.5x,payload=0.5kg"]


def test_a_start_the_workspace_refuses_is_turned_to_the_nearest_it_allows():
    # straight up from the top of a circle at y = 0.4 m: 13 cm above is beyond the reach with margin
    case = parse_case("path=circle,y=380mm,size=20mm,angle=90deg,start=fig5,dir=90deg")
    robot = FiveBar(matrix.robot_config().robot)
    assert "start (0.155, 0.530) m out of reach" in matrix._start_reason(robot, case_scenario(case))
    result = matrix.screen(case)
    assert result.reason == ""
    turned = parse_case(result.name)
    assert turned.dir_deg % 15 == 0 and turned.dir_deg != 90.0
    assert matrix._start_reason(robot, case_scenario(turned)) is None
    # no nearer direction would do: every one closer to 90° than the chosen one is refused
    gap = min(abs(turned.dir_deg - 90.0), 360 - abs(turned.dir_deg - 90.0))
    for d in np.arange(90.0 - gap + 15, 90.0 + gap, 15.0):
        assert matrix._start_reason(robot, case_scenario(Case(**{**case.__dict__, "dir_deg": d % 360}))) is not None
    assert case_name(turned) == case_name(case).replace("dir=90deg", f"dir={turned.dir_deg:g}deg")


def test_the_benchmark_refuses_a_case_outside_the_ranges_in_one_line():
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", "--case", "dt=12ms", "--workers", "1"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "paper_benchmark: error: --case: dt: expected a control period in [1, 10] ms, got 12"]


def test_a_case_given_twice_is_refused_in_one_line_whatever_its_spelling(tmp_path):
    """A repeat would run twice and count twice in the medians and the worst-case ratios."""
    with pytest.raises(ConfigError, match=r"^--case: path=circle,dt=7ms: given twice \(cases 1 and 3\): "
                                          r"expected each case once$"):
        matrix.check_cases(["path=circle,dt=7ms", "path=line,speed=2", "dt=7ms,path=circle"])
    cases = tmp_path / "cases.yaml"
    cases.write_text("- path=line,speed=2\n- {path: line, speed: 2.0}\n")
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", "--cases", str(cases), "--controllers",
                           "fsmc", "--no-write"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "paper_benchmark: error: --cases: path=line,speed=2x: given twice (cases 1 and 2): expected each case once"]


def test_the_benchmark_refuses_a_gain_outside_its_range_in_one_line_before_running():
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", "--case", "dt=5ms", "--controllers", "fsmc",
                           "--set", "fsmc.sdot_range_radps2=1e12", "--no-write"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "paper_benchmark: error: --set: fsmc.sdot_range_radps2: expected a positive normalisation range of ṡ "
        "in (0, 1e+06] rad/s², got 1000000000000.0"]


# --- the polyline path ----------------------------------------------------------------------------------
def test_a_polyline_is_c2_its_derivatives_match_finite_differences_and_it_passes_its_sides():
    path = TaskPath(from_mapping(PathConfig, RECT, "test"))
    h = 2e-5
    t = np.arange(0.0, 3.0, h)
    s = np.array([path.sample(x) for x in t])
    x, y, vx, vy, ax, ay = s.T
    # derivatives against central differences of the samples (independent of the formulas)
    assert np.abs(np.gradient(x, h) - vx)[1:-1].max() < 1e-6
    assert np.abs(np.gradient(vx, h) - ax)[1:-1].max() < 1e-3 * np.abs(ax).max()
    assert np.abs(np.gradient(vy, h) - ay)[1:-1].max() < 1e-3 * np.abs(ay).max()
    # C2: no step in acceleration anywhere; one sample's change is bounded by the jerk (6·|Δe_x|·σ̇³/(2d)²·h)
    rate = 0.34 / 3.0                                     # perimeter / period: σ̇ in m/s
    peak = 1.5 / (2 * 0.015) * rate ** 2     # the blends' peak acceleration along x: 90° corners, |Δe_x| = 1
    assert np.abs(ax).max() == pytest.approx(peak, rel=1e-3)
    jerk = 6 / (2 * 0.015) ** 2 * rate ** 3
    assert np.abs(np.diff(ax)).max() <= 1.01 * jerk * h and np.abs(np.diff(ay)).max() <= 1.01 * jerk * h
    # a C1 path (a quarter circle of radius d) would step by v²/d at each end of a corner: 50× the largest step here
    assert rate ** 2 / 0.015 > 50 * np.abs(np.diff(ax)).max()
    # the speed is the sides' on the straight parts, and the path closes on itself
    assert np.hypot(vx, vy).max() == pytest.approx(rate, rel=1e-9)
    assert path.sample(3.0)[:4] == pytest.approx(path.sample(0.0)[:4], abs=1e-12)
    assert path.sample(0.0)[:2] == pytest.approx((0.15, 0.33))     # the middle of the first side
    # the blended corner leaves the sharp one by d·(1 − 1/√2)·... at most d: every sample within d of a side
    sides = [((0.10, 0.33), (0.20, 0.33)), ((0.20, 0.33), (0.20, 0.40)), ((0.20, 0.40), (0.10, 0.40)),
             ((0.10, 0.40), (0.10, 0.33))]
    dist = np.min([_segment_distance(x, y, *a, *b) for a, b in sides], axis=0)
    assert dist.max() < 0.015 and dist.max() > 0.001


def _segment_distance(x, y, x0, y0, x1, y1):
    dx, dy = x1 - x0, y1 - y0
    u = np.clip(((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(x - (x0 + u * dx), y - (y0 + u * dy))


@pytest.mark.parametrize("changes, message", [
    (dict(waypoints_m=[[0.1, 0.33], [0.2, 0.33]]), r"test: waypoints_m: a polyline needs at least 3 corners"),
    (dict(corner_blend_m=0.04), r"test: corner_blend_m: expected at most half the shortest side \(0\.035 m\)"),
    (dict(waypoints_m=[[0.1, 0.33], [0.1, 0.33], [0.2, 0.4]]), r"test: waypoints_m: corners 0 and 1 are less than"),
    (dict(waypoints_m=[[0.1, 0.33], [0.2, 0.33], [0.15, 0.33 + 1e-4]]), r"test: waypoints_m: a corner turns back"),
    (dict(waypoints_m=[[0.1, 0.33], [0.2, 0.33], [0.2, 11.0]]), r"test: waypoints_m: expected a point \(x, y\), each in"),
])
def test_a_polyline_config_is_checked(changes, message):
    with pytest.raises(ConfigError, match=message):
        from_mapping(PathConfig, dict(RECT, **changes), "test")



def test_the_benchmark_runs_a_held_back_case_and_judges_it():
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", "--case", "dt=10ms,path=line,angle=45",
                           "--controllers", "fsmc", "--workers", "1"], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "| fsmc | " in out and "| fsmc-paper | " in out
    assert "[PASS] every case converges" in out or "[FAIL] every case converges" in out
    assert "2 runs (1 extended, 0 paper scenarios)" in out


class _InProcess:
    """A sweep run in this process (`fivebar_rt.sweep.Sweep`'s map, without the workers)."""
    def map(self, fn, tasks, desc=""):
        return [fn(t) for t in tasks]


def test_drawn_cases_are_a_seed_s_screened_sample_each_once():
    kept, left_out = matrix.drawn(_InProcess(), 24, 2027)
    assert (kept, left_out) == matrix.drawn(_InProcess(), 24, 2027)   # the seed makes the draw
    assert len(kept) + len(left_out) >= 24 and len(set(kept)) == len(kept) and left_out   # (24: some are left out)
    assert matrix.check_cases(kept) == kept   # each one runnable, and in the ranges
    assert all(s.reason.startswith(("workspace: ", "motors: ")) for s in left_out)
    assert set(matrix.drawn(_InProcess(), 24, 2028)[0]) != set(kept)


def test_the_benchmark_runs_drawn_cases_and_names_them_in_its_record(tmp_path):
    saved = tmp_path / "drawn.json"
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", "--draw", "3", "--seed", "7",
                           "--controllers", "fsmc", "--workers", "1", "--no-write", "--save", str(saved)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    kept, left_out = matrix.drawn(_InProcess(), 3, 7)
    assert f"{2 * len(kept)} runs ({len(kept)} extended, 0 paper scenarios)" in proc.stdout
    assert f"{len(left_out)} candidates left out" in proc.stdout
    assert json.loads(saved.read_text())["made"]["cases"] == kept   # --load judges the same cases again


@pytest.mark.parametrize("args, message", [
    (["--draw", "5"], "--draw: 5: goes with --seed S (N cases drawn with seed S)"),
    (["--seed", "5"], "--seed: 5: goes with --draw N (N cases drawn with seed S)"),
    (["--draw", "0", "--seed", "1"], "--draw: 0: expected a number of cases from 1 to 100000"),
    (["--draw", "3", "--seed", "-1"], "--seed: -1: expected a non-negative integer"),
    (["--draw", "3", "--seed", "1", "--matrix", "both"], "--draw: 3: runs the cases it draws: not with --matrix"),
    (["--draw", "3", "--seed", "1", "--case", "dt=5ms"], "--draw: 3: runs the cases it draws: not with --case"),
    (["--draw", "3", "--seed", "1", "--filter", ""], "--draw: 3: runs the cases it draws: not with --filter"),
    (["--draw", "3", "--seed", "1", "--load", "x.json"], "--draw: 3: not with --load: the loaded file names the cases it ran"),
])
def test_the_benchmark_refuses_a_draw_it_cannot_make_in_one_line(args, message):
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", *args, "--no-write"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"paper_benchmark: error: {message}"]


def test_simulate_and_check_config_take_a_case_and_a_polyline(tmp_path, capsys):
    from fivebar_rt import cli
    assert cli.main(["simulate", "--scenario", "path=rectangle,size=40mm,corner=15mm,turn=cw,dt=10ms",
                     "--controller", "smc"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("scenario path=rectangle,size=40mm,corner=15mm,turn=cw,dt=10ms: ") and "dt = 10 ms" in out
    assert cli.main(["simulate", "--scenario", "path=rectangle,dt=12ms"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "fivebar-rt: error: --scenario: dt: expected a control period in [1, 10] ms, got 12"]
    scenario = tmp_path / "square.yaml"
    scenario.write_text("name: square\npath: {kind: polyline, waypoints_m: [[0.12, 0.34], [0.19, 0.34], [0.19, 0.41], "
                        "[0.12, 0.41]], corner_blend_m: 0.02}\n")
    assert cli.main(["check-config", str(scenario)]) == 0
    scenario.write_text(scenario.read_text().replace("0.02}", "0.05}"))
    assert cli.main(["check-config", str(scenario)]) == 2
    assert "path.corner_blend_m: expected at most half the shortest side (0.035 m), got 0.05" in capsys.readouterr().err
