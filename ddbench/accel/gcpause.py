"""Python's cyclic garbage collector paused over a hot loop, with bounded young collections.

A long loop that keeps many of the arrays it makes (a flight's per-step rows, a training run's
allocations) makes Python's collector run *full* collections over every object the process holds
(≈ 275 k after importing torch, numpy, scipy and MuJoCo): measured ≈ 0.2 s in one 60 s DM-AC
flight, 7 % of its wall time, and ≈ 70 ms every ~20 steps of a paper-preset training loop (≈ 4 %
of a step; a training step makes no reference cycles: 0 unreachable objects after 50 steps with the
collector off). These loops make no reference cycles of their own; the
automatic collector is switched off inside them and the objects made since the last collection (the
young generations only) are collected every ``every`` iterations and at the end, so that a cycle a
callback makes is still freed. The collector's previous state is restored.
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Iterator
from contextlib import contextmanager


@contextmanager
def young_collections_only(every: int = 1000) -> Iterator[Callable[[], None]]:
    """``with young_collections_only(N) as tick:`` — call ``tick()`` once per iteration."""
    was_enabled = gc.isenabled()
    gc.disable()
    count = 0

    def tick() -> None:
        nonlocal count
        count += 1
        if count % every == 0:
            gc.collect(1)

    try:
        yield tick
    finally:
        gc.collect(1)        # else the pending count sets off a full collection right away
        if was_enabled:
            gc.enable()
