"""The wind model interface: an air velocity field w(t, x) (m/s, world ENU), batched over trials
(:mod:`ddbench.sim.wind` holds the models and ``make_wind``; :mod:`ddbench.sim.regimes` the hidden-regime
wind). Its own module so that both build on it without importing each other."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np


class WindModel(ABC):
    """Air velocity field. Subclasses implement ``velocity``; stochastic ones also ``reset``."""

    batch: int = 1
    #: whether ``velocity`` reads ``pos`` (the safe default; a model that ignores it says False, and
    #: the simulator may then evaluate a whole outer period's winds ahead of its physics steps)
    uses_position: bool = True
    #: whether ``velocity`` is the same at every time (one evaluation serves a whole period)
    constant_in_time: bool = False

    def reset(self, rngs: Sequence[np.random.Generator], dt: float) -> None:
        self.batch = len(rngs)
        self.dt = dt

    @abstractmethod
    def velocity(self, t: float, pos: np.ndarray) -> np.ndarray:
        """(B, 3) wind velocity (m/s, world) at time t (s) and positions pos (B, 3) (m)."""
