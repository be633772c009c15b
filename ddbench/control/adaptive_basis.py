"""Learned-basis adaptive control: DM-AC with a residual Ĥ = φ(x)ᵀ â whose last layer â adapts online.

The family of Neural-Fly (O'Connell et al., Science Robotics 2022): a basis φ learned offline across
conditions, a linear last layer â adapted in flight by a composite law (tracking error and prediction
error), with forgetting and a bounded adaptation gain. Here the basis is the residual model's own
output, normalised, and a constant:

    φ_t = [ Ĥ_model,t / (m_v g) ; 1 ]  ∈ R⁴         (Ĥ_model,t: the model's estimate, N; m_v g ẑ without one)
    Ĥ_t = â_tᵀ φ_t                     (N),   â ∈ R^{4×3},   â_0 = [m_v g I₃ ; 0]   (so Ĥ_0 = Ĥ_model)

so that any registered model (a learned one trained across winds, ``ridge``, ``indi``, ``nominal``, or none)
is a basis, and â can rescale it per axis and add the offset it misses. A network's hidden layer as the
basis is ``adapt = "rls" | "kalman"`` with ``adapt_basis = "features"`` over DM-AC (:mod:`ddbench.models.online`);
this controller keeps the output basis, which needs no feature layer and also serves ``nominal`` or no model.

Law. The force command is DM-AC's (:mod:`ddbench.control.sliding`, eq. 9) with Ĥ_t in place of the model's:

    u = −Λ s + m̄ (p̈_d − Φ ė_p) + Ĥ_t − σ̂ s/√(‖s‖² + ϖ),     s = ė_p + Φ e_p                 (N)

and the closed loop is m̄ ṡ + Λ s = Ĥ − H (+ the robust term). Composite adaptation, with the measured
residual of the previous period y_{t−1} = u_{t−1} − m̄ â_t (u the realised thrust vector R [0, 0, T], the same
H the runner logs) and its basis φ_{t−1}:

    â' = −λ (â − â_0) − P φ (φᵀ â − y)ᵀ / R − P φ sᵀ / R_s
    P' = −2 λ P + Q I − P φ φᵀ P / R,          P ≤ p_max I  (eigenvalues clipped: a bounded gain)

integrated with one Euler step of the outer period dt (the prediction-error term with φ_{t−1}, y_{t−1};
the tracking term with the current φ_t, s_t). Units: â (N), φ (1), P (N²), R (N² s), R_s (N m),
Q (N²/s), λ (1/s).

Stability (sketch, the standard composite-adaptation argument, Slotine & Li 1989): with H = aᵀφ + ε and
ã = â − a, V = ½ m̄ sᵀ s + ½ tr(ãᵀ P⁻¹ ã) gives V' = −sᵀ Λ s − tr(ãᵀ φ φᵀ ã) / R − λ tr(ãᵀ P⁻¹ ã) + … terms
in ε, λ a and Q, so s and ã are uniformly ultimately bounded when φ is bounded (it is: the model's output is
finite and normalised) and P stays between positive bounds (Q > 0 keeps it from vanishing; p_max caps it).
The robust term σ̂ of DM-AC is kept unchanged.

The update is :class:`ddbench.models.online.LastLayerAdapter`'s ``composite`` kind (one definition with the
``adapt = "rls" | "kalman"`` wrappers of any model). Gains (``params`` of a task method, ``--gain`` of
``fly``): ``lam`` 0.1 1/s, ``R`` 1.0 N² s, ``R_s`` 10 N m, ``Q`` 1.0 N²/s, ``P0`` 25 N² (a prior of ±5 N on
each weight), ``p_max`` 100 N². They are fixed once from the units above (adaptation time constant R / P ≈
0.04–0.1 s on the prediction error, slower than the sample, faster than the position loop), not tuned on a
task.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.control.attitude import force_to_attitude
from ddbench.control.gains import DEFAULT_PRESET
from ddbench.control.sliding import E3, AdaptiveController, broadcast_ref, check_h_hat
from ddbench.errors import UserError
from ddbench.models.online import ADAPT_DEFAULTS, LastLayerAdapter, basis, output_basis_prior
from ddbench.types import RefSample, State, body_z


class AdaptiveBasisController(AdaptiveController):
    """DM-AC over Ĥ = φᵀ â with â adapted online by the composite law (module docstring)."""

    name: ClassVar[str] = "adaptive-basis"

    def __init__(self, preset: str = DEFAULT_PRESET, **gains: Any):
        adapt = {k: gains.pop(k) for k in list(gains) if k in ADAPT_DEFAULTS["composite"]}
        super().__init__(preset, **gains)
        self.adapt = adapt
        LastLayerAdapter("composite", 1, output_basis_prior(1.0), 1.0, **adapt)          # bad gains: one line, before flying
        self.gains.update(adapt)

    def reset(self, batch: int, vehicle, dt: float) -> None:
        super().reset(batch, vehicle, dt)
        self.vehicle = vehicle
        self.weight = float(self.vehicle_mass * GRAVITY)
        self.adapter = LastLayerAdapter("composite", self._batch, output_basis_prior(self.weight), self.dt,
                                        **self.adapt)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None     # (φ_{t−1}, realised u_{t−1})

    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        B = self._batch
        if B is None:
            raise UserError("controller 'adaptive-basis': call reset(batch, vehicle, dt) before command()")
        h_model = (np.broadcast_to(self.weight * E3, (B, 3)) if h_hat is None
                   else check_h_hat(h_hat, B, "controller 'adaptive-basis'"))
        phi = basis(np.asarray(h_model, float), self.weight)
        r = broadcast_ref(ref, B)
        s = (est.v - r.v) + self.Phi * (est.p - r.p)
        if self._prev is not None:
            phi_prev, u_prev = self._prev
            self.adapter.update(phi_prev, u_prev - self.m_bar * est.a, phi, s)
        u = super().command(t, est, ref, self.adapter.predict(phi))
        T, _ = force_to_attitude(u, r.yaw, self.vehicle.max_thrust, self.vehicle.max_tilt_rad)
        self._prev = (phi, body_z(est.q) * T[:, None])                          # u = R [0, 0, T], R measured
        return u

    def diagnostics(self) -> dict[str, np.ndarray]:
        d = super().diagnostics()
        if self._batch:
            d["adapt_pred_err_n"] = self.adapter.pred_err.copy()
            d["adapt_offset_n"] = np.linalg.norm(self.adapter.a_hat[:, 3, :], axis=1)
        return d
