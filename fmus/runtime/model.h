/* The interface between a model (one folder under fmus/) and the generic FMI runtime.

   A model provides config.h (sizes, identity) and model.c (equations); the runtime (instance.c,
   solver.c, fmi2.c, fmi3.c) provides everything FMI. See README.md in this folder. */

#ifndef COSIM_MODEL_H
#define COSIM_MODEL_H

#include <stdbool.h>
#include <stddef.h>

#include "config.h"

/* config.h must define:
     MODEL_NAME            "HydraulicDrive" (the model identifier, for messages)
     INSTANTIATION_TOKEN   the GUID / instantiationToken of the model descriptions
     N_VARIABLES           value references are 0 .. N_VARIABLES-1, one space for all types
     N_STATES              continuous states (0 allowed)
     N_EVENT_INDICATORS    (0 allowed)
     N_MODES               discrete modes (ints) the model keeps (0 allowed)
   and may define:
     VR_TIME               value reference of the independent variable "time" (required by FMI 3.0)
     VR_SOLVER_STEP        value reference of the Co-Simulation internal step parameter (s); without
                           it one doStep is one solver step
     CS_ONLY               Co-Simulation only: the Model Exchange functions return fmiError
     INPUT_RANGES          {{vr, min, max}, ...}: the declared min/max of inputs (as in the model
                           descriptions); fmiSet* refuses a value beyond them with fmiError */

#if N_STATES > 0
#define N_STATES_ALLOC N_STATES
#else
#define N_STATES_ALLOC 1
#endif
#if N_EVENT_INDICATORS > 0
#define N_EVENT_INDICATORS_ALLOC N_EVENT_INDICATORS
#else
#define N_EVENT_INDICATORS_ALLOC 1
#endif
#if N_MODES > 0
#define N_MODES_ALLOC N_MODES
#else
#define N_MODES_ALLOC 1
#endif

/* Status codes share the numbering of fmi2Status and fmi3Status. */
typedef enum { STATUS_OK = 0, STATUS_WARNING = 1, STATUS_DISCARD = 2, STATUS_ERROR = 3, STATUS_FATAL = 4 } Status;

typedef enum { TYPE_REAL, TYPE_INTEGER } VariableType;

/* What a variable is decides when it may be set (FMI rules for fixed parameters, inputs and states
   with initial="exact"). */
typedef enum {
    KIND_TIME,       /* the independent variable; read-only */
    KIND_PARAMETER,  /* fixed parameter: settable before fmiExitInitializationMode */
    KIND_INPUT,      /* settable at any time after instantiation */
    KIND_STATE,      /* continuous state, output with initial="exact": settable before init */
    KIND_OUTPUT,     /* calculated: read-only */
    KIND_LOCAL       /* calculated: read-only (derivatives, event indicators) */
} VariableKind;

typedef struct {
    const char *name;
    VariableType type;
    VariableKind kind;
    double start;
    double nominal;  /* used for continuous states */
} VariableInfo;

typedef enum {
    MODE_INSTANTIATED = 1 << 0,
    MODE_INITIALIZATION = 1 << 1,
    MODE_STEP = 1 << 2,        /* Co-Simulation step mode */
    MODE_EVENT = 1 << 3,       /* Model Exchange event mode */
    MODE_CONTINUOUS = 1 << 4,  /* Model Exchange continuous-time mode */
    MODE_TERMINATED = 1 << 5,
    MODE_ERROR = 1 << 6
} RuntimeMode;

typedef enum { INTERFACE_ME, INTERFACE_CS } InterfaceType;

struct ModelInstance;
typedef void (*LogFunction)(struct ModelInstance *m, Status status, const char *category,
                            const char *message);

typedef struct ModelInstance {
    char *instance_name;
    InterfaceType interface_type;
    RuntimeMode mode;
    bool logging_on;
    void *environment;   /* fmi2ComponentEnvironment / fmi3InstanceEnvironment */
    void *callbacks;     /* the wrapper's callback record (fmi2CallbackFunctions*), or NULL */
    void (*log_callback)(void);  /* the wrapper's logger function (fmi3LogMessageCallback) */
    LogFunction log;
    double time;
    double start_time;
    double v[N_VARIABLES];      /* every variable's value, indexed by value reference */
    int modes[N_MODES_ALLOC];   /* discrete state (limiter modes -1/0/+1) */
    bool states_changed;        /* set by model_update_modes when it moves a continuous state */
    bool event_mode_used;       /* FMI 3.0 Co-Simulation with event mode */
} ModelInstance;

/* ---- provided by model.c -------------------------------------------------------------------- */

extern const VariableInfo model_variables[N_VARIABLES];
extern const unsigned model_state_vr[N_STATES_ALLOC];       /* vr of each continuous state */
extern const unsigned model_derivative_vr[N_STATES_ALLOC];  /* vr of its derivative */

/* Validate parameters and the initial state at exit of initialization; log and return
   STATUS_ERROR on a bad value. */
Status model_check(ModelInstance *m);

/* Derivatives of the continuous states from m->v (states, inputs, parameters) and m->modes. */
void model_derivatives(const ModelInstance *m, double dx[N_STATES_ALLOC]);

/* Event indicators. Convention: every indicator is >= 0 while the current modes are valid; a
   negative value means an event (the solver locates where it crosses zero). */
void model_event_indicators(const ModelInstance *m, double z[N_EVENT_INDICATORS_ALLOC]);

/* Event update: switch modes for the present state and inputs, apply state resets (clamps,
   velocity reset). Sets m->states_changed when a continuous state value changed. Must leave every
   event indicator >= 0. */
void model_update_modes(ModelInstance *m);

/* Calculated variables (outputs, activity, derivatives, indicators) into m->v. */
void model_calculate(ModelInstance *m);

/* ---- provided by the runtime ---------------------------------------------------------------- */

void log_message(ModelInstance *m, Status status, const char *category, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 4, 5)))
#endif
    ;
#define log_error(m, ...) log_message((m), STATUS_ERROR, "logStatusError", __VA_ARGS__)

/* instance.c: lifecycle and variable access shared by fmi2.c and fmi3.c */
ModelInstance *instance_create(const char *name, InterfaceType type, const char *token,
                               bool logging_on, void *environment, void *callbacks, LogFunction log);
void instance_free(ModelInstance *m);
void instance_reset(ModelInstance *m);
const char *instance_mode_name(RuntimeMode mode);
bool instance_allowed(ModelInstance *m, const char *function, int allowed_modes);
Status instance_exit_initialization(ModelInstance *m);
Status instance_get_real(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                         double values[]);
Status instance_get_integer(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                            int values[]);
Status instance_set_real(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                         const double values[]);
Status instance_set_integer(ModelInstance *m, const char *function, const unsigned vr[], size_t n,
                            const int values[]);
Status instance_get_states(ModelInstance *m, const char *function, double x[], size_t n);
Status instance_set_states(ModelInstance *m, const char *function, const double x[], size_t n);
Status instance_get_derivatives(ModelInstance *m, const char *function, double dx[], size_t n);
Status instance_get_event_indicators(ModelInstance *m, const char *function, double z[], size_t n);
Status instance_get_nominals(ModelInstance *m, const char *function, double x[], size_t n);
Status instance_update_discrete(ModelInstance *m, bool *states_changed);
size_t state_size(void);
void *state_save(ModelInstance *m, void *into);  /* into == NULL: malloc a new one */
Status state_restore(ModelInstance *m, const void *from, size_t size);

/* solver.c: the Co-Simulation internal solver (RK4 sub-steps with event localization) */
Status solver_do_step(ModelInstance *m, double current_time, double step_size);

/* Which free derivatives limiter_update reads for this mode and state: *upper for f_upper, *lower
   for f_lower (a model may pass anything for the other, e.g. to spare the divisions of a rate). */
static inline void limiter_rates_read(int mode, double x, double bound, bool *upper, bool *lower)
{
    const double eps = 1e-9 * bound;
    *upper = mode == 1 || (mode == 0 && x >= bound - eps);
    *lower = mode == -1 || (mode == 0 && x <= -bound + eps);
}

/* Saturation-type limiter (paper eq. 3) event update, shared by the plants: *mode in {-1, 0, +1},
   f_upper / f_lower the free derivative with the state on the upper / lower bound. Returns true
   when it moved *x. A free state within a relative 1e-9 of a bound counts as on it, so an event
   located by an importer's root finder just short of the bound switches the mode. */
static inline bool limiter_update(int *mode, double *x, double bound, double f_upper, double f_lower)
{
    const double eps = 1e-9 * bound;
    double target;
    if (*mode == 0) {
        if (*x >= bound - eps && f_upper > 0) {
            *mode = 1;
        } else if (*x <= -bound + eps && f_lower < 0) {
            *mode = -1;
        }
    } else if (*mode == 1 && f_upper < 0) {
        *mode = 0;
    } else if (*mode == -1 && f_lower > 0) {
        *mode = 0;
    }
    if (*mode == 1) {
        target = bound;
    } else if (*mode == -1) {
        target = -bound;
    } else {
        target = *x > bound ? bound : (*x < -bound ? -bound : *x);
    }
    if (target != *x) {
        *x = target;
        return true;
    }
    return false;
}

/* Event indicator of such a limiter: distance to the bounds while free; while on a bound, the
   outward push plus a margin of 1e-9 * rate_scale (rate_scale: a typical magnitude of the free
   derivative, e.g. bound / time constant). An importer's root finder stops where the indicator
   is zero up to rounding; the margin makes the push there clearly inward (about -1e-9 of its
   scale), so the event update leaves the bound instead of staying on it and losing the event. */
static inline double limiter_indicator(int mode, double x, double bound, double f_upper,
                                       double f_lower, double rate_scale)
{
    const double margin = 1e-9 * rate_scale;
    if (mode == 1) {
        return f_upper + margin;
    }
    if (mode == -1) {
        return -f_lower + margin;
    }
    return bound - (x < 0 ? -x : x);
}

#endif
