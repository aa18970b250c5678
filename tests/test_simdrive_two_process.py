"""Two processes: `simdrive` in a child process, the master here, over
python-can-remote on 127.0.0.1 (a random free port), at 100 Hz.

The bridge is `python -m can_remote --interface virtual --host 127.0.0.1`;
the child runs `fivebar_rt.sim.simdrive.main` (the `simdrive` subcommand's
body) with a stand-in plant, so the test does not depend on the robot model.
"""
import collections
import math
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml
from support import PATIENT_HEARTBEAT_MS, free_port, patient_profile, wait_port

from fivebar_rt.config import REPO_ROOT
from fivebar_rt.fieldbus import AxisConfig, CiA402State, Master, load_profile, open_bus
from fivebar_rt.hardware import Power

pytest.importorskip("can_remote")

CHILD = """
import sys, types
from fivebar_rt.sim import simdrive
from fivebar_rt.sim.plant import StandInPlant
plant = types.ModuleType("fivebar_rt.sim.plant")
plant.make_plant = lambda path: StandInPlant(dt=0.01)
sys.modules["fivebar_rt.sim.plant"] = plant
sys.exit(simdrive.main(sys.argv[1:]))
"""
RATE_HZ = 100.0
WINDOW = 100        # judged cycles
MAX_CYCLES = 1500   # 15 s


def _fifo():
    """The drives' process and its bus bridge stand in for hardware: SCHED_FIFO where permitted, so the
    PC's other load does not starve them (a real drive is not starved by it either)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))
    except OSError:
        pass


@pytest.fixture
def bridge():
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "can_remote", "--interface", "virtual", "--channel",
                               f"twoproc{port}", "--host", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=_fifo)
    try:
        wait_port(port, 10.0)
        yield f"ws://127.0.0.1:{port}/"
    finally:
        server.terminate()
        try:
            server.wait(5)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(5)


def test_master_and_simdrive_in_two_processes(bridge, tmp_path):
    # patient heartbeats (support.patient_profile); their loss is tested in one process (test_fieldbus_master)
    profile_path = patient_profile(REPO_ROOT / "drivers" / "delta_asda" / "profile.yaml", tmp_path)
    config = tmp_path / "daemon.yaml"
    config.write_text(yaml.safe_dump({
        "drive_profile": str(profile_path),
        "bus": {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000},   # overridden by --bus
        "axes": {"motor2": {"node_id": 1, "direction": 1, "zero_offset_rad": math.radians(100)},
                 "motor5": {"node_id": 2, "direction": 1, "zero_offset_rad": math.radians(80)}},
    }))
    child = subprocess.Popen([sys.executable, "-c", CHILD, "--config", str(config), "--bus", f"remote:{bridge}"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(REPO_ROOT)}, preexec_fn=_fifo)
    profile = load_profile(profile_path)
    assert profile.heartbeat.master_consumer_ms == profile.heartbeat.drive_consumer_ms == PATIENT_HEARTBEAT_MS
    axes = (AxisConfig(1, 1, math.radians(100)), AxisConfig(2, 1, math.radians(80)))
    bus = None
    master = None
    try:
        end = time.monotonic() + 20
        while True:                                  # the child connects to the bridge when it is ready
            if child.poll() is not None:
                raise AssertionError(f"simdrive exited early: {child.stderr.read()}")
            line = child.stderr.readline()
            if "SIGINT/SIGTERM to stop" in line:
                break
            assert time.monotonic() < end, "simdrive did not start"
        bus = open_bus({"interface": "remote", "channel": bridge, "bitrate": 1_000_000})
        period = 1.0 / RATE_HZ
        master = Master(bus, profile, axes, period_s=period, sdo_timeout_s=5.0)
        master.boot(5.0)
        master.configure()
        master.start()
        master.enable()
        period_ns = int(period * 1e9)
        next_t = time.monotonic_ns()
        window = collections.deque(maxlen=WINDOW)   # freshness of the last judged cycles

        def fresh_enough():
            return len(window) == WINDOW and sum(window) >= 0.95 * WINDOW
        cycles = 0
        enabled_at = None
        th_first = None
        # Until 120 cycles after enable with WINDOW judged cycles in a row ≥ 95 % fresh, bounded: a host
        # stall of either process (or the bridge) spoils the cycles around it, not the exchange after it.
        for k in range(MAX_CYCLES):
            started_on_time = time.monotonic_ns() - next_t <= period_ns
            master.send_sync()
            fb = master.collect(next_t + int(0.6 * period_ns))
            # a cycle in which this process stalled (a late start, or collect returning past the period) is not
            # judged: the drives' process cannot answer a SYNC the master sent late, nor in time for a late read
            if started_on_time and time.monotonic_ns() - next_t <= period_ns:
                window.append(fb.complete)
            cycles += 1
            if enabled_at is None and master.power() is Power.ENABLED:
                enabled_at = k
                th_first = fb.axes[0].angle_rad
                window.clear()
            master.command(0.2, -0.2)
            if enabled_at is not None and k - enabled_at >= 120 and fresh_enough():
                break
            next_t += period_ns
            time.sleep(max(0.0, (next_t - time.monotonic_ns()) / 1e9))
        # ~6 cycles on a quiet host; after a stall the cycles it spoiled run back to back, not waiting for the drives:
        # 1 s bounds a 900 ms stall, well below MAX_CYCLES
        assert enabled_at is not None and enabled_at < 100, master.states()
        assert cycles - enabled_at >= 120
        assert fresh_enough(), (sum(window), len(window), cycles)
        assert master.states() == (CiA402State.OPERATION_ENABLED,) * 2
        # constant torque on the stand-in plant: axis 2 speeds up forwards, axis 5 backwards
        assert fb.axes[0].angle_rad - th_first > 0.05
        assert fb.axes[1].angle_rad < math.radians(80) - 0.05
        assert fb.axes[0].torque_actual_nm == pytest.approx(0.2, abs=0.002)
        assert not fb.heartbeat_lost and not fb.booted_unexpectedly and fb.malformed == 0
        master.shutdown()
    finally:
        if master is not None:
            master.shutdown()
        if bus is not None:
            bus.shutdown()
        child.send_signal(signal.SIGTERM)
        try:
            rc = child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait(5)
            rc = None
    assert rc == 0
