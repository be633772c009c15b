"""DDPMResidualModel: DroneDiffusion's conditional diffusion model of the residual force H (N).

Learns p(H_t … H_{t+h-1} | ζ_t, u_{t-1}) (paper §II): condition c = norm.cond(ctx.cond) (12 numbers),
samples x̂0 in normalised units, returned as Ĥ = norm.H_inv(x̂0) in N, world frame. See
:mod:`.core` for the objective and EMA, :mod:`.samplers` for DDPM / DDIM / DPM-Solver++ and
:mod:`.presets` for ``paper`` / ``cpu`` / ``tiny``.

Config keys (override the preset): sampler ("ddpm" | "ddim" | "dpmpp"), sampler_steps (None = K),
prediction ("epsilon" | "x0"), eps_skip, clip (σ, None = off), film, variance ("beta_tilde" | "beta"),
steps, batch, lr, dim, dim_mults, groups, K, ema_decay, seed, backend ("auto" default | "native" |
"eager": the compiled sampler and training tape of :mod:`ddbench.accel`, equal to eager within 1e-4,
resolved once at construction; :attr:`backend` says what runs), net ("unet" | "mlp"), val_rows,
eval_every, checkpoint_every. ``n_out_of_range`` counts condition rows beyond ±8σ of the training data.

The linear head that the first wave gave the DDPM alone (``linear_mean``) is now a model-independent
option, :mod:`ddbench.models.linear_head` (``linear_head = true`` for any model in a task).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ddbench.errors import DataError
from ddbench.io import atomic_path
from ddbench.metrics.errors import first_step_rmse
from ddbench.models.base import FitReport, ResidualModel
from ddbench.models.ddpm.core import DiffusionCore
from ddbench.models.ddpm.presets import resolve
from ddbench.models.ddpm.samplers import check_sampler
from ddbench.models.ddpm.schedule import trailing_timesteps
from ddbench.types import COND_DIM, H_DIM, Context

WEIGHTS = "ddpm_weights.pt"
LINEAR = "ddpm_linear_mean.npz"        # written by checkpoints from before the generic linear head


class DDPMResidualModel(ResidualModel):
    name = "ddpm"
    has_backend = True
    stochastic = True
    devices = ("cpu", "cuda")

    def __init__(self, horizon: int = 16, preset: str = "tiny", isa: str = "native", **config: Any):
        super().__init__(horizon, preset, **config)
        #: instruction-set build of the native kernels (ddbench.accel.build.ISAS); a property of the
        #: machine, not of the model, so not in the config or the checkpoint
        self.isa = str(isa)
        self.cfg = resolve(preset, config)
        check_sampler(self.cfg["sampler"])
        c = self.cfg
        if c["sampler_steps"] is not None:
            trailing_timesteps(int(c["K"]), c["sampler_steps"])       # UserError unless 1 … K
        self.core = self._make_core(COND_DIM)
        self._gen = torch.Generator().manual_seed(int(c["seed"]))
        #: condition rows seen by predict/sample with some |normalised entry| > OOR_SIGMA (extrapolation)
        self.n_out_of_range = 0

    def _make_core(self, cond_dim: int) -> DiffusionCore:
        """The diffusion core for conditions of width ``cond_dim`` (12 by default; :mod:`ddbench.data.features`)."""
        c = self.cfg
        core = DiffusionCore(cond_dim, H_DIM, self.horizon, net=c["net"], K=c["K"], prediction=c["prediction"],
                             clip=c["clip"], dim=c["dim"], dim_mults=c["dim_mults"], film=c["film"],
                             ema_decay=c["ema_decay"], seed=c["seed"], variance=c["variance"],
                             eps_skip=c["eps_skip"], groups=c["groups"], backend=c["backend"],
                             device=self.device, isa=self.isa)
        return core

    def _fit_width(self) -> None:
        """Rebuild the core when the condition width (set from the data or checkpoint) differs."""
        if self.core.cond_dim != self.cond_dim:
            self.core = self._make_core(self.cond_dim)

    OOR_SIGMA: float = 8.0

    def _move(self, device: str) -> None:
        self.core.to_device(device)

    @property
    def backend(self):
        """What runs (:class:`ddbench.accel.backend.Backend`); ``backend.record()`` is its provenance entry."""
        return self.core.backend

    @property
    def n_params(self) -> int:
        return self.core.n_params

    # ---- training ---------------------------------------------------------------------------
    def fit(self, data, progress=None, checkpoint_every: int | None = None, checkpoint_dir=None,
            resume: bool = False) -> FitReport:
        """Train on ``data.train`` (normalised with ``data.norm``); the curve holds the validation RMSE
        (N) of the first horizon step, from one sample per window of up to ``val_rows`` validation rows."""
        self.check_data(data)
        self._fit_width()
        self.norm = data.norm
        c = self.cfg
        tr = data.train
        cond = self.norm.cond(tr.cond)
        x = self.norm.H(tr.target[:, : self.horizon])
        va = data.val
        val_metric = None
        if va is not None and len(va) > 0:
            rows = np.random.default_rng(0).permutation(len(va))[: int(c["val_rows"])]
            vc, vt = va.cond[rows], va.target[rows, 0]

            def val_metric(core):
                g = torch.Generator().manual_seed(12345)
                vcn = self.norm.cond(vc)
                Hn = core.sample(vcn, generator=g, sampler=c["sampler"], steps=c["sampler_steps"])
                H = self.norm.H_inv(Hn[:, 0])
                return {"val_rmse": first_step_rmse(H[:, None], vt[:, None])}

        ck_every = checkpoint_every if checkpoint_every is not None else c["checkpoint_every"]
        ck_path = Path(checkpoint_dir) / "ddpm_train_state.pt" if checkpoint_dir is not None else None
        t0 = time.perf_counter()
        curve = self.core.fit(cond, x, steps=int(c["steps"]), batch=int(c["batch"]), lr=float(c["lr"]),
                              progress=progress, eval_every=int(c["eval_every"]), val_metric=val_metric,
                              checkpoint_every=ck_every, checkpoint_path=ck_path, resume=resume)
        last = curve[-1] if curve else {}
        return FitReport(self.name, self.preset, steps=int(c["steps"]), train_loss=last.get("train_loss", float("nan")),
                         val_rmse=last.get("val_rmse", float("nan")), wall_s=time.perf_counter() - t0,
                         curve=[{k: float(v) for k, v in r.items()} for r in curve],
                         extra={"n_params": self.n_params, "sampler": c["sampler"], "prediction": c["prediction"]})

    # ---- inference --------------------------------------------------------------------------
    inference_keys = ("sampler", "sampler_steps")

    def set_inference(self, **settings) -> None:
        """Switch sampler (ddpm | ddim | dpmpp) and its step count on a trained model (same weights)."""
        super().set_inference(**settings)
        if "sampler" in settings:
            check_sampler(settings["sampler"])
        self.cfg.update(settings)

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self._gen = torch.Generator().manual_seed(int(seed))

    def predict(self, ctx: Context) -> np.ndarray:
        """One sample Ĥ (B, horizon, 3) in N per trial, drawn with the model's own generator."""
        self.check_context(ctx)
        return self._sample_N(ctx.cond, self._gen)

    def sample(self, ctx: Context, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """(B, n, horizon, 3) draws in N; ``rng`` (numpy) seeds a torch generator for this call."""
        self.check_context(ctx)
        g = self._gen if rng is None else torch.Generator().manual_seed(int(rng.integers(0, 2 ** 63 - 1)))
        B = ctx.batch
        H = self._sample_N(np.repeat(ctx.cond, n, axis=0), g)
        return H.reshape(B, n, self.horizon, H_DIM)

    def sample_seeded(self, ctx: Context, n: int, seeds) -> np.ndarray:
        """(B, n, horizon, 3) in N, row i's draws from ``seeds[i]`` alone, in one sampler call: the noise
        of row i is drawn as :meth:`sample` draws it for that row on its own (a torch generator seeded
        from ``numpy.random.default_rng(seeds[i])``, shape (n_noise, n, horizon, 3)), and the rows' noise
        is stacked along the batch — the U-Net treats rows independently, so the draws equal the
        row-by-row ones to float rounding."""
        self.check_context(ctx)
        seeds = np.asarray(seeds)
        if seeds.shape != (ctx.batch,):
            return super().sample_seeded(ctx, n, seeds)          # the one-line shape error
        if ctx.batch == 0:
            return np.zeros((0, n, self.horizon, H_DIM))
        s, k = self.cfg["sampler"], self.cfg["sampler_steps"]
        noise = torch.cat([self.core.draw(n, s, k, torch.Generator().manual_seed(
            int(np.random.default_rng(int(sd)).integers(0, 2 ** 63 - 1)))) for sd in seeds], dim=1)
        H = self._sample_N(np.repeat(ctx.cond, n, axis=0), None, noise=noise)
        return H.reshape(ctx.batch, n, self.horizon, H_DIM)

    def _sample_N(self, cond: np.ndarray, g: torch.Generator | None, sampler: str | None = None,
                  steps: int | None = None, noise: torch.Tensor | None = None) -> np.ndarray:
        cn = self.norm.cond(cond)
        self.n_out_of_range += int(np.count_nonzero((np.abs(cn) > self.OOR_SIGMA).any(axis=1)))
        s = self.cfg["sampler"] if sampler is None else sampler
        k = self.cfg["sampler_steps"] if sampler is None else steps
        xn = self.core.sample_array(cn, generator=g, sampler=s, steps=k, noise=noise).astype(np.float64)
        return self.norm.H_inv(xn)

    # ---- persistence ------------------------------------------------------------------------
    def _save_weights(self, directory: Path) -> None:
        with atomic_path(Path(directory) / WEIGHTS) as tmp:
            torch.save(self.core.state_dict(), tmp)

    def _load_weights(self, directory: Path) -> None:
        self._fit_width()
        if (Path(directory) / LINEAR).is_file():
            raise DataError(f"{directory}: a DDPM checkpoint with its own linear mean (before the generic "
                            "linear head, ddbench.models.linear_head): retrain it")
        f = Path(directory) / WEIGHTS
        if not f.is_file():
            raise DataError(f"{f}: ddpm weights file missing")
        try:
            st = torch.load(f, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 — torch.load raises many types on a bad file
            raise DataError(f"{f}: not a readable ddpm weights file ({type(err).__name__}: "
                            f"{str(err).splitlines()[0] if str(err) else 'truncated?'})") from None
        try:
            self.core.load_state_dict(st)
        except DataError as err:
            raise DataError(f"{f}: {err}") from None
