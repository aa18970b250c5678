"""The guard's conditions through the whole daemon: `loop.run(..., sim=True)` boots, configures and
enables two simulated CiA 402 drives on a private `virtual` bus and runs the cycle; a listener on the
same bus records every frame, so each test says, from the RPDOs on the wire, what the drives were told.

Faults are made by the simulated drives' public injection API (`raise_fault`, `drive(n).state`,
`syncs`, `bus`), by a test-only control law or reference wrapped around the real ones, or by a limit
in the config that the path crosses.
"""
import dataclasses
import math
import signal

import can
import numpy as np
import pytest

from fivebar_rt import loop
from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.control.base import JointReference
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.fieldbus import CiA402State
from fivebar_rt.fieldbus.cia402 import STOPPED_STATES
from fivebar_rt.fieldbus.codec import RPDO_BASE, SYNC_COB_ID
from fivebar_rt.model import FiveBar
from fivebar_rt.safety import Fault, FaultClass
from fivebar_rt.trajectory import Path

CONFIG = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
PROFILE = CONFIG.profile
NODES = (CONFIG.axes.motor2.node_id, CONFIG.axes.motor5.node_id)
RPDO_COB = {RPDO_BASE[PROFILE.pdo.rpdo.number - 1] + n: n for n in NODES}
I_TORQUE = PROFILE.rpdo_layout.position("target_torque")
MAX_UNITS = PROFILE.max_torque_units          # what a torque clamped to the limit becomes on the wire


class Wire:
    """The simulated drives of one run and every frame a listener on their bus received."""

    def __init__(self):
        self.drives = None
        self.listener = None
        self.frames: list[can.Message] = []
        self.messages: list[str] = []            # what the daemon said (stderr), for failure reports

    def drain(self) -> None:
        for _ in range(10_000_000):              # bounded: a run sends ~10 frames per cycle
            msg = self.listener.recv(0.0)
            if msg is None:
                return
            self.frames.append(msg)

    def torques(self) -> list[tuple[int, int, int]]:
        """(SYNCs seen before it, node, target torque units) of every RPDO, in bus order."""
        syncs, out = 0, []
        for msg in self.frames:
            if msg.arbitration_id == SYNC_COB_ID:
                syncs += 1
            elif msg.arbitration_id in RPDO_COB and len(msg.data) == PROFILE.rpdo_layout.size:
                out.append((syncs, RPDO_COB[msg.arbitration_id],
                            PROFILE.rpdo_layout.struct.unpack(msg.data)[I_TORQUE]))
        return out


def run_daemon(monkeypatch, *, duration_s=2.0, safety=None, law=None, track=None, on_drives=None):
    """One real daemon run in this process (no socket, no log). `law(real_controller)` and
    `track(real_trajectory)` wrap what the daemon builds; `on_drives(wire)` runs once the simulated
    drives exist. Returns (outcome, summary, wire)."""
    wire = Wire()
    build_drives, build_law, build_track = loop.simulated_drives, loop.build_controller, loop.joint_trajectory

    def drives_with_listener(config, plant, period_s):
        bus, drives = build_drives(config, plant, period_s)
        wire.drives = drives
        wire.listener = can.Bus(interface="virtual", channel=drives.bus.channel_id)
        if on_drives is not None:
            on_drives(wire)
        return bus, drives

    monkeypatch.setattr(loop, "simulated_drives", drives_with_listener)
    if law is not None:
        monkeypatch.setattr(loop, "build_controller", lambda *a, **k: law(build_law(*a, **k), wire))
    if track is not None:
        monkeypatch.setattr(loop, "joint_trajectory", lambda *a, **k: track(build_track(*a, **k), wire))
    # Host pauses are not what these tests are about (test_rt and test_daemon hold that policy): no
    # overrun streak, and heartbeats watched over 2 s, not 60 ms, so a 200 ms stall of this shared
    # machine is no fault on either side. pytest itself stays off SCHED_FIFO and mlockall.
    profile = dataclasses.replace(PROFILE, heartbeat=dataclasses.replace(
        PROFILE.heartbeat, drive_consumer_ms=2000, master_consumer_ms=2000))
    for derived in ("eds_path", "source"):   # set by load_profile, not by the constructor
        object.__setattr__(profile, derived, getattr(PROFILE, derived))
    config = CONFIG.replace(
        safety=dataclasses.replace(CONFIG.safety, **({"overrun_streak": 10_000} | (safety or {}))),
        loop=dataclasses.replace(CONFIG.loop, rt_priority=None, cpus=None, lock_memory=False),
        profile=profile)
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        outcome, summary = loop.run(config, sim=True, duration_s=duration_s, out=wire.messages.append,
                                    socket_path=None)
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
        if wire.listener is not None:
            wire.drain()
            wire.listener.shutdown()
    return outcome, summary, wire


def tracked_s(summary: str) -> float:
    return float(summary.split("tracked ")[1].split(" s")[0])


def assert_no_torque_from(wire: Wire, sync: int) -> None:
    """Every RPDO from the cycle of SYNC number `sync` on carries zero torque; the one before carried
    torque (so the check could fail: the drives were being driven up to that cycle)."""
    torques = wire.torques()
    after = [(s, n, u) for s, n, u in torques if s >= sync]
    assert len(after) >= 2 and all(u == 0 for _, _, u in after), [x for x in after if x[2]][:4]
    before = [u for s, n, u in torques if s == sync - 1]
    assert len(before) == 2 and any(before), before


# --- non-finite numbers: a fault before any clamp, never a torque --------------------------------
class LawTurnsNonFinite:
    """The real law, until its `calls`-th update returns `value` as T2 (the SYNC count then is kept)."""

    def __init__(self, inner, wire, calls, value):
        self.inner, self.wire, self.calls_left, self.value = inner, wire, calls, value
        self.name, self.reset, self.torque_applied = inner.name, inner.reset, inner.torque_applied
        self.at_sync = None

    def update(self, state, ref, out):
        out = self.inner.update(state, ref, out)
        self.calls_left -= 1
        if self.calls_left <= 0:
            if self.at_sync is None:
                self.at_sync = self.wire.drives.syncs    # the drives handled this cycle's SYNC already
            out.tau2 = self.value
        return out


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_law_that_returns_nan_or_inf_stops_with_bad_torque_and_the_drives_never_see_it(monkeypatch, value):
    laws = []

    def law(inner, wire):
        laws.append(LawTurnsNonFinite(inner, wire, calls=400, value=value))   # 0.4 s into the approach
        return laws[0]

    outcome, summary, wire = run_daemon(monkeypatch, law=law)
    assert outcome.fault is Fault.BAD_TORQUE, outcome.reason
    assert outcome.exit_code == FaultClass.MOTION == 12
    assert f"T2 = {value}" in outcome.reason
    # Before: clamped to -limit (or +limit), sent, and the guard never saw a NaN: MAX_UNITS on the wire.
    assert_no_torque_from(wire, laws[0].at_sync)
    assert max(abs(u) for _, _, u in wire.torques()) < MAX_UNITS


class ReferenceTurnsNonFinite:
    """The real tracking reference, with `field` NaN from t = `after_s` on."""

    def __init__(self, inner, wire, field, after_s):
        self.inner, self.wire, self.field, self.after_s = inner, wire, field, after_s
        self.at_sync = None

    def reference(self, t, out: JointReference) -> JointReference:
        out = self.inner.reference(t, out)
        if t >= self.after_s:
            if self.at_sync is None:
                self.at_sync = self.wire.drives.syncs
            setattr(out, self.field, math.nan)
        return out


@pytest.mark.parametrize("field", ["th2", "a5", "x", "payload2"])
def test_a_nan_reference_stops_with_bad_reference_and_the_drives_never_see_a_torque(monkeypatch, field):
    tracks = []

    def track(inner, wire):
        tracks.append(ReferenceTurnsNonFinite(inner, wire, field, after_s=0.3))
        return tracks[0]

    outcome, summary, wire = run_daemon(monkeypatch, track=track)
    assert outcome.fault is Fault.BAD_REFERENCE, outcome.reason
    assert outcome.exit_code == FaultClass.TRAJECTORY == 4
    assert f"reference {field} = nan" in outcome.reason
    # stopped at the first cycle that reads the NaN: the shipped law's plan looks two periods ahead
    first = 0.3 - 2.0 / CONFIG.loop.rate_hz
    assert first - 1e-9 <= tracked_s(summary) <= first + 0.002
    assert_no_torque_from(wire, tracks[0].at_sync)


# --- the guard's conditions, each through the daemon ------------------------------------------------
class LawThen:
    """The real law; at its `calls`-th update, `action(wire)` (once)."""

    def __init__(self, inner, wire, calls, action):
        self.inner, self.wire, self.calls_left, self.action = inner, wire, calls, action
        self.name, self.reset, self.torque_applied = inner.name, inner.reset, inner.torque_applied
        self.at_sync = None

    def update(self, state, ref, out):
        self.calls_left -= 1
        if self.calls_left == 0:
            self.at_sync = self.wire.drives.syncs
            self.action(self.wire)
        return self.inner.update(state, ref, out)


def test_fault_reaction_active_is_a_drive_fault_in_the_next_cycle(monkeypatch):
    """raise_fault from the loop's own thread: the drive enters Fault reaction active before it answers
    the next SYNC, so that TPDO's statusword is the first sign (its EMCY comes in the same cycle; the
    guard reads the state first)."""
    laws = []

    def law(inner, wire):
        laws.append(LawThen(inner, wire, 1500, lambda w: w.drives.raise_fault(NODES[1])))   # tracking by then
        return laws[0]

    outcome, summary, wire = run_daemon(monkeypatch, duration_s=2.0, law=law)
    assert outcome.fault is Fault.DRIVE_FAULT, wire.messages
    assert outcome.exit_code == FaultClass.DRIVE == 10
    assert f"node {NODES[1]}: statusword" in outcome.reason and "(FAULT_REACTION_ACTIVE)" in outcome.reason, "\n".join(wire.messages)
    assert_no_torque_from(wire, laws[0].at_sync + 1)


def _crossing(robot, limit_deg, column, upper):
    """First tracking time (s) at which the reference of joint `column` crosses `limit_deg`."""
    track = loop.joint_trajectory(robot, Path(CONFIG.trajectory.path), 1.0 / CONFIG.loop.rate_hz)
    ref = JointReference()
    for k in range(10_000):
        angle = math.degrees((track.reference(k * 1e-3, ref).th2, ref.th5)[column])
        if (angle > limit_deg) if upper else (angle < limit_deg):
            return k * 1e-3
    raise AssertionError("the path never crosses the limit")


# The approach (reference posture to the circle's start) spans th2 93.2°..100°, th5 66.1°..80°;
# the circle th2 91.1°..115.6°, th5 64.4°..88.9°: each limit below is crossed while tracking only.
@pytest.mark.parametrize("key, limits, column, upper", [
    ("th2_limits_deg", (40.0, 108.0), 0, True),
    ("th2_limits_deg", (92.2, 200.0), 0, False),
    ("th5_limits_deg", (-20.0, 84.5), 1, True),
    ("th5_limits_deg", (65.3, 140.0), 1, False),
])
def test_each_joint_limit_stops_the_robot_where_the_path_crosses_it(monkeypatch, key, limits, column, upper):
    outcome, summary, wire = run_daemon(monkeypatch, duration_s=3.0, safety={key: limits})
    assert outcome.fault is Fault.JOINT_LIMIT, outcome.reason
    assert outcome.exit_code == FaultClass.MOTION == 12
    limit = limits[1] if upper else limits[0]
    name = key[:3]
    angle = float(outcome.reason.split(f"{name} = ")[1].split("°")[0])
    assert (limit < angle < limit + 0.1) if upper else (limit - 0.1 < angle < limit)   # within a cycle's motion
    crossing = _crossing(FiveBar(CONFIG.robot.robot), limit, column, upper)
    assert abs(tracked_s(summary) - crossing) <= 0.02, (tracked_s(summary), crossing)


class OpenLoopAfter:
    """The real law for `calls` updates, then a constant push (0.3, -0.3) N·m; records each cycle's
    task-space error, which is what the guard compares with its limit in that cycle."""

    def __init__(self, inner, wire, calls):
        self.inner, self.calls_left = inner, calls
        self.name, self.reset, self.torque_applied = inner.name, inner.reset, inner.torque_applied
        self.errors = []

    def update(self, state, ref, out):
        out = self.inner.update(state, ref, out)
        self.errors.append(math.hypot(state.links.px - ref.x, state.links.py - ref.y))
        self.calls_left -= 1
        if self.calls_left < 0:
            out.tau2, out.tau5 = 0.3, -0.3
        return out


def test_the_approach_uses_its_own_following_error_limit(monkeypatch):
    """Pushed off the approach, the robot passes the tracking limit (5 mm) unstopped and is stopped at
    the approach's (20 mm), before the path begins."""
    laws = []

    def law(inner, wire):
        laws.append(OpenLoopAfter(inner, wire, calls=100))
        return laws[0]

    outcome, summary, wire = run_daemon(monkeypatch, duration_s=2.0, law=law)
    c = CONFIG.safety
    assert (c.following_error_m, c.approach_following_error_m) == (0.005, 0.02)
    assert outcome.fault is Fault.FOLLOWING_ERROR, outcome.reason
    assert outcome.exit_code == FaultClass.MOTION == 12
    assert "(limit 20 mm)" in outcome.reason
    errors = np.array(laws[0].errors)
    assert errors[-1] > 0.02 >= errors[:-1].max()        # stopped in the first cycle past 20 mm ...
    assert np.count_nonzero(errors > 0.005) >= 10        # ... after many cycles past 5 mm
    assert tracked_s(summary) == 0.0                     # still approaching


def _drop_rpdos_to(node):
    """Make `node`'s simulated drive deaf to its RPDO (python-can acceptance filters on the drives' bus:
    NMT, SYNC, SDO requests, heartbeats and the other drive's RPDO only): it never leaves Switch on disabled."""
    def on_drives(wire):
        keep = [{"can_id": 0x000, "can_mask": 0x7FF}, {"can_id": SYNC_COB_ID, "can_mask": 0x7FF},
                {"can_id": 0x600, "can_mask": 0x780}, {"can_id": 0x700, "can_mask": 0x780}]
        keep += [{"can_id": cob, "can_mask": 0x7FF} for cob, n in RPDO_COB.items() if n != node]
        wire.drives.bus.set_filters([dict(f, extended=False) for f in keep])
    return on_drives


def test_a_drive_that_never_enables_ends_in_the_enable_timeout_with_no_torque(monkeypatch):
    outcome, summary, wire = run_daemon(monkeypatch, on_drives=_drop_rpdos_to(NODES[1]))
    assert outcome.exit_code == FaultClass.SETUP == 3, outcome.reason
    assert outcome.reason == (f"drives did not reach Operation enabled within {CONFIG.loop.enable_timeout_s} s "
                              f"(states: node {NODES[0]}: OPERATION_ENABLED, node {NODES[1]}: SWITCH_ON_DISABLED)")
    cycles = int(summary.split("cycles: ")[1].split(" ")[0])
    assert cycles == round(CONFIG.loop.enable_timeout_s * CONFIG.loop.rate_hz) + 1   # counted in cycles, not time
    assert tracked_s(summary) == 0.0
    torques = wire.torques()
    assert len(torques) >= 2 * cycles and not any(u for _, _, u in torques)
    assert all(wire.drives.drive(n).state in STOPPED_STATES for n in NODES), [wire.drives.drive(n).state for n in NODES]


def test_a_drive_fault_while_enabling_ends_the_run_before_any_motion(monkeypatch):
    """Node 1 faults when it reaches Switched on (one step before Operation enabled)."""
    injected = {}

    def on_drives(wire):
        drives, poll = wire.drives, wire.drives.poll

        def poll_and_fault(*args):     # the master's service hook: the loop's own thread
            if not injected and drives.drive(NODES[0]).state == CiA402State.SWITCHED_ON:
                injected["sync"] = drives.syncs
                drives.raise_fault(NODES[0], code=0x3210, register=0x04)
            return poll(*args)
        drives.poll = poll_and_fault

    outcome, summary, wire = run_daemon(monkeypatch, on_drives=on_drives)
    assert "sync" in injected
    assert outcome.fault is Fault.DRIVE_FAULT, outcome.reason
    assert outcome.exit_code == FaultClass.DRIVE == 10
    assert f"node {NODES[0]}: statusword" in outcome.reason
    assert tracked_s(summary) == 0.0
    cycles = int(summary.split("cycles: ")[1].split(" ")[0])
    assert cycles < round(CONFIG.loop.enable_timeout_s * CONFIG.loop.rate_hz)   # not the timeout
    assert not any(u for _, _, u in wire.torques())
    assert wire.drives.drive(NODES[0]).state == CiA402State.FAULT
    assert wire.drives.drive(NODES[1]).state in STOPPED_STATES
