"""Per-trial random streams, drawn in chunks so a per-step draw costs one slice, not B calls.

Trial b always consumes its own ``numpy.random.Generator`` in the same order, so its numbers do not
depend on the batch size or on which other trials run beside it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

Draw = Callable[[np.random.Generator, tuple[int, ...]], np.ndarray]


def child_rngs(rngs: Sequence[np.random.Generator]) -> list[np.random.Generator]:
    """Independent child generators, one per trial (for a component that needs its own stream)."""
    return [np.random.default_rng(r.integers(0, 2**63 - 1)) for r in rngs]


class NoiseBuffer:
    """``next()`` -> (B, dim) draws; trial b's row comes from ``rngs[b]`` via ``draw(rng, shape)``."""

    def __init__(self, rngs: Sequence[np.random.Generator], dim: int, draw: Draw | None = None,
                 chunk: int = 512):
        self.rngs = list(rngs)
        self.dim = dim
        self.draw = draw or (lambda g, shape: g.standard_normal(shape))
        self.chunk = chunk
        self._buf = np.empty((chunk, len(self.rngs), dim))
        self._i = chunk

    def next(self) -> np.ndarray:
        if self._i >= self.chunk:
            for b, g in enumerate(self.rngs):
                self._buf[:, b, :] = self.draw(g, (self.chunk, self.dim))
            self._i = 0
        out = self._buf[self._i]
        self._i += 1
        return out
