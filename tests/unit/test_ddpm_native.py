"""The native DDPM sampler (ddbench/accel/sampler.py, native_unet.py) gives the eager network's
numbers under the same noise."""

from __future__ import annotations

import copy
import os
import pickle
import shutil

import numpy as np
import pytest
import torch

from ddbench.accel import native_unet as R
from ddbench.benchmarks.ddpm import energy_score, paper_core
from ddbench.models.ddpm.core import DiffusionCore

torch.set_num_threads(1)


def _perturbed(core: DiffusionCore, seed: int = 0) -> DiffusionCore:
    """Give every EMA parameter (GroupNorm affine included) non-default values, as after training."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in core.ema.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    core._native_sampler = None
    return core


def _compiler() -> bool:
    return shutil.which(os.environ.get("CC", "cc")) is not None


pytestmark = pytest.mark.skipif(not _compiler(), reason="no C compiler: the native sampler is not built "
                                                       "(test_ddpm_backend.py covers the fallback)")


@pytest.mark.parametrize("sampler,steps", [("ddpm", None), ("ddim", 4), ("dpmpp", 4), ("ddpm", 5), ("dpmpp", 20)])
@pytest.mark.parametrize("B", [1, 10])
def test_native_equals_eager_paper_net(sampler, steps, B):
    core = _perturbed(paper_core(backend="native"))
    c = torch.randn(B, 12, generator=torch.Generator().manual_seed(B))
    noise = core.draw(B, sampler, steps, torch.Generator().manual_seed(1))
    eager = core.sample_tensor(c, noise=noise, sampler=sampler, steps=steps, backend="eager")
    fast = core.sample_tensor(c, noise=noise, sampler=sampler, steps=steps)
    assert fast.shape == (B, 16, 3)
    assert core.backend.runs("sampler") == "native"       # no silent fallback
    assert float((fast - eager).abs().max()) <= 1e-4


def test_default_backend_is_native_where_a_compiler_exists():
    assert paper_core().backend.runs("sampler") == "native", R.native_disabled_reason()


@pytest.mark.parametrize("kw", [{"film": True}, {"prediction": "x0"}, {"eps_skip": False, "clip": None},
                                {"dim": 16, "dim_mults": (1, 2)}, {"dim": 24, "groups": 4}])
def test_native_equals_eager_variants(kw):
    horizon = 64 if kw.get("dim_mults") == (1, 2) else 16
    core = _perturbed(DiffusionCore(12, 3, horizon, **kw))
    assert core.backend.runs("sampler") == "native"
    c = torch.randn(3, 12, generator=torch.Generator().manual_seed(0))
    noise = core.draw(3, "ddpm", None, torch.Generator().manual_seed(1))
    eager = core.sample_tensor(c, noise=noise, backend="eager")
    fast = core.sample_tensor(c, noise=noise)
    # without clipping, plain ε-prediction amplifies rounding by 1/sqrt(ᾱ) ≈ 400 at the last step
    tol = 1e-3 if kw.get("eps_skip") is False else 1e-4
    assert float((fast - eager).abs().max()) <= tol


def test_native_single_forward_equals_the_eager_network():
    """NativeUnet.forward (one network evaluation, the building block of every plan) == eager."""
    core = _perturbed(paper_core(16))
    fs = core.native_sampler()
    c, x = torch.randn(3, 12), torch.randn(3, 16, 3)
    for k in (0, 7, 19):
        kk = torch.full((3,), k, dtype=torch.long)
        with torch.no_grad():
            eager = core.ema(x, kk, c)
        native = fs.native.forward(x, fs.native.terms(fs._embeddings(c))[k])
        assert float((native - eager).abs().max()) <= 1e-4


def test_native_embedding_terms_equal_the_torch_layers():
    """dd_embed_terms (condition MLP, + e_t[k], every block's projection, one C call) == the torch layers."""
    core = _perturbed(paper_core(16))
    fs = core.native_sampler()
    c = torch.randn(5, 12) * 2
    with torch.no_grad():
        e = core.ema.embedding(torch.arange(20).repeat_interleave(5), c.repeat(20, 1)).view(20, 5, -1)
        want = torch.stack([torch.cat([blk.emb(e[k]) for blk in core.ema.res_blocks()], 1) for k in range(20)])
    got = torch.from_numpy(fs.native.embed_terms(c.numpy(), fs._emb))
    assert got.shape == want.shape
    assert float((got - want).abs().max()) <= 1e-5 * max(1.0, float(want.abs().max()))


def test_native_large_lockstep_batch_equals_eager():
    """B·T beyond one row chunk of the C matrix kernel (480 rows), horizon 64 as in the horizon study."""
    core = _perturbed(DiffusionCore(12, 3, 64, dim=16, dim_mults=(1, 2), backend="native"))
    c = torch.randn(40, 12, generator=torch.Generator().manual_seed(3))
    noise = core.draw(40, "ddpm", 4, torch.Generator().manual_seed(4))
    eager = core.sample_tensor(c, noise=noise, sampler="ddpm", steps=4, backend="eager")
    fast = core.sample_tensor(c, noise=noise, sampler="ddpm", steps=4)
    assert float((fast - eager).abs().max()) <= 1e-4


def test_sample_array_draws_the_noise_and_samples_of_sample_tensor(monkeypatch):
    """The numpy query path (DiffusionCore.sample_array: noise drawn into a buffer kept between calls
    up to KEEP_NOISE_BYTES, the C sampler on numpy arrays) gives the samples of sample_tensor bit for
    bit, call after call from one generator, also when the batch size changes between calls and
    when a batch's noise is too large to keep."""
    from ddbench.accel import sampler as NS

    core = _perturbed(paper_core(backend="native"))
    monkeypatch.setattr(NS, "KEEP_NOISE_BYTES", 4 * 21 * 2 * 16 * 3)       # B <= 2 kept, B = 3 not
    ga, gt = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
    for B in (1, 1, 3, 1, 2):
        c = torch.randn(B, 12, generator=torch.Generator().manual_seed(B))
        got = core.sample_array(c.numpy().astype(np.float64), generator=ga)
        want = core.sample_tensor(c, generator=gt)
        assert got.dtype == np.float32 and np.array_equal(got, want.numpy())
        assert (core.native_sampler()._noise is None) == (B > 2)


def test_native_sampler_runs_a_large_batch_in_cache_sized_chunks():
    """A batch beyond rows_per_call is sampled in chunks whose arena stays within ARENA_BUDGET_BYTES;
    its rows equal those of one whole-batch call under the same noise (rows are independent)."""
    core = _perturbed(paper_core(backend="native"))
    fs = core.native_sampler()
    native = fs.native
    rows = native.rows_per_call(16)
    assert 1 < rows and native.program(rows, 16)[1].numel() * 4 <= R.ARENA_BUDGET_BYTES
    B = 2 * rows + 3
    c = torch.randn(B, 12, generator=torch.Generator().manual_seed(5))
    noise = core.draw(B, "ddpm", None, torch.Generator().manual_seed(6))
    args = (noise.numpy(), fs._plan("ddpm", None), core.pred.mode, core.pred.clip)
    chunked = native.sample(*args, c=c.numpy(), emb=fs._emb)
    whole = native.sample(*args, c=c.numpy(), emb=fs._emb, rows_per_call=B)
    given = native.sample(*args, terms_all=native.embed_terms(c.numpy(), fs._emb), rows_per_call=rows - 1)
    assert np.abs(chunked - whole).max() <= 1e-6
    assert np.array_equal(given, chunked)            # the terms per chunk or given whole: the same numbers
    assert np.array_equal(core.sample_tensor(c, noise=noise).numpy(), chunked)     # the default path chunks


@pytest.mark.parametrize("B", [1, 4, 10])
def test_native_short_convolutions_as_dense_toeplitz_products(B):
    """From TOEPLITZ_MIN_BATCH on, the T = 2 level's convolutions run as one (T·C) -> (T·N) product
    per sample (NativeUnet._conv_toeplitz); below it as tap-restricted im2col. Both equal eager."""
    core = _perturbed(paper_core(backend="native"))
    c = torch.randn(B, 12, generator=torch.Generator().manual_seed(B))
    noise = core.draw(B, "ddpm", None, torch.Generator().manual_seed(2))
    eager = core.sample_tensor(c, noise=noise, backend="eager")
    fast = core.sample_tensor(c, noise=noise)
    assert float((fast - eager).abs().max()) <= 1e-4
    prog = core.native_sampler().native.program(B, 16)[0].view(-1, 16)
    conv = prog[prog[:, 0] == R.OP_CONV]
    dense = conv[(conv[:, 6] == 1) & (conv[:, 10] == 1) & (conv[:, 7] == 2 * 128)]     # T_in 1, k 1, C_in 2·128
    assert (len(dense) > 0) == (B >= R.TOEPLITZ_MIN_BATCH)


def test_native_library_is_built_once_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "_LIB", copy.copy(R._LIB))   # a fresh attempt, undone after the test
    R._LIB.reset()
    monkeypatch.setenv("DDBENCH_NATIVE_CACHE", str(tmp_path))
    assert R.load_library() is not None
    built = sorted(p.name for p in tmp_path.iterdir())
    assert len(built) == 1 and built[0].endswith(".so")          # no temporary file left behind
    R._LIB.reset()
    mtime = (tmp_path / built[0]).stat().st_mtime_ns
    assert R.load_library() is not None
    assert (tmp_path / built[0]).stat().st_mtime_ns == mtime    # reused, not rebuilt


def test_native_sampler_follows_weight_updates_and_pickles():
    core = DiffusionCore(12, 3, 8, dim=16, dim_mults=(1, 2), backend="native")
    c = torch.randn(2, 12)
    noise = core.draw(2, "ddim", 3, torch.Generator().manual_seed(0))
    before = core.sample_tensor(c, noise=noise, sampler="ddim", steps=3)
    rng = np.random.default_rng(0)
    core.fit(rng.normal(size=(64, 12)), rng.normal(size=(64, 8, 3)), steps=3, batch=16, lr=1e-2)
    after = core.sample_tensor(c, noise=noise, sampler="ddim", steps=3)
    eager = core.sample_tensor(c, noise=noise, sampler="ddim", steps=3, backend="eager")
    assert float((after - before).abs().max()) > 1e-4       # the cached native program was rebuilt
    assert float((after - eager).abs().max()) <= 1e-4
    clone = pickle.loads(pickle.dumps(core))
    np.testing.assert_allclose(clone.sample_tensor(c, noise=noise, sampler="ddim", steps=3).numpy(),
                               after.numpy(), atol=1e-5)


def test_energy_score_prefers_the_true_distribution():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(400, 3))
    good = rng.normal(size=(400, 16, 3))
    biased = good + 1.0
    assert energy_score(good, y) < energy_score(biased, y)
    # for a point mass the energy score reduces to the mean Euclidean error
    point = np.repeat(np.zeros((400, 1, 3)), 2, axis=1)
    assert energy_score(point, y) == pytest.approx(np.linalg.norm(y, axis=1).mean())
