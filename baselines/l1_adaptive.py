"""Translational L1-adaptive augmentation of the geometric controller ("translational L1, fully
compensated"), re-implemented from Wu et al. 2023's equations as summarised in REFERENCE §5.2–5.3 (ENU).

Per controller period Ts (the outer period ``dt`` given to ``reset``), with x̃ = v̂ − v (m/s):

    state predictor    v̂⁺ = v̂ + Ts [g_v + (u_applied + σ̂)/m̄ + A_v x̃]
    adaptation (PWC)   Φ⁻¹μ = x̃ · A_v e^{A_v Ts} / (e^{A_v Ts} − 1),   σ̂ = −m̄ Φ⁻¹μ          (N)
    low-pass filter    y⁺ = e^{−ω_c Ts} y + (1 − e^{−ω_c Ts}) σ̂                            (N)
    command            u = u_geometric − y

σ̂ estimates the unmodelled force f on the vehicle (m p̈ = u_applied + m g_v + f). All three axes are
compensated (L1Quad compensates the thrust axis only). m̄ is the vehicle's nominal mass. The moment
channel is not implemented.

u_applied is the controller's own previous command projected on the measured body z axis,
R e3 · clip(u_{t−1}·R e3, 0, T_max) (T_max: vehicle.max_thrust_total, else vehicle.max_thrust) — the
best available estimate of the thrust force that acted over the last period.

Departure from L1Quad: it runs at the inner-loop rate (Ts = 2.5 ms); here L1 runs at the outer rate
(30 Hz: ω_c Ts = 0.33, still stable with the exact exponential filter). The piecewise-constant law then
converges to σ̂ = e^{A_v Ts} f rather than f (steady state of x̃⁺ = (1 + A_v Ts) x̃ + Ts (σ̂ − f)/m̄):
0.846 f at 30 Hz, 0.988 f at 400 Hz; the rest is rejected by the geometric loop.

LPF sign pitfall (REFERENCE §5.3): the filter state is updated as y ← e^{−ω_c Ts} y + (1 − e^{−ω_c Ts}) σ̂
and only the output is negated.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.gains import L1Gains, l1_gains
from ddbench.control.geometric import GeometricController
from ddbench.types import RefSample, State

G_V = np.array([0.0, 0.0, -GRAVITY])


class TranslationalL1:
    """The L1 force estimator: predictor + piecewise-constant adaptation + first-order LPF (batched)."""

    def __init__(self, batch: int, mass: float, Ts: float, a_v: float = -5.0, omega_c: float = 10.0):
        self.m, self.Ts, self.a_v = float(mass), float(Ts), float(a_v)
        e = np.exp(a_v * Ts)
        self.gain = a_v * e / (e - 1.0)                 # Φ⁻¹μ = gain · x̃   (1/s)
        self.lpf_decay = float(np.exp(-omega_c * Ts))
        self.v_hat = np.zeros((batch, 3))
        self.x_tilde = np.zeros((batch, 3))
        self.sigma_hat = np.zeros((batch, 3))          # raw adaptive estimate (N)
        self.filtered = np.zeros((batch, 3))           # LPF(σ̂) (N)
        self._started = False

    def update(self, v: np.ndarray, f_applied: np.ndarray) -> np.ndarray:
        """Advance one period with the measured velocity v (B, 3) and the force f_applied (B, 3) that acted
        over the last period; returns LPF(σ̂) (B, 3), N."""
        if self._started:
            self.v_hat = self.v_hat + self.Ts * (
                G_V + (f_applied + self.sigma_hat) / self.m + self.a_v * self.x_tilde
            )
        else:
            self.v_hat = np.array(v, dtype=float)
            self._started = True
        self.x_tilde = self.v_hat - v
        self.sigma_hat = -self.m * self.gain * self.x_tilde
        self.filtered = self.lpf_decay * self.filtered + (1.0 - self.lpf_decay) * self.sigma_hat
        return self.filtered


class L1AdaptiveController(GeometricController):
    """Geometric baseline + translational L1 (name ``l1``); gains: kp, kv, mass, a_v, omega_c."""

    name: ClassVar[str] = "l1"
    uses_model: ClassVar[bool] = False
    label: ClassVar[str] = "translational L1, fully compensated"

    def _gains(self, preset: str, gains: dict[str, Any]) -> L1Gains:
        return l1_gains(preset, who=f"controller '{self.name}'", **gains)

    def reset(self, batch: int, vehicle, dt: float) -> None:
        super().reset(batch, vehicle, dt)
        tmax = getattr(vehicle, "max_thrust_total", None)
        if tmax is None:
            tmax = getattr(vehicle, "max_thrust", None)     # ddbench.sim.vehicle.Vehicle's name for it
        self.max_thrust = float(tmax) if tmax is not None else np.inf
        self.l1 = TranslationalL1(self._batch, self.mass, self.dt, self.g.a_v, self.g.omega_c)
        self.u_prev = np.zeros((self._batch, 3))

    def applied_force(self, est: State) -> np.ndarray:
        """R e3 · clip(u_{t−1}·R e3, 0, T_max): the previous command along the measured body z axis."""
        z = est.rotation()[:, :, 2]
        thrust = np.clip(np.einsum("bi,bi->b", self.u_prev, z), 0.0, self.max_thrust)
        return z * thrust[:, None]

    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        u_b = self.baseline(est, ref)
        comp = self.l1.update(est.v, self.applied_force(est))
        u = u_b - comp
        self.u_prev = u
        return u

    def diagnostics(self) -> dict[str, np.ndarray]:
        if self._batch is None:
            return {}
        f = self.l1.filtered
        return {
            "sigma_hat": np.linalg.norm(f, axis=1),
            "sigma_hat_x": f[:, 0].copy(),
            "sigma_hat_y": f[:, 1].copy(),
            "sigma_hat_z": f[:, 2].copy(),
        }
