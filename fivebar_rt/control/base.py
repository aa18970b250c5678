"""The controller protocol: state + reference in, torques + diagnostics out.

Controllers never see the bus or the trajectory: they get the measured motor
angles, the estimated speeds and the joint reference of this cycle, and fill
a preallocated `ControlOutput`. `NaN` marks a diagnostic a law does not have.
"""
from __future__ import annotations

import math
from typing import Protocol

NAN = math.nan


def _rate_range(value) -> bool:
    return len(value) == 2 and all(100.0 <= v <= 4000.0 for v in value) and value[0] <= value[1]


# Each law's `stable_rate_hz`: the loop rates its gains were shown to track at (benchmarks/bench_rates.py);
# the daemon refuses a loop.rate_hz outside it. The default, the whole loop range, claims nothing.
RATES = (100.0, 4000.0)
RATE_RANGE = _rate_range
RATE_TEXT = "[min, max] loop rates the gains were shown to hold, 100 ≤ min ≤ max ≤ 4000 Hz"


class JointState:
    """Measured motor angles (rad), estimated speeds (rad/s) and the link state
    (passive links, end-effector) the estimate step derived from the angles."""
    __slots__ = ("th2", "th5", "w2", "w5", "links")

    def __init__(self, th2=0.0, th5=0.0, w2=0.0, w5=0.0, links=None):
        self.th2, self.th5, self.w2, self.w5, self.links = th2, th5, w2, w5, links


class JointReference:
    """Desired motor angles, their first two time derivatives, and the task point they reach.

    payload2, payload5: the motor torques per kg of a point mass at the end-effector on this
    reference motion, Jᵀ·p̈_d (N·m/kg; the adaptive payload term's regressor). A function of the
    reference alone, so a repeating path tabulates it with the rest; 0 = no payload feedforward.
    """
    __slots__ = ("th2", "th5", "w2", "w5", "a2", "a5", "x", "y", "payload2", "payload5")

    def __init__(self, th2=0.0, th5=0.0, w2=0.0, w5=0.0, a2=0.0, a5=0.0, x=NAN, y=NAN, payload2=0.0, payload5=0.0):
        self.th2, self.th5, self.w2, self.w5, self.a2, self.a5 = th2, th5, w2, w5, a2, a5
        self.x, self.y, self.payload2, self.payload5 = x, y, payload2, payload5


class ControlOutput:
    """Commanded torques (N·m) and the law's diagnostics.

    tau_hat*: model-based (equivalent) part; switch*: the robust/switching part;
    s*, sdot*: sliding variable and its filtered rate.
    """
    __slots__ = ("tau2", "tau5", "tau_hat2", "tau_hat5", "switch2", "switch5", "s2", "s5", "sdot2", "sdot5")

    def __init__(self):
        self.tau2 = self.tau5 = 0.0
        self.tau_hat2 = self.tau_hat5 = self.switch2 = self.switch5 = NAN
        self.s2 = self.s5 = self.sdot2 = self.sdot5 = NAN


class Controller(Protocol):
    name: str

    def reset(self) -> None:
        """Forget internal state (filters) before a new run."""

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        """Compute this cycle's torques into `out` and return it."""

    def torque_applied(self, tau2: float, tau5: float) -> None:
        """The torques actually sent this cycle, after the limits (laws with memory use them)."""
