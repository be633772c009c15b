"""Figures of the analyses (matplotlib, no pyplot global state; PNGs written atomically).

* ``density_figure``: the path with one segment highlighted and 2-D densities of H for pairs of
  axes in that segment, all flights pooled (paper Figs. 4, 10, 11).
* ``tsne_figure``: t-SNE embedding (sklearn) of observed H against each model's samples H_hat in a
  segment (paper Fig. 5).
* ``convergence_figure``: toy 1-D closed loop |x(t)| per model, one panel per noise type (Fig. 2).
* ``horizon_plot``: RMS error and crash rate vs predictions reused per sample, ETE on a second
  axis (Fig. 12).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from sklearn.manifold import TSNE

from ddbench.analysis.phase import path_phase
from ddbench.data.dataset import windows
from ddbench.data.flightlog import AXES
from ddbench.errors import UserError
from ddbench.io import save_figure

COLORS = {"observed": "tab:red", "ddpm": "tab:blue", "gp": "tab:green", "dnn": "tab:orange",
          "sn_dnn": "tab:orange", "gpt": "tab:purple", "none": "tab:gray", "oracle": "black"}
_SPARE = ["tab:brown", "tab:pink", "tab:olive", "tab:cyan"]


def color_of(name: str, i: int = 0) -> str:
    """A fixed colour per model (registry names such as "sn-dnn" included); spares for others."""
    base = name.lower().split(":")[0].replace("-", "_")
    return COLORS.get(base, _SPARE[i % len(_SPARE)])


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    FigureCanvasAgg(fig)
    return save_figure(fig, path, dpi=120, bbox_inches="tight")


def density_figure(logs, segment: int, segments: int, path: str | Path,
                   pairs: Sequence[tuple[str, str]] = (("x", "y"), ("x", "z"), ("y", "z")),
                   bins: int = 40) -> Path:
    """Path (segment in red) + hist2d densities of H (N) for axis ``pairs`` in ``segment``."""

    if not 0 <= segment < segments:
        raise UserError(f"segment must be in [0, {segments - 1}]; got {segment}")
    phases = path_phase(list(logs))
    H = np.concatenate([log.vec("H") for log in logs])
    ref = np.concatenate([log.vec("ref_p") for log in logs])
    s = np.concatenate(phases)
    m = np.minimum((s * segments).astype(int), segments - 1) == segment
    fig = Figure(figsize=(4 * (len(pairs) + 1), 3.6))
    ax = fig.add_subplot(1, len(pairs) + 1, 1)
    ax.plot(ref[:, 0], ref[:, 1], color="0.6", lw=1)
    ax.plot(ref[m, 0], ref[m, 1], ".", color="tab:red", ms=2)
    ax.set(title=f"path, segment {segment}/{segments}", xlabel="x [m]", ylabel="y [m]", aspect="equal")
    for i, (a, b) in enumerate(pairs):
        ax = fig.add_subplot(1, len(pairs) + 1, i + 2)
        ax.hist2d(H[m, AXES.index(a)], H[m, AXES.index(b)], bins=bins, cmap="viridis")
        ax.set(xlabel=f"H_{a} [N]", ylabel=f"H_{b} [N]", title=f"n = {int(m.sum())}")
    fig.tight_layout()
    return _save(fig, path)


def tsne_figure(observed: np.ndarray, samples: dict[str, np.ndarray], path: str | Path,
                perplexity: float = 30.0, seed: int = 0, max_points: int = 500) -> Path:
    """t-SNE of observed H (n, 3) and each model's samples H_hat (m, 3), embedded jointly."""

    obs = np.asarray(observed, dtype=float)
    if obs.ndim != 2 or len(obs) < 5:
        raise UserError(f"tsne_figure: observed must be (n >= 5, d); got shape {obs.shape}")
    rng = np.random.default_rng(seed)
    sets = {"observed": obs}
    for name, arr in samples.items():
        arr = np.asarray(arr, dtype=float).reshape(-1, obs.shape[1]) if np.size(arr) % obs.shape[1] == 0 \
            else np.asarray(arr)
        if arr.ndim != 2 or arr.shape[1] != obs.shape[1] or len(arr) < 5:
            raise UserError(f"tsne_figure: samples[{name!r}] must be (m >= 5, {obs.shape[1]}); "
                            f"got shape {np.shape(samples[name])}")
        sets[name] = arr
    sets = {k: v[rng.choice(len(v), max_points, replace=False)] if len(v) > max_points else v
            for k, v in sets.items()}
    X = np.concatenate(list(sets.values()))
    X = (X - X.mean(0)) / (X.std(0) + 1e-12)
    # exact gradients for small sets (fast and thread-free); Barnes-Hut, one thread, above that
    emb = TSNE(2, perplexity=min(perplexity, (len(X) - 1) / 3), random_state=seed, init="pca", max_iter=500,
               method="exact" if len(X) <= 1000 else "barnes_hut", n_jobs=1).fit_transform(X)
    fig = Figure(figsize=(5, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    i = 0
    for j, (k, v) in enumerate(sets.items()):
        e = emb[i:i + len(v)]
        i += len(v)
        ax.scatter(e[:, 0], e[:, 1], s=6, alpha=0.6, label=k, color=color_of(k, j))
    ax.legend(markerscale=3, fontsize=8)
    ax.set(title="t-SNE of H (observed) and model samples", xticks=[], yticks=[])
    return _save(fig, path)


def pvalue_figure(result, path: str | Path) -> Path:
    """Per-segment dip-test p-values along the path (raw, detrended, aero), one panel per axis."""
    per = result.per_segment
    axes = list(dict.fromkeys(per["axis"]))
    alpha = result.meta.get("alpha", 0.05)
    fig = Figure(figsize=(4.5 * len(axes), 3.4))
    for i, a in enumerate(axes):
        ax = fig.add_subplot(1, len(axes), i + 1)
        d = per[per.axis == a]
        for col, c in (("p_raw", "0.5"), ("p_detrended", "tab:blue"), ("p_aero", "tab:green")):
            if col in d and d[col].notna().any():
                ax.plot(d["segment"], np.clip(d[col], 1e-6, 1), ".-", color=c, lw=0.8, ms=3,
                        label=col.removeprefix("p_"))
        ax.axhline(alpha, color="tab:red", ls="--", lw=0.8, label=f"alpha = {alpha}")
        ax.set(yscale="log", xlabel="path segment", ylabel="dip-test p", title=f"H_{a}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def convergence_figure(t: np.ndarray, traces: dict[str, dict[str, np.ndarray]], path: str | Path) -> Path:
    """traces[noise][model] = x(t) array (runs, T); plots median |x| with the 10-90 % band."""
    noises = list(traces)
    fig = Figure(figsize=(5 * len(noises), 3.6))
    for i, noise in enumerate(noises):
        ax = fig.add_subplot(1, len(noises), i + 1)
        for j, (model, x) in enumerate(traces[noise].items()):
            ax_ = np.abs(np.asarray(x))
            c = color_of(model, j)
            ax.plot(t, np.median(ax_, 0), label=model, color=c, lw=1.5, ls="--" if model == "oracle" else "-")
            ax.fill_between(t, np.quantile(ax_, 0.1, 0), np.quantile(ax_, 0.9, 0), color=c, alpha=0.15, lw=0)
        ax.set(yscale="log", xlabel="t [s]", ylabel="|x|", title=f"d {noise}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def horizon_plot(table, path: str | Path) -> Path:
    """RMS error (with CI) and crash rate vs n_reuse (log2 axis); ETE on a right-hand axis."""
    n = table["n_reuse"].to_numpy(dtype=float)
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot(1, 1, 1)
    ax.errorbar(n, table["rmse_m_mean"], yerr=[table["rmse_m_mean"] - table["rmse_m_ci_lo"],
                                                table["rmse_m_ci_hi"] - table["rmse_m_mean"]],
                marker="o", color="tab:blue", capsize=3, label="RMS error [m]")
    ax.bar(n, table["crash_rate"], width=0.3 * n, color="tab:red", alpha=0.35, label="crash rate")
    ax.set(xscale="log", xlabel="predictions used per sample n", ylabel="RMS error [m] / crash rate")
    ax.set_xticks(n)
    ax.set_xticklabels([str(int(v)) for v in n])
    ax2 = ax.twinx()
    ax2.plot(n, table["ete_mean"], "s--", color="tab:green", label="ETE")
    ax2.set_ylabel("ETE (model time / elapsed)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper center")
    fig.tight_layout()
    return _save(fig, path)


def segment_model_samples(logs, models: dict, segment: int, segments: int, seed: int = 0
                          ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Observed H in one path segment, and each model's first-step draw Ĥ at the same conditions.

    The segment is chosen by path phase (as in the dip-test analysis); each model sees the
    condition (ζ_t, u_{t−1}) and history of every observed sample and draws once (``sample``), so
    the clouds compare p(H | condition) as learned against what was flown (paper Fig. 5).
    """

    if not 0 <= segment < segments:
        raise UserError(f"--tsne-segment must be in [0, {segments - 1}], got {segment}")
    phases = path_phase(logs)
    obs, out = [], {name: [] for name in models}
    rng = np.random.default_rng(seed)
    for fi, (log, ph) in enumerate(zip(logs, phases)):
        seg = np.minimum((ph * segments).astype(int), segments - 1)
        for name, m in models.items():
            w = windows(log, m.horizon, 20, fi)
            if w is None:
                continue
            rows = np.flatnonzero(seg[: len(w)] == segment)
            if len(rows):
                out[name].append(m.sample(w.context(rows), 1, rng)[:, 0, 0])
        obs.append(log.vec("H")[seg == segment])
    return np.concatenate(obs), {k: np.concatenate(v) for k, v in out.items() if v}
