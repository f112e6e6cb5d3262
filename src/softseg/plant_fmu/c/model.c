/*
 * The segment model behind the generic FMI glue: equations only.
 * The equations themselves are generated from softseg/plant_fmu/symbolic.py
 * into segment_equations.c; the variable table and the parameter checks from
 * variables.py into model_config.c.  The physical checks and the RK4
 * stability limit below are hand-written (docs/model.md).
 */
#include "model.h"
#include "generated/segment_equations.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

void model_precompute(double *v) {
    segment_precompute(v);
}

void model_derivatives(double *v) {
    segment_derivatives(v);
}

void model_outputs(double *v) {
    segment_outputs(v);
}

/* ------------------------------------------------------------------ physical checks */

/* Must match PHYSICAL in softseg/plant_fmu/limits.py (tests/test_fmu_glue.py checks both). */
static const struct {
    unsigned int vr;
    const char *name;
    const char *why;
} physical_positive[] = {
    {VR_alpha, "alpha", "the chambers must bend the segment towards their side"},
    {VR_m, "m", "a fabric segment has mass"},
    {VR_I_tip, "I_tip", "the top plate has rotational inertia"},
};

const char *model_check_physical(const double *v, char *buf, size_t size) {
    size_t i;
    for (i = 0; i < sizeof physical_positive / sizeof physical_positive[0]; i++) {
        const double x = v[physical_positive[i].vr];
        if (!(x > 0)) {
            snprintf(buf, size, "parameter '%s' = %.17g must be > 0 (%s)", physical_positive[i].name, x,
                     physical_positive[i].why);
            return buf;
        }
    }
    return NULL;
}

/* ------------------------------------------------------------------ RK4 stability */

/* |R(z)|^2 - 1 for RK4's stability function R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24. */
static double rk4_excess(double re, double im) {
    /* Horner in complex arithmetic: R = 1 + z(1 + z/2(1 + z/3(1 + z/4))) */
    double ar = 1.0 + re / 4.0, ai = im / 4.0, t;
    t = ar * re / 3.0 - ai * im / 3.0; ai = ar * im / 3.0 + ai * re / 3.0; ar = 1.0 + t;
    t = ar * re / 2.0 - ai * im / 2.0; ai = ar * im / 2.0 + ai * re / 2.0; ar = 1.0 + t;
    t = ar * re - ai * im; ai = ar * im + ai * re; ar = 1.0 + t;
    return ar * ar + ai * ai - 1.0;
}

/* The largest h with |R(h lambda)| <= 1 for all of (0, h], lambda = re + i im with re <= 0.  A growing
 * mode (re > 0: e.g. an upright segment softer than gravity) has no such limit: infinity. */
static double rk4_step_limit(double re, double im) {
    const double r = hypot(re, im);
    double lo = 0.0, hi, c, s;
    int k;
    if (r == 0.0 || re > 0.0) return INFINITY;
    c = re / r;
    s = im / r;
    /* the boundary along the ray lies between |z| = 2.5 and 3.0 for every direction of the left half plane
     * (2.785 on the real axis, 2.828 on the imaginary one); scan from 0 for the first exit, then bisect */
    for (k = 1; k <= 400; k++) {
        const double rho = 3.2 * k / 400.0;
        if (rk4_excess(rho * c, rho * s) > 1e-12) break;
        lo = rho;
    }
    if (k > 400) return INFINITY;
    hi = 3.2 * k / 400.0;
    for (k = 0; k < 60; k++) {
        const double mid = 0.5 * (lo + hi);
        if (rk4_excess(mid * c, mid * s) > 1e-12) hi = mid; else lo = mid;
    }
    return lo / r;
}

/* theta'' at (theta, theta_dot) with everything else from v (a copy: v is not changed). */
static double theta_ddot_at(const double *v, double theta, double theta_dot, double obstacle) {
    double w[N_VALUES];
    memcpy(w, v, sizeof w);
    w[VR_theta] = theta;
    w[VR_theta_dot] = theta_dot;
    w[VR_obstacle_present] = obstacle;
    model_derivatives(w);
    return w[VR_der_theta_dot];
}

/* Limit of the mechanical mode at theta0: theta'' ~ a (theta - theta0) + b theta_dot, by differences.
 * dir (+1 or -1) is the direction of increasing penetration, for the one-sided contact damping. */
static double mechanical_limit(const double *v, double theta0, double obstacle, double dir, double *re_out,
                               double *im_out) {
    const double e = 1e-7;
    const double f0 = theta_ddot_at(v, theta0, 0.0, obstacle);
    const double a = (theta_ddot_at(v, theta0 + e, 0.0, obstacle) - theta_ddot_at(v, theta0 - e, 0.0, obstacle))
                     / (2.0 * e);
    double b = (theta_ddot_at(v, theta0, dir * e, obstacle) - f0) / (dir * e);
    const double disc = b * b + 4.0 * a;
    double l1, l2;
    /* damping is dissipative (d, contact_damping >= 0): a positive b is rounding, and would put an
     * undamped mode off the imaginary axis */
    if (b > 0.0) b = 0.0;
    if (disc >= 0.0) { /* two real eigenvalues (b +- sqrt(disc)) / 2: the fastest decaying one limits */
        l1 = 0.5 * (b - sqrt(disc));
        l2 = 0.5 * (b + sqrt(disc));
        *re_out = l1;
        *im_out = 0.0;
        return fmin(rk4_step_limit(l1, 0.0), rk4_step_limit(l2, 0.0));
    }
    *re_out = 0.5 * b;
    *im_out = 0.5 * sqrt(-disc);
    return rk4_step_limit(*re_out, *im_out);
}

double model_stable_substep(const double *v, char *why, size_t size) {
    const double theta_o = v[VR_obstacle_deg] * 3.14159265358979323846 / 180.0;
    const double dir = theta_o < 0.0 ? -1.0 : 1.0;
    const unsigned int p_vr[3] = {VR_p_1_psi, VR_p_2_psi, VR_p_3_psi};
    const unsigned int dp_vr[3] = {VR_der_p_1_psi, VR_der_p_2_psi, VR_der_p_3_psi};
    double re_free, im_free, re_c, im_c, h_free, h_contact, h_reg = INFINITY, lam_reg = 0.0;
    size_t i;
    /* free, straight; and pressed 1e-4 rad into the plate (where the contact stiffness acts) */
    h_free = mechanical_limit(v, 0.0, 0.0, dir, &re_free, &im_free);
    h_contact = mechanical_limit(v, theta_o + dir * 1e-4, 1.0, dir, &re_c, &im_c);
    for (i = 0; i < 3; i++) { /* the regulators: d p_i' / d p_i (a real pole, -1/tau_reg_s) */
        double w[N_VALUES], f1, f2;
        memcpy(w, v, sizeof w);
        w[p_vr[i]] = 1.0 + 1e-6;
        model_derivatives(w);
        f1 = w[dp_vr[i]];
        w[p_vr[i]] = 1.0 - 1e-6;
        model_derivatives(w);
        f2 = w[dp_vr[i]];
        lam_reg = (f1 - f2) / 2e-6;
        h_reg = fmin(h_reg, rk4_step_limit(lam_reg, 0.0));
    }
    if (h_contact <= h_free && h_contact <= h_reg) {
        snprintf(why, size, "in contact with the plate: eigenvalue %.6g%+.6gi 1/s", re_c, im_c);
        return h_contact;
    }
    if (h_free <= h_reg) {
        snprintf(why, size, "free at theta = 0: eigenvalue %.6g%+.6gi 1/s", re_free, im_free);
        return h_free;
    }
    snprintf(why, size, "the pressure regulators: eigenvalue %.6g 1/s", lam_reg);
    return h_reg;
}
