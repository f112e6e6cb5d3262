# Cython declarations of fmu_instance.py for the modules softseg.accel compiles that call the C period helper
# (closed_loop.pxd cimports this file; fmu_instance.py itself is not compiled).  period_code(address, state, t)
# calls the helper through its address, as the .py's period_code does through ctypes: the same C function on
# the same arguments.
cdef extern from *:
    """
    typedef int (*softseg_period_fn)(const void *, double);
    static int softseg_period_code(size_t function, size_t state, double t) {
        return ((softseg_period_fn)function)((const void *)state, t);
    }
    """
    int period_code "softseg_period_code"(size_t function, size_t state, double t)
