"""CiA 402 (IEC 61800-7-201) power drive system state machine, host side.

Two tables from the standard drive everything here:

- the statusword patterns (bits 6, 5, 3, 2, 1, 0 under a mask) that name the
  drive's state, and
- the controlword commands (bits 7, 3, 2, 1, 0) that request a transition.

The host never waits on the bus: `next_controlword(target, state, last_cw)`
is a pure function the master calls once per cycle with the state it last
saw, so each `command()` call moves the drive one step towards the target
(docs/architecture.md §5, what to avoid: setters that busy-wait on the bus).
"""
from __future__ import annotations

import enum


class CiA402State(enum.IntEnum):
    UNKNOWN = 0                  # statusword matches no pattern (or none received yet)
    NOT_READY_TO_SWITCH_ON = 1
    SWITCH_ON_DISABLED = 2
    READY_TO_SWITCH_ON = 3
    SWITCHED_ON = 4
    OPERATION_ENABLED = 5
    QUICK_STOP_ACTIVE = 6
    FAULT_REACTION_ACTIVE = 7
    FAULT = 8

    @property
    def label(self) -> str:
        return self.name.replace("_", " ").capitalize()


S = CiA402State

#: No torque: what the daemon's stop sequence waits for (hardware.Power.DISABLED).
STOPPED_STATES = frozenset({S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.NOT_READY_TO_SWITCH_ON, S.FAULT})

#: Statusword mask/value per state (CiA 402, statusword bits 0-3, 5, 6).
STATUSWORD_PATTERNS: tuple[tuple[int, int, CiA402State], ...] = (
    (0x004F, 0x0000, S.NOT_READY_TO_SWITCH_ON),   # xxxx xxxx x0xx 0000
    (0x004F, 0x0040, S.SWITCH_ON_DISABLED),       # xxxx xxxx x1xx 0000
    (0x006F, 0x0021, S.READY_TO_SWITCH_ON),       # xxxx xxxx x01x 0001
    (0x006F, 0x0023, S.SWITCHED_ON),              # xxxx xxxx x01x 0011
    (0x006F, 0x0027, S.OPERATION_ENABLED),        # xxxx xxxx x01x 0111
    (0x006F, 0x0007, S.QUICK_STOP_ACTIVE),        # xxxx xxxx x00x 0111
    (0x004F, 0x000F, S.FAULT_REACTION_ACTIVE),    # xxxx xxxx x0xx 1111
    (0x004F, 0x0008, S.FAULT),                    # xxxx xxxx x0xx 1000
)


def _build_lut() -> tuple[CiA402State, ...]:
    lut = []
    for low in range(0x80):           # every combination of bits 0-6
        found = S.UNKNOWN
        for mask, value, state in STATUSWORD_PATTERNS:
            if low & mask == value:
                found = state
                break
        lut.append(found)
    return tuple(lut)


_LUT = _build_lut()


def state_from_statusword(statusword: int) -> CiA402State:
    return _LUT[statusword & 0x6F]


# Controlword commands (CiA 402, bits 7, 3, 2, 1, 0; other bits zero here).
CW_DISABLE_VOLTAGE = 0x0000     # 0 x x 0 x   transitions 7, 9, 10, 12
CW_QUICK_STOP = 0x0002          # 0 x 0 1 x   transitions 7, 10, 11
CW_SHUTDOWN = 0x0006            # 0 x 1 1 0   transitions 2, 6, 8
CW_SWITCH_ON = 0x0007           # 0 0 1 1 1   transition 3
CW_DISABLE_OPERATION = 0x0007   # 0 0 1 1 1   transition 5
CW_ENABLE_OPERATION = 0x000F    # 0 1 1 1 1   transitions 4, 16
CW_FAULT_RESET = 0x0080         # rising edge of bit 7: transition 15


class Target(enum.IntEnum):
    """What the host asks for; `next_controlword` walks towards it."""

    DISABLED = 0      # Switch on disabled (no torque, power stage off)
    ENABLED = 1       # Operation enabled (torque follows the RPDO)
    QUICK_STOP = 2    # Quick stop active, then Switch on disabled


# One step towards each target from each state (fault handled separately).
_STEP = {
    Target.ENABLED: {
        S.UNKNOWN: CW_DISABLE_VOLTAGE,
        S.NOT_READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,   # wait for transition 1 (automatic)
        S.SWITCH_ON_DISABLED: CW_SHUTDOWN,              # 2
        S.READY_TO_SWITCH_ON: CW_SWITCH_ON,             # 3
        S.SWITCHED_ON: CW_ENABLE_OPERATION,             # 4
        S.OPERATION_ENABLED: CW_ENABLE_OPERATION,       # hold
        S.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,        # 12, then up again from 2
        S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,    # wait for transition 14 (automatic)
    },
    Target.QUICK_STOP: {
        S.UNKNOWN: CW_QUICK_STOP,
        S.NOT_READY_TO_SWITCH_ON: CW_QUICK_STOP,
        S.SWITCH_ON_DISABLED: CW_QUICK_STOP,            # hold (quick stop keeps it here)
        S.READY_TO_SWITCH_ON: CW_QUICK_STOP,            # 7
        S.SWITCHED_ON: CW_QUICK_STOP,                   # 10
        S.OPERATION_ENABLED: CW_QUICK_STOP,             # 11
        S.QUICK_STOP_ACTIVE: CW_QUICK_STOP,             # hold; drive ends in 12 by itself
        S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
    },
    Target.DISABLED: {
        S.UNKNOWN: CW_DISABLE_VOLTAGE,
        S.NOT_READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,
        S.SWITCH_ON_DISABLED: CW_DISABLE_VOLTAGE,
        S.READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,       # 7
        S.SWITCHED_ON: CW_DISABLE_VOLTAGE,              # 10
        S.OPERATION_ENABLED: CW_DISABLE_VOLTAGE,        # 9
        S.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,        # 12
        S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
    },
}

# Flattened for the hot path: index = target * 16 + state.
_table = [CW_DISABLE_VOLTAGE] * 48
for _t, _row in _STEP.items():
    for _s, _cw in _row.items():
        _table[_t * 16 + _s] = _cw
_TABLE = tuple(_table)


def next_controlword(target: int, state: int, last_cw: int) -> int:
    """The controlword that moves a drive in `state` one step towards `target`.

    In Fault, only `Target.ENABLED` resets the fault, and it needs a rising
    edge of bit 7: if the last controlword had bit 7 set, send it low first.
    """
    if state == S.FAULT:
        if target == Target.ENABLED and not last_cw & CW_FAULT_RESET:
            return CW_FAULT_RESET
        return CW_DISABLE_VOLTAGE
    return _TABLE[target * 16 + state]


def reached(target: int, state: int) -> bool:
    """Whether a drive in `state` has reached `target` (quick stop: stopped or done)."""
    if target == Target.ENABLED:
        return state == S.OPERATION_ENABLED
    if target == Target.QUICK_STOP:
        return state in (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED)
    return state in (S.SWITCH_ON_DISABLED, S.NOT_READY_TO_SWITCH_ON, S.FAULT)
