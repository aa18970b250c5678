"""The command line off its happy path (a user review): `run`'s overrides checked as they will run,
`run --scenario` as the daemon can run it, output paths checked before the work, and the small ones
(`run --scenario ''`, `replay --events -1`, the run's timing table, `check-config` on a FIFO).

Real processes of the CLI; the daemon runs in --sim for at most 1 s of tracking."""
import os
import re
import subprocess
import sys
from types import SimpleNamespace

import pytest
from support import daemon_config_copy

from fivebar_rt.config import CONFIG_DIR, REPO_ROOT

ENV = {**os.environ, "PYTHONPATH": str(REPO_ROOT / "tests")}
CASE_5MS = "path=circle,dt=5ms,speed=2.3,payload=1.7kg"      # 200 Hz: inside every shipped rule
CASE_7MS = "path=circle,dt=7ms,speed=2.3,payload=1.7kg"      # 142.9 Hz: 3 TPDO cycles are 21 ms > 20 ms
# a host stall is not what these runs are about (as tests/test_delay.py)
PATIENT = ("overrun_streak: 5", "overrun_streak: 10000")


def cli(*args, cwd=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=ENV)


def one_error_line(done) -> str:
    """The single stderr line of a refusal (exit 2, no traceback), without its prefix."""
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    assert "Traceback" not in done.stderr and done.stderr.count("\n") == 1, done.stderr
    return done.stderr.removeprefix("fivebar-rt: error: ").strip()


def narrowed(tmp_path, law: str, rates: str):
    """A daemon config (1000 Hz) whose `law`'s gains claim the loop rates `rates` (stable_rate_hz)."""
    lines = (CONFIG_DIR / "controllers.yaml").read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith(f"{law}:"))
    at = next(i for i in range(at, len(lines)) if lines[i].strip().startswith("stable_rate_hz:"))
    lines[at] = f"  stable_rate_hz: {rates}"
    controllers = tmp_path / "controllers.yaml"
    controllers.write_text("\n".join(lines) + "\n")
    return daemon_config_copy(tmp_path, (f"controllers: {CONFIG_DIR / 'controllers.yaml'}",
                                         f"controllers: {controllers}"), PATIENT)


def run_sim(config, tmp_path, *args, duration="0.3"):
    return cli("run", "--sim", "--config", config, "--socket", tmp_path / "s.sock", "--duration", duration, *args)


# --- 1. --rate and --controller go in before the daemon's rules are checked ---------------------------------
def test_rate_inside_the_laws_range_runs_though_the_files_rate_is_outside_it(tmp_path):
    config = narrowed(tmp_path, "fsmc", "[250.0, 900.0]")
    line = one_error_line(cli("check-config", config))          # the file as written: 1000 Hz is outside
    assert "loop.rate_hz: expected 250..900 Hz" in line and "got 1000" in line
    done = run_sim(config, tmp_path, "--rate", "500")            # before: refused with the file's "got 1000"
    assert done.returncode == 0, done.stderr
    assert "cycles: " in done.stdout and " at 500 Hz, tracked 0.30 s" in done.stdout


def test_commands_that_run_no_law_take_a_file_whose_rate_is_outside_the_laws_range(tmp_path):
    config = narrowed(tmp_path, "fsmc", "[250.0, 900.0]")   # docs/operator.md's exported site config
    budget = cli("bus-budget", "--config", config, "--rate", "500")
    assert budget.returncode == 0, budget.stderr
    assert "500 Hz" in budget.stdout
    out = tmp_path / "calibration.yaml"
    calibrated = cli("calibrate", "--sim", "--config", config, "--output", out, timeout=300)
    assert calibrated.returncode == 0, calibrated.stderr   # before: refused by the fsmc gains' stable rates
    assert out.read_text().strip()


@pytest.mark.parametrize("rate, expected", [
    ("50", "--rate 50 (loop.rate_hz): expected a rate in [100, 4000] Hz, got 50"),
    ("200", "--rate 200 (loop.rate_hz): expected 250..900 Hz, the rates at which"),
    ("1000", "--rate 1000 (loop.rate_hz): expected 250..900 Hz, the rates at which"),
])
def test_a_refused_rate_from_the_command_line_is_blamed_on_rate(tmp_path, rate, expected):
    config = narrowed(tmp_path, "fsmc", "[250.0, 900.0]")
    done = run_sim(config, tmp_path, "--rate", rate)
    line = one_error_line(done)
    assert line.startswith(expected), line
    assert line.endswith(f"got {rate}") and str(config) not in line       # not the file's fault
    assert "enabling" not in done.stderr                                   # nothing ran


def test_controller_is_checked_against_its_own_range(tmp_path):
    config = narrowed(tmp_path, "fsmc", "[250.0, 900.0]")
    done = run_sim(config, tmp_path, "--controller", "smc")      # smc's gains: 100..4000 Hz, so 1000 runs
    assert done.returncode == 0, done.stderr
    assert " at 1000 Hz" in done.stdout

    config = narrowed(tmp_path, "smc", "[250.0, 900.0]")         # the file's fsmc is fine, smc is not
    assert cli("check-config", config).returncode == 0
    line = one_error_line(run_sim(config, tmp_path, "--controller", "smc"))
    assert "loop.rate_hz: expected 250..900 Hz" in line and "smc gains" in line and "got 1000" in line
    assert line.endswith("(with --controller smc)"), line


# --- 2. run --scenario: the scenario's dt as the rate, the daemon's own ramp and start --------------------
def test_run_scenario_takes_its_dt_as_the_rate_keeps_the_configs_ramp_and_says_so(tmp_path):
    config = daemon_config_copy(tmp_path, PATIENT)
    done = run_sim(config, tmp_path, "--scenario", CASE_5MS, duration="1")
    # before: 1000 Hz, the reference at 2.3× speed from rest, FOLLOWING_ERROR after 0.02 s (exit 12)
    assert done.returncode == 0, done.stdout + done.stderr
    assert " at 200 Hz, tracked 1.00 s" in done.stdout
    rms = float(re.search(r"tracking error: RMS ([0-9.]+) mm", done.stdout).group(1))
    assert rms < 1.0, done.stdout
    notes = [line for line in done.stderr.splitlines() if line.startswith("fivebar-rt: scenario ")]
    assert len(notes) == 1, done.stderr
    note = notes[0]
    for words in ("took its path (circle, speed 2.3)", "its dt = 5 ms as the loop rate (200 Hz)", "its plant",
                  "kept the config's ramp of 0.5 s (the scenario's 0 s is shorter",
                  "not taken: its start (the offline benchmark's; the daemon approaches the path's start itself)"):
        assert words in note, note


def test_run_scenario_rate_meets_the_same_rules_as_any_rate(tmp_path):
    config = daemon_config_copy(tmp_path, PATIENT)
    done = run_sim(config, tmp_path, "--scenario", CASE_7MS)
    line = one_error_line(done)     # the shipped 3-cycle TPDO watchdog is 21 ms at 7 ms: refused, named
    assert "safety.tpdo_missing_cycles: expected at most 2 cycles (20 ms at 142.857 Hz), got 3" in line
    assert "dt = 7 ms as the loop rate; --rate HZ sets another rate" in line
    assert "enabling" not in done.stderr

    narrow = narrowed(tmp_path, "fsmc", "[250.0, 900.0]")        # a rate rule: named as the scenario's rate
    line = one_error_line(run_sim(narrow, tmp_path, "--scenario", CASE_5MS))
    assert line.startswith("--scenario path=circle,dt=5ms,speed=2.3x,payload=1.7kg: dt = 5 ms, loop.rate_hz 200: "
                           "expected 250..900 Hz"), line
    assert line.endswith("got 200; --rate HZ sets another rate"), line


def test_run_scenario_with_rate_uses_the_rate_and_says_so(tmp_path):
    config = daemon_config_copy(tmp_path, PATIENT)
    done = run_sim(config, tmp_path, "--scenario", CASE_7MS, "--rate", "1000", duration="0.5")
    assert done.returncode == 0, done.stdout + done.stderr
    assert " at 1000 Hz, tracked 0.50 s" in done.stdout
    assert "kept the config's ramp of 0.5 s" in done.stderr
    assert "--rate 1000 Hz (not the scenario's dt = 7 ms)" in done.stderr


def test_run_scenario_empty_is_refused_as_simulate_refuses_it(tmp_path):
    for command in ("run", "simulate"):
        done = cli(command, "--scenario", "")       # before: run took the config's path without a word
        assert one_error_line(done).startswith("--scenario: unknown scenario ''"), command
        assert done.stdout == ""


# --- 3. output paths: checked before the work, one line naming the flag ------------------------------------
@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """A 1 s simulate log (its scenario a YAML file)."""
    where = tmp_path_factory.mktemp("log")
    scenario = where / "short.yaml"
    scenario.write_text("name: short\npath: {kind: circle, center_m: [0.155, 0.37], radius_m: 0.05, period_s: 2.0}\n"
                        "start: {at_rest: false}\nduration_s: 1.0\n")
    log = where / "short.mcap"
    done = cli("simulate", "--scenario", scenario, "--controller", "ctc", "--log", log)
    assert done.returncode == 0, done.stderr
    return log


SIM = ("simulate", "--scenario", "fig4-line", "--controller", "ctc")


@pytest.mark.parametrize("args, expected", [
    (("--plot", "out/sim.png"), "--plot out/sim.png: directory out does not exist"),
    (("--plot", "sim.txt"), "--plot sim.txt: unsupported format .txt: expected a file name ending in one of"),
    (("--plot", "dir"), "--plot dir: is a directory: expected a file name in it"),
    (("--plot", "new/"), "--plot new/: ends in /, a directory's name: expected a file name"),
    (("--plot", "file.txt/x.png"), "--plot file.txt/x.png: directory file.txt is not a directory"),
    (("--plot", "old.mcap"), "--plot old.mcap: is an MCAP log: not overwriting what was recorded"),
    (("--log", "out/x.mcap"), "--log out/x.mcap: directory out does not exist"),
    (("--log", "dir"), "--log dir: is a directory"),
    (("--log", "old.mcap"), "--log old.mcap: file exists; a log is never overwritten"),
    (("--controller", "all", "--log", "run.mcap"), "--log run.ctc.mcap: file exists; a log is never overwritten"),
    (("--log", "x.png", "--plot", "x.png"), "--log and --plot both name"),
])
def test_simulate_refuses_an_output_before_it_simulates(tmp_path, args, expected):
    (tmp_path / "dir").mkdir()
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "old.mcap").write_bytes(b"\x89MCAP0\r\n")
    (tmp_path / "run.ctc.mcap").write_bytes(b"\x89MCAP0\r\n")
    done = cli(*SIM, *args, cwd=tmp_path)
    assert one_error_line(done).startswith(expected), done.stderr
    assert done.stdout == ""                          # no scenario ran (its table is the first line printed)
    assert (tmp_path / "old.mcap").read_bytes() == b"\x89MCAP0\r\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "file.txt", "old.mcap", "run.ctc.mcap"]


def test_simulate_prints_the_plot_file_it_wrote(tmp_path):
    done = cli(*SIM, "--plot", "fig", cwd=tmp_path)   # before: wrote fig.png, said "plot written to fig"
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "plot written to fig.png"
    assert (tmp_path / "fig.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("args, expected", [
    (("--csv", "/nonexistent/x.csv"), "--csv /nonexistent/x.csv: directory /nonexistent does not exist"),
    (("--plot", "/nonexistent/x.png"), "--plot /nonexistent/x.png: directory /nonexistent does not exist"),
    (("--plot", "x.csv"), "--plot x.csv: unsupported format .csv"),
    (("--csv", "dir"), "--csv dir: is a directory"),
    (("--csv", "LOG"), "is an MCAP log: not overwriting what was recorded"),
    (("--closed-loop", "--plot", "x.png"), "--plot does not go with --closed-loop (it prints a table)"),
    (("--closed-loop", "--csv", "x.csv"), "--csv does not go with --closed-loop (it prints a table)"),
], ids=["csv-nodir", "plot-nodir", "plot-format", "csv-dir", "csv-onto-the-log", "closed-loop-plot",
        "closed-loop-csv"])
def test_replay_refuses_an_output_before_it_reads_the_log(tmp_path, short_log, args, expected):
    (tmp_path / "dir").mkdir()
    before = short_log.read_bytes()
    args = tuple(str(short_log) if a == "LOG" else a for a in args)
    done = cli("replay", short_log, *args, cwd=tmp_path)
    assert expected in one_error_line(done)
    assert done.stdout == ""                          # the summary comes after the log is read
    assert short_log.read_bytes() == before


# --- 4. the small ones ------------------------------------------------------------------------------------
def test_replay_events_is_a_count(short_log):
    line = one_error_line(cli("replay", short_log, "--events", "-1"))   # before: all events but the last
    assert "argument --events: expected a whole number ≥ 0, got '-1'" in line
    done = cli("replay", short_log, "--events", "1")
    assert done.returncode == 0, done.stderr
    listed = re.findall(r"^  cycle +\d+ +t .*", done.stdout, re.M)
    assert len(listed) == 1 and "  ... 1 more (--events N shows more)" in done.stdout, done.stdout


CONFIG_1KHZ = SimpleNamespace(loop=SimpleNamespace(rate_hz=1000.0))


def test_run_timing_table_keeps_its_columns_apart_past_100_ms():
    from fivebar_rt.report import summary_text
    figures = {"median": 1_717_800.0, "p99": 166_423_200.0, "p999": 999_999_900.0, "max": 12_345_678_900.0}   # ns
    stats = {"cycles": 10, "overruns": {"late_wake": 0, "slow_cycle": 0},
             **{m: figures for m in ("wake_late", "wait", "compute", "total")}}
    daemon = SimpleNamespace(stats=SimpleNamespace(summary=lambda: stats), config=CONFIG_1KHZ, tracked_s=0.0,
                             clock=SimpleNamespace(missed=0), tracking_rms_mm=None, error_max=0.0,
                             hardware=SimpleNamespace(traffic_text=lambda: "bus: -"), log=None)
    lines = summary_text(daemon, SimpleNamespace(reason="test", exit_code=0)).splitlines()
    header = lines[2]
    assert header.split() == ["timing", "(µs)", "median", "p99", "p99.9", "max"]
    for line in lines[3:7]:
        name, *values = line.split()                  # before: "1717.8166423.2" ran together
        assert [float(v) for v in values] == [1717.8, 166423.2, 999999.9, 12345678.9], line
    assert lines[3].index("1717.8") + len("1717.8") == header.index("median") + len("median")   # right-aligned


def test_check_config_refuses_a_fifo_without_waiting_for_a_writer(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    done = cli("check-config", fifo, CONFIG_DIR / "robot.yaml", timeout=30)    # before: blocked forever
    assert done.returncode == 2
    assert done.stderr == f"fivebar-rt: error: {fifo}: not a regular file (a FIFO, device or socket): expected a YAML file\n"
    assert done.stdout == f"{CONFIG_DIR / 'robot.yaml'}: ok (robot)\n"     # the other files still checked
