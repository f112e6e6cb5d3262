# Cython declarations for allocation.py when softseg.accel compiles it (the Pi ignores this file): the
# allocator as an extension type with C double attributes.  Every float operation stays the .py's, in its order.
cimport cython

cdef class PressureAllocator:
    cdef public tuple _row, _pos, _neg, _p_hi, _p_lo
    cdef public double _pre, _pmax, _u0, _hi, _lo, _hi_floor, _lo_floor

    @cython.locals(pre=double, need=double, k=double, width=double, full=double, direction=double,
                   cap=double, dq=double, v=double, p=double[3], i=Py_ssize_t, p0=double, p1=double, p2=double,
                   r0=double, r1=double, r2=double)
    cpdef allocate(self, double u)
