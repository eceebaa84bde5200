/* The Co-Simulation internal solver: classical RK4 on sub-steps of solver_step with event
   localization. A sub-step whose end has a negative event indicator is bisected (re-integrating
   from its start) until the crossing is bracketed within EVENT_TIME_TOLERANCE; the state just past
   the crossing goes through the model's event update (mode switch, clamp, velocity reset) and the
   rest of the sub-step is integrated in the new mode. The limiters are thus exact up to the RK4
   error of the free dynamics, not "integrate, then clip". */

#include <math.h>

#include "model.h"

#define EVENT_TIME_TOLERANCE 1e-13   /* s: bracket width of a located event */
#define MAX_BISECTIONS 80
#define MAX_EVENTS_PER_SUBSTEP 100   /* more means chattering: a modelling error, reported */
#define ACCURACY_LIMIT 1.0           /* rk4's accuracy ratio beyond which accuracy is lost */

/* fmax without the libm call (the solver's hot path): a NaN loses to a number, as in fmax. */
static inline double max_of(double a, double b)
{
    return (a > b || b != b) ? a : b;
}

/* RK4 over h from x0 into x1 (and m->v). Returns the accuracy ratio of the step: the largest
   |h (k4 - k1)| over max(|x0|, |x1|, nominal), per state. For x' = lambda x it is about
   |lambda h|^2 at |lambda h| < 1, so above ACCURACY_LIMIT the step is far beyond RK4's accurate
   range (local error of percents, or instability): the solver step is too large for the
   dynamics. The factors 0.5 h and h / 6 are formed once: the same products as written out per
   state, so the states are bit for bit those of the plain formula. */
static double rk4(ModelInstance *m, const double x0[], double h, double x1[])
{
#if N_STATES > 0
    double k1[N_STATES], k2[N_STATES], k3[N_STATES], k4[N_STATES];
    double worst = 0.0;
    const double half = 0.5 * h, sixth = h / 6.0;
    double *v = m->v;
    int i;
    const unsigned *s = model_state_vr;

    for (i = 0; i < N_STATES; i++) v[s[i]] = x0[i];
    model_derivatives(m, k1);
    for (i = 0; i < N_STATES; i++) v[s[i]] = x0[i] + half * k1[i];
    model_derivatives(m, k2);
    for (i = 0; i < N_STATES; i++) v[s[i]] = x0[i] + half * k2[i];
    model_derivatives(m, k3);
    for (i = 0; i < N_STATES; i++) v[s[i]] = x0[i] + h * k3[i];
    model_derivatives(m, k4);
    for (i = 0; i < N_STATES; i++) {
        const double x = x0[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        const double scale = max_of(max_of(fabs(x0[i]), fabs(x)), model_variables[s[i]].nominal);
        const double ratio = fabs(h * (k4[i] - k1[i])) / scale;
        x1[i] = x;
        v[s[i]] = x;
        if (ratio > worst || ratio != ratio) worst = ratio;
    }
    return worst;
#else
    (void)m; (void)x0; (void)h; (void)x1;
    return 0.0;
#endif
}

/* Does the state now in m->v violate the current modes (some indicator < 0)? */
static bool event_pending(ModelInstance *m)
{
#if N_EVENT_INDICATORS > 0
    double z[N_EVENT_INDICATORS];
    int i;
    model_event_indicators(m, z);
    for (i = 0; i < N_EVENT_INDICATORS; i++) {
        if (z[i] < 0) return true;
    }
#else
    (void)m;
#endif
    return false;
}

/* Are the states x (as m->v holds them) finite? */
static Status check_finite(ModelInstance *m, const double x[])
{
    int i;
    for (i = 0; i < N_STATES; i++) {
        if (!isfinite(x[i])) {
            log_error(m, "fmiDoStep: state %s became %g at t = %.17g (diverged).",
                      model_variables[model_state_vr[i]].name, x[i], m->time);
            return STATUS_ERROR;
        }
    }
    return STATUS_OK;
}

/* Integrate over h from m->time, handling every event inside; *accuracy takes the worst
   accuracy ratio of the sub-steps. */
static Status advance(ModelInstance *m, double h, double *accuracy)
{
    double x0[N_STATES_ALLOC], x1[N_STATES_ALLOC];
    double remaining = h, ratio;
    int events = 0, i, iter;

    while (remaining > 0) {
        for (i = 0; i < N_STATES; i++) x0[i] = m->v[model_state_vr[i]];
        ratio = rk4(m, x0, remaining, x1);
        if (!event_pending(m)) {
            m->time += remaining;
            *accuracy = max_of(*accuracy, ratio);
            return check_finite(m, x1);
        }
        {
            double lo = 0.0, hi = remaining;
            for (iter = 0; iter < MAX_BISECTIONS && hi - lo > EVENT_TIME_TOLERANCE; iter++) {
                double mid = 0.5 * (lo + hi);
                rk4(m, x0, mid, x1);
                if (event_pending(m)) {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            *accuracy = max_of(*accuracy, rk4(m, x0, hi, x1));
            m->time += hi;
            remaining -= hi;
        }
        model_update_modes(m);
        m->states_changed = false;
        if (++events > MAX_EVENTS_PER_SUBSTEP) {
            log_error(m, "fmiDoStep: more than %d events within one solver step at t = %.17g "
                         "(chattering).", MAX_EVENTS_PER_SUBSTEP, m->time);
            return STATUS_ERROR;
        }
        log_message(m, STATUS_OK, "logEvents", "event at t = %.17g", m->time);
    }
    for (i = 0; i < N_STATES; i++) x1[i] = m->v[model_state_vr[i]];
    return check_finite(m, x1);
}

Status solver_do_step(ModelInstance *m, double current_time, double step_size)
{
    double h, end = current_time + step_size, step_accuracy = 0.0;
    long n, k;

    if (!(step_size > 0) || !isfinite(step_size)) {
        log_error(m, "fmiDoStep: communication step size %g must be > 0.", step_size);
        return STATUS_ERROR;
    }
    if (fabs(current_time - m->time) > 1e-9 * (1.0 + fabs(m->time))) {
        log_error(m, "fmiDoStep: currentCommunicationPoint %.17g differs from the FMU's time "
                     "%.17g.", current_time, m->time);
        return STATUS_ERROR;
    }
    m->time = current_time;

    /* Inputs may have jumped at this communication point: modes follow them first. */
    model_update_modes(m);
    m->states_changed = false;

#ifdef VR_SOLVER_STEP
    n = (long)ceil(step_size / m->v[VR_SOLVER_STEP] - 1e-9);
#else
    n = 1;
#endif
    if (n < 1) n = 1;
    h = step_size / (double)n;
    for (k = 0; k < n; k++) {
        double target = (k == n - 1) ? end : current_time + (double)(k + 1) * h;
        Status status = advance(m, target - m->time, &step_accuracy);
        if (status != STATUS_OK) {
            return status;
        }
    }
    m->time = end;
    model_calculate(m);
    if (!(step_accuracy <= ACCURACY_LIMIT)) {
        /* The states are those of RK4, but not accurate ones: say so instead of returning OK. */
        log_message(m, STATUS_WARNING, "logStatusWarning",
                    "fmiDoStep: loss of accuracy at t = %.17g: the solver step %g s is too large "
                    "for the dynamics (accuracy ratio %.3g > %g); set a smaller solver_step.",
                    m->time, h, step_accuracy, ACCURACY_LIMIT);
        return STATUS_WARNING;
    }
    return STATUS_OK;
}
