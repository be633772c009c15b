"""Statistics of a replicated protocol: training seeds × trials, many methods, many columns.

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
  (tests/test_protocol_stats.py measures both). Resampling trials as well as seeds counts the
  trial noise twice, so with small seed σ the interval is conservative (≈ 99 % at seed σ = 0).
* :func:`paired_hierarchical` — the same for the paired difference d = x − y of two methods flown
  on the same (seed, trial), with a two-sided p-value for H0: E[d] = 0 (see its docstring).
* :func:`holm` — Holm–Bonferroni step-down adjusted p-values.
* rliable-style aggregates over a table's columns (Agarwal et al. 2021, "Deep RL at the edge of the
  statistical precipice"): :func:`iqm` (interquartile mean), :func:`stratified_ci` (stratified
  bootstrap: runs resampled within each column independently, numpy-vectorised),
  :func:`probability_of_improvement`, :func:`performance_profile` and its figure.
* :func:`protocol_summary` / :func:`aggregate_summary` — the above from a records DataFrame. The
  report does not call them: ``report tables`` builds its cells in :mod:`ddbench.report.tables` and
  its aggregates in :mod:`ddbench.report.aggregates`, which draws a training seed once for all
  columns (one model flies every column); :func:`aggregate_summary` resamples each column's runs
  independently, so with training seeds its intervals are narrower than the report's.

With a single training seed every function degrades to the trial bootstrap (the trials are the
top-level units) and says so: ``levels == 1``. Non-finite values are dropped first; degenerate
input gives NaN, never an exception (bad *arguments* raise :class:`ddbench.errors.UserError`).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ddbench.errors import DataError, UserError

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


def _improves(x, y, better: str):
    """P(X better than Y) on the last axis pair: mean of 1[x ≻ y] + ½·1[x = y] over all (i, j)."""
    xi, yj = x[..., :, None], y[..., None, :]
    win = (xi < yj) if better == "lower" else (xi > yj)
    return win.mean(axis=(-2, -1)) + 0.5 * (xi == yj).mean(axis=(-2, -1))


def _check_better(better: str | None) -> None:
    if better not in ("lower", "higher"):
        raise UserError(f"better = {better!r}: expected 'lower' (errors) or 'higher' (scores)")


def probability_of_improvement(x: ScoreMatrix, y: ScoreMatrix, *, better: str) -> float:
    """P(X > Y) of rliable: per column, the Mann–Whitney U/(n·m) that a random run of X is better
    than a random run of Y (ties ½), averaged over the columns both have.

    ``better="lower"`` (errors: improvement = lower error) or ``"higher"`` (scores). 0.5 = no
    difference, 1 = every run of X beats every run of Y in every column.
    """
    _check_better(better)
    keys = [k for k in x if k in y]
    vals = []
    for k in keys:
        a, b = _clean({0: x[k]})[0], _clean({0: y[k]})[0]
        if a.size and b.size:
            vals.append(float(_improves(a, b, better)))
    return float(np.mean(vals)) if vals else float("nan")


@dataclass(frozen=True)
class AggregateCI:
    """A point estimate and its stratified-bootstrap percentile CI; n_columns, n_runs used."""

    value: float
    ci_low: float
    ci_high: float
    n_columns: int
    n_runs: int


def _resample(cols: list[np.ndarray], n_boot: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Each column's runs drawn with replacement, independently per column: (n_boot, n_c) each."""
    return [c[rng.integers(0, c.size, (n_boot, c.size))] for c in cols]


def stratified_ci(statistic: str, x: ScoreMatrix, y: ScoreMatrix | None = None, *,
                  better: str | None = None, n_boot: int = 2000, level: float = 0.95,
                  rng: Rng = 0) -> AggregateCI:
    """Stratified bootstrap percentile CI of ``"iqm"`` (of x) or ``"poi"`` (P(x better than y);
    ``better`` = "lower" or "higher" is then required, as in :func:`probability_of_improvement`).

    Runs are resampled with replacement *within each column independently* (and independently for
    x and y), never across columns (rliable ``StratifiedBootstrap``); the CI is
    [q_{α/2}, q_{1−α/2}] of the ``n_boot`` replicates. A column with one run stays that run.
    """
    _check(n_boot, level)
    nan = float("nan")
    gen = np.random.default_rng(rng)
    if statistic == "iqm":
        cols = [c for c in _clean(x) if c.size]
        if not cols:
            return AggregateCI(nan, nan, nan, 0, 0)
        value = iqm(np.concatenate(cols))
        boot = stats.trim_mean(np.concatenate(_resample(cols, int(n_boot), gen), axis=1), 0.25,
                               axis=1)
        k, n_runs = len(cols), int(sum(c.size for c in cols))
    elif statistic == "poi":
        if y is None:
            raise UserError("stratified_ci('poi'): a reference score matrix y is needed")
        _check_better(better)
        pairs = [(a, b) for a, b in ((_clean({0: x[kk]})[0], _clean({0: y[kk]})[0])
                                     for kk in x if kk in y) if a.size and b.size]
        if not pairs:
            return AggregateCI(nan, nan, nan, 0, 0)
        value = float(np.mean([_improves(a, b, better) for a, b in pairs]))
        xs = _resample([a for a, _ in pairs], int(n_boot), gen)
        ys = _resample([b for _, b in pairs], int(n_boot), gen)
        boot = np.mean([_improves(a, b, better) for a, b in zip(xs, ys)], axis=0)
        k, n_runs = len(pairs), int(sum(a.size for a, _ in pairs))
    else:
        raise UserError(f"statistic = {statistic!r}: expected 'iqm' or 'poi'")
    a = 1.0 - float(level)
    lo, hi = np.quantile(boot, [a / 2, 1.0 - a / 2])
    return AggregateCI(value, min(float(lo), value), max(float(hi), value), k, n_runs)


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


# ---- from records -------------------------------------------------------------------------------
PROFILE_COLUMNS = ("method", "tau", "fraction")
SUMMARY_COLUMNS = ("column", "method", "mean", "ci_low", "ci_high", "n_seeds", "n_trials", "levels",
                   "total", "excluded", "diff", "diff_ci_low", "diff_ci_high", "p", "p_holm",
                   "n_pairs")
AGGREGATE_COLUMNS = ("method", "iqm", "iqm_ci_low", "iqm_ci_high", "poi", "poi_ci_low",
                     "poi_ci_high", "n_columns", "n_runs", "levels")


def column_keys(records: pd.DataFrame, columns: Sequence[str]) -> list[str]:
    """One "v1|v2|…" key per record from the values of ``columns`` (a table column or a cell), with
    ``str`` of every value, so a missing value reads "nan" (a hover cell has no speed). Not
    ``DataFrame.astype(str)``: from pandas 3 it keeps missing values missing, and joining fails."""
    if not columns:
        return ["all"] * len(records)
    return ["|".join(map(str, t)) for t in zip(*(records[c].tolist() for c in columns))]


def _prepare(records: pd.DataFrame, columns: Sequence[str], metric: str, seed_col: str | None,
             trial_col: str, source: str) -> pd.DataFrame:
    need = ["method", metric, trial_col, "status", *columns] + ([seed_col] if seed_col else [])
    missing = [c for c in need if c not in records.columns]
    if missing:
        raise DataError(f"{source}: missing column{'s' if len(missing) > 1 else ''} "
                        f"{', '.join(missing)} (has: {', '.join(map(str, records.columns[:20]))})")
    if not columns:
        raise UserError("columns: expected at least one records column that defines a table column")
    df = records.assign(_method=records["method"].astype(str),
                        _col=column_keys(records, columns),
                        _seed=records[seed_col].to_numpy() if seed_col else 0,
                        _trial=records[trial_col].to_numpy(),
                        _v=pd.to_numeric(records[metric], errors="coerce").astype(float))
    dup = df.duplicated(["_method", "_col", "_seed", "_trial"])
    if dup.any():
        r = df[dup].iloc[0]
        raise DataError(f"{source}: method {r['_method']} column {r['_col']} has more than one "
                        f"record for (train seed {r['_seed']}, trial {r['_trial']}); expected one "
                        f"per (method, column, {seed_col or 'seed'}, {trial_col})")
    # a canonical order, so that the resamples do not depend on the order of the records
    return df.sort_values(["_col", "_method", "_seed", "_trial"], kind="stable")


def protocol_summary(records: pd.DataFrame, columns: Sequence[str], *, metric: str = "rmse_m",
                     reference: str | None = "DM-AC", seed_col: str | None = "train_seed",
                     trial_col: str = "trial", completed: Sequence[str] = ("ok",),
                     n_boot: int = 10_000, level: float = 0.95, seed: int = 0,
                     source: str = "records") -> pd.DataFrame:
    """One row per (table column, method): μ̂ ± hierarchical CI and the test against ``reference``.

    ``columns``: the records columns whose value combination is a table column (e.g.
    ``["trajectory"]`` or ``["payload", "speed", "wind"]``); the row's ``column`` is their values
    joined by ``|``. Only records whose ``status`` is in ``completed`` (default: completed flights,
    ``"ok"``) with a finite ``metric`` enter the statistics; ``total``/``excluded`` count the rest
    (crashed, failed, infeasible). ``seed_col=None`` declares single-seed records (levels 1).

    ``diff``/``diff_ci_*``/``p``: :func:`paired_hierarchical` of (method − reference), paired on
    (seed, trial) where both completed; ``n_pairs`` pairs. ``p_holm``: :func:`holm` over every
    non-NaN ``p`` of the whole table (all columns and methods). Reference rows have NaN there.
    Every cell has its own generator :func:`cell_rng` (seed, method, column).
    """
    _check(n_boot, level)
    df = _prepare(records, columns, metric, seed_col, trial_col, source)
    use = df["status"].astype(str).isin(list(completed)) & np.isfinite(df["_v"])
    rows = []
    for (col, method), g in df.groupby(["_col", "_method"], sort=True):
        ok = g[use.loc[g.index]]
        ci = hierarchical_ci(ok["_v"], ok["_seed"], n_boot=n_boot, level=level,
                             rng=cell_rng(seed, method, col))
        row = {"column": col, "method": method, "mean": ci.mean, "ci_low": ci.ci_low,
               "ci_high": ci.ci_high, "n_seeds": ci.n_seeds, "n_trials": ci.n_trials,
               "levels": ci.levels, "total": len(g), "excluded": len(g) - ci.n_trials,
               "diff": np.nan, "diff_ci_low": np.nan, "diff_ci_high": np.nan, "p": np.nan,
               "n_pairs": 0}
        if reference is not None and method != reference:
            ref = df[use & (df["_col"] == col) & (df["_method"] == reference)]
            pair = ok[["_seed", "_trial", "_v"]].merge(ref[["_seed", "_trial", "_v"]],
                                                       on=["_seed", "_trial"], suffixes=("", "_r"))
            pair = pair.sort_values(["_seed", "_trial"], kind="stable")
            if len(pair):
                t = paired_hierarchical(pair["_v"], pair["_v_r"], pair["_seed"], n_boot=n_boot,
                                        level=level, rng=cell_rng(seed, method, reference, col))
                row.update(diff=t.mean_diff, diff_ci_low=t.ci_low, diff_ci_high=t.ci_high, p=t.p,
                           n_pairs=t.n_pairs)
        rows.append(row)
    out = pd.DataFrame(rows, columns=[c for c in SUMMARY_COLUMNS if c != "p_holm"])
    out.insert(out.columns.get_loc("p") + 1, "p_holm", holm(out["p"].to_numpy(dtype=float)))
    return out


def run_scores(records: pd.DataFrame, columns: Sequence[str], *, metric: str = "rmse_m",
               reference: str | None = "DM-AC", seed_col: str | None = "train_seed",
               trial_col: str = "trial", completed: Sequence[str] = ("ok",),
               normalise: bool = True, source: str = "records") -> tuple[dict[str, dict], int]:
    """Score matrices {method: {column: run scores}} and the level of a run (2 seeds, 1 trials).

    A *run* is one trained model: its score is the mean of its completed trials in that column.
    With a single training seed in the whole table the runs are the trials (levels 1). With
    ``normalise`` each score is divided by the reference method's mean run score in the same
    column (1 = the reference's level; for errors < 1 is better), so columns of different scale can
    be pooled (IQM, profiles); probability of improvement does not depend on it.
    """
    df = _prepare(records, columns, metric, seed_col, trial_col, source)
    df = df[df["status"].astype(str).isin(list(completed)) & np.isfinite(df["_v"])]
    levels = 2 if df["_seed"].nunique() >= 2 else 1
    unit = "_seed" if levels == 2 else "_trial"
    runs = df.groupby(["_method", "_col", unit])["_v"].mean()
    out: dict[str, dict] = {}
    for (m, c), s in runs.groupby(level=[0, 1]):
        out.setdefault(str(m), {})[str(c)] = s.to_numpy(dtype=float)
    if normalise:
        if reference is None or reference not in out:
            raise UserError(f"normalise by reference {reference!r}: not among the methods "
                            f"({', '.join(sorted(out))})")
        scale = {c: float(np.mean(v)) for c, v in out[reference].items()}
        bad = [c for c, v in scale.items() if not v > 0.0]
        if bad:
            raise DataError(f"{source}: reference {reference} has a mean {metric} ≤ 0 in column "
                            f"{bad[0]}; cannot normalise by it")
        out = {m: {c: v / scale[c] for c, v in cols.items() if c in scale} for m, cols in out.items()}
    return out, levels


def aggregate_summary(records: pd.DataFrame, columns: Sequence[str], *, metric: str = "rmse_m",
                      reference: str = "DM-AC", better: str = "lower",
                      seed_col: str | None = "train_seed", trial_col: str = "trial",
                      completed: Sequence[str] = ("ok",), n_boot: int = 2000, level: float = 0.95,
                      seed: int = 0, source: str = "records") -> pd.DataFrame:
    """One row per method: IQM of the reference-normalised run scores over all columns with its
    stratified CI, and P(method better than ``reference``) with its stratified CI (NaN for the
    reference itself). ``better`` states the direction ("lower" for errors)."""
    _check_better(better)
    mats, levels = run_scores(records, columns, metric=metric, reference=reference,
                              seed_col=seed_col, trial_col=trial_col, completed=completed,
                              source=source)
    rows = []
    for m in sorted(mats):
        q = stratified_ci("iqm", mats[m], n_boot=n_boot, level=level, rng=cell_rng(seed, m, "iqm"))
        row = {"method": m, "iqm": q.value, "iqm_ci_low": q.ci_low, "iqm_ci_high": q.ci_high,
               "poi": np.nan, "poi_ci_low": np.nan, "poi_ci_high": np.nan,
               "n_columns": q.n_columns, "n_runs": q.n_runs, "levels": levels}
        if m != reference:
            p = stratified_ci("poi", mats[m], mats[reference], better=better, n_boot=n_boot,
                              level=level, rng=cell_rng(seed, m, reference, "poi"))
            row.update(poi=p.value, poi_ci_low=p.ci_low, poi_ci_high=p.ci_high)
        rows.append(row)
    return pd.DataFrame(rows, columns=list(AGGREGATE_COLUMNS))


def performance_profiles(mats: Mapping[str, ScoreMatrix], taus=None, n_tau: int = 201) -> pd.DataFrame:
    """Long table (method, tau, fraction) of :func:`performance_profile` per method.

    ``taus`` default: ``n_tau`` points from 0 to the largest score of any method (so every
    profile reaches 1)."""
    if taus is None:
        top = max((float(np.max(np.asarray(v, float)[np.isfinite(v)])) for cols in mats.values()
                   for v in cols.values() if np.isfinite(v).any()), default=1.0)
        taus = np.linspace(0.0, top, int(n_tau))
    taus = np.asarray(taus, dtype=float)
    parts = [pd.DataFrame({"method": m, "tau": taus, "fraction": performance_profile(cols, taus)})
             for m, cols in mats.items()]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=list(PROFILE_COLUMNS))


def performance_profile_figure(df: pd.DataFrame, path: str | Path, *, title: str = "",
                               xlabel: str = "τ (error / reference mean error)", logx: bool = False) -> Path:
    """Step plot F(τ) per method from :func:`performance_profiles` output; PNG written atomically
    (matplotlib ``Figure``, no pyplot state, i.e. the Agg canvas). ``logx``: τ on a log axis (ratios
    spanning decades; τ ≤ 0 is then not drawn)."""
    missing = [c for c in PROFILE_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(f"performance profile table: missing column(s) {', '.join(missing)}")
    if df.empty:
        raise DataError("performance profile table: no rows to plot")
    from matplotlib.figure import Figure

    from ddbench.report.figures import save_figure  # lazy: figures imports tables

    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    ax = fig.subplots()
    for m, g in df.groupby("method", sort=True):
        g = g.sort_values("tau")
        ax.step(g["tau"], g["fraction"], where="post", label=str(m))
    ax.axvline(1.0, color="k", lw=0.8, ls=":")
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel=xlabel, ylabel="fraction of runs with score ≤ τ", ylim=(0.0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
