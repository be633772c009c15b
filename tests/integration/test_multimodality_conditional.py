"""Conditional multimodality: the dip test on H_{t+k} after a cross-fitted ridge map of
(zeta_t, u_{t-1}) is not fooled by a mixture over the condition, and does see a hidden state."""

import json

import numpy as np
import pytest

from ddbench.analysis.conditional import cross_fitted_residuals, segment_index
from ddbench.analysis.multimodality import analyse
from ddbench.data.flightlog import FlightLog
from ddbench.errors import UserError

RATE, T_PATH, N_FLIGHTS, SEGMENTS = 30.0, 20.0, 12, 20
KS = (0, 8, 16)


def _flights(hidden: bool, seed: int = 0, edit=None) -> list[FlightLog]:
    """Repeated flights of a circle. The condition differs between flights at the same place (u_prev_x
    offset +-1.5 N, a payload-like mode the controller shows in its command); H = u_prev - a + noise
    (sigma 0.1 N), linear in the condition — plus, with ``hidden``, 1 N on H_x and H_y for every other
    flight, a state absent from the condition."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, T_PATH, 1 / RATE)
    w = 2 * np.pi / T_PATH
    ref = np.stack([np.cos(w * t), np.sin(w * t), 0.8 + 0 * t], axis=1)
    ref_v = np.stack([-w * np.sin(w * t), w * np.cos(w * t), 0 * t], axis=1)
    ref_a = np.stack([-w * w * np.cos(w * t), -w * w * np.sin(w * t), 0 * t], axis=1)
    logs = []
    for i in range(N_FLIGHTS):
        n = len(t)
        p = ref + 0.01 * rng.standard_normal((n, 3))
        v = ref_v + 0.02 * rng.standard_normal((n, 3))
        a = ref_a + 0.05 * rng.standard_normal((n, 3))
        u_prev = np.tile([0.0, 0.0, 9.81], (n, 1)) + 0.05 * rng.standard_normal((n, 3))
        u_prev[:, 0] += 1.5 if (i // 2) % 2 else -1.5            # the condition's mixture
        H = u_prev - a + 0.1 * rng.standard_normal((n, 3))
        if hidden and i % 2:                                       # independent of the condition's mode
            H[:, :2] += 1.0
        if edit is not None:
            edit(H)
        q = np.tile([1.0, 0, 0, 0], (n, 1))
        z = np.zeros((n, 3))
        logs.append(FlightLog.from_arrays(t, meta={"trajectory": "circle"}, p=p, v=v, a=a, q=q, omega=z, u=H,
                                          u_prev=u_prev, H=H, ref_p=ref, ref_v=ref_v, ref_a=ref_a))
    return logs


@pytest.fixture(scope="module")
def results():
    return {h: analyse(_flights(h), segments=SEGMENTS, power=False, conditional=KS) for h in (False, True)}


def test_control_marginal_rejects_conditional_does_not(results):
    cv = results[False].verdict["conditional"]["by_k"]
    for k in KS:
        assert cv[str(k)]["x"]["rejects_marginal"]                 # the mixture over the condition
        for a in "xyz":
            assert not cv[str(k)][a]["rejects_conditional"], (k, a, cv[str(k)][a])
    assert results[False].verdict["conditional"]["rejects_at_k"] == {"x": [], "y": [], "z": []}


def test_hidden_binary_state_is_rejected_at_every_k(results):
    r = results[True].verdict["conditional"]
    for k in KS:
        for a in "xy":
            assert r["by_k"][str(k)][a]["rejects_conditional"]
            assert r["by_k"][str(k)][a]["n_reject_conditional"] >= SEGMENTS // 2
        assert not r["by_k"][str(k)]["z"]["rejects_conditional"]   # z carries no hidden state
    assert r["rejects_at_k"]["x"] == list(KS)


def test_outputs_side_by_side(results):
    res = results[True]
    md = res.to_markdown()
    assert "Marginal vs conditional" in md and "| 16 | x |" in md
    js = json.loads(json.dumps(res.to_json()))
    assert "conditional k=8/Fisher" in js["summary"] and "marginal k=8/Fisher" in js["summary"]
    assert {"p_marginal_k16", "p_conditional_k16"} <= set(res.per_segment.columns)
    assert "conditional k=0" in res.to_latex()


def test_cross_fitting_excludes_the_segment_and_its_guard_band_exactly():
    """Segment s's residuals come from a map that never saw its rows or the rows within ``guard``
    steps of them: changing H there moves its residuals by exactly the change (in s) or not at all
    (the band), while a change elsewhere does move them."""
    s_, guard = 7, 15
    t = np.arange(0, T_PATH, 1 / RATE)
    seg = segment_index(t / T_PATH, SEGMENTS)
    rows = np.flatnonzero(seg == s_)
    band = np.r_[rows[0] - guard:rows[0], rows[-1] + 1:rows[-1] + 1 + guard]
    far = np.flatnonzero(np.abs(seg - s_) > 3)

    def resid(where=None, delta=0.0):
        def edit(H):
            if where is not None:
                H[where] += delta
        logs = _flights(False, seed=1, edit=edit)
        return cross_fitted_residuals(logs, [seg] * len(logs), SEGMENTS, 0, guard=guard)[1]

    base = resid()
    in_s = resid(rows, 0.7)
    np.testing.assert_allclose(in_s[3][rows] - base[3][rows], 0.7, atol=1e-9)
    np.testing.assert_allclose(resid(band, 5.0)[3][rows], base[3][rows], atol=1e-9)
    assert np.abs(resid(far, 5.0)[3][rows] - base[3][rows]).max() > 1e-3
    with pytest.raises(UserError, match="distinct integers"):
        analyse(_flights(False), segments=SEGMENTS, power=False, conditional=(8, 8))
