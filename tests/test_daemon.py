"""The daemon against simulated CiA 402 drives over real CANopen frames on python-can `virtual`."""
import dataclasses
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from support import daemon_config_copy, free_port, patient_profile, wait_port

from fivebar_rt import report
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.fieldbus import Master
from fivebar_rt.fieldbus.cia402 import STOPPED_STATES
from fivebar_rt.loop import Daemon, Outcome, simulated_drives
from fivebar_rt.safety import Fault, FaultClass

CONFIG = load_daemon_config(CONFIG_DIR / "fivebar.yaml")


@pytest.fixture
def daemon_on_sim():
    """Build a daemon on booted, configured simulated drives; tear everything down after."""
    made = []

    def make(duration_s=2.0, **safety_changes):
        # Overruns from VM host pauses are not what these tests are about (test_rt and the
        # safety unit tests hold that policy), so the streak limit is lifted here.
        safety = dataclasses.replace(CONFIG.safety, **({"overrun_streak": 10_000} | safety_changes))
        # In-process: keep pytest itself off SCHED_FIFO and mlockall.
        loop = dataclasses.replace(CONFIG.loop, rt_priority=None, cpus=None, lock_memory=False)
        config = CONFIG.replace(safety=safety, loop=loop)
        period = 1.0 / config.loop.rate_hz
        bus, drives = simulated_drives(config, None, period)
        # drives.poll looked up at each call: _inject_when_tracking wraps it, to act on the loop's own thread
        master = Master(bus, config.profile, (config.axes.motor2, config.axes.motor5), period,
                        service=lambda: drives.poll(), sdo_timeout_s=5.0)   # SDO: a host stall's bound
        made.append((bus, drives, master))
        master.boot(3.0)
        master.configure()
        master.start()
        drives.stop_thread()
        messages = []
        daemon = Daemon(config, master, duration_s=duration_s, out=messages.append)
        daemon.messages = messages
        return daemon, drives, master

    yield make
    for bus, drives, master in made:
        assert master.shutdown() is None          # the service hook answers the shutdown frames on this thread
        drives.close()
        drives.bus.shutdown()
        bus.shutdown()


def test_drives_boot_enable_and_a_circle_is_tracked_within_target(daemon_on_sim):
    daemon, drives, master = daemon_on_sim(duration_s=2.0)
    outcome = daemon.run()
    assert outcome.exit_code == 0, outcome.reason
    assert outcome.reason == "duration reached"
    assert daemon.tracked_s >= 2.0 - 1e-9
    assert daemon.tracking_rms_mm <= 0.2
    assert daemon.error_max * 1e3 <= 1.0
    assert all(s in STOPPED_STATES for s in master.states())
    assert master.feedback.tpdo >= 2 * daemon.cycle - 4


def _inject_when_tracking(daemon, drives, action, after_s=0.3):
    """Run `action` once the daemon has tracked for `after_s`, on the loop's own thread (in the drives' poll,
    the master's service hook, after the SYNC): the cycle it ran at is the cycle it acted in, which a thread
    reading the cycle and then acting (a GIL hand-off or a stall between the two) could not promise."""
    at = {}
    poll = drives.poll

    def poll_and_inject(*args, **kwargs):
        if not at and daemon.error_n * daemon.period_s >= after_s:
            at["cycle"] = daemon.cycle
            action()
        return poll(*args, **kwargs)

    drives.poll = poll_and_inject
    return at


@pytest.mark.parametrize("name, inject, fault, detect_cycles", [
    ("tpdo dropped", lambda d: d.drop_tpdo(1, from_cycle=0), Fault.TPDO_MISSING, 3 + 3),
    ("heartbeat stopped", lambda d: d.stop_heartbeat(2), Fault.HEARTBEAT_LOST, 60 + 20 + 5),
    ("drive fault", lambda d: d.raise_fault(1), None, 5),
    ("encoder jump", lambda d: d.jump_position(2, 20000), Fault.ENCODER_JUMP, 3),
    ("power cycle", lambda d: d.power_cycle(2), Fault.DRIVE_REBOOTED, 5),
])
def test_each_injected_fault_ends_in_a_bounded_safe_stop(daemon_on_sim, name, inject, fault, detect_cycles):
    daemon, drives, master = daemon_on_sim(duration_s=5.0)
    at = _inject_when_tracking(daemon, drives, lambda: inject(drives))
    outcome = daemon.run()
    if fault is None:  # a drive fault arrives as EMCY and Fault; either is reported first
        assert daemon.fault in (Fault.EMCY, Fault.DRIVE_FAULT)
    else:
        assert daemon.fault is fault, (outcome.reason, daemon.messages)
    assert outcome.exit_code == int(daemon.fault.fault_class) != 0
    assert daemon.fault.name in outcome.reason
    assert "cycle" in at, (outcome.reason, daemon.messages)
    assert daemon.seq.stop_started_cycle - at["cycle"] <= detect_cycles
    assert daemon.stop_done_cycle - daemon.seq.stop_started_cycle <= CONFIG.safety.stop_timeout_cycles
    assert not daemon.stop_unconfirmed or fault in (Fault.HEARTBEAT_LOST, Fault.DRIVE_REBOOTED, Fault.TPDO_MISSING)
    assert any(m.startswith("fivebar-rt: stopping:") for m in daemon.messages)


def test_an_emcy_frame_is_logged_as_an_event_with_its_code_and_meaning(daemon_on_sim, tmp_path):
    from fivebar_rt.log import LogWriter, read_log
    daemon, drives, master = daemon_on_sim(duration_s=5.0)
    path = tmp_path / "emcy.mcap"
    with LogWriter(path, {"test": "emcy"}, {}, CONFIG.loop.rate_hz) as log:
        daemon.log = log
        _inject_when_tracking(daemon, drives, lambda: drives.raise_fault(1, code=0x2310, register=0x02))
        daemon.run()
    emcy = [e for e in read_log(path, strict=True).events if e.kind == "emcy"]
    assert [e.code for e in emcy] == [0x2310]
    assert "node 1: EMCY 0x2310 (current error), error register 0x03" in emcy[0].text
    assert any("EMCY 0x2310" in m for m in daemon.messages)


def test_following_error_limit_stops_the_robot(daemon_on_sim):
    daemon, drives, master = daemon_on_sim(duration_s=3.0, approach_following_error_m=1e-6)
    outcome = daemon.run()
    assert daemon.fault is Fault.FOLLOWING_ERROR
    assert outcome.exit_code == FaultClass.MOTION == 12
    assert "limit 0.001 mm" in outcome.reason
    assert all(s in STOPPED_STATES for s in master.states())


def test_malformed_frames_are_counted_and_ignored(daemon_on_sim):
    daemon, drives, master = daemon_on_sim(duration_s=1.0)
    sent = {}

    def flood():
        sent["n"] = sum(drives.send_malformed(kind, 1) for kind in ("wrong_dlc", "unknown_cob_id", "garbage"))

    _inject_when_tracking(daemon, drives, flood, after_s=0.2)
    outcome = daemon.run()
    assert outcome.exit_code == 0, outcome.reason
    fb = master.feedback
    assert sent["n"] == 6
    assert fb.malformed >= 4 and fb.unknown >= 2
    assert daemon.tracking_rms_mm <= 0.2


# --- the daemon as a real process ----------------------------------------------------------
def _start(*args, realtime: bool = False):
    return subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_fifo if realtime else None)


def _fifo():
    """A stand-in for hardware (the simulated drives' process, its bus bridge) gets SCHED_FIFO where
    permitted: a real drive is not starved by the PC's other processes, and the test is not about that."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
    except OSError:
        pass


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_the_daemon_safely_with_exit_0(tmp_path, sig):
    config = daemon_config_copy(tmp_path, ("overrun_streak: 5", "overrun_streak: 10000"))
    sock = str(tmp_path / "s.sock")
    proc = _start("run", "--sim", "--config", str(config), "--socket", sock)
    _wait_for_status(sock, "track", timeout_s=60, tracked_s=0.3, proc=proc)   # its own tracked time, not ours
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert f"stopped: signal {sig.name} (exit code 0)" in out
    tracked = float(out.split("tracked ")[1].split(" s")[0])
    assert tracked >= 0.25
    rms = float(out.split("tracking error: RMS ")[1].split(" mm")[0])
    assert rms <= 0.2


def test_drive_that_never_boots_gives_a_clear_error(tmp_path):
    proc = _start("run", "--bus", f"virtual:nobody-{os.getpid()}", "--duration", "1")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == FaultClass.SETUP == 3
    assert "did not boot within 3" in out + err
    assert "Traceback" not in err


@pytest.mark.parametrize("bus, expected", [
    ("nosuchbus:can0", "--bus"),
    ("virtual", "--bus"),
])
def test_bad_bus_gives_one_clear_line(bus, expected):
    proc = _start("run", "--bus", bus, "--duration", "1")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    errors = [line for line in err.splitlines() if line.startswith("fivebar-rt: error:")]
    assert len(errors) == 1 and expected in errors[0] and "Traceback" not in err


def test_socketcan_unavailable_is_reported_cleanly():
    import socket
    if hasattr(socket, "AF_CAN"):
        try:
            socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
            pytest.skip("this kernel has SocketCAN: covered by test_vcan_daemon")
        except OSError:
            pass
    proc = _start("run", "--bus", "socketcan:vcan0", "--duration", "1")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode in (2, 3)
    errors = [line for line in err.splitlines() if line.startswith("fivebar-rt: error:")]
    assert "Traceback" not in err and len(errors) == 1 and "socketcan" in errors[0]


def test_daemon_and_simdrive_as_two_processes_over_can_remote(tmp_path):
    pytest.importorskip("can_remote")
    port = free_port()
    bus = f"remote:ws://127.0.0.1:{port}/"
    # The drives are a process of their own behind a websocket bridge: patient heartbeats (support.patient_profile);
    # their loss is tested in process (test_fieldbus_master, the faults above).
    profile = patient_profile(CONFIG_DIR.parent / "drivers" / "delta_asda" / "profile.yaml", tmp_path)
    # Both processes read the same config, so the simulated plant steps the daemon's period per SYNC.
    config = daemon_config_copy(
        # 100 Hz (the lowest rate the gains hold): at 200 Hz two fresh-clone CI runs on a slow host starved the
        # daemon (wake p99 2.5–5.5 ms, TPDO wait p99 5.1–6.5 ms against a 4.5 ms wait) into following-error stops
        tmp_path, ("rate_hz: 1000.0", "rate_hz: 100.0"), ("overrun_streak: 5", "overrun_streak: 10000"),
        (f"drive_profile: {CONFIG_DIR.parent / 'drivers'}/delta_asda/profile.yaml", f"drive_profile: {profile}"),
        # the bridge adds ms-long stalls on a loaded 2-core machine; loss detection is tested above
        ("tpdo_missing_cycles: 3", "tpdo_missing_cycles: 2"),   # the bound in time, 20 ms at 100 Hz
        # the bridge's round trip (median 2.4–2.9 ms under load) against 0.6 × 10 ms: most of the wait in one
        # TPDO; a TPDO later than the wait is stale data, so the bridge needs the longer wait
        ("tpdo_wait_fraction: 0.6", "tpdo_wait_fraction: 0.9"),
        ("socket: /run/fivebar_rt/control.sock", "socket: null"),
        ("calibration_file: /var/lib/fivebar_rt/calibration.yaml", f"calibration_file: {tmp_path / 'calibration.yaml'}"))
    server = subprocess.Popen([sys.executable, "-m", "can_remote", "--interface", "virtual", "--channel",
                               f"daemon{port}", "--host", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=_fifo)
    drives = None
    try:
        wait_port(port, 10.0)
        drives = _start("simdrive", "--config", str(config), "--bus", bus, realtime=True)
        started = drives.stderr.readline()          # its start line: serving (bounded by the process's life)
        assert "SIGINT/SIGTERM to stop" in started, started + drives.stderr.read()
        # A real bus and incremental encoders: no enable without a calibration (nothing moves) ...
        refused = _start("run", "--config", str(config), "--bus", bus, "--duration", "2")
        out, err = refused.communicate(timeout=60)
        assert refused.returncode == FaultClass.CALIBRATION == 5, out + err
        assert "not enabling the drives: no calibration file" in err and "Traceback" not in err
        # ... until `calibrate` has read both drives in the reference posture (where simdrive starts).
        calibrated = _start("calibrate", "--config", str(config), "--bus", bus)
        out, err = calibrated.communicate(timeout=60)
        assert calibrated.returncode == 0, out + err
        assert "motor 2: node 1, 0 counts" in out and (tmp_path / "calibration.yaml").exists()
        # A 20 ms gap in one drive's TPDOs is a fault the daemon must act on, and a host stall of the
        # bridge or the drives' process makes one: such a run must end in that safe stop, and a
        # further run (the drives stay calibrated: same process, no power cycle) must then track.
        # A loaded CI host once stalled three runs in a row: up to ten, each bounded by its duration. A stall
        # shorter than the TPDO bound leaves the loop a few cycles of late feedback instead (on CI: the TPDO
        # wait's p99 5.1 ms against its 4.5 ms), two periods of delay where the law predicts one, and the guard
        # stops that run on its following error: the same safe stop, of the motion class.
        stall_stops = {FaultClass.COMMUNICATION: "stopping: TPDO_MISSING",
                       FaultClass.MOTION: "stopping: FOLLOWING_ERROR"}
        # A run that a stall slowed without stopping (overruns counted) may track worse; it is tried again too,
        # so the 1 mm below is judged on a run the host let keep its deadlines (CI once: 1.26 mm RMS).
        for _attempt in range(10):
            daemon = _start("run", "--config", str(config), "--bus", bus, "--duration", "2")
            out, err = daemon.communicate(timeout=60)
            if daemon.returncode == 0:
                stalled = "overruns: 0 late wake, 0 slow cycle" not in out
                if not stalled or float(out.split("tracking error: RMS ")[1].split(" mm")[0]) <= 1.0:
                    break
                continue
            assert daemon.returncode in stall_stops, out + err
            assert stall_stops[daemon.returncode] in err and "Traceback" not in err, out + err
        assert daemon.returncode == 0, out + err
        assert "stopped: duration reached (exit code 0)" in out
        assert float(out.split("tracked ")[1].split(" s")[0]) >= 2.0 - 1e-9
        assert float(out.split("tracking error: RMS ")[1].split(" mm")[0]) <= 1.0
        drives.send_signal(signal.SIGTERM)
        assert drives.wait(10) == 0
    finally:
        for proc in (drives, server):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(5)


def _wait_for_status(sock: str, state: str, timeout_s: float = 30.0, tracked_s: float = 0.0, proc=None) -> dict:
    """Poll the operator socket until the daemon reports `state` (and at least `tracked_s` tracked); bounded.
    Given the daemon's `proc`, a timeout (or its exit) kills it and the failure carries its output."""
    from fivebar_rt.ops.client import OperatorError, request

    end, seen = time.monotonic() + timeout_s, None
    while time.monotonic() < end and (proc is None or proc.poll() is None):
        try:
            status = request(sock, "status")
            seen = status.get("state")
            if seen == state and (status.get("tracking") or {}).get("tracked_s", 0.0) >= tracked_s:
                return status
        except (OperatorError, OSError):
            pass
        time.sleep(0.02)
    output = ""
    if proc is not None:
        proc.kill()
        output = "\n".join(proc.communicate(timeout=20))
    raise AssertionError(f"{sock}: never reported state {state!r} (tracked ≥ {tracked_s} s) within {timeout_s} s; "
                         f"last state {seen!r}\n{output}")


def test_sigterm_during_setup_never_enables_the_drives(tmp_path):
    """A drive that never answers keeps the daemon in boot; SIGTERM then ends it with exit 0, nothing enabled."""
    # A boot timeout well beyond a host stall: the signal lands in set-up (which ends at the timeout).
    config = daemon_config_copy(tmp_path, ("boot_timeout_s: 3.0", "boot_timeout_s: 8.0"))
    sock = str(tmp_path / "s.sock")
    proc = _start("run", "--config", str(config), "--bus", f"virtual:silent-{os.getpid()}", "--socket", sock)
    _wait_for_status(sock, "setup")    # the set-up handlers are in place before the socket answers
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, out + err
    assert "stop during set-up (signal SIGTERM): drives not enabled" in out + err
    assert "Traceback" not in err


def test_a_control_law_too_slow_for_the_period_is_a_timing_fault(daemon_on_sim):
    """Each cycle burns 1.2 ms of this thread's CPU: the loop's own code is too slow, the robot stops (exit 13)
    within half the judging window. Host pauses, by contrast, are counted but not faulted."""
    daemon, drives, master = daemon_on_sim(duration_s=3.0, overrun_streak=5)

    class SlowStep:
        """The daemon's control step with a slow compute (a compiled step's methods cannot be replaced)."""

        def __init__(self, step):
            object.__setattr__(self, "step", step)

        def __getattr__(self, name):
            return getattr(self.step, name)

        def __setattr__(self, name, value):
            setattr(self.step, name, value)

        def compute(self, *args):
            spin_until = time.thread_time_ns() + 1_200_000
            while time.thread_time_ns() < spin_until:
                pass
            return self.step.compute(*args)

    daemon.step = SlowStep(daemon.step)
    outcome = daemon.run()
    assert daemon.fault is Fault.OVERRUN_STREAK, outcome.reason
    assert outcome.exit_code == FaultClass.TIMING == 13
    # judged over a window (rt.OwnSlowness): half of it slow by our own CPU, then the streak counts
    assert daemon.seq.stop_started_cycle - daemon.seq.motion_start_cycle <= daemon.own_slowness.window // 2 + 2
    assert all(s in STOPPED_STATES for s in master.states())


def test_the_log_section_of_the_config_reaches_the_writer(tmp_path):
    """rotate_s and scene_hz from `log:` shape the daemon's files (they were once silently dropped)."""
    from fivebar_rt.log import log_parts, read_log
    from fivebar_rt.loop import run

    loop = dataclasses.replace(CONFIG.loop, rt_priority=None, cpus=None, lock_memory=False)
    safety = dataclasses.replace(CONFIG.safety, overrun_streak=10_000)
    log = dataclasses.replace(CONFIG.log, rotate_s=0.5, scene_hz=0.0)
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        outcome, _ = run(CONFIG.replace(loop=loop, safety=safety, log=log), sim=True, duration_s=1.2,
                         log_path=str(tmp_path / "run.mcap"), out=lambda text: None, socket_path=None)
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
    assert outcome.exit_code == 0, outcome.reason
    parts = log_parts(tmp_path / "run.mcap")
    assert len(parts) == len(list(tmp_path.glob("run*.mcap")))
    logged = read_log(tmp_path / "run.mcap", all_parts=True, strict=True)
    t = logged["t"][np.isfinite(logged["t"])]   # the enable cycles have no path time yet (NaN)
    # a new part each time a record's t is 0.5 s past its part's first finite t (the approach has t < 0)
    assert len(parts) == int((t[-1] - t[0]) // 0.5) + 1 >= 5
    for part in parts[:-1]:
        span = read_log(part, strict=True)["t"]
        span = span[np.isfinite(span)]
        assert 0.49 <= span[-1] - span[0] < 0.5
    assert logged.salvage.cycle_gaps == 0 and len(logged) == logged["cycle"][-1] + 1
    assert "/fivebar/scene" not in (tmp_path / "run.mcap").read_bytes().decode("latin-1")


def test_host_stalls_of_the_whole_process_are_late_wakes_not_drive_faults(tmp_path):
    """SIGSTOP the `run --sim` process for 150 ms, three times while it tracks, with the shipped
    config: the in-process drives run on simulated time and the master does not count its own stall
    against their heartbeats, so the run ends at its duration with exit 0 and the stalls counted."""
    sock = str(tmp_path / "s.sock")
    proc = _start("run", "--sim", "--duration", "6", "--socket", sock)
    try:
        _wait_for_status(sock, "track", timeout_s=60, proc=proc)
        for _ in range(3):
            proc.send_signal(signal.SIGSTOP)
            time.sleep(0.15)
            proc.send_signal(signal.SIGCONT)
            time.sleep(0.3)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, out + err
    assert "stopped: duration reached (exit code 0)" in out
    missed = int(out.split("missed deadlines: ")[1].split()[0])
    assert missed >= 3 * 100, out       # each 150 ms stall skips ~150 deadlines of 1 ms
    assert float(out.split("tracking error: RMS ")[1].split(" mm")[0]) <= 0.2


def test_a_summary_before_any_tracking_has_no_nan(daemon_on_sim):
    """No samples, no number: the summary says so instead of printing nan (and status has null)."""
    daemon, drives, master = daemon_on_sim()
    text = report.summary_text(daemon, Outcome(0, "signal SIGTERM"))
    assert "nan" not in text.lower()
    assert "tracking error: no tracking yet" in text and "no cycles timed yet" in text
    assert daemon.tracking_rms_mm is None and report.status(daemon)["tracking"]["rms_mm"] is None
