"""Public helpers for model authors (used by the GP, SN-DNN and GPT baselines): config presets
validated with one-line errors, seeded mini-batches, a resumable training loop, validation RMSE and
weight files that fail with one-line :class:`DataError` messages. See ``docs/writing-a-model.md``.

* :func:`resolve_config` — preset defaults + overrides, validated by a pydantic model;
* :func:`checkpoint_norm` — the normaliser as a checkpoint restores it (set ``self.norm`` to it);
* :func:`first_step_rmse`, :func:`predict_in_chunks`, :func:`val_subset` — validation;
* :func:`torch_generator`, :func:`train_loop` — seeded, resumable Adam(W) training;
* :func:`save_torch`, :func:`load_torch`, :func:`load_state_dict` — weight files.
"""

from __future__ import annotations

import io
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ddbench.config import StrictModel, validate
from ddbench.errors import DataError

C = TypeVar("C", bound=StrictModel)


def resolve_config(cfg_cls: type[C], presets: dict[str, dict[str, Any]], preset: str,
                   overrides: dict[str, Any], model: str) -> C:
    """Preset defaults updated by user overrides, validated (unknown key / bad type -> ConfigError)."""
    return validate(cfg_cls, {**presets[preset], **overrides}, f"model {model} (preset {preset}) config")


def checkpoint_norm(norm):
    """The normaliser exactly as a checkpoint will restore it (float64 via its dict form), so a
    loaded model predicts bit-for-bit what the fitted one did (data.norm may be float32)."""
    from ddbench.data.dataset import Normaliser

    return Normaliser.from_dict(norm.to_dict())


def predict_in_chunks(fn: Callable[[Any], np.ndarray], split, chunk: int = 4096) -> np.ndarray:
    """Apply ``fn(ctx) -> (b, h, 3)`` to a SequenceSplit in chunks (bounded memory)."""
    outs = [fn(split.context(slice(i, i + chunk))) for i in range(0, len(split), chunk)]
    return np.concatenate(outs) if outs else np.zeros((0, 1, 3))


def torch_generator(seed: int):
    import torch

    g = torch.Generator()
    g.manual_seed(int(seed))
    return g


def train_loop(model: str, preset: str, *, params, step_fn: Callable[[np.ndarray], Any], n_train: int,
               steps: int, batch: int, lr: float, weight_decay: float = 0.0, warmup: int = 0,
               clip: float | None = None, adamw: bool = False, seed: int = 0,
               after_step: Callable[[], None] | None = None,
               val_fn: Callable[[], float] | None = None, val_every: int = 0,
               progress=None, module=None, checkpoint_path: str | Path | None = None,
               checkpoint_every: int = 0, resume: bool = False):
    """Mini-batch training: Adam(W) with linear warm-up lr·min(1, (k+1)/warmup), optional global
    grad-norm clip; ``step_fn(idx)`` returns the loss tensor for training rows ``idx``;
    ``after_step()`` runs after each optimiser step (SN-DNN's spectral projection); ``val_fn()``
    (validation RMSE, N) every ``val_every`` steps and at the end.

    Resumable: with ``module`` (the nn.Module owning ``params``), ``checkpoint_path`` and
    ``checkpoint_every``, the weights, optimiser, schedule, batch order, RNG states and curve are
    saved atomically every ``checkpoint_every`` steps; ``resume=True`` continues from that file, and
    the finished model is then the one an uninterrupted run gives (same seed, same data).

    Returns a FitReport with the curve, last train loss (EMA 0.95) and wall time.
    """
    import torch

    from ddbench.models.base import FitReport

    opt_cls = torch.optim.AdamW if adamw else torch.optim.Adam
    opt = opt_cls(params, lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: min(1.0, (k + 1) / warmup) if warmup > 0 else 1.0)
    rng = np.random.default_rng(seed)
    batch = max(1, min(batch, n_train))
    curve: list[dict[str, float]] = []
    t0 = time.perf_counter()
    perm, pos = rng.permutation(n_train), 0
    ema = float("nan")
    start = 0
    ck = Path(checkpoint_path) if checkpoint_path is not None and module is not None else None
    if resume and ck is not None and ck.is_file():
        st = _read_train_state(ck, model, n_train)
        module.load_state_dict(st["module"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        perm, pos, ema, curve, start = st["perm"].numpy(), int(st["pos"]), float(st["ema"]), \
            list(st["curve"]), int(st["step"])
    for k in range(start, steps):
        if pos + batch > n_train:
            perm, pos = rng.permutation(n_train), 0
        idx = perm[pos:pos + batch]
        pos += batch
        loss = step_fn(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()
        sched.step()
        if after_step is not None:
            after_step()
        lv = float(loss.detach())
        ema = lv if not np.isfinite(ema) else 0.95 * ema + 0.05 * lv
        if not np.isfinite(lv):
            raise DataError(f"{model}: training diverged (loss {lv}) at step {k}; lower lr or check the data")
        last = k == steps - 1
        if val_fn is not None and val_every and ((k + 1) % val_every == 0 or last):
            curve.append({"step": k + 1, "train_loss": ema, "val_rmse": float(val_fn())})
        elif (k + 1) % max(1, steps // 50) == 0 or last:
            curve.append({"step": k + 1, "train_loss": ema})
        if ck is not None and checkpoint_every and ((k + 1) % checkpoint_every == 0 or last):
            _write_train_state(ck, {"module": module.state_dict(), "opt": opt.state_dict(),
                                    "sched": sched.state_dict(), "rng": rng.bit_generator.state,
                                    "torch_rng": torch.get_rng_state(), "perm": torch.from_numpy(perm), "pos": pos,
                                    "ema": ema, "curve": curve, "step": k + 1, "n_train": n_train})
        if progress is not None:
            progress(k + 1, steps, {"loss": ema, **({"val_rmse": curve[-1]["val_rmse"]}
                                                   if curve and curve[-1]["step"] == k + 1 and "val_rmse" in curve[-1]
                                                   else {})})
    return FitReport(model, preset, steps=steps, train_loss=ema, wall_s=time.perf_counter() - t0, curve=curve)


def _write_train_state(path: Path, state: dict[str, Any]) -> None:
    import torch

    from ddbench.io import atomic_path

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def _read_train_state(path: Path, model: str, n_train: int) -> dict[str, Any]:
    import torch

    try:
        st = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("module", "opt", "sched", "rng", "torch_rng", "perm", "pos", "ema", "curve", "step"):
            st[key]
    except Exception as err:  # noqa: BLE001 — torch.load raises many types on a bad file
        raise DataError(f"{path}: cannot resume {model} training ({type(err).__name__}: {err})") from None
    if st.get("n_train") != n_train:
        raise DataError(f"{path}: cannot resume {model} training: saved for {st.get('n_train')} training "
                        f"windows, this dataset has {n_train} (a different dataset or horizon)")
    return st


def val_subset(split, n: int = 512, seed: int = 0):
    """At most ``n`` validation windows, a fixed random choice: cheap validation during training."""
    if len(split) <= n:
        return split
    return split.subset(np.sort(np.random.default_rng(seed).choice(len(split), n, replace=False)))


# ---- weight files -------------------------------------------------------------------------------
def save_torch(path: Path, fmt: str, version: int, state: dict[str, Any]) -> None:
    """Write ``{"format", "version", "state"}`` with torch.save, atomically."""
    import torch

    from ddbench.io import write_bytes

    buf = io.BytesIO()
    torch.save({"format": fmt, "version": version, "state": state}, buf)
    write_bytes(path, buf.getvalue())


def load_torch(path: Path, fmt: str, version: int) -> dict[str, Any]:
    """Read a file written by :func:`save_torch`; anything else (missing, truncated, another
    model's weights, another format version) raises a one-line DataError naming the file."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: weight file missing")
    try:
        with warnings.catch_warnings():   # a foreign pickle makes torch warn before it fails
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 (torch raises many types)
        raise DataError(f"{path}: unreadable or truncated weight file ({type(err).__name__})") from None
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise DataError(f"{path}: not a {fmt} weight file (format {got!r})")
    if obj.get("version") != version:
        raise DataError(f"{path}: {fmt} weight format version {obj.get('version')}, expected {version}")
    return obj["state"]


def load_state_dict(module, state: dict[str, Any], path: Path, model: str) -> None:
    """``module.load_state_dict(strict)`` with a one-line DataError on key or shape mismatch."""
    try:
        module.load_state_dict(state, strict=True)
    except (RuntimeError, KeyError, TypeError) as err:
        first = str(err).strip().splitlines()
        raise DataError(f"{path}: weights do not fit this {model} configuration "
                        f"({first[1].strip() if len(first) > 1 else first[0]})") from None
