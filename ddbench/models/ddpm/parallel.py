"""Data-parallel DDPM training over W local processes (``DiffusionCore.fit(workers=W)``).

Why: one PyTorch process with 2 intra-op threads trains the paper-size U-Net only 1.1–1.5× faster
than with 1 thread on these machines, and the fast training path (:mod:`.train_fast`) not at all;
W single-threaded processes each work on batch/W windows instead. Measured (``ddbench bench
train``): 69–108 ms per step with 2 processes against 69–98 ms for one — two processes slow each
other down here, so the default stays 1. Every rank holds the same weights and optimiser state;
per step

    g = (1/W) Σ_r ∇ L_r(θ)        (one shared-memory all-reduce of the flattened gradients and the
                                   loss, :class:`SharedGradients`)

then the same clipping and Adam update on every rank — so the weights stay identical, and the mean
of the W half-batch losses is the batch-``batch`` loss of eq. 7. Rank 0 is the calling process: it
keeps the EMA, the curve, validation and checkpoints; ranks 1 … W-1 are spawned helpers. Rank r
draws its windows, noise and k from its own generator (seed + 1 for rank 0, as single-process
training, and seed + 1 + 1000 r for the others), and a checkpoint stores all W generator states, so
a run is reproducible from its seed and W, and resumes exactly.
"""

from __future__ import annotations

import datetime
import io
import os
import tempfile

import torch
import torch.distributed as dist

from ddbench.errors import UserError
from ddbench.gcpause import young_collections_only
from ddbench.models.ddpm.flat import FlatAdam

TIMEOUT_S = 300.0


def rank_seed(seed: int, rank: int) -> int:
    return seed + 1 if rank == 0 else seed + 1 + 1000 * rank


class SharedGradients:
    """The per-step gradient all-reduce of W local processes through shared memory.

    Why not gloo: on these machines its TCP loopback all-reduce of the ≈ 1 M gradients cost 10–60 ms
    per step and ~30 % of both cores in system time, more than the half-batch it saved. Here every
    rank copies its flattened gradients (and its loss) into its row of one shared (W, n) tensor,
    waits at a barrier, sums the W rows in rank order (the same on every rank, so the weights stay
    bitwise identical), and waits again before the rows may be overwritten. Rare collectives
    (generator states for checkpoints) still go through the gloo process group.
    """

    def __init__(self, world: int, n: int, ctx):
        self.world, self.rank = world, 0
        self.buf = torch.zeros(world, n).share_memory_()
        self.barrier = ctx.Barrier(world, timeout=TIMEOUT_S)

    def _wait(self) -> None:
        import threading

        try:
            self.barrier.wait()
        except threading.BrokenBarrierError:
            raise RuntimeError(f"ddpm: a data-parallel training rank did not reach the gradient exchange "
                               f"within {TIMEOUT_S:.0f} s (did a helper process die?)") from None

    def mean_(self, net: torch.nn.Module, loss: torch.Tensor) -> float:
        params = list(net.parameters())
        mine = self.buf[self.rank]
        i = 0
        for p in params:
            n = p.numel()
            if p.grad is None:
                mine[i:i + n].zero_()
            else:
                mine[i:i + n].copy_(p.grad.reshape(-1))
            i += n
        mine[i] = loss.detach()
        self._wait()
        total = self.buf.sum(0)
        self._wait()                       # every rank has read every row
        total /= self.world
        i = 0
        for p in params:
            n = p.numel()
            if p.grad is None:
                p.grad = total[i:i + n].view_as(p).clone()
            else:
                p.grad.copy_(total[i:i + n].view_as(p.grad))
            i += n
        return float(total[-1])


#: the shared-memory reducer of the running data-parallel group in this process
_shared: SharedGradients | None = None


def allreduce_mean(net: torch.nn.Module, loss: torch.Tensor) -> float:
    """Average the gradients of ``net`` and the loss over all ranks in place; returns the mean loss.
    Called by every rank of a running :class:`Group` (whose :class:`SharedGradients` it uses)."""
    if _shared is None:
        raise RuntimeError("ddpm: allreduce_mean outside a data-parallel group")
    return _shared.mean_(net, loss)


def gather_generators(g: torch.Generator, world: int) -> list[torch.Tensor]:
    """Every rank's generator state (a collective: all ranks call it at the same step)."""
    mine = g.get_state()
    out = [torch.empty_like(mine) for _ in range(world)]
    dist.all_gather(out, mine)
    return out


def _helper(rank: int, world: int, init_file: str, payload: dict, shared: SharedGradients | None = None) -> None:
    """Ranks 1 … W-1: the same steps as rank 0 without EMA, validation or writing."""
    global _shared
    torch.set_num_threads(1)
    if shared is not None:
        shared.rank = rank
        _shared = shared
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=TIMEOUT_S))
    try:
        state = torch.load(io.BytesIO(payload["state"]), weights_only=False)
        core = state["core"]
        net = core.net.train()
        opt = FlatAdam(net.parameters(), lr=payload["lr"], isa=core.isa)       # the optimiser rank 0 runs (bitwise the same)
        if state["opt"] is not None:
            opt.load_state_dict(state["opt"])
        g = torch.Generator().manual_seed(rank_seed(core.seed, rank))
        if payload["gens"] is not None and rank < len(payload["gens"]):
            g.set_state(payload["gens"][rank])
        cond_t, x_t = payload["cond"], payload["x"]
        N, batch, clip = len(cond_t), payload["batch"], payload["grad_clip"]
        with young_collections_only() as gc_tick:       # as in DiffusionCore.fit
            for step in range(payload["start"] + 1, payload["steps"] + 1):
                gc_tick()
                core.train_step(opt, g, cond_t, x_t, N, batch, clip, world)
                if payload["ck_every"] and (step % payload["ck_every"] == 0 or step == payload["steps"]):
                    gather_generators(g, world)
    finally:
        _shared = None
        dist.destroy_process_group()


def pack_state(core, opt_state: dict | None) -> bytes:
    """The core and optimiser state as bytes. Passing the tensors themselves to a spawned process
    would move them to shared memory: both processes would then update *one* set of weights."""
    buf = io.BytesIO()
    torch.save({"core": core, "opt": opt_state}, buf)
    return buf.getvalue()


class Group:
    """Rank 0's side: spawn the helpers, join the process group; ``close()`` waits for them.
    ``payload["state"]`` comes from :func:`pack_state`, ``payload["n_params"]`` is the network's
    parameter count; the training tensors in it are read-only."""

    def __init__(self, world: int, payload: dict):
        import torch.multiprocessing as mp

        if world < 2:
            raise UserError(f"ddpm: data-parallel training needs workers >= 2 (got {world})")
        self.world = world
        self._dir = tempfile.TemporaryDirectory(prefix="ddbench-dp-")
        init_file = os.path.join(self._dir.name, "pg")
        ctx = mp.get_context("spawn")
        global _shared
        shared = SharedGradients(world, int(payload["n_params"]) + 1, ctx)
        self.procs = [ctx.Process(target=_helper, args=(r, world, init_file, payload, shared), daemon=True)
                      for r in range(1, world)]
        for p in self.procs:
            p.start()
        dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=0, world_size=world,
                                timeout=datetime.timedelta(seconds=TIMEOUT_S))
        _shared = shared

    def close(self, ok: bool = True) -> None:
        global _shared
        if _shared is not None and not ok:
            _shared.barrier.abort()            # helpers waiting at the gradient exchange fail now
        _shared = None
        try:
            dist.destroy_process_group()
        finally:
            for p in self.procs:
                p.join(timeout=None if ok else 5)
                if p.is_alive():
                    p.terminate()
            self._dir.cleanup()
        bad = [p.exitcode for p in self.procs if p.exitcode not in (0, None)]
        if ok and bad:
            raise RuntimeError(f"ddpm: a data-parallel training helper exited with code {bad[0]}")

