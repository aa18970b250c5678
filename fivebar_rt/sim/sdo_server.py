"""The simulated drive's SDO server (CiA 301): expedited and segmented upload and download.

Abort codes: 0x06020000 no object, 0x06090011 no sub-index, 0x06010002
read-only, 0x06010001 write-only, 0x06070010/12/13 wrong length,
0x06090031/32 above/below the EDS HighLimit/LowLimit, 0x06090030 invalid
value, 0x06010000 PDO mapping changed while sub-index 0 ≠ 0 (or sub 0
changed while the PDO is valid), 0x06020000/0x06040041/0x06040042/
0x06040043 bad mapping on enabling it, 0x05030000 toggle bit, 0x05040001
unknown or unsupported command (block transfers). Which values a write may
take is the drive's object dictionary's (`SimDrive.read`/`write`); this
module is the protocol around them.
"""
from __future__ import annotations

import collections
from typing import TYPE_CHECKING, Any

from fivebar_rt.sim.states import NMT_OPERATIONAL, NMT_PRE_OPERATIONAL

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


class SdoServer:
    """Mixin of SimDrive: the SDO protocol on top of its `read`/`write`/`variable`, answering through
    its owner's bus. Uses the drive's `nmt`, `stats`, `node_id`, `owner` and `_sdo` (transfer state)."""

    # the drive's, declared for the type checker
    nmt: int
    node_id: int
    owner: Any
    stats: collections.Counter[str]
    _sdo: tuple | None

    if TYPE_CHECKING:
        def variable(self, index: int, sub: int) -> Any: ...
        def read(self, index: int, sub: int) -> bytes: ...
        def write(self, index: int, sub: int, data: bytes) -> None: ...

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
