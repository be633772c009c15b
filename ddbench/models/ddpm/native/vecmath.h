/* Vector helpers shared by unet.c (sampler) and train.c (training kernels).
 *
 * Two vector types:
 *   v16 — 16 floats (GCC/Clang vector extension), the unit of the GroupNorm / Mish / elementwise code
 *         (16-channel blocks, group totals by an in-vector butterfly); the compiler lowers it to one
 *         AVX-512 register, two AVX2 registers or four SSE / NEON registers;
 *   vf  — one hardware register of DD_VL floats, the unit of the matrix kernel (unet.c), whose
 *         register blocking depends on the register file: DD_NREG registers of DD_VL floats.
 * Selected on the compiler's predefined macros for the ISA the file is compiled for:
 *   __AVX512F__              DD_VL 16, 32 registers   ("avx512")
 *   __AVX2__ and __FMA__     DD_VL  8, 16 registers   ("avx2-fma")
 *   __ARM_NEON (AArch64)     DD_VL  4, 32 registers   ("neon")
 *   otherwise                DD_VL  4, 16 registers   ("generic": SSE2 on x86-64, any 128-bit SIMD)
 * Mish uses a Cephes-style exp (rel. error ~1e-7): mish(x) = x*n/(n+2), n = e^x (e^x + 2),
 * which equals x*tanh(softplus(x)).
 */
#ifndef DD_VECMATH_H
#define DD_VECMATH_H
#include <math.h>
#include <stdint.h>
#if defined(__AVX512F__) || (defined(__AVX2__) && defined(__FMA__))
#include <immintrin.h>
#endif

typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef int32_t i16 __attribute__((vector_size(64)));

#if defined(__AVX512F__)
#define DD_ISA "avx512"
#define DD_VL 16
#define DD_NREG 32
#elif defined(__AVX2__) && defined(__FMA__)
#define DD_ISA "avx2-fma"
#define DD_VL 8
#define DD_NREG 16
#elif defined(__ARM_NEON) && defined(__aarch64__)
#define DD_ISA "neon"
#define DD_VL 4
#define DD_NREG 32
#else
#define DD_ISA "generic"
#define DD_VL 4
#define DD_NREG 16
#endif

#define LD(p) (*(const v16u *)(p))
#define ST(p, v) (*(v16u *)(p) = (v))

static inline v16 splat(float s) { return (v16){s, s, s, s, s, s, s, s, s, s, s, s, s, s, s, s}; }
#if DD_VL == 16
typedef v16 vf;                    /* the AVX-512 kernel is the 16-float one, unchanged */
#define LDV(p) LD(p)
#define STV(p, v) ST(p, v)
#define splatv(s) splat(s)
#else
typedef float vf __attribute__((vector_size(4 * DD_VL)));
typedef float vfu __attribute__((vector_size(4 * DD_VL), aligned(4)));
#define LDV(p) (*(const vfu *)(p))
#define STV(p, v) (*(vfu *)(p) = (v))
static inline vf splatv(float s) { return (vf){0.0f} + s; }
#endif

/* AVX2: a v16 as two 256-bit halves, for the estimate instructions below */
#if !defined(__AVX512F__) && defined(__AVX2__) && defined(__FMA__)
typedef union { v16 v; __m256 h[2]; } v16_halves;
#endif
static inline v16 vsel(i16 m, v16 a, v16 b) { return (v16)(((i16)a & m) | ((i16)b & ~m)); }
static inline v16 vmin(v16 a, v16 b) { return vsel(a < b, a, b); }
static inline v16 vmax(v16 a, v16 b) { return vsel(a > b, a, b); }

/* e^x for x in [-87, 88]: 2^n * p(r), r = x - n ln2 (Cephes expf polynomial). */
static inline v16 vexp(v16 x) {
    x = vmax(vmin(x, splat(88.0f)), splat(-87.0f));
    v16 n = (x * splat(1.44269504088896341f) + splat(12582912.0f)) - splat(12582912.0f);
    v16 r = x - n * splat(0.693359375f);
    r = r - n * splat(-2.12194440e-4f);
    v16 p = splat(1.9875691500e-4f);
    p = p * r + splat(1.3981999507e-3f);
    p = p * r + splat(8.3334519073e-3f);
    p = p * r + splat(4.1665795894e-2f);
    p = p * r + splat(1.6666665459e-1f);
    p = p * r + splat(5.0000001201e-1f);
    p = p * (r * r) + r + splat(1.0f);
    i16 bits = (__builtin_convertvector(n, i16) + 127) << 23;
    return p * (v16)bits;
}

static inline v16 vmish(v16 x) {
    v16 e = vexp(vmin(x, splat(20.0f)));
    v16 n = e * (e + splat(2.0f));
    return x * n / (n + splat(2.0f));
}

static inline float smish(float x) {
    float e = expf(fminf(x, 20.0f));
    float n = e * (e + 2.0f);
    return x * n / (n + 2.0f);
}

/* 1/d to ~1 ulp: the hardware estimate (14 bits on AVX-512, 12 on AVX2) and one Newton step
 * (a division costs ~16 cycles per vector on AVX-512, ~10 per half on AVX2), else a division. */
static inline v16 vrecip(v16 d) {
#if defined(__AVX512F__)
    v16 r = (v16)_mm512_rcp14_ps((__m512)d);
    return r * (splat(2.0f) - d * r);
#elif defined(__AVX2__) && defined(__FMA__)
    v16_halves u = {.v = d};       /* 12-bit estimate; one Newton step leaves ~2 ulp */
    u.h[0] = _mm256_rcp_ps(u.h[0]);
    u.h[1] = _mm256_rcp_ps(u.h[1]);
    return u.v * (splat(2.0f) - d * u.v);
#else
    return splat(1.0f) / d;
#endif
}

static inline v16 vmish_fast(v16 x) {
    v16 e = vexp(vmin(x, splat(20.0f)));
    v16 n = e * (e + splat(2.0f));
    return x * n * vrecip(n + splat(2.0f));
}

/* Totals of aligned groups of cg lanes (cg = 1, 2, 4, 8 or 16), each lane ending with its group's
 * total: an xor butterfly inside the vector. The lanes of one group get the same bits (float addition
 * is commutative), so a GroupNorm's per-channel statistics stay identical within a group. */
#if defined(__clang__)
#define XSHUF(v, a, b, c, d, e, f, g, h, i, j, k, l, m, n, o, q) \
    __builtin_shufflevector(v, v, a, b, c, d, e, f, g, h, i, j, k, l, m, n, o, q)
#else
#define XSHUF(v, a, b, c, d, e, f, g, h, i, j, k, l, m, n, o, q) \
    __builtin_shuffle(v, (i16){a, b, c, d, e, f, g, h, i, j, k, l, m, n, o, q})
#endif

static inline v16 seg_sum(v16 v, int cg) {
    if (cg >= 2) v = v + XSHUF(v, 1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14);
    if (cg >= 4) v = v + XSHUF(v, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    if (cg >= 8) v = v + XSHUF(v, 4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11);
    if (cg >= 16) v = v + XSHUF(v, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7);
    return v;
}

static inline v16 vsqrt(v16 x) {
#if defined(__AVX512F__)
    return (v16)_mm512_sqrt_ps((__m512)x);
#elif defined(__AVX2__) && defined(__FMA__)
    v16_halves u = {.v = x};
    u.h[0] = _mm256_sqrt_ps(u.h[0]);
    u.h[1] = _mm256_sqrt_ps(u.h[1]);
    return u.v;
#else
    v16 r;
    for (int l = 0; l < 16; l++) r[l] = sqrtf(x[l]);
    return r;
#endif
}

/* 1/sqrt(x) for x > 0 to a few ulp: the hardware estimate (14 bits on AVX-512, 12 on AVX2) and one
 * Newton step (a 512-bit sqrt and a division cost ~16 cycles of throughput each there), else the
 * two operations. */
static inline v16 vrsqrt(v16 x) {
#if defined(__AVX512F__)
    v16 r = (v16)_mm512_rsqrt14_ps((__m512)x);
    return r * (splat(1.5f) - splat(0.5f) * x * r * r);
#elif defined(__AVX2__) && defined(__FMA__)
    v16_halves u = {.v = x};       /* 12-bit estimate, one Newton step: a few ulp */
    u.h[0] = _mm256_rsqrt_ps(u.h[0]);
    u.h[1] = _mm256_rsqrt_ps(u.h[1]);
    return u.v * (splat(1.5f) - splat(0.5f) * x * u.v * u.v);
#else
    return splat(1.0f) / vsqrt(x);
#endif
}

/* GroupNorm statistics of channels c0 .. c0+15 of one sample, rows x + t*rs (t < T), groups of cg
 * channels: mu and r = 1/sqrt(var + eps) per lane (two passes: mean, then squared deviations; biased
 * variance, as torch.nn.GroupNorm), and the affine map z = x*sc + sh with gamma, beta. */
static inline void gn_block_stats(const float *x, size_t rs, int T, int c0, int cg, float eps, const float *gamma,
                                  const float *beta, v16 *mu_out, v16 *r_out, v16 *sc, v16 *sh) {
    const v16 inv_n = splat(1.0f / (float)(T * cg));
    v16 s = splat(0.0f), q = splat(0.0f);
    for (int t = 0; t < T; t++) s = s + LD(x + (size_t)t * rs + c0);
    const v16 mu = seg_sum(s, cg) * inv_n;
    for (int t = 0; t < T; t++) {
        v16 d = LD(x + (size_t)t * rs + c0) - mu;
        q = q + d * d;
    }
    const v16 r = vrsqrt(seg_sum(q, cg) * inv_n + splat(eps));
    *mu_out = mu;
    *r_out = r;
    *sc = r * LD(gamma + c0);
    *sh = LD(beta + c0) - mu * *sc;
}

/* log2(C/G) when the vector GroupNorm applies, else -1 */
static inline int gn_vec_lg(int C, int G) {
    const int cg = C / G;
    if (C % 16) return -1;
    for (int lg = 0; lg <= 4; lg++)
        if (cg == 1 << lg) return lg;
    return -1;
}

#endif
