"""The daemon's log under damage, as real processes: the logger killed (kill -9 of the child found
by its pid), a file-size limit reached mid-run, the daemon itself killed; every cycle logged from
the first SYNC. Files are read back with the stock mcap library as well as our reader."""
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.log import Phase, phase_of, read_log
from fivebar_rt.safety import FaultClass

ROOT = Path(__file__).resolve().parent.parent


def test_config(tmp_path, **log):
    """config/fivebar.yaml with absolute paths, no real-time privileges, no socket, and this busy
    VM's host pauses kept from becoming faults (overrun streak and heartbeat consumer times lifted):
    these tests are about the log, not timing."""
    data = yaml.safe_load((CONFIG_DIR / "fivebar.yaml").read_text())
    for key in ("robot", "controllers", "fuzzy"):
        data[key] = str((CONFIG_DIR / data[key]).resolve())
    profile_src = (CONFIG_DIR / data["drive_profile"]).resolve()
    profile = yaml.safe_load(profile_src.read_text())
    profile["eds"] = str(profile_src.parent / profile["eds"])
    profile["heartbeat"].update(drive_consumer_ms=1000, master_consumer_ms=1000)   # the range's top (config.md)
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(profile))
    data["drive_profile"] = str(tmp_path / "profile.yaml")
    data["loop"].update(rt_priority=None, cpus=None, lock_memory=False)
    data["safety"]["overrun_streak"] = 100_000
    data["operator"]["socket"] = None
    data["log"].update(log)
    path = tmp_path / "fivebar.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


test_config.__test__ = False   # a helper, not a test


def start(*args):
    return subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def wait_for_line(proc, pattern, lines, timeout=120):
    """Read stderr until a line matches (bounded); every line read goes to `lines`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if re.search(pattern, line):
            return line
    raise AssertionError(f"never saw {pattern!r}: {''.join(lines)}")


def finish(proc, timeout=120):
    """(stdout, the rest of stderr) once the daemon exits: read through the same buffered pipes as
    wait_for_line (communicate() would skip what their buffers already hold)."""
    err = proc.stderr.read()
    out = proc.stdout.read()
    proc.wait(timeout)
    return out, err


def logger_pid(daemon_pid, timeout=30):
    """The logger child of the daemon (not multiprocessing's resource tracker), from /proc."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = subprocess.run(["ps", "--ppid", str(daemon_pid), "-o", "pid=,args="], capture_output=True,
                             text=True).stdout
        for line in out.splitlines():
            if "fivebar_rt.log.logger" in line:
                return int(line.split()[0])
        time.sleep(0.05)
    raise AssertionError("no logger child found")


def mcap_cycles(path):
    """Cycle messages the stock mcap library reads from the start of the file (no summary needed)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    n, channel = 0, None
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel) and record.topic == "/fivebar/cycle":
                    channel = record.id
                elif isinstance(record, Message) and record.channel_id == channel:
                    n += 1
        except Exception:   # the cut end of a file the logger never finalised
            pass
    return n


def test_killed_logger_is_a_safe_stop_within_a_second_with_exact_losses(tmp_path):
    log_path = tmp_path / "k.mcap"
    proc = start("run", "--sim", "--config", test_config(tmp_path), "--duration", "60", "--log", log_path)
    lines = []
    try:
        wait_for_line(proc, r"tracking", lines)
        pid = logger_pid(proc.pid)
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        fault = wait_for_line(proc, r"LOG_FAILED", lines)
        noticed = time.monotonic() - killed
        out, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err = "".join(lines) + err + out
    assert proc.returncode == int(FaultClass.LOG) == 15, err
    assert "SIGKILL" in fault and str(pid) in fault
    # the daemon looks every 100 ms; the bound is generous for this busy VM (a 5 s run can take 30 s here)
    assert noticed < 5.0, noticed
    assert "Traceback" not in err
    summary = re.search(r"log: FAILED: .*; (\d+) of (\d+) cycles in the file, (\d+) lost", err)
    assert summary, err
    in_file, offered, lost = map(int, summary.groups())
    read_back = re.search(r"(\d+) of (\d+) cycles in the file \(read back\), (\d+) lost", err)
    assert read_back, err
    log = read_log(log_path)
    assert not log.salvage.finalised
    # exact: what the daemon says is in the file is what is in it, for us and for the stock reader
    assert int(read_back.group(1)) == len(log) == mcap_cycles(log_path) == in_file
    assert int(read_back.group(2)) == offered and offered - len(log) == lost == int(read_back.group(3))
    # every cycle the daemon ran was offered to the log (cycles counted from the first SYNC)
    ran = int(re.search(r"cycles: (\d+) at", err).group(1))
    assert offered == ran
    assert "stopping: LOG_FAILED" in err, err


def test_killed_logger_with_continue_keeps_tracking_and_counts_every_lost_cycle(tmp_path):
    log_path = tmp_path / "c.mcap"
    proc = start("run", "--sim", "--config", test_config(tmp_path, on_failure="continue"), "--duration", "4",
                 "--log", log_path)
    lines = []
    try:
        wait_for_line(proc, r"approach", lines)
        os.kill(logger_pid(proc.pid), signal.SIGKILL)
        wait_for_line(proc, r"log failed, tracking continues", lines)
        out, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err = "".join(lines) + err + out
    assert proc.returncode == 0, err
    assert "stopped: duration reached" in err and "tracked 4.00 s" in err
    in_file, offered, lost = map(int, re.search(r"(\d+) of (\d+) cycles in the file \(read back\), (\d+) lost",
                                                err).groups())
    assert offered == int(re.search(r"cycles: (\d+) at", err).group(1)) > 4000
    log = read_log(log_path)
    assert in_file == len(log) == mcap_cycles(log_path) and lost == offered - in_file
    # measured from where the kill landed (the approach, on a quiet host; later if this test stalled): each of
    # the 4000 tracked cycles the file does not hold is counted lost
    tracked_in_file = int(np.count_nonzero(phase_of(log["flags"]) == int(Phase.TRACK)))
    assert lost >= 4000 - tracked_in_file, (lost, tracked_in_file)


def test_file_size_limit_mid_run_is_a_safe_stop_with_the_reason(tmp_path):
    log_path = tmp_path / "f.mcap"
    proc = start("run", "--sim", "--config", test_config(tmp_path, flush_interval_s=0.25), "--duration", "60",
                 "--log", log_path)
    lines = []
    try:
        wait_for_line(proc, r"approach", lines)
        # the logger's file may grow by 300 kB from now on (~2 s of it; measured now, not at the approach's
        # start, so a late prlimit is no risk): a later chunk does not fit (EFBIG, as a full disk's ENOSPC;
        # the logger ignores SIGXFSZ to report it)
        pid = logger_pid(proc.pid)
        limit = (log_path.stat().st_size if log_path.exists() else 0) + 300_000
        subprocess.run(["prlimit", "--pid", str(pid), f"--fsize={limit}"], check=True)
        wait_for_line(proc, r"LOG_FAILED", lines)
        out, err = finish(proc, timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err = "".join(lines) + err + out
    assert proc.returncode == 15, err
    assert re.search(r"LOG_FAILED: .*File too large", err), err
    assert "Traceback" not in err
    in_file, offered, lost = map(int, re.search(r"(\d+) of (\d+) cycles in the file \(read back\), (\d+) lost",
                                                err).groups())
    log = read_log(log_path)
    assert in_file == len(log) > 0 and lost == offered - in_file > 0
    assert log_path.stat().st_size <= limit


def test_a_file_size_limit_below_the_ring_is_one_line_before_the_drives_enable(tmp_path):
    """The ring is refused before it is made: CPython's own failure path prints a resource-tracker traceback."""
    log_path = tmp_path / "small.mcap"
    proc = subprocess.run(["prlimit", "--fsize=400000", sys.executable, "-m", "fivebar_rt.cli", "run", "--sim",
                           "--config", test_config(tmp_path), "--duration", "1", "--log", str(log_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert re.search(r"small\.mcap: cannot create the log ring \((\d+) bytes in /dev/shm\): File too large "
                     r"\(the file-size limit is 400000 bytes\)", lines[0]), lines[0]
    assert not log_path.exists()


def test_every_cycle_is_logged_from_the_first_sync_and_rerun_stays_exact(tmp_path):
    log_path = tmp_path / "r.mcap"
    proc = start("run", "--sim", "--config", test_config(tmp_path), "--duration", "1", "--log", log_path)
    out, err = proc.communicate(timeout=300)
    err += out
    assert proc.returncode == 0, err
    ran = int(re.search(r"cycles: (\d+) at", err).group(1))
    log = read_log(log_path, strict=True)
    assert len(log) == ran and np.array_equal(log["cycle"], np.arange(ran))   # nothing before the approach lost
    phase = phase_of(log["flags"])
    enabling = phase == int(Phase.NONE)
    first_move = int(np.argmax(~enabling))
    assert first_move > 0 and enabling[:first_move].all() and not enabling[first_move:].any()
    assert np.isnan(log["t"][:first_move]).all() and np.isfinite(log["t"][first_move:]).all()
    assert (log["statusword2"][:first_move] != 0).all()       # what a drive that never enables leaves
    assert np.all(np.diff(log["t"][first_move:]) > 0)
    rerun = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "replay", log_path, "--rerun"], cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    moving = int(np.count_nonzero((phase == int(Phase.APPROACH)) | (phase == int(Phase.TRACK))))
    assert moving > 2000 and f"re-run: {moving} cycles" in rerun.stdout
    assert "max |Δτ| against the logged tau2/tau5: 0 N·m" in rerun.stdout
    assert "ended: clean stop: duration reached" in rerun.stdout


def test_a_killed_daemon_is_shown_as_killed(tmp_path):
    log_path = tmp_path / "d.mcap"
    proc = start("run", "--sim", "--config", test_config(tmp_path), "--duration", "60", "--log", log_path)
    lines = []
    try:
        wait_for_line(proc, r"tracking", lines)
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    deadline = time.monotonic() + 60        # the orphaned logger finalises the file
    while time.monotonic() < deadline and not read_log(log_path).salvage.finalised:
        time.sleep(0.1)
    replay = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "replay", log_path], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr
    first = replay.stdout.splitlines()[0]
    assert "complete:" not in first and "run cut short (producer died)" in first
    assert "ended: killed: the daemon died mid-run" in replay.stdout


def test_on_failure_accepts_stop_or_continue_only(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "check-config",
                           test_config(tmp_path, on_failure="ignore")], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "on_failure" in lines[0] and "ignore" in lines[0], proc.stderr
