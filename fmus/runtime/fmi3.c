/* Generic FMI 3.0 wrapper (Co-Simulation and Model Exchange) over the model interface of model.h.
   Built without FMI3_FUNCTION_PREFIX: the library exports plain fmi3... symbols. */

#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "model.h"

static void fmi3_log(ModelInstance *m, Status status, const char *category, const char *message)
{
    fmi3LogMessageCallback log = (fmi3LogMessageCallback)m->log_callback;
    if (log != NULL) {
        log((fmi3InstanceEnvironment)m->environment, (fmi3Status)status, category, message);
    }
}

#define INSTANCE(name, allowed)                                    \
    ModelInstance *m = (ModelInstance *)instance;                  \
    if (m == NULL) return fmi3Error;                               \
    if (!instance_allowed(m, name, (allowed))) return fmi3Error

#define ANY_MODE (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_EVENT | \
                  MODE_CONTINUOUS | MODE_TERMINATED | MODE_ERROR)
#define SETTABLE (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_EVENT | MODE_CONTINUOUS)

#ifdef CS_ONLY
#define ME_ONLY(name)                                                                  \
    log_error(m, name ": this FMU supports Co-Simulation only.");                      \
    return fmi3Error
#else
#define ME_ONLY(name) (void)0
#endif

static fmi3Status result(ModelInstance *m, Status status)
{
    if (status >= STATUS_ERROR) {
        m->mode = MODE_ERROR;
    }
    return (fmi3Status)status;
}

static bool scalar_counts(ModelInstance *m, const char *function, size_t nvr, size_t nValues)
{
    if (nvr != nValues) {
        log_error(m, "%s: %zu values for %zu value references (all variables are scalars).",
                  function, nValues, nvr);
        return false;
    }
    return true;
}

/* ---- inquire, instantiate, free ------------------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[])
{
    INSTANCE("fmi3SetDebugLogging", ANY_MODE);
    (void)nCategories;
    (void)categories;
    m->logging_on = loggingOn;
    return fmi3OK;
}

static fmi3Instance instantiate(fmi3String instanceName, InterfaceType type,
                                fmi3String instantiationToken, fmi3Boolean loggingOn,
                                fmi3InstanceEnvironment instanceEnvironment,
                                fmi3LogMessageCallback logMessage)
{
    ModelInstance *m = instance_create(instanceName, type, instantiationToken, loggingOn,
                                       instanceEnvironment, NULL, fmi3_log);
    if (m != NULL) {
        m->log_callback = (void (*)(void))logMessage;
    }
    if (m == NULL && logMessage != NULL) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3Instantiate failed: wrong instantiationToken (expected " INSTANTIATION_TOKEN
                   "), unsupported interface type or out of memory.");
    }
    return (fmi3Instance)m;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage)
{
    (void)resourcePath;
    (void)visible;
    return instantiate(instanceName, INTERFACE_ME, instantiationToken, loggingOn,
                       instanceEnvironment, logMessage);
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible,
                                         fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate)
{
    ModelInstance *m;
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables;
    (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    m = (ModelInstance *)instantiate(instanceName, INTERFACE_CS, instantiationToken, loggingOn,
                                     instanceEnvironment, logMessage);
    if (m != NULL) {
        m->event_mode_used = eventModeUsed;
    }
    return (fmi3Instance)m;
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption)
{
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage != NULL) {
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: Scheduled Execution is not supported.");
    }
    (void)instanceName;
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance)
{
    instance_free((ModelInstance *)instance);
}

/* ---- initialization, termination, reset ----------------------------------------------------- */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime)
{
    INSTANCE("fmi3EnterInitializationMode", MODE_INSTANTIATED);
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    m->start_time = startTime;
    m->time = startTime;
    m->mode = MODE_INITIALIZATION;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance)
{
    Status status;
    INSTANCE("fmi3ExitInitializationMode", MODE_INITIALIZATION);
    status = instance_exit_initialization(m);
    if (status >= STATUS_ERROR) {
        return result(m, status);
    }
    if (m->interface_type == INTERFACE_CS && !m->event_mode_used) {
        m->mode = MODE_STEP;
    } else {
        m->mode = MODE_EVENT;
    }
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance)
{
    INSTANCE("fmi3EnterEventMode", MODE_STEP | MODE_CONTINUOUS | MODE_EVENT);
    if (m->interface_type == INTERFACE_CS && !m->event_mode_used) {
        log_error(m, "fmi3EnterEventMode: instantiated with eventModeUsed = false.");
        return fmi3Error;
    }
    m->mode = MODE_EVENT;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance)
{
    INSTANCE("fmi3Terminate", MODE_STEP | MODE_EVENT | MODE_CONTINUOUS | MODE_ERROR);
    m->mode = MODE_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance)
{
    bool event_mode_used;
    INSTANCE("fmi3Reset", ANY_MODE);
    event_mode_used = m->event_mode_used;
    instance_reset(m);
    m->event_mode_used = event_mode_used;
    return fmi3OK;
}

/* ---- getting and setting values ------------------------------------------------------------- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues)
{
    INSTANCE("fmi3GetFloat64", ANY_MODE);
    if (!scalar_counts(m, "fmi3GetFloat64", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)instance_get_real(m, "fmi3GetFloat64", valueReferences, nValueReferences,
                                         values);
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Int32 values[], size_t nValues)
{
    INSTANCE("fmi3GetInt32", ANY_MODE);
    if (!scalar_counts(m, "fmi3GetInt32", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)instance_get_integer(m, "fmi3GetInt32", valueReferences, nValueReferences,
                                            (int *)values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues)
{
    INSTANCE("fmi3SetFloat64", SETTABLE);
    if (!scalar_counts(m, "fmi3SetFloat64", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)instance_set_real(m, "fmi3SetFloat64", valueReferences, nValueReferences,
                                         values);
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Int32 values[], size_t nValues)
{
    INSTANCE("fmi3SetInt32", SETTABLE);
    if (!scalar_counts(m, "fmi3SetInt32", nValueReferences, nValues)) return fmi3Error;
    return (fmi3Status)instance_set_integer(m, "fmi3SetInt32", valueReferences, nValueReferences,
                                            (const int *)values);
}

/* The models have no variables of the other types: any non-empty request is an error. */
#define NO_VARIABLES_OF_TYPE(function, ctype, qualifier)                                           \
    fmi3Status function(fmi3Instance instance, const fmi3ValueReference valueReferences[],       \
                        size_t nValueReferences, qualifier ctype values[], size_t nValues)       \
    {                                                                                            \
        INSTANCE(#function, ANY_MODE);                                                           \
        (void)valueReferences;                                                                   \
        (void)values;                                                                            \
        (void)nValues;                                                                           \
        if (nValueReferences == 0) return fmi3OK;                                                \
        log_error(m, #function ": the model has no variables of this type.");                    \
        return fmi3Error;                                                                        \
    }

NO_VARIABLES_OF_TYPE(fmi3GetFloat32, fmi3Float32, )
NO_VARIABLES_OF_TYPE(fmi3GetInt8, fmi3Int8, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt8, fmi3UInt8, )
NO_VARIABLES_OF_TYPE(fmi3GetInt16, fmi3Int16, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt16, fmi3UInt16, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt32, fmi3UInt32, )
NO_VARIABLES_OF_TYPE(fmi3GetInt64, fmi3Int64, )
NO_VARIABLES_OF_TYPE(fmi3GetUInt64, fmi3UInt64, )
NO_VARIABLES_OF_TYPE(fmi3GetBoolean, fmi3Boolean, )
NO_VARIABLES_OF_TYPE(fmi3GetString, fmi3String, )
NO_VARIABLES_OF_TYPE(fmi3SetFloat32, fmi3Float32, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt8, fmi3Int8, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt8, fmi3UInt8, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt16, fmi3Int16, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt16, fmi3UInt16, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt32, fmi3UInt32, const)
NO_VARIABLES_OF_TYPE(fmi3SetInt64, fmi3Int64, const)
NO_VARIABLES_OF_TYPE(fmi3SetUInt64, fmi3UInt64, const)
NO_VARIABLES_OF_TYPE(fmi3SetBoolean, fmi3Boolean, const)
NO_VARIABLES_OF_TYPE(fmi3SetString, fmi3String, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues)
{
    INSTANCE("fmi3GetBinary", ANY_MODE);
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    log_error(m, "fmi3GetBinary: the model has no Binary variables.");
    return fmi3Error;
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues)
{
    INSTANCE("fmi3SetBinary", ANY_MODE);
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    log_error(m, "fmi3SetBinary: the model has no Binary variables.");
    return fmi3Error;
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[])
{
    INSTANCE("fmi3GetClock", ANY_MODE);
    (void)valueReferences; (void)values;
    if (nValueReferences == 0) return fmi3OK;
    log_error(m, "fmi3GetClock: the model has no clocks.");
    return fmi3Error;
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[])
{
    INSTANCE("fmi3SetClock", ANY_MODE);
    (void)valueReferences; (void)values;
    if (nValueReferences == 0) return fmi3OK;
    log_error(m, "fmi3SetClock: the model has no clocks.");
    return fmi3Error;
}

/* ---- dependencies, FMU state, derivatives ---------------------------------------------------- */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies)
{
    INSTANCE("fmi3GetNumberOfVariableDependencies", ANY_MODE);
    (void)valueReference;
    (void)nDependencies;
    log_error(m, "fmi3GetNumberOfVariableDependencies is not provided.");
    return fmi3Error;
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t nDependencies)
{
    INSTANCE("fmi3GetVariableDependencies", ANY_MODE);
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    log_error(m, "fmi3GetVariableDependencies is not provided.");
    return fmi3Error;
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    INSTANCE("fmi3GetFMUState", ANY_MODE);
    if (FMUState == NULL) return fmi3Error;
    *FMUState = (fmi3FMUState)state_save(m, *FMUState);
    return *FMUState ? fmi3OK : fmi3Error;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState)
{
    INSTANCE("fmi3SetFMUState", ANY_MODE);
    return (fmi3Status)state_restore(m, FMUState, state_size());
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    INSTANCE("fmi3FreeFMUState", ANY_MODE);
    if (FMUState != NULL) {
        free(*FMUState);
        *FMUState = NULL;
    }
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size)
{
    INSTANCE("fmi3SerializedFMUStateSize", ANY_MODE);
    (void)FMUState;
    *size = state_size();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size)
{
    INSTANCE("fmi3SerializeFMUState", ANY_MODE);
    if (FMUState == NULL || size < state_size()) {
        log_error(m, "fmi3SerializeFMUState: buffer of %zu bytes, %zu needed.", size, state_size());
        return fmi3Error;
    }
    memcpy(serializedState, FMUState, state_size());
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState)
{
    void *copy;
    INSTANCE("fmi3DeserializeFMUState", ANY_MODE);
    if (size != state_size() || FMUState == NULL) {
        log_error(m, "fmi3DeserializeFMUState: %zu bytes is not a state of this model.", size);
        return fmi3Error;
    }
    copy = *FMUState ? *FMUState : malloc(size);
    if (copy == NULL) return fmi3Error;
    memcpy(copy, serializedState, size);
    *FMUState = copy;
    return fmi3OK;
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity)
{
    INSTANCE("fmi3GetDirectionalDerivative", ANY_MODE);
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    log_error(m, "fmi3GetDirectionalDerivative is not provided.");
    return fmi3Error;
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity)
{
    INSTANCE("fmi3GetAdjointDerivative", ANY_MODE);
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed;
    (void)sensitivity; (void)nSensitivity;
    log_error(m, "fmi3GetAdjointDerivative is not provided.");
    return fmi3Error;
}

/* ---- configuration and clocks (not used by these models) ------------------------------------ */

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance)
{
    INSTANCE("fmi3EnterConfigurationMode", ANY_MODE);
    log_error(m, "fmi3EnterConfigurationMode: the model has no structural parameters.");
    return fmi3Error;
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance)
{
    INSTANCE("fmi3ExitConfigurationMode", ANY_MODE);
    log_error(m, "fmi3ExitConfigurationMode: the model has no structural parameters.");
    return fmi3Error;
}

#define NO_CLOCKS(name)                                                    \
    INSTANCE(name, ANY_MODE);                                              \
    log_error(m, name ": the model has no clocks.");                       \
    return fmi3Error

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[])
{
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    NO_CLOCKS("fmi3GetIntervalDecimal");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[])
{
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    (void)qualifiers;
    NO_CLOCKS("fmi3GetIntervalFraction");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[])
{
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    NO_CLOCKS("fmi3GetShiftDecimal");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[])
{
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NO_CLOCKS("fmi3GetShiftFraction");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[])
{
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    NO_CLOCKS("fmi3SetIntervalDecimal");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[])
{
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NO_CLOCKS("fmi3SetIntervalFraction");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[])
{
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    NO_CLOCKS("fmi3SetShiftDecimal");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[])
{
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    NO_CLOCKS("fmi3SetShiftFraction");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance)
{
    INSTANCE("fmi3EvaluateDiscreteStates", ANY_MODE);
    return fmi3OK;
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime)
{
    bool changed = false;
    Status status;
    INSTANCE("fmi3UpdateDiscreteStates", MODE_EVENT);
    status = instance_update_discrete(m, &changed);
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = changed;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return result(m, status);
}

/* ---- Model Exchange ------------------------------------------------------------------------- */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance)
{
    INSTANCE("fmi3EnterContinuousTimeMode", MODE_EVENT);
    ME_ONLY("fmi3EnterContinuousTimeMode");
    if (m->interface_type != INTERFACE_ME) {
        log_error(m, "fmi3EnterContinuousTimeMode: not a Model Exchange instance.");
        return fmi3Error;
    }
    m->mode = MODE_CONTINUOUS;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance,
                                       fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation)
{
    INSTANCE("fmi3CompletedIntegratorStep", MODE_CONTINUOUS);
    ME_ONLY("fmi3CompletedIntegratorStep");
    (void)noSetFMUStatePriorToCurrentPoint;
    if (enterEventMode) *enterEventMode = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time)
{
    INSTANCE("fmi3SetTime", MODE_EVENT | MODE_CONTINUOUS);
    ME_ONLY("fmi3SetTime");
    m->time = time;
    return fmi3OK;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates)
{
    INSTANCE("fmi3SetContinuousStates", MODE_CONTINUOUS);
    ME_ONLY("fmi3SetContinuousStates");
    return (fmi3Status)instance_set_states(m, "fmi3SetContinuousStates", continuousStates,
                                           nContinuousStates);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates)
{
    INSTANCE("fmi3GetContinuousStateDerivatives",
             MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS | MODE_TERMINATED | MODE_ERROR);
    ME_ONLY("fmi3GetContinuousStateDerivatives");
    return (fmi3Status)instance_get_derivatives(m, "fmi3GetContinuousStateDerivatives", derivatives,
                                                nContinuousStates);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators)
{
    INSTANCE("fmi3GetEventIndicators",
             MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS | MODE_TERMINATED | MODE_ERROR);
    ME_ONLY("fmi3GetEventIndicators");
    return (fmi3Status)instance_get_event_indicators(m, "fmi3GetEventIndicators", eventIndicators,
                                                     nEventIndicators);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates)
{
    INSTANCE("fmi3GetContinuousStates", ANY_MODE);
    ME_ONLY("fmi3GetContinuousStates");
    return (fmi3Status)instance_get_states(m, "fmi3GetContinuousStates", continuousStates,
                                           nContinuousStates);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                             size_t nContinuousStates)
{
    INSTANCE("fmi3GetNominalsOfContinuousStates", ANY_MODE);
    ME_ONLY("fmi3GetNominalsOfContinuousStates");
    return (fmi3Status)instance_get_nominals(m, "fmi3GetNominalsOfContinuousStates", nominals,
                                             nContinuousStates);
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators)
{
    INSTANCE("fmi3GetNumberOfEventIndicators", ANY_MODE);
    if (nEventIndicators == NULL) return fmi3Error;
    *nEventIndicators = N_EVENT_INDICATORS;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates)
{
    INSTANCE("fmi3GetNumberOfContinuousStates", ANY_MODE);
    if (nContinuousStates == NULL) return fmi3Error;
    *nContinuousStates = N_STATES;
    return fmi3OK;
}

/* ---- Co-Simulation -------------------------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance)
{
    INSTANCE("fmi3EnterStepMode", MODE_EVENT | MODE_INITIALIZATION);
    if (m->interface_type != INTERFACE_CS) {
        log_error(m, "fmi3EnterStepMode: not a Co-Simulation instance.");
        return fmi3Error;
    }
    m->mode = MODE_STEP;
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues)
{
    INSTANCE("fmi3GetOutputDerivatives", ANY_MODE);
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    log_error(m, "fmi3GetOutputDerivatives: not supported (maxOutputDerivativeOrder=0).");
    return fmi3Error;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime)
{
    Status status;
    INSTANCE("fmi3DoStep", MODE_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    status = solver_do_step(m, currentCommunicationPoint, communicationStepSize);
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = m->time;
    return result(m, status);
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime)
{
    INSTANCE("fmi3ActivateModelPartition", ANY_MODE);
    (void)clockReference;
    (void)activationTime;
    log_error(m, "fmi3ActivateModelPartition: Scheduled Execution is not supported.");
    return fmi3Error;
}
