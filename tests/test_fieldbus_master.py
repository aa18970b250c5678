"""Master against simulated drives over real CANopen frames on python-can `virtual`.

Set-up runs with the simulated drives serving from their thread (the
master's SDO client blocks); cyclic operation runs them on the test's thread
through the master's `service` hook, exactly as the loop does in --sim.
Every loop here is bounded by a cycle count or a timeout.
"""
import itertools
import math
import os
import time
from pathlib import Path

import pytest
from support import patient_profile

from fivebar_rt.config import REPO_ROOT
from fivebar_rt.fieldbus import AxisConfig, CiA402State, FieldbusError, Master, load_profile, open_bus
from fivebar_rt.hardware import Power
from fivebar_rt.sim.drives import SimDriveSet
from fivebar_rt.sim.plant import StandInPlant

PROFILE = os.environ.get("FIVEBAR_PROFILE", str(REPO_ROOT / "drivers/delta_asda/profile.yaml"))
AXES = (AxisConfig(node_id=1, direction=1, zero_offset_rad=math.radians(100)),
        AxisConfig(node_id=2, direction=-1, zero_offset_rad=math.radians(80)))
_channels = itertools.count()


@pytest.fixture(scope="module")
def profile():
    return load_profile(PROFILE)


class RecordingPlant(StandInPlant):
    """The stand-in plant, remembering the torques of every step."""

    def __init__(self, dt=0.001):
        super().__init__(dt)
        self.log = []

    def step(self, t2_nm, t5_nm):
        super().step(t2_nm, t5_nm)
        self.log.append((t2_nm, t5_nm))


class Rig:
    def __init__(self, profile, *, silent=(), period_s=0.001, **sim_kw):
        channel = f"rig{next(_channels)}"
        self.profile = profile
        self.mbus = open_bus({"interface": "virtual", "channel": channel, "bitrate": 1_000_000})
        self.sbus = open_bus({"interface": "virtual", "channel": channel, "bitrate": 1_000_000})
        self.plant = RecordingPlant(period_s)
        self.sim = SimDriveSet(self.sbus, profile, profile.eds_path, AXES, self.plant, silent=silent, **sim_kw)
        # SDO answers and boot-up frames return as soon as they come: generous bounds only cover a host stall
        self.master = Master(self.mbus, profile, AXES, period_s=period_s, service=self.sim.poll, sdo_timeout_s=5.0)
        self.period_ns = int(period_s * 1e9)

    def setup(self, boot_timeout=10.0):
        self.sim.start_thread()
        try:
            self.master.boot(boot_timeout)
            self.master.configure()
            self.master.start()
        finally:
            self.sim.stop_thread()

    def cycle(self, t2=0.0, t5=0.0, pace=False, wait_s=None):
        start = time.monotonic_ns()
        self.master.send_sync()
        fb = self.master.collect(start + (int(0.6 * self.period_ns) if wait_s is None else int(wait_s * 1e9)))
        self.master.command(t2, t5)
        if pace:                                    # real time, for heartbeat timeouts
            while time.monotonic_ns() < start + self.period_ns:
                self.sim.poll()
                time.sleep(0.0002)
        return fb

    def until(self, predicate, max_cycles, **kw):
        for n in range(1, max_cycles + 1):
            fb = self.cycle(**kw)
            if predicate(fb):
                return n
        raise AssertionError(f"not reached within {max_cycles} cycles: {self.master.states()}")

    def enable(self):
        self.master.enable()
        return self.until(lambda fb: self.master.power() is Power.ENABLED, 20)

    def close(self):
        self.master.shutdown()
        self.sim.close()
        self.mbus.shutdown()
        self.sbus.shutdown()


@pytest.fixture
def rig(tmp_path):
    # patient heartbeats (support.patient_profile): a host stall of this process would otherwise look like a silent
    # master to the drives' wall-clock consumer; the heartbeat tests use the profile's own (`running_real_heartbeats`)
    r = Rig(load_profile(patient_profile(Path(PROFILE), tmp_path)))
    yield r
    r.close()


@pytest.fixture
def running(rig):
    rig.setup()
    rig.enable()
    return rig


@pytest.fixture
def running_real_heartbeats(profile):
    r = Rig(profile)
    r.setup()
    r.enable()
    yield r
    r.close()


def test_boot_configure_maps_the_pdos_in_the_drives(rig, profile):
    rig.setup()
    rn, tn = profile.pdo.rpdo.number - 1, profile.pdo.tpdo.number - 1
    rmap, tmap = profile.rpdo_layout.mapping, profile.tpdo_layout.mapping
    if PROFILE.endswith("drivers/delta_asda/profile.yaml"):
        assert rmap == (0x60400010, 0x60710010) and tmap == (0x60410010, 0x60640020, 0x60770010)
    for node in (1, 2):
        d = rig.sim.drive(node)
        assert d.value(0x1600 + rn, 0) == len(rmap)
        assert [d.value(0x1600 + rn, s) for s in range(1, len(rmap) + 1)] == list(rmap)
        assert d.value(0x1A00 + tn, 0) == len(tmap)
        assert [d.value(0x1A00 + tn, s) for s in range(1, len(tmap) + 1)] == list(tmap)
        assert d.value(0x1400 + rn, 1) == 0x200 + 0x100 * rn + node
        assert d.value(0x1400 + rn, 2) == profile.pdo.rpdo.transmission_type
        cob = d.value(0x1800 + tn, 1)
        assert cob & 0x7FF == 0x180 + 0x100 * tn + node and not cob & 0x80000000
        assert d.value(0x1800 + tn, 2) == profile.pdo.tpdo.transmission_type
        for idx in list(d.od):                                          # unused PDOs off
            if (0x1400 <= idx < 0x1600 and idx != 0x1400 + rn) or (0x1800 <= idx < 0x1A00 and idx != 0x1800 + tn):
                assert d.value(idx, 1) & 0x80000000, hex(idx)
        assert d.value(0x6060, 0) == profile.mode_of_operation == d.value(0x6061, 0)
        assert d.value(0x6072, 0) == profile.max_torque_units
        assert d.value(0x1017, 0) == rig.profile.heartbeat.drive_producer_ms
        assert d.value(0x1016, 1) == (127 << 16) | rig.profile.heartbeat.drive_consumer_ms   # the rig's patient 600 ms
        assert d.nmt == 0x05                                          # operational after start()
    assert rig.master.states() == (CiA402State.UNKNOWN, CiA402State.UNKNOWN)   # no TPDO yet


def test_enable_within_bounded_cycles_and_shutdown_disables(rig):
    rig.setup()
    fb = rig.cycle()
    assert fb.complete and rig.master.states() == (CiA402State.SWITCH_ON_DISABLED,) * 2
    n = rig.enable()
    assert n <= 8        # three transitions, each seen two SYNCs after its controlword
    rig.master.shutdown()
    assert all(rig.sim.drive(n).state == CiA402State.SWITCH_ON_DISABLED for n in (1, 2))
    assert all(rig.sim.drive(n).nmt == 0x7F for n in (1, 2))         # pre-operational
    assert all(rig.sim.drive(n).value(0x1016, 1) == 0 for n in (1, 2))  # no longer watching the master
    rig.master.shutdown()                                             # twice is fine


def test_torque_reaches_the_plant_one_period_later_exactly(running, profile):
    """The torque sent after the samples of SYNC k is held from SYNC k+1 to k+2: the plant
    step executed at SYNC k+2 integrates it, and the sample of SYNC k+2 shows its effect."""
    rig, plant = running, running.plant
    steps0 = len(plant.log)
    torques = [(0.3 * math.sin(k / 4.0), -0.2 + 0.05 * (k % 5)) for k in range(60)]
    angles = []
    for t2, t5 in torques:
        fb = rig.cycle(t2, t5)
        assert fb.complete
        angles.append((fb.axes[0].angle_rad, fb.axes[1].angle_rad))

    def quantised(t, axis):
        units = round(t * axis.direction / profile.nm_per_unit)
        return axis.direction * units * profile.nm_per_unit

    applied = plant.log[steps0:]
    assert applied[0] == (0.0, 0.0) and applied[1] == (0.0, 0.0)      # nothing sent yet acts
    for k in range(2, len(torques)):
        expected = tuple(quantised(torques[k - 2][i], AXES[i]) for i in (0, 1))
        assert applied[k] == pytest.approx(expected, abs=1e-15), k

    # the samples are the plant's own angles, quantised to counts (reference integration)
    ref = StandInPlant(plant.dt)
    ref.th2, ref.th5 = math.radians(100), math.radians(80)
    ref.w2 = ref.w5 = 0.0
    for t2, t5 in plant.log[:steps0]:
        ref.step(t2, t5)
    for k, (t2, t5) in enumerate(applied):
        ref.step(t2, t5)
        for i, th in enumerate((ref.th2, ref.th5)):
            a = AXES[i]
            counts = round(a.direction * (th - a.zero_offset_rad) / profile.rad_per_count)
            assert angles[k][i] == pytest.approx(a.zero_offset_rad + a.direction * counts * profile.rad_per_count,
                                                 abs=1e-12)
    assert angles[-1][0] != angles[0][0]                              # it moved
    # torque actual: what the drive applied during the last step, back in N·m and the model's sign
    assert fb.axes[0].torque_actual_nm == pytest.approx(applied[-1][0], abs=1e-12)
    assert fb.axes[1].torque_actual_nm == pytest.approx(applied[-1][1], abs=1e-12)


def test_torque_clamped_and_nan_is_zero(running, profile):
    rig = running
    rig.cycle(100.0, float("nan"))
    rig.cycle(0.0, 0.0)
    d1, d2 = rig.sim.drive(1), rig.sim.drive(2)
    assert d1.active_units == profile.max_torque_units and d2.active_units == 0
    rig.cycle(-100.0, float("-inf"))
    rig.cycle()
    assert d1.active_units == -profile.max_torque_units
    assert d2.active_units == profile.max_torque_units               # direction -1 flips the sign


def test_no_torque_reaches_a_drive_that_is_not_enabled(rig):
    rig.setup()
    for _ in range(5):
        rig.cycle(1.0, 1.0)                                           # not enabled: torque must be 0
    assert all(t == (0.0, 0.0) for t in rig.plant.log)


# --- injected faults, each visible in Feedback within a bounded number of cycles ---------
def test_tpdo_missing_streak(running):
    rig = running
    rig.sim.drop_tpdo(2, from_cycle=0)
    for n in range(1, 6):
        fb = rig.cycle()
        assert fb.axes[0].fresh and not fb.axes[1].fresh
        assert fb.axes[1].stale_cycles == n and fb.axes[0].stale_cycles == 0
        assert not fb.complete
    rig.sim.drop_tpdo(2)
    fb = rig.cycle()
    assert fb.axes[1].fresh and fb.axes[1].stale_cycles == 0


def test_tpdo_dropped_every_third_cycle(running):
    rig = running
    rig.sim.drop_tpdo(1, every=3)
    missed = sum(not rig.cycle().axes[0].fresh for _ in range(30))
    assert missed == 10


def test_tpdo_delay_inside_and_beyond_the_deadline(running):
    rig = running
    rig.sim.delay_tpdo(1, 200)                  # 200 µs after SYNC, inside a deadline 0.3 s away (stall-proof)
    fbs = [rig.cycle(wait_s=0.3) for _ in range(5)]
    assert all(fb.axes[0].fresh for fb in fbs)
    assert rig.sim.drive(1).stats["tpdo_delayed"] >= 5
    rig.sim.delay_tpdo(1, 10e6)                 # 10 s, beyond any period: never in time, replaced at the next SYNC
    streaks = [rig.cycle().axes[0].stale_cycles for _ in range(5)]
    assert streaks == [1, 2, 3, 4, 5]
    assert rig.sim.drive(1).stats["tpdo_superseded"] >= 4
    rig.sim.delay_tpdo(1, 0)
    assert rig.cycle().axes[0].fresh


def test_drive_heartbeat_lost(running_real_heartbeats, profile):
    rig = running_real_heartbeats
    rig.sim.stop_heartbeat(2)
    start = time.monotonic_ns()
    rig.until(lambda fb: fb.heartbeat_lost, 10 * profile.heartbeat.master_consumer_ms, pace=True)   # a bound
    waited_ms = (time.monotonic_ns() - start) / 1e6
    fb = rig.master.feedback
    assert fb.heartbeat_lost == {2} and fb.axes[1].heartbeat_lost and not fb.axes[0].heartbeat_lost
    # not before the consumer time since the last heartbeat (at most one producer period before the stop)
    assert waited_ms >= profile.heartbeat.master_consumer_ms - profile.heartbeat.drive_producer_ms - 1


def test_the_masters_own_stall_is_not_held_against_the_drives(profile):
    """The whole process pauses (here: nothing runs for 5 consumer times), drives on simulated time as in
    `run --sim`: no heartbeat is lost, the pause is counted as the master's own, and a drive that really
    stops its heartbeat afterwards is still reported after the consumer time of running cycles."""
    rig = Rig(profile, clock="sync")
    try:
        rig.setup()
        rig.enable()
        for _ in range(20):
            rig.cycle(pace=True)
        time.sleep(5 * profile.heartbeat.master_consumer_ms / 1000)
        fbs = [rig.cycle(pace=True) for _ in range(3 * profile.heartbeat.master_consumer_ms)]
        assert not any(fb.heartbeat_lost for fb in fbs) and rig.master.power() == Power.ENABLED
        assert rig.master.feedback.own_stall_ns >= 4 * profile.heartbeat.master_consumer_ms * 1_000_000
        rig.sim.stop_heartbeat(2)
        rig.until(lambda fb: fb.heartbeat_lost, 10 * profile.heartbeat.master_consumer_ms, pace=True)
        assert rig.master.feedback.heartbeat_lost == {2}
    finally:
        rig.close()


def test_emcy_and_fault_then_fault_reset(running):
    rig = running
    fb = rig.master.feedback
    fb.emcy.clear()
    rig.sim.raise_fault(2, code=0x2310, register=0x02)
    rig.until(lambda fb: fb.axes[1].state == CiA402State.FAULT, 6, pace=True)
    events = list(fb.emcy)
    assert events and events[0].node_id == 2 and events[0].code == 0x2310 and events[0].register & 0x02
    assert fb.axes[1].emcy_code == 0x2310 and fb.axes[1].emcy_count == 1
    assert rig.master.states()[0] == CiA402State.OPERATION_ENABLED
    # torque to the faulted axis is zero, the other axis still gets its torque
    rig.cycle(0.5, 0.5)
    rig.cycle()
    assert rig.sim.drive(2).active_units == 0 and rig.sim.drive(1).active_units != 0
    # enable resets the fault (rising edge of bit 7) and walks back to Operation enabled
    n = rig.until(lambda fb: rig.master.power() is Power.ENABLED, 20)
    assert n <= 14
    assert fb.emcy[-1].code == 0x0000                                  # "error reset" EMCY


def test_master_silent_drive_stops_itself(running_real_heartbeats, profile):
    """Consumer heartbeat 0x1016: the drives fault if the master's heartbeat stops."""
    rig = running_real_heartbeats
    end = time.monotonic() + 10 + profile.heartbeat.drive_consumer_ms / 1000       # a bound, not a speed
    while time.monotonic() < end and not all(rig.sim.drive(n).state == CiA402State.FAULT for n in (1, 2)):
        rig.sim.poll()                                   # drives keep running, the master is silent
        time.sleep(0.001)
    for n in (1, 2):
        d = rig.sim.drive(n)
        assert d.state == CiA402State.FAULT and d.value(0x603F, 0) == 0x8130 and d.active_units == 0
    fb = rig.cycle()
    assert [e.code for e in fb.emcy if e.code == 0x8130] == [0x8130, 0x8130]
    assert rig.master.states() == (CiA402State.FAULT, CiA402State.FAULT)


def test_position_jump_value(running, profile):
    rig = running
    before = rig.cycle()
    c0 = before.axes[0].counts
    a0 = before.axes[0].angle_rad
    rig.sim.jump_position(1, 5000)
    fb = rig.until(lambda fb: fb.axes[0].counts != c0, 3) and rig.master.feedback
    assert fb.axes[0].counts - c0 == 5000                              # plant at rest, no torque
    assert fb.axes[0].angle_rad - a0 == pytest.approx(5000 * profile.rad_per_count, abs=1e-12)


def test_bootup_while_running(running):
    rig = running
    rig.sim.power_cycle(2)
    n = rig.until(lambda fb: fb.booted_unexpectedly, 3)
    fb = rig.master.feedback
    assert n <= 2 and fb.booted_unexpectedly == {2} and fb.axes[1].booted_unexpectedly
    fb = rig.cycle()
    assert not fb.axes[1].fresh                         # back in pre-operational with default mapping


def test_quick_stop_and_disable_reach_their_states(rig):
    rig.setup()
    rig.enable()
    rig.cycle(0.5, 0.5)
    rig.master.quick_stop()
    assert rig.master.power() is Power.ENABLED
    n = rig.until(lambda fb: all(s == CiA402State.QUICK_STOP_ACTIVE for s in rig.master.states()), 4)
    assert n <= 3 and rig.master.power() is Power.QUICK_STOPPED
    assert rig.sim.drive(1).active_units == 0
    n = rig.until(lambda fb: all(s == CiA402State.SWITCH_ON_DISABLED for s in rig.master.states()), 8)
    assert rig.master.power() is Power.DISABLED
    rig.master.enable()
    seen = []
    rig.until(lambda fb: seen.append(rig.master.power()) or seen[-1] is Power.ENABLED, 20)
    assert seen[0] is Power.DISABLED and Power.CHANGING in seen     # Switched on: neither enabled nor stopped
    rig.master.disable()
    n = rig.until(lambda fb: all(s == CiA402State.SWITCH_ON_DISABLED for s in rig.master.states()), 4)
    assert n <= 3 and rig.master.power() is Power.DISABLED


def test_shutdown_on_a_bus_that_failed_reports_it_and_does_not_raise(rig):
    rig.setup()
    rig.enable()
    rig.mbus.shutdown()                                 # the master's bus is gone (adapter unplugged)
    problem = rig.master.shutdown()
    assert problem.startswith("shutdown: the bus failed, the drives' disable is not confirmed: ")
    assert not rig.master.running
    assert rig.master.shutdown() is None                # idempotent: nothing left to do


# --- malformed frames, boot and SDO errors -----------------------------------------------
def test_malformed_frames_are_counted_and_ignored(running):
    rig = running
    fb = rig.master.feedback
    before = fb.counters()
    for kind in ("wrong_dlc", "unknown_cob_id", "garbage", "error_frame"):
        rig.sim.send_malformed(kind, 1)
    good = [rig.cycle(0.1, 0.1) for _ in range(3)]
    after = fb.counters()
    assert after["malformed"] - before["malformed"] == 1 + 3 + 1     # short TPDO, 3 garbage, error frame
    assert after["unknown"] - before["unknown"] == 2                  # 0x4FF and a 29-bit id
    assert all(g.complete for g in good) and rig.master.power() is Power.ENABLED
    assert fb.axes[0].angle_rad == pytest.approx(rig.plant.th2, abs=2 * rig.profile.rad_per_count)


def test_drive_that_never_boots(profile):
    rig = Rig(profile, silent=(2,))
    try:
        t0 = time.monotonic()
        rig.sim.start_thread()
        with pytest.raises(FieldbusError) as err:
            rig.master.boot(0.3)
        assert time.monotonic() - t0 < 2.0
        assert str(err.value).startswith("node 2 did not boot within 0.3 s")
        assert err.value.node_id == 2
    finally:
        rig.sim.stop_thread()
        rig.close()


def _profile_with(tmp_path, profile_text_changes):
    import yaml

    data = yaml.safe_load((REPO_ROOT / "drivers/delta_asda/profile.yaml").read_text())
    data["eds"] = str(REPO_ROOT / "drivers/delta_asda/delta_asda.eds")
    data.update(profile_text_changes)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_profile(path)


@pytest.mark.parametrize("sdo, code", [
    ({"index": 0x6060, "subindex": 0, "value": 3, "name": "mode pv"}, 0x06090030),    # mode not in 0x6502
    ({"index": 0x6072, "subindex": 0, "value": 5000, "name": "max torque"}, 0x06090031),  # above HighLimit
])
def test_sdo_abort_names_node_index_subindex_and_code(tmp_path, sdo, code):
    p = _profile_with(tmp_path, {"startup_sdo": [sdo]})
    rig = Rig(p)
    try:
        rig.sim.start_thread()
        rig.master.boot(10.0)
        with pytest.raises(FieldbusError) as err:
            rig.master.configure()
        e = err.value
        assert (e.node_id, e.index, e.subindex, e.abort_code) == (1, sdo["index"], 0, code)
        text = str(e)
        assert text.startswith(f"node 1: 0x{sdo['index']:04X}:00 ({sdo['name']}): SDO write of ")
        assert f"abort code 0x{code:08X}" in text
    finally:
        rig.sim.stop_thread()
        rig.close()


def test_unsupported_mode_is_refused_before_writing(tmp_path):
    p = _profile_with(tmp_path, {"mode_of_operation": 4})
    rig = Rig(p)
    try:
        rig.sim.drive(1).values[(0x6502, 0)] = 1 << 9        # this drive: cst only
        rig.sim.start_thread()
        rig.master.boot(10.0)
        with pytest.raises(FieldbusError, match=r"node 1: 0x6502:00 .* lacks bit 3"):
            rig.master.configure()
    finally:
        rig.sim.stop_thread()
        rig.close()


def test_cyclic_phase_has_no_reader_thread(rig):
    import threading

    rig.setup()
    names = [t.name for t in threading.enumerate()]
    assert not any("Notifier" in n or "can.notifier" in n.lower() for n in names), names
    assert rig.master._network is None
