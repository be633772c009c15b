"""Every instruction-set build of the native kernels this CPU can execute (native, x86-64-v3 for
AVX2 + FMA, x86-64-v2 for the generic 128-bit path; x86-64-v4 where the CPU has AVX-512) equals the
eager network: the sampler's output under the same noise and the training path's gradients, to
1e-4. Each build is compiled on its own (``nativebuild``), so each carries its own vector width and
register blocking (vecmath.h), and each must give the same numbers."""

from __future__ import annotations

import os
import platform
import shutil

import pytest
import torch

from ddbench.accel import tape, train_kernels
from ddbench.accel.build import ISAS, check_isa, executable_isas
from ddbench.accel.native_unet import panel_widths
from ddbench.benchmarks.ddpm import paper_core
from ddbench.errors import UserError
from ddbench.models.ddpm.unet import TemporalUnet

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None,
                                reason="no C compiler: no native builds to compare")

BUILDS = executable_isas()
#: the vector path (vecmath.h) and floats per register each explicit x86-64 level must select; on
#: AArch64 the native build is NEON
EXPECTED = {"x86-64-v4": ("avx512", 16), "x86-64-v3": ("avx2-fma", 8), "x86-64-v2": ("generic", 4)}
if platform.machine().lower() in ("aarch64", "arm64"):
    EXPECTED["native"] = ("neon", 4)


@pytest.fixture(scope="module")
def paper_cores():
    torch.set_num_threads(1)
    return {isa: paper_core(16, isa=isa, backend="native") for isa in BUILDS}


@pytest.mark.parametrize("isa", BUILDS)
def test_sampler_of_every_isa_build_equals_eager(isa, paper_cores):
    """K = 20 ancestral DDPM at B = 1 and 10 (B·T = 160 rows: every row-block size of the matrix
    kernel) and 4-step DPM-Solver++ at B = 3: native == eager under the same noise."""
    core = paper_cores[isa]
    fs = core.native_sampler()
    assert core.backend.native("sampler") and core.backend.isa == isa and fs.native.lib.isa == isa
    kernel_isa = fs.native.lib.dd_isa().decode()
    if isa in EXPECTED:
        assert (kernel_isa, fs.native.vl) == EXPECTED[isa]
    g = torch.Generator().manual_seed(1)
    for B, sampler, steps in ((1, "ddpm", None), (10, "ddpm", None), (3, "dpmpp", 4)):
        c = torch.randn(B, 12, generator=g)
        noise = core.draw(B, sampler, steps, g)
        fast = core.sample_tensor(c, noise=noise, sampler=sampler, steps=steps)
        eager = core.sample_tensor(c, noise=noise, sampler=sampler, steps=steps, backend="eager")
        assert float((fast - eager).abs().max()) <= 1e-4, (isa, kernel_isa, B, sampler)


@pytest.mark.parametrize("isa", BUILDS)
def test_weight_layout_of_every_isa_build(isa, paper_cores):
    """The sampler's column panels come from the library itself (``dd_panel_widths``, the layout's
    one definition): they cover every column once in whole vector registers but a last, narrower
    panel; with 16 registers a product into 3 rows or more gets 3-register panels (4 x 3 blocks of
    12 accumulators) and one into 2 rows 4-register panels (2 x 4: 3 x 4 needs 17 registers); with 32
    registers (AVX-512, NEON) every product gets 4-register panels. The weight buffer starts on a cache
    line (no vector load straddles two), also after a second program appends its matrices."""
    nat = paper_cores[isa].native_sampler().native
    vl = nat.vl
    for N in range(1, 300, 7):
        for M in (1, 2, 3, 4, 5, 8, 16, 160):
            w = panel_widths(nat.lib, N, M)
            assert sum(w) == N and all(x > 0 and x % vl == 0 for x in w[:-1]), (N, M, w)
            assert w[-1] % vl == 0 or w[-1] < vl, (N, M, w)
    kernel_isa = nat.lib.dd_isa().decode()
    if kernel_isa in ("avx2-fma", "generic"):                 # 16 registers
        assert panel_widths(nat.lib, 8 * vl, 4) == [3 * vl, 3 * vl, 2 * vl]
        assert panel_widths(nat.lib, 8 * vl, 3) == [3 * vl, 3 * vl, 2 * vl]
        assert panel_widths(nat.lib, 8 * vl, 2) == [4 * vl, 4 * vl]
    else:                                                     # 32 registers
        assert panel_widths(nat.lib, 8 * vl, 160) == [4 * vl, 4 * vl]
    nat.program(7, 16)
    assert nat.weights.data_ptr() % 64 == 0


def _grads(net, fn, x, k, c):
    x = x.clone().requires_grad_(True)
    net.zero_grad(set_to_none=True)
    y = fn(x, k, c)
    (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()   # a loss that weights every output
    return y.detach(), x.grad, [p.grad.clone() for p in net.parameters()]


@pytest.mark.parametrize("isa", BUILDS)
@pytest.mark.parametrize("groups", [8, 4])
def test_training_gradients_of_every_isa_build_equal_eager(isa, groups):
    """The training forward and every gradient on the training tape: the additive net with 8 groups
    (GroupNorm in 16-channel register blocks, groups up to 16 channels wide, across registers below
    AVX-512) and with 4 groups (32-channel groups take the general GroupNorm loop)."""
    torch.manual_seed(0)
    net = TemporalUnet(3, 12, 16, 16, (1, 2, 4, 8), film=False, groups=groups)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():                      # off the initial γ = 1, β = 0, which hide gradient errors
        for p in net.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    B = 6
    x, k, c = torch.randn(B, 16, 3), torch.randint(0, 20, (B,)), torch.randn(B, 12)
    y0, dx0, g0 = _grads(net, net, x, k, c)
    y1, dx1, g1 = _grads(net, lambda *a: tape.forward(net, *a, isa=isa), x, k, c)
    assert train_kernels.load(isa).isa == isa
    assert float((y0 - y1).abs().max()) <= 1e-4
    assert float((dx0 - dx1).abs().max() / dx0.abs().max()) <= 1e-4
    for (name, _), a, b in zip(net.named_parameters(), g0, g1):
        assert float((a - b).abs().max()) <= 1e-4 * max(1.0, float(a.abs().max())), (isa, name)


def test_isa_build_is_checked_and_recorded(capsys):
    """An unknown build or one this CPU cannot execute is a one-line user error (exit 2) before any
    compilation; a used build is named with its compiler flags in the model's backend record."""
    from ddbench.cli import main

    with pytest.raises(UserError, match="unknown instruction-set build 'avx9'"):
        check_isa("avx9")
    with pytest.raises(SystemExit) as e:
        main(["bench", "sampler", "--isa", "avx9"])
    assert e.value.code == 2 and "unknown instruction-set build" in capsys.readouterr().err
    for isa in set(ISAS) - set(BUILDS):                     # e.g. x86-64-v4 on an AVX2 host
        with pytest.raises(UserError, match=f"isa {isa}: "):
            check_isa(isa)
    isa = BUILDS[-1]
    rec = paper_core(16, isa=isa, backend="native").backend.record()
    assert rec["isa"] == isa and rec["isa_flags"] == " ".join(ISAS[isa]) and rec["cpu"]
    assert f"native ({isa}: " in train_kernels.LIBRARY.describe()


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="x86-64 levels: an x86-64 compiler")
def test_matrix_kernels_keep_their_blocks_in_registers_on_every_x86_level():
    """Compiled, not run (x86-64-v4 too, on a host without AVX-512): in every matrix kernel a build
    uses (rows up to its MR_MAX), the inner loop makes MR·NV multiply(-add)s per step and never
    addresses the stack — the accumulator block, weights and broadcast fit the register file. The
    check sees a spill: a kernel too large for 16 registers (6 x 4) addresses the stack there."""
    from ddbench.benchmarks import kernel_registers as kr

    cc = os.environ.get("CC", "cc")
    for isa in ("x86-64-v4", "x86-64-v3", "x86-64-v2"):
        res = kr.check(cc, ISAS[isa])
        bad = {k: v for k, v in res["kernels"].items() if v["used"] and not v["in_registers"]}
        assert res["ok"] and not bad, (isa, bad)
        assert res["kernels"]["1x4"]["muladds"] == 4 and res["kernels"]["6x2"]["muladds"] == 12, isa
        if isa != "x86-64-v4":                                # 16 registers
            big = res["kernels"]["6x4"]
            assert not big["used"] and big["stack_refs"] > 0, (isa, big)
