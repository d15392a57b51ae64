/* The critic's per-head part, fused: every head's hidden layer is computed in registers and
 * reduced at once, so the (K, H, B) tensors of the plain torch path (4.4 MB at K = 43,
 * H = 400, B = 64, larger than L2) are never written. The backward pass recomputes the hidden
 * layer instead of reading it back. Loaded by iu/agent/kernels.py (compiled on first use).
 *
 * Layouts (float32, contiguous):
 *   z_t  (H, B)   the trunk, transposed; NULL in the additive form (z is added outside)
 *   a    (A, B)   one action for every head, or (K, A, B) per head (per_head = 1)
 *   u    (K, H, A), c (K, H), v (K, H), d (K)
 *   q    (K, B)   out: Q_k = d_k + sum_h v_kh tanh(z_h + c_kh + sum_j u_khj a_j)
 *   g    (K, B)   dL/dQ
 * The backward pass can also return Q itself (the forward's output, from the same pass over the
 * hidden layer) for a caller that needs both, as the actor step does.
 * The heads are split over `threads` OpenMP threads. Built with -fopenmp, this library needs
 * libgomp.so.1, which torch has already loaded, so the loader hands it torch's own OpenMP
 * runtime: one thread pool, no second set of spinning threads. The outputs that sum over heads
 * (dz_t, and da for a shared action) get one accumulator per thread, summed by the caller.
 */
#include <stddef.h>
#ifdef _OPENMP
#include <omp.h>
#endif

static int thread_index(void) {
#ifdef _OPENMP
    return omp_get_thread_num();
#else
    return 0;
#endif
}

#define CHUNK 256 /* batch columns per inner pass: the scratch rows stay in L1 */

/* tanh as Eigen's rational approximation (generic_fast_tanh_float), clamped to [-c, c] where
 * float tanh is +-1; within a few float ulps of tanhf. */
static inline float fast_tanh(float x) {
    const float clamp = 7.90531110763549805f;
    float y = x > clamp ? clamp : x;
    y = y < -clamp ? -clamp : y;
    const float y2 = y * y;
    float p = y2 * -2.76076847742355e-16f + 2.00018790482477e-13f;
    p = y2 * p + -8.60467152213735e-11f;
    p = y2 * p + 5.12229709037114e-08f;
    p = y2 * p + 1.48572235717979e-05f;
    p = y2 * p + 6.37261928875436e-04f;
    p = y2 * p + 4.89352455891786e-03f;
    p = y * p;
    float r = y2 * 1.19825839466702e-06f + 1.18534705686654e-04f;
    r = y2 * r + 2.26843463243900e-03f;
    r = y2 * r + 4.89352518554385e-03f;
    float t = p / r;
    return (x < 0.0004f && x > -0.0004f) ? x : t;
}

static const float ZEROS[CHUNK]; /* the trunk of the additive form, where z is added outside */

/* One head's gradients over batch columns [0, n) from its hidden unit t_b (already computed):
 * dv += sum_b g_b t_b, dc += sum_b p_b, du_j += sum_b p_b a_jb, dz_b += p_b, da_jb += u_j p_b
 * with p_b = g_b v (1 - t_b^2); any output may be NULL. */
static inline __attribute__((always_inline)) void head_grads(
    const int A, int n, int B, float v, const float *t, const float *u, const float *a,
    const float *g, float *dz, float *du, float *dc, float *dv, float *da) {
    float p[CHUNK];
    float sv = 0.0f, sc = 0.0f;
    for (int b = 0; b < n; b++) {
        sv += g[b] * t[b];
        const float pb = g[b] * v * (1.0f - t[b] * t[b]);
        sc += pb;
        p[b] = pb;
    }
    if (dv) *dv += sv;
    if (dc) *dc += sc;
    if (du)
        for (int j = 0; j < A; j++) {
            const float *aj = a + (size_t)j * B;
            float s = 0.0f;
            for (int b = 0; b < n; b++) s += p[b] * aj[b];
            du[j] += s;
        }
    if (dz)
        for (int b = 0; b < n; b++) dz[b] += p[b];
    if (da)
        for (int j = 0; j < A; j++) {
            float *daj = da + (size_t)j * B;
            const float uj = u[j];
            for (int b = 0; b < n; b++) daj[b] += uj * p[b];
        }
}

/* One head's pass over batch columns [0, n): the hidden unit t_b = tanh(c + z_b + u . a_b),
 * kept in t_out where it is not NULL, then either the forward accumulation q_b += v t_b (g
 * NULL), or every gradient of the backward pass (head_grads; and q_b += v t_b where q is not
 * NULL). Inlined for each small action size A (the switch below), so the compiler unrolls the
 * loops over A; every loop over b vectorises (the tests of q and t_out inside a loop are the
 * same for a whole call; the fused actor step that sets q measured faster than a forward and a
 * backward pass, docs/performance.md). */
static inline __attribute__((always_inline)) void head_pass(
    const int A, int n, int B, float c, float v, const float *z, const float *u, const float *a,
    float *q, const float *g, float *dz, float *du, float *dc, float *dv, float *da, float *t_out) {
    float t_local[CHUNK];
    float *t = t_out ? t_out : t_local;
    for (int b = 0; b < n; b++) {
        float x = c + z[b];
        for (int j = 0; j < A; j++) x += u[j] * a[(size_t)j * B + b];
        t[b] = fast_tanh(x);
    }
    if (q)
        for (int b = 0; b < n; b++) q[b] += v * t[b];
    if (g) head_grads(A, n, B, v, t, u, a, g, dz, du, dc, dv, da);
}

#define DISPATCH_TO(F, A, ...)                                    \
    switch (A) {                                                  \
    case 1: F(1, __VA_ARGS__); break;                             \
    case 2: F(2, __VA_ARGS__); break;                             \
    case 3: F(3, __VA_ARGS__); break;                             \
    case 4: F(4, __VA_ARGS__); break;                             \
    case 5: F(5, __VA_ARGS__); break;                             \
    case 6: F(6, __VA_ARGS__); break;                             \
    case 7: F(7, __VA_ARGS__); break;                             \
    case 8: F(8, __VA_ARGS__); break;                             \
    default: break;                                               \
    }
#define DISPATCH(A, ...) DISPATCH_TO(head_pass, A, __VA_ARGS__)

/* Head k's rows of the head-parameter gradients set to zero before the passes add to them
 * (any of them may be NULL: not needed). */
static void zero_head_grads(int k, int H, int A, float *du, float *dc, float *dv) {
    for (int h = 0; h < H; h++) {
        const size_t kh = (size_t)k * H + h;
        if (dv) dv[kh] = 0.0f;
        if (dc) dc[kh] = 0.0f;
        if (du)
            for (int j = 0; j < A; j++) du[kh * A + j] = 0.0f;
    }
}

/* Returns 0, or -1 for an action size this kernel does not handle (A > 8). */
int critic_heads_forward(int K, int H, int A, int B, const float *z_t, const float *a,
                         int per_head, const float *u, const float *c, const float *v,
                         const float *d, float *q, int threads) {
    if (A < 1 || A > 8) return -1;
    (void)threads;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int k = 0; k < K; k++) {
        const float *ak = per_head ? a + (size_t)k * A * B : a;
        float *qk = q + (size_t)k * B;
        for (int b = 0; b < B; b++) qk[b] = d[k];
        for (int b0 = 0; b0 < B; b0 += CHUNK) {
            const int n = B - b0 < CHUNK ? B - b0 : CHUNK;
            for (int h = 0; h < H; h++) {
                const size_t kh = (size_t)k * H + h;
                DISPATCH(A, n, B, c[kh], v[kh], z_t ? z_t + (size_t)h * B + b0 : ZEROS, u + kh * A,
                         ak + b0, qk + b0, NULL, NULL, NULL, NULL, NULL, NULL, NULL)
            }
        }
    }
    return 0;
}

/* Gradients of sum_kb g_kb Q_kb, and Q (K, B) itself where q is not NULL. Any output pointer
 * may be NULL (not needed). q, dv, dc, du and a per-head da (K, A, B) are written; dz_t and a
 * shared action's da are (threads, H, B) and (threads, A, B) zeroed accumulators, one per
 * thread. Returns 0, or -1 for A > 8. */
int critic_heads_backward(int K, int H, int A, int B, const float *z_t, const float *a,
                          int per_head, const float *u, const float *c, const float *v,
                          const float *d, const float *g, float *q, float *dz_all, float *du,
                          float *dc, float *dv, float *da, int threads) {
    if (A < 1 || A > 8) return -1;
    (void)threads;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int k = 0; k < K; k++) {
        const int i = thread_index();
        const float *ak = per_head ? a + (size_t)k * A * B : a;
        float *dak = da ? (per_head ? da + (size_t)k * A * B : da + (size_t)i * A * B) : NULL;
        float *dz_t = dz_all ? dz_all + (size_t)i * H * B : NULL;
        const float *gk = g + (size_t)k * B;
        float *qk = q ? q + (size_t)k * B : NULL;
        if (qk)
            for (int b = 0; b < B; b++) qk[b] = d[k];
        if (dak && per_head)
            for (size_t i = 0; i < (size_t)A * B; i++) dak[i] = 0.0f;
        zero_head_grads(k, H, A, du, dc, dv);
        for (int b0 = 0; b0 < B; b0 += CHUNK) {
            const int n = B - b0 < CHUNK ? B - b0 : CHUNK;
            for (int h = 0; h < H; h++) {
                const size_t kh = (size_t)k * H + h;
                DISPATCH(A, n, B, c[kh], v[kh], z_t ? z_t + (size_t)h * B + b0 : ZEROS, u + kh * A,
                         ak + b0, qk ? qk + b0 : NULL, gk + b0, dz_t ? dz_t + (size_t)h * B + b0 : NULL,
                         du ? du + kh * A : NULL, dc ? dc + kh : NULL, dv ? dv + kh : NULL,
                         dak ? dak + b0 : NULL, NULL)
            }
        }
    }
    return 0;
}

/* The scratch columns per thread of critic_heads_td_step: its hidden layer for min(B, CHUNK)
 * columns, (H, min(B, CHUNK)) floats a thread. */
int critic_chunk(void) { return CHUNK; }

/* The critic step in one call, for the replayed action a (A, B) shared by the heads: Q (K, B)
 * into q; the gradient of the mean squared TD error wrt Q, g = scale (Q - y) (y (K, B) the TD
 * targets, scale = 2/B: losses.td_loss_grad), into g; then the gradients of sum_kb g_kb Q_kb as
 * critic_heads_backward (dz_t per-thread accumulators, du, dc, dv), read from the hidden layer
 * that the forward part kept in `scratch` (threads x H x min(B, CHUNK) floats: L2-sized)
 * instead of recomputing it. Returns 0, or -1 for A > 8. */
int critic_heads_td_step(int K, int H, int A, int B, const float *z_t, const float *a,
                         const float *u, const float *c, const float *v, const float *d,
                         const float *y, float scale, float *q, float *g, float *dz_all,
                         float *du, float *dc, float *dv, float *scratch, int threads) {
    if (A < 1 || A > 8) return -1;
    const int cols = B < CHUNK ? B : CHUNK;
    (void)threads;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int k = 0; k < K; k++) {
        const int i = thread_index();
        float *t = scratch + (size_t)i * H * cols;
        float *dz_t = dz_all ? dz_all + (size_t)i * H * B : NULL;
        float *qk = q + (size_t)k * B, *gk = g + (size_t)k * B;
        const float *yk = y + (size_t)k * B;
        zero_head_grads(k, H, A, du, dc, dv);
        for (int b0 = 0; b0 < B; b0 += CHUNK) {
            const int n = B - b0 < CHUNK ? B - b0 : CHUNK;
            for (int b = 0; b < n; b++) qk[b0 + b] = d[k];
            for (int h = 0; h < H; h++) {
                const size_t kh = (size_t)k * H + h;
                DISPATCH(A, n, B, c[kh], v[kh], z_t ? z_t + (size_t)h * B + b0 : ZEROS, u + kh * A,
                         a + b0, qk + b0, NULL, NULL, NULL, NULL, NULL, NULL, t + (size_t)h * cols)
            }
            for (int b = 0; b < n; b++) gk[b0 + b] = scale * (qk[b0 + b] - yk[b0 + b]);
            for (int h = 0; h < H; h++) {
                const size_t kh = (size_t)k * H + h;
                DISPATCH_TO(head_grads, A, n, B, v[kh], t + (size_t)h * cols, u + kh * A, a + b0,
                            gk + b0, dz_t ? dz_t + (size_t)h * B + b0 : NULL, du + kh * A, dc + kh,
                            dv + kh, NULL)
            }
        }
    }
    return 0;
}
