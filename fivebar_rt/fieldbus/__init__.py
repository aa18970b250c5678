"""CANopen master for CiA 402 torque drives: NMT, SDO set-up, SYNC, PDO codec.

Modules, one job each:
    bus.py        open a python-can bus from config; --bus overrides
    profile.py    drive profile YAML -> frozen dataclasses; unit conversions
    codec.py      PDO layouts (precompiled struct), EMCY, NMT constants
    cia402.py     CiA 402 state machine (statusword patterns, controlword steps)
    sdo_setup.py  the SDO set-up plan of one drive and its execution
    master.py     the master: set-up through canopen, cyclic through raw frames
    budget.py     bus budget of one cycle (python -m fivebar_rt.fieldbus.budget)
    errors.py     FieldbusError
"""
from .bus import check_bus_config, open_bus, override_bus, parse_bus_override
from .cia402 import CiA402State, Target, next_controlword, state_from_statusword
from .codec import OBJECTS, PdoLayout, emcy_text
from .errors import FieldbusError
from .master import AxisFeedback, EmcyEvent, Feedback, Master
from .profile import AxisConfig, DriveProfile, load_profile

__all__ = [
    "AxisConfig", "AxisFeedback", "Budget", "CiA402State", "DriveProfile", "EmcyEvent", "Feedback",
    "FieldbusError", "Master", "OBJECTS", "PdoLayout", "Target", "check_bus_config", "cycle_budget", "emcy_text",
    "frame_bits", "load_profile", "next_controlword", "open_bus", "override_bus", "parse_bus_override",
    "profile_budget",
    "state_from_statusword",
]

_BUDGET = ("Budget", "cycle_budget", "frame_bits", "profile_budget")


def __getattr__(name):
    # budget is imported lazily so `python -m fivebar_rt.fieldbus.budget` runs without a double import
    if name in _BUDGET:
        from . import budget

        return getattr(budget, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
