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
        for (int64_t s = 0; s < S; ++s) {                                                              \
            const double *m = H + (s * P + j) * 9;                                                     \
            const double X = m[0] * x + m[1] * y + m[2];                                               \
            const double Y = m[3] * x + m[4] * y + m[5];                                               \
            const double Z = m[6] * x + m[7] * y + m[8];                                               \
            if (!(Z > eps)) continue;                                                                  \
            const double u = X / Z, v = Y / Z;                                                         \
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
 * ConvGRU element-wise steps around the two convolutions of a cell (hidden width K, input width X).
 * xh is the cell's (npix, X + K) concatenation buffer [x, h] that both convolutions read.
 *
 * gates: g (npix, 2K) holds the gates' pre-activations [r, u]; h (npix, K) the state.
 *        Writes r*h into xh's state slots and sigmoid(u) over g's u half.
 * blend: c (npix, K) the candidate's pre-activation, g's u half from gates.
 *        h <- u*h + (1-u)*tanh(c), also written into xh's state slots (the next plane's [x, h]) and,
 *        when xn is not NULL, into the next cell's input slots xn (npix, XN), channels 0..K-1.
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

/* one pixel range of each kernel, for a hidden width KK that is a compile-time constant (the paper's 16, 4
   and 1: the loops unroll and vectorise) or the runtime K */
#define GRU_GATES_BODY(SUFFIX, T, KK)                                                                  \
    for (int64_t p = p0; p < p1; ++p) {                                                                \
        T *gp = g + p * 2 * KK;                                                                        \
        const T *hp = h + p * KK;                                                                      \
        T *sp = xh + p * XK + X;                                                                       \
        _Pragma("omp simd")                                                                            \
        for (int64_t k = 0; k < KK; ++k) {                                                             \
            sp[k] = sigmoid_##SUFFIX(gp[k]) * hp[k];                                                   \
            gp[KK + k] = sigmoid_##SUFFIX(gp[KK + k]);                                                 \
        }                                                                                              \
    }

#define GRU_BLEND_BODY(SUFFIX, T, KK)                                                                  \
    for (int64_t p = p0; p < p1; ++p) {                                                                \
        const T *cp = c + p * KK, *up = g + p * 2 * KK + KK;                                           \
        T *hp = h + p * KK, *sp = xh + p * XK + X, *np_ = xn ? xn + p * XN : sp;                       \
        _Pragma("omp simd")                                                                            \
        for (int64_t k = 0; k < KK; ++k) {                                                             \
            const T u = up[k];                                                                         \
            const T hn = u * hp[k] + (1 - u) * tanh_##SUFFIX(cp[k]);                                   \
            hp[k] = hn;                                                                                \
            sp[k] = hn;                                                                                \
            np_[k] = hn;                                                                               \
        }                                                                                              \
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
    void rmvsnet_gru_gates_##SUFFIX(T *g, const T *h, T *xh, int64_t npix, int64_t K, int64_t X,       \
                                    int nthreads)                                                      \
    {                                                                                                  \
        const int64_t XK = X + K;                                                                      \
        GRU_DISPATCH(GRU_GATES_BODY, SUFFIX, T)                                                        \
    }                                                                                                  \
    void rmvsnet_gru_blend_##SUFFIX(const T *c, const T *g, T *h, T *xh, T *xn, int64_t npix,          \
                                    int64_t K, int64_t X, int64_t XN, int nthreads)                    \
    {                                                                                                  \
        const int64_t XK = X + K;                                                                      \
        GRU_DISPATCH(GRU_BLEND_BODY, SUFFIX, T)                                                        \
    }

DEFINE_GRU(f32, float)
DEFINE_GRU(f64, double)
