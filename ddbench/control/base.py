"""Controller contract. A controller maps (estimated state, reference, model residual) to a
world-frame force command u (N), which ``ddbench.control.attitude.force_to_attitude`` turns into a
collective thrust and attitude for the inner loop (Mellinger & Kumar).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

from ddbench.errors import UserError
from ddbench.types import RefSample, State


def check_reset(who: str, batch: int, dt: float) -> None:
    """One-line UserError unless ``batch`` >= 1 and ``dt`` is a positive period (s): every ``reset``'s check."""
    if int(batch) < 1:
        raise UserError(f"{who}: batch must be >= 1, got {batch}")
    if not (np.isfinite(dt) and dt > 0):
        raise UserError(f"{who}: dt must be a positive period in s, got {dt}")


class Controller(ABC):
    name: ClassVar[str] = "base"
    #: whether the controller consumes a residual estimate Ĥ
    uses_model: ClassVar[bool] = False

    def __init__(self, preset: str = "spec", **gains: Any):
        self.preset = preset
        self.gains = dict(gains)

    @abstractmethod
    def reset(self, batch: int, vehicle, dt: float) -> None:
        """Start a new batch of ``batch`` trials; ``vehicle`` is the nominal Vehicle; ``dt`` the outer period (s)."""

    @abstractmethod
    def command(self, t: float, est: State, ref: RefSample, h_hat: np.ndarray | None) -> np.ndarray:
        """(B, 3) world-frame force command u in N. ``h_hat``: (B, 3) residual estimate or None."""

    def diagnostics(self) -> dict[str, np.ndarray]:
        """Per-trial internal signals to log each step (e.g. ``{"sigma_hat": (B,)}``)."""
        return {}
