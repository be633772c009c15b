"""The one training loop of ddbench's torch models (issue #35 item 3): :func:`run_steps`.

The loop owns what every training run shares: the iteration over steps, the running training loss
(:class:`RunningLoss`), the curve records and the validation cadence, the ``progress(step, steps,
info)`` callback, the divergence check, and the resumable state (:class:`Checkpoint`: its cadence,
the atomic write, the read with a one-line :class:`DataError`, the resume). A model passes in what
is its own: ``step(k) -> loss`` (draw the batch, the optimiser step; ``k`` counts from 1), the
validation it records, and the ``state()`` / ``load_state(st)`` of its checkpoints.

Its users: :func:`ddbench.models.torch_util.train_loop` (mini-batch Adam(W): the SN-DNN and GPT
baselines), :meth:`ddbench.models.ddpm.core.DiffusionCore.fit` (the DDPM, its native training
kernels inside its ``step``; the toy DDPM too) and :func:`ddbench.analysis.toy.fit_dnn` (full batch).

Per step ``k``, in this order: ``step(k)``; the running loss; the divergence check; a curve record at
a validation step (``validate(k)``'s fields) or a record step; then the progress call and the
checkpoint write (their order is the checkpoint's ``before_progress``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ddbench.accel.gcpause import young_collections_only
from ddbench.errors import DataError
from ddbench.io import atomic_path

#: the running training loss a curve records: "ema" (0.95, from the first finite loss; saved in the
#: checkpoint) or "mean" (the mean since the previous record; not saved, a resumed run starts afresh)
TRAIN_LOSSES = ("ema", "mean")


class RunningLoss:
    """The training loss so far: ``ema`` (d = 0.95, starting from the first finite value) and the
    mean since the last record (``mean``); ``value`` is the one ``kind`` names."""

    def __init__(self, kind: str = "ema"):
        if kind not in TRAIN_LOSSES:
            raise ValueError(f"RunningLoss: kind must be one of {TRAIN_LOSSES} (got {kind!r})")
        self.kind = kind
        self.ema = float("nan")
        self.sum, self.n = 0.0, 0

    def add(self, v: float) -> None:
        self.ema = v if not math.isfinite(self.ema) else 0.95 * self.ema + 0.05 * v
        self.sum += v
        self.n += 1

    @property
    def mean(self) -> float:
        return self.sum / self.n

    @property
    def value(self) -> float:
        return self.ema if self.kind == "ema" else self.mean

    def recorded(self) -> None:
        """A record was made: the mean starts again."""
        self.sum, self.n = 0.0, 0


@dataclasses.dataclass
class Checkpoint:
    """A resumable training state: the file, how often it is written, and the model's part of it.

    The file holds ``state()`` (what the model owns: weights, optimiser, schedule, generators, batch
    order) and the loop's part: ``step``, ``curve`` and, for the "ema" training loss, ``ema``. ``keys``
    are the keys a readable file must hold, the model's and the loop's, in the order the file lays
    them out; keys of ``state()`` not among them follow. ``load_state(st)`` restores the model's part
    (and may refuse the file with a DataError). ``every``: a write every ``every`` steps and at the
    last (0 or None: none; a resume still reads the file). ``what`` names the model in errors.
    ``before_progress``: the write of a step comes before its progress call (else after it)."""
    path: Path
    every: int | None
    state: Callable[[], dict[str, Any]]
    load_state: Callable[[dict[str, Any]], None]
    keys: tuple[str, ...]
    what: str
    before_progress: bool = True

    def write(self, loop_part: dict[str, Any]) -> None:
        full = {**self.state(), **loop_part}
        laid_out = {k: full[k] for k in self.keys} | {k: v for k, v in full.items() if k not in self.keys}
        with atomic_path(self.path) as tmp:
            torch.save(laid_out, tmp)

    def read(self) -> dict[str, Any]:
        try:
            st = torch.load(self.path, map_location="cpu", weights_only=True)
            for key in self.keys:
                st[key]
        except Exception as err:  # noqa: BLE001 — torch.load raises many types on a bad file
            raise DataError(f"{self.path}: cannot resume {self.what} training "
                            f"({type(err).__name__}: {err})") from None
        return st


@dataclasses.dataclass
class Run:
    """What :func:`run_steps` returns: the curve (records of the resumed part included) and the loss."""
    curve: list[dict[str, Any]]
    loss: RunningLoss
    wall_s: float


def record_info(loss: RunningLoss, rec: dict[str, Any] | None) -> dict[str, Any]:
    """The default progress info: the step's record, else the running training loss."""
    return rec if rec is not None else {"train_loss": loss.value}


def run_steps(step: Callable[[int], float], steps: int, *, train_loss: str = "ema", record_every: int,
              validate: Callable[[int], dict[str, Any]] | None = None, val_every: int = 0,
              timed: bool = False, progress=None,
              info: Callable[[RunningLoss, dict[str, Any] | None], dict[str, Any]] = record_info,
              checkpoint: Checkpoint | None = None, resume: bool = False, diverged: str | None = None,
              pause_gc: bool = False) -> Run:
    """Run steps ``start + 1 … steps`` of ``step(k) -> loss`` (``start`` = 0, or the step of the
    checkpoint when ``resume`` and its file exists).

    Records (``{"step", "train_loss"}`` — the ``train_loss`` kind of :class:`RunningLoss` — then
    ``"wall_s"`` since the loop began when ``timed``, then ``validate(k)``'s fields at a validation
    step): at every ``val_every``-th step and the last when ``validate`` is given (a validation
    step), and at every ``record_every``-th step and the last. ``progress(k, steps, info(loss,
    record or None))`` after every step. ``diverged`` (the model's name): a non-finite loss raises a
    DataError naming it. ``pause_gc``: the cyclic collector runs young collections only
    (:mod:`ddbench.accel.gcpause`; no full collections over a long run)."""
    loss = RunningLoss(train_loss)
    curve: list[dict[str, Any]] = []
    start = 0
    if resume and checkpoint is not None and checkpoint.path.is_file():
        st = checkpoint.read()
        checkpoint.load_state(st)
        start, curve = int(st["step"]), list(st["curve"])
        if train_loss == "ema":
            loss.ema = float(st["ema"])
    t0 = time.perf_counter()
    with _gc_paused(pause_gc) as tick:
        for k in range(start + 1, steps + 1):
            tick()
            v = step(k)
            loss.add(v)
            if diverged is not None and not math.isfinite(v):   # the step counted from 0, as it always was
                raise DataError(f"{diverged}: training diverged (loss {v}) at step {k - 1}; "
                                "lower lr or check the data")
            last = k == steps
            val_now = validate is not None and val_every and (k % val_every == 0 or last)
            rec = None
            if val_now or k % record_every == 0 or last:
                rec = {"step": k, "train_loss": loss.value}
                if timed:
                    rec["wall_s"] = time.perf_counter() - t0
                if val_now:
                    rec.update(validate(k))
                curve.append(rec)
                loss.recorded()
            _after_step(k, steps, rec, loss, curve, progress, info, checkpoint)
    return Run(curve, loss, time.perf_counter() - t0)


def _after_step(k, steps, rec, loss, curve, progress, info, checkpoint) -> None:
    """The progress call and the checkpoint write of step ``k``, in the checkpoint's order."""
    write = checkpoint is not None and checkpoint.every and (k % checkpoint.every == 0 or k == steps)
    loop_part = {**({"ema": loss.ema} if loss.kind == "ema" else {}), "step": k, "curve": curve}
    if write and checkpoint.before_progress:
        checkpoint.write(loop_part)
    if progress is not None:
        progress(k, steps, info(loss, rec))
    if write and not checkpoint.before_progress:
        checkpoint.write(loop_part)


def _gc_paused(pause: bool):
    if pause:
        return young_collections_only()
    return contextlib.nullcontext(lambda: None)
