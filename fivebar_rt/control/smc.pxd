# C types of smc.py for its C extension (fivebar_rt/native.py). Locals unpacked from tuples are named: a
# value from a tuple is an object to Cython, and so is all arithmetic on it unless it is declared a double.
cimport cython
cimport libc.math as libm

from .adapt cimport ApproachFit, BaseParameterEstimate
from .base cimport ControlOutput, JointReference, JointState
from .fuzzy cimport FuzzySurface
from ..model.kinematics cimport link_state
from .predict cimport HoldAcceleration, HoldModel, ahead

cpdef double _mean_tanh(double start, double end, double eps)

cdef class _SlidingBase:
    cdef public object robot, gains, mass_and_bias, friction, planned, applied
    cdef public BaseParameterEstimate estimate, mass_estimate
    cdef public ApproachFit fit
    cdef public HoldAcceleration hold
    cdef public HoldModel hold_model
    cdef public double dt, lam, speed, sdot_alpha, dob_alpha, gamma, payload_max, gamma_f, payload_step, friction_step
    cdef public double payload_inv_norm2, error_band, approach_gain, brake_2a, learn_band, residual_alpha, inv_slope
    cdef public double band
    cdef public bint payload_on_path, adaptive, start_wait, predict, hold_friction, reference_preview, planned_model
    cdef public bint observer_hold_mean, near_path
    cdef public int fit_holdoff, stall_cycles, holdoff, clipped, lowest_at
    cdef public double prev_s2, prev_s5, prev_w2, prev_w5
    cdef public double sdot2, sdot5, disturbance2, disturbance5, payload, coulomb2, coulomb5, commanded2, commanded5
    cdef public double acting2, acting5, lowest_error, flight2, flight5, extra2, extra5, m11, m12, m22
    cdef public double switch2, switch5, residual_sdot2, residual_sdot5, switch_lp2, switch_lp5
    @cython.locals(d2=double, d5=double, tol=double)
    cpdef torque_applied(self, double tau2, double tau5)
    @cython.locals(lam=double, speed=double, w2=double, w5=double, mw2=double, mw5=double, th2=double, th5=double,
                   rth2=double, rth5=double, rw2=double, rw5=double, ed2=double, ed5=double, e2=double, e5=double,
                   eb=double, gain=double, z2=double, z5=double, g2=double, g5=double, lam2=double, lam5=double,
                   two_a=double, d2=double, d5=double, root=double, s2=double, s5=double, residual=double,
                   alpha=double, dt=double, ds2=double, ds5=double, r2=double, r5=double, rs2=double, rs5=double,
                   inv=double, a2=double, a5=double, v2=double, v5=double, start2=double, start5=double,
                   end2=double, end5=double, p2=double, p5=double, band=double, y2=double, y5=double, m=double,
                   step=double, c2=double, c5=double, fv2=double, fv5=double, fc2=double, fc5=double, eps=double,
                   acc2=double, acc5=double, prev2=double, smooth=double, plan_w2=double, plan_w5=double,
                   m11=double, m12=double, m22=double, h2=double, h5=double,
                   one=JointReference, two=JointReference, near=bint, adapt=bint, learn=bint, valid=bint)
    cpdef _surface(self, JointState state, JointReference ref, ControlOutput out)
    @cython.locals(m11=double, m12=double, m22=double, det=double, half_b=double, disc=double, low=double)
    cpdef (double, double) _mass_scaled(self, double switch2, double switch5, double n11, double n12, double n22)

cdef class SlidingMode(_SlidingBase):
    cdef public double k, phi
    @cython.locals(k=double, phi=double, switch2=double, switch5=double, n11=double, n12=double, n22=double,
                   estimate=BaseParameterEstimate)
    cpdef ControlOutput update(self, JointState state, JointReference ref, ControlOutput out)

cdef class FuzzySlidingMode(_SlidingBase):
    cdef public double kf, s_range, sdot_range, sdot_per_inertia
    cdef public FuzzySurface fuzzy
    @cython.locals(kf=double, s_range=double, sdot_range=double, per=double, m11=double, m22=double,
                   n11=double, n12=double, n22=double, switch2=double, switch5=double, fuzzy=FuzzySurface,
                   estimate=BaseParameterEstimate)
    cpdef ControlOutput update(self, JointState state, JointReference ref, ControlOutput out)
