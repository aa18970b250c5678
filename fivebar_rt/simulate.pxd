# C types of simulate.py for its C extension (fivebar_rt/native.py): the offline loop around the control step.
cimport cython

from .control.base cimport ControlOutput, JointReference, JointState
from .cycle cimport ControlStep

@cython.locals(step=ControlStep, state=JointState, ref=JointReference, out=ControlOutput, t=double, th2=double,
               th5=double, applied2=double, applied5=double, dt=double, k=Py_ssize_t, cycles=Py_ssize_t,
               report_every=Py_ssize_t)
cpdef simulate(robot_config, controllers, scenario, controller_name, progress=*, on_cycle=*, compiled=*,
               model_config=*)
