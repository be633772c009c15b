"""Adam, gradient clipping and the EMA on one flat buffer each (the training step's bookkeeping;
the training loops' garbage-collector policy is :mod:`.gcpause`'s).

The paper net has ~200 parameter tensors. ``torch.optim.Adam(fused=True)``, ``clip_grad_norm_`` and
a multi-tensor EMA still pay per-tensor costs (Python, dispatch, small loops) and read and write the
~1 M parameters' buffers several times: ≈ 7–8 ms of a ≈ 75 ms paper-preset step at batch 256 on
this machine (``torch.profiler``). Here the parameters are made views of one contiguous buffer,
their gradients views of another, and the whole update is one pass (``dd_adam_step``, train.c,
when the optimiser is given the training kernels — the DDPM's ``native`` training backend — else
torch's fused Adam):

* global-norm clipping as ``clip_grad_norm_``: g ← g·min(1, c / (‖g‖₂ + 1e-6));
* Adam (Kingma & Ba; ``torch.optim.Adam`` defaults, no weight decay):
  m ← β₁m + (1-β₁)g,  v ← β₂v + (1-β₂)g²,  θ ← θ - lr·(m/(1-β₁ᵗ)) / (√v/√(1-β₂ᵗ) + ε);
* the EMA θ_ema ← θ_ema + (1-d)(θ - θ_ema).

The parameters stay the module's own ``nn.Parameter`` objects (only their storage moves), so
modules, ``state_dict`` and checkpoints are unchanged, and :meth:`FlatAdam.state_dict` is in
``torch.optim.Adam``'s format (per-parameter ``step``, ``exp_avg``, ``exp_avg_sq``), so checkpoints
written before this module resume here and the other way round.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


def flatten_(params: list[torch.Tensor]) -> torch.Tensor:
    """Make ``params`` views of one new contiguous buffer (values kept); returns the buffer."""
    flat = torch.empty(sum(p.numel() for p in params), dtype=params[0].dtype, device=params[0].device)
    off = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            view = flat[off:off + n].view_as(p)
            view.copy_(p)
            p.data = view
            off += n
    return flat


def is_flat(params: list[torch.Tensor], flat: torch.Tensor | None) -> bool:
    """True while ``params`` are, in order, the consecutive views of ``flat`` that :func:`flatten_` made."""
    if flat is None or not params:
        return False
    base, item = flat.data_ptr(), flat.element_size()
    off = 0
    for p in params:
        if p.data_ptr() != base + off * item or not p.is_contiguous():
            return False
        off += p.numel()
    return off == flat.numel()


def ema_lerp_(ema_flat: torch.Tensor, flat: torch.Tensor, weight: float) -> None:
    """θ_ema ← θ_ema + weight·(θ - θ_ema) over the whole buffer."""
    with torch.no_grad():
        ema_flat.lerp_(flat, weight)


class FlatAdam:
    """Adam over ``params`` made views of one buffer (:func:`flatten_`), gradients in another.

    Use: ``zero_grad()``, ``loss.backward()`` (the gradients accumulate in place into the flat
    gradient buffer), then ``step(max_norm, ema)``. ``kernels``: the compiled training kernels
    (:mod:`.train_kernels`) for the one-pass C step, or None for torch's."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, betas=(0.9, 0.999), eps: float = 1e-8,
                 kernels=None):
        self.kernels = kernels
        self.params = [p for p in params if p.requires_grad]
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        self.flat = flatten_(self.params)
        self.grad = torch.zeros_like(self.flat)
        self._gviews = []
        off = 0
        for p in self.params:
            self._gviews.append(self.grad[off:off + p.numel()].view_as(p))
            off += p.numel()
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        self.step_t = torch.zeros((), dtype=torch.float32, device=self.flat.device)

    def zero_grad(self) -> None:
        """Zero the gradient buffer and (re)attach each parameter's ``.grad`` to its view of it."""
        self.grad.zero_()
        for p, g in zip(self.params, self._gviews):
            if p.grad is not g:
                p.grad = g

    def step(self, max_norm: float = 0.0, ema: tuple[torch.Tensor, float] | None = None) -> float:
        """Clip the gradient to global norm ``max_norm`` (0: no clipping), take the Adam step and,
        with ``ema = (ema_flat, w)``, update the EMA buffer: ema ← ema + w·(θ - ema). Returns the
        gradient norm before clipping.

        One C pass (``dd_adam_step`` in train.c, after a norm pass; the same for any thread count)
        with ``kernels`` on CPU memory, else torch's ``vector_norm``, fused Adam and ``lerp_``.
        The clipping scales the update, not the gradient buffer (which keeps the raw gradient)."""
        self._adopt_grads()
        if not is_flat(self.params, self.flat):
            raise RuntimeError("FlatAdam: the parameters no longer live in the optimiser's buffer")
        self.step_t += 1                                  # as torch.optim.Adam: t counts from 1
        lib = self.kernels if self.flat.device.type == "cpu" else None    # C kernels: CPU memory only
        if lib is not None:
            lib.dd_train_set_threads(torch.get_num_threads())
            e = ema[0].data_ptr() if ema is not None else None
            return float(lib.dd_adam_step(self.flat.data_ptr(), self.grad.data_ptr(), self.exp_avg.data_ptr(),
                                          self.exp_avg_sq.data_ptr(), e, self.flat.numel(), float(max_norm),
                                          self.lr, self.betas[0], self.betas[1], self.eps, float(self.step_t),
                                          float(ema[1]) if ema is not None else 0.0))
        norm = torch.linalg.vector_norm(self.grad)
        grad = self.grad
        if max_norm > 0:
            grad = grad * torch.clamp(max_norm / (norm + 1e-6), max=1.0)
        torch._fused_adam_([self.flat], [grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step_t],
                           lr=self.lr, beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
                           amsgrad=False, maximize=False)
        if ema is not None:
            ema_lerp_(ema[0], self.flat, ema[1])
        return float(norm)

    def _adopt_grads(self) -> None:
        """Gradients that backward created outside the buffer (``.grad`` was reset) are copied in."""
        with torch.no_grad():
            for p, g in zip(self.params, self._gviews):
                if p.grad is not g:
                    if p.grad is None:
                        g.zero_()
                    else:
                        g.copy_(p.grad)
                    p.grad = g

    # ---- torch.optim.Adam's state-dict format ------------------------------------------------
    def _slices(self):
        off = 0
        for p in self.params:
            yield off, p
            off += p.numel()

    def state_dict(self) -> dict:
        state = {}
        if float(self.step_t) > 0:
            for i, (off, p) in enumerate(self._slices()):
                n = p.numel()
                state[i] = {"step": self.step_t.clone(), "exp_avg": self.exp_avg[off:off + n].view_as(p).clone(),
                            "exp_avg_sq": self.exp_avg_sq[off:off + n].view_as(p).clone()}
        group = {"lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0, "amsgrad": False,
                 "maximize": False, "foreach": None, "capturable": False, "differentiable": False, "fused": True,
                 "decoupled_weight_decay": False, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, sd: dict) -> None:
        groups = sd["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimiser state is for {sum(len(g['params']) for g in groups)} parameters in "
                             f"{len(groups)} groups, this network has {len(self.params)} in 1")
        ids = groups[0]["params"]
        self.lr = float(groups[0]["lr"])
        self.betas = tuple(float(b) for b in groups[0]["betas"])
        self.eps = float(groups[0]["eps"])
        steps = set()
        with torch.no_grad():
            self.exp_avg.zero_()
            self.exp_avg_sq.zero_()
            for pid, (off, p) in zip(ids, self._slices()):
                st = sd["state"].get(pid)
                if st is None:
                    steps.add(0.0)
                    continue
                n = p.numel()
                if st["exp_avg"].numel() != n:
                    raise ValueError(f"optimiser state of parameter {pid} has {st['exp_avg'].numel()} values, "
                                     f"the parameter {n}")
                self.exp_avg[off:off + n].copy_(st["exp_avg"].reshape(-1))
                self.exp_avg_sq[off:off + n].copy_(st["exp_avg_sq"].reshape(-1))
                steps.add(float(st["step"]))
        if len(steps) > 1:
            raise ValueError("optimiser state: the parameters have different step counts")
        self.step_t.fill_(steps.pop() if steps else 0.0)
