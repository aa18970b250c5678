"""CANopen master for the cyclic servo loop.

Two phases, two ways of using the bus:

* Set-up (`boot`, `configure`): blocking, through the `canopen` library
  (EDS object dictionary, SDO client, NMT, boot-up detection). canopen's
  `Network` reads the bus in a python-can `Notifier` thread.
* Cyclic (`start` and after): that thread is stopped before the first cycle
  (a thread holding the GIL delays the loop by up to the 5 ms switch
  interval, and two readers would race for frames). From here on the loop
  thread alone reads the bus, with raw `can.Message` frames and precompiled
  `struct.Struct` layouts; nothing blocks longer than the caller's deadline,
  no SDO, and nothing per cycle is allocated that can be reused.

Per cycle the loop calls `read(deadline_ns)` (= `send_sync()`, `collect(deadline_ns)`) and
`write(t2, t5)` (= `command`): the master is the CANopen implementation of `hardware.Hardware`,
and the CiA 402 states are translated to its neutral `Condition` and `Power` here.
`collect` returns the same preallocated `Feedback` object every time.
"""
from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import can

from ..hardware import Condition, Power
from . import sdo_setup
from .cia402 import STOPPED_STATES, CiA402State, Target, next_controlword, reached, state_from_statusword
from .codec import (
    EMCY_BASE,
    EMCY_STRUCT,
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_STATES,
    HEARTBEAT_BASE,
    NMT_COB_ID,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_START,
    RPDO_BASE,
    SDO_DOWNLOAD_EXPEDITED_4,
    SDO_DOWNLOAD_RESPONSE,
    SDO_RX_BASE,
    SDO_TX_BASE,
    SYNC_COB_ID,
    TPDO_BASE,
    emcy_text,
)
from .errors import FieldbusError
from .profile import AxisConfig, DriveProfile, load_eds

_monotonic_ns = time.monotonic_ns
_FAULT, _FAULT_REACTION, _ENABLED = CiA402State.FAULT, CiA402State.FAULT_REACTION_ACTIVE, CiA402State.OPERATION_ENABLED
_OK, _DRIVE_FAULT, _EMERGENCY, _REBOOTED, _HEARTBEAT_LOST = (Condition.OK, Condition.FAULT, Condition.EMERGENCY,
                                                             Condition.REBOOTED, Condition.HEARTBEAT_LOST)

# dispatch kinds
_K_TPDO, _K_EMCY, _K_HB, _K_NMT = 1, 2, 3, 4

EMCY_QUEUE_LEN = 64


class EmcyEvent(NamedTuple):
    node_id: int
    code: int          # CiA 301 emergency error code (0x0000 = error reset / no error)
    register: int      # error register 0x1001
    data: bytes        # 5 manufacturer-specific bytes
    t_ns: int          # time.monotonic_ns() when the master handled it


class AxisFeedback:
    """One axis of a `Feedback`: SI units; counts only as `counts` for diagnosis."""

    __slots__ = ("node_id", "angle_rad", "velocity_rad_s", "torque_actual_nm", "counts", "statusword", "state",
                 "fresh", "stale_cycles", "late", "tpdo_count", "nmt_state", "last_heartbeat_ns",
                 "heartbeat_lost", "booted_unexpectedly", "emcy_code", "emcy_register", "emcy_data", "emcy_count")

    def __init__(self, node_id: int):
        self.node_id = node_id
        self.angle_rad = 0.0            # absolute link angle (docs/model.md), latest sample received
        self.velocity_rad_s = 0.0       # only if the TPDO carries velocity_actual
        self.torque_actual_nm = 0.0     # only if the TPDO carries torque_actual
        self.counts = 0                 # raw 0x6064
        self.statusword = 0
        self.state = CiA402State.UNKNOWN
        self.fresh = False              # a TPDO of this cycle's SYNC arrived before the deadline
        self.stale_cycles = 0          # consecutive cycles without a fresh TPDO
        self.late = 0                   # TPDOs that arrived after their cycle's deadline
        self.tpdo_count = 0
        self.nmt_state = -1             # last heartbeat state (0x05 operational, 0x7F pre-op, 0x04 stopped)
        self.last_heartbeat_ns = 0
        self.heartbeat_lost = False     # latched until Master.clear_events()
        self.booted_unexpectedly = False  # boot-up while running (power cycle); latched
        self.emcy_code = 0              # latest EMCY
        self.emcy_register = 0
        self.emcy_data = b""
        self.emcy_count = 0

    # --- hardware.AxisHealth: the CiA 402 and CANopen facts in neutral words --------------
    @property
    def condition(self) -> Condition:
        state = self.state
        if state == _FAULT or state == _FAULT_REACTION:
            return _DRIVE_FAULT
        if self.emcy_code:
            return _EMERGENCY
        if self.booted_unexpectedly:
            return _REBOOTED
        if self.heartbeat_lost:
            return _HEARTBEAT_LOST
        return _OK

    @property
    def detail(self) -> str:
        condition = self.condition
        if condition == _DRIVE_FAULT:
            return f"node {self.node_id}: statusword 0x{self.statusword:04X} ({self.state.name})"
        if condition == _EMERGENCY:
            return f"node {self.node_id}: EMCY code 0x{self.emcy_code:04X}, error register 0x{self.emcy_register:02X}"
        if condition == _REBOOTED:
            return f"node {self.node_id} sent a boot-up frame while running"
        if condition == _HEARTBEAT_LOST:
            return f"node {self.node_id}: no heartbeat"
        return f"node {self.node_id}: no TPDO for {self.stale_cycles} cycles"

    def __repr__(self) -> str:
        return (f"AxisFeedback(node={self.node_id}, angle={self.angle_rad:.6f} rad, state={self.state.name}, "
                f"fresh={self.fresh}, stale_cycles={self.stale_cycles})")


class Feedback:
    """Preallocated result of `Master.collect`; the same object every cycle.

    Counters only grow. Every frame the master reads lands in exactly one of
    tpdo, emcy_frames, heartbeat_frames, nmt_frames, malformed, unknown
    (their sum is rx_frames):

    - malformed: a COB-ID the master expects with the wrong length (TPDO DLC
      other than the mapped size, EMCY not 8 bytes, heartbeat not 1 byte,
      NMT not 2 bytes), a heartbeat state byte that is no NMT state, a remote
      or CAN FD frame on such an id, and error frames;
    - unknown: any other COB-ID (other nodes, SDO traffic, a foreign SYNC,
      29-bit identifiers).
    """

    __slots__ = ("axes", "cycle", "complete", "emcy", "events", "heartbeat_lost", "booted_unexpectedly", "rx_frames", "tpdo",
                 "late", "duplicate", "emcy_frames", "emcy_overflow", "heartbeat_frames", "bootups", "nmt_frames",
                 "malformed", "unknown", "tx_errors", "discarded", "own_stall_ns")

    def __init__(self, node_ids: Sequence[int]):
        self.axes = tuple(AxisFeedback(n) for n in node_ids)
        self.cycle = 0                  # SYNCs sent
        self.complete = False           # every axis fresh this cycle
        self.emcy: collections.deque[EmcyEvent] = collections.deque(maxlen=EMCY_QUEUE_LEN)  # the loop drains
        self.events = self.emcy         # hardware.Feedback's name for it
        self.heartbeat_lost: set[int] = set()        # node ids, latched until clear_events()
        self.booted_unexpectedly: set[int] = set()   # node ids, latched until clear_events()
        self.rx_frames = 0
        self.tpdo = 0
        self.late = 0                   # TPDOs that came after their deadline (handled before the next SYNC)
        self.duplicate = 0              # a second TPDO from one node within one collect
        self.emcy_frames = 0
        self.emcy_overflow = 0          # EMCY events pushed out of the full deque
        self.heartbeat_frames = 0
        self.bootups = 0
        self.nmt_frames = 0             # NMT commands from another master on the bus
        self.malformed = 0
        self.unknown = 0
        self.tx_errors = 0              # bus.send raised (e.g. transmit queue full)
        self.discarded = 0              # frames dropped unread at start()
        self.own_stall_ns = 0           # time the master itself did not run (cycles > 2 periods), not held
                                        # against the drives' heartbeats

    def counters(self) -> dict[str, int]:
        """A snapshot of the counters (allocates: not for the hot path)."""
        names = ("cycle", "rx_frames", "tpdo", "late", "duplicate", "emcy_frames", "emcy_overflow",
                 "heartbeat_frames", "bootups", "nmt_frames", "malformed", "unknown", "tx_errors", "discarded")
        return {n: getattr(self, n) for n in names}


class Master:
    """CANopen master of a set of CiA 402 torque drives (see module doc)."""

    def __init__(self, bus: can.BusABC, profile: DriveProfile, axes: Sequence[AxisConfig], period_s: float = 0.001,
                 heartbeat_ms: int | None = None, *, master_node_id: int = 127,
                 service: Callable[[], object] | None = None, sdo_timeout_s: float = 0.3,
                 max_frames_per_collect: int = 256):
        """
        heartbeat_ms: the master's own heartbeat period (default: the profile's
            heartbeat.master_producer_ms); the drives' consumer time must be at
            least twice it.
        service: optional callable run on the loop thread after each SYNC and
            whenever `collect` finds the bus empty (e.g. `SimDriveSet.poll` for
            in-process simulated drives, which then answer on this thread).
        """
        axes = tuple(axes)
        ids = [a.node_id for a in axes]
        if not axes or len(set(ids)) != len(ids):
            raise ValueError(f"axes need distinct node ids, got {ids}")
        if master_node_id in ids or not 1 <= master_node_id <= 127:
            raise ValueError(f"master_node_id {master_node_id} must be 1..127 and differ from the drives' {ids}")
        if period_s <= 0:
            raise ValueError("period_s must be positive")
        hb_ms = profile.heartbeat.master_producer_ms if heartbeat_ms is None else int(heartbeat_ms)
        if hb_ms <= 0 or 2 * hb_ms > profile.heartbeat.drive_consumer_ms:
            raise ValueError(f"heartbeat_ms={hb_ms}: must be positive and at most half the drives' consumer time "
                             f"({profile.heartbeat.drive_consumer_ms} ms)")
        self._bus = bus
        self._profile = profile
        self._axes = axes
        self._n = len(axes)
        self._period_ns = int(round(period_s * 1e9))
        self._master_id = master_node_id
        self._service = service
        self._sdo_timeout = sdo_timeout_s
        self._max_frames = max_frames_per_collect
        self._od = tuple(load_eds(profile.eds_path, a.node_id) for a in axes)
        self._network: Any = None       # a canopen.Network once the set-up phase needs SDO (canopen is imported then)
        self._running = False
        self._in_collect = False

        # --- precomputed conversions -------------------------------------------------
        self._angle_scale = tuple(a.direction * profile.rad_per_count for a in axes)
        self._angle_offset = tuple(a.zero_offset_rad for a in axes)
        self._torque_in = tuple(a.direction * profile.nm_per_unit for a in axes)
        self._torque_out = tuple(a.direction / profile.nm_per_unit for a in axes)
        self._vel_in = tuple(a.direction * profile.rad_s_per_velocity_unit for a in axes)
        self._max_units = float(profile.max_torque_units)

        tl = profile.tpdo_layout
        self._tpdo_size = tl.size
        self._tpdo_unpack = tl.struct.unpack
        self._i_sw = tl.position("statusword")
        self._i_pos = tl.position("position_actual")
        self._i_tq = tl.position("torque_actual")
        self._i_vel = tl.position("velocity_actual")

        rl = profile.rpdo_layout
        self._rpdo_pack_into = rl.struct.pack_into
        self._i_cw = rl.position("controlword")
        self._i_tt = rl.position("target_torque")
        template = []
        for name in rl.entries:
            template.append(profile.mode_of_operation if name == "modes_of_operation"
                            else profile.max_torque_units if name == "max_torque" else 0)
        self._rpdo_values = [list(template) for _ in axes]
        rn, tn = profile.pdo.rpdo.number - 1, profile.pdo.tpdo.number - 1
        self._rpdo_msgs = tuple(can.Message(arbitration_id=RPDO_BASE[rn] + a.node_id, is_extended_id=False,
                                            data=bytearray(rl.size)) for a in axes)
        self._sync_msg = can.Message(arbitration_id=SYNC_COB_ID, is_extended_id=False, data=b"")
        self._hb_msg = can.Message(arbitration_id=HEARTBEAT_BASE + master_node_id, is_extended_id=False,
                                   data=bytearray([HB_OPERATIONAL]))
        self._hb_period_ns = hb_ms * 1_000_000
        self._hb_due = 0
        self._hb_timeout_ns = profile.heartbeat.master_consumer_ms * 1_000_000
        self._last_collect_ns = 0

        self._table: dict[int, tuple[int, int]] = {NMT_COB_ID: (_K_NMT, -1)}
        for i, a in enumerate(axes):
            self._table[TPDO_BASE[tn] + a.node_id] = (_K_TPDO, i)
            self._table[EMCY_BASE + a.node_id] = (_K_EMCY, i)
            self._table[HEARTBEAT_BASE + a.node_id] = (_K_HB, i)

        self._target = Target.DISABLED
        self._last_cw = [0] * self._n
        self._fb = Feedback(ids)

    # --- properties -------------------------------------------------------------------
    @property
    def feedback(self) -> Feedback:
        return self._fb

    @property
    def axes(self) -> tuple[AxisConfig, ...]:
        return self._axes

    @property
    def profile(self) -> DriveProfile:
        return self._profile

    @property
    def running(self) -> bool:
        return self._running

    @property
    def target(self) -> Target:
        return self._target

    # --- set-up (blocking, canopen) -------------------------------------------------
    def _ensure_network(self):
        if self._network is None:
            import canopen

            net = canopen.Network(self._bus)
            net.NOTIFIER_CYCLE = 0.05       # so stopping the notifier thread takes ≤ 50 ms
            for a, od in zip(self._axes, self._od):
                node = canopen.RemoteNode(a.node_id, od)
                node.sdo.RESPONSE_TIMEOUT = self._sdo_timeout
                net.add_node(node)
            net.connect()
            self._network = net
        return self._network

    def _close_network(self) -> None:
        """Stop canopen's Notifier thread; the bus itself stays open (the caller owns it)."""
        net, self._network = self._network, None
        if net is not None and net.notifier is not None:
            net.notifier.stop(2.0)
            net.notifier = None

    def boot(self, timeout_s: float = 2.0) -> None:
        """NMT reset communication of each drive; wait for all boot-up frames."""
        if self._running:
            raise FieldbusError("boot() while running: call shutdown() first")
        net = self._ensure_network()
        booted: set[int] = set()
        lock = threading.Lock()
        done = threading.Event()
        wanted = {a.node_id for a in self._axes}

        def watcher(node_id):
            def on_state(state):
                if state == HB_BOOTUP:
                    with lock:
                        booted.add(node_id)
                        if booted >= wanted:
                            done.set()
            return on_state

        for a in self._axes:
            net[a.node_id].nmt.add_heartbeat_callback(watcher(a.node_id))
        for a in self._axes:
            net.send_message(NMT_COB_ID, bytes([NMT_RESET_COMMUNICATION, a.node_id]))
        done.wait(timeout_s)
        with lock:
            missing = sorted(wanted - booted)
        if missing:
            who = f"node {missing[0]}" if len(missing) == 1 else "nodes " + ", ".join(map(str, missing))
            cobs = ", ".join(f"0x{HEARTBEAT_BASE + n:03X}" for n in missing)
            raise FieldbusError(f"{who} did not boot within {timeout_s:.1f} s (no boot-up frame on COB-ID "
                                f"{cobs} after NMT reset communication)", node_id=missing[0])

    def configure(self) -> None:
        """SDO set-up of every drive (sdo_setup.plan), each write read back."""
        if self._running:
            raise FieldbusError("configure() while running: call shutdown() first")
        net = self._ensure_network()
        for a, od in zip(self._axes, self._od):
            steps = sdo_setup.plan(self._profile, od, a.node_id, self._master_id)
            sdo_setup.execute(steps, net[a.node_id].sdo, od, a.node_id,
                              timeout_text=f"no answer within {self._sdo_timeout:g} s")

    def sdo_read(self, node_id: int, index: int, subindex: int = 0) -> int:
        """One typed SDO read during set-up (diagnosis); not allowed while running."""
        if self._running:
            raise FieldbusError("no SDO while running")
        i = self._index_of(node_id)
        io = sdo_setup.SdoIo(self._ensure_network()[node_id].sdo, self._od[i], node_id, "no answer")
        return io.read(index, subindex, "read")

    def _index_of(self, node_id: int) -> int:
        for i, a in enumerate(self._axes):
            if a.node_id == node_id:
                return i
        raise ValueError(f"node {node_id} is not one of this master's axes")

    def start(self) -> None:
        """Stop the set-up reader thread, NMT start the drives, begin cyclic operation."""
        self._close_network()
        fb = self._fb
        while True:                      # frames queued during set-up are stale
            msg = self._bus.recv(0.0)
            if msg is None:
                break
            fb.discarded += 1
        for a in self._axes:
            self._send(can.Message(arbitration_id=NMT_COB_ID, is_extended_id=False, data=bytes([NMT_START, a.node_id])))
        now = _monotonic_ns()
        self._last_collect_ns = now
        for ax in fb.axes:
            ax.last_heartbeat_ns = now   # grace period: one consumer timeout from now
            ax.stale_cycles = 0
        self._target = Target.DISABLED
        self._last_cw = [0] * self._n
        self._hb_due = now
        self._running = True

    # --- cyclic (non-blocking, loop thread only) --------------------------------------
    def _send(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg)
        except can.CanError:
            self._fb.tx_errors += 1

    def send_sync(self) -> None:
        """Handle what arrived since the last collect, send SYNC (and the heartbeat if due)."""
        recv, handle = self._bus.recv, self._handle
        for _ in range(self._max_frames):
            msg = recv(0.0)
            if msg is None:
                break
            handle(msg)
        self._send(self._sync_msg)
        self._fb.cycle += 1
        now = _monotonic_ns()
        if now >= self._hb_due:
            self._send_heartbeat(now)
        if self._service is not None:
            self._service()

    def _send_heartbeat(self, now_ns: int) -> None:
        self._send(self._hb_msg)
        self._hb_due += self._hb_period_ns
        if self._hb_due <= now_ns:      # fell behind (pause): restart the schedule
            self._hb_due = now_ns + self._hb_period_ns

    def collect(self, deadline_ns: int) -> Feedback:
        """Read frames until every axis has its TPDO of this SYNC, or `deadline_ns` passes."""
        fb = self._fb
        axes = fb.axes
        for a in axes:
            a.fresh = False
        need = self._n
        recv, handle, service = self._bus.recv, self._handle, self._service
        self._in_collect = True
        budget = self._max_frames
        while need > 0 and budget > 0:
            msg = recv(0.0)
            if msg is None:
                if service is not None:
                    service()
                    msg = recv(0.0)
                if msg is None:
                    remaining = deadline_ns - _monotonic_ns()
                    if remaining <= 0:
                        break
                    if service is not None and remaining > 100_000:
                        remaining = 100_000      # come back to the service within 100 µs
                    msg = recv(remaining * 1e-9)
                    if msg is None:
                        continue
            budget -= 1
            need -= handle(msg)
        self._in_collect = False
        fb.complete = need == 0
        now = _monotonic_ns()
        running = self._running
        # A cycle longer than two periods is the master's own stall (the host paused this process);
        # the heartbeat consumer counts only the time the master ran, so it moves the drives' last
        # heartbeats forward by the time lost (never past now).
        lost = now - self._last_collect_ns - self._period_ns
        self._last_collect_ns = now
        if lost > self._period_ns:
            fb.own_stall_ns += lost
            for a in axes:
                a.last_heartbeat_ns = min(a.last_heartbeat_ns + lost, now)
        for a in axes:
            if a.fresh:
                a.stale_cycles = 0
            else:
                a.stale_cycles += 1
            if running and now - a.last_heartbeat_ns > self._hb_timeout_ns and not a.heartbeat_lost:
                a.heartbeat_lost = True
                fb.heartbeat_lost.add(a.node_id)
        return fb

    def _handle(self, msg: can.Message) -> int:
        """Account for one frame; 1 if it made an axis fresh for the first time in this collect."""
        fb = self._fb
        fb.rx_frames += 1
        if msg.is_error_frame:
            fb.malformed += 1
            return 0
        entry = None if msg.is_extended_id else self._table.get(msg.arbitration_id)
        if entry is None:
            fb.unknown += 1
            return 0
        data = msg.data
        n = len(data)
        if msg.is_remote_frame or msg.is_fd or msg.dlc != n:
            fb.malformed += 1
            return 0
        kind, i = entry
        if kind == _K_TPDO:
            if n != self._tpdo_size:
                fb.malformed += 1
                return 0
            values = self._tpdo_unpack(data)
            a = fb.axes[i]
            sw = values[self._i_sw]
            a.statusword = sw
            a.state = state_from_statusword(sw)
            c = values[self._i_pos]
            a.counts = c
            a.angle_rad = self._angle_offset[i] + self._angle_scale[i] * c
            if self._i_tq >= 0:
                a.torque_actual_nm = self._torque_in[i] * values[self._i_tq]
            if self._i_vel >= 0:
                a.velocity_rad_s = self._vel_in[i] * values[self._i_vel]
            a.tpdo_count += 1
            fb.tpdo += 1
            if not self._in_collect:
                a.late += 1
                fb.late += 1
                return 0
            if a.fresh:
                fb.duplicate += 1
                return 0
            a.fresh = True
            return 1
        if kind == _K_HB:
            if n != 1:
                fb.malformed += 1
                return 0
            state = data[0] & 0x7F
            a = fb.axes[i]
            if state == HB_BOOTUP:
                fb.heartbeat_frames += 1
                fb.bootups += 1
                a.nmt_state = state
                a.last_heartbeat_ns = _monotonic_ns()
                if self._running and not a.booted_unexpectedly:
                    a.booted_unexpectedly = True
                    fb.booted_unexpectedly.add(a.node_id)
                return 0
            if state not in HB_STATES:
                fb.malformed += 1
                return 0
            fb.heartbeat_frames += 1
            a.nmt_state = state
            a.last_heartbeat_ns = _monotonic_ns()
            return 0
        if kind == _K_EMCY:
            if n != 8:
                fb.malformed += 1
                return 0
            code, register, extra = EMCY_STRUCT.unpack(data)
            a = fb.axes[i]
            a.emcy_code, a.emcy_register, a.emcy_data = code, register, extra
            a.emcy_count += 1
            fb.emcy_frames += 1
            if len(fb.emcy) == EMCY_QUEUE_LEN:
                fb.emcy_overflow += 1
            fb.emcy.append(EmcyEvent(a.node_id, code, register, extra, _monotonic_ns()))
            return 0
        # NMT from another master
        if n != 2:
            fb.malformed += 1
            return 0
        fb.nmt_frames += 1
        return 0

    def command(self, *torques_nm: float) -> None:
        """Send every axis's RPDO: controlword one step towards the target, torque in torque units.

        Torque is zero unless the target is ENABLED and the axis reports
        Operation enabled; otherwise rounded and clamped to ± max torque
        (profile torque.max_nm) and INTEGER16; NaN becomes 0.
        """
        if len(torques_nm) != self._n:
            raise ValueError(f"command() takes {self._n} torques, got {len(torques_nm)}")
        fb_axes = self._fb.axes
        target = self._target
        m = self._max_units
        for i in range(self._n):
            a = fb_axes[i]
            state = a.state
            cw = next_controlword(target, state, self._last_cw[i])
            self._last_cw[i] = cw
            units = 0
            if target == Target.ENABLED and state == CiA402State.OPERATION_ENABLED:
                x = torques_nm[i] * self._torque_out[i]
                if x > m:
                    units = int(m)
                elif x < -m:
                    units = -int(m)
                elif x == x:              # not NaN
                    units = round(x)
            values = self._rpdo_values[i]
            values[self._i_cw] = cw
            values[self._i_tt] = units
            msg = self._rpdo_msgs[i]
            self._rpdo_pack_into(msg.data, 0, *values)
            self._send(msg)

    def enable(self) -> None:
        """Walk every drive to Operation enabled (fault reset included), one step per command()."""
        self._target = Target.ENABLED

    def quick_stop(self) -> None:
        self._target = Target.QUICK_STOP

    def disable(self) -> None:
        self._target = Target.DISABLED

    def states(self) -> tuple[CiA402State, ...]:
        return tuple(a.state for a in self._fb.axes)

    # --- hardware.Hardware: the rest of the daemon's view ------------------------------
    def read(self, deadline_ns: int) -> Feedback:
        """SYNC, then both TPDOs of it or the deadline."""
        self.send_sync()
        return self.collect(deadline_ns)

    write = command

    def health(self) -> tuple[AxisFeedback, ...]:
        return self._fb.axes

    def power(self) -> Power:
        enabled = stopped = quick = True
        for a in self._fb.axes:
            state = a.state
            if state != _ENABLED:
                enabled = False
            if state not in STOPPED_STATES:
                stopped = False
                if state != CiA402State.QUICK_STOP_ACTIVE:
                    quick = False
        if enabled:
            return Power.ENABLED
        if stopped:
            return Power.DISABLED
        return Power.QUICK_STOPPED if quick else Power.CHANGING

    def drain_events(self):
        """Each queued EMCY frame as (code, text), in arrival order."""
        queue = self._fb.emcy
        while queue:
            e = queue.popleft()
            yield e.code, (f"node {e.node_id}: EMCY 0x{e.code:04X} ({emcy_text(e.code)}), "
                           f"error register 0x{e.register:02X}, data {e.data.hex(' ')}")

    def state_text(self) -> str:
        return ", ".join(f"node {a.node_id}: {a.state.name}" for a in self._fb.axes)

    def drive_status(self) -> list[dict]:
        return [{"node_id": a.node_id, "state": a.state.name, "statusword": a.statusword} for a in self._fb.axes]

    def traffic(self) -> dict[str, int]:
        fb = self._fb
        return {"tpdo": fb.tpdo, "late": fb.late, "malformed": fb.malformed, "unknown": fb.unknown}

    def traffic_text(self) -> str:
        fb = self._fb
        return f"bus: {fb.tpdo} TPDOs, {fb.malformed} malformed and {fb.unknown} unknown frames ignored"

    def clear_events(self) -> None:
        """Forget latched heartbeat-lost / boot-up flags and queued EMCY events."""
        fb = self._fb
        fb.heartbeat_lost.clear()
        fb.booted_unexpectedly.clear()
        fb.emcy.clear()
        now = _monotonic_ns()
        for a in fb.axes:
            a.heartbeat_lost = False
            a.booted_unexpectedly = False
            a.last_heartbeat_ns = now

    # --- shutdown ---------------------------------------------------------------------
    def shutdown(self, timeout_s: float = 0.1) -> str | None:
        """Torque 0 and disable (bounded by timeout_s), switch the drives' master
        watch off (0x1016:01 = 0, best effort), NMT pre-operational. Idempotent.
        A bus that fails meanwhile does not raise (the caller is stopping): the
        error is returned as one line, None when the bus took every frame."""
        problem = None
        try:
            if self._running:
                self._target = Target.DISABLED
                end = _monotonic_ns() + int(timeout_s * 1e9)
                zeros = (0.0,) * self._n
                while True:
                    self.send_sync()
                    self.collect(min(end, _monotonic_ns() + self._period_ns))
                    self.command(*zeros)
                    if all(reached(Target.DISABLED, a.state) for a in self._fb.axes) or _monotonic_ns() >= end:
                        break
                for a in self._axes:
                    self._raw_sdo_download(a.node_id, 0x1016, 1, 0, min(0.05, timeout_s))
                for a in self._axes:
                    self._send(can.Message(arbitration_id=NMT_COB_ID, is_extended_id=False,
                                           data=bytes([NMT_ENTER_PRE_OPERATIONAL, a.node_id])))
                if self._service is not None:
                    self._service()
        except can.CanError as exc:   # reading a broken bus (sends count tx_errors instead)
            problem = f"shutdown: the bus failed, the drives' disable is not confirmed: {exc}"
        finally:
            self._running = False
            self._close_network()
        return problem

    def _raw_sdo_download(self, node_id: int, index: int, subindex: int, value: int, timeout_s: float) -> bool:
        """Expedited 4-byte SDO download without canopen (used at shutdown only)."""
        req = can.Message(arbitration_id=SDO_RX_BASE + node_id, is_extended_id=False,
                          data=bytes([SDO_DOWNLOAD_EXPEDITED_4, index & 0xFF, index >> 8, subindex])
                          + value.to_bytes(4, "little"))
        self._send(req)
        end = _monotonic_ns() + int(timeout_s * 1e9)
        while _monotonic_ns() < end:
            if self._service is not None:
                self._service()
            msg = self._bus.recv(0.002)
            if msg is None:
                continue
            if msg.arbitration_id == SDO_TX_BASE + node_id and len(msg.data) == 8 and \
                    msg.data[1] == index & 0xFF and msg.data[2] == index >> 8 and msg.data[3] == subindex:
                return msg.data[0] == SDO_DOWNLOAD_RESPONSE
            self._handle(msg)
        return False
