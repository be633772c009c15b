"""The L1 force estimator (baselines.l1_adaptive.TranslationalL1) on the exact samples of
m v' = u + m g_v + f with u held over each period: its filtered estimate converges to f."""

from __future__ import annotations

import numpy as np

from baselines.l1_adaptive import TranslationalL1
from ddbench import GRAVITY

G_V = np.array([0.0, 0.0, -GRAVITY])


def run_estimator(f, Ts: float, T: float, mass=1.5, seed=0, a_v=-5.0, omega_c=10.0):
    """Feed the estimator the exact velocity of m v' = u + m g_v + f under a random held thrust u
    (hover thrust ± 3 N per axis, a new value each period); returns the filtered estimates (N, B, 3)."""
    f = np.atleast_2d(np.asarray(f, float))
    B = f.shape[0]
    rng = np.random.default_rng(seed)
    l1 = TranslationalL1(B, mass, Ts, a_v, omega_c)
    v = np.zeros((B, 3))
    u = np.zeros((B, 3))
    out = []
    for _ in range(round(T / Ts)):
        out.append(l1.update(v, u).copy())
        u = -mass * G_V + rng.uniform(-3.0, 3.0, (B, 3))
        v = v + Ts * (u + mass * G_V + f) / mass        # exact: the acceleration is constant over Ts
    return np.array(out)


def test_l1_estimate_converges_to_a_constant_force_within_one_percent():
    f = np.array([[3.0, -1.0, 2.0], [0.5, 4.0, -6.0]])
    for hz in (30.0, 100.0, 400.0):
        est = run_estimator(f, 1.0 / hz, 3.0)
        # after 10/ω_c = 1 s the LPF has settled: every axis within 1 % of |f|
        late = est[round(1.5 * hz):]
        err = np.abs(late - f[None]).max(axis=(0, 2)) / np.linalg.norm(f, axis=1)
        assert np.all(err < 0.01), (hz, err)


def test_l1_raw_estimate_is_deadbeat_and_sigma_hat_is_the_biased_pwc_input():
    Ts, f = 1.0 / 30.0, np.array([[2.0, -3.0, 1.0]])
    l1 = TranslationalL1(1, 1.2, Ts)
    v, u = np.zeros((1, 3)), np.tile(-1.2 * G_V, (1, 1))
    l1.update(v, u)
    for _ in range(3):
        v = v + Ts * (u + 1.2 * G_V + f) / 1.2
        l1.update(v, u)
        np.testing.assert_allclose(l1.f_hat, f, rtol=1e-9)          # the force of the last period
        np.testing.assert_allclose(l1.sigma_hat, np.exp(-5.0 * Ts) * f, rtol=1e-9)
