"""`fivebar-rt replay`: round trips from `simulate --log` and `run --sim --log`, exact re-runs,
what-ifs, CSV, and bad input as one line (no traceback)."""
import csv
import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from fivebar_rt import cli
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.build import load_controllers
from fivebar_rt.log import CYCLE_FIELD_NAMES, CYCLE_INDEX, DirectLogWriter, Flag, LogError, Phase, phase_of, read_log
from fivebar_rt.model import FiveBar, load_robot_config
from fivebar_rt.replay import (
    EXACT_TOL_NM,
    SUMMARY_FIELDS,
    load_log,
    rerun,
    run_config,
    summarize,
    summary_text,
    task_error_m,
    tracking_metrics,
    what_if_columns,
)
from fivebar_rt.scenario import named_scenario
from fivebar_rt.simulate import RECORDED, simulate, write_log

ROOT = Path(__file__).resolve().parent.parent
ROBOT = load_robot_config(CONFIG_DIR / "robot.yaml")
CONTROLLERS = load_controllers(CONFIG_DIR / "controllers.yaml")


def run_cli(*argv, timeout=300):
    """`python -m fivebar_rt.cli ...` in a subprocess: (returncode, stdout, stderr)."""
    proc = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *map(str, argv)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stdout, proc.stderr


def one_line_error(code, out, err, expected_code=2):
    assert code == expected_code, (code, out, err)
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """`simulate --log` in-process (API) for the arrays, and the same through the CLI for what it prints."""
    d = tmp_path_factory.mktemp("sim")
    run = simulate(ROBOT, CONTROLLERS, named_scenario("fig5-circle"), "fsmc")
    path = d / "sim.mcap"
    write_log(run, ROBOT, CONTROLLERS, path)
    code, printed, err = run_cli("simulate", "--scenario", "fig5-circle", "--controller", "fsmc",
                                 "--log", d / "cli.mcap")
    assert code == 0, err
    return run, path, d / "cli.mcap", printed


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """A 1.5 s `run --sim --log` in a subprocess. The config is config/fivebar.yaml with
    absolute paths, no real-time privileges asked, and the overrun streak and the heartbeat
    consumer times lifted (a VM host pause must not turn this test into a fault test)."""
    d = tmp_path_factory.mktemp("daemon")
    data = yaml.safe_load((CONFIG_DIR / "fivebar.yaml").read_text())
    for key in ("robot", "controllers", "fuzzy"):
        data[key] = str((CONFIG_DIR / data[key]).resolve())
    profile_src = (CONFIG_DIR / data["drive_profile"]).resolve()   # heartbeat consumers lifted: a host
    profile = yaml.safe_load(profile_src.read_text())               # pause is not a drive fault here
    profile["eds"] = str(profile_src.parent / profile["eds"])
    profile["heartbeat"].update(drive_consumer_ms=1000, master_consumer_ms=1000)   # the range's top (config.md)
    (d / "profile.yaml").write_text(yaml.safe_dump(profile))
    data["drive_profile"] = str(d / "profile.yaml")
    data["loop"].update(rt_priority=None, cpus=None, lock_memory=False)
    data["safety"]["overrun_streak"] = 100_000
    config = d / "fivebar.yaml"
    config.write_text(yaml.safe_dump(data))
    path = d / "daemon.mcap"
    code, printed, err = run_cli("run", "--sim", "--config", config, "--duration", "1.5", "--log", path)
    assert code == 0, (printed, err)
    return path, printed


# ------------------------------------------------------------------ simulate --log round trip
def test_simulate_log_holds_every_cycle_in_the_daemon_layout(sim):
    run, path, _, _ = sim
    log = read_log(path, strict=True)
    n = len(run.data["t"])
    assert len(log) == n and log.fields == CYCLE_FIELD_NAMES
    assert np.array_equal(log["cycle"], np.arange(n))
    for name in RECORDED:
        if name != "saturated":
            # at the stored precision: float32 fields hold the simulation's value rounded to float32
            assert np.array_equal(log[name], np.asarray(run.data[name]).astype(log[name].dtype), equal_nan=True), name
    assert np.all(phase_of(log["flags"]) == int(Phase.TRACK))
    assert np.array_equal(log["flags"] & 3, run.data["saturated"].astype(int))
    assert np.all(np.isnan(log["tau2_actual"])) and np.all(np.isnan(log["wake_late_us"]))
    assert np.all(log["statusword2"] == 0)
    assert log.config["kind"] == "simulate" and log.config["controller"] == "fsmc"
    assert log.config["scenario"]["name"] == "fig5-circle"
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        scenes = sum(c.topic == "/fivebar/scene" for _, c, _ in make_reader(f).iter_messages())
    assert scenes == len(range(0, n, round(1.0 / (20.0 * run.scenario.dt_s))))   # the linkage at 20 Hz


def test_simulate_summary_equals_the_run(sim):
    run, path, cli_path, printed = sim
    s = summarize(load_log([path]))
    assert s.cycles == len(run.data["t"]) and s.gaps == 0 and s.missing_cycles == 0
    err = task_error_m(run.data)
    # x, y and the references are float32 in the file (format 2): 0.3 m to ±15 nm each, a thousandth
    # of what one encoder count moves the tool (≈ 12 µm); an RMS moves by at most its largest difference
    assert abs(s.task_rms_m - math.sqrt(np.mean(err ** 2))) <= 5e-8
    assert abs(s.task_max_m - err.max()) <= 5e-8
    assert abs(s.joint_rms_rad[0] - math.sqrt(np.mean((run.data["th2"] - run.data["th2_ref"]) ** 2))) <= 1e-9
    assert s.tau_peak_nm == (np.abs(run.data["tau2"]).max(), np.abs(run.data["tau5"]).max())
    # the same numbers `simulate` prints; the task-space ones (mm) from float32 x, y: within 50 nm,
    # a 250th of what one encoder count (2^17/rev) moves the tool
    want = tracking_metrics(run.data)
    for name, value in dataclasses.asdict(s.metrics).items():
        assert value == pytest.approx(getattr(want, name), rel=0, abs=5e-5 if name.endswith("_mm") else 0), name
    assert not s.timing                                     # the simulator has no timing fields

    code, out, err_text = run_cli("replay", cli_path)
    assert code == 0, err_text
    rows = lambda text: [line.split()[-1] for line in text.splitlines()  # noqa: E731
                         if re.match(r"^(converged|time to|peak torque \(|torque total|cycles saturated)", line)]
    assert rows(out) == rows(printed) and len(rows(out)) == 6


def test_simulate_rerun_is_exact(sim):
    _, path, cli_path, _ = sim
    log = load_log([path])
    result = rerun(log, run_config(log))
    assert result.cycles == len(log)
    assert result.max_difference(log) == 0.0
    code, out, err = run_cli("replay", cli_path, "--rerun")
    assert code == 0, err
    assert "max |Δτ| against the logged tau2/tau5: 0 N·m" in out and "reproduced" in out


def test_rerun_uses_the_attached_fuzzy_system(sim, tmp_path):
    _, path, _, _ = sim
    log = read_log(path)
    assert set(log.config["fuzzy"]) >= {"sets", "rules"}
    changed = dict(log.config)
    changed["fuzzy"] = dict(changed["fuzzy"], rules=dict(changed["fuzzy"]["rules"]))
    changed["fuzzy"]["rules"]["ZE"] = ["PB", "PB", "PS", "ZE", "NS", "NB", "NB"]   # another table
    other = tmp_path / "other_rules.mcap"
    with DirectLogWriter(other, changed, {}, 1000.0) as w:
        for row in log.cycles.tolist():
            w.write_cycle(row)
    moved = load_log([other])
    assert rerun(moved, run_config(moved)).max_difference(moved) > 1e-6


def test_whatif_smc_differs_and_is_finite(sim):
    _, path, _, _ = sim
    log = load_log([path])
    config = run_config(log)
    same, other = rerun(log, config), rerun(log, config, "smc")
    assert np.all(np.isfinite(other.tau2)) and np.all(np.isfinite(other.tau5))
    assert other.max_difference(log) > 1e-3
    columns, _ = what_if_columns(log, [same, other])
    assert columns["fsmc"]["diff2"] == 0.0 and columns["smc"]["diff2"] > 0
    assert all(math.isfinite(v) for v in columns["smc"].values())
    gains = rerun(log, config, "fsmc", {"lambda_per_s": "50"})
    assert gains.max_difference(log) > 0 and gains.label == "fsmc lambda_per_s=50"


def test_whatif_cli_is_side_by_side_and_says_open_loop(sim):
    _, path, _, _ = sim
    code, out, err = run_cli("replay", path, "--controller", "smc", "--controller", "ctc", "--set", "smc.k_nm=3")
    assert code == 0, err
    assert "OPEN LOOP" in out
    header = next(line for line in out.splitlines() if "logged" in line and "smc k_nm=3" in line)
    assert header.split() == ["logged", "smc", "k_nm=3", "ctc"]
    diff = next(line for line in out.splitlines() if line.startswith("RMS diff to logged T2")).split()[-3:]
    assert float(diff[0]) == 0.0 and float(diff[1]) > 0 and float(diff[2]) > 0


def test_csv_has_every_field_and_row(sim, tmp_path):
    _, path, _, _ = sim
    out = tmp_path / "all.csv"
    code, text, err = run_cli("replay", path, "--csv", out)
    assert code == 0, err
    log = read_log(path)
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == CYCLE_FIELD_NAMES
    assert len(rows) == 1 + len(log)
    for k in (0, 1234, len(log) - 1):
        for name in ("cycle", "t", "th2", "tau5", "flags"):
            assert float(rows[1 + k][CYCLE_INDEX[name]]) == float(log[name][k])
        assert rows[1 + k][CYCLE_INDEX["wake_late_us"]] == "nan"


def test_plot_is_written(sim, tmp_path):
    _, path, _, _ = sim
    png = tmp_path / "fig.png"
    code, out, err = run_cli("replay", path, "--plot", png)
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rotated_parts_are_joined_and_rerun_across_them(tmp_path):
    run = simulate(ROBOT, CONTROLLERS, named_scenario("fig4-line"), "smc")
    paths = write_log(run, ROBOT, CONTROLLERS, tmp_path / "rot.mcap", rotate_s=1.0)
    assert len(paths) >= 4
    log = load_log([tmp_path / "rot.mcap"])
    assert len(log) == len(run.data["t"]) and summarize(log).gaps == 0
    assert rerun(log, run_config(log)).max_difference(log) == 0.0
    assert len(load_log(paths)) == len(log)                      # the parts given one by one


# ------------------------------------------------------------------ run --sim --log round trip
def test_daemon_log_summary_equals_what_the_run_printed(daemon):
    path, printed = daemon
    log = load_log([path])
    s = summarize(log)
    assert s.first_cycle == 0 and s.gaps == 0 and np.all(np.diff(log["cycle"].astype(np.int64)) == 1)
    assert s.phases["approach"] > 0 and s.phases["track"] > 0 and s.phases["stop"] > 0
    rms, peak = map(float, re.search(r"tracking error: RMS ([\d.]+) mm, max ([\d.]+) mm", printed).groups())
    assert abs(s.task_rms_m * 1e3 - rms) <= 0.5e-4 + 1e-12        # printed to 4 decimals
    assert abs(s.task_max_m * 1e3 - peak) <= 0.5e-4 + 1e-12
    tracked = float(re.search(r"tracked ([\d.]+) s", printed).group(1))
    assert abs(s.tracking_s - tracked) <= 0.005
    late, slow = map(int, re.search(r"overruns: (\d+) late wake, (\d+) slow cycle", printed).groups())
    assert s.overruns_late_wake <= late and s.overruns_slow_cycle <= slow   # the enable phase is not logged
    # and the same figure from the arrays, as the daemon accumulates it (TRACK, no fault)
    track = (phase_of(log["flags"]) == int(Phase.TRACK)) & (log["flags"] & int(Flag.FAULT) == 0)
    err = np.hypot(log["x"][track] - log["x_ref"][track], log["y"][track] - log["y_ref"][track])
    assert abs(s.task_rms_m - math.sqrt(np.mean(err ** 2))) <= 1e-9
    assert set(s.timing) == {"wake_late_us", "wait_us", "compute_us", "cycle_us"}
    assert [e.kind for e in s.state_changes][-2:] == ["state", "state"]
    assert "stopping: duration reached" in summary_text(s)


def test_daemon_log_draws_the_linkage_for_foxglove(daemon):
    import json

    from mcap.reader import make_reader
    path, _ = daemon
    log = load_log([path])
    with open(path, "rb") as f:
        scenes = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages() if c.topic == "/fivebar/scene"]
    every = round(1000.0 / 20.0)                  # config/fivebar.yaml: log.scene_hz 20 at 1 kHz
    assert len(scenes) == len(range(0, len(log), every))
    last_tool = scenes[-1]["entities"][0]["lines"][0]["points"][2]
    x, y, _, _ = FiveBar.table1().forward_kinematics(float(log["th2"][(len(log) - 1) // every * every]),
                                                      float(log["th5"][(len(log) - 1) // every * every]))
    assert (last_tool["x"], last_tool["y"]) == pytest.approx((x, y), abs=2e-5)


def test_daemon_rerun_is_exact(daemon):
    path, _ = daemon
    log = load_log([path], fields=SUMMARY_FIELDS)
    config = run_config(log)
    assert config.kind == "daemon" and config.controller == "fsmc"
    result = rerun(log, config)
    assert result.max_difference(log) <= EXACT_TOL_NM
    assert result.max_difference(log) == 0.0
    assert not any("switches to tracking" in note for note in result.notes)
    assert "fuzzy" in log.config      # the re-run uses the logged sets and rules, not this checkout's
    assert not any("config/fuzzy.yaml" in note for note in result.notes)
    moving = np.isin(phase_of(log["flags"]), [int(Phase.APPROACH), int(Phase.TRACK)])
    assert np.array_equal(result.computed, moving) and np.all(np.isnan(result.tau2[~moving]))
    code, out, err = run_cli("replay", path, "--rerun", "--controller", "smc")
    assert code == 0, err
    assert "max |Δτ| against the logged tau2/tau5: 0 N·m" in out and "OPEN LOOP" in out


def test_rerun_that_does_not_reproduce_exits_1_and_names_the_cycle(daemon, tmp_path):
    path, _ = daemon
    log = read_log(path)
    changed = tmp_path / "changed.mcap"
    k = int(np.nonzero(phase_of(log["flags"]) == int(Phase.TRACK))[0][10])
    with DirectLogWriter(changed, log.config, log.metadata["fivebar_rt"], 1000.0) as w:
        for row in log.cycles.tolist():
            row = list(row)
            if row[0] == k:
                row[CYCLE_INDEX["tau2"]] += 1e-6
            w.write_cycle(row)
    code, out, err = run_cli("replay", changed, "--rerun")
    assert code == 1, (out, err)
    assert f"NOT reproduced: first |Δτ| > 1e-12 N·m at cycle {k}" in out
    assert "max |Δτ| against the logged tau2/tau5: 1e-06 N·m" in out


# ------------------------------------------------------------------ damaged and foreign input
@pytest.mark.parametrize("size", [100, 5000])
def test_a_log_cut_before_its_first_chunk_is_exit_2_however_short(sim, tmp_path, size):
    """Cut inside the header (100 B) or after the header, metadata and config (5 kB), before any
    chunk: nothing to replay either way, one line naming the file (docs/replay.md)."""
    _, path, _, _ = sim
    data = Path(path).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:size])
    line = one_line_error(*run_cli("replay", cut))
    assert line.startswith(f"fivebar-rt: error: {cut}: no cycle data recoverable"), line


def test_a_damaged_middle_chunk_is_discarded_and_rerun_stops_at_the_gap(sim, tmp_path):
    run, _, _, _ = sim
    small = tmp_path / "small.mcap"
    write_log(run, ROBOT, CONTROLLERS, small, chunk_kib=64)
    data = small.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    code, out, err = run_cli("replay", cut)
    assert code == 0, err
    assert out.splitlines()[0].startswith(f"{cut}: file not finalised: recovered")
    assert "ended: not finalised" in out
    broken = tmp_path / "broken.mcap"
    middle = len(data) // 2
    broken.write_bytes(data[:middle] + bytes(b ^ 0x5A for b in data[middle:middle + 4096]) + data[middle + 4096:])
    code, out, err = run_cli("replay", broken, "--rerun")
    assert code == 0, (code, err)
    first = out.splitlines()[0]
    assert first.startswith(f"{broken}: finalised but damaged: recovered"), first
    recovered = int(re.search(r"recovered (\d+) cycles", first).group(1))
    total = len(load_log([small]))
    assert 0 < total - recovered <= 2 * 64 * 1024 // 250   # the 4 kB of damage spans at most two 64 KiB chunks
    assert "re-run stops at the first gap" in out and "reproduced: every compared torque" in out


def test_truncated_log_with_chunks_salvages_and_reruns_its_prefix(tmp_path):
    run = simulate(ROBOT, CONTROLLERS, named_scenario("fig4-circle"), "ctc")
    full = tmp_path / "full.mcap"
    write_log(run, ROBOT, CONTROLLERS, full, chunk_kib=64)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    code, out, err = run_cli("replay", cut, "--rerun")
    assert code == 0, err
    assert out.splitlines()[0].startswith(f"{cut}: file not finalised: recovered")
    assert "max |Δτ| against the logged tau2/tau5: 0 N·m" in out


def test_gap_is_counted_and_rerun_stops_there(tmp_path):
    run = simulate(ROBOT, CONTROLLERS, named_scenario("fig4-circle"), "fsmc")
    log0 = tmp_path / "full.mcap"
    write_log(run, ROBOT, CONTROLLERS, log0)
    full = read_log(log0)
    gap = tmp_path / "gap.mcap"
    with DirectLogWriter(gap, full.config, {}, 1000.0) as w:
        for row in full.cycles.tolist():
            if not 500 <= row[0] < 510:
                w.write_cycle(row)
    log = load_log([gap])
    s = summarize(log)
    assert (s.gaps, s.missing_cycles, s.cycles) == (1, 10, len(full) - 10)
    result = rerun(log, run_config(log))
    assert result.cycles == 500 and result.max_difference(log) == 0.0
    assert any("first gap" in note for note in result.notes)


def _foreign_log(path, config_yaml=None):
    """A log written with the mcap library itself: our cycle schema, optionally an attachment."""
    from mcap.writer import Writer

    from fivebar_rt.log.record import CYCLE_SCHEMA, CYCLE_SCHEMA_NAME, CYCLE_TOPIC, pack_cycle

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(CYCLE_SCHEMA_NAME, "ros2msg", CYCLE_SCHEMA.encode())
        cid = w.register_channel(CYCLE_TOPIC, "cdr", sid)
        if config_yaml is not None:
            w.add_attachment(0, 0, "config.yaml", "application/yaml", config_yaml)
        for k in range(100):
            values = [0.0] * len(CYCLE_FIELD_NAMES)
            values[0], values[1], values[2], values[3] = k, k * 1e-3, 1.7, 1.4
            for i in (CYCLE_INDEX["statusword2"], CYCLE_INDEX["statusword5"]):
                values[i] = 0
            values[CYCLE_INDEX["flags"]] = int(Phase.TRACK) << 6
            w.add_message(cid, k * 1_000_000, pack_cycle(values), k * 1_000_000)
        w.finish()


def test_rerun_without_config_attachment_is_one_line(tmp_path):
    bare = tmp_path / "bare.mcap"
    _foreign_log(bare)
    code, out, err = run_cli("replay", bare)
    assert code == 0, err                                  # a summary needs no attachment
    line = one_line_error(*run_cli("replay", bare, "--rerun"))
    assert "no config.yaml attachment" in line
    line = one_line_error(*run_cli("replay", bare, "--controller", "smc"))
    assert "no config.yaml attachment" in line
    other = tmp_path / "other.mcap"
    _foreign_log(other, b"a: 1\n")
    line = one_line_error(*run_cli("replay", other, "--rerun"))
    assert "config.yaml attachment" in line


@pytest.mark.parametrize("argv, expected", [
    (["missing.mcap"], "no such file"),
    (["NOTMCAP"], "not an MCAP file"),
    (["SIM", "--controller", "smc", "--set", "nope=1"], "unknown gain"),
    (["SIM", "--set", "k_nm"], "expected KEY=VALUE"),
    (["SIM", "--set", "lambda_per_s=-1"], "expected a positive"),
    (["SIM", "--set", "ctc.lambda_per_s=3"], "not a what-if controller"),
    (["SIM", "--controller", "pid"], "invalid choice"),
])
def test_bad_input_is_one_line_exit_2(sim, tmp_path, argv, expected):
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a log\n")
    argv = [str(sim[1]) if a == "SIM" else str(junk) if a == "NOTMCAP" else str(tmp_path / a) if a.endswith(".mcap")
            else a for a in argv]
    line = one_line_error(*run_cli("replay", *argv))
    assert expected in line, line


def test_in_process_cli_progress_stays_off_a_non_tty(sim, capsys):
    assert cli.main(["replay", str(sim[1]), "--rerun"]) == 0
    captured = capsys.readouterr()
    assert "\r" not in captured.err and "reproduced" in captured.out


def test_load_log_errors_are_log_errors(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        load_log([tmp_path / "x.mcap"])
    with pytest.raises(LogError, match="directory"):
        load_log([tmp_path])


@pytest.mark.parametrize("events, end, expected", [
    ([("state", "stopping: duration reached", 0)], "closed", "clean stop: duration reached"),
    ([("fault", "ESTOP: operator emergency stop (op over the socket)", 14),
      ("state", "stopping: ESTOP: operator emergency stop (op over the socket)", 0)], "closed",
     "fault: ESTOP: operator emergency stop (op over the socket) (exit code 14)"),
    ([("state", "tracking circle", 0)], "producer died", "killed: the daemon died mid-run"),
    ([("state", "tracking circle", 0)], None, "not finalised: the file was never closed"),
])
def test_the_summary_says_how_the_run_ended(tmp_path, events, end, expected):
    from fivebar_rt.log import CYCLE_FIELDS, DirectLogWriter
    from fivebar_rt.replay import run_ending

    path = tmp_path / "end.mcap"
    w = DirectLogWriter(path, {}, {}, 1000.0).start()
    vals = [0 if kind.startswith("uint") else 0.0 for _, kind in CYCLE_FIELDS]
    for i in range(10):
        vals[0], vals[1] = i, i * 1e-3
        w.write_cycle(vals)
    for kind, text, code in events:
        w.event(9, 9e-3, kind, text, code)
    if end is None:          # never finalised: the chunk is flushed, the summary never written
        w._sink.maybe_flush(math.inf)
    else:
        w._sink.close(end, 0)
    log = load_log([path])
    assert run_ending(log).startswith(expected), run_ending(log)
    assert f"ended: {expected}" in summary_text(summarize(log))
    assert ("complete:" in str(log.salvage)) == (end == "closed")
