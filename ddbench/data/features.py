"""Which per-step quantities a residual model is conditioned on (``cond``), and how many past steps.

A :class:`FeatureSpec` names features from :data:`FEATURES` and a history length k. Per row t of a
flight log the condition is

    cond_t = (f_t, f_{t-1}, …, f_{t-k}),   f_t = (feature_1,t, feature_2,t, …)   (rows before 0: zeros)

with the features in the order given. Available (units SI, frames as the flight log):

==========  ==============================================  =====
name        quantity                                         width
==========  ==============================================  =====
p           position, world                                  3
v           velocity, world                                  3
a           acceleration p̈ (estimated), world               3
u_prev      thrust force command u_{t-1}, world, N (0 at t=0)  3
q           attitude quaternion (w, x, y, z), body -> world  4
omega       body rates, rad/s                                3
motor       per-motor commands ``motor_0…`` (as logged)      n
==========  ==============================================  =====

The default is the paper's ζ_t = (p, ṗ, p̈) and u_{t−1} with no history: 12 numbers, exactly the
condition every model saw before this option existed (:data:`DEFAULT`). Models read the width from
the dataset (``cond.shape[1]``) and record the spec in their checkpoint (``model.json``:
``features``, ``cond_dim``). Closed-loop flights build the default condition only, so a model
trained on other features is for ``eval prediction`` (a clear error in ``fly``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ddbench.errors import DataError, UserError

FEATURES = ("p", "v", "a", "u_prev", "q", "omega", "motor")
DEFAULT = ("p", "v", "a", "u_prev")
MAX_HISTORY = 64


@dataclass(frozen=True)
class FeatureSpec:
    names: tuple[str, ...] = DEFAULT
    history: int = 0

    def __post_init__(self):
        names = tuple(self.names)
        bad = [n for n in names if n not in FEATURES]
        if bad or not names:
            raise UserError(f"features: unknown {', '.join(map(repr, bad))}; expected some of {', '.join(FEATURES)}"
                            if bad else f"features: give at least one of {', '.join(FEATURES)}")
        if len(set(names)) != len(names):
            raise UserError(f"features: {', '.join(names)} names one twice")
        if not (0 <= int(self.history) <= MAX_HISTORY):
            raise UserError(f"features: history must be 0…{MAX_HISTORY} steps (got {self.history})")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "history", int(self.history))

    @property
    def is_default(self) -> bool:
        return self.names == DEFAULT and self.history == 0

    def to_dict(self) -> dict[str, Any]:
        return {"names": list(self.names), "history": self.history}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> FeatureSpec:
        if d is None:
            return cls()
        return cls(tuple(d.get("names", DEFAULT)), int(d.get("history", 0)))

    @classmethod
    def parse(cls, names: str | list[str] | None = None, history: int | None = None) -> FeatureSpec:
        """From a CLI list ``"v,q,motor"`` (or a list) and a history length (None: defaults)."""
        if isinstance(names, str):
            names = [n.strip() for n in names.split(",") if n.strip()]
        return cls(tuple(names) if names else DEFAULT, 0 if history is None else history)

    def u_prev_slice(self) -> slice | None:
        """Columns of u_{t-1} at the current step in ``cond`` (None if not a feature); p, v, a, u_prev
        and omega are 3 wide, q 4; a motor feature before it makes the offset log-dependent."""
        off = 0
        for n in self.names:
            if n == "u_prev":
                return slice(off, off + 3)
            if n == "motor":
                return None
            off += 4 if n == "q" else 3
        return None


    def slice_of(self, name: str, cond_dim: int) -> slice | None:
        """Columns of feature ``name`` at the current step (the first block) in a condition of width
        ``cond_dim`` (None if not a feature); a motor feature's width is what the other features leave
        of one step, cond_dim / (history + 1)."""
        if name not in self.names:
            return None
        step = cond_dim // (self.history + 1)
        fixed = {n: 4 if n == "q" else 3 for n in FEATURES if n != "motor"}
        widths = {n: fixed.get(n, step - sum(fixed[m] for m in self.names if m != "motor")) for n in self.names}
        off = 0
        for n in self.names:
            if n == name:
                return slice(off, off + widths[n])
            off += widths[n]
        return None


def motor_columns(log) -> list[str]:
    cols = [c for c in log.df.columns if c.startswith("motor_") and c[6:].isdigit()]
    return sorted(cols, key=lambda c: int(c[6:]))


def step_features(log, spec: FeatureSpec, source: str = "flight") -> np.ndarray:
    """(T, w) the features f_t of every row, in the order of ``spec.names``."""
    parts = []
    for n in spec.names:
        if n == "q":
            parts.append(log.q)
        elif n == "motor":
            cols = motor_columns(log)
            if not cols:
                raise DataError(f"{source}: feature 'motor' needs per-motor columns motor_0, motor_1, … "
                                "(imported with a [motor] mapping table or motor_polynomial thrust)")
            parts.append(log.df[cols].to_numpy(dtype=float))
        else:
            parts.append(log.vec(n))
    return np.concatenate(parts, axis=1)


def feature_matrix(log, spec: FeatureSpec | None = None, source: str = "flight") -> np.ndarray:
    """(T, w·(k+1)) conditions cond_t = (f_t, f_{t-1}, …, f_{t-k}) of every row (module doc)."""
    spec = spec or FeatureSpec()
    f = step_features(log, spec, source)
    if spec.history == 0:
        return f
    out = np.zeros((len(f), f.shape[1] * (spec.history + 1)))
    w = f.shape[1]
    for j in range(spec.history + 1):
        out[j:, j * w:(j + 1) * w] = f[: len(f) - j]
    return out
