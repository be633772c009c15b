"""Build, load and drive the C implementation of the temporal U-Net (``unet.c``).

Why C: at the paper's widths (≈ 5 MFLOP per forward) a K = 20 sample is bound by per-operator
overhead — PyTorch spends 3–20 µs in dispatch per operator and the U-Net has ≈ 250 of them per
forward. Here the network becomes a list of ≈ 80 fixed-size instructions
(convolution, fused GroupNorm + Mish + embedding term or residual, copy) executed in one C call;
a whole sampler (ancestral, DDIM or DPM-Solver++, by its plan) runs in one call too. Nothing is approximated: the numbers equal the
eager network's to float rounding (tested, max |Δ| ≤ 1e-4 under the same noise).

The program is a translation of the network's one definition, ``TemporalUnet.program(T)``
(:mod:`ddbench.models.ddpm.unet`): each operation there becomes one or two instructions here.

Building: :func:`ddbench.accel.build.build` compiles the source once per (source, compiler, CPU
flags) into the user cache. Without a working C compiler, or with ``DDBENCH_NATIVE=0``,
:func:`load_library` returns None with the reason (:func:`native_disabled_reason`), and the
DDPM's backend (:mod:`.backend`) says so and runs eager, or refuses when ``native`` was requested.
"""

from __future__ import annotations

import ctypes
import threading
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from ddbench.accel.build import GN_MAX_CHANNELS, NativeLibrary
from ddbench.models.ddpm.unet import POLYPHASE, Conv, GNMish, TemporalUnet, UpConv

SOURCE = Path(__file__).with_name("native") / "unet.c"
ABI_VERSION = 7
INS = 16
OP_CONV, OP_GN, OP_COPY = 1, 2, 3
#: the dense block-Toeplitz form of a short convolution (NativeUnet._conv_toeplitz) from this batch size
TOEPLITZ_MIN_BATCH = 4
#: ... where its T·T blocks are at most this many times the im2col taps it replaces (T = 2: 4 vs 3)
TOEPLITZ_MAX_GROWTH = 1.5
#: arena bytes per C sampler call (NativeUnet.rows_per_call): a batch is sampled in chunks of rows that keep
#: the arena (every activation of the net) near the caches. Per row, K = 20, x86-64-v3, one thread
#: (ddbench bench sampler-rows, results/benchmarks/sampler-rows.json): fastest at 16-32 rows per call.
ARENA_BUDGET_BYTES = 2 << 20


def _setup(lib: ctypes.CDLL) -> None:
    P, I = ctypes.c_void_p, ctypes.c_int
    lib.dd_forward.argtypes = [P, I, P, P, P, I]
    lib.dd_forward.restype = I
    lib.dd_sample_plan.argtypes = [P, I, P, P, I, I, I, P, I, I, I, P, P, I, ctypes.c_float, P, P, P]
    lib.dd_sample_plan.restype = I
    lib.dd_embed_terms.argtypes = [P, I, I, P, P, I, P, P, I, P, I, P, P, I, P]
    lib.dd_embed_terms.restype = I
    lib.dd_vec_floats.restype = I
    lib.dd_panel_widths.argtypes = [I, I, P]
    lib.dd_panel_widths.restype = I
    lib.dd_isa.restype = ctypes.c_char_p


#: compiler flags of the library beside -O3 and the ISA build's (ddbench bench kernel-registers compiles with them too)
CFLAGS = ["-ffp-contract=fast"]
_LIB = NativeLibrary(SOURCE, "ddunet", CFLAGS, "dd_abi_version", ABI_VERSION, _setup)


def load_library(isa: str = "native") -> ctypes.CDLL | None:
    """The sampler library compiled for the instruction-set build ``isa`` (:data:`ddbench.accel.build.ISAS`;
    built on first use), or None with :func:`native_disabled_reason` set."""
    return _LIB.get(isa)


def native_disabled_reason(isa: str = "native") -> str | None:
    """Why :func:`load_library` returned None (None when it loaded or was not tried)."""
    return _LIB.reason(isa)


def panel_widths(lib: ctypes.CDLL, N: int, M: int) -> list[int]:
    """Column-panel widths (floats) of an N-column matrix multiplied into M rows, as ``gemm_rows``
    in unet.c walks them for the library's ISA build (``dd_panel_widths``: the layout's one
    definition, which depends on the register file and, with 16 registers, on M)."""
    out = np.zeros(N // int(lib.dd_vec_floats()) + 1, dtype=np.int32)
    return out[:lib.dd_panel_widths(N, M, out.ctypes.data)].tolist()


def pack_panels(wmat: torch.Tensor, widths: list[int]) -> np.ndarray:
    """(Kd, N) -> the panel-major float32 layout of unet.c: each panel (Kd, width) row-major, in order."""
    a = wmat.numpy().astype(np.float32)
    parts, n0 = [], 0
    for w in widths:
        parts.append(np.ascontiguousarray(a[:, n0:n0 + w]).ravel())
        n0 += w
    assert n0 == a.shape[1]
    return np.concatenate(parts)


def aligned_concatenate(parts: list[np.ndarray], align: int = 64) -> np.ndarray:
    """``np.concatenate(parts)`` (float32) starting on an ``align``-byte boundary. numpy aligns to
    16 bytes only; every chunk of the weight buffer is padded to 64 bytes (``NativeUnet._put``), so
    with the base aligned no vector load of a panel straddles two cache lines (a 16-byte offset made
    the AVX2 sampler ≈ 5–10 % slower, docs/speed-notes.md)."""
    n = sum(p.size for p in parts)
    buf = np.empty(n + align // 4, dtype=np.float32)
    start = (-buf.ctypes.data % align) // 4
    out = buf[start:start + n]
    np.concatenate(parts, out=out)
    return out


class _Program:
    """Instructions and arena layout of one batch size."""

    def __init__(self):
        self.ins: list[list[int]] = []
        self.size = 0

    def alloc(self, n: int) -> int:
        off = self.size
        self.size += (n + 15) // 16 * 16           # keep every buffer 64-byte aligned
        return off

    def emit(self, *args: int) -> None:
        row = list(args) + [0] * (INS - len(args))
        assert len(row) == INS
        self.ins.append(row)


def why_unsupported(net) -> str | None:
    """Why the C program cannot run ``net`` (None when it can)."""
    if not isinstance(net, TemporalUnet):
        return f"{type(net).__name__} has no native program (the temporal U-Net has)"
    widest = max(m.num_channels for m in net.modules() if isinstance(m, nn.GroupNorm))
    if widest > GN_MAX_CHANNELS:
        return f"GroupNorm over {widest} channels (the C program takes at most {GN_MAX_CHANNELS})"
    return None


class SamplerPlan(NamedTuple):
    """A sampler plan as the C call takes it (:meth:`NativeUnet.sampler_plan`): the network's timestep
    at each step, the step's coefficients (n, 6), whether any step adds noise, and their addresses."""
    ts: np.ndarray
    coef: np.ndarray
    noisy: bool
    ts_ptr: int
    coef_ptr: int


class _Embedding:
    """The constant arguments of ``dd_embed_terms`` after the conditions (kept alive here)."""

    def __init__(self, cond_mlp, e_t: torch.Tensor, pt: torch.Tensor, pb: torch.Tensor, term_rs: int):
        (w1, b1), (w2, b2) = cond_mlp
        self._keep = (w1, b1, w2, b2, e_t, pt, pb)
        self.K, E = e_t.shape
        self.D = w1.shape[1]                        # the condition's width
        self.args = (w1.data_ptr(), b1.data_ptr(), w1.shape[0], w2.data_ptr(), b2.data_ptr(), E, e_t.data_ptr(),
                     self.K, pt.data_ptr(), pb.data_ptr(), term_rs)


def _check_width(c: np.ndarray, emb: _Embedding) -> None:
    if c.ndim != 2 or c.shape[1] != emb.D:
        raise ValueError(f"native sampler: conditions must have shape (B, {emb.D}), got {c.shape}")


class _CallBuffers:
    """Everything one C sampler call of ``b`` rows touches, made once: the program and arena of batch b,
    the call's input copies (conditions (b, D), terms (K, b, term_rs), noise (n, b, T, C)), its output
    (b, T, C), and their addresses."""

    def __init__(self, program: tuple, b: int, T: int, C: int, n_noise: int, K: int, D: int, term_rs: int):
        prog, arena, self.x_in, self.y_off, x0_prev = program
        self._keep = (prog, arena)
        self.prog, self.n_ins, self.arena = prog.data_ptr(), prog.shape[0], arena.data_ptr()
        self.x0_ptr = self.arena + 4 * x0_prev
        self.c = np.zeros((b, D), dtype=np.float32)
        self.terms = np.zeros((K, b, term_rs), dtype=np.float32)
        self.noise = np.zeros((n_noise, b, T, C), dtype=np.float32)
        self.out = np.zeros((b, T, C), dtype=np.float32)
        self.c_ptr, self.terms_ptr, self.noise_ptr, self.out_ptr = (
            a.ctypes.data for a in (self.c, self.terms, self.noise, self.out))


class NativeUnet:
    """A :class:`~ddbench.models.ddpm.unet.TemporalUnet`'s weights and programs for the C library.

    Activations are (B, T, C) time-major. ``term_layout`` gives each residual block's slice of the
    per-(k, b) embedding-term vector; :meth:`terms` computes all of them with one stacked matmul.
    """

    def __init__(self, net: TemporalUnet, lib: ctypes.CDLL):
        reason = why_unsupported(net)
        if reason is not None:
            raise ValueError(f"native U-Net: {reason}")
        self.lib = lib
        self.vl = int(lib.dd_vec_floats())          # panel width unit of this ISA build
        self.net = net
        self._chunks: list[np.ndarray] = []
        self._wsize = 0
        with torch.no_grad():
            self.proj_w, self.proj_b = (t.detach().contiguous() for t in net.term_projection())   # (n_terms, E)
        self.term_rs = self.proj_w.shape[0]
        self._pt: torch.Tensor | None = None            # proj_w transposed, for embed_terms
        # conv id -> (its full (k·C, N) matrix, bias offset); matrices restricted to the taps a
        # program uses are packed into the weight buffer on demand (_taps: (id, j_lo, j_hi) -> offset)
        self._conv_w: dict[int, tuple[torch.Tensor, int]] = {}
        self._taps: dict[tuple, object] = {}
        self._norm_w: dict[int, tuple[int, int, int]] = {}
        self.weights = None
        self._w_ptr = 0                              # the weight buffer's address (it moves when a program adds weights)
        self._programs: dict[tuple[int, int], tuple] = {}
        self._call_buffers: dict[tuple, _CallBuffers] = {}
        self._rows_per_call: dict[int, int] = {}
        self._call_lock = threading.Lock()        # one arena per batch size: one call at a time
        self._prepare_weights()

    # ---- weights ------------------------------------------------------------------------------
    def _put(self, a) -> int:
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float32).ravel())
        off = self._wsize
        pad = (-a.size) % 16
        self._chunks.append(np.concatenate([a, np.zeros(pad, np.float32)]) if pad else a)
        self._wsize += a.size + pad
        return off

    def _add_conv(self, conv: nn.Module) -> None:
        w = conv.weight.detach().double()
        if isinstance(conv, nn.ConvTranspose1d):            # polyphase, see module doc of unet.c
            C, O, k = w.shape
            assert k == 4 and conv.stride[0] == 2 and conv.padding[0] == 1
            wc = torch.zeros(3, C, 2, O, dtype=torch.float64)      # (tap, C_in, even | odd, C_out)
            for r, t, j in POLYPHASE:                               # even: x[m-1]·W3 + x[m]·W1, odd: x[m]·W2 + x[m+1]·W0
                wc[t, :, r] = w[:, :, j]
            wmat, bias = wc.reshape(3 * C, 2 * O), conv.bias.detach().repeat(2)
        else:
            O, C, k = w.shape
            wmat, bias = w.permute(2, 1, 0).reshape(k * C, O), conv.bias.detach()
        self._conv_w[id(conv)] = (wmat.float(), self._put(bias.numpy()))

    def _conv_weights(self, conv: nn.Module, j_lo: int, j_hi: int, rows: int) -> int:
        """Weight-buffer offset of ``conv``'s matrix restricted to taps j_lo … j_hi (rows j·C + c),
        packed in the panels of a product into ``rows`` rows (:func:`panel_widths`)."""
        wmat = self._conv_w[id(conv)][0]
        widths = tuple(panel_widths(self.lib, wmat.shape[1], rows))
        key = (id(conv), j_lo, j_hi, widths)
        if key not in self._taps:
            C = wmat.shape[0] // self._kernel(conv)
            self._taps[key] = self._put(pack_panels(wmat[j_lo * C:(j_hi + 1) * C], list(widths)))
        return self._taps[key]

    @staticmethod
    def _kernel(conv: nn.Module) -> int:
        return 3 if isinstance(conv, nn.ConvTranspose1d) else conv.kernel_size[0]

    def _add_norm(self, norm: nn.GroupNorm) -> None:
        self._norm_w[id(norm)] = (self._put(norm.weight.detach().numpy()), self._put(norm.bias.detach().numpy()),
                                  self._put([norm.eps]))

    def _prepare_weights(self) -> None:
        for m in self.net.modules():
            if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)):
                self._add_conv(m)
            elif isinstance(m, nn.GroupNorm):
                self._add_norm(m)

    def _finish_weights(self) -> None:
        """Concatenate the weight chunks (after a program added its tap-restricted matrices)."""
        if self._chunks:
            parts = ([self.weights.numpy()] if self.weights is not None else []) + self._chunks
            self.weights = torch.from_numpy(aligned_concatenate(parts))
            self._w_ptr = self.weights.data_ptr()
            self._chunks = []

    # ---- programs -----------------------------------------------------------------------------
    def _conv(self, p: _Program, op, x: tuple, B: int) -> tuple:
        """A :class:`Conv` or :class:`UpConv` on x = (offset, row_stride, T, C) -> y = (offset, N, T_out, N).
        Only the taps the op uses are multiplied (the rest only meet the zero padding: at T = 2, kernel
        5, taps 1–3, 40 % less weight traffic at the deep levels, which bound the batch-1 latency)."""
        x_off, x_rs, T, C = x
        conv = op.conv
        if isinstance(op, UpConv):
            k, s, pad, N, To = 3, 1, 1, 2 * conv.out_channels, T
        else:
            k, s, pad, N, To = conv.kernel_size[0], conv.stride[0], conv.padding[0], conv.out_channels, op.T_out
        j_lo, j_hi = op.lo, op.hi - 1
        if (B >= TOEPLITZ_MIN_BATCH and s == 1 and x_rs == C and isinstance(op, Conv)
                and T * T <= TOEPLITZ_MAX_GROWTH * (j_hi - j_lo + 1)):
            return self._conv_toeplitz(p, conv, x, B, pad)
        k, pad = j_hi - j_lo + 1, pad - j_lo
        y = p.alloc(B * To * N)
        scratch = p.alloc(B * (T + 2 * pad) * C) if (pad or x_rs != C) else 0
        w_off, b_off = self._conv_weights(conv, j_lo, j_hi, B * To), self._conv_w[id(conv)][1]
        p.emit(OP_CONV, x_off, x_rs, y, N, B, T, C, To, N, k, s, pad, w_off, b_off, scratch)
        if isinstance(op, UpConv):
            return (y, N // 2, 2 * To, N // 2)               # (B, T, 2O) is (B, 2T, O)
        return (y, N, To, N)

    def _conv_toeplitz(self, p: _Program, conv: nn.Conv1d, x: tuple, B: int, pad: int) -> tuple:
        """A stride-1 convolution over a horizon this short as one dense (T·C) -> (T·N) product per
        sample, the block-Toeplitz Wt[i·C + c, t·N + o] = weight[o, c, i − t + pad] (as the training
        tape's ``_Toeplitz``, :mod:`.tape`): a 1×1 convolution on the sample's whole row. At T = 2 it
        needs 4 blocks against im2col's 2 × 3 taps: 1.5× fewer multiplications, for 4/3 of the
        weight bytes, so it is used only at batch sizes where the products, not the weight stream,
        bound the time (TOEPLITZ_MIN_BATCH; measured in ``ddbench bench sampler``)."""
        x_off, _, T, C = x
        N, k = conv.out_channels, conv.kernel_size[0]
        widths = tuple(panel_widths(self.lib, T * N, B))
        key = (id(conv), "toeplitz", T, widths)
        if key not in self._taps:
            wmat = self._conv_w[id(conv)][0]                       # (k·C, N), rows j·C + c
            wt = torch.zeros(T * C, T * N)
            for i in range(T):
                for t in range(T):
                    j = i - t + pad
                    if 0 <= j < k:
                        wt[i * C:(i + 1) * C, t * N:(t + 1) * N] = wmat[j * C:(j + 1) * C]
            bias = conv.bias.detach().float().numpy()
            self._taps[key] = (self._put(pack_panels(wt, list(widths))), self._put(np.tile(bias, T)))
        w_off, b_off = self._taps[key]
        y = p.alloc(B * T * N)
        p.emit(OP_CONV, x_off, T * C, y, T * N, B, 1, T * C, 1, T * N, 1, 1, 0, w_off, b_off, 0)
        return (y, N, T, N)

    def _gn(self, p: _Program, op: GNMish, x: tuple, B: int, term_off: int, res: tuple | None) -> tuple:
        x_off, x_rs, T, C = x
        norm = op.norm
        y = p.alloc(B * T * C)
        g_off, b_off, eps_off = self._norm_w[id(norm)]
        mode = 0 if op.block is None else (2 if op.film else 1)
        r_off, r_rs = (res[0], res[1]) if res is not None else (-1, 0)
        p.emit(OP_GN, x_off, x_rs, y, C, B, T, C, norm.num_groups, g_off, b_off, eps_off, mode, term_off, r_off, r_rs)
        return (y, C, T, C)

    def _build(self, B: int, T: int) -> tuple:
        """The instructions for ``net.program(T)`` at batch B: every activation a (offset, row stride, T, C)."""
        prog, p = self.net.program(T), _Program()
        x_dim = self.net.final[1].out_channels
        x_in = p.alloc(B * T * x_dim)
        a: list = [None] * prog.n
        a[0] = (x_in, x_dim, T, x_dim)
        for op in prog.ops:
            if isinstance(op, (Conv, UpConv)):
                a[op.y] = self._conv(p, op, a[op.x], B)
            elif isinstance(op, GNMish):
                off = prog.term_offsets[op.block] if op.block is not None else 0
                a[op.y] = self._gn(p, op, a[op.x], B, off, None if op.res is None else a[op.res])
            else:
                h, s = a[op.a0], a[op.a1]
                C = h[3] + s[3]
                cat = p.alloc(B * h[2] * C)
                p.emit(OP_COPY, h[0], h[1], cat, C, B * h[2], h[3])
                p.emit(OP_COPY, s[0], s[1], cat + h[3], C, B * h[2], s[3])
                a[op.y] = (cat, C, h[2], C)
        h = a[prog.out]
        assert h[1] == x_dim and h[2] == T
        x0_prev = p.alloc(B * T * x_dim)              # the sampler's x̂0 of the previous step
        self._finish_weights()
        ins = torch.tensor(p.ins, dtype=torch.int32).contiguous()
        arena = torch.zeros(p.size, dtype=torch.float32)
        return ins, arena, x_in, h[0], x0_prev

    def program(self, B: int, T: int) -> tuple:
        """(instructions, arena, input offset, output offset, sampler scratch offset) for batch B and
        horizon T (built once;
        building may append tap-restricted matrices to the weights, so it runs under the call lock)."""
        key = (B, T)
        if key not in self._programs:
            with self._call_lock:
                if key not in self._programs:
                    self._programs[key] = self._build(B, T)
        return self._programs[key]

    # ---- calls --------------------------------------------------------------------------------
    # The calls take and return numpy arrays, and a call's buffers and addresses are made once per
    # chunk size (_CallBuffers): inside a flight each torch call on this path cost 17–35 µs
    # (results/benchmarks/flight-calls.json) and each ndarray ``.ctypes.data`` ≈ 3 µs, against a ≈ 0.85 ms
    # `cpu`-net sample (docs/speed-notes.md, session 12).
    def embedding(self, cond_mlp, e_t: torch.Tensor) -> _Embedding:
        """The constants of ``dd_embed_terms`` for the condition MLP ``cond_mlp`` ((W1, b1), (W2, b2),
        torch's Linear layout) and the time embeddings ``e_t`` (K, E) of every diffusion step."""
        if self._pt is None:
            self._pt = self.proj_w.t().contiguous()
        return _Embedding(cond_mlp, e_t, self._pt, self.proj_b, self.term_rs)

    def embed_terms(self, c: np.ndarray, emb: _Embedding) -> np.ndarray:
        """(K, B, term_rs) float32 terms of every step for conditions c (B, D): the additive embedding
        e_t[k] + MLP(c) and every block's projection of its Mish, in one C call (``dd_embed_terms``;
        the same function as :meth:`terms` of the combined embeddings, to float rounding)."""
        c = np.ascontiguousarray(c, dtype=np.float32)
        _check_width(c, emb)
        out = np.empty((emb.K, c.shape[0], self.term_rs), dtype=np.float32)
        self._embed(c.ctypes.data, c.shape[0], c.shape[1], emb, out.ctypes.data)
        return out

    def _embed(self, c_ptr: int, B: int, D: int, emb: _Embedding, out_ptr: int) -> None:
        if self.lib.dd_embed_terms(c_ptr, B, D, *emb.args, out_ptr):
            raise RuntimeError("native embedding terms failed (a hidden layer wider than 1024)")

    def terms(self, e: torch.Tensor) -> torch.Tensor:
        """(…, E) embeddings -> (…, term_rs): every block's P·Mish(e) + b in one matmul."""
        return torch.nn.functional.linear(torch.nn.functional.mish(e), self.proj_w, self.proj_b).contiguous()

    def forward(self, x: torch.Tensor, terms: torch.Tensor) -> torch.Tensor:
        """x (B, T, C) float32, terms (B, term_rs) -> network output (B, T, C)."""
        B, T, C = x.shape
        prog, arena, x_in, y_off, _ = self.program(B, T)
        n = B * T * C
        terms = terms.contiguous()
        with self._call_lock:
            arena[x_in:x_in + n] = x.reshape(-1)
            rc = self.lib.dd_forward(prog.data_ptr(), prog.shape[0], self._w_ptr, arena.data_ptr(),
                                     terms.data_ptr(), self.term_rs)
            y = arena[y_off:y_off + n].clone().view(B, T, C)
        if rc:
            raise RuntimeError(f"native U-Net forward failed (code {rc})")
        return y

    @staticmethod
    def sampler_plan(plan: list[tuple]) -> SamplerPlan:
        """plan[i] = (t, sqrt ᾱ_t, sqrt(1-ᾱ_t), c0, ck, σ[, cp]) (``samplers.*_plan``) -> the C call's
        timesteps and coefficients (n, 6)."""
        rows = [tuple(r[1:]) + (0.0,) * (7 - len(r)) for r in plan]
        coef = np.array(rows, dtype=np.float32).reshape(len(plan), 6)
        ts = np.array([r[0] for r in plan], dtype=np.int32)
        return SamplerPlan(ts, coef, bool((coef[:-1, 4] != 0).any()), ts.ctypes.data, coef.ctypes.data)

    def sample(self, noise: np.ndarray, plan: SamplerPlan, pred_mode: int, clip: float | None, *,
               c: np.ndarray | None = None, emb: _Embedding | None = None, terms_all: np.ndarray | None = None,
               rows_per_call: int | None = None) -> np.ndarray:
        """(B, T, C) float32: a whole sampler (ancestral, DDIM or DPM-Solver++ by its ``plan``) in one C
        call per chunk of at most ``rows_per_call`` rows (default :meth:`rows_per_call`). ``noise``
        (n, B, T, C) (n = 1 unless the plan adds noise). The terms of every step: from the conditions
        ``c`` (B, D) with the additive embedding ``emb`` (:meth:`embedding`), one ``dd_embed_terms`` call
        per chunk, or given whole as ``terms_all`` (K, B, term_rs) (FiLM, :meth:`terms`)."""
        if (terms_all is None) == (c is None or emb is None):
            raise ValueError("native sampler: give the conditions c with their embedding, or terms_all")
        if c is not None:
            _check_width(c, emb)
        n, B, T, C = noise.shape
        if plan.noisy and n < plan.ts.shape[0]:
            raise RuntimeError(f"native sampler: the plan adds noise at {plan.ts.shape[0] - 1} steps, "
                               f"got {n} noise tensors")
        K = emb.K if terms_all is None else terms_all.shape[0]
        out = np.empty((B, T, C), dtype=np.float32)
        n_chunks = -(-B // max(1, rows_per_call or self.rows_per_call(T)))
        for i in range(n_chunks):                    # rows are independent; chunk sizes spread evenly
            r0, b = i * B // n_chunks, (i + 1) * B // n_chunks - i * B // n_chunks
            ch = self._buffers(b, T, C, n, K, 0 if c is None else emb.D)
            with self._call_lock:
                ch.noise[...] = noise[:, r0:r0 + b]
                if terms_all is None:
                    ch.c[...] = c[r0:r0 + b]
                    self._embed(ch.c_ptr, b, ch.c.shape[1], emb, ch.terms_ptr)
                else:
                    ch.terms[...] = terms_all[:, r0:r0 + b]
                # step k's terms of the chunk's rows: ch.terms[k], k-stride b·term_rs
                rc = self.lib.dd_sample_plan(ch.prog, ch.n_ins, self._w_ptr, ch.arena, ch.x_in, ch.y_off, b * T * C,
                                             ch.terms_ptr, b * self.term_rs, self.term_rs, plan.ts.shape[0],
                                             plan.ts_ptr, plan.coef_ptr, pred_mode, float(clip or 0.0), ch.noise_ptr,
                                             ch.x0_ptr, ch.out_ptr)
                out[r0:r0 + b] = ch.out
            if rc:
                raise RuntimeError(f"native U-Net sampler failed (code {rc})")
        return out

    def _buffers(self, b: int, T: int, C: int, n_noise: int, K: int, D: int) -> _CallBuffers:
        key = (b, T, n_noise, K, D)
        ch = self._call_buffers.get(key)
        if ch is None:
            ch = self._call_buffers[key] = _CallBuffers(self.program(b, T), b, T, C, n_noise, K, D, self.term_rs)
        return ch

    def rows_per_call(self, T: int) -> int:
        """Rows (samples) per C sampler call: ``ARENA_BUDGET_BYTES`` over one row's arena (at least
        one; a larger batch's arena per row is smaller, so a chunk stays within the budget). The arena
        holds every activation of the net (no buffer reuse), ≈ 95 KiB per row for the ``cpu`` net at
        T = 16: a call of 1 024 rows would work in ≈ 95 MiB, far beyond the caches."""
        if T not in self._rows_per_call:
            per_row = self.program(1, T)[1].numel() * 4
            self._rows_per_call[T] = max(1, ARENA_BUDGET_BYTES // per_row)
        return self._rows_per_call[T]
