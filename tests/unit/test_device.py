"""--device cpu | cuda | auto for the torch models: resolved, applied, recorded; cuda without a GPU
is a one-line error, exit 2. (The CUDA paths themselves need a GPU: not exercised here.)"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from synthetic import synthetic_logs, synthetic_logs_dir
from typer.testing import CliRunner

from ddbench import registry
from ddbench.cli import app, main
from ddbench.device import resolve_device
from ddbench.errors import UserError
from ddbench.models.checkpoint import load_checkpoint

NO_GPU = not torch.cuda.is_available()


@pytest.fixture(scope="module")
def logs_dir(tmp_path_factory):
    return synthetic_logs_dir(tmp_path_factory.mktemp("dev"), n_flights=5, steps=60, seed=5)


def test_resolution_rules():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device(None, ("cpu",)) == "cpu"            # a CPU-only model stays on the CPU
    assert resolve_device("auto") == ("cpu" if NO_GPU else "cuda")
    with pytest.raises(UserError, match="expected one of auto, cpu, cuda"):
        resolve_device("tpu")
    with pytest.raises(UserError, match="runs on cpu only"):
        resolve_device("cuda", ("cpu",))
    assert set(registry.models.get("ddpm").devices) == {"cpu", "cuda"}
    assert registry.models.get("gp").devices == ("cpu",)


@pytest.mark.skipif(not NO_GPU, reason="needs a machine without a CUDA GPU")
def test_cuda_without_gpu_is_one_line_exit_2(capsys, logs_dir, tmp_path):
    for args in (["train", "--model", "sn-dnn", "--data", str(logs_dir), "--out", str(tmp_path / "m"), "--device", "cuda"],
                 ["toy", "--device", "cuda", "--out", str(tmp_path / "toy")]):
        with pytest.raises(SystemExit) as ex:
            main(args)
        err = capsys.readouterr().err
        assert ex.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert "--device cuda" in err and "GPU" in err
    assert not (tmp_path / "m" / "model.json").exists()


@pytest.mark.parametrize("model,sets", [("sn-dnn", ["steps=30"]), ("gpt", ["steps=4", "width=16", "layers=1"]),
                                        ("ddpm", ["steps=4"])])
def test_cpu_and_auto_train_record_the_device(logs_dir, tmp_path, model, sets):
    runner = CliRunner()
    ck = {}
    for dev in ("cpu", "auto"):
        args = ["train", "--model", model, "--data", str(logs_dir), "--out", str(tmp_path / dev), "--horizon", "8",
                "--device", dev, "--json"]
        for s in sets:
            args += ["--set", s]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        assert json.loads(res.stdout)["device"] == "cpu"
        meta = json.loads((tmp_path / dev / "model.json").read_text())
        assert meta["device"] == "cpu" and meta["provenance"]["device"] == "cpu"
        ck[dev] = load_checkpoint(tmp_path / dev)
        assert ck[dev].device == "cpu"
    # auto picked the CPU here: the same model, bit for bit
    from ddbench.data.dataset import SequenceDataset

    ds = SequenceDataset.from_logs(synthetic_logs(n_flights=5, steps=60, seed=5), horizon=8, context=20)
    ctx = ds.val.context(slice(0, 16))
    for m in ck.values():
        m.seed(0)
    np.testing.assert_array_equal(ck["cpu"].predict(ctx), ck["auto"].predict(ctx))
