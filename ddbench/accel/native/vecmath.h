/* Vector helpers shared by unet.c (sampler) and train.c (training kernels).
 *
 * vf is one hardware vector register of DD_VL floats (GCC/Clang vector extension); every kernel is
 * written over it, and the matrix kernel's register blocking follows the register file (DD_NREG
 * registers). A wider vector type than the hardware's (the 64-byte vectors this code used to use
 * everywhere) has no machine mode on AVX2 / SSE / NEON: GCC keeps it in memory and every operation
 * loads and stores it. GroupNorm works on blocks of 16 channels (a group has at most 16), NB16 = 16 /
 * DD_VL registers each. The ISA is selected on the compiler's predefined macros:
 *   __AVX512F__              DD_VL 16, 32 registers, FMA      ("avx512")
 *   __AVX2__ and __FMA__     DD_VL  8, 16 registers, FMA      ("avx2-fma")
 *   __ARM_NEON (AArch64)     DD_VL  4, 32 registers, FMA      ("neon")
 *   otherwise                DD_VL  4, 16 registers, no FMA   ("generic": SSE2 on x86-64, any 128-bit SIMD)
 * Without FMA a multiply-add is a multiply into a register and an add (DD_FMA 0): one register more.
 * Mish uses a Cephes-style exp (rel. error ~1e-7): mish(x) = x*n/(n+2), n = e^x (e^x + 2),
 * which equals x*tanh(softplus(x)).
 */
#ifndef DD_VECMATH_H
#define DD_VECMATH_H
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#if defined(__AVX512F__) || (defined(__AVX2__) && defined(__FMA__))
#include <immintrin.h>
#elif defined(__ARM_NEON) && defined(__aarch64__)
#include <arm_neon.h>
#elif defined(__SSE2__)
#include <emmintrin.h>
#endif

/* The widest GroupNorm (channels) the sampler and the training kernels take: their per-channel
 * scratch is on the stack. Its one definition: ../build.py reads it from here (GN_MAX_CHANNELS). */
#define DD_GN_MAX_CHANNELS 1024

#if defined(__AVX512F__)
#define DD_ISA "avx512"
#define DD_VL 16
#define DD_NREG 32
#define DD_FMA 1
#elif defined(__AVX2__) && defined(__FMA__)
#define DD_ISA "avx2-fma"
#define DD_VL 8
#define DD_NREG 16
#define DD_FMA 1
#elif defined(__ARM_NEON) && defined(__aarch64__)
#define DD_ISA "neon"
#define DD_VL 4
#define DD_NREG 32
#define DD_FMA 1
#else
#define DD_ISA "generic"
#define DD_VL 4
#define DD_NREG 16
#define DD_FMA 0
#endif

#if DD_VL == 16                    /* AVX-512: the 16-float code as it was */
typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef int32_t i16 __attribute__((vector_size(64)));
#define LD(p) (*(const v16u *)(p))
#define ST(p, v) (*(v16u *)(p) = (v))
static inline v16 splat(float s) { return (v16){s, s, s, s, s, s, s, s, s, s, s, s, s, s, s, s}; }
typedef v16 vf;
typedef i16 vi;
#define LDV(p) LD(p)
#define STV(p, v) ST(p, v)
#define splatv(s) splat(s)
#else
typedef float vf __attribute__((vector_size(4 * DD_VL)));
typedef float vfu __attribute__((vector_size(4 * DD_VL), aligned(4)));
typedef int32_t vi __attribute__((vector_size(4 * DD_VL)));
#define LDV(p) (*(const vfu *)(p))
#define STV(p, v) (*(vfu *)(p) = (v))
#if DD_VL == 8                     /* an initialiser list: "(vf){0} + s" costs a scalar add (-0.0 + 0 = +0) */
static inline vf splatv(float s) { return (vf){s, s, s, s, s, s, s, s}; }
#else
static inline vf splatv(float s) { return (vf){s, s, s, s}; }
#endif
#endif
#define NB16 (16 / DD_VL)          /* registers per 16-channel block */

/* Keep v in a vector register from here on (an empty asm that takes and gives it in one). The
 * matrix kernel loads each weight vector once and multiplies it into MR rows; GCC's tuning for AMD
 * Zen (-march=native there is -mtune=znver*) instead folds the load into every FMA as a memory
 * operand, MR loads per weight vector: on Zen 3 that made the native build of the sampler slower
 * than the x86-64-v3 one (docs/speed-notes.md). */
#if defined(__x86_64__) || defined(__i386__)
#define DD_IN_REGISTER(v) __asm__("" : "+v"(v))
#elif defined(__aarch64__)
#define DD_IN_REGISTER(v) __asm__("" : "+w"(v))
#else
#define DD_IN_REGISTER(v) ((void)0)
#endif

static inline vf vsel(vi m, vf a, vf b) { return (vf)(((vi)a & m) | ((vi)b & ~m)); }
/* a < b ? a : b and a > b ? a : b, lane by lane (b where either is NaN): one instruction where the
 * ISA has it (x86 minps / maxps have exactly these semantics), else a compare and a select. */
#if defined(__AVX512F__)
static inline vf vmin(vf a, vf b) { return (vf)_mm512_min_ps((__m512)a, (__m512)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm512_max_ps((__m512)a, (__m512)b); }
#elif defined(__AVX2__) && defined(__FMA__)
static inline vf vmin(vf a, vf b) { return (vf)_mm256_min_ps((__m256)a, (__m256)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm256_max_ps((__m256)a, (__m256)b); }
#elif defined(__SSE2__) && DD_VL == 4
static inline vf vmin(vf a, vf b) { return (vf)_mm_min_ps((__m128)a, (__m128)b); }
static inline vf vmax(vf a, vf b) { return (vf)_mm_max_ps((__m128)a, (__m128)b); }
#else
static inline vf vmin(vf a, vf b) { return vsel(a < b, a, b); }
static inline vf vmax(vf a, vf b) { return vsel(a > b, a, b); }
#endif

/* e^x for x in [-87, 88]: 2^n * p(r), r = x - n ln2 (Cephes expf polynomial). */
static inline vf vexp(vf x) {
    x = vmax(vmin(x, splatv(88.0f)), splatv(-87.0f));
    vf n = (x * splatv(1.44269504088896341f) + splatv(12582912.0f)) - splatv(12582912.0f);
    vf r = x - n * splatv(0.693359375f);
    r = r - n * splatv(-2.12194440e-4f);
    vf p = splatv(1.9875691500e-4f);
    p = p * r + splatv(1.3981999507e-3f);
    p = p * r + splatv(8.3334519073e-3f);
    p = p * r + splatv(4.1665795894e-2f);
    p = p * r + splatv(1.6666665459e-1f);
    p = p * r + splatv(5.0000001201e-1f);
    p = p * (r * r) + r + splatv(1.0f);
    vi bits = (__builtin_convertvector(n, vi) + 127) << 23;
    return p * (vf)bits;
}

static inline vf vmish(vf x) {
    vf e = vexp(vmin(x, splatv(20.0f)));
    vf n = e * (e + splatv(2.0f));
    return x * n / (n + splatv(2.0f));
}

static inline float smish(float x) {
    float e = expf(fminf(x, 20.0f));
    float n = e * (e + 2.0f);
    return x * n / (n + 2.0f);
}

/* 1/d to ~1 ulp: the hardware estimate (14 bits on AVX-512, 12 on AVX2 / SSE, 8 on NEON) and Newton
 * steps (a division costs ~16 cycles per vector on AVX-512), else a division. */
static inline vf vrecip(vf d) {
#if defined(__AVX512F__)
    v16 r = (v16)_mm512_rcp14_ps((__m512)d);
    return r * (splat(2.0f) - d * r);
#elif defined(__AVX2__) && defined(__FMA__)
    vf r = (vf)_mm256_rcp_ps((__m256)d);
    return r * (splatv(2.0f) - d * r);
#elif defined(__ARM_NEON) && defined(__aarch64__)
    float32x4_t r = vrecpeq_f32((float32x4_t)d);
    r = vmulq_f32(r, vrecpsq_f32((float32x4_t)d, r));
    return (vf)vmulq_f32(r, vrecpsq_f32((float32x4_t)d, r));
#elif defined(__SSE2__) && DD_VL == 4
    vf r = (vf)_mm_rcp_ps((__m128)d);
    return r * (splatv(2.0f) - d * r);
#else
    return splatv(1.0f) / d;
#endif
}

static inline vf vmish_fast(vf x) {
    vf e = vexp(vmin(x, splatv(20.0f)));
    vf n = e * (e + splatv(2.0f));
    return x * n * vrecip(n + splatv(2.0f));
}

/* Totals of aligned groups of cg lanes (cg = 1, 2, 4, 8 or 16; at most DD_VL here), each lane
 * ending with its group's total: an xor butterfly inside the vector. The lanes of one group get the
 * same bits (float addition is commutative), so a GroupNorm's per-channel statistics stay identical
 * within a group. */
#if DD_VL == 16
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
#else
#if defined(__clang__)
#define LANE_XOR(v, k) __builtin_shufflevector(v, v, DD_XOR_LANES(k))
#else
#define LANE_XOR(v, k) __builtin_shuffle(v, (vi){DD_XOR_LANES(k)})
#endif
#if DD_VL == 8
#define DD_XOR_LANES(k) 0 ^ (k), 1 ^ (k), 2 ^ (k), 3 ^ (k), 4 ^ (k), 5 ^ (k), 6 ^ (k), 7 ^ (k)
#else
#define DD_XOR_LANES(k) 0 ^ (k), 1 ^ (k), 2 ^ (k), 3 ^ (k)
#endif

static inline vf seg_sum(vf v, int cg) {
    if (cg >= 2) v = v + LANE_XOR(v, 1);
    if (cg >= 4) v = v + LANE_XOR(v, 2);
#if DD_VL == 8
    if (cg >= 8) v = v + LANE_XOR(v, 4);
#endif
    return v;
}
#endif

/* seg_sum over a 16-channel block v[0 .. NB16-1]: inside each register, then across registers for
 * groups wider than one (pairwise, so that every lane of a group again gets the same bits). */
static inline void seg_sum16(vf *v, int cg) {
    for (int u = 0; u < NB16; u++) v[u] = seg_sum(v[u], cg);
    for (int h = 1; h < NB16 && 2 * h * DD_VL <= cg; h *= 2)
        for (int u = 0; u < NB16; u += 2 * h) {
            const vf s = v[u] + v[u + h];
            for (int i = 0; i < 2 * h; i++) v[u + i] = s;
        }
}

static inline vf vsqrt(vf x) {
#if defined(__AVX512F__)
    return (v16)_mm512_sqrt_ps((__m512)x);
#elif defined(__AVX2__) && defined(__FMA__)
    return (vf)_mm256_sqrt_ps((__m256)x);
#elif defined(__ARM_NEON) && defined(__aarch64__)
    return (vf)vsqrtq_f32((float32x4_t)x);
#elif defined(__SSE2__) && DD_VL == 4
    return (vf)_mm_sqrt_ps((__m128)x);
#else
    vf r;
    for (int l = 0; l < DD_VL; l++) r[l] = sqrtf(x[l]);
    return r;
#endif
}

/* 1/sqrt(x) for x > 0 to a few ulp: the hardware estimate (14 bits on AVX-512, 12 on AVX2 / SSE, 8
 * on NEON) and Newton steps (a 512-bit sqrt and a division cost ~16 cycles of throughput each
 * there), else the two operations. */
static inline vf vrsqrt(vf x) {
#if defined(__AVX512F__)
    v16 r = (v16)_mm512_rsqrt14_ps((__m512)x);
    return r * (splat(1.5f) - splat(0.5f) * x * r * r);
#elif defined(__AVX2__) && defined(__FMA__)
    vf r = (vf)_mm256_rsqrt_ps((__m256)x);
    return r * (splatv(1.5f) - splatv(0.5f) * x * r * r);
#elif defined(__ARM_NEON) && defined(__aarch64__)
    float32x4_t r = vrsqrteq_f32((float32x4_t)x);
    r = vmulq_f32(r, vrsqrtsq_f32(vmulq_f32((float32x4_t)x, r), r));
    return (vf)vmulq_f32(r, vrsqrtsq_f32(vmulq_f32((float32x4_t)x, r), r));
#elif defined(__SSE2__) && DD_VL == 4
    vf r = (vf)_mm_rsqrt_ps((__m128)x);
    return r * (splatv(1.5f) - splatv(0.5f) * x * r * r);
#else
    return splatv(1.0f) / vsqrt(x);
#endif
}

/* GroupNorm statistics of channels c0 .. c0+15 of one sample (NB16 registers each), rows x + t*rs
 * (t < T), groups of cg channels: mu and r = 1/sqrt(var + eps) per lane (two passes: mean, then
 * squared deviations; biased variance, as torch.nn.GroupNorm), and the affine map z = x*sc + sh with
 * gamma, beta. */
static inline void gn_block_stats(const float *x, size_t rs, int T, int c0, int cg, float eps, const float *gamma,
                                  const float *beta, vf *mu, vf *r, vf *sc, vf *sh) {
    const vf inv_n = splatv(1.0f / (float)(T * cg));
    vf s[NB16], q[NB16];
    for (int u = 0; u < NB16; u++) s[u] = q[u] = splatv(0.0f);
    for (int t = 0; t < T; t++)
        for (int u = 0; u < NB16; u++) s[u] = s[u] + LDV(x + (size_t)t * rs + c0 + DD_VL * u);
    seg_sum16(s, cg);
    for (int u = 0; u < NB16; u++) mu[u] = s[u] * inv_n;
    for (int t = 0; t < T; t++)
        for (int u = 0; u < NB16; u++) {
            vf d = LDV(x + (size_t)t * rs + c0 + DD_VL * u) - mu[u];
            q[u] = q[u] + d * d;
        }
    seg_sum16(q, cg);
    for (int u = 0; u < NB16; u++) {
        r[u] = vrsqrt(q[u] * inv_n + splatv(eps));
        sc[u] = r[u] * LDV(gamma + c0 + DD_VL * u);
        sh[u] = LDV(beta + c0 + DD_VL * u) - mu[u] * sc[u];
    }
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
