"""Hidden regime switching: a continuous-time Markov chain sampled exactly, and the regime wind.

:class:`MarkovChain` — K states, off-diagonal rates q_ij (1/s), total leaving rate q_i = sum_j q_ij.
The chain is simulated *in continuous time*, not per step: the holding time in state i is
Exp(q_i) (mean 1/q_i s), the next state is j with probability q_ij / q_i. ``state_at(t)`` returns
the state at time t (all jumps at times <= t applied), so sampling it on any grid of step dt is the
exact chain observed at the grid times: no O(dt) discretisation error in the rates. A dwell measured
on the grid (number of consecutive samples in one state, times dt) has mean 1/q_i for a random grid
phase; the only grid effect is that a sojourn shorter than dt can fall between two samples and go
unseen (probability ~ q dt).

:class:`RegimeWind` — w(t, x) = mean_{k(t)} + w_turb(t, x): a hidden chain k(t) over K mean winds
(direction and speed: each mean a world ENU vector, m/s) plus a turbulence model on top (any wind
spec; the ``hmm-regimes`` preset uses the Dryden model of :mod:`.wind`). The regime is never
observed by a controller or a model: it is a hidden state of H. Each trial's chain has its own
generator (child of the trial's wind stream), so its switches do not depend on the batch; trials
start in a state drawn from the stationary distribution pi (pi Q = 0), or from ``initial``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ddbench.errors import ConfigError
from ddbench.sim.rng import child_rngs
from ddbench.sim.wind_model import WindModel


def rate_matrix(rates: Sequence[Sequence[float]], source: str = "rates") -> np.ndarray:
    """The generator Q (K, K) from a table of rates (1/s): off-diagonal entries >= 0; each diagonal
    entry 0 (then set to minus its row's sum) or already minus its row's off-diagonal sum."""
    R = np.asarray(rates, dtype=float)
    if R.ndim != 2 or R.shape[0] != R.shape[1] or R.shape[0] < 1:
        raise ConfigError(f"{source}: expected a square K x K table of rates (1/s), got shape {R.shape}")
    off = R - np.diag(np.diag(R))
    if (off < 0).any() or not np.isfinite(R).all():
        raise ConfigError(f"{source}: off-diagonal rates must be finite and >= 0 (1/s)")
    leave = off.sum(axis=1)
    d = np.diag(R)
    bad = ~((d == 0) | np.isclose(d, -leave, rtol=1e-9, atol=1e-12))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"{source}: diagonal entry {i} must be 0 or -(sum of row {i}'s rates) = {-leave[i]:g}, "
                          f"got {d[i]:g}")
    return off - np.diag(leave)


def stationary(Q: np.ndarray) -> np.ndarray:
    """pi with pi Q = 0, sum pi = 1 (least squares); ConfigError if it is not unique."""
    K = Q.shape[0]
    A = np.vstack([Q.T, np.ones((1, K))])
    b = np.r_[np.zeros(K), 1.0]
    pi, *_ = np.linalg.lstsq(A, b, rcond=None)
    if np.linalg.matrix_rank(Q) != K - 1 or (pi < -1e-12).any():
        raise ConfigError("rates: the chain has no unique stationary distribution (give 'initial')")
    pi = np.clip(pi, 0, None)
    return pi / pi.sum()


class MarkovChain:
    """Batched continuous-time Markov chain, sampled exactly (module doc). ``reset(rngs)`` then
    ``state_at(t)`` with non-decreasing t returns the (B,) states."""

    def __init__(self, Q: np.ndarray, initial: Sequence[float] | None = None):
        self.Q = np.asarray(Q, dtype=float)
        K = self.K = self.Q.shape[0]
        self.leave = -np.diag(self.Q)                               # q_i, 1/s
        off = self.Q + np.diag(self.leave)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.jump = np.where(self.leave[:, None] > 0, off / self.leave[:, None], 0.0)   # q_ij / q_i
        self.initial = stationary(self.Q) if initial is None else np.asarray(initial, float) / np.sum(initial)
        if self.initial.shape != (K,) or (self.initial < 0).any():
            raise ConfigError(f"initial: expected {K} non-negative probabilities")

    def mean_dwell(self) -> np.ndarray:
        """(K,) expected holding time 1/q_i (s); inf for an absorbing state."""
        with np.errstate(divide="ignore"):
            return 1.0 / self.leave

    def reset(self, rngs: Sequence[np.random.Generator]) -> None:
        self._g = child_rngs(rngs)
        self.state = np.array([g.choice(self.K, p=self.initial) for g in self._g])
        self.next_jump = np.array([self._hold(g, k, 0.0) for g, k in zip(self._g, self.state)])
        self.jumps = 0

    def _hold(self, g: np.random.Generator, k: int, t: float) -> float:
        q = self.leave[k]
        return t + g.exponential(1.0 / q) if q > 0 else np.inf

    def state_at(self, t: float) -> np.ndarray:
        due = np.flatnonzero(self.next_jump <= t)
        for b in due:                                  # rare: a switch is ~ q dt likely per step
            g, k, tj = self._g[b], int(self.state[b]), float(self.next_jump[b])
            while tj <= t:
                k = int(g.choice(self.K, p=self.jump[k]))
                tj = self._hold(g, k, tj)
                self.jumps += 1
            self.state[b], self.next_jump[b] = k, tj
        return self.state


class RegimeWind(WindModel):
    """w = means[k(t)] + turbulence(t, x), k(t) a hidden :class:`MarkovChain` (module doc)."""

    @property
    def uses_position(self) -> bool:
        return self.turbulence.uses_position

    def __init__(self, means: Sequence[Sequence[float]], rates: Sequence[Sequence[float]],
                 turbulence: WindModel, initial: Sequence[float] | None = None, source: str = "wind"):
        self.means = np.asarray(means, dtype=float)
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise ConfigError(f"{source}: means: expected K vectors [vx, vy, vz] (m/s)")
        Q = rate_matrix(rates, f"{source}: rates")
        if Q.shape[0] != len(self.means):
            raise ConfigError(f"{source}: rates is {Q.shape[0]} x {Q.shape[0]} but there are {len(self.means)} means")
        self.chain = MarkovChain(Q, initial)
        self.turbulence = turbulence

    def reset(self, rngs, dt):
        super().reset(rngs, dt)
        self.chain.reset(rngs)
        self.turbulence.reset(rngs, dt)

    def regime(self, t: float) -> np.ndarray:
        """(B,) the hidden regime at t (advances the chain like ``velocity``)."""
        return self.chain.state_at(t)

    def velocity(self, t, pos):
        return self.means[self.chain.state_at(t)] + self.turbulence.velocity(t, pos)
