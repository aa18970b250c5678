# C types of kinematics.py for its C extension (fivebar_rt/native.py): the link state of every cycle.
cimport cython
# C's cos, sin, sqrt and atan2 (for finite arguments the values of Python's math, which calls the same library)
cimport libc.math as math

@cython.locals(l1=double, l2=double, l3=double, l4=double, l5=double, c2=double, s2=double, c5=double, s5=double,
               ax=double, ay=double, bx=double, by=double, dx=double, dy=double, d2=double, d=double, a=double,
               h2=double, h=double, ux=double, uy=double, px=double, py=double, c3=double, s3=double, c4=double,
               s4=double, det=double, r3=double, r4=double, d32=double, d35=double, d42=double, d45=double,
               nx=double, ny=double)
cpdef link_state(g, double th2, double th5, int assembly, near=*)

cdef class AssemblyTracker:
    cdef public object g, near
    cdef public int assembly
    cpdef update(self, double th2, double th5)
