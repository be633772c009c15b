"""``ddbench train``: fit one registered residual model on a flight-log directory and save a checkpoint.

The checkpoint directory holds ``model.json`` (model, preset, config, normaliser, provenance),
the model's weights, ``fit.json`` (the FitReport) and ``training-curve.png``.
"""

from __future__ import annotations

import inspect
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from matplotlib.figure import Figure

from ddbench import registry
from ddbench.data.dataset import SequenceDataset
from ddbench.data.features import FeatureSpec
from ddbench.device import resolve_device
from ddbench.errors import UserError
from ddbench.io import save_figure, write_json
from ddbench.models.base import construct
from ddbench.models.linear_head import LinearHead
from ddbench.provenance import backend_of, provenance


def load_dataset(data: str | Path, horizon: int, context: int = 20, seed: int = 0, val_split: str | None = None,
                 val_fraction: float | None = None, features: FeatureSpec | None = None) -> SequenceDataset:
    """A saved SequenceDataset directory, or a directory of flight logs to cut into windows, split
    by ``val_split`` / ``val_fraction`` (None: "auto" / 0.2, :mod:`ddbench.data.dataset`)."""
    data = Path(data)
    if (data / "dataset.json").is_file():
        if val_split is not None or val_fraction is not None or features is not None:
            raise UserError(f"{data}: a saved dataset keeps its own train/validation split and features; "
                            "--val-split/--val-fraction/--features apply to a folder of flight logs")
        ds = SequenceDataset.load(data)
        if ds.horizon < horizon:
            raise UserError(f"{data}: dataset horizon {ds.horizon} < requested horizon {horizon}")
        return ds
    return SequenceDataset.from_logs(data, horizon=horizon, context=context, seed=seed,
                                     val_split=val_split or "auto",
                                     val_fraction=0.2 if val_fraction is None else val_fraction,
                                     features=features)


def build_model(name: str, preset: str, horizon: int | None = None, seed: int | None = None, **config: Any):
    """The registered model ``name``, given the keys its constructor accepts (see
    :func:`ddbench.models.base.construct`)."""

    return construct(registry.models.get(name), name, horizon=horizon, preset=preset, seed=seed, config=config)


def train_model(name: str, data: str | Path, preset: str = "tiny", *, out: str | Path, seed: int = 0,
                horizon: int | None = None, resume: bool = False, config: dict[str, Any] | None = None,
                progress: Callable[[int, int, dict], None] | None = None, dataset: SequenceDataset | None = None,
                threads: int = 1, val_split: str | None = None, val_fraction: float | None = None,
                device: str | None = None, features: FeatureSpec | None = None,
                linear_head: bool = False) -> dict[str, Any]:
    """Fit and save. ``threads``: torch intra-op threads (1 by default: on 2 shared cores more
    threads were measured much slower, and matrix workers each train with one). ``device``:
    "cpu" | "cuda" | "auto" (None = auto: a GPU when torch sees one and the model can use it,
    :mod:`ddbench.device`); recorded in the checkpoint and its provenance. ``features``: the
    model's condition (:mod:`ddbench.data.features`; None = the paper's p, v, a, u_prev).
    ``linear_head``: wrap the model in :class:`ddbench.models.linear_head.LinearHead` (it learns
    what a ridge map of its condition leaves)."""

    torch.set_num_threads(max(1, int(threads)))
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    cfg = {"seed": seed, **(config or {})}
    model = build_model(name, preset, horizon, **cfg)
    check = getattr(model, "check_features", None)
    if callable(check):                  # a model that reads given features: refuse a list without them now
        check(features or FeatureSpec())
    component = registry.models.info(name)
    model.to_device(resolve_device(device, tuple(model.devices)))
    ds = dataset if dataset is not None else load_dataset(data, model.horizon, seed=seed, val_split=val_split,
                                                          val_fraction=val_fraction, features=features)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fit_kw: dict[str, Any] = {"progress": progress}
    params = inspect.signature(model.fit).parameters      # the wrapped model's, under a linear head
    if "checkpoint_dir" in params:
        fit_kw["checkpoint_dir"] = out / "train-state"
    if "resume" in params:
        fit_kw["resume"] = resume
    if linear_head:
        model = LinearHead(model)
    t0 = time.perf_counter()
    report = model.fit(ds, **fit_kw)
    if getattr(model, "norm", None) is None:
        raise UserError(f"model {name}: fit() did not set self.norm (set it to data.norm; "
                        f"see docs/writing-a-model.md)")
    report.wall_s = report.wall_s or time.perf_counter() - t0
    prov = provenance({"model": name, "preset": preset, "config": cfg, "data": str(data), "linear_head": linear_head,
                       "horizon": model.horizon, "features": ds.features}, seed, device=model.device, dataset={"train_windows": len(ds.train),
                                                                "val_windows": len(ds.val),
                                                                "flights": len(ds.flights), **ds.split},
                      component=component, backend=backend_of(model))
    model.save(out, provenance=prov)
    write_json(out / "fit.json", report.to_dict())
    curve_png = training_curve(report, out / "training-curve.png")
    return {"model": name, "preset": preset, "checkpoint": str(out), "steps": report.steps, "device": model.device,
            "train_loss": report.train_loss, "val_rmse_n": report.val_rmse, "wall_s": report.wall_s,
            "backend": backend_of(model),
            "curve_png": str(curve_png) if curve_png else None}


def training_curve(report, path: Path) -> Path | None:
    if not report.curve:
        return None

    steps = [c.get("step", i) for i, c in enumerate(report.curve)]
    fig = Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    if any("train_loss" in c for c in report.curve):
        ax.plot(steps, [c.get("train_loss", np.nan) for c in report.curve], label="train loss")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    if any("val_rmse" in c for c in report.curve):
        ax2 = ax.twinx()
        vs = [(s, c["val_rmse"]) for s, c in zip(steps, report.curve) if "val_rmse" in c]
        ax2.plot(*zip(*vs), "o-", color="C1", label="val RMSE (N)")
        ax2.set_ylabel("validation RMSE (N)")
    ax.set_title(f"{report.model} ({report.preset})")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    return path
