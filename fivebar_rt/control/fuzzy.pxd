# C types of fuzzy.py for its C extension (fivebar_rt/native.py): the fast path's tables.
cdef class FuzzySurface:
    cdef public object system, _max_error
    cdef public int steps_between_peaks, _bins_per_unit, _stride
    cdef public list _nodes, _inv_steps, _cell_below, _upper, _crease_parity, _moment, _area
