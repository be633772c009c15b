"""`ddbench train` / `eval prediction` end to end, and their one-line errors (exit 2)."""

import json

import numpy as np
from clirun import run_in_process
from synthetic import synthetic_logs


def cli(*args):
    return run_in_process(*args)


def one_line_exit2(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    msg = r.stderr.strip()
    assert len(msg.splitlines()) == 1 and "Traceback" not in msg, msg
    for n in needles:
        assert n in msg, msg


def test_train_then_eval_prediction_and_bad_inputs(tmp_path):
    data, test = tmp_path / "data", tmp_path / "test"
    logs = synthetic_logs(n_flights=5, steps=150, seed=0)
    for i, log in enumerate(logs[:4]):
        log.save(data / f"f{i}.parquet")
    logs[4].save(test / "held-out.parquet")
    ck = tmp_path / "ck"
    r = cli("train", "--model", "sn-dnn", "--data", str(data), "--preset", "tiny", "--set", "steps=150",
            "--out", str(ck), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["steps"] == 150 and (ck / "model.json").is_file() and (ck / "training-curve.png").is_file()
    prov = json.loads((ck / "model.json").read_text())["provenance"]
    assert {"config", "seed", "versions", "git_revision", "native"} <= set(prov)
    assert prov["backend"] is None and res["backend"] is None    # an SN-DNN has no native backend

    r = cli("eval", "prediction", "--models", str(ck), "--data", str(test), "--json")
    assert r.returncode == 0, r.stderr
    scores = next(iter(json.loads(r.stdout)["models"].values()))
    assert scores["pred_rmse_n"] < scores["trainmean_rmse_n"] < scores["zero_rmse_n"]

    # a truncated checkpoint
    w = next(p for p in ck.iterdir() if p.suffix in (".pt", ".pkl", ".joblib"))
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 3])
    one_line_exit2(cli("eval", "prediction", "--models", str(ck), "--data", str(test)), str(ck))
    # NaN rows in the training data
    bad = logs[0]
    bad.df.loc[5:9, "H_x"] = np.nan
    bad.save(tmp_path / "nan" / "f.parquet")
    one_line_exit2(cli("train", "--model", "gp", "--data", str(tmp_path / "nan"), "--out", str(tmp_path / "x")), "NaN")
    # not a flight-log folder; unknown model
    one_line_exit2(cli("train", "--model", "gp", "--data", str(tmp_path / "nowhere")), "nowhere")
    one_line_exit2(cli("train", "--model", "oracle-9000", "--data", str(data)), "oracle-9000", "ddpm")
    one_line_exit2(cli("train", "--model", "gp", "--data", str(data), "--backend", "native"), "--backend native",
                   "no native backend")
    one_line_exit2(cli("train", "--model", "ddpm", "--data", str(data), "--backend", "fast"), "--backend", "auto")
