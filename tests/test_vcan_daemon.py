"""`fivebar-rt simdrive` and `fivebar-rt run` as two processes on SocketCAN vcan0, as on a robot PC
whose drives are simulated: calibrate, then a run to its normal stop. Needs
`ip link add dev vcan0 type vcan && ip link set vcan0 up`; skipped cleanly where the kernel has no
AF_CAN or vcan0 does not exist (the development VMs; .github/workflows/ci.yml runs it)."""
import subprocess
import sys
import time

import pytest
from support import daemon_config_copy
from test_fieldbus_socketcan import CHANNEL, _vcan_available

_reason = _vcan_available(CHANNEL)
pytestmark = pytest.mark.skipif(_reason is not None, reason=_reason or "")
BUS = f"socketcan:{CHANNEL}"


def cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def test_vcan_daemon(tmp_path):
    calibration = tmp_path / "calibration.yaml"
    config = daemon_config_copy(
        tmp_path, ("calibration_file: /var/lib/fivebar_rt/calibration.yaml", f"calibration_file: {calibration}"),
        ("socket: /run/fivebar_rt/control.sock", f"socket: {tmp_path / 'control.sock'}"))
    drives = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "simdrive", "--config", str(config),
                               "--bus", BUS], stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 30
        while True:                                   # up when it says so (its numba plant may compile first)
            assert drives.poll() is None, drives.stderr.read()
            line = drives.stderr.readline()
            if "SIGINT/SIGTERM to stop" in line:
                break
            assert time.monotonic() < end, "simdrive did not start"
        done = cli("calibrate", "--config", config, "--bus", BUS)
        assert done.returncode == 0 and calibration.is_file(), done.stderr
        run = cli("run", "--config", config, "--bus", BUS, "--duration", "2", timeout=120)
        assert run.returncode == 0, run.stdout + run.stderr
        assert run.stdout.startswith("stopped: duration reached (exit code 0)") and "tracked 2.00 s" in run.stdout
    finally:
        drives.terminate()
        try:
            drives.wait(10)
        except subprocess.TimeoutExpired:
            drives.kill()
            drives.wait(10)
    assert drives.returncode == 0                     # SIGTERM: simdrive stops cleanly
