"""Simulated CiA 402 drives, on the far side of a python-can bus.

One `SimDrive` per axis, its object dictionary loaded from the same EDS the
master uses; a `SimDriveSet` holds the drives of one robot, which share one
plant (the linkage couples the axes). Each drive implements, on real frames:

- NMT slave: boot-up frame, pre-operational / operational / stopped, reset
  node and reset communication (object values back to the EDS defaults);
- SDO server: expedited and segmented upload and download, with CiA 301
  abort codes: 0x06020000 no object, 0x06090011 no sub-index, 0x06010002
  read-only, 0x06010001 write-only, 0x06070010/12/13 wrong length,
  0x06090031/32 above/below the EDS HighLimit/LowLimit, 0x06090030 invalid
  value (e.g. a mode of operation not in 0x6502, a COB-ID change of a valid
  PDO), 0x06010000 PDO mapping changed while sub-index 0 ≠ 0 (or sub 0
  changed while the PDO is valid), 0x06020000/0x06040041/0x06040042/
  0x06040043 bad mapping on enabling it, 0x05030000 toggle bit,
  0x05040001 unknown or unsupported command (block transfers);
- heartbeat producer (0x1017) and consumer (0x1016): on a consumer timeout
  EMCY 0x8130 (heartbeat error), error register bit 4, and the fault
  reaction (Fault reaction active -> Fault, torque off);
- SYNC -> TPDO (operational, PDO valid and mapped, every n-th SYNC for
  transmission type n), RPDO -> applied at the next SYNC (synchronous
  transmission types; one period of transport delay, docs/architecture.md §5);
- the CiA 402 state machine (device side) driven by the controlword, EMCY on
  faults. Quick stop ramps torque to zero at once and ends in Switch on
  disabled after `quick_stop_cycles` SYNCs (quick stop option code 2).

Leaving NMT operational (or a communication reset) while Operation enabled or
Quick stop active disables the drive (torque off, Switch on disabled).

On each SYNC the set steps the plant once with the torques active since the
previous SYNC (zero for an axis not in Operation enabled), samples positions
(quantised to integer counts by the profile) and sends the TPDOs, then
activates the torques received since the previous SYNC. The plant therefore
advances one `dt` per SYNC: simulated time is SYNC count × dt.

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
import math
import struct
import threading
import time
from typing import Callable, Sequence

import can

from fivebar_rt.fieldbus.cia402 import CiA402State as S
from fivebar_rt.fieldbus.profile import AxisConfig, DriveProfile, load_eds

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F

# Device-side statusword per state (CiA 402 patterns, plus bit 4 voltage
# enabled, bit 9 remote, and bit 12 "drive follows the command value" in cst).
STATUSWORD = {
    S.NOT_READY_TO_SWITCH_ON: 0x0200,
    S.SWITCH_ON_DISABLED: 0x0240,
    S.READY_TO_SWITCH_ON: 0x0231,
    S.SWITCHED_ON: 0x0233,
    S.OPERATION_ENABLED: 0x1237,
    S.QUICK_STOP_ACTIVE: 0x0217,
    S.FAULT_REACTION_ACTIVE: 0x021F,
    S.FAULT: 0x0218,
}

# Controlword commands, decoded by the device (CiA 402, bits 7, 3, 2, 1, 0).
C_NONE, C_DISABLE_VOLTAGE, C_QUICK_STOP, C_SHUTDOWN, C_SWITCH_ON, C_ENABLE_OPERATION, C_FAULT_RESET = range(7)


def decode_command(cw: int, prev_cw: int) -> int:
    if cw & 0x80:
        return C_FAULT_RESET if not prev_cw & 0x80 else C_NONE
    if not cw & 0x02:
        return C_DISABLE_VOLTAGE       # 0 x x 0 x
    if not cw & 0x04:
        return C_QUICK_STOP            # 0 x 0 1 x
    if not cw & 0x01:
        return C_SHUTDOWN              # 0 x 1 1 0
    if not cw & 0x08:
        return C_SWITCH_ON             # 0 0 1 1 1 (also: disable operation)
    return C_ENABLE_OPERATION          # 0 1 1 1 1


# (state, command) -> new state; missing = no transition. Transition numbers of CiA 402.
TRANSITIONS = {
    (S.SWITCH_ON_DISABLED, C_SHUTDOWN): S.READY_TO_SWITCH_ON,          # 2
    (S.READY_TO_SWITCH_ON, C_SWITCH_ON): S.SWITCHED_ON,                # 3
    (S.READY_TO_SWITCH_ON, C_ENABLE_OPERATION): S.OPERATION_ENABLED,   # 3 + 4
    (S.READY_TO_SWITCH_ON, C_DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,   # 7
    (S.READY_TO_SWITCH_ON, C_QUICK_STOP): S.SWITCH_ON_DISABLED,        # 7
    (S.SWITCHED_ON, C_ENABLE_OPERATION): S.OPERATION_ENABLED,          # 4
    (S.SWITCHED_ON, C_SHUTDOWN): S.READY_TO_SWITCH_ON,                 # 6
    (S.SWITCHED_ON, C_DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,          # 10
    (S.SWITCHED_ON, C_QUICK_STOP): S.SWITCH_ON_DISABLED,               # 10
    (S.OPERATION_ENABLED, C_SWITCH_ON): S.SWITCHED_ON,                 # 5 (disable operation)
    (S.OPERATION_ENABLED, C_SHUTDOWN): S.READY_TO_SWITCH_ON,           # 8
    (S.OPERATION_ENABLED, C_DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,    # 9
    (S.OPERATION_ENABLED, C_QUICK_STOP): S.QUICK_STOP_ACTIVE,          # 11
    (S.QUICK_STOP_ACTIVE, C_DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,    # 12
    (S.FAULT, C_FAULT_RESET): S.SWITCH_ON_DISABLED,                    # 15
}

_STRUCT_CODES = {0x0001: "?", 0x0002: "b", 0x0003: "h", 0x0004: "i", 0x0005: "B", 0x0006: "H", 0x0007: "I"}

# EMCY codes (CiA 301 / CiA 402)
FAULT_REACTION_NS = 1_000_000     # Fault reaction active lasts 1 ms, then Fault

EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_OVERCURRENT = 0x2310

ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_LENGTH_HIGH = 0x06070012
ABORT_LENGTH_LOW = 0x06070013
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE = 0x06090030
ABORT_VALUE_HIGH = 0x06090031
ABORT_VALUE_LOW = 0x06090032
ABORT_GENERAL = 0x08000000


class SdoAbort(Exception):
    def __init__(self, code: int):
        super().__init__(f"0x{code:08X}")
        self.code = code


class _Pdo:
    """Compiled view of one PDO (communication + mapping parameters)."""

    __slots__ = ("comm", "mapping", "cob_id", "valid", "transmission_type", "struct", "keys", "last")

    def __init__(self, comm: int, mapping: int):
        self.comm, self.mapping = comm, mapping
        self.cob_id, self.valid, self.transmission_type = 0, False, 0
        self.struct, self.keys, self.last = None, (), None


def _int32(x: int) -> int:
    return ((x + 0x80000000) & 0xFFFFFFFF) - 0x80000000


class SimDrive:
    """One simulated CiA 402 slave (driven by its SimDriveSet)."""

    def __init__(self, owner: "SimDriveSet", node_id: int, profile: DriveProfile, eds_path, axis: AxisConfig):
        self.owner = owner
        self.node_id = node_id
        self.profile = profile
        self.axis = axis
        self.od = load_eds(eds_path, node_id)
        self.values: dict[tuple[int, int], object] = {}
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
        self.stats = collections.Counter()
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
        self.hb_next_ns = time.monotonic_ns()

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
            self.hb_next_ns = time.monotonic_ns()          # produce now, then every period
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
            self.fault_since_ns = time.monotonic_ns()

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
            for node, entry in self.consumers.items():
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

    # --- SDO server -----------------------------------------------------------------------
    def on_sdo(self, data) -> None:
        if self.nmt not in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            return
        if len(data) != 8:
            self.stats["sdo_bad_length"] += 1
            return
        self.stats["sdo_requests"] += 1
        ccs = data[0] >> 5
        index, sub = data[1] | data[2] << 8, data[3]
        try:
            if ccs == 1:
                self._sdo_initiate_download(data, index, sub)
            elif ccs == 0:
                self._sdo_download_segment(data)
            elif ccs == 2:
                self._sdo_initiate_upload(index, sub)
            elif ccs == 3:
                self._sdo_upload_segment(data)
            elif ccs == 4:
                self._sdo = None                            # client aborted
            else:
                raise SdoAbort(ABORT_COMMAND)               # block transfer and others
        except SdoAbort as exc:
            if self._sdo is not None:
                index, sub = self._sdo[1], self._sdo[2]
            self._sdo = None
            self._respond(bytes([0x80, index & 0xFF, index >> 8, sub]) + exc.code.to_bytes(4, "little"))
            self.stats["sdo_aborts"] += 1

    def _respond(self, data: bytes) -> None:
        self.owner._send(0x580 + self.node_id, data)

    def _sdo_initiate_download(self, data, index, sub) -> None:
        self._sdo = None
        e, s = data[0] & 0x02, data[0] & 0x01
        if e:
            size = 4 - ((data[0] >> 2) & 0x03) if s else len(self.variable(index, sub)) // 8 or 4
            self.write(index, sub, bytes(data[4:4 + size]))
            self._respond(bytes([0x60, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]))
        else:
            var = self.variable(index, sub)                 # abort early for a missing object
            if not var.writable:
                raise SdoAbort(ABORT_READ_ONLY)
            size = int.from_bytes(data[4:8], "little") if s else None
            self._sdo = ("down", index, sub, bytearray(), 0, size)
            self._respond(bytes([0x60, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]))

    def _sdo_download_segment(self, data) -> None:
        if self._sdo is None or self._sdo[0] != "down":
            raise SdoAbort(ABORT_COMMAND)
        kind, index, sub, buf, toggle, size = self._sdo
        t = data[0] & 0x10
        if t != toggle:
            raise SdoAbort(ABORT_TOGGLE)
        n = (data[0] >> 1) & 0x07
        buf.extend(data[1:8 - n])
        last = data[0] & 0x01
        if last:
            if size is not None and len(buf) != size:
                raise SdoAbort(ABORT_LENGTH)
            self.write(index, sub, bytes(buf))
            self._sdo = None
        else:
            self._sdo = (kind, index, sub, buf, toggle ^ 0x10, size)
        self._respond(bytes([0x20 | t, 0, 0, 0, 0, 0, 0, 0]))

    def _sdo_initiate_upload(self, index, sub) -> None:
        self._sdo = None
        payload = self.read(index, sub)
        if len(payload) <= 4:
            cmd = 0x43 | ((4 - len(payload)) << 2)
            self._respond(bytes([cmd, index & 0xFF, index >> 8, sub]) + payload.ljust(4, b"\x00"))
        else:
            self._sdo = ("up", index, sub, bytearray(payload), 0, len(payload))
            self._respond(bytes([0x41, index & 0xFF, index >> 8, sub]) + len(payload).to_bytes(4, "little"))

    def _sdo_upload_segment(self, data) -> None:
        if self._sdo is None or self._sdo[0] != "up":
            raise SdoAbort(ABORT_COMMAND)
        kind, index, sub, buf, toggle, size = self._sdo
        t = data[0] & 0x10
        if t != toggle:
            raise SdoAbort(ABORT_TOGGLE)
        chunk, rest = bytes(buf[:7]), buf[7:]
        last = 0 if rest else 1
        self._respond(bytes([t | ((7 - len(chunk)) << 1) | last]) + chunk.ljust(7, b"\x00"))
        self._sdo = None if last else (kind, index, sub, rest, toggle ^ 0x10, size)


class SimDriveSet:
    """The simulated drives of one robot on one bus, sharing one plant."""

    def __init__(self, bus: can.BusABC, profile: DriveProfile, eds_path, axes: Sequence[AxisConfig], plant, *,
                 boot: bool = True, quick_stop_cycles: int = 3, silent: Sequence[int] = ()):
        axes = tuple(axes)
        if len(axes) != 2:
            raise ValueError("the five-bar plant has two actuated axes (motor 2, motor 5)")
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
        self.syncs = 0
        self.frames_in = 0
        self.frames_out = 0
        self.tx_errors = 0
        if boot:
            for d in self._order:
                if not d.silent:
                    d.boot(reset_node=True)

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
        now = time.monotonic_ns()
        self._tick(now)
        n = 0
        recv = self.bus.recv
        while n < max_frames:
            msg = recv(0.0)
            if msg is None:
                break
            self._handle(msg, time.monotonic_ns())
            n += 1
        if n:
            self._tick(time.monotonic_ns())
        return n

    def serve_forever(self, stop: threading.Event) -> None:
        """Serve on the calling thread until `stop` is set (checked at least every 10 ms)."""
        recv = self.bus.recv
        wait_ns = 0
        while not stop.is_set():
            msg = recv(min(wait_ns, 10_000_000) / 1e9)
            now = time.monotonic_ns()
            if msg is not None:
                self._handle(msg, now)
                for _ in range(255):
                    msg = recv(0.0)
                    if msg is None:
                        break
                    self._handle(msg, time.monotonic_ns())
            wait_ns = self._tick(time.monotonic_ns())

    def start_thread(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve_forever, args=(self._stop,), name="simdrives", daemon=True)
        self._thread.start()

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

    def clear_fault(self, node_id: int) -> None:
        d = self.drives[node_id]
        self._actions.append(lambda: setattr(d, "fault_persistent", False))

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


class StandInPlant:
    """Two independent rigid axes with inertia (kg·m²), semi-implicit Euler.

    Same attributes and `step` as fivebar_rt.sim.plant's plant; used by tests,
    benchmarks and the `simdrive` fallback when no plant is provided.
    """

    def __init__(self, dt: float = 0.001, th2: float = math.radians(100), th5: float = math.radians(80),
                 j2: float = 11.7e-3, j5: float = 12.0e-3):
        self.dt = dt
        self.th2, self.th5 = th2, th5
        self.w2 = self.w5 = 0.0
        self.tau2 = self.tau5 = 0.0
        self.j2, self.j5 = j2, j5
        self.steps = 0

    def step(self, t2_nm: float, t5_nm: float) -> None:
        self.tau2, self.tau5 = t2_nm, t5_nm
        self.w2 += t2_nm / self.j2 * self.dt
        self.w5 += t5_nm / self.j5 * self.dt
        self.th2 += self.w2 * self.dt
        self.th5 += self.w5 * self.dt
        self.steps += 1
