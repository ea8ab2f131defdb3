/* rmvsnet's CPU kernels for the streaming sweep (inference only, no gradients).
 *
 * Built on first use by rmvsnet/native/__init__.py with the machine's C compiler
 * (-O3 -march=native -fopenmp) and called through ctypes. Every kernel has a pure-torch twin that
 * the tests compare it with; see the Python wrappers for shapes and checks.
 *
 * Layouts are channels-last: a map of P pixels and K channels is P*K elements, pixel p's channel k at
 * p*K + k (rows of a window may be further apart: row_stride elements).
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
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
            const T *a = srcs[s] + y0 * rs[s] + x0 * C, *b = a + dx, *c_ = a + dy, *d = c_ + dx;        \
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
