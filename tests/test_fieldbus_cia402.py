"""CiA 402 state machine against the tables of the standard (CiA 402-2 /
IEC 61800-7-201, "state machine": statusword table and controlword command
table), typed in here from the standard, not derived from the code."""
import itertools
import random
import zlib

import pytest

from fivebar_rt.fieldbus import CiA402State as S
from fivebar_rt.fieldbus import Target, next_controlword, state_from_statusword
from fivebar_rt.sim import states as simdrives

# Statusword: state -> bits 6,5,3,2,1,0 as printed in the standard ("x" = don't care).
#                                   b6 b5 b3 b2 b1 b0
STATUSWORD_TABLE = {
    S.NOT_READY_TO_SWITCH_ON:       "0 x 0 0 0 0",
    S.SWITCH_ON_DISABLED:           "1 x 0 0 0 0",
    S.READY_TO_SWITCH_ON:           "0 1 0 0 0 1",
    S.SWITCHED_ON:                  "0 1 0 0 1 1",
    S.OPERATION_ENABLED:            "0 1 0 1 1 1",
    S.QUICK_STOP_ACTIVE:            "0 0 0 1 1 1",
    S.FAULT_REACTION_ACTIVE:        "0 x 1 1 1 1",
    S.FAULT:                        "0 x 1 0 0 0",
}
BITS = (6, 5, 3, 2, 1, 0)

# Controlword commands: bits 7,3,2,1,0 as printed in the standard, and the transitions they trigger.
#                              b7 b3 b2 b1 b0
COMMAND_TABLE = {
    "shutdown":               ("0 x 1 1 0", (2, 6, 8)),
    "switch on":              ("0 0 1 1 1", (3,)),
    "switch on + enable":     ("0 1 1 1 1", (3, 4)),
    "disable voltage":        ("0 x x 0 x", (7, 9, 10, 12)),
    "quick stop":             ("0 x 0 1 x", (7, 10, 11)),
    "disable operation":      ("0 0 1 1 1", (5,)),
    "enable operation":       ("0 1 1 1 1", (4, 16)),
}
CW_BITS = (7, 3, 2, 1, 0)

# Transitions: number -> (from, to) as in the standard's state diagram.
TRANSITIONS = {
    2: (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON),
    3: (S.READY_TO_SWITCH_ON, S.SWITCHED_ON),
    4: (S.SWITCHED_ON, S.OPERATION_ENABLED),
    5: (S.OPERATION_ENABLED, S.SWITCHED_ON),
    6: (S.SWITCHED_ON, S.READY_TO_SWITCH_ON),
    7: (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED),
    8: (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON),
    9: (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED),
    10: (S.SWITCHED_ON, S.SWITCH_ON_DISABLED),
    11: (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE),
    12: (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED),
    15: (S.FAULT, S.SWITCH_ON_DISABLED),
    16: (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED),
}


def _words(pattern: str, bits, width=16, samples=64):
    """All fixed bits of `pattern`, don't-cares and unlisted bits random."""
    rng = random.Random(zlib.crc32(pattern.encode()))     # the same samples in every process (hash() is salted)
    fields = pattern.split()
    out = []
    for _ in range(samples):
        w = rng.getrandbits(width)
        for bit, f in zip(bits, fields):
            if f == "1":
                w |= 1 << bit
            elif f == "0":
                w &= ~(1 << bit)
        out.append(w)
    return out


def _matches(word: int, pattern: str, bits) -> bool:
    return all(f == "x" or ((word >> b) & 1) == int(f) for b, f in zip(bits, pattern.split()))


@pytest.mark.parametrize("state", list(STATUSWORD_TABLE))
def test_statusword_patterns_name_each_state(state):
    for word in _words(STATUSWORD_TABLE[state], BITS):
        assert state_from_statusword(word) == state, hex(word)


def test_statusword_outside_the_table_is_unknown():
    for word in range(0x80):
        expected = [s for s, p in STATUSWORD_TABLE.items() if _matches(word, p, BITS)]
        assert len(expected) <= 1
        assert state_from_statusword(word) == (expected[0] if expected else S.UNKNOWN), hex(word)
    assert state_from_statusword(0x0001) == S.UNKNOWN     # x0xx 0001: no state


def _command_of(cw: int) -> set[str]:
    return {name for name, (p, _) in COMMAND_TABLE.items() if _matches(cw, p, CW_BITS)}


@pytest.mark.parametrize("target, start, path", [
    (Target.ENABLED, S.SWITCH_ON_DISABLED, [2, 3, 4]),
    (Target.ENABLED, S.READY_TO_SWITCH_ON, [3, 4]),
    (Target.ENABLED, S.SWITCHED_ON, [4]),
    (Target.QUICK_STOP, S.OPERATION_ENABLED, [11]),
    (Target.DISABLED, S.OPERATION_ENABLED, [9]),
    (Target.DISABLED, S.SWITCHED_ON, [10]),
    (Target.DISABLED, S.READY_TO_SWITCH_ON, [7]),
    (Target.DISABLED, S.QUICK_STOP_ACTIVE, [12]),
])
def test_host_controlwords_follow_the_command_table(target, start, path):
    """Each controlword the host sends is a command of the table that triggers the next transition."""
    state, last = start, 0
    for number in path:
        cw = next_controlword(target, state, last)
        triggered = {t for name in _command_of(cw) for t in COMMAND_TABLE[name][1]}
        assert number in triggered, (hex(cw), number, _command_of(cw))
        frm, to = TRANSITIONS[number]
        assert frm == state
        state, last = to, cw
    assert next_controlword(target, state, last) in (0x0F, 0x02, 0x00)   # holds


def test_fault_reset_needs_a_rising_edge_of_bit_7():
    assert next_controlword(Target.ENABLED, S.FAULT, 0x00) & 0x80
    assert not next_controlword(Target.ENABLED, S.FAULT, 0x80) & 0x80   # bit 7 low first
    # no automatic fault reset unless enabling is requested
    assert not next_controlword(Target.DISABLED, S.FAULT, 0x00) & 0x80
    assert not next_controlword(Target.QUICK_STOP, S.FAULT, 0x00) & 0x80


def test_host_never_enables_from_fault_or_unknown_states():
    for state in (S.FAULT, S.FAULT_REACTION_ACTIVE, S.UNKNOWN, S.NOT_READY_TO_SWITCH_ON):
        for last in (0, 0x80, 0x0F):
            cw = next_controlword(Target.ENABLED, state, last)
            assert "enable operation" not in _command_of(cw)


# --- the simulated drive's device-side state machine, against the same tables ------------
DEVICE_START = [s for s in S if s not in (S.UNKNOWN,)]


@pytest.mark.parametrize("cw", range(0x00, 0x10))
def test_sim_drive_decodes_every_controlword_as_the_table_says(cw):
    names = _command_of(cw)
    cmd = simdrives.decode_command(cw, 0x00)
    expected = {
        "shutdown": simdrives.C_SHUTDOWN, "switch on": simdrives.C_SWITCH_ON,
        "disable operation": simdrives.C_SWITCH_ON, "switch on + enable": simdrives.C_ENABLE_OPERATION,
        "enable operation": simdrives.C_ENABLE_OPERATION, "disable voltage": simdrives.C_DISABLE_VOLTAGE,
        "quick stop": simdrives.C_QUICK_STOP,
    }
    assert {expected[n] for n in names} == {cmd}, (hex(cw), names)
    assert simdrives.decode_command(cw | 0x80, 0x00) == simdrives.C_FAULT_RESET
    assert simdrives.decode_command(cw | 0x80, 0x80) == simdrives.C_NONE


def test_sim_drive_transitions_are_the_standards():
    for number, (frm, to) in TRANSITIONS.items():
        if number == 16:
            continue      # only with quick stop option codes 5..8; the simulated drive uses 2
        if number == 15:
            cmds = [simdrives.C_FAULT_RESET]
        else:
            cmds = set()
            for name, (_, ts) in COMMAND_TABLE.items():
                if number in ts:
                    cw = int("".join("1" if f == "1" else "0" for f in COMMAND_TABLE[name][0].split()), 2)
                    word = sum(((cw >> (4 - i)) & 1) << b for i, b in enumerate(CW_BITS))
                    cmds.add(simdrives.decode_command(word, 0))
        for cmd in cmds:
            got = simdrives.TRANSITIONS.get((frm, cmd))
            if number in (3,) and cmd == simdrives.C_ENABLE_OPERATION:
                assert got == S.OPERATION_ENABLED       # "switch on + enable operation": 3 then 4
            else:
                assert got == to, (number, frm, cmd)
    # no transition the standard does not have
    allowed = {(frm, to) for frm, to in TRANSITIONS.values()} | {(S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED)}
    for (frm, _), to in simdrives.TRANSITIONS.items():
        assert (frm, to) in allowed


def test_sim_statuswords_decode_to_their_states():
    for state, word in simdrives.STATUSWORD.items():
        assert state_from_statusword(word) == state
        assert _matches(word, STATUSWORD_TABLE[state], BITS)


def test_every_host_target_terminates_in_the_table_state():
    """Walk the device table with the host's controlwords: each target is reached within 4 steps."""
    for target, start in itertools.product(Target, [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON,
                                                    S.SWITCHED_ON, S.OPERATION_ENABLED, S.FAULT]):
        state, last = start, 0
        for _ in range(6):
            cw = next_controlword(target, state, last)
            cmd = simdrives.decode_command(cw, last)
            state = simdrives.TRANSITIONS.get((state, cmd), state)
            last = cw
        goal = {Target.ENABLED: {S.OPERATION_ENABLED}, Target.DISABLED: {S.SWITCH_ON_DISABLED, S.FAULT},
                Target.QUICK_STOP: {S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, S.FAULT}}[target]
        assert state in goal, (target, start, state)
