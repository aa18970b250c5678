"""Simulated CiA 402 drives, on the far side of a python-can bus.

A `SimDriveSet` holds the drives of one robot (one `fivebar_rt.sim.drive.
SimDrive` per axis), which share one plant (the linkage couples the axes),
and serves them on one bus.

On each SYNC the set steps the plant once with the torques active since the
previous SYNC (zero for an axis not in Operation enabled), samples positions
(quantised to integer counts by the profile) and sends the TPDOs, then
activates the torques received since the previous SYNC. The plant therefore
advances one `dt` per SYNC: simulated time is SYNC count × dt.

Clock (`clock=`): the drives' timers (heartbeat producer and consumer, fault
reaction, delayed TPDOs) run on one clock. "wall" is time.monotonic_ns, as on
a real drive: the `simdrive` process, whose master may stall while it runs
on. "sync" is simulated time, for drives in the master's own process (`run
--sim`): SYNC count × dt, plus the wall time since the last SYNC capped at one
dt (so sub-period timers such as a delayed TPDO still run). A stall of the
whole process, which the simulated robot cannot see, then stops the drives'
clock too instead of timing out their heartbeat consumer; a master that keeps
sending SYNC but no heartbeat still times it out, after the consumer time in
SYNCs.

Serving: `poll()` processes everything pending now, on the caller's thread
(the loop's, so in-process drives never hold the GIL against it);
`start_thread()`/`stop_thread()` serve from a thread instead (needed while
the master's SDO client blocks during set-up); `serve_forever(stop)` serves on
the calling thread until `stop` is set (the `simdrive` process).

Fault injection (by node id): `drop_tpdo`, `delay_tpdo`, `stop_heartbeat`,
`raise_fault`, `jump_position`, `send_malformed`, `set_silent`,
`power_cycle`. Flags take effect at once; actions that send frames or change
state run on the serving thread at its next poll/tick.
"""
from __future__ import annotations

import collections
import struct
import threading
import time
from collections.abc import Callable, Sequence

import can

from fivebar_rt.fieldbus.profile import AxisConfig, DriveProfile
from fivebar_rt.sim.drive import EMCY_OVERCURRENT, SimDrive
from fivebar_rt.sim.states import NMT_OPERATIONAL


class SimDriveSet:
    """The simulated drives of one robot on one bus, sharing one plant."""

    def __init__(self, bus: can.BusABC, profile: DriveProfile, eds_path, axes: Sequence[AxisConfig], plant, *,
                 boot: bool = True, quick_stop_cycles: int = 3, silent: Sequence[int] = (), clock: str = "wall"):
        axes = tuple(axes)
        if len(axes) != 2:
            raise ValueError("the five-bar plant has two actuated axes (motor 2, motor 5)")
        if clock not in ("wall", "sync"):
            raise ValueError(f"clock must be 'wall' or 'sync', got {clock!r}")
        self.clock = clock
        self._dt_ns = int(round(plant.dt * 1e9))
        self._sync_wall_ns = time.monotonic_ns()      # "sync": wall time of the last SYNC
        self.syncs = 0
        self.bus = bus
        self.profile = profile
        self.plant = plant
        self.axes = axes
        self.quick_stop_cycles = quick_stop_cycles
        self.drives: dict[int, SimDrive] = {}
        self._order: list[SimDrive] = []
        for a in axes:
            d = SimDrive(self, a.node_id, profile, eds_path, a)
            d.silent = a.node_id in silent
            self.drives[a.node_id] = d
            self._order.append(d)
        self._sync_ids = {d.node_id: d.values.get((0x1005, 0), 0x80) & 0x7FF for d in self._order}
        self._actions: collections.deque[Callable[[], None]] = collections.deque()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames_in = 0
        self.frames_out = 0
        self.tx_errors = 0
        self.poll_ns = 0        # wall time inside poll(): the simulated hardware's work on the caller's thread
        if boot:
            for d in self._order:
                if not d.silent:
                    d.boot(reset_node=True)

    def now_ns(self) -> int:
        """The drives' clock in ns (see the module doc)."""
        wall = time.monotonic_ns()
        if self.clock == "wall":
            return wall
        return self.syncs * self._dt_ns + min(wall - self._sync_wall_ns, self._dt_ns)

    # --- sending --------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, is_extended_id=False, data=data))
            self.frames_out += 1
        except can.CanError:
            self.tx_errors += 1

    def _emcy(self, drive: SimDrive, code: int, register: int, extra: bytes = b"\x00" * 5) -> None:
        drive.stats["emcy"] += 1
        self._send(0x80 + drive.node_id, struct.pack("<HB5s", code, register & 0xFF, extra))

    # --- frame handling ---------------------------------------------------------------------
    def _handle(self, msg: can.Message, now_ns: int) -> None:
        self.frames_in += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        data = msg.data
        if cob == 0x000:
            if len(data) == 2:
                for d in self._order:
                    if not d.silent and data[1] in (0, d.node_id):
                        d.nmt_command(data[0])
            return
        if cob in self._sync_ids.values() and len(data) <= 1:
            self._on_sync(now_ns)
            return
        if 0x700 < cob < 0x780 and len(data) >= 1:
            for d in self._order:
                if not d.silent:
                    d.on_heartbeat(cob - 0x700, now_ns)
            return
        for d in self._order:
            if d.silent:
                continue
            if cob == 0x600 + d.node_id:
                d.on_sdo(data)
                return
            pdo = d._rpdo_by_cob.get(cob)
            if pdo is not None:
                d.on_rpdo(pdo, data)
                return

    def _on_sync(self, now_ns: int) -> None:
        self.syncs += 1
        if self.clock == "sync":
            self._sync_wall_ns = time.monotonic_ns()
            now_ns = self.syncs * self._dt_ns
        live = [d for d in self._order if not d.silent]
        for d in live:
            if d.nmt == NMT_OPERATIONAL:
                d.sync_count += 1
        t = [0.0, 0.0]
        for i, d in enumerate(self._order):
            t[i] = 0.0 if d.silent else d.torque_for_step_nm()
        plant = self.plant
        plant.step(t[0], t[1])
        th = (plant.th2, plant.th5)
        w = (plant.w2, plant.w5)
        for i, d in enumerate(self._order):
            if not d.silent:
                d.sample(th[i], w[i])
                d.send_tpdos(now_ns)
        for d in live:
            d.activate_rpdos()

    def _tick(self, now_ns: int) -> int:
        while self._actions:
            self._actions.popleft()()
        wait = 10_000_000
        for d in self._order:
            if not d.silent:
                wait = min(wait, d.tick(now_ns))
        for d in self._order:      # SYNC COB-ID may have been rewritten (0x1005)
            self._sync_ids[d.node_id] = d.values.get((0x1005, 0), 0x80) & 0x7FF
        return wait

    def sample_now(self, drive: SimDrive) -> None:
        """Position/velocity objects of `drive` from the plant as it is now (read by SDO before any SYNC,
        e.g. by `fivebar-rt calibrate`)."""
        i = self._order.index(drive) if drive in self._order else len(self._order)
        if i < 2 and hasattr(self.plant, "th2"):
            drive.sample((self.plant.th2, self.plant.th5)[i], (self.plant.w2, self.plant.w5)[i])

    # --- serving ----------------------------------------------------------------------------
    def poll(self, max_frames: int = 256) -> int:
        """Process every frame pending now and the timers, on the caller's thread. Non-blocking."""
        if self._thread is not None:
            raise RuntimeError("poll() while the serving thread runs; stop_thread() first")
        start_ns = time.perf_counter_ns()
        now_ns = self.now_ns
        self._tick(now_ns())
        n = 0
        recv = self.bus.recv
        while n < max_frames:
            msg = recv(0.0)
            if msg is None:
                break
            self._handle(msg, now_ns())
            n += 1
        if n:
            self._tick(now_ns())
        self.poll_ns += time.perf_counter_ns() - start_ns
        return n

    def serve_forever(self, stop: threading.Event) -> None:
        """Serve on the calling thread until `stop` is set (checked at least every 10 ms)."""
        recv, now_ns = self.bus.recv, self.now_ns
        wait_ns = 0
        while not stop.is_set():
            msg = recv(min(wait_ns, 10_000_000) / 1e9)
            if msg is not None:
                self._handle(msg, now_ns())
                for _ in range(255):
                    msg = recv(0.0)
                    if msg is None:
                        break
                    self._handle(msg, now_ns())
            wait_ns = self._tick(now_ns())

    def start_thread(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve_forever, args=(self._stop,), name="simdrives", daemon=True)
        self._thread.start()

    @property
    def thread_id(self) -> int | None:
        """The serving thread's kernel id (for its scheduling policy), None while the caller polls them."""
        return None if self._thread is None else self._thread.native_id

    def stop_thread(self, timeout_s: float = 2.0) -> None:
        t, self._thread = self._thread, None
        if t is not None:
            self._stop.set()
            t.join(timeout_s)

    def close(self) -> None:
        self.stop_thread()

    # --- fault injection ------------------------------------------------------------------
    def drive(self, node_id: int) -> SimDrive:
        return self.drives[node_id]

    def drop_tpdo(self, node_id: int, every: int | None = None, from_cycle: int | None = None) -> None:
        """Drop every n-th TPDO (`every`: when the drive's SYNC count is a multiple of n), or all once
        its SYNC count reaches `from_cycle` (0 = all from now on). Both None: stop dropping."""
        d = self.drives[node_id]
        d.drop_every = every or 0
        d.drop_from = from_cycle

    def delay_tpdo(self, node_id: int, us: float) -> None:
        """Send TPDOs `us` µs after their SYNC (a TPDO still waiting at the next SYNC is replaced)."""
        self.drives[node_id].delay_ns = int(us * 1000)

    def stop_heartbeat(self, node_id: int, stopped: bool = True) -> None:
        self.drives[node_id].heartbeat_stopped = stopped

    def jump_position(self, node_id: int, counts: int) -> None:
        """Add `counts` to every position the drive reports from now on (an encoder jump)."""
        self.drives[node_id].jump_counts += int(counts)

    def set_silent(self, node_id: int, silent: bool = True) -> None:
        """A drive that neither answers nor sends anything (unpowered, wrong bit rate, never boots)."""
        self.drives[node_id].silent = silent

    def raise_fault(self, node_id: int, code: int = EMCY_OVERCURRENT, register: int = 0x02,
                    persistent: bool = False) -> None:
        """EMCY and Fault (via Fault reaction active) at the next poll/tick."""
        d = self.drives[node_id]
        self._actions.append(lambda: d.fault(code, register, persistent))

    def power_cycle(self, node_id: int) -> None:
        """Reset the drive as if its power was cycled: boot-up frame, defaults, pre-operational."""
        d = self.drives[node_id]
        self._actions.append(lambda: d.boot(reset_node=True))

    def send_malformed(self, kind: str, node_id: int | None = None) -> int:
        """Queue bad frames: 'wrong_dlc' (TPDO of 3 bytes), 'unknown_cob_id', 'garbage'
        (heartbeat of 5 bytes, EMCY of 3 bytes, NMT of 1 byte), 'error_frame'. Returns how many."""
        d = self.drives[node_id] if node_id is not None else self._order[0]
        tpdo = next((p for p in d.tpdos if p.valid and p.struct is not None), None)
        tpdo_cob = tpdo.cob_id if tpdo is not None else 0x180 + d.node_id
        frames: list[can.Message] = []
        if kind == "wrong_dlc":
            frames.append(can.Message(arbitration_id=tpdo_cob, is_extended_id=False, data=b"\x37\x12\x00"))
        elif kind == "unknown_cob_id":
            frames.append(can.Message(arbitration_id=0x4FF, is_extended_id=False, data=b"\x01\x02"))
            frames.append(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x00" * 8))
        elif kind == "garbage":
            frames.append(can.Message(arbitration_id=0x700 + d.node_id, is_extended_id=False, data=b"\xde\xad\xbe\xef\x00"))
            frames.append(can.Message(arbitration_id=0x80 + d.node_id, is_extended_id=False, data=b"\xff\x00\x13"))
            frames.append(can.Message(arbitration_id=0x000, is_extended_id=False, data=b"\x01"))
        elif kind == "error_frame":
            frames.append(can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False, data=b""))
        else:
            raise ValueError(f"unknown malformed kind {kind!r}")

        def send():
            for f in frames:
                try:
                    self.bus.send(f)
                    self.frames_out += 1
                except can.CanError:
                    self.tx_errors += 1
        self._actions.append(send)
        return len(frames)

    def stats(self) -> dict:
        return {"syncs": self.syncs, "frames_in": self.frames_in, "frames_out": self.frames_out,
                "tx_errors": self.tx_errors, **{f"node{n}": dict(d.stats) for n, d in self.drives.items()}}
