# C types of predict.py for its C extension (fivebar_rt/native.py).
from ..model.dynamics cimport accelerations
from .base cimport JointReference, JointState

cpdef (double, double, double, double, double, double, double, double) ahead(
    double dt, JointState state, JointReference ref, double flight2, double flight5, double m11, double m12,
    double m22, double h2, double h5)

cdef class HoldAcceleration:
    cdef public object last2, last5
    cpdef (double, double) at(self, double a2, double a5)

cdef class HoldModel:
    cdef public object last
    cpdef (double, double, double, double, double) at(self, double m11, double m12, double m22, double h2, double h5, bint valid)
