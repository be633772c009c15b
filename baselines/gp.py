"""GP residual model (after Torrente et al., "Data-driven MPC for quadrotors", RA-L 2021).

Three independent GPs, one per output axis i ∈ {x, y, z}, on the 12-D standardised condition
``x_n = norm.cond(cond)`` with standardised targets ``y_n = norm.H(H_t)_i``::

    k(x, x') = σ_f² · exp(−½ Σ_d ((x_d − x'_d) / l_d)²) + σ_n² δ(x, x')      (ARD RBF + white)

(scikit-learn ``ConstantKernel × RBF(length_scale = ones(12)) + WhiteKernel``, σ_n² ≥ ``noise_floor``,
hyper-parameters by L-BFGS-B on the log marginal likelihood, from the initial values and
``restarts`` random starts). Predictive mean μ = k_s K⁻¹(y − ȳ) + ȳ (ȳ subtracted by
hand), variance σ² = k(x, x) − k_s K⁻¹ k_sᵀ (includes σ_n²). Only H_t is modelled: the horizon is
H_t repeated (a GP per horizon step would just re-learn the same smooth map).

Training points are a sparse subset, not inducing points: pruning first (per feature, drop samples in
40-bin histogram bins that hold < 0.1 % of the data), then KMeans with ``points`` clusters on the
standardised features and one random member of each cluster, drawn from ``points_seed`` (default:
the model's ``seed``). ``points="auto"`` fits each size in
``auto_points`` and keeps the one with the lowest validation RMSE (first step, N).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Annotated, Any, Literal

import joblib
import numpy as np
import sklearn
from pydantic import Field
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from ddbench.config import StrictModel
from ddbench.errors import DataError
from ddbench.io import atomic_path
from ddbench.metrics.errors import first_step_rmse
from ddbench.models.base import FitReport, ResidualModel
from ddbench.models.torch_util import checkpoint_norm, resolve_config
from ddbench.types import H_DIM, Context

FORMAT, VERSION = "ddbench-gp", 1


class GPConfig(StrictModel):
    points: Annotated[int, Field(ge=2)] | Literal["auto"] = 200
    auto_points: list[int] = [50, 100, 200, 400]  # noqa: RUF012 (pydantic copies defaults)
    restarts: int = Field(2, ge=0)                 # n_restarts_optimizer of the marginal-likelihood fit
    prune_bins: int = 40
    prune_fraction: float = 1e-3       # drop histogram bins holding fewer than this fraction
    kmeans_pool: int = 20000           # KMeans runs on at most this many (random) windows
    #: lower bound of the white-noise variance σ_n² (standardised targets): at 1e-6 the fit may interpolate
    noise_floor: float = Field(1e-6, gt=0.0, lt=1.0)
    #: seed of the training-point draw (pool, KMeans, a member per cluster); None: ``seed``. Fixed, the
    #: training seeds differ only in the optimiser's restarts (the gp-stability task)
    points_seed: int | None = Field(None, ge=0)
    seed: int = 0


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"points": 50, "restarts": 0, "auto_points": [25, 50, 100]},
    "cpu": {"points": 200, "restarts": 2},
    "paper": {"points": 200, "restarts": 9},
}


def prune(X: np.ndarray, bins: int, fraction: float) -> np.ndarray:
    """Boolean mask of rows kept: per column, rows in histogram bins with < fraction·N samples go."""
    keep = np.ones(len(X), dtype=bool)
    for d in range(X.shape[1]):
        col = X[:, d]
        if np.ptp(col) == 0:
            continue
        counts, edges = np.histogram(col, bins=bins)
        which = np.clip(np.searchsorted(edges, col, side="right") - 1, 0, bins - 1)
        keep &= counts[which] >= fraction * len(X)
    return keep


def select_points(X: np.ndarray, n: int, rng: np.random.Generator, pool: int) -> np.ndarray:
    """Indices of ``n`` training points: KMeans(n) on X, one random member per cluster."""

    if len(X) <= n:
        return np.arange(len(X))
    cand = rng.choice(len(X), size=min(pool, len(X)), replace=False)
    km = KMeans(n_clusters=n, n_init=1, max_iter=100, random_state=int(rng.integers(2**31))).fit(X[cand])
    out = []
    for c in range(n):
        members = cand[km.labels_ == c]
        if len(members):
            out.append(int(rng.choice(members)))
    return np.array(sorted(out))


def make_gp(restarts: int, seed: int, width: int = 12, noise_floor: float = 1e-6):
    kernel = (ConstantKernel(0.5, (1e-3, 1e2)) * RBF(length_scale=np.ones(width), length_scale_bounds=(1e-2, 1e3))
              + WhiteKernel(max(1e-2, noise_floor), (noise_floor, 1.0)))
    return GaussianProcessRegressor(kernel=kernel, normalize_y=False, n_restarts_optimizer=restarts,
                                    random_state=seed)


class GPResidualModel(ResidualModel):
    """Sparse-subset ARD GP per axis; ``predict`` = mean, ``predict_var`` = variance, ``sample`` draws."""

    name = "gp"
    stochastic = False

    def __init__(self, horizon: int = 16, preset: str = "tiny", **config: Any):
        super().__init__(horizon, preset, **config)
        self.cfg = resolve_config(GPConfig, PRESETS, preset, config, self.name)
        self.gps: list = []
        self.y_mean = np.zeros(H_DIM)
        self.X_train = np.zeros((0, 12))

    # ---- fitting --------------------------------------------------------------------------
    def _fit_subset(self, X: np.ndarray, Y: np.ndarray, n: int) -> None:
        rng = np.random.default_rng(self.cfg.seed if self.cfg.points_seed is None else self.cfg.points_seed)
        idx = select_points(X, n, rng, self.cfg.kmeans_pool)
        Xs, Ys = X[idx], Y[idx]
        self.X_train = Xs
        self.y_mean = Ys.mean(0)
        self.gps = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            for i in range(H_DIM):
                self.gps.append(make_gp(self.cfg.restarts, self.cfg.seed + i, X.shape[1], self.cfg.noise_floor)
                                .fit(Xs, Ys[:, i] - self.y_mean[i]))

    def fit(self, data, progress=None) -> FitReport:
        self.check_data(data)
        self.norm = checkpoint_norm(data.norm)
        t0 = time.perf_counter()
        tr = data.train
        X = self.norm.cond(tr.cond).astype(np.float64)
        Y = self.norm.H(tr.target[:, 0]).astype(np.float64)
        keep = prune(X, self.cfg.prune_bins, self.cfg.prune_fraction)
        if keep.sum() < 2:
            raise DataError(f"{self.name}: fewer than 2 training windows left after pruning")
        X, Y = X[keep], Y[keep]
        curve: list[dict[str, float]] = []
        sizes = self.cfg.auto_points if self.cfg.points == "auto" else [self.cfg.points]
        if self.cfg.points == "auto" and len(data.val) == 0:
            raise DataError(f"{self.name}: points='auto' picks the size on the validation split, which is empty")
        best = None
        for k, n in enumerate(sizes):
            self._fit_subset(X, Y, int(n))
            rmse = first_step_rmse(self.predict(data.val.context()), data.val.target) if len(data.val) else float("nan")
            curve.append({"step": k + 1, "points": float(len(self.X_train)), "val_rmse": rmse})
            if best is None or rmse < best[0]:
                best = (rmse, int(n))
            if progress is not None:
                progress(k + 1, len(sizes), {"points": n, "val_rmse": rmse})
        if len(sizes) > 1 and best[1] != sizes[-1]:
            self._fit_subset(X, Y, best[1])
        return FitReport(self.name, self.preset, steps=len(sizes), val_rmse=best[0],
                         wall_s=time.perf_counter() - t0, curve=curve,
                         extra={"points": len(self.X_train), "pruned": int((~keep).sum()),
                                "kernels": [str(g.kernel_) for g in self.gps]})

    # ---- prediction -----------------------------------------------------------------------
    def _mean_var_n(self, ctx: Context, var: bool):
        self.check_context(ctx)
        X = self.norm.cond(ctx.cond)
        mu = np.empty((len(X), H_DIM))
        sd = np.empty((len(X), H_DIM)) if var else None
        for i, g in enumerate(self.gps):
            if var:
                mu[:, i], sd[:, i] = g.predict(X, return_std=True)
            else:
                mu[:, i] = g.predict(X)
        return mu + self.y_mean, sd

    def predict(self, ctx: Context) -> np.ndarray:
        mu, _ = self._mean_var_n(ctx, var=False)
        H = self.norm.H_inv(mu)
        return np.repeat(H[:, None], self.horizon, axis=1)

    def predict_var(self, ctx: Context) -> np.ndarray:
        """(B, horizon, 3) predictive variance in N² (σ² in normalised units × H_std²)."""
        _, sd = self._mean_var_n(ctx, var=True)
        v = (sd * self.norm.H_std) ** 2
        return np.repeat(v[:, None], self.horizon, axis=1)

    def sample(self, ctx: Context, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """(B, n, horizon, 3): draws H_t ~ N(μ, σ²) per axis with ``rng`` (default: the model's own
        generator), repeated over the horizon like the mean."""
        rng = self._rng if rng is None else rng
        mu, sd = self._mean_var_n(ctx, var=True)
        z = rng.standard_normal((len(mu), n, H_DIM))
        H = self.norm.H_inv(mu[:, None] + sd[:, None] * z)
        return np.repeat(H[:, :, None], self.horizon, axis=2)

    # ---- weights --------------------------------------------------------------------------
    def _save_weights(self, directory: Path) -> None:
        obj = {"format": FORMAT, "version": VERSION, "sklearn": sklearn.__version__, "gps": self.gps,
               "y_mean": self.y_mean, "X_train": self.X_train}
        with atomic_path(Path(directory) / "gp.joblib") as tmp:
            joblib.dump(obj, tmp)

    def _load_weights(self, directory: Path) -> None:
        """Unpickles ``gp.joblib`` — only load checkpoints you trust (pickle can run code)."""

        path = Path(directory) / "gp.joblib"
        if not path.is_file():
            raise DataError(f"{path}: weight file missing")
        try:
            obj = joblib.load(path)
        except Exception as err:  # noqa: BLE001 (unpickling raises many types)
            raise DataError(f"{path}: unreadable or truncated GP file ({type(err).__name__})") from None
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise DataError(f"{path}: not a {FORMAT} file")
        if obj.get("version") != VERSION:
            raise DataError(f"{path}: {FORMAT} version {obj.get('version')}, expected {VERSION}")
        if obj.get("sklearn") != sklearn.__version__:
            raise DataError(f"{path}: saved with scikit-learn {obj.get('sklearn')}, this is "
                            f"{sklearn.__version__}; retrain the GP")
        self.gps, self.y_mean, self.X_train = obj["gps"], np.asarray(obj["y_mean"]), np.asarray(obj["X_train"])
        if len(self.gps) != H_DIM:
            raise DataError(f"{path}: expected {H_DIM} GPs, found {len(self.gps)}")
