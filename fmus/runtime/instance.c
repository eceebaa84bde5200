/* Instance lifecycle, call-sequence checks, logging and variable access shared by the FMI 2.0 and
   FMI 3.0 wrappers. Every bad call or value is logged and returned as STATUS_ERROR. */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

#if defined(_WIN32)
#define COSIM_EXPORT __declspec(dllexport)
#else
#define COSIM_EXPORT __attribute__((visibility("default")))
#endif

void log_message(ModelInstance *m, Status status, const char *category, const char *format, ...)
{
    char buffer[1024];
    va_list args;
    if (m == NULL || m->log == NULL) {
        return;
    }
    /* Warnings and errors are always reported; other messages only with debug logging on. */
    if (status < STATUS_WARNING && !m->logging_on) {
        return;
    }
    va_start(args, format);
    vsnprintf(buffer, sizeof(buffer), format, args);
    va_end(args);
    m->log(m, status, category, buffer);
}

static void set_start_values(ModelInstance *m)
{
    unsigned vr;
    int i;
    for (vr = 0; vr < N_VARIABLES; vr++) {
        m->v[vr] = model_variables[vr].start;
    }
    for (i = 0; i < N_MODES_ALLOC; i++) {
        m->modes[i] = 0;
    }
    m->time = 0.0;
    m->start_time = 0.0;
    m->states_changed = false;
}

ModelInstance *instance_create(const char *name, InterfaceType type, const char *token,
                               bool logging_on, void *environment, void *callbacks, LogFunction log)
{
    ModelInstance *m;
#ifdef CS_ONLY
    if (type == INTERFACE_ME) {
        return NULL;
    }
#endif
    if (token == NULL || strcmp(token, INSTANTIATION_TOKEN) != 0) {
        return NULL;
    }
    m = (ModelInstance *)calloc(1, sizeof(ModelInstance));
    if (m == NULL) {
        return NULL;
    }
    m->instance_name = (char *)malloc(strlen(name ? name : MODEL_NAME) + 1);
    if (m->instance_name == NULL) {
        free(m);
        return NULL;
    }
    strcpy(m->instance_name, name ? name : MODEL_NAME);
    m->interface_type = type;
    m->logging_on = logging_on;
    m->environment = environment;
    m->callbacks = callbacks;
    m->log = log;
    m->mode = MODE_INSTANTIATED;
    set_start_values(m);
    return m;
}

void instance_free(ModelInstance *m)
{
    if (m == NULL) {
        return;
    }
    free(m->instance_name);
    free(m);
}

void instance_reset(ModelInstance *m)
{
    set_start_values(m);
    m->mode = MODE_INSTANTIATED;
}

const char *instance_mode_name(RuntimeMode mode)
{
    switch (mode) {
    case MODE_INSTANTIATED: return "Instantiated";
    case MODE_INITIALIZATION: return "Initialization Mode";
    case MODE_STEP: return "Step Mode";
    case MODE_EVENT: return "Event Mode";
    case MODE_CONTINUOUS: return "Continuous-Time Mode";
    case MODE_TERMINATED: return "Terminated";
    case MODE_ERROR: return "Error";
    }
    return "unknown";
}

bool instance_allowed(ModelInstance *m, const char *function, int allowed_modes)
{
    if (m == NULL) {
        return false;
    }
    if ((m->mode & allowed_modes) == 0) {
        log_error(m, "%s must not be called in %s (illegal call sequence).", function,
                  instance_mode_name(m->mode));
        return false;
    }
    return true;
}

Status instance_exit_initialization(ModelInstance *m)
{
    unsigned vr;
    for (vr = 0; vr < N_VARIABLES; vr++) {
        if (!isfinite(m->v[vr]) && model_variables[vr].kind != KIND_OUTPUT &&
            model_variables[vr].kind != KIND_LOCAL) {
            log_error(m, "%s = %g is not a finite number.", model_variables[vr].name, m->v[vr]);
            return STATUS_ERROR;
        }
    }
#ifdef VR_SOLVER_STEP
    if (!(m->v[VR_SOLVER_STEP] > 0)) {
        log_error(m, "solver_step = %g must be > 0.", m->v[VR_SOLVER_STEP]);
        return STATUS_ERROR;
    }
#endif
    if (model_check(m) != STATUS_OK) {
        return STATUS_ERROR;
    }
    model_update_modes(m);
    m->states_changed = false;
    model_calculate(m);
    return STATUS_OK;
}

static bool check_vr(ModelInstance *m, const char *function, unsigned vr, VariableType type)
{
    if (vr >= N_VARIABLES) {
        log_error(m, "%s: unknown value reference %u.", function, vr);
        return false;
    }
    if (model_variables[vr].type != type) {
        log_error(m, "%s: variable %s (value reference %u) is of another type.", function,
                  model_variables[vr].name, vr);
        return false;
    }
    return true;
}

static void refresh(ModelInstance *m)
{
#ifdef VR_TIME
    m->v[VR_TIME] = m->time;
#endif
    model_calculate(m);
}

Status instance_get_real(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                         double values[])
{
    size_t i;
    if (n > 0 && (vr == NULL || values == NULL)) {
        log_error(m, "%s: NULL array argument.", function);
        return STATUS_ERROR;
    }
    refresh(m);
    for (i = 0; i < n; i++) {
        if (!check_vr(m, function, vr[i], TYPE_REAL)) {
            return STATUS_ERROR;
        }
        values[i] = m->v[vr[i]];
    }
    return STATUS_OK;
}

Status instance_get_integer(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                            int values[])
{
    size_t i;
    if (n > 0 && (vr == NULL || values == NULL)) {
        log_error(m, "%s: NULL array argument.", function);
        return STATUS_ERROR;
    }
    refresh(m);
    for (i = 0; i < n; i++) {
        if (!check_vr(m, function, vr[i], TYPE_INTEGER)) {
            return STATUS_ERROR;
        }
        values[i] = (int)m->v[vr[i]];
    }
    return STATUS_OK;
}

#ifdef INPUT_RANGES
/* The declared min/max of the inputs (config.h: INPUT_RANGES {{vr, min, max}, ...}, as in the
   model descriptions): a value beyond them is refused, not integrated into impossible states. */
typedef struct { unsigned vr; double min, max; } InputRange;
static const InputRange input_ranges[] = INPUT_RANGES;
#endif

static bool input_in_range(ModelInstance *m, const char *function, unsigned vr, double value)
{
#ifdef INPUT_RANGES
    size_t i;
    for (i = 0; i < sizeof(input_ranges) / sizeof(input_ranges[0]); i++) {
        const InputRange *r = &input_ranges[i];
        /* a rounding margin: an importer interpolating inputs lands a few ulps beyond a bound */
        double lo = r->min - 1e-9 * (1.0 + fabs(r->min)), hi = r->max + 1e-9 * (1.0 + fabs(r->max));
        if (r->vr == vr && !(value >= lo && value <= hi)) {
            log_error(m, "%s: value %.17g for input %s is outside its declared range [%g, %g]; "
                         "the value is not changed.", function, value, model_variables[vr].name,
                      r->min, r->max);
            return false;
        }
    }
#else
    (void)m; (void)function; (void)vr; (void)value;
#endif
    return true;
}

static Status set_value(ModelInstance *m, const char *function, unsigned vr, double value)
{
    const VariableInfo *info = &model_variables[vr];
    int allowed;
    switch (info->kind) {
    case KIND_PARAMETER:
    case KIND_STATE:
        allowed = MODE_INSTANTIATED | MODE_INITIALIZATION;
        break;
    case KIND_INPUT:
        allowed = MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP | MODE_EVENT | MODE_CONTINUOUS;
        break;
    default:
        log_error(m, "%s: variable %s is calculated and cannot be set.", function, info->name);
        return STATUS_ERROR;
    }
    if ((m->mode & allowed) == 0) {
        log_error(m, "%s: variable %s cannot be set in %s (%s).", function, info->name,
                  instance_mode_name(m->mode),
                  info->kind == KIND_INPUT ? "illegal call sequence"
                                           : "only before fmiExitInitializationMode");
        return STATUS_ERROR;
    }
    if (!isfinite(value)) {
        log_error(m, "%s: value %g for %s is not a finite number; the value is not changed.",
                  function, value, info->name);
        return STATUS_ERROR;
    }
    if (info->kind == KIND_INPUT && !input_in_range(m, function, vr, value)) {
        return STATUS_ERROR;
    }
    m->v[vr] = value;
    return STATUS_OK;
}

Status instance_set_real(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                         const double values[])
{
    size_t i;
    if (n > 0 && (vr == NULL || values == NULL)) {
        log_error(m, "%s: NULL array argument.", function);
        return STATUS_ERROR;
    }
    for (i = 0; i < n; i++) {
        if (!check_vr(m, function, vr[i], TYPE_REAL) ||
            set_value(m, function, vr[i], values[i]) != STATUS_OK) {
            return STATUS_ERROR;
        }
    }
    return STATUS_OK;
}

Status instance_set_integer(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                            const int values[])
{
    size_t i;
    if (n > 0 && (vr == NULL || values == NULL)) {
        log_error(m, "%s: NULL array argument.", function);
        return STATUS_ERROR;
    }
    for (i = 0; i < n; i++) {
        if (!check_vr(m, function, vr[i], TYPE_INTEGER) ||
            set_value(m, function, vr[i], (double)values[i]) != STATUS_OK) {
            return STATUS_ERROR;
        }
    }
    return STATUS_OK;
}

static bool check_count(ModelInstance *m, const char *function, const void *array, size_t n,
                        size_t expected, const char *what)
{
    if (n != expected) {
        log_error(m, "%s: %zu %s requested, the model has %zu.", function, n, what, expected);
        return false;
    }
    if (n > 0 && array == NULL) {
        log_error(m, "%s: NULL array argument.", function);
        return false;
    }
    return true;
}

Status instance_get_states(ModelInstance *m, const char *function, double x[], size_t n)
{
    size_t i;
    if (!check_count(m, function, x, n, N_STATES, "continuous states")) {
        return STATUS_ERROR;
    }
    for (i = 0; i < n; i++) {
        x[i] = m->v[model_state_vr[i]];
    }
    return STATUS_OK;
}

Status instance_set_states(ModelInstance *m, const char *function, const double x[], size_t n)
{
    size_t i;
    if (!check_count(m, function, x, n, N_STATES, "continuous states")) {
        return STATUS_ERROR;
    }
    for (i = 0; i < n; i++) {
        if (!isfinite(x[i])) {
            log_error(m, "%s: state %s = %g is not a finite number.", function,
                      model_variables[model_state_vr[i]].name, x[i]);
            return STATUS_ERROR;
        }
    }
    for (i = 0; i < n; i++) {
        m->v[model_state_vr[i]] = x[i];
    }
    return STATUS_OK;
}

Status instance_get_derivatives(ModelInstance *m, const char *function, double dx[], size_t n)
{
    double buffer[N_STATES_ALLOC];
    size_t i;
    if (!check_count(m, function, dx, n, N_STATES, "derivatives")) {
        return STATUS_ERROR;
    }
    model_derivatives(m, buffer);
    for (i = 0; i < n; i++) {
        dx[i] = buffer[i];
    }
    return STATUS_OK;
}

Status instance_get_event_indicators(ModelInstance *m, const char *function, double z[], size_t n)
{
    double buffer[N_EVENT_INDICATORS_ALLOC];
    size_t i;
    if (!check_count(m, function, z, n, N_EVENT_INDICATORS, "event indicators")) {
        return STATUS_ERROR;
    }
    model_event_indicators(m, buffer);
    for (i = 0; i < n; i++) {
        z[i] = buffer[i];
    }
    return STATUS_OK;
}

Status instance_get_nominals(ModelInstance *m, const char *function, double x[], size_t n)
{
    size_t i;
    if (!check_count(m, function, x, n, N_STATES, "nominals")) {
        return STATUS_ERROR;
    }
    for (i = 0; i < n; i++) {
        x[i] = model_variables[model_state_vr[i]].nominal;
    }
    return STATUS_OK;
}

/* A mode switch changes the right-hand side, so it is reported as a change of the continuous
   states too, not only a reset of their values: an importer restarts its integrator (and its root
   finder's history) only on valuesOfContinuousStatesChanged. Without it CVODE, continuing its
   multistep history across the switch, aborts with "root found at and very near t" once a
   limiter is left (fmusim). */
Status instance_update_discrete(ModelInstance *m, bool *states_changed)
{
    int before[N_MODES_ALLOC];
    bool switched = false;
    int i;
    memcpy(before, m->modes, sizeof(before));
    m->states_changed = false;
    model_update_modes(m);
    for (i = 0; i < N_MODES; i++) {
        if (m->modes[i] != before[i]) switched = true;
    }
    *states_changed = m->states_changed || switched;
    m->states_changed = false;
    return STATUS_OK;
}

/* Not part of FMI: lets a test check that the model descriptions and the C variable table agree. */
COSIM_EXPORT const char *cosim_variable_name(unsigned vr)
{
    return vr < N_VARIABLES ? model_variables[vr].name : NULL;
}

/* The FMU state (fmiGetFMUState and serialization): everything that evolves in time. */
typedef struct {
    unsigned magic;
    RuntimeMode mode;
    double time;
    double start_time;
    double v[N_VARIABLES];
    int modes[N_MODES_ALLOC];
} SavedState;

#define STATE_MAGIC 0x636f736du

size_t state_size(void)
{
    return sizeof(SavedState);
}

void *state_save(ModelInstance *m, void *into)
{
    SavedState *s = (SavedState *)(into ? into : malloc(sizeof(SavedState)));
    if (s == NULL) {
        log_error(m, "fmiGetFMUState: out of memory.");
        return NULL;
    }
    s->magic = STATE_MAGIC;
    s->mode = m->mode;
    s->time = m->time;
    s->start_time = m->start_time;
    memcpy(s->v, m->v, sizeof(s->v));
    memcpy(s->modes, m->modes, sizeof(s->modes));
    return s;
}

Status state_restore(ModelInstance *m, const void *from, size_t size)
{
    const SavedState *s = (const SavedState *)from;
    if (s == NULL || size != sizeof(SavedState) || s->magic != STATE_MAGIC) {
        log_error(m, "fmiSetFMUState: not a state of this model.");
        return STATUS_ERROR;
    }
    m->mode = s->mode;
    m->time = s->time;
    m->start_time = s->start_time;
    memcpy(m->v, s->v, sizeof(s->v));
    memcpy(m->modes, s->modes, sizeof(s->modes));
    return STATUS_OK;
}
