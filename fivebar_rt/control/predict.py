"""The one-step state predictor of the laws' `delay_compensation` (docs/model.md).

The torque computed from the sample of SYNC k acts from SYNC k+1; until then the torque
already in flight (last cycle's command, as sent) acts. Where that torque takes the robot
is the state the new torque starts from: the laws control it instead of the measured one.
"""
from __future__ import annotations

import math

from ..model.dynamics import accelerations


def ahead(dt, state, ref, flight2, flight5, m11, m12, m22, h2, h5):
    """(th2, th5, w2, w5, th2_d, th5_d, w2_d, w5_d) one period after the sample.

    The robot: the measured angles and estimated speeds carried over `dt` at the constant
    acceleration the model gives the torques in flight (flight = the torque sent minus the
    law's own modelled extras, friction and estimates), M and h at the measured state.
    The reference: its second-order Taylor step (its jerk's dt³/6: 3e-5 rad, 8 µm at the tool, on
    the 2× lemniscate at 10 ms).
    """
    a2, a5 = accelerations(m11, m12, m22, h2, h5, flight2, flight5)
    half = 0.5 * dt
    w2, w5, rw2, rw5, ra2, ra5 = state.w2, state.w5, ref.w2, ref.w5, ref.a2, ref.a5
    return (state.th2 + dt * (w2 + half * a2), state.th5 + dt * (w5 + half * a5), w2 + dt * a2, w5 + dt * a5,
            ref.th2 + dt * (rw2 + half * ra2), ref.th5 + dt * (rw5 + half * ra5), rw2 + dt * ra2, rw5 + dt * ra5)


# The torque computed from the sample of SYNC k acts from SYNC k+1 to k+2: the reference acceleration
# it should carry is that interval's mean, the one at k + 1.5 (to first order in the jerk).
HOLD_MIDPOINT = 1.5


class HoldAcceleration:
    """The reference acceleration fed forward with the laws' `hold_feedforward`: a + 1.5·Δa, Δa the
    change since the last sample (the jerk times dt). At 10 ms on a 5 mm corner at 2.1× the instant's
    acceleration is the wrong one for most of the hold: 1.33 mm RMS instead of 0.53 (docs/model.md)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.last2 = self.last5 = math.nan   # NaN: no sample yet (a float, so a C double when compiled)

    def at(self, a2: float, a5: float) -> tuple[float, float]:
        last2, last5 = self.last2, self.last5
        self.last2, self.last5 = a2, a5
        if last2 != last2 or last5 != last5:
            return a2, a5
        k = HOLD_MIDPOINT
        return a2 + k * (a2 - last2), a5 + k * (a5 - last5)


class HoldModel:
    """M̂ and ĥ fed forward with the sliding laws' `hold_model`: their values at the middle of the period
    the torque acts, X + 1.5·ΔX from the last two samples, where the law says the step is valid. At 10 ms
    on a 2.1× lemniscate the pose and speeds change enough over those 15 ms that the sample's M and h
    left 0.85 mm RMS on the exact model (0.28 with the midpoint's; docs/model.md)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        # the last sample, five doubles (no tuple allocated a cycle); NaN: none yet
        self.l11 = self.l12 = self.l22 = self.lh2 = self.lh5 = math.nan

    def at(self, m11: float, m12: float, m22: float, h2: float, h5: float, valid: bool):
        """(m11, m12, m22, h2, h5) at the torque's midpoint, or as sampled when not `valid` (an approach:
        there the change is the clipped torque's own effect, and feeding it forward destabilised 8 ms)."""
        l11, l12, l22, lh2, lh5 = self.l11, self.l12, self.l22, self.lh2, self.lh5
        self.l11, self.l12, self.l22, self.lh2, self.lh5 = m11, m12, m22, h2, h5
        if l11 != l11 or not valid:
            return m11, m12, m22, h2, h5
        k = HOLD_MIDPOINT
        return (m11 + k * (m11 - l11), m12 + k * (m12 - l12), m22 + k * (m22 - l22),
                h2 + k * (h2 - lh2), h5 + k * (h5 - lh5))
