# C types of estimator.py for its C extension (fivebar_rt/native.py).
cdef class VelocityObserver:
    cdef public double dt, alpha, beta, half_dt2, angle, speed
    cdef public bint primed
    cpdef double update(self, double measured, double accel_ff=*)
