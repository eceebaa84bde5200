/* SaturationLink (docs/plants.md, section 1, paper eq. 3): T x' = k u - x with |x| <= D.
   On a bound x' = 0 while k u - x pushes outward; it leaves as soon as the push turns inward. */

#include <math.h>

#include "model.h"

const VariableInfo model_variables[N_VARIABLES] = {
    [VR_TIME_] = {"time", TYPE_REAL, KIND_TIME, 0.0, 1.0},
    [VR_U] = {"u", TYPE_REAL, KIND_INPUT, 0.0, 1.0},
    [VR_X] = {"x", TYPE_REAL, KIND_STATE, 0.0, 1.0},
    [VR_DER_X] = {"der(x)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_X_LIMITED] = {"x_limited", TYPE_INTEGER, KIND_OUTPUT, 0.0, 1.0},
    [VR_Z_X] = {"z_x", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_K] = {"k", TYPE_REAL, KIND_PARAMETER, 2.0, 1.0},
    [VR_T] = {"T", TYPE_REAL, KIND_PARAMETER, 0.1, 1.0},
    [VR_D] = {"D", TYPE_REAL, KIND_PARAMETER, 1.0, 1.0},
    [VR_SOLVER_STEP_] = {"solver_step", TYPE_REAL, KIND_PARAMETER, 1e-3, 1.0},
};

const unsigned model_state_vr[N_STATES] = {VR_X};
const unsigned model_derivative_vr[N_STATES] = {VR_DER_X};

Status model_check(ModelInstance *m)
{
    const double *v = m->v;
    if (!(v[VR_T] > 0)) {
        log_error(m, "parameter T = %g (time constant) must be > 0.", v[VR_T]);
        return STATUS_ERROR;
    }
    if (!(v[VR_D] > 0)) {
        log_error(m, "parameter D = %g (saturation limit) must be > 0.", v[VR_D]);
        return STATUS_ERROR;
    }
    if (fabs(v[VR_X]) > v[VR_D] * (1 + 1e-9)) {
        log_error(m, "initial x = %g lies outside the limit D = %g.", v[VR_X], v[VR_D]);
        return STATUS_ERROR;
    }
    return STATUS_OK;
}

static double free_rate(const double *v, double x)
{
    return (v[VR_K] * v[VR_U] - x) / v[VR_T];
}

void model_derivatives(const ModelInstance *m, double dx[N_STATES])
{
    dx[0] = m->modes[0] != 0 ? 0.0 : free_rate(m->v, m->v[VR_X]);
}

void model_event_indicators(const ModelInstance *m, double z[N_EVENT_INDICATORS])
{
    const double d = m->v[VR_D];
    z[0] = limiter_indicator(m->modes[0], m->v[VR_X], d, free_rate(m->v, d), free_rate(m->v, -d),
                             d / m->v[VR_T]);
}

void model_update_modes(ModelInstance *m)
{
    const double d = m->v[VR_D];
    if (limiter_update(&m->modes[0], &m->v[VR_X], d, free_rate(m->v, d), free_rate(m->v, -d))) {
        m->states_changed = true;
    }
}

void model_calculate(ModelInstance *m)
{
    double dx[N_STATES], z[N_EVENT_INDICATORS];
    model_derivatives(m, dx);
    model_event_indicators(m, z);
    m->v[VR_DER_X] = dx[0];
    m->v[VR_X_LIMITED] = m->modes[0];
    m->v[VR_Z_X] = z[0];
}
