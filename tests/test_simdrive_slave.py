"""The simulated drive as a CANopen slave: SDO server (expedited, segmented,
abort codes), NMT, heartbeat, PDO rules — checked with canopen's SDO client
and with raw frames on `virtual`."""
import itertools
import math
import time

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from fivebar_rt.config import REPO_ROOT
from fivebar_rt.fieldbus import AxisConfig, CiA402State, load_profile, open_bus
from fivebar_rt.sim.drives import SimDriveSet
from fivebar_rt.sim.plant import StandInPlant

PROFILE = load_profile(REPO_ROOT / "drivers/delta_asda/profile.yaml")
AXES = (AxisConfig(1, 1, math.radians(100)), AxisConfig(2, 1, math.radians(80)))
_ch = itertools.count()


class Bench:
    def __init__(self, clock="wall"):
        channel = f"slave{next(_ch)}"
        self.sbus = open_bus({"interface": "virtual", "channel": channel})
        self.raw = open_bus({"interface": "virtual", "channel": channel})
        self.plant = StandInPlant()
        self.sim = SimDriveSet(self.sbus, PROFILE, PROFILE.eds_path, AXES, self.plant, clock=clock)
        self.drive = self.sim.drive(1)
        self.cbus = open_bus({"interface": "virtual", "channel": channel})
        self.net = canopen.Network(self.cbus)
        self.net.NOTIFIER_CYCLE = 0.05
        self.node = canopen.RemoteNode(1, canopen.import_od(str(PROFILE.eds_path), 1))
        self.node.sdo.RESPONSE_TIMEOUT = 5.0   # a response returns at once: the bound only covers a host stall
        self.net.add_node(self.node)
        self.net.connect()
        self.sim.start_thread()

    def send(self, cob, data):
        self.raw.send(can.Message(arbitration_id=cob, is_extended_id=False, data=bytes(data)))

    def expect(self, cob, timeout=5.0):
        """The next frame on `cob`: it returns as soon as it comes, so the default bound is generous (a host
        stall only delays it); a short `timeout` only where the test asserts that nothing comes."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.raw.recv(0.05)
            if msg is not None and msg.arbitration_id == cob:
                return bytes(msg.data)
        raise AssertionError(f"no frame on 0x{cob:03X}")

    def wait_for(self, predicate, timeout=10.0):
        """Until the serving thread has made `predicate` true (bounded; a host stall only delays it)."""
        end = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < end, "not reached within the bound"
            time.sleep(0.002)

    def drain(self):
        while self.raw.recv(0.01) is not None:
            pass

    def close(self):
        self.sim.stop_thread()
        self.net.disconnect()
        self.raw.shutdown()
        self.sbus.shutdown()


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


def test_expedited_and_segmented_transfers(bench):
    sdo = bench.node.sdo
    assert int.from_bytes(sdo.upload(0x1000, 0), "little") == 0x00020192          # expedited upload
    assert sdo.upload(0x1008, 0) == b"ASDA-A2 CiA 402 model"                      # segmented upload (21 bytes)
    sdo.download(0x1017, 0, (250).to_bytes(2, "little"), force_segment=True)      # segmented download
    assert bench.drive.value(0x1017, 0) == 250
    sdo.download(0x6060, 0, (4).to_bytes(1, "little", signed=True))               # expedited download
    assert int.from_bytes(sdo.upload(0x6061, 0), "little", signed=True) == 4
    assert sdo[0x6076].raw == 1270                                                # via the EDS types
    assert sdo[0x1018][1].raw == 0


@pytest.mark.parametrize("op, code", [
    (lambda s: s.upload(0x2300, 0), 0x06020000),                          # no such object
    (lambda s: s.upload(0x1018, 9), 0x06090011),                          # no such sub-index
    (lambda s: s.upload(0x6041, 3), 0x06090011),
    (lambda s: s.download(0x6041, 0, b"\x00\x00"), 0x06010002),           # read-only
    (lambda s: s.download(0x1008, 0, b"abcdefgh"), 0x06010002),           # const (segmented)
    (lambda s: s.download(0x6060, 0, b"\x03"), 0x06090030),               # mode not in 0x6502
    (lambda s: s.download(0x6060, 0, b"\x00"), 0x06090030),
    (lambda s: s.download(0x6072, 0, (3001).to_bytes(2, "little")), 0x06090031),   # above HighLimit
    (lambda s: s.download(0x6040, 0, b"\x06\x00\x00\x00"), 0x06070012),   # too long
    (lambda s: s.download(0x6064, 0, b"\x01"), 0x06010002),
    (lambda s: s.download(0x1A00, 1, (0x60410010).to_bytes(4, "little")), 0x06010000),   # TPDO1 valid
    (lambda s: s.download(0x1005, 0, (0x40000080).to_bytes(4, "little")), 0x06090030),   # cannot produce SYNC
])
def test_abort_codes(bench, op, code):
    with pytest.raises(SdoAbortedError) as err:
        op(bench.node.sdo)
    assert err.value.code == code


def test_pdo_mapping_procedure_is_enforced(bench):
    sdo = bench.node.sdo
    w = lambda i, s, v, n=4: sdo.download(i, s, v.to_bytes(n, "little"))   # noqa: E731
    with pytest.raises(SdoAbortedError) as err:
        w(0x1800, 1, 0x40000185)                          # COB-ID change of a valid PDO
    assert err.value.code == 0x06090030
    w(0x1800, 1, 0xC0000181)                              # 1. PDO off
    with pytest.raises(SdoAbortedError) as err:
        w(0x1A00, 1, 0x60640020)                          # entries only while sub 0 = 0
    assert err.value.code == 0x06010000
    w(0x1A00, 0, 0, 1)                                    # 2. mapping off
    w(0x1A00, 1, 0x10000020)                              # 3. 0x1000 is not PDO-mappable ...
    with pytest.raises(SdoAbortedError) as err:
        w(0x1A00, 0, 1, 1)                                # ... refused when the mapping is enabled
    assert err.value.code == 0x06040041
    w(0x1A00, 1, 0x60640020)
    w(0x1A00, 2, 0x606C0020)
    w(0x1A00, 3, 0x60410010)
    with pytest.raises(SdoAbortedError) as err:
        w(0x1A00, 0, 3, 1)                                # 80 bits > 64
    assert err.value.code == 0x06040042
    w(0x1A00, 3, 0x60410008)                              # wrong length for a 16-bit object
    with pytest.raises(SdoAbortedError) as err:
        w(0x1A00, 0, 3, 1)
    assert err.value.code == 0x06040043
    w(0x1A00, 0, 2, 1)                                    # 4. two entries, 64 bits
    w(0x1800, 1, 0x40000181)                              # 5. PDO on
    bench.send(0x000, [0x01, 1])                          # operational
    bench.drain()
    bench.plant.th2 += 1000 * PROFILE.rad_per_count
    bench.send(0x080, [])
    assert bench.expect(0x181) == (1000).to_bytes(4, "little", signed=True) + (0).to_bytes(4, "little")


def test_raw_sdo_protocol_errors(bench):
    bench.drain()
    bench.send(0x601, [0xA0, 0x00, 0x10, 0x00, 0, 0, 0, 0])             # block upload: not supported
    assert bench.expect(0x581) == bytes([0x80, 0x00, 0x10, 0x00]) + (0x05040001).to_bytes(4, "little")
    bench.send(0x601, [0x21, 0x17, 0x10, 0x00, 2, 0, 0, 0])              # segmented download, 2 bytes
    assert bench.expect(0x581)[0] == 0x60
    bench.send(0x601, [0x10 | (5 << 1) | 1, 1, 2, 0, 0, 0, 0, 0])        # toggle 1 first: wrong
    assert bench.expect(0x581) == bytes([0x80, 0x17, 0x10, 0x00]) + (0x05030000).to_bytes(4, "little")
    bench.send(0x601, [0x60, 0, 0, 0, 0, 0, 0, 0])                       # segment without a transfer
    assert bench.expect(0x581)[0] == 0x80
    bench.send(0x601, [0x40, 0x00, 0x10])                               # short frame: ignored
    with pytest.raises(AssertionError):
        bench.expect(0x581, timeout=0.1)


def test_nmt_states_and_resets(bench):
    sdo = bench.node.sdo
    sdo.download(0x1017, 0, (20).to_bytes(2, "little"))
    bench.drain()
    assert bench.expect(0x701) == b"\x7f"                                 # heartbeat, pre-operational
    bench.send(0x000, [0x02, 1])                                         # stop
    bench.wait_for(lambda: bench.drive.nmt == 0x04)
    sdo.RESPONSE_TIMEOUT = 0.2                                           # no answer is the point: wait briefly
    with pytest.raises(SdoCommunicationError):
        sdo.upload(0x1000, 0)                                            # no SDO in stopped
    sdo.RESPONSE_TIMEOUT = 5.0
    bench.drain()
    assert bench.expect(0x701) == b"\x04"
    bench.send(0x000, [0x82, 0])                                         # reset communication (all)
    hb = bench.expect(0x701)
    for _ in range(100):                 # heartbeats of the stopped state (20 ms) sent before the reset is served
        if hb != b"\x04":
            break
        hb = bench.expect(0x701)
    assert hb == b"\x00"                                                  # boot-up
    bench.wait_for(lambda: bench.drive.nmt == 0x7F and bench.drive.value(0x1017, 0) == 0)
    sdo.download(0x6060, 0, b"\x04")
    bench.send(0x000, [0x82, 1])
    bench.expect(0x701)
    assert bench.drive.value(0x6060, 0) == 4                             # application objects survive
    bench.send(0x000, [0x81, 1])                                         # reset node
    bench.expect(0x701)
    bench.wait_for(lambda: bench.drive.value(0x6060, 0) == 0)            # ... but not a node reset


def test_no_tpdo_unless_operational_and_rpdo_length_checked(bench):
    bench.drain()
    bench.send(0x080, [])
    with pytest.raises(AssertionError):
        bench.expect(0x181, timeout=0.1)                                 # pre-operational: no PDO
    bench.send(0x000, [0x01, 0])
    bench.drain()
    bench.send(0x080, [])
    assert len(bench.expect(0x181)) == 2                                 # default TPDO1: statusword
    bench.send(0x201, [0x06])                                            # RPDO1 maps 2 bytes: 1 is short
    emcy = bench.expect(0x081)
    assert emcy[:2] == (0x8210).to_bytes(2, "little")
    assert bench.drive.state == CiA402State.SWITCH_ON_DISABLED


def test_consumer_heartbeat_timeout_faults_the_drive(bench):
    sdo = bench.node.sdo
    sdo.download(0x1016, 1, ((127 << 16) | 30).to_bytes(4, "little"))
    time.sleep(0.1)
    assert bench.drive.state == CiA402State.SWITCH_ON_DISABLED           # monitoring waits for a heartbeat
    bench.drain()
    bench.send(0x77F, [0x05])                                            # the master's heartbeat, once
    emcy = bench.expect(0x081)
    assert emcy[:3] == (0x8130).to_bytes(2, "little") + bytes([0x11])
    bench.wait_for(lambda: bench.drive.state == CiA402State.FAULT)      # after the 1 ms fault reaction
    with pytest.raises(SdoAbortedError) as err:
        sdo.download(0x1016, 1, (30).to_bytes(2, "little"))                  # too short for UNSIGNED32
    assert err.value.code == 0x06070013


def test_in_process_drives_time_their_heartbeat_consumer_in_syncs():
    """clock='sync' (the drives of `run --sim`): wall time with no SYNC (the whole process stalled) is no
    time for the drives, while SYNCs without the master's heartbeat still time it out, after the
    consumer time counted in SYNC periods (dt = 1 ms here)."""
    bench = Bench(clock="sync")
    try:
        sdo = bench.node.sdo
        sdo.download(0x1016, 1, ((127 << 16) | 30).to_bytes(4, "little"))   # consumer: 30 ms
        bench.send(0x000, [0x01, 0])                                       # operational
        bench.send(0x77F, [0x05])                                          # the master's heartbeat, once
        time.sleep(0.3)                                                    # 10x the consumer time, no SYNC
        assert bench.drive.stats["heartbeat_timeouts"] == 0 and bench.drive.state != CiA402State.FAULT
        for n in range(1, 200):
            bench.send(0x080, [])
            bench.wait_for(lambda n=n: bench.sim.syncs == n)
            time.sleep(0.001)                                              # let its timers run
            if bench.drive.stats["heartbeat_timeouts"]:
                break
        assert 29 <= n <= 33, n
        bench.send(0x080, [])                                              # the 1 ms fault reaction: one SYNC
        bench.wait_for(lambda: bench.drive.state == CiA402State.FAULT)
        assert bench.drive.value(0x603F, 0) == 0x8130
    finally:
        bench.close()


def test_the_drives_clock_must_be_wall_or_sync():
    with pytest.raises(ValueError, match="clock"):
        SimDriveSet(open_bus({"interface": "virtual", "channel": "clock-check"}), PROFILE, PROFILE.eds_path, AXES,
                    StandInPlant(), clock="tai")
