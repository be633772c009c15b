"""The residual-model contract (sklearn-like), shared by DDPM, GP, SN-DNN, GPT and plugins.

A model learns p(H | zeta, u_prev) — the residual force H (N, world frame, paper eq. 3) over a
horizon — from a :class:`~ddbench.data.dataset.SequenceDataset`, in raw SI units at its interface
(each model normalises internally with ``data.norm`` and saves that normaliser in its checkpoint).

Checkpoint = a directory holding ``model.json`` (model name, class, horizon, preset/config,
normaliser, provenance) and whatever weight files the model writes. :func:`load_checkpoint` reads
``model.json``, looks the name up in the model registry and calls that class's ``load``.
"""

from __future__ import annotations

import inspect
import json
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ddbench import registry
from ddbench.data.dataset import Normaliser
from ddbench.data.features import FeatureSpec
from ddbench.errors import DataError, UserError
from ddbench.io import write_json
from ddbench.signature import construct as construct_accepting
from ddbench.types import COND_DIM, H_DIM, Context

PRESETS = ("paper", "cpu", "tiny")


@dataclass
class FitReport:
    model: str
    preset: str
    steps: int = 0
    train_loss: float = float("nan")
    val_rmse: float = float("nan")      # N, first step of the horizon, on the validation split
    wall_s: float = 0.0
    curve: list[dict[str, float]] = field(default_factory=list)   # [{"step", "train_loss", "val_rmse"?}]
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def predicts_leading_steps(model) -> bool:
    """Whether ``model.predict`` takes ``steps=k``: the caller needs only the first k horizon steps, and
    the model may return (B, k', 3) with k ≤ k' ≤ horizon, equal to the first k' steps of its full
    prediction (the closed loop asks for ``reuse`` steps). Models without it are called as ``predict(ctx)``."""

    try:
        return "steps" in inspect.signature(model.predict).parameters
    except (TypeError, ValueError):
        return False


class ResidualModel(ABC):
    """Base class of every residual model. Subclasses set ``name`` (equal to the name it is
    registered under) and implement the abstract methods; ``fit`` must set ``self.norm`` (usually
    ``data.norm``, the training set's normaliser), which ``check_context`` requires and ``save``
    writes into the checkpoint. The constructor receives ``horizon``, ``preset``, ``seed`` and the
    task's / ``--set`` config keys, each only if its signature accepts it (see :func:`construct`).
    Guide with a complete example: ``docs/writing-a-model.md``.

    * ``predict(ctx)`` -> (B, horizon, 3): a point estimate (stochastic models: one sample drawn with
      the model's own generator, seeded by :meth:`seed`; GP/DNN: the mean). A model whose rollout
      costs per step may accept ``predict(ctx, steps=k)`` and compute only the leading k steps
      (:func:`predicts_leading_steps`; the GPT does).
    * ``sample(ctx, n, rng)`` -> (B, n, horizon, 3): n draws (deterministic models repeat the mean).
    * ``sample_seeded(ctx, n, seeds)`` -> (B, n, horizon, 3): row i's n draws from its own seed, the
      same whatever the batch (``eval prediction`` batches windows through it; the default loops).
    """

    name: ClassVar[str] = "base"
    #: whether predictions are draws from a distribution (DDPM, GP) rather than a mean
    stochastic: ClassVar[bool] = False
    #: whether training depends on the seed (a task trains such a model once per ``train_seeds``
    #: entry; a deterministic fit — the references — is trained and flown once, for every seed)
    seed_dependent: ClassVar[bool] = True
    #: torch devices the model can train and sample on (:mod:`ddbench.device`); torch models add "cuda"
    devices: ClassVar[tuple[str, ...]] = ("cpu",)
    #: the device it trains / samples on now (:meth:`to_device`)
    device: str = "cpu"
    #: width of the condition (12 = the paper's p, v, a, u_prev) and its features
    #: (:class:`ddbench.data.features.FeatureSpec` dict; None = that default), set from the data by
    #: :meth:`check_data` and restored from the checkpoint
    cond_dim: int = COND_DIM
    features: dict[str, Any] | None = None

    def __init__(self, horizon: int = 16, preset: str = "tiny", **config: Any):
        if preset not in PRESETS:
            raise UserError(f"unknown preset '{preset}' for model {self.name}; expected one of {', '.join(PRESETS)}")
        self.horizon = int(horizon)
        self.preset = preset
        self.config = dict(config)
        self.norm = None  # ddbench.data.dataset.Normaliser, set by fit()
        self._rng = np.random.default_rng(0)

    # ---- contract ---------------------------------------------------------------------------
    @abstractmethod
    def fit(self, data, progress=None) -> FitReport:
        """Train on ``data.train`` (validate on ``data.val``) and set ``self.norm`` (e.g. to
        ``data.norm``). ``progress(step, total, info)`` if given."""

    @abstractmethod
    def predict(self, ctx: Context) -> np.ndarray:
        """(B, horizon, 3) residual forces in N."""

    def sample(self, ctx: Context, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """(B, n, horizon, 3). Default: repeat ``predict`` (deterministic models)."""
        mean = self.predict(ctx)
        return np.repeat(mean[:, None], n, axis=1)

    def sample_seeded(self, ctx: Context, n: int, seeds) -> np.ndarray:
        """(B, n, horizon, 3): row i's n draws are ``sample(row i, n, numpy.random.default_rng(seeds[i]))``,
        so they do not depend on which other rows share the call (``seeds``: B non-negative ints).

        Default: one :meth:`sample` call per row, so every model and plugin keeps working; a model whose
        rows are independent given their noise overrides it with one batched call that gives the same
        draws (the DDPM stacks rows × draws into one sampler call)."""
        seeds = np.asarray(seeds)
        if seeds.shape != (ctx.batch,):
            raise UserError(f"{self.name}: sample_seeded needs one seed per context row "
                            f"({ctx.batch}), got shape {seeds.shape}")
        if ctx.batch == 0:
            return np.zeros((0, n, self.horizon, H_DIM))
        return np.concatenate([self.sample(context_rows(ctx, slice(i, i + 1)), n, np.random.default_rng(int(s)))
                               for i, s in enumerate(seeds)])

    def feature_layer(self, ctx: Context) -> tuple[np.ndarray, np.ndarray] | None:
        """The model's last linear layer at ``ctx``, for online last-layer adaptation
        (:mod:`ddbench.models.online`, ``adapt_basis = "features"``): ``(φ, W)`` with φ (B, k) the
        features the first horizon step is linear in (last column 1, the bias) and W (k, 3) that layer's
        weights in N, so that the part of Ĥ_1 linear in φ is φ W (the whole of Ĥ_1 for ridge, SN-DNN and
        GPT; the ridge part of a linear-head model). None: the model exposes no feature layer (the default)."""
        return None

    def to_device(self, device: str) -> "ResidualModel":
        """Train and sample on ``device`` (one of :attr:`devices`); torch models move their network
        too (they override :meth:`_move`). Returns self."""
        if device not in self.devices:
            raise UserError(f"model {self.name} runs on {', '.join(self.devices)} only, not {device}")
        self.device = device
        self._move(device)
        return self

    def _move(self, device: str) -> None:
        """Move fitted state to ``device`` (torch models); nothing for CPU-only models."""

    def seed(self, seed: int) -> None:
        """Reseed the model's own random generator (used by ``predict`` of stochastic models)."""
        self._rng = np.random.default_rng(seed)

    #: inference settings a task may change per method without retraining (a method's ``estimate``,
    #: :mod:`ddbench.models.estimate`); none by default
    inference_keys: ClassVar[tuple[str, ...]] = ()

    def set_inference(self, **settings: Any) -> None:
        """Change inference settings named in :attr:`inference_keys`; any other key is a one-line error."""
        bad = sorted(set(settings) - set(self.inference_keys))
        if bad:
            raise UserError(f"model {self.name} has no inference setting {', '.join(bad)}; it has "
                            f"{', '.join(self.inference_keys) or 'none'}")
        self.config.update(settings)

    @abstractmethod
    def _save_weights(self, directory: Path) -> None: ...

    @abstractmethod
    def _load_weights(self, directory: Path) -> None: ...

    # ---- shared helpers ---------------------------------------------------------------------
    def check_context(self, ctx: Context) -> None:
        if not isinstance(ctx, Context):
            raise UserError(f"{self.name}: expected a Context, got {type(ctx).__name__}")
        if ctx.cond.ndim != 2 or ctx.cond.shape[1] != self.cond_dim:
            names = ", ".join((self.features or {}).get("names", ["p", "v", "a", "u_prev"]))
            hist = (self.features or {}).get("history", 0)
            raise UserError(f"{self.name}: condition must have shape (B, {self.cond_dim}) "
                            f"({names}{f', history {hist}' if hist else ''}); got {tuple(ctx.cond.shape)}")
        if self.norm is None:
            raise UserError(f"{self.name}: model is not fitted; call fit() or load a checkpoint")

    def check_data(self, data) -> None:
        tr = data.train
        if len(tr) == 0:
            raise DataError(f"{self.name}: training split is empty")
        if tr.cond.ndim != 2 or tr.cond.shape[1] < 1 or tr.target.shape[-1] != H_DIM:
            raise DataError(f"{self.name}: dataset features must be cond (N, width) and target "
                            f"(N, h, {H_DIM}); got {tr.cond.shape} and {tr.target.shape}")
        # the model reads its input width and features from the data (ddbench.data.features)
        self.cond_dim = int(tr.cond.shape[1])
        feats = getattr(data, "features", None)
        self.features = None if feats is None or _is_default(feats) else dict(feats)
        if tr.target.shape[1] < self.horizon:
            raise DataError(f"{self.name}: dataset horizon {tr.target.shape[1]} < model horizon {self.horizon}")
        for k in ("cond", "target"):
            if not np.all(np.isfinite(getattr(tr, k))):
                raise DataError(f"{self.name}: NaN or inf in training {k}")

    def save(self, path: str | Path, provenance: dict[str, Any] | None = None) -> Path:
        directory = Path(path)
        directory.mkdir(parents=True, exist_ok=True)
        self._save_weights(directory)
        write_json(directory / "model.json", {
            "model": self.name, "class": f"{type(self).__module__}:{type(self).__qualname__}",
            "horizon": self.horizon, "preset": self.preset, "config": self.config, "device": self.device,
            "features": self.features, "cond_dim": self.cond_dim,
            "norm": self.norm.to_dict() if self.norm is not None else None,
            "provenance": provenance or {},
        })
        return directory

    #: the model takes a ``backend`` config key (native | eager | auto, :mod:`ddbench.accel.backend`)
    has_backend: ClassVar[bool] = False

    @classmethod
    def load(cls, path: str | Path, backend: str | None = None) -> "ResidualModel":
        """The checkpoint's model; ``backend`` (``--backend``) replaces the saved one where the model has one."""

        directory = Path(path)
        meta = read_model_json(directory)
        if meta["model"] != cls.name:
            raise DataError(f"{directory}: checkpoint is of model '{meta['model']}', not '{cls.name}'")
        config = dict(meta.get("config", {}))
        if backend is not None and cls.has_backend:
            config["backend"] = backend
        elif backend == "native":
            raise UserError(f"--backend native: model '{cls.name}' has no native backend (use auto or eager)")
        obj = construct(cls, cls.name, horizon=meta["horizon"], preset=meta["preset"],
                        config=config, where=f"{directory}: checkpoint config")
        obj.norm = Normaliser.from_dict(meta["norm"]) if meta.get("norm") else None
        obj.features = meta.get("features")
        obj.cond_dim = int(meta.get("cond_dim", COND_DIM))
        try:
            obj._load_weights(directory)
        except DataError:
            raise
        except Exception as err:
            raise DataError(f"{directory}: cannot read {cls.name} weights ({type(err).__name__}: {err})") from None
        return obj


def exposes_features(cls: type) -> bool:
    """Whether residual-model class ``cls`` overrides :meth:`ResidualModel.feature_layer`."""
    return getattr(cls, "feature_layer", None) is not ResidualModel.feature_layer


def no_feature_layer(name: str) -> str:
    """The one-line reason ``adapt_basis = "features"`` is refused for model ``name``."""
    return (f"model {name} exposes no feature layer (ridge, sn-dnn, gpt and any model with linear_head = true "
            'do); use adapt_basis = "output"')


def context_rows(ctx: Context, rows) -> Context:
    """The rows ``rows`` (a slice or index array) of every batched field of ``ctx``."""
    return Context(ctx.cond[rows], ctx.hist_cond[rows], ctx.hist_H[rows], ctx.hist_mask[rows],
                   None if ctx.h_true is None else np.asarray(ctx.h_true)[rows], ctx.m_bar)


def construct(cls: type, name: str, *, horizon: int | None = None, preset: str | None = None,
              seed: int | None = None, config: dict[str, Any] | None = None, where: str = "config"):
    """The model ``cls`` with the keys its ``__init__`` accepts (:func:`ddbench.signature.construct`):
    ``horizon``/``preset``/``seed`` are offered, each ``config`` key must be accepted. A model whose
    constructor takes no ``horizon`` must already have the requested one."""

    obj = construct_accepting(cls, "model", name, {"horizon": horizon, "preset": preset, "seed": seed},
                              dict(config or {}), where)
    if horizon is not None and getattr(obj, "horizon", horizon) != horizon:
        raise UserError(f"model {name}: horizon {horizon} requested, but {cls.__qualname__} has horizon "
                        f"{obj.horizon} and its constructor takes no horizon")
    return obj


def _is_default(features: dict[str, Any]) -> bool:
    return FeatureSpec.from_dict(features).is_default


def read_model_json(directory: Path) -> dict[str, Any]:
    f = Path(directory) / "model.json"
    if not f.is_file():
        raise DataError(f"{directory}: not a checkpoint directory (no model.json)")
    try:
        meta = json.loads(f.read_text())
        for k in ("model", "horizon", "preset"):
            meta[k]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise DataError(f"{f}: malformed checkpoint metadata ({err})") from None
    return meta


def load_registered(path: str | Path, backend: str | None = None) -> ResidualModel:
    """Load the checkpoint directory of a registered model class (``backend``: see
    :meth:`ResidualModel.load`); a linear-head checkpoint is :func:`ddbench.models.checkpoint.load_checkpoint`'s."""

    meta = read_model_json(Path(path))
    cls = registry.models.get(meta["model"])
    if backend is None or not cls.has_backend:
        if backend == "native":
            raise UserError(f"--backend native: model '{cls.name}' has no native backend (use auto or eager)")
        return cls.load(path)
    return cls.load(path, backend=backend)
