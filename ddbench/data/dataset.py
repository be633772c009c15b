"""SequenceDataset: windows of (zeta, u_prev, H) cut from flight logs for training residual models.

For a flight with rows 0..T-1 and horizon h, the window at step t holds

* ``cond[t]   = (p_t, v_t, a_t, u_{t-1})`` — 12 numbers, u_{-1} = 0 (paper §II-B) by default; any
  other :class:`~ddbench.data.features.FeatureSpec` (``features``) gives its own width,
* ``target[t] = (H_t, …, H_{t+h-1})`` — (h, 3) residual forces in N (paper eq. 3),
* ``hist_cond / hist_H`` — the ``context`` steps before t (oldest first, zero-padded, with a mask),
  for sequence models (GPT) that read a history.

Train / validation split (``val_split``, with ``val_fraction`` = X):

* ``"by-flight"``: a random X of the flights are validation flights (never a window of one in training);
* ``"by-time"``:   the last X of every flight's rows is validation: windows that end before the cut
  train, windows that start at or after it validate (none straddles the cut, so no target row is in both);
* ``"fraction"``:  a random X of all windows (overlapping windows of one flight then sit on both sides:
  an optimistic validation score, for single-flight smoke runs only);
* ``"auto"`` (default): by-flight with at least :data:`MIN_FLIGHTS_BY_FLIGHT` flights, else by-time,
  so a short list of real flights never loses a whole flight to validation.

The :class:`Normaliser` is fitted on the training windows only and saved with the dataset.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ddbench.data.features import FeatureSpec, feature_matrix
from ddbench.data.flightlog import FlightLog, load_logs
from ddbench.errors import DataError, UserError
from ddbench.io import atomic_path, write_json
from ddbench.types import COND_DIM, H_DIM, Context

_ARRAYS = ("cond", "target", "hist_cond", "hist_H", "hist_mask", "flight", "step")
VAL_SPLITS = ("auto", "by-flight", "by-time", "fraction")
#: with fewer flights than this, ``val_split="auto"`` holds out the end of every flight instead of whole flights
MIN_FLIGHTS_BY_FLIGHT = 5


@dataclass
class Normaliser:
    """Per-dimension affine normalisation x_n = (x - mean) / std, fitted on training data.

    Mean/std (not min-max) so that out-of-range residuals — a heavier payload than in training —
    map to |x_n| > 1 instead of being clipped away (REFERENCE.md §9, item 9). Constant dimensions get
    std = 1 (no division by zero).
    """

    cond_mean: np.ndarray
    cond_std: np.ndarray
    H_mean: np.ndarray
    H_std: np.ndarray

    @classmethod
    def fit(cls, cond: np.ndarray, H: np.ndarray) -> "Normaliser":
        H = H.reshape(-1, H_DIM)

        def std(x):
            s = x.std(axis=0)
            return np.where(s < 1e-8, 1.0, s)

        return cls(cond.mean(0), std(cond), H.mean(0), std(H))

    def cond(self, c: np.ndarray) -> np.ndarray:
        return (c - self.cond_mean) / self.cond_std

    def H(self, h: np.ndarray) -> np.ndarray:
        return (h - self.H_mean) / self.H_std

    def H_inv(self, hn: np.ndarray) -> np.ndarray:
        return hn * self.H_std + self.H_mean

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("cond_mean", "cond_std", "H_mean", "H_std")}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normaliser":
        return cls(*(np.asarray(d[k], dtype=float) for k in ("cond_mean", "cond_std", "H_mean", "H_std")))


@dataclass
class SequenceSplit:
    cond: np.ndarray        # (N, 12)
    target: np.ndarray      # (N, horizon, 3)
    hist_cond: np.ndarray   # (N, C, 12)
    hist_H: np.ndarray      # (N, C, 3)
    hist_mask: np.ndarray   # (N, C) bool
    flight: np.ndarray      # (N,) index into SequenceDataset.flights
    step: np.ndarray        # (N,) row index within the flight

    def __len__(self) -> int:
        return len(self.cond)

    def subset(self, idx: np.ndarray) -> "SequenceSplit":
        return SequenceSplit(*(getattr(self, k)[idx] for k in _ARRAYS))

    def context(self, idx: np.ndarray | slice | None = None):
        """The model :class:`~ddbench.types.Context` for rows ``idx`` (all rows by default)."""

        idx = slice(None) if idx is None else idx
        return Context(self.cond[idx], self.hist_cond[idx], self.hist_H[idx], self.hist_mask[idx])


@dataclass
class SequenceDataset:
    train: SequenceSplit
    val: SequenceSplit
    horizon: int
    context: int
    norm: Normaliser
    flights: list[dict[str, Any]] = field(default_factory=list)
    #: how train / validation were split: {"val_split": mode used, "requested": ..., "val_fraction": X}
    split: dict[str, Any] = field(default_factory=dict)
    #: the condition's features (:class:`~ddbench.data.features.FeatureSpec` as a dict)
    features: dict[str, Any] = field(default_factory=lambda: FeatureSpec().to_dict())

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_logs(cls, logs: Sequence[FlightLog] | str | Path, horizon: int = 16, context: int = 20,
                  val_fraction: float = 0.2, seed: int = 0, val_flights: Sequence[int] | None = None,
                  val_split: str = "auto", features: FeatureSpec | None = None) -> "SequenceDataset":
        """Windows of every flight, split as ``val_split`` says (module doc); ``val_flights``
        (flight indices) fixes a by-flight split; ``features`` the condition (default: p, v, a, u_prev)."""
        features = features or FeatureSpec()
        if val_split not in VAL_SPLITS:
            raise UserError(f"val_split: expected one of {', '.join(VAL_SPLITS)} (got {val_split!r})")
        if not (0.0 <= val_fraction < 1.0):
            raise UserError(f"val_fraction: expected a fraction in [0, 1) (got {val_fraction})")
        if val_flights is not None and val_split not in ("auto", "by-flight"):
            raise UserError(f"val_flights fixes a by-flight split; val_split {val_split!r} contradicts it")
        if isinstance(logs, (str, Path)):
            logs = load_logs(logs)
        logs = list(logs)
        if not logs:
            raise DataError("dataset: no flight logs given")
        if horizon < 1 or context < 0:
            raise DataError(f"dataset: horizon must be >= 1 and context >= 0 (got {horizon}, {context})")
        per_flight = [windows(log, horizon, context, i, features) for i, log in enumerate(logs)]
        width = next((w.cond.shape[1] for w in per_flight if w is not None), None)
        if all(w is None for w in per_flight):
            raise DataError(f"dataset: every flight is shorter than the horizon ({horizon} steps)")
        n = len(logs)
        mode = val_split
        if mode == "auto":
            mode = "by-flight" if (val_flights is not None or n >= MIN_FLIGHTS_BY_FLIGHT) else "by-time"
        tr: list[SequenceSplit] = []
        va: list[SequenceSplit] = []
        role = ["train"] * n
        if mode == "by-flight":
            if val_flights is None:
                n_val = int(round(val_fraction * n)) if n > 1 else 0
                n_val = min(max(n_val, 1 if (n > 1 and val_fraction > 0) else 0), n - 1)
                val_flights = np.random.default_rng(seed).permutation(n)[:n_val]
            val_set = set(int(i) for i in val_flights)
            tr = [w for i, w in enumerate(per_flight) if w is not None and i not in val_set]
            va = [w for i, w in enumerate(per_flight) if w is not None and i in val_set]
            role = ["val" if i in val_set else "train" for i in range(n)]
        elif mode == "by-time":
            for i, (log, w) in enumerate(zip(logs, per_flight)):
                if w is None:
                    continue
                cut = len(log) - round(val_fraction * len(log))     # first validation row
                tr.append(w.subset(np.flatnonzero(w.step + horizon <= cut)))
                va.append(w.subset(np.flatnonzero(w.step >= cut)))
                role[i] = f"train rows < {cut}, val rows >= {cut}" if len(va[-1]) else "train"
        else:  # "fraction": random windows
            allw = _concat([w for w in per_flight if w is not None], horizon, context, width)
            perm = np.random.default_rng(seed).permutation(len(allw))
            n_val = round(val_fraction * len(allw))
            tr, va = [allw.subset(np.sort(perm[n_val:]))], [allw.subset(np.sort(perm[:n_val]))]
            role = ["train+val windows"] * n
        tr = [w for w in tr if len(w)]
        va = [w for w in va if len(w)]
        if not tr:
            raise DataError(f"dataset: no training windows left after the {mode} validation split "
                            f"(val_fraction {val_fraction}, horizon {horizon})")
        train = _concat(tr, horizon, context, width)
        val = _concat(va, horizon, context, width)
        norm = Normaliser.fit(train.cond, train.target)
        flights = [{**{k: v for k, v in log.meta.items() if isinstance(v, (str, int, float, bool))},
                    "rows": len(log), "split": role[i]}
                   for i, log in enumerate(logs)]
        split = {"val_split": mode, "requested": val_split, "val_fraction": float(val_fraction)}
        return cls(train, val, horizon, context, norm, flights, split, features.to_dict())

    # ------------------------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        arrays = {f"{s}_{k}": getattr(getattr(self, s), k) for s in ("train", "val") for k in _ARRAYS}
        with atomic_path(directory / "windows.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)
        write_json(directory / "dataset.json", {"horizon": self.horizon, "context": self.context,
                                                "norm": self.norm.to_dict(), "flights": self.flights,
                                                "split": self.split, "features": self.features})
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> "SequenceDataset":
        directory = Path(directory)
        try:
            meta = json.loads((directory / "dataset.json").read_text())
            z = np.load(directory / "windows.npz")
            splits = {s: SequenceSplit(*(z[f"{s}_{k}"] for k in _ARRAYS)) for s in ("train", "val")}
        except (OSError, KeyError, ValueError) as err:
            raise DataError(f"{directory}: not a saved SequenceDataset ({err})") from None
        return cls(splits["train"], splits["val"], int(meta["horizon"]), int(meta["context"]),
                   Normaliser.from_dict(meta["norm"]), meta.get("flights", []), meta.get("split", {}),
                   meta.get("features", FeatureSpec().to_dict()))


def windows(log: FlightLog, horizon: int, context: int, flight_index: int,
            features: FeatureSpec | None = None) -> SequenceSplit | None:
    """Cut every full window out of one flight (None if the flight is shorter than the horizon);
    ``features``: the condition (:mod:`ddbench.data.features`, default p, v, a, u_prev)."""
    features = features or FeatureSpec()
    name = f"flight {log.meta.get('name', flight_index)}"
    H = log.vec("H")
    cond_all = feature_matrix(log, features, name)
    if not (np.all(np.isfinite(cond_all)) and np.all(np.isfinite(H))):
        bad = int(np.sum(~np.isfinite(cond_all).all(1) | ~np.isfinite(H).all(1)))
        raise DataError(f"{name}: {bad} rows with NaN/inf in {', '.join(features.names)} or H")
    T = len(log)
    n = T - horizon + 1
    if n <= 0:
        return None
    starts = np.arange(n)
    target = np.stack([H[s:s + horizon] for s in starts]) if n else np.zeros((0, horizon, 3))
    C = context
    hist_cond = np.zeros((n, C, cond_all.shape[1]))
    hist_H = np.zeros((n, C, H_DIM))
    mask = np.zeros((n, C), dtype=bool)
    for j in range(C):  # slot j holds step t - C + j
        src = starts - C + j
        ok = src >= 0
        hist_cond[ok, j] = cond_all[src[ok]]
        hist_H[ok, j] = H[src[ok]]
        mask[ok, j] = True
    return SequenceSplit(cond_all[:n].astype(np.float32), target.astype(np.float32),
                         hist_cond.astype(np.float32), hist_H.astype(np.float32), mask,
                         np.full(n, flight_index, dtype=np.int32), starts.astype(np.int32))


def _concat(parts: list[SequenceSplit], horizon: int, context: int, width: int | None = None) -> SequenceSplit:
    if not parts:
        w = COND_DIM if width is None else width
        return SequenceSplit(np.zeros((0, w), np.float32), np.zeros((0, horizon, H_DIM), np.float32),
                             np.zeros((0, context, w), np.float32), np.zeros((0, context, H_DIM), np.float32),
                             np.zeros((0, context), bool), np.zeros(0, np.int32), np.zeros(0, np.int32))
    return SequenceSplit(*(np.concatenate([getattr(p, k) for p in parts]) for k in _ARRAYS))
