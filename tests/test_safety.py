"""The guard's checks, one at a time, at their thresholds."""
import math

import pytest

from fivebar_rt.fieldbus import CiA402State, Feedback
from fivebar_rt.model import FiveBar
from fivebar_rt.safety import Fault, FaultClass, Guard, SafetyConfig

ROBOT = FiveBar.table1()
TH2, TH5 = math.radians(100), math.radians(80)


def healthy_feedback():
    fb = Feedback((1, 2))
    for axis in fb.axes:
        axis.state, axis.fresh = CiA402State.OPERATION_ENABLED, True
    return fb


def check(guard, th2=TH2, th5=TH5, ref_offset=0.0, tau=(0.1, 0.2), slow=0, feedback=None):
    links = ROBOT.link_state(th2, th5)
    return guard.check((feedback or healthy_feedback()).axes, th2, th5, links, links.px + ref_offset, links.py,
                       tau[0], tau[1], slow)


def test_a_healthy_cycle_passes():
    assert check(Guard(SafetyConfig())) is None


def test_slow_cycle_streak_at_the_limit_is_a_timing_fault():
    guard = Guard(SafetyConfig(overrun_streak=5))
    assert check(guard, slow=4) is None
    assert check(guard, slow=5) is Fault.OVERRUN_STREAK
    assert guard.detail == "5 consecutive slow cycles"


def test_following_error_limit_depends_on_the_phase():
    guard = Guard(SafetyConfig(following_error_m=0.005, approach_following_error_m=0.02))
    assert check(guard, ref_offset=0.015) is None            # approaching: 20 mm allowed
    guard.set_tracking(True)
    assert check(guard, ref_offset=0.0049) is None
    assert check(guard, ref_offset=0.0051) is Fault.FOLLOWING_ERROR
    assert guard.detail.startswith("5.10 mm")


def test_joint_limits_and_encoder_jump():
    guard = Guard(SafetyConfig(th2_limits_deg=(40.0, 110.0), encoder_jump_rad=0.05))
    assert check(guard) is None
    assert check(guard, th2=TH2 + 0.04) is None               # 0.04 rad in one cycle: plausible
    assert check(guard, th2=TH2 + 0.04 + 0.051) is Fault.ENCODER_JUMP
    fresh = Guard(SafetyConfig(th2_limits_deg=(40.0, 101.0)))
    assert check(fresh, th2=math.radians(101.5)) is Fault.JOINT_LIMIT


def test_singularity_margin_and_bad_torque():
    guard = Guard(SafetyConfig(singularity_margin=0.95))      # the reference posture has 0.887
    assert check(guard) is Fault.SINGULARITY
    assert check(Guard(SafetyConfig()), tau=(math.nan, 0.0)) is Fault.BAD_TORQUE


def check_nonfinite(guard, th2=TH2, th5=TH5, x_ref=None, tau=(0.1, 0.2)):
    links = ROBOT.link_state(TH2, TH5)
    return guard.check(healthy_feedback().axes, th2, th5, links, links.px if x_ref is None else x_ref, links.py,
                       tau[0], tau[1], 0)


@pytest.mark.parametrize("kwargs, fault, detail", [
    ({"th2": math.nan}, Fault.BAD_FEEDBACK, "th2 = nan, th5 = "),
    ({"th5": -math.inf}, Fault.BAD_FEEDBACK, "th5 = -inf rad"),
    ({"x_ref": math.nan}, Fault.BAD_REFERENCE, "reference x = nan"),
    ({"tau": (0.1, math.inf)}, Fault.BAD_TORQUE, "T2 = 0.1, T5 = inf"),
    ({"th2": math.nan, "tau": (math.nan, 0.0)}, Fault.BAD_FEEDBACK, "th2 = nan"),   # the cause, not its effect
])
def test_nan_or_inf_is_named_before_any_limit_compares_it(kwargs, fault, detail):
    """Before: a NaN angle was a JOINT_LIMIT, a NaN reference passed every check (NaN > limit is False)."""
    guard = Guard(SafetyConfig())
    assert check_nonfinite(guard, **kwargs) is fault
    assert detail in guard.detail
    assert fault.fault_class is (FaultClass.TRAJECTORY if fault is Fault.BAD_REFERENCE else FaultClass.MOTION)


def test_check_finite_names_every_bad_reference_value():
    from fivebar_rt.control.base import JointReference
    from fivebar_rt.safety import REFERENCE_FIELDS
    assert REFERENCE_FIELDS == JointReference.__slots__       # every value a control step reads
    guard = Guard(SafetyConfig())
    ref = JointReference(TH2, TH5, 0.0, 0.0, 0.0, 0.0, 0.15, 0.37, 0.0, 0.0)
    ref.a5, ref.payload2 = math.nan, math.inf
    assert guard.check_finite(TH2, TH5, ref, math.nan, math.nan) is Fault.BAD_REFERENCE
    assert guard.detail == "reference a5 = nan, payload2 = inf"
    ref.a5 = ref.payload2 = 0.0
    assert guard.check_finite(TH2, TH5, ref, math.nan, 0.3) is Fault.BAD_TORQUE
    assert guard.detail == "T2 = nan, T5 = 0.3"
    assert guard.check_finite(math.inf, TH5, ref, 0.1, 0.1) is Fault.BAD_FEEDBACK


@pytest.mark.parametrize("spoil, fault", [
    (lambda a: setattr(a, "state", CiA402State.FAULT), Fault.DRIVE_FAULT),
    (lambda a: setattr(a, "emcy_code", 0x2310), Fault.EMCY),
    (lambda a: setattr(a, "booted_unexpectedly", True), Fault.DRIVE_REBOOTED),
    (lambda a: setattr(a, "heartbeat_lost", True), Fault.HEARTBEAT_LOST),
    (lambda a: setattr(a, "stale_cycles", 3), Fault.TPDO_MISSING),
])
def test_drive_and_bus_faults_name_the_node(spoil, fault):
    fb = healthy_feedback()
    spoil(fb.axes[1])
    guard = Guard(SafetyConfig(tpdo_missing_cycles=3))
    assert guard.check_drives(fb.axes) is fault
    assert guard.detail.startswith("node 2")
