/* The controller's training rollout and its gradient in plain C (cosim.training.rollout_kernel).

   One trajectory at a time: the closed loop controller -> fused imitator over the horizon, every
   activation kept, the trajectory's loss as cosim.training.rollout.rollout_loss computes it (no
   reference), then reverse mode through time to the gradient of that loss in every controller
   weight. The layer sizes come at run time (rk_problem), so one compiled library serves every
   network. Trajectories are split over threads in fixed contiguous blocks and each writes its own
   gradient row, so the result does not depend on the number of threads; rk_reduce sums the rows
   in trajectory order.

   Parameters are packed as torch's controller.parameters(): per linear layer the weight
   (out x in, row-major) then the bias. The imitator comes fused (training/rollout.py,
   FusedImitator) in the same packing: first layer on [x, u], ReLU hidden layers, a linear last
   layer with the output scaling folded in. */

#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#define RK_MAX_LAYERS 16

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
} rk_problem;

/* offsets of one step's record and of the parameters */
typedef struct {
    long stride, n_params, width;
    long x, v, u, t, pre;
    long cz[RK_MAX_LAYERS], ca[RK_MAX_LAYERS], mh[RK_MAX_LAYERS];
    long cw[RK_MAX_LAYERS], mw[RK_MAX_LAYERS];
    const double *ct, *mt;     /* the transposed weights (transpose_layers) for the forward */
} layout;

static int make_layout(const rk_problem *p, layout *o) {
    long at = 0, w = 0, width = p->n_x + p->n_u;
    if (p->c_layers < 1 || p->c_layers > RK_MAX_LAYERS || p->m_layers < 1 ||
        p->m_layers > RK_MAX_LAYERS)
        return -1;
    o->x = at; at += p->n_x;
    o->v = at; at += p->n_x;
    for (int l = 0; l < p->c_layers; l++) {
        int out = p->c_sizes[l + 1];
        o->cz[l] = at; at += out;
        o->ca[l] = at; at += out;
        o->cw[l] = w; w += (long)out * p->c_sizes[l] + out;
        if (out > width) width = out;
    }
    o->t = at; at += p->n_u;
    o->u = at; at += p->n_u;
    long mw = 0;
    for (int l = 0; l < p->m_layers; l++) {
        int out = p->m_sizes[l + 1];
        o->mh[l] = at; at += out;
        o->mw[l] = mw; mw += (long)out * p->m_sizes[l] + out;
        if (out > width) width = out;
    }
    o->pre = at; at += p->n_x;
    o->stride = at;
    o->n_params = w;
    o->width = width;
    return 0;
}

long rk_n_params(const rk_problem *p) {
    layout o;
    return make_layout(p, &o) ? -1 : o.n_params;
}

static double act(int kind, double z) {
    if (kind == ACT_TANH) return tanh(z);
    if (z > 0) return z;
    return kind == ACT_RELU ? 0.0 : 0.01 * z;
}

/* d act / dz from the pre-activation z and the activation a (as torch's backward rules: the
   ReLUs take the left slope at 0) */
static double act_slope(int kind, double z, double a) {
    if (kind == ACT_TANH) return 1.0 - a * a;
    if (z > 0) return 1.0;
    return kind == ACT_RELU ? 0.0 : 0.01;
}

/* out (n_out) = W in + b from the transposed weight wt (n_in x n_out, then the bias): the
   inner loop runs over the outputs, independent sums the compiler can vectorize */
static void affine(const double *restrict wt, int n_out, int n_in, const double *restrict in,
                   double *restrict out) {
    const double *b = wt + (long)n_out * n_in;
    for (int i = 0; i < n_out; i++) out[i] = 0.0;
    for (int j = 0; j < n_in; j++) {
        const double *restrict row = wt + (long)j * n_out;
        double x = in[j];
        for (int i = 0; i < n_out; i++) out[i] += row[i] * x;
    }
    for (int i = 0; i < n_out; i++) out[i] += b[i];
}

/* the transposed copy of packed layers (sizes n_layers + 1): per layer W^T then the bias */
static double *transpose_layers(int n_layers, const int *sizes, const double *params) {
    long n = 0;
    for (int l = 0; l < n_layers; l++) n += (long)sizes[l + 1] * sizes[l] + sizes[l + 1];
    double *t = malloc(sizeof(double) * (size_t)n);
    if (!t) return NULL;
    long at = 0;
    for (int l = 0; l < n_layers; l++) {
        int out = sizes[l + 1], in = sizes[l];
        for (int i = 0; i < out; i++)
            for (int j = 0; j < in; j++) t[at + (long)j * out + i] = params[at + (long)i * in + j];
        memcpy(t + at + (long)out * in, params + at + (long)out * in, sizeof(double) * out);
        at += (long)out * in + out;
    }
    return t;
}

/* g_in (n_in) = W^T g_out */
static void affine_back(const double *restrict w, int n_out, int n_in,
                        const double *restrict g_out, double *restrict g_in) {
    for (int j = 0; j < n_in; j++) g_in[j] = 0.0;
    for (int i = 0; i < n_out; i++) {
        const double *row = w + (long)i * n_in;
        double g = g_out[i];
        for (int j = 0; j < n_in; j++) g_in[j] += row[j] * g;
    }
}

/* gW += g_out in^T, gb += g_out */
static void affine_grad(double *restrict gw, int n_out, int n_in, const double *restrict g_out,
                        const double *restrict in) {
    double *gb = gw + (long)n_out * n_in;
    for (int i = 0; i < n_out; i++) {
        double *row = gw + (long)i * n_in;
        double g = g_out[i];
        for (int j = 0; j < n_in; j++) row[j] += g * in[j];
        gb[i] += g;
    }
}

/* the controller's network at the origin: pre-activations oz and activations oa per layer */
static void origin_forward(const rk_problem *p, const layout *o, double *oz, double *oa) {
    int w = (int)o->width;
    memcpy(oz, p->c_params + o->cw[0] + (long)p->c_sizes[1] * p->c_sizes[0],
           sizeof(double) * p->c_sizes[1]);
    for (int l = 0; l < p->c_layers; l++) {
        int out = p->c_sizes[l + 1];
        if (l > 0)
            affine(o->ct + o->cw[l], out, p->c_sizes[l], oa + (long)(l - 1) * w,
                   oz + (long)l * w);
        for (int i = 0; i < out; i++)
            oa[(long)l * w + i] = act(p->c_act, oz[(long)l * w + i]);
    }
}

static void step_forward(const rk_problem *p, const layout *o, const double *oz, double *r,
                         const double *s, double *next, double *tmp) {
    int n_x = p->n_x, n_u = p->n_u, w = (int)o->width, L = p->c_layers;
    const double *x = r + o->x;
    double *v = r + o->v, *u = r + o->u, *t = r + o->t;
    for (int j = 0; j < n_x; j++) v[j] = x[j] / p->c_scale[j];
    const double *in = v;
    for (int l = 0; l < L; l++) {
        int out = p->c_sizes[l + 1];
        double *z = r + o->cz[l];
        affine(o->ct + o->cw[l], out, p->c_sizes[l], in, z);
        if (l < L - 1) {
            double *a = r + o->ca[l];
            for (int i = 0; i < out; i++) a[i] = act(p->c_act, z[i]);
            in = a;
        }
    }
    double *z = r + o->cz[L - 1];
    for (int i = 0; i < n_u; i++) {
        if (p->zero_origin) {
            z[i] -= oz[(long)(L - 1) * w + i];
            t[i] = tanh(z[i]);
            u[i] = (z[i] >= 0 ? p->u_max[i] : -p->u_min[i]) * t[i];
        } else {
            t[i] = tanh(z[i]);
            u[i] = 0.5 * (p->u_max[i] + p->u_min[i]) + 0.5 * (p->u_max[i] - p->u_min[i]) * t[i];
        }
    }
    memcpy(tmp, x, sizeof(double) * n_x);
    memcpy(tmp + n_x, u, sizeof(double) * n_u);
    in = tmp;
    int M = p->m_layers;
    double *d = tmp + n_x + n_u;
    for (int l = 0; l < M; l++) {
        int out = p->m_sizes[l + 1];
        double *h = l < M - 1 ? r + o->mh[l] : d;
        affine(o->mt + o->mw[l], out, p->m_sizes[l], in, h);
        if (l < M - 1)
            for (int i = 0; i < out; i++) h[i] = h[i] > 0 ? h[i] : 0.0;
        in = h;
    }
    double *pre = r + o->pre;
    for (int j = 0; j < n_x; j++) {
        if (p->residual) pre[j] = s ? x[j] + s[j] * d[j] : x[j] + d[j];
        else pre[j] = s ? x[j] + s[j] * (d[j] - x[j]) : d[j];
        double c = pre[j] < p->lower[j] ? p->lower[j] : pre[j];
        next[j] = c > p->upper[j] ? p->upper[j] : c;
    }
}

typedef struct {
    double band, gain;    /* soft band (units of e) and its factor; band 0: plain |e| */
    double wsum, tail_n;  /* ITAE weight sum; first step of the terminal tail */
} loss_terms;

static loss_terms make_terms(const rk_problem *p, const double *x0) {
    loss_terms q = {0.0, 1.0, 0.0, 0.0};
    if (p->soft_band_relative > 0) {
        double e0 = fabs(x0[p->out_index] / p->y_scale) * p->soft_band_relative;
        q.band = e0 < 1e-3 ? 1e-3 : e0;
        q.gain = p->soft_band > 0 ? p->soft_band / p->y_scale : 1.0;
    } else if (p->soft_band > 0) {
        q.band = p->soft_band / p->y_scale;
        q.gain = q.band;
    }
    for (int k = 1; k <= p->steps; k++) q.wsum += (double)k * p->ts;
    int tail = p->steps / 10 > 1 ? p->steps / 10 : 1;
    q.tail_n = p->steps + 1 - tail;
    return q;
}

/* the trajectory's loss from its records (steps + 1 of them, the last only its state) */
static double trajectory_loss(const rk_problem *p, const layout *o, const double *rec,
                              const loss_terms *q) {
    int n = p->steps, n_x = p->n_x, n_u = p->n_u;
    double err = 0.0, effort = 0.0, terminal = 0.0;
    for (int k = 1; k <= n; k++) {
        double e = rec[(long)k * o->stride + o->x + p->out_index] / p->y_scale;
        double a = q->band > 0 ? q->gain * log1p(fabs(e) / q->band) : fabs(e);
        if (p->loss == LOSS_ITAE) err += a * ((double)k * p->ts);
        else if (p->loss == LOSS_IAE) err += a;
        else err += e * e;
    }
    err = p->loss == LOSS_ITAE ? err / q->wsum : err / n;
    if (p->effort_weight) {
        for (int k = 0; k < n; k++)
            for (int i = 0; i < n_u; i++) {
                double c = rec[(long)k * o->stride + o->u + i] / p->u_scale[i];
                effort += c * c;
            }
        err += p->effort_weight * (effort / ((double)n * n_u));
    }
    if (p->terminal_weight) {
        int first = (int)q->tail_n;
        for (int k = first; k <= n; k++)
            for (int j = 0; j < n_x; j++)
                terminal += fabs(rec[(long)k * o->stride + o->x + j]) / p->state_scale[j];
        err += p->terminal_weight * (terminal / ((double)(n + 1 - first) * n_x));
    }
    return err;
}

static double sgn(double v) { return v > 0 ? 1.0 : (v < 0 ? -1.0 : 0.0); }

/* d loss / d x_k of the loss's own terms at step k >= 1, added to gx */
static void loss_grad_x(const rk_problem *p, const double *x, int k, const loss_terms *q,
                        double *gx) {
    int n = p->steps;
    double e = x[p->out_index] / p->y_scale, ga;
    if (p->loss == LOSS_MSE) {
        ga = 2.0 * e / n;
    } else {
        double w = p->loss == LOSS_ITAE ? ((double)k * p->ts) / q->wsum : 1.0 / n;
        double slope = q->band > 0 ? q->gain / q->band / (1.0 + fabs(e) / q->band) : 1.0;
        ga = w * slope * sgn(e);
    }
    gx[p->out_index] += ga / p->y_scale;
    if (p->terminal_weight && k >= (int)q->tail_n) {
        double c = p->terminal_weight / ((double)(n + 1 - (int)q->tail_n) * p->n_x);
        for (int j = 0; j < p->n_x; j++) gx[j] += c * sgn(x[j]) / p->state_scale[j];
    }
}

/* controller backward from gz (n_u, d loss / d z of the last layer) at record r into g; the
   gradient of the state (through v = x / scale) added to gx; ba, bb scratch (width each) */
static void controller_back(const rk_problem *p, const layout *o, const double *r,
                            const double *gz, double *g, double *gx, double *ba, double *bb) {
    const double *cur = gz;
    double *nxt = ba;
    for (int l = p->c_layers - 1; l >= 0; l--) {
        int out = p->c_sizes[l + 1], in = p->c_sizes[l];
        const double *inp = l == 0 ? r + o->v : r + o->ca[l - 1];
        affine_grad(g + o->cw[l], out, in, cur, inp);
        affine_back(p->c_params + o->cw[l], out, in, cur, nxt);
        if (l == 0) {
            for (int j = 0; j < in; j++) gx[j] += nxt[j] / p->c_scale[j];
            break;
        }
        const double *z = r + o->cz[l - 1], *a = r + o->ca[l - 1];
        for (int j = 0; j < in; j++) nxt[j] *= act_slope(p->c_act, z[j], a[j]);
        cur = nxt;
        nxt = nxt == ba ? bb : ba;
    }
}

/* the origin term -net(0) of z, backward from its summed upstream gradient gsum (n_u) */
static void origin_back(const rk_problem *p, const layout *o, const double *oz, const double *oa,
                        const double *gsum, double *g, double *buf) {
    int L = p->c_layers, w = (int)o->width;
    double *cur = buf, *nxt = buf + w;
    for (int i = 0; i < p->n_u; i++) cur[i] = -gsum[i];
    for (int l = L - 1; l >= 0; l--) {
        int out = p->c_sizes[l + 1], in = p->c_sizes[l];
        double *gb = g + o->cw[l] + (long)out * in;
        if (l == 0) {  /* the input is zero: only the bias */
            for (int i = 0; i < out; i++) gb[i] += cur[i];
            break;
        }
        affine_grad(g + o->cw[l], out, in, cur, oa + (long)(l - 1) * w);
        affine_back(p->c_params + o->cw[l], out, in, cur, nxt);
        for (int j = 0; j < in; j++)
            nxt[j] *= act_slope(p->c_act, oz[(long)(l - 1) * w + j], oa[(long)(l - 1) * w + j]);
        double *sw = cur; cur = nxt; nxt = sw;
    }
}

/* one trajectory: forward, its loss, and (g not NULL) its gradient in g (n_params, zeroed here) */
static double run_one(const rk_problem *p, const layout *o, const double *oz, const double *oa,
                      const double *x0, const double *s, double *rec, double *tmp, double *g) {
    int n = p->steps, n_x = p->n_x, n_u = p->n_u, w = (int)o->width, M = p->m_layers;
    long S = o->stride;
    memcpy(rec + o->x, x0, sizeof(double) * n_x);
    for (int k = 0; k < n; k++)
        step_forward(p, o, oz, rec + k * S, s, rec + (k + 1) * S + o->x, tmp);
    loss_terms q = make_terms(p, x0);
    double loss = trajectory_loss(p, o, rec, &q);
    if (!g) return loss;
    memset(g, 0, sizeof(double) * o->n_params);
    /* scratch: gx, gn (n_x), gin (n_x + n_u), gz, gsum (n_u), four layer buffers (width) */
    double *gx = tmp, *gn = gx + n_x, *gin = gn + n_x, *gz = gin + n_x + n_u, *gsum = gz + n_u;
    double *b0 = gsum + n_u, *b1 = b0 + w, *b2 = b1 + w;
    memset(gn, 0, sizeof(double) * n_x);
    memset(gsum, 0, sizeof(double) * n_u);
    loss_grad_x(p, rec + n * S + o->x, n, &q, gn);
    for (int k = n - 1; k >= 0; k--) {
        const double *r = rec + k * S, *x = r + o->x, *pre = r + o->pre;
        double *gd = b2;
        for (int j = 0; j < n_x; j++) {
            double gp = (pre[j] >= p->lower[j] && pre[j] <= p->upper[j]) ? gn[j] : 0.0;
            if (p->residual) { gx[j] = gp; gd[j] = s ? s[j] * gp : gp; }
            else if (s) { gx[j] = gp - s[j] * gp; gd[j] = s[j] * gp; }
            else { gx[j] = 0.0; gd[j] = gp; }
        }
        /* imitator backward, no weight gradients (frozen) */
        double *cur = gd, *nxt = b0;
        for (int l = M - 1; l >= 0; l--) {
            int out = p->m_sizes[l + 1], in = p->m_sizes[l];
            double *dst = l == 0 ? gin : nxt;
            affine_back(p->m_params + o->mw[l], out, in, cur, dst);
            if (l > 0) {
                const double *h = r + o->mh[l - 1];
                for (int j = 0; j < in; j++) if (!(h[j] > 0)) dst[j] = 0.0;
                cur = dst; nxt = dst == b0 ? b1 : b0;
            }
        }
        for (int j = 0; j < n_x; j++) gx[j] += gin[j];
        const double *u = r + o->u, *t = r + o->t, *z = r + o->cz[p->c_layers - 1];
        for (int i = 0; i < n_u; i++) {
            double gu = gin[n_x + i];
            if (p->effort_weight)
                gu += p->effort_weight / ((double)n * n_u) * 2.0 * (u[i] / p->u_scale[i]) /
                      p->u_scale[i];
            double side = p->zero_origin ? (z[i] >= 0 ? p->u_max[i] : -p->u_min[i])
                                         : 0.5 * (p->u_max[i] - p->u_min[i]);
            gz[i] = gu * side * (1.0 - t[i] * t[i]);
            gsum[i] += gz[i];
        }
        controller_back(p, o, r, gz, g, gx, b0, b1);
        if (k > 0) loss_grad_x(p, x, k, &q, gx);
        memcpy(gn, gx, sizeof(double) * n_x);
    }
    if (p->zero_origin) origin_back(p, o, oz, oa, gsum, g, b0);
    return loss;
}

typedef struct {
    const rk_problem *p;
    const layout *o;
    const double *oz, *oa, *x0, *spread;
    double *losses, *grads;
    int first, last, failed;
} job;

static void *run_block(void *arg) {
    job *j = (job *)arg;
    const rk_problem *p = j->p;
    const layout *o = j->o;
    double *rec = malloc(sizeof(double) * (size_t)o->stride * (p->steps + 1));
    double *tmp = malloc(sizeof(double) * (size_t)(4 * (p->n_x + p->n_u) + 4 * o->width + 8));
    if (!rec || !tmp) {
        j->failed = 1;
    } else {
        for (int b = j->first; b < j->last; b++)
            j->losses[b] = run_one(p, o, j->oz, j->oa, j->x0 + (long)b * p->n_x,
                                   j->spread ? j->spread + (long)b * p->n_x : NULL, rec, tmp,
                                   j->grads ? j->grads + (long)b * o->n_params : NULL);
    }
    free(rec);
    free(tmp);
    return NULL;
}

/* Losses (batch) of the rollouts from x0 (batch x n_x), spread (batch x n_x) or NULL; with grads
   (batch x n_params) not NULL each trajectory's gradient in its row. 0 on success. */
int rk_run(const rk_problem *p, int batch, const double *x0, const double *spread,
           double *losses, double *grads, int threads) {
    layout o;
    if (make_layout(p, &o) || batch < 0) return -1;
    double *oz = calloc((size_t)o.width * p->c_layers, sizeof(double));
    double *oa = calloc((size_t)o.width * p->c_layers, sizeof(double));
    double *ct = transpose_layers(p->c_layers, p->c_sizes, p->c_params);
    double *mt = transpose_layers(p->m_layers, p->m_sizes, p->m_params);
    if (!oz || !oa || !ct || !mt) {
        free(oz); free(oa); free(ct); free(mt);
        return -2;
    }
    o.ct = ct;
    o.mt = mt;
    origin_forward(p, &o, oz, oa);
    if (threads < 1) threads = 1;
    if (threads > batch) threads = batch > 0 ? batch : 1;
    job jobs[64];
    pthread_t ids[64];
    if (threads > 64) threads = 64;
    int failed = 0;
    for (int i = 0; i < threads; i++) {
        jobs[i] = (job){p, &o, oz, oa, x0, spread, losses, grads,
                        (int)((long)batch * i / threads), (int)((long)batch * (i + 1) / threads), 0};
    }
    int started = 0;
    for (int i = 1; i < threads; i++, started++)
        if (pthread_create(&ids[i], NULL, run_block, &jobs[i])) break;
    /* blocks whose thread did not start run here */
    for (int i = started + 1; i < threads; i++) run_block(&jobs[i]);
    run_block(&jobs[0]);
    for (int i = 1; i <= started; i++) pthread_join(ids[i], NULL);
    for (int i = 0; i < threads; i++) failed |= jobs[i].failed;
    free(oz);
    free(oa);
    free(ct);
    free(mt);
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
