/*
 * The contract between the generic FMI glue (fmu_glue.c, fmi2_functions.c,
 * fmi3_functions.c -- model-agnostic, written once) and one model
 * (model.c plus the generated model_config.[ch] and segment_equations.[ch]).
 *
 * Every FMU variable is a Float64 (FMI 2: Real) held in one array v[] indexed
 * by its value reference.  Value reference 0 is the independent variable
 * "time"; the glue keeps v[0] equal to the instance time.
 */
#ifndef SOFTSEG_MODEL_H
#define SOFTSEG_MODEL_H

#include <stddef.h>

/* When a variable may be set, as the FMI state machines allow it. */
#define SET_NEVER 0       /* independent variable, calculated outputs, locals  */
#define SET_BEFORE_INIT 1 /* fixed parameters, start values of states (initial="exact") */
#define SET_ANYTIME 2     /* inputs: instantiated, initialization, step complete,
                             event and continuous-time mode */

#include "generated/model_config.h" /* generated from softseg/plant_fmu/variables.py */

/* model_config.h defines:
 *   MODEL_IDENTIFIER, MODEL_IDENTIFIER_STRING, INSTANTIATION_TOKEN (string)
 *   N_VARIABLES, N_STATES, N_EVENT_INDICATORS (0 for this model)
 *   N_VALUES        length of v[]: the variables, then N_CACHE slots that
 *                   model_precompute() fills from the parameters
 *   VR_<name> for every variable (VR_time == 0)
 *   VR_H_MAX        value reference of the RK4 substep limit parameter [s]
 * model_config.c (generated) defines the tables below and model_check().
 */
extern const char *const model_variable_names[N_VARIABLES];
extern const double model_variable_start[N_VARIABLES];
extern const unsigned char model_variable_settable[N_VARIABLES]; /* SET_* above */
extern const unsigned char model_variable_boolean[N_VARIABLES];  /* 1: a Boolean, stored as 0.0 / 1.0 */
extern const unsigned int model_state_vr[N_STATES];      /* x[i] = v[model_state_vr[i]] */
extern const unsigned int model_derivative_vr[N_STATES]; /* dx[i] = v[model_derivative_vr[i]] */
extern const double model_state_nominal[N_STATES];     /* the states' nominal values (variables.py) */

/* Checks parameters and start values before the model leaves initialization.
 * Returns NULL when valid; otherwise writes a one-line message naming the
 * variable and its value into buf and returns buf. */
const char *model_check(const double *v, char *buf, size_t size);

/* Fills v[N_VARIABLES .. N_VALUES) from the parameters; the glue calls it
 * whenever a parameter may have changed, before the next evaluation. */
void model_precompute(double *v);

/* Reads states, parameters and inputs from v and writes the derivative
 * variables (model_derivative_vr) into v. */
void model_derivatives(double *v);

/* Computes every calculated output (tip position, contact torque, ...) from
 * the states, parameters and inputs in v, and writes it into v. */
void model_outputs(double *v);

/* Physical plausibility beyond model_check's bounds (hand-written in model.c,
 * the same table as softseg/plant_fmu/limits.py): NULL when valid, otherwise a
 * one-line message naming the parameter and its value, written into buf. */
const char *model_check_physical(const double *v, char *buf, size_t size);

/* The largest fixed RK4 substep [s] that is stable for the plant linearised
 * at its stiffest operating points (docs/model.md, "RK4 stability"); v must
 * hold valid parameters and the cache (model_precompute).  Writes a short
 * description of the limiting mode into why. */
double model_stable_substep(const double *v, char *why, size_t size);

#endif
