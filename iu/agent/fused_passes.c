/* Fused elementwise passes, compiled as one translation unit after critic_heads.c (whose
 * fast_tanh and CHUNK they use) and loaded by iu/agent/kernels.py:
 * - the optimiser step: Adam over a list of parameters with the soft target update of each
 *   (t += tau (p - t)) in the same pass, and, where a parameter has them, its bfloat16 copy
 *   ("shadow") and its target's, written while the values are in registers;
 * - the actor's per-head layers 3 and 4 after its layer-3 product (float32, or bf16 under
 *   AgentConfig.precision): forward from the product to the actions, and backward from the
 *   actions' gradient to the layer-3 gradient that the two products dh2 and dW3 read.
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

/* Layers 3-4 of the actor for heads [lo, hi) (see actor_out_forward). */
static void actor_out_forward_range(long lo, long hi, long H, long A, long B,
                                    const float *restrict x32, const uint16_t *restrict x16,
                                    const float *restrict b3, const float *restrict w4,
                                    const float *restrict b4, float *restrict h3,
                                    float *restrict act) {
    float scratch[CHUNK];
    for (long k = lo; k < hi; k++) {
        float *ak = act + k * A * B;
        for (long j = 0; j < A; j++)
            for (long b = 0; b < B; b++) ak[j * B + b] = b4[k * A + j];
        for (long b0 = 0; b0 < B; b0 += CHUNK) {
            const long n = B - b0 < CHUNK ? B - b0 : CHUNK;
            for (long h = 0; h < H; h++) {
                const long row = k * H + h;
                const float br = b3[row];
                float *t = h3 ? h3 + row * B + b0 : scratch;
                if (x16) {
                    const uint16_t *xr = x16 + row * B + b0;
                    for (long b = 0; b < n; b++) t[b] = fast_tanh(bf16_to_float(xr[b]) + br);
                } else {
                    const float *xr = x32 + row * B + b0;
                    for (long b = 0; b < n; b++) t[b] = fast_tanh(xr[b] + br);
                }
                for (long j = 0; j < A; j++) {
                    const float w = w4[(k * A + j) * H + h];
                    float *aj = ak + j * B + b0;
                    for (long b = 0; b < n; b++) aj[b] += w * t[b];
                }
            }
        }
        for (long i = 0; i < A * B; i++) ak[i] = fast_tanh(ak[i]);
    }
}

/* The actor's layers 3 and 4 after its layer-3 product x (K*H rows, B columns; bf16 where x16
 * is not NULL, else float32 x32), in one pass over x:
 *   h3 = tanh(x + b3[row]), written to h3 (K*H, B) unless h3 is NULL (no backward pass follows);
 *   act[k, j, :] = tanh(b4[k, j] + sum_h w4[k, j, h] h3[k H + h, :]), act (K, A, B).
 * torch made four passes and a product of inner size A (the add that promotes, tanh, the baddbmm,
 * tanh). The heads split over the threads. */
void actor_out_forward(long K, long H, long A, long B, const float *x32, const uint16_t *x16,
                       const float *b3, const float *w4, const float *b4, float *h3, float *act,
                       int threads) {
    const int nt = K < threads ? (int)K : threads;
    SPLIT(K, nt, actor_out_forward_range(lo, hi, H, A, B, x32, x16, b3, w4, b4, h3, act))
}

/* The gradients of heads [lo, hi) (see actor_out_backward). */
static void actor_out_backward_range(long lo, long hi, long H, long A, long B,
                                     const float *restrict g_act, const float *restrict act,
                                     const float *restrict h3, const float *restrict w4,
                                     float *restrict g_out, float *restrict db4,
                                     float *restrict dw4, float *restrict g32,
                                     uint16_t *restrict g16, float *restrict db3) {
    float s[CHUNK];
    for (long k = lo; k < hi; k++) {
        const float *gk = g_act + k * A * B, *actk = act + k * A * B;
        float *gok = g_out + k * A * B;
        for (long i = 0; i < A * B; i++) gok[i] = gk[i] * (1.0f - actk[i] * actk[i]);
        for (long j = 0; j < A; j++) {
            float sum = 0.0f;
            for (long b = 0; b < B; b++) sum += gok[j * B + b];
            db4[k * A + j] = sum;
        }
        for (long h = 0; h < H; h++) {
            const long row = k * H + h;
            float d3 = 0.0f;
            for (long j = 0; j < A; j++) dw4[(k * A + j) * H + h] = 0.0f;
            for (long b0 = 0; b0 < B; b0 += CHUNK) {
                const long n = B - b0 < CHUNK ? B - b0 : CHUNK;
                const float *hr = h3 + row * B + b0;
                for (long b = 0; b < n; b++) s[b] = 0.0f;
                for (long j = 0; j < A; j++) {
                    const float w = w4[(k * A + j) * H + h];
                    const float *goj = gok + j * B + b0;
                    float acc = 0.0f;
                    for (long b = 0; b < n; b++) {
                        s[b] += w * goj[b];
                        acc += goj[b] * hr[b];
                    }
                    dw4[(k * A + j) * H + h] += acc;
                }
                if (g16) {
                    uint16_t *out = g16 + row * B + b0;
                    for (long b = 0; b < n; b++) {
                        const float x = s[b] * (1.0f - hr[b] * hr[b]);
                        d3 += x;
                        out[b] = float_to_bf16(x);
                    }
                } else {
                    float *out = g32 + row * B + b0;
                    for (long b = 0; b < n; b++) {
                        const float x = s[b] * (1.0f - hr[b] * hr[b]);
                        d3 += x;
                        out[b] = x;
                    }
                }
            }
            db3[row] = d3;
        }
    }
}

/* The gradients of sum(g_act * act) through the actor's layers 4 and 3 (act, h3 from
 * actor_out_forward; g_act (K, A, B)), in one pass over h3:
 *   g_out = g_act (1 - act^2) (K, A, B), db4 = its sums over B (K, A),
 *   dw4[k, j, h] = sum_b g_out[k, j, b] h3[k H + h, b] (K, A, H),
 *   the layer-3 gradient g3 = (sum_j w4[k, j, h] g_out[k, j, :]) (1 - h3^2) (K*H, B), bf16 into
 *   g16 where it is not NULL (for the bf16 products that read it), else float32 into g32, and
 *   its row sums db3 (K*H) in float32.
 * torch made seven passes (two tanh_backward, two batched products of inner size A, two sums,
 * the conversion). The heads split over the threads. */
void actor_out_backward(long K, long H, long A, long B, const float *g_act, const float *act,
                        const float *h3, const float *w4, float *g_out, float *db4, float *dw4,
                        float *g32, uint16_t *g16, float *db3, int threads) {
    const int nt = K < threads ? (int)K : threads;
    SPLIT(K, nt, actor_out_backward_range(lo, hi, H, A, B, g_act, act, h3, w4, g_out, db4, dw4,
                                          g32, g16, db3))
}

/* y = tanh(x) elementwise over n values (y may be x): fast_tanh, within a few float ulps of
 * torch's tanh, which on an AVX2 CPU took 5-8 ns a value (exp took 1.5-2.8) where this takes
 * well under one. The shared layers of masked heads (AgentConfig.head_inputs "task") run once
 * per input mask, so their tanh passes grow with the masks. */
static inline __attribute__((always_inline)) void tanh_range(long lo, long hi, const float *x, float *y) {
    for (long i = lo; i < hi; i++) y[i] = fast_tanh(x[i]);
}

void tanh_forward(long n, const float *x, float *y, int threads) {
    const long chunks = n / 4096 + 1; /* a thread per 4096 values at most */
    const int nt = chunks < threads ? (int)chunks : threads;
    SPLIT(n, nt, tanh_range(lo, hi, x, y))
}
