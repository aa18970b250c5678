"""Master and simulated drives on SocketCAN vcan0 (a robot PC without drives).

Needs `ip link add dev vcan0 type vcan && ip link set vcan0 up`; skipped
cleanly where the kernel has no AF_CAN (containers, most CI VMs) or vcan0
does not exist.
"""
import math
import socket
import time

import pytest

from fivebar_rt.config import REPO_ROOT
from fivebar_rt.fieldbus import AxisConfig, Master, load_profile, open_bus
from fivebar_rt.hardware import Power

CHANNEL = "vcan0"


def _vcan_available(channel: str) -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"AF_CAN unsupported by the kernel ({exc.strerror})"
    try:
        s.bind((channel,))
    except OSError as exc:
        return f"{channel} not available ({exc.strerror}); ip link add dev {channel} type vcan && ip link set {channel} up"
    finally:
        s.close()
    return None


_reason = _vcan_available(CHANNEL)
pytestmark = pytest.mark.skipif(_reason is not None, reason=_reason or "")


def test_master_and_simulated_drives_on_vcan():
    from fivebar_rt.sim.drives import SimDriveSet
    from fivebar_rt.sim.plant import StandInPlant

    profile = load_profile(REPO_ROOT / "drivers/delta_asda/profile.yaml")
    axes = (AxisConfig(1, 1, math.radians(100)), AxisConfig(2, 1, math.radians(80)))
    mbus = open_bus({"interface": "socketcan", "channel": CHANNEL, "bitrate": 1_000_000})
    sbus = open_bus({"interface": "socketcan", "channel": CHANNEL})
    sim = SimDriveSet(sbus, profile, profile.eds_path, axes, StandInPlant())
    master = Master(mbus, profile, axes, 0.001, service=sim.poll, sdo_timeout_s=5.0)   # SDO: a host stall's bound
    try:
        sim.start_thread()
        master.boot(2.0)
        master.configure()
        master.start()
        sim.stop_thread()
        master.enable()
        complete = 0
        for _ in range(200):
            t = time.monotonic_ns()
            master.send_sync()
            complete += master.collect(t + 600_000).complete
            master.command(0.1, 0.1)
        assert master.power() is Power.ENABLED
        assert complete >= 190
    finally:
        master.shutdown()
        sim.close()
        mbus.shutdown()
        sbus.shutdown()
