"""Reference residual models: the bounds every learned model sits between.

Registered like any model (same contract, checkpoints, ``--json``), so that every table can show how
far a learned model sits between "knows nothing" and "knows the true residual" (H = u − m̄·p̈, N,
world ENU; paper eq. 3). m̄ (kg) is the nominal mass the training logs' residual was computed with
(flight metadata ``m_bar``).

* ``nominal``  Ĥ = m̄·g·ẑ — what "no model" means physically (a vehicle of mass m̄ hovering).
  ``zero`` (Ĥ = 0) is off by the whole weight, ≈ 15 N on the Iris.
* ``indi``     Ĥ_t = u_{t−1} − m̄·â_t — no parameters: the residual of the last period, read off the
  condition (incremental / INDI-style persistence); held constant over the horizon.
* ``ridge``    ridge regression of H_{t..t+h−1} on exactly the condition the learned models see,
  (ζ_t, u_{t−1}) standardised with the dataset normaliser, intercept unpenalised:
  W = (X̃ᵀX̃ + αI)⁻¹ X̃ᵀỸ on centred X̃, Ỹ; α chosen by K-fold cross-validation over whole flights
  (contiguous time blocks when there are fewer than 3 training flights) from :data:`RIDGE_ALPHAS`.
  On the first row of each flight u_{−1} = 0 means "no previous command", not "zero thrust": the map
  reads it as the training mean (normalised 0), in fit and predict alike (:meth:`RidgeModel.design`);
  otherwise one 16 N outlier per flight would tilt the map and its first prediction would extrapolate.
* ``oracle``   (simulation only) the residual the simulator applies *now*, at the state the controller
  sees: H_now = u_{k−1} − m̄·p̈_now with p̈_now = (f_thrust + f_other)/m + g_v from the latest physics
  step's true forces, the true mass m (payload included) and the thrust the last command actually
  produced (:func:`ddbench.data.residual.same_step_residual`; log column ``H_now``). It reads
  ``Context.h_true``: scoring a log, ``H_oracle`` = u − m̄·p̈_true over the window's horizon (it knows
  the coming command: a bound, not a model). Contexts without truth (imported logs) are refused.
* ``oracle-delayed`` the same bound one outer period late: in closed loop the latest *completed*
  period's u − m̄·p̈_true (its mean acceleration), held over the horizon — the persistence estimate with
  perfect sensing (the ``oracle`` of earlier versions). Offline it reads ``H_oracle`` like ``oracle``.

Both oracles take degradations for the model-sensitivity ladder (:mod:`ddbench.eval.ladder`,
closed loop): ``noise_n`` σ (N, white Gaussian per axis and query, from the flight's seeded stream),
``delay`` (outer periods of age, closed loop only) and ``shrink`` s, Ĥ = m̄·g·ẑ + s·(H − m̄·g·ẑ):
s = 0 is ``nominal``, s = 1 the oracle. m̄: the flight's nominal mass (``Context.m_bar``, set by the
closed-loop runner and by ``eval prediction`` from the logs), else the training logs' ``m_bar``.
(``H_true`` in a log is the force-term residual f_thrust − m̄·p̈_true, which misses u − f_thrust:
the thrust a weak motor does not deliver.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ddbench import GRAVITY
from ddbench.data.features import FEATURES, FeatureSpec
from ddbench.errors import DataError, UserError
from ddbench.io import atomic_path
from ddbench.metrics.errors import first_step_rmse
from ddbench.models.base import FitReport, ResidualModel
from ddbench.types import Context

#: Candidate ridge penalties (standardised features and targets, sklearn's ``alpha`` convention).
RIDGE_ALPHAS = tuple(float(a) for a in np.logspace(-3, 5, 17))
#: Model names that are references, not learned models (reports use this to tell them apart).
REFERENCE_MODELS = frozenset({"nominal", "indi", "ridge", "oracle", "oracle-delayed", "zero", "mean"})


def training_m_bar(data) -> float:
    """The nominal mass m̄ (kg) of a dataset's residual labels (flight metadata ``m_bar``), one value."""
    vals = {round(float(f["m_bar"]), 9) for f in getattr(data, "flights", []) if "m_bar" in f}
    if len(vals) > 1:
        raise DataError(f"training flights disagree on m_bar ({', '.join(map(str, sorted(vals)))} kg): "
                        "residual labels with different nominal masses cannot share one model")
    if not vals:
        raise DataError("training flights carry no m_bar metadata (the nominal mass of H = u - m_bar a)")
    return vals.pop()


class ParameterFree(ResidualModel):
    """A reference with nothing to learn or save (zero, mean, nominal, indi, oracle): ``fit`` takes the
    normaliser, the checkpoint holds ``model.json`` only, training does not depend on the seed."""

    seed_dependent: ClassVar[bool] = False
    #: nothing is learned from the flights (m̄ and the normaliser only): a task flies it once, in every
    #: training-set block of a report (:func:`ddbench.eval.task.learns_from_data`)
    learns_from_data: ClassVar[bool] = False

    def fit(self, data, progress=None) -> FitReport:
        self.check_data(data)
        self.norm = data.norm
        return FitReport(self.name, self.preset)

    def _save_weights(self, directory: Path) -> None:
        pass

    def _load_weights(self, directory: Path) -> None:
        pass


class _MassReference(ParameterFree):
    """Shared part of the physics references: m̄ given, else read from the training logs at fit (a given
    m̄ is never overwritten); at predict the flight's own m̄ (``Context.m_bar``) wins when it is set."""

    def __init__(self, horizon: int = 16, preset: str = "tiny", m_bar: float | None = None, **config: Any):
        super().__init__(horizon=horizon, preset=preset, **config)
        if m_bar is not None and not (np.isfinite(m_bar) and m_bar > 0):
            raise UserError(f"{self.name}: m_bar must be a positive mass in kg (got {m_bar})")
        self.m_bar = None if m_bar is None else float(m_bar)
        if self.m_bar is not None:
            self.config["m_bar"] = self.m_bar

    def _fit_mass(self, data) -> None:
        if self.m_bar is None:
            self.m_bar = training_m_bar(data)
            self.config["m_bar"] = self.m_bar

    def fit(self, data, progress=None) -> FitReport:
        report = super().fit(data, progress)
        self._fit_mass(data)
        if len(data.val):
            report.val_rmse = first_step_rmse(self.predict(data.val.context()), data.val.target)
        return report

    def nominal_mass(self, ctx: Context) -> float:
        """m̄ (kg) for this query: the flight's (``ctx.m_bar``) when given, else the model's."""
        return float(ctx.m_bar) if ctx.m_bar is not None else self.m_bar

    def _hold(self, h: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(h, dtype=float)[:, None], self.horizon, axis=1)


class NominalModel(_MassReference):
    """Ĥ = m̄·g·ẑ over the whole horizon (N)."""

    name = "nominal"

    def predict(self, ctx: Context) -> np.ndarray:
        self.check_context(ctx)
        out = np.zeros((ctx.batch, self.horizon, 3))
        out[..., 2] = self.nominal_mass(ctx) * GRAVITY
        return out


def measured_residual_slices(features: dict | None, cond_dim: int, who: str | None = None) -> tuple[slice, slice]:
    """The condition columns of â_t and u_{t−1} (current step) for a model's feature list (None: the
    paper's (p, v, a, u_prev)): what H_{t−1} = u_{t−1} − m̄ â_t is read from. UserError naming the
    valid features when the list lacks them."""
    if features is None:
        return slice(6, 9), slice(9, 12)

    spec = FeatureSpec.from_dict(features)
    IndiModel.check_features(spec, who)
    return spec.slice_of("a", cond_dim), spec.slice_of("u_prev", cond_dim)


class IndiModel(_MassReference):
    """Ĥ_t = u_{t−1} − m̄·â_t (N), from the condition's a and u_prev; held over the horizon.

    Any feature list that holds ``a`` and ``u_prev`` works (their current-step columns are located
    in it, history or not); one without them is refused before any data is read
    (:meth:`check_features`)."""

    name = "indi"
    #: the features it reads; every list passed to ``train --features`` must hold them
    required_features: ClassVar[tuple[str, ...]] = ("a", "u_prev")

    @classmethod
    def check_features(cls, spec, who: str | None = None) -> None:
        """UserError (one line, exit 2) unless ``spec`` (a FeatureSpec) holds a and u_prev (``who``: what
        reads them, default this model)."""

        missing = [n for n in cls.required_features if n not in spec.names]
        if missing:
            raise UserError(f"--features {','.join(spec.names)}: {who or f'model {cls.name!r}'} reads "
                            f"{' and '.join(cls.required_features)} (H = u_prev - m_bar * a), which the list lacks "
                            f"({', '.join(missing)}); give a feature list that includes "
                            f"{','.join(cls.required_features)} (valid features: {', '.join(FEATURES)})")

    def fit(self, data, progress=None) -> FitReport:
        feats = getattr(data, "features", None)
        if feats is not None:
            self.check_features(FeatureSpec.from_dict(feats))
        return super().fit(data, progress)

    def _slices(self) -> tuple[slice, slice]:
        return measured_residual_slices(self.features, self.cond_dim)

    def predict(self, ctx: Context) -> np.ndarray:
        self.check_context(ctx)
        c = ctx.cond
        a, u = self._slices()
        return self._hold(c[:, u] - self.nominal_mass(ctx) * c[:, a])


class OracleModel(_MassReference):
    """Ĥ = H_now, the simulator's residual at the state the controller sees (``Context.h_true``, N),
    optionally degraded (``noise_n``, ``delay``, ``shrink``); simulation only."""

    name = "oracle"
    #: the closed-loop runner and ``eval prediction`` supply ``Context.h_true`` to such models
    requires_truth: ClassVar[bool] = True
    #: which truth the closed-loop runner hands over: "same-step" (H_now) or "delayed" (last period's)
    truth_timing: ClassVar[str] = "same-step"

    def __init__(self, horizon: int = 16, preset: str = "tiny", m_bar: float | None = None,
                 noise_n: float = 0.0, delay: int = 0, shrink: float = 1.0, **config: Any):
        super().__init__(horizon=horizon, preset=preset, m_bar=m_bar, **config)
        for key, val, ok, want in (("noise_n", noise_n, lambda v: v >= 0, "a standard deviation >= 0 N"),
                                   ("delay", delay, lambda v: v >= 0 and float(v).is_integer(),
                                    "a whole number of outer periods >= 0"),
                                   ("shrink", shrink, lambda v: v >= 0, "a factor >= 0")):
            if not (np.isfinite(val) and ok(val)):
                raise UserError(f"{self.name}: {key} must be {want} (got {val})")
        self.noise_n, self.delay, self.shrink = float(noise_n), int(delay), float(shrink)
        self.config.update(noise_n=self.noise_n, delay=self.delay, shrink=self.shrink)
        self._queue: list[np.ndarray] = []

    def fit(self, data, progress=None) -> FitReport:
        """Nothing to learn; windows carry no truth, so there is no validation score (NaN)."""
        report = ParameterFree.fit(self, data, progress)
        self._fit_mass(data)
        return report

    def seed(self, seed: int) -> None:
        """A new flight: the noise stream restarts from ``seed`` and the delay line empties."""
        super().seed(seed)
        self._queue = []

    def _delayed(self, h: np.ndarray) -> np.ndarray:
        """The truth ``delay`` queries old (the oldest available during the first ``delay`` queries)."""
        if self.delay == 0:
            return h
        if self._queue and self._queue[-1].shape != h.shape:
            self._queue = []
        self._queue.append(h.copy())
        del self._queue[:-(self.delay + 1)]
        return self._queue[0]

    def predict(self, ctx: Context) -> np.ndarray:
        self.check_context(ctx)
        if ctx.h_true is None:
            raise DataError(f"{self.name}: needs the simulator's true residual (H_oracle), which only "
                            "simulated flights have; it is a reference bound, not usable on imported logs")
        h = np.asarray(ctx.h_true, dtype=float)
        out = h[:, :self.horizon].copy() if h.ndim == 3 else self._hold(self._delayed(h))
        if self.shrink != 1.0:
            hover = np.array([0.0, 0.0, self.nominal_mass(ctx) * GRAVITY])
            out = hover + self.shrink * (out - hover)
        if self.noise_n > 0:
            out = out + self.noise_n * self._rng.standard_normal(out.shape)
        return out


class DelayedOracleModel(OracleModel):
    """The oracle one outer period late: the latest completed period's u − m̄·p̈_true, held (N)."""

    name = "oracle-delayed"
    truth_timing: ClassVar[str] = "delayed"


def ridge_solve(X: np.ndarray, Y: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Ridge with an unpenalised intercept: min ‖Y − XW − b‖² + α‖W‖² -> (W (d, k), b (k,))."""
    return _ridge_from_moments(*_moments(X, Y), alpha)


def _moments(X: np.ndarray, Y: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(n, Σx, Σy, XᵀX, XᵀY): what a ridge fit needs, additive over rows (folds subtract theirs)."""
    return len(X), X.sum(0), Y.sum(0), X.T @ X, X.T @ Y


def _ridge_from_moments(n, sx, sy, xx, xy, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """W = (X̃ᵀX̃ + αI)⁻¹ X̃ᵀỸ with X̃ᵀX̃ = XᵀX − n x̄x̄ᵀ, X̃ᵀỸ = XᵀY − n x̄ȳᵀ; b = ȳ − x̄W."""
    xm, ym = sx / n, sy / n
    W = np.linalg.solve(xx - n * np.outer(xm, xm) + alpha * np.eye(len(xm)), xy - n * np.outer(xm, ym))
    return W, ym - xm @ W


def _folds(flight: np.ndarray, step: np.ndarray, k: int = 5) -> np.ndarray:
    """Fold id per row: whole flights when there are >= 3, else contiguous time blocks per flight."""
    flights = np.unique(flight)
    if len(flights) >= 3:
        rank = {f: i for i, f in enumerate(np.random.default_rng(0).permutation(flights))}
        return np.array([rank[f] % min(k, len(flights)) for f in flight])
    out = np.empty(len(flight), dtype=int)
    for f in flights:
        m = flight == f
        order = np.argsort(step[m], kind="stable")
        blocks = np.empty(m.sum(), dtype=int)
        blocks[order] = (np.arange(m.sum()) * k) // max(m.sum(), 1)
        out[m] = blocks
    return out


class RidgeModel(ResidualModel):
    """Linear map of the standardised condition to the standardised horizon of H (closed form)."""

    name = "ridge"
    seed_dependent: ClassVar[bool] = False        # closed form, deterministic cross-validation folds

    def __init__(self, horizon: int = 16, preset: str = "tiny", **config: Any):
        super().__init__(horizon=horizon, preset=preset, **config)
        self.alpha: float | None = None
        self.W: np.ndarray | None = None      # (12, 3·horizon), standardised units
        self.b: np.ndarray | None = None      # (3·horizon,)

    def design(self, cond: np.ndarray) -> np.ndarray:
        """The standardised condition, with u_{t−1} at its training mean (0) where it is exactly zero
        (the first step of a flight: no previous command)."""

        X = self.norm.cond(np.asarray(cond, dtype=float))
        u = FeatureSpec.from_dict(self.features).u_prev_slice()
        if u is not None:
            first = np.all(np.asarray(cond)[:, u] == 0, axis=1)
            if first.any():
                X[first, u] = 0.0
        return X

    def _xy(self, split) -> tuple[np.ndarray, np.ndarray]:
        X = self.design(split.cond)
        Y = self.norm.H(np.asarray(split.target[:, :self.horizon], dtype=float)).reshape(len(X), -1)
        return X, Y

    def fit(self, data, progress=None) -> FitReport:
        self.check_data(data)
        self.norm = data.norm
        tr = data.train
        X, Y = self._xy(tr)
        fold = _folds(np.asarray(tr.flight), np.asarray(tr.step))
        total = _moments(X, Y)
        parts = [(fold == f, _moments(X[fold == f], Y[fold == f])) for f in np.unique(fold)]
        cv = []
        for a in RIDGE_ALPHAS:             # each fold's fit from the total moments minus the fold's own
            err = 0.0
            for te, mom in parts:
                W, b = _ridge_from_moments(*(t - m for t, m in zip(total, mom)), a)
                err += float(np.sum((X[te] @ W + b - Y[te]) ** 2))
            cv.append(err / Y.size)
        self.alpha = RIDGE_ALPHAS[int(np.argmin(cv))]
        self.W, self.b = ridge_solve(X, Y, self.alpha)
        report = FitReport(self.name, self.preset, steps=1, train_loss=float(np.mean((X @ self.W + self.b - Y) ** 2)),
                           extra={"alpha": self.alpha, "cv_mse": dict(zip(map(str, RIDGE_ALPHAS), cv))})
        if len(data.val):
            report.val_rmse = first_step_rmse(self.predict(data.val.context()), data.val.target)
        return report

    def predict(self, ctx: Context) -> np.ndarray:
        self.check_context(ctx)
        yn = (self.design(ctx.cond) @ self.W + self.b).reshape(ctx.batch, self.horizon, 3)
        return self.norm.H_inv(yn)

    def feature_layer(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """φ = [standardised condition (:meth:`design`), 1], W = the first step's ridge map in N."""
        self.check_context(ctx)
        std, mean = np.asarray(self.norm.H_std, float), np.asarray(self.norm.H_mean, float)
        phi = np.concatenate([self.design(ctx.cond), np.ones((ctx.batch, 1))], axis=1)
        return phi, np.vstack([self.W[:, :3] * std, self.b[None, :3] * std + mean])

    def _save_weights(self, directory: Path) -> None:
        with atomic_path(directory / "ridge.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, W=self.W, b=self.b, alpha=self.alpha)

    def _load_weights(self, directory: Path) -> None:
        z = np.load(directory / "ridge.npz")
        self.W, self.b, self.alpha = z["W"], z["b"], float(z["alpha"])
        if self.W.shape[1] != 3 * self.horizon:
            raise DataError(f"{directory}: ridge weights are for horizon {self.W.shape[1] // 3}, "
                            f"not {self.horizon}")
