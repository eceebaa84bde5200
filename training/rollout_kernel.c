/* The controller's training rollout and its gradient in plain C (cosim.training.rollout_kernel).

   The closed loop controller -> fused imitator over the horizon, every activation kept, each
   trajectory's loss as cosim.training.rollout.rollout_loss computes it (no reference), then
   reverse mode through time to the gradient of that loss in every controller weight. The layer
   sizes come at run time (rk_problem), so one compiled library serves every network.

   Trajectories run LANES side by side: every value is stored as [dimension][lane] and every
   inner loop runs over the lanes, independent sums the compiler vectorizes (a network's own
   widths, 1 to 24 here, are too small for that). No operation mixes lanes, so each trajectory
   gets the bits it would get alone. Blocks of lanes are split over threads in fixed contiguous
   ranges and each trajectory writes its own gradient row; rk_reduce sums the rows in trajectory
   order: the result does not depend on the number of threads.

   Parameters are packed as torch's controller.parameters(): per linear layer the weight
   (out x in, row-major) then the bias. The imitator comes fused (training/rollout.py,
   FusedImitator) in the same packing: first layer on [x, u], ReLU hidden layers, a linear last
   layer with the output scaling folded in. */

#define _POSIX_C_SOURCE 200112L
#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#define RK_MAX_LAYERS 16
#define LANES 8             /* four pairs: the vector code below is written for 8 */
#define EACH for (int t = 0; t < LANES; t++)

enum { ACT_LEAKY_RELU = 0, ACT_RELU = 1, ACT_TANH = 2 };
enum { LOSS_ITAE = 0, LOSS_IAE = 1, LOSS_MSE = 2 };

typedef struct {
    int n_x, n_u, steps;
    int c_layers;              /* controller linear layers */
    const int *c_sizes;        /* c_layers + 1 widths: n_x, hidden..., n_u */
    const double *c_params;
    const double *c_scale;     /* n_x input scales */
    int c_act, zero_origin;
    const double *u_min, *u_max;
    int m_layers;              /* imitator linear layers */
    const int *m_sizes;        /* m_layers + 1 widths: n_x + n_u, hidden..., n_x */
    const double *m_params;
    int residual;
    const double *lower, *upper;   /* n_x clamp bounds (+-inf where free) */
    int loss, out_index;
    double y_scale, ts, soft_band, soft_band_relative, effort_weight, terminal_weight;
    const double *u_scale, *state_scale;
    double overshoot_weight;
} rk_problem;

/* offsets (in doubles) of one step's record and of the parameters; the record's offsets count
   whole lane vectors (dimension x LANES) */
typedef struct {
    long stride, n_params, width;
    long x, v, u, t, pre;
    long cz[RK_MAX_LAYERS], ca[RK_MAX_LAYERS], mh[RK_MAX_LAYERS];
    long cw[RK_MAX_LAYERS], mw[RK_MAX_LAYERS];
    const double *origin;      /* a record of the controller at the origin (state 0) */
} layout;

static int make_layout(const rk_problem *p, layout *o) {
    long at = 0, w = 0, mw = 0, width = p->n_x + p->n_u;
    if (p->c_layers < 1 || p->c_layers > RK_MAX_LAYERS || p->m_layers < 0 ||
        p->m_layers > RK_MAX_LAYERS)
        return -1;
    o->x = at; at += p->n_x * LANES;
    o->v = at; at += p->n_x * LANES;
    for (int l = 0; l < p->c_layers; l++) {
        int out = p->c_sizes[l + 1];
        o->cz[l] = at; at += out * LANES;
        o->ca[l] = at; at += out * LANES;
        o->cw[l] = w; w += (long)out * p->c_sizes[l] + out;
        if (out > width) width = out;
    }
    o->t = at; at += p->n_u * LANES;
    o->u = at; at += p->n_u * LANES;
    for (int l = 0; l < p->m_layers; l++) {
        int out = p->m_sizes[l + 1];
        o->mh[l] = at; at += out * LANES;
        o->mw[l] = mw; mw += (long)out * p->m_sizes[l] + out;
        if (out > width) width = out;
    }
    o->pre = at; at += p->n_x * LANES;
    o->stride = at, o->n_params = w, o->width = width;
    return 0;
}

long rk_n_params(const rk_problem *p) {
    layout o;
    return make_layout(p, &o) ? -1 : o.n_params;
}

static double sgn(double v) { return v > 0 ? 1.0 : (v < 0 ? -1.0 : 0.0); }

/* A lane vector (LANES = 8 doubles) as four GNU C vectors of two, each sum held in its own
   register (SSE2 pairs on plain x86-64; a wider vector type gets spilled to the stack) */
typedef double v2 __attribute__((vector_size(2 * sizeof(double))));
#define SPLAT(c) ((v2){(c), (c)})
typedef long long v2i __attribute__((vector_size(2 * sizeof(long long))));

/* per element m ? a : b for m from a vector comparison (all bits or none): no branch, so the
   random signs of activations cost no mispredictions */
static inline v2 pick(v2i m, v2 a, v2 b) { return (v2)(((v2i)a & m) | ((v2i)b & ~m)); }

/* a = act(z) over n doubles (a multiple of LANES) */
static void act_lanes(int kind, const double *z, double *a, long n) {
    if (kind == ACT_TANH) {
        for (long i = 0; i < n; i++) a[i] = tanh(z[i]);
        return;
    }
    const v2 *zv = (const v2 *)z, zero = SPLAT(0.0), left = SPLAT(0.01);
    v2 *av = (v2 *)a;
    for (long i = 0; i < n / 2; i++)
        av[i] = pick(zv[i] > zero, zv[i], kind == ACT_RELU ? zero : left * zv[i]);
}

/* g *= act'(z) over n doubles, a = act(z) (torch's rules: the ReLUs take the left slope at 0) */
static void act_slope_lanes(int kind, const double *z, const double *a, double *g, long n) {
    const v2 *zv = (const v2 *)z, *av = (const v2 *)a, one = SPLAT(1.0), zero = SPLAT(0.0);
    v2 left = SPLAT(kind == ACT_RELU ? 0.0 : 0.01), *gv = (v2 *)g;
    for (long i = 0; i < n / 2; i++)
        gv[i] *= kind == ACT_TANH ? one - av[i] * av[i] : pick(zv[i] > zero, one, left);
}

/* g = h > 0 ? g : 0 over n doubles: the ReLU's backward from its output h */
static void relu_mask(const double *h, double *g, long n) {
    const v2 *hv = (const v2 *)h, zero = SPLAT(0.0);
    v2 *gv = (v2 *)g;
    for (long i = 0; i < n / 2; i++) gv[i] = pick(hv[i] > zero, gv[i], zero);
}

/* out (n_out lanes) = W (n_out x n_in) in + b */
static void affine(const double *restrict w, int n_out, int n_in, const double *restrict in,
                   double *restrict out) {
    const double *b = w + (long)n_out * n_in;
    const v2 *x = (const v2 *)in;
    v2 *y = (v2 *)out;
    for (int i = 0; i < n_out; i++) {
        const double *row = w + (long)i * n_in;
        v2 a0 = SPLAT(0.0), a1 = a0, a2 = a0, a3 = a0;
        for (int j = 0; j < n_in; j++) {
            v2 c = SPLAT(row[j]);
            const v2 *xj = x + 4 * j;
            a0 += c * xj[0]; a1 += c * xj[1]; a2 += c * xj[2]; a3 += c * xj[3];
        }
        v2 bi = SPLAT(b[i]);
        y[4 * i] = a0 + bi; y[4 * i + 1] = a1 + bi; y[4 * i + 2] = a2 + bi; y[4 * i + 3] = a3 + bi;
    }
}

/* g_in (n_in lanes) = W^T g_out */
static void affine_back(const double *restrict w, int n_out, int n_in,
                        const double *restrict g_out, double *restrict g_in) {
    const v2 *g = (const v2 *)g_out;
    v2 *y = (v2 *)g_in;
    for (int j = 0; j < n_in; j++) {
        v2 a0 = SPLAT(0.0), a1 = a0, a2 = a0, a3 = a0;
        for (int i = 0; i < n_out; i++) {
            v2 c = SPLAT(w[(long)i * n_in + j]);
            const v2 *gi = g + 4 * i;
            a0 += c * gi[0]; a1 += c * gi[1]; a2 += c * gi[2]; a3 += c * gi[3];
        }
        y[4 * j] = a0; y[4 * j + 1] = a1; y[4 * j + 2] = a2; y[4 * j + 3] = a3;
    }
}

/* gW += g_out in^T, gb += g_out, per lane (gw: n_params entries of LANES) */
static void affine_grad(double *restrict gw, int n_out, int n_in, const double *restrict g_out,
                        const double *restrict in) {
    v2 *row = (v2 *)gw, *gb = row + 4 * (long)n_out * n_in;
    const v2 *g = (const v2 *)g_out, *x = (const v2 *)in;
    for (int i = 0; i < n_out; i++) {
        v2 g0 = g[4 * i], g1 = g[4 * i + 1], g2 = g[4 * i + 2], g3 = g[4 * i + 3];
        for (int j = 0; j < n_in; j++) {
            v2 *r = row + 4 * ((long)i * n_in + j);
            const v2 *xj = x + 4 * j;
            r[0] += g0 * xj[0]; r[1] += g1 * xj[1]; r[2] += g2 * xj[2]; r[3] += g3 * xj[3];
        }
        gb[4 * i] += g0; gb[4 * i + 1] += g1; gb[4 * i + 2] += g2; gb[4 * i + 3] += g3;
    }
}

/* the controller on the record's states: v, the layers, tanh and u; with shift (and
   zero_origin) its value at the origin taken off z */
static void controller_forward(const rk_problem *p, const layout *o, double *r, int shift) {
    int n_x = p->n_x, n_u = p->n_u, L = p->c_layers;
    const double *x = r + o->x;
    double *v = r + o->v, *u = r + o->u, *th = r + o->t;
    for (int j = 0; j < n_x; j++) EACH v[j * LANES + t] = x[j * LANES + t] / p->c_scale[j];
    const double *in = v;
    for (int l = 0; l < L; l++) {
        int out = p->c_sizes[l + 1];
        double *z = r + o->cz[l];
        affine(p->c_params + o->cw[l], out, p->c_sizes[l], in, z);
        if (l < L - 1) {
            double *a = r + o->ca[l];
            act_lanes(p->c_act, z, a, (long)out * LANES);
            in = a;
        }
    }
    double *z = r + o->cz[L - 1];
    for (int i = 0; i < n_u; i++) {
        double hi = p->u_max[i], lo = p->u_min[i];
        double *zi = z + i * LANES, *ti = th + i * LANES;
        if (shift && p->zero_origin) {
            const double *h = o->origin + o->cz[L - 1] + i * LANES;
            EACH zi[t] -= h[t];
        }
        EACH ti[t] = tanh(zi[t]);
        v2 *ui = (v2 *)(u + i * LANES), half = SPLAT(0.5 * (hi - lo)), mid = SPLAT(0.5 * (hi + lo));
        for (int q = 0; q < LANES / 2; q++) {
            v2 zq = ((v2 *)zi)[q], tq = ((v2 *)ti)[q];
            ui[q] = p->zero_origin ? pick(zq >= SPLAT(0.0), SPLAT(hi), SPLAT(-lo)) * tq
                                   : mid + half * tq;
        }
    }
}

static void step_forward(const rk_problem *p, const layout *o, double *r, const double *s,
                         double *next, double *tmp) {
    int n_x = p->n_x, n_u = p->n_u, M = p->m_layers;
    const double *x = r + o->x, *u = r + o->u, *in;
    controller_forward(p, o, r, 1);
    memcpy(tmp, x, sizeof(double) * n_x * LANES);
    memcpy(tmp + n_x * LANES, u, sizeof(double) * n_u * LANES);
    in = tmp;
    double *d = tmp + (n_x + n_u) * LANES;
    for (int l = 0; l < M; l++) {
        int out = p->m_sizes[l + 1];
        double *h = l < M - 1 ? r + o->mh[l] : d;
        affine(p->m_params + o->mw[l], out, p->m_sizes[l], in, h);
        if (l < M - 1)
            relu_mask(h, h, (long)out * LANES);
        in = h;
    }
    const v2 *xv = (const v2 *)x, *dv = (const v2 *)d, *sv = (const v2 *)s;
    v2 *pre = (v2 *)(r + o->pre), *nv = (v2 *)next;
    for (int j = 0; j < n_x; j++) {
        v2 lo = SPLAT(p->lower[j]), hi = SPLAT(p->upper[j]);
        for (int k = j * LANES / 2; k < (j + 1) * LANES / 2; k++) {
            if (p->residual) pre[k] = s ? xv[k] + sv[k] * dv[k] : xv[k] + dv[k];
            else pre[k] = s ? xv[k] + sv[k] * (dv[k] - xv[k]) : dv[k];
            v2 c = pick(pre[k] < lo, lo, pre[k]);
            nv[k] = pick(c > hi, hi, c);
        }
    }
}

typedef struct {
    double band[LANES], gain;  /* soft band (units of e) per lane and its factor; 0: plain |e| */
    double wsum;               /* the ITAE weights' sum */
    int tail;                  /* first step of the terminal tail */
    double os_sign[LANES], os_max[LANES], os_grad[LANES];  /* overshoot: -sign(e0), the largest
        excursion -sign(e0) e_k (0: none), d loss / d x_out at a step reaching it (0: none) */
} loss_terms;

static loss_terms make_terms(const rk_problem *p, const double *x0) {
    loss_terms q;
    q.gain = 1.0;
    EACH q.band[t] = 0.0;
    if (p->soft_band_relative > 0) {
        EACH {
            double e0 = fabs(x0[p->out_index * LANES + t] / p->y_scale) * p->soft_band_relative;
            q.band[t] = e0 < 1e-3 ? 1e-3 : e0;
        }
        q.gain = p->soft_band > 0 ? p->soft_band / p->y_scale : 1.0;
    } else if (p->soft_band > 0) {
        EACH q.band[t] = p->soft_band / p->y_scale;
        q.gain = p->soft_band / p->y_scale;
    }
    q.wsum = 0.0;
    for (int k = 1; k <= p->steps; k++) q.wsum += (double)k * p->ts;
    q.tail = p->steps + 1 - (p->steps / 10 > 1 ? p->steps / 10 : 1);
    EACH { q.os_sign[t] = -sgn(x0[p->out_index * LANES + t] / p->y_scale); q.os_max[t] = 0.0;
           q.os_grad[t] = 0.0; }
    return q;
}

/* each lane's loss from the records (steps + 1 of them, the last only its state); the
   overshoot term rollout_loss's weight x min(1, max_k relu(-sign(e0) e_k) / max(|e0|, 1e-3)),
   its gradient as torch's: the amax's shared evenly by the steps at the maximum, none where
   the excursion is 0 or past the cap of 1 (q->os_grad) */
static void block_loss(const rk_problem *p, const layout *o, const double *rec,
                       loss_terms *q, double *loss) {
    int n = p->steps, n_x = p->n_x, n_u = p->n_u;
    double err[LANES] = {0}, effort[LANES] = {0}, terminal[LANES] = {0}, ties[LANES] = {0};
    for (int k = 1; k <= n; k++) {
        const double *y = rec + k * o->stride + o->x + p->out_index * LANES;
        double wk = (double)k * p->ts;
        EACH {
            double e = y[t] / p->y_scale, v = q->os_sign[t] * e;
            double a = q->band[t] > 0 ? q->gain * log1p(fabs(e) / q->band[t]) : fabs(e);
            err[t] += p->loss == LOSS_ITAE ? a * wk : (p->loss == LOSS_IAE ? a : e * e);
            v = v > 0 ? v : 0.0;
            if (v > q->os_max[t]) q->os_max[t] = v, ties[t] = 1;
            else if (v == q->os_max[t]) ties[t] += 1;
        }
    }
    EACH loss[t] = p->loss == LOSS_ITAE ? err[t] / q->wsum : err[t] / n;
    if (p->effort_weight) {
        for (int k = 0; k < n; k++)
            for (int i = 0; i < n_u; i++) {
                const double *u = rec + k * o->stride + o->u + i * LANES;
                EACH { double c = u[t] / p->u_scale[i]; effort[t] += c * c; }
            }
        EACH loss[t] += p->effort_weight * (effort[t] / ((double)n * n_u));
    }
    if (p->overshoot_weight) EACH {
        double e0 = fabs(rec[o->x + p->out_index * LANES + t] / p->y_scale);
        double den = e0 < 1e-3 ? 1e-3 : e0, excursion = q->os_max[t] / den;
        loss[t] += p->overshoot_weight * (excursion < 1.0 ? excursion : 1.0);
        if (q->os_max[t] > 0 && excursion <= 1.0)
            q->os_grad[t] = p->overshoot_weight / ties[t] / den * q->os_sign[t] / p->y_scale;
    }
    if (p->terminal_weight) {
        for (int k = q->tail; k <= n; k++)
            for (int j = 0; j < n_x; j++) {
                const double *x = rec + k * o->stride + o->x + j * LANES;
                EACH terminal[t] += fabs(x[t]) / p->state_scale[j];
            }
        EACH loss[t] += p->terminal_weight * (terminal[t] / ((double)(n + 1 - q->tail) * n_x));
    }
}

/* d loss / d x_k of the loss's own terms at step k >= 1, added to gx (lanes) */
static void loss_grad_x(const rk_problem *p, const double *x, int k, const loss_terms *q,
                        double *gx) {
    int n = p->steps, m = p->out_index * LANES;
    double w = p->loss == LOSS_ITAE ? ((double)k * p->ts) / q->wsum : 1.0 / n;
    EACH {
        double e = x[m + t] / p->y_scale, ga, b = q->band[t];
        if (p->loss == LOSS_MSE) {
            ga = 2.0 * e / n;
        } else {
            double slope = b > 0 ? q->gain / b / (1.0 + fabs(e) / b) : 1.0;
            ga = w * slope * sgn(e);
        }
        gx[m + t] += ga / p->y_scale;
        if (q->os_grad[t] != 0.0 && q->os_sign[t] * e == q->os_max[t]) gx[m + t] += q->os_grad[t];
    }
    if (p->terminal_weight && k >= q->tail) {
        double c = p->terminal_weight / ((double)(n + 1 - q->tail) * p->n_x);
        for (int j = 0; j < p->n_x; j++)
            EACH gx[j * LANES + t] += c * sgn(x[j * LANES + t]) / p->state_scale[j];
    }
}

/* gz = d loss / d z of the controller's last layer from gu = d loss / d u (n_u lanes each),
   also summed into gsum (for the origin term) */
static void output_back(const rk_problem *p, const layout *o, const double *r, const double *gu,
                        double *gz, double *gsum) {
    const v2 *th = (const v2 *)(r + o->t), *z = (const v2 *)(r + o->cz[p->c_layers - 1]);
    const v2 *g = (const v2 *)gu;
    for (int m = 0; m < p->n_u * LANES / 2; m++) {
        int i = m / (LANES / 2);
        double hi = p->u_max[i], lo = p->u_min[i];
        v2 side = p->zero_origin ? pick(z[m] >= SPLAT(0.0), SPLAT(hi), SPLAT(-lo))
                                 : SPLAT(0.5 * (hi - lo));
        ((v2 *)gz)[m] = g[m] * side * (SPLAT(1.0) - th[m] * th[m]);
        ((v2 *)gsum)[m] += ((v2 *)gz)[m];
    }
}

/* controller backward from gz (n_u lanes, d loss / d z of the last layer) at record r into g;
   the gradient of the state (through v = x / scale) added to gx; ba, bb scratch (width lanes) */
static void controller_back(const rk_problem *p, const layout *o, const double *r,
                            const double *gz, double *g, double *gx, double *ba, double *bb) {
    const double *cur = gz;
    double *nxt = ba;
    for (int l = p->c_layers - 1; l >= 0; l--) {
        int out = p->c_sizes[l + 1], in = p->c_sizes[l];
        const double *inp = l == 0 ? r + o->v : r + o->ca[l - 1];
        affine_grad(g + o->cw[l] * LANES, out, in, cur, inp);
        affine_back(p->c_params + o->cw[l], out, in, cur, nxt);
        if (l == 0) {
            for (int j = 0; j < in; j++) EACH gx[j * LANES + t] += nxt[j * LANES + t] / p->c_scale[j];
            break;
        }
        const double *z = r + o->cz[l - 1], *a = r + o->ca[l - 1];
        act_slope_lanes(p->c_act, z, a, nxt, (long)in * LANES);
        cur = nxt;
        nxt = nxt == ba ? bb : ba;
    }
}

/* one block of lanes from x0 and s (n_x lanes each, s NULL without spread): the losses, and
   with g (n_params x LANES, zeroed here) the gradients */
/* n doubles, 64-byte aligned (and every lane vector starts at a multiple of LANES) */
static double *lane_alloc(size_t n) {
    void *a = NULL;
    return posix_memalign(&a, 64, sizeof(double) * (n ? n : 1)) ? NULL : (double *)a;
}

/* the origin term -net(0) of z, backward from its summed upstream gradient gsum (n_u lanes):
   the controller's backward at the origin's record (its zero input adds no weight gradient) */
static void origin_back(const rk_problem *p, const layout *o, const double *gsum, double *g,
                        double *gz, double *gx, double *ba, double *bb) {
    for (int i = 0; i < p->n_u * LANES; i++) gz[i] = -gsum[i];
    controller_back(p, o, o->origin, gz, g, gx, ba, bb);
}

/* the record of the controller at the origin (lanes all alike), o->origin set to it */
static double *origin_record(const rk_problem *p, layout *o) {
    double *r = lane_alloc(o->stride);
    if (!r) return NULL;
    memset(r, 0, sizeof(double) * o->stride);
    controller_forward(p, o, r, 0);
    o->origin = r;
    return r;
}

static void run_block(const rk_problem *p, const layout *o, const double *x0, const double *s,
                      double *rec, double *tmp, double *g, double *loss) {
    int n = p->steps, n_x = p->n_x, n_u = p->n_u, w = (int)o->width, M = p->m_layers;
    long S = o->stride;
    memcpy(rec + o->x, x0, sizeof(double) * n_x * LANES);
    for (int k = 0; k < n; k++) step_forward(p, o, rec + k * S, s, rec + (k + 1) * S + o->x, tmp);
    loss_terms q = make_terms(p, x0);
    block_loss(p, o, rec, &q, loss);
    if (!g) return;
    memset(g, 0, sizeof(double) * o->n_params * LANES);
    /* scratch lanes: gx, gn (n_x), gin (n_x + n_u), gz, gsum (n_u), three layer buffers */
    double *gx = tmp, *gn = gx + n_x * LANES, *gin = gn + n_x * LANES;
    double *gz = gin + (n_x + n_u) * LANES, *gsum = gz + n_u * LANES;
    double *b0 = gsum + n_u * LANES, *b1 = b0 + w * LANES, *gd = b1 + w * LANES;
    memset(gn, 0, sizeof(double) * n_x * LANES);
    memset(gsum, 0, sizeof(double) * n_u * LANES);
    loss_grad_x(p, rec + n * S + o->x, n, &q, gn);
    for (int k = n - 1; k >= 0; k--) {
        const double *r = rec + k * S, *x = r + o->x;
        const v2 *pre = (const v2 *)(r + o->pre), *gnv = (const v2 *)gn, *sv = (const v2 *)s;
        v2 *gxv = (v2 *)gx, *gdv = (v2 *)gd, zero = SPLAT(0.0);
        for (int j = 0; j < n_x; j++) {
            v2 lo = SPLAT(p->lower[j]), hi = SPLAT(p->upper[j]);
            for (int i = j * LANES / 2; i < (j + 1) * LANES / 2; i++) {
                v2 gp = pick((pre[i] >= lo) & (pre[i] <= hi), gnv[i], zero);
                if (p->residual) { gxv[i] = gp; gdv[i] = s ? sv[i] * gp : gp; }
                else if (s) { gxv[i] = gp - sv[i] * gp; gdv[i] = sv[i] * gp; }
                else { gxv[i] = zero; gdv[i] = gp; }
            }
        }
        /* imitator backward, no weight gradients (frozen) */
        const double *cur = gd;
        double *nxt = b0;
        for (int l = M - 1; l >= 0; l--) {
            int out = p->m_sizes[l + 1], in = p->m_sizes[l];
            double *dst = l == 0 ? gin : nxt;
            affine_back(p->m_params + o->mw[l], out, in, cur, dst);
            if (l > 0) {
                const double *h = r + o->mh[l - 1];
                relu_mask(h, dst, (long)in * LANES);
                cur = dst;
                nxt = dst == b0 ? b1 : b0;
            }
        }
        for (int j = 0; j < n_x * LANES; j++) gx[j] += gin[j];
        v2 *gu = (v2 *)(gin + n_x * LANES);
        if (p->effort_weight) {
            const v2 *u = (const v2 *)(r + o->u);
            double ce = p->effort_weight / ((double)n * n_u);
            for (int m = 0; m < n_u * LANES / 2; m++) {
                v2 us = SPLAT(p->u_scale[m / (LANES / 2)]);
                gu[m] += SPLAT(ce) * SPLAT(2.0) * (u[m] / us) / us;
            }
        }
        output_back(p, o, r, (const double *)gu, gz, gsum);
        controller_back(p, o, r, gz, g, gx, b0, b1);
        if (k > 0) loss_grad_x(p, x, k, &q, gx);
        memcpy(gn, gx, sizeof(double) * n_x * LANES);
    }
    if (p->zero_origin) origin_back(p, o, gsum, g, gz, gx, b0, b1);
}

typedef struct {
    const rk_problem *p;
    const layout *o;
    const double *x0, *spread;
    double *losses, *grads;
    int batch, first, last, failed;   /* blocks first .. last - 1 */
} job;

/* a job's blocks: trajectories gathered into lanes (a last partial block repeats its first
   trajectory in the spare lanes, whose results are dropped), run, scattered back */
static void *run_job(void *arg) {
    job *j = (job *)arg;
    const rk_problem *p = j->p;
    const layout *o = j->o;
    int n_x = p->n_x;
    long np = o->n_params;
    size_t n_rec = (size_t)o->stride * (p->steps + 1);
    size_t n_tmp = (size_t)(4 * (n_x + p->n_u) + 3 * o->width) * LANES;
    double *rec = lane_alloc(n_rec), *tmp = lane_alloc(n_tmp);
    double *x0 = lane_alloc((size_t)2 * n_x * LANES), *s = x0 ? x0 + n_x * LANES : NULL;
    double *g = j->grads ? lane_alloc((size_t)np * LANES) : NULL;
    if (!rec || !tmp || !x0 || (j->grads && !g)) {
        j->failed = 1;
    } else {
        for (int blk = j->first; blk < j->last; blk++) {
            int b0 = blk * LANES;
            double loss[LANES];
            EACH {
                int b = b0 + t < j->batch ? b0 + t : b0;
                for (int i = 0; i < n_x; i++) {
                    x0[i * LANES + t] = j->x0[(long)b * n_x + i];
                    if (j->spread) s[i * LANES + t] = j->spread[(long)b * n_x + i];
                }
            }
            run_block(p, o, x0, j->spread ? s : NULL, rec, tmp, g, loss);
            EACH {
                if (b0 + t >= j->batch) break;
                j->losses[b0 + t] = loss[t];
                if (g)
                    for (long k = 0; k < np; k++) j->grads[(long)(b0 + t) * np + k] = g[k * LANES + t];
            }
        }
    }
    free(rec);
    free(tmp);
    free(x0);
    free(g);
    return NULL;
}

/* Losses (batch) of the rollouts from x0 (batch x n_x), spread (batch x n_x) or NULL; with grads
   (batch x n_params) not NULL each trajectory's gradient in its row. 0 on success. */
int rk_run(const rk_problem *p, int batch, const double *x0, const double *spread,
           double *losses, double *grads, int threads) {
    static layout zero;
    layout o = zero;
    if (make_layout(p, &o) || batch < 0) return -1;
    double *orec = origin_record(p, &o);
    if (!orec) return -2;
    int blocks = (batch + LANES - 1) / LANES;
    if (threads > blocks) threads = blocks;
    if (threads < 1) threads = 1;
    if (threads > 64) threads = 64;
    job jobs[64];
    pthread_t ids[64];
    for (int i = 0; i < threads; i++)
        jobs[i] = (job){p, &o, x0, spread, losses, grads, batch, blocks * i / threads,
                        blocks * (i + 1) / threads, 0};
    int started = 0;
    for (int i = 1; i < threads; i++, started++)
        if (pthread_create(&ids[i], NULL, run_job, &jobs[i])) break;
    for (int i = started + 1; i < threads; i++) run_job(&jobs[i]);  /* a thread that did not start */
    run_job(&jobs[0]);
    int failed = 0;
    for (int i = 1; i <= started; i++) pthread_join(ids[i], NULL);
    for (int i = 0; i < threads; i++) failed |= jobs[i].failed;
    free(orec);
    return failed ? -2 : 0;
}

/* out (n) = sum over b in order of weights[b] rows[b] (rows batch x n) */
void rk_reduce(int batch, long n, const double *weights, const double *rows, double *out) {
    for (long j = 0; j < n; j++) out[j] = 0.0;
    for (int b = 0; b < batch; b++) {
        double w = weights[b];
        const double *row = rows + (long)b * n;
        for (long j = 0; j < n; j++) out[j] += w * row[j];
    }
}
