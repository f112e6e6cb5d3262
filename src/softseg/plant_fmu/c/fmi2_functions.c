/*
 * FMI 2.0 adapter: every function of fmi2Functions.h, on top of fmu_glue.
 * Allowed states follow the FMI 2.0.4 tables for Model Exchange (3.2.3) and
 * Co-Simulation (4.2.4).  Capability flags the modelDescription must match:
 * canGetAndSetFMUstate and canSerializeFMUstate true; providesDirectionalDerivative
 * and canInterpolateInputs false, maxOutputDerivativeOrder 0,
 * canRunAsynchronuously false.
 */
#include "fmi2Functions.h"
#include "fmu_glue.h"

/* The glue takes value references as unsigned int. */
typedef char glue_vr_is_fmi2_vr[sizeof(fmi2ValueReference) == sizeof(unsigned int) ? 1 : -1];

/* Error: "retrieved values are usable for debugging only" (footnote 7). */
#define M_GET (ST_INIT | ST_EVENT | ST_CONT | ST_STEP | ST_TERMINATED | ST_ERROR)
#define M_SET_REAL (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP)
#define M_SET_OTHER (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_STEP)

#define BEGIN(name, mask)                     \
    glue_instance *const S = (glue_instance *)c; \
    if (!glue_allowed(S, name, mask)) return fmi2Error
#define ME_ONLY(name) \
    if (!glue_require_type(S, name, GLUE_MODEL_EXCHANGE)) return fmi2Error
#define CS_ONLY(name) \
    if (!glue_require_type(S, name, GLUE_CO_SIMULATION)) return fmi2Error

/* The FMI 2 logger is printf-like (the message is a format for the
 * variadic arguments), so a '%' in a variable name must be escaped. */
static void emit2(const glue_logger *L, glue_status status, const char *category, const char *message) {
    char escaped[2 * GLUE_MSG_MAX];
    size_t i = 0;
    for (; *message && i + 2 < sizeof escaped; message++) {
        if (*message == '%') escaped[i++] = '%';
        escaped[i++] = *message;
    }
    escaped[i] = '\0';
    ((fmi2CallbackLogger)L->fn)(L->env, L->instance_name, (fmi2Status)status, category, escaped);
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    BEGIN("fmi2SetDebugLogging", ST_ANY);
    return (fmi2Status)glue_set_debug_logging(S, "fmi2SetDebugLogging", loggingOn, nCategories,
                                              categories);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    glue_logger L;
    int type;
    (void)fmuResourceLocation;
    (void)visible;
    /* Without a logger there is no way to say why; the standard requires one. */
    if (!functions || !functions->logger) return NULL;
    L.emit = emit2;
    L.fn = (void (*)(void))functions->logger;
    L.env = functions->componentEnvironment;
    L.instance_name = instanceName ? instanceName : "?";
    type = fmuType == fmi2ModelExchange   ? GLUE_MODEL_EXCHANGE
           : fmuType == fmi2CoSimulation ? GLUE_CO_SIMULATION
                                         : -1;
    if (type < 0) {
        glue_log_to(&L, GLUE_ERROR, "fmi2Instantiate: unknown interface type %d requested", (int)fmuType);
        return NULL;
    }
    return glue_new("fmi2Instantiate", instanceName, fmuGUID, type, 2, loggingOn, &L);
}

void fmi2FreeInstance(fmi2Component c) { glue_free((glue_instance *)c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN("fmi2SetupExperiment", ST_INSTANTIATED);
    (void)toleranceDefined; /* fixed-step RK4 has no use for a tolerance */
    (void)tolerance;
    return (fmi2Status)glue_setup(S, "fmi2SetupExperiment", startTime, stopTimeDefined, stopTime);
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN("fmi2EnterInitializationMode", ST_INSTANTIATED);
    S->state = ST_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN("fmi2ExitInitializationMode", ST_INIT);
    return (fmi2Status)glue_exit_init(S, "fmi2ExitInitializationMode");
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN("fmi2Terminate", ST_EVENT | ST_CONT | ST_STEP);
    S->state = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN("fmi2Reset", ST_ANY);
    glue_reset(S);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    BEGIN("fmi2GetReal", M_GET);
    return (fmi2Status)glue_get_real(S, "fmi2GetReal", vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    BEGIN("fmi2SetReal", M_SET_REAL);
    return (fmi2Status)glue_set_real(S, "fmi2SetReal", vr, nvr, value);
}

/* Every variable is a Real: the other types exist only with nvr == 0. */
#define NO_VARS(name, type, qual, mask)                                                   \
    fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, qual value[]) { \
        BEGIN(#name, mask);                                                               \
        (void)value;                                                                      \
        return (fmi2Status)glue_no_vars(S, #name, type, nvr, vr);                         \
    }
NO_VARS(fmi2GetInteger, "Integer", fmi2Integer, M_GET)
NO_VARS(fmi2GetString, "String", fmi2String, M_GET)
NO_VARS(fmi2SetInteger, "Integer", const fmi2Integer, M_SET_OTHER)

/* obstacle_present is a Boolean (discrete input): not settable in continuous-time mode (M_SET_OTHER). */
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    size_t i;
    BEGIN("fmi2GetBoolean", M_GET);
    if (glue_bool_vrs(S, "fmi2GetBoolean", vr, nvr, value, 0) != GLUE_OK) return fmi2Error;
    for (i = 0; i < nvr; i++) value[i] = glue_bool_value(S, vr[i]) ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    size_t i;
    BEGIN("fmi2SetBoolean", M_SET_OTHER);
    if (glue_bool_vrs(S, "fmi2SetBoolean", vr, nvr, value, 1) != GLUE_OK) return fmi2Error;
    for (i = 0; i < nvr; i++) glue_bool_store(S, vr[i], value[i] != fmi2False);
    return fmi2OK;
}
NO_VARS(fmi2SetString, "String", const fmi2String, M_SET_OTHER)

/* Functions behind capability flags that are false in the modelDescription. */
#define UNSUPPORTED(name, why, params, ...)          \
    fmi2Status name params {                         \
        glue_instance *const S = (glue_instance *)c; \
        __VA_ARGS__;                                 \
        if (!S) return fmi2Error;                    \
        return (fmi2Status)glue_unsupported(S, #name, why); \
    }
/* FMU states: everything the instance's future depends on (fmu_glue.h, docs/fmu.md). */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2GetFMUstate", ST_ANY);
    return (fmi2Status)glue_get_fmu_state(S, "fmi2GetFMUstate", (void **)FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN("fmi2SetFMUstate", ST_ANY);
    return (fmi2Status)glue_set_fmu_state(S, "fmi2SetFMUstate", FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN("fmi2FreeFMUstate", ST_ANY);
    return (fmi2Status)glue_free_fmu_state(S, "fmi2FreeFMUstate", (void **)FMUstate);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN("fmi2SerializedFMUstateSize", ST_ANY);
    return (fmi2Status)glue_serialized_state_size(S, "fmi2SerializedFMUstateSize", FMUstate, size);
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size) {
    BEGIN("fmi2SerializeFMUstate", ST_ANY);
    return (fmi2Status)glue_serialize_fmu_state(S, "fmi2SerializeFMUstate", FMUstate, serializedState, size);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN("fmi2DeSerializeFMUstate", ST_ANY);
    return (fmi2Status)glue_deserialize_fmu_state(S, "fmi2DeSerializeFMUstate", serializedState, size,
                                                  (void **)FMUstate);
}

UNSUPPORTED(fmi2GetDirectionalDerivative, "providesDirectionalDerivative is false",
            (fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
             const fmi2ValueReference vKnown_ref[], size_t nKnown, const fmi2Real dvKnown[],
             fmi2Real dvUnknown[]),
            (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown;
            (void)dvUnknown)

/* ---- Model Exchange ---------------------------------------------------- */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    BEGIN("fmi2EnterEventMode", ST_EVENT | ST_CONT);
    ME_ONLY("fmi2EnterEventMode");
    S->state = ST_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    BEGIN("fmi2NewDiscreteStates", ST_EVENT);
    ME_ONLY("fmi2NewDiscreteStates");
    if (!eventInfo) return (fmi2Status)glue_fail(S, "fmi2NewDiscreteStates: eventInfo is NULL");
    /* The model is purely continuous: an event never changes anything. */
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    BEGIN("fmi2EnterContinuousTimeMode", ST_EVENT);
    ME_ONLY("fmi2EnterContinuousTimeMode");
    S->state = ST_CONT;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    BEGIN("fmi2CompletedIntegratorStep", ST_CONT);
    ME_ONLY("fmi2CompletedIntegratorStep");
    (void)noSetFMUStatePriorToCurrentPoint;
    if (enterEventMode) *enterEventMode = fmi2False;
    if (terminateSimulation) *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    BEGIN("fmi2SetTime", ST_EVENT | ST_CONT);
    ME_ONLY("fmi2SetTime");
    return (fmi2Status)glue_set_time(S, "fmi2SetTime", time);
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    BEGIN("fmi2SetContinuousStates", ST_CONT);
    ME_ONLY("fmi2SetContinuousStates");
    return (fmi2Status)glue_set_states(S, "fmi2SetContinuousStates", x, nx);
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    BEGIN("fmi2GetDerivatives", ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetDerivatives");
    return (fmi2Status)glue_get_derivatives(S, "fmi2GetDerivatives", derivatives, nx);
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    BEGIN("fmi2GetEventIndicators", ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetEventIndicators");
    return (fmi2Status)glue_get_event_indicators(S, "fmi2GetEventIndicators", eventIndicators, ni);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    BEGIN("fmi2GetContinuousStates", ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetContinuousStates");
    return (fmi2Status)glue_get_states(S, "fmi2GetContinuousStates", x, nx);
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    BEGIN("fmi2GetNominalsOfContinuousStates",
          ST_INSTANTIATED | ST_EVENT | ST_CONT | ST_TERMINATED | ST_ERROR);
    ME_ONLY("fmi2GetNominalsOfContinuousStates");
    return (fmi2Status)glue_get_nominals(S, "fmi2GetNominalsOfContinuousStates", x_nominal, nx);
}

/* ---- Co-Simulation ----------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN("fmi2SetRealInputDerivatives", ST_INSTANTIATED | ST_INIT | ST_STEP);
    CS_ONLY("fmi2SetRealInputDerivatives");
    (void)vr;
    (void)order;
    (void)value;
    if (nvr == 0) return fmi2OK;
    return (fmi2Status)glue_unsupported(S, "fmi2SetRealInputDerivatives", "canInterpolateInputs is false");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN("fmi2GetRealOutputDerivatives", ST_STEP | ST_TERMINATED | ST_ERROR);
    CS_ONLY("fmi2GetRealOutputDerivatives");
    (void)vr;
    (void)order;
    (void)value;
    if (nvr == 0) return fmi2OK;
    return (fmi2Status)glue_unsupported(S, "fmi2GetRealOutputDerivatives", "maxOutputDerivativeOrder is 0");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN("fmi2DoStep", ST_STEP);
    CS_ONLY("fmi2DoStep");
    (void)noSetFMUStatePriorToCurrentPoint;
    return (fmi2Status)glue_do_step(S, "fmi2DoStep", currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    /* doStep never returns fmi2Pending, so stepInProgress is never entered
     * and this is always an illegal call. */
    BEGIN("fmi2CancelStep", 0);
    return fmi2Error;
}

/* Only the status kinds that make sense without asynchronous steps have an
 * answer; "a status that cannot be retrieved" is fmi2Discard (4.2.3). */
#define STATUS_BEGIN(name)                     \
    BEGIN(name, ST_STEP | ST_TERMINATED);      \
    CS_ONLY(name);                             \
    if (!value) return (fmi2Status)glue_fail(S, name ": value is NULL")

static fmi2Status no_such_status(glue_instance *S, const char *fn, fmi2StatusKind s) {
    glue_debug(S, "%s: status kind %d is not provided", fn, (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    STATUS_BEGIN("fmi2GetStatus");
    return no_such_status(S, "fmi2GetStatus", s);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    STATUS_BEGIN("fmi2GetRealStatus");
    if (s != fmi2LastSuccessfulTime) return no_such_status(S, "fmi2GetRealStatus", s);
    *value = S->time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    STATUS_BEGIN("fmi2GetIntegerStatus");
    return no_such_status(S, "fmi2GetIntegerStatus", s);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    STATUS_BEGIN("fmi2GetBooleanStatus");
    if (s != fmi2Terminated) return no_such_status(S, "fmi2GetBooleanStatus", s);
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    STATUS_BEGIN("fmi2GetStringStatus");
    return no_such_status(S, "fmi2GetStringStatus", s);
}
