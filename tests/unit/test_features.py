"""The ``features`` option: any of p, v, a, u_prev, q, omega, motor plus a history of k steps, read by
every model as a width (not 12), recorded in the checkpoint; the default stays the paper's condition."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import synthetic_logs

from ddbench.data.dataset import SequenceDataset
from ddbench.data.features import FeatureSpec, feature_matrix
from ddbench.errors import DataError, UserError
from ddbench.models.checkpoint import load_checkpoint
from ddbench.train import build_model


def test_feature_matrix_order_width_and_history():
    (log,) = synthetic_logs(n_flights=1, steps=30, seed=1)
    default = feature_matrix(log)
    np.testing.assert_array_equal(default, np.concatenate([log.vec(k) for k in ("p", "v", "a", "u_prev")], 1))
    spec = FeatureSpec(("v", "q"), history=2)
    X = feature_matrix(log, spec)
    assert X.shape == (30, 3 * 7)
    f = np.concatenate([log.vec("v"), log.q], 1)
    np.testing.assert_array_equal(X[:, :7], f)                  # f_t
    np.testing.assert_array_equal(X[5:, 7:14], f[4:-1])         # f_{t-1}
    np.testing.assert_array_equal(X[5:, 14:], f[3:-2])          # f_{t-2}
    assert not X[0, 7:].any() and not X[1, 14:].any()           # before the first row: zeros
    with pytest.raises(DataError, match="motor_0"):
        feature_matrix(log, FeatureSpec(("v", "motor")))
    with pytest.raises(UserError, match="'thrust'"):
        FeatureSpec(("v", "thrust"))
    assert FeatureSpec().u_prev_slice() == slice(9, 12) and FeatureSpec(("q", "u_prev")).u_prev_slice() == slice(4, 7)


V_Q_U_H1 = (("v", "q", "u_prev"), 1, 20, r"\(B, 20\) \(v, q, u_prev, history 1\)")   # 2 × 10 numbers
V_Q = (("v", "q"), 0, 7, r"\(B, 7\) \(v, q\)")     # the GP's ARD fit is slow in many dimensions


@pytest.mark.parametrize("name,cfg,feat", [("sn-dnn", {"steps": 30}, V_Q_U_H1), ("gp", {"auto_points": [25]}, V_Q),
                                           ("gpt", {"steps": 3, "width": 16, "layers": 1}, V_Q_U_H1),
                                           ("ddpm", {"steps": 3}, V_Q_U_H1)])
def test_every_model_trains_saves_and_reloads_on_other_features(tmp_path, name, cfg, feat):
    names, hist, width, refusal = feat
    spec = FeatureSpec(names, history=hist)
    ds = SequenceDataset.from_logs(synthetic_logs(n_flights=5, steps=60, seed=6), horizon=8, context=4,
                                   features=spec)
    assert ds.train.cond.shape[1] == width and ds.train.hist_cond.shape[2] == width
    m = build_model(name, "tiny", 8, seed=0, **cfg)
    m.fit(ds)
    assert m.cond_dim == width and m.features == spec.to_dict()
    m.save(tmp_path / name)
    meta = json.loads((tmp_path / name / "model.json").read_text())
    assert meta["features"] == {"names": list(names), "history": hist} and meta["cond_dim"] == width
    back = load_checkpoint(tmp_path / name)
    ctx = ds.val.context(slice(0, 10))
    m.seed(3)
    back.seed(3)
    np.testing.assert_allclose(back.predict(ctx), m.predict(ctx), rtol=1e-5, atol=1e-5)
    # a default 12-number condition is refused with the model's own features named
    with pytest.raises(UserError, match=refusal):
        back.predict(SequenceDataset.from_logs(synthetic_logs(5, 30, seed=6), horizon=8, context=4).val.context())


@pytest.mark.parametrize("opts,word", [(["--features", "v,thrust"], "'thrust'"), (["--history", "999"], "history"),
                                       (["--val-split", "by-moon"], "by-moon"), (["--val-fraction", "1.5"], "val_fraction"),
                                       (["--device", "tpu"], "tpu")])
def test_bad_train_options_are_one_line_exit_2(tmp_path, capsys, opts, word):
    from ddbench.cli import main

    d = tmp_path / "logs"
    for i, log in enumerate(synthetic_logs(n_flights=2, steps=40, seed=7)):
        log.save(d / f"f{i}.parquet")
    with pytest.raises(SystemExit) as ex:
        main(["train", "--model", "sn-dnn", "--data", str(d), "--out", str(tmp_path / "m"), *opts])
    err = capsys.readouterr().err
    assert ex.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert word in err and not (tmp_path / "m" / "model.json").exists()
