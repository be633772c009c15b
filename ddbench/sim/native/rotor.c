/* The rotor pipeline of one physics step — inner loop, motors, aerodynamics (linear or blade-element)
 * — for B trials in one call (see ../native_rotor.py). The numpy stages are the definition
 * (inner_loop.py, motors.py, aero.py, bem.py); this file evaluates the same equations in the same
 * order in double precision, without FMA contraction, and is tested against them:
 *
 * inner loop:  q_e = q^{-1} (x) q_des;  w_sp = clip(2 K_att sign(q_e,w) q_e,xyz, +-w_max);
 *              e = w_sp - w;  I = clip(I + K_i dt e, +-I_lim);  tau = K_p e + I - K_d/dt (w - w_prev);
 *              T_i = clip(T mix_T,i + (tau . mix_M)_i, 0, T_max);  w_cmd,i = sqrt(T_i / k_f)
 * motors:      w_i += (clip(w_cmd,i, 0, w_max) - w_i)(a_down + (a_up - a_down)[err > 0])
 * hub speeds:  v_b = R^T (v - wind);  v_hub = [v_b, Omega] Mv
 * linear aero: T_i = k_f s_i w_i^2 max(1 - |v_z,i|/V_loss, 0) [/(1 - c_ge / h_i^2)];
 *              W = [w_i v_x,i, w_i v_y,i, T_i] K
 * BEM aero:    per rotor, warm-started Newton steps on the annulus inflow (bem.py: BEMRotor.evaluate,
 *              .newton, .mass_flow), then T (x VRS fluctuation) [/(1 - c_ge / h_i^2)], and
 *              W = s_i [T, H v_x/V_p, H v_y/V_p, M_r v_x/V_p, M_r v_y/V_p, Q] K_bem
 * both:        [- c_body |v_b| v_b on the force] [- c_lin v_b + f_off on the force];  F_thrust = R e_z sum_i T_i,  F_aero = R W_force,
 *              torque = R W_moment.
 *
 * Arrays are named fields of dd_rotor_io (a dd_arr each: row of trial b at physics step s at
 * base + b*stride + s*step, in doubles, so MuJoCo's views of qpos / qvel / xmat are read in place). */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define MAXN 16
#define MAXJ 32
#define MAXM 16

typedef struct { double *base; int64_t stride, step; } dd_arr;

typedef struct {     /* the BEM rotor (bem.py, BEMRotor / BEMStage): a_sin, a_cos, kq per element (J*M), the rest per annulus */
    int32_t J, M, n_table, iterations, cold_iterations, _pad;
    double cl_max, cd0, cd_k, eps2, dv_max, amp, inv_2rhoA, two_rhoA;
    const double *r, *s, *a_sin, *a_cos, *kq, *c4, *cD, *w, *K, *S_h, *H_h;
} dd_bem_params;

typedef struct {
    int32_t n, bem, ground, body_drag, body_linear, _pad;
    double k2[3], rate_max[3], kp[3], ki_dt[3], kd_dt[3], ilim[3];
    double t_max, inv_kf, a_up, a_down, w_max, k_f, inv_vloss, ge_c, h_min, c_body[3], c_lin[3], f_off[3];
    const double *mix_T, *mix_M, *Mv, *K, *rT;    /* n, 3 x n, 6 x 3n, 3n x 6, 3 x n */
    const dd_bem_params *bp;                         /* NULL: the linear laws */
} dd_rotor_params;

typedef struct {
    dd_arr q, cmd_q, cmd_thrust, omega, v, wind, p, R, thrust_scale, eta;   /* inputs */
    dd_arr integ, w_prev, rotor_omega, inflow, inflow_ok;                     /* state, updated */
    dd_arr omega_cmd, force_thrust, force_aero, torque, rotor_thrust, rotor_torque;   /* outputs */
    dd_arr xfrc_force, xfrc_torque, sum_thrust, sum_other;  /* written / summed when apply != 0 */
    int32_t ts_per_rotor, apply;
} dd_rotor_io;

#define ROW(a, b, s) ((a).base + (size_t)(b) * (size_t)(a).stride + (size_t)(s) * (size_t)(a).step)

static const int IDX[4][4] = {{0, 1, 2, 3}, {1, 0, 3, 2}, {2, 3, 0, 1}, {3, 2, 1, 0}};
static const double SGN[4][4] = {{1, 1, 1, 1}, {-1, 1, 1, -1}, {-1, -1, 1, 1}, {-1, 1, -1, 1}};

/* np.interp on a strictly increasing table (x inside it: the table's far nodes cover every speed);
 * the outer segments (|1 + s| outside the vortex ring, the common case) are tried first */
static double interp(double x, const double *xp, const double *fp, int n) {
    int lo;
    if (!(x > xp[0])) return fp[0];
    if (!(x < xp[n - 1])) return fp[n - 1];
    if (x >= xp[n - 2]) lo = n - 2;
    else if (x < xp[1]) lo = 0;
    else {
        int hi = n - 2;
        lo = 1;
        while (hi - lo > 1) {
            int mid = (lo + hi) >> 1;
            if (xp[mid] <= x) lo = mid; else hi = mid;
        }
    }
    if (xp[lo] == x) return fp[lo];
    return (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo]) * (x - xp[lo]) + fp[lo];
}

static inline double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* BEMRotor.evaluate: annulus thrust sums A[j] and L = [T, M_r, Q, H]. The element loop runs
 * over flat (annulus, azimuth) arrays so that it vectorises. */
static void bem_evaluate(const dd_bem_params *bp, const double *UT, double Vc, const double *v, double *A, double *L) {
    const int J = bp->J, M = bp->M, JM = J * M;
    const double clm = bp->cl_max, cd0 = bp->cd0, cdk = bp->cd_k;
    const double *as = bp->a_sin, *ac = bp->a_cos, *kq = bp->kq;
    double UP[MAXJ * MAXM], fT[MAXJ * MAXM], fQ[MAXJ * MAXM];
    for (int j = 0; j < J; j++)
        for (int m = 0; m < M; m++) UP[j * M + m] = Vc + v[j];
    for (int e = 0; e < JM; e++) {
        const double ut = UT[e], up = UP[e];
        const double U = sqrt((ut * ut + 1e-24) + up * up);
        const double k = U * kq[e];
        const double cl = clip((as[e] * ut - ac[e] * up) / U, -clm, clm);
        const double cd = cdk * (cl * cl) + cd0;
        fT[e] = k * (cl * ut - cd * up);
        fQ[e] = k * (cl * up + cd * ut);
    }
    double T = 0.0, Mr = 0.0, Q = 0.0, H = 0.0;
    for (int j = 0; j < J; j++) {
        double aj = 0.0, mj = 0.0, qj = 0.0, hj = 0.0;
        for (int m = 0; m < M; m++) {
            const double t = fT[j * M + m], q = fQ[j * M + m];
            aj += t;
            mj += t * bp->s[m];
            qj += q;
            hj += q * bp->s[m];
        }
        A[j] = aj;
        T += aj * bp->w[j];
        Mr += mj * (bp->w[j] * bp->r[j]);
        Q += qj * (bp->w[j] * bp->r[j]);
        H += hj * bp->w[j];
    }
    L[0] = T; L[1] = Mr; L[2] = Q; L[3] = H;
}

/* aero.with_ground_effect(T, aero.rotor_heights(...)): T / (1 - c_ge / h^2), h = max(p_z + (R r_i)_z, h_min) */
static double ground_effect(const dd_rotor_params *P, int i, const double *p, const double *R, double T) {
    const int n = P->n;
    double h = p[2] + (R[6] * P->rT[i] + R[7] * P->rT[n + i] + R[8] * P->rT[2 * n + i]);
    h = fmax(h, P->h_min);
    return T / (1.0 - P->ge_c / (h * h));
}

/* BEMRotor.newton (with .mass_flow): one damped Newton step on every annulus's inflow */
static void bem_newton(const dd_bem_params *bp, double *v, const double *A, double D0, double Vc, double Vp2) {
    const int J = bp->J;
    const double dvm = bp->dv_max;
    double h[MAXJ];
    for (int j = 0; j < J; j++) h[j] = Vc * v[j] / (v[j] * v[j] + bp->eps2);        /* s = V_c / v */
    for (int j = 0; j < J; j++) h[j] = interp(h[j], bp->S_h, bp->H_h, bp->n_table);   /* h(s) */
    for (int j = 0; j < J; j++) {                                                     /* (vectorises) */
        const double vj = v[j], g = fabs(vj) * h[j];
        const double Um = sqrt(Vp2 + g * g), c4 = bp->c4[j];
        const double dv = (A[j] - c4 * (vj * Um)) / (bp->cD[j] * D0 + 1e-9 + c4 * (Um + g));
        v[j] = vj + clip(dv, -dvm, dvm);
    }
}

/* BEMStage.__call__ for one trial: the rotor features Z (6 blocks of n) -> W (body force, moment) */
static void bem_aero(const dd_rotor_params *P, const double *vi, const double *w, const double *ts, int ts_per_rotor,
                     const double *p, const double *R, const double *eta, double *inflow, double *ok,
                     double *Tout, double *Qout, double *W) {
    const dd_bem_params *bp = P->bp;
    const int n = P->n, J = bp->J, M = bp->M;
    double Z[6 * MAXN];
    int iters = bp->iterations;
    if (ok[0] == 0.0) {                                   /* cold start: the uniform momentum guess */
        for (int i = 0; i < n; i++) {
            const double v0 = sqrt(P->k_f * w[i] * w[i] / bp->two_rhoA);   /* BEMRotor.initial_inflow */
            for (int j = 0; j < J; j++) inflow[i * J + j] = v0;
        }
        iters += bp->cold_iterations;
        ok[0] = 1.0;
    }
    for (int i = 0; i < n; i++) {
        const double Om = w[i], vx = vi[i], vy = vi[n + i], Vc = vi[2 * n + i];
        const double Vp2 = vx * vx + vy * vy, Vp = sqrt(Vp2);
        double UT[MAXJ * MAXM], A[MAXJ], L[4] = {0.0, 0.0, 0.0, 0.0};
        for (int j = 0; j < J; j++)
            for (int m = 0; m < M; m++) UT[j * M + m] = Om * bp->r[j] + Vp * bp->s[m];
        double *v = inflow + i * J;
        for (int k = 0; k < iters; k++) {
            bem_evaluate(bp, UT, Vc, v, A, L);
            bem_newton(bp, v, A, Om, Vc, Vp2);
        }
        double T = L[0];
        if (bp->amp > 0.0 && Vc < 0.0) {                  /* vortex-ring fluctuation */
            const double vh2 = fabs(T) * bp->inv_2rhoA + 1e-12;
            const double x1 = Vc / sqrt(vh2) + 1.0;
            const double wv = fmax(1.0 - x1 * x1 - Vp2 / vh2, 0.0);
            T = T * (wv * eta[i] + 1.0);
        }
        if (P->ground) T = ground_effect(P, i, p, R, T);
        const double iv = 1.0 / (Vp + 1e-12), hs = L[3] * iv, ms = L[1] * iv, si = ts[ts_per_rotor ? i : 0];
        Z[i] = T * si;
        Z[n + i] = (hs * vx) * si;
        Z[2 * n + i] = (hs * vy) * si;
        Z[3 * n + i] = (ms * vx) * si;
        Z[4 * n + i] = (ms * vy) * si;
        Z[5 * n + i] = L[2] * si;
        Tout[i] = Z[i];
        Qout[i] = Z[5 * n + i];
    }
    for (int c = 0; c < 6; c++) {
        double acc = 0.0;
        for (int r = 0; r < 6 * n; r++) acc += Z[r] * bp->K[r * 6 + c];
        W[c] = acc;
    }
}

/* AeroStage.__call__ for one trial */
static void linear_aero(const dd_rotor_params *P, const double *vi, const double *w, const double *ts, int ts_per_rotor,
                        const double *p, const double *R, double *Tout, double *W) {
    const int n = P->n;
    double feat[3 * MAXN];
    for (int i = 0; i < n; i++) {
        double loss = 1.0 - fabs(vi[2 * n + i]) * P->inv_vloss;
        double T = (P->k_f * ts[ts_per_rotor ? i : 0]) * (w[i] * w[i]) * fmax(loss, 0.0);
        if (P->ground) T = ground_effect(P, i, p, R, T);
        Tout[i] = T;
        feat[i] = vi[i] * w[i];
        feat[n + i] = vi[n + i] * w[i];
        feat[2 * n + i] = T;
    }
    for (int c = 0; c < 6; c++) {
        double s = 0.0;
        for (int r = 0; r < 3 * n; r++) s += feat[r] * P->K[r * 6 + c];
        W[c] = s;
    }
}

/* One trial b at per-step input row s; q, omega, v, p, R may come from MuJoCo (the period callback). */
static void rotor_trial(const dd_rotor_params *P, const dd_rotor_io *io, int b, int s, const double *q,
                        const double *om, const double *v, const double *p, const double *R) {
    const int n = P->n;
    const double *qd = ROW(io->cmd_q, b, s), *cmdT = ROW(io->cmd_thrust, b, s), *wind = ROW(io->wind, b, s);
    const double *ts = ROW(io->thrust_scale, b, s);
    double *integ = ROW(io->integ, b, 0), *wprev = ROW(io->w_prev, b, 0), *w = ROW(io->rotor_omega, b, 0);
    double *wcmd = ROW(io->omega_cmd, b, 0), *Fth = ROW(io->force_thrust, b, 0), *Fa = ROW(io->force_aero, b, 0);
    double *tq = ROW(io->torque, b, 0), *Tout = ROW(io->rotor_thrust, b, 0);
    /* ---- inner loop */
    double qe[4];
    for (int k = 0; k < 4; k++) {
        double acc = 0.0;
        for (int j = 0; j < 4; j++) acc += SGN[k][j] * q[IDX[k][j]] * qd[j];
        qe[k] = acc;
    }
    double tau[3];
    for (int a = 0; a < 3; a++) {
        double wsp = copysign(P->k2[a], qe[0]) * qe[1 + a];
        wsp = fmin(fmax(wsp, -P->rate_max[a]), P->rate_max[a]);
        double e = wsp - om[a];
        integ[a] = fmin(fmax(integ[a] + P->ki_dt[a] * e, -P->ilim[a]), P->ilim[a]);
        tau[a] = P->kp[a] * e + integ[a] - P->kd_dt[a] * (om[a] - wprev[a]);
    }
    for (int a = 0; a < 3; a++) wprev[a] = om[a];
    const double *mixT = P->mix_T, *mixM = P->mix_M;
    for (int i = 0; i < n; i++) {
        double Ti = cmdT[0] * mixT[i] + (tau[0] * mixM[i] + tau[1] * mixM[n + i] + tau[2] * mixM[2 * n + i]);
        Ti = fmin(fmax(Ti, 0.0), P->t_max);
        wcmd[i] = sqrt(Ti * P->inv_kf);
    }
    /* ---- motors */
    for (int i = 0; i < n; i++) {
        double err = fmin(fmax(wcmd[i], 0.0), P->w_max) - w[i];
        w[i] += err * (P->a_down + (P->a_up - P->a_down) * (err > 0.0 ? 1.0 : 0.0));
    }
    /* ---- hub airspeeds */
    double rel[3] = {v[0] - wind[0], v[1] - wind[1], v[2] - wind[2]}, vb[3], z6[6], vi[3 * MAXN];
    for (int j = 0; j < 3; j++) vb[j] = rel[0] * R[j] + rel[1] * R[3 + j] + rel[2] * R[6 + j];
    z6[0] = vb[0]; z6[1] = vb[1]; z6[2] = vb[2]; z6[3] = om[0]; z6[4] = om[1]; z6[5] = om[2];
    for (int c = 0; c < 3 * n; c++) {
        double acc = 0.0;
        for (int r = 0; r < 6; r++) acc += z6[r] * P->Mv[r * 3 * n + c];
        vi[c] = acc;
    }
    /* ---- aerodynamics */
    double W[6];
    if (P->bp)
        bem_aero(P, vi, w, ts, io->ts_per_rotor, p, R, ROW(io->eta, b, s), ROW(io->inflow, b, 0),
                 ROW(io->inflow_ok, b, 0), Tout, ROW(io->rotor_torque, b, 0), W);
    else
        linear_aero(P, vi, w, ts, io->ts_per_rotor, p, R, Tout, W);
    if (P->body_drag) {
        double sp = sqrt(vb[0] * vb[0] + vb[1] * vb[1] + vb[2] * vb[2]);
        for (int j = 0; j < 3; j++) W[j] -= P->c_body[j] * sp * vb[j];
    }
    if (P->body_linear)
        for (int j = 0; j < 3; j++) W[j] += P->f_off[j] - P->c_lin[j] * vb[j];
    double Tsum = 0.0;
    for (int i = 0; i < n; i++) Tsum += Tout[i];
    for (int i = 0; i < 3; i++) {
        Fth[i] = R[3 * i + 2] * Tsum;
        Fa[i] = R[3 * i] * W[0] + R[3 * i + 1] * W[1] + R[3 * i + 2] * W[2];
        tq[i] = R[3 * i] * W[3] + R[3 * i + 1] * W[4] + R[3 * i + 2] * W[5];
    }
}

/* the wrench into MuJoCo's xfrc_applied row, F_thrust and F_aero onto the outer period's sums */
static void apply_wrench(const dd_rotor_io *io, int b, double *xf, double *xm) {
    const double *Fth = ROW(io->force_thrust, b, 0), *Fa = ROW(io->force_aero, b, 0), *tq = ROW(io->torque, b, 0);
    double *st = ROW(io->sum_thrust, b, 0), *sa = ROW(io->sum_other, b, 0);
    for (int i = 0; i < 3; i++) {
        xf[i] = Fth[i] + Fa[i];
        xm[i] = tq[i];
        st[i] += Fth[i];
        sa[i] += Fa[i];
    }
}

static int check(const dd_rotor_params *P, int B) {
    if (B < 1 || P->n > MAXN || P->n < 1) return -1;
    if (P->bp && (P->bp->J > MAXJ || P->bp->M > MAXM || P->bp->J < 1 || P->bp->M < 1)) return -1;
    return 0;
}

/* One physics step of B trials (the per-step inputs at row 0). With io->apply the wrench is also written
 * to xfrc_* and added to sum_* (the caller's job otherwise). Returns 0, or -1 for bad sizes. */
int dd_rotor_step(int B, const dd_rotor_params *P, const dd_rotor_io *io) {
    if (check(P, B)) return -1;
    for (int b = 0; b < B; b++) {
        rotor_trial(P, io, b, 0, ROW(io->q, b, 0), ROW(io->omega, b, 0), ROW(io->v, b, 0), ROW(io->p, b, 0),
                    ROW(io->R, b, 0));
        if (io->apply) apply_wrench(io, b, ROW(io->xfrc_force, b, 0), ROW(io->xfrc_torque, b, 0));
    }
    return 0;
}

/* ---------------------------------------------------------------------------------------------
 * A whole outer period in MuJoCo's own loop (built with -DDD_WITH_MUJOCO and MuJoCo's headers):
 * installed as mjcb_control, dd_rotor_cb runs the pipeline above inside every mj_step of a
 * Batch.step(nstep = nsub) call, so no Python runs between the physics steps.
 *
 * The trial is d->userdata[0] (QuadSim writes it); its state is read from d (qpos = [p, q],
 * qvel = [v, omega], xmat of body `body`) and the wrench written to d->xfrc_applied. MuJoCo calls
 * the callback at every stage of an RK4 step (4 per step, at t, t+h/2, t+h/2, t+h): the pipeline
 * runs at the first and the wrench is held over the step, as the step-by-step path holds it.
 * The per-step inputs (cmd_q, cmd_thrust, wind, thrust_scale, eta) advance by their `step`. */
#ifdef DD_WITH_MUJOCO
#include <pthread.h>
#include <string.h>
#include <mujoco/mujoco.h>

#define MAXB 65536
static struct {
    pthread_t owner;                /* the thread inside Batch.step: MuJoCo's callback is process-wide */
    int B, nsub, body, active, err;
    const dd_rotor_params *P;
    const dd_rotor_io *io;
    int calls[MAXB];
} G;

int dd_rotor_period_begin(int B, int nsub, int body, const dd_rotor_params *P, const dd_rotor_io *io) {
    if (B > MAXB || nsub < 1 || check(P, B)) return -1;
    G.B = B; G.nsub = nsub; G.body = body; G.P = P; G.io = io;
    memset(G.calls, 0, sizeof(int) * (size_t)B);
    G.err = 0;
    G.owner = pthread_self();
    G.active = 1;
    return 0;
}

void dd_rotor_cb(const mjModel *m, mjData *d) {
    if (!G.active || !pthread_equal(G.owner, pthread_self())) return;   /* another thread's simulation */
    if (m->nuserdata < 1 || m->nq != 7 || m->nv != 6 || m->opt.integrator != mjINT_RK4) { G.err = 1; return; }
    const int b = (int)d->userdata[0];
    if (b < 0 || b >= G.B) { G.err = 2; return; }
    const int c = G.calls[b]++;
    if (c % 4) return;                              /* RK4's later stages: the wrench is held */
    const int s = c / 4;
    if (s >= G.nsub) { G.err = 3; return; }
    rotor_trial(G.P, G.io, b, s, d->qpos + 3, d->qvel + 3, d->qvel, d->qpos, d->xmat + 9 * G.body);
    double *xf = d->xfrc_applied + 6 * G.body;
    apply_wrench(G.io, b, xf, xf + 3);
}

/* Ends the period: 0 if every trial in ids (n_ids of them) ran exactly nsub steps, else an error code. */
int dd_rotor_period_end(const int *ids, int n_ids) {
    G.active = 0;
    if (G.err) return G.err;
    for (int i = 0; i < n_ids; i++)
        if (ids[i] < 0 || ids[i] >= G.B || G.calls[ids[i]] != 4 * G.nsub) return 4;
    return 0;
}
#endif

int dd_rotor_abi_version(void) { return 6; }
