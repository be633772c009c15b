"""Wind as an air velocity field w(t, x) (m/s, world ENU). It is not a force: it enters the
aerodynamics through the air-relative velocity v - w (REFERENCE §2.3).

Every model is batched: ``reset(rngs, dt)`` gives it one generator per trial and the physics step,
then ``velocity(t, pos)`` with ``pos`` (B, 3) returns (B, 3), called once per physics step with
increasing t (stochastic models advance their state by one step per call).

Models: constant, sinusoid, step (piecewise constant), 1-cos gust, Dryden turbulence, fan jet,
tunnel (a fan array's uniform stream, optionally modulated, with Dryden turbulence), sum (composition), markov (regime switching), hmm (a hidden continuous-time chain over mean winds
with turbulence on top, :mod:`.regimes`). ``make_wind(spec)`` takes a preset name, a dict /
TOML table (``{type = "constant", velocity = [5, 0, 0]}``) or a WindModel.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import scipy.linalg
from pydantic import Field, PositiveFloat
from pydantic import NonNegativeFloat as NonNegFloat

from ddbench import registry
from ddbench.config import StrictModel, validate
from ddbench.errors import ConfigError, UserError
from ddbench.sim.regimes import RegimeWind
from ddbench.sim.rng import NoiseBuffer, child_rngs
from ddbench.sim.wind_model import WindModel  # noqa: F401 (the interface, importable from here too)

Vec3 = tuple[float, float, float]
FT = 0.3048  # m per foot


class ConstantWind(WindModel):
    """w = w0."""

    uses_position = False
    constant_in_time = True

    def __init__(self, velocity: Vec3):
        self.w0 = np.asarray(velocity, dtype=float)
        self._w = self.w0[None, :]

    def reset(self, rngs, dt):
        super().reset(rngs, dt)
        self._w = np.tile(self.w0, (self.batch, 1))

    def velocity(self, t, pos):
        return self._w if self._w.shape == pos.shape else np.broadcast_to(self.w0, pos.shape)


class SinusoidWind(WindModel):
    """w_j(t) = mean_j + A_j sin(2 pi f_j (t + phase_j)) per axis j (A m/s, f Hz, phase s)."""

    uses_position = False

    def __init__(self, amplitude: Vec3, frequency: Vec3, phase: Vec3 = (0, 0, 0), mean: Vec3 = (0, 0, 0)):
        self.A, self.f = np.asarray(amplitude, float), np.asarray(frequency, float)
        self.ph, self.mean = np.asarray(phase, float), np.asarray(mean, float)

    def velocity(self, t, pos):
        return np.broadcast_to(self.mean + self.A * np.sin(2 * np.pi * self.f * (t + self.ph)), pos.shape)


class StepWind(WindModel):
    """Piecewise constant: w = values[k] for times[k] <= t < times[k+1]; zero before times[0]."""

    uses_position = False

    def __init__(self, times: Sequence[float], values: Sequence[Vec3]):
        if len(times) != len(values) or not len(times):
            raise ConfigError("wind step: 'times' and 'values' must be non-empty and of equal length")
        if list(times) != sorted(times):
            raise ConfigError("wind step: 'times' must be increasing")
        self.times = np.asarray(times, float)
        self.values = np.vstack([np.zeros(3), np.asarray(values, float)])

    def velocity(self, t, pos):
        k = int(np.searchsorted(self.times, t, side="right"))
        return np.broadcast_to(self.values[k], pos.shape)


class GustWind(WindModel):
    """1-cos gust: w = mean + (W/2)(1 - cos(2 pi (t - t0)/d)) for t0 <= t <= t0 + d, W (3,) m/s peak."""

    uses_position = False

    def __init__(self, amplitude: Vec3, start: float, duration: float, mean: Vec3 = (0, 0, 0)):
        self.W, self.t0, self.d = np.asarray(amplitude, float), float(start), float(duration)
        self.mean = np.asarray(mean, float)

    def velocity(self, t, pos):
        s = t - self.t0
        g = 0.5 * (1 - np.cos(2 * np.pi * s / self.d)) if 0.0 <= s <= self.d else 0.0
        return np.broadcast_to(self.mean + g * self.W, pos.shape)


def dryden_parameters(w20: float, altitude: float) -> dict[str, float]:
    """Low-altitude MIL-HDBK-1797 Dryden intensities (m/s) and scale lengths (m).

    h in ft: L_u = 2 L_v = h/(0.177 + 0.000823 h)^1.2, 2 L_w = h;
    sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w/(0.177 + 0.000823 h)^0.4.
    """
    h = altitude / FT
    base = 0.177 + 0.000823 * h
    Lu = h / base**1.2 * FT
    sw = 0.1 * w20
    su = sw / base**0.4
    return {"sigma_u": su, "sigma_v": su, "sigma_w": sw, "L_u": Lu, "L_v": Lu / 2, "L_w": altitude / 2}


def tf2ss(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the controller canonical form of a proper single-output transfer function num(s)/den(s)
    with a strictly lower-order numerator: den normalised to a monic polynomial, A = [−den[1:]; I],
    B = e₁, C = num padded to len(den), its first entry removed (D = 0). The same operations, in the same
    order, as ``scipy.signal.tf2ss`` (a test checks the bits), without importing scipy.signal (0.9 s at
    every process start)."""
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=float)), "f")
    num = np.atleast_1d(np.asarray(num, dtype=float)) / den[0]
    den = den / den[0]
    K, M = len(den), len(num)
    if not 0 < M < K:
        raise ValueError(f"tf2ss: need 0 < len(num) < len(den) (strictly proper), got {M} and {K}")
    num = np.hstack((np.zeros(K - M), num))[None, :]
    A = np.r_[-np.array([den[1:]]), np.eye(K - 2, K - 1)]
    B = np.eye(K - 1, 1)
    C = num[:, 1:] - np.outer(num[:, 0], den[1:])
    return A, B, C


class DrydenWind(WindModel):
    """Dryden turbulence about a mean wind, axes (u along the mean wind heading, v lateral, w up).

    Shaping filters (MIL-F-8785C / MIL-HDBK-1797), V = max(|mean|, v_floor) m/s:
        H_u(s) = sigma_u sqrt(2 L_u/(pi V)) / (1 + (L_u/V) s)
        H_v(s) = sigma_v sqrt(2 L_v/(pi V)) (1 + 2 sqrt(3) (L_v/V) s)/(1 + 2 (L_v/V) s)^2   (same for w)
    normalised so that int_0^inf |H|^2 dw = sigma^2. Driven by continuous white noise of intensity pi
    (two-sided PSD pi), the output variance is exactly sigma^2. The filter is discretised exactly
    (Van Loan: A_d = e^{A dt}, Q_d = int_0^dt e^{As} B pi B^T e^{A^T s} ds), so the sample sigma matches
    the spec at any dt; for dt -> 0 this is the "N(0,1) sqrt(pi/dt)" drive (REFERENCE §2.4). The
    state starts from the stationary covariance (no transient).
    """

    uses_position = False

    def __init__(self, sigma: Vec3, length: Vec3, mean: Vec3 = (0, 0, 0), v_floor: float = 1.0):
        self.sigma = np.asarray(sigma, float)
        self.length = np.asarray(length, float)
        self.mean = np.asarray(mean, float)
        self.V = max(float(np.linalg.norm(self.mean)), v_floor)
        heading = np.arctan2(self.mean[1], self.mean[0]) if np.linalg.norm(self.mean[:2]) > 0 else 0.0
        c, s = np.cos(heading), np.sin(heading)
        self.axes = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # columns: u, v, w in world

    def transfer_functions(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(num, den) in s for the u, v, w shaping filters."""
        V = self.V
        su, sv, sw = self.sigma
        Lu, Lv, Lw = self.length
        out = [(np.array([su * np.sqrt(2 * Lu / (np.pi * V))]), np.array([Lu / V, 1.0]))]
        for sg, L in ((sv, Lv), (sw, Lw)):
            T = 2 * L / V
            k = sg * np.sqrt(2 * L / (np.pi * V))
            out.append((k * np.array([np.sqrt(3) * T, 1.0]), np.array([T * T, 2 * T, 1.0])))
        return out

    def reset(self, rngs, dt):
        super().reset(rngs, dt)
        blocks_A, blocks_B, blocks_C = [], [], []
        for num, den in self.transfer_functions():
            A, B, C = tf2ss(num, den)
            blocks_A.append(A), blocks_B.append(B), blocks_C.append(C)
        A = scipy.linalg.block_diag(*blocks_A)
        Bm = scipy.linalg.block_diag(*blocks_B)
        C = scipy.linalg.block_diag(*blocks_C)
        n = A.shape[0]
        # Van Loan: expm([[-A, B q B^T], [0, A^T]] dt) = [[., Ad^-1 Qd], [0, Ad^T]]
        M = np.zeros((2 * n, 2 * n))
        M[:n, :n] = -A
        M[:n, n:] = Bm @ (np.pi * np.eye(3)) @ Bm.T
        M[n:, n:] = A.T
        E = scipy.linalg.expm(M * dt)
        Ad = E[n:, n:].T
        Qd = Ad @ E[:n, n:]
        Qd = 0.5 * (Qd + Qd.T)
        P = scipy.linalg.solve_discrete_lyapunov(Ad, Qd)
        self._AdT = Ad.T.copy()
        self._LqT = _psd_sqrt(Qd).T.copy()
        self._CT = (self.axes @ C).T.copy()  # state -> world wind
        self.state_cov = P
        rngs = child_rngs(rngs)
        L0 = _psd_sqrt(P)
        self._x = np.stack([L0 @ g.standard_normal(n) for g in rngs])
        self._noise = NoiseBuffer(rngs, n)
        self._t_last = None

    def velocity(self, t, pos):
        if self._t_last is not None and t > self._t_last:
            self._x = self._x @ self._AdT + self._noise.next() @ self._LqT
        self._t_last = t
        return self.mean + self._x @ self._CT


def _psd_sqrt(P: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    return V * np.sqrt(np.clip(w, 0, None))


class FanWind(WindModel):
    """A fan's jet: axial speed U(s) = U0 r0/b(s) exp(-rho^2/(2 b(s)^2)), b(s) = r0 + k s, along the unit
    direction d from ``origin``; s = (x - o).d > 0 the distance downstream, rho the radial distance.
    Zero upstream of the fan. (A Gaussian-profile round jet whose centreline speed decays as 1/b.)
    """

    def __init__(self, origin: Vec3, direction: Vec3, speed: float, radius: float = 0.3, spread: float = 0.1):
        self.o = np.asarray(origin, float)
        d = np.asarray(direction, float)
        self.d = d / np.linalg.norm(d)
        self.U0, self.r0, self.k = float(speed), float(radius), float(spread)

    def velocity(self, t, pos):
        rel = pos - self.o
        s = rel @ self.d
        rho2 = np.einsum("bi,bi->b", rel, rel) - s * s
        b = self.r0 + self.k * np.clip(s, 0, None)
        U = np.where(s > 0, self.U0 * self.r0 / b * np.exp(-rho2 / (2 * b * b)), 0.0)
        return U[:, None] * self.d


class SumWind(WindModel):
    """w = sum of the parts' velocities."""

    @property
    def uses_position(self) -> bool:
        return any(p.uses_position for p in self.parts)

    def __init__(self, parts: Sequence[WindModel]):
        self.parts = list(parts)

    def reset(self, rngs, dt):
        super().reset(rngs, dt)
        for p in self.parts:
            p.reset(rngs, dt)

    def velocity(self, t, pos):
        out = np.zeros(pos.shape)
        for p in self.parts:
            out = out + p.velocity(t, pos)
        return out


class MarkovWind(WindModel):
    """Regime-switching wind: each trial is in one of K regimes (each a wind model); every step it
    leaves its regime with probability dt/mean_dwell for a uniformly chosen other one. Trials start
    in a regime drawn uniformly. w = regime_k(t, x)."""

    @property
    def uses_position(self) -> bool:
        return any(p.uses_position for p in self.regimes)

    def __init__(self, regimes: Sequence[WindModel], mean_dwell: float):
        self.regimes = list(regimes)
        self.dwell = float(mean_dwell)

    def reset(self, rngs, dt):
        super().reset(rngs, dt)
        for r in self.regimes:
            r.reset(rngs, dt)
        rngs = child_rngs(rngs)
        K = len(self.regimes)
        self.k = np.array([g.integers(K) for g in rngs])
        self._u = NoiseBuffer(rngs, 2, lambda g, shape: g.random(shape))
        self._p = dt / self.dwell
        self._t_last = None

    def velocity(self, t, pos):
        K = len(self.regimes)
        if self._t_last is not None and t > self._t_last and K > 1:
            u = self._u.next()
            switch = u[:, 0] < self._p
            if switch.any():
                jump = 1 + np.floor(u[:, 1] * (K - 1)).astype(int)
                self.k = np.where(switch, (self.k + jump) % K, self.k)
        self._t_last = t
        vals = np.stack([r.velocity(t, pos) for r in self.regimes])  # (K, B, 3)
        return vals[self.k, np.arange(pos.shape[0])]


# ---- specs ----------------------------------------------------------------------------------
class _ConstantSpec(StrictModel):
    type: Literal["constant"]
    velocity: Vec3


class _SinusoidSpec(StrictModel):
    type: Literal["sinusoid"]
    amplitude: Vec3
    frequency: Vec3
    phase: Vec3 = (0.0, 0.0, 0.0)
    mean: Vec3 = (0.0, 0.0, 0.0)


class _StepSpec(StrictModel):
    type: Literal["step"]
    times: list[float]
    values: list[Vec3]


class _GustSpec(StrictModel):
    type: Literal["gust"]
    amplitude: Vec3
    start: float = Field(ge=0)
    duration: PositiveFloat
    mean: Vec3 = (0.0, 0.0, 0.0)


class _DrydenSpec(StrictModel):
    type: Literal["dryden"]
    w20: float | None = Field(default=None, ge=0)   # m/s wind speed at 20 ft -> MIL-HDBK-1797 sigmas
    altitude: PositiveFloat = 2.0                     # m, for the scale lengths
    sigma: Vec3 | None = None                         # m/s (u, v, w): overrides w20
    length: Vec3 | None = None                        # m (L_u, L_v, L_w): overrides altitude
    mean: Vec3 = (0.0, 0.0, 0.0)
    v_floor: PositiveFloat = 1.0


class _FanSpec(StrictModel):
    type: Literal["fan"]
    origin: Vec3
    direction: Vec3
    speed: float = Field(ge=0)
    radius: PositiveFloat = 0.3
    spread: float = Field(default=0.1, ge=0)


class _TunnelSpec(StrictModel):
    """A wind tunnel's (fan array's) uniform stream along the unit ``direction`` d:

        w(t) = U (1 + m sin(2 pi f t)) d + w_turb(t),

    U = ``speed`` (m/s), m = ``modulation`` (fraction, 0 <= m < 1), f = ``modulation_hz``; w_turb is
    Dryden turbulence (:class:`DrydenWind`, axes along d) with sigma_i = I_i U (``intensity``, per axis
    along, across, vertical) and scale lengths ``length`` (m), evaluated at V = max(U, v_floor)."""

    type: Literal["tunnel"]
    speed: float = Field(ge=0, description="mean stream speed, m/s")
    direction: Vec3 = (1.0, 0.0, 0.0)
    intensity: tuple[NonNegFloat, NonNegFloat, NonNegFloat] = (0.0, 0.0, 0.0)
    length: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.0, 1.0, 1.0)
    modulation: float = Field(0.0, ge=0, lt=1)
    modulation_hz: float = Field(0.0, ge=0)
    v_floor: PositiveFloat = 1.0


class _SumSpec(StrictModel):
    type: Literal["sum"]
    parts: list[Any]


class _MarkovSpec(StrictModel):
    type: Literal["markov"]
    regimes: list[Any] = Field(min_length=1)
    mean_dwell: PositiveFloat


class _HmmSpec(StrictModel):
    """Hidden regime wind (:class:`~ddbench.sim.regimes.RegimeWind`)."""

    type: Literal["hmm"]
    means: list[Vec3] = Field(min_length=1)          # m/s, one mean wind per regime
    rates: list[list[float]]                         # 1/s, K x K, off-diagonal q_ij
    turbulence: Any = None                           # a wind spec added on top (None: none)
    initial: list[float] | None = None               # regime probabilities at t = 0 (default stationary)


_SPECS = {"constant": _ConstantSpec, "sinusoid": _SinusoidSpec, "step": _StepSpec, "gust": _GustSpec,
          "dryden": _DrydenSpec, "fan": _FanSpec, "tunnel": _TunnelSpec, "sum": _SumSpec, "markov": _MarkovSpec,
          "hmm": _HmmSpec}

#: named presets (each a spec table)
PRESETS: dict[str, dict[str, Any]] = {
    "none": {"type": "constant", "velocity": [0.0, 0.0, 0.0]},
    "constant-5": {"type": "constant", "velocity": [5.0, 0.0, 0.0]},
    "breeze": {"type": "sum", "parts": [
        {"type": "constant", "velocity": [2.0, 0.0, 0.0]},
        {"type": "sinusoid", "amplitude": [0.5, 0.3, 0.0], "frequency": [0.1, 0.17, 0.0]}]},
    "gusty": {"type": "sum", "parts": [
        {"type": "constant", "velocity": [2.0, 0.0, 0.0]},
        {"type": "gust", "amplitude": [3.0, 1.0, 0.0], "start": 5.0, "duration": 2.0},
        {"type": "gust", "amplitude": [-2.0, 2.0, 0.0], "start": 15.0, "duration": 3.0}]},
    # W20 = 15 kn (light) and 30 kn (moderate) at h = 2 m, with a mean wind
    "dryden-light": {"type": "dryden", "w20": 7.7, "altitude": 2.0, "mean": [2.0, 0.0, 0.0]},
    "dryden-moderate": {"type": "dryden", "w20": 15.4, "altitude": 2.0, "mean": [4.0, 0.0, 0.0]},
    # tasks/agile.toml's windy variant: 6 and 12 m/s mean wind along +x with light Dryden turbulence
    "dryden-mean-6": {"type": "dryden", "w20": 7.7, "altitude": 2.0, "mean": [6.0, 0.0, 0.0]},
    "dryden-mean-12": {"type": "dryden", "w20": 7.7, "altitude": 2.0, "mean": [12.0, 0.0, 0.0]},
    # two fans like the paper's hardware set-up: jets crossing the flight area at about 0.8 m
    "fan": {"type": "sum", "parts": [
        {"type": "fan", "origin": [-2.0, 0.0, 0.8], "direction": [1.0, 0.0, 0.0], "speed": 5.0,
         "radius": 0.3, "spread": 0.1},
        {"type": "fan", "origin": [0.0, -2.0, 0.8], "direction": [0.0, 1.0, 0.0], "speed": 4.0,
         "radius": 0.3, "spread": 0.1}]},
    # a hidden chain over three mean winds (light east, strong east, moderate north), mean dwell
    # 1/q_i = 5, 4 and 4 s, with light Dryden turbulence (W20 = 15 kn, time scales at 3 m/s) on top
    "hmm-regimes": {"type": "hmm",
                    "means": [[1.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0]],
                    "rates": [[0.0, 0.1, 0.1], [0.2, 0.0, 0.05], [0.15, 0.1, 0.0]],
                    "turbulence": {"type": "dryden", "w20": 7.7, "altitude": 2.0, "v_floor": 3.0}},
}


def tunnel_wind(s: _TunnelSpec) -> WindModel:
    """The :class:`_TunnelSpec` stream as a sum of a (modulated) uniform stream and Dryden turbulence."""
    d = np.asarray(s.direction, float)
    n = np.linalg.norm(d)
    if not n > 0:
        raise ConfigError("tunnel wind: direction must be a non-zero vector")
    d = d / n
    mean = s.speed * d
    sigma = tuple(float(i) * s.speed for i in s.intensity)
    # the turbulence carries the mean stream (its u axis is along the mean wind's heading)
    base: WindModel = DrydenWind(sigma, s.length, tuple(mean), s.v_floor) if any(sigma) else ConstantWind(tuple(mean))
    if s.modulation > 0 and s.modulation_hz > 0:
        return SumWind([base, SinusoidWind(tuple(s.modulation * mean), (s.modulation_hz,) * 3)])
    return base


def builtin_winds() -> dict[str, dict[str, Any]]:
    """The wind presets by name: the built-ins of ``registry.winds``."""
    return PRESETS


def make_wind(spec: str | dict | WindModel | None, source: str = "wind") -> WindModel:
    """A WindModel from a preset name, a spec table or a model (returned as is). None = still air."""
    if spec is None:
        return ConstantWind((0.0, 0.0, 0.0))
    if isinstance(spec, WindModel):
        return spec
    if isinstance(spec, str):
        if spec not in registry.winds:
            raise UserError(f"unknown wind '{spec}'; known winds: {', '.join(registry.winds.names())}")
        obj = registry.winds.get(spec)
        src = f"wind preset '{spec}'" if registry.winds.is_builtin(spec) else source
        return make_wind(obj() if callable(obj) and not isinstance(obj, dict) else obj, src)
    if not isinstance(spec, dict):
        raise ConfigError(f"{source}: expected a wind name or a table with 'type', got {type(spec).__name__}")
    kind = spec.get("type")
    if kind not in _SPECS:
        raise ConfigError(f"{source}: type: unknown wind type {kind!r}; expected one of {', '.join(_SPECS)}")
    s = validate(_SPECS[kind], spec, source)
    if kind == "constant":
        return ConstantWind(s.velocity)
    if kind == "sinusoid":
        return SinusoidWind(s.amplitude, s.frequency, s.phase, s.mean)
    if kind == "step":
        return StepWind(s.times, s.values)
    if kind == "gust":
        return GustWind(s.amplitude, s.start, s.duration, s.mean)
    if kind == "dryden":
        if s.sigma is None and s.w20 is None:
            raise ConfigError(f"{source}: dryden needs 'w20' or 'sigma'")
        par = dryden_parameters(s.w20 or 0.0, s.altitude)
        sigma = s.sigma or (par["sigma_u"], par["sigma_v"], par["sigma_w"])
        length = s.length or (par["L_u"], par["L_v"], par["L_w"])
        return DrydenWind(sigma, length, s.mean, s.v_floor)
    if kind == "fan":
        return FanWind(s.origin, s.direction, s.speed, s.radius, s.spread)
    if kind == "tunnel":
        return tunnel_wind(s)
    if kind == "sum":
        return SumWind([make_wind(p, f"{source}.parts.{i}") for i, p in enumerate(s.parts)])
    if kind == "hmm":
        return RegimeWind(s.means, s.rates, make_wind(s.turbulence, f"{source}.turbulence"), s.initial, source)
    return MarkovWind([make_wind(p, f"{source}.regimes.{i}") for i, p in enumerate(s.regimes)], s.mean_dwell)
