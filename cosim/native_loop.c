/* Closed loop of a Co-Simulation FMU (FMI 2.0 or 3.0, through its C API) and a controller in one
 * native loop; driven through ctypes by cosim/native_loop.py, which compiles this file with the
 * system's C compiler at first use (cached by hash).
 *
 * The FMI types are declared here from the standards (the ABI is fixed: value references are
 * 32-bit unsigned, statuses int-sized enums, FMI 2.0 booleans int, FMI 3.0 booleans bool), so no
 * header has to be found at build time. The controller is either a generated network function
 * (export/network_c.py: void f(const double *in, double *out), in = [state, reference]) or the
 * gain of u = -K x; either way u is clipped to the actuator limits before it reaches the FMU.
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void (*net_fn)(const double *in, double *out);

/* element types of a variable group: how values convert to and from double */
enum { T_F64, T_F32, T_I8, T_U8, T_I16, T_U16, T_I32, T_U32, T_I64, T_U64, T_INT_BOOL, T_BOOL };

#define MAX_GROUPS 64
#define MAX_VALUES 256
#define MSG_LEN 1024

typedef struct {
    void *fn;       /* fmi2Get/Set<Type> or fmi3Get/Set<Type> */
    int type;
    int n;
    uint32_t vr[MAX_VALUES];
    int pos[MAX_VALUES];  /* index of each value in the row it is read into or set from */
} Group;

typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocate)(size_t, size_t);
    void (*release)(void *);
    void (*step_finished)(void *, int);
    void *environment;
} Fmi2Callbacks;

typedef struct {
    int version;
    void *lib;
    void *inst;
    int fresh;  /* instantiated and not yet initialized: no reset needed */
    char *name, *guid, *resources;
    void *instantiate, *free_instance, *setup, *enter_init, *exit_init, *reset, *do_step;
    Fmi2Callbacks callbacks;
    Group get[MAX_GROUPS], input[MAX_GROUPS], start[MAX_GROUPS];
    int n_get, n_input, n_start;
    char msg[MSG_LEN];
} Loop;

static void note(Loop *L, const char *category, const char *message) {
    snprintf(L->msg, MSG_LEN, "%s: %s", category ? category : "", message ? message : "");
}

static void log_fmi2(void *env, const char *name, int status, const char *category, const char *fmt, ...) {
    char text[MSG_LEN];
    va_list ap;
    (void)name;
    (void)status;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt ? fmt : "", ap);
    va_end(ap);
    note((Loop *)env, category, text);
}

static void log_fmi3(void *env, int status, const char *category, const char *message) {
    (void)status;
    note((Loop *)env, category, message);
}

static int instantiate(Loop *L) {
    if (L->version == 3) {
        typedef void *(*F)(const char *, const char *, const char *, bool, bool, bool, bool,
                           const uint32_t *, size_t, void *, void *, void *);
        L->inst = ((F)L->instantiate)(L->name, L->guid, L->resources, false, false, false, false,
                                      NULL, 0, L, (void *)log_fmi3, NULL);
    } else {
        typedef void *(*F)(const char *, int, const char *, const char *, const Fmi2Callbacks *, int, int);
        L->inst = ((F)L->instantiate)(L->name, 1, L->guid, L->resources, &L->callbacks, 0, 0);
    }
    L->fresh = 1;
    return L->inst ? 0 : -1;
}

static void free_instance(Loop *L) {
    if (L->inst) ((void (*)(void *))L->free_instance)(L->inst);
    L->inst = NULL;
}

static void *symbol(Loop *L, const char *name) {
    void *p = dlsym(L->lib, name);
    if (!p) snprintf(L->msg, MSG_LEN, "the library does not export %s", name);
    return p;
}

const char *cl_message(Loop *L) { return L->msg; }

/* Open the FMU's shared library and instantiate it for Co-Simulation. On failure the handle is
 * returned anyway with the reason in cl_message and cl_ok false. */
Loop *cl_open(const char *library, int version, const char *guid, const char *resources,
              const char *name) {
    Loop *L = calloc(1, sizeof(Loop));
    const char *v = version == 3 ? "fmi3" : "fmi2";
    char fn[64];
    L->version = version;
    L->name = strdup(name);
    L->guid = strdup(guid);
    L->resources = strdup(resources);
    L->callbacks.logger = log_fmi2;
    L->callbacks.allocate = calloc;
    L->callbacks.release = free;
    L->callbacks.environment = L;
    L->lib = dlopen(library, RTLD_NOW | RTLD_LOCAL);
    if (!L->lib) {
        snprintf(L->msg, MSG_LEN, "dlopen: %s", dlerror());
        return L;
    }
#define BIND(field, suffix) \
    snprintf(fn, sizeof fn, "%s%s", v, suffix); \
    if (!(L->field = symbol(L, fn))) return L;
    BIND(instantiate, version == 3 ? "InstantiateCoSimulation" : "Instantiate")
    BIND(free_instance, "FreeInstance")
    BIND(enter_init, "EnterInitializationMode")
    BIND(exit_init, "ExitInitializationMode")
    BIND(reset, "Reset")
    BIND(do_step, "DoStep")
    if (version == 2) {
        BIND(setup, "SetupExperiment")
    }
#undef BIND
    if (instantiate(L) != 0 && !L->msg[0]) snprintf(L->msg, MSG_LEN, "%sInstantiate returned NULL", v);
    return L;
}

int cl_ok(Loop *L) { return L->inst != NULL; }

void cl_close(Loop *L) {
    if (!L) return;
    free_instance(L);
    if (L->lib) dlclose(L->lib);
    free(L->name);
    free(L->guid);
    free(L->resources);
    free(L);
}

/* A group of variables of one type: kind 0 read after every step (positions: columns of the
 * recorded row), 1 the inputs (positions in u), 2 set before every initialization (positions in
 * the run's start row). */
int cl_add_group(Loop *L, int kind, const char *function, int type, int n, const uint32_t *vr,
                 const int *pos) {
    Group *g;
    int *count = kind == 0 ? &L->n_get : kind == 1 ? &L->n_input : &L->n_start;
    if (*count >= MAX_GROUPS || n > MAX_VALUES) {
        snprintf(L->msg, MSG_LEN, "too many variables (at most %d groups of %d)", MAX_GROUPS, MAX_VALUES);
        return -1;
    }
    g = (kind == 0 ? L->get : kind == 1 ? L->input : L->start) + *count;
    if (!(g->fn = symbol(L, function))) return -1;
    g->type = type;
    g->n = n;
    memcpy(g->vr, vr, n * sizeof(uint32_t));
    memcpy(g->pos, pos, n * sizeof(int));
    ++*count;
    return 0;
}

static int call_values(Loop *L, const Group *g, void *values) {
    if (L->version == 3) {
        typedef int (*F)(void *, const uint32_t *, size_t, void *, size_t);
        return ((F)g->fn)(L->inst, g->vr, (size_t)g->n, values, (size_t)g->n);
    }
    typedef int (*F)(void *, const uint32_t *, size_t, void *);
    return ((F)g->fn)(L->inst, g->vr, (size_t)g->n, values);
}

static int get_group(Loop *L, const Group *g, double *row) {
    union { double f64[MAX_VALUES]; float f32[MAX_VALUES]; int8_t i8[MAX_VALUES];
            uint8_t u8[MAX_VALUES]; int16_t i16[MAX_VALUES]; uint16_t u16[MAX_VALUES];
            int32_t i32[MAX_VALUES]; uint32_t u32[MAX_VALUES]; int64_t i64[MAX_VALUES];
            uint64_t u64[MAX_VALUES]; bool b[MAX_VALUES]; } v;
    int status = call_values(L, g, &v), i;
    for (i = 0; i < g->n; ++i) {
        double x;
        switch (g->type) {
        case T_F64: x = v.f64[i]; break;
        case T_F32: x = v.f32[i]; break;
        case T_I8: x = v.i8[i]; break;
        case T_U8: x = v.u8[i]; break;
        case T_I16: x = v.i16[i]; break;
        case T_U16: x = v.u16[i]; break;
        case T_I32: case T_INT_BOOL: x = v.i32[i]; break;
        case T_U32: x = v.u32[i]; break;
        case T_I64: x = (double)v.i64[i]; break;
        case T_U64: x = (double)v.u64[i]; break;
        default: x = v.b[i]; break;
        }
        row[g->pos[i]] = x;
    }
    return status;
}

static int set_group(Loop *L, const Group *g, const double *row) {
    union { double f64[MAX_VALUES]; float f32[MAX_VALUES]; int8_t i8[MAX_VALUES];
            uint8_t u8[MAX_VALUES]; int16_t i16[MAX_VALUES]; uint16_t u16[MAX_VALUES];
            int32_t i32[MAX_VALUES]; uint32_t u32[MAX_VALUES]; int64_t i64[MAX_VALUES];
            uint64_t u64[MAX_VALUES]; bool b[MAX_VALUES]; } v;
    int i;
    for (i = 0; i < g->n; ++i) {
        double x = row[g->pos[i]];
        switch (g->type) {
        case T_F64: v.f64[i] = x; break;
        case T_F32: v.f32[i] = (float)x; break;
        case T_I8: v.i8[i] = (int8_t)llround(x); break;
        case T_U8: v.u8[i] = (uint8_t)llround(x); break;
        case T_I16: v.i16[i] = (int16_t)llround(x); break;
        case T_U16: v.u16[i] = (uint16_t)llround(x); break;
        case T_I32: v.i32[i] = (int32_t)llround(x); break;
        case T_INT_BOOL: v.i32[i] = x != 0.0; break;
        case T_U32: v.u32[i] = (uint32_t)llround(x); break;
        case T_I64: v.i64[i] = (int64_t)llround(x); break;
        case T_U64: v.u64[i] = (uint64_t)llround(x); break;
        default: v.b[i] = x != 0.0; break;
        }
    }
    return call_values(L, g, &v);
}

static int initialize(Loop *L, const double *start) {
    int g, status = 0;
    if (!L->fresh && (status = ((int (*)(void *))L->reset)(L->inst)) > 1) return status;
    L->fresh = 0;
    for (g = 0; g < L->n_start; ++g)
        if ((status = set_group(L, L->start + g, start)) > 1) return status;
    if (L->version == 3) {
        typedef int (*F)(void *, bool, double, double, bool, double);
        if ((status = ((F)L->enter_init)(L->inst, false, 0.0, 0.0, false, 0.0)) > 1) return status;
    } else {
        typedef int (*S)(void *, int, double, double, int, double);
        typedef int (*F)(void *);
        if ((status = ((S)L->setup)(L->inst, 0, 0.0, 0.0, 0, 0.0)) > 1) return status;
        if ((status = ((F)L->enter_init)(L->inst)) > 1) return status;
    }
    return ((int (*)(void *))L->exit_init)(L->inst);
}

static int do_step(Loop *L, double t, double ts) {
    if (L->version == 3) {
        typedef int (*F)(void *, double, double, bool, bool *, bool *, bool *, double *);
        bool event, terminate, early;
        double last;
        return ((F)L->do_step)(L->inst, t, ts, true, &event, &terminate, &early, &last);
    }
    typedef int (*F)(void *, double, double, int);
    return ((F)L->do_step)(L->inst, t, ts, 1);
}

static int read_row(Loop *L, double *row) {
    int g, status = 0, s;
    for (g = 0; g < L->n_get; ++g)
        if ((s = get_group(L, L->get + g, row)) > status) status = s;
    return status;
}

/* n_runs closed loops of `steps` samples of ts seconds. Run j starts from the start row
 * starts[j] (n_start values: parameters, then initial states), records raw[j] (steps+1, n_read)
 * and u[j] (steps, n_u). The controller sees in = [raw[cols_x], ref[j]] (n_x + n_ref). A run
 * whose FMU fails gets fail[j] = the failing step (-2 at initialization, -1 when it ran through),
 * its message in messages[j] (msg_len chars), NaN for the rest, and the instance is replaced.
 * Returns 0, or -1 when no instance could be made (cl_message says why). */
int cl_run(Loop *L, int n_runs, int steps, double ts, int n_start, const double *starts,
           int n_read, double *raw, int n_x, const int *cols_x, int n_ref, const double *ref,
           int n_u, const double *u_min, const double *u_max, net_fn net, const double *gain,
           double *u_out, int *fail, char *messages, int msg_len) {
    double in[MAX_VALUES], u[MAX_VALUES];
    int j, k, i, c, g;
    for (j = 0; j < n_runs; ++j) {
        double *row = raw + (size_t)j * (steps + 1) * n_read;
        double *uj = u_out + (size_t)j * steps * n_u;
        int failed_at = -1;
        if (!L->inst && instantiate(L) != 0) return -1;
        L->msg[0] = 0;
        if (initialize(L, starts + (size_t)j * n_start) > 1 || read_row(L, row) > 1) failed_at = -2;
        for (i = 0; i < n_ref; ++i) in[n_x + i] = ref[(size_t)j * n_ref + i];
        for (k = 0; k < steps && failed_at == -1; ++k) {
            double *now = row + (size_t)k * n_read;
            for (i = 0; i < n_x; ++i) in[i] = now[cols_x[i]];
            if (net) {
                net(in, u);
            } else {
                for (c = 0; c < n_u; ++c) {
                    double z = 0.0;
                    for (i = 0; i < n_x; ++i) z -= gain[c * n_x + i] * in[i];
                    u[c] = z;
                }
            }
            for (c = 0; c < n_u; ++c) {
                double x = u[c] < u_min[c] ? u_min[c] : u[c] > u_max[c] ? u_max[c] : u[c];
                uj[(size_t)k * n_u + c] = x;
                u[c] = x;
            }
            for (g = 0; g < L->n_input && failed_at == -1; ++g)
                if (set_group(L, L->input + g, u) > 1) failed_at = k;
            if (failed_at == -1 && (do_step(L, k * ts, ts) > 1 || read_row(L, now + n_read) > 1))
                failed_at = k;
        }
        fail[j] = failed_at;
        if (failed_at != -1) {
            int from = failed_at < 0 ? 0 : failed_at + 1;
            for (i = from * n_read; i < (steps + 1) * n_read; ++i) row[i] = NAN;
            for (i = (failed_at < 0 ? 0 : failed_at) * n_u; i < steps * n_u; ++i) uj[i] = NAN;
            snprintf(messages + (size_t)j * msg_len, msg_len, "%s", L->msg);
            free_instance(L);
        }
    }
    return 0;
}
