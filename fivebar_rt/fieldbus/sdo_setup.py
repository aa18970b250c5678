"""SDO set-up of one drive: the plan (pure data from the profile) and its
execution through an SDO client (canopen's `SdoClient`, blocking: set-up only).

Order, each write read back and compared:

1. the profile's `startup_sdo` list;
2. checks: motor rated torque 0x6076 against the profile, supported drive
   modes 0x6502 (bit mode-1), where the EDS has them;
3. RPDO, then TPDO, by the CiA 301 procedure: COB-ID bit 31 set (PDO off),
   transmission type (and TPDO event timer 0, inhibit time 0), mapping sub 0
   = 0, mapping entries, sub 0 = n, COB-ID bit 31 clear (PDO on);
4. every other PDO in the EDS switched off (bit 31), if `disable_unused`;
5. mode of operation 0x6060, then 0x6061 polled until it shows the mode;
6. max torque 0x6072 (per mille of rated);
7. producer heartbeat 0x1017 and consumer heartbeat 0x1016:01 = master node
   id << 16 | time, so the drive stops itself if the master goes silent.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from .codec import PDO_COB_NO_RTR_BIT, PDO_COB_VALID_BIT, RPDO_BASE, TPDO_BASE
from .errors import FieldbusError
from .profile import DriveProfile, od_variable

# Compare COB-IDs without bit 30 (RTR allowed/not): drives may force it.
COB_ID_MASK = 0xFFFFFFFF & ~PDO_COB_NO_RTR_BIT


@dataclass(frozen=True)
class Write:
    index: int
    subindex: int
    value: int
    what: str
    mask: int = 0xFFFFFFFF       # bits compared on read-back


@dataclass(frozen=True)
class Check:
    index: int
    subindex: int
    what: str
    expect: int | None = None    # exact value, or
    bit: int | None = None       # this bit must be set
    tolerance: int = 0


@dataclass(frozen=True)
class WaitFor:
    index: int
    subindex: int
    expect: int
    timeout_s: float
    what: str


@dataclass(frozen=True)
class DisablePdo:
    comm_index: int
    what: str


Step = Write | Check | WaitFor | DisablePdo


def plan(profile: DriveProfile, od, node_id: int, master_node_id: int) -> list[Step]:
    steps: list[Step] = []
    for s in profile.startup_sdo:
        steps.append(Write(s.index, s.subindex, s.value, s.name or "start-up SDO"))
    if profile.torque.check_rated_torque and od_variable(od, 0x6076, 0) is not None:
        steps.append(Check(0x6076, 0, "motor rated torque (mN·m)", expect=round(profile.torque.rated_nm * 1000),
                           tolerance=1))
    if od_variable(od, 0x6502, 0) is not None:
        steps.append(Check(0x6502, 0, f"supported drive modes (mode {profile.mode_of_operation})",
                           bit=profile.mode_of_operation - 1))
    used = []
    for kind, pdo, layout, comm, mapping, base in (
            ("RPDO", profile.pdo.rpdo, profile.rpdo_layout, 0x1400, 0x1600, RPDO_BASE),
            ("TPDO", profile.pdo.tpdo, profile.tpdo_layout, 0x1800, 0x1A00, TPDO_BASE)):
        n = pdo.number
        c, m = comm + n - 1, mapping + n - 1
        used.append(c)
        cob = base[n - 1] + node_id
        if kind == "TPDO":
            cob |= PDO_COB_NO_RTR_BIT
        name = f"{kind}{n}"
        steps.append(Write(c, 1, cob | PDO_COB_VALID_BIT, f"{name} COB-ID, PDO off", COB_ID_MASK))
        steps.append(Write(c, 2, pdo.transmission_type, f"{name} transmission type"))
        if kind == "TPDO":
            if od_variable(od, c, 3) is not None:
                steps.append(Write(c, 3, 0, f"{name} inhibit time"))
            if od_variable(od, c, 5) is not None:
                steps.append(Write(c, 5, 0, f"{name} event timer"))
        steps.append(Write(m, 0, 0, f"{name} mapping off"))
        for i, entry in enumerate(layout.mapping, 1):
            steps.append(Write(m, i, entry, f"{name} mapping entry {i} ({layout.entries[i - 1]})"))
        steps.append(Write(m, 0, len(layout.mapping), f"{name} number of mapped objects"))
        steps.append(Write(c, 1, cob, f"{name} COB-ID, PDO on", COB_ID_MASK))
    if profile.pdo.disable_unused:
        for comm, kind in ((0x1400, "RPDO"), (0x1800, "TPDO")):
            for k in range(512):
                idx = comm + k
                if idx in used or idx not in od:
                    continue
                steps.append(DisablePdo(idx, f"{kind}{k + 1} off (unused)"))
    steps.append(Write(0x6060, 0, profile.mode_of_operation, "modes of operation"))
    steps.append(WaitFor(0x6061, 0, profile.mode_of_operation, profile.mode_timeout_s, "modes of operation display"))
    steps.append(Write(0x6072, 0, profile.max_torque_units, "max torque (per mille of rated)"))
    hb = profile.heartbeat
    steps.append(Write(0x1017, 0, hb.drive_producer_ms, "producer heartbeat time (ms)"))
    steps.append(Write(0x1016, 1, (master_node_id << 16) | hb.drive_consumer_ms,
                       f"consumer heartbeat time: master node {master_node_id}, {hb.drive_consumer_ms} ms"))
    return steps


def _where(node_id: int, index: int, sub: int, what: str) -> str:
    return f"node {node_id}: 0x{index:04X}:{sub:02X} ({what})"


class SdoIo:
    """Typed SDO access through an SDO client with `upload`/`download` (canopen API)."""

    def __init__(self, client, od, node_id: int, timeout_text: str):
        self.client, self.od, self.node_id, self.timeout_text = client, od, node_id, timeout_text

    def var(self, index, sub, what):
        var = od_variable(self.od, index, sub)
        if var is None:
            raise FieldbusError(f"{_where(self.node_id, index, sub, what)}: not in the EDS",
                                node_id=self.node_id, index=index, subindex=sub)
        return var

    def _call(self, fn, index, sub, what, verb, *args):
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        try:
            return fn(index, sub, *args)
        except SdoAbortedError as exc:
            text = SdoAbortedError.CODES.get(exc.code, "unknown abort code")
            raise FieldbusError(f"{_where(self.node_id, index, sub, what)}: SDO {verb} refused, "
                                f"abort code 0x{exc.code:08X} ({text})",
                                node_id=self.node_id, index=index, subindex=sub, abort_code=exc.code) from None
        except SdoCommunicationError as exc:
            raise FieldbusError(f"{_where(self.node_id, index, sub, what)}: SDO {verb} failed: {exc} "
                                f"({self.timeout_text})", node_id=self.node_id, index=index, subindex=sub) from None

    def read(self, index, sub, what) -> int:
        var = self.var(index, sub, what)
        raw = self._call(self.client.upload, index, sub, what, "read")
        try:
            return var.decode_raw(raw)
        except Exception:
            raise FieldbusError(f"{_where(self.node_id, index, sub, what)}: read {bytes(raw).hex()} does not "
                                f"decode as the EDS's type", node_id=self.node_id, index=index, subindex=sub) from None

    def write(self, index, sub, value, what):
        var = self.var(index, sub, what)
        try:
            data = var.encode_raw(value)
        except Exception:
            raise FieldbusError(f"{_where(self.node_id, index, sub, what)}: value {value!r} does not fit the "
                                f"EDS's type", node_id=self.node_id, index=index, subindex=sub) from None
        self._call(self.client.download, index, sub, what, f"write of {_fmt(value)}", data)


def _fmt(v) -> str:
    return f"0x{v:X}" if isinstance(v, int) and v > 255 else str(v)


def execute(steps: list[Step], client, od, node_id: int, timeout_text: str = "no answer") -> int:
    """Run a plan on one drive; returns the number of SDO transfers made."""
    io = SdoIo(client, od, node_id, timeout_text)
    transfers = 0
    for step in steps:
        if isinstance(step, Write):
            io.write(step.index, step.subindex, step.value, step.what)
            back = io.read(step.index, step.subindex, step.what)
            transfers += 2
            if (back ^ step.value) & step.mask:
                raise FieldbusError(f"{_where(node_id, step.index, step.subindex, step.what)}: wrote "
                                    f"{_fmt(step.value)}, read back {_fmt(back)}",
                                    node_id=node_id, index=step.index, subindex=step.subindex)
        elif isinstance(step, Check):
            value = io.read(step.index, step.subindex, step.what)
            transfers += 1
            if step.expect is not None and abs(value - step.expect) > step.tolerance:
                raise FieldbusError(f"{_where(node_id, step.index, step.subindex, step.what)}: drive reports "
                                    f"{value}, the drive profile expects {step.expect}",
                                    node_id=node_id, index=step.index, subindex=step.subindex)
            if step.bit is not None and not value >> step.bit & 1:
                raise FieldbusError(f"{_where(node_id, step.index, step.subindex, step.what)}: 0x{value:08X} "
                                    f"lacks bit {step.bit}: the drive does not support this mode",
                                    node_id=node_id, index=step.index, subindex=step.subindex)
        elif isinstance(step, WaitFor):
            end = time.monotonic() + step.timeout_s
            while True:
                value = io.read(step.index, step.subindex, step.what)
                transfers += 1
                if value == step.expect:
                    break
                if time.monotonic() > end:
                    raise FieldbusError(f"{_where(node_id, step.index, step.subindex, step.what)}: shows {value}, "
                                        f"expected {step.expect} within {step.timeout_s:g} s",
                                        node_id=node_id, index=step.index, subindex=step.subindex)
                time.sleep(0.005)
        elif isinstance(step, DisablePdo):
            cob = io.read(step.comm_index, 1, step.what)
            transfers += 1
            if not cob & PDO_COB_VALID_BIT:
                io.write(step.comm_index, 1, cob | PDO_COB_VALID_BIT, step.what)
                back = io.read(step.comm_index, 1, step.what)
                transfers += 2
                if not back & PDO_COB_VALID_BIT:
                    raise FieldbusError(f"{_where(node_id, step.comm_index, 1, step.what)}: bit 31 still clear "
                                        f"after writing it", node_id=node_id, index=step.comm_index, subindex=1)
    return transfers
