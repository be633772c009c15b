"""Online last-layer adaptation: Ĥ = âᵀ φ with â updated in flight from the measured residual.

One definition for every user of it: the ``adaptive-basis`` controller (the composite law, which also reads
the tracking error) and :class:`OnlineAdaptedModel`, which wraps any residual model for ``adapt = "rls"`` or
``"kalman"`` (prediction error only) so that DM-AC, or any model controller, flies the adapted estimate.

Bases (``adapt_basis``, chosen explicitly per method and recorded; :data:`ADAPT_BASES`):

* ``output``, for any model: the model's own output, normalised by the weight, and a constant,

      φ_t = [ Ĥ_model,t / (m g) ; 1 ] ∈ R⁴,     â ∈ R^{4×3},   â_0 = [m g I₃ ; 0]   (Ĥ_0 = Ĥ_model);

* ``features``, for a model that exposes its last linear layer
  (:meth:`~ddbench.models.base.ResidualModel.feature_layer`: ridge, SN-DNN, GPT, and any model with a
  linear head): φ_t ∈ R^k its features (last one 1) and â_0 = W its trained weights (k×3, N), so that

      Ĥ_t,j = Ĥ_model,t,j + φ_tᵀ (â_t − â_0)        for every horizon step j               (N)

  — the learned last layer is re-estimated in flight; the part of Ĥ not linear in φ (a linear-head DDPM's
  diffusion part) is kept as it is, and the correction learned on the first step is applied to the horizon.

Measurement. The residual of the previous period, y_{t−1} = u_{t−1} − m̄ â_t (N), the H of paper eq. 3 that the
runner logs, paired with that period's basis φ_{t−1}; e = y_{t−1} − r_{t−1} − â_{t−1}ᵀ φ_{t−1} (N) is the
prediction error (r = Ĥ_model,1 − φᵀ â_0, the part held fixed; 0 for ``output``).
The gain matrix P (k×k) is shared by the three axes. Per kind, one step of the outer period dt:

* ``rls``: recursive least squares with exponential forgetting f = exp(−dt / T_f) (memory T_f, s):
  K = P φ / (f + φᵀ P φ),  â += K eᵀ,  P = (P − K φᵀ P) / f.
* ``kalman``: a random-walk Kalman filter on â (process noise Q, measurement noise R):
  P += Q dt I,  K = P φ / (φᵀ P φ + R),  â += K eᵀ,  P −= K φᵀ P.
* ``composite``: the continuous law of the Neural-Fly family (O'Connell et al. 2022), Euler-integrated,
  with the tracking error s (m/s) of DM-AC's sliding variable (signs for m̄ ṡ + Λ s = Ĥ − H):
  â' = −λ (â − â_0) + P φ eᵀ / R − P φ sᵀ / R_s,   P' = −2 λ P + Q I − P φ φᵀ P / R.

In every kind P's eigenvalues are clipped to [1e-9, p_max] (a bounded gain). Units: â, e, y (N); φ (1);
``rls``: P (N², up to the scale of P0), T_f (s); ``kalman``: P (N²), Q (N²/s), R (N²); ``composite``: P (N²),
R (N² s), R_s (N m), Q (N²/s), λ (1/s). Defaults (:data:`ADAPT_DEFAULTS`) are fixed from these units — an
adaptation faster than the position loop and slower than the sample — not tuned on a task.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ddbench import GRAVITY
from ddbench.errors import UserError
from ddbench.models.base import exposes_features, no_feature_layer
from ddbench.models.reference import measured_residual_slices
from ddbench.types import Context

ADAPT_KINDS = ("none", "rls", "kalman")
ADAPT_BASES = ("output", "features")
#: gains per kind and their defaults (module docstring)
ADAPT_DEFAULTS: dict[str, dict[str, float]] = {
    "rls": {"T_f": 2.0, "P0": 25.0, "p_max": 100.0},
    "kalman": {"Q": 1.0, "R": 1.0, "P0": 25.0, "p_max": 100.0},
    "composite": {"lam": 0.1, "R": 1.0, "R_s": 10.0, "Q": 1.0, "P0": 25.0, "p_max": 100.0},
}


def check_adapt(kind: str, where: str = "adapt") -> str:
    """``kind`` if it is one of :data:`ADAPT_KINDS`; a one-line UserError otherwise."""
    if kind not in ADAPT_KINDS:
        raise UserError(f"{where}: unknown adaptation {kind!r}; expected one of {', '.join(ADAPT_KINDS)}")
    return kind


def check_adapt_basis(name: str, where: str = "adapt_basis") -> str:
    """``name`` if it is one of :data:`ADAPT_BASES`; a one-line UserError otherwise."""
    if name not in ADAPT_BASES:
        raise UserError(f"{where}: unknown basis {name!r}; expected one of {', '.join(ADAPT_BASES)}")
    return name


def basis(h_model: np.ndarray, weight: float) -> np.ndarray:
    """(B, 4) φ = [Ĥ_model / (m g), 1] of a (B, 3) model estimate (N) and the weight m g (N)."""
    return np.concatenate([h_model / weight, np.ones((len(h_model), 1))], axis=1)


def output_basis_prior(weight: float) -> np.ndarray:
    """(4, 3) â_0 = [m g I₃ ; 0] of the ``output`` basis: φ_tᵀ â_0 = Ĥ_model."""
    return np.vstack([weight * np.eye(3), np.zeros((1, 3))])


class LastLayerAdapter:
    """â (B, k, 3) and P (B, k, k) of ``batch`` trials, updated by one of the kinds above, starting from
    the prior ``a0`` (k, 3) (N): :func:`output_basis_prior` or a model's trained last layer."""

    def __init__(self, kind: str, batch: int, a0: np.ndarray, dt: float, **gains: Any):
        if kind not in ADAPT_DEFAULTS:
            raise UserError(f"adaptation: unknown kind {kind!r}; expected one of {', '.join(ADAPT_DEFAULTS)}")
        unknown = set(gains) - set(ADAPT_DEFAULTS[kind])
        if unknown:
            raise UserError(f"adaptation {kind}: unknown gain(s) {sorted(unknown)}; "
                            f"allowed: {sorted(ADAPT_DEFAULTS[kind])}")
        self.g = {**ADAPT_DEFAULTS[kind], **{k: float(v) for k, v in gains.items()}}
        for k, v in self.g.items():
            if not (np.isfinite(v) and (v > 0 or (k == "lam" and v >= 0))):
                raise UserError(f"adaptation {kind}: {k} must be a positive number (got {v})")
        self.kind, self.dt = kind, float(dt)
        self.a0 = np.array(a0, dtype=float)
        k = self.a0.shape[0]
        self.a_hat = np.broadcast_to(self.a0, (batch, k, 3)).copy()
        self.P = np.broadcast_to(self.g["P0"] * np.eye(k), (batch, k, k)).copy()
        self.pred_err = np.zeros(batch)              # ‖e‖ of the last update, N

    def predict(self, phi: np.ndarray) -> np.ndarray:
        """(B, 3) âᵀ φ (N)."""
        return np.einsum("bk,bkj->bj", phi, self.a_hat)

    def update(self, phi_prev: np.ndarray, y_prev: np.ndarray, phi: np.ndarray | None = None,
               s: np.ndarray | None = None) -> None:
        """One step from the previous period's basis and measured residual (and, ``composite``, the
        current basis and tracking error)."""
        g, dt, P = self.g, self.dt, self.P
        e = y_prev - self.predict(phi_prev)                                            # (B, 3) N
        self.pred_err = np.linalg.norm(e, axis=1)
        Pphi = np.einsum("bkl,bl->bk", P, phi_prev)
        if self.kind == "composite":
            Pphi_now = np.einsum("bkl,bl->bk", P, phi)
            da = (-g["lam"] * (self.a_hat - self.a0) + Pphi[:, :, None] * e[:, None, :] / g["R"]
                  - Pphi_now[:, :, None] * s[:, None, :] / g["R_s"])
            dP = (-2.0 * g["lam"] * P + g["Q"] * np.eye(P.shape[1]) - Pphi[:, :, None] * Pphi[:, None, :] / g["R"])
            self.a_hat = self.a_hat + dt * da
            P = P + dt * dP
        else:
            if self.kind == "kalman":
                P = P + g["Q"] * dt * np.eye(P.shape[1])
                Pphi = np.einsum("bkl,bl->bk", P, phi_prev)
                den = np.einsum("bk,bk->b", phi_prev, Pphi) + g["R"]
                f = 1.0
            else:
                f = float(np.exp(-dt / g["T_f"]))
                den = f + np.einsum("bk,bk->b", phi_prev, Pphi)
            K = Pphi / den[:, None]                                                    # (B, k)
            self.a_hat = self.a_hat + K[:, :, None] * e[:, None, :]
            P = (P - K[:, :, None] * Pphi[:, None, :]) / f
        P = 0.5 * (P + np.transpose(P, (0, 2, 1)))
        w, V = np.linalg.eigh(P)
        self.P = np.einsum("bij,bj,bkj->bik", V, np.clip(w, 1e-9, g["p_max"]), V)


class OnlineAdaptedModel:
    """A residual model whose estimate is adapted in flight (``adapt = "rls" | "kalman"`` over the basis
    ``adapt_basis``; module doc).

    Its :meth:`predict` updates the adapter with the previous query's basis and the residual measured
    since (from the condition's a_t and u_{t−1}, as the ``indi`` reference reads them), then returns the
    adapted estimate for every horizon step. State belongs to one flight: it restarts whenever the
    condition's u_{t−1} is zero for every trial (the first step of a flight) or the batch changes. It adapts
    only when queried every outer step (``reuse = 1``); ``eval prediction`` scores the wrapped model
    unadapted (a log is not a flight). ``basis = "features"`` on a model without a feature layer is a
    one-line UserError (no fallback to ``output``)."""

    def __init__(self, model, kind: str, dt: float, mass: float, basis: str = "output", **gains: Any):
        self.model, self.kind, self.dt, self.mass, self.gains = model, kind, float(dt), float(mass), gains
        self.basis = check_adapt_basis(basis)
        name = getattr(model, "name", type(model).__name__)
        if basis == "features" and not exposes_features(type(model)):
            raise UserError(f"adapt_basis features: {no_feature_layer(name)}")
        self.weight = self.mass * GRAVITY
        self.output_prior = output_basis_prior(self.weight)
        self.adapter: LastLayerAdapter | None = None
        self._prev: tuple[np.ndarray, np.ndarray | float] | None = None     # (φ_{t−1}, r_{t−1})
        LastLayerAdapter(kind, 1, self.output_prior, dt, **gains)          # bad gains: one line, before flying

    def __getattr__(self, name):                 # everything else is the wrapped model's
        return getattr(self.model, name)

    def _measured(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        a_sl, u_sl = measured_residual_slices(getattr(self.model, "features", None),
                                              getattr(self.model, "cond_dim", ctx.cond.shape[1]),
                                              f"adapt {self.kind} over {getattr(self.model, 'name', 'model')}")
        m_bar = ctx.m_bar if ctx.m_bar is not None else self.mass
        return ctx.cond[:, u_sl], ctx.cond[:, u_sl] - m_bar * ctx.cond[:, a_sl]

    def _layer(self, ctx: Context, out: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | float]:
        """(φ_t, â_0, r_t): the basis, its prior and the part of Ĥ_1 held fixed (0 for ``output``)."""
        if self.basis == "output":
            return basis(out[:, 0], self.weight), self.output_prior, 0.0
        phi, W = self.model.feature_layer(ctx)
        return phi, W, out[:, 0] - phi @ W

    def predict(self, ctx: Context) -> np.ndarray:
        out = np.asarray(self.model.predict(ctx), dtype=float)        # (B, horizon, 3)
        B = out.shape[0]
        u_prev, y_prev = self._measured(ctx)
        phi, a0, r = self._layer(ctx, out)
        if self.adapter is None or self.adapter.a_hat.shape[0] != B or not np.any(u_prev):
            self.adapter = LastLayerAdapter(self.kind, B, a0, self.dt, **self.gains)
            self._prev = None
        if self._prev is not None:
            phi_prev, r_prev = self._prev
            self.adapter.update(phi_prev, y_prev - r_prev)
        self._prev = (phi, r)
        if self.basis == "features":             # Ĥ_j + φ_tᵀ (â − â_0) for every horizon step j
            return out + self.adapter.predict(phi)[:, None] - (phi @ self.adapter.a0)[:, None]
        first = self.adapter.predict(phi)
        return np.stack([first] + [self.adapter.predict(basis(out[:, k], self.weight))
                                   for k in range(1, out.shape[1])], axis=1)
