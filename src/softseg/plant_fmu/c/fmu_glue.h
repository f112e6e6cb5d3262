/*
 * Version-independent core of the FMU: one instance struct, the state
 * machine bookkeeping, logging, variable access and the fixed-step RK4
 * integrator.  fmi2_functions.c and fmi3_functions.c are thin adapters on
 * top of it (exactly one of them is linked into a binary), so the rules that
 * both standards share are written only once.
 */
#ifndef SOFTSEG_FMU_GLUE_H
#define SOFTSEG_FMU_GLUE_H

#include <stddef.h>

#include "model.h"

#if N_STATES < 1
#error "the glue integrates a state vector: N_STATES must be at least 1"
#endif
#if N_EVENT_INDICATORS != 0
#error "model.h has no function computing event indicators: N_EVENT_INDICATORS must be 0"
#endif

/* Same numeric values as fmi2Status and fmi3Status, so the adapters can cast. */
typedef enum {
    GLUE_OK = 0,
    GLUE_WARNING = 1,
    GLUE_DISCARD = 2,
    GLUE_ERROR = 3,
    GLUE_FATAL = 4
} glue_status;

typedef enum { GLUE_MODEL_EXCHANGE = 0, GLUE_CO_SIMULATION = 1 } glue_interface;

#if defined(__GNUC__)
#define GLUE_PRINTF(f, a) __attribute__((format(printf, f, a)))
#else
#define GLUE_PRINTF(f, a)
#endif

/* Longest message handed to a logger; longer ones are cut. */
#define GLUE_MSG_MAX 1024

/* Bits, so that the adapters can state the allowed states of a call as a
 * mask.  FMI 2 CS "stepComplete" and FMI 3 CS "Step Mode" share ST_STEP.
 * ST_ERROR exists only in FMI 2; FMI 3 sends a failed instance to
 * Terminated.  No function here can return Discard or run asynchronously,
 * so FMI 2's stepInProgress/stepFailed/stepCanceled are never entered. */
enum {
    ST_INSTANTIATED = 1 << 0,
    ST_INIT = 1 << 1,
    ST_EVENT = 1 << 2,
    ST_CONT = 1 << 3,
    ST_STEP = 1 << 4,
    ST_TERMINATED = 1 << 5,
    ST_ERROR = 1 << 6
};
#define ST_ANY (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP | ST_TERMINATED | ST_ERROR)

/* Where messages go: the environment's callback and what it needs besides
 * the text.  emit is written by the adapter because the two standards'
 * logger signatures differ; it casts fn back to the real callback type. */
typedef struct glue_logger glue_logger;
typedef void (*glue_emit_fn)(const glue_logger *L, glue_status status, const char *category,
                             const char *message);
struct glue_logger {
    glue_emit_fn emit;
    void (*fn)(void);
    void *env;
    const char *instance_name;
};

/* What a simulation's future depends on: everything an FMU state must capture (get/set FMU state copy
 * exactly this; serialization writes it field by field).  The RK4 work vectors are not part of it:
 * every step fills them before reading them. */
typedef struct glue_snapshot {
    double v[N_VALUES];    /* every variable, indexed by value reference, then the model's cache */
    int cache_valid;       /* v[N_VARIABLES..] matches the parameters */
    int fresh;             /* calculated variables match states, inputs and time */
    double time;           /* instance time; v[VR_time] mirrors it */
    double stop_time;
    int stop_time_defined;
    int state;             /* one ST_* bit */
    /* RK4 stability limit of the substep [s] (model_stable_substep), fixed when initialization ends
     * since every parameter it depends on is fixed then; and what limits it. */
    double h_stable;
    char h_stable_why[160];
    /* not restored but checked: a state only goes back into an instance of the same kind */
    int type;              /* glue_interface */
    int fmi_version;
} glue_snapshot;

typedef struct glue_instance {
    double v[N_VALUES];    /* every variable, indexed by value reference, then the model's cache */
    int cache_valid;       /* v[N_VARIABLES..] matches the parameters */
    int fresh;             /* calculated variables match states, inputs and time */
    double time;           /* instance time; v[VR_time] mirrors it */
    double stop_time;
    int stop_time_defined;
    int state;             /* one ST_* bit */
    glue_interface type;
    int fmi_version;       /* 2 or 3: state names and the error state differ */
    int debug_logging;
    char *instance_name;
    glue_logger log;
    /* RK4 stability limit of the substep [s] (model_stable_substep), fixed when initialization ends
     * since every parameter it depends on is fixed then; and what limits it. */
    double h_stable;
    char h_stable_why[160];
    /* RK4 work vectors live here rather than on the stack, whose size the
     * host chooses, because N_STATES is the model's to decide. */
    double x0[N_STATES], x[N_STATES], xs[N_STATES], k[4][N_STATES];
} glue_instance;

/* type < 0 means the importer asked for an interface type that does not
 * exist; glue_new then logs and returns NULL like for any other refusal. */
glue_instance *glue_new(const char *fn, const char *instance_name, const char *token, int type,
                        int fmi_version, int logging_on, const glue_logger *L);
void glue_free(glue_instance *S);
void glue_reset(glue_instance *S);

/* Errors and warnings always reach the logger; debug text only while
 * debug logging is on. */
void glue_log(const glue_instance *S, glue_status status, const char *fmt, ...) GLUE_PRINTF(3, 4);
void glue_log_to(const glue_logger *L, glue_status status, const char *fmt, ...) GLUE_PRINTF(3, 4);
#define glue_debug(S, ...) \
    do { if ((S)->debug_logging) glue_log((S), GLUE_OK, __VA_ARGS__); } while (0)

/* Logs, moves the instance into its error state, returns GLUE_ERROR. */
glue_status glue_fail(glue_instance *S, const char *fmt, ...) GLUE_PRINTF(2, 3);

/* 1 if the call may proceed; otherwise logs, fails the instance (if any)
 * and returns 0. */
int glue_allowed(glue_instance *S, const char *fn, int mask);
int glue_require_type(glue_instance *S, const char *fn, glue_interface type);
const char *glue_state_name(const glue_instance *S);
glue_status glue_set_debug_logging(glue_instance *S, const char *fn, int on, size_t n,
                                   const char *const categories[]);

glue_status glue_setup(glue_instance *S, const char *fn, double start, int stop_defined,
                       double stop);
glue_status glue_exit_init(glue_instance *S, const char *fn);
glue_status glue_get_real(glue_instance *S, const char *fn, const unsigned int vr[],
                          size_t nvr, double value[]);
glue_status glue_set_real(glue_instance *S, const char *fn, const unsigned int vr[],
                          size_t nvr, const double value[]);
/* Booleans: glue_bool_vrs checks the call (every vr a Boolean; with set, settable in this state; without,
 * the outputs refreshed); then glue_bool_value / glue_bool_store read and write the 0.0 / 1.0 of v[]. */
glue_status glue_bool_vrs(glue_instance *S, const char *fn, const unsigned int vr[], size_t nvr,
                          const void *value, int set);
int glue_bool_value(const glue_instance *S, unsigned int vr);
void glue_bool_store(glue_instance *S, unsigned int vr, int value);
/* For the types this FMU has no variables of: only nvr == 0 succeeds. */
glue_status glue_no_vars(glue_instance *S, const char *fn, const char *type, size_t nvr,
                         const unsigned int vr[]);
glue_status glue_unsupported(glue_instance *S, const char *fn, const char *why);

glue_status glue_set_time(glue_instance *S, const char *fn, double t);
glue_status glue_set_states(glue_instance *S, const char *fn, const double x[], size_t nx);
glue_status glue_get_states(glue_instance *S, const char *fn, double x[], size_t nx);
glue_status glue_get_derivatives(glue_instance *S, const char *fn, double dx[], size_t nx);
glue_status glue_get_nominals(glue_instance *S, const char *fn, double x[], size_t nx);
glue_status glue_get_event_indicators(glue_instance *S, const char *fn, double z[], size_t ni);

glue_status glue_do_step(glue_instance *S, const char *fn, double t, double h);

/* FMU states (FMI 2 fmi2FMUstate, FMI 3 fmi3FMUState) are glue_snapshot pointers.  get allocates a new
 * one when *state is NULL and overwrites it otherwise; set restores one (mode included); free releases
 * and NULLs it.  The serialized form is a fixed-size byte string: a header naming the format, the
 * byte order and this build's instantiation token, then the snapshot's fields (docs/fmu.md). */
glue_status glue_get_fmu_state(glue_instance *S, const char *fn, void **state);
glue_status glue_set_fmu_state(glue_instance *S, const char *fn, const void *state);
glue_status glue_free_fmu_state(glue_instance *S, const char *fn, void **state);
size_t glue_serialized_size(void);
glue_status glue_serialized_state_size(glue_instance *S, const char *fn, const void *state, size_t *size);
glue_status glue_serialize_fmu_state(glue_instance *S, const char *fn, const void *state, char out[],
                                     size_t size);
glue_status glue_deserialize_fmu_state(glue_instance *S, const char *fn, const char in[], size_t size,
                                       void **state);

#endif
