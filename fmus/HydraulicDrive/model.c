/* HydraulicDrive (docs/plants.md, section 3): pump cradle, pressure with relief valve, motor, load.

     T_g gamma' = k u - gamma                 cradle limiter |gamma| <= D1 (saturation type)
     (V/E) p'   = G gamma - q omega - L p     relief valve |p| <= D2, p in MPa here
     J omega'   = q p - b omega
     phi'       = omega

   Parameters are SI (p in Pa inside the equations); the state p is in MPa. */

#include <math.h>

#include "model.h"

#define MPA 1e6

enum { MODE_GAMMA = 0, MODE_P = 1 };

const VariableInfo model_variables[N_VARIABLES] = {
    [VR_TIME_] = {"time", TYPE_REAL, KIND_TIME, 0.0, 1.0},
    [VR_U] = {"u", TYPE_REAL, KIND_INPUT, 0.0, 1.0},
    [VR_GAMMA] = {"gamma", TYPE_REAL, KIND_STATE, 0.0, 0.3},
    [VR_P] = {"p", TYPE_REAL, KIND_STATE, 0.0, 20.0},
    [VR_OMEGA] = {"omega", TYPE_REAL, KIND_STATE, 0.0, 100.0},
    [VR_PHI] = {"phi", TYPE_REAL, KIND_STATE, 0.0, 10.0},
    [VR_DER_GAMMA] = {"der(gamma)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_DER_P] = {"der(p)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_DER_OMEGA] = {"der(omega)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_DER_PHI] = {"der(phi)", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_GAMMA_LIMITED] = {"gamma_limited", TYPE_INTEGER, KIND_OUTPUT, 0.0, 1.0},
    [VR_P_LIMITED] = {"p_limited", TYPE_INTEGER, KIND_OUTPUT, 0.0, 1.0},
    [VR_Z_GAMMA] = {"z_gamma", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_Z_P] = {"z_p", TYPE_REAL, KIND_LOCAL, 0.0, 1.0},
    [VR_E] = {"E", TYPE_REAL, KIND_PARAMETER, 1.4e9, 1.0},
    [VR_V] = {"V", TYPE_REAL, KIND_PARAMETER, 0.8e-3, 1.0},
    [VR_G] = {"G", TYPE_REAL, KIND_PARAMETER, 3.333e-3, 1.0},
    [VR_Q] = {"q", TYPE_REAL, KIND_PARAMETER, 6.366e-6, 1.0},
    [VR_L] = {"L", TYPE_REAL, KIND_PARAMETER, 2.0e-12, 1.0},
    [VR_J] = {"J", TYPE_REAL, KIND_PARAMETER, 1.0, 1.0},
    [VR_B] = {"b", TYPE_REAL, KIND_PARAMETER, 0.1, 1.0},
    [VR_D1] = {"D1", TYPE_REAL, KIND_PARAMETER, 0.3, 1.0},
    [VR_D2] = {"D2", TYPE_REAL, KIND_PARAMETER, 20.0, 1.0},
    [VR_T_G] = {"T_g", TYPE_REAL, KIND_PARAMETER, 0.05, 1.0},
    [VR_K] = {"k", TYPE_REAL, KIND_PARAMETER, 0.06, 1.0},
    [VR_SOLVER_STEP_] = {"solver_step", TYPE_REAL, KIND_PARAMETER, 1e-3, 1.0},
};

const unsigned model_state_vr[N_STATES] = {VR_GAMMA, VR_P, VR_OMEGA, VR_PHI};
const unsigned model_derivative_vr[N_STATES] = {VR_DER_GAMMA, VR_DER_P, VR_DER_OMEGA, VR_DER_PHI};

Status model_check(ModelInstance *m)
{
    static const int positive[] = {VR_E, VR_V, VR_G, VR_Q, VR_J, VR_D1, VR_D2, VR_T_G};
    size_t i;
    const double *v = m->v;
    for (i = 0; i < sizeof(positive) / sizeof(positive[0]); i++) {
        if (!(v[positive[i]] > 0)) {
            log_error(m, "parameter %s = %g must be > 0.", model_variables[positive[i]].name,
                      v[positive[i]]);
            return STATUS_ERROR;
        }
    }
    if (v[VR_L] < 0 || v[VR_B] < 0) {
        log_error(m, "parameters L = %g and b = %g must be >= 0.", v[VR_L], v[VR_B]);
        return STATUS_ERROR;
    }
    if (fabs(v[VR_GAMMA]) > v[VR_D1] * (1 + 1e-9)) {
        log_error(m, "initial gamma = %g lies outside the cradle limit D1 = %g.", v[VR_GAMMA], v[VR_D1]);
        return STATUS_ERROR;
    }
    if (fabs(v[VR_P]) > v[VR_D2] * (1 + 1e-9)) {
        log_error(m, "initial p = %g MPa lies outside the relief setting D2 = %g MPa.", v[VR_P], v[VR_D2]);
        return STATUS_ERROR;
    }
    return STATUS_OK;
}

static double free_gamma_rate(const double *v, double gamma)
{
    return (v[VR_K] * v[VR_U] - gamma) / v[VR_T_G];
}

/* MPa/s with p in MPa */
static double free_p_rate(const double *v, double p)
{
    return v[VR_E] / v[VR_V] * (v[VR_G] * v[VR_GAMMA] - v[VR_Q] * v[VR_OMEGA] - v[VR_L] * MPA * p) / MPA;
}

void model_derivatives(const ModelInstance *m, double dx[N_STATES])
{
    const double *v = m->v;
    dx[0] = m->modes[MODE_GAMMA] != 0 ? 0.0 : free_gamma_rate(v, v[VR_GAMMA]);
    dx[1] = m->modes[MODE_P] != 0 ? 0.0 : free_p_rate(v, v[VR_P]);
    dx[2] = (v[VR_Q] * MPA * v[VR_P] - v[VR_B] * v[VR_OMEGA]) / v[VR_J];
    dx[3] = v[VR_OMEGA];
}

/* The free rates at the bounds cost divisions; only those the present mode reads are formed
   (the indicators and updates are evaluated after every solver sub-step). */
void model_event_indicators(const ModelInstance *m, double z[N_EVENT_INDICATORS])
{
    const double *v = m->v;
    const double d1 = v[VR_D1], d2 = v[VR_D2];
    const int mg = m->modes[MODE_GAMMA], mp = m->modes[MODE_P];
    /* rate scales: full cradle stroke over T_g; pressure rise rate of the full pump flow */
    z[0] = limiter_indicator(mg, v[VR_GAMMA], d1, mg == 1 ? free_gamma_rate(v, d1) : 0.0,
                             mg == -1 ? free_gamma_rate(v, -d1) : 0.0,
                             mg != 0 ? d1 / v[VR_T_G] : 0.0);
    z[1] = limiter_indicator(mp, v[VR_P], d2, mp == 1 ? free_p_rate(v, d2) : 0.0,
                             mp == -1 ? free_p_rate(v, -d2) : 0.0,
                             mp != 0 ? v[VR_E] / v[VR_V] * v[VR_G] * d1 / MPA : 0.0);
}

void model_update_modes(ModelInstance *m)
{
    double *v = m->v;
    int pass;
    bool upper, lower;
    const double d1 = v[VR_D1], d2 = v[VR_D2];
    /* The relief valve's free rate depends on gamma: a second pass settles a cradle switch. */
    for (pass = 0; pass < 2; pass++) {
        limiter_rates_read(m->modes[MODE_GAMMA], v[VR_GAMMA], d1, &upper, &lower);
        if (limiter_update(&m->modes[MODE_GAMMA], &v[VR_GAMMA], d1,
                           upper ? free_gamma_rate(v, d1) : 0.0,
                           lower ? free_gamma_rate(v, -d1) : 0.0)) {
            m->states_changed = true;
        }
        limiter_rates_read(m->modes[MODE_P], v[VR_P], d2, &upper, &lower);
        if (limiter_update(&m->modes[MODE_P], &v[VR_P], d2, upper ? free_p_rate(v, d2) : 0.0,
                           lower ? free_p_rate(v, -d2) : 0.0)) {
            m->states_changed = true;
        }
    }
}

void model_calculate(ModelInstance *m)
{
    double dx[N_STATES], z[N_EVENT_INDICATORS];
    int i;
    model_derivatives(m, dx);
    model_event_indicators(m, z);
    for (i = 0; i < N_STATES; i++) {
        m->v[model_derivative_vr[i]] = dx[i];
    }
    m->v[VR_GAMMA_LIMITED] = m->modes[MODE_GAMMA];
    m->v[VR_P_LIMITED] = m->modes[MODE_P];
    m->v[VR_Z_GAMMA] = z[0];
    m->v[VR_Z_P] = z[1];
}
