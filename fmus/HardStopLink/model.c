/* HardStopLink (docs/plants.md, section 2, paper eqs. 4-5):
     x1' = x2
     x2' = (k u - x1) / T^2 - 2 xi x2 / T    free, or at the stop with the force pointing inward
     x2' = 0, x1 = +-D                       at the stop while (k u - x1) sign(x1) > 0
   Impact is absolutely inelastic: x2 := 0 when x1 reaches +-D moving outward. Leaving the stop
   is continuous (x2 starts from 0). */

#include <math.h>

#include "model.h"

const VariableInfo model_variables[N_VARIABLES] = {
    [VR_TIME_] = {"time", TYPE_REAL, KIND_TIME, 0.0, 1.0},
    [VR_U] = {"u", TYPE_REAL, KIND_INPUT, 0.0, 1.0},
    [VR_X1] = {"x1", TYPE_REAL, KIND_STATE, 0.0, 0.5},
    [VR_X2] = {"x2", TYPE_REAL, KIND_STATE, 0.0, 10.0},
    [VR_DER_X1] = {"der(x1)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_DER_X2] = {"der(x2)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_AT_STOP] = {"at_stop", TYPE_INTEGER, KIND_OUTPUT, 0.0, 1.0},
    [VR_Z_STOP] = {"z_stop", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_K] = {"k", TYPE_REAL, KIND_PARAMETER, 1.0, 1.0},
    [VR_T] = {"T", TYPE_REAL, KIND_PARAMETER, 0.05, 1.0},
    [VR_XI] = {"xi", TYPE_REAL, KIND_PARAMETER, 0.3, 1.0},
    [VR_D] = {"D", TYPE_REAL, KIND_PARAMETER, 0.5, 1.0},
    [VR_SOLVER_STEP_] = {"solver_step", TYPE_REAL, KIND_PARAMETER, 1e-3, 1.0},
};

const unsigned model_state_vr[N_STATES] = {VR_X1, VR_X2};
const unsigned model_derivative_vr[N_STATES] = {VR_DER_X1, VR_DER_X2};

Status model_check(ModelInstance *m)
{
    const double *v = m->v;
    if (!(v[VR_T] > 0)) {
        log_error(m, "parameter T = %g (time constant) must be > 0.", v[VR_T]);
        return STATUS_ERROR;
    }
    if (!(v[VR_XI] >= 0)) {
        log_error(m, "parameter xi = %g (damping ratio) must be >= 0.", v[VR_XI]);
        return STATUS_ERROR;
    }
    if (!(v[VR_D] > 0)) {
        log_error(m, "parameter D = %g (stop position) must be > 0.", v[VR_D]);
        return STATUS_ERROR;
    }
    if (fabs(v[VR_X1]) > v[VR_D] * (1 + 1e-9)) {
        log_error(m, "initial x1 = %g lies beyond the stop D = %g.", v[VR_X1], v[VR_D]);
        return STATUS_ERROR;
    }
    return STATUS_OK;
}

/* spring force per unit mass towards k u, with x1 at position x */
static double force(const double *v, double x)
{
    return (v[VR_K] * v[VR_U] - x) / (v[VR_T] * v[VR_T]);
}

void model_derivatives(const ModelInstance *m, double dx[N_STATES])
{
    const double *v = m->v;
    if (m->modes[0] != 0) {
        dx[0] = 0.0;
        dx[1] = 0.0;
    } else {
        dx[0] = v[VR_X2];
        dx[1] = force(v, v[VR_X1]) - 2.0 * v[VR_XI] * v[VR_X2] / v[VR_T];
    }
}

void model_event_indicators(const ModelInstance *m, double z[N_EVENT_INDICATORS])
{
    const double *v = m->v;
    const double d = v[VR_D];
    /* free: distance to the stops (x1 units); at a stop: the outward force */
    z[0] = limiter_indicator(m->modes[0], v[VR_X1], d, force(v, d), force(v, -d),
                             d / (v[VR_T] * v[VR_T]));
}

void model_update_modes(ModelInstance *m)
{
    double *v = m->v;
    const double d = v[VR_D];
    const double eps = 1e-9 * d;
    int *mode = &m->modes[0];
    double x1 = v[VR_X1], x2 = v[VR_X2];

    if (*mode == 0) {
        if (x1 >= d - eps && x2 >= 0) {
            x1 = d;  /* reached the upper stop moving outward (or resting on it): inelastic impact */
            x2 = 0.0;
            if (force(v, d) > 0) *mode = 1;
        } else if (x1 <= -d + eps && x2 <= 0) {
            x1 = -d;
            x2 = 0.0;
            if (force(v, -d) < 0) *mode = -1;
        } else if (x1 > d) {
            x1 = d;  /* on the stop, already moving inward */
        } else if (x1 < -d) {
            x1 = -d;
        }
    } else if (*mode == 1 && force(v, d) < 0) {
        *mode = 0;
    } else if (*mode == -1 && force(v, -d) > 0) {
        *mode = 0;
    }
    if (*mode != 0) {
        x1 = *mode * d;
        x2 = 0.0;
    }
    if (x1 != v[VR_X1] || x2 != v[VR_X2]) {
        v[VR_X1] = x1;
        v[VR_X2] = x2;
        m->states_changed = true;
    }
}

void model_calculate(ModelInstance *m)
{
    double dx[N_STATES], z[N_EVENT_INDICATORS];
    model_derivatives(m, dx);
    model_event_indicators(m, z);
    m->v[VR_DER_X1] = dx[0];
    m->v[VR_DER_X2] = dx[1];
    m->v[VR_AT_STOP] = m->modes[0];
    m->v[VR_Z_STOP] = z[0];
}
