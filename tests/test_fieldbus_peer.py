"""The master against drives it did not come with: CiA 402 peers built on python canopen's `LocalNode`.

Everything else in the suite talks to the project's own simulated drives (fivebar_rt/sim), written
with the same understanding of CANopen as the master. Here the other side of the bus is canopen's
stack: its SDO server answers the set-up, its NMT slave and heartbeat producer (a python-can periodic
task) run the network state, its PDO maps — configured over SDO by the master, read back by
canopen from the node's own object dictionary — pack and unpack the TPDOs and RPDOs, and its EMCY
producer sends the emergencies. What the test adds is only what a drive's firmware would: reset
handling, the CiA 402 device state machine (from the standard's tables, not from fivebar_rt) and
answering each SYNC.

The peers run in canopen's receive thread on their own `virtual` bus instance; the master runs its
cyclic path (send_sync, collect, command) on the test's thread, exactly as the loop does. Every wait
is bounded by a cycle count; deadlines are generous so a stalled host only makes a test slower.
"""
import dataclasses
import itertools
import math
import time

import can
import canopen
import pytest

from fivebar_rt.config import REPO_ROOT
from fivebar_rt.fieldbus import AxisConfig, CiA402State, Master, load_profile
from fivebar_rt.hardware import Power
from fivebar_rt.safety import Fault, Guard, SafetyConfig

EDS = REPO_ROOT / "drivers/delta_asda/delta_asda.eds"
AXES = (AxisConfig(node_id=1, direction=1, zero_offset_rad=math.radians(100)),
        AxisConfig(node_id=2, direction=-1, zero_offset_rad=math.radians(80)))
COUNTS_PER_REV, RATED_NM = 131072, 1.27      # drivers/delta_asda/profile.yaml: 17 bits, per mille of 1.27 N·m
_channels = itertools.count()

# CiA 402 (IEC 61800-7-201) device side: statusword per state (bits 0-3, 5, 6), plus bit 4 voltage
# enabled and bit 9 remote as a powered drive under fieldbus control reports them.
STATUSWORD = {"NOT_READY_TO_SWITCH_ON": 0x0000, "SWITCH_ON_DISABLED": 0x0040, "READY_TO_SWITCH_ON": 0x0021,
              "SWITCHED_ON": 0x0023, "OPERATION_ENABLED": 0x0027, "QUICK_STOP_ACTIVE": 0x0007,
              "FAULT_REACTION_ACTIVE": 0x000F, "FAULT": 0x0008}
POWERED = 0x0210


def command(cw: int) -> str:
    """The device command of a controlword (CiA 402 table: bits 7, 3, 2, 1, 0)."""
    if cw & 0x0002 == 0:
        return "disable voltage"
    if cw & 0x0004 == 0:
        return "quick stop"
    if cw & 0x0001 == 0:
        return "shutdown"
    return "enable operation" if cw & 0x0008 else "switch on"


TRANSITIONS = {   # (state, command) -> state
    ("SWITCH_ON_DISABLED", "shutdown"): "READY_TO_SWITCH_ON",
    ("READY_TO_SWITCH_ON", "switch on"): "SWITCHED_ON",
    ("READY_TO_SWITCH_ON", "enable operation"): "SWITCHED_ON",
    ("READY_TO_SWITCH_ON", "disable voltage"): "SWITCH_ON_DISABLED",
    ("READY_TO_SWITCH_ON", "quick stop"): "SWITCH_ON_DISABLED",
    ("SWITCHED_ON", "enable operation"): "OPERATION_ENABLED",
    ("SWITCHED_ON", "shutdown"): "READY_TO_SWITCH_ON",
    ("SWITCHED_ON", "disable voltage"): "SWITCH_ON_DISABLED",
    ("SWITCHED_ON", "quick stop"): "SWITCH_ON_DISABLED",
    ("OPERATION_ENABLED", "switch on"): "SWITCHED_ON",
    ("OPERATION_ENABLED", "shutdown"): "READY_TO_SWITCH_ON",
    ("OPERATION_ENABLED", "disable voltage"): "SWITCH_ON_DISABLED",
    ("OPERATION_ENABLED", "quick stop"): "QUICK_STOP_ACTIVE",
    ("QUICK_STOP_ACTIVE", "disable voltage"): "SWITCH_ON_DISABLED",
}


class PeerDrive:
    """One torque drive: a canopen LocalNode with the Delta EDS, and its firmware's few jobs."""

    def __init__(self, network: canopen.Network, node_id: int):
        self.id = node_id
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(EDS), node_id))
        network.add_node(self.node)            # canopen subscribes its SDO server and NMT slave
        self.node.add_write_callback(self._on_write)
        network.subscribe(0x000, self._on_nmt)  # after canopen's NMT slave has taken the new state
        network.subscribe(0x080, self._on_sync)
        self.state = "SWITCH_ON_DISABLED"
        self.torque_units = 0                   # target torque in effect (applied at SYNC)
        self.prev_cw = 0
        self.syncs = 0                          # SYNCs while operational
        self.answer_sync = True
        self.rpdos = []                         # (SYNC count, controlword, target torque) applied, in order
        self._pdos_loaded = False

    # what the test sets ------------------------------------------------------------------------
    def counts(self, sync: int) -> int:
        """Position actual value the drive reports at its `sync`-th SYNC (a known, moving value)."""
        return self.id * 100_000 - 37 * sync

    def fault(self) -> None:
        self.state = "FAULT_REACTION_ACTIVE"

    # firmware ------------------------------------------------------------------------------------
    def _on_write(self, index, subindex, od, data):
        if index == 0x6060:                     # the mode display follows the mode at once
            self.node.set_data(0x6061, 0, data)

    def _on_nmt(self, can_id, data, timestamp):
        cmd, node = data[0], data[1]
        if node not in (0, self.id):
            return
        if cmd in (0x81, 0x82):                 # reset node / communication: defaults, boot-up, pre-operational
            for index in [i for i in self.node.data_store if cmd == 0x81 or 0x1000 <= i < 0x2000]:
                del self.node.data_store[index]
            self._pdos_loaded = False
            self.node.nmt.send_command(cmd)    # canopen sends the boot-up frame
            self.node.nmt.state = "PRE-OPERATIONAL"   # ... and starts the heartbeat of 0x1017
        elif cmd == 0x01 and not self._pdos_loaded:   # operational: the PDOs as the master configured them
            self.node.tpdo.read(from_od=False)
            self.node.rpdo.read(from_od=False)
            self._pdos_loaded = True

    def _on_sync(self, can_id, data, timestamp):
        if self.node.nmt.state != "OPERATIONAL":
            return
        self.syncs += 1
        rpdo = self.node.rpdo[1]
        if rpdo.is_received:                    # synchronous RPDO: takes effect at this SYNC
            rpdo.is_received = False
            cw, units = rpdo[0x6040].raw, rpdo[0x6071].raw
            self.rpdos.append((self.syncs, cw, units))
            if cw & 0x80 and not self.prev_cw & 0x80 and self.state == "FAULT":
                self.state = "SWITCH_ON_DISABLED"        # fault reset: rising edge of bit 7
            elif self.state not in ("FAULT", "FAULT_REACTION_ACTIVE"):
                self.state = TRANSITIONS.get((self.state, command(cw)), self.state)
            self.prev_cw = cw
            self.torque_units = units if self.state == "OPERATION_ENABLED" else 0
        if self.state != "OPERATION_ENABLED":
            self.torque_units = 0
        if self.answer_sync:
            tpdo = self.node.tpdo[1]
            tpdo[0x6041].raw = STATUSWORD[self.state] | POWERED
            tpdo[0x6064].raw = self.counts(self.syncs)
            tpdo[0x6077].raw = self.torque_units   # torque actual: the command in effect
            tpdo.transmit()
        if self.state == "FAULT_REACTION_ACTIVE":    # torque off, then Fault from the next SYNC
            self.state = "FAULT"


def _profile(**heartbeat):
    """The Delta profile; the master watches the peers' heartbeats over 1 s, not 60 ms, so a stalled
    host is no heartbeat loss (the loss test waits for it, bounded)."""
    p = load_profile(REPO_ROOT / "drivers/delta_asda/profile.yaml")
    q = dataclasses.replace(p, heartbeat=dataclasses.replace(p.heartbeat, **({"master_consumer_ms": 1000} | heartbeat)))
    for derived in ("eds_path", "source"):     # set by load_profile, not by the constructor
        object.__setattr__(q, derived, getattr(p, derived))
    return q


class Rig:
    def __init__(self):
        channel = f"peer{next(_channels)}"
        self.profile = _profile()
        self.peer_net = canopen.Network(can.Bus(interface="virtual", channel=channel))
        self.peers = {a.node_id: PeerDrive(self.peer_net, a.node_id) for a in AXES}
        self.peer_net.connect()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.master = Master(self.bus, self.profile, AXES, period_s=0.001, sdo_timeout_s=5.0)   # a stall's bound
        self.guard = Guard(SafetyConfig())
        self.commanded = []                     # (SYNC number, tau2, tau5) given to command()

    def cycle(self, tau=(0.0, 0.0), wait_s=2.0):
        """One cycle of the loop's fieldbus path; the TPDO wait is generous (returns when both are in)."""
        m = self.master
        m.send_sync()
        fb = m.collect(time.monotonic_ns() + int(wait_s * 1e9))
        m.command(*tau)
        self.commanded.append((fb.cycle, *tau))
        return fb

    def close(self):
        self.master.shutdown()
        self.bus.shutdown()
        for peer in self.peers.values():
            peer.node.nmt.stop_heartbeat()
        self.peer_net.disconnect()             # re-raises anything that failed in canopen's thread


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def boot(rig):
    rig.master.boot(5.0)
    rig.master.configure()
    rig.master.start()
    for _ in range(500):                            # NMT start reaches the peers in canopen's thread
        if all(p.node.nmt.state == "OPERATIONAL" and p._pdos_loaded for p in rig.peers.values()):
            return
        time.sleep(0.01)
    raise AssertionError("the peers did not go operational within 5 s")


def enable(rig):
    rig.master.enable()
    seen = []
    for _ in range(50):
        fb = rig.cycle()
        seen.append(tuple(a.state for a in fb.axes))
        if rig.master.power() is Power.ENABLED:
            return seen
    raise AssertionError(f"not enabled after 50 cycles: {seen[-3:]}")


def test_boot_and_sdo_set_up_through_canopens_sdo_server(rig):
    boot(rig)
    p = rig.profile
    for a in AXES:
        sdo = rig.peers[a.node_id].node.sdo
        assert sdo[0x1800][1].raw & 0x7FFFFFFF == 0x40000180 + a.node_id      # TPDO1 on, no RTR
        assert [sdo[0x1A00][i].raw for i in range(1, sdo[0x1A00][0].raw + 1)] == list(p.tpdo_layout.mapping)
        assert [sdo[0x1600][i].raw for i in range(1, sdo[0x1600][0].raw + 1)] == list(p.rpdo_layout.mapping)
        assert sdo[0x1800][2].raw == sdo[0x1400][2].raw == 1                 # synchronous, every SYNC
        assert sdo[0x1801][1].raw >> 31 == sdo[0x1401][1].raw >> 31 == 1    # the unused PDOs off
        assert (sdo[0x6060].raw, sdo[0x6061].raw) == (10, 10)                # cyclic synchronous torque
        assert sdo[0x6072].raw == round(3.8 / RATED_NM * 1000) == 2992
        assert sdo[0x1017].raw == 20 and sdo[0x1016][1].raw == (127 << 16) | 60
        node = rig.peers[a.node_id].node
        assert node.nmt.state == "OPERATIONAL"
        tpdo, rpdo = node.tpdo[1], node.rpdo[1]       # canopen read its own maps back from that
        assert (tpdo.enabled, tpdo.cob_id, tpdo.trans_type) == (True, 0x180 + a.node_id, 1)
        assert [(v.index, v.length) for v in tpdo.map] == [(0x6041, 16), (0x6064, 32), (0x6077, 16)]
        assert [(v.index, v.length) for v in rpdo.map] == [(0x6040, 16), (0x6071, 16)]


def test_the_cycle_sync_tpdo_rpdo_round_trips_with_values(rig):
    boot(rig)
    seen = enable(rig)
    # Each drive walked Switch on disabled -> Ready to switch on -> Switched on -> Operation enabled,
    # as the master decoded it from the peer's statusword, one step per cycle.
    for i in range(2):
        walk = [s[i] for k, s in enumerate(seen) if k == 0 or s[i] != seen[k - 1][i]]
        assert walk == [CiA402State.SWITCH_ON_DISABLED, CiA402State.READY_TO_SWITCH_ON,
                        CiA402State.SWITCHED_ON, CiA402State.OPERATION_ENABLED], walk
    start = len(rig.commanded)
    for k in range(60):
        tau = (0.05 * k - 1.01, 1.503 - 0.04 * k)       # never 0 on the wire
        fb = rig.cycle(tau)
        assert fb.complete
        for a, axis in zip(AXES, fb.axes):
            peer = rig.peers[a.node_id]
            counts = peer.counts(fb.cycle)                  # the value the peer put in this SYNC's TPDO
            assert axis.counts == counts
            assert axis.angle_rad == pytest.approx(a.zero_offset_rad + a.direction * 2 * math.pi / COUNTS_PER_REV
                                                   * counts, abs=1e-12)
            assert axis.state == CiA402State.OPERATION_ENABLED and axis.statusword == 0x0237
            if k:                                           # the torque commanded last cycle, in effect now
                sync, *previous = rig.commanded[-2]
                units = round(previous[AXES.index(a)] * a.direction * 1000 / RATED_NM)
                assert axis.torque_actual_nm == pytest.approx(a.direction * units * RATED_NM / 1000, abs=1e-12)
    assert rig.guard.check_drives(fb.axes) is None
    # The peer side: what canopen's RPDO map unpacked, SYNC by SYNC.
    for a in AXES:
        applied = {sync: (cw, units) for sync, cw, units in rig.peers[a.node_id].rpdos}
        for sync, *tau in rig.commanded[start:-1]:
            cw, units = applied[sync + 1]                  # sent after SYNC n, in effect at SYNC n + 1
            assert cw & 0x8F == 0x0F                        # enable operation
            assert units == round(tau[AXES.index(a)] * a.direction * 1000 / RATED_NM) != 0
    assert rig.master.feedback.malformed == rig.master.feedback.unknown == 0


@pytest.fixture
def running(rig):
    boot(rig)
    enable(rig)
    for _ in range(5):
        assert rig.guard.check_drives(rig.cycle((0.2, 0.2)).axes) is None
    return rig


def _cycles_until_fault(rig, limit=20_000, **cycle_kw):
    for n in range(1, limit + 1):
        fault = rig.guard.check_drives(rig.cycle(**cycle_kw).axes)
        if fault is not None:
            return n, fault
        time.sleep(0.001)                           # about the loop's pace: the limit is at least 20 s
    raise AssertionError(f"no fault after {limit} cycles")


def test_heartbeat_loss(running):
    peer = running.peers[2]
    peer.node.nmt.stop_heartbeat()                 # canopen's producer task stopped: the drive still answers SYNC
    started = time.monotonic()
    n, fault = _cycles_until_fault(running)
    assert fault is Fault.HEARTBEAT_LOST and running.guard.detail == "node 2: no heartbeat"
    assert time.monotonic() - started >= 1.0 - 0.05  # not before the consumer time (from the last beat, ≤ 20 ms earlier)
    assert running.master.feedback.heartbeat_lost == {2}
    assert running.master.feedback.axes[1].fresh     # TPDOs kept coming: it is the heartbeat alone


def test_emcy(running):
    running.peers[1].node.emcy.send(0x2310, 0x03, b"\x01\x02\x03\x04\x05")   # canopen's EMCY producer
    n, fault = _cycles_until_fault(running)
    assert n <= 2 and fault is Fault.EMCY
    assert running.guard.detail == "node 1: EMCY code 0x2310, error register 0x03"
    event = running.master.feedback.emcy[-1]
    assert (event.node_id, event.code, event.register, event.data) == (1, 0x2310, 0x03, b"\x01\x02\x03\x04\x05")


def test_a_fault_statusword_then_fault_reset_and_enable_again(running):
    running.peers[2].fault()                        # no EMCY: the statusword alone must stop us
    n, fault = _cycles_until_fault(running)
    assert n <= 2 and fault is Fault.DRIVE_FAULT
    assert running.guard.detail == "node 2: statusword 0x021F (FAULT_REACTION_ACTIVE)"
    fb = running.cycle()
    assert fb.axes[1].state == CiA402State.FAULT and fb.axes[1].statusword == 0x0218
    assert running.peers[2].torque_units == 0
    # The master's enable walk includes the fault reset (a rising edge of controlword bit 7).
    enable(running)
    assert running.peers[2].state == "OPERATION_ENABLED"
    assert any(cw & 0x80 for _, cw, _ in running.peers[2].rpdos)


def test_a_missing_tpdo(running):
    running.peers[1].answer_sync = False
    n, fault = _cycles_until_fault(running, wait_s=0.02)
    assert fault is Fault.TPDO_MISSING and n == running.guard.config.tpdo_missing_cycles
    assert running.guard.detail == f"node 1: no TPDO for {n} cycles"
    assert [a.fresh for a in running.master.feedback.axes] == [False, True]
