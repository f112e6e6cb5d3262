#include "fmu_glue.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* Tolerance for "the same time": the importer adds step sizes in its own
 * order, so exact equality would reject correct calls. */
static int same_time(double a, double b) {
    return fabs(a - b) <= 1e-12 * fmax(1.0, fabs(a));
}

static void vlog_to(const glue_logger *L, glue_status status, const char *fmt, va_list ap) {
    char msg[GLUE_MSG_MAX];
    const char *category = status == GLUE_OK        ? "logAll"
                           : status == GLUE_WARNING ? "logStatusWarning"
                                                    : "logStatusError";
    if (!L || !L->emit || !L->fn) return;
    vsnprintf(msg, sizeof msg, fmt, ap);
    L->emit(L, status, category, msg);
}

void glue_log_to(const glue_logger *L, glue_status status, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog_to(L, status, fmt, ap);
    va_end(ap);
}

void glue_log(const glue_instance *S, glue_status status, const char *fmt, ...) {
    va_list ap;
    if (status == GLUE_OK && !S->debug_logging) return;
    va_start(ap, fmt);
    vlog_to(&S->log, status, fmt, ap);
    va_end(ap);
}

static void enter_error_state(glue_instance *S) {
    /* FMI 2 has a state of its own for this; FMI 3 sends any instance
     * whose call returned fmi3Error to Terminated. */
    S->state = S->fmi_version == 2 ? ST_ERROR : ST_TERMINATED;
}

glue_status glue_fail(glue_instance *S, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vlog_to(&S->log, GLUE_ERROR, fmt, ap);
    va_end(ap);
    enter_error_state(S);
    return GLUE_ERROR;
}

const char *glue_state_name(const glue_instance *S) {
    switch (S->state) {
    case ST_INSTANTIATED: return "Instantiated";
    case ST_INIT: return "InitializationMode";
    case ST_EVENT: return "EventMode";
    case ST_CONT: return "ContinuousTimeMode";
    case ST_STEP: return S->fmi_version == 2 ? "StepComplete" : "StepMode";
    case ST_TERMINATED: return "Terminated";
    case ST_ERROR: return "Error";
    default: return "?";
    }
}

int glue_allowed(glue_instance *S, const char *fn, int mask) {
    if (!S) return 0; /* nothing to log through */
    if (S->state & mask) return 1;
    glue_fail(S, "%s: not allowed in state %s", fn, glue_state_name(S));
    return 0;
}

int glue_require_type(glue_instance *S, const char *fn, glue_interface type) {
    if (S->type == type) return 1;
    glue_fail(S, "%s: only for %s instances, this one is %s", fn,
              type == GLUE_MODEL_EXCHANGE ? "Model Exchange" : "Co-Simulation",
              S->type == GLUE_MODEL_EXCHANGE ? "Model Exchange" : "Co-Simulation");
    return 0;
}

void glue_reset(glue_instance *S) {
    memcpy(S->v, model_variable_start, sizeof model_variable_start);
    S->cache_valid = 0;
    S->fresh = 0;
    S->time = S->v[VR_time];
    S->stop_time = 0.0;
    S->stop_time_defined = 0;
    S->h_stable = 0.0;          /* set when initialization ends */
    S->h_stable_why[0] = '\0';
    S->state = ST_INSTANTIATED;
}

glue_instance *glue_new(const char *fn, const char *instance_name, const char *token, int type,
                        int fmi_version, int logging_on, const glue_logger *L) {
    glue_instance *S;
    size_t len;
    if (!instance_name || !*instance_name) {
        glue_log_to(L, GLUE_ERROR, "%s: instanceName must be a non-empty string", fn);
        return NULL;
    }
    if (!token || strcmp(token, INSTANTIATION_TOKEN) != 0) {
        glue_log_to(L, GLUE_ERROR,
                    "%s: instantiation token '%s' does not match '%s' of this binary: "
                    "modelDescription.xml and binary are from different builds",
                    fn, token ? token : "(null)", INSTANTIATION_TOKEN);
        return NULL;
    }
    if (type != GLUE_MODEL_EXCHANGE && type != GLUE_CO_SIMULATION) {
        glue_log_to(L, GLUE_ERROR, "%s: unknown interface type %d requested", fn, type);
        return NULL;
    }
    len = strlen(instance_name);
    S = calloc(1, sizeof *S);
    if (S) S->instance_name = malloc(len + 1);
    if (!S || !S->instance_name) {
        free(S);
        glue_log_to(L, GLUE_ERROR, "%s: out of memory", fn);
        return NULL;
    }
    memcpy(S->instance_name, instance_name, len + 1);
    S->log = *L;
    S->log.instance_name = S->instance_name;
    S->type = (glue_interface)type;
    S->fmi_version = fmi_version;
    S->debug_logging = logging_on != 0;
    glue_reset(S);
    glue_debug(S, "%s: %s instance of %s created", fn,
               S->type == GLUE_MODEL_EXCHANGE ? "Model Exchange" : "Co-Simulation",
               MODEL_IDENTIFIER_STRING);
    return S;
}

void glue_free(glue_instance *S) {
    if (!S) return;
    free(S->instance_name);
    free(S);
}

glue_status glue_set_debug_logging(glue_instance *S, const char *fn, int on, size_t n,
                                   const char *const categories[]) {
    size_t i;
    int all = n == 0;
    glue_status status = GLUE_OK;
    if (n > 0 && !categories) return glue_fail(S, "%s: categories is NULL", fn);
    for (i = 0; i < n; i++) {
        const char *c = categories[i];
        if (c && strcmp(c, "logAll") == 0) {
            all = 1;
        } else if (!c || (strcmp(c, "logStatusError") != 0 && strcmp(c, "logStatusWarning") != 0)) {
            /* An unknown category must not stop a simulation. */
            glue_log(S, GLUE_WARNING, "%s: unknown log category '%s' ignored", fn, c ? c : "(null)");
            status = GLUE_WARNING;
        }
    }
    /* Errors and warnings are logged regardless, so only "logAll" (the
     * debug messages) is really switchable. */
    S->debug_logging = on && all;
    return status;
}

glue_status glue_setup(glue_instance *S, const char *fn, double start, int stop_defined,
                       double stop) {
    if (!isfinite(start)) return glue_fail(S, "%s: startTime = %g is not finite", fn, start);
    if (stop_defined && !(stop >= start))
        return glue_fail(S, "%s: stopTime = %g is before startTime = %g", fn, stop, start);
    S->time = S->v[VR_time] = start;
    S->fresh = 0;
    S->stop_time_defined = stop_defined != 0;
    S->stop_time = stop;
    return GLUE_OK;
}

/* Brings every calculated variable up to date with states, time, inputs
 * and parameters, so that whatever an importer reads is consistent.
 * Returns the value reference of the first value that is not finite, or -1. */
static void ensure_cache(glue_instance *S) {
    if (S->cache_valid) return;
    model_precompute(S->v);
    S->cache_valid = 1;
}

static int refresh(glue_instance *S) {
    unsigned int r;
    ensure_cache(S);
    S->v[VR_time] = S->time;
    model_derivatives(S->v);
    model_outputs(S->v);
    for (r = 0; r < N_VARIABLES; r++)
        if (!isfinite(S->v[r])) return (int)r;
    S->fresh = 1;
    return -1;
}

/* The FMU never hands out NaN or infinity with an OK status. */
static glue_status refresh_checked(glue_instance *S, const char *fn) {
    const int bad = refresh(S);
    if (bad < 0) return GLUE_OK;
    return glue_fail(S, "%s: '%s' (vr %d) = %g at t=%.15g is not finite", fn, model_variable_names[bad], bad,
                     S->v[bad], S->time);
}

glue_status glue_exit_init(glue_instance *S, const char *fn) {
    char buf[GLUE_MSG_MAX - 64];
    const char *msg = model_check(S->v, buf, sizeof buf);
    if (!msg) msg = model_check_physical(S->v, buf, sizeof buf);
    if (msg) return glue_fail(S, "%s: %s", fn, msg);
    if (refresh_checked(S, fn) != GLUE_OK) return GLUE_ERROR;
    S->h_stable = model_stable_substep(S->v, S->h_stable_why, sizeof S->h_stable_why);
    glue_debug(S, "%s: RK4 substeps up to %.6g s are stable (%s)", fn, S->h_stable, S->h_stable_why);
    S->state = S->type == GLUE_MODEL_EXCHANGE ? ST_EVENT : ST_STEP;
    glue_debug(S, "%s: initialized at t=%g, now in %s", fn, S->time, glue_state_name(S));
    return GLUE_OK;
}

static int check_vr(glue_instance *S, const char *fn, unsigned int vr) {
    if (vr < N_VARIABLES) return 1;
    glue_fail(S, "%s: unknown value reference %u", fn, vr);
    return 0;
}

glue_status glue_get_real(glue_instance *S, const char *fn, const unsigned int vr[], size_t nvr,
                          double value[]) {
    size_t i;
    if (nvr == 0) return GLUE_OK;
    if (!vr || !value) return glue_fail(S, "%s: vr[] or value[] is NULL", fn);
    for (i = 0; i < nvr; i++)
        if (!check_vr(S, fn, vr[i])) return GLUE_ERROR;
    /* right after a step everything is already current: no second evaluation */
    if (!S->fresh && refresh_checked(S, fn) != GLUE_OK) return GLUE_ERROR;
    for (i = 0; i < nvr; i++) value[i] = S->v[vr[i]];
    return GLUE_OK;
}

glue_status glue_set_real(glue_instance *S, const char *fn, const unsigned int vr[], size_t nvr,
                          const double value[]) {
    size_t i;
    if (nvr == 0) return GLUE_OK;
    if (!vr || !value) return glue_fail(S, "%s: vr[] or value[] is NULL", fn);
    /* Everything is checked before anything is stored, so a refused call
     * leaves all variables as they were. */
    for (i = 0; i < nvr; i++) {
        unsigned int r = vr[i];
        if (!check_vr(S, fn, r)) return GLUE_ERROR;
        switch (model_variable_settable[r]) {
        case SET_BEFORE_INIT:
            if (S->state & (ST_INSTANTIATED | ST_INIT)) break;
            return glue_fail(S, "%s: '%s' (vr %u) can only be set before initialization ends, not in state %s",
                             fn, model_variable_names[r], r, glue_state_name(S));
        case SET_ANYTIME:
            if (S->state & (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP)) break;
            return glue_fail(S, "%s: '%s' (vr %u) cannot be set in state %s", fn,
                             model_variable_names[r], r, glue_state_name(S));
        default:
            return glue_fail(S, "%s: '%s' (vr %u) cannot be set", fn, model_variable_names[r], r);
        }
        if (!isfinite(value[i]))
            return glue_fail(S, "%s: '%s' (vr %u) = %g is not finite", fn, model_variable_names[r], r,
                             value[i]);
        /* softseg's own driver writes all inputs in one call; a Boolean then must be 0 or 1 */
        if (model_variable_boolean[r] && value[i] != 0.0 && value[i] != 1.0)
            return glue_fail(S, "%s: '%s' (vr %u) is a Boolean: %g is neither 0 nor 1", fn,
                             model_variable_names[r], r, value[i]);
    }
    for (i = 0; i < nvr; i++) {
        S->v[vr[i]] = value[i];
        if (model_variable_settable[vr[i]] == SET_BEFORE_INIT) S->cache_valid = 0;
    }
    S->fresh = 0;
    return GLUE_OK;
}

glue_status glue_bool_vrs(glue_instance *S, const char *fn, const unsigned int vr[], size_t nvr,
                          const void *value, int set) {
    size_t i;
    if (nvr == 0) return GLUE_OK;
    if (!vr || !value) return glue_fail(S, "%s: vr[] or value[] is NULL", fn);
    for (i = 0; i < nvr; i++) {
        const unsigned int r = vr[i];
        if (r >= N_VARIABLES)
            return glue_fail(S, "%s: unknown value reference %u", fn, r);
        if (!model_variable_boolean[r])
            return glue_fail(S, "%s: '%s' (vr %u) is not of type Boolean", fn, model_variable_names[r], r);
        if (set && model_variable_settable[r] != SET_ANYTIME)
            return glue_fail(S, "%s: '%s' (vr %u) cannot be set", fn, model_variable_names[r], r);
    }
    if (!set && !S->fresh && refresh_checked(S, fn) != GLUE_OK) return GLUE_ERROR;
    return GLUE_OK;
}

int glue_bool_value(const glue_instance *S, unsigned int vr) { return S->v[vr] > 0.5; }

void glue_bool_store(glue_instance *S, unsigned int vr, int value) {
    S->v[vr] = value ? 1.0 : 0.0;
    S->fresh = 0;
}

glue_status glue_no_vars(glue_instance *S, const char *fn, const char *type, size_t nvr,
                         const unsigned int vr[]) {
    if (nvr == 0) return GLUE_OK;
    if (!vr) return glue_fail(S, "%s: vr[] is NULL", fn);
    if (vr[0] < N_VARIABLES)
        return glue_fail(S, "%s: '%s' (vr %u) is not of type %s", fn, model_variable_names[vr[0]], vr[0],
                         type);
    return glue_fail(S, "%s: unknown value reference %u (this FMU has no %s variables)", fn, vr[0], type);
}

glue_status glue_unsupported(glue_instance *S, const char *fn, const char *why) {
    return glue_fail(S, "%s: not supported (%s)", fn, why);
}

glue_status glue_set_time(glue_instance *S, const char *fn, double t) {
    if (!isfinite(t)) return glue_fail(S, "%s: time = %g is not finite", fn, t);
    S->time = S->v[VR_time] = t;
    S->fresh = 0;
    return GLUE_OK;
}

static int check_nx(glue_instance *S, const char *fn, const void *p, size_t n, size_t expected) {
    if (n != expected) {
        glue_fail(S, "%s: called with %zu elements, the FMU has %zu", fn, n, expected);
        return 0;
    }
    if (n > 0 && !p) {
        glue_fail(S, "%s: array argument is NULL", fn);
        return 0;
    }
    return 1;
}

glue_status glue_set_states(glue_instance *S, const char *fn, const double x[], size_t nx) {
    size_t i;
    if (!check_nx(S, fn, x, nx, N_STATES)) return GLUE_ERROR;
    for (i = 0; i < nx; i++)
        if (!isfinite(x[i]))
            return glue_fail(S, "%s: state '%s' (vr %u) = %g is not finite", fn,
                             model_variable_names[model_state_vr[i]], model_state_vr[i], x[i]);
    for (i = 0; i < nx; i++) S->v[model_state_vr[i]] = x[i];
    S->fresh = 0;
    return GLUE_OK;
}

glue_status glue_get_states(glue_instance *S, const char *fn, double x[], size_t nx) {
    size_t i;
    if (!check_nx(S, fn, x, nx, N_STATES)) return GLUE_ERROR;
    for (i = 0; i < nx; i++) x[i] = S->v[model_state_vr[i]];
    return GLUE_OK;
}

glue_status glue_get_derivatives(glue_instance *S, const char *fn, double dx[], size_t nx) {
    size_t i;
    if (!check_nx(S, fn, dx, nx, N_STATES)) return GLUE_ERROR;
    ensure_cache(S);
    S->v[VR_time] = S->time;
    model_derivatives(S->v);
    for (i = 0; i < nx; i++) {
        unsigned int r = model_derivative_vr[i];
        dx[i] = S->v[r];
        /* A solver fed NaN fails far from the cause; stop here instead. */
        if (!isfinite(dx[i]))
            return glue_fail(S, "%s: '%s' (vr %u) = %g at t=%.15g is not finite", fn,
                             model_variable_names[r], r, dx[i], S->time);
    }
    return GLUE_OK;
}

glue_status glue_get_nominals(glue_instance *S, const char *fn, double x[], size_t nx) {
    size_t i;
    if (!check_nx(S, fn, x, nx, N_STATES)) return GLUE_ERROR;
    for (i = 0; i < nx; i++) x[i] = model_state_nominal[i];
    return GLUE_OK;
}

glue_status glue_get_event_indicators(glue_instance *S, const char *fn, double z[], size_t ni) {
    return check_nx(S, fn, z, ni, N_EVENT_INDICATORS) ? GLUE_OK : GLUE_ERROR;
}

/* dx = f(t, x), with the model reading everything else from S->v. */
static void eval(glue_instance *S, double t, const double *x, double *dx) {
    size_t i;
    S->v[VR_time] = t;
    for (i = 0; i < N_STATES; i++) S->v[model_state_vr[i]] = x[i];
    model_derivatives(S->v);
    for (i = 0; i < N_STATES; i++) dx[i] = S->v[model_derivative_vr[i]];
}

static void put_states(glue_instance *S, const double *x) {
    size_t i;
    for (i = 0; i < N_STATES; i++) S->v[model_state_vr[i]] = x[i];
}

glue_status glue_do_step(glue_instance *S, const char *fn, double t, double h) {
    const double h_max = S->v[VR_H_MAX];
    double nd, dt;
    size_t n, step, i;
    if (!(h > 0.0) || !isfinite(h))
        return glue_fail(S, "%s: communicationStepSize = %g must be positive and finite", fn, h);
    if (!isfinite(t) || !same_time(t, S->time))
        return glue_fail(S, "%s: currentCommunicationPoint = %.17g is not the FMU's time %.17g", fn, t,
                         S->time);
    if (S->stop_time_defined && t + h > S->stop_time && !same_time(t + h, S->stop_time))
        return glue_fail(S, "%s: step to t=%.17g goes past stopTime = %.17g", fn, t + h, S->stop_time);
    if (!(h_max > 0.0) || !isfinite(h_max))
        return glue_fail(S, "%s: '%s' (vr %u) = %g must be positive and finite", fn,
                         model_variable_names[VR_H_MAX], (unsigned int)VR_H_MAX, h_max);
    /* The factor keeps h = n*h_max from turning into n+1 substeps through
     * rounding of the division. */
    nd = ceil(h / h_max * (1.0 - 1e-12));
    if (nd < 1.0) nd = 1.0;
    if (nd > 1e9)
        return glue_fail(S, "%s: step of %g s would need %.0f substeps of %s = %g s", fn, h, nd,
                         model_variable_names[VR_H_MAX], h_max);
    n = (size_t)nd;
    dt = h / (double)n;
    /* Beyond the limit RK4 amplifies the stiffest mode every substep: the result would be numbers,
     * finite for a while and OK by status, but not the plant's (docs/model.md, "RK4 stability"). */
    if (!(dt <= S->h_stable))
        return glue_fail(S, "%s: RK4 substep %.6g s (h = %g s in %zu) exceeds the stability limit %.6g s of "
                         "the linearised plant, %s: lower %s or the stiffness", fn, dt, h, n, S->h_stable,
                         S->h_stable_why, model_variable_names[VR_H_MAX]);
    glue_debug(S, "%s: t=%.15g h=%g in %zu RK4 substeps of %g", fn, t, h, n, dt);

    ensure_cache(S);
    S->fresh = 0;
    for (i = 0; i < N_STATES; i++) S->x0[i] = S->x[i] = S->v[model_state_vr[i]];
    for (step = 0; step < n; step++) {
        /* From t each time, not accumulated, so rounding does not drift. */
        const double ts = t + (double)step * dt;
        double *k1 = S->k[0], *k2 = S->k[1], *k3 = S->k[2], *k4 = S->k[3];
        eval(S, ts, S->x, k1);
        for (i = 0; i < N_STATES; i++) S->xs[i] = S->x[i] + 0.5 * dt * k1[i];
        eval(S, ts + 0.5 * dt, S->xs, k2);
        for (i = 0; i < N_STATES; i++) S->xs[i] = S->x[i] + 0.5 * dt * k2[i];
        eval(S, ts + 0.5 * dt, S->xs, k3);
        for (i = 0; i < N_STATES; i++) S->xs[i] = S->x[i] + dt * k3[i];
        eval(S, ts + dt, S->xs, k4);
        for (i = 0; i < N_STATES; i++) S->x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        for (i = 0; i < N_STATES; i++) {
            if (isfinite(S->x[i])) continue;
            {
                const double bad = S->x[i];
                /* Leave the instance as it was before the call, so the
                 * values an importer reads for diagnosis are meaningful. */
                put_states(S, S->x0);
                S->time = t;
                (void)refresh(S);
                return glue_fail(S, "%s: state '%s' became %g at t=%.15g", fn,
                                 model_variable_names[model_state_vr[i]], bad, ts + dt);
            }
        }
    }
    /* A state decaying towards 0 (a chamber commanded to 0 psi) turns subnormal after about a
     * minute and makes every later step twice as slow; below DBL_MIN it is 0 for any purpose. */
    for (i = 0; i < N_STATES; i++)
        if (fpclassify(S->x[i]) == FP_SUBNORMAL) S->x[i] = 0.0;
    put_states(S, S->x);
    S->time = t + h;
    {
        const int bad = refresh(S);
        if (bad >= 0) {
            const double value = S->v[bad];
            put_states(S, S->x0);
            S->time = t;
            (void)refresh(S);
            return glue_fail(S, "%s: '%s' (vr %d) became %g at t=%.15g", fn, model_variable_names[bad], bad,
                             value, t + h);
        }
    }
    return GLUE_OK;
}

/* ---- FMU states ---------------------------------------------------------- */

static void snapshot_take(const glue_instance *S, glue_snapshot *Z) {
    memcpy(Z->v, S->v, sizeof Z->v);
    Z->cache_valid = S->cache_valid;
    Z->fresh = S->fresh;
    Z->time = S->time;
    Z->stop_time = S->stop_time;
    Z->stop_time_defined = S->stop_time_defined;
    Z->state = S->state;
    Z->h_stable = S->h_stable;
    memcpy(Z->h_stable_why, S->h_stable_why, sizeof Z->h_stable_why);
    Z->type = (int)S->type;
    Z->fmi_version = S->fmi_version;
}

static void snapshot_restore(glue_instance *S, const glue_snapshot *Z) {
    memcpy(S->v, Z->v, sizeof S->v);
    S->cache_valid = Z->cache_valid;
    S->fresh = Z->fresh;
    S->time = Z->time;
    S->stop_time = Z->stop_time;
    S->stop_time_defined = Z->stop_time_defined;
    S->state = Z->state;
    S->h_stable = Z->h_stable;
    memcpy(S->h_stable_why, Z->h_stable_why, sizeof S->h_stable_why);
}

glue_status glue_get_fmu_state(glue_instance *S, const char *fn, void **state) {
    glue_snapshot *Z;
    if (!state) return glue_fail(S, "%s: FMUstate pointer is NULL", fn);
    Z = (glue_snapshot *)*state;
    if (!Z) {
        Z = (glue_snapshot *)calloc(1, sizeof *Z);
        if (!Z) return glue_fail(S, "%s: out of memory", fn);
        *state = Z;
    }
    snapshot_take(S, Z);
    return GLUE_OK;
}

glue_status glue_set_fmu_state(glue_instance *S, const char *fn, const void *state) {
    const glue_snapshot *Z = (const glue_snapshot *)state;
    if (!Z) return glue_fail(S, "%s: FMUstate is NULL", fn);
    if (Z->type != (int)S->type || Z->fmi_version != S->fmi_version)
        return glue_fail(S, "%s: the state is of an FMI %d %s instance, this one is FMI %d %s", fn, Z->fmi_version,
                         Z->type == GLUE_MODEL_EXCHANGE ? "Model Exchange" : "Co-Simulation", S->fmi_version,
                         S->type == GLUE_MODEL_EXCHANGE ? "Model Exchange" : "Co-Simulation");
    snapshot_restore(S, Z);
    glue_debug(S, "%s: restored the state at t=%.17g (%s)", fn, S->time, glue_state_name(S));
    return GLUE_OK;
}

glue_status glue_free_fmu_state(glue_instance *S, const char *fn, void **state) {
    (void)S;
    (void)fn;
    if (!state) return GLUE_OK; /* FMI 3: NULL is a no-op */
    free(*state);
    *state = NULL;
    return GLUE_OK;
}

/* Serialized layout: the doubles in this machine's format (a state moves between instances of the same
 * binary), the ints as 4 little-endian bytes:
 *   8 bytes  magic "SSEGST1\0"
 *   8 bytes  the double 1.0/3.0: refuses a state written with another byte order or double format
 *   64 bytes instantiation token, NUL padded: refuses a state of another build
 *   4 bytes  N_VALUES
 *   then the doubles time, stop_time, h_stable, v[N_VALUES]; the ints cache_valid, fresh,
 *   stop_time_defined, state, type, fmi_version; and the text h_stable_why. */
#define SER_MAGIC "SSEGST1"
#define SER_TOKEN_BYTES 64
#define SER_WHY_BYTES sizeof(((glue_snapshot *)0)->h_stable_why)

typedef char token_fits_the_serialized_header[sizeof INSTANTIATION_TOKEN <= SER_TOKEN_BYTES ? 1 : -1];

size_t glue_serialized_size(void) {
    return 8 + sizeof(double) + SER_TOKEN_BYTES + 4 + (3 + N_VALUES) * sizeof(double) + 6 * 4 + SER_WHY_BYTES;
}

static char *put(char *p, const void *x, size_t n) {
    memcpy(p, x, n);
    return p + n;
}

static const char *take(const char *p, void *x, size_t n) {
    memcpy(x, p, n);
    return p + n;
}

static char *put_int(char *p, int x) {
    const unsigned long u = (unsigned long)(long)x;
    unsigned char b[4];
    b[0] = (unsigned char)(u & 0xffUL);
    b[1] = (unsigned char)((u >> 8) & 0xffUL);
    b[2] = (unsigned char)((u >> 16) & 0xffUL);
    b[3] = (unsigned char)((u >> 24) & 0xffUL);
    return put(p, b, 4);
}

static const char *take_int(const char *p, int *x) {
    unsigned char b[4];
    unsigned long u;
    p = take(p, b, 4);
    u = (unsigned long)b[0] | (unsigned long)b[1] << 8 | (unsigned long)b[2] << 16 | (unsigned long)b[3] << 24;
    *x = u & 0x80000000UL ? -(int)(0xffffffffUL - u) - 1 : (int)u;
    return p;
}

static void padded_token(char token[SER_TOKEN_BYTES]) {
    memset(token, 0, SER_TOKEN_BYTES);
    memcpy(token, INSTANTIATION_TOKEN, sizeof INSTANTIATION_TOKEN);
}

glue_status glue_serialized_state_size(glue_instance *S, const char *fn, const void *state, size_t *size) {
    if (!state || !size) return glue_fail(S, "%s: FMUstate or size is NULL", fn);
    *size = glue_serialized_size();
    return GLUE_OK;
}

glue_status glue_serialize_fmu_state(glue_instance *S, const char *fn, const void *state, char out[],
                                     size_t size) {
    const glue_snapshot *Z = (const glue_snapshot *)state;
    const double third = 1.0 / 3.0;
    char magic[8] = SER_MAGIC, token[SER_TOKEN_BYTES];
    char *p = out;
    if (!Z || !out) return glue_fail(S, "%s: FMUstate or the byte array is NULL", fn);
    if (size != glue_serialized_size())
        return glue_fail(S, "%s: the byte array has %lu bytes, a state has %lu", fn, (unsigned long)size,
                         (unsigned long)glue_serialized_size());
    padded_token(token);
    p = put(p, magic, 8);
    p = put(p, &third, sizeof third);
    p = put(p, token, SER_TOKEN_BYTES);
    p = put_int(p, N_VALUES);
    p = put(p, &Z->time, sizeof Z->time);
    p = put(p, &Z->stop_time, sizeof Z->stop_time);
    p = put(p, &Z->h_stable, sizeof Z->h_stable);
    p = put(p, Z->v, sizeof Z->v);
    p = put_int(p, Z->cache_valid);
    p = put_int(p, Z->fresh);
    p = put_int(p, Z->stop_time_defined);
    p = put_int(p, Z->state);
    p = put_int(p, Z->type);
    p = put_int(p, Z->fmi_version);
    (void)put(p, Z->h_stable_why, SER_WHY_BYTES);
    return GLUE_OK;
}

static int is_known_state(int st) {
    return st == ST_INSTANTIATED || st == ST_INIT || st == ST_EVENT || st == ST_CONT || st == ST_STEP ||
           st == ST_TERMINATED || st == ST_ERROR;
}

glue_status glue_deserialize_fmu_state(glue_instance *S, const char *fn, const char in[], size_t size,
                                       void **state) {
    glue_snapshot Z;
    char magic[8], token[SER_TOKEN_BYTES], expected[SER_TOKEN_BYTES];
    double third;
    int n_values;
    const char *p = in;
    if (!in || !state) return glue_fail(S, "%s: the byte array or FMUstate pointer is NULL", fn);
    if (size != glue_serialized_size())
        return glue_fail(S, "%s: %lu bytes are not a state of this FMU (it has %lu)", fn, (unsigned long)size,
                         (unsigned long)glue_serialized_size());
    p = take(p, magic, 8);
    p = take(p, &third, sizeof third);
    p = take(p, token, SER_TOKEN_BYTES);
    p = take_int(p, &n_values);
    padded_token(expected);
    if (memcmp(magic, SER_MAGIC, sizeof SER_MAGIC) != 0)
        return glue_fail(S, "%s: the bytes are not a serialized softseg FMU state", fn);
    if (third != 1.0 / 3.0)
        return glue_fail(S, "%s: the state was written on a machine with another byte order", fn);
    if (memcmp(token, expected, SER_TOKEN_BYTES) != 0 || n_values != N_VALUES)
        return glue_fail(S, "%s: the state is of another build (token '%.63s', this one %s)", fn, token,
                         INSTANTIATION_TOKEN);
    p = take(p, &Z.time, sizeof Z.time);
    p = take(p, &Z.stop_time, sizeof Z.stop_time);
    p = take(p, &Z.h_stable, sizeof Z.h_stable);
    p = take(p, Z.v, sizeof Z.v);
    p = take_int(p, &Z.cache_valid);
    p = take_int(p, &Z.fresh);
    p = take_int(p, &Z.stop_time_defined);
    p = take_int(p, &Z.state);
    p = take_int(p, &Z.type);
    p = take_int(p, &Z.fmi_version);
    (void)take(p, Z.h_stable_why, SER_WHY_BYTES);
    Z.h_stable_why[SER_WHY_BYTES - 1] = '\0';
    if (!is_known_state(Z.state)) return glue_fail(S, "%s: the state names an unknown mode %d", fn, Z.state);
    if (!*state) {
        *state = malloc(sizeof Z);
        if (!*state) return glue_fail(S, "%s: out of memory", fn);
    }
    memcpy(*state, &Z, sizeof Z);
    return GLUE_OK;
}
