# C types of base.py for its C extension (fivebar_rt/native.py): the records every cycle reads and writes.
cdef class JointState:
    cdef public double th2, th5, w2, w5
    cdef public object links

cdef class JointReference:
    cdef public double th2, th5, w2, w5, a2, a5, x, y, payload2, payload5

cdef class ControlOutput:
    cdef public double tau2, tau5, tau_hat2, tau_hat5, switch2, switch5, s2, s5, sdot2, sdot5
