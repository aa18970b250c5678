"""Random frames thrown at the running master: no exception, and every frame
lands in exactly one documented counter (Feedback docstring)."""
import itertools
import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fivebar_rt.config import REPO_ROOT
from fivebar_rt.fieldbus import AxisConfig, CiA402State, Master, load_profile, open_bus

PROFILE = load_profile(REPO_ROOT / "drivers/delta_asda/profile.yaml")
AXES = (AxisConfig(1, 1, math.radians(100)), AxisConfig(2, 1, math.radians(80)))
BUCKETS = ("tpdo", "emcy_frames", "heartbeat_frames", "nmt_frames", "malformed", "unknown")
_ch = itertools.count()

# COB-IDs the master knows, and neighbours, so random frames often hit the interesting cases.
INTERESTING = [0x000, 0x080, 0x081, 0x082, 0x181, 0x182, 0x201, 0x281, 0x581, 0x601, 0x701, 0x702, 0x77F, 0x7FF]

@st.composite
def frames(draw):
    ext = draw(st.integers(0, 9)) == 0                       # 10 % 29-bit identifiers
    cob = draw(st.integers(0, 0x1FFFFFFF)) if ext else draw(st.one_of(st.sampled_from(INTERESTING),
                                                                     st.integers(0, 0x7FF)))
    rtr = draw(st.integers(0, 9)) == 0
    data = b"" if rtr else draw(st.binary(min_size=0, max_size=8))
    return dict(arbitration_id=cob, is_extended_id=ext, data=data, dlc=len(data) if not rtr else draw(st.integers(0, 8)),
                is_remote_frame=rtr, is_error_frame=draw(st.integers(0, 19)) == 0,
                is_fd=not rtr and draw(st.integers(0, 19)) == 0)


@pytest.fixture(scope="module")
def setup():
    channel = f"fuzz{next(_ch)}"
    mbus = open_bus({"interface": "virtual", "channel": channel})
    tx = open_bus({"interface": "virtual", "channel": channel})
    master = Master(mbus, PROFILE, AXES, 0.001)
    master.start()                           # running: boot-ups count as unexpected, heartbeats are watched
    master.enable()
    yield master, tx
    master.shutdown(timeout_s=0.01)
    mbus.shutdown()
    tx.shutdown()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batch=st.lists(frames(), min_size=1, max_size=40))
def test_random_frames_only_move_documented_counters(setup, batch):
    master, tx = setup
    fb = master.feedback
    before = fb.counters()
    sent = 0
    for f in batch:
        try:
            tx.send(can.Message(check=False, **f))
            sent += 1
        except can.CanError:
            pass
    master.send_sync()                      # drains what arrived before the SYNC
    master.collect(0)                       # and whatever is left, without waiting
    master.command(0.1, -0.1)
    after = fb.counters()
    assert after["rx_frames"] - before["rx_frames"] == sent
    assert sum(after[b] - before[b] for b in BUCKETS) == sent
    for k in after:
        assert after[k] >= before[k]
    for a in fb.axes:
        assert isinstance(a.state, CiA402State)
        assert math.isfinite(a.angle_rad) and math.isfinite(a.torque_actual_nm)
        assert -2**31 <= a.counts < 2**31
    assert len(fb.emcy) <= fb.emcy.maxlen
    assert fb.booted_unexpectedly <= {1, 2} and fb.heartbeat_lost <= {1, 2}


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cob=st.integers(0, 0x7FF).filter(lambda c: c not in (0x000, 0x081, 0x082, 0x181, 0x182, 0x701, 0x702)),
       data=st.binary(max_size=8))
def test_unknown_cob_ids_only_count_unknown(setup, cob, data):
    master, tx = setup
    fb = master.feedback
    snapshot = [(a.angle_rad, a.statusword, a.counts, a.emcy_count, a.nmt_state) for a in fb.axes]
    before = fb.counters()
    tx.send(can.Message(arbitration_id=cob, is_extended_id=False, data=data))
    master.collect(0)
    after = fb.counters()
    assert after["unknown"] - before["unknown"] == 1
    assert {k: after[k] - before[k] for k in after if after[k] != before[k]} == {"rx_frames": 1, "unknown": 1}
    assert snapshot == [(a.angle_rad, a.statusword, a.counts, a.emcy_count, a.nmt_state) for a in fb.axes]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from([(0x181, 8), (0x081, 8), (0x701, 1), (0x000, 2)]), data=st.binary(max_size=8))
def test_known_cob_ids_with_the_wrong_length_only_count_malformed(setup, which, data):
    cob, size = which
    if len(data) == size:
        data = data + b"\x00" if size < 8 else data[:-1]
    master, tx = setup
    fb = master.feedback
    snapshot = [(a.angle_rad, a.statusword, a.emcy_count, a.nmt_state) for a in fb.axes]
    before = fb.counters()
    tx.send(can.Message(arbitration_id=cob, is_extended_id=False, data=data))
    master.collect(0)
    after = fb.counters()
    assert {k: after[k] - before[k] for k in after if after[k] != before[k]} == {"rx_frames": 1, "malformed": 1}
    assert snapshot == [(a.angle_rad, a.statusword, a.emcy_count, a.nmt_state) for a in fb.axes]


def test_decoders_are_total_over_valid_lengths():
    """Every statusword decodes to a CiA 402 state; every 8-byte EMCY decodes."""
    from fivebar_rt.fieldbus import state_from_statusword
    from fivebar_rt.fieldbus.codec import decode_emcy

    assert {state_from_statusword(sw) for sw in range(0x10000)} == set(CiA402State)
    assert decode_emcy(bytes(range(8))) == (0x0100, 0x02, bytes(range(3, 8)))
