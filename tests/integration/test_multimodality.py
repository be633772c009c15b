"""Multimodality analysis: dip test, combination, trend caveat, power, verdicts, bad input, figures."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import combine_pvalues

from ddbench.analysis import figures
from ddbench.analysis.multimodality import analyse, combine, detrend_poly, write_multimodality_outputs
from ddbench.analysis.power import dip_power, min_detectable_separation
from ddbench.data.flightlog import FlightLog
from ddbench.errors import UserError
from ddbench.metrics.modality import dip_pvalue

RATE = 30.0
T_PATH = 20.0


def _ref(t: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """A circle flown at constant speed at 0.8 m altitude (arc-length phase = t / T_PATH)."""
    w = 2 * np.pi / T_PATH
    return np.stack([scale * np.cos(w * t), scale * np.sin(w * t), 0.8 + 0 * t], axis=1)


def _flight(H: np.ndarray, t: np.ndarray, traj: str = "double_infinity", scale: float = 1.0,
            extra: dict | None = None) -> FlightLog:
    n = len(t)
    z = np.zeros((n, 3))
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    ref = _ref(t, scale)
    return FlightLog.from_arrays(t, meta={"trajectory": traj}, p=ref, v=z, a=z, q=q, omega=z, u=H, u_prev=H,
                                 H=H, ref_p=ref, ref_v=z, ref_a=z, **(extra or {}))


def _flights(kind: str, n_flights: int = 8, seed: int = 0) -> list[FlightLog]:
    rng = np.random.default_rng(seed)
    t = np.arange(0, T_PATH, 1 / RATE)
    s = t / T_PATH
    logs = []
    for i in range(n_flights):
        H = rng.standard_normal((len(t), 3))
        H[:, 2] += 9.81  # hover thrust, irrelevant to modality
        H[:, 0] += 1.5 * np.sin(2 * np.pi * s)  # a slow trend along the whole path (unimodal anyway)
        if kind == "regimes":  # two discrete regimes from flight to flight, 5 sigma apart on x and y
            off = 2.5 if i % 2 else -2.5
            H[:, 0] += off
            H[:, 1] += off
        elif kind == "trend":  # steep swing +A -> -A inside every one of 20 segments
            local = (s * 20) % 1.0
            H[:, 0] += 8.0 * np.cos(np.pi * local)
        logs.append(_flight(H, t))
    return logs


# ---- dip test and combination ------------------------------------------------------------------
def test_dip_test_bimodal_rejects_and_gaussian_does_not():
    rng = np.random.default_rng(1)
    bimodal = np.r_[rng.normal(-3, 1, 200), rng.normal(3, 1, 200)]
    assert dip_pvalue(bimodal)[1] < 0.01
    assert dip_pvalue(rng.normal(0, 1, 400))[1] > 0.1


def test_combined_pvalues_equal_scipy():
    p = np.array([0.01, 0.2, 0.5, 0.03, 0.9, 0.07])
    got = combine(p)
    for m in ("fisher", "stouffer", "tippett"):
        assert got[m] == pytest.approx(combine_pvalues(p, method=m).pvalue, rel=1e-12)
    # exact 0/1 from the tabulated dip p-values must not give NaN
    assert all(np.isfinite(v) for v in combine([0.0, 1.0, 0.5]).values())


def test_detrend_removes_polynomial_trend_not_offsets():
    x = np.linspace(0, 1, 200)
    assert np.allclose(detrend_poly(x, 3 * x**3 - x + 2), 0, atol=1e-9)
    off = np.where(np.arange(200) % 2, 1.0, -1.0)  # alternating offsets at the same phase survive
    assert np.allclose(np.abs(detrend_poly(x, off + x)), 1.0, atol=0.05)


def test_power_grows_with_n_and_matches_definition():
    s100 = min_detectable_separation(100)
    s800 = min_detectable_separation(800)
    assert 2.0 < s800 < s100 < 8.0  # larger n sees closer modes; never below the bimodality threshold 2
    assert dip_power(100, s100) >= 0.8 > dip_power(100, s100 - 0.3)
    assert dip_power(100, 0.0) <= 0.05  # the test is (conservatively) level alpha under a single Gaussian


# ---- whole analysis ----------------------------------------------------------------------------
def test_two_regimes_are_reported_multimodal():
    res = analyse(_flights("regimes"), segments=20, seed=0)
    assert res.verdict["axes"]["x"]["supported"] and res.verdict["axes"]["y"]["supported"]
    assert not res.verdict["axes"]["z"]["supported"]
    assert res.summary.loc[("detrended", "Fisher"), "x"] < 1e-6
    x = res.per_segment[res.per_segment.axis == "x"]
    assert (x.bic_k == 2).mean() > 0.8
    assert set(res.summary.index.get_level_values(0)) == {"raw", "detrended"}  # no aero truth here
    assert "SUPPORTED" in res.verdict["axes"]["x"]["sentence"]
    assert "| Fisher |" in res.to_markdown() and "Stouffer" in res.to_latex()


def test_unimodal_flights_are_not_reported_multimodal():
    res = analyse(_flights("unimodal"), segments=20, seed=0)
    assert res.verdict["supported_axes"] == []
    assert res.summary.loc[("detrended", "Stouffer")].min() > 0.05
    assert "not supported" in res.verdict["overall"]


def test_trend_inside_segments_is_a_caveat_not_multimodality():
    res = analyse(_flights("trend"), segments=20, seed=0)
    x = res.per_segment[res.per_segment.axis == "x"]
    assert (x.p_raw < 0.05).mean() > 0.8  # the naive test is fooled
    assert x.trend_caveat.mean() > 0.8  # ... and flagged
    assert res.summary.loc[("raw", "Fisher"), "x"] < 1e-6
    assert res.summary.loc[("detrended", "Stouffer"), "x"] > 0.05
    assert not res.verdict["axes"]["x"]["supported"]
    assert "before detrending" in res.verdict["axes"]["x"]["sentence"]


def test_aero_truth_is_tested_when_present(tmp_path):
    rng = np.random.default_rng(3)
    t = np.arange(0, T_PATH, 1 / RATE)
    logs = []
    for i in range(6):
        aero = rng.normal(0, 0.2, (len(t), 3))
        aero[:, 0] += 1.0 if i % 2 else -1.0  # bimodal aerodynamic force; H also has big sensor noise
        H = aero + rng.normal(0, 3.0, (len(t), 3))
        logs.append(_flight(H, t, extra={"f_aero": aero}))
    res = analyse(logs, segments=10, power=False)
    assert res.summary.loc[("aero", "Fisher"), "x"] < 1e-6
    assert res.summary.loc[("aero", "Stouffer"), "z"] > 0.05
    paths = write_multimodality_outputs(res, tmp_path / "out")
    assert paths["png"].read_bytes()[:4] == b"\x89PNG" and "tabular" in paths["tex"].read_text()
    res.to_csv(tmp_path / "mm.csv")
    assert (tmp_path / "mm.csv").read_text().startswith("segment,axis,n")
    assert (tmp_path / "mm_summary.csv").exists()
    js = res.to_json()
    assert js["meta"]["aero_source"] == "f_aero" and len(js["per_segment"]) == 30


# ---- bad input ---------------------------------------------------------------------------------
def test_mixed_paths_rejected_by_name_and_by_reference():
    logs = _flights("unimodal", 3)
    other = _flights("unimodal", 1, seed=5)[0]
    other.meta["trajectory"] = "complex_a"
    with pytest.raises(UserError, match="mix paths") as e:
        analyse(logs + [other], segments=5)
    assert "\n" not in str(e.value)
    t = np.arange(0, T_PATH, 1 / RATE)
    bigger = _flight(np.zeros((len(t), 3)) + np.random.default_rng(0).normal(size=(len(t), 3)), t, scale=2.0)
    with pytest.raises(UserError, match="reference path differs"):
        analyse(logs + [bigger], segments=5)


def test_too_few_flights_or_samples_says_what_is_needed():
    logs = _flights("unimodal", 2)
    with pytest.raises(UserError, match=r"need >= 2 repeated flights.*got 1"):
        analyse(logs[:1], segments=5)
    with pytest.raises(UserError, match=r"need >= 20 samples per segment; have \d+ .*fewer --segments or more flights"):
        analyse(logs, segments=100)


# ---- figures -----------------------------------------------------------------------------------
def test_figures_write_pngs(tmp_path):
    logs = _flights("regimes", 4)
    p = figures.density_figure(logs, segment=3, segments=20, path=tmp_path / "dens.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(60, 3))
    q = figures.tsne_figure(obs, {"ddpm": rng.normal(size=(60, 3)), "gp": rng.normal(size=(60, 3)) * 0.1},
                            tmp_path / "tsne.png")
    assert q.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(UserError, match="samples"):
        figures.tsne_figure(obs, {"gp": np.zeros((5, 2))}, tmp_path / "bad.png")
