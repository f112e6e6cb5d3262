# Cython declarations for controllers.py when softseg.accel compiles it (the Pi ignores this file): the
# controllers as extension types whose state and gains are C doubles (the gains copied at construction or
# reset), their helpers called from C.  Every float operation stays the .py's, in its order.
cimport cython

from softseg.plant_fmu.generated cimport segment_math
from softseg.realtime.allocation cimport PressureAllocator

# a path point (value, rate, acceleration): a reference or a mode's target, taken as three C doubles
ctypedef (double, double, double) point

cdef double _sign(double x)
cdef double _sat(double x)

cdef class _SlidingMode:
    cdef public object P, gains
    cdef public PressureAllocator allocator
    cdef public double T, alpha0

    cpdef (double, double) _model(self, double theta, double theta_dot)

cdef class SMC(_SlidingMode):
    cdef public double alpha_m, lambda_s, epsilon, delta_k, delta_d, tau_m_nm

    @cython.locals(th_d=double, thd_d=double, thdd_d=double, e=double, e_dot=double, sigma=double, f=double,
                   b=double, m=double, nominal=double, eta=double, u=double)
    cpdef step(self, double t, double theta, double theta_dot, ref)

cdef class SMCNDO(_SlidingMode):
    cdef public object ndo
    cdef public double lambda_s, k_sf, eta, mu, k_w, z
    cdef public bint commanded, _started

    cpdef _start(self, double sigma)
    @cython.locals(e=double, e_dot=double, sigma=double, u=double)
    cpdef (double, double, double) _law(self, double theta, double theta_dot, point target, double f, double b, double compensation)
    @cython.locals(u_obs=double)
    cpdef _observe(self, double u, double u_applied, double nominal, double f, double b, double delta_hat)
    @cython.locals(f=double, b=double, e=double, e_dot=double, delta_hat=double, u=double, sigma=double,
                   nominal=double)
    cpdef step(self, double t, double theta, double theta_dot, ref)

cdef double _clip(double x, double lo, double hi)

cdef class SMCWNDOS(SMCNDO):
    cdef public double e_th, probe, ramp_rate, dwell_s, delta_th1_nm, delta_push_nm
    cdef public double t_switch, baseline, direction, anchor, t_anchor
    cdef public double a_reg, p_hat, r_act, a_slow, p_slow, r_slow
    cdef public double w_theta_lo, w_theta_hi, w_rate_lo, w_rate_hi, w_one_lo, w_one_hi
    cdef public double lag, forget, r_theta, r_rate, r_one, w_theta, w_rate, w_one
    cdef public double c00, c01, c02, c11, c12, c22, c_max, g00, g01, g02, g11, g12, g22
    cdef public double th1_per_speed, push_per_speed, th2_share, path_speed, speed_decay
    cdef public object mode

    @cython.locals(a=double)
    cpdef double _regress(self, double theta, double theta_dot)
    @cython.locals(x0=double, x1=double, x2=double, q0=double, q1=double, q2=double, lam=double, den=double,
                   k0=double, k1=double, k2=double)
    cpdef _learn(self, double residual)
    @cython.locals(x0=double, x1=double, x2=double, prior=double, slow=double, spread=double, share=double,
                   worst=double)
    cpdef double _doubt(self)
    cpdef _actuate(self, double u_obs, double u_applied)

    @cython.locals(rate=double)
    cpdef point _target(self, double t, ref, double theta, double theta_dot)
    cpdef _switch(self, mode, double t, double theta, ref)
    @cython.locals(f=double, b=double, m=double, sigma=double, delta_hat=double, e=double, direction=double,
                   evidence=double, settled=bint, new_sigma=double, compensation=double, u=double,
                   nominal=double, target=point, lead=double, dh_nm=double, doubt=double, speed=double,
                   held=double, th1=double, push=double, th2=double)
    cpdef step(self, double t, double theta, double theta_dot, ref)
