"""Paper eq. 3 on simulated flights: H = u − m̄ p̈ = (m − m̄) p̈ − m g_v − f_a."""

import numpy as np

from ddbench import GRAVITY
from ddbench.control.pid import PIDController
from ddbench.eval.closed_loop import FlightSpec, fly

G_V = np.array([0.0, 0.0, -GRAVITY])


def _flight(scenario="nominal", payload=0.3):
    res = fly(FlightSpec(trajectory="line-xy", speed=0.5, payload=payload, wind="breeze", scenario=scenario),
              PIDController(), None, [7])
    return res.logs[0]


def test_true_residual_equals_eq3_to_1e_6():
    log = _flight()
    m, m_bar = log.df["mass"].to_numpy()[:, None], log.m_bar
    a, f_thrust, f_aero = log.vec("true_a"), log.vec("f_thrust"), log.vec("f_aero")
    lhs = f_thrust - m_bar * a                        # u − m̄ p̈ with the applied thrust and true p̈
    rhs = (m - m_bar) * a - m * G_V - f_aero          # (m − m̄) p̈ − m g_v − f_a
    assert np.max(np.abs(lhs - rhs)) <= 1e-6 * np.max(np.abs(rhs))
    assert np.allclose(log.vec("H_true"), rhs, atol=1e-9)
    assert abs(np.median(rhs[:, 2]) - m.mean() * GRAVITY) < 0.5   # H_z carries the weight (m̄ = 1)


def test_logged_residual_is_within_estimator_noise():
    log = _flight()
    H, u, a_true = log.vec("H"), log.vec("u"), log.vec("true_a")
    # H_t = u_t − m̄ â_{t+1}; the true p̈ of the same period is true_a_t: the gap is the estimator's error
    err = H - (u - log.m_bar * a_true)
    rms = np.sqrt(np.mean(err[:-1] ** 2, axis=0))
    assert np.all(rms > 1e-4), "nominal sensing is noisy"
    assert np.all(rms < 0.15), rms                    # accelerometer-aided Kalman, sigma 0.05 m/s^2
    ideal = _flight("ideal")
    err_i = ideal.vec("H") - (ideal.vec("u") - ideal.m_bar * ideal.vec("true_a"))
    assert np.max(np.abs(err_i[:-1])) < 1e-3          # exact sensing: exact residual


def test_u_prev_is_previous_u_and_zero_first():
    log = _flight()
    u, up = log.vec("u"), log.vec("u_prev")
    assert np.all(up[0] == 0) and np.allclose(up[1:], u[:-1])
