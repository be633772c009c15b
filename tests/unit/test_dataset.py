"""SequenceDataset: windows, split by flight, train-only normaliser saved with the dataset."""

import numpy as np
from synthetic import synthetic_logs

from ddbench.data.dataset import SequenceDataset


def test_windows_split_by_flight_and_train_only_normaliser(tmp_path):
    logs = synthetic_logs(n_flights=6, steps=120, seed=1)
    ds = SequenceDataset.from_logs(logs, horizon=16, context=5, val_fraction=0.34, seed=3)
    tr, va = set(ds.train.flight.tolist()), set(ds.val.flight.tolist())
    assert tr and va and not (tr & va), "a flight is either train or validation, never both"
    assert len(ds.train) + len(ds.val) == 6 * (120 - 16 + 1)
    # target window t holds H_t … H_{t+15}; cond holds (p, v, a, u_prev) at t
    i = 10
    f, t = int(ds.train.flight[i]), int(ds.train.step[i])
    assert np.allclose(ds.train.target[i], logs[f].vec("H")[t:t + 16], atol=1e-5)
    assert np.allclose(ds.train.cond[i, 9:], logs[f].vec("u_prev")[t], atol=1e-5)
    # the normaliser is fitted on the training flights only
    assert np.allclose(ds.norm.H_mean, ds.train.target.reshape(-1, 3).mean(0), atol=1e-5)
    assert not np.allclose(ds.norm.H_mean, np.concatenate([ds.train.target, ds.val.target]).reshape(-1, 3).mean(0),
                           atol=1e-6)
    # history: the steps before t, masked where they do not exist
    first = np.flatnonzero(ds.train.step == 0)[0]
    assert not ds.train.hist_mask[first].any() and ds.train.hist_mask[first + 5].all()
    ds.save(tmp_path / "ds")
    back = SequenceDataset.load(tmp_path / "ds")
    assert np.array_equal(back.train.cond, ds.train.cond) and np.allclose(back.norm.H_std, ds.norm.H_std)
