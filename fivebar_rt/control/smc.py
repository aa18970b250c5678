"""Sliding mode (paper eq. 5–6) and the fuzzy sliding mode built on it.

s = ė + λe;  T̂ = H⁻¹(q̈_d − λė − F) = M(q̈_d − λė) + h;  T = T̂ + switching term.
SMC's switching term is −k·tanh(s/Φ); FSMC's is k_f·T_f(s/S, ṡ/Ṡ) from the
paper's fuzzy system. ṡ comes from a first-order low-pass of the difference
of s: a raw difference of quantised encoder data is mostly noise.

Beyond the paper, each optional with 0 = the paper's laws exactly (docs/model.md):
an adaptive tool-payload mass and adaptive Coulomb friction (Slotine–Li
gradients on s) added to T̂, an approach surface s = ė + v·tanh(λe/v) that
closes a large error at speed v, and a disturbance observer that adds the
low-passed torque nothing else explains. A boundary-layer term alone leaves an
error in proportion to what the model does not know, and its gain cannot grow
without limit-cycling at 5 ms. Issue 12 added the adaptive base parameters
(control/adapt.py: the model itself learned, every mass property), the one-step
predictor and the hold feed-forward (control/predict.py), the approach fit that gives the
estimate its start, a switching term scaled by how much heavier the estimated robot is, a
braking curve on the approach surface, and the Coulomb friction's mean over the torque's period.
"""
from __future__ import annotations

import math
import math as libm  # the cycle's tanh, sqrt, exp and log1p: C's own when compiled (smc.pxd)
from dataclasses import dataclass

from ..config import Range, checked, required
from ..model import FiveBar
from ..model.kinematics import link_state
from .adapt import ApproachFit, BaseParameterEstimate
from .base import RATE_RANGE, RATE_TEXT, RATES, ControlOutput, JointReference, JointState
from .fuzzy import paper_fuzzy
from .predict import HoldAcceleration, HoldModel, ahead

FRICTION_SMOOTHING_RADPS = 0.05   # the Coulomb estimate changes sign over this speed
# Periods above this scale the normalised Ṡ by (dt/knee)²: with c = 2 the rate input limit-cycled at 10 ms
# (torque variation 25× that of 1 ms), with c ≥ 8 there not (docs/fuzzy.md).
SDOT_KNEE_S = 0.005
# After an approach fit the gradient and the Coulomb estimate wait this long (of the cycles they could learn in):
# the approach's transient is still in the residual's filters and off the reference the regressor is taken at, and
# learning on it took a fitted 0.56 kg mass at P (0.59 true) to 2.5 kg within 0.2 s (docs/model.md)
FIT_HOLDOFF_S = 0.1
# (approach_refit_s) the approach has stalled while its joint error does not fall below this fraction of its lowest
STALL_FRACTION = 0.9
CLIP_TOL_NM = 1e-4   # a torque the limit cut by more than this (the drives' unit is 1.27e-3 N·m) was clipped


# Gain ranges (docs/config.md): wide enough for any tuning of this robot, narrow enough that a typo
# of a few orders of magnitude is refused. The daemon also holds k_nm / kf_nm to the torque limit and
# the filter cut-offs below its Nyquist rate (daemon_config.check_daemon_config).
_SLOPE = Range(0.0, 500.0, "1/s", low_open=True)
_GAIN_NM = Range(0.0, 100.0, "N·m", low_open=True)
_CUTOFF = Range(0.0, 1000.0, "Hz", low_open=True)
_CUTOFF0 = Range(0.0, 1000.0, "Hz")
_ADAPT = Range(0.0, 1e4)
_PAYLOAD = Range(0.0, 10.0, "kg", low_open=True)
_APPROACH = Range(0.0, 20.0, "rad/s")
_NORM = Range(0.0, 100.0, "N·m/kg")


@dataclass(frozen=True, kw_only=True)
class SlidingGains:
    """What both sliding laws share: the surface, the ṡ filter and the options beyond the paper (0 = off)."""
    lambda_per_s: float = required(_SLOPE, "a positive sliding-surface slope")
    sdot_filter_hz: float = checked(50.0, _CUTOFF, "a positive cut-off frequency")
    disturbance_observer_hz: float = checked(0.0, _CUTOFF0, "a cut-off frequency (0 = off)")
    payload_adaptation: float = checked(0.0, _ADAPT, "an adaptation gain (0 = off)")
    payload_max_kg: float = checked(2.0, _PAYLOAD, "a positive bound on the payload estimate")
    # Y₀ of the normalised payload gradient γ·sᵀY/(1 + |Y|²/Y₀²) (0 = the plain gradient γ·sᵀY)
    payload_norm_nm_per_kg: float = checked(0.0, _NORM, "a regressor scale (0 = off)")
    payload_on_path: bool = False     # true: the payload learns only on the path, as the friction estimate
    # adaptive base parameters (control/adapt.py): every mass property, the payload's included
    model_adaptation_per_s: float = checked(0.0, Range(0.0, 200.0, "1/s"), "a learning rate (0 = off)")
    model_floor_nm: float = checked(0.1, _GAIN_NM, "a positive torque floor of the normalisation")
    model_learn_error_rad: float = checked(0.03, Range(0.0, 1.0, "rad", low_open=True),
                                           "a positive joint error below which the estimate learns")
    # > 0: the estimate learns on the torque the model misses, from s's own dynamics M·ṡ = switch − Δ with
    # ṡ and the switching torque low-passed alike at this cut-off, instead of on slope·s alone (0)
    model_residual_hz: float = checked(0.0, _CUTOFF0, "a cut-off frequency (0 = off)")
    # > 0: the estimate steps along the covariance of a least-squares fit of β over this much of the path,
    # not the fixed σ² (control/adapt.py), so what the path excites together is told apart (0 = off)
    model_metric_window_s: float = checked(0.0, Range(0.0, 100.0, "s"), "a window in seconds (0 = off)")
    # true: away from the path the estimate is fitted by least squares to the torque sent and the motion it
    # gave (control/adapt.py ApproachFit), and takes the fit as the law comes within model_learn_error_rad
    approach_fit: bool = False
    # > 0 (with approach_fit): away from the path, once the joint error has not fallen by a tenth for this long with no
    # clipped torque acting, the estimate takes the fit so far (which goes on). A tool the model lacks can hold the
    # robot off its path, where the fit would otherwise never be taken (0 = at an approach's end only)
    approach_refit_s: float = checked(0.0, Range(0.0, 10.0, "s"), "a time in seconds (0 = off)")
    # true (with approach_fit): an approach's end keeps the fit's rows, so each later approach takes the fit of all
    # the run's approaches. A heavy tool at 10 ms starting at rest falls off its path and back several times, each
    # excursion too short to fit alone (false: each approach fits its own rows)
    approach_fit_carry: bool = False
    # true (with approach_fit): a run's start counts as an approach's end, and the gradient waits as after one (its
    # filters start from 0; a start at rest on a moving reference is on the path with s far off the surface)
    start_wait: bool = False
    # true: the switching torque is the law's times how much heavier M̂ is than the model's robot in every
    # direction (at least 1), so the s-loop keeps the model's bandwidth with a tool instead of falling as K/M̂
    mass_scaled_switching: bool = False
    approach_speed_radps: float = checked(0.0, _APPROACH, "a speed (0 = the paper's surface)")
    # > 0 (with an approach speed): far off, the approach surface's speed is at most √(2a|e|), the speed the
    # motors can brake from at this deceleration, so a heavy tool is not carried past the surface by a
    # clipped braking torque (0 = the approach speed alone)
    approach_decel_radps2: float = checked(0.0, Range(0.0, 1e4, "rad/s²"), "a deceleration (0 = off)")
    friction_adaptation: float = checked(0.0, _ADAPT, "an adaptation gain (0 = off)")
    delay_compensation: bool = False      # control the state one period on (control/predict.py)
    hold_feedforward: bool = False        # feed forward the reference's mean acceleration over the torque's period
    hold_model: bool = False              # and M̂, ĥ at that period's middle, near the path (control/predict.py)
    # true: the Coulomb friction fed forward is its mean over that period, the speed moving from where it is as
    # the torque starts acting with the held acceleration (a reversal within the period is then half in it)
    hold_friction: bool = False
    # delay_compensation's reference one period on and hold_feedforward's mean acceleration read from the
    # planned trajectory (the control step passes it: `reference_ahead`) instead of extrapolated from the sample
    reference_preview: bool = False
    # true (with hold_model and reference_preview): M̂ and ĥ held are the model's at the plan's mean pose and speed over
    # the period the torque acts (desired compensation) instead of extrapolated from the last two samples
    planned_model: bool = False
    # true: the speed observer carries the reference's mean acceleration over the period just past (what the
    # torque held over it was computed for) instead of the sample's (control step; docs/model.md)
    observer_hold_mean: bool = False
    stable_rate_hz: tuple[float, float] = checked(RATES, RATE_RANGE, RATE_TEXT)

    def inert(self, law: str) -> list[str]:
        """One line per option switched on that these gains leave without effect. Accepted, not refused: a what-if
        may switch off what others build on (`--set model_adaptation_per_s=0`); check-config and the daemon's start
        report them, so that a switch that does nothing is not mistaken for one that does."""
        found = []
        if not self.model_adaptation_per_s:
            found += [f"{law}.{key}: has no effect without {law}.model_adaptation_per_s > 0 (the estimate it acts on)"
                      for key in ("approach_fit", "start_wait", "approach_refit_s", "approach_fit_carry",
                                  "mass_scaled_switching", "model_residual_hz", "model_metric_window_s")
                      if getattr(self, key)]
        elif not self.approach_fit:
            found += [f"{law}.{key}: has no effect without {law}.approach_fit"
                      for key in ("start_wait", "approach_refit_s", "approach_fit_carry") if getattr(self, key)]
        if self.approach_decel_radps2 and not self.approach_speed_radps:
            found.append(f"{law}.approach_decel_radps2: has no effect without {law}.approach_speed_radps > 0 "
                         "(the approach surface it brakes)")
        if self.reference_preview and not (self.delay_compensation or self.hold_feedforward
                                           or (self.planned_model and self.hold_model)):
            found.append(f"{law}.reference_preview: has no effect without {law}.delay_compensation, "
                         f"{law}.hold_feedforward or {law}.planned_model (what reads the plan ahead)")
        if self.planned_model and not (self.hold_model and self.reference_preview):
            found.append(f"{law}.planned_model: has no effect without {law}.hold_model and {law}.reference_preview "
                         "(the held model it replaces, the plan it reads)")
        return found


@dataclass(frozen=True, kw_only=True)
class SMCGains(SlidingGains):
    k_nm: float = required(_GAIN_NM, "a positive switching gain")
    phi_radps: float = required(Range(0.0, 100.0, "rad/s", low_open=True), "a positive boundary-layer width")


@dataclass(frozen=True, kw_only=True)
class FSMCGains(SlidingGains):
    kf_nm: float = required(_GAIN_NM, "a positive fuzzy output gain")
    s_range_radps: float = required(Range(0.0, 100.0, "rad/s", low_open=True), "a positive normalisation range of s")
    sdot_range_radps2: float = required(Range(0.0, 1e6, "rad/s²", low_open=True),
                                        "a positive normalisation range of ṡ")
    # > 0: Ṡ per axis and pose = this × k_f/M_ii(q), the rate the full fuzzy output gives s (0: Ṡ fixed)
    sdot_rate_scale: float = checked(0.0, Range(0.0, 100.0), "a scale of the reaching rate k_f/M (0 = off)")


def _mean_tanh(start: float, end: float, eps: float) -> float:
    """The mean of tanh(w/eps) as w runs linearly from start to end: eps·Δ ln cosh(w/eps) / Δw."""
    span = end - start
    if -1e-3 * eps < span < 1e-3 * eps:   # (the difference would cancel; the midpoint is within span²)
        return libm.tanh(0.5 * (start + end) / eps)
    a, b = abs(start / eps), abs(end / eps)
    # ln cosh x = |x| + ln(1 + e^(−2|x|)) − ln 2, which does not overflow
    return eps * (b + libm.log1p(libm.exp(-2.0 * b)) - a - libm.log1p(libm.exp(-2.0 * a))) / span


def _low_pass_alpha(cutoff_hz: float, dt: float) -> float:
    """The gain of a discrete first-order low-pass at this cut-off and period."""
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class _SlidingBase:
    band: float     # the boundary layer's half-width in s (rad/s): each law sets its own

    def slope_nm_per_radps(self) -> float:
        """The switching torque per unit of s near s = 0 (N·m per rad/s)."""
        raise NotImplementedError

    def __init__(self, robot: FiveBar, gains: SlidingGains, dt: float):
        self.robot, self.gains, self.dt = robot, gains, dt
        self.mass_and_bias = robot.mass_and_bias_at
        self.friction = robot.friction   # the model's identified motor friction, fed forward in T̂ (None: none)
        self.lam, self.speed = gains.lambda_per_s, gains.approach_speed_radps
        # Discrete first-order low-passes with the configured cut-offs (the observers' capped at a
        # twentieth of the sample rate: at 10 ms the residual's 10 Hz diverged, docs/model.md).
        self.sdot_alpha = _low_pass_alpha(gains.sdot_filter_hz, dt)
        self.dob_alpha = _low_pass_alpha(min(gains.disturbance_observer_hz, 0.05 / dt), dt)
        self.gamma, self.payload_max = gains.payload_adaptation, gains.payload_max_kg
        self.gamma_f = gains.friction_adaptation
        self.payload_step, self.friction_step = self.gamma * dt, self.gamma_f * dt
        norm = gains.payload_norm_nm_per_kg
        self.payload_inv_norm2 = 1.0 / (norm * norm) if norm else 0.0
        self.payload_on_path = gains.payload_on_path
        self.estimate = (BaseParameterEstimate(robot, gains.model_adaptation_per_s, gains.model_floor_nm,
                                               gains.payload_max_kg, dt, self.slope_nm_per_radps(),
                                               gains.model_metric_window_s)
                         if gains.model_adaptation_per_s else None)
        self.adaptive = bool(self.gamma or self.gamma_f or self.estimate)
        estimate = self.estimate
        # (mass_scaled_switching) the estimate whose M̂ scales the switching torque; None: not scaled
        self.mass_estimate = estimate if gains.mass_scaled_switching else None
        self.fit_holdoff = int(round(FIT_HOLDOFF_S / dt))
        self.fit = (ApproachFit(estimate, dt, gains.approach_fit_carry)
                    if gains.approach_fit and estimate is not None else None)
        self.start_wait = gains.start_wait and self.fit is not None
        refit = gains.approach_refit_s and self.fit is not None
        self.stall_cycles = max(1, round(gains.approach_refit_s / dt)) if refit else 0   # (a time below dt is not off)
        self.predict = gains.delay_compensation
        self.hold = HoldAcceleration() if gains.hold_feedforward else None
        self.hold_model = HoldModel() if gains.hold_model else None
        self.hold_friction = gains.hold_friction
        self.reference_preview = gains.reference_preview
        self.planned_model = gains.planned_model and self.hold_model is not None and gains.reference_preview
        self.observer_hold_mean = gains.observer_hold_mean
        self.planned: tuple[JointReference, JointReference] | None = None
        self.error_band = self.speed / self.lam if self.speed else math.inf
        self.approach_gain = self.lam / self.speed if self.speed else 0.0
        self.brake_2a = 2.0 * gains.approach_decel_radps2
        self.learn_band = gains.model_learn_error_rad
        self.residual_alpha = (_low_pass_alpha(min(gains.model_residual_hz, 0.05 / dt), dt)
                               if self.estimate is not None else 0.0)
        self.inv_slope = 1.0 / self.slope_nm_per_radps()
        self.reset()

    def reset(self) -> None:
        self.prev_s2 = self.prev_s5 = math.nan   # NaN: no sample yet (floats: C doubles when compiled)
        self.sdot2 = self.sdot5 = 0.0
        self.prev_w2 = self.prev_w5 = math.nan
        self.disturbance2 = self.disturbance5 = 0.0
        self.payload = self.coulomb2 = self.coulomb5 = 0.0
        self.commanded2 = self.commanded5 = 0.0
        self.acting2 = self.acting5 = 0.0   # the torques that acted over the period up to this sample
        self.near_path = False   # (approach_fit) the last sample's joint errors were within the learning band
        self.lowest_error, self.lowest_at = math.inf, 0   # (approach_refit_s) the approach's, and the fit's k then
        self.holdoff = self.fit_holdoff if self.start_wait else 0
        self.applied = [0.0, 0.0, 0.0, 0.0]   # torques of the last two cycles: (T2, T5)[k-1], (T2, T5)[k-2]
        self.clipped = 0   # cycles until no clipped torque is acting any more
        self.flight2 = self.flight5 = self.extra2 = self.extra5 = 0.0   # the predictor's (delay_compensation)
        self.m11 = self.m12 = self.m22 = 0.0   # this cycle's M̂ (the normalised ṡ, mass_scaled_switching)
        self.switch2 = self.switch5 = 0.0   # the switching torques in flight (as the limit left them)
        self.residual_sdot2 = self.residual_sdot5 = self.switch_lp2 = self.switch_lp5 = 0.0   # model_residual_hz's
        if self.estimate is not None:
            self.estimate.reset()
        if self.fit is not None:
            self.fit.reset()
        if self.hold is not None:
            self.hold.reset()
        if self.hold_model is not None:
            self.hold_model.reset()

    def torque_applied(self, tau2: float, tau5: float) -> None:
        """The torques this cycle actually sent (after limits); they act one period later."""
        self.acting2, self.acting5 = self.flight2, self.flight5
        self.flight2, self.flight5 = tau2, tau5
        if self.dob_alpha:   # only the disturbance observer reads them
            a = self.applied
            a[2], a[3], a[0], a[1] = a[0], a[1], tau2, tau5
        d2, d5 = tau2 - self.commanded2, tau5 - self.commanded5
        self.switch2 += d2   # the switching torque that acts is what the limit left of it
        self.switch5 += d5
        tol = CLIP_TOL_NM   # (a local: compiled, the comparisons are of doubles)
        if d2 > tol or d2 < -tol or d5 > tol or d5 < -tol:   # abs() is a call
            self.clipped = 2
        elif self.clipped:
            self.clipped -= 1

    def reference_ahead(self, next_ref: JointReference, after_ref: JointReference) -> None:
        """The planned reference one and two periods after this cycle's sample (with `reference_preview`;
        a cycle without it, e.g. `update` called on its own, extrapolates as with the option off)."""
        self.planned = (next_ref, after_ref)

    def _refit_if_stalled(self, fit: ApproachFit, e2: float, e5: float) -> None:
        """Take the approach fit so far if the joint error has not fallen for `approach_refit_s` (a clipped torque
        restarts the wait: the limit, not the model, then holds the robot off)."""
        error = max(abs(e2), abs(e5))
        if fit.k == 1 or error < STALL_FRACTION * self.lowest_error:
            self.lowest_error, self.lowest_at = error, fit.k
        elif self.clipped:
            self.lowest_at = fit.k
        elif fit.k - self.lowest_at >= self.stall_cycles:
            self.lowest_at = fit.k
            coulomb = fit.take()
            if coulomb is not None:
                if self.gamma_f:
                    self.coulomb2, self.coulomb5 = coulomb
                if self.hold_model is not None:   # its last sample is the old model's
                    self.hold_model.reset()

    def _surface(self, state: JointState, ref: JointReference, out: ControlOutput):
        """s, ṡ and T̂ (with the estimates' torques) into `out`; one function, as the step's budget
        is a few µs and every call and attribute lookup in it shows."""
        lam, speed = self.lam, self.speed
        w2, w5 = state.w2, state.w5
        estimate = self.estimate
        planned = self.planned   # this cycle's look-ahead, if the control step gave one
        if planned is not None:
            self.planned = None
        fit = self.fit
        if fit is not None and self.near_path and fit.k:
            # the approach ended last cycle: its fit replaces the estimate (the hold model's last sample is
            # the old model's, not a change to extrapolate)
            coulomb = fit.apply()
            if coulomb is not None:
                self.holdoff = self.fit_holdoff
                if self.gamma_f:
                    self.coulomb2, self.coulomb5 = coulomb
            if self.hold_model is not None:
                self.hold_model.reset()
        if estimate is None:
            m11, m12, m22, h2, h5 = self.mass_and_bias(state.links, w2, w5)
        else:
            m11, m12, m22, h2, h5 = estimate.model(state.links, w2, w5)
        if self.predict:
            # The state and reference one period on, when this torque starts acting (docs/model.md).
            mw2, mw5 = w2, w5   # the disturbance observer works on the measured speeds
            th2, th5, w2, w5, rth2, rth5, rw2, rw5 = ahead(self.dt, state, ref, self.flight2 - self.extra2,
                                                           self.flight5 - self.extra5, m11, m12, m22, h2, h5)
            if planned is not None:   # the plan's own, not its Taylor step
                one = planned[0]
                rth2, rth5, rw2, rw5 = one.th2, one.th5, one.w2, one.w5
            ed2, ed5 = w2 - rw2, w5 - rw5
            e2, e5 = th2 - rth2, th5 - rth5
        else:
            mw2, mw5 = w2, w5
            ed2, ed5 = w2 - ref.w2, w5 - ref.w5
            e2, e5 = state.th2 - ref.th2, state.th5 - ref.th5
        if fit is not None:
            eb = self.learn_band
            self.near_path = near = -eb < e2 < eb and -eb < e5 < eb
            if not near:
                fit.observe(state.th2, state.th5, state.links, self.acting2, self.acting5)
                if self.stall_cycles:
                    self._refit_if_stalled(fit, e2, e5)
            elif fit.k:
                # an approach ended: its transient is in the residual's filters whether or not it gave enough
                # rows to fit (a short one at 10 ms gave 16, and the gradient took the mass at P to its bound)
                self.holdoff = self.fit_holdoff
        if speed:
            # s = ė + v·tanh(λe/v): the paper's surface near e = 0, an approach at speed v far off.
            gain = self.approach_gain
            z2, z5 = libm.tanh(gain * e2), libm.tanh(gain * e5)
            g2, g5 = speed * z2, speed * z5   # the closing speed the surface asks for (lam2, lam5: its slope in e)
            lam2, lam5 = lam * (1.0 - z2 * z2), lam * (1.0 - z5 * z5)
            two_a = self.brake_2a
            if two_a:
                # A servo's braking curve: no faster than √(2a|e|), from which deceleration a stops at e = 0
                # (near the path λ|e| is below it, and the surface is the one above). Squares compared: no
                # root on the path.
                d2, d5 = (two_a * e2 if e2 > 0.0 else -two_a * e2), (two_a * e5 if e5 > 0.0 else -two_a * e5)
                if d2 < g2 * g2:
                    root = libm.sqrt(d2)
                    g2, lam2 = (root if e2 > 0.0 else -root), 0.5 * two_a / root
                if d5 < g5 * g5:
                    root = libm.sqrt(d5)
                    g5, lam5 = (root if e5 > 0.0 else -root), 0.5 * two_a / root
            s2, s5 = ed2 + g2, ed5 + g5
        else:
            s2, s5 = ed2 + lam * e2, ed5 + lam * e5
            lam2 = lam5 = lam
        prev2 = self.prev_s2
        residual = self.residual_alpha
        if prev2 == prev2:   # not NaN: a sample before this one
            alpha, dt = self.sdot_alpha, self.dt
            ds2, ds5 = (s2 - prev2) / dt, (s5 - self.prev_s5) / dt
            self.sdot2 += alpha * (ds2 - self.sdot2)
            self.sdot5 += alpha * (ds5 - self.sdot5)
            if residual:
                self.residual_sdot2 += residual * (ds2 - self.residual_sdot2)
                self.residual_sdot5 += residual * (ds5 - self.residual_sdot5)
        self.prev_s2, self.prev_s5 = s2, s5
        r2, r5 = s2, s5   # what the estimate learns on: slope·s is the torque the model misses, near ṡ = 0
        if residual:
            # Learning on slope·s alone keeps integrating while s decays after the model is right: the
            # estimate overshoots. M·ṡ = switch − Δ gives Δ itself, ṡ and the switching torque in flight
            # low-passed alike (the predicted s moves under the torque in flight). M̂ multiplies ṡ: a
            # derivative of M̂·s would feed the estimate's own steps back into it.
            self.switch_lp2 += residual * (self.switch2 - self.switch_lp2)
            self.switch_lp5 += residual * (self.switch5 - self.switch_lp5)
            rs2, rs5, inv = self.residual_sdot2, self.residual_sdot5, self.inv_slope
            r2 = (m11 * rs2 + m12 * rs5 - self.switch_lp2) * inv
            r5 = (m12 * rs2 + m22 * rs5 - self.switch_lp5) * inv
        a2, a5 = ref.a2, ref.a5
        if self.hold is not None:
            a2, a5 = self.hold.at(a2, a5)
            if planned is not None:   # the plan's mean acceleration over the period the torque acts
                (one, two), dt = planned, self.dt
                a2, a5 = (two.w2 - one.w2) / dt, (two.w5 - one.w5) / dt
        v2, v5 = a2 - lam2 * ed2, a5 - lam5 * ed5
        if self.hold_friction:   # the speeds over the period the torque acts (the predicted ones start it)
            dt = self.dt
            start2, start5 = (w2, w5) if self.predict else (w2 + dt * a2, w5 + dt * a5)
            end2, end5 = start2 + dt * a2, start5 + dt * a5
        p2 = p5 = 0.0
        if self.adaptive:
            # Adapt only inside the boundary layer (outside it the law is still reaching) and with
            # no clipped torque acting (the residual in s is then the limit's, not the model's).
            band = self.band
            adapt = not self.clipped and -band < s2 < band and -band < s5 < band
            if estimate is not None and adapt:
                eb = self.learn_band   # near the path only: the approach's residuals are not the model's
                if self.holdoff:
                    self.holdoff -= 1
                elif -eb < e2 < eb and -eb < e5 < eb and -band < r2 < band and -band < r5 < band:
                    estimate.learn(ref.w2, ref.w5, ref.a2, ref.a5, r2, r5)
            if self.gamma:
                # Payload torque m·Y, Y = Jᵀp̈_d on the reference (desired compensation, tabulated
                # with it); the estimate m takes one Slotine–Li gradient step.
                y2, y5 = ref.payload2, ref.payload5
                m = self.payload
                if adapt and self.payload_on_path:
                    eb = self.error_band
                    learn = -eb < e2 < eb and -eb < e5 < eb
                else:
                    learn = adapt
                if learn:
                    step = self.payload_step
                    if self.payload_inv_norm2:   # normalised: the same learning time on slow paths as on fast
                        step /= 1.0 + (y2 * y2 + y5 * y5) * self.payload_inv_norm2
                    m -= step * (s2 * y2 + s5 * y5)
                    m = 0.0 if m < 0.0 else (self.payload_max if m > self.payload_max else m)
                    self.payload = m
                p2, p5 = m * y2, m * y5
            if self.gamma_f:
                # Coulomb friction at the measured speed (friction opposes the actual motion, which on
                # the approach is not the reference's). The estimate, the smallest term, learns only
                # on the path: the approach's accelerations leave residuals in s it would take for friction.
                if self.hold_friction:
                    smooth = FRICTION_SMOOTHING_RADPS
                    r2, r5 = _mean_tanh(start2, end2, smooth), _mean_tanh(start5, end5, smooth)
                else:
                    r2, r5 = libm.tanh(w2 / FRICTION_SMOOTHING_RADPS), libm.tanh(w5 / FRICTION_SMOOTHING_RADPS)
                c2, c5 = self.coulomb2, self.coulomb5
                # (with an approach fit, only within the learning band: the fit's friction is nearer than what
                # the end of an approach teaches, which took 0.04 N·m to 0.7)
                eb = self.learn_band if self.fit is not None else self.error_band
                if adapt and not self.holdoff and -eb < e2 < eb and -eb < e5 < eb:
                    step = self.friction_step
                    c2, c5 = c2 - step * s2 * r2, c5 - step * s5 * r5
                    c2, c5 = c2 if c2 > 0.0 else 0.0, c5 if c5 > 0.0 else 0.0
                    self.coulomb2, self.coulomb5 = c2, c5
                p2, p5 = p2 + c2 * r2, p5 + c5 * r5
        f = self.friction
        if f is not None:
            (fv2, fv5), (fc2, fc5), eps = f.viscous_nms, f.coulomb_nm, f.coulomb_smoothing_radps
            if self.hold_friction:
                p2 += fv2 * w2 + fc2 * _mean_tanh(start2, end2, eps)
                p5 += fv5 * w5 + fc5 * _mean_tanh(start5, end5, eps)
            else:
                p2 += fv2 * w2 + fc2 * libm.tanh(w2 / eps)
                p5 += fv5 * w5 + fc5 * libm.tanh(w5 / eps)
        if self.dob_alpha:
            if self.prev_w2 == self.prev_w2:   # not NaN: a sample before this one
                # What neither the model nor the estimates explain.
                dt, a = self.dt, self.applied
                acc2, acc5 = (mw2 - self.prev_w2) / dt, (mw5 - self.prev_w5) / dt
                self.disturbance2 += self.dob_alpha * (a[2] - (m11 * acc2 + m12 * acc5 + h2 + p2) - self.disturbance2)
                self.disturbance5 += self.dob_alpha * (a[3] - (m12 * acc2 + m22 * acc5 + h5 + p5) - self.disturbance5)
            self.prev_w2, self.prev_w5 = mw2, mw5
            p2, p5 = p2 + self.disturbance2, p5 + self.disturbance5
        if self.predict:
            self.extra2, self.extra5 = p2, p5   # the modelled torques beyond M·q̈ + h, for the next prediction
        if self.hold_model is not None:   # where the estimate learns: near the path, no clipped torque acting
            eb = self.learn_band
            valid = not self.clipped and -eb < e2 < eb and -eb < e5 < eb
            m11, m12, m22, h2, h5 = self.hold_model.at(m11, m12, m22, h2, h5, valid)
            if valid and planned is not None and self.planned_model:
                # The plan's pose and speed at the period's middle (the mean of k + 1 and k + 2: off by its
                # acceleration·dt²/8, 0.1 mrad at 10 ms) for the extrapolated samples': 10 ms lemniscate at 2.1×
                # 0.30 → 0.22 mm (docs/model.md)
                one, two = planned
                links = state.links
                mid = link_state(self.robot.geometry, 0.5 * (one.th2 + two.th2), 0.5 * (one.th5 + two.th5),
                                 self.robot.assembly, (links.px, links.py))
                plan_w2, plan_w5 = 0.5 * (one.w2 + two.w2), 0.5 * (one.w5 + two.w5)
                m11, m12, m22, h2, h5 = (estimate.model_at(mid, plan_w2, plan_w5) if estimate is not None
                                         else self.mass_and_bias(mid, plan_w2, plan_w5))
        out.tau_hat2 = m11 * v2 + m12 * v5 + h2 + p2
        out.tau_hat5 = m12 * v2 + m22 * v5 + h5 + p5
        out.s2, out.s5, out.sdot2, out.sdot5 = s2, s5, self.sdot2, self.sdot5
        self.m11, self.m12, self.m22 = m11, m12, m22

    def _mass_scaled(self, switch2: float, switch5: float, n11: float, n12: float, n22: float) -> tuple[float, float]:
        """The switching torques times how much heavier M̂ is than M = (n11, n12, n22), the model's robot at this
        pose, in every direction: the smaller root λ of det(M̂ − λM) = 0, and never below 1."""
        m11, m12, m22 = self.m11, self.m12, self.m22
        det = n11 * n22 - n12 * n12
        half_b = 0.5 * (m11 * n22 + m22 * n11 - 2.0 * m12 * n12)
        disc = half_b * half_b - det * (m11 * m22 - m12 * m12)
        low = (half_b - libm.sqrt(disc if disc > 0.0 else 0.0)) / det
        return (switch2 * low, switch5 * low) if low > 1.0 else (switch2, switch5)


class SlidingMode(_SlidingBase):
    name = "smc"

    def __init__(self, robot: FiveBar, gains: SMCGains, dt: float):
        self.band = gains.phi_radps
        self.k, self.phi = gains.k_nm, gains.phi_radps
        super().__init__(robot, gains, dt)

    def slope_nm_per_radps(self) -> float:
        return self.k / self.phi

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        self._surface(state, ref, out)
        k, phi = self.k, self.phi
        switch2, switch5 = -k * libm.tanh(out.s2 / phi), -k * libm.tanh(out.s5 / phi)
        estimate = self.mass_estimate
        if estimate is not None:
            n11, n12, n22 = estimate.model_mass()   # (a cpdef call takes no *args)
            switch2, switch5 = self._mass_scaled(switch2, switch5, n11, n12, n22)
        out.switch2, out.switch5 = switch2, switch5
        self.switch2, self.switch5 = switch2, switch5
        out.tau2 = self.commanded2 = out.tau_hat2 + switch2
        out.tau5 = self.commanded5 = out.tau_hat5 + switch5
        return out


class FuzzySlidingMode(_SlidingBase):
    name = "fsmc"

    def __init__(self, robot: FiveBar, gains: FSMCGains, dt: float, fuzzy=None):
        self.band = gains.s_range_radps
        self.kf, self.s_range, self.sdot_range = gains.kf_nm, gains.s_range_radps, gains.sdot_range_radps2
        self.fuzzy = (fuzzy or paper_fuzzy()).surface()
        super().__init__(robot, gains, dt)
        # ṡ/Ṡ with Ṡ = c·k_f/M_ii: ṡ·M_ii/(c·k_f); above SDOT_KNEE_S, Ṡ grows with dt² (docs/fuzzy.md)
        scale = gains.sdot_rate_scale * max(1.0, dt / SDOT_KNEE_S) ** 2
        self.sdot_per_inertia = 1.0 / (scale * gains.kf_nm) if scale else 0.0

    def slope_nm_per_radps(self) -> float:
        x = 0.05
        return self.kf * (self.fuzzy.infer(-x, 0.0) - self.fuzzy.infer(x, 0.0)) / (2.0 * x * self.s_range)

    def update(self, state: JointState, ref: JointReference, out: ControlOutput) -> ControlOutput:
        self._surface(state, ref, out)
        kf, s_range, sdot_range, fuzzy = self.kf, self.s_range, self.sdot_range, self.fuzzy
        per = self.sdot_per_inertia
        m11, m22 = self.m11, self.m22
        # mass-scaled: the output gives s the rate k_f/M_ii of the model's robot, not of M̂
        estimate = self.mass_estimate
        if estimate is not None:
            n11, n12, n22 = estimate.model_mass()
            m11, m22 = n11, n22
        if per:
            switch2 = kf * fuzzy.infer(out.s2 / s_range, out.sdot2 * m11 * per)
            switch5 = kf * fuzzy.infer(out.s5 / s_range, out.sdot5 * m22 * per)
        else:
            switch2 = kf * fuzzy.infer(out.s2 / s_range, out.sdot2 / sdot_range)
            switch5 = kf * fuzzy.infer(out.s5 / s_range, out.sdot5 / sdot_range)
        if estimate is not None:
            switch2, switch5 = self._mass_scaled(switch2, switch5, n11, n12, n22)
        out.switch2, out.switch5 = switch2, switch5
        self.switch2, self.switch5 = switch2, switch5
        out.tau2 = self.commanded2 = out.tau_hat2 + switch2
        out.tau5 = self.commanded5 = out.tau_hat5 + switch5
        return out
