/*
 * FMI 3.0 adapter: every function of fmi3Functions.h, on top of fmu_glue.
 * Allowed states follow the FMI 3.0 state machines (2.3 common states,
 * 3.2 Model Exchange, 4.2 Co-Simulation); any call returning fmi3Error
 * leaves the instance in Terminated, as 2.3.1 requires.
 * Capability flags the modelDescription must match: canGetAndSetFMUState and
 * canSerializeFMUState true; hasEventMode, providesDirectionalDerivatives,
 * providesAdjointDerivatives, providesPerElementDependencies,
 * providesIntermediateUpdate, providesEvaluateDiscreteStates and
 * canReturnEarlyAfterIntermediateUpdate false, maxOutputDerivativeOrder 0,
 * no ScheduledExecution element, no clocks, no structural parameters.
 */
#include "fmi3Functions.h"
#include "fmu_glue.h"

/* The glue takes value references as unsigned int. */
typedef char glue_vr_is_fmi3_vr[sizeof(fmi3ValueReference) == sizeof(unsigned int) ? 1 : -1];
#define VRS(vr) ((const unsigned int *)(vr))

#define M_GET (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP | ST_TERMINATED)
#define M_SET_FLOAT (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONT | ST_STEP)
/* Variables of the other types would be discrete: not settable in
 * Continuous-Time Mode. */
#define M_SET_OTHER (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_STEP)
#define M_ME_EVAL (ST_INIT | ST_EVENT | ST_CONT | ST_TERMINATED)

#define BEGIN(name, mask)                               \
    glue_instance *const S = (glue_instance *)instance; \
    if (!glue_allowed(S, name, mask)) return fmi3Error
#define ME_ONLY(name) \
    if (!glue_require_type(S, name, GLUE_MODEL_EXCHANGE)) return fmi3Error
#define CS_ONLY(name) \
    if (!glue_require_type(S, name, GLUE_CO_SIMULATION)) return fmi3Error

static void emit3(const glue_logger *L, glue_status status, const char *category, const char *message) {
    ((fmi3LogMessageCallback)L->fn)(L->env, (fmi3Status)status, category, message);
}

static glue_logger make_logger(fmi3String instanceName, fmi3InstanceEnvironment env,
                               fmi3LogMessageCallback logMessage) {
    glue_logger L;
    L.emit = emit3;
    L.fn = (void (*)(void))logMessage; /* NULL is allowed: then nothing is logged */
    L.env = env;
    L.instance_name = instanceName ? instanceName : "?";
    return L;
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    BEGIN("fmi3SetDebugLogging", ST_ANY);
    return (fmi3Status)glue_set_debug_logging(S, "fmi3SetDebugLogging", loggingOn, nCategories,
                                              categories);
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    const glue_logger L = make_logger(instanceName, instanceEnvironment, logMessage);
    (void)resourcePath;
    (void)visible;
    return glue_new("fmi3InstantiateModelExchange", instanceName, instantiationToken,
                    GLUE_MODEL_EXCHANGE, 3, loggingOn, &L);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    const glue_logger L = make_logger(instanceName, instanceEnvironment, logMessage);
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed; /* doStep never returns early, so either answer is fine */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* never called: providesIntermediateUpdate is false */
    /* 2.3.1: eventModeUsed may only be true if hasEventMode is; it is not. */
    if (eventModeUsed) {
        glue_log_to(&L, GLUE_ERROR,
                    "fmi3InstantiateCoSimulation: eventModeUsed = true, but this FMU has no event mode");
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        glue_log_to(&L, GLUE_ERROR,
                    "fmi3InstantiateCoSimulation: %zu required intermediate variables, but no variable "
                    "has intermediateUpdate = true",
                    nRequiredIntermediateVariables);
        return NULL;
    }
    return glue_new("fmi3InstantiateCoSimulation", instanceName, instantiationToken,
                    GLUE_CO_SIMULATION, 3, loggingOn, &L);
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    const glue_logger L = make_logger(instanceName, instanceEnvironment, logMessage);
    (void)instantiationToken;
    (void)resourcePath;
    (void)visible;
    (void)loggingOn;
    (void)clockUpdate;
    (void)lockPreemption;
    (void)unlockPreemption;
    glue_log_to(&L, GLUE_ERROR, "fmi3InstantiateScheduledExecution: not supported (no ScheduledExecution interface)");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { glue_free((glue_instance *)instance); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    BEGIN("fmi3EnterInitializationMode", ST_INSTANTIATED);
    (void)toleranceDefined; /* fixed-step RK4 has no use for a tolerance */
    (void)tolerance;
    if (glue_setup(S, "fmi3EnterInitializationMode", startTime, stopTimeDefined, stopTime) != GLUE_OK)
        return fmi3Error;
    S->state = ST_INIT;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN("fmi3ExitInitializationMode", ST_INIT);
    return (fmi3Status)glue_exit_init(S, "fmi3ExitInitializationMode");
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    BEGIN("fmi3EnterEventMode", ST_CONT | ST_STEP);
    if (S->type == GLUE_CO_SIMULATION)
        return (fmi3Status)glue_fail(S, "fmi3EnterEventMode: the instance was created with eventModeUsed = false");
    S->state = ST_EVENT;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN("fmi3Terminate", ST_EVENT | ST_CONT | ST_STEP);
    S->state = ST_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN("fmi3Reset", ST_ANY);
    glue_reset(S);
    return fmi3OK;
}

static int scalar_count(glue_instance *S, const char *fn, size_t nvr, size_t nValues) {
    if (nvr == nValues) return 1;
    glue_fail(S, "%s: %zu values for %zu value references, but every variable is a scalar", fn, nValues, nvr);
    return 0;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3GetFloat64", M_GET);
    if (!scalar_count(S, "fmi3GetFloat64", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)glue_get_real(S, "fmi3GetFloat64", VRS(valueReferences), nValueReferences, values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    BEGIN("fmi3SetFloat64", M_SET_FLOAT);
    if (!scalar_count(S, "fmi3SetFloat64", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)glue_set_real(S, "fmi3SetFloat64", VRS(valueReferences), nValueReferences, values);
}

/* Every variable but obstacle_present (a Boolean) is a Float64: the other types exist only with nvr == 0. */
#define NO_VARS(name, type, T, mask)                                                              \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference valueReferences[],           \
                    size_t nValueReferences, T values[], size_t nValues) {                       \
        BEGIN(#name, mask);                                                                       \
        (void)values;                                                                             \
        (void)nValues;                                                                            \
        return (fmi3Status)glue_no_vars(S, #name, type, nValueReferences, VRS(valueReferences)); \
    }
#define NO_VARS_GET_SET(type, T)                                  \
    NO_VARS(fmi3Get##type, #type, T, M_GET)                       \
    NO_VARS(fmi3Set##type, #type, const T, (type##_SET_MASK))
#define Float32_SET_MASK M_SET_FLOAT
#define Int8_SET_MASK M_SET_OTHER
#define UInt8_SET_MASK M_SET_OTHER
#define Int16_SET_MASK M_SET_OTHER
#define UInt16_SET_MASK M_SET_OTHER
#define Int32_SET_MASK M_SET_OTHER
#define UInt32_SET_MASK M_SET_OTHER
#define Int64_SET_MASK M_SET_OTHER
#define UInt64_SET_MASK M_SET_OTHER
#define Boolean_SET_MASK M_SET_OTHER
#define String_SET_MASK M_SET_OTHER
NO_VARS_GET_SET(Float32, fmi3Float32)
NO_VARS_GET_SET(Int8, fmi3Int8)
NO_VARS_GET_SET(UInt8, fmi3UInt8)
NO_VARS_GET_SET(Int16, fmi3Int16)
NO_VARS_GET_SET(UInt16, fmi3UInt16)
NO_VARS_GET_SET(Int32, fmi3Int32)
NO_VARS_GET_SET(UInt32, fmi3UInt32)
NO_VARS_GET_SET(Int64, fmi3Int64)
NO_VARS_GET_SET(UInt64, fmi3UInt64)

/* obstacle_present is a Boolean (discrete input): not settable in continuous-time mode (M_SET_OTHER). */
fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    size_t i;
    BEGIN("fmi3GetBoolean", M_GET);
    if (!scalar_count(S, "fmi3GetBoolean", nValueReferences, nValues)) return fmi3Error;
    if (glue_bool_vrs(S, "fmi3GetBoolean", VRS(valueReferences), nValueReferences, values, 0) != GLUE_OK)
        return fmi3Error;
    for (i = 0; i < nValueReferences; i++) values[i] = glue_bool_value(S, valueReferences[i]) ? fmi3True : fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    size_t i;
    BEGIN("fmi3SetBoolean", M_SET_OTHER);
    if (!scalar_count(S, "fmi3SetBoolean", nValueReferences, nValues)) return fmi3Error;
    if (glue_bool_vrs(S, "fmi3SetBoolean", VRS(valueReferences), nValueReferences, values, 1) != GLUE_OK)
        return fmi3Error;
    for (i = 0; i < nValueReferences; i++) glue_bool_store(S, valueReferences[i], values[i] ? 1 : 0);
    return fmi3OK;
}
NO_VARS_GET_SET(String, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    BEGIN("fmi3GetBinary", M_GET);
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return (fmi3Status)glue_no_vars(S, "fmi3GetBinary", "Binary", nValueReferences, VRS(valueReferences));
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[],
                         size_t nValues) {
    BEGIN("fmi3SetBinary", M_SET_OTHER);
    (void)valueSizes;
    (void)values;
    (void)nValues;
    return (fmi3Status)glue_no_vars(S, "fmi3SetBinary", "Binary", nValueReferences, VRS(valueReferences));
}

/* There are no clocks, so every clock call names an unknown clock unless it
 * names none; no state makes such a call meaningful, so none is checked. */
#define NO_CLOCKS(name, params, ...)                                                                \
    fmi3Status name params {                                                                        \
        BEGIN(#name, ST_ANY);                                                                       \
        __VA_ARGS__;                                                                                \
        return (fmi3Status)glue_no_vars(S, #name, "Clock", nValueReferences, VRS(valueReferences)); \
    }
#define CLOCK_ARGS fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences
NO_CLOCKS(fmi3GetClock, (CLOCK_ARGS, fmi3Clock values[]), (void)values)
NO_CLOCKS(fmi3SetClock, (CLOCK_ARGS, const fmi3Clock values[]), (void)values)
NO_CLOCKS(fmi3GetIntervalDecimal, (CLOCK_ARGS, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]),
          (void)intervals; (void)qualifiers)
NO_CLOCKS(fmi3GetIntervalFraction,
          (CLOCK_ARGS, fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]),
          (void)counters; (void)resolutions; (void)qualifiers)
NO_CLOCKS(fmi3GetShiftDecimal, (CLOCK_ARGS, fmi3Float64 shifts[]), (void)shifts)
NO_CLOCKS(fmi3GetShiftFraction, (CLOCK_ARGS, fmi3UInt64 counters[], fmi3UInt64 resolutions[]),
          (void)counters; (void)resolutions)
NO_CLOCKS(fmi3SetIntervalDecimal, (CLOCK_ARGS, const fmi3Float64 intervals[]), (void)intervals)
NO_CLOCKS(fmi3SetIntervalFraction, (CLOCK_ARGS, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]),
          (void)counters; (void)resolutions)
NO_CLOCKS(fmi3SetShiftDecimal, (CLOCK_ARGS, const fmi3Float64 shifts[]), (void)shifts)
NO_CLOCKS(fmi3SetShiftFraction, (CLOCK_ARGS, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]),
          (void)counters; (void)resolutions)

/* Functions behind capability flags that are false in the modelDescription. */
#define UNSUPPORTED(name, why, params, ...)                  \
    fmi3Status name params {                                 \
        glue_instance *const S = (glue_instance *)instance;  \
        __VA_ARGS__;                                         \
        if (!S) return fmi3Error;                            \
        return (fmi3Status)glue_unsupported(S, #name, why);  \
    }
UNSUPPORTED(fmi3GetNumberOfVariableDependencies, "providesPerElementDependencies is false",
            (fmi3Instance instance, fmi3ValueReference valueReference, size_t *nDependencies),
            (void)valueReference; (void)nDependencies)
UNSUPPORTED(fmi3GetVariableDependencies, "providesPerElementDependencies is false",
            (fmi3Instance instance, fmi3ValueReference dependent, size_t elementIndicesOfDependent[],
             fmi3ValueReference independents[], size_t elementIndicesOfIndependents[],
             fmi3DependencyKind dependencyKinds[], size_t nDependencies),
            (void)dependent; (void)elementIndicesOfDependent; (void)independents;
            (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies)
/* FMU states: everything the instance's future depends on (fmu_glue.h, docs/fmu.md). */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3GetFMUState", ST_ANY);
    return (fmi3Status)glue_get_fmu_state(S, "fmi3GetFMUState", (void **)FMUState);
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    BEGIN("fmi3SetFMUState", ST_ANY);
    return (fmi3Status)glue_set_fmu_state(S, "fmi3SetFMUState", FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN("fmi3FreeFMUState", ST_ANY);
    return (fmi3Status)glue_free_fmu_state(S, "fmi3FreeFMUState", (void **)FMUState);
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    BEGIN("fmi3SerializedFMUStateSize", ST_ANY);
    return (fmi3Status)glue_serialized_state_size(S, "fmi3SerializedFMUStateSize", FMUState, size);
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    BEGIN("fmi3SerializeFMUState", ST_ANY);
    return (fmi3Status)glue_serialize_fmu_state(S, "fmi3SerializeFMUState", FMUState, (char *)serializedState,
                                                size);
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    BEGIN("fmi3DeserializeFMUState", ST_ANY);
    return (fmi3Status)glue_deserialize_fmu_state(S, "fmi3DeserializeFMUState", (const char *)serializedState,
                                                  size, (void **)FMUState);
}
#define DERIVATIVE_ARGS                                                                           \
    fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,                 \
        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed, \
        fmi3Float64 sensitivity[], size_t nSensitivity
#define DERIVATIVE_UNUSED                                                                  \
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; \
    (void)sensitivity; (void)nSensitivity
UNSUPPORTED(fmi3GetDirectionalDerivative, "providesDirectionalDerivatives is false", (DERIVATIVE_ARGS),
            DERIVATIVE_UNUSED)
UNSUPPORTED(fmi3GetAdjointDerivative, "providesAdjointDerivatives is false", (DERIVATIVE_ARGS),
            DERIVATIVE_UNUSED)
UNSUPPORTED(fmi3EnterConfigurationMode, "there are no structural parameters", (fmi3Instance instance), (void)0)
UNSUPPORTED(fmi3ExitConfigurationMode, "there are no structural parameters", (fmi3Instance instance), (void)0)
UNSUPPORTED(fmi3EvaluateDiscreteStates, "providesEvaluateDiscreteStates is false", (fmi3Instance instance),
            (void)0)
UNSUPPORTED(fmi3ActivateModelPartition, "there is no ScheduledExecution interface",
            (fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime),
            (void)clockReference; (void)activationTime)

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime) {
    BEGIN("fmi3UpdateDiscreteStates", ST_EVENT);
    /* The model is purely continuous: an event never changes anything. */
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = fmi3False;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

/* ---- Model Exchange ---------------------------------------------------- */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    BEGIN("fmi3EnterContinuousTimeMode", ST_EVENT);
    ME_ONLY("fmi3EnterContinuousTimeMode");
    S->state = ST_CONT;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    BEGIN("fmi3CompletedIntegratorStep", ST_CONT);
    ME_ONLY("fmi3CompletedIntegratorStep");
    (void)noSetFMUStatePriorToCurrentPoint;
    if (enterEventMode) *enterEventMode = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    BEGIN("fmi3SetTime", ST_EVENT | ST_CONT);
    ME_ONLY("fmi3SetTime");
    return (fmi3Status)glue_set_time(S, "fmi3SetTime", time);
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN("fmi3SetContinuousStates", ST_CONT);
    ME_ONLY("fmi3SetContinuousStates");
    return (fmi3Status)glue_set_states(S, "fmi3SetContinuousStates", continuousStates, nContinuousStates);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    BEGIN("fmi3GetContinuousStateDerivatives", M_ME_EVAL);
    ME_ONLY("fmi3GetContinuousStateDerivatives");
    return (fmi3Status)glue_get_derivatives(S, "fmi3GetContinuousStateDerivatives", derivatives,
                                            nContinuousStates);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    BEGIN("fmi3GetEventIndicators", M_ME_EVAL);
    ME_ONLY("fmi3GetEventIndicators");
    return (fmi3Status)glue_get_event_indicators(S, "fmi3GetEventIndicators", eventIndicators, nEventIndicators);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN("fmi3GetContinuousStates", M_ME_EVAL);
    ME_ONLY("fmi3GetContinuousStates");
    return (fmi3Status)glue_get_states(S, "fmi3GetContinuousStates", continuousStates, nContinuousStates);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    BEGIN("fmi3GetNominalsOfContinuousStates", M_ME_EVAL);
    ME_ONLY("fmi3GetNominalsOfContinuousStates");
    return (fmi3Status)glue_get_nominals(S, "fmi3GetNominalsOfContinuousStates", nominals, nContinuousStates);
}

static fmi3Status get_count(glue_instance *S, const char *fn, size_t *n, size_t value) {
    if (!n) return (fmi3Status)glue_fail(S, "%s: argument is NULL", fn);
    *n = value;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    BEGIN("fmi3GetNumberOfEventIndicators", ST_ANY);
    ME_ONLY("fmi3GetNumberOfEventIndicators");
    return get_count(S, "fmi3GetNumberOfEventIndicators", nEventIndicators, N_EVENT_INDICATORS);
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    BEGIN("fmi3GetNumberOfContinuousStates", ST_ANY);
    ME_ONLY("fmi3GetNumberOfContinuousStates");
    return get_count(S, "fmi3GetNumberOfContinuousStates", nContinuousStates, N_STATES);
}

/* ---- Co-Simulation ----------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    /* Only reachable from Event Mode, which a CS instance never enters
     * because eventModeUsed is refused at instantiation. */
    BEGIN("fmi3EnterStepMode", ST_EVENT);
    CS_ONLY("fmi3EnterStepMode");
    S->state = ST_STEP;
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    BEGIN("fmi3GetOutputDerivatives", ST_STEP | ST_TERMINATED);
    CS_ONLY("fmi3GetOutputDerivatives");
    (void)valueReferences;
    (void)orders;
    (void)values;
    (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    return (fmi3Status)glue_unsupported(S, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder is 0");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    glue_status status;
    BEGIN("fmi3DoStep", ST_STEP);
    CS_ONLY("fmi3DoStep");
    (void)noSetFMUStatePriorToCurrentPoint;
    status = glue_do_step(S, "fmi3DoStep", currentCommunicationPoint, communicationStepSize);
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    /* On failure the step was undone, so the last good time is the start. */
    if (lastSuccessfulTime) *lastSuccessfulTime = S->time;
    return (fmi3Status)status;
}
