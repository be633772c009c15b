"""Public helpers for model authors (used by the GP, SN-DNN and GPT baselines): config presets
validated with one-line errors, seeded mini-batches, a resumable training loop, validation RMSE and
weight files that fail with one-line :class:`DataError` messages. See ``docs/writing-a-model.md``.

* :func:`resolve_config` — preset defaults + overrides, validated by a pydantic model;
* :func:`checkpoint_norm` — the normaliser as a checkpoint restores it (set ``self.norm`` to it);
* :func:`first_step_rmse`, :func:`predict_in_chunks`, :func:`val_subset` — validation;
* :func:`torch_generator`, :func:`train_loop` — seeded, resumable Adam(W) training (on the one
  loop, :func:`ddbench.models.training.run_steps`);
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
import torch

from ddbench.config import StrictModel, validate
from ddbench.data.dataset import Normaliser
from ddbench.errors import DataError
from ddbench.io import write_bytes
from ddbench.models.base import FitReport
from ddbench.models.training import Checkpoint, run_steps

C = TypeVar("C", bound=StrictModel)


def resolve_config(cfg_cls: type[C], presets: dict[str, dict[str, Any]], preset: str,
                   overrides: dict[str, Any], model: str) -> C:
    """Preset defaults updated by user overrides, validated (unknown key / bad type -> ConfigError)."""
    return validate(cfg_cls, {**presets[preset], **overrides}, f"model {model} (preset {preset}) config")


def checkpoint_norm(norm):
    """The normaliser exactly as a checkpoint will restore it (float64 via its dict form), so a
    loaded model predicts bit-for-bit what the fitted one did (data.norm may be float32)."""

    return Normaliser.from_dict(norm.to_dict())


def predict_in_chunks(fn: Callable[[Any], np.ndarray], split, chunk: int = 4096) -> np.ndarray:
    """Apply ``fn(ctx) -> (b, h, 3)`` to a SequenceSplit in chunks (bounded memory)."""
    outs = [fn(split.context(slice(i, i + chunk))) for i in range(0, len(split), chunk)]
    return np.concatenate(outs) if outs else np.zeros((0, 1, 3))


def torch_generator(seed: int):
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
    """Mini-batch training on the one training loop (:func:`ddbench.models.training.run_steps`, which
    owns the steps, curve, progress, divergence check and checkpoints): Adam(W) with linear warm-up lr·min(1, (k+1)/warmup), optional global
    grad-norm clip; ``step_fn(idx)`` returns the loss tensor for training rows ``idx``;
    ``after_step()`` runs after each optimiser step (SN-DNN's spectral projection); ``val_fn()``
    (validation RMSE, N) every ``val_every`` steps and at the end; the curve also records the EMA
    training loss every ``steps // 50`` steps; ``progress(step, steps, {"loss", ["val_rmse"]})``.

    Resumable: with ``module`` (the nn.Module owning ``params``), ``checkpoint_path`` and
    ``checkpoint_every``, the weights, optimiser, schedule, batch order, RNG states and curve are
    saved atomically every ``checkpoint_every`` steps; ``resume=True`` continues from that file, and
    the finished model is then the one an uninterrupted run gives (same seed, same data).

    Returns a FitReport with the curve, last train loss (EMA 0.95) and wall time.
    """

    opt_cls = torch.optim.AdamW if adamw else torch.optim.Adam
    opt = opt_cls(params, lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: min(1.0, (k + 1) / warmup) if warmup > 0 else 1.0)
    rng = np.random.default_rng(seed)
    batches = _Batches(rng, n_train, max(1, min(batch, n_train)))
    t0 = time.perf_counter()

    def step(k: int) -> float:
        loss = step_fn(batches.next())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()
        sched.step()
        if after_step is not None:
            after_step()
        return float(loss.detach())

    ck = None
    if checkpoint_path is not None and module is not None:
        ck = _train_state(Path(checkpoint_path), checkpoint_every, model, n_train, module, opt, sched, rng,
                          batches)
    run = run_steps(step, steps, train_loss="ema", record_every=max(1, steps // 50),
                    validate=(lambda k: {"val_rmse": float(val_fn())}) if val_fn is not None else None,
                    val_every=val_every, progress=progress, info=_loss_info, checkpoint=ck, resume=resume,
                    diverged=model)
    return FitReport(model, preset, steps=steps, train_loss=run.loss.ema, wall_s=time.perf_counter() - t0,
                     curve=run.curve)


class _Batches:
    """Mini-batches of training-row indices, without replacement: a new permutation when the next
    batch no longer fits in the current one."""

    def __init__(self, rng: np.random.Generator, n: int, batch: int):
        self.rng, self.n, self.batch = rng, n, batch
        self.perm, self.pos = rng.permutation(n), 0

    def next(self) -> np.ndarray:
        if self.pos + self.batch > self.n:
            self.perm, self.pos = self.rng.permutation(self.n), 0
        idx = self.perm[self.pos:self.pos + self.batch]
        self.pos += self.batch
        return idx


def _loss_info(loss, rec) -> dict[str, Any]:
    """train_loop's progress info: the EMA loss, and the validation RMSE at a validation step."""
    return {"loss": loss.ema, **({"val_rmse": rec["val_rmse"]} if rec is not None and "val_rmse" in rec else {})}


def _train_state(path: Path, every: int, model: str, n_train: int, module, opt, sched, rng, batches):
    """train_loop's resumable state (:class:`ddbench.models.training.Checkpoint`): weights, optimiser,
    schedule, batch order and RNG states; refused for another number of training windows."""

    def state() -> dict[str, Any]:
        return {"module": module.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "perm": torch.from_numpy(batches.perm), "pos": batches.pos, "n_train": n_train}

    def load_state(st: dict[str, Any]) -> None:
        if st.get("n_train") != n_train:
            raise DataError(f"{path}: cannot resume {model} training: saved for {st.get('n_train')} training "
                            f"windows, this dataset has {n_train} (a different dataset or horizon)")
        module.load_state_dict(st["module"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        batches.perm, batches.pos = st["perm"].numpy(), int(st["pos"])

    return Checkpoint(path, every, state, load_state, what=model, before_progress=True,
                      keys=("module", "opt", "sched", "rng", "torch_rng", "perm", "pos", "ema", "curve", "step"))


def val_subset(split, n: int = 512, seed: int = 0):
    """At most ``n`` validation windows, a fixed random choice: cheap validation during training."""
    if len(split) <= n:
        return split
    return split.subset(np.sort(np.random.default_rng(seed).choice(len(split), n, replace=False)))


# ---- weight files -------------------------------------------------------------------------------
def save_torch(path: Path, fmt: str, version: int, state: dict[str, Any]) -> None:
    """Write ``{"format", "version", "state"}`` with torch.save, atomically."""

    buf = io.BytesIO()
    torch.save({"format": fmt, "version": version, "state": state}, buf)
    write_bytes(path, buf.getvalue())


def load_torch(path: Path, fmt: str, version: int) -> dict[str, Any]:
    """Read a file written by :func:`save_torch`; anything else (missing, truncated, another
    model's weights, another format version) raises a one-line DataError naming the file."""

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
