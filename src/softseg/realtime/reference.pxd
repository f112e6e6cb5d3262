# Cython declarations for reference.py when softseg.accel compiles it (the Pi ignores this file).
cimport cython

@cython.locals(s=double, span=double, t1=double, t2=double, t3=double, up=double, down=double, rate=double)
cpdef tuple trapezoid_deg(double t, double start_deg, double peak_deg, double rate_deg_s, double t_start_s,
                          double hold_s)
