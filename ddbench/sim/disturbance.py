"""Small stages: wind sampling, the per-trial thrust scale, command delay and force impulses."""

from __future__ import annotations

import numpy as np

from ddbench.sim.rng import NoiseBuffer
from ddbench.sim.scenario import ImpulseSpec
from ddbench.sim.stage import Stage, StepState
from ddbench.sim.wind import WindModel


class WindStage(Stage):
    """st.wind = w(t, p): the air velocity at the CoM (m/s, world)."""

    name = "wind"

    def __init__(self, wind: WindModel):
        self.model = wind

    def __call__(self, st: StepState) -> None:
        st.wind = self.model.velocity(st.t, st.p)

    def sequence(self, times: np.ndarray, st: StepState) -> np.ndarray:
        """The winds that calls at ``times`` (one outer period's physics steps) would set, stacked
        (len(times), B, 3), or (1, B, 3) when constant; leaves ``st.wind`` as the last call would.
        Only for a model that does not read the position (``uses_position``): the physics steps
        would change it."""
        m = self.model
        if m.constant_in_time:
            w = m.velocity(float(times[-1]), st.p)
            st.wind = w
            if w.shape != st.p.shape:
                w = np.broadcast_to(w, st.p.shape)
            return np.ascontiguousarray(w, dtype=float)[None]
        out = np.empty((len(times),) + st.p.shape)
        for i, t in enumerate(times):
            out[i] = w = m.velocity(float(t), st.p)
        st.wind = w
        return out


class ThrustScaleStage(Stage):
    """Thrust scale s_b(t) = s0_b * max(1 - sag * t, floor) * prod_f f.at(t): motor health x air
    density x linear battery sag x the hidden factors (:mod:`~ddbench.sim.hidden`: battery discharge
    curve (B or 1, 1), rotor loss (B, n) -> the scale becomes per rotor)."""

    name = "thrust_scale"

    def __init__(self, scale0: np.ndarray, sag_per_s: float = 0.0, floor: float = 0.7, factors=()):
        self.s0 = np.asarray(scale0, float)[:, None]
        self.sag, self.floor = float(sag_per_s), float(floor)
        self.factors = tuple(factors)
        self._varies = self.sag > 0 or bool(self.factors)

    def reset(self, st, rngs):
        st.thrust_scale = self.scale_at(0.0) if self.factors else self.s0.copy()

    def scale_at(self, t: float) -> np.ndarray:
        s = self.s0 * max(1.0 - self.sag * t, self.floor)
        for f in self.factors:
            s = s * f.at(t)
        return s

    def __call__(self, st: StepState) -> None:
        if self._varies:
            st.thrust_scale = self.scale_at(st.t)

    def sequence(self, times: np.ndarray, st: StepState) -> np.ndarray:
        """The scales that calls at ``times`` would set, stacked (len(times), *shape), or (1, *shape)
        when constant; leaves ``st.thrust_scale`` as the last call would."""
        if not self._varies:
            return np.ascontiguousarray(st.thrust_scale, dtype=float)[None]
        if self.factors:                     # the same element-wise operations as scale_at, for all times at once
            out = self.s0[None] * np.maximum(1.0 - self.sag * np.asarray(times, float), self.floor)[:, None, None]
            for f in self.factors:
                out = out * f.at(times)
            st.thrust_scale = out[-1].copy()
            return out
        out = np.stack([self.scale_at(float(t)) for t in times])
        st.thrust_scale = out[-1].copy()
        return out


class CommandDelayStage(Stage):
    """Ring buffer: the inner loop receives the outer command issued ``steps`` physics steps ago."""

    name = "command_delay"

    def __init__(self, steps: int, thrust0: np.ndarray, q0: np.ndarray):
        self.n = int(steps) + 1
        self.T = np.repeat(np.asarray(thrust0, float)[None], self.n, axis=0)
        self.Q = np.repeat(np.asarray(q0, float)[None], self.n, axis=0)
        self.cur_T, self.cur_Q = self.T[0].copy(), self.Q[0].copy()
        self.i = 0

    def hold(self, thrust: np.ndarray, q: np.ndarray) -> None:
        self.cur_T, self.cur_Q = np.array(thrust, float), np.array(q, float)

    def __call__(self, st: StepState) -> None:
        if self.n == 1:
            st.cmd_thrust, st.cmd_q = self.cur_T, self.cur_Q
            return
        self.T[self.i], self.Q[self.i] = self.cur_T, self.cur_Q
        self.i = (self.i + 1) % self.n
        st.cmd_thrust, st.cmd_q = self.T[self.i], self.Q[self.i]   # oldest entry: steps ago

    def sequence(self, nsub: int, st: StepState) -> tuple[np.ndarray, np.ndarray]:
        """What ``nsub`` calls would hand the inner loop, stacked: thrust (nsub, B) and attitude
        (nsub, B, 4) — or (1, …) when constant — with the ring buffer advanced as they would.

        Call s (0-based) writes slot (i + s) mod n and reads slot (i + s + 1) mod n, which holds
        this period's command if some call s' <= s wrote it, i.e. if s + 1 - n >= 0, else what the
        ring held before."""
        if self.n == 1:
            st.cmd_thrust, st.cmd_q = self.cur_T, self.cur_Q
            return np.ascontiguousarray(self.cur_T)[None], np.ascontiguousarray(self.cur_Q)[None]
        s = np.arange(nsub)
        read = (self.i + 1 + s) % self.n
        new = s + 1 - self.n >= 0
        T = np.where(new[:, None], self.cur_T[None], self.T[read])
        Q = np.where(new[:, None, None], self.cur_Q[None], self.Q[read])
        written = np.unique((self.i + s) % self.n)
        self.T[written], self.Q[written] = self.cur_T, self.cur_Q
        self.i = (self.i + nsub) % self.n
        st.cmd_thrust, st.cmd_q = self.T[self.i], self.Q[self.i]
        return T, Q


class ImpulseStage(Stage):
    """Poisson force impulses: each step a trial starts one with probability rate*dt; it holds
    f = clip(scale * X, +-max_force) (world N, X per axis Student-t(dof) or Cauchy) for ``duration``."""

    name = "impulses"

    def __init__(self, spec: ImpulseSpec, dt: float, rngs):
        self.spec = spec
        self.on = spec.rate > 0
        self.p = spec.rate * dt
        self.hold_steps = max(1, round(spec.duration / dt))
        if self.on:
            heavy = (lambda g, n: g.standard_t(spec.dof, n)) if spec.distribution == "student-t" \
                else (lambda g, n: g.standard_cauchy(n))
            self.buf = NoiseBuffer(rngs, 4, lambda g, shape: np.column_stack([g.random(shape[0]),
                                                                              heavy(g, (shape[0], 3))]))

    def reset(self, st, rngs):
        self.left = np.zeros(st.batch, dtype=int)
        self.f = np.zeros((st.batch, 3))

    def __call__(self, st: StepState) -> None:
        if not self.on:
            return
        d = self.buf.next()
        start = (d[:, 0] < self.p) & (self.left == 0)
        if start.any():
            self.f[start] = np.clip(self.spec.scale * d[start, 1:], -self.spec.max_force, self.spec.max_force)
            self.left[start] = self.hold_steps
        active = self.left > 0
        st.force_ext = np.where(active[:, None], self.f, 0.0)
        self.left = np.maximum(self.left - 1, 0)
