# Cython declarations for sensing.py when softseg.accel compiles it (the Pi ignores this file).
cimport cython

from softseg.plant_fmu.generated cimport segment_math

cdef class ThetaEstimator:
    cdef public object params
    cdef public double dt, a, theta, theta_dot
    cdef public bint _primed

    @cython.locals(theta=double, raw=double)
    cpdef tuple update(self, double x, double y, double z)
