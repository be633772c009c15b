"""Latency in the loop: a model's estimate is applied only once it would be ready.

A method may say ``latency_ms = 40`` (a fixed compute time d, ms) or ``latency_ms = "measured"`` (d = the
wall time of the model call that produced the estimate). The estimate Ĥ_t computed from the state at
outer step t (period T_s = 1 / rate_hz, 1/30 s at the default rate) is ready at step

    r_t = t + k_t,   k_t = ceil(d_t / T_s)                                           (steps)

and the controller applies, at step j, the newest estimate that is ready, Ĥ_{t*} with
t* = max{t : r_t <= j}; until a newer one is ready the previous one is held. k = 0 (d = 0) is today's
flight (the estimate of step t used at step t). The resolution is the outer period: the position loop
issues a command only once per 33.3 ms, so an estimate that is ready in the middle of a period takes
effect at the next command (ceil). Before the first estimate is ready (the first k_0 steps, the vehicle
resting on its hover command at the start point) the first estimate is applied - a start-up
convention, the only non-causal use.

With ``reuse = n`` (one model sample serves n steps) the entry of step t comes from the query at step
q <= t and is ready at max(t, q + k_q).

Lockstep batches: one call serves all B trials, so ``measured`` takes d = (batch call time) / B, the
call's cost per vehicle; with the task option ``lockstep = false`` (B = 1) it is one vehicle's own
latency. A measured d depends on the machine and its load: such flights are not bit-reproducible.
"""

from __future__ import annotations

import math
from typing import Literal, Union

import numpy as np

from ddbench.errors import UserError

#: the value of a method's ``latency_ms``: a fixed delay (ms, >= 0) or "measured"
LatencySetting = Union[float, Literal["measured"]]


def check_latency(value, where: str = "latency_ms") -> float | str:
    """``value`` as a float >= 0 (ms) or the string "measured"; UserError otherwise."""
    if isinstance(value, str):
        if value == "measured":
            return value
        raise UserError(f"{where}: expected a delay in ms (>= 0) or \"measured\", got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{where}: expected a delay in ms (>= 0) or \"measured\", got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise UserError(f"{where}: expected a delay in ms (>= 0) or \"measured\", got {value!r}")
    return v


def delay_steps(d_ms: float, period_s: float) -> int:
    """k = ceil(d / T_s) outer steps for a delay d (ms) and period T_s (s); a 1e-9 tolerance keeps an
    exact multiple (d = 2 T_s) at its own value."""
    return max(0, int(math.ceil(d_ms / 1e3 / period_s - 1e-9)))


class LatencyQueue:
    """Holds the estimates of a flight until they are ready (see the module docstring).

    ``push(t, h, ready)`` files the estimate h (B, 3) computed at step t, ready at step ``ready``;
    ``applied(j)`` returns (Ĥ applied at step j (B, 3), its age j - t* in steps)."""

    def __init__(self, setting: float | str, period_s: float, batch: int):
        self.setting = check_latency(setting)
        self.period = float(period_s)
        self.batch = int(batch)
        self._pending: list[tuple[int, int, np.ndarray]] = []     # (t, ready, h), t increasing
        self._current: tuple[int, np.ndarray] | None = None

    def steps_for(self, call_ms: float) -> int:
        """k of an estimate from a model call that took ``call_ms`` (ms, for the whole batch)."""
        d = call_ms / self.batch if self.setting == "measured" else float(self.setting)
        return delay_steps(d, self.period)

    def push(self, t: int, h: np.ndarray, ready: int) -> None:
        self._pending.append((int(t), int(ready), np.array(h, dtype=float)))

    def applied(self, j: int) -> tuple[np.ndarray, int]:
        ready = [p for p in self._pending if p[1] <= j]
        if ready:
            newest = max(ready, key=lambda p: p[0])
            if self._current is None or newest[0] > self._current[0]:
                self._current = (newest[0], newest[2])
            self._pending = [p for p in self._pending if p[0] > self._current[0]]
        if self._current is None:                 # start-up: nothing ready yet, the first estimate
            first = self._pending[0]
            return first[2].copy(), j - first[0]
        return self._current[1].copy(), j - self._current[0]
