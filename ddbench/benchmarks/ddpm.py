"""Latency and training-speed measurements of the DDPM model (ratios against eager in the same run).

The timing harness of the suite's ``sampler`` and ``train`` parts and of the scripts beside it.

All timings: one thread (``torch.set_num_threads(1)``), medians over ``repeats`` repeats, eager and
fast calls interleaved repeat by repeat so that load from other processes hits both alike
(:func:`timed_calls`; the sampler's in warm blocks, :data:`SAMPLER_BLOCK`). Milliseconds; keys ending
in ``_cpu_ms`` are the calling thread's CPU time (what a call costs on an idle core).
"""

from __future__ import annotations

import ctypes
import time
from collections.abc import Callable

import numpy as np
import torch

from ddbench.accel import train_kernels
from ddbench.accel.build import build_info
from ddbench.models.ddpm.core import DiffusionCore


def timed_calls(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 2,
                block: int = 1) -> dict[str, dict[str, np.ndarray]]:
    """Per function, (repeats,) arrays ``wall`` and ``cpu`` (this thread's CPU time) in ms: in each
    repeat every function in turn is called once untimed (its caches warm again after the others
    ran) and then ``block`` times timed, and the repeat's figure is the median of those ``block``.
    With ``block = 1`` there is no untimed call: each timed call follows the previous function's
    (a small native call right after an eager one then runs with its weights evicted)."""
    if block < 1:
        raise ValueError("timed_calls: block must be >= 1")
    for f in fns.values():
        for _ in range(warmup):
            f()
    out = {k: {"wall": np.empty(repeats), "cpu": np.empty(repeats)} for k in fns}
    for r in range(repeats):
        for k, f in fns.items():
            if block > 1:
                f()
            wall, cpu = [], []
            for _ in range(block):
                t0, c0 = time.perf_counter(), time.thread_time()
                f()
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
            out[k]["wall"][r], out[k]["cpu"][r] = 1e3 * np.median(wall), 1e3 * np.median(cpu)
    return out


def _median_ms(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 2,
               clock: str = "wall", block: int = 1) -> dict[str, float]:
    """Median ms per call over :func:`timed_calls`; ``clock="cpu"`` uses this thread's CPU time
    (robust to a loaded machine: time the thread spends descheduled is not counted)."""
    res = timed_calls(fns, repeats, warmup, block)
    return {k: float(np.median(v[clock])) for k, v in res.items()}


#: timed calls per repeat of a sampler configuration (after one untimed call): consecutive calls, as a
#: flight or a prediction run makes them, not a native call right after an eager one evicted its weights
SAMPLER_BLOCK = 3


def paper_core(horizon: int = 16, seed: int = 0, **kw) -> DiffusionCore:
    """The paper-size network (dim 16, mults (1, 2, 4, 8), K = 20) with its initial weights."""
    return DiffusionCore(12, 3, horizon, dim=16, dim_mults=(1, 2, 4, 8), seed=seed, **kw)


def _isa_info(lib) -> dict:
    """The ISA build, compiler flags and CPU model of a native library (and the vector path the
    C source selected for it, ``kernel_isa``, where the library reports one)."""

    info = build_info(lib)
    if lib is not None and hasattr(lib, "dd_isa"):
        lib.dd_isa.restype = ctypes.c_char_p
        info["kernel_isa"] = lib.dd_isa().decode()
    return info


def sampler_bench(repeats: int = 20, horizon: int = 16, few_steps=(1, 2, 4, 8, 20), backend: str = "auto",
                  isa: str = "native") -> dict:
    """K = 20 ancestral sample of the paper-size net, on ``backend`` vs eager at B = 1 and 10, plus
    few-step DDIM / DPM-Solver++ latencies (``backend``, B = 1) and the max |Δ| to eager under the same
    noise; the native library built for ``isa`` (:data:`ddbench.accel.build.ISAS`)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    core = paper_core(horizon, backend=backend, isa=isa)
    native = core.native_sampler().native if core.backend.native("sampler") else None
    out: dict = {"n_params": core.n_params, "fast_build_s": time.perf_counter() - t0, "repeats": repeats,
                 "threads": torch.get_num_threads(), "horizon": horizon, "backend": core.backend.runs("sampler"),
                 "backend_record": core.backend.record()}
    out.update(_isa_info(native.lib if native is not None else None))
    g = torch.Generator().manual_seed(0)
    max_diff = 0.0
    for B in (1, 10):
        c = torch.randn(B, 12, generator=g)
        noise = core.draw(B, "ddpm", None, g)

        def fast(c=c, noise=noise):
            return core.sample_tensor(c, noise=noise)

        def eager(c=c, noise=noise):
            return core.sample_tensor(c, noise=noise, backend="eager")

        max_diff = max(max_diff, float((fast() - eager()).abs().max()))
        r = timed_calls({"fast": fast, "eager": eager}, repeats, block=SAMPLER_BLOCK)
        for key, name in (("fast", "ddpm"), ("eager", "eager")):
            out[f"{name}_k20_b{B}_ms"] = float(np.median(r[key]["wall"]))
            out[f"{name}_k20_b{B}_cpu_ms"] = float(np.median(r[key]["cpu"]))
        out[f"speedup_b{B}"] = float(np.median(r["eager"]["wall"] / r["fast"]["wall"]))
    out["max_abs_diff"] = max_diff
    out["target_b1_ms"], out["target_b10_ms"] = 3.0, 12.0
    out["meets_b1"], out["meets_b10"] = out["ddpm_k20_b1_ms"] <= 3.0, out["ddpm_k20_b10_ms"] <= 12.0
    c = torch.randn(1, 12, generator=g)
    fns = {}
    for sampler in ("ddim", "dpmpp"):
        for s in few_steps:
            noise = core.draw(1, sampler, s, g)
            fns[f"{sampler}_s{s}_b1_ms"] = (lambda sm=sampler, st=s, nz=noise:
                                           core.sample_tensor(c, noise=nz, sampler=sm, steps=st))
    out.update(_median_ms(fns, repeats, block=SAMPLER_BLOCK))
    out["timed_block"] = SAMPLER_BLOCK
    return out


def _plain_eager_steps(core: DiffusionCore, c: np.ndarray, x: np.ndarray, steps: int, batch: int,
                       lr: float = 2e-4) -> None:
    """The textbook PyTorch loop the baseline is: the eager network (``core`` must have the eager
    backend), per-parameter Adam, clipping and EMA updates."""
    net, ema = core.net, core.ema
    opt = torch.optim.Adam(net.parameters(), lr=lr, foreach=False)
    g = torch.Generator().manual_seed(0)
    ct, xt = torch.from_numpy(c), torch.from_numpy(x)
    for _ in range(steps):
        idx = torch.randint(0, len(ct), (batch,), generator=g)
        loss = core.loss(ct[idx], xt[idx], g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0, foreach=False)
        opt.step()
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), net.parameters()):
                pe.mul_(0.995).add_(p.detach(), alpha=0.005)


def train_bench(steps: int = 5, batch: int = 256, horizon: int = 16, threads: int = 1, rounds: int = 5,
                backend: str = "auto", isa: str = "native") -> dict:
    """Milliseconds per Adam step (forward, backward, clip, update, EMA) of the paper preset at batch 256.

    Ways of running a step, each timed over ``steps`` steps after one untimed warm-up step (the
    first step after a change of thread count pays for re-sizing the thread pools, which a training
    run does once), all of them in every one of ``rounds`` rounds of the same run:

    * ``train_ms`` / ``train_2threads_ms``: ``DiffusionCore.fit`` as ``ddbench train [--threads 2]``
      runs it on ``backend`` (native: the training tape of :mod:`ddbench.accel.tape`, Adam, clipping
      and EMA each one call on flat buffers, :mod:`ddbench.accel.flat`) with ``threads`` (default 1) and 2;
    * ``train_plain_eager_ms`` / ``train_plain_eager_2threads_ms``: the plain eager loop
      (:func:`_plain_eager_steps`) with 1 and 2 torch threads;
    * ``train_eager_fit_ms``: ``fit`` on the eager backend (what the bookkeeping alone gives).

    Times are medians over the rounds. The speed-up is paired: per round, the faster eager loop
    (1 or 2 threads: eager PyTorch given both cores) over the faster ``fit`` (1 or 2 threads), and
    ``train_best_speedup_vs_plain`` is the median of those ratios (``..._range`` their min and max),
    so that the machine's drift between rounds cancels.
    """

    torch.set_num_threads(threads)
    core = paper_core(horizon, backend=backend, isa=isa)
    eager = paper_core(horizon, backend="eager")
    rng = np.random.default_rng(0)
    c = rng.normal(size=(batch * 4, 12)).astype(np.float32)
    x = rng.normal(size=(batch * 4, horizon, 3)).astype(np.float32)

    def fit(cr: DiffusionCore, n_threads: int, n_steps: int):
        torch.set_num_threads(n_threads)
        cr.fit(c, x, steps=n_steps, batch=batch, lr=2e-4)

    def plain(n_threads: int, n_steps: int):
        torch.set_num_threads(n_threads)
        _plain_eager_steps(eager, c, x, n_steps, batch)

    runs = {"train_ms": lambda n: fit(core, threads, n), "train_2threads_ms": lambda n: fit(core, 2, n),
            "train_eager_fit_ms": lambda n: fit(eager, threads, n),
            "train_plain_eager_ms": lambda n: plain(1, n), "train_plain_eager_2threads_ms": lambda n: plain(2, n)}
    times: dict[str, list[float]] = {k: [] for k in runs}
    cpu: list[float] = []
    ratios: list[float] = []
    try:
        for f in runs.values():                                    # warm-up (builds the kernels too)
            f(2)
        for _ in range(rounds):
            for k, f in runs.items():
                f(1)                                               # untimed: after the thread switch
                t0, c0 = time.perf_counter(), time.process_time()
                f(steps)
                times[k].append((time.perf_counter() - t0) / steps * 1e3)
                if k == "train_ms":
                    cpu.append((time.process_time() - c0) / steps * 1e3)
            best = min(times["train_ms"][-1], times["train_2threads_ms"][-1])
            base = min(times["train_plain_eager_ms"][-1], times["train_plain_eager_2threads_ms"][-1])
            ratios.append(base / best)
    finally:
        torch.set_num_threads(threads)
    out = {k: float(np.median(v)) for k, v in times.items()}
    ms = out["train_ms"]
    base = min(out["train_plain_eager_ms"], out["train_plain_eager_2threads_ms"])
    best = min(ms, out["train_2threads_ms"])
    speedup = float(np.median(ratios))
    if core.backend.native("training"):
        out.update({f"train_{k}": v for k, v in _isa_info(train_kernels.load(isa)).items()})
    out.update({"train_cpu_ms": float(np.median(cpu)), "train_backend": core.backend.runs("training"),
                "train_backend_record": core.backend.record(),
                "train_speedup_vs_plain": base / ms, "train_vs_jax_reference_561ms": 561.0 / ms,
                "train_best_ms": best, "train_best_speedup_vs_plain": speedup,
                "train_best_speedup_vs_plain_range": [float(min(ratios)), float(max(ratios))],
                "train_best_vs_jax_reference_561ms": 561.0 / best,
                "train_meets_2x": speedup >= 2.0, "batch": batch, "train_threads": threads, "rounds": rounds,
                "paper_50k_steps_h": best * 50_000 / 3.6e6})
    return out


def energy_score(samples: np.ndarray, y: np.ndarray) -> float:
    """Mean energy score (N): ES = E‖X - y‖ - ½ E‖X - X'‖, samples (N, m, d), y (N, d) (lower = better)."""
    d1 = np.linalg.norm(samples - y[:, None], axis=-1).mean(axis=1)
    diff = samples[:, :, None] - samples[:, None, :]
    m = samples.shape[1]
    d2 = np.linalg.norm(diff, axis=-1).sum(axis=(1, 2)) / (m * (m - 1))
    return float(np.mean(d1 - 0.5 * d2))


def few_step_curve(model, data_split, steps=(1, 2, 4, 8, 20), samplers=("ddim", "dpmpp"), n_samples: int = 8,
                   max_rows: int = 256, repeats: int = 10, seed: int = 0) -> list[dict]:
    """Latency (ms, B = 1 call), RMSE (N, first horizon step, one sample) and energy score (N, whole
    horizon, ``n_samples`` draws) of a fitted DDPMResidualModel on a SequenceSplit, for each sampler
    and step count; plus the K-step ancestral DDPM as the reference row."""
    torch.set_num_threads(1)
    rows = np.random.default_rng(seed).permutation(len(data_split))[:max_rows]
    cond = data_split.cond[rows]
    target = data_split.target[rows, : model.horizon]
    N = len(rows)
    configs = [("ddpm", None)] + [(s, k) for s in samplers for k in steps]
    out = []
    for sampler, k in configs:
        g = torch.Generator().manual_seed(seed)
        H = model._sample_N(np.repeat(cond, n_samples, axis=0), g, sampler, k).reshape(N, n_samples, -1)
        first = H.reshape(N, n_samples, model.horizon, 3)[:, 0, 0]
        rmse = float(np.sqrt(np.mean(np.sum((first - target[:, 0]) ** 2, axis=-1))))
        es = energy_score(H, target.reshape(N, -1))
        lat = _median_ms({"x": lambda g=g, s=sampler, k=k: model._sample_N(cond[:1], g, s, k)}, repeats)["x"]
        out.append({"sampler": sampler, "steps": k or model.core.K, "latency_ms": lat, "rmse_N": rmse,
                    "energy_score_N": es})
    return out
