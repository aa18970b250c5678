"""The command line as a Unix tool: closed pipes, the optional plot extra, defaults, `config export`,
and what the daemon imports on a real bus."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from support import daemon_config_copy

from fivebar_rt.cli import build_parser
from fivebar_rt.config import CONFIG_DIR, REPO_ROOT
from fivebar_rt.safety import Fault

ENV = {**os.environ, "PYTHONPATH": str(REPO_ROOT / "tests")}


def cli(*args, cwd=None, stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=120):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *map(str, args)], cwd=cwd, stdout=stdout,
                          stderr=stderr, text=True, timeout=timeout, env=ENV)


def closed_pipe() -> int:
    """The write end of a pipe whose reader has already gone: every write is EPIPE."""
    read, write = os.pipe()
    os.close(read)
    return write


# --- a closed stdout/stderr ends quietly and never breaks the stop ------------------------------------------
@pytest.mark.parametrize("args", [("simulate", "--list"), ("bus-budget",)], ids=["simulate-list", "bus-budget"])
def test_listing_into_a_closed_pipe_ends_quietly(args):
    write = closed_pipe()
    try:
        done = cli(*args, stdout=write)
    finally:
        os.close(write)
    assert (done.returncode, done.stderr) == (141, "")     # 128 + SIGPIPE, no traceback


def test_run_with_stdout_and_stderr_closed_still_stops_safely_and_logs_the_stop(tmp_path):
    write = closed_pipe()
    log = tmp_path / "x.mcap"
    try:
        done = cli("run", "--sim", "--duration", "1", "--log", log, "--socket", tmp_path / "s.sock",
                   stdout=write, stderr=write)
    finally:
        os.close(write)
    summary = cli("replay", log)
    assert summary.returncode == 0, summary.stderr
    phases = re.search(r"phases: (.*)", summary.stdout).group(1)
    counts = dict((name, int(n)) for name, n in re.findall(r"(\w+) (\d+)", phases))
    assert counts["stop"] >= 1, phases                       # the safe stop ran and was logged
    # The exit code is the run's own (before: 1, the print after the quick stop raised): 0 when the duration
    # was reached, else the class of the fault the log names (a busy host can still stall the simulated drives)
    reason = re.search(r"state +stopping: (.*)", summary.stdout).group(1)
    expected = 0 if reason == "duration reached" else int(Fault[reason.split(":")[0]].value[0])
    assert done.returncode == expected, (done.returncode, reason)
    if expected == 0:
        assert counts["track"] == 1000, phases


# --- --plot without matplotlib ------------------------------------------------------------------------------
NO_MATPLOTLIB = "import sys; sys.modules['matplotlib'] = None; from fivebar_rt.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize("args", [("simulate", "--scenario", "fig5-circle"), ("replay", "no-such.mcap")],
                         ids=["simulate", "replay"])
def test_plot_without_matplotlib_is_one_line_before_any_work(args, tmp_path):
    done = subprocess.run([sys.executable, "-c", NO_MATPLOTLIB, *args, "--plot", str(tmp_path / "p.png")],
                          capture_output=True, text=True, timeout=60, env=ENV)
    assert done.returncode == 2
    assert done.stderr == ("fivebar-rt: error: --plot needs matplotlib, which is not installed: "
                           "pip install 'fivebar_rt[plot]'\n")
    assert done.stdout == ""                                 # checked first: no simulation ran, no log read


# --- defaults -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["run", "simdrive", "calibrate", "bus-budget", "status"])
def test_every_daemon_command_defaults_to_the_shipped_config(command):
    args = build_parser().parse_args([command])
    assert Path(args.config) == CONFIG_DIR / "fivebar.yaml" and Path(args.config).is_file()


def test_shipped_config_resolves_inside_the_package_data():
    # fivebar_rt/data/config is the package's view of the top-level config/ (a copy in a wheel)
    import fivebar_rt
    data = Path(fivebar_rt.__file__).parent / "data"
    assert (data / "config" / "fivebar.yaml").resolve() == CONFIG_DIR / "fivebar.yaml"
    assert (data / "config/scenarios/paper.yaml").is_file()
    assert (data / "drivers/delta_asda/delta_asda.eds").is_file()


# --- config export ------------------------------------------------------------------------------------------
def test_config_export_is_self_contained_and_refuses_to_overwrite(tmp_path):
    site = tmp_path / "site"
    done = cli("config", "export", site, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    written = sorted(p.relative_to(site).as_posix() for p in site.rglob("*") if p.is_file())
    assert written == ["controllers.yaml", "drivers/delta_asda/delta_asda.eds", "drivers/delta_asda/profile.yaml",
                       "fivebar.yaml", "fuzzy.yaml", "robot.yaml"]
    data = yaml.safe_load((site / "fivebar.yaml").read_text())
    assert (data["robot"], data["drive_profile"]) == ("robot.yaml", "drivers/delta_asda/profile.yaml")
    assert (site / "robot.yaml").read_text() == (CONFIG_DIR / "robot.yaml").read_text()
    shipped = (CONFIG_DIR / "fivebar.yaml").read_text().splitlines()
    exported = (site / "fivebar.yaml").read_text().splitlines()
    assert [a for a, b in zip(shipped, exported) if a != b] == ["drive_profile: ../drivers/delta_asda/profile.yaml"]

    (site / "robot.yaml").write_text("# edited by the site\n" + (site / "robot.yaml").read_text())
    again = cli("config", "export", site, cwd=tmp_path)
    assert again.returncode == 2 and again.stderr.count("\n") == 1
    assert "site/fivebar.yaml exists (and 5 more): not overwriting (--force to replace)" in again.stderr
    assert (site / "robot.yaml").read_text().startswith("# edited by the site")   # nothing touched
    forced = cli("config", "export", site, "--force", cwd=tmp_path)
    assert forced.returncode == 0 and (site / "robot.yaml").read_text() == (CONFIG_DIR / "robot.yaml").read_text()

    moved = tmp_path / "elsewhere" / "etc"
    moved.parent.mkdir()
    site.rename(moved)
    other = tmp_path / "cwd"
    other.mkdir()                                            # relative to the file, not to the working directory
    check = cli("check-config", moved / "fivebar.yaml", cwd=other)
    assert check.returncode == 0 and check.stdout.startswith(f"{moved / 'fivebar.yaml'}: ok (daemon"), check.stderr


def test_config_export_of_a_broken_config_writes_nothing(tmp_path):
    bad = daemon_config_copy(tmp_path, (f"robot: {CONFIG_DIR / 'robot.yaml'}", "robot: nowhere.yaml"))
    done = cli("config", "export", tmp_path / "out", "--config", bad)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "nowhere.yaml" in done.stderr
    assert not (tmp_path / "out").exists()


# --- the daemon on a real bus does not import numba; --sim does (its in-process plant) --------------------
CHILD = """
import json, sys
from fivebar_rt import cli
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.fieldbus import open_bus
from fivebar_rt.model import FiveBar
from fivebar_rt.sim.drives import SimDriveSet
from fivebar_rt.sim.plant import Plant

config_path, channel, calibration = sys.argv[1:4]
config = load_daemon_config(config_path)
axes, motors = (config.axes.motor2, config.axes.motor5), config.robot.motors
physics = Plant(FiveBar(config.robot.robot), config.sim.plant, 1.0 / config.loop.rate_hz, motors.peak_torque_nm,
                motors.encoder_counts_per_rev, axes[0].zero_offset_rad, axes[1].zero_offset_rad, compiled=False)
drives = SimDriveSet(open_bus({"interface": "virtual", "channel": channel}, "test"), config.profile,
                     config.profile.eds_path, axes, physics)
drives.start_thread()                  # the drives' side of the bus: pure Python, as a real drive imports nothing
bus = ["--config", config_path, "--bus", "virtual:" + channel]
codes = [cli.main(["calibrate", *bus, "--output", calibration]), cli.main(["run", *bus, "--duration", "0.5"])]
real_bus = "numba" in sys.modules
drives.close()
drives.bus.shutdown()
codes.append(cli.main(["run", "--sim", "--config", config_path, "--duration", "0.2"]))
print(json.dumps({"codes": codes, "real_bus": real_bus, "sim": "numba" in sys.modules}))
"""


def test_daemon_on_a_real_bus_never_imports_numba(tmp_path):
    pytest.importorskip("numba")        # otherwise the check below could not tell
    calibration = tmp_path / "calibration.yaml"
    config = daemon_config_copy(
        tmp_path, ("rate_hz: 1000.0", "rate_hz: 250.0"),
        ("calibration_file: /var/lib/fivebar_rt/calibration.yaml", f"calibration_file: {calibration}"),
        ("socket: /run/fivebar_rt/control.sock", f"socket: {tmp_path / 'control.sock'}"))
    done = subprocess.run([sys.executable, "-c", CHILD, str(config), f"nonumba{os.getpid()}", str(calibration)],
                          capture_output=True, text=True, timeout=180, env=ENV)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    calibrate, run, sim = result["codes"]
    # Both runs reached the cycle (0, or a fault while moving, >= 10, which a stall of this busy host can cause):
    # the daemon's whole real-bus path was imported and ran, not refused during set-up.
    assert calibrate == 0 and (run == 0 or run >= 10) and (sim == 0 or sim >= 10), (result, done.stderr[-2000:])
    assert (result["real_bus"], result["sim"]) == (False, True)
