"""Wind models: presets, composition, Dryden intensity and spectrum, fan jet, errors."""

import numpy as np
import pytest
import scipy.signal

from ddbench import registry
from ddbench.errors import ConfigError, UserError
from ddbench.sim.wind import DrydenWind, dryden_parameters, make_wind


def run(w, B, n, dt, seed0=0, pos=None):
    w.reset([np.random.default_rng(seed0 + b) for b in range(B)], dt)
    pos = np.zeros((B, 3)) if pos is None else pos
    return np.stack([w.velocity(k * dt, pos) for k in range(n)])  # (n, B, 3)


@pytest.mark.parametrize("dt", [0.002, 0.01])
def test_dryden_sigma_matches_spec_at_any_dt(dt):
    sigma = (1.0, 0.8, 0.5)
    w = DrydenWind(sigma, length=(2.0, 1.0, 0.5), mean=(1.0, 0.0, 0.0))
    x = run(w, 200, 3000, dt) - np.array([1.0, 0, 0])
    np.testing.assert_allclose(x.reshape(-1, 3).std(axis=0), sigma, rtol=0.05)


def test_dryden_longitudinal_psd_corner():
    L, V, dt = 3.0, 3.0, 0.01          # corner f_c = V / (2 pi L) = 0.159 Hz
    w = DrydenWind((1.0, 1.0, 1.0), (L, L / 2, 1.0), mean=(V, 0.0, 0.0))
    x = run(w, 40, 6000, dt)[:, :, 0] - V
    f, P = scipy.signal.welch(x.T, fs=1 / dt, nperseg=2048, axis=-1)
    P = P.mean(axis=0)
    sel = (f > 0) & (f < 5)
    model = lambda f, a, fc: np.log(a / (1 + (f / fc) ** 2))
    (_a, fc), _ = scipy.optimize.curve_fit(model, f[sel], np.log(P[sel]), p0=(P[1], 0.1))
    assert fc == pytest.approx(V / (2 * np.pi * L), rel=0.10)


def test_dryden_parameters_low_altitude():
    par = dryden_parameters(w20=10.0, altitude=2.0)
    assert par["sigma_w"] == pytest.approx(1.0)
    assert par["L_w"] == pytest.approx(1.0)
    assert par["sigma_u"] > par["sigma_w"] and par["L_u"] == pytest.approx(2 * par["L_v"])


def test_trials_have_their_own_streams():
    w = make_wind("dryden-light")
    x = run(w, 2, 200, 0.002, seed0=5)
    w2 = make_wind("dryden-light")
    y = run(w2, 1, 200, 0.002, seed0=5)
    np.testing.assert_allclose(x[:, 0], y[:, 0], rtol=1e-12)   # independent of the batch
    assert not np.allclose(x[:, 0], x[:, 1])


def test_deterministic_models_and_sum():
    w = make_wind({"type": "sum", "parts": ["constant-5",
                                            {"type": "gust", "amplitude": [0, 2, 0], "start": 1.0, "duration": 2.0},
                                            {"type": "step", "times": [0.5], "values": [[0, 0, 1.0]]}]})
    w.reset([np.random.default_rng(0)], 0.01)
    p = np.zeros((1, 3))
    np.testing.assert_allclose(w.velocity(0.0, p), [[5, 0, 0]])
    np.testing.assert_allclose(w.velocity(2.0, p), [[5, 2, 1]])   # gust peak at mid-duration
    np.testing.assert_allclose(w.velocity(3.5, p), [[5, 0, 1]])
    s = make_wind({"type": "sinusoid", "amplitude": [1, 0, 0], "frequency": [0.5, 0, 0]})
    np.testing.assert_allclose(s.velocity(0.5, p)[0, 0], 1.0)


def test_fan_jet_is_localised():
    w = make_wind({"type": "fan", "origin": [0, 0, 0], "direction": [1, 0, 0], "speed": 5.0, "radius": 0.3})
    pos = np.array([[1.0, 0, 0], [1.0, 2.0, 0], [-1.0, 0, 0]])
    u = w.velocity(0.0, pos)
    assert 3.0 < u[0, 0] < 5.0 and u[1, 0] < 0.01 and u[2, 0] == 0.0
    assert np.allclose(u[:, 1:], 0)


def test_markov_regimes_switch():
    w = make_wind({"type": "markov", "mean_dwell": 0.5,
                   "regimes": [{"type": "constant", "velocity": [0, 0, 0]}, {"type": "constant", "velocity": [3, 0, 0]}]})
    x = run(w, 4, 2000, 0.005)[:, :, 0]
    assert set(np.unique(x)) == {0.0, 3.0}
    assert (np.diff(x, axis=0) != 0).sum() > 20


def test_names_and_errors():
    names = registry.winds.names()
    for n in ("none", "constant-5", "breeze", "gusty", "dryden-light", "dryden-moderate", "fan"):
        assert n in names
        make_wind(n)
    with pytest.raises(UserError, match="known winds"):
        make_wind("hurricane")
    with pytest.raises(ConfigError, match="velocity"):
        make_wind({"type": "constant", "velocity": [1, 2]})
    with pytest.raises(ConfigError, match="unknown wind type"):
        make_wind({"type": "tornado"})


def test_tf2ss_equals_scipy_to_the_bit():
    """The Dryden filters' state-space form (sim.wind.tf2ss, written out to keep scipy.signal off every
    import) is scipy.signal.tf2ss's, bit for bit, over random shaping filters of both orders."""
    from ddbench.sim.wind import tf2ss

    rng = np.random.default_rng(0)
    for _ in range(200):
        T, k = rng.uniform(0.01, 50.0), rng.uniform(0.01, 5.0)
        for num, den in ((np.array([k]), np.array([T, 1.0])),
                         (k * np.array([np.sqrt(3) * T, 1.0]), np.array([T * T, 2 * T, 1.0]))):
            want = scipy.signal.tf2ss(num, den)[:3]
            for got, ref in zip(tf2ss(num, den), want):
                assert got.shape == ref.shape and np.array_equal(got, ref), (num, den)
