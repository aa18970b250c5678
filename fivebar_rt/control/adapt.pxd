# C types of adapt.py for its C extension (fivebar_rt/native.py). Locals unpacked from tuples are named: a
# value from a tuple is an object to Cython, and so is all arithmetic on it unless it is declared a double.
cimport cython

cdef class BaseParameterEstimate:
    cdef public tuple lengths, nominal, low, high, bounds, scale2, inv_scale2, pose
    cdef public double step, floor2, metric_mix, metric_noise2, gx, gy, gamma2, gamma5
    cdef public list beta, metric
    @cython.locals(l2=double, l3=double, l4=double, l5=double, c2=double, s2=double, c3=double, s3=double,
                   c4=double, s4=double, c5=double, s5=double, det=double, d32=double, d35=double, d42=double,
                   d45=double, b1=double, b2=double, b3=double, b4=double, b5=double)
    cpdef (double, double, double, double, double) model(self, ls, double w2, double w5)
    cpdef (double, double, double, double, double) model_at(self, ls, double w2, double w5)
    @cython.locals(b1=double, b2=double, b3=double, b4=double, b5=double, d32=double, d35=double, d42=double,
                   d45=double, j11=double, j12=double, j21=double, j22=double)
    cpdef (double, double, double) model_mass(self)
    @cython.locals(d32=double, d35=double, d42=double, d45=double, acc3=double, acc4=double, y52=double,
                   y55=double, q1=double, q2=double, q3=double, q4=double, q5=double, b1=double, b2=double,
                   b3=double, b4=double, b5=double, lo1=double, lo2=double, lo3=double, lo4=double, lo5=double,
                   hi1=double, hi2=double, hi3=double, hi4=double, hi5=double, step=double)
    cpdef learn(self, double w2, double w5, double a2, double a5, double s2, double s5)
    @cython.locals(l2=double, l3=double, l4=double, l5=double, c2=double, sin2=double, c3=double, s3=double,
                   c4=double, s4=double, c5=double, sin5=double, det=double, d32=double, d35=double, d42=double,
                   d45=double, j11=double, j12=double, j21=double, j22=double)
    cpdef (double, double, double, double) motion(self, tuple pose, double w2, double w5, double a2, double a5)
    @cython.locals(p11=double, p12=double, p13=double, p14=double, p15=double, p22=double, p23=double, p24=double,
                   p25=double, p33=double, p34=double, p35=double, p44=double, p45=double, p55=double, r1=double,
                   r2=double, r3=double, r4=double, r5=double, b1=double, b2=double, b3=double, b4=double,
                   b5=double, lo1=double, lo2=double, lo3=double, lo4=double, lo5=double, hi1=double, hi2=double,
                   hi3=double, hi4=double, hi5=double, q1=double, q2=double, q3=double, q4=double, q5=double)
    cpdef _metric_step(self, double x1, double x3, double x4, double x5, double z2, double z3, double z4, double z5,
                       double s2, double s5)

cdef class ApproachFit:
    cdef public BaseParameterEstimate estimate
    cdef public double dt, inv_h2, inv_2h, inv_noise2
    cdef public bint carry
    cdef public int h, every, span, k, rows
    cdef public object prior, info, rhs, prior_mean
    cdef public list angles, integrals, poses, i1, i2
