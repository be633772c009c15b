"""The DroneDiffusion sliding family over any residual model: DM-AC, DM-SMC, DM-RC (paper §II-D, App. B–C).

Sliding variable (eq. 8), e_p = p − p_d (m), ė_p = ṗ − ṗ_d (m/s):

    s = ė_p + Φ e_p                                                        (m/s)

Force command (world frame, N), Ĥ the residual estimate of eq. 3 (H = u − m̄ p̈):

    DM-AC  (eq. 9):   u = −Λ s + m̄ (p̈_d − Φ ė_p) + Ĥ − σ̂ · s/√(‖s‖² + ϖ),   σ̂' = ‖s‖ − ν σ̂,  σ̂(0) > 0
    DM-SMC (eq. 16):  u = −Λ s + m̄ (p̈_d − Φ ė_p) + Ĥ                 closed loop m̄ ṡ + Λ s = Ĥ − H
    DM-RC  (App. C):  u = −Λ s + m̄ (p̈_d − Φ ė_p) + Ĥ − σ_m · s/√(‖s‖² + ϖ)

σ̂ integration (preset ``paper``, ``integrator="exact"``): ‖s‖ is held over each controller period dt, so
σ̂_k = e^{−ν dt} σ̂_{k−1} + (1 − e^{−ν dt}) ‖s_k‖ / ν — exact for the zero-order hold, and unconditionally
stable. Following Algorithm 1 (s → σ̂ → u) step k updates σ̂ with the current s before it enters u; the
first command after ``reset`` uses σ̂(0). ``integrator="euler"`` (preset ``reference-code``) uses
σ̂ += h (‖s‖ − ν σ̂) with h = min(dt, adapt_dt_max), like the public code.

Gravity: H contains −m g_v, so the law has no explicit gravity term — the model (and σ̂) must supply it,
exactly as in the paper. With no model (``h_hat is None``) Ĥ = 0; the option ``gravity_feedforward=True``
then adds m_v g ẑ (m_v the vehicle's nominal mass) so that "AC without a model" can hover. It is ignored
whenever a model estimate is given.

Safety: σ̂ stays finite for finite s (the exact update is a convex blend of σ̂ and ‖s‖/ν); ``sigma_max``
and ``u_max`` optionally cap σ̂ (N) and ‖u‖ (N). Gains: see :mod:`ddbench.control.gains`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.base import Controller, check_reset
from ddbench.control.gains import DEFAULT_PRESET, SlidingGains, sliding_gains
from ddbench.control.spec import sliding_per_kg
from ddbench.errors import UserError
from ddbench.types import RefSample, State, row_norm

E3 = np.array([0.0, 0.0, 1.0])


def broadcast_ref(ref: RefSample, batch: int) -> RefSample:
    """The reference with (B, 3) arrays (a (3,) reference is shared by every trial)."""
    if np.ndim(ref.p) == 1:
        return ref.broadcast(batch)
    return ref


def check_h_hat(h_hat: Any, batch: int, who: str) -> np.ndarray:
    """``h_hat`` as a (B, 3) float array; UserError naming the shape otherwise."""
    h = np.asarray(h_hat, dtype=float)
    if h.shape == (3,):
        h = np.broadcast_to(h, (batch, 3))
    if h.shape != (batch, 3):
        raise UserError(f"{who}: h_hat must have shape ({batch}, 3) (N, world frame), got {h.shape}")
    return h


def clip_norm(u: np.ndarray, u_max: float | None) -> np.ndarray:
    """Scale rows of u (B, 3) down to ‖u‖ ≤ u_max."""
    if u_max is None:
        return u
    n = row_norm(u, keepdims=True)
    return u * np.minimum(1.0, u_max / np.maximum(n, 1e-12))


class SlidingController(Controller):
    """Shared law of the sliding family; subclasses choose the robust term k·switch(s)."""

    name: ClassVar[str] = "sliding"
    uses_model: ClassVar[bool] = True

    def __init__(self, preset: str = DEFAULT_PRESET, **gains: Any):
        super().__init__(preset, **gains)
        self.g: SlidingGains = sliding_gains(preset, who=f"controller '{self.name}'", **gains)
        #: Λ (N·s/m) and Φ (1/s) per axis: the preset's, or from the vehicle's spec at :meth:`reset`
        self.Lambda = None if self.g.Lambda is None else np.asarray(self.g.Lambda)
        self.Phi = None if self.g.Phi is None else np.asarray(self.g.Phi)
        self._batch: int | None = None

    @property
    def m_bar(self) -> float | None:
        """Nominal mass m̄ (kg) of the law: the gain ``m_bar`` when set, else the mass of the (nominal)
        vehicle given to :meth:`reset` (None before it); the runner logs H = u − m̄ p̈ with it."""
        return self.g.m_bar if self.g.m_bar is not None else getattr(self, "vehicle_mass", None)

    # ---- contract -----------------------------------------------------------------------------
    def reset(self, batch: int, vehicle, dt: float) -> None:
        check_reset(f"controller '{self.name}'", batch, dt)
        self._batch = int(batch)
        self.dt = float(dt)
        self.vehicle_mass = float(vehicle.mass)
        phi, lam = sliding_per_kg(vehicle.position_loop)
        self.Phi = phi if self.g.Phi is None else np.asarray(self.g.Phi)
        self.Lambda = self.m_bar * lam if self.g.Lambda is None else np.asarray(self.g.Lambda)
        self._s = np.zeros((self._batch, 3))
        self._reset_robust()

    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        if self._batch is None:
            raise UserError(f"controller '{self.name}': call reset(batch, vehicle, dt) before command()")
        B = self._batch
        if est.p.shape != (B, 3):
            raise UserError(f"controller '{self.name}': state batch {est.p.shape} differs from reset batch {B}")
        ref = broadcast_ref(ref, B)
        e = est.p - ref.p
        de = est.v - ref.v
        s = de + self.Phi * e
        self._s = s
        u = -self.Lambda * s + self.m_bar * (ref.a - self.Phi * de)
        if h_hat is None:
            if self.g.gravity_feedforward:
                u = u + self.vehicle_mass * GRAVITY * E3
        else:
            u = u + check_h_hat(h_hat, B, f"controller '{self.name}'")
        u = u - self._robust_term(s)
        return clip_norm(u, self.g.u_max)

    def diagnostics(self) -> dict[str, np.ndarray]:
        return {"s_norm": row_norm(self._s)} if self._batch else {}

    # ---- robust term --------------------------------------------------------------------------
    def _reset_robust(self) -> None:
        pass

    def _robust_term(self, s: np.ndarray) -> np.ndarray:
        return np.zeros_like(s)

    def _switch(self, s: np.ndarray, per_axis: bool) -> np.ndarray:
        """Smooth s/√(‖s‖² + ϖ) or boundary-layer sat(s/φ) (vector form; per axis when ``per_axis``)."""
        if per_axis:
            if self.g.switch == "smooth":
                return s / np.sqrt(s * s + self.g.varpi)
            return np.clip(s / self.g.boundary, -1.0, 1.0)
        n = row_norm(s, keepdims=True)
        if self.g.switch == "smooth":
            return s / np.sqrt(n * n + self.g.varpi)
        return s / np.maximum(n, self.g.boundary)


class SlidingModeController(SlidingController):
    """DM-SMC (paper eq. 16): u = −Λ s + m̄ (p̈_d − Φ ė_p) + Ĥ; steady ‖e_p‖ ≤ σ_m / (λ_min(Λ) λ_min(Φ))."""

    name: ClassVar[str] = "smc"


class RobustController(SlidingController):
    """DM-RC: DM-SMC plus a fixed robust term −σ_m s/√(‖s‖² + ϖ) (gain ``sigma_m``, N)."""

    name: ClassVar[str] = "rc"

    def _robust_term(self, s: np.ndarray) -> np.ndarray:
        return self.g.sigma_m * self._switch(s, per_axis=False)

    def diagnostics(self) -> dict[str, np.ndarray]:
        d = super().diagnostics()
        if self._batch:
            d["sigma_hat"] = np.full(self._batch, self.g.sigma_m)
        return d


class AdaptiveController(SlidingController):
    """DM-AC (paper eq. 9): adaptive robust gain σ̂' = ‖s‖ − ν σ̂ (per axis: σ̂_i' = |s_i| − ν σ̂_i)."""

    name: ClassVar[str] = "ac"

    def _reset_robust(self) -> None:
        shape = (self._batch, 3) if self.g.per_axis else (self._batch,)
        self.sigma_hat = np.full(shape, self.g.sigma0)
        self._started = False

    def _adapt(self, s: np.ndarray) -> None:
        drive = np.abs(s) if self.g.per_axis else row_norm(s)
        h = self.dt if self.g.adapt_dt_max is None else min(self.dt, self.g.adapt_dt_max)
        nu = self.g.nu
        if self.g.integrator == "exact":
            decay = np.exp(-nu * h)
            sig = decay * self.sigma_hat + (1.0 - decay) * drive / nu
        else:
            sig = self.sigma_hat + h * (drive - nu * self.sigma_hat)
        sig = np.maximum(sig, self.g.sigma_floor)
        if self.g.sigma_max is not None:
            sig = np.minimum(sig, self.g.sigma_max)
        self.sigma_hat = sig

    def _robust_term(self, s: np.ndarray) -> np.ndarray:
        if self._started:
            self._adapt(s)
        self._started = True
        sig = self.sigma_hat if self.g.per_axis else self.sigma_hat[:, None]
        return sig * self._switch(s, per_axis=self.g.per_axis)

    def diagnostics(self) -> dict[str, np.ndarray]:
        d = super().diagnostics()
        if not self._batch:
            return d
        if self.g.per_axis:
            d["sigma_hat"] = row_norm(self.sigma_hat)
            for i, ax in enumerate("xyz"):
                d[f"sigma_hat_{ax}"] = self.sigma_hat[:, i].copy()
        else:
            d["sigma_hat"] = self.sigma_hat.copy()
        return d
