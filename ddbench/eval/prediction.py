"""``ddbench eval prediction``: how well each model's Ĥ matches the measured H on held-out flights.

For every window of every test flight (PID-flown, paper Table I left half) the model sees the
condition (ζ_t, u_{t-1}) and its history and predicts the first horizon step Ĥ_t.

Scores (per flight; N = newtons):

* ``pred_rmse_n``  = sqrt(mean_t ‖Ĥ_t − H_t‖²) with Ĥ from ``predict`` (what the controller uses),
  the 3-D norm;
* ``pred_rmse_x|y|z`` = sqrt(mean_t (Ĥ_t,a − H_t,a)²) per world axis a (N); their squares add up to
  ``pred_rmse_n``²;
* ``mean_rmse_n``  the same with the mean of ``n_samples`` draws;
* ``energy_score`` ES = E‖X − y‖ − ½ E‖X − X'‖ (3-D, lower is better; Gneiting & Raftery 2007);
* ``crps_x|y|z``   CRPS per axis = E|X − y| − ½ E|X − X'|;
* ``coverage90``   fraction of H inside the 5–95 % sample quantiles (mean over axes; ideal 0.9);
* ``zero_rmse_n`` / ``trainmean_rmse_n``: the same RMSE for Ĥ = 0 and Ĥ = training mean;
* ``rmse_h{k}``, ``es_h{k}``, ``cov90_h{k}``: RMSE, energy score and 90 % coverage at horizon step k
  (k in :data:`HORIZON_STEPS` up to the model's horizon; the target is H_{t+k−1}): a persistence
  estimate degrades with k, a model that learned the dynamics should not.

Reference rows (:func:`reference_models`, added by :func:`evaluate` unless ``references=False``):
``nominal`` (m̄ g ẑ), ``indi`` (u_{t−1} − m̄ â_t) and ``ridge`` (linear in the same condition),
the bounds every learned model must beat (:mod:`ddbench.models.reference`).

Labels (:func:`model_labels`): the ``model`` column of :func:`evaluate` is the reference's name
(``nominal``, ``indi``, ``ridge``) for a reference row and ``ckpt:<folder name>`` for a trained
checkpoint (more of its path when two folders share a name), so a checkpoint of a reference model
(``ddbench train --model ridge``) never reads like the reference itself; ``kind`` says which
(``reference`` | ``checkpoint``) and ``model_name`` is the registered model either way.
* ``mmd``          squared MMD (RBF kernel, median-heuristic bandwidth) between the predicted draws
  and the observed H pooled within path segments (``segments`` by time), averaged over segments.
Deterministic models (DNN) have zero spread: their ES equals the mean error norm and coverage is
the fraction of exact hits (≈ 0).

Batching (:func:`model_outputs`): the windows of a flight, and their draws, go to the model in calls of
at most :data:`BATCH_ROWS` rows (window × draw). A stochastic model's draws are seeded per window
(:func:`window_seeds`, :meth:`ResidualModel.sample_seeded`), so its scores do not depend on the batch
size; deterministic models are called as before (predict per chunk, one generator for the GP's draws).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd

from ddbench.data.dataset import SequenceDataset, windows
from ddbench.data.features import FeatureSpec
from ddbench.data.flightlog import FlightLog, load_logs
from ddbench.device import resolve_device
from ddbench.errors import DataError, UserError
from ddbench.metrics.errors import rms, vector_rmse
from ddbench.models.base import ResidualModel, read_model_json
from ddbench.models.checkpoint import load_checkpoint
from ddbench.models.reference import IndiModel, NominalModel, RidgeModel
from ddbench.train import load_dataset


def energy_score(samples: np.ndarray, y: np.ndarray) -> np.ndarray:
    """samples (N, S, D), y (N, D) -> (N,) energy score."""
    d1 = np.linalg.norm(samples - y[:, None], axis=-1).mean(1)
    S = samples.shape[1]
    if S < 2:
        return d1
    diff = np.linalg.norm(samples[:, :, None] - samples[:, None], axis=-1)
    d2 = diff.sum((1, 2)) / (S * (S - 1))
    return d1 - 0.5 * d2


def crps(samples: np.ndarray, y: np.ndarray) -> np.ndarray:
    """samples (N, S), y (N,) -> (N,) sample CRPS."""
    d1 = np.abs(samples - y[:, None]).mean(1)
    S = samples.shape[1]
    if S < 2:
        return d1
    d2 = np.abs(samples[:, :, None] - samples[:, None]).sum((1, 2)) / (S * (S - 1))
    return d1 - 0.5 * d2


def mmd2(x: np.ndarray, y: np.ndarray) -> float:
    """Unbiased squared MMD between samples x (n, D) and y (m, D), RBF kernel, median heuristic."""
    if len(x) < 2 or len(y) < 2:
        return float("nan")
    z = np.concatenate([x, y])
    d2 = ((z[:, None] - z[None]) ** 2).sum(-1)
    med = np.median(d2[np.triu_indices(len(z), 1)])
    k = np.exp(-d2 / max(med, 1e-12))
    n = len(x)
    kxx, kyy, kxy = k[:n, :n], k[n:, n:], k[:n, n:]
    m = len(y)
    return float((kxx.sum() - np.trace(kxx)) / (n * (n - 1)) + (kyy.sum() - np.trace(kyy)) / (m * (m - 1))
                 - 2 * kxy.mean())


#: Horizon steps (1-based) at which the per-step scores are reported, where the model predicts that far.
HORIZON_STEPS = (1, 4, 8, 16, 64)


def _truth(model: ResidualModel, log: FlightLog, steps: np.ndarray) -> np.ndarray | None:
    """(N, horizon, 3) ``H_oracle`` (u − m̄·p̈_true) over each window's horizon, for models that read the
    simulator's truth (the oracle); refused on logs without it."""
    if not getattr(model, "requires_truth", False):
        return None
    if not log.has("H_oracle"):
        raise DataError(f"flight {log.meta.get('name', '?')}: model '{model.name}' reads the simulator's true "
                        "residual (column H_oracle = u - m_bar * true acceleration), which only simulated flights have; "
                        "it is a reference bound "
                        "and cannot score imported logs")
    Ht = log.vec("H_oracle")
    return np.stack([Ht[steps + j] for j in range(model.horizon)], axis=1)


#: History length of the windows, and the first steps of each flight left unscored: there the
#: condition's u_{t−1} (zero at t = 0 by convention) and the history are padding, not measurements.
CONTEXT = 20

#: Rows (window × draw) per model call (64 windows × 16 draws): bounds memory. The DDPM's native
#: sampler keeps a work arena of ≈ 97 KB per row for the ``cpu`` net (≈ 100 MB at 1024 rows; before
#: batching by rows a call held up to 16 384 rows, 1.6 GB) and its noise is (K + 1) × 48 float32 per
#: row (4 MB). Its per-row cost does not fall with the batch (flat from 1 to 1024 rows on the AVX2
#: host, issue 20), so larger calls would buy nothing but memory.
BATCH_ROWS = 1024

#: Seed streams of :func:`window_seeds`: the point estimate and the draws of a window are independent.
POINT_STREAM, DRAW_STREAM = 0, 1


def window_seeds(seed: int, flight: int, steps: np.ndarray, stream: int) -> np.ndarray:
    """(N,) seeds, one per window, from ``SeedSequence((seed, flight, stream, step))``: a window's draws
    depend on the evaluation seed, its flight, the stream and the step the window starts at — not on
    the stride, the warm-up or the batch it is scored in."""
    if seed < 0:
        raise UserError(f"eval prediction: seed must be >= 0 (got {seed})")
    return np.array([np.random.SeedSequence((int(seed), int(flight), int(stream), int(s))).generate_state(1, np.uint64)[0]
                     for s in steps], dtype=np.uint64)


def _chunks(n: int, size: int):
    return (slice(i, min(i + size, n)) for i in range(0, n, size))


def model_outputs(model: ResidualModel, ctx: Callable[[Any], Any], steps: np.ndarray, idx: np.ndarray,
                  n_samples: int, seed: int, flight: int, batch_rows: int = BATCH_ROWS
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(point estimates (N, h, 3) for every window, draws (len(idx), S, h, 3) for windows ``idx``),
    with at most ``batch_rows`` rows (window × draw) per model call. ``ctx(rows)`` is the windows'
    Context; ``steps`` (N,) their start steps.

    Deterministic models (``stochastic`` False: GP, SN-DNN, GPT, references): ``predict`` per chunk,
    and ``sample`` per chunk from one generator, ``default_rng(seed + flight)``, drawn in window order
    (the draws of a chunk continue the stream of the previous one: the GP's draws do not depend on the
    chunk size). Stochastic models (DDPM): ``sample_seeded`` with a seed per window
    (:func:`window_seeds`); the point estimate is one seeded draw, which is what ``predict`` returns
    for a stochastic model (:class:`ResidualModel`), so the scores do not depend on the batching.
    """
    if batch_rows < 1:
        raise UserError(f"eval prediction: batch_rows must be >= 1 (got {batch_rows})")
    N = len(steps)
    per_call = max(1, batch_rows // max(n_samples, 1))            # windows per call when drawing
    model.seed(seed + flight)
    if getattr(model, "stochastic", False):
        ps = window_seeds(seed, flight, steps, POINT_STREAM)
        ds = window_seeds(seed, flight, steps[idx], DRAW_STREAM)
        pred = np.concatenate([model.sample_seeded(ctx(r), 1, ps[r])[:, 0] for r in _chunks(N, batch_rows)])
        samp = np.concatenate([model.sample_seeded(ctx(idx[r]), n_samples, ds[r])
                               for r in _chunks(len(idx), per_call)])
        return pred, samp
    pred = np.concatenate([model.predict(ctx(r)) for r in _chunks(N, batch_rows)])
    rng = np.random.default_rng(seed + flight)
    samp = np.concatenate([model.sample(ctx(idx[r]), n_samples, rng) for r in _chunks(len(idx), per_call)])
    return pred, samp


def evaluate_model(model: ResidualModel, logs: Sequence[FlightLog], *, n_samples: int = 16, stride: int = 3,
                   segments: int = 10, seed: int = 0, batch_rows: int = BATCH_ROWS,
                   warmup: int = CONTEXT) -> list[dict[str, Any]]:
    """One row of scores per flight; ``*_h{k}`` columns score horizon step k (target H_{t+k-1}).
    Windows starting before step ``warmup`` are not scored (every model is scored on the same rows).
    The model is called on batches of windows (:func:`model_outputs`, ``batch_rows`` rows each)."""

    rows = []
    feats = FeatureSpec.from_dict(getattr(model, "features", None))
    for fi, log in enumerate(logs):
        w = windows(log, model.horizon, CONTEXT, fi, feats)
        if w is not None:
            w = w.subset(np.flatnonzero(w.step >= warmup))
        if w is None or len(w) == 0:
            continue
        truth = _truth(model, log, w.step)

        def ctx(idx, w=w, truth=truth, m_bar=log.m_bar):
            c = w.context(idx)
            c.m_bar = m_bar                 # the log's nominal mass: the references' m̄ (its labels')
            if truth is not None:
                c.h_true = truth[idx]
            return c

        target = w.target.astype(float)                               # (N, h, 3)
        H = target[:, 0]
        idx = np.arange(0, len(w), stride)
        pred, samp_all = model_outputs(model, ctx, np.asarray(w.step), idx, n_samples, seed, fi,
                                       batch_rows)                    # (N, h, 3), (n, S, h, 3)
        samp = samp_all[:, :, 0]
        y = H[idx]
        lo, hi = np.quantile(samp, 0.05, axis=1), np.quantile(samp, 0.95, axis=1)
        seg = np.minimum((np.arange(len(idx)) * segments) // max(len(idx), 1), segments - 1)
        mmds = [mmd2(samp[seg == s].reshape(-1, 3)[:: max(1, n_samples // 4)], y[seg == s]) for s in range(segments)]
        per_step: dict[str, float] = {}
        for k in HORIZON_STEPS:
            if k > min(model.horizon, target.shape[1], pred.shape[1]):
                continue
            sk, yk = samp_all[:, :, k - 1], target[idx, k - 1]
            lo_k, hi_k = np.quantile(sk, 0.05, axis=1), np.quantile(sk, 0.95, axis=1)
            per_step[f"rmse_h{k}"] = vector_rmse(pred[:, k - 1] - target[:, k - 1])
            per_step[f"es_h{k}"] = float(energy_score(sk, yk).mean())
            per_step[f"cov90_h{k}"] = float(((yk >= lo_k) & (yk <= hi_k)).mean())
        rows.append({
            "flight": fi, "name": log.meta.get("name", str(fi)), "trajectory": log.meta.get("trajectory", ""),
            "payload": log.meta.get("payload", 0.0), "speed": log.meta.get("speed", np.nan),
            "pred_rmse_n": vector_rmse(pred[:, 0] - H),
            **{f"pred_rmse_{a}": rms(pred[:, 0, i] - H[:, i]) for i, a in enumerate("xyz")},
            "mean_rmse_n": vector_rmse(samp.mean(1) - y),
            "energy_score": float(energy_score(samp, y).mean()),
            **{f"crps_{a}": float(crps(samp[..., i], y[:, i]).mean()) for i, a in enumerate("xyz")},
            "coverage90": float(((y >= lo) & (y <= hi)).mean()),
            "mmd": float(np.nanmean(mmds)) if np.isfinite(mmds).any() else float("nan"),
            "zero_rmse_n": vector_rmse(H),
            "trainmean_rmse_n": vector_rmse(H - np.asarray(model.norm.H_mean)),
            **per_step,
            "windows": int(len(w)),
        })
    return rows


#: The reference models ``eval prediction`` adds beside the given checkpoints (``--no-references``).
PREDICTION_REFERENCES = ("nominal", "indi", "ridge")


def reference_models(logs: Sequence[FlightLog], horizon: int, train_data: str | Path | None,
                     log: Callable[[str], None] = lambda s: None, features: dict | None = None
                     ) -> tuple[list[tuple[str, ResidualModel]], dict[str, str]]:
    """Fitted ``nominal``, ``indi`` and ``ridge`` references for scoring ``logs``.

    nominal and indi need only m̄ (the test logs' ``m_bar``) and read the paper's condition; ridge is
    fitted on ``train_data`` (a flight-log folder or saved dataset, normally the checkpoints' own
    training data) with the checkpoints' ``features`` (None: the paper's ζ, u_{t−1}). Returns
    ``([(label, model)], {name: reason skipped})``; a skipped reference is reported, never silent.
    """

    m_bars = sorted({round(lg.m_bar, 9) for lg in logs})
    if len(m_bars) > 1:
        raise DataError(f"test flights disagree on m_bar ({', '.join(map(str, m_bars))} kg): score them separately")
    out: list[tuple[str, ResidualModel]] = []
    skipped: dict[str, str] = {}
    ds_test = SequenceDataset.from_logs(list(logs), horizon=horizon, val_fraction=0.0)
    for cls in (NominalModel, IndiModel):
        m = cls(horizon=horizon)
        m.fit(ds_test)                      # reads only m̄ and the normaliser: nothing is learned
        out.append((f"reference:{m.name}", m))
    if train_data is None:
        skipped["ridge"] = "no training data known (give --train-data DIR)"
    elif not Path(train_data).exists():
        skipped["ridge"] = f"training data {train_data} not found (give --train-data DIR)"
    else:
        m = RidgeModel(horizon=horizon)
        m.fit(load_dataset(train_data, horizon, features=FeatureSpec.from_dict(features) if features else None))
        out.append((f"reference:{m.name}", m))
    for name, why in skipped.items():
        log(f"reference '{name}' skipped: {why}")
    return out, skipped


def evaluate(checkpoints: Sequence[str | Path], data: str | Path, *, references: bool = True,
             train_data: str | Path | None = None, log: Callable[[str], None] = lambda s: None,
             device: str | None = None, **kw: Any) -> pd.DataFrame:
    """Scores of every checkpoint (and, unless ``references=False``, of the reference models) on
    every flight of ``data``. ``train_data`` for the ridge reference defaults to the training data
    recorded in the first checkpoint's provenance. Each model samples on ``device`` ("cpu" |
    "cuda" | "auto", None = auto, :func:`ddbench.device.resolve_device`)."""

    if not checkpoints:
        raise UserError("eval prediction: give at least one checkpoint directory (--models)")
    logs = load_logs(data)
    models = [(str(c), load_checkpoint(c)) for c in checkpoints]
    for _, m in models:
        m.to_device(resolve_device(device, tuple(m.devices)))
    if references:
        if train_data is None:
            train_data = read_model_json(Path(checkpoints[0])).get("provenance", {}).get("config", {}).get("data")
        models += reference_models(logs, max(m.horizon for _, m in models), train_data, log,
                                   features=getattr(models[0][1], "features", None))[0]
    out = []
    labels = model_labels([path for path, _ in models])
    for path, model in models:
        kind = "reference" if path.startswith("reference:") else "checkpoint"
        for r in evaluate_model(model, logs, **kw):
            out.append({"checkpoint": path, "model": labels[path], "kind": kind, "model_name": model.name,
                        "device": model.device, **r})
    if not out:
        raise UserError(f"{data}: no flight is longer than the model horizon")
    return pd.DataFrame(out)


def model_labels(keys: Sequence[str]) -> dict[str, str]:
    """The ``model`` label of each :func:`evaluate` key: a reference ``"reference:NAME"`` -> ``NAME``; a
    checkpoint path -> ``"ckpt:<folder>"``, with as many trailing path parts as make it unique among
    the checkpoints (``ckpt:a/ddpm``, ``ckpt:b/ddpm``)."""
    out: dict[str, str] = {}
    ckpts = [k for k in keys if not k.startswith("reference:")]
    parts = {k: Path(k).resolve().parts if Path(k).exists() else Path(k).parts for k in ckpts}
    for k in keys:
        if k.startswith("reference:"):
            out[k] = k.split(":", 1)[1]
    n = 1
    while True:
        lab = {k: "/".join(parts[k][-n:]) for k in ckpts}
        dup = len(set(lab.values())) < len(set(ckpts)) and n < max((len(p) for p in parts.values()), default=1)
        if not dup:
            break
        n += 1
    out.update({k: f"ckpt:{lab[k]}" for k in ckpts})
    return out


def summary(df: pd.DataFrame) -> dict[str, Any]:
    """Per model: mean scores over flights, and per trajectory RMSE."""
    cols = ["pred_rmse_n", "pred_rmse_x", "pred_rmse_y", "pred_rmse_z", "mean_rmse_n", "zero_rmse_n", "trainmean_rmse_n", "energy_score", "crps_x", "crps_y", "crps_z", "coverage90", "mmd"]
    cols += [f"{m}_h{k}" for k in HORIZON_STEPS for m in ("rmse", "es", "cov90") if f"{m}_h{k}" in df.columns]
    res: dict[str, Any] = {}
    for ck, g in df.groupby("checkpoint", sort=False):
        extra = {k: g[k].iloc[0] for k in ("kind", "model_name") if k in g}
        res[ck] = {"model": g["model"].iloc[0], **extra, **{c: float(g[c].mean()) for c in cols if c in g},
                   "by_trajectory": {t: float(gg["pred_rmse_n"].mean()) for t, gg in g.groupby("trajectory")}}
    return res
