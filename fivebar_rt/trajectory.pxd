# C types of trajectory.py for its C extension (fivebar_rt/native.py): the tabulated reference.
cimport cython

from .control.base cimport JointReference

cdef class SampledTrajectory:
    cdef public object trajectory, path
    cdef public double dt, off_grid
    cdef public int ramp_cycles, period_cycles
    cdef public list table
    @cython.locals(dt=double, k=Py_ssize_t, ramp=Py_ssize_t)
    cpdef JointReference reference(self, double t, JointReference out)
