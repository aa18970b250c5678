# C types of predict.py for its C extension (fivebar_rt/native.py).
cimport cython

from ..model.dynamics cimport accelerations
from .base cimport JointReference, JointState

cpdef (double, double, double, double, double, double, double, double) ahead(
    double dt, JointState state, JointReference ref, double flight2, double flight5, double m11, double m12,
    double m22, double h2, double h5)

cdef class HoldAcceleration:
    cdef public double last2, last5
    @cython.locals(last2=double, last5=double, k=double)
    cpdef (double, double) at(self, double a2, double a5)

cdef class HoldModel:
    cdef public double l11, l12, l22, lh2, lh5
    @cython.locals(l11=double, l12=double, l22=double, lh2=double, lh5=double, k=double)
    cpdef (double, double, double, double, double) at(self, double m11, double m12, double m22, double h2, double h5, bint valid)
