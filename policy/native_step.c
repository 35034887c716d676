/* One denoising step of the 1D U-Net (policy/unet.py, policy/controlnet.py) in plain C.
 *
 * policy/native.py compiles this file once per machine (cc -O3 -march=native) and calls
 * dc_step() through ctypes. A step is a short program of operations that policy/native.py
 * builds from the restructured network (policy/fast.py, LeanDenoiser): convolutions, GroupNorm
 * with Mish and FiLM fused into one pass, additions, channel concatenation and the scheduler
 * update. Activations are stored time-major, [sample][step][channel], with the channel count
 * padded to a multiple of the vector width (8 or 16 floats), so every inner loop runs over
 * contiguous channels in whole vectors (GCC/Clang vector extensions; the compiler maps them
 * to the machine's SIMD).
 *
 * Why: at batch 1 a step is ~10-18 MFLOP over ~500 framework operators, and a framework
 * spends about as long per operator as the arithmetic takes (docs/bench.md). Here the whole
 * step is one call.
 *
 * No allocation, no threads, no global state: the caller owns every buffer, so concurrent
 * calls on different arenas are safe.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __F16C__
#include <immintrin.h>
#endif

/* LANES floats per vector: 16 where the compiler targets AVX-512, else 8 (AVX2 and others;
 * -DDC_LANES=8 forces it). policy/native.py pads channels to a multiple of it (dc_lanes). */
#ifndef DC_LANES
#if defined(__AVX512F__)
#define DC_LANES 16
#else
#define DC_LANES 8
#endif
#endif
#define LANES DC_LANES
typedef float vf __attribute__((vector_size(4 * LANES), aligned(4)));
typedef int32_t vfi __attribute__((vector_size(4 * LANES), aligned(4)));

#define OP_FIELDS 16
enum { OP_LOAD = 0, OP_CONV = 1, OP_NORM = 2, OP_ADD = 3, OP_CONCAT = 4, OP_UPDATE = 5, OP_STORE = 6 };
/* op fields */
enum {
    F_TYPE, F_IN, F_IN2, F_OUT, F_CIN, F_COUT, F_TIN, F_TOUT,
    F_K, F_STRIDE, F_PAD, F_WOFF, F_BOFF, F_GROUPS, F_FILM, F_FLAGS
};
/* flags */
#define FL_TRANSPOSED 1 /* OP_CONV: a ConvTranspose1d */
#define FL_FILM_SCALE 2 /* OP_NORM: out = mish(norm) * scale + bias, film at F_FILM */
#define FL_FILM_BIAS 4  /* OP_NORM: out = mish(norm) + bias */
#define FL_HALF 8       /* OP_CONV: the weights are float16 (exactly the checkpoint's) */
/* buffer table: 3 ints per buffer: arena offset (floats), steps T, channel stride (padded) */

static inline vf vf_splat(float x) { return (vf){0} + x; }

static inline vf vf_load(const float *p) { return *(const vf *)p; }

static inline void vf_store(float *p, vf x) { *(vf *)p = x; }

static inline vf vf_select(vfi mask, vf a, vf b) { /* mask ? a : b, lanewise */
    return (vf)((mask & (vfi)a) | (~mask & (vfi)b));
}

/* exp on [-87, 20] to ~2 ulp: 2^n * p(r), r = x - n ln2 in [-ln2/2, ln2/2]. */
static inline vf vf_exp(vf x) {
    const vf hi = vf_splat(20.0f), lo = vf_splat(-87.0f);
    x = vf_select(x > hi, hi, x);
    x = vf_select(x < lo, lo, x);
    const vf magic = vf_splat(12582912.0f); /* 1.5 * 2^23: adds round to nearest */
    vf n = (x * vf_splat(1.44269504088896341f) + magic) - magic;
    vf r = x - n * vf_splat(0.693359375f);
    r = r - n * vf_splat(-2.12194440e-4f);
    vf p = vf_splat(1.9875691500e-4f);
    p = p * r + vf_splat(1.3981999507e-3f);
    p = p * r + vf_splat(8.3334519073e-3f);
    p = p * r + vf_splat(4.1665795894e-2f);
    p = p * r + vf_splat(1.6666665459e-1f);
    p = p * r + vf_splat(5.0000001201e-1f);
    p = p * r * r + r + vf_splat(1.0f);
    vfi e = (__builtin_convertvector(n, vfi) + 127) << 23;
    vf scale;
    memcpy(&scale, &e, sizeof scale);
    return p * scale;
}

/* mish(x) = x tanh(softplus(x)) = x q / (q + 2) with q = e (e + 2), e = exp(x). */
static inline vf vf_mish(vf x) {
    vf e = vf_exp(x);
    vf q = e * (e + vf_splat(2.0f));
    return x * q / (q + vf_splat(2.0f));
}

/* Output rows t0..t0+R-1 of a convolution: the input row tap k reads for output row t, or
 * NULL (zero padding). */
static inline const float *tap_row(const float *in, int cs, int tin, int t, int k, int stride,
                                   int pad, int transposed) {
    int ti;
    if (transposed) {
        int num = t + pad - k;
        if (num < 0 || num % stride) return NULL;
        ti = num / stride;
    } else {
        ti = t * stride + k - pad;
    }
    if (ti < 0 || ti >= tin) return NULL;
    return in + (int64_t)ti * cs;
}

#ifdef __F16C__
static inline vf widen(const uint16_t *w) { /* LANES float16 -> float32 */
#if LANES == 16
    return (vf)_mm512_cvtph_ps(_mm256_loadu_si256((const __m256i *)w));
#else
    return (vf)_mm256_cvtph_ps(_mm_loadu_si128((const __m128i *)w));
#endif
}
#endif

/* NAME: acc[r][v] += sum_ci rows[r][ci] * w[ci][LANES v ..], for R = 4 rows and NV vectors,
 * weights of type WT read by LOADW. The accumulators are copied into locals whose address is
 * never taken, so that they stay in registers across the loop (the caller's array might
 * alias the rows for the compiler). With float16 weights (tile4h_*, widened as they are
 * loaded) a step reads half the bytes: at batch 1 it is bound by reading the weights, each
 * used for only a few rows. */
#define DEFINE_TILE(NAME, NV, WT, LOADW)                                                       \
    static inline void NAME(vf acc[4][4], const float *const rows[4], const WT *w, int cin,  \
                            int wstride) {                                                     \
        vf l[4][NV];                                                                           \
        for (int r = 0; r < 4; r++)                                                            \
            for (int v = 0; v < NV; v++) l[r][v] = acc[r][v];                                  \
        const float *r0 = rows[0], *r1 = rows[1], *r2 = rows[2], *r3 = rows[3];                \
        for (int ci = 0; ci < cin; ci++, w += wstride) {                                       \
            vf wv[NV];                                                                         \
            for (int v = 0; v < NV; v++) wv[v] = LOADW(w + LANES * v);                         \
            const vf x0 = vf_splat(r0[ci]), x1 = vf_splat(r1[ci]);                             \
            const vf x2 = vf_splat(r2[ci]), x3 = vf_splat(r3[ci]);                             \
            for (int v = 0; v < NV; v++) {                                                     \
                l[0][v] += x0 * wv[v];                                                         \
                l[1][v] += x1 * wv[v];                                                         \
                l[2][v] += x2 * wv[v];                                                         \
                l[3][v] += x3 * wv[v];                                                         \
            }                                                                                  \
        }                                                                                      \
        for (int r = 0; r < 4; r++)                                                            \
            for (int v = 0; v < NV; v++) acc[r][v] = l[r][v];                                  \
    }
DEFINE_TILE(tile4_1, 1, float, vf_load)
DEFINE_TILE(tile4_2, 2, float, vf_load)
DEFINE_TILE(tile4_3, 3, float, vf_load)
DEFINE_TILE(tile4_4, 4, float, vf_load)
#ifdef __F16C__
DEFINE_TILE(tile4h_1, 1, uint16_t, widen)
DEFINE_TILE(tile4h_2, 2, uint16_t, widen)
DEFINE_TILE(tile4h_3, 3, uint16_t, widen)
DEFINE_TILE(tile4h_4, 4, uint16_t, widen)
#endif

/* floats per vector, the multiple that channels are padded to */
int dc_lanes(void) { return LANES; }

/* 1 when this build reads float16 weights (FL_HALF), 0 when it has no F16C and needs float32. */
int dc_half_weights(void) {
#ifdef __F16C__
    return 1;
#else
    return 0;
#endif
}

/* The weights are packed per block of 4 vectors of output channels (the last block may be
 * narrower): a block holds [k][c_in][its channels] contiguously, so a tile reads them in
 * order. Rows are (sample, step) pairs, four per tile, so at batch > 1 the samples share each
 * weight read. */
static void conv(const int32_t *op, const int32_t *bufs, float *arena, const float *weights,
                 const float *zero, int batch) {
    const int32_t *bi = bufs + 3 * op[F_IN], *bo = bufs + 3 * op[F_OUT];
    const int cin = op[F_CIN], tin = op[F_TIN], tout = op[F_TOUT], k_n = op[F_K];
    const int stride = op[F_STRIDE], pad = op[F_PAD], transposed = op[F_FLAGS] & FL_TRANSPOSED;
    const int cs_in = bi[2], cs_out = bo[2]; /* cs_out: the padded output channels */
    const float *w = weights + op[F_WOFF], *bias = weights + op[F_BOFF];
    const uint16_t *w16 = (const uint16_t *)(weights + op[F_WOFF]);
    const int half = op[F_FLAGS] & FL_HALF;
    (void)w16;
    (void)half;
    const float *in = arena + bi[0];
    float *out = arena + bo[0];
    const int rows_n = batch * tout;
    for (int cb = 0; cb < cs_out; cb += 4 * LANES) {
        const int nv = (cs_out - cb) / LANES < 4 ? (cs_out - cb) / LANES : 4;
        for (int row0 = 0; row0 < rows_n; row0 += 4) {
            const int nr = rows_n - row0 < 4 ? rows_n - row0 : 4;
            vf acc[4][4];
            for (int r = 0; r < 4; r++)
                for (int v = 0; v < nv; v++) acc[r][v] = vf_load(bias + cb + LANES * v);
            for (int k = 0; k < k_n; k++) {
                const float *rows[4];
                int any = 0;
                for (int r = 0; r < 4; r++) {
                    const float *row = NULL;
                    if (r < nr) {
                        const int b = (row0 + r) / tout, t = (row0 + r) % tout;
                        row = tap_row(in + (int64_t)b * tin * cs_in, cs_in, tin, t, k, stride, pad,
                                      transposed);
                    }
                    any |= row != NULL;
                    rows[r] = row ? row : zero;
                }
                if (!any) continue;
                const int64_t at = (int64_t)cb * k_n * cin + (int64_t)k * cin * LANES * nv;
#ifdef __F16C__
                if (half) {
                    const uint16_t *wk = w16 + at;
                    switch (nv) {
                    case 1: tile4h_1(acc, rows, wk, cin, 1 * LANES); break;
                    case 2: tile4h_2(acc, rows, wk, cin, 2 * LANES); break;
                    case 3: tile4h_3(acc, rows, wk, cin, 3 * LANES); break;
                    default: tile4h_4(acc, rows, wk, cin, 4 * LANES); break;
                    }
                    continue;
                }
#endif
                const float *wk = w + at;
                switch (nv) {
                case 1: tile4_1(acc, rows, wk, cin, 1 * LANES); break;
                case 2: tile4_2(acc, rows, wk, cin, 2 * LANES); break;
                case 3: tile4_3(acc, rows, wk, cin, 3 * LANES); break;
                default: tile4_4(acc, rows, wk, cin, 4 * LANES); break;
                }
            }
            for (int r = 0; r < nr; r++)
                for (int v = 0; v < nv; v++)
                    vf_store(out + (int64_t)(row0 + r) * cs_out + cb + LANES * v, acc[r][v]);
        }
    }
}

/* GroupNorm (torch's: biased variance, eps inside the square root), its affine, Mish, and
 * optionally the residual block's FiLM, in place. Channels >= C stay zero. */
static void norm(const int32_t *op, const int32_t *bufs, float *arena, const float *weights,
                 const float *film, int film_size, int batch, float *scratch) {
    const int32_t *bb = bufs + 3 * op[F_IN];
    const int c_n = op[F_COUT], t_n = op[F_TIN], g_n = op[F_GROUPS], cs = bb[2];
    const int cg = c_n / g_n, flags = op[F_FLAGS];
    const float *gamma = weights + op[F_WOFF], *beta = weights + op[F_BOFF];
    const float eps = 1e-5f;
    float *mul = scratch, *add = scratch + cs, *sum = scratch + 2 * cs;
    float *fsc = scratch + 3 * cs, *fbi = scratch + 4 * cs;
    for (int b = 0; b < batch; b++) {
        float *x = arena + bb[0] + (int64_t)b * t_n * cs;
        /* per-channel sums over steps, then per group: mean; then the centred second moment */
        for (int c = 0; c < cs; c += LANES) vf_store(sum + c, vf_splat(0.0f));
        for (int t = 0; t < t_n; t++)
            for (int c = 0; c < cs; c += LANES)
                vf_store(sum + c, vf_load(sum + c) + vf_load(x + (int64_t)t * cs + c));
        for (int g = 0; g < g_n; g++) {
            double s = 0.0;
            for (int c = g * cg; c < (g + 1) * cg; c++) s += sum[c];
            const float mean = (float)(s / ((double)cg * t_n));
            for (int c = g * cg; c < (g + 1) * cg; c++) add[c] = mean;
        }
        for (int c = c_n; c < cs; c++) add[c] = 0.0f;
        for (int c = 0; c < cs; c += LANES) vf_store(sum + c, vf_splat(0.0f));
        for (int t = 0; t < t_n; t++)
            for (int c = 0; c < cs; c += LANES) {
                vf d = vf_load(x + (int64_t)t * cs + c) - vf_load(add + c);
                vf_store(sum + c, vf_load(sum + c) + d * d);
            }
        for (int g = 0; g < g_n; g++) {
            double s = 0.0;
            for (int c = g * cg; c < (g + 1) * cg; c++) s += sum[c];
            const float rstd = 1.0f / sqrtf((float)(s / ((double)cg * t_n)) + eps);
            for (int c = g * cg; c < (g + 1) * cg; c++) {
                const float mean = add[c];
                mul[c] = rstd * gamma[c];
                add[c] = beta[c] - mean * mul[c];
            }
        }
        for (int c = c_n; c < cs; c++) mul[c] = add[c] = 0.0f;
        const int has_film = flags & (FL_FILM_SCALE | FL_FILM_BIAS);
        if (has_film) { /* this sample's FiLM row, padded: scale 0 and bias 0 past C */
            const float *fs = film + (int64_t)b * film_size + op[F_FILM];
            for (int c = 0; c < cs; c++) {
                const int in = c < c_n;
                fsc[c] = !in ? 0.0f : (flags & FL_FILM_SCALE) ? fs[c] : 1.0f;
                fbi[c] = !in ? 0.0f : (flags & FL_FILM_SCALE) ? fs[c_n + c] : fs[c];
            }
        }
        for (int t = 0; t < t_n; t++) {
            float *row = x + (int64_t)t * cs;
            for (int c = 0; c < cs; c += LANES) {
                vf y = vf_mish(vf_load(row + c) * vf_load(mul + c) + vf_load(add + c));
                if (has_film) y = y * vf_load(fsc + c) + vf_load(fbi + c);
                vf_store(row + c, y);
            }
        }
    }
}

static void add(const int32_t *op, const int32_t *bufs, float *arena, int batch) {
    const int32_t *ba = bufs + 3 * op[F_IN], *bb = bufs + 3 * op[F_IN2], *bo = bufs + 3 * op[F_OUT];
    const int64_t n = (int64_t)batch * bo[1] * bo[2];
    const float *a = arena + ba[0], *b = arena + bb[0];
    float *o = arena + bo[0];
    for (int64_t i = 0; i < n; i += LANES) vf_store(o + i, vf_load(a + i) + vf_load(b + i));
}

static void concat(const int32_t *op, const int32_t *bufs, float *arena, int batch) {
    const int32_t *ba = bufs + 3 * op[F_IN], *bb = bufs + 3 * op[F_IN2], *bo = bufs + 3 * op[F_OUT];
    const int ca = op[F_CIN], cb = op[F_COUT];
    const int64_t rows = (int64_t)batch * bo[1];
    for (int64_t r = 0; r < rows; r++) {
        float *o = arena + bo[0] + r * bo[2];
        memcpy(o, arena + ba[0] + r * ba[2], sizeof(float) * ca);
        memcpy(o + ca, arena + bb[0] + r * bb[2], sizeof(float) * cb);
        memset(o + ca + cb, 0, sizeof(float) * (bo[2] - ca - cb));
    }
}

/* (B, W, A) unpadded -> a buffer */
static void load(const int32_t *op, const int32_t *bufs, float *arena, const float *src,
                 int batch, int w_n, int a_n) {
    const int32_t *bo = bufs + 3 * op[F_OUT];
    for (int64_t r = 0; r < (int64_t)batch * w_n; r++) {
        float *o = arena + bo[0] + r * bo[2];
        memcpy(o, src + r * a_n, sizeof(float) * a_n);
        memset(o + a_n, 0, sizeof(float) * (bo[2] - a_n));
    }
}

/* x0 = clamp(a x - b eps, -1, 1); x_prev = c x0 + d x + e eps + s noise (policy/fast.py) */
static void update(const int32_t *op, const int32_t *bufs, const float *arena, const float *coef,
                   const float *x, const float *noise, float *out, int batch, int w_n, int a_n) {
    const int32_t *be = bufs + 3 * op[F_IN];
    for (int64_t r = 0; r < (int64_t)batch * w_n; r++) {
        const float *eps = arena + be[0] + r * be[2];
        for (int a = 0; a < a_n; a++) {
            const int64_t i = r * a_n + a;
            float x0 = coef[0] * x[i] - coef[1] * eps[a];
            x0 = x0 < -1.0f ? -1.0f : (x0 > 1.0f ? 1.0f : x0);
            out[i] = coef[2] * x0 + coef[3] * x[i] + coef[4] * eps[a] + coef[5] * noise[i];
        }
    }
}

/* a buffer -> (B, W, A) unpadded */
static void store(const int32_t *op, const int32_t *bufs, const float *arena, float *out,
                  int batch, int w_n, int a_n) {
    const int32_t *bi = bufs + 3 * op[F_IN];
    for (int64_t r = 0; r < (int64_t)batch * w_n; r++)
        memcpy(out + r * a_n, arena + bi[0] + r * bi[2], sizeof(float) * a_n);
}

/* Run the program `ops` (nops x OP_FIELDS) on `batch` samples. Returns 0, or the index + 1 of
 * an operation it does not know. `scratch` holds 5 x the widest padded channel count, `zero`
 * the widest input row of zeros. */
int dc_step(const int32_t *ops, int nops, const int32_t *bufs, float *arena, float *scratch,
            const float *zero, const float *weights, int batch, int w_n, int a_n,
            const float *x, const float *film, int film_size, const float *coef,
            const float *noise, const float *control, float *out) {
    for (int i = 0; i < nops; i++) {
        const int32_t *op = ops + (int64_t)i * OP_FIELDS;
        switch (op[F_TYPE]) {
        case OP_LOAD: load(op, bufs, arena, op[F_IN] ? control : x, batch, w_n, a_n); break;
        case OP_CONV: conv(op, bufs, arena, weights, zero, batch); break;
        case OP_NORM: norm(op, bufs, arena, weights, film, film_size, batch, scratch); break;
        case OP_ADD: add(op, bufs, arena, batch); break;
        case OP_CONCAT: concat(op, bufs, arena, batch); break;
        case OP_UPDATE: update(op, bufs, arena, coef, x, noise, out, batch, w_n, a_n); break;
        case OP_STORE: store(op, bufs, arena, out, batch, w_n, a_n); break;
        default: return i + 1;
        }
    }
    return 0;
}
