/* Generic FMI 2.0 wrapper (Co-Simulation and Model Exchange) over the model interface of model.h.
   Symbols are exported without prefix. */

#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

static void fmi2_log(ModelInstance *m, Status status, const char *category, const char *message)
{
    const fmi2CallbackFunctions *cb = (const fmi2CallbackFunctions *)m->callbacks;
    char escaped[2048];
    size_t i, j = 0;
    if (cb == NULL || cb->logger == NULL) {
        return;
    }
    /* The message is passed as a format string: escape '%'. */
    for (i = 0; message[i] != '\0' && j < sizeof(escaped) - 2; i++) {
        if (message[i] == '%') {
            escaped[j++] = '%';
        }
        escaped[j++] = message[i];
    }
    escaped[j] = '\0';
    cb->logger(cb->componentEnvironment, m->instance_name, (fmi2Status)status, category, escaped);
}

#define INSTANCE(name, allowed)                                    \
    ModelInstance *m = (ModelInstance *)c;                         \
    if (m == NULL) return fmi2Error;                               \
    if (!instance_allowed(m, name, (allowed))) return fmi2Error

#define ANY_MODE (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_EVENT | \
                  MODE_CONTINUOUS | MODE_TERMINATED | MODE_ERROR)
#define AFTER_INSTANTIATION (MODE_INITIALIZATION | MODE_STEP | MODE_EVENT | MODE_CONTINUOUS | \
                             MODE_TERMINATED | MODE_ERROR)

static fmi2Status result(ModelInstance *m, Status status)
{
    if (status >= STATUS_ERROR) {
        m->mode = MODE_ERROR;
    }
    return (fmi2Status)status;
}

/* ---- common functions ------------------------------------------------------------------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    INSTANCE("fmi2SetDebugLogging", ANY_MODE);
    (void)nCategories;
    (void)categories;
    m->logging_on = loggingOn ? true : false;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    ModelInstance *m;
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL) {
        return NULL;
    }
    m = instance_create(instanceName, fmuType == fmi2ModelExchange ? INTERFACE_ME : INTERFACE_CS,
                        fmuGUID, loggingOn ? true : false, functions->componentEnvironment,
                        (void *)functions, fmi2_log);
    if (m == NULL && functions->logger != NULL) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                          "fmi2Instantiate failed: wrong GUID (expected " INSTANTIATION_TOKEN
                          "), unsupported interface type or out of memory.");
    }
    return (fmi2Component)m;
}

void fmi2FreeInstance(fmi2Component c)
{
    instance_free((ModelInstance *)c);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    INSTANCE("fmi2SetupExperiment", MODE_INSTANTIATED);
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    m->start_time = startTime;
    m->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    INSTANCE("fmi2EnterInitializationMode", MODE_INSTANTIATED);
    m->mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Status status;
    INSTANCE("fmi2ExitInitializationMode", MODE_INITIALIZATION);
    status = instance_exit_initialization(m);
    if (status >= STATUS_ERROR) {
        return result(m, status);
    }
    m->mode = m->interface_type == INTERFACE_CS ? MODE_STEP : MODE_EVENT;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    INSTANCE("fmi2Terminate", MODE_STEP | MODE_EVENT | MODE_CONTINUOUS | MODE_ERROR);
    m->mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    INSTANCE("fmi2Reset", ANY_MODE);
    instance_reset(m);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    INSTANCE("fmi2GetReal", AFTER_INSTANTIATION | MODE_INSTANTIATED);
    return (fmi2Status)instance_get_real(m, "fmi2GetReal", vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    INSTANCE("fmi2GetInteger", AFTER_INSTANTIATION | MODE_INSTANTIATED);
    return (fmi2Status)instance_get_integer(m, "fmi2GetInteger", vr, nvr, value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    INSTANCE("fmi2GetBoolean", ANY_MODE);
    (void)vr;
    (void)value;
    if (nvr == 0) return fmi2OK;
    log_error(m, "fmi2GetBoolean: the model has no Boolean variables.");
    return fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    INSTANCE("fmi2GetString", ANY_MODE);
    (void)vr;
    (void)value;
    if (nvr == 0) return fmi2OK;
    log_error(m, "fmi2GetString: the model has no String variables.");
    return fmi2Error;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    INSTANCE("fmi2SetReal", MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_EVENT |
                                MODE_CONTINUOUS);
    return (fmi2Status)instance_set_real(m, "fmi2SetReal", vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    INSTANCE("fmi2SetInteger", MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_EVENT |
                                   MODE_CONTINUOUS);
    return (fmi2Status)instance_set_integer(m, "fmi2SetInteger", vr, nvr, value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    INSTANCE("fmi2SetBoolean", ANY_MODE);
    (void)vr;
    (void)value;
    if (nvr == 0) return fmi2OK;
    log_error(m, "fmi2SetBoolean: the model has no Boolean variables.");
    return fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    INSTANCE("fmi2SetString", ANY_MODE);
    (void)vr;
    (void)value;
    if (nvr == 0) return fmi2OK;
    log_error(m, "fmi2SetString: the model has no String variables.");
    return fmi2Error;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    INSTANCE("fmi2GetFMUstate", ANY_MODE);
    if (FMUstate == NULL) return fmi2Error;
    *FMUstate = (fmi2FMUstate)state_save(m, *FMUstate);
    return *FMUstate ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    INSTANCE("fmi2SetFMUstate", ANY_MODE);
    return (fmi2Status)state_restore(m, FMUstate, state_size());
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    INSTANCE("fmi2FreeFMUstate", ANY_MODE);
    if (FMUstate != NULL) {
        free(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    INSTANCE("fmi2SerializedFMUstateSize", ANY_MODE);
    (void)FMUstate;
    *size = state_size();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size)
{
    INSTANCE("fmi2SerializeFMUstate", ANY_MODE);
    if (FMUstate == NULL || size < state_size()) {
        log_error(m, "fmi2SerializeFMUstate: buffer of %zu bytes, %zu needed.", size, state_size());
        return fmi2Error;
    }
    memcpy(serializedState, FMUstate, state_size());
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    void *copy;
    INSTANCE("fmi2DeSerializeFMUstate", ANY_MODE);
    if (size != state_size() || FMUstate == NULL) {
        log_error(m, "fmi2DeSerializeFMUstate: %zu bytes is not a state of this model.", size);
        return fmi2Error;
    }
    copy = *FMUstate ? *FMUstate : malloc(size);
    if (copy == NULL) return fmi2Error;
    memcpy(copy, serializedState, size);
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    INSTANCE("fmi2GetDirectionalDerivative", ANY_MODE);
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown;
    (void)dvUnknown;
    log_error(m, "fmi2GetDirectionalDerivative is not provided "
                 "(providesDirectionalDerivative=false).");
    return fmi2Error;
}

/* ---- Model Exchange ------------------------------------------------------------------------- */

#ifdef CS_ONLY
#define ME_ONLY(name)                                                                  \
    log_error(m, name ": this FMU supports Co-Simulation only.");                      \
    return fmi2Error
#else
#define ME_ONLY(name) (void)0
#endif

fmi2Status fmi2EnterEventMode(fmi2Component c)
{
    INSTANCE("fmi2EnterEventMode", MODE_EVENT | MODE_CONTINUOUS);
    ME_ONLY("fmi2EnterEventMode");
    m->mode = MODE_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo)
{
    bool changed = false;
    Status status;
    INSTANCE("fmi2NewDiscreteStates", MODE_EVENT);
    ME_ONLY("fmi2NewDiscreteStates");
    if (eventInfo == NULL) return fmi2Error;
    status = instance_update_discrete(m, &changed);
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = changed ? fmi2True : fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return result(m, status);
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c)
{
    INSTANCE("fmi2EnterContinuousTimeMode", MODE_EVENT);
    ME_ONLY("fmi2EnterContinuousTimeMode");
    m->mode = MODE_CONTINUOUS;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation)
{
    INSTANCE("fmi2CompletedIntegratorStep", MODE_CONTINUOUS);
    ME_ONLY("fmi2CompletedIntegratorStep");
    (void)noSetFMUStatePriorToCurrentPoint;
    if (enterEventMode) *enterEventMode = fmi2False;
    if (terminateSimulation) *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time)
{
    INSTANCE("fmi2SetTime", MODE_EVENT | MODE_CONTINUOUS);
    ME_ONLY("fmi2SetTime");
    m->time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx)
{
    INSTANCE("fmi2SetContinuousStates", MODE_CONTINUOUS);
    ME_ONLY("fmi2SetContinuousStates");
    return (fmi2Status)instance_set_states(m, "fmi2SetContinuousStates", x, nx);
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx)
{
    INSTANCE("fmi2GetDerivatives", MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS |
                                       MODE_TERMINATED | MODE_ERROR);
    ME_ONLY("fmi2GetDerivatives");
    return (fmi2Status)instance_get_derivatives(m, "fmi2GetDerivatives", derivatives, nx);
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni)
{
    INSTANCE("fmi2GetEventIndicators", MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS |
                                           MODE_TERMINATED | MODE_ERROR);
    ME_ONLY("fmi2GetEventIndicators");
    return (fmi2Status)instance_get_event_indicators(m, "fmi2GetEventIndicators", eventIndicators, ni);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{
    INSTANCE("fmi2GetContinuousStates", MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS |
                                            MODE_TERMINATED | MODE_ERROR);
    ME_ONLY("fmi2GetContinuousStates");
    return (fmi2Status)instance_get_states(m, "fmi2GetContinuousStates", x, nx);
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx)
{
    INSTANCE("fmi2GetNominalsOfContinuousStates", ANY_MODE);
    ME_ONLY("fmi2GetNominalsOfContinuousStates");
    return (fmi2Status)instance_get_nominals(m, "fmi2GetNominalsOfContinuousStates", x_nominal, nx);
}

/* ---- Co-Simulation -------------------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    INSTANCE("fmi2SetRealInputDerivatives", ANY_MODE);
    (void)vr; (void)nvr; (void)order; (void)value;
    log_error(m, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false).");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    INSTANCE("fmi2GetRealOutputDerivatives", ANY_MODE);
    (void)vr; (void)nvr; (void)order; (void)value;
    log_error(m, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0).");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    INSTANCE("fmi2DoStep", MODE_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    return result(m, solver_do_step(m, currentCommunicationPoint, communicationStepSize));
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    INSTANCE("fmi2CancelStep", MODE_STEP);
    log_error(m, "fmi2CancelStep: doStep is synchronous, there is nothing to cancel.");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    INSTANCE("fmi2GetStatus", ANY_MODE);
    (void)s;
    (void)value;
    log_error(m, "fmi2GetStatus: no asynchronous status to report.");
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    INSTANCE("fmi2GetRealStatus", ANY_MODE);
    if (s == fmi2LastSuccessfulTime && value != NULL) {
        *value = m->time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    INSTANCE("fmi2GetIntegerStatus", ANY_MODE);
    (void)s;
    (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    INSTANCE("fmi2GetBooleanStatus", ANY_MODE);
    if (s == fmi2Terminated && value != NULL) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    INSTANCE("fmi2GetStringStatus", ANY_MODE);
    (void)s;
    (void)value;
    return fmi2Discard;
}
