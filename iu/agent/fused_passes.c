/* Fused elementwise passes, compiled as one translation unit after critic_heads.c (whose
 * fast_tanh they use) and loaded by iu/agent/kernels.py:
 * - the optimiser step: Adam over a list of parameters with the soft target update of each
 *   (t += tau (p - t)) in the same pass, and, where a parameter has them, its bfloat16 copy
 *   ("shadow") and its target's, written while the values are in registers;
 * - two passes of the bfloat16 path (AgentConfig.precision): the bias + tanh of a bf16 product
 *   written as float32, and the gradient through that tanh written as bf16 with its row sums.
 *
 * Why one optimiser pass: Adam (torch's fused kernel, one call per parameter group) and the soft
 * update (`_foreach_lerp_`) each streamed every parameter, and at K = 43 the per-head W3 alone is
 * 1.7M values, so the two passes read about 70 MB an update from memory; at K = 1 the calls
 * and their bookkeeping cost more than the arithmetic. The soft update may run at each network's
 * own Adam step because nothing after that step changes the network (the critic's step comes
 * before the actor's, and the actor step reads the critic, not its target).
 * Why the shadows: with `--precision bfloat16` the actor's layer-3 products read bf16 copies of
 * the online and the target W3; converting them at every update took about 1 ms each (the copy
 * reads 6.9 MB no longer in cache). The Adam step also reads W3's gradient in bf16, as the
 * product returns it.
 *
 * Adam is torch's (torch.optim.Adam, weight decay added to the gradient, no amsgrad):
 *   g += wd p;  m = m + (1 - b1) (g - m) (torch's lerp);  v = b2 v + (1 - b2) g^2;
 *   p -= (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)
 * The soft update is torch.lerp's: t += tau (p - t), one rounding (tau < 0.5).
 * float -> bf16 rounds to nearest even, as torch's conversion does (NaN stays a NaN).
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

static inline float bf16_to_float(uint16_t h) {
    const uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static inline uint16_t float_to_bf16(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    const uint16_t rounded = (uint16_t)((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
    return (u & 0x7FFFFFFFu) > 0x7F800000u ? (uint16_t)0x7FC0u : rounded;
}

/* Elementwise work below this size is not worth waking a second thread for. */
#define MIN_PER_THREAD 32768

static int threads_for(long n, int threads) {
    const long most = n / MIN_PER_THREAD;
    return most < 1 ? 1 : (most < threads ? (int)most : threads);
}

/* Each thread's share [lo, hi) of n elements. The loops below run on such a range in a plain
 * function rather than under `omp parallel for`: in the outlined OpenMP body GCC lost the
 * `restrict` qualifiers and the vectorised Adam loop ran 2x slower than torch's. */
#ifdef _OPENMP
#include <omp.h>
#define SPLIT(n, nt, CALL)                                                   \
    _Pragma("omp parallel num_threads(nt)") {                                \
        const long t_ = omp_get_thread_num(), T_ = omp_get_num_threads();   \
        const long lo = (n) * t_ / T_, hi = (n) * (t_ + 1) / T_;            \
        CALL;                                                                \
    }
#else
#define SPLIT(n, nt, CALL)       \
    {                            \
        const long lo = 0, hi = n; \
        (void)(nt);              \
        CALL;                    \
    }
#endif

/* One tensor's elements [lo, hi): the loop body inlined once per combination of the optional
 * parts (a test of a NULL pointer inside the loop costs vectorisation; see adam_soft_update). */
static inline __attribute__((always_inline)) void adam_range(
    long lo, long hi, float *restrict p, const float *restrict g, const uint16_t *restrict g16,
    float *restrict m, float *restrict v, float step_size, float bc2_sqrt, float b2, float c1,
    float c2, float e, float wd, uint16_t *restrict shadow, float *restrict t, float tau,
    uint16_t *restrict t_shadow) {
    for (long i = lo; i < hi; i++) {
        float gi = g16 ? bf16_to_float(g16[i]) : g[i];
        gi += wd * p[i];
        const float mi = fmaf(c1, gi - m[i], m[i]); /* torch: exp_avg.lerp(grad, 1 - beta1) */
        const float vi = v[i] * b2 + c2 * gi * gi;
        const float pi = p[i] - step_size * mi / (sqrtf(vi) / bc2_sqrt + e);
        m[i] = mi;
        v[i] = vi;
        p[i] = pi;
        if (shadow) shadow[i] = float_to_bf16(pi);
        if (t) {
            const float ti = fmaf(tau, pi - t[i], t[i]); /* one rounding, as torch.lerp */
            t[i] = ti;
            if (t_shadow) t_shadow[i] = float_to_bf16(ti);
        }
    }
}

/* The tensors' part that falls in [lo, hi) of their concatenation (see adam_soft_update). */
static void adam_soft_update_range(long lo, long hi, int count, const long *sizes, float *const *p,
                                   const float *const *g, const uint16_t *const *g16,
                                   float *const *m, float *const *v, double step,
                                   const double *lr, const double *wd, double beta1,
                                   double beta2, double eps, uint16_t *const *shadow,
                                   float *const *t, double tau, uint16_t *const *t_shadow) {
    const float b2 = (float)beta2, c1 = (float)(1.0 - beta1), c2 = (float)(1.0 - beta2);
    const float e = (float)eps, w = (float)tau;
    long start = 0;
    for (int j = 0; j < count && start < hi; start += sizes[j], j++) {
        const long a = lo > start ? lo - start : 0;
        const long b = hi - start < sizes[j] ? hi - start : sizes[j];
        if (a >= b) continue;
        const float step_size = (float)(lr[j] / (1.0 - pow(beta1, step)));
        const float bc2_sqrt = (float)sqrt(1.0 - pow(beta2, step));
        const float wdj = (float)wd[j];
        const uint16_t *gj16 = g16 ? g16[j] : NULL;
        uint16_t *sj = shadow ? shadow[j] : NULL;
        uint16_t *tsj = t_shadow ? t_shadow[j] : NULL;
        float *tj = t ? t[j] : NULL;
#define RANGE(G, G16, S, T, TS) \
    adam_range(a, b, p[j], G, G16, m[j], v[j], step_size, bc2_sqrt, b2, c1, c2, e, wdj, S, T, w, TS)
        if (!gj16 && !sj && tj && !tsj) RANGE(g[j], NULL, NULL, tj, NULL); /* the usual */
        else if (gj16 && sj && tj && tsj) RANGE(NULL, gj16, sj, tj, tsj);  /* bf16 W3 */
        else if (!gj16 && !sj && !tj) RANGE(g[j], NULL, NULL, NULL, NULL); /* no target */
        else RANGE(gj16 ? NULL : g[j], gj16, sj, tj, tsj);               /* any other */
#undef RANGE
    }
}

/* One Adam step of `count` float32 tensors (tensor j: sizes[j] values at p[j], with its moments
 * m[j], v[j], lr[j] and weight decay wd[j]; `step` counts this step, for all of them); its
 * gradient is g[j] (float32) or, where g16 and g16[j] are not NULL, g16[j] (bf16). Where
 * `shadow` and shadow[j] are not NULL, bf16(p) is written there. Where `t` is not NULL, the
 * soft update t[j] += tau (p[j] - t[j]) follows in the same pass, with bf16(t) written to
 * t_shadow[j] where given. The threads split the tensors' concatenation evenly. */
void adam_soft_update(int count, const long *sizes, float *const *p, const float *const *g,
                      const uint16_t *const *g16, float *const *m, float *const *v,
                      double step, const double *lr, const double *wd, double beta1,
                      double beta2, double eps, uint16_t *const *shadow, float *const *t,
                      double tau, uint16_t *const *t_shadow, int threads) {
    long total = 0;
    for (int j = 0; j < count; j++) total += sizes[j];
    const int nt = threads_for(total, threads);
    SPLIT(total, nt, adam_soft_update_range(lo, hi, count, sizes, p, g, g16, m, v, step, lr, wd,
                                            beta1, beta2, eps, shadow, t, tau, t_shadow))
}

static inline void bias_tanh_range(long lo, long hi, long cols, const uint16_t *restrict x,
                                   const float *restrict bias, float *restrict out) {
    for (long r = lo; r < hi; r++) {
        const float br = bias[r];
        const uint16_t *xr = x + r * cols;
        float *outr = out + r * cols;
        for (long c = 0; c < cols; c++) outr[c] = fast_tanh(bf16_to_float(xr[c]) + br);
    }
}

static inline void tanh_grad_range(long lo, long hi, long cols, const float *restrict g,
                                   const float *restrict h, uint16_t *restrict out,
                                   float *restrict row_sum) {
    for (long r = lo; r < hi; r++) {
        const float *gr = g + r * cols, *hr = h + r * cols;
        uint16_t *outr = out + r * cols;
        float s = 0.0f;
        for (long c = 0; c < cols; c++) {
            const float x = gr[c] * (1.0f - hr[c] * hr[c]);
            s += x;
            outr[c] = float_to_bf16(x);
        }
        row_sum[r] = s;
    }
}

/* out (rows, cols) float32 = tanh(x + bias[row]), x (rows, cols) bfloat16: the layer-3
 * activation of the actor from its bf16 product, in one pass (torch needed three: the add that
 * promotes, tanh, and the copy). */
void bias_tanh_bf16(long rows, long cols, const uint16_t *x, const float *bias, float *out,
                    int threads) {
    const int nt = threads_for(rows * cols, threads);
    SPLIT(rows, nt, bias_tanh_range(lo, hi, cols, x, bias, out))
}

/* The gradient through h = tanh(.), x = g (1 - h^2) (rows, cols), written as bfloat16 for the
 * bf16 products that read it, with its row sums in float32 (the bias gradient): one pass where
 * torch made three (tanh_backward, the sum, the conversion). */
void tanh_grad_bf16(long rows, long cols, const float *g, const float *h, uint16_t *out,
                    float *row_sum, int threads) {
    const int nt = threads_for(rows * cols, threads);
    SPLIT(rows, nt, tanh_grad_range(lo, hi, cols, g, h, out, row_sum))
}
