"""A simulated drive's states as the device sees them: NMT (CiA 301) and the CiA 402 state machine.

The master's side (what a statusword means, which controlword leads where)
is fivebar_rt.fieldbus.cia402; this is what a drive does with the words.
"""
from __future__ import annotations

from fivebar_rt.fieldbus.cia402 import CiA402State as S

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
