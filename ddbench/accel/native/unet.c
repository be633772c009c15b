/* Native forward pass and K-step ancestral sampler of the temporal U-Net (see ../native_unet.py).
 *
 * One thread, no allocation, no Python between operators: the network is a short *program* of
 * fixed-size instructions built by ../native_unet.py from the PyTorch weights, executed over one float
 * arena.  Activations are time-major, (B, T, C) with the channels of one (b, t) row contiguous,
 * so that
 *
 *   Conv1d(kernel k, stride s, padding p):  y[b, t, o] = bias[o] + sum_q P[b, s*t*C + q] * W[q, o],
 *       q = j*C + c runs over a contiguous window of the zero-padded input P (an im2col that is never
 *       materialised), W[j*C + c, o] = weight[o, c, j];
 *   ConvTranspose1d(stride 2, kernel 4, padding 1) = a kernel-3 convolution to 2*O channels whose
 *       (B, T, 2*O) output *is* the (B, 2T, O) result (even outputs then odd outputs per row);
 *   GroupNorm + Mish (+ embedding term | FiLM | residual) is one fused pass.
 *
 * Vectors use GCC/Clang vector extensions: the matrix kernel keeps an (MR rows x NV*DD_VL columns)
 * accumulator block in registers, DD_VL and the blocking chosen for the ISA compiled for
 * (vecmath.h: AVX-512, AVX2+FMA, NEON, generic 128-bit).
 * Mish and exp: see vecmath.h.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#if defined(__SSE__)
#include <xmmintrin.h>
/* Denormal operands cost ~100 cycles each on x86; an untrained or saturated net produces many.
 * Flush-to-zero + denormals-are-zero inside our calls only (results differ by < 1e-37). */
#define FTZ_ENTER unsigned int csr_saved_ = _mm_getcsr(); _mm_setcsr(csr_saved_ | 0x8040)
#define FTZ_LEAVE _mm_setcsr(csr_saved_)
#else
#define FTZ_ENTER
#define FTZ_LEAVE
#endif

#include "vecmath.h"

/* ---------------------------------------------------------------------------------------------
 * Y[r, 0:DD_VL*NV] = bias + sum_q rows[r][q] * W[q, 0:DD_VL*NV] for MR rows (W row stride ldw
 * floats): an (MR x NV) block of accumulator registers, NV weight registers and one broadcast. */
#define KERNEL(MR, NV)                                                                              \
    static void kern_##MR##_##NV(const float *const *rows, int Kd, const float *W, int ldw,        \
                                 const float *bias, float *const *yrows) {                         \
        vf acc[MR][NV];                                                                             \
        for (int r = 0; r < MR; r++)                                                                \
            for (int v = 0; v < NV; v++) acc[r][v] = LDV(bias + DD_VL * v);                         \
        for (int q = 0; q < Kd; q++) {                                                              \
            const float *w = W + (size_t)q * ldw;                                                   \
            vf wv[NV];                                                                              \
            for (int v = 0; v < NV; v++) {                                                          \
                wv[v] = LDV(w + DD_VL * v);                                                         \
                if (MR > 1) DD_IN_REGISTER(wv[v]);      /* one load for MR rows, not one per row */  \
            }                                                                                       \
            for (int r = 0; r < MR; r++) {                                                          \
                vf xv = splatv(rows[r][q]);                                                         \
                for (int v = 0; v < NV; v++) acc[r][v] += xv * wv[v];                               \
            }                                                                                       \
        }                                                                                           \
        for (int r = 0; r < MR; r++)                                                                \
            for (int v = 0; v < NV; v++) STV(yrows[r] + DD_VL * v, acc[r][v]);                      \
    }

KERNEL(1, 1) KERNEL(2, 1) KERNEL(3, 1) KERNEL(4, 1) KERNEL(5, 1) KERNEL(6, 1) KERNEL(7, 1) KERNEL(8, 1)
KERNEL(1, 2) KERNEL(2, 2) KERNEL(3, 2) KERNEL(4, 2) KERNEL(5, 2) KERNEL(6, 2) KERNEL(7, 2) KERNEL(8, 2)
KERNEL(1, 3) KERNEL(2, 3) KERNEL(3, 3) KERNEL(4, 3) KERNEL(5, 3) KERNEL(6, 3)
KERNEL(1, 4) KERNEL(2, 4) KERNEL(3, 4) KERNEL(4, 4) KERNEL(5, 4) KERNEL(6, 4)

typedef void (*kern_fn)(const float *const *, int, const float *, int, const float *, float *const *);
/* KERNELS[NV - 1][MR - 1]; rows per block at most MR_MAX[NV - 1]: MR·NV accumulators + NV weights
 * + 1 broadcast (+ 1 product without FMA) within the register file (32 registers: 24 accumulators at
 * most; 16 registers: 8 x 1, 6 x 2, 4 x 3, 2 x 4 with FMA — 3 x 4 needs 17 — and 3 x 3 without).
 * ddbench bench kernel-registers checks the compiled loops: no used kernel touches the stack. */
static const kern_fn KERNELS[4][8] = {
    {kern_1_1, kern_2_1, kern_3_1, kern_4_1, kern_5_1, kern_6_1, kern_7_1, kern_8_1},
    {kern_1_2, kern_2_2, kern_3_2, kern_4_2, kern_5_2, kern_6_2, kern_7_2, kern_8_2},
    {kern_1_3, kern_2_3, kern_3_3, kern_4_3, kern_5_3, kern_6_3, NULL, NULL},
    {kern_1_4, kern_2_4, kern_3_4, kern_4_4, kern_5_4, kern_6_4, NULL, NULL},
};
#if DD_NREG >= 32 && DD_VL == 16
static const int MR_MAX[4] = {8, 8, 6, 6};
#elif DD_NREG >= 32           /* NEON: the row values are registers too (fmla by element): 5 x 4 */
static const int MR_MAX[4] = {8, 8, 6, 5};
#elif DD_FMA
static const int MR_MAX[4] = {8, 6, 4, 2};
#else
static const int MR_MAX[4] = {8, 6, 3, 2};
#endif

/* Vectors (of DD_VL columns) in the next column panel of a matrix multiplied into M rows, when
 * `left` >= 1 vectors of columns remain; a last panel of the N % DD_VL remaining columns follows.
 * 32 registers: panels of 4 vectors, then 2 and 1 (AVX-512: 64, 32, 16 columns), 6 rows x 4.
 * 16 registers with at most 2 rows: the same, 2 rows x 4. 16 registers with more rows: panels of
 * 3 vectors (2 where 3 does not divide: 8 -> 3 3 2, 4 -> 2 2), blocks of 4 rows x 3 (12 accumulators;
 * 3 x 3 without FMA) — a 4-vector panel would hold 2 rows only and re-read each weight once per 2
 * rows (measured in docs/speed-notes.md: 4 x 3 blocks ≈ 15 % faster than 4 x 2 at batch 1).
 * The one definition of the layout: ../native_unet.py packs the weights by dd_panel_widths. */
static inline int panel_vectors(int left, int M) {
#if DD_NREG < 32
    if (M > MR_MAX[3]) return left == 1 ? 1 : ((left == 2 || left == 4) ? 2 : 3);
#else
    (void)M;
#endif
    return left >= 4 ? 4 : (left >= 2 ? 2 : 1);
}

/* Column-panel widths in floats for an N-column matrix multiplied into M rows (panel_vectors, then
 * the scalar tail if N % DD_VL) into out (room for N / DD_VL + 1); returns their count. */
int dd_panel_widths(int N, int M, int32_t *out) {
    int n = 0, left = N / DD_VL;
    while (left > 0) {
        const int v = panel_vectors(left, M);
        out[n++] = DD_VL * v;
        left -= v;
    }
    if (N % DD_VL) out[n++] = N % DD_VL;
    return n;
}

/* Y (M rows, row pointers) = bias + rows · W for a (Kd x N) matrix W stored as column *panels*
 * (panel_vectors for plan_rows rows), each panel row-major (Kd x width), the panel of column n0 at
 * W + n0*Kd, and a last panel of the < DD_VL remaining columns. Every panel is read front to back
 * once per row block: at batch 1 the weights stream from memory sequentially. Row blocks of at
 * most MR_MAX rows spread evenly (20 rows -> 5+5+5+5, not 6+6+6+2). */
static void gemm_rows(const float *const *rows, float *const *yrows, int M, int Kd, const float *W, int N,
                      const float *bias, int plan_rows) {
    int n0 = 0;
    while (N - n0 >= DD_VL) {
        const int v = panel_vectors((N - n0) / DD_VL, plan_rows);
        const int nblk = (M + MR_MAX[v - 1] - 1) / MR_MAX[v - 1];
        const float *Wp = W + (size_t)n0 * Kd;
        for (int bi = 0, r0 = 0; bi < nblk; bi++) {
            int rest = M - r0, mr = (rest + (nblk - bi) - 1) / (nblk - bi);
            float *yr[8];
            for (int r = 0; r < mr; r++) yr[r] = yrows[r0 + r] + n0;
            KERNELS[v - 1][mr - 1](rows + r0, Kd, Wp, DD_VL * v, bias + n0, yr);
            r0 += mr;
        }
        n0 += DD_VL * v;
    }
    const float *Wt = W + (size_t)n0 * Kd;     /* scalar tail (e.g. the final 1x1 conv to 3 channels) */
    const int wt = N - n0;
    for (int n = 0; n < wt; n++)
        for (int r = 0; r < M; r++) {
            const float *x = rows[r];
            float a = bias[n0 + n];
            for (int q = 0; q < Kd; q++) a += x[q] * Wt[(size_t)q * wt + n];
            yrows[r][n0 + n] = a;
        }
}

/* ---------------------------------------------------------------------------------------------
 * Instructions: 16 int32 each, ins[0] the opcode. Offsets index the arena A (activations) or the
 * weight buffer W (w_*, b_*, g_*, eps).                                                          */
enum { OP_CONV = 1, OP_GN = 2, OP_COPY = 3 };
#define INS 16
#define ROWCHUNK 480              /* rows per matrix call (a multiple of 6 and 8) */
#define MAXC DD_GN_MAX_CHANNELS     /* vecmath.h; ../native_unet.py checks it */

/* CONV: x_off x_rs y_off y_rs B T_in C_in T_out N k s p w_off b_off pad_off */
static void op_conv(const int32_t *a, const float *Wb, float *A) {
    const int x_off = a[1], x_rs = a[2], y_off = a[3], y_rs = a[4], B = a[5], T = a[6], C = a[7];
    const int To = a[8], N = a[9], k = a[10], s = a[11], p = a[12];
    const float *W = Wb + a[13], *bias = Wb + a[14];
    const float *P;
    int Tp, prs;
    if (p == 0 && x_rs == C) {
        P = A + x_off; Tp = T; prs = C;
    } else {                                   /* zero-padded contiguous copy (B, T + 2p, C) */
        float *Q = A + a[15];
        Tp = T + 2 * p; prs = C;
        for (int b = 0; b < B; b++) {
            float *q = Q + (size_t)b * Tp * C;
            memset(q, 0, sizeof(float) * (size_t)p * C);
            for (int t = 0; t < T; t++) memcpy(q + (size_t)(p + t) * C, A + x_off + (size_t)(b * T + t) * x_rs,
                                               sizeof(float) * C);
            memset(q + (size_t)(p + T) * C, 0, sizeof(float) * (size_t)p * C);
        }
        P = Q;
    }
    const float *rows[ROWCHUNK];
    float *yrows[ROWCHUNK];
    const int total = B * To;
    for (int r0 = 0; r0 < total; r0 += ROWCHUNK) {       /* any batch size, in chunks of rows */
        int M = total - r0 < ROWCHUNK ? total - r0 : ROWCHUNK;
        for (int i = 0; i < M; i++) {
            int r = r0 + i, b = r / To, t = r % To;
            rows[i] = P + ((size_t)b * Tp + (size_t)t * s) * prs;
            yrows[i] = A + y_off + (size_t)r * y_rs;
        }
        gemm_rows(rows, yrows, M, k * C, W, N, bias, total);
    }
}

/* One sample of op_gn below with C % 16 == 0 and C/G a power of two <= 16 (every GroupNorm of the
 * U-Net's 16 ... 128 channels in 8 groups): one block of 16 channels at a time, its T rows in L1;
 * group statistics by seg_sum (vecmath.h), two passes (mean, then squared deviations), in float.
 * The general loop's per-group double arithmetic and per-channel scalar loops cost more than its
 * vector work at these sizes (≈ 25 % of a sample). */
static void gn_sample_vec(const float *x, int x_rs, float *y, int y_rs, int T, int C, int cg, const float *gamma,
                          const float *beta, float eps, int mode, const float *tm, const float *res, int res_rs) {
    for (int c0 = 0; c0 < C; c0 += 16) {
        vf mu[NB16], r[NB16], sc[NB16], sh[NB16], m1[NB16], m2[NB16];
        gn_block_stats(x, (size_t)x_rs, T, c0, cg, eps, gamma, beta, mu, r, sc, sh);
        for (int u = 0; u < NB16; u++) {
            const int c = c0 + DD_VL * u;
            m1[u] = splatv(0.0f), m2[u] = splatv(0.0f);
            if (mode == 1) m2[u] = LDV(tm + c);
            else if (mode == 2) { m1[u] = LDV(tm + c); m2[u] = LDV(tm + C + c); }
        }
        for (int t = 0; t < T; t++)
            for (int u = 0; u < NB16; u++) {
                const int c = c0 + DD_VL * u;
                vf h = vmish_fast(LDV(x + (size_t)t * x_rs + c) * sc[u] + sh[u]);
                if (mode == 2) h = h * (splatv(1.0f) + m1[u]);
                h = h + m2[u];
                if (res) h = h + LDV(res + (size_t)t * res_rs + c);
                STV(y + (size_t)t * y_rs + c, h);
            }
    }
}

/* GN: x_off x_rs y_off y_rs B T C G g_off beta_off eps_off term_mode term_off res_off res_rs
 * y = mish(GroupNorm(x)) then  + term[b, c] (mode 1) | * (1 + term[b, c]) + term[b, C + c] (mode 2),
 * then + res (res_off >= 0).  Stats over the T rows and C/G channels of a group (biased variance). */
static void op_gn(const int32_t *a, const float *Wb, float *A, const float *terms, int term_rs) {
    const int x_off = a[1], x_rs = a[2], y_off = a[3], y_rs = a[4], B = a[5], T = a[6], C = a[7], G = a[8];
    const float *gamma = Wb + a[9], *beta = Wb + a[10];
    const float eps = Wb[a[11]];
    const int mode = a[12], term_off = a[13], res_off = a[14], res_rs = a[15];
    const int cg = C / G, lg = gn_vec_lg(C, G);
    float scale[MAXC], shift[MAXC], csum[MAXC], csq[MAXC];
    for (int b = 0; b < B; b++) {
        const float *x = A + x_off + (size_t)b * T * x_rs;
        if (lg >= 0) {             /* statistics in vector registers (see gn_sample_vec) */
            gn_sample_vec(x, x_rs, A + y_off + (size_t)b * T * y_rs, y_rs, T, C, cg, gamma, beta, eps, mode,
                          terms ? terms + (size_t)b * term_rs + term_off : NULL,
                          res_off >= 0 ? A + res_off + (size_t)b * T * res_rs : NULL, res_rs);
            continue;
        }
        for (int c = 0; c < C; c++) { csum[c] = 0.0f; csq[c] = 0.0f; }
        for (int t = 0; t < T; t++) {
            const float *xr = x + (size_t)t * x_rs;
            for (int c = 0; c < C; c++) { csum[c] += xr[c]; csq[c] += xr[c] * xr[c]; }
        }
        for (int g = 0; g < G; g++) {
            double s1 = 0.0, s2 = 0.0;
            for (int c = g * cg; c < (g + 1) * cg; c++) { s1 += csum[c]; s2 += csq[c]; }
            double n = (double)T * cg, mean = s1 / n, var = s2 / n - mean * mean;
            if (var < 0.0) var = 0.0;
            float rstd = (float)(1.0 / sqrt(var + (double)eps));
            for (int c = g * cg; c < (g + 1) * cg; c++) {
                scale[c] = rstd * gamma[c];
                shift[c] = beta[c] - (float)mean * scale[c];
            }
        }
        const float *tm = terms ? terms + (size_t)b * term_rs + term_off : NULL;
        for (int t = 0; t < T; t++) {
            const float *xr = x + (size_t)t * x_rs;
            float *yr = A + y_off + (size_t)(b * T + t) * y_rs;
            const float *rr = res_off >= 0 ? A + res_off + (size_t)(b * T + t) * res_rs : NULL;
            int c = 0;
            for (; c + DD_VL <= C; c += DD_VL) {
                vf h = vmish(LDV(xr + c) * LDV(scale + c) + LDV(shift + c));
                if (mode == 1) h = h + LDV(tm + c);
                else if (mode == 2) h = h * (splatv(1.0f) + LDV(tm + c)) + LDV(tm + C + c);
                if (rr) h = h + LDV(rr + c);
                STV(yr + c, h);
            }
            for (; c < C; c++) {
                float h = smish(xr[c] * scale[c] + shift[c]);
                if (mode == 1) h += tm[c];
                else if (mode == 2) h = h * (1.0f + tm[c]) + tm[C + c];
                if (rr) h += rr[c];
                yr[c] = h;
            }
        }
    }
}

/* COPY: src_off src_rs dst_off dst_rs rows C */
static void op_copy(const int32_t *a, float *A) {
    for (int r = 0; r < a[5]; r++)
        memcpy(A + a[3] + (size_t)r * a[4], A + a[1] + (size_t)r * a[2], sizeof(float) * a[6]);
}

/* One network evaluation: input at its arena offset, output at its arena offset (see ../native_unet.py).
 * terms: the per-(b) embedding terms of this diffusion step, term_rs floats per b. */
static int run_program(const int32_t *prog, int n_ins, const float *Wb, float *A, const float *terms, int term_rs) {
    for (int i = 0; i < n_ins; i++) {
        const int32_t *a = prog + (size_t)i * INS;
        switch (a[0]) {
            case OP_CONV: op_conv(a, Wb, A); break;
            case OP_GN:
                if (a[7] > MAXC) return -3;
                op_gn(a, Wb, A, terms, term_rs);
                break;
            case OP_COPY: op_copy(a, A); break;
            default: return -1;
        }
    }
    return 0;
}

int dd_forward(const int32_t *prog, int n_ins, const float *Wb, float *A, const float *terms, int term_rs) {
    FTZ_ENTER;
    int rc = run_program(prog, n_ins, Wb, A, terms, term_rs);
    FTZ_LEAVE;
    return rc;
}

/* Ancestral sampler (samplers._ancestral), all steps in one call.
 * coef: n_steps x 5 floats (sqrt(ab_t), sqrt(1-ab_t), c0, ck, sigma) per step i; ts[i] the index.
 * pred_mode 0: eps-skip  x0 = sa*x - s1a*f;  1: eps  x0 = (x - s1a*f)/sa;  2: x0-prediction.
 * clip > 0 clamps x0 to [-clip, clip].  x_{next} = c0*x0 + ck*x + sigma*noise[i+1].
 * terms_all: (K, B, term_rs); noise: (n_steps, n_x) with noise[0] = x_K.  Result into x_out. */
/* A whole sampler in one call, as a plan of linear steps (samplers.py builds the plans):
 *   x̂0 = prediction(x, f) clipped to ±clip,   x <- c0·x̂0 + ck·x + cp·x̂0_prev + σ·z_{i+1},
 * coef row i = (sqrt ᾱ_t, sqrt(1-ᾱ_t), c0, ck, σ, cp). Ancestral DDPM: cp = 0; DDIM: σ = cp = 0;
 * DPM-Solver++(2M): σ = 0 and cp the multistep term. z_{i+1} (noise + (i+1)·n_x) is read only where
 * σ ≠ 0; x0_prev is caller scratch of n_x floats. */
int dd_sample_plan(const int32_t *prog, int n_ins, const float *Wb, float *A, int in_off, int out_off,
                   int n_x, const float *terms_all, int term_stride_k, int term_rs, int n_steps,
                   const int32_t *ts, const float *coef, int pred_mode, float clip,
                   const float *noise, float *x0_prev, float *x_out) {
    float *x = A + in_off;
    const float *f = A + out_off;
    memcpy(x, noise, sizeof(float) * (size_t)n_x);
    memset(x0_prev, 0, sizeof(float) * (size_t)n_x);
    FTZ_ENTER;
    for (int i = 0; i < n_steps; i++) {
        int rc = run_program(prog, n_ins, Wb, A, terms_all + (size_t)ts[i] * term_stride_k, term_rs);
        if (rc) { FTZ_LEAVE; return rc; }
        const float *cf = coef + 6 * i;
        const float sa = cf[0], s1a = cf[1], c0 = cf[2], ck = cf[3], sd = cf[4], cp = cf[5];
        const float *z = (sd != 0.0f && i + 1 < n_steps) ? noise + (size_t)(i + 1) * n_x : NULL;
        for (int j = 0; j < n_x; j++) {
            float x0;
            if (pred_mode == 0) x0 = sa * x[j] - s1a * f[j];
            else if (pred_mode == 1) x0 = (x[j] - s1a * f[j]) / sa;
            else x0 = f[j];
            if (clip > 0.0f) x0 = x0 < -clip ? -clip : (x0 > clip ? clip : x0);
            float xn = c0 * x0 + ck * x[j];
            if (cp != 0.0f) xn += cp * x0_prev[j];
            if (z) xn += sd * z[j];
            x0_prev[j] = x0;
            x[j] = xn;
        }
    }
    FTZ_LEAVE;
    memcpy(x_out, x, sizeof(float) * (size_t)n_x);
    return 0;
}

/* Embedding terms of every diffusion step for B conditions (additive embedding, unet.py):
 *   h = Mish(W1 c + b1) (H),  e_c = W2 h + b2 (E),  e_k = e_t[k] + e_c,
 *   terms[k, b, r] = pb[r] + sum_o PT[o, r] Mish(e_k)[o]     (R = term_rs; PT = P^T, (E, R))
 * W1 (H, D) and W2 (E, H) in torch's Linear layout. One call instead of five small torch operators
 * per control step (each ~30 us there with the caches cold between control steps). */
int dd_embed_terms(const float *c, int B, int D, const float *W1, const float *b1, int H, const float *W2,
                   const float *b2, int E, const float *e_t, int K, const float *PT, const float *pb, int R,
                   float *out) {
    if (H > 1024 || E > 1024) return -1;
    for (int b = 0; b < B; b++) {
        float h[1024], ec[1024], m[1024];
        const float *cb = c + (size_t)b * D;
        for (int j = 0; j < H; j++) {
            float s = b1[j];
            for (int i = 0; i < D; i++) s += W1[(size_t)j * D + i] * cb[i];
            h[j] = smish(s);
        }
        for (int o = 0; o < E; o++) {
            float s = b2[o];
            for (int j = 0; j < H; j++) s += W2[(size_t)o * H + j] * h[j];
            ec[o] = s;
        }
        for (int k = 0; k < K; k++) {
            float *y = out + ((size_t)k * B + b) * R;
            for (int o = 0; o < E; o++) m[o] = smish(e_t[(size_t)k * E + o] + ec[o]);
            for (int r = 0; r < R; r++) y[r] = pb[r];
            for (int o = 0; o < E; o++) {
                const float mo = m[o], *pr = PT + (size_t)o * R;
                for (int r = 0; r < R; r++) y[r] += mo * pr[r];
            }
        }
    }
    return 0;
}

/* Floats per vector register of this build: the panel width unit of the packed weights. */
int dd_vec_floats(void) { return DD_VL; }

/* The instruction set this file was compiled for (vecmath.h). */
const char *dd_isa(void) { return DD_ISA; }

int dd_abi_version(void) { return 7; }
