/* The fused elementwise passes of the bfloat16 path (AgentConfig.precision): an Adam step and a
 * soft target update that also write the bf16 copy ("shadow") of their result in the same
 * pass; the bias + tanh of a bf16 product written as float32; and the gradient through that
 * tanh written as bf16 with its row sums. Loaded by
 * iu/agent/kernels.py, compiled as one translation unit after critic_heads.c (whose fast_tanh
 * it uses).
 *
 * Why: with `--precision bfloat16` the largest matmuls (the actor's per-head layer 3) read bf16
 * copies of the online and the target W3 (1.7M values each at K = 43). Converting them at every
 * update took about 1 ms each inside an update (the copy reads 6.9 MB that is no longer in
 * cache); here the copy is written while the value is in a register anyway. The Adam step also
 * reads the gradient in bf16 (the product that makes it returns bf16), so it is never promoted.
 *
 * Adam is torch's (torch.optim.Adam, weight decay added to the gradient, no amsgrad):
 *   g += wd p;  m = m + (1 - b1) (g - m) (torch's lerp);  v = b2 v + (1 - b2) g^2;
 *   p -= (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)
 * The soft update is torch.lerp's: t += tau (p - t) (tau < 0.5).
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

/* The loop bodies, inlined once per combination of the optional arguments (a test of a NULL
 * pointer inside the loop costs vectorisation). */
static inline __attribute__((always_inline)) void adam_range(
    long lo, long hi, float *restrict p, const float *restrict g, const uint16_t *restrict g16,
    float *restrict m, float *restrict v, float step_size, float bc2_sqrt, float b2,
    float c1, float c2, float e, float wd, uint16_t *restrict shadow) {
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
    }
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

/* One Adam step (`step` counts this one) of p, m, v (n floats each) from the gradient g
 * (float32) or g16 (bf16; exactly one of them is not NULL); writes bf16(p) to `shadow` where
 * it is not NULL. */
void adam_step(long n, float *p, const float *g, const uint16_t *g16, float *m, float *v,
               double lr, double beta1, double beta2, double eps, double weight_decay,
               double step, uint16_t *shadow, int threads) {
    const double bias_correction1 = 1.0 - pow(beta1, step);
    const double bias_correction2 = 1.0 - pow(beta2, step);
    const float step_size = (float)(lr / bias_correction1);
    const float bc2_sqrt = (float)sqrt(bias_correction2);
    const float b2 = (float)beta2, c1 = (float)(1.0 - beta1),
                c2 = (float)(1.0 - beta2), e = (float)eps, wd = (float)weight_decay;
    const int nt = threads_for(n, threads);
#define ADAM(G, G16, SHADOW) \
    SPLIT(n, nt, adam_range(lo, hi, p, G, G16, m, v, step_size, bc2_sqrt, b2, c1, c2, e, wd, SHADOW))
    if (g16 && shadow) ADAM(NULL, g16, shadow)
    else if (g16) ADAM(NULL, g16, NULL)
    else if (shadow) ADAM(g, NULL, shadow)
    else ADAM(g, NULL, NULL)
#undef ADAM
}

static inline __attribute__((always_inline)) void lerp_range(
    long lo, long hi, float *restrict t, const float *restrict p, float w,
    uint16_t *restrict shadow) {
    for (long i = lo; i < hi; i++) {
        const float ti = fmaf(w, p[i] - t[i], t[i]); /* one rounding, as torch.lerp */
        t[i] = ti;
        if (shadow) shadow[i] = float_to_bf16(ti);
    }
}

/* The soft target update t += tau (p - t) of n floats, writing bf16(t) to `shadow` where it
 * is not NULL. */
void lerp_step(long n, float *t, const float *p, double tau, uint16_t *shadow, int threads) {
    const int nt = threads_for(n, threads);
    const float w = (float)tau;
    if (shadow) SPLIT(n, nt, lerp_range(lo, hi, t, p, w, shadow))
    else SPLIT(n, nt, lerp_range(lo, hi, t, p, w, NULL))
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
