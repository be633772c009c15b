"""Hidden regime-switching wind: the chain's dwell times and jump probabilities match its rates,
it is exact in continuous time (independent of the sampling step), turbulence rides on top."""

import numpy as np
import pytest

from ddbench import registry
from ddbench.errors import ConfigError
from ddbench.sim.regimes import rate_matrix
from ddbench.sim.wind import PRESETS, dryden_parameters, make_wind


def _regimes(w, B, n, dt, seed0=0):
    w.reset([np.random.default_rng(seed0 + b) for b in range(B)], dt)
    pos = np.zeros((B, 3))
    ks, ws = [], []
    for i in range(n):
        ws.append(w.velocity(i * dt, pos).copy())
        ks.append(w.regime(i * dt).copy())
    return np.array(ks), np.array(ws)          # (n, B), (n, B, 3)


def _runs(seq):
    """(state, length) of the complete runs of one sequence (first and last runs are censored)."""
    change = np.flatnonzero(np.diff(seq)) + 1
    edges = np.r_[0, change, len(seq)]
    return [(int(seq[a]), int(b - a)) for a, b in zip(edges[1:-2], edges[2:-1])]


def test_dwell_times_and_jumps_match_the_rates():
    """Mean dwell 1/q_i within 10 % and jump probabilities q_ij/q_i within 0.05, over ~12 800 s."""
    assert "hmm-regimes" in registry.winds.names()
    w = make_wind("hmm-regimes")
    Q = rate_matrix(PRESETS["hmm-regimes"]["rates"])
    dt = 0.05
    ks, _ = _regimes(w, 16, 16000, dt)     # 800 s per trial: the censored end runs bias little
    dwell = {i: [] for i in range(3)}
    jumps = np.zeros((3, 3))
    for b in range(ks.shape[1]):
        seq = ks[:, b]
        for s, n in _runs(seq):
            dwell[s].append(n * dt)
        ch = np.flatnonzero(np.diff(seq))
        np.add.at(jumps, (seq[ch], seq[ch + 1]), 1)
    for i in range(3):
        assert len(dwell[i]) > 400
        assert np.mean(dwell[i]) == pytest.approx(1.0 / -Q[i, i], rel=0.10)
    P = jumps / jumps.sum(axis=1, keepdims=True)
    expect = (Q - np.diag(np.diag(Q))) / -np.diag(Q)[:, None]
    np.testing.assert_allclose(P, expect, atol=0.05)


def test_chain_is_exact_in_continuous_time():
    """The regime at time t does not depend on the step it is sampled at (no per-step discretisation)."""
    fine, _ = _regimes(make_wind("hmm-regimes"), 6, 2000, 0.01, seed0=3)
    coarse, _ = _regimes(make_wind("hmm-regimes"), 6, 400, 0.05, seed0=3)
    assert (np.diff(fine, axis=0) != 0).sum() > 10             # it does switch in these 20 s
    np.testing.assert_array_equal(fine[::5], coarse)


def test_velocity_is_regime_mean_plus_dryden():
    w = make_wind("hmm-regimes")
    ks, ws = _regimes(w, 32, 1500, 0.02)
    turb = ws - w.means[ks]
    par = dryden_parameters(7.7, 2.0)
    np.testing.assert_allclose(turb.reshape(-1, 3).std(axis=0), [par["sigma_u"], par["sigma_v"], par["sigma_w"]],
                               rtol=0.15)
    assert not w.uses_position                   # the simulator may run its periods in C


def test_bad_rates_are_config_errors():
    with pytest.raises(ConfigError, match="square"):
        make_wind({"type": "hmm", "means": [[0, 0, 0], [1, 0, 0]], "rates": [[0, 1]]})
    with pytest.raises(ConfigError, match=">= 0"):
        make_wind({"type": "hmm", "means": [[0, 0, 0], [1, 0, 0]], "rates": [[0, -1], [1, 0]]})
    with pytest.raises(ConfigError, match="diagonal"):
        make_wind({"type": "hmm", "means": [[0, 0, 0], [1, 0, 0]], "rates": [[0.3, 1], [1, 0]]})
    with pytest.raises(ConfigError, match="2 x 2 but there are 3"):
        make_wind({"type": "hmm", "means": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "rates": [[0, 1], [1, 0]]})
