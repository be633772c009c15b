"""Statistics of a replicated protocol (part of :mod:`ddbench.metrics`): training seeds × trials, many methods, many columns.

Records are two-level: a learned method is trained once per **training seed** s = 1..S, and each
trained model flies T_s **trials** (sensor-noise / draw seeds). Trials of one seed share the trained
model, so they are not independent replicates of the *method*; the statistics here respect that.

* :func:`hierarchical_ci` — mean over seeds of the per-seed trial means,
  μ̂ = (1/S) Σ_s (1/T_s) Σ_t x_{s,t}, with a two-stage bootstrap CI: draw S seeds with replacement,
  then T_s trials with replacement within each drawn seed, recompute μ̂ (:func:`two_level_boot`).
  The interval is the *expanded percentile* interval (Hesterberg 2015, "What teachers should know
  about the bootstrap", §4): the bootstrap quantiles at α'/2 and 1 − α'/2 with
  Φ⁻¹(1 − α'/2) = √(n/(n−1)) · t_{1−α/2, n−1}, n = number of independent top-level units (seeds;
  trials when there is one seed). It tends to the plain percentile interval as n grows. With
  S = 5 seeds × 10 trials and seed σ = trial σ the plain percentile interval of the two-stage
  bootstrap covers ≈ 86–88 % at a nominal 95 % (the bootstrap variance of a mean of n units is
  (n−1)/n of the truth and the tails are t_{n−1}, not normal); the expanded one ≈ 96 %
  (tests/unit/test_protocol_stats.py measures both). Resampling trials as well as seeds counts the
  trial noise twice, so with small seed σ the interval is conservative (≈ 99 % at seed σ = 0).
* :func:`paired_hierarchical` — the same for the paired difference d = x − y of two methods flown
  on the same (seed, trial), with a two-sided p-value for H0: E[d] = 0 (see its docstring).
* :func:`unit_bootstrap_ci` — the same expanded-percentile interval for a statistic that is not a mean
  (the model-sensitivity ladder's Kendall τ), resampling independent units (paired flights).
* :func:`holm` — Holm–Bonferroni step-down adjusted p-values.
* :func:`kendall_tau` — Kendall's τ-b (the ladder's rank agreement); :func:`wilson_interval` — the
  score interval of a proportion (crash rates).
* rliable-style aggregates over a table's columns (Agarwal et al. 2021, "Deep RL at the edge of the
  statistical precipice"): :func:`iqm` (interquartile mean), :func:`improvement_probability` and
  :func:`performance_profile` (its figure: :func:`ddbench.report.aggregates.performance_profile_figure`).
  Their bootstrap, which draws a training seed once for
  all columns (one trained model flies every column), is :mod:`ddbench.report.aggregates`; the
  tables' cells are :mod:`ddbench.report.tables`. These are the only definitions of each.

With a single training seed every function degrades to the trial bootstrap (the trials are the
top-level units) and says so: ``levels == 1``. Non-finite values are dropped first; degenerate
input gives NaN, never an exception (bad *arguments* raise :class:`ddbench.errors.UserError`).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from ddbench.errors import UserError

Rng = int | np.random.SeedSequence | np.random.Generator
_CHUNK = 4_000_000          # max elements of one (boot, seed, trial) index block


# ---- two-level bootstrap ------------------------------------------------------------------------
def cell_rng(seed: int, *keys) -> np.random.Generator:
    """Generator for one table cell: seeded by ``seed`` and a CRC32 of the keys (order-independent
    of how many cells a table has)."""
    return np.random.default_rng(
        np.random.SeedSequence([int(seed), zlib.crc32("|".join(map(str, keys)).encode())]))


def _groups(values, seeds) -> tuple[np.ndarray, np.ndarray]:
    """(S, T_max) matrix of finite values per seed (zero-padded) and the counts T_s (> 0)."""
    x = np.asarray(values, dtype=float).ravel()
    if seeds is None:
        s = np.zeros(x.size, dtype=np.int64)
    else:
        s_raw = np.asarray(seeds).ravel()
        if s_raw.size != x.size:
            raise UserError(f"seeds: {s_raw.size} labels for {x.size} values (expected one per value)")
        s = pd.factorize(pd.Series(s_raw), sort=True)[0]
    ok = np.isfinite(x)
    x, s = x[ok], s[ok]
    if x.size == 0:
        return np.zeros((0, 0)), np.zeros(0, dtype=np.int64)
    _, s = np.unique(s, return_inverse=True)
    counts = np.bincount(s)
    order = np.argsort(s, kind="stable")
    pos = np.arange(x.size) - np.repeat(np.cumsum(counts) - counts, counts)
    mat = np.zeros((counts.size, int(counts.max())))
    mat[s[order], pos] = x[order]
    return mat, counts


def _estimate(mat: np.ndarray, counts: np.ndarray) -> float:
    return float(np.mean(mat.sum(axis=1) / counts))


def two_level_boot(mat: np.ndarray, counts: np.ndarray, n_boot: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``n_boot`` two-stage bootstrap replicates of μ̂ = mean over seeds of the seed's trial mean.

    Stage 1 draws S seed indices uniformly with replacement; stage 2 draws T_s trial indices
    uniformly with replacement within each drawn seed s. ``mat``/``counts`` as from ``_groups``.
    With one seed, stage 1 always draws it: the ordinary (trial) bootstrap of the mean.
    """
    S, T = mat.shape
    per = max(1, _CHUNK // max(1, S * T))
    out = np.empty(int(n_boot))
    for a in range(0, int(n_boot), per):
        b = min(int(n_boot), a + per) - a
        si = rng.integers(0, S, (b, S))
        n_d = counts[si]                                        # (b, S)
        ti = (rng.random((b, S, T)) * n_d[..., None]).astype(np.int64)
        mask = np.arange(T) < n_d[..., None]
        v = np.where(mask, mat[si[..., None], ti], 0.0)
        out[a:a + b] = (v.sum(axis=2) / n_d).mean(axis=1)
    return out


def expanded_tail(level: float, n_units: int) -> float:
    """α'/2 of the expanded percentile interval: Φ⁻¹(1 − α'/2) = √(n/(n−1))·t_{1−α/2, n−1}."""
    a = 1.0 - float(level)
    return float(stats.norm.sf(np.sqrt(n_units / (n_units - 1.0)) * stats.t.isf(a / 2, n_units - 1)))


def _check(n_boot: int, level: float) -> None:
    if int(n_boot) < 100:
        raise UserError(f"n_boot = {n_boot}: expected at least 100 bootstrap resamples")
    if not 0.0 < float(level) < 1.0:
        raise UserError(f"level = {level}: expected a confidence level strictly between 0 and 1")


@dataclass(frozen=True)
class HierarchicalCI:
    """μ̂ and its expanded-percentile two-level bootstrap CI.

    ``levels``: 2 = seeds then trials were resampled (n_seeds ≥ 2); 1 = a single seed, the trial
    bootstrap; 0 = no finite value. ``ci_low``/``ci_high`` are NaN with fewer than two top-level
    units (one seed with one trial). ``se`` is the standard deviation of the bootstrap replicates.
    """

    mean: float
    ci_low: float
    ci_high: float
    n_seeds: int
    n_trials: int
    levels: int
    se: float = float("nan")

    @property
    def n_units(self) -> int:
        """Independent top-level units: seeds (levels 2) or trials (levels 1)."""
        return self.n_seeds if self.levels == 2 else self.n_trials


def _hier(mat, counts, n_boot, level, rng) -> tuple[HierarchicalCI, np.ndarray | None]:
    nan = float("nan")
    S, n = int(counts.size), int(counts.sum())
    if n == 0:
        return HierarchicalCI(nan, nan, nan, 0, 0, 0), None
    levels = 2 if S >= 2 else 1
    mean = _estimate(mat, counts)
    units = S if levels == 2 else n
    if units < 2:
        return HierarchicalCI(mean, nan, nan, S, n, levels), None
    boot = two_level_boot(mat, counts, n_boot, np.random.default_rng(rng))
    tail = expanded_tail(level, units)
    lo, hi = np.quantile(boot, [tail, 1.0 - tail])
    return HierarchicalCI(mean, min(float(lo), mean), max(float(hi), mean), S, n, levels,
                          float(np.std(boot, ddof=1))), boot


def hierarchical_ci(values, seeds, *, n_boot: int = 10_000, level: float = 0.95,
                    rng: Rng = 0) -> HierarchicalCI:
    """Mean over seeds of per-seed trial means and its two-level bootstrap CI (module docstring).

    ``values[k]`` is one trial's metric, ``seeds[k]`` the label of the training seed that produced
    it (``None``: all one seed). Non-finite values are dropped with their labels. Balanced data
    (equal T_s) makes μ̂ the plain mean of all values.
    """
    _check(n_boot, level)
    return _hier(*_groups(values, seeds), n_boot, level, rng)[0]


@dataclass(frozen=True)
class PairedHierarchical:
    """Mean paired difference d̄ (x − y), its CI (as :class:`HierarchicalCI`) and the p-value."""

    mean_diff: float
    ci_low: float
    ci_high: float
    p: float
    n_seeds: int
    n_pairs: int
    levels: int


def paired_hierarchical(x, y, seeds, *, n_boot: int = 10_000, level: float = 0.95,
                        rng: Rng = 0) -> PairedHierarchical:
    """Two-sided test of H0: E[x − y] = 0 for two methods flown on the same (seed, trial).

    ``x[k]``, ``y[k]`` are one pair (same training seed index and trial), ``seeds[k]`` its seed;
    pairs with a non-finite side are dropped. d_k = x_k − y_k gets the two-level bootstrap of
    :func:`hierarchical_ci` (same expanded-percentile CI). The p-value is the dual of that interval
    under a normal bootstrap distribution:

        t = |d̄| / se* · √((n−1)/n),   p = 2 · P(T_{n−1} > t),

    se* = standard deviation of the bootstrap replicates of d̄, n = top-level units. So p < 1 − level
    exactly when 0 lies outside d̄ ± √(n/(n−1)) t_{1−α/2,n−1} se*. (A tail count
    p = 2(1 + #{d*≤0 or ≥0})/(B+1) of the plain percentile bootstrap rejects a true H0 ≈ 11 % of
    the time at α = 0.05 with 5 seeds; mapped through the expansion it cannot go below ≈ 0.04 with
    5 seeds and B = 2000, so Holm over a table could never reject.) Every d_k equal: p = 1 if
    d̄ = 0, else 0. Fewer than two units: p = NaN.
    """
    _check(n_boot, level)
    xv, yv = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    if xv.size != yv.size:
        raise UserError(f"paired_hierarchical: x has {xv.size} values, y {yv.size} (expected pairs)")
    ci, boot = _hier(*_groups(xv - yv, seeds), n_boot, level, rng)
    p = float("nan")
    if boot is not None:
        n = ci.n_units
        if ci.se > 0.0:
            t = abs(ci.mean) / ci.se * np.sqrt((n - 1.0) / n)
            p = float(min(1.0, 2.0 * stats.t.sf(t, n - 1)))
        else:
            p = 1.0 if ci.mean == 0.0 else 0.0
    return PairedHierarchical(ci.mean, ci.ci_low, ci.ci_high, p, ci.n_seeds, ci.n_trials, ci.levels)


def unit_bootstrap_ci(units: np.ndarray, statistic, *, n_boot: int = 1000, level: float = 0.95,
                      rng: Rng = 0) -> tuple[float, float]:
    """Expanded-percentile CI of ``statistic(units[idx])`` over ``n_boot`` resamples of the rows of
    ``units`` (independent top-level units, e.g. paired flights: every column of a row travels with it),
    with the tail of :func:`expanded_tail` for n = len(units). Non-finite replicates are dropped; fewer
    than two units or no finite replicate: (NaN, NaN). Used for statistics that are not means (the
    ladder's Kendall τ), so that every interval of a report comes from this module."""
    _check(n_boot, level)
    units = np.asarray(units)
    n = len(units)
    if n < 2:
        return float("nan"), float("nan")
    gen = np.random.default_rng(rng)
    boots = np.array([statistic(units[gen.integers(0, n, n)]) for _ in range(int(n_boot))], dtype=float)
    boots = boots[np.isfinite(boots)]
    if not len(boots):
        return float("nan"), float("nan")
    tail = expanded_tail(level, n)
    lo, hi = np.quantile(boots, [tail, 1.0 - tail])
    return float(lo), float(hi)


# ---- multiple comparisons -----------------------------------------------------------------------
def holm(pvalues) -> np.ndarray:
    """Holm–Bonferroni step-down adjusted p-values (same definition as statsmodels ``"holm"``).

    With the m finite p-values sorted p_(1) ≤ … ≤ p_(m):
    p̃_(i) = min(1, max_{j ≤ i} (m − j + 1) · p_(j)). Rejecting p̃ ≤ α controls the family-wise
    error rate at α. NaN entries stay NaN and do not count in m. Output in the input order.
    """
    p = np.asarray(pvalues, dtype=float)
    shape = p.shape
    p = p.ravel()
    ok = np.isfinite(p)
    if np.any((p[ok] < 0.0) | (p[ok] > 1.0)):
        raise UserError("holm: p-values must lie in [0, 1]")
    out = np.full(p.shape, np.nan)
    q = p[ok]
    m = q.size
    if m:
        order = np.argsort(q, kind="stable")
        adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * q[order]))
        tmp = np.empty(m)
        tmp[order] = adj
        out[ok] = tmp
    return out.reshape(shape)


# ---- rliable-style aggregates over columns ------------------------------------------------------
ScoreMatrix = Mapping[str, np.ndarray]     # column key -> run scores of one method (ragged allowed)


def _clean(scores: ScoreMatrix) -> list[np.ndarray]:
    """Each column's scores without NaN; ±inf stays (an error of +inf is a crashed run: worse than
    any completed one, it ranks last in the IQM, the improvement probability and the profiles)."""
    cols = [np.asarray(v, dtype=float).ravel() for v in scores.values()]
    return [c[~np.isnan(c)] for c in cols]


def iqm(scores: ScoreMatrix | np.ndarray) -> float:
    """Interquartile mean: ``scipy.stats.trim_mean(x, 0.25)`` of all (column, run) scores pooled,
    i.e. the mean of the middle 50 % (rliable ``aggregate_iqm``). NaN is dropped; +inf (a crash) is
    trimmed away while fewer than 25 % of the runs have it, else the IQM is +inf."""
    x = np.concatenate(_clean(scores)) if isinstance(scores, Mapping) else \
        np.asarray(scores, dtype=float).ravel()
    x = x[~np.isnan(x)]
    return float(stats.trim_mean(x, 0.25)) if x.size else float("nan")


def improvement_probability(x, y, better: str):
    """P(X better than Y), rliable's per-column probability of improvement: the Mann–Whitney
    U/(n·m) that a random run of X beats a random run of Y, ties ½ — the mean of
    1[x_i ≻ y_j] + ½·1[x_i = y_j] over all (i, j) of the last axis pair (leading axes broadcast, e.g.
    bootstrap replicates). ``better``: "lower" (errors; +inf, a crash, then ranks last) or "higher"."""
    if better not in ("lower", "higher"):
        raise UserError(f"better = {better!r}: expected 'lower' (errors) or 'higher' (scores)")
    xi, yj = x[..., :, None], y[..., None, :]
    win = (xi < yj) if better == "lower" else (xi > yj)
    return win.mean(axis=(-2, -1)) + 0.5 * (xi == yj).mean(axis=(-2, -1))


def performance_profile(scores: ScoreMatrix, taus) -> np.ndarray:
    """F(τ) = fraction of runs whose normalised error is ≤ τ, one value per τ in ``taus``.

    The fraction is taken per column and averaged over columns (each column weighs the same,
    rliable's score distribution for a rectangular matrix). F is non-decreasing in τ and reaches 1
    at τ ≥ the largest score. For a higher-is-better score read 1 − F as rliable's profile.
    """
    t = np.asarray(taus, dtype=float).ravel()
    cols = [c for c in _clean(scores) if c.size]
    if not cols:
        return np.full(t.shape, np.nan)
    return np.mean([(c[:, None] <= t[None, :]).mean(axis=0) for c in cols], axis=0)


# ---- table columns and profile figures ----------------------------------------------------------
PROFILE_COLUMNS = ("method", "tau", "fraction")


def column_keys(records: pd.DataFrame, columns: Sequence[str]) -> list[str]:
    """One "v1|v2|…" key per record from the values of ``columns`` (a table column or a cell), with
    ``str`` of every value, so a missing value reads "nan" (a hover cell has no speed). Not
    ``DataFrame.astype(str)``: from pandas 3 it keeps missing values missing, and joining fails."""
    if not columns:
        return ["all"] * len(records)
    return ["|".join(map(str, t)) for t in zip(*(records[c].tolist() for c in columns))]


def infeasible_mask(records: pd.DataFrame) -> pd.Series:
    """True where a record's drawn vehicle cannot hover (``feasible`` false, 0 or "false"; max T/W <
    1.05): such a trial is counted, never averaged. All False without a ``feasible`` column."""
    if "feasible" not in records:
        return pd.Series(False, index=records.index)
    return records["feasible"].map(lambda v: v is False or v == 0 or str(v).lower() == "false").astype(bool)


def seed_shared_mask(records: pd.DataFrame) -> pd.Series:
    """True where a record stands for every training seed (``train_seed_shared``: a row that learns
    nothing is flown once); all False without that column."""
    return records.get("train_seed_shared", pd.Series(False, index=records.index)).fillna(False).astype(bool)


def markdown_key(key: str) -> str:
    """A :func:`column_keys` key as a markdown table cell: its "|" would end the cell, so " · " joins."""
    return str(key).replace("|", " · ")


def kendall_tau(x: np.ndarray, y: np.ndarray) -> float:
    """Kendall's τ-b of two equal-length vectors (NaN when either is constant)."""
    return float(stats.kendalltau(x, y).statistic)


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n: (p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)."""
    if n <= 0:
        return float("nan"), float("nan")
    ph = k / n
    den = 1.0 + z * z / n
    centre = (ph + z * z / (2 * n)) / den
    half = z / den * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)
