"""The residual force H of paper eq. 3 and the previous-command shift used by model windows.

    H_t = u_t - m_bar · p̈_t            (N, world ENU)

u_t is the world-frame thrust force command R·[0, 0, T] (N), p̈_t the estimated acceleration
(m/s², kinematic, gravity *not* included) and m_bar the nominal mass (kg). Gravity is therefore
inside H: at hover H ≈ (0, 0, m·g).

    u_prev_t = u_{t-1},  u_prev_0 = 0   (paper §II-B; never the current u — that would leak the label)
"""

from __future__ import annotations

import numpy as np

from ddbench import GRAVITY
from ddbench.errors import DataError


def residual(u: np.ndarray, a: np.ndarray, m_bar: float) -> np.ndarray:
    """H = u - m_bar · a for (T, 3) arrays u (N) and a (m/s²); m_bar in kg (> 0)."""
    u = np.asarray(u, dtype=float)
    a = np.asarray(a, dtype=float)
    if u.shape != a.shape or u.shape[-1:] != (3,):
        raise DataError(f"residual: u and a must both have shape (T, 3); got {u.shape} and {a.shape}")
    if not (np.isfinite(m_bar) and m_bar > 0):
        raise DataError(f"residual: m_bar must be a positive mass in kg (got {m_bar})")
    return u - float(m_bar) * a


def unexplained_force(log) -> np.ndarray:
    """(T, 3) F_t = m̄ g ẑ − H_t (N, world): the force that moves the vehicle beyond its thrust and its
    nominal weight (drag, wind, payload, thrust-model and mass errors), from a flight log's own H and m̄.
    With H = u − m̄ a_{t+1} it is m̄ (a_{t+1} + g ẑ) − u_t; an imported log whose H is a logged force column
    (``H_source``) gives that force. One definition for ``ddbench calibrate`` and ``check sim-to-real``."""

    return np.array([0.0, 0.0, float(log.m_bar) * GRAVITY]) - log.vec("H")


def true_residual(mass: np.ndarray, true_a: np.ndarray, f_aero: np.ndarray, m_bar: float) -> np.ndarray:
    """The residual the simulator applies, from its own force terms (N, world):

        H* = (m − m̄)·p̈_true − m·g_v − f_aero

    with m the true mass (kg, (…,) or (…, 1)), p̈_true the true acceleration and f_aero the
    aerodynamic + disturbance force over the same physics period. Since m·p̈_true = f_thrust + m·g_v +
    f_aero, H* = f_thrust − m̄·p̈_true: paper eq. 3 with the realised thrust force in place of u.
    """

    m = np.asarray(mass, dtype=float)
    if m.ndim == np.ndim(true_a) - 1:
        m = m[..., None]
    g_v = np.array([0.0, 0.0, -GRAVITY])
    return (m - float(m_bar)) * np.asarray(true_a, dtype=float) - m * g_v - np.asarray(f_aero, dtype=float)


def same_step_residual(u_last: np.ndarray, f_thrust: np.ndarray, f_other: np.ndarray, mass: np.ndarray,
                       m_bar: float) -> np.ndarray:
    """The residual at the state the controller sees now (N, world), from the simulator's forces:

        p̈_now = (f_thrust + f_other)/m + g_v,     H_now = u_last − m̄·p̈_now

    f_thrust, f_other (B, 3): the thrust and every other force of the latest physics step
    (:meth:`ddbench.sim.sim.QuadSim.forces_now`), m (B,) the true mass incl. payload, u_last (B, 3) the
    command those forces realise (R [0, 0, T] of the previous period). With m̄ = m this is
    m·g·ẑ − f_other + (u_last − f_thrust): weight, aerodynamics and the thrust not realised. It is what
    the same-step ``oracle`` reads (:mod:`ddbench.models.reference`) and the log column ``H_now``.
    """

    m = np.asarray(mass, dtype=float)[..., None]
    a_now = (np.asarray(f_thrust, dtype=float) + np.asarray(f_other, dtype=float)) / m
    a_now[..., 2] -= GRAVITY
    return np.asarray(u_last, dtype=float) - float(m_bar) * a_now


def next_step(a: np.ndarray) -> np.ndarray:
    """a_next: row t holds a[t+1]; the last row repeats a[T-1]. Shape preserved.

    The simulator's logs pair the command u_t with the acceleration it produces, â_{t+1}
    (``H_t = u_t - m_bar·â_{t+1}``, :mod:`ddbench.eval.closed_loop`); importers do the same.
    """
    a = np.asarray(a, dtype=float)
    out = np.empty_like(a)
    out[:-1] = a[1:]
    out[-1:] = a[-1:]
    return out


def previous(u: np.ndarray) -> np.ndarray:
    """u_prev: row t holds u[t-1]; row 0 is zero. Shape preserved."""
    u = np.asarray(u, dtype=float)
    out = np.zeros_like(u)
    out[1:] = u[:-1]
    return out
