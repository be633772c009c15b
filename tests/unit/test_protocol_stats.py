"""ddbench.metrics.stats: statistics of a replicated protocol (training seeds × trials).

Coverage is measured on synthetic two-level data with a known mean: x_{s,t} = μ + a_s + e_{s,t},
a_s ~ N(0, σ_seed²) shared by the trials of one trained model, e_{s,t} ~ N(0, σ_trial²).
"""

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from ddbench.errors import DataError, UserError
from ddbench.metrics import stats as P
from ddbench.report.aggregates import performance_profile_figure

S, T = 5, 10
SEEDS = np.repeat(np.arange(S), T)


def two_level(rng, mu=0.0, sd_seed=1.0, sd_trial=1.0, n_seeds=S, n_trials=T):
    return (mu + rng.normal(0.0, sd_seed, (n_seeds, 1))
            + rng.normal(0.0, sd_trial, (n_seeds, n_trials))).ravel()


# ---- hierarchical bootstrap ---------------------------------------------------------------------
def test_hierarchical_ci_covers_95_percent_where_trial_only_bootstrap_does_not():
    """5 seeds × 10 trials, seed σ = trial σ, 500 repeats × 1000 resamples."""
    rng = np.random.default_rng(2024)
    R, B = 500, 1000
    hit_h = hit_plain = hit_trial = 0
    widths_h, widths_t = [], []
    for r in range(R):
        x = two_level(rng)
        ci = P.hierarchical_ci(x, SEEDS, n_boot=B, rng=rng)
        assert ci.levels == 2 and ci.n_seeds == S and ci.n_trials == S * T
        hit_h += ci.ci_low <= 0.0 <= ci.ci_high
        widths_h.append(ci.ci_high - ci.ci_low)
        mat, counts = P._groups(x, SEEDS)             # the same resampler, plain percentile
        lo, hi = np.quantile(P.two_level_boot(mat, counts, B, rng), [0.025, 0.975])
        hit_plain += lo <= 0.0 <= hi
        t = P.hierarchical_ci(x, None, n_boot=B, rng=rng)   # trials taken as independent: the wrong model
        hit_trial += t.ci_low <= 0.0 <= t.ci_high
        widths_t.append(t.ci_high - t.ci_low)
    cov_h, cov_plain, cov_trial = hit_h / R, hit_plain / R, hit_trial / R
    assert 0.92 <= cov_h <= 0.98, cov_h
    assert cov_trial < 0.85, cov_trial
    assert cov_plain < cov_h, (cov_plain, cov_h)      # why the expanded percentile is used
    assert np.median(widths_h) > 1.5 * np.median(widths_t)


def test_single_seed_degrades_to_the_trial_bootstrap_and_says_so():
    rng = np.random.default_rng(7)
    x = rng.normal(1.0, 0.3, 40)
    one = P.hierarchical_ci(x, np.full(40, 3), n_boot=4000, rng=1)
    none = P.hierarchical_ci(x, None, n_boot=4000, rng=1)
    assert one == none
    assert one.levels == 1 and one.n_seeds == 1 and one.n_units == 40
    assert one.mean == pytest.approx(x.mean())
    # the trial bootstrap (scipy's percentile bootstrap) at the expanded level gives the same interval
    lvl = 1.0 - 2.0 * P.expanded_tail(0.95, 40)
    ref = stats.bootstrap((x,), np.mean, n_resamples=20000, confidence_level=lvl, method="percentile",
                          random_state=0).confidence_interval
    ref_lo, ref_hi = ref.low, ref.high
    half = (ref_hi - ref_lo) / 2
    assert one.ci_low == pytest.approx(ref_lo, abs=0.05 * half)
    assert one.ci_high == pytest.approx(ref_hi, abs=0.05 * half)
    # and a paired test with one seed is flagged the same way
    assert P.paired_hierarchical(x, x + 0.01, np.zeros(40), n_boot=500).levels == 1


def test_unbalanced_seeds_weigh_each_trained_model_equally_and_drop_nan():
    x = np.array([1.0, 1.0, 1.0, 1.0, 3.0, np.nan])
    s = np.array([0, 0, 0, 0, 1, 1])
    ci = P.hierarchical_ci(x, s, n_boot=500)
    assert ci.mean == pytest.approx(2.0)          # (1 + 3) / 2, not the pooled 7/5
    assert (ci.n_seeds, ci.n_trials, ci.levels) == (2, 5, 2)
    assert ci.ci_low == pytest.approx(1.0) and ci.ci_high == pytest.approx(3.0)
    lone = P.hierarchical_ci([2.5, np.nan], [0, 0], n_boot=500)
    assert lone.mean == 2.5 and np.isnan(lone.ci_low) and lone.levels == 1
    empty = P.hierarchical_ci([np.nan], [0], n_boot=500)
    assert empty.levels == 0 and np.isnan(empty.mean)


def test_paired_p_value_holds_its_level_under_h0_and_detects_a_consistent_difference():
    rng = np.random.default_rng(11)
    R = 300
    rejections = 0
    for _ in range(R):
        shared = two_level(rng, mu=0.05)           # what both methods meet on (seed, trial)
        d = two_level(rng, sd_seed=1.0, sd_trial=1.0)
        t = P.paired_hierarchical(shared + d, shared, SEEDS, n_boot=1000, rng=rng)
        rejections += t.p < 0.05
        assert t.n_pairs == S * T and t.levels == 2
    assert rejections / R <= 0.08, rejections / R
    y = two_level(rng, mu=0.10, sd_seed=0.01, sd_trial=0.02)
    better = P.paired_hierarchical(y - 0.03, y, SEEDS, n_boot=2000, rng=3)
    assert better.p < 0.01 and better.ci_high < 0.0
    assert better.mean_diff == pytest.approx(-0.03)
    assert P.paired_hierarchical(y, y, SEEDS, n_boot=500).p == 1.0


def test_bad_arguments_are_one_line_user_errors():
    with pytest.raises(UserError, match="n_boot"):
        P.hierarchical_ci([1.0, 2.0], [0, 1], n_boot=10)
    with pytest.raises(UserError, match="level"):
        P.hierarchical_ci([1.0, 2.0], [0, 1], level=95)
    with pytest.raises(UserError, match="seeds"):
        P.hierarchical_ci([1.0, 2.0], [0], n_boot=500)
    with pytest.raises(UserError, match="better"):
        P.improvement_probability(np.array([1.0]), np.array([2.0]), better="smaller")


# ---- Holm ---------------------------------------------------------------------------------------
def test_holm_matches_a_hand_computed_case():
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 -> running max
    p = [0.01, 0.04, 0.03, 0.005]
    np.testing.assert_allclose(P.holm(p), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(P.holm([0.5, 0.6]), [1.0, 1.0])           # capped at 1
    out = P.holm([0.01, np.nan, 0.04])                                    # NaN not counted in m
    np.testing.assert_allclose(out[[0, 2]], [0.02, 0.04])
    assert np.isnan(out[1])
    assert np.isnan(P.holm([np.nan])).all() and P.holm([]).size == 0
    with pytest.raises(UserError):
        P.holm([1.5])


def test_holm_is_monotone_in_the_raw_order_and_never_below_raw():
    p = np.random.default_rng(5).uniform(0, 0.2, 30)
    adj = P.holm(p)
    order = np.argsort(p)
    assert np.all(np.diff(adj[order]) >= 0) and np.all(adj >= p) and np.all(adj <= 1)


# ---- rliable-style aggregates -------------------------------------------------------------------
def test_iqm_is_the_25_percent_trimmed_mean_of_all_runs():
    x = np.array([1.0, 2, 3, 4, 5, 6, 7, 1000])
    assert P.iqm(x) == pytest.approx(4.5)          # mean of 3, 4, 5, 6: the outlier is trimmed
    cols = {"A": x[:4], "B": x[4:]}
    assert P.iqm(cols) == pytest.approx(stats.trim_mean(x, 0.25))


def test_improvement_probability_is_mann_whitney_with_ties_half():
    rng = np.random.default_rng(0)
    y = rng.normal(1.0, 0.1, 5)
    assert P.improvement_probability(y - 1.0, y, better="lower") == 1.0    # every run has a lower error
    assert P.improvement_probability(y - 1.0, y, better="higher") == 0.0
    assert P.improvement_probability(y, y, better="lower") == 0.5
    a, b = np.array([1.0, 2.0, 2.0, 5.0]), np.array([2.0, 3.0, 0.5])
    u = stats.mannwhitneyu(a, b).statistic / (a.size * b.size)
    assert P.improvement_probability(a, b, better="higher") == pytest.approx(u)
    assert P.improvement_probability(a, b, better="lower") == pytest.approx(1 - u)
    assert P.improvement_probability(np.array([np.inf]), np.array([9.0]), better="lower") == 0.0  # a crash ranks last
    boot = np.stack([a, a + 10.0])                      # leading axes: bootstrap replicates
    np.testing.assert_allclose(P.improvement_probability(boot, b, better="lower"), [1 - u, 0.0])


def test_performance_profile_is_a_cdf_and_the_figure_is_written(tmp_path):
    rng = np.random.default_rng(1)
    mats = {"A": {c: rng.lognormal(0, 0.3, 5) for c in "xyz"},
            "B": {c: rng.lognormal(0.2, 0.3, 5) for c in "xyz"}}
    taus = np.linspace(0.0, max(v.max() for cols in mats.values() for v in cols.values()), 101)
    for cols in mats.values():
        f = P.performance_profile(cols, taus)
        assert np.all(np.diff(f) >= 0) and f[-1] == 1.0 and f[0] == 0.0
    assert P.performance_profile({"x": [0.5, 1.0, 2.0]}, [1.0])[0] == pytest.approx(2 / 3)
    df = pd.concat([pd.DataFrame({"method": m, "tau": taus, "fraction": P.performance_profile(cols, taus)})
                    for m, cols in mats.items()])
    out = performance_profile_figure(df, tmp_path / "profile.png", title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["profile.png"]
    with pytest.raises(DataError):
        performance_profile_figure(df.drop(columns="tau"), tmp_path / "bad.png")
