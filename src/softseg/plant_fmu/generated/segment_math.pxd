# Cython declarations for segment_math.py when softseg.accel compiles it (the Pi ignores this file): the
# series helpers and the two functions of the controllers' step as C functions of C doubles, so that a model
# function and the compiled controllers and sensing (which cimport these) call them without a Python call.
# The .py's code and its order of operations are unchanged; Python callers get the same floats and tuples.
# Written by hand, not by codegen: a function renamed or re-argued there must be here too (a mismatch fails the
# build, python -m softseg.build_accel, with Cython's message; tests/test_accel.py compares every function).
cpdef double sinc_d0(double x)
cpdef double sinc_d1(double x)
cpdef double sinc_d2(double x)
cpdef double sinc_d3(double x)
cpdef (double, double) drift_and_gain(double theta, double theta_dot, object P)
cpdef theta_from_tip(double tip_x, double tip_y, double tip_z, object P)
