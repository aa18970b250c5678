"""Issue 9 §1 and issue 10 §3: no config value switches a safety limit off or exhausts the machine.

Each case edits one key of a copy of the shipped config. Most are checked in-process (the
message is the contract: file:key, the value quoted short, the range); the ones about the
command line or memory run `fivebar-rt` for real, the memory ones under `prlimit --as`.
"""
import dataclasses
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fivebar_rt.config import CONFIG_DIR, MAX_DEPTH, ConfigError, Range, load_yaml
from fivebar_rt.daemon_config import check_daemon_config, check_path, load_daemon_config
from fivebar_rt.safety import Fault, FaultClass, Guard, SafetyConfig
from fivebar_rt.trajectory import MAX_TABLE_CYCLES, TrajectoryError

FILES = {"robot": "robot.yaml", "motors": "robot.yaml", "ctc": "controllers.yaml", "smc": "controllers.yaml",
         "fsmc": "controllers.yaml", "estimator": "controllers.yaml"}
CLI = [sys.executable, "-m", "fivebar_rt.cli"]
MEMORY = ["prlimit", "--as=2000000000"]


def config_copy(tmp_path: Path, key: str | None = None, value=None) -> Path:
    """config/ copied into tmp_path (drive profile made absolute), `key` (dotted) set to `value`
    in the file that declares it; returns the daemon file."""
    for name in ("fivebar.yaml", "robot.yaml", "controllers.yaml", "fuzzy.yaml"):
        shutil.copy(CONFIG_DIR / name, tmp_path / name)
    daemon = tmp_path / "fivebar.yaml"
    daemon.write_text(daemon.read_text().replace("drive_profile: ../drivers",
                                                 f"drive_profile: {CONFIG_DIR.parent / 'drivers'}"))
    if key is not None:
        parts = key.split(".")
        target = tmp_path / FILES.get(parts[0], "fivebar.yaml")
        data = yaml.safe_load(target.read_text())
        node = data
        for part in parts[:-1]:
            node = node[part]
        node[parts[-1]] = value
        target.write_text(yaml.safe_dump(data))
    return daemon


def refused(tmp_path, key, value) -> str:
    with pytest.raises(ConfigError) as err:
        check_path(load_daemon_config(config_copy(tmp_path, key, value)))
    return str(err.value)


# Each finding of issue 9 §1 that passed check-config and (mostly) ran on main (ac388f6):
# key, value, the file:key it must name, what the message must say.
CASES = [
    ("safety.th2_limits_deg", [-1e6, 1e6], "fivebar.yaml: safety.th2_limits_deg", "in [-360, 360] °"),
    ("safety.th5_limits_deg", [-200.0, 170.0], "fivebar.yaml: safety.th5_limits_deg", "within one revolution"),
    ("safety.th2_limits_deg", [120.0, 200.0], "fivebar.yaml: safety.th2_limits_deg", "reference posture (100°"),
    ("safety.following_error_m", 1e6, "fivebar.yaml: safety.following_error_m", "in (0, 0.05] m, got 1000000.0"),
    ("safety.tpdo_missing_cycles", 10**12, "fivebar.yaml: safety.tpdo_missing_cycles", "in [1, 1000] cycles"),
    ("safety.tpdo_missing_cycles", 25, "fivebar.yaml: safety.tpdo_missing_cycles", "at most 20 cycles (20 ms"),
    ("safety.stop_timeout_cycles", 10**9, "fivebar.yaml: safety.stop_timeout_cycles", "in [1, 100000] cycles"),
    ("safety.stop_timeout_cycles", 2001, "fivebar.yaml: safety.stop_timeout_cycles", "at most 2000 cycles (2000 ms"),
    ("safety.encoder_jump_rad", 0.9, "fivebar.yaml: safety.encoder_jump_rad", "6000 rpm"),
    ("safety.singularity_margin", 0.5, "fivebar.yaml: safety.singularity_margin", "less than trajectory.singularity"),
    ("safety.torque_saturation_s", 1e9, "fivebar.yaml: safety.torque_saturation_s", "in [0.005, 2] s"),
    ("motors.peak_torque_nm", 1e6, "robot.yaml: motors.peak_torque_nm", "in (0, 100] N·m, got 1000000.0"),
    ("motors.torque_limit_nm", 1e6, "robot.yaml: motors.torque_limit_nm", "in (0, 100] N·m"),
    ("motors.torque_limit_nm", 3.81, "robot.yaml: motors.torque_limit_nm", "the drive's torque.max_nm (3.8 N·m"),
    ("motors", {"rated_torque_nm": 1.27, "peak_torque_nm": 3.79, "torque_limit_nm": 3.5, "encoder_counts_per_rev": 131072},
     "profile.yaml: torque.max_nm", "the motor's peak_torque_nm (3.79 N·m"),
    ("motors.rated_torque_nm", 1.0, "profile.yaml: torque.rated_nm", "rated_torque_nm (1 N·m"),
    ("fsmc.kf_nm", 1e9, "controllers.yaml: fsmc.kf_nm", "in (0, 100] N·m, got 1000000000.0"),
    ("smc.k_nm", 5.0, "controllers.yaml: smc.k_nm", "at most motors.torque_limit_nm (3.8 N·m)"),
    ("fsmc.sdot_filter_hz", 600.0, "controllers.yaml: fsmc.sdot_filter_hz", "half the loop rate (500 Hz"),
    ("motors.encoder_counts_per_rev", 2**40, "robot.yaml: motors.encoder_counts_per_rev", "in [16, 1073741824]"),
    ("robot.m3_kg", 1e30, "robot.yaml: robot.m3_kg", "in (0, 20] kg, got 1e+30"),
    ("robot.lg3_m", 0.3, "robot.yaml: robot.lg3_m", "within its link (0 to l3_m = 0.25 m), got 0.3"),
    ("robot.gravity_mps2", [1e9, 0.0], "robot.yaml: robot.gravity_mps2", "in [-10, 10] m/s²"),
    ("robot.gravity_mps2", [9.0, 9.0], "robot.yaml: robot.gravity_mps2", "magnitude ≤ 10 m/s², got 12.7279"),
    ("loop.rt_priority", 1000, "fivebar.yaml: loop.rt_priority", "in [1, 99] or null, got 1000"),
    ("loop.rate_hz", 1e9, "fivebar.yaml: loop.rate_hz", "in [100, 4000] Hz, got 1000000000.0"),
    ("loop.rate_hz", 2000.0, "fivebar.yaml: loop.rate_hz", "expected at most 1165 Hz: one cycle takes 515 µs"),
    ("trajectory.approach_speed_mps", 1e6, "fivebar.yaml: trajectory.approach_speed_mps", "in (0, 0.2] m/s"),
    ("trajectory.path.period_s", 1e5, "fivebar.yaml: trajectory.path.period_s", "in [0.05, 600] s, got 100000.0"),
    ("trajectory.path.period_s", 100.0, "fivebar.yaml: trajectory.path.period_s",
     f"≤ {MAX_TABLE_CYCLES} cycles (the tabulated path), got (0.5 + 100 / 1) × 1000 = 100500"),
    ("trajectory.path.radius_m", 1e3, "fivebar.yaml: trajectory.path.radius_m", "in (0, 10] m"),
    ("axes.motor2.zero_offset_rad", 100.0, "fivebar.yaml: axes.motor2.zero_offset_rad", "within one revolution"),
    ("sim.plant.max_substep_s", 1e-12, "fivebar.yaml: sim.plant.max_substep_s", "in [1e-05, 0.01] s"),
]


@pytest.mark.parametrize("key, value, where, says", CASES, ids=[f"{c[0]}={c[1]}" for c in CASES])
def test_a_value_outside_its_range_is_refused_naming_file_key_and_range(tmp_path, key, value, where, says):
    message = refused(tmp_path, key, value)
    assert where in message and says in message, message
    assert "\n" not in message and len(message) < 600


def test_the_shipped_config_passes_every_rule():
    config = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    check_daemon_config(config)
    check_path(config)


def test_a_path_the_robot_cannot_follow_names_the_time_and_the_point(tmp_path):
    config = load_daemon_config(config_copy(tmp_path, "trajectory.path.radius_m", 1.0))
    with pytest.raises(TrajectoryError, match=r"path leaves the workspace at t = 0\.000 s, point \(1\.1550, "
                                              r"0\.3700\) m: out of reach"):
        check_path(config)


def test_overrides_are_checked_by_the_same_rules_as_the_file():
    """`run --rate` replaces loop.rate_hz after loading: run() calls check_daemon_config again."""
    config = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    fast = config.replace(loop=dataclasses.replace(config.loop, rate_hz=1e9))
    with pytest.raises(ConfigError, match=r"loop\.rate_hz: expected a rate in \[100, 4000\] Hz"):
        check_daemon_config(fast)


def test_every_numeric_key_declares_its_range():
    """One place per key: the field's checked()/required() (docs/config.md lists them)."""
    import typing

    from fivebar_rt.control.build import ControllersConfig
    from fivebar_rt.daemon_config import _DaemonFile
    from fivebar_rt.fieldbus.profile import DriveProfile
    from fivebar_rt.model import RobotConfig

    unchecked, seen = [], set()
    docs = (CONFIG_DIR.parent / "docs" / "config.md").read_text()

    def walk(cls, prefix):
        if cls in seen:
            return
        seen.add(cls)
        hints = typing.get_type_hints(cls)
        for field in dataclasses.fields(cls):
            if not field.init:
                continue
            tp, name = hints[field.name], f"{prefix}{field.name}"
            args = set(typing.get_args(tp)) | {tp}
            if dataclasses.is_dataclass(tp):
                walk(tp, f"{name}.")
            elif any(t in (int, float) for t in args) or any(
                    set(typing.get_args(a)) & {int, float} for a in args if typing.get_origin(a) is tuple):
                check = field.metadata.get("check")
                if check is None:
                    unchecked.append(name)
                elif f"{field.name}`" not in docs:
                    unchecked.append(f"{name} (not in docs/config.md)")

    for cls, prefix in ((_DaemonFile, ""), (RobotConfig, "robot.yaml: "), (ControllersConfig, "controllers.yaml: "),
                        (DriveProfile, "profile: ")):
        walk(cls, prefix)
    assert not [u for u in unchecked if "startup_sdo" not in u and "pdo." not in u], unchecked


def test_range_text_and_bounds():
    r = Range(0.0, 0.2, "m/s", low_open=True)
    assert str(r) == "(0, 0.2] m/s" and r(0.2) and not r(0.0) and not r(0.21)
    assert Range(1, 99, nullable=True)(None) and not Range(1, 99)(None)
    assert Range(-1.0, 1.0)((0.5, -1.0)) and not Range(-1.0, 1.0)((0.5, 1.5))


# --- the YAML loader --------------------------------------------------------------------------
def test_a_duplicate_key_names_the_key_and_both_lines(tmp_path):
    daemon = config_copy(tmp_path)
    text = daemon.read_text()
    lines = text.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("  following_error_m:")) + 1
    daemon.write_text(text.replace("  following_error_m: 0.005", "  following_error_m: 0.005\n  following_error_m: 1.0"))
    with pytest.raises(ConfigError) as err:
        load_daemon_config(daemon)
    assert str(err.value) == (f"{daemon}: safety.following_error_m: duplicate key at lines {first} and {first + 1} "
                              "(the second would silently replace the first)")


def test_aliases_are_refused(tmp_path):
    f = tmp_path / "a.yaml"
    f.write_text("a: &x [1, 2]\nb: *x\n")
    with pytest.raises(ConfigError, match=r"a\.yaml: b: alias \*x: aliases are not accepted"):
        load_yaml(f)


def test_nesting_is_bounded(tmp_path):
    f = tmp_path / "deep.yaml"
    f.write_text("x: " + "[" * 20000 + "]" * 20000 + "\n")
    with pytest.raises(ConfigError) as err:
        load_yaml(f)
    assert f"nested deeper than {MAX_DEPTH} levels" in str(err.value) and len(str(err.value)) < 600


def test_plain_scalars_are_typed_by_yaml_1_2_not_1_1(tmp_path):
    """YAML 1.1's surprises are strings or decimal here: base 60, yes/no/on/off, a leading-zero octal."""
    f = tmp_path / "t.yaml"
    f.write_text("a: 1:00\nb: off\nc: yes\nd: 010\ne: 0o17\nf: 0x3e8\ng: True\nh: ~\ni: 2026-12-17\nj: .inf\n"
                 "k: 1_000.5\nl: ._\nm: 0x_\nn: 1__0\n")
    assert load_yaml(f) == {"a": "1:00", "b": "off", "c": "yes", "d": 10, "e": 15, "f": 1000, "g": True, "h": None,
                            "i": "2026-12-17", "j": math.inf, "k": 1000.5,
                            "l": "._", "m": "0x_", "n": "1__0"}   # underscores only between digits: not numbers
    daemon = config_copy(tmp_path, "loop.rate_hz", "1:00")
    with pytest.raises(ConfigError) as err:
        load_daemon_config(daemon)
    assert str(err.value) == f"{daemon}: loop.rate_hz: expected a number, got '1:00'"


def test_yaml_1_2_exponents_are_numbers_and_values_are_quoted_short(tmp_path):
    f = tmp_path / "n.yaml"
    f.write_text("a: 1e6\nb: -2.5E-3\nc: 1_000\nd: e5\n")
    assert load_yaml(f) == {"a": 1e6, "b": -2.5e-3, "c": 1000, "d": "e5"}
    daemon = config_copy(tmp_path, "safety.following_error_m", "x" * 100_000)
    with pytest.raises(ConfigError) as err:
        load_daemon_config(daemon)
    assert str(err.value).startswith(f"{daemon}: safety.following_error_m: expected a number, got 'xxx")
    assert len(str(err.value)) < 300


def test_a_file_over_a_megabyte_is_refused_unread(tmp_path):
    f = tmp_path / "big.yaml"
    f.write_text("# " + "x" * (1 << 20) + "\n")
    with pytest.raises(ConfigError, match="larger than 1024 KiB"):
        load_yaml(f)


# --- the command line, for real ------------------------------------------------------------------
def cli(*args, cwd, memory=False, timeout=120):
    return subprocess.run((MEMORY if memory else []) + CLI + list(args), cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def test_check_config_checks_every_file_and_reports_each(tmp_path):
    good = config_copy(tmp_path)
    (tmp_path / "bad.yaml").write_text(good.read_text().replace("rt_priority: 80", "rt_priority: 1000"))
    (tmp_path / "robt.yaml").write_text(good.read_text().replace("robot: robot.yaml", "robot: robt2.yaml"))
    (tmp_path / "zero.yaml").write_text(good.read_text().replace("robot: robot.yaml", "robot: '0'"))
    (tmp_path / "noaxes.yaml").write_text("\n".join(line for line in good.read_text().splitlines()
                                                    if not line.startswith(("axes:", "  motor2:", "  motor5:"))))
    paper = CONFIG_DIR / "scenarios" / "paper.yaml"
    profile = CONFIG_DIR.parent / "drivers" / "delta_asda" / "profile.yaml"   # before: read as a scenario
    r = cli("check-config", "fivebar.yaml", "bad.yaml", "robt.yaml", "zero.yaml", "noaxes.yaml", str(paper),
            "robot.yaml", str(profile), cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stdout.splitlines() == ["fivebar.yaml: ok (daemon, with its robot, controllers and drive profile)",
                                     f"{paper}: ok (scenario matrix)", "robot.yaml: ok (robot)",
                                     f"{profile}: ok (drive profile)"]
    assert r.stderr.splitlines() == [
        "fivebar-rt: error: bad.yaml: loop.rt_priority: expected a SCHED_FIFO priority in [1, 99] or null, got 1000",
        "fivebar-rt: error: robt.yaml: robot: 'robt2.yaml': cannot read file (No such file or directory)",
        "fivebar-rt: error: zero.yaml: robot: '0': cannot read file (No such file or directory)",
        "fivebar-rt: error: noaxes.yaml: axes: missing key (expected a mapping)",
    ]


def test_check_config_refuses_what_run_refuses(tmp_path):
    """radius 10 m: check-config said ok on main, run ended in a KinematicsError traceback (exit 1);
    now both refuse, run with exit 4, the time and the point."""
    daemon = config_copy(tmp_path, "trajectory.path.radius_m", 10.0)
    check = cli("check-config", str(daemon), cwd=tmp_path)
    assert check.returncode == 2 and "path leaves the workspace at t = " in check.stderr, check.stderr
    run = cli("run", "--sim", "--duration", "1", "--config", str(daemon), "--socket", str(tmp_path / "s"),
              cwd=tmp_path, memory=True)
    assert run.returncode == int(FaultClass.TRAJECTORY), run.stderr[-2000:]
    assert "Traceback" not in run.stderr and "path leaves the workspace at t = 0.000 s, point (10.1550, 0.3700) m" \
        in run.stderr


@pytest.mark.parametrize("key, value", [("loop.rate_hz", 1e9), ("trajectory.path.period_s", 1e5),
                                        ("trajectory.path.period_s", 500.0)])
def test_memory_sized_by_a_value_is_refused_before_it_is_allocated(tmp_path, key, value):
    """On main these built a (ramp + period) / dt table: 24 GB, killed by the OOM killer."""
    daemon = config_copy(tmp_path, key, value)
    r = cli("run", "--sim", "--duration", "1", "--config", str(daemon), "--socket", str(tmp_path / "s"),
            cwd=tmp_path, memory=True)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.startswith(f"fivebar-rt: error: {daemon}: {key}: expected") and r.stderr.count("\n") == 1


def test_billion_laughs_is_refused_within_a_memory_limit(tmp_path):
    lines = ["a: &a [1, 2, 3, 4, 5, 6, 7, 8, 9]"]
    for i in range(1, 10):
        lines.append(f"{chr(97 + i)}: &{chr(97 + i)} [" + ", ".join([f"*{chr(96 + i)}"] * 9) + "]")
    (tmp_path / "laughs.yaml").write_text("\n".join(lines) + "\n")
    r = cli("check-config", "laughs.yaml", cwd=tmp_path, memory=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr == "fivebar-rt: error: laughs.yaml: b[0]: alias *a: aliases are not accepted in a config " \
                       "(write the value out)\n"


# --- torque saturation ----------------------------------------------------------------------------
def _links():
    from fivebar_rt.model import FiveBar
    robot = FiveBar.table1()
    return robot.link_state(math.radians(100), math.radians(80))


def test_torque_held_at_the_limit_while_tracking_is_a_fault_after_torque_saturation_s():
    guard = Guard(SafetyConfig(torque_saturation_s=0.05), torque_limit_nm=3.8, period_s=0.001)
    links = _links()
    th2, th5 = math.radians(100), math.radians(80)

    def check(tau2, tau5=0.0):
        return guard.check((), th2, th5, links, links.px, links.py, tau2, tau5, 0)

    assert all(check(3.8) is None for _ in range(200))          # approach: not counted
    guard.set_tracking(True)
    assert all(check(-3.8) is None for _ in range(49))
    assert check(3.0) is None                                    # one cycle below the limit starts over
    assert all(check(0.0, 3.8) is None for _ in range(49))
    assert check(0.0, -3.8) is Fault.TORQUE_SATURATION
    assert guard.detail == "T5 = -3.800 N·m at the limit for 50 cycles (safety.torque_saturation_s = 0.05 s)"
    assert Fault.TORQUE_SATURATION.fault_class == FaultClass.MOTION


def test_the_saturation_check_allocates_nothing():
    guard = Guard(SafetyConfig(torque_saturation_s=2.0), torque_limit_nm=3.8, period_s=0.001)
    guard.set_tracking(True)
    links = _links()
    th2, th5 = math.radians(100), math.radians(80)
    for _ in range(300):                                         # warm-up (specialisation allocates)
        guard.check((), th2, th5, links, links.px, links.py, 3.8, -3.8, 0)
    blocks = sys.getallocatedblocks()
    for _ in range(1000):
        guard.check((), th2, th5, links, links.px, links.py, 3.8, -3.8, 0)
    assert sys.getallocatedblocks() - blocks < 20


def test_a_path_too_fast_to_follow_ends_in_a_torque_saturation_stop(tmp_path):
    """8× the shipped circle's speed: the laws ask more than 3.8 N·m; with a 5 ms bound that is a stop, exit 12."""
    daemon = config_copy(tmp_path)
    text = daemon.read_text().replace("ramp_s: 0.5}", "ramp_s: 0.5, speed: 8.0}")
    text = text.replace("  torque_saturation_s: 0.5 ", "  torque_saturation_s: 0.005 ")
    daemon.write_text(text.replace("  overrun_streak: 5 ", "  overrun_streak: 10000 "))
    r = cli("run", "--sim", "--duration", "3", "--config", str(daemon), "--socket", str(tmp_path / "s"), cwd=tmp_path)
    assert r.returncode == int(FaultClass.MOTION), r.stderr[-2000:]
    assert "stopped: TORQUE_SATURATION: torque held at the limit while tracking" in r.stdout
    assert "at the limit for 5 cycles (safety.torque_saturation_s = 0.005 s)" in r.stdout


def test_a_fuzzy_system_with_too_many_sets_is_refused():
    """Its fast path tabulates a grid that grows with the square of the set count (16 sets: refused)."""
    from fivebar_rt.control.fuzzy import MAX_SETS, FuzzySystem
    n = MAX_SETS + 1
    labels = [f"S{i}" for i in range(n)]
    data = {"sets": {label: -1.0 + 2.0 * i / (n - 1) for i, label in enumerate(labels)},
            "rules": {label: [labels[0]] * n for label in labels},
            "conjunction": "min", "implication": "min", "aggregation": "max", "defuzzification": "centroid"}
    with pytest.raises(ConfigError, match=r"f\.yaml: sets: expected 2\.\.15 sets, got 16"):
        FuzzySystem.from_mapping(data, "f.yaml")


def test_a_fifo_named_by_a_config_is_refused_without_waiting_for_a_writer(tmp_path):
    daemon = config_copy(tmp_path)
    os.mkfifo(tmp_path / "robot.fifo")
    daemon.write_text(daemon.read_text().replace("robot: robot.yaml", "robot: robot.fifo"))
    with pytest.raises(ConfigError) as err:   # before: open() blocked until a writer came
        load_daemon_config(daemon)
    assert str(err.value) == (f"{daemon}: robot: 'robot.fifo': not a regular file (a FIFO, device or socket): "
                              "expected a YAML file")
