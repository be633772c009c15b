/* Training kernels of the temporal U-Net (see ../tape.py and ../train_kernels.py): the parts of a training step that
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
 *   im2col:  cols[b*To + t, j*C + c] = x[b, s*t + j - p, c]  (0 outside 0..T-1) and, as a last
 *            column, 1, so that a Conv1d is cols @ [W | b]^T with W[o, j*C + c] = weight[o, c, j];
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

#define MAXC DD_GN_MAX_CHANNELS     /* vecmath.h; ../train_kernels.py checks it */

/* Threads for the batch loops below (OpenMP, when compiled with it; the runtime is the one PyTorch
 * loaded, so these threads are its threads). Every result is independent of the thread count:
 * per-sample work is split by sample, and sums over samples are reduced serially in sample order. */
static int g_threads = 1;
void dd_train_set_threads(int n) { g_threads = n < 1 ? 1 : n; }
#define PAR_FOR _Pragma("omp parallel for num_threads(g_threads) schedule(static) if(g_threads > 1)")

static inline vf vmish_grad(vf z) {
    vf e = vexp(vmin(z, splatv(20.0f)));
    vf n = e * (e + splatv(2.0f));
    vf rd = vrecip(n + splatv(2.0f));
    vf sig = e * vrecip(e + splatv(1.0f));
    return n * rd + z * sig * (splatv(4.0f) * (n + splatv(1.0f)) * rd * rd);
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
    /* channel block outer, time inner: the partial sums stay in registers (summing into acc[] row by
     * row made every add wait on the previous store, ~3x slower at these widths); the order of the
     * additions over t is the same either way */
    int c0 = 0;
    for (; c0 + DD_VL <= C; c0 += DD_VL) {
        vf s = splatv(0.0f);
        for (int t = 0; t < T; t++) s = s + LDV(x + (size_t)t * C + c0);
        STV(acc + c0, s);
    }
    for (int c = c0; c < C; c++) {
        float s = 0.0f;
        for (int t = 0; t < T; t++) s += x[(size_t)t * C + c];
        acc[c] = s;
    }
    for (int g = 0; g < G; g++) {
        double s = 0.0;
        for (int c = g * cg; c < (g + 1) * cg; c++) s += acc[c];
        mean[g] = (float)(s / n);
        for (int c = g * cg; c < (g + 1) * cg; c++) mu_c[c] = mean[g];
    }
    for (c0 = 0; c0 + DD_VL <= C; c0 += DD_VL) {
        const vf mu = LDV(mu_c + c0);
        vf s = splatv(0.0f);
        for (int t = 0; t < T; t++) {
            vf d = LDV(x + (size_t)t * C + c0) - mu;
            s = s + d * d;
        }
        STV(acc + c0, s);
    }
    for (int c = c0; c < C; c++) {
        float s = 0.0f;
        for (int t = 0; t < T; t++) {
            float d = x[(size_t)t * C + c] - mu_c[c];
            s += d * d;
        }
        acc[c] = s;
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

/* ---- GroupNorm with every per-channel quantity in vector registers (C % 16 == 0 and C/G a power of
 * two <= 16, which covers the U-Net's 16 ... 128 channels in 8 groups). One channel block of 16 at a
 * time, its T rows read from L1: group totals by seg_sum (vecmath.h), statistics in float. The scalar version below does per-group double arithmetic and
 * per-channel scalar loops, which cost more than the vector work itself at T = 2 ... 16. */
/* lanes of channels c0 .. c0+15 (NB16 registers): gv[(c0 + l) >> lg] (per-group values spread to
 * their channels) */
static inline void expand_groups(const float *gv, int c0, int lg, vf *out) {
#if defined(__AVX512F__)
    const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    const int ng = 16 >> lg;
    __m512 vals = _mm512_maskz_loadu_ps((__mmask16)((1u << ng) - 1u), gv + (c0 >> lg));
    out[0] = (v16)_mm512_permutexvar_ps(_mm512_srli_epi32(lane, (unsigned)lg), vals);
#else
    for (int u = 0; u < NB16; u++)
        for (int l = 0; l < DD_VL; l++) out[u][l] = gv[(c0 + DD_VL * u + l) >> lg];
#endif
}

static void gn_fwd_sample_vec(const float *xb, int T, int C, int lg, float eps, const float *gamma,
                              const float *beta, const float *add, const float *rb, float *yb, float *mean,
                              float *rstd) {
    const int cg = 1 << lg;
    for (int c0 = 0; c0 < C; c0 += 16) {
        vf mu[NB16], r[NB16], sc[NB16], sh[NB16], a[NB16];
        gn_block_stats(xb, (size_t)C, T, c0, cg, eps, gamma, beta, mu, r, sc, sh);
        for (int l = 0; l < 16; l += cg) {
            mean[(c0 + l) >> lg] = mu[l / DD_VL][l % DD_VL];
            rstd[(c0 + l) >> lg] = r[l / DD_VL][l % DD_VL];
        }
        for (int u = 0; u < NB16; u++) a[u] = add ? LDV(add + c0 + DD_VL * u) : splatv(0.0f);
        for (int t = 0; t < T; t++)
            for (int u = 0; u < NB16; u++) {
                const size_t o = (size_t)t * C + c0 + DD_VL * u;
                vf h = vmish_fast(LDV(xb + o) * sc[u] + sh[u]) + a[u];
                if (rb) h = h + LDV(rb + o);
                STV(yb + o, h);
            }
    }
}

/* Backward pass 1 over the DD_VL channels c0 .. of one sample: dz = dy * mish'(x*sc + sh) -> dx, and
 * the per-channel sums of dz (s1), of dz * xhat with xhat = x*q1 + q2 (s2) and of dy (st), in
 * registers (channel block outer, time inner). */
static inline void gn_bwd_block_pass1(const float *xb, const float *gb, int T, int C, int c0, vf sc, vf sh, vf q1,
                                      vf q2, float *dxb, vf *s1_out, vf *s2_out, vf *st_out) {
    vf s1 = splatv(0.0f), s2 = splatv(0.0f), st = splatv(0.0f);
    for (int t = 0; t < T; t++) {
        const size_t o = (size_t)t * C + c0;
        vf xv = LDV(xb + o), gv = LDV(gb + o);
        vf dz = gv * vmish_grad(xv * sc + sh);
        st = st + gv;
        s1 = s1 + dz;
        s2 = s2 + dz * (xv * q1 + q2);
        STV(dxb + o, dz);
    }
    *s1_out = s1;
    *s2_out = s2;
    *st_out = st;
}

/* one sample's backward (see dd_gn_mish_bwd); pdb, pdg get its per-channel dbeta, dgamma terms */
static void gn_bwd_sample_vec(const float *xb, const float *gb, int T, int C, int lg, const float *gamma,
                              const float *beta, const float *mu_g, const float *rs_g, float *dxb, float *pdb,
                              float *pdg, float *dt) {
    const int cg = 1 << lg;
    const vf inv_n = splatv(1.0f / (float)(T * cg));
    for (int c0 = 0; c0 < C; c0 += 16) {
        vf mu[NB16], r[NB16], ga[NB16], sc[NB16], m1[NB16], m2[NB16];
        expand_groups(mu_g, c0, lg, mu);
        expand_groups(rs_g, c0, lg, r);
        for (int u = 0; u < NB16; u++) {
            const int c = c0 + DD_VL * u;
            ga[u] = LDV(gamma + c);
            sc[u] = r[u] * ga[u];
            const vf sh = LDV(beta + c) - mu[u] * sc[u];
            vf s1, s2, st;
            gn_bwd_block_pass1(xb, gb, T, C, c, sc[u], sh, r[u], -mu[u] * r[u], dxb, &s1, &s2, &st);
            STV(pdb + c, s1);
            STV(pdg + c, s2);
            if (dt) STV(dt + c, st);
            m1[u] = ga[u] * s1;
            m2[u] = ga[u] * s2;
        }
        seg_sum16(m1, cg);
        seg_sum16(m2, cg);
        for (int u = 0; u < NB16; u++) {
            const int c = c0 + DD_VL * u;
            const vf n1 = m1[u] * inv_n, n2 = m2[u] * inv_n;
            const vf uu = -r[u] * n2 * r[u], w = -r[u] * n1 + r[u] * n2 * r[u] * mu[u];
            for (int t = 0; t < T; t++) {
                const size_t o = (size_t)t * C + c;
                STV(dxb + o, LDV(dxb + o) * sc[u] + LDV(xb + o) * uu + w);
            }
        }
    }
}

/* y = mish(GroupNorm(x)) [+ term[b, c]] [+ res[b, t, c]]; term (B rows of ldt floats, C used) and res
 * (B, T, C) may be NULL.
 * mean, rstd (B, G) are saved for the backward pass. Returns 0, or -1 for a bad channel/group count. */
int dd_gn_mish_fwd(const float *x, int B, int T, int C, int G, const float *gamma, const float *beta, float eps,
                   const float *term, int ldt, const float *res, float *y, float *mean, float *rstd) {
    if (C > MAXC || G < 1 || C % G) return -1;
    const int lg = gn_vec_lg(C, G);
    PAR_FOR
    for (int b = 0; b < B; b++) {
        float scale[MAXC], shift[MAXC];
        const float *xb = x + (size_t)b * T * C;
        float *yb = y + (size_t)b * T * C;
        if (lg >= 0) {
            gn_fwd_sample_vec(xb, T, C, lg, eps, gamma, beta, term ? term + (size_t)b * ldt : NULL,
                              res ? res + (size_t)b * T * C : NULL, yb, mean + (size_t)b * G, rstd + (size_t)b * G);
            continue;
        }
        gn_stats(xb, T, C, G, eps, gamma, beta, mean + (size_t)b * G, rstd + (size_t)b * G, scale, shift);
        float add[MAXC];
        for (int c = 0; c < C; c++) add[c] = term ? term[(size_t)b * ldt + c] : 0.0f;
        for (int t = 0; t < T; t++) {
            const float *xr = xb + (size_t)t * C;
            const float *rr = res ? res + ((size_t)b * T + t) * C : NULL;
            float *yr = yb + (size_t)t * C;
            int c = 0;
            for (; c + DD_VL <= C; c += DD_VL) {
                vf h = vmish_fast(LDV(xr + c) * LDV(scale + c) + LDV(shift + c)) + LDV(add + c);
                if (rr) h = h + LDV(rr + c);
                STV(yr + c, h);
            }
            for (; c < C; c++) yr[c] = smish(xr[c] * scale[c] + shift[c]) + add[c] + (rr ? rr[c] : 0.0f);
        }
    }
    return 0;
}

/* Backward of dd_gn_mish_fwd: dx (B, T, C) is overwritten; the sums over B, T of dgamma, dbeta (C) are
 * added to those arrays (so they can be a parameter's .grad); dterm (B rows of ldt floats) = sum over t
 * of dy when not NULL (the residual's gradient is dy itself). */
int dd_gn_mish_bwd(const float *x, const float *dy, int B, int T, int C, int G, const float *gamma,
                   const float *beta, const float *mean, const float *rstd, float *dx, float *dgamma,
                   float *dbeta, float *dterm, int ldt) {
    if (C > MAXC || G < 1 || C % G) return -1;
    const int cg = C / G;
    float *part = malloc(sizeof(float) * 2 * (size_t)B * C);    /* per-sample dbeta, dgamma terms */
    if (!part) return -2;
    const int lg = gn_vec_lg(C, G);
    PAR_FOR
    for (int b = 0; b < B; b++) {
        float scale[MAXC], shift[MAXC], a1[MAXC], a2[MAXC], k1[MAXC], k2[MAXC];
        float *pdb = part + 2 * (size_t)b * C, *pdg = pdb + C;
        const float *xb = x + (size_t)b * T * C, *gb = dy + (size_t)b * T * C;
        float *dxb = dx + (size_t)b * T * C;
        const float *mu = mean + (size_t)b * G, *rs = rstd + (size_t)b * G;
        if (lg >= 0) {
            gn_bwd_sample_vec(xb, gb, T, C, lg, gamma, beta, mu, rs, dxb, pdb, pdg,
                              dterm ? dterm + (size_t)b * ldt : NULL);
            continue;
        }
        for (int g = 0; g < G; g++)
            for (int c = g * cg; c < (g + 1) * cg; c++) {
                scale[c] = rs[g] * gamma[c];
                shift[c] = beta[c] - mu[g] * scale[c];
                k1[c] = rs[g];                      /* xhat = x * k1 + k2 */
                k2[c] = -mu[g] * rs[g];
            }
        float *dt = dterm ? dterm + (size_t)b * ldt : NULL;
        /* pass 1: dz, its per-channel sums (for dbeta, dgamma and the group means) and those of dy
         * (dterm); dz -> dx. Channel block outer, time inner: the sums stay in registers. */
        int c0 = 0;
        for (; c0 + DD_VL <= C; c0 += DD_VL) {
            vf s1, s2, st;
            gn_bwd_block_pass1(xb, gb, T, C, c0, LDV(scale + c0), LDV(shift + c0), LDV(k1 + c0), LDV(k2 + c0), dxb, &s1,
                               &s2, &st);
            STV(a1 + c0, s1);
            STV(a2 + c0, s2);
            if (dt) STV(dt + c0, st);
        }
        for (int c = c0; c < C; c++) {
            float s1 = 0.0f, s2 = 0.0f, st = 0.0f;
            for (int t = 0; t < T; t++) {
                const size_t o = (size_t)t * C + c;
                float dz = gb[o] * smish_grad(xb[o] * scale[c] + shift[c]);
                st += gb[o];
                s1 += dz;
                s2 += dz * (xb[o] * k1[c] + k2[c]);
                dxb[o] = dz;
            }
            a1[c] = s1;
            a2[c] = s2;
            if (dt) dt[c] = st;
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
            for (; c + DD_VL <= C; c += DD_VL)
                STV(dr + c, LDV(dr + c) * LDV(scale + c) + LDV(xr + c) * LDV(a1 + c) + LDV(a2 + c));
            for (; c < C; c++) dr[c] = dr[c] * scale[c] + xr[c] * a1[c] + a2[c];
        }
    }
    /* sums over samples, serial in sample order (thread-count independent); the loop over channels
     * inside, so that the channels' sums run side by side in vector registers (a channel-outer loop
     * made one dependent chain of 2·B·C double additions, ~90 us at B = 256, C = 128) */
    double sums[2 * MAXC];
    for (int c = 0; c < 2 * C; c++) sums[c] = 0.0;
    for (int b = 0; b < B; b++) {
        const float *pb = part + 2 * (size_t)b * C;
        for (int c = 0; c < 2 * C; c++) sums[c] += (double)pb[c];
    }
    for (int c = 0; c < C; c++) {
        dbeta[c] += (float)sums[c];
        dgamma[c] += (float)sums[C + c];
    }
    free(part);
    return 0;
}

static inline void copy_floats(float *d, const float *s, int n) {
    int i = 0;
    for (; i + DD_VL <= n; i += DD_VL) STV(d + i, LDV(s + i));
    for (; i < n; i++) d[i] = s[i];
}

static inline void zero_floats(float *d, int n) {
    int i = 0;
    for (; i + DD_VL <= n; i += DD_VL) STV(d + i, splatv(0.0f));
    for (; i < n; i++) d[i] = 0.0f;
}

/* cols (B*To rows of ld floats) from x (B, T, C): kernel k, stride s, zero padding p, To output
 * steps; with ld > k*C column k*C is 1 (the bias column: cols @ [W | b]^T = conv + b). Inline
 * vector copies: a memcpy/memset per tap of these short rows cost more than the copy. */
void dd_im2col(const float *x, int B, int T, int C, int k, int s, int p, int To, float *cols, int ld) {
    const int kc = k * C;
    PAR_FOR
    for (int b = 0; b < B; b++)
        for (int t = 0; t < To; t++) {
            float *cr = cols + ((size_t)b * To + t) * ld;
            const int i0 = s * t - p;                  /* input step of tap 0 */
            int j_lo = i0 < 0 ? -i0 : 0;
            int j_hi = i0 + k > T ? T - i0 : k;        /* taps j_lo .. j_hi-1 are inside */
            if (j_hi < j_lo) j_hi = j_lo;
            if (j_lo) zero_floats(cr, j_lo * C);
            if (j_hi > j_lo) copy_floats(cr + (size_t)j_lo * C, x + ((size_t)b * T + i0 + j_lo) * C, (j_hi - j_lo) * C);
            if (j_hi < k) zero_floats(cr + (size_t)j_hi * C, (k - j_hi) * C);
            if (ld > kc) cr[kc] = 1.0f;
        }
}

/* dx (B, T, C) = col2im(dcols), the adjoint of dd_im2col (dx is overwritten, or added to with acc != 0;
 * rows of ld floats, of which the first k*C are read). */
void dd_col2im(const float *dcols, int B, int T, int C, int k, int s, int p, int To, float *dx, int ld, int acc) {
    PAR_FOR
    for (int b = 0; b < B; b++) {
        float *db = dx + (size_t)b * T * C;
        if (!acc) zero_floats(db, T * C);
        for (int t = 0; t < To; t++) {
            const float *cr = dcols + ((size_t)b * To + t) * ld;
            const int i0 = s * t - p;
            for (int j = 0; j < k; j++) {
                const int i = i0 + j;
                if (i < 0 || i >= T) continue;
                float *d = db + (size_t)i * C;
                const float *g = cr + (size_t)j * C;
                int c = 0;
                for (; c + DD_VL <= C; c += DD_VL) STV(d + c, LDV(d + c) + LDV(g + c));
                for (; c < C; c++) d[c] += g[c];
            }
        }
    }
}

/* Output-side convolution (for C_in > C_out, see _ConvOut in ../tape.py): with
 * Z (B*T, k*N) = x W_all^T, W_all[j*N + o, c] = weight[o, c, j], the stride-1 convolution is
 *   y[b, t, o] = bias[o] + sum_j Z[b, t + j - p, j*N + o]   (rows outside 0..T-1 skipped).
 * dd_shift_sum computes y (B, T, N); dd_shift_spread its adjoint in Z,
 *   dZ[b, i, j*N + o] = g[b, i - j + p, o]   (0 outside), the gradient that dx and dW_all need. */
void dd_shift_sum(const float *Z, int B, int T, int N, int k, int p, const float *bias, float *y) {
    const int kn = k * N;
    PAR_FOR
    for (int b = 0; b < B; b++)
        for (int t = 0; t < T; t++) {
            float *yr = y + ((size_t)b * T + t) * N;
            copy_floats(yr, bias, N);
            for (int j = 0; j < k; j++) {
                const int i = t + j - p;
                if (i < 0 || i >= T) continue;
                const float *zr = Z + ((size_t)b * T + i) * kn + (size_t)j * N;
                int o = 0;
                for (; o + DD_VL <= N; o += DD_VL) STV(yr + o, LDV(yr + o) + LDV(zr + o));
                for (; o < N; o++) yr[o] += zr[o];
            }
        }
}

void dd_shift_spread(const float *g, int B, int T, int N, int k, int p, float *dZ) {
    const int kn = k * N;
    PAR_FOR
    for (int b = 0; b < B; b++)
        for (int i = 0; i < T; i++) {
            float *dr = dZ + ((size_t)b * T + i) * kn;
            for (int j = 0; j < k; j++) {
                const int t = i - j + p;
                if (t < 0 || t >= T) zero_floats(dr + (size_t)j * N, N);
                else copy_floats(dr + (size_t)j * N, g + ((size_t)b * T + t) * N, N);
            }
        }
}

/* wmat (N rows of ld floats) with wmat[o, (j-lo)*C + c] = W[o, c, j] for taps lo <= j < hi; W (N, C, k);
 * with bias (N) not NULL, wmat[o, (hi-lo)*C] = bias[o] (ld > (hi-lo)*C). */
void dd_wpack(const float *W, int N, int C, int k, int lo, int hi, const float *bias, float *wmat, int ld) {
    const int kk = hi - lo;
    PAR_FOR
    for (int o = 0; o < N; o++) {
        for (int c = 0; c < C; c++)
            for (int j = lo; j < hi; j++) wmat[(size_t)o * ld + (size_t)(j - lo) * C + c] = W[((size_t)o * C + c) * k + j];
        if (bias) wmat[(size_t)o * ld + (size_t)kk * C] = bias[o];
    }
}

/* Adjoint of dd_wpack: dW (N, C, k) from dwmat, zero at the taps outside lo … hi-1; with db not
 * NULL, db[o] = dwmat[o, (hi-lo)*C] (the bias column). With acc != 0 both are added to instead
 * (so that they can be a parameter's .grad). */
void dd_wunpack(const float *dwmat, int N, int C, int k, int lo, int hi, float *dW, int ld, float *db, int acc) {
    const int kk = hi - lo;
    PAR_FOR
    for (int o = 0; o < N; o++) {
        for (int c = 0; c < C; c++)
            for (int j = 0; j < k; j++) {
                const float v = (j >= lo && j < hi) ? dwmat[(size_t)o * ld + (size_t)(j - lo) * C + c] : 0.0f;
                float *d = dW + ((size_t)o * C + c) * k + j;
                *d = acc ? *d + v : v;
            }
        if (db) db[o] = (acc ? db[o] : 0.0f) + dwmat[(size_t)o * ld + (size_t)kk * C];
    }
}

/* A short stride-1 convolution as one dense product (../tape.py, _Toeplitz): for T <= k every
 * output step sees most taps, so the whole (T*C) -> (T*N) map of one sample is a block-Toeplitz matrix
 *   Wt[i*C + c, t*N + o] = W[o, c, i - t + p]   (0 when i - t + p is outside 0 .. k-1),
 * and y (B, T*N) = x (B, T*C) · Wt + b, with no im2col. dd_toep_pack writes the non-zero blocks (the
 * zero ones are written once by the caller); dd_toep_unpack adds the blocks of dWt back onto dW
 * (N, C, k): dW[o, c, j] += sum over (i, t) with i - t + p = j of dWt[i*C + c, t*N + o]. */
void dd_toep_pack(const float *W, int N, int C, int k, int T, int p, float *Wt) {
    const size_t tn = (size_t)T * N;
    /* in 16 x 16 (c, o) tiles (W is read across its rows; the tile keeps those rows in cache) */
    PAR_FOR
    for (int i = 0; i < T; i++)
        for (int t = 0; t < T; t++) {
            const int j = i - t + p;
            if (j < 0 || j >= k) continue;
            for (int c0 = 0; c0 < C; c0 += 16)
                for (int o0 = 0; o0 < N; o0 += 16)
                    for (int c = c0; c < c0 + 16 && c < C; c++) {
                        float *d = Wt + ((size_t)i * C + c) * tn + (size_t)t * N;
                        for (int o = o0; o < o0 + 16 && o < N; o++) d[o] = W[((size_t)o * C + c) * k + j];
                    }
        }
}

void dd_toep_unpack(const float *dWt, int N, int C, int k, int T, int p, float *dW) {
    const size_t tn = (size_t)T * N;
    /* the blocks of each diagonal j summed into acc[j] (C, N) with contiguous vector adds (in the
     * order i = 0 .. T-1), then added onto dW's (N, C, k) layout in one strided pass */
    float *acc = calloc((size_t)k * C * N, sizeof(float));
    if (!acc) return;
    PAR_FOR
    for (int j = 0; j < k; j++)
        for (int i = 0; i < T; i++) {
            const int t = i - j + p;
            if (t < 0 || t >= T) continue;
            for (int c = 0; c < C; c++) {
                float *a = acc + ((size_t)j * C + c) * N;
                const float *g = dWt + ((size_t)i * C + c) * tn + (size_t)t * N;
                int o = 0;
                for (; o + DD_VL <= N; o += DD_VL) STV(a + o, LDV(a + o) + LDV(g + o));
                for (; o < N; o++) a[o] += g[o];
            }
        }
    /* in 16 x 16 (o, c) tiles, so that both sides of this transpose stay in cache */
    PAR_FOR
    for (int o0 = 0; o0 < N; o0 += 16)
        for (int c0 = 0; c0 < C; c0 += 16)
            for (int o = o0; o < o0 + 16 && o < N; o++)
                for (int c = c0; c < c0 + 16 && c < C; c++) {
                    float *d = dW + ((size_t)o * C + c) * k;
                    for (int j = 0; j < k; j++) d[j] += acc[((size_t)j * C + c) * N + o];
                }
    free(acc);
}

/* ---------------------------------------------------------------------------------------------
 * The optimiser step on flat buffers (../flat.py), one pass after one norm pass:
 *   c = min(1, max_norm / (||g||_2 + 1e-6))     (global-norm clipping; max_norm <= 0: c = 1)
 *   g' = c g,  m <- b1 m + (1 - b1) g',  v <- b2 v + (1 - b2) g'^2,
 *   theta <- theta - (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)     (torch.optim.Adam)
 *   ema <- ema + w (theta - ema)       (when ema is not NULL)
 * The norm is summed in double over fixed chunks, then the chunks in order: the same for any
 * thread count. Returns ||g||_2 (before clipping). */
#define ADAM_CHUNKS 64

double dd_adam_step(float *theta, const float *g, float *m, float *v, float *ema, long n, double max_norm,
                    double lr, double b1, double b2, double eps, double t, double w) {
    double part[ADAM_CHUNKS];
    const long chunk = (n + ADAM_CHUNKS - 1) / ADAM_CHUNKS;
    PAR_FOR
    for (int k = 0; k < ADAM_CHUNKS; k++) {
        const long lo = k * chunk, hi = lo + chunk < n ? lo + chunk : n;
        double s = 0.0;
        for (long i = lo; i < hi; i++) s += (double)g[i] * g[i];
        part[k] = s;
    }
    double ss = 0.0;
    for (int k = 0; k < ADAM_CHUNKS; k++) ss += part[k];
    const double norm = sqrt(ss);
    double c = 1.0;
    if (max_norm > 0.0) {
        c = max_norm / (norm + 1e-6);
        if (c > 1.0) c = 1.0;
    }
    const float cf = (float)c, fb1 = (float)b1, fb2 = (float)b2, ob1 = (float)(1.0 - b1), ob2 = (float)(1.0 - b2);
    const float step = (float)(lr / (1.0 - pow(b1, t))), bc2 = (float)sqrt(1.0 - pow(b2, t)), feps = (float)eps;
    const float fw = (float)w;
    const vf vc = splatv(cf), vb1 = splatv(fb1), vb2 = splatv(fb2), vo1 = splatv(ob1), vo2 = splatv(ob2);
    const vf vstep = splatv(step), vbc2 = splatv(bc2), veps = splatv(feps), vw = splatv(fw);
    PAR_FOR
    for (int k = 0; k < ADAM_CHUNKS; k++) {
        const long lo = k * chunk, hi = lo + chunk < n ? lo + chunk : n;
        long i = lo;
        for (; i + DD_VL <= hi; i += DD_VL) {
            vf gi = LDV(g + i) * vc;
            vf mi = LDV(m + i) * vb1 + gi * vo1;
            vf vi = LDV(v + i) * vb2 + (gi * gi) * vo2;
            STV(m + i, mi);
            STV(v + i, vi);
            vf sq = vsqrt(vi);
            vf th = LDV(theta + i) - vstep * mi / (sq / vbc2 + veps);
            STV(theta + i, th);
            if (ema) STV(ema + i, LDV(ema + i) + vw * (th - LDV(ema + i)));
        }
        for (; i < hi; i++) {
            float gi = g[i] * cf;
            m[i] = m[i] * fb1 + gi * ob1;
            v[i] = v[i] * fb2 + (gi * gi) * ob2;
            theta[i] = theta[i] - step * m[i] / (sqrtf(v[i]) / bc2 + feps);
            if (ema) ema[i] = ema[i] + fw * (theta[i] - ema[i]);
        }
    }
    return norm;
}

/* The instruction set this file was compiled for (vecmath.h). */
const char *dd_isa(void) { return DD_ISA; }

int dd_train_abi_version(void) { return 11; }
