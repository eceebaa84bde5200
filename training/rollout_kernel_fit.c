/* The warm start's fit in plain C (cosim.training.rollout_kernel.ControllerFit), appended to
   rollout_kernel.c and compiled with it as one source: it runs that file's controller forward
   and backward (controller_forward, output_back, controller_back, origin_back) on single
   records. */

/* The warm start's fit (cosim.training.initial_weights.fit_linear_gain): loss (one value) =
   mean over the batch and the inputs of ((u(x) - target) / span)^2 and, in grad (n_params), its
   gradient, for x (batch x n_x), target (batch x n_u), span (n_u); the imitator fields unused.
   One thread; per lane sums over the blocks, the lanes summed in order. 0 on success. */
int rk_fit(const rk_problem *p, int batch, const double *x, const double *target,
           const double *span, double *loss, double *grad) {
    static layout zero;
    layout o = zero;
    if (make_layout(p, &o) || batch < 1) return -1;
    int n_x = p->n_x, n_u = p->n_u;
    long np = o.n_params, w = o.width;
    double *rec = lane_alloc(o.stride), *g = lane_alloc((size_t)np * LANES);
    double *buf = lane_alloc((size_t)(3 * n_u + n_x + 2 * w) * LANES);
    double *orec = origin_record(p, &o);
    if (!rec || !g || !buf || !orec) {
        free(rec); free(g); free(buf); free(orec);
        return -2;
    }
    double *gu = buf, *gz = gu + n_u * LANES, *gsum = gz + n_u * LANES, *gx = gsum + n_u * LANES;
    double *b0 = gx + n_x * LANES, *b1 = b0 + w * LANES, sums[LANES] = {0};
    memset(g, 0, sizeof(double) * np * LANES);
    memset(buf, 0, sizeof(double) * (3 * n_u + n_x + 2 * w) * LANES);
    double count = (double)batch * n_u;
    for (int b0i = 0; b0i < batch; b0i += LANES) {
        EACH {
            int b = b0i + t < batch ? b0i + t : b0i;
            for (int j = 0; j < n_x; j++) rec[o.x + j * LANES + t] = x[(long)b * n_x + j];
        }
        controller_forward(p, &o, rec, 1);
        for (int i = 0; i < n_u; i++) EACH {
            int b = b0i + t, k = i * LANES + t;
            double e = b < batch ? (rec[o.u + k] - target[(long)b * n_u + i]) / span[i] : 0.0;
            sums[t] += e * e;
            gu[k] = 2.0 * e / count / span[i];
        }
        output_back(p, &o, rec, gu, gz, gsum);
        controller_back(p, &o, rec, gz, g, gx, b0, b1);
    }
    if (p->zero_origin) origin_back(p, &o, gsum, g, gz, gx, b0, b1);
    double total = 0.0;
    EACH total += sums[t];
    *loss = total / count;
    for (long k = 0; k < np; k++) {
        double acc = 0.0;
        EACH acc += g[k * LANES + t];
        grad[k] = acc;
    }
    free(rec), free(g), free(buf), free(orec);
    return 0;
}
