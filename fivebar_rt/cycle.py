"""The computing half of one cycle: estimate → reference → control → torque limit.

Shared by the daemon's loop, the offline simulation and `replay --rerun`, so
all three compute the same torque from the same measured angles. Everything
per cycle is preallocated here; `compute` allocates nothing it can reuse, and
binds the reference's and the law's methods once (a bound-method lookup per call
is a tenth of a microsecond each, in a step of a few); the observers and the link
state, one type each, are C calls when compiled (cycle.pxd).

A NaN or infinite angle, reference value or torque is never clamped into a
torque: `compute` then sets `finite` False, and the daemon's guard turns it
into a fault (`safety.Guard.check_finite`) before anything reaches a drive.
"""
from __future__ import annotations

import math

from .control.base import ControlOutput, JointReference, JointState
from .control.estimator import VelocityObserver
from .model import FiveBar
from .model.kinematics import AssemblyTracker
from .trajectory import JointTrajectory, SampledTrajectory

SATURATED_2, SATURATED_5 = 1, 2


def _sum(r: JointReference) -> float:
    return r.th2 + r.th5 + r.w2 + r.w5 + r.a2 + r.a5 + r.x + r.y + r.payload2 + r.payload5


class ControlStep:
    def __init__(self, robot: FiveBar, controller, trajectory: JointTrajectory, dt: float,
                 velocity_bandwidth_hz: float, torque_limit_nm: float):
        self.robot, self.controller, self.trajectory = robot, controller, trajectory
        self.torque_limit_nm = torque_limit_nm
        self.observer2 = VelocityObserver(dt, velocity_bandwidth_hz)
        self.observer5 = VelocityObserver(dt, velocity_bandwidth_hz)
        self.assembly = AssemblyTracker(robot.geometry, robot.assembly)
        self.state, self.ref, self.out = JointState(), JointReference(), ControlOutput()
        self.dt = dt
        # a law with `reference_preview` also reads the plan one and two periods on (two more lookups a cycle)
        self._preview = controller.reference_ahead if getattr(controller, "reference_preview", False) else None
        self.next_ref, self.after_ref = JointReference(), JointReference()
        # a law with `observer_hold_mean`: the observers carry the reference's mean acceleration over the
        # period since the last sample, the one the torque held over it was computed for (at 10 ms on a 2.1×
        # lemniscate the sample's leaves the speed 16 mrad/s behind where the acceleration turns)
        self._hold_mean = getattr(controller, "observer_hold_mean", False)
        self.last_a2 = self.last_a5 = math.nan   # the last sample's reference acceleration (NaN: none yet)
        self.nonfinite_reference = self.ref   # the reference a not-finite cycle read a NaN or ±inf in
        self.x = self.y = 0.0
        self.saturated = 0
        self.finite = True     # False: this cycle's inputs or torque held a NaN or ±inf (no torque to send)
        self._law, self._applied = controller.update, controller.torque_applied

    @property
    def trajectory(self) -> JointTrajectory:
        return self._trajectory

    @trajectory.setter
    def trajectory(self, trajectory: JointTrajectory) -> None:
        """The daemon switches from the approach to the path by assigning it (filters keep their state)."""
        self._trajectory, self._reference = trajectory, trajectory.reference
        # the tabulated kind, the loop's, is read by a C call when compiled (`_reference_at`)
        self._table = trajectory if type(trajectory) is SampledTrajectory else None

    def reset(self, trajectory: JointTrajectory | None = None) -> None:
        """Start over (a new run, or a new trajectory segment) with fresh filters."""
        if trajectory is not None:
            self.trajectory = trajectory
        self.controller.reset()
        self.observer2.reset()
        self.observer5.reset()
        self.assembly.reset()
        self.last_a2 = self.last_a5 = math.nan

    def compute(self, t: float, th2: float, th5: float) -> ControlOutput:
        """Torques for measured motor angles at time t (s since the trajectory started)."""
        ref = self._reference_at(t, self.ref)
        # x·0 is 0 for every finite x and NaN for NaN and ±inf: one product tests every input. A NaN
        # would pass the filters and the law unnoticed (every comparison with it is False) and stay
        # in their state, so neither sees it.
        if (th2 + th5 + ref.th2 + ref.th5 + ref.w2 + ref.w5 + ref.a2 + ref.a5 + ref.x + ref.y
                + ref.payload2 + ref.payload5) * 0.0 != 0.0:
            return self._not_finite(math.nan, math.nan)
        if self._preview is not None:   # the plan ahead is read too: a NaN there stops this cycle
            dt = self.dt
            one, two = self._reference_at(t + dt, self.next_ref), self._reference_at(t + 2.0 * dt, self.after_ref)
            if (one.th2 + one.th5 + one.w2 + one.w5 + one.a2 + one.a5 + one.x + one.y + one.payload2 + one.payload5
                    + two.th2 + two.th5 + two.w2 + two.w5 + two.a2 + two.a5 + two.x + two.y + two.payload2
                    + two.payload5) * 0.0 != 0.0:
                return self._not_finite(math.nan, math.nan, one if _sum(one) * 0.0 != 0.0 else two)
            self._preview(one, two)
        state = self.state
        state.th2, state.th5 = th2, th5
        a2, a5 = ref.a2, ref.a5
        if self._hold_mean:
            last2, last5 = self.last_a2, self.last_a5
            self.last_a2, self.last_a5 = a2, a5
            if last2 == last2:   # not NaN: a sample before this one
                a2, a5 = 0.5 * (a2 + last2), 0.5 * (a5 + last5)
        state.w2 = self.observer2.update(th2, a2)
        state.w5 = self.observer5.update(th5, a5)
        links = state.links = self.assembly.update(th2, th5)
        self.x, self.y = links.px, links.py
        out = self._law(state, ref, self.out)
        limit, saturated = self.torque_limit_nm, 0
        tau2, tau5 = out.tau2, out.tau5
        if not -limit <= tau2 <= limit:          # also NaN (every comparison False): tested here, off the fast path
            if tau2 * 0.0 != 0.0:
                return self._not_finite(tau2, tau5)
            out.tau2 = tau2 = limit if tau2 > 0 else -limit
            saturated = SATURATED_2
        if not -limit <= tau5 <= limit:
            if tau5 * 0.0 != 0.0:
                return self._not_finite(tau2, tau5)
            out.tau5 = tau5 = limit if tau5 > 0 else -limit
            saturated |= SATURATED_5
        self.saturated = saturated
        self.finite = True
        self._applied(tau2, tau5)
        return out

    def _reference_at(self, t: float, out: JointReference) -> JointReference:
        table = self._table
        return table.reference(t, out) if table is not None else self._reference(t, out)

    def _not_finite(self, tau2: float, tau5: float, reference: JointReference | None = None):
        """No clamp turns a NaN or ±inf into a torque: `out` carries the law's values as they are
        (NaN when the law was not run), nothing is reported as applied to the law. `reference`: the
        plan read ahead that held the NaN, for the guard to name (otherwise this cycle's sample's)."""
        self.nonfinite_reference = self.ref if reference is None else reference
        out = self.out
        out.tau2, out.tau5 = tau2, tau5
        self.saturated = 0
        self.finite = False
        return out
