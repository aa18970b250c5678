"""Frame layouts: PDO encode/decode with precompiled `struct.Struct`, EMCY,
heartbeat, NMT, and the CiA 402 statusword decode.

A PDO layout is an ordered list of object names from `OBJECTS` (CiA 402 and
CiA 301 objects with the index, sub-index and type the standards give them).
Which objects a drive carries in which PDO is data, in the drive profile; the
byte layout and the mapping entries (index << 16 | sub-index << 8 | bits)
follow from it here, once, at start-up. CANopen is little-endian.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

# name -> (index, sub-index, struct code). Sizes follow from the struct code.
OBJECTS: dict[str, tuple[int, int, str]] = {
    "error_code": (0x603F, 0, "H"),                 # UNSIGNED16
    "controlword": (0x6040, 0, "H"),                # UNSIGNED16
    "statusword": (0x6041, 0, "H"),                 # UNSIGNED16
    "modes_of_operation": (0x6060, 0, "b"),         # INTEGER8
    "modes_of_operation_display": (0x6061, 0, "b"), # INTEGER8
    "position_actual": (0x6064, 0, "i"),            # INTEGER32, drive position units
    "velocity_actual": (0x606C, 0, "i"),            # INTEGER32, drive velocity units
    "target_torque": (0x6071, 0, "h"),              # INTEGER16, per mille of rated torque
    "max_torque": (0x6072, 0, "H"),                 # UNSIGNED16, per mille of rated torque
    "torque_actual": (0x6077, 0, "h"),              # INTEGER16, per mille of rated torque
}

#: CANopen data type codes (CiA 301 table 44) of the struct codes above.
DATA_TYPES = {"b": 0x0002, "h": 0x0003, "i": 0x0004, "B": 0x0005, "H": 0x0006, "I": 0x0007}

# CiA 301 predefined connection set: function codes (COB-ID = code + node id).
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)   # TPDO1..4
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)   # RPDO1..4
SDO_TX_BASE = 0x580                        # server -> client
SDO_RX_BASE = 0x600                        # client -> server
# SDO command specifiers (CiA 301 byte 0): an expedited download of 4 bytes, and the server's confirmation.
SDO_DOWNLOAD_EXPEDITED_4 = 0x23            # ccs 1, expedited, size indicated, 0 bytes unused
SDO_DOWNLOAD_RESPONSE = 0x60               # scs 3
HEARTBEAT_BASE = 0x700

# NMT command specifiers (CiA 301 7.2.8.3.1) and heartbeat states.
NMT_START = 0x01
NMT_STOP = 0x02
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F
HB_STATES = frozenset((HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL))

#: EMCY payload: error code, error register (0x1001), 5 manufacturer bytes.
EMCY_STRUCT = struct.Struct("<HB5s")

PDO_COB_VALID_BIT = 0x80000000   # bit 31 set = PDO does not exist / disabled
PDO_COB_NO_RTR_BIT = 0x40000000  # bit 30 set = no RTR allowed on this PDO


def mapping_entry(name: str) -> int:
    """The 32-bit PDO mapping entry for an object: index << 16 | sub << 8 | bits."""
    index, sub, code = OBJECTS[name]
    return (index << 16) | (sub << 8) | (struct.calcsize("<" + code) * 8)


@dataclass(frozen=True)
class PdoLayout:
    """An ordered set of mapped objects and the `struct.Struct` that packs them."""

    entries: tuple[str, ...]
    struct: struct.Struct
    size: int                        # bytes, = the frame's DLC
    mapping: tuple[int, ...]         # mapping entries, in order

    @classmethod
    def of(cls, entries) -> PdoLayout:
        entries = tuple(entries)
        unknown = [e for e in entries if e not in OBJECTS]
        if unknown:
            raise ValueError(f"unknown PDO object(s) {unknown}; known: {', '.join(sorted(OBJECTS))}")
        if len(set(entries)) != len(entries):
            raise ValueError(f"an object is mapped twice in {list(entries)}")
        fmt = "<" + "".join(OBJECTS[e][2] for e in entries)
        s = struct.Struct(fmt)
        if s.size > 8:
            raise ValueError(f"{list(entries)} need {s.size} bytes; a CAN frame holds 8")
        return cls(entries, s, s.size, tuple(mapping_entry(e) for e in entries))

    def position(self, name: str) -> int:
        """Where `name` sits in the unpacked tuple, or -1 if not mapped."""
        return self.entries.index(name) if name in self.entries else -1

    @property
    def bits(self) -> int:
        return self.size * 8


def decode_emcy(data) -> tuple[int, int, bytes]:
    """(error code, error register, manufacturer bytes) of an 8-byte EMCY payload."""
    return EMCY_STRUCT.unpack(bytes(data))


# CiA 301 emergency error codes (table 21): the codes a drive commonly sends, then the classes
# by their high byte/nibble. Drive-specific codes (0xFFxx, and the low bytes of a class) are the
# manufacturer's: the drive manual explains them.
_EMCY_CODES = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
}
_EMCY_CLASSES = {0x2: "current", 0x3: "voltage", 0x4: "temperature", 0x5: "device hardware",
                 0x6: "device software", 0x7: "additional modules", 0x8: "monitoring", 0x9: "external error"}


def emcy_text(code: int) -> str:
    """What a CiA 301 emergency error code means, as far as the standard says."""
    if code in _EMCY_CODES:
        return _EMCY_CODES[code]
    if code >> 8 == 0xF0:
        return "additional functions"
    if code >> 8 == 0xFF:
        return "device specific"
    kind = _EMCY_CLASSES.get(code >> 12)
    return f"{kind} error" if kind else "unknown error class"
