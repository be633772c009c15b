"""Toy 1-D experiment (paper Fig. 2): learned disturbance compensation under Gaussian vs Cauchy noise.

System (Euler, step dt, x dimensionless):

    x_{t+1} = x_t + dt (a x_t + u_t + d_t),     d_t = d0(x_t) + e_t,
    d0(x)   = d_bias + d_amp sin(d_freq x)      (the learnable, state-dependent part)
    e_t ~ N(0, sigma^2)   ("gaussian")   or   e_t ~ Cauchy(0, gamma)   ("cauchy", nothing clipped)

Training data: ``train_s`` seconds (default 8 s at 100 Hz = 800 samples) of the system driven by an
exploration input u_t = -K x_t + K r(t), r(t) = explore_amp sin(2 pi t / explore_period_s) (x swings
over the range of the initial conditions); labels by finite differences,
d_t = (x_{t+1} - x_t)/dt - a x_t - u_t. Each model learns d from x:

* ``gp``   sklearn GaussianProcessRegressor, C * RBF + White kernel, posterior mean (= the median of
  its Gaussian predictive distribution).
* ``dnn``  small torch MLP (tanh), Adam; the loss is the squared error for ``estimate = "mean"`` (it
  learns the conditional mean) and the absolute error for ``"median"`` (the conditional median).
* ``ddpm`` :class:`ddbench.models.ddpm.core.DiffusionCore` (cond_dim=1, x_dim=1, horizon=1,
  net="mlp"); d_hat = the mean or the median of ``n_samples`` conditional samples (``"sample"``:
  one draw); x̂0 clipped at ``ddpm.clip`` (none by default).

Equal treatment. Every model is given the same target coordinates (``transform``) and estimates the
same statistic (``estimate``), both top-level keys: with ``transform = "asinh"`` each model learns
z = asinh(d~) of the robustly standardised target d~ and its estimate is mapped back by sinh (a
monotone change of coordinates: the median maps exactly). A model section may override either key —
the named ablation ``toy-ddpm-only`` does, giving the DDPM alone the asinh targets, the median of 16
draws and x̂0 clipping (the first wave's settings), to measure what those settings are worth.

Reference rows: ``none`` (d_hat = 0) and ``oracle`` (d_hat = d0(x), the best any model can do).
All models see the same inputs/targets, standardised with robust statistics (median, IQR / 1.349).

Closed loop: u = -K x - d_hat(x), from every x0 in ``x0`` for every seed (the seed draws the training
set, the model initialisation and the closed-loop noise). Reported per (noise, model): final error
= mean |x| over the last ``final_window_s`` seconds of each run, then mean / std / median over runs;
``excess`` = mean |x - x_oracle| over the same window, where x_oracle is flown with the same
disturbance draws (common random numbers): the error due to the model alone, without the noise
floor (the Cauchy floor is large: x is itself Cauchy with scale gamma / (K - a)); ``d_rmse`` = RMS
of d_hat - d0 over 41 points spanning the initial conditions.

Default noise: sigma = gamma = 0.05 (equal scale parameters).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pandas as pd
import torch
from pydantic import Field
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel
from threadpoolctl import threadpool_limits

from ddbench.analysis.figures import convergence_figure
from ddbench.config import StrictModel, load_config
from ddbench.errors import UserError
from ddbench.io import write_json, write_text
from ddbench.models.ddpm.core import DiffusionCore
from ddbench.models.training import run_steps
from ddbench.provenance import provenance

Pos = Annotated[int, Field(ge=1)]
PosF = Annotated[float, Field(gt=0)]

NOISES = ("gaussian", "cauchy")
MODELS = ("gp", "dnn", "ddpm")
REFERENCES = ("none", "oracle")


Transform = Literal["asinh", "none"]
Estimate = Literal["median", "mean"]


class GPCfg(StrictModel):
    transform: Transform | None = None     # None: the top-level ``transform``
    length_scale: PosF = 1.0
    noise_level: PosF = 0.1
    restarts: int = 0
    max_points: Pos = 400           # subsample the training set above this (GP cost is O(n^3))


class DNNCfg(StrictModel):
    transform: Transform | None = None
    estimate: Estimate | None = None       # None: the top-level ``estimate``
    hidden: Pos = 64
    layers: Pos = 2
    steps: Pos = 800
    lr: PosF = 3e-3


class DDPMCfg(StrictModel):
    hidden: Pos = 64
    K: Pos = 20
    steps: Pos = 1500
    batch: Pos = 256
    lr: PosF = 2e-3
    n_samples: Pos = 16
    transform: Transform | None = None
    estimate: Literal["median", "mean", "sample"] | None = None
    clip: PosF | None = None        # x̂0 clipping in the sampler (standardised target units); None: none
    sampler: str = "ddpm"
    sample_steps: int | None = None
    backend: Literal["native", "eager", "auto"] = "auto"   # DiffusionCore's backend (ddbench.accel.backend)


class ToyConfig(StrictModel):
    transform: Transform = "asinh"      # target coordinates of every model (module doc: equal treatment)
    estimate: Estimate = "median"       # the statistic every model estimates
    a: float = 1.0
    K: float = 2.0
    dt: PosF = 0.01
    train_s: PosF = 8.0
    sim_s: PosF = 8.0
    final_window_s: PosF = 1.0
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2])
    x0: list[float] = Field(default_factory=lambda: [-2.0, -1.0, 1.0, 2.0])
    noises: list[Literal["gaussian", "cauchy"]] = Field(default_factory=lambda: ["gaussian", "cauchy"])
    models: list[Literal["gp", "dnn", "ddpm"]] = Field(default_factory=lambda: ["gp", "dnn", "ddpm"])
    gaussian_sigma: PosF = 0.05
    cauchy_gamma: PosF = 0.05
    d_bias: float = 0.5
    d_amp: float = 0.5
    d_freq: float = 2.0
    explore_amp: float = 2.5
    explore_period_s: PosF = 4.0
    gp: GPCfg = GPCfg()
    dnn: DNNCfg = DNNCfg()
    ddpm: DDPMCfg = DDPMCfg()


def load_toy_config(path: str | Path) -> ToyConfig:
    return load_config(ToyConfig, path)


# ------------------------------------------------------------------------------------------------
# system
# ------------------------------------------------------------------------------------------------
def d0(x: np.ndarray, cfg: ToyConfig) -> np.ndarray:
    """Deterministic part of the disturbance, d0(x) = d_bias + d_amp sin(d_freq x)."""
    return cfg.d_bias + cfg.d_amp * np.sin(cfg.d_freq * x)


def noise(rng: np.random.Generator, kind: str, shape, cfg: ToyConfig) -> np.ndarray:
    if kind == "gaussian":
        return cfg.gaussian_sigma * rng.standard_normal(shape)
    if kind == "cauchy":
        return cfg.cauchy_gamma * rng.standard_cauchy(shape)
    raise UserError(f"toy: noise must be one of {', '.join(NOISES)}; got {kind!r}")


def training_data(cfg: ToyConfig, kind: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(x_t, d_t) pairs from the exploration run; d_t by finite differences (module doc)."""
    n = round(cfg.train_s / cfg.dt)
    x = np.zeros(n + 1)
    u = np.zeros(n)
    e = noise(rng, kind, n, cfg)
    for t in range(n):
        r = cfg.explore_amp * math.sin(2 * math.pi * t * cfg.dt / cfg.explore_period_s)
        u[t] = -cfg.K * x[t] + cfg.K * r
        x[t + 1] = x[t] + cfg.dt * (cfg.a * x[t] + u[t] + d0(x[t], cfg) + e[t])
    d = (x[1:] - x[:-1]) / cfg.dt - cfg.a * x[:-1] - u
    return x[:-1], d


class _Robust:
    """Standardise with median and IQR/1.349 (Cauchy samples have no finite variance)."""

    def __init__(self, v: np.ndarray):
        q1, med, q3 = np.quantile(v, [0.25, 0.5, 0.75])
        self.loc = float(med)
        self.scale = float(max((q3 - q1) / 1.349, 1e-9))

    def fwd(self, v):
        return (np.asarray(v) - self.loc) / self.scale

    def inv(self, z):
        return np.asarray(z) * self.scale + self.loc


# ------------------------------------------------------------------------------------------------
# models: each returns a predictor d_hat(x: (B,)) -> (B,)
# ------------------------------------------------------------------------------------------------
def treatment(cfg: ToyConfig, model: str) -> tuple[str, str]:
    """(transform, estimate) a model is given: its own section's keys, else the top-level ones."""
    sec = getattr(cfg, model)
    return sec.transform or cfg.transform, getattr(sec, "estimate", None) or cfg.estimate


def _treatment_label(cfg: ToyConfig, model: str) -> str:
    """"asinh/median", with ", x̂0 clip 8" for a clipped DDPM; "" for the reference rows."""
    if model not in cfg.models:
        return ""
    clip = f", x̂0 clip {cfg.ddpm.clip:g}" if model == "ddpm" and cfg.ddpm.clip else ""
    return "/".join(treatment(cfg, model)) + clip


def _coords(transform: str):
    """(forward, inverse) of the target coordinates."""
    return (np.arcsinh, np.sinh) if transform == "asinh" else (np.asarray, np.asarray)


def fit_gp(x, d, cfg: ToyConfig, seed: int):
    nx, nd = _Robust(x), _Robust(d)
    if len(x) > cfg.gp.max_points:
        idx = np.random.default_rng(seed).choice(len(x), cfg.gp.max_points, replace=False)
        x, d = x[idx], d[idx]
    fwd, inv = _coords(treatment(cfg, "gp")[0])
    kern = ConstantKernel(1.0) * RBF(cfg.gp.length_scale) + WhiteKernel(cfg.gp.noise_level)
    gp = GaussianProcessRegressor(kern, n_restarts_optimizer=cfg.gp.restarts, random_state=seed)
    gp.fit(nx.fwd(x)[:, None], fwd(nd.fwd(d)))
    return lambda xq: nd.inv(inv(gp.predict(nx.fwd(xq)[:, None])))


def fit_dnn(x, d, cfg: ToyConfig, seed: int, device: str = "cpu"):
    nx, nd = _Robust(x), _Robust(d)
    transform, estimate = treatment(cfg, "dnn")
    fwd, inv = _coords(transform)
    torch.manual_seed(seed)
    layers, w = [], 1
    for _ in range(cfg.dnn.layers):
        layers += [torch.nn.Linear(w, cfg.dnn.hidden), torch.nn.Tanh()]
        w = cfg.dnn.hidden
    net = torch.nn.Sequential(*layers, torch.nn.Linear(w, 1)).to(device)
    X = torch.as_tensor(nx.fwd(x), dtype=torch.float32, device=device)[:, None]
    Y = torch.as_tensor(fwd(nd.fwd(d)), dtype=torch.float32, device=device)[:, None]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.dnn.lr)

    def step(k: int) -> float:      # full batch: 800 samples
        opt.zero_grad()
        err = net(X) - Y
        loss = torch.mean(err ** 2) if estimate == "mean" else torch.mean(err.abs())
        loss.backward()
        opt.step()
        return float(loss.detach())

    run_steps(step, cfg.dnn.steps, record_every=cfg.dnn.steps)    # the one training loop (models.training)
    net.eval()

    def predict(xq):
        with torch.no_grad():
            xt = torch.as_tensor(nx.fwd(xq), dtype=torch.float32, device=device)[:, None]
            return nd.inv(inv(net(xt).cpu().numpy()[:, 0]))

    return predict


def fit_ddpm(x, d, cfg: ToyConfig, seed: int, device: str = "cpu"):
    c = cfg.ddpm
    nx, nd = _Robust(x), _Robust(d)
    transform, estimate = treatment(cfg, "ddpm")
    core = DiffusionCore(cond_dim=1, x_dim=1, horizon=1, net="mlp", K=c.K, hidden=c.hidden, seed=seed, clip=c.clip,
                         backend=c.backend, device=device)
    fwd, inv = _coords(transform)
    core.fit(nx.fwd(x)[:, None].astype(np.float32), fwd(nd.fwd(d))[:, None, None].astype(np.float32),
             steps=c.steps, batch=c.batch, lr=c.lr)
    gen = torch.Generator().manual_seed(seed + 7)
    m = 1 if estimate == "sample" else c.n_samples

    def predict(xq):
        cond = np.repeat(nx.fwd(xq)[:, None], m, axis=0).astype(np.float32)
        s = core.sample(cond, generator=gen, sampler=c.sampler, steps=c.sample_steps)[:, 0, 0].reshape(len(xq), m)
        est = np.median(s, 1) if estimate == "median" else s.mean(1)     # the statistic in model coordinates,
        return nd.inv(inv(est))                                          # as the GP's and the DNN's

    return predict


FITTERS = {"gp": fit_gp, "dnn": fit_dnn, "ddpm": fit_ddpm}
#: the fitters that take ``device`` (torch); the GP is scikit-learn, CPU only
TORCH_FITTERS = ("dnn", "ddpm")


# ------------------------------------------------------------------------------------------------
# experiment
# ------------------------------------------------------------------------------------------------
def closed_loop(predict, cfg: ToyConfig, kind: str, rng: np.random.Generator) -> np.ndarray:
    """x(t) for every initial condition at once: (len(x0), steps + 1); u = -K x - d_hat(x)."""
    n = round(cfg.sim_s / cfg.dt)
    x = np.zeros((len(cfg.x0), n + 1))
    x[:, 0] = cfg.x0
    e = noise(rng, kind, (len(cfg.x0), n), cfg)
    for t in range(n):
        xt = x[:, t]
        dh = np.zeros_like(xt) if predict is None else np.asarray(predict(xt), dtype=float)
        u = -cfg.K * xt - dh
        x[:, t + 1] = xt + cfg.dt * (cfg.a * xt + u + d0(xt, cfg) + e[:, t])
    return x


def run_toy(cfg: ToyConfig, progress=None, device: str = "cpu") -> dict:
    """Run every (noise, model, seed); returns {"table": DataFrame, "t": (T,), "traces": {noise: {model:
    (runs, T)}}, "fit_s": {...}, "config": dict, "device": str}. ``progress(msg)`` is called per fitted
    model; ``device`` ("cpu" | "cuda") is where the torch models (dnn, ddpm) train and sample."""

    torch.set_num_threads(1)
    with threadpool_limits(1):  # sklearn's BLAS: one thread, like the torch parts
        return _run_toy(cfg, progress, device)


def _run_toy(cfg: ToyConfig, progress=None, device: str = "cpu") -> dict:
    if cfg.dt <= 0 or cfg.train_s < 10 * cfg.dt or cfg.sim_s <= cfg.final_window_s or cfg.final_window_s <= 0:
        raise UserError("toy: need dt > 0, train_s >= 10 dt and sim_s > final_window_s > 0 "
                        f"(got dt={cfg.dt}, train_s={cfg.train_s}, sim_s={cfg.sim_s}, "
                        f"final_window_s={cfg.final_window_s})")
    if not cfg.seeds or not cfg.x0:
        raise UserError("toy: seeds and x0 must be non-empty lists")
    if cfg.K <= cfg.a:
        raise UserError(f"toy: the gain K must exceed a for a stable loop (got K={cfg.K}, a={cfg.a})")
    names = list(REFERENCES) + list(cfg.models)
    traces = {k: {m: [] for m in names} for k in cfg.noises}
    fit_s = {k: {m: [] for m in cfg.models} for k in cfg.noises}
    derr: dict[str, dict[str, list]] = {k: {} for k in cfg.noises}
    grid = np.linspace(min(cfg.x0), max(cfg.x0), 41) if max(cfg.x0) > min(cfg.x0) else np.array(cfg.x0, float)
    for ki, kind in enumerate(cfg.noises):
        for seed in cfg.seeds:
            ss = np.random.SeedSequence([seed, ki])
            r_train, r_loop = (np.random.default_rng(s) for s in ss.spawn(2))
            x, d = training_data(cfg, kind, r_train)
            loop_state = r_loop.bit_generator.state
            preds = {"none": None, "oracle": lambda xq: d0(xq, cfg)}
            for m in cfg.models:
                t0 = time.perf_counter()
                preds[m] = FITTERS[m](x, d, cfg, seed, **({"device": device} if m in TORCH_FITTERS else {}))
                fit_s[kind][m].append(time.perf_counter() - t0)
                if progress:
                    progress(f"{kind} seed {seed}: fitted {m} in {fit_s[kind][m][-1]:.1f} s")
            for m in names:  # identical closed-loop noise for every model (common random numbers)
                rl = np.random.default_rng()
                rl.bit_generator.state = loop_state
                traces[kind][m].append(closed_loop(preds[m], cfg, kind, rl))
                if preds[m] is not None:
                    derr[kind].setdefault(m, []).append(
                        float(np.sqrt(np.mean((np.asarray(preds[m](grid)) - d0(grid, cfg)) ** 2))))
    n_last = round(cfg.final_window_s / cfg.dt)
    rows = []
    for kind in cfg.noises:
        Xo = np.concatenate(traces[kind]["oracle"])
        for m in names:
            X = np.concatenate(traces[kind][m])  # (seeds * len(x0), T)
            traces[kind][m] = X
            final = np.mean(np.abs(X[:, -n_last:]), axis=1)
            excess = np.mean(np.abs(X[:, -n_last:] - Xo[:, -n_last:]), axis=1)
            rows.append({"noise": kind, "model": m,
                         "treatment": _treatment_label(cfg, m), "runs": len(final), "final_abs_x_mean": float(np.mean(final)),
                             "final_abs_x_std": float(np.std(final)), "final_abs_x_median": float(np.median(final)),
                             "final_abs_x_max": float(np.max(final)),
                             "excess_mean": float(np.mean(excess)), "excess_std": float(np.std(excess)),
                             "excess_median": float(np.median(excess)),
                             "d_rmse": float(np.mean(derr[kind][m])) if m in derr[kind] else float("nan"),
                             "fit_s": float(np.mean(fit_s[kind][m])) if m in fit_s[kind] else 0.0})
    t = np.arange(round(cfg.sim_s / cfg.dt) + 1) * cfg.dt
    return {"table": pd.DataFrame(rows), "t": t, "traces": traces, "config": cfg.model_dump(), "device": device}


def toy_markdown(result: dict) -> str:
    tab = result["table"]
    lines = ["# Toy 1-D experiment: final error over the last second, over runs (seeds x initial conditions)", "",
             ("| noise | model | targets/estimate | runs | mean abs(x) | std | median | max | excess mean | "
              "excess median | d RMSE |"), "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in tab.itertuples():
        lines.append(f"| {r.noise} | {r.model} | {r.treatment} | {r.runs} | {r.final_abs_x_mean:.4f} | {r.final_abs_x_std:.4f} | "
                     f"{r.final_abs_x_median:.4f} | {r.final_abs_x_max:.4f} | {r.excess_mean:.4f} | "
                     f"{r.excess_median:.4f} | {r.d_rmse:.4f} |")
    lines += ["", ("`none`: no compensation (d_hat = 0); `oracle`: d_hat = d0(x), the noise floor. "
              "excess = mean abs(x - x_oracle) over the last second with the same disturbance draws (the "
              "error due to the model alone); d RMSE = RMS of d_hat - d0 on the initial-condition range. "
              "targets/estimate: the target coordinates each model learns in and the statistic of its "
              "predictive distribution it is flown with (ddbench/analysis/toy.py, equal treatment)."), ""]
    return "\n".join(lines)


def write_toy_outputs(result: dict, out_dir: str | Path) -> dict[str, Path]:
    """toy.md, toy.csv, toy.json (table + config), toy.png (convergence, as paper Fig. 2) and
    provenance.json (config, package versions, git revision)."""

    out = Path(out_dir)
    paths = {"md": out / "toy.md", "csv": out / "toy.csv", "json": out / "toy.json", "png": out / "toy.png"}
    write_text(paths["md"], toy_markdown(result))
    write_text(paths["csv"], result["table"].to_csv(index=False))
    write_json(paths["json"], {"table": result["table"].to_dict(orient="records"), "config": result["config"],
                               "device": result.get("device", "cpu")})
    convergence_figure(result["t"], result["traces"], paths["png"])
    paths["provenance"] = write_json(out / "provenance.json", provenance(result["config"], None,
                                                                          device=result.get("device", "cpu")))
    return paths
