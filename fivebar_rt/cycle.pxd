# C types of cycle.py for its C extension (fivebar_rt/native.py). The tabulated reference is a C call; any other
# reference and the law are any object with their methods (a test wraps them): Python calls, bound once; what
# they return is typed where it is read.
cimport cython

from .control.base cimport ControlOutput, JointReference, JointState
from .control.estimator cimport VelocityObserver
from .model.kinematics cimport AssemblyTracker
from .trajectory cimport SampledTrajectory

cdef class ControlStep:
    cdef public object robot, controller, _trajectory, _reference, _preview, nonfinite_reference, _law, _applied
    cdef public VelocityObserver observer2, observer5
    cdef public AssemblyTracker assembly
    cdef public SampledTrajectory _table
    cdef public double torque_limit_nm, dt, last_a2, last_a5, x, y
    cdef public JointState state
    cdef public JointReference ref, next_ref, after_ref
    cdef public ControlOutput out
    cdef public bint _hold_mean, finite
    cdef public int saturated
    @cython.locals(ref=JointReference, one=JointReference, two=JointReference, state=JointState, out=ControlOutput,
                   dt=double, a2=double, a5=double, last2=double, last5=double, limit=double, tau2=double,
                   tau5=double, saturated=int)
    cpdef ControlOutput compute(self, double t, double th2, double th5)
    @cython.locals(table=SampledTrajectory)
    cdef JointReference _reference_at(self, double t, JointReference out)
