"""One simulated CiA 402 drive: its object dictionary and what the objects do.

The object dictionary is loaded from the same EDS the master uses. On real
frames (handed over by its SimDriveSet) the drive implements:

- NMT slave: boot-up frame, pre-operational / operational / stopped, reset
  node and reset communication (object values back to the EDS defaults);
- the SDO server (fivebar_rt.sim.sdo_server) over this dictionary, with the
  value checks of a write: type, access, EDS limits, a mode of operation not
  in 0x6502, a COB-ID change of a valid PDO, PDO mapping rules;
- heartbeat producer (0x1017) and consumer (0x1016): on a consumer timeout
  EMCY 0x8130 (heartbeat error), error register bit 4, and the fault
  reaction (Fault reaction active -> Fault, torque off); every timer runs on
  the set's clock (`SimDriveSet.now_ns`: wall or simulated time);
- SYNC -> TPDO (operational, PDO valid and mapped, every n-th SYNC for
  transmission type n), RPDO -> applied at the next SYNC (synchronous
  transmission types; one period of transport delay, docs/architecture.md §5);
- the CiA 402 state machine (device side, fivebar_rt.sim.states) driven by
  the controlword, EMCY on faults. Quick stop ramps torque to zero at once
  and ends in Switch on disabled after `quick_stop_cycles` SYNCs (quick stop
  option code 2).

Leaving NMT operational (or a communication reset) while Operation enabled or
Quick stop active disables the drive (torque off, Switch on disabled).
"""
from __future__ import annotations

import collections
import struct
from typing import TYPE_CHECKING, Any

from fivebar_rt.fieldbus.cia402 import CiA402State as S
from fivebar_rt.fieldbus.profile import AxisConfig, DriveProfile, load_eds
from fivebar_rt.sim.sdo_server import (
    ABORT_INCOMPATIBLE,
    ABORT_LENGTH_HIGH,
    ABORT_LENGTH_LOW,
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_READ_ONLY,
    ABORT_UNSUPPORTED_ACCESS,
    ABORT_VALUE,
    ABORT_VALUE_HIGH,
    ABORT_VALUE_LOW,
    ABORT_WRITE_ONLY,
    SdoAbort,
    SdoServer,
)
from fivebar_rt.sim.states import (
    C_FAULT_RESET,
    NMT_INITIALISING,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
    STATUSWORD,
    TRANSITIONS,
    decode_command,
)

if TYPE_CHECKING:
    from fivebar_rt.sim.drives import SimDriveSet

_STRUCT_CODES = {0x0001: "?", 0x0002: "b", 0x0003: "h", 0x0004: "i", 0x0005: "B", 0x0006: "H", 0x0007: "I"}

# EMCY codes (CiA 301 / CiA 402)
FAULT_REACTION_NS = 1_000_000     # Fault reaction active lasts 1 ms, then Fault

EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_OVERCURRENT = 0x2310


class _Pdo:
    """Compiled view of one PDO (communication + mapping parameters)."""

    __slots__ = ("comm", "mapping", "cob_id", "valid", "transmission_type", "struct", "keys", "last")

    def __init__(self, comm: int, mapping: int):
        self.comm, self.mapping = comm, mapping
        self.cob_id, self.valid, self.transmission_type = 0, False, 0
        self.struct: struct.Struct | None = None
        self.keys: tuple[tuple[int, int], ...] = ()
        self.last: bytes | None = None


def _int32(x: int) -> int:
    return ((x + 0x80000000) & 0xFFFFFFFF) - 0x80000000


class SimDrive(SdoServer):
    """One simulated CiA 402 slave (driven by its SimDriveSet)."""

    def __init__(self, owner: SimDriveSet, node_id: int, profile: DriveProfile, eds_path, axis: AxisConfig):
        self.owner = owner
        self.node_id = node_id
        self.profile = profile
        self.axis = axis
        self.od = load_eds(eds_path, node_id)
        self.values: dict[tuple[int, int], Any] = {}     # int, str or bytes, by the object's data type
        self.nmt = NMT_INITIALISING
        self.state = S.NOT_READY_TO_SWITCH_ON
        self.prev_cw = 0
        self.active_units = 0           # target torque in effect (drive frame, torque units)
        self.applied_units = 0          # torque applied during the last plant step (-> 0x6077)
        self.pending_rpdo: dict[int, bytes] = {}
        self.sync_count = 0
        self.quick_stop_left = 0
        self.fault_active = False       # a fault condition that survives a reset attempt
        self.fault_persistent = False
        self.fault_since_ns = 0
        self.rpdos: list[_Pdo] = []
        self.tpdos: list[_Pdo] = []
        self._rpdo_by_cob: dict[int, _Pdo] = {}
        self.hb_next_ns = 0
        self.consumers: dict[int, list] = {}   # node -> [timeout_ns, last_ns or None]
        self.delayed: collections.deque = collections.deque()
        self._sdo = None                # (kind, index, sub, buffer, toggle)
        # fault-injection flags (set from any thread)
        self.drop_every = 0
        self.drop_from: int | None = None
        self.delay_ns = 0
        self.heartbeat_stopped = False
        self.silent = False
        self.jump_counts = 0
        # statistics
        self.stats: collections.Counter[str] = collections.Counter()
        for index in self.od:
            if 0x1400 <= index < 0x1600:
                self.rpdos.append(_Pdo(index, index + 0x200))
            elif 0x1800 <= index < 0x1A00:
                self.tpdos.append(_Pdo(index, index + 0x200))
        self._reset_values(comm_only=False)

    # --- object dictionary ----------------------------------------------------------------
    def variable(self, index: int, sub: int):
        import canopen.objectdictionary as cod

        if index not in self.od:
            raise SdoAbort(ABORT_NO_OBJECT)
        obj = self.od[index]
        if isinstance(obj, cod.ODVariable):
            if sub != 0:
                raise SdoAbort(ABORT_NO_SUBINDEX)
            return obj
        if sub not in obj:
            raise SdoAbort(ABORT_NO_SUBINDEX)
        return obj[sub]

    def value(self, index: int, sub: int = 0):
        """Current value of an object (what an SDO upload would return)."""
        return self.values[(index, sub)]

    def _reset_values(self, comm_only: bool) -> None:
        import canopen.objectdictionary as cod

        for index in self.od:
            if comm_only and not 0x1000 <= index < 0x2000:
                continue
            obj = self.od[index]
            members = [obj] if isinstance(obj, cod.ODVariable) else list(obj.values())
            for var in members:
                v = var.value if var.value is not None else var.default
                if v is None:
                    v = "" if var.data_type in (0x0009, 0x000B) else b"" if var.data_type in (0x000A, 0x000F) else 0
                self.values[(index, var.subindex)] = v
        self.values[(0x6041, 0)] = STATUSWORD[self.state]
        self.values[(0x6061, 0)] = self.values.get((0x6060, 0), 0)
        for pdo in self.rpdos + self.tpdos:
            self._compile(pdo)
        self._rebuild_rpdo_table()
        self._configure_consumers()
        self.hb_next_ns = self.owner.now_ns()

    def _rebuild_rpdo_table(self) -> None:
        self._rpdo_by_cob = {p.cob_id: p for p in self.rpdos if p.valid and p.struct is not None}

    def _compile(self, pdo: _Pdo) -> int:
        """Refresh a PDO's compiled view from the OD; return an abort code if its mapping is bad (else 0)."""
        cob = self.values.get((pdo.comm, 1), 0x80000000)
        pdo.cob_id = cob & 0x7FF
        pdo.valid = not cob & 0x80000000
        pdo.transmission_type = self.values.get((pdo.comm, 2), 0xFF)
        n = self.values.get((pdo.mapping, 0), 0)
        fmt, keys, bits = "<", [], 0
        for s in range(1, n + 1):
            entry = self.values.get((pdo.mapping, s), 0)
            index, sub, length = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            try:
                var = self.variable(index, sub)
            except SdoAbort:
                pdo.struct = None
                return ABORT_NO_OBJECT
            if not var.pdo_mappable:
                pdo.struct = None
                return ABORT_NOT_MAPPABLE
            code = _STRUCT_CODES.get(var.data_type)
            if code is None or len(var) != length:
                pdo.struct = None
                return ABORT_INCOMPATIBLE
            fmt += code
            keys.append((index, sub))
            bits += length
        if bits > 64:
            pdo.struct = None
            return ABORT_PDO_LENGTH
        pdo.struct = struct.Struct(fmt) if keys else None
        pdo.keys = tuple(keys)
        pdo.last = None
        return 0

    def _configure_consumers(self) -> None:
        old = self.consumers
        self.consumers = {}
        n = self.values.get((0x1016, 0), 0)
        for s in range(1, n + 1):
            v = self.values.get((0x1016, s), 0)
            node, ms = (v >> 16) & 0x7F, v & 0xFFFF
            if node and ms:
                last = old.get(node, [0, None])[1]
                self.consumers[node] = [ms * 1_000_000, last]

    def read(self, index: int, sub: int) -> bytes:
        var = self.variable(index, sub)
        if not var.readable:
            raise SdoAbort(ABORT_WRITE_ONLY)
        v = self.values[(index, sub)]
        if isinstance(v, str):
            return v.encode("latin-1")
        if isinstance(v, (bytes, bytearray)):
            return bytes(v)
        return var.encode_raw(v)

    def write(self, index: int, sub: int, data: bytes, check_access: bool = True) -> None:
        """An SDO download: type, access and value checks, then the side effects."""
        var = self.variable(index, sub)
        if check_access and not var.writable:
            raise SdoAbort(ABORT_READ_ONLY)
        import canopen.objectdictionary as cod

        if var.data_type in cod.datatypes.NUMBER_TYPES:
            size = len(var) // 8
            if len(data) != size:
                raise SdoAbort(ABORT_LENGTH_HIGH if len(data) > size else ABORT_LENGTH_LOW)
            value = var.decode_raw(bytes(data))
            if var.min is not None and value < var.min:
                raise SdoAbort(ABORT_VALUE_LOW)
            if var.max is not None and value > var.max:
                raise SdoAbort(ABORT_VALUE_HIGH)
        else:
            value = bytes(data).decode("latin-1") if var.data_type in (0x0009, 0x000B) else bytes(data)
        self._apply_write(index, sub, value)

    def _apply_write(self, index: int, sub: int, value) -> None:
        key = (index, sub)
        old = self.values.get(key)
        pdo = next((p for p in self.rpdos + self.tpdos if index in (p.comm, p.mapping)), None)
        if pdo is not None and index == pdo.comm and sub == 1:
            if pdo.valid and not value & 0x80000000 and (value ^ old) & 0x3FFFFFFF:
                raise SdoAbort(ABORT_VALUE)          # COB-ID of a valid PDO cannot change
            if value & 0x20000000:
                raise SdoAbort(ABORT_VALUE)          # 29-bit ids not supported
        if pdo is not None and index == pdo.comm and sub == 2 and not (value <= 240 or value >= 252):
            raise SdoAbort(ABORT_VALUE)
        if pdo is not None and index == pdo.mapping:
            if pdo.valid:
                raise SdoAbort(ABORT_UNSUPPORTED_ACCESS)   # mapping of a valid PDO
            if sub != 0 and self.values.get((pdo.mapping, 0), 0) != 0:
                raise SdoAbort(ABORT_UNSUPPORTED_ACCESS)   # entries only while sub 0 = 0
            if sub == 0:
                slots = sum(1 for s in range(1, 65) if (pdo.mapping, s) in self.values)
                if value > slots:
                    raise SdoAbort(ABORT_PDO_LENGTH)
        if key == (0x6060, 0):
            supported = self.values.get((0x6502, 0))
            if value <= 0 or (supported is not None and not (supported >> (value - 1)) & 1):
                raise SdoAbort(ABORT_VALUE)
        if key == (0x1005, 0) and value & 0x40000000:
            raise SdoAbort(ABORT_VALUE)                    # this drive cannot produce SYNC
        self.values[key] = value
        if pdo is not None:
            code = self._compile(pdo)
            if code and index == pdo.mapping and sub == 0:
                self.values[key] = old                     # refuse the bad mapping
                self._compile(pdo)
                raise SdoAbort(code)
            if code and index == pdo.comm and sub == 1 and not value & 0x80000000:
                self.values[key] = old                     # enabling a PDO with a bad mapping
                self._compile(pdo)
                raise SdoAbort(code)
            self._rebuild_rpdo_table()
        elif key == (0x6060, 0):
            self.values[(0x6061, 0)] = value               # mode changes at once
        elif key == (0x1017, 0):
            self.hb_next_ns = self.owner.now_ns()          # produce now, then every period
        elif index == 0x1016:
            nodes = [(v >> 16) & 0x7F for s, v in ((s, self.values.get((0x1016, s), 0))
                                                    for s in range(1, self.values.get((0x1016, 0), 0) + 1))
                     if (v >> 16) & 0x7F and v & 0xFFFF]
            if len(nodes) != len(set(nodes)):
                self.values[key] = old
                raise SdoAbort(ABORT_INCOMPATIBLE)
            self._configure_consumers()
        elif key == (0x6040, 0):
            self._controlword(value)

    # --- CiA 402 ------------------------------------------------------------------------
    def _set_state(self, state: S) -> None:
        self.state = state
        self.values[(0x6041, 0)] = STATUSWORD[state]
        if state != S.OPERATION_ENABLED:
            self.active_units = 0
        if state == S.QUICK_STOP_ACTIVE:
            self.quick_stop_left = self.owner.quick_stop_cycles

    def _controlword(self, cw: int) -> None:
        cmd = decode_command(cw, self.prev_cw)
        self.prev_cw = cw
        if cmd == C_FAULT_RESET and self.state == S.FAULT:
            if self.fault_active and self.fault_persistent:
                return
            self.fault_active = False
            self.values[(0x603F, 0)] = 0
            self.values[(0x1001, 0)] = 0
            self.owner._emcy(self, 0x0000, 0x00)           # error reset
        new = TRANSITIONS.get((self.state, cmd))
        if new is not None:
            self._set_state(new)

    def fault(self, code: int, register: int, persistent: bool = False) -> None:
        """Fault reaction: EMCY, 0x603F, 0x1001, Fault reaction active (-> Fault at the next tick)."""
        self.values[(0x603F, 0)] = code
        self.values[(0x1001, 0)] = register | 0x01
        self.fault_active = True
        self.fault_persistent = persistent
        self.owner._emcy(self, code, register | 0x01)
        if self.state not in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            self._set_state(S.FAULT_REACTION_ACTIVE)
            self.fault_since_ns = self.owner.now_ns()

    def torque_for_step_nm(self) -> float:
        units = self.active_units if self.state == S.OPERATION_ENABLED else 0
        self.applied_units = units
        return self.axis.direction * units * self.profile.nm_per_unit

    def sample(self, th: float, w: float) -> None:
        p, a = self.profile, self.axis
        counts = round(a.direction * (th - a.zero_offset_rad) / p.rad_per_count) + self.jump_counts
        v = self.values
        v[(0x6064, 0)] = _int32(counts)
        v[(0x606C, 0)] = _int32(round(a.direction * w / p.rad_s_per_velocity_unit))
        v[(0x6077, 0)] = max(-32768, min(32767, self.applied_units))

    # --- NMT ------------------------------------------------------------------------------
    def boot(self, reset_node: bool) -> None:
        """Reset node (everything back to the EDS defaults, faults cleared) or reset
        communication (0x1000-0x1FFF only); then the boot-up frame and pre-operational."""
        if reset_node:
            self.fault_active = False
            self.prev_cw = 0
            self.state = S.NOT_READY_TO_SWITCH_ON
            self._reset_values(comm_only=False)
            self._set_state(S.SWITCH_ON_DISABLED)          # transition 1, automatic
            self.owner.sample_now(self)                    # 0x6064 is live on a drive, not only at SYNC
        else:
            self._reset_values(comm_only=True)
            if self.state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                self._set_state(S.SWITCH_ON_DISABLED)      # communication lost: disable
        self.pending_rpdo.clear()
        self.delayed.clear()
        self.sync_count = 0
        self._sdo = None
        self.nmt = NMT_PRE_OPERATIONAL
        self.owner._send(0x700 + self.node_id, b"\x00")   # boot-up
        self.stats["bootups"] += 1

    def nmt_command(self, cs: int) -> None:
        was_operational = self.nmt == NMT_OPERATIONAL
        if cs == 0x01:
            self.nmt = NMT_OPERATIONAL
        elif cs == 0x02:
            self.nmt = NMT_STOPPED
        elif cs == 0x80:
            self.nmt = NMT_PRE_OPERATIONAL
        elif cs == 0x81:
            self.boot(reset_node=True)
        elif cs == 0x82:
            self.boot(reset_node=False)
        else:
            return
        if was_operational and self.nmt != NMT_OPERATIONAL:
            self.pending_rpdo.clear()
            if self.state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                self._set_state(S.SWITCH_ON_DISABLED)       # communication lost: disable

    # --- PDOs -----------------------------------------------------------------------------
    def on_rpdo(self, pdo: _Pdo, data) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        assert pdo.struct is not None                       # _rpdo_by_cob holds compiled PDOs only
        if len(data) != pdo.struct.size:
            self.stats["rpdo_bad_length"] += 1
            self.owner._emcy(self, EMCY_PDO_LENGTH if len(data) < pdo.struct.size else EMCY_PDO_LENGTH_EXCEEDED,
                             self.values.get((0x1001, 0), 0) | 0x10)
            return
        self.stats["rpdo"] += 1
        if pdo.transmission_type <= 240:
            self.pending_rpdo[pdo.comm] = bytes(data)       # applied at the next SYNC
        else:
            self._apply_rpdo(pdo, bytes(data))

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        assert pdo.struct is not None                       # its callers pass compiled PDOs only
        values = pdo.struct.unpack(data)
        cw = None
        for key, val in zip(pdo.keys, values):
            self.values[key] = val
            if key == (0x6040, 0):
                cw = val
            elif key == (0x6060, 0):
                self.values[(0x6061, 0)] = val
        if cw is not None:
            self._controlword(cw)
        if self.state == S.OPERATION_ENABLED:
            limit = self.values.get((0x6072, 0), 32767)
            self.active_units = max(-limit, min(limit, self.values.get((0x6071, 0), 0)))

    def activate_rpdos(self) -> None:
        if self.pending_rpdo:
            for comm, data in self.pending_rpdo.items():
                pdo = next(p for p in self.rpdos if p.comm == comm)
                if pdo.struct is not None and len(data) == pdo.struct.size:
                    self._apply_rpdo(pdo, data)
            self.pending_rpdo.clear()
        elif self.state == S.OPERATION_ENABLED:
            limit = self.values.get((0x6072, 0), 32767)
            self.active_units = max(-limit, min(limit, self.values.get((0x6071, 0), 0)))
        if self.state == S.QUICK_STOP_ACTIVE:
            self.quick_stop_left -= 1
            if self.quick_stop_left <= 0:
                self._set_state(S.SWITCH_ON_DISABLED)      # quick stop done (option code 2)

    def send_tpdos(self, now_ns: int) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        while self.delayed:                                 # superseded by this SYNC's sample
            self.delayed.popleft()
            self.stats["tpdo_superseded"] += 1
        for pdo in self.tpdos:
            if not pdo.valid or pdo.struct is None:
                continue
            tt = pdo.transmission_type
            if tt == 0 or tt > 240:
                payload = pdo.struct.pack(*(self.values[k] for k in pdo.keys))
                if payload == pdo.last:                     # event-driven: on change only
                    continue
            elif self.sync_count % tt:
                continue
            else:
                payload = pdo.struct.pack(*(self.values[k] for k in pdo.keys))
            pdo.last = payload
            if self._dropped():
                self.stats["tpdo_dropped"] += 1
                continue
            if self.delay_ns > 0:
                self.delayed.append((now_ns + self.delay_ns, pdo.cob_id, payload))
                continue
            self.owner._send(pdo.cob_id, payload)
            self.stats["tpdo"] += 1

    def _dropped(self) -> bool:
        if self.drop_from is not None and self.sync_count >= self.drop_from:
            return True
        return bool(self.drop_every) and self.sync_count % self.drop_every == 0

    # --- timers ---------------------------------------------------------------------------
    def tick(self, now_ns: int) -> int:
        """Heartbeat producer/consumer, fault reaction, delayed TPDOs. Returns ns to the next timer."""
        wait = 10_000_000
        if self.nmt == NMT_INITIALISING:
            return wait
        if self.state == S.FAULT_REACTION_ACTIVE and now_ns - self.fault_since_ns >= FAULT_REACTION_NS:
            self._set_state(S.FAULT)
        while self.delayed and self.delayed[0][0] <= now_ns:
            _, cob, payload = self.delayed.popleft()
            self.owner._send(cob, payload)
            self.stats["tpdo"] += 1
            self.stats["tpdo_delayed"] += 1
        if self.delayed:
            wait = min(wait, self.delayed[0][0] - now_ns)
        period = self.values.get((0x1017, 0), 0) * 1_000_000
        if period and not self.heartbeat_stopped:
            if now_ns >= self.hb_next_ns:
                self.owner._send(0x700 + self.node_id, bytes([self.nmt]))
                self.stats["heartbeats"] += 1
                self.hb_next_ns += period
                if self.hb_next_ns <= now_ns:
                    self.hb_next_ns = now_ns + period
            wait = min(wait, self.hb_next_ns - now_ns)
        if self.nmt in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            for entry in self.consumers.values():
                timeout, last = entry
                if last is None:
                    continue                               # monitoring starts at the first heartbeat
                if now_ns - last > timeout:
                    entry[1] = None                        # one event; re-armed by the next heartbeat
                    self.stats["heartbeat_timeouts"] += 1
                    self.fault(EMCY_HEARTBEAT, 0x10)
                else:
                    wait = min(wait, last + timeout - now_ns + 1)
        return max(0, wait)

    def on_heartbeat(self, node: int, now_ns: int) -> None:
        entry = self.consumers.get(node)
        if entry is not None:
            entry[1] = now_ns
