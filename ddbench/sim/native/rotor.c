/* The rotor pipeline of one physics step — inner loop, motors, aerodynamics — for B trials in one
 * call (see ../native_rotor.py). The same equations as inner_loop.py, motors.py and aero.py, in the
 * same order, in double precision (results equal the numpy stages to rounding; tested):
 *
 * inner loop:  q_e = q^{-1} (x) q_des;  w_sp = clip(2 K_att sign(q_e,w) q_e,xyz, +-w_max);
 *              e = w_sp - w;  I = clip(I + K_i dt e, +-I_lim);  tau = K_p e + I - K_d/dt (w - w_prev);
 *              T_i = clip(T mix_T,i + (tau . mix_M)_i, 0, T_max);  w_cmd,i = sqrt(T_i / k_f)
 * motors:      w_i += (clip(w_cmd,i, 0, w_max) - w_i)(a_down + (a_up - a_down)[err > 0])
 * aero:        v_b = R^T (v - wind);  v_hub = [v_b, Omega] Mv;  T_i = k_f s_i w_i^2 max(1 - |v_z,i|/V_loss, 0)
 *              [/(1 - c_ge / h_i^2), h_i = max(p_z + R[2,:] r_i, h_min)];
 *              W = [w_i v_x,i, w_i v_y,i, T_i] K  [- c_body |v_b| v_b on the force];
 *              F_thrust = R e_z sum_i T_i,  F_aero = R W_force,  torque = R W_moment.
 *
 * Arrays are double, row r of trial b at base + b*stride (strides in doubles, so MuJoCo's views of
 * qpos / qvel / xmat are read in place). */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#define MAXN 16

static const int IDX[4][4] = {{0, 1, 2, 3}, {1, 0, 3, 2}, {2, 3, 0, 1}, {3, 2, 1, 0}};
static const double SGN[4][4] = {{1, 1, 1, 1}, {-1, 1, 1, -1}, {-1, -1, 1, 1}, {-1, 1, -1, 1}};

static inline double clampd(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* Parameter block P (doubles), n rotors:
 *   0..2 k2, 3 rate_max(3) ..5, 6..8 kp, 9..11 ki_dt, 12..14 kd_dt, 15..17 ilim,
 *   18 t_max, 19 inv_kf, 20 a_up, 21 a_down, 22 w_max, 23 k_f, 24 inv_vloss, 25 ground, 26 ge_c,
 *   27 h_min, 28 body_drag, 29..31 c_body, then mix_T (n), mix_M (3 x n), Mv (6 x 3n), K (3n x 6),
 *   rT (3 x n). */
enum { P_K2 = 0, P_RMAX = 3, P_KP = 6, P_KI = 9, P_KD = 12, P_ILIM = 15, P_TMAX = 18, P_INVKF = 19,
       P_AUP = 20, P_ADOWN = 21, P_WMAX = 22, P_KF = 23, P_INVVL = 24, P_GROUND = 25, P_GEC = 26,
       P_HMIN = 27, P_BODY = 28, P_CBODY = 29, P_END = 32 };

/* One trial: the state q, omega, v, p, R; the commands qd, cmdT, the wind and the thrust scale ts;
 * the rotor state integ, wprev, w (updated); the outputs wcmd, Fth, Fa, tq, Tout. */
static void rotor_trial(int n, const double *P, int ts_per_rotor, const double *q, const double *qd,
                        const double *cmdT, const double *om, const double *v, const double *wind,
                        const double *p, const double *R, const double *ts, double *integ, double *wprev,
                        double *w, double *wcmd, double *Fth, double *Fa, double *tq, double *Tout) {
    const double *mixT = P + P_END, *mixM = mixT + n, *Mv = mixM + 3 * n, *K = Mv + 6 * 3 * n, *rT = K + 3 * n * 6;
    {
        /* ---- inner loop */
        double qe[4];
        for (int k = 0; k < 4; k++) {
            double s = 0.0;
            for (int j = 0; j < 4; j++) s += SGN[k][j] * q[IDX[k][j]] * qd[j];
            qe[k] = s;
        }
        double tau[3];
        for (int a = 0; a < 3; a++) {
            double wsp = copysign(P[P_K2 + a], qe[0]) * qe[1 + a];
            wsp = fmin(fmax(wsp, -P[P_RMAX + a]), P[P_RMAX + a]);
            double e = wsp - om[a];
            integ[a] = fmin(fmax(integ[a] + P[P_KI + a] * e, -P[P_ILIM + a]), P[P_ILIM + a]);
            tau[a] = P[P_KP + a] * e + integ[a] - P[P_KD + a] * (om[a] - wprev[a]);
        }
        for (int a = 0; a < 3; a++) wprev[a] = om[a];
        for (int i = 0; i < n; i++) {
            double Ti = cmdT[0] * mixT[i] + (tau[0] * mixM[i] + tau[1] * mixM[n + i] + tau[2] * mixM[2 * n + i]);
            Ti = fmin(fmax(Ti, 0.0), P[P_TMAX]);
            wcmd[i] = sqrt(Ti * P[P_INVKF]);
        }
        /* ---- motors */
        const double a_up = P[P_AUP], a_down = P[P_ADOWN];
        for (int i = 0; i < n; i++) {
            double err = fmin(fmax(wcmd[i], 0.0), P[P_WMAX]) - w[i];
            w[i] += err * (a_down + (a_up - a_down) * (err > 0.0 ? 1.0 : 0.0));
        }
        /* ---- aerodynamics */
        double rel[3] = {v[0] - wind[0], v[1] - wind[1], v[2] - wind[2]}, vb[3], z6[6];
        for (int j = 0; j < 3; j++) vb[j] = rel[0] * R[j] + rel[1] * R[3 + j] + rel[2] * R[6 + j];
        z6[0] = vb[0]; z6[1] = vb[1]; z6[2] = vb[2]; z6[3] = om[0]; z6[4] = om[1]; z6[5] = om[2];
        double vi[3 * MAXN], feat[3 * MAXN];
        for (int c = 0; c < 3 * n; c++) {
            double s = 0.0;
            for (int r = 0; r < 6; r++) s += z6[r] * Mv[r * 3 * n + c];
            vi[c] = s;
        }
        double Tsum = 0.0;
        for (int i = 0; i < n; i++) {
            double loss = 1.0 - fabs(vi[2 * n + i]) * P[P_INVVL];
            double T = (P[P_KF] * ts[ts_per_rotor ? i : 0]) * (w[i] * w[i]) * fmax(loss, 0.0);
            if (P[P_GROUND] != 0.0) {
                double h = p[2] + (R[6] * rT[i] + R[7] * rT[n + i] + R[8] * rT[2 * n + i]);
                h = fmax(h, P[P_HMIN]);
                T = T / (1.0 - P[P_GEC] / (h * h));
            }
            Tout[i] = T;
            feat[i] = vi[i] * w[i];
            feat[n + i] = vi[n + i] * w[i];
            feat[2 * n + i] = T;
            Tsum += T;
        }
        double W[6];
        for (int c = 0; c < 6; c++) {
            double s = 0.0;
            for (int r = 0; r < 3 * n; r++) s += feat[r] * K[r * 6 + c];
            W[c] = s;
        }
        if (P[P_BODY] != 0.0) {
            double sp = sqrt(vb[0] * vb[0] + vb[1] * vb[1] + vb[2] * vb[2]);
            for (int j = 0; j < 3; j++) W[j] -= P[P_CBODY + j] * sp * vb[j];
        }
        for (int i = 0; i < 3; i++) {
            Fth[i] = R[3 * i + 2] * Tsum;
            Fa[i] = R[3 * i] * W[0] + R[3 * i + 1] * W[1] + R[3 * i + 2] * W[2];
            tq[i] = R[3 * i] * W[3] + R[3 * i + 1] * W[4] + R[3 * i + 2] * W[5];
        }
    }
}

/* ptr[]: 0 q, 1 cmd_q, 2 cmd_thrust, 3 omega, 4 v, 5 wind, 6 p, 7 R, 8 thrust_scale, 9 integ,
 *        10 w_prev, 11 rotor_omega, 12 omega_cmd (out), 13 force_thrust (out), 14 force_aero (out),
 *        15 torque (out), 16 rotor_thrust (out)
 *        17 xfrc force (in/out), 18 xfrc torque, 19 sum_thrust (B, 3), 20 sum_other (B, 3)
 * stride[]: row strides in doubles of the same arrays; stride[21] = 1 if thrust_scale is per rotor.
 * With apply != 0 the wrench is also written to MuJoCo's xfrc_applied (force = F_thrust + F_aero,
 * torque) and F_thrust, F_aero are added to the outer period's sums — the caller's job otherwise.
 * Returns 0, or -1 for too many rotors. */
int dd_rotor_step(int B, int n, const double *P, const int64_t *ptr, const int64_t *stride, int apply) {
    if (n > MAXN || n < 1) return -1;
    const int ts_per_rotor = (int)stride[21];
    for (int b = 0; b < B; b++) {
#define ROW(i) ((double *)(intptr_t)ptr[i] + (size_t)b * (size_t)stride[i])
        double *Fth = ROW(13), *Fa = ROW(14), *tq = ROW(15);
        rotor_trial(n, P, ts_per_rotor, ROW(0), ROW(1), ROW(2), ROW(3), ROW(4), ROW(5), ROW(6), ROW(7), ROW(8),
                    ROW(9), ROW(10), ROW(11), ROW(12), Fth, Fa, tq, ROW(16));
#undef ROW
        if (apply) {
            double *xf = (double *)(intptr_t)ptr[17] + (size_t)b * (size_t)stride[17];
            double *xm = (double *)(intptr_t)ptr[18] + (size_t)b * (size_t)stride[18];
            double *st = (double *)(intptr_t)ptr[19] + (size_t)b * (size_t)stride[19];
            double *sa = (double *)(intptr_t)ptr[20] + (size_t)b * (size_t)stride[20];
            for (int i = 0; i < 3; i++) {
                xf[i] = Fth[i] + Fa[i];
                xm[i] = tq[i];
                st[i] += Fth[i];
                sa[i] += Fa[i];
            }
        }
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
 * Per-step inputs (slots 1 cmd_q, 2 cmd_thrust, 5 wind, 8 thrust_scale) are stacked per physics
 * step: row of trial b at step s at ptr + b*stride + s*sstride (sstride 0: the same every step). */
#ifdef DD_WITH_MUJOCO
#include <pthread.h>
#include <string.h>
#include <mujoco/mujoco.h>

#define MAXB 65536
static struct {
    pthread_t owner;                /* the thread inside Batch.step: MuJoCo's callback is process-wide */
    int B, n, nsub, body, active, err;
    const double *P;
    const int64_t *ptr, *stride, *sstride;
    int calls[MAXB];
} G;

int dd_rotor_period_begin(int B, int n, int nsub, int body, const double *P, const int64_t *ptr,
                          const int64_t *stride, const int64_t *sstride) {
    if (B < 1 || B > MAXB || n > MAXN || n < 1 || nsub < 1) return -1;
    G.B = B; G.n = n; G.nsub = nsub; G.body = body; G.P = P;
    G.ptr = ptr; G.stride = stride; G.sstride = sstride;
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
#define ROW(i) ((double *)(intptr_t)G.ptr[i] + (size_t)b * (size_t)G.stride[i] + (size_t)s * (size_t)G.sstride[i])
    double *Fth = ROW(13), *Fa = ROW(14), *tq = ROW(15), *st = ROW(19), *sa = ROW(20);
    rotor_trial(G.n, G.P, (int)G.stride[21], d->qpos + 3, ROW(1), ROW(2), d->qvel + 3, d->qvel, ROW(5), d->qpos,
                d->xmat + 9 * G.body, ROW(8), ROW(9), ROW(10), ROW(11), ROW(12), Fth, Fa, tq, ROW(16));
#undef ROW
    double *xf = d->xfrc_applied + 6 * G.body;
    for (int i = 0; i < 3; i++) {
        xf[i] = Fth[i] + Fa[i];
        xf[3 + i] = tq[i];
        st[i] += Fth[i];
        sa[i] += Fa[i];
    }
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

int dd_rotor_abi_version(void) { return 4; }
