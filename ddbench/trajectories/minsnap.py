"""Closed-form unconstrained minimum-snap polynomials (Richter, Bry & Roy 2016; as in
ethz-asl/mav_trajectory_generation with N = 10 coefficients).

Each segment i (duration T_i) is a degree-9 polynomial in the normalised time tau = t / T_i in [0, 1]:

    p_i(tau) = sum_{k=0..9} c_ik tau^k,        d^j p / dt^j = T_i^-j d^j p / dtau^j.

A segment is fixed by the 5 derivatives (orders 0..4: position, velocity, acceleration, jerk, snap) at
each of its two ends, c_i = A^-1 [d_start; d_end] (A: 10x10 end-point derivative map in tau).
Sharing those derivatives between neighbouring segments makes p ... snap continuous at every join.

Cost (integral of squared snap, units m^2 s^-7):

    J = sum_i int_0^T_i |p_i''''(t)|^2 dt = sum_i T_i^-7 dtau_i^T A^-T Qtau A^-1 dtau_i,
    dtau = diag(T_i^j) d   (physical derivatives d in m, m/s, m/s^2, ...).

Vertex constraints: the first and last vertex fix all derivatives (position given, orders 1..4 = 0,
i.e. at rest); interior vertices fix position only. With d = [d_F; d_P] (fixed; free) and the assembled
cost matrix R, the optimum is the closed form  d_P* = -R_PP^-1 R_PF d_F.
"""

from __future__ import annotations

from math import factorial

import numpy as np
from scipy import linalg

#: Number of polynomial coefficients per segment (degree 9).
N_COEFF = 10
#: Derivative orders fixed at a vertex by the segment parameterisation (0..4 = position..snap).
N_DERIV = N_COEFF // 2
#: Order of the minimised derivative (4 = snap).
MIN_ORDER = 4


def _endpoint_matrix() -> np.ndarray:
    """A (10, 10): rows 0..4 = d^j/dtau^j of tau^k at tau=0, rows 5..9 the same at tau=1."""
    A = np.zeros((N_COEFF, N_COEFF))
    for j in range(N_DERIV):
        A[j, j] = factorial(j)
        for k in range(j, N_COEFF):
            A[N_DERIV + j, k] = factorial(k) / factorial(k - j)
    return A


def _cost_matrix_tau(order: int = MIN_ORDER) -> np.ndarray:
    """Qtau (10, 10): int_0^1 (d^r p/dtau^r)^2 dtau = c^T Qtau c, r = ``order``."""
    Q = np.zeros((N_COEFF, N_COEFF))
    for k in range(order, N_COEFF):
        for m in range(order, N_COEFF):
            ck = factorial(k) / factorial(k - order)
            cm = factorial(m) / factorial(m - order)
            Q[k, m] = ck * cm / (k + m - 2 * order + 1)
    return Q


A_TAU = _endpoint_matrix()
A_TAU_INV = np.linalg.inv(A_TAU)
Q_TAU = _cost_matrix_tau()
#: Cost of a unit-duration segment in terms of its 10 end-point derivatives (tau units).
M_TAU = A_TAU_INV.T @ Q_TAU @ A_TAU_INV


def solve_minsnap(waypoints: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Minimum-snap coefficients through ``waypoints`` (W, D) with segment ``times`` (W-1,) in s.

    Returns tau-domain coefficients c (W-1, 10, D): segment i is p_i(tau) = sum_k c[i, k] tau^k with
    tau = (t - t_i) / T_i. Starts and ends at rest (orders 1..4 zero), passes every waypoint.
    """
    wp = np.asarray(waypoints, dtype=float)
    T = np.asarray(times, dtype=float)
    if wp.ndim != 2 or wp.shape[0] < 2:
        raise ValueError(f"waypoints must be (W>=2, D), got shape {wp.shape}")
    if T.shape != (wp.shape[0] - 1,) or not np.all(np.isfinite(T)) or np.any(T <= 0):
        raise ValueError(f"times must be {wp.shape[0] - 1} positive finite numbers, got {T}")
    W, D = wp.shape
    S = W - 1
    # Solve with times normalised to a mean of 1 for conditioning; the tau-domain coefficients of a
    # uniformly time-scaled solution are identical (the optimum is invariant under t -> k t).
    Tn = T / T.mean()
    n = N_DERIV * W
    R = np.zeros((n, n))
    j = np.arange(N_DERIV)
    for i in range(S):
        scale = np.concatenate([Tn[i] ** j, Tn[i] ** j])
        Ri = (Tn[i] ** -(2 * MIN_ORDER - 1)) * (scale[:, None] * M_TAU * scale[None, :])
        sl = slice(N_DERIV * i, N_DERIV * (i + 2))
        R[sl, sl] += Ri
    d = np.zeros((n, D))
    d[np.arange(W) * N_DERIV] = wp                     # positions at every vertex
    fixed = np.zeros(n, dtype=bool)
    fixed[np.arange(W) * N_DERIV] = True
    fixed[:N_DERIV] = True                             # start: all derivatives (zero above order 0)
    fixed[-N_DERIV:] = True                            # end: at rest
    free = ~fixed
    if free.any():
        R_pp = R[np.ix_(free, free)]
        R_pf = R[np.ix_(free, fixed)]
        d[free] = linalg.solve(R_pp, -R_pf @ d[fixed], assume_a="pos")
    coeffs = np.empty((S, N_COEFF, D))
    for i in range(S):
        scale = np.concatenate([Tn[i] ** j, Tn[i] ** j])
        dtau = scale[:, None] * d[N_DERIV * i: N_DERIV * (i + 2)]
        coeffs[i] = A_TAU_INV @ dtau
    return coeffs


def snap_cost(coeffs: np.ndarray, times: np.ndarray) -> float:
    """J = sum_i int_0^T_i |p_i''''(t)|^2 dt (m^2 s^-7) of tau-domain ``coeffs`` (S, 10, D)."""
    T = np.asarray(times, dtype=float)
    per = np.einsum("skd,kl,sld->s", coeffs, Q_TAU, coeffs)
    return float(np.sum(per * T ** -(2 * MIN_ORDER - 1)))


def derivative_tables(coeffs: np.ndarray, times: np.ndarray, n_orders: int = N_DERIV) -> np.ndarray:
    """E (S, n_orders, 10, D) with d^j p_i/dt^j (tau) = sum_m tau^m E[i, j, m] (physical units).

    E[i, j, m] = c_i,(m+j) (m+j)!/m! T_i^-j; precomputed so evaluation is one small matrix product.
    """
    S, K, D = coeffs.shape
    T = np.asarray(times, dtype=float)
    E = np.zeros((S, n_orders, K, D))
    for jj in range(n_orders):
        for m in range(K - jj):
            E[:, jj, m] = coeffs[:, m + jj] * (factorial(m + jj) / factorial(m)) * T[:, None] ** -jj
    return E
