"""Synthetic flights and datasets for model tests and the model contract (fast, no simulator).

Each flight follows a smooth random trajectory p(t) = Σ_k A_k sin(ω_k t + φ_k) per axis (m), with
analytic v, a; the command is u = m̄ (a − g_v) (N, m̄ = 1 kg, g_v = [0, 0, −g]) and u_prev is u one
step (1/30 s) earlier (zero at the first step). The residual H (N) is chosen by ``residual``:

* ``"smooth"``:  H = −0.8·v + 0.3·tanh(u_prev − m̄·[0,0,g]) + [0, 0, −0.5] + noise(σ = 0.02)
  — a learnable function of (v, u_prev) plus a constant offset (so the mean predictor beats zero).
* ``"bimodal"``: H = [0, 0, ±A] with the sign an i.i.d. hidden coin flip per step (p = 0.5),
  A = ``mode_sep``/2, plus noise — not a function of the condition at all; its conditional mean is
  the mixture mean 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ddbench import GRAVITY, OUTER_RATE_HZ
from ddbench.data.dataset import SequenceDataset
from ddbench.data.flightlog import FlightLog

DT = 1.0 / OUTER_RATE_HZ


def synthetic_flight(rng: np.random.Generator, steps: int = 240, residual: str = "smooth",
                     mode_sep: float = 2.0, noise: float = 0.02, name: str = "synthetic") -> FlightLog:
    t = np.arange(steps) * DT
    amp = rng.uniform(0.3, 1.5, size=(3, 3))        # (harmonic, axis), m
    om = rng.uniform(0.4, 2.0, size=(3, 3))         # rad/s
    ph = rng.uniform(0, 2 * np.pi, size=(3, 3))
    arg = om[None] * t[:, None, None] + ph[None]    # (T, k, axis)
    p = np.sum(amp * np.sin(arg), axis=1)
    v = np.sum(amp * om * np.cos(arg), axis=1)
    a = np.sum(-amp * om ** 2 * np.sin(arg), axis=1)
    g_v = np.array([0.0, 0.0, -GRAVITY])
    u = a - g_v                                     # m̄ = 1 kg
    u_prev = np.vstack([np.zeros((1, 3)), u[:-1]])
    eps = noise * rng.standard_normal((steps, 3))
    if residual == "smooth":
        H = -0.8 * v + 0.3 * np.tanh(u_prev + g_v) + np.array([0.0, 0.0, -0.5]) + eps
    elif residual == "bimodal":
        sign = np.where(rng.random(steps) < 0.5, -1.0, 1.0)
        H = np.zeros((steps, 3)) + eps
        H[:, 2] += sign * mode_sep / 2
    else:
        raise ValueError(f"unknown synthetic residual {residual!r}")
    q = np.tile([1.0, 0.0, 0.0, 0.0], (steps, 1))
    zeros = np.zeros((steps, 3))
    return FlightLog.from_arrays(t, {"name": name, "m_bar": 1.0}, p=p, v=v, a=a, q=q, omega=zeros,
                                 u=u, u_prev=u_prev, H=H, ref_p=p, ref_v=v, ref_a=a)


def synthetic_logs(n_flights: int = 8, steps: int = 240, seed: int = 0, **kw) -> list[FlightLog]:
    rng = np.random.default_rng(seed)
    return [synthetic_flight(rng, steps, name=f"synthetic-{i}", **kw) for i in range(n_flights)]


def synthetic_logs_dir(directory, n_flights: int = 8, steps: int = 240, seed: int = 0, **kw):
    """:func:`synthetic_logs` saved as ``f{i}.parquet`` in ``directory`` (a flight-log folder); returns it."""

    directory = Path(directory)
    for i, log in enumerate(synthetic_logs(n_flights, steps, seed, **kw)):
        log.save(directory / f"f{i}.parquet")
    return directory


def synthetic_dataset(n_flights: int = 8, steps: int = 240, horizon: int = 16, context: int = 20,
                      seed: int = 0, val_fraction: float = 0.25, **kw) -> SequenceDataset:
    """A SequenceDataset cut from :func:`synthetic_logs` (split by flight, like real data)."""
    return SequenceDataset.from_logs(synthetic_logs(n_flights, steps, seed, **kw), horizon=horizon,
                                     context=context, val_fraction=val_fraction, seed=seed)
