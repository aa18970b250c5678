# C types of ctc.py for its C extension (fivebar_rt/native.py).
cimport cython

from .base cimport ControlOutput, JointReference, JointState
from .predict cimport HoldAcceleration, ahead

cdef class ComputedTorque:
    cdef public object robot, gains, mass_and_bias, friction
    cdef public HoldAcceleration hold
    cdef public double dt, kd, kp, flight2, flight5, extra2, extra5
    cdef public bint predict, observer_hold_mean
    cpdef torque_applied(self, double tau2, double tau5)
    @cython.locals(kd=double, kp=double, w2=double, w5=double, m11=double, m12=double, m22=double, h2=double,
                   h5=double, a2=double, a5=double, th2=double, th5=double, rth2=double, rth5=double, rw2=double,
                   rw5=double, n2=double, n5=double, t2=double, t5=double, v2=double, v5=double, c2=double,
                   c5=double, eps=double, f2=double, f5=double)
    cpdef ControlOutput update(self, JointState state, JointReference ref, ControlOutput out)
