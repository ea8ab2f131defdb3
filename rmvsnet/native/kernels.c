/* rmvsnet's CPU kernels for the streaming sweep (inference only, no gradients).
 *
 * Built on first use by rmvsnet/native/__init__.py with the machine's C compiler (-O3 -fopenmp and the
 * flags of the machine's instruction set, which also set VL below) and called through ctypes. Every kernel
 * has a pure-torch twin that the tests compare it with; see the Python wrappers for shapes and checks.
 *
 * Layouts are channels-last: a map of P pixels and K channels is P*K elements, pixel p's channel k at
 * p*K + k (rows of a window may be further apart: row_stride elements), except the planar kernels'
 * maps (one plane per channel, padded: see their section).
 *
 * Sections: the variance cost; the ConvGRU's element-wise steps; planar ConvGRU cells for narrow widths;
 * the channels-last -> planar transposition; Winograd F(4x4, 3x3) convolution with ConvGRU epilogues.
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* ------------------------------------------------------------------------------------------------
 * Variance cost of 1 + S views on P planes (the plane-sweep warp, bilinear sampling and the variance
 * fused: the sources are read once per plane and nothing but the output is written).
 *
 * ref:   (h, w, C) reference features, row stride ref_rs (elements), pixel stride C.
 * srcs:  S pointers to (hs[s], ws[s], C) source windows, row strides rs[s].
 * H:     (S, P, 3, 3) float64 homographies, reference pixel (x, y, 1) -> source window pixel.
 * out:   (P, h, w, C) contiguous: E[f^2] - E[f]^2 over the views, per channel.
 *
 * A sample counts as zero where its homogeneous scale is <= eps (behind the source camera) or it falls
 * outside [0, ws-1] x [0, hs-1]; inside, bilinear with align_corners semantics (pixel centres at
 * integers), as torch.nn.functional.grid_sample(align_corners=True, padding_mode="zeros").
 * ------------------------------------------------------------------------------------------------ */
#define VARIANCE_PIXEL(T, C)                                                                           \
    {                                                                                                  \
        T acc[C], acc2[C];                                                                             \
        const T *r = ref + y * ref_rs + x * C;                                                         \
        for (int64_t c = 0; c < C; ++c) { acc[c] = r[c]; acc2[c] = r[c] * r[c]; }                      \
        const double xd = (double)x;                                                                   \
        for (int64_t s = 0; s < S; ++s) {                                                              \
            const double *m = rowH + 6 * s; /* the homography's terms that vary along the row */       \
            const double X = m[0] * xd + m[1], Y = m[2] * xd + m[3], Z = m[4] * xd + m[5];             \
            if (!(Z > eps)) continue;                                                                  \
            const double iz = 1.0 / Z, u = X * iz, v = Y * iz;                                         \
            const int64_t W_ = ws[s], H_ = hs[s];                                                      \
            if (!(u >= 0 && u <= (double)(W_ - 1) && v >= 0 && v <= (double)(H_ - 1))) continue;       \
            const int64_t x0 = (int64_t)u, y0 = (int64_t)v; /* u, v >= 0: truncation is floor */       \
            const int64_t dx = x0 + 1 < W_ ? C : 0, dy = y0 + 1 < H_ ? rs[s] : 0; /* weight 0 there */ \
            const T fx = (T)(u - (double)x0), fy = (T)(v - (double)y0);                                \
            const T w00 = (1 - fx) * (1 - fy), w01 = fx * (1 - fy), w10 = (1 - fx) * fy, w11 = fx * fy; \
            const T *a = srcs[s] + y0 * rs[s] + x0 * C, *b = a + dx, *c_ = a + dy, *d = c_ + dx;       \
            _Pragma("omp simd")                                                                        \
            for (int64_t c = 0; c < C; ++c) {                                                          \
                const T val = w00 * a[c] + w01 * b[c] + w10 * c_[c] + w11 * d[c];                      \
                acc[c] += val;                                                                         \
                acc2[c] += val * val;                                                                  \
            }                                                                                          \
        }                                                                                              \
        T *o = out + ((j * h + y) * w + x) * C;                                                        \
        _Pragma("omp simd")                                                                            \
        for (int64_t c = 0; c < C; ++c) { const T mu = acc[c] * inv_n; o[c] = acc2[c] * inv_n - mu * mu; } \
    }

#define DEFINE_VARIANCE_COST(NAME, T)                                                                  \
    void NAME(const T *ref, int64_t ref_rs, int64_t h, int64_t w, int64_t C_, int64_t S,               \
              const T *const *srcs, const int64_t *hs, const int64_t *ws, const int64_t *rs,           \
              const double *H, int64_t P, double eps, T *out, int nthreads)                            \
    {                                                                                                  \
        const T inv_n = (T)1 / (T)(S + 1);                                                             \
        /* rows of all planes in parallel; planes innermost, so consecutive rows of one thread read    \
           the same source lines (neighbouring planes sample nearly the same places) */                \
        _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                             \
        for (int64_t row = 0; row < P * h; ++row) {                                                    \
            const int64_t j = row % P, y = row / P;                                                    \
            double rowH[6 * S];                                                                        \
            for (int64_t s = 0; s < S; ++s) {                                                          \
                const double *m = H + (s * P + j) * 9;                                                 \
                rowH[6 * s + 0] = m[0]; rowH[6 * s + 1] = m[1] * (double)y + m[2];                     \
                rowH[6 * s + 2] = m[3]; rowH[6 * s + 3] = m[4] * (double)y + m[5];                     \
                rowH[6 * s + 4] = m[6]; rowH[6 * s + 5] = m[7] * (double)y + m[8];                     \
            }                                                                                          \
            if (C_ == 32) { /* the paper's feature width: a constant trip count keeps acc in registers */ \
                for (int64_t x = 0; x < w; ++x) VARIANCE_PIXEL(T, 32)                                  \
            } else {                                                                                   \
                for (int64_t x = 0; x < w; ++x) VARIANCE_PIXEL(T, C_)                                  \
            }                                                                                          \
        }                                                                                              \
    }

DEFINE_VARIANCE_COST(rmvsnet_variance_cost_f32, float)
DEFINE_VARIANCE_COST(rmvsnet_variance_cost_f64, double)

/* ------------------------------------------------------------------------------------------------
 * ConvGRU element-wise steps around a cell's convolutions (hidden width K). Every map is (npix, *) with
 * its own pixel stride (s*, elements); pre-activations may come in two parts that are summed (a conv of
 * x and a conv of h, when the cell's input is not concatenated): the second part may be NULL.
 *
 * gates: r = sigmoid(g[0:K] + g2[0:K]), u = sigmoid(g[K:2K] + g2[K:2K]);
 *        writes rh = r * h (into rh, stride srh) and u (into u, stride su; may alias g or g2).
 * blend: h <- u * h + (1 - u) * tanh(c + c2) (h contiguous, stride K), and copies of the new state
 *        into o1 and o2 (strides so1, so2; NULL = none), e.g. the next plane's [x, h] buffer and the
 *        next cell's input; and, when xs is not NULL, a copy of XC channels xs -> xd in the same pass
 *        (the next plane's x into the [x, h] buffer, whose cache lines the state fills too).
 * ------------------------------------------------------------------------------------------------ */

/* e^x for float, vectorisable: Cody-Waite reduction by ln 2 and a degree-7 Taylor polynomial
   (relative error < 1e-7 on the clamped range [-87, 88]; NaN propagates). The clamp is written with
   comparisons: fminf / fmaxf keep the loops from vectorising. */
static inline float exp_f32(float x)
{
    x = x < -87.0f ? -87.0f : x;
    x = x > 88.0f ? 88.0f : x;
    const float n = rintf(x * 1.44269504088896341f);
    float r = fmaf(n, -0.693359375f, x);
    r = fmaf(n, 2.12194440e-4f, r);
    float p = 1.0f / 5040.0f;
    p = fmaf(p, r, 1.0f / 720.0f);
    p = fmaf(p, r, 1.0f / 120.0f);
    p = fmaf(p, r, 1.0f / 24.0f);
    p = fmaf(p, r, 1.0f / 6.0f);
    p = fmaf(p, r, 0.5f);
    p = fmaf(p, r, 1.0f);
    p = fmaf(p, r, 1.0f);
    const int32_t bits = ((int32_t)n + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

static inline float sigmoid_f32(float x) { return 1.0f / (1.0f + exp_f32(-x)); }
static inline float tanh_f32(float x) { return 1.0f - 2.0f / (1.0f + exp_f32(2.0f * x)); }
static inline double sigmoid_f64(double x) { return 1.0 / (1.0 + exp(-x)); }
static inline double tanh_f64(double x) { return tanh(x); }

/* a second part that is absent reads zeros: KMAX zeros at pixel stride 0 */
#define KMAX 64
static const float zeros_f32[2 * KMAX];
static const double zeros_f64[2 * KMAX];

/* one thread's pixel range, for a hidden width KK that is a compile-time constant (the paper's 16, 4 and 1:
   the loops unroll and vectorise) or the runtime K */
#define GRU_GATES_BODY(SUFFIX, T, KK)                                                                  \
    for (int64_t p = p0; p < p1; ++p) {                                                                \
        const T *gp = g + p * sg, *g2p = g2 + p * sg2, *hp = h + p * KK;                               \
        T *rp = rh + p * srh, *upo = u + p * su;                                                       \
        T uu[KK];                                                                                      \
        _Pragma("omp simd")                                                                            \
        for (int64_t k = 0; k < KK; ++k) {                                                             \
            rp[k] = sigmoid_##SUFFIX(gp[k] + g2p[k]) * hp[k];                                          \
            uu[k] = sigmoid_##SUFFIX(gp[KK + k] + g2p[KK + k]);                                        \
        }                                                                                              \
        for (int64_t k = 0; k < KK; ++k) upo[k] = uu[k];                                               \
    }

#define GRU_BLEND_BODY(SUFFIX, T, KK)                                                                  \
    for (int64_t p = p0; p < p1; ++p) {                                                                \
        const T *cp = c + p * sc, *c2p = c2 + p * sc2, *up = u + p * su;                               \
        T *hp = h + p * KK, *a = o1 + p * so1, *b = o2 + p * so2;                                      \
        _Pragma("omp simd")                                                                            \
        for (int64_t k = 0; k < KK; ++k) {                                                             \
            const T uk = up[k];                                                                        \
            const T hn = uk * hp[k] + (1 - uk) * tanh_##SUFFIX(cp[k] + c2p[k]);                        \
            hp[k] = hn;                                                                                \
            a[k] = hn;                                                                                 \
            b[k] = hn;                                                                                 \
        }                                                                                              \
        if (xs) memcpy(xd + p * sxd, xs + p * sxs, sizeof(T) * (size_t)XC);                            \
    }

#define GRU_DISPATCH(BODY, SUFFIX, T)                                                                  \
    _Pragma("omp parallel num_threads(nthreads)")                                                      \
    {                                                                                                  \
        const int nt = omp_get_num_threads(), id = omp_get_thread_num();                               \
        const int64_t p0 = npix * id / nt, p1 = npix * (id + 1) / nt;                                  \
        switch (K) {                                                                                   \
        case 16: BODY(SUFFIX, T, 16) break;                                                            \
        case 4: BODY(SUFFIX, T, 4) break;                                                              \
        case 1: BODY(SUFFIX, T, 1) break;                                                              \
        default: BODY(SUFFIX, T, K) break;                                                             \
        }                                                                                              \
    }

#define DEFINE_GRU(SUFFIX, T)                                                                          \
    int rmvsnet_gru_gates_##SUFFIX(const T *g, int64_t sg, const T *g2, int64_t sg2, const T *h,       \
                                   T *rh, int64_t srh, T *u, int64_t su, int64_t npix, int64_t K,      \
                                   int nthreads)                                                       \
    {                                                                                                  \
        if (K > KMAX) return 1;                                                                        \
        if (!g2) { g2 = zeros_##SUFFIX; sg2 = 0; }                                                     \
        GRU_DISPATCH(GRU_GATES_BODY, SUFFIX, T)                                                        \
        return 0;                                                                                      \
    }                                                                                                  \
    int rmvsnet_gru_blend_##SUFFIX(const T *c, int64_t sc, const T *c2, int64_t sc2, const T *u,       \
                                   int64_t su, T *h, T *o1, int64_t so1, T *o2, int64_t so2,           \
                                   const T *xs, int64_t sxs, T *xd, int64_t sxd, int64_t XC,           \
                                   int64_t npix, int64_t K, int nthreads)                              \
    {                                                                                                  \
        if (K > KMAX) return 1;                                                                        \
        if (!c2) { c2 = zeros_##SUFFIX; sc2 = 0; }                                                     \
        if (!o1) { o1 = h; so1 = K; }                                                                  \
        if (!o2) { o2 = h; so2 = K; }                                                                  \
        GRU_DISPATCH(GRU_BLEND_BODY, SUFFIX, T)                                                        \
        return 0;                                                                                      \
    }

DEFINE_GRU(f32, float)
DEFINE_GRU(f64, double)

/* ------------------------------------------------------------------------------------------------
 * dst[p*sd + k] = src[p*ss + k] for K channels of npix pixels (a channel slice of a channels-last
 * map into another: torch's strided copy_ of such slices is ~4x slower).
 * ------------------------------------------------------------------------------------------------ */
#define DEFINE_COPY(SUFFIX, T)                                                                         \
    void rmvsnet_copy_channels_##SUFFIX(const T *src, int64_t ss, T *dst, int64_t sd, int64_t npix,    \
                                        int64_t K, int nthreads)                                       \
    {                                                                                                  \
        _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                             \
        for (int64_t p = 0; p < npix; ++p) memcpy(dst + p * sd, src + p * ss, sizeof(T) * (size_t)K);  \
    }

DEFINE_COPY(f32, float)
DEFINE_COPY(f64, double)

/* ------------------------------------------------------------------------------------------------
 * Planar ConvGRU cells for narrow hidden widths (K <= 4: the paper's 4 and 1), where channels-last
 * convolutions waste most of a vector: here the vectors run along the rows (VL pixels), so a 3x3
 * convolution of any width is full-width FMAs, and the gates' and the blend's element-wise work rides
 * on the convolution's rows.
 *
 * Planar padded maps: K channels are K planes, plane stride ps and row stride rs (elements); a pointer
 * addresses pixel (0, 0) of its first plane. Rows -1 and h and columns -1 and [w, ceil64(w) + 1) read
 * zeros: they are allocated zero and never written, or re-zeroed after each row (the callers allocate
 * rs >= ceil64(w) + 32 with 16 zero columns before x = 0).
 * ------------------------------------------------------------------------------------------------ */
/* VL: floats per vector, set by the build for the machine's ISA (rmvsnet/native/__init__.py): 16 where
   there are 32 512-bit registers (AVX-512), 8 for 16 256-bit ones (AVX2), 4 for 128-bit (SSE2, NEON). The
   register blocking below follows: the accumulators of each inner loop must fit the 16 or 32 registers
   (a 16-float vector on AVX2 is two registers, and the blocking written for AVX-512 spills there). */
#ifndef VL
#define VL 16
#endif
#if VL != 4 && VL != 8 && VL != 16
#error "VL must be 4, 8 or 16"
#endif
#if VL == 16
/* planar convs: vectors of pixels per step for CO outputs (NV * CO accumulators, of 32 registers) */
#define NV_OF(CO) ((CO) <= 2 ? 4 : 2)
/* Winograd GEMM: tiles per block with 2 output vectors (RB2 * 2 accumulators) and with 1 (RB1) */
#define WINO_RB2 8
#define WINO_RB1 16
#define WINO4_TILES 32
/* the planar cells' gates (2K outputs) in one conv */
#define PLANAR_SPLIT_GATES 0
#else
/* 16 registers: at most 12 accumulators, leaving room for the loaded inputs and the broadcast weight */
#ifndef NV_OF
#define NV_OF(CO) ((CO) <= 2 ? 4 : (CO) <= 6 ? 2 : 1)
#endif
#define WINO_RB2 6
#define WINO_RB1 12
#define WINO4_TILES 36
/* the planar cells' gates as two convs of K outputs (r's, u's): 2K = 8 outputs would need 16 accumulators
   for 2 vectors of pixels, or reload each tap's pixels for every 8 weights with 1 */
#ifndef PLANAR_SPLIT_GATES
#define PLANAR_SPLIT_GATES 1
#endif
#endif
/* the float64 instantiations exist for the tests' exactness checks: built at -O1, they cost a third of
   the compile time they would at -O3 */
#define OPT_f32
#define OPT_f64 __attribute__((optimize("O1")))
typedef float v_f32 __attribute__((vector_size(VL * sizeof(float))));
typedef float u_f32 __attribute__((vector_size(VL * sizeof(float)), aligned(sizeof(float))));
typedef double v_f64 __attribute__((vector_size(VL * sizeof(double))));
typedef double u_f64 __attribute__((vector_size(VL * sizeof(double)), aligned(sizeof(double))));
typedef int32_t v_i32 __attribute__((vector_size(VL * sizeof(int32_t))));

/* exp_f32, sigmoid_f32 and tanh_f32 on whole vectors (the same operations, so the same values: rintf is
   the add-and-subtract of 1.5 * 2^23, exact for |n| < 2^22 in the default rounding mode): written with the
   vector types, they vectorise whatever the compiler makes of the scalar loops. The float64 ones apply
   the scalar functions per lane (float64 runs only in the tests). */
static inline v_f32 vsel_f32(v_i32 m, v_f32 a, v_f32 b) { return (v_f32)((m & (v_i32)a) | (~m & (v_i32)b)); }
static inline v_f32 vexp_f32(v_f32 x)
{
    const v_f32 lo = (v_f32){0} - 87.0f, hi = (v_f32){0} + 88.0f, magic = (v_f32){0} + 12582912.0f;
    x = vsel_f32(x < lo, lo, x);
    x = vsel_f32(x > hi, hi, x);
    const v_f32 n = (x * 1.44269504088896341f + magic) - magic;
    v_f32 r = n * -0.693359375f + x;
    r = n * 2.12194440e-4f + r;
    v_f32 p = (v_f32){0} + 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const v_i32 bits = (__builtin_convertvector(n, v_i32) + 127) << 23;
    return p * (v_f32)bits;
}
static inline v_f32 vsigmoid_f32(v_f32 x) { return 1.0f / (1.0f + vexp_f32(-x)); }
static inline v_f32 vtanh_f32(v_f32 x) { return 1.0f - 2.0f / (1.0f + vexp_f32(2.0f * x)); }
static inline v_f32 vrelu_f32(v_f32 x) { return vsel_f32(x > 0, x, (v_f32){0}); }
static inline v_f64 vsigmoid_f64(v_f64 x) { for (int l = 0; l < VL; ++l) x[l] = sigmoid_f64(x[l]); return x; }
static inline v_f64 vtanh_f64(v_f64 x) { for (int l = 0; l < VL; ++l) x[l] = tanh_f64(x[l]); return x; }
static inline v_f64 vrelu_f64(v_f64 x) { for (int l = 0; l < VL; ++l) x[l] = x[l] > 0 ? x[l] : 0; return x; }

#define CEIL(a, b) (((a) + (b) - 1) / (b) * (b))


/* acc[n][co], output pixels off + n*VL + [0, VL) (off = y*rs + x0): bias + 3x3 cross-correlation of CI
   input planes in[ci], weights Wt laid out (ci, ky, kx, ldw) of which the first CO outputs are computed
   (ldw = CO, or Wt offset into a wider layout: one half of the gates) */
#define DEFINE_CONV3(SFX, T, CO)                                                                       \
    OPT_##SFX static inline void conv3_##SFX##_##CO(const T *const *in, int64_t CI, int64_t off, int64_t rs,    \
                                          const T *Wt, int64_t ldw, const T *bias,                     \
                                          v_##SFX acc[NV_OF(CO)][CO])                                  \
    {                                                                                                  \
        enum { NV = NV_OF(CO) };                                                                       \
        for (int n = 0; n < NV; ++n)                                                                   \
            for (int co = 0; co < CO; ++co) acc[n][co] = (v_##SFX){0} + bias[co];                      \
        for (int64_t ci = 0; ci < CI; ++ci) {                                                          \
            const T *p = in[ci] + off, *wc = Wt + ci * 9 * ldw;                                        \
            _Pragma("GCC unroll 3")                                                                    \
            for (int dy = 0; dy < 3; ++dy) {                                                           \
                _Pragma("GCC unroll 3")                                                                \
                for (int dx = 0; dx < 3; ++dx) {                                                       \
                    const T *q = p + (dy - 1) * rs + (dx - 1);                                         \
                    v_##SFX x[NV];                                                                     \
                    _Pragma("GCC unroll 4")                                                            \
                    for (int n = 0; n < NV; ++n) x[n] = *(const u_##SFX *)(q + n * VL);                \
                    _Pragma("GCC unroll 8")                                                            \
                    for (int co = 0; co < CO; ++co) {                                                  \
                        const T wv = wc[(dy * 3 + dx) * ldw + co];                                     \
                        _Pragma("GCC unroll 4")                                                        \
                        for (int n = 0; n < NV; ++n) acc[n][co] += wv * x[n];                          \
                    }                                                                                  \
                }                                                                                      \
            }                                                                                          \
        }                                                                                              \
    }

#define DEFINE_CONV3_ALL(SFX, T)                                                                       \
    DEFINE_CONV3(SFX, T, 1) DEFINE_CONV3(SFX, T, 2) DEFINE_CONV3(SFX, T, 3) DEFINE_CONV3(SFX, T, 4)    \
    DEFINE_CONV3(SFX, T, 6) DEFINE_CONV3(SFX, T, 8)
DEFINE_CONV3_ALL(f32, float)
DEFINE_CONV3_ALL(f64, double)

/* one cell (hidden width KK, a compile-time constant) on one plane:
   gates: r, u = sigmoid(conv([x, h])); rh = r * h; then h <- u * h + (1 - u) * tanh(conv([x, rh])) */
#define PLANAR_CELL_BODY(SFX, T, KK)                                                                   \
    {                                                                                                  \
        enum { NG = (PLANAR_SPLIT_GATES ? NV_OF(KK) : NV_OF(2 * KK)) * VL, NC = NV_OF(KK) * VL };       \
        const int64_t CI = X + KK, wg = CEIL(w, NG), wc = CEIL(w, NC);                                 \
        _Pragma("omp parallel num_threads(nthreads)")                                                  \
        {                                                                                              \
            const T *in[CI];                                                                           \
            for (int64_t i = 0; i < X; ++i) in[i] = x + i * ps;                                        \
            for (int64_t k = 0; k < KK; ++k) in[X + k] = h + k * ps;                                   \
            _Pragma("omp for schedule(static)")                                                        \
            for (int64_t y = 0; y < hgt; ++y) {                                                        \
                for (int64_t x0 = 0; x0 < wg; x0 += NG) {                                              \
                    if (PLANAR_SPLIT_GATES) { /* r's and u's convs apart: KK outputs each */           \
                        v_##SFX acc[NV_OF(KK)][KK];                                                    \
                        conv3_##SFX##_##KK(in, CI, y * rs + x0, rs, Wg, 2 * KK, bg, acc);              \
                        for (int k = 0; k < KK; ++k)                                                   \
                            for (int n = 0; n < NV_OF(KK); ++n) {                                      \
                                const int64_t o = k * ps + y * rs + x0 + n * VL;                       \
                                *(u_##SFX *)(rh + o) = vsigmoid_##SFX(acc[n][k]) * *(const u_##SFX *)(h + o); \
                            }                                                                          \
                        conv3_##SFX##_##KK(in, CI, y * rs + x0, rs, Wg + KK, 2 * KK, bg + KK, acc);    \
                        for (int k = 0; k < KK; ++k)                                                   \
                            for (int n = 0; n < NV_OF(KK); ++n)                                        \
                                *(u_##SFX *)(u + k * ps + y * rs + x0 + n * VL) = vsigmoid_##SFX(acc[n][k]); \
                    } else {                                                                           \
                        v_##SFX acc[NV_OF(2 * KK)][2 * KK];                                            \
                        conv3_##SFX##_##KK##x2(in, CI, y * rs + x0, rs, Wg, 2 * KK, bg, acc);          \
                        for (int k = 0; k < KK; ++k)                                                   \
                            for (int n = 0; n < NV_OF(2 * KK); ++n) {                                  \
                                const int64_t o = k * ps + y * rs + x0 + n * VL;                       \
                                *(u_##SFX *)(rh + o) = vsigmoid_##SFX(acc[n][k]) * *(const u_##SFX *)(h + o); \
                                *(u_##SFX *)(u + o) = vsigmoid_##SFX(acc[n][KK + k]);                  \
                            }                                                                          \
                    }                                                                                  \
                }                                                                                      \
                for (int k = 0; k < KK; ++k)                                                           \
                    for (int64_t i = w; i < wg; ++i) rh[k * ps + y * rs + i] = 0;                      \
            }                                                                                          \
            for (int64_t k = 0; k < KK; ++k) in[X + k] = rh + k * ps;                                  \
            _Pragma("omp for schedule(static)")                                                        \
            for (int64_t y = 0; y < hgt; ++y) {                                                        \
                for (int64_t x0 = 0; x0 < wc; x0 += NC) {                                              \
                    v_##SFX acc[NV_OF(KK)][KK];                                                        \
                    conv3_##SFX##_##KK(in, CI, y * rs + x0, rs, Wc, KK, bc, acc);                      \
                    for (int k = 0; k < KK; ++k)                                                       \
                        for (int n = 0; n < NV_OF(KK); ++n) {                                          \
                            const int64_t o = k * ps + y * rs + x0 + n * VL;                           \
                            const v_##SFX uu = *(const u_##SFX *)(u + o);                              \
                            u_##SFX *hp = (u_##SFX *)(h + o);                                          \
                            *hp = uu * *hp + (1 - uu) * vtanh_##SFX(acc[n][k]);                        \
                        }                                                                              \
                }                                                                                      \
                for (int k = 0; k < KK; ++k)                                                           \
                    for (int64_t i = w; i < wc; ++i) h[k * ps + y * rs + i] = 0;                       \
            }                                                                                          \
        }                                                                                              \
    }

/* the gates' convolution has 2K outputs: name its instantiation by K */
#define conv3_f32_1x2 conv3_f32_2
#define conv3_f32_2x2 conv3_f32_4
#define conv3_f32_3x2 conv3_f32_6
#define conv3_f32_4x2 conv3_f32_8
#define conv3_f64_1x2 conv3_f64_2
#define conv3_f64_2x2 conv3_f64_4
#define conv3_f64_3x2 conv3_f64_6
#define conv3_f64_4x2 conv3_f64_8

/* x: X input planes; h, rh, u: K planes each (h updated in place); Wg (X+K, 3, 3, 2K), bg (2K),
   Wc (X+K, 3, 3, K), bc (K); all maps share ps and rs. Returns 1 for an unsupported K. */
#define DEFINE_PLANAR_CELL(SFX, T)                                                                     \
    OPT_##SFX int rmvsnet_planar_cell_##SFX(const T *x, int64_t X, T *h, T *rh, T *u, int64_t K, const T *Wg,   \
                                  const T *bg, const T *Wc, const T *bc, int64_t hgt, int64_t w,       \
                                  int64_t ps, int64_t rs, int nthreads)                                \
    {                                                                                                  \
        switch (K) {                                                                                   \
        case 1: PLANAR_CELL_BODY(SFX, T, 1) return 0;                                                  \
        case 2: PLANAR_CELL_BODY(SFX, T, 2) return 0;                                                  \
        case 3: PLANAR_CELL_BODY(SFX, T, 3) return 0;                                                  \
        case 4: PLANAR_CELL_BODY(SFX, T, 4) return 0;                                                  \
        default: return 1;                                                                             \
        }                                                                                              \
    }

DEFINE_PLANAR_CELL(f32, float)
DEFINE_PLANAR_CELL(f64, double)

/* out (hgt, w), row stride ors = bias + 3x3 conv of K planar planes (weights (K, 3, 3), one output) */
#define DEFINE_PLANAR_SCORE(SFX, T)                                                                    \
    OPT_##SFX void rmvsnet_planar_score_##SFX(const T *x, int64_t K, const T *Wt, const T *b, T *out,  \
                                    int64_t ors, int64_t hgt, int64_t w, int64_t ps, int64_t rs,       \
                                    int nthreads)                                                      \
    {                                                                                                  \
        enum { NS = NV_OF(1) * VL };                                                                   \
        _Pragma("omp parallel num_threads(nthreads)")                                                  \
        {                                                                                              \
            const T *in[K];                                                                            \
            for (int64_t i = 0; i < K; ++i) in[i] = x + i * ps;                                        \
            _Pragma("omp for schedule(static)")                                                        \
            for (int64_t y = 0; y < hgt; ++y)                                                          \
                for (int64_t x0 = 0; x0 < w; x0 += NS) {                                               \
                    v_##SFX acc[NV_OF(1)][1];                                                          \
                    conv3_##SFX##_1(in, K, y * rs + x0, rs, Wt, 1, b, acc);                            \
                    T a[NS] __attribute__((aligned(64)));                                              \
                    for (int n = 0; n < NV_OF(1); ++n) *(v_##SFX *)(a + n * VL) = acc[n][0];           \
                    const int64_t m = w - x0 < NS ? w - x0 : NS;                                       \
                    memcpy(out + y * ors + x0, a, sizeof(T) * (size_t)m);                              \
                }                                                                                      \
        }                                                                                              \
    }

DEFINE_PLANAR_SCORE(f32, float)
DEFINE_PLANAR_SCORE(f64, double)

/* d[c * ds + i] = s[i * ss + c] for a VL x VL block, in registers: log2(VL) butterfly stages, each swapping
   one bit of the row index with the same bit of the column index */
static inline void transpose_block_f32(const float *s, int64_t ss, float *d, int64_t ds)
{
    v_f32 r[VL];
    _Pragma("GCC unroll 16")
    for (int i = 0; i < VL; ++i) r[i] = *(const u_f32 *)(s + ss * i);
    _Pragma("GCC unroll 4")
    for (int b = VL / 2; b >= 1; b >>= 1) {
        v_i32 lo, hi;
        for (int l = 0; l < VL; ++l) {
            lo[l] = (l & b) ? VL + l - b : l;
            hi[l] = (l & b) ? VL + l : l + b;
        }
        _Pragma("GCC unroll 16")
        for (int i = 0; i < VL; ++i)
            if (!(i & b)) {
                const v_f32 x = r[i], y = r[i + b];
                r[i] = __builtin_shuffle(x, y, lo);
                r[i + b] = __builtin_shuffle(x, y, hi);
            }
    }
    _Pragma("GCC unroll 16")
    for (int i = 0; i < VL; ++i) *(u_f32 *)(d + i * ds) = r[i];
}

/* dst planes (C of them, ps, rs; pixel (0, 0) of plane 0) <- src (hgt, w, C) channels-last, row stride
   srs and pixel stride spx */
#define DEFINE_TO_PLANAR(SFX, T)                                                                       \
    void rmvsnet_to_planar_##SFX(const T *src, int64_t srs, int64_t spx, int64_t C, int64_t hgt,       \
                                 int64_t w, T *dst, int64_t ps, int64_t rs, int nthreads)              \
    {                                                                                                  \
        _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                             \
        for (int64_t y = 0; y < hgt; ++y) {                                                            \
            int64_t x0 = 0;                                                                            \
            if (C % VL == 0 && C <= 4 * VL && sizeof(T) == sizeof(float)) /* the paper's 16 */         \
                for (; x0 + VL <= w; x0 += VL)                                                         \
                    for (int64_t cg = 0; cg < C; cg += VL)                                             \
                        transpose_block_f32((const float *)(src + y * srs + x0 * spx + cg), spx,       \
                                            (float *)(dst + cg * ps + y * rs + x0), ps);               \
            for (int64_t c = 0; c < C; ++c) {                                                          \
                const T *s = src + y * srs + c;                                                        \
                T *d = dst + c * ps + y * rs;                                                          \
                for (int64_t i = x0; i < w; ++i) d[i] = s[i * spx];                                    \
            }                                                                                          \
        }                                                                                              \
    }

DEFINE_TO_PLANAR(f32, float)
DEFINE_TO_PLANAR(f64, double)


/* ------------------------------------------------------------------------------------------------
 * 3x3 convolution (zero padding 1, stride 1) of channels-last maps by Winograd's F(4x4, 3x3): each 4x4
 * output tile is A^T [ (G g G^T) . (B^T d B) ] A over its 6x6 input patch d, so the multiplies are 36
 * per tile and channel pair instead of 144 (4x fewer; the transforms' coefficients, up to 8, cost a few
 * ulps of rounding). The transforms are additions along channel vectors (channels-last keeps them
 * contiguous); the 36 products are GEMMs over the channels. The work goes by up to WINO4_TILES tiles of
 * a strip of four output rows: they are transformed into V (36, tiles, Cin), each GEMM runs over them
 * with its filters in L1, and M (36, tiles, Cout) is transformed back through an epilogue (below); V
 * and M stay in L2.
 *
 * The input is the channel concatenation of two maps: x (hgt, w, C1), pixel stride sxp, row stride sxr,
 * and x2 (C2 channels, strides sxp2, sxr2; NULL when C2 = 0). U: (36, C1 + C2, Cout) = G g G^T per tap
 * pair (computed by the caller). bias: (Cout) or NULL. y: (hgt, w, Cout), pixel stride syp, row stride
 * syr (mode 0 and 3). C1, C2 and Cout are multiples of VL.
 *
 * B^T = [4 0 -5 0 1 0; 0 -4 -4 1 1 0; 0 4 -4 -1 1 0; 0 -2 -1 2 1 0; 0 2 -1 -2 1 0; 0 4 0 -5 0 1]
 * A^T = [1 1 1 1 1 0; 0 1 -1 2 -2 0; 0 1 1 4 4 0; 0 1 -1 8 -8 1]
 * ------------------------------------------------------------------------------------------------ */
/* M rows [t0, t0 + RB) += V rows @ Ux, for NOV output vectors at ov (RB * NOV accumulators) */
#define WINO_GEMM_BLOCK(SFX, T, RB, NOV)                                                               \
    {                                                                                                  \
        v_##SFX acc[RB][NOV];                                                                          \
        _Pragma("GCC unroll 16")                                                                       \
        for (int r = 0; r < RB; ++r)                                                                   \
            for (int o = 0; o < NOV; ++o) acc[r][o] = zero;                                            \
        const T *vr = Vx + t0 * Cin;                                                                   \
        for (int64_t c = 0; c < Cin; ++c) {                                                            \
            v_##SFX u[NOV];                                                                            \
            for (int o = 0; o < NOV; ++o) u[o] = *(const v_##SFX *)(Ux + c * Cout + (ov + o) * VL);    \
            _Pragma("GCC unroll 16")                                                                   \
            for (int r = 0; r < RB; ++r) {                                                             \
                const T b = vr[r * Cin + c];                                                           \
                for (int o = 0; o < NOV; ++o) acc[r][o] += b * u[o];                                   \
            }                                                                                          \
        }                                                                                              \
        _Pragma("GCC unroll 16")                                                                       \
        for (int r = 0; r < RB; ++r)                                                                   \
            for (int o = 0; o < NOV; ++o) *(v_##SFX *)(Mx + (t0 + r) * Cout + (ov + o) * VL) = acc[r][o]; \
    }

/* What the output transform does with each output vector (16 channels ov*VL.. of pixel p = yy*w + xx):
   mode 0: y = conv + bias; mode 3: y = relu(conv + bias).
   mode 1, the ConvGRU gates (Cout = 2K): r = sigmoid(.) for ov < K/VL, o1 = r * h; u = sigmoid(.) for the
           rest.
   mode 2, the ConvGRU blend (Cout = K): h <- u * h + (1 - u) * tanh(.), copied into o1 and o2 if set.
   Maps: pixel strides s*, rows contiguous (w pixels); none of those written may be the conv's input. */
typedef struct {
    int64_t mode, K;
    void *h;
    int64_t sh;
    void *u;
    int64_t su;
    void *o1;
    int64_t so1;
    void *o2;
    int64_t so2;
} wino_epilogue;

#define WINO_STORE(SFX, T, YY, XX, VAL)                                                                \
    {                                                                                                  \
        const int64_t p_ = (YY) * w + (XX);                                                            \
        const v_##SFX val_ = (VAL);                                                                    \
        if (mode == 0) {                                                                               \
            *(u_##SFX *)(y + (YY) * syr + (XX) * syp + ov * VL) = val_;                                \
        } else if (mode == 3) {                                                                        \
            *(u_##SFX *)(y + (YY) * syr + (XX) * syp + ov * VL) = vrelu_##SFX(val_);                   \
        } else if (mode == 1 && ov < KV) {                                                             \
            const v_##SFX hv = *(const u_##SFX *)(eh + p_ * esh + ov * VL);                            \
            *(u_##SFX *)(eo1 + p_ * eso1 + ov * VL) = vsigmoid_##SFX(val_) * hv;                       \
        } else if (mode == 1) {                                                                        \
            *(u_##SFX *)(eu + p_ * esu + (ov - KV) * VL) = vsigmoid_##SFX(val_);                       \
        } else {                                                                                       \
            const v_##SFX uv = *(const u_##SFX *)(eu + p_ * esu + ov * VL);                            \
            u_##SFX *hp = (u_##SFX *)(eh + p_ * esh + ov * VL);                                        \
            const v_##SFX hn = uv * *hp + (1 - uv) * vtanh_##SFX(val_);                                \
            *hp = hn;                                                                                  \
            if (eo1) *(u_##SFX *)(eo1 + p_ * eso1 + ov * VL) = hn;                                     \
            if (eo2) *(u_##SFX *)(eo2 + p_ * eso2 + ov * VL) = hn;                                     \
        }                                                                                              \
    }

/* E[0..5] = B^T D for six vectors D[0..5] */
#define WINO4_BT(T, E, D)                                                                              \
    {                                                                                                  \
        E[0] = (T)4 * D[0] - (T)5 * D[2] + D[4];                                                       \
        E[1] = D[3] + D[4] - (T)4 * (D[1] + D[2]);                                                     \
        E[2] = D[4] - D[3] + (T)4 * (D[1] - D[2]);                                                     \
        E[3] = D[4] - D[2] + (T)2 * (D[3] - D[1]);                                                     \
        E[4] = D[4] - D[2] + (T)2 * (D[1] - D[3]);                                                     \
        E[5] = (T)4 * D[1] - (T)5 * D[3] + D[5];                                                       \
    }

/* E[0..3] = A^T M for six vectors M[0..5] */
#define WINO4_AT(SFX, T, E, M)                                                                         \
    {                                                                                                  \
        const v_##SFX s12 = M[1] + M[2], d12 = M[1] - M[2], s34 = M[3] + M[4], d34 = M[3] - M[4];      \
        E[0] = M[0] + s12 + s34;                                                                       \
        E[1] = d12 + (T)2 * d34;                                                                       \
        E[2] = s12 + (T)4 * s34;                                                                       \
        E[3] = d12 + (T)8 * d34 + M[5];                                                                \
    }

/* E[0..5] = B^T d down input column xx of the strip: rows rw[] (NULL outside the map: zeros), pixel
   stride px, the channel vector at cofs */
#define WINO4_COLUMN(SFX, T, XX, E)                                                                    \
    {                                                                                                  \
        const int64_t xx = (XX);                                                                       \
        v_##SFX d[6];                                                                                  \
        for (int i = 0; i < 6; ++i)                                                                    \
            d[i] = (rw[i] && xx >= 0 && xx < w) ? *(const u_##SFX *)(rw[i] + xx * px + cofs) : zero;   \
        WINO4_BT(T, E, d)                                                                              \
    }

#define DEFINE_WINOGRAD(SFX, T)                                                                        \
    OPT_##SFX void rmvsnet_winograd_conv3_##SFX(const T *x, int64_t sxp, int64_t sxr, int64_t C1, const T *x2,   \
                                      int64_t sxp2, int64_t sxr2, int64_t C2, int64_t hgt, int64_t w,  \
                                      const T *U, const T *bias, T *y, int64_t syp, int64_t syr,       \
                                      int64_t Cout, const wino_epilogue *ep, int nthreads)             \
    {                                                                                                  \
        const int64_t Cin = C1 + C2, NI1 = C1 / VL;                                                    \
        const int64_t mode = ep ? ep->mode : 0, KV = ep ? ep->K / VL : 0;                              \
        /* the epilogue's maps, read once (T *: loaded and stored as vectors of VL) */                 \
        T *const eh = ep ? (T *)ep->h : NULL, *const eu = ep ? (T *)ep->u : NULL;                       \
        T *const eo1 = ep ? (T *)ep->o1 : NULL, *const eo2 = ep ? (T *)ep->o2 : NULL;                   \
        const int64_t esh = ep ? ep->sh : 0, esu = ep ? ep->su : 0, eso1 = ep ? ep->so1 : 0;            \
        const int64_t eso2 = ep ? ep->so2 : 0;                                                         \
        const int64_t nt = (w + 3) / 4, strips = (hgt + 3) / 4, chunks = (nt + WINO4_TILES - 1) / WINO4_TILES; \
        const int64_t NI = Cin / VL, NO = Cout / VL;                                                   \
        const int64_t sv = WINO4_TILES * Cin + (WINO4_TILES * Cin * (int64_t)sizeof(T) / 64 % 2 ? 0 : 64 / sizeof(T)); \
        const int64_t sm = WINO4_TILES * Cout + (WINO4_TILES * Cout * (int64_t)sizeof(T) / 64 % 2 ? 0 : 64 / sizeof(T)); \
        _Pragma("omp parallel num_threads(nthreads)")                                                  \
        {                                                                                              \
            T *V = aligned_alloc(64, sizeof(T) * 36 * (size_t)sv);                                     \
            T *M = aligned_alloc(64, sizeof(T) * 36 * (size_t)sm);                                     \
            const v_##SFX zero = {0};                                                                  \
            memset(V, 0, sizeof(T) * 36 * (size_t)sv);                                                 \
            _Pragma("omp for schedule(static)")                                                        \
            for (int64_t job = 0; job < strips * chunks; ++job) {                                      \
                const int64_t s = job / chunks, tc = job % chunks * WINO4_TILES;                       \
                const int64_t ntc = nt - tc < WINO4_TILES ? nt - tc : WINO4_TILES, ntp = CEIL(ntc, WINO_RB1);\
                const int64_t y0 = 4 * s - 1;                                                          \
                const T *rows[6], *rows2[6];                                                           \
                for (int i = 0; i < 6; ++i) {                                                          \
                    const int in = y0 + i >= 0 && y0 + i < hgt;                                        \
                    rows[i] = in ? x + (y0 + i) * sxr : NULL;                                          \
                    rows2[i] = in && x2 ? x2 + (y0 + i) * sxr2 : NULL;                                 \
                }                                                                                      \
                /* input transform: columns 4t-1 .. 4t+4 of tile t; the last two carry to tile t + 1 */ \
                for (int64_t cv = 0; cv < NI; ++cv) {                                                  \
                    const T *const *rw = cv < NI1 ? rows : rows2;                                      \
                    const int64_t px = cv < NI1 ? sxp : sxp2, cofs = (cv < NI1 ? cv : cv - NI1) * VL;  \
                    v_##SFX e[6][6]; /* [column of the patch][row of B^T d] */                         \
                    WINO4_COLUMN(SFX, T, 4 * tc - 1, e[4])                                             \
                    WINO4_COLUMN(SFX, T, 4 * tc, e[5])                                                 \
                    for (int64_t t = tc; t < tc + ntc; ++t) {                                          \
                        for (int i = 0; i < 6; ++i) { e[0][i] = e[4][i]; e[1][i] = e[5][i]; }          \
                        for (int j = 2; j < 6; ++j) WINO4_COLUMN(SFX, T, 4 * t - 1 + j, e[j])          \
                        T *o = V + (t - tc) * Cin + cv * VL;                                           \
                        for (int k = 0; k < 6; ++k) {                                                  \
                            v_##SFX row[6], r[6];                                                      \
                            for (int j = 0; j < 6; ++j) row[j] = e[j][k];                              \
                            WINO4_BT(T, r, row)                                                        \
                            for (int l = 0; l < 6; ++l) *(v_##SFX *)(o + (6 * k + l) * sv) = r[l];     \
                        }                                                                              \
                    }                                                                                  \
                }                                                                                      \
                for (int xi = 0; xi < 36; ++xi) {                                                      \
                    const T *Vx = V + xi * sv, *Ux = U + xi * Cin * Cout;                              \
                    T *Mx = M + xi * sm;                                                               \
                    int64_t ov = 0;                                                                    \
                    for (; ov + 2 <= NO; ov += 2)                                                      \
                        for (int64_t t0 = 0; t0 < ntp; t0 += WINO_RB2) WINO_GEMM_BLOCK(SFX, T, WINO_RB2, 2)      \
                    for (; ov < NO; ++ov)                                                              \
                        for (int64_t t0 = 0; t0 < ntp; t0 += WINO_RB1) WINO_GEMM_BLOCK(SFX, T, WINO_RB1, 1)      \
                }                                                                                      \
                /* output transform: the 4x4 tile A^T m A (+ bias) */                                  \
                const int64_t yo = 4 * s;                                                              \
                for (int64_t t = tc; t < tc + ntc; ++t) {                                              \
                    const int64_t xo = 4 * t;                                                          \
                    for (int64_t ov = 0; ov < NO; ++ov) {                                              \
                        const T *mp = M + (t - tc) * Cout + ov * VL;                                   \
                        v_##SFX q[4][6]; /* [output row][column of m] */                               \
                        for (int l = 0; l < 6; ++l) {                                                  \
                            v_##SFX col[6], r[4];                                                      \
                            for (int k = 0; k < 6; ++k) col[k] = *(const v_##SFX *)(mp + (6 * k + l) * sm); \
                            WINO4_AT(SFX, T, r, col)                                                   \
                            for (int i = 0; i < 4; ++i) q[i][l] = r[i];                                \
                        }                                                                              \
                        const v_##SFX b = bias ? *(const u_##SFX *)(bias + ov * VL) : zero;            \
                        for (int i = 0; i < 4 && yo + i < hgt; ++i) {                                  \
                            v_##SFX r[4];                                                              \
                            WINO4_AT(SFX, T, r, q[i])                                                  \
                            for (int j = 0; j < 4 && xo + j < w; ++j) WINO_STORE(SFX, T, yo + i, xo + j, r[j] + b) \
                        }                                                                              \
                    }                                                                                  \
                }                                                                                      \
            }                                                                                          \
            free(V);                                                                                   \
            free(M);                                                                                   \
        }                                                                                              \
    }

DEFINE_WINOGRAD(f32, float)
DEFINE_WINOGRAD(f64, double)
