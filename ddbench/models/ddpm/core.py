"""DiffusionCore: a reusable conditional DDPM over (B, horizon, x_dim) sequences in normalised units.

Training objective (paper eq. 7), k ~ U{0 … K-1}, ε ~ N(0, I), (c, x0) ~ data:

    J(θ) = E ‖ε - ε_θ(c, x_k, k)‖²                       (``prediction="epsilon"``, default)
    J(θ) = E ‖x0 - x̂0_θ(c, x_k, k)‖²                     (``prediction="x0"``)

with x_k = sqrt(ᾱ_k)·x0 + sqrt(1-ᾱ_k)·ε (cosine schedule, :mod:`.schedule`). By default
(``eps_skip=True``) the ε-network is skip-parameterised, ε̂ = sqrt(1-ᾱ_k)·x_k + sqrt(ᾱ_k)·F_θ: same
objective, but F_θ's errors are not amplified ≈ 400× in x̂0 at the noisiest step (see
:class:`.samplers.Predictor`); with the plain ε-network a few-hundred-step run samples garbage. Adam, global-norm
gradient clipping at 1.0. Exponential moving average of the weights, used at inference:

    θ_ema ← d·θ_ema + (1 - d)·θ,   d = min(decay, (1 + n) / (10 + n)),  n = EMA updates so far

(the warm-up term keeps short runs from evaluating near-initial EMA weights). Also used by the
toy 1-D experiment (``net="mlp"``).

``backend`` ("native" | "eager" | "auto", :mod:`ddbench.accel.backend`) is resolved once, here, for
two parts: the ``sampler`` (the C program of :mod:`ddbench.accel.sampler`) and ``training`` (the
tape of :mod:`ddbench.accel.tape` and the one-pass Adam of :mod:`ddbench.accel.flat`). The result,
:attr:`DiffusionCore.backend`, is what runs and what provenance records.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ddbench.accel import backend as accel_backend
from ddbench.accel import native_unet, tape, train_kernels
from ddbench.accel.build import check_isa
from ddbench.accel.flat import FlatAdam, flatten_, is_flat
from ddbench.accel.sampler import NativeSampler
from ddbench.errors import DataError, UserError
from ddbench.models.ddpm import samplers as S
from ddbench.models.ddpm.schedule import Schedule
from ddbench.models.ddpm.unet import MLPDenoiser, TemporalUnet, check_horizon, n_params
from ddbench.models.training import Checkpoint, run_steps

NETS = ("unet", "mlp")


class DiffusionCore:
    def __init__(self, cond_dim: int, x_dim: int, horizon: int, *, net: str = "unet", K: int = 20,
                 prediction: str = "epsilon", clip: float | None = 8.0, dim: int = 16,
                 dim_mults: tuple = (1, 2, 4, 8), film: bool = False, ema_decay: float = 0.995, seed: int = 0,
                 variance: str = "beta_tilde", hidden: int = 128, eps_skip: bool = True, groups: int = 8,
                 backend: str = "auto", device: str = "cpu", isa: str = "native"):
        if net not in NETS:
            raise UserError(f"ddpm: net must be one of {', '.join(NETS)} (got '{net}')")
        if not 0.0 <= ema_decay < 1.0:
            raise UserError(f"ddpm: ema_decay must be in [0, 1) (got {ema_decay})")
        if variance not in ("beta_tilde", "beta"):
            raise UserError(f"ddpm: variance must be 'beta_tilde' or 'beta' (got '{variance}')")
        self.cond_dim, self.x_dim, self.horizon = int(cond_dim), int(x_dim), int(horizon)
        self.net_kind, self.K, self.prediction = net, int(K), prediction
        self.dim, self.dim_mults, self.film = int(dim), tuple(int(m) for m in dim_mults), bool(film)
        self.ema_decay, self.seed, self.variance = float(ema_decay), int(seed), variance
        self.groups = int(groups)
        self.sched = Schedule.cosine(self.K)
        self.eps_skip = bool(eps_skip)
        self.pred = S.Predictor(self.sched, prediction, clip, eps_skip)
        self.clip = clip
        if net == "unet":
            check_horizon(self.horizon, self.dim_mults)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            if net == "unet":
                self.net = TemporalUnet(self.x_dim, self.cond_dim, self.horizon, self.dim, self.dim_mults, self.film,
                                        groups=int(groups))
            else:
                self.net = MLPDenoiser(self.x_dim, self.cond_dim, self.horizon, hidden, self.film)
        self.ema = copy.deepcopy(self.net).eval().requires_grad_(False)
        self.ema_updates = 0
        self.steps_done = 0
        self._native_sampler = None
        #: torch device of the networks (:meth:`to_device`); the native kernels run on "cpu" only
        self.device = "cpu"
        self.requested_backend = accel_backend.check_choice(backend, "ddpm: backend")
        #: instruction-set build of the native sampler and training kernels (ddbench.accel.build.ISAS),
        #: a property of the machine, not of the model (not in the checkpoint)
        self.isa = str(isa)
        if self.requested_backend != "eager":
            check_isa(self.isa)
        if device != "cpu":
            self._move(device)
        #: what runs (sampler, training) and why a part runs eager (:mod:`ddbench.accel.backend`)
        self.backend = self._choose_backend()

    def _choose_backend(self) -> accel_backend.Backend:
        def off_cpu() -> str | None:
            return None if self.on_cpu else f"the networks are on {self.device} (native runs on the CPU)"

        def sampler() -> str | None:
            why = off_cpu() or native_unet.why_unsupported(self.ema)
            if why is None and native_unet.load_library(self.isa) is None:
                why = native_unet.native_disabled_reason(self.isa)
            return why

        def training() -> str | None:
            why = off_cpu() or tape.why_unsupported(self.net)
            if why is None and train_kernels.load(self.isa) is None:
                why = train_kernels.why_not(self.isa)
            return why

        parts = {"sampler": sampler, "training": training}
        if self.net_kind == "mlp" and self.requested_backend == "auto":   # no native path to fall back from
            return dataclasses.replace(accel_backend.choose("ddpm", "eager", parts, self.isa), requested="auto")
        return accel_backend.choose("ddpm", self.requested_backend, parts, self.isa)

    def to_device(self, device: str) -> DiffusionCore:
        """Move the networks and schedule constants to ``device`` ("cpu" | "cuda"). Off the CPU the
        native sampler and training kernels cannot run: the backend is resolved again (``auto``
        warns and runs eager, ``native`` is an error); noise and batch indices are still drawn on
        the CPU from the same generators, then moved."""
        if str(device) == self.device:
            return self
        self._move(device)
        self.backend = self._choose_backend()
        return self

    def _move(self, device: str) -> None:
        self.device = str(device)
        self.net.to(self.device)
        self.ema.to(self.device)
        self.sched = dataclasses.replace(self.sched, **{f.name: getattr(self.sched, f.name).to(self.device)
                                                        for f in dataclasses.fields(self.sched)})
        self.pred.sa_t, self.pred.s1a_t = self.pred.sa_t.to(self.device), self.pred.s1a_t.to(self.device)
        self._native_sampler = None
        self._ema_flat = None

    @property
    def on_cpu(self) -> bool:
        return getattr(self, "device", "cpu") == "cpu"

    # ------------------------------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        return n_params(self.net)

    def loss(self, c: torch.Tensor, x0: torch.Tensor, g: torch.Generator, net=None) -> torch.Tensor:
        """Denoising loss (eq. 7) on one batch, noise and k drawn from ``g``."""
        net = self.net if net is None else net
        B = x0.shape[0]
        k = torch.randint(0, self.K, (B,), generator=g)
        eps = torch.randn(x0.shape, generator=g)
        if not self.on_cpu:
            k, eps = k.to(x0.device), eps.to(x0.device)
        xk = self.sched.q_sample(x0, k, eps)
        out = self._train_forward(net, xk, k, c)
        if self.prediction == "epsilon":
            return torch.mean((self.pred.eps_of(xk, out, k) - eps) ** 2)
        return torch.mean((out - x0) ** 2)

    def _train_forward(self, net, xk: torch.Tensor, k: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """net(xk, k, c), on the training tape for the training network when the backend's training
        part is native."""
        if net is self.net and torch.is_grad_enabled() and self.backend.native("training"):
            return tape.forward(net, xk, k, c, isa=self.isa)
        return net(xk, k, c)

    def _ema_weight(self) -> float:
        """1 - d of the next EMA update, d = min(decay, (1 + n)/(10 + n)) (module doc); counts it."""
        n = self.ema_updates
        self.ema_updates += 1
        self._native_sampler = None
        return 1.0 - min(self.ema_decay, (1.0 + n) / (10.0 + n))

    def _ema_target(self, flat: torch.Tensor) -> tuple[torch.Tensor, float]:
        """(EMA buffer, weight) for FlatAdam.step, the EMA parameters made views of one buffer."""
        ema_params = list(self.ema.parameters())
        if not is_flat(ema_params, getattr(self, "_ema_flat", None)):
            self._ema_flat = flatten_(ema_params)
        return self._ema_flat, self._ema_weight()

    def fit(self, cond: np.ndarray, x: np.ndarray, *, steps: int, batch: int, lr: float,
            val: tuple[np.ndarray, np.ndarray] | None = None, progress=None, eval_every: int = 0,
            val_metric: Callable[[DiffusionCore], dict] | None = None, checkpoint_every: int | None = None,
            checkpoint_path: str | Path | None = None, resume: bool = False, grad_clip: float = 1.0) -> list[dict]:
        """Train ``steps`` Adam steps on normalised (cond (N, cond_dim), x (N, horizon, x_dim)), on the
        one training loop (:func:`ddbench.models.training.run_steps`; each step is :meth:`train_step`,
        native on the backend's training part).

        Returns the curve: one record per ``eval_every`` steps (and the last) with ``step``,
        ``train_loss`` (mean since the previous record), ``val_loss`` if ``val`` is given, plus
        whatever ``val_metric(self)`` returns. ``progress(step, steps, info)`` is called alongside.
        With ``checkpoint_every`` and ``checkpoint_path`` the weights, EMA, optimiser and RNG state are
        saved atomically; ``resume=True`` continues from that file if it exists.
        """
        cond_t, x_t = self._check_arrays(cond, x, "training")
        if steps < 0 or batch < 1 or not lr > 0:
            raise UserError(f"ddpm: need steps >= 0, batch >= 1, lr > 0 (got {steps}, {batch}, {lr})")
        val_t = self._check_arrays(*val, "validation") if val is not None else None
        if not self.on_cpu:
            cond_t, x_t = cond_t.to(self.device), x_t.to(self.device)
            val_t = tuple(a.to(self.device) for a in val_t) if val_t is not None else None
        kernels = None
        if self.backend.native("training"):
            kernels = train_kernels.load(self.isa)
        opt = FlatAdam(self.net.parameters(), lr=lr, kernels=kernels)   # Adam, clipping and EMA in one pass
        g = torch.Generator().manual_seed(self.seed + 1)
        eval_every = int(eval_every) or max(1, steps)
        N = len(cond_t)
        ck = None if checkpoint_path is None else self._train_state(Path(checkpoint_path), checkpoint_every, opt, g)

        def step(k: int) -> float:
            loss = self.train_step(opt, g, cond_t, x_t, N, batch, grad_clip, ema=True)
            self.steps_done = k
            return loss

        def validate(k: int) -> dict[str, Any]:
            rec: dict[str, Any] = {"val_loss": self.val_loss(*val_t)} if val_t is not None else {}
            if val_metric is not None:
                rec.update(val_metric(self))
            return rec

        self.net.train()
        run = run_steps(step, steps, train_loss="mean", record_every=eval_every, validate=validate,
                        val_every=eval_every, timed=True, progress=progress, checkpoint=ck, resume=resume,
                        pause_gc=True)     # no full collections mid-training (accel.gcpause)
        self.net.eval()
        return run.curve

    def _train_state(self, path: Path, every: int | None, opt: FlatAdam, g: torch.Generator) -> Checkpoint:
        """fit's resumable state (:class:`ddbench.models.training.Checkpoint`): the weights, EMA,
        optimiser and generator; written after the step's progress call."""
        def load_state(st: dict[str, Any]) -> None:
            self.load_state_dict(st["core"])
            opt.load_state_dict(st["opt"])
            g.set_state(st["gen"])
            if st.get("gens"):
                raise DataError(f"{path}: a data-parallel training state (several generators); "
                                "data-parallel training was removed, restart the run")

        def state() -> dict[str, Any]:
            return {"core": self.state_dict(), "opt": opt.state_dict(), "gen": g.get_state()}

        return Checkpoint(path, every, state, load_state, keys=("core", "opt", "gen", "step", "curve"), what="ddpm",
                          before_progress=False)

    def train_step(self, opt: FlatAdam, g: torch.Generator, cond_t: torch.Tensor, x_t: torch.Tensor, N: int,
                   batch: int, grad_clip: float, ema: bool = False) -> float:
        """One Adam step on ``batch`` windows drawn with ``g``; with ``ema`` the EMA update rides in
        the same pass (:meth:`FlatAdam.step`)."""
        idx = torch.randint(0, N, (batch,), generator=g)
        if not self.on_cpu:
            idx = idx.to(cond_t.device)
        loss = self.loss(cond_t[idx], x_t[idx], g)
        opt.zero_grad()
        loss.backward()
        value = float(loss.detach())
        opt.step(grad_clip or 0.0, self._ema_target(opt.flat) if ema else None)
        return value

    @torch.no_grad()
    def val_loss(self, c: torch.Tensor, x0: torch.Tensor, max_n: int = 4096) -> float:
        """Denoising loss of the EMA net on (up to ``max_n`` rows of) a split, fixed noise (seed)."""
        g = torch.Generator().manual_seed(self.seed + 2)
        return float(self.loss(c[:max_n], x0[:max_n], g, net=self.ema))

    # ------------------------------------------------------------------------------------------
    def sample(self, cond: np.ndarray, *, generator: torch.Generator | None = None, sampler: str = "ddpm",
               steps: int | None = None) -> np.ndarray:
        """(B, horizon, x_dim) samples in normalised units, one per row of ``cond`` (B, cond_dim)."""
        c = torch.as_tensor(np.asarray(cond, dtype=np.float32))
        if c.ndim != 2 or c.shape[1] != self.cond_dim:
            raise UserError(f"ddpm: condition must have shape (B, {self.cond_dim}); got {tuple(c.shape)}")
        return self.sample_tensor(c, generator=generator, sampler=sampler, steps=steps).numpy()

    def draw(self, B: int, sampler: str, steps: int | None, generator: torch.Generator | None) -> torch.Tensor:
        return S.draw_noise(S.n_noise(sampler, self.K, steps), (B, self.horizon, self.x_dim), generator)

    def sample_tensor(self, c: torch.Tensor, *, generator=None, sampler="ddpm", steps=None,
                      noise: torch.Tensor | None = None, backend: str | None = None) -> torch.Tensor:
        """(B, horizon, x_dim) CPU tensor of samples, on the backend's sampler (``backend="eager"``
        runs the eager sampler whatever the backend, e.g. to compare the two); off the CPU
        (:meth:`to_device`) the eager sampler runs on the device (noise drawn on the CPU, then moved)."""
        noise = self.draw(c.shape[0], sampler, steps, generator) if noise is None else noise
        if backend not in (None, "eager"):
            raise UserError(f"ddpm: sample_tensor(backend=...) takes None or 'eager' (got {backend!r})")
        if backend is None and self.backend.native("sampler"):
            return self.native_sampler()(c, noise, sampler, steps)
        with torch.inference_mode():
            if not self.on_cpu:
                c, noise = c.to(self.device), noise.to(self.device)
            B = c.shape[0]
            ks = [torch.full((B,), k, dtype=torch.long, device=c.device) for k in range(self.K)]
            net = lambda x, k: self.ema(x, ks[k], c)
            return S.sample(net, self.sched, self.pred, noise, sampler, steps, self.variance).cpu()

    def sample_array(self, c: np.ndarray, *, generator=None, sampler="ddpm", steps=None,
                     noise: torch.Tensor | None = None) -> np.ndarray:
        """:meth:`sample_tensor` with numpy conditions (B, cond_dim) in (rounded to float32) and float32
        samples out. On the native sampler the only torch call is the noise draw: a flight makes one
        query per control step, and there each torch call costs 17–35 µs against 1–7 µs in a tight
        loop (results/benchmarks/flight-calls.json)."""
        if self.backend.native("sampler"):
            return self.native_sampler().sample(c, sampler, steps, generator=generator,
                                                noise=None if noise is None else noise.numpy())
        return self.sample_tensor(torch.from_numpy(np.asarray(c, dtype=np.float32)), generator=generator,
                                  sampler=sampler, steps=steps, noise=noise).numpy()

    def native_sampler(self):
        """The native sampler of the current EMA weights (built on first use after a weight change)."""
        if self._native_sampler is None:
            self._native_sampler = NativeSampler(self)
        return self._native_sampler

    def __getstate__(self):        # picklable (e.g. for a process pool): the native parts are rebuilt there
        d = dict(self.__dict__)
        d["_native_sampler"] = None
        d["_ema_flat"] = None                  # the EMA's flat buffer (accel.flat), rebuilt there
        return d

    # ------------------------------------------------------------------------------------------
    def config(self) -> dict:
        return {"cond_dim": self.cond_dim, "x_dim": self.x_dim, "horizon": self.horizon, "net": self.net_kind,
                "K": self.K, "prediction": self.prediction, "dim": self.dim, "dim_mults": list(self.dim_mults),
                "film": self.film, "eps_skip": self.eps_skip, "groups": self.groups}

    def state_dict(self) -> dict:
        return {"config": self.config(), "net": self.net.state_dict(), "ema": self.ema.state_dict(),
                "ema_updates": self.ema_updates, "steps_done": self.steps_done}

    def load_state_dict(self, d) -> None:
        if not isinstance(d, dict) or not {"config", "net", "ema"} <= set(d):
            raise DataError("ddpm: weights are not a DiffusionCore state dict (keys config, net, ema expected)")
        if d["config"] != self.config():
            diff = {k: (v, self.config().get(k)) for k, v in d["config"].items() if self.config().get(k) != v}
            raise DataError(f"ddpm: weights were saved for another network configuration (saved vs expected: {diff})")
        try:
            self.net.load_state_dict(d["net"])
            self.ema.load_state_dict(d["ema"])
        except RuntimeError as err:
            raise DataError(f"ddpm: weights do not fit the network ({str(err).splitlines()[0]})") from None
        self.ema_updates = int(d.get("ema_updates", 0))
        self.steps_done = int(d.get("steps_done", 0))
        self._native_sampler = None

    # ------------------------------------------------------------------------------------------
    def _check_arrays(self, cond, x, what):
        cond = np.asarray(cond, dtype=np.float32)
        x = np.asarray(x, dtype=np.float32)
        if x.ndim == 3 and x.shape[1] > self.horizon:
            x = x[:, : self.horizon]
        if cond.ndim != 2 or cond.shape[1] != self.cond_dim or x.shape[1:] != (self.horizon, self.x_dim) \
                or len(cond) != len(x):
            raise DataError(f"ddpm: {what} data must be cond (N, {self.cond_dim}) and x (N, {self.horizon}, "
                            f"{self.x_dim}); got {cond.shape} and {x.shape}")
        if len(cond) == 0:
            raise DataError(f"ddpm: {what} data is empty")
        if not (np.isfinite(cond).all() and np.isfinite(x).all()):
            raise DataError(f"ddpm: NaN or inf in {what} data")
        return torch.from_numpy(cond), torch.from_numpy(np.ascontiguousarray(x))
