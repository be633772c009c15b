"""Which torch device a model trains and samples on: ``--device cpu | cuda | auto``.

* ``cpu``: always available.
* ``cuda``: the first CUDA GPU torch sees; a one-line :class:`~ddbench.errors.UserError` (exit 2)
  when torch sees none.
* ``auto`` (default): ``cuda`` when torch sees a GPU *and* the model can use it
  (``ResidualModel.devices``), else ``cpu``.

On ``cuda`` the DDPM's native CPU kernels (the C sampler, the C training body and the C Adam step)
are not used; it runs torch's own kernels there. The device used is recorded in the checkpoint's
``model.json`` (``device``) and in its provenance.
"""

from __future__ import annotations

import torch

from ddbench.errors import UserError

DEVICES = ("auto", "cpu", "cuda")


def cuda_available() -> bool:
    return bool(torch.cuda.is_available())


def resolve_device(spec: str | None, supported: tuple[str, ...] = ("cpu", "cuda"), what: str = "--device") -> str:
    """"cpu" or "cuda" for a request ``spec`` (None = "auto") and the devices a model ``supported``."""
    spec = "auto" if spec is None else str(spec).lower()
    if spec not in DEVICES:
        raise UserError(f"{what}: expected one of {', '.join(DEVICES)} (got {spec!r})")
    if spec == "auto":
        return "cuda" if "cuda" in supported and cuda_available() else "cpu"
    if spec not in supported:
        raise UserError(f"{what} {spec}: this model runs on {', '.join(supported)} only")
    if spec == "cuda" and not cuda_available():
        raise UserError(f"{what} cuda: torch sees no CUDA GPU on this machine "
                        "(torch.cuda.is_available() is False); use --device cpu or auto")
    return spec
