# C types of fuzzy.py for its C extension (fivebar_rt/native.py): the fast path's tables and its lookup.
cimport cython

cdef class FuzzySurface:
    cdef public object system, _max_error
    cdef public int steps_between_peaks, _bins_per_unit, _stride
    cdef public list _nodes, _inv_steps, _cell_below, _upper, _crease_parity, _moment, _area
    @cython.locals(u=double, v=double, w_a=double, w_b=double, w_c=double, stride=Py_ssize_t,
                   k00=Py_ssize_t, k11=Py_ssize_t, k_a=Py_ssize_t, k_b=Py_ssize_t, k_c=Py_ssize_t, col=Py_ssize_t,
                   row=Py_ssize_t, bins=Py_ssize_t)
    cpdef double infer(self, double s, double sdot)
