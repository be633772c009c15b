/* Training kernels of the temporal U-Net (see ../train_fast.py): the parts of a training step that
 * PyTorch runs as many small, slow operators, each done here in one pass.
 *
 * Layout: activations are time-major (B, T, C), the C channels of one (b, t) row contiguous.
 *
 *   GroupNorm + Mish, forward:   xhat = (x - mu_bg) * rstd_bg,  z = gamma_c * xhat + beta_c,
 *                                y = mish(z);  mu, rstd over the T rows and C/G channels of group g
 *                                (biased variance, rstd = 1/sqrt(var + eps), as torch.nn.GroupNorm).
 *   GroupNorm + Mish, backward:  dz = dy * mish'(z),  dbeta_c = sum dz,  dgamma_c = sum dz * xhat,
 *                                dxhat = gamma_c * dz,
 *                                dx = rstd * (dxhat - mean_g(dxhat) - xhat * mean_g(dxhat * xhat)).
 *       mish'(z) = t + z * sigmoid(z) * (1 - t^2),  t = tanh(softplus(z)) = n / (n + 2),
 *       n = e^z (e^z + 2),  1 - t^2 = 4 (n + 1) / (n + 2)^2  (no cancellation near t = 1).
 *   im2col:  cols[b*To + t, j*C + c] = x[b, s*t + j - p, c]  (0 outside 0..T-1), so that a
 *            Conv1d is cols @ W^T with W[o, j*C + c] = weight[o, c, j];
 *   col2im:  its adjoint, dx[b, i, c] = sum over (t, j) with s*t + j - p = i of dcols[b*To + t, j*C + c].
 *
 * Statistics: two passes (mean, then squared deviations), group totals in double.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "vecmath.h"
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define MAXC 4096

/* Threads for the batch loops below (OpenMP, when compiled with it; the runtime is the one PyTorch
 * loaded, so these threads are its threads). Every result is independent of the thread count:
 * per-sample work is split by sample, and sums over samples are reduced serially in sample order. */
static int g_threads = 1;
void dd_train_set_threads(int n) { g_threads = n < 1 ? 1 : n; }
#define PAR_FOR _Pragma("omp parallel for num_threads(g_threads) schedule(static) if(g_threads > 1)")

/* 1/d to ~1 ulp: the hardware estimate (14 bits) and one Newton step where AVX-512 has it
 * (a division costs ~16 cycles per vector there), else a division. */
static inline v16 vrecip(v16 d) {
#if defined(__AVX512F__)
    v16 r = (v16)_mm512_rcp14_ps((__m512)d);
    return r * (splat(2.0f) - d * r);
#else
    return splat(1.0f) / d;
#endif
}

static inline v16 vmish_fast(v16 x) {
    v16 e = vexp(vmin(x, splat(20.0f)));
    v16 n = e * (e + splat(2.0f));
    return x * n * vrecip(n + splat(2.0f));
}

static inline v16 vmish_grad(v16 z) {
    v16 e = vexp(vmin(z, splat(20.0f)));
    v16 n = e * (e + splat(2.0f));
    v16 rd = vrecip(n + splat(2.0f));
    v16 sig = e * vrecip(e + splat(1.0f));
    return n * rd + z * sig * (splat(4.0f) * (n + splat(1.0f)) * rd * rd);
}

static inline float smish_grad(float z) {
    float e = expf(fminf(z, 20.0f));
    float n = e * (e + 2.0f), d = n + 2.0f;
    return n / d + z * (e / (e + 1.0f)) * (4.0f * (n + 1.0f) / (d * d));
}

/* Per-channel scale/shift of one sample: scale_c = rstd_g gamma_c, shift_c = beta_c - mu_g scale_c.
 * Two passes (mean, then squared deviations), per-channel partial sums vectorised over C, group
 * totals in double. */
static void gn_stats(const float *x, int T, int C, int G, float eps, const float *gamma, const float *beta,
                     float *mean, float *rstd, float *scale, float *shift) {
    const int cg = C / G;
    const double n = (double)T * cg;
    float acc[MAXC], mu_c[MAXC];
    for (int c = 0; c < C; c++) acc[c] = 0.0f;
    for (int t = 0; t < T; t++) {
        const float *xr = x + (size_t)t * C;
        int c = 0;
        for (; c + 16 <= C; c += 16) ST(acc + c, LD(acc + c) + LD(xr + c));
        for (; c < C; c++) acc[c] += xr[c];
    }
    for (int g = 0; g < G; g++) {
        double s = 0.0;
        for (int c = g * cg; c < (g + 1) * cg; c++) s += acc[c];
        mean[g] = (float)(s / n);
        for (int c = g * cg; c < (g + 1) * cg; c++) { mu_c[c] = mean[g]; acc[c] = 0.0f; }
    }
    for (int t = 0; t < T; t++) {
        const float *xr = x + (size_t)t * C;
        int c = 0;
        for (; c + 16 <= C; c += 16) {
            v16 d = LD(xr + c) - LD(mu_c + c);
            ST(acc + c, LD(acc + c) + d * d);
        }
        for (; c < C; c++) {
            float d = xr[c] - mu_c[c];
            acc[c] += d * d;
        }
    }
    for (int g = 0; g < G; g++) {
        double q = 0.0;
        for (int c = g * cg; c < (g + 1) * cg; c++) q += acc[c];
        const float r = (float)(1.0 / sqrt(q / n + (double)eps));
        rstd[g] = r;
        for (int c = g * cg; c < (g + 1) * cg; c++) {
            scale[c] = r * gamma[c];
            shift[c] = beta[c] - mean[g] * scale[c];
        }
    }
}

/* y = mish(GroupNorm(x)) [+ term[b, c]] [+ res[b, t, c]]; term (B, C) and res (B, T, C) may be NULL.
 * mean, rstd (B, G) are saved for the backward pass. Returns 0, or -1 for a bad channel/group count. */
int dd_gn_mish_fwd(const float *x, int B, int T, int C, int G, const float *gamma, const float *beta, float eps,
                   const float *term, const float *res, float *y, float *mean, float *rstd) {
    if (C > MAXC || G < 1 || C % G) return -1;
    PAR_FOR
    for (int b = 0; b < B; b++) {
        float scale[MAXC], shift[MAXC];
        const float *xb = x + (size_t)b * T * C;
        float *yb = y + (size_t)b * T * C;
        gn_stats(xb, T, C, G, eps, gamma, beta, mean + (size_t)b * G, rstd + (size_t)b * G, scale, shift);
        float add[MAXC];
        for (int c = 0; c < C; c++) add[c] = term ? term[(size_t)b * C + c] : 0.0f;
        for (int t = 0; t < T; t++) {
            const float *xr = xb + (size_t)t * C;
            const float *rr = res ? res + ((size_t)b * T + t) * C : NULL;
            float *yr = yb + (size_t)t * C;
            int c = 0;
            for (; c + 16 <= C; c += 16) {
                v16 h = vmish_fast(LD(xr + c) * LD(scale + c) + LD(shift + c)) + LD(add + c);
                if (rr) h = h + LD(rr + c);
                ST(yr + c, h);
            }
            for (; c < C; c++) yr[c] = smish(xr[c] * scale[c] + shift[c]) + add[c] + (rr ? rr[c] : 0.0f);
        }
    }
    return 0;
}

/* Backward of dd_gn_mish_fwd: dx (B, T, C); dgamma, dbeta (C) are overwritten (summed over B, T);
 * dterm (B, C) = sum over t of dy when not NULL (the residual's gradient is dy itself). */
int dd_gn_mish_bwd(const float *x, const float *dy, int B, int T, int C, int G, const float *gamma,
                   const float *beta, const float *mean, const float *rstd, float *dx, float *dgamma,
                   float *dbeta, float *dterm) {
    if (C > MAXC || G < 1 || C % G) return -1;
    const int cg = C / G;
    float *part = malloc(sizeof(float) * 2 * (size_t)B * C);    /* per-sample dbeta, dgamma terms */
    if (!part) return -2;
    PAR_FOR
    for (int b = 0; b < B; b++) {
        float scale[MAXC], shift[MAXC], a1[MAXC], a2[MAXC], k1[MAXC], k2[MAXC];
        float *pdb = part + 2 * (size_t)b * C, *pdg = pdb + C;
        const float *xb = x + (size_t)b * T * C, *gb = dy + (size_t)b * T * C;
        float *dxb = dx + (size_t)b * T * C;
        const float *mu = mean + (size_t)b * G, *rs = rstd + (size_t)b * G;
        for (int g = 0; g < G; g++)
            for (int c = g * cg; c < (g + 1) * cg; c++) {
                scale[c] = rs[g] * gamma[c];
                shift[c] = beta[c] - mu[g] * scale[c];
                k1[c] = rs[g];                      /* xhat = x * k1 + k2 */
                k2[c] = -mu[g] * rs[g];
            }
        for (int c = 0; c < C; c++) { a1[c] = 0.0f; a2[c] = 0.0f; }
        if (dterm) {
            float *dt = dterm + (size_t)b * C;
            for (int c = 0; c < C; c++) dt[c] = 0.0f;
            for (int t = 0; t < T; t++) {
                const float *gr = gb + (size_t)t * C;
                int c = 0;
                for (; c + 16 <= C; c += 16) ST(dt + c, LD(dt + c) + LD(gr + c));
                for (; c < C; c++) dt[c] += gr[c];
            }
        }
        /* pass 1: dz, its per-channel sums (for dbeta, dgamma and the group means); dxhat -> dx */
        for (int t = 0; t < T; t++) {
            const float *xr = xb + (size_t)t * C, *gr = gb + (size_t)t * C;
            float *dr = dxb + (size_t)t * C;
            int c = 0;
            for (; c + 16 <= C; c += 16) {
                v16 xv = LD(xr + c);
                v16 dz = LD(gr + c) * vmish_grad(xv * LD(scale + c) + LD(shift + c));
                v16 xh = xv * LD(k1 + c) + LD(k2 + c);
                ST(a1 + c, LD(a1 + c) + dz);
                ST(a2 + c, LD(a2 + c) + dz * xh);
                ST(dr + c, dz);
            }
            for (; c < C; c++) {
                float dz = gr[c] * smish_grad(xr[c] * scale[c] + shift[c]);
                float xh = xr[c] * k1[c] + k2[c];
                a1[c] += dz;
                a2[c] += dz * xh;
                dr[c] = dz;
            }
        }
        /* group means of dxhat = gamma dz and of dxhat * xhat, as per-channel coefficients:
         * dx = rstd gamma dz - rstd m1 - xhat rstd m2  =  dz * scale + x * u + w  */
        for (int g = 0; g < G; g++) {
            double s1 = 0.0, s2 = 0.0;
            for (int c = g * cg; c < (g + 1) * cg; c++) {
                s1 += (double)gamma[c] * a1[c];
                s2 += (double)gamma[c] * a2[c];
                pdb[c] = a1[c];
                pdg[c] = a2[c];
            }
            const double n = (double)T * cg, m1 = s1 / n, m2 = s2 / n, r = rs[g];
            for (int c = g * cg; c < (g + 1) * cg; c++) {
                a1[c] = (float)(-r * m2 * r);                    /* u: coefficient of x */
                a2[c] = (float)(-r * m1 + r * m2 * r * mu[g]);   /* w: constant */
            }
        }
        for (int t = 0; t < T; t++) {
            const float *xr = xb + (size_t)t * C;
            float *dr = dxb + (size_t)t * C;
            int c = 0;
            for (; c + 16 <= C; c += 16)
                ST(dr + c, LD(dr + c) * LD(scale + c) + LD(xr + c) * LD(a1 + c) + LD(a2 + c));
            for (; c < C; c++) dr[c] = dr[c] * scale[c] + xr[c] * a1[c] + a2[c];
        }
    }
    for (int c = 0; c < C; c++) {                   /* serial, in sample order: thread-count independent */
        double dg = 0.0, db = 0.0;
        for (int b = 0; b < B; b++) {
            db += part[2 * (size_t)b * C + c];
            dg += part[2 * (size_t)b * C + C + c];
        }
        dgamma[c] = (float)dg;
        dbeta[c] = (float)db;
    }
    free(part);
    return 0;
}

/* cols (B*To, k*C) from x (B, T, C): kernel k, stride s, zero padding p, To output steps. */
void dd_im2col(const float *x, int B, int T, int C, int k, int s, int p, int To, float *cols) {
    const size_t row = (size_t)k * C;
    PAR_FOR
    for (int b = 0; b < B; b++)
        for (int t = 0; t < To; t++) {
            float *cr = cols + ((size_t)b * To + t) * row;
            const int i0 = s * t - p;                  /* input step of tap 0 */
            int j_lo = i0 < 0 ? -i0 : 0;
            int j_hi = i0 + k > T ? T - i0 : k;        /* taps j_lo .. j_hi-1 are inside */
            if (j_hi < j_lo) j_hi = j_lo;
            if (j_lo) memset(cr, 0, sizeof(float) * (size_t)j_lo * C);
            if (j_hi > j_lo)
                memcpy(cr + (size_t)j_lo * C, x + ((size_t)b * T + i0 + j_lo) * C, sizeof(float) * (size_t)(j_hi - j_lo) * C);
            if (j_hi < k) memset(cr + (size_t)j_hi * C, 0, sizeof(float) * (size_t)(k - j_hi) * C);
        }
}

/* dx (B, T, C) = col2im(dcols), the adjoint of dd_im2col (dx is overwritten). */
void dd_col2im(const float *dcols, int B, int T, int C, int k, int s, int p, int To, float *dx) {
    const size_t row = (size_t)k * C;
    memset(dx, 0, sizeof(float) * (size_t)B * T * C);
    PAR_FOR
    for (int b = 0; b < B; b++)
        for (int t = 0; t < To; t++) {
            const float *cr = dcols + ((size_t)b * To + t) * row;
            const int i0 = s * t - p;
            for (int j = 0; j < k; j++) {
                const int i = i0 + j;
                if (i < 0 || i >= T) continue;
                float *d = dx + ((size_t)b * T + i) * C;
                const float *g = cr + (size_t)j * C;
                int c = 0;
                for (; c + 16 <= C; c += 16) ST(d + c, LD(d + c) + LD(g + c));
                for (; c < C; c++) d[c] += g[c];
            }
        }
}

/* wmat (N, (hi-lo)*C) with wmat[o, (j-lo)*C + c] = W[o, c, j] for taps lo <= j < hi; W (N, C, k). */
void dd_wpack(const float *W, int N, int C, int k, int lo, int hi, float *wmat) {
    const int kk = hi - lo;
    PAR_FOR
    for (int o = 0; o < N; o++)
        for (int c = 0; c < C; c++)
            for (int j = lo; j < hi; j++) wmat[((size_t)o * kk + (j - lo)) * C + c] = W[((size_t)o * C + c) * k + j];
}

/* Adjoint of dd_wpack: dW (N, C, k) from dwmat, zero at the taps outside lo … hi-1. */
void dd_wunpack(const float *dwmat, int N, int C, int k, int lo, int hi, float *dW) {
    const int kk = hi - lo;
    PAR_FOR
    for (int o = 0; o < N; o++)
        for (int c = 0; c < C; c++)
            for (int j = 0; j < k; j++)
                dW[((size_t)o * C + c) * k + j] = (j >= lo && j < hi) ? dwmat[((size_t)o * kk + (j - lo)) * C + c] : 0.0f;
}

int dd_train_abi_version(void) { return 4; }
