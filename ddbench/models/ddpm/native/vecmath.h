/* Vector helpers shared by unet.c (sampler) and train.c (training kernels).
 *
 * GCC/Clang vector extensions of 16 floats, lowered to AVX-512, AVX2 or SSE by the compiler.
 * Mish uses a Cephes-style exp (rel. error ~1e-7): mish(x) = x*n/(n+2), n = e^x (e^x + 2),
 * which equals x*tanh(softplus(x)).
 */
#ifndef DD_VECMATH_H
#define DD_VECMATH_H
#include <math.h>
#include <stdint.h>

typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef int32_t i16 __attribute__((vector_size(64)));

#define LD(p) (*(const v16u *)(p))
#define ST(p, v) (*(v16u *)(p) = (v))

static inline v16 splat(float s) { return (v16){s, s, s, s, s, s, s, s, s, s, s, s, s, s, s, s}; }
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

#endif
