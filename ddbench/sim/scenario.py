"""Uncertainty scenarios: sensor noise, per-flight multimodal draws and heavy-tailed disturbances.

A :class:`Scenario` is read from ``ddbench/scenarios/<name>.toml`` or a path. Every source of
uncertainty is off unless the file turns it on; ``nominal`` has sensor noise only, ``ideal`` none.
Per-flight draws (one per trial, from the trial's own generator):
  * motor health: thrust scale eta drawn from the discrete modes ``efficiency`` with ``weights``
    (all motors of a flight share it) -> repeated flights of one path show distinct modes in H;
  * air density: thrust scale (1 + sigma_rho * N(0,1)), clipped to [0.8, 1.2].
Per-step effects: battery sag (thrust scale max(1 - rate t, floor)), control delay (physics steps),
regime-switching gusts (``gust_regimes``, a Markov wind), Student-t / Cauchy force impulses.
Hidden states (never in the model condition): ``rotor_loss`` (one rotor loses a fraction of its
thrust at an unobserved time), ``battery`` (thrust falling with the pack voltage on a LiPo discharge
curve), both in :mod:`~ddbench.sim.hidden`; ``cable_payload`` (a mass swinging on a rigid massless
cable below the CoM, :mod:`~ddbench.sim.mjcf`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, NonNegativeFloat, NonNegativeInt, PositiveFloat, model_validator

from ddbench import registry
from ddbench.config import StrictModel, read_toml, validate

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


class NoiseSpec(StrictModel):
    """Observation noise standard deviations (white, per outer tick)."""

    position: NonNegativeFloat = 0.0   # m
    velocity: NonNegativeFloat = 0.0   # m/s
    attitude: NonNegativeFloat = 0.0   # rad (small rotation about a random axis, per component)
    gyro: NonNegativeFloat = 0.0       # rad/s
    #: accelerometer: world-frame acceleration (gravity removed, the IMU's specific force rotated by
    #: the attitude estimate and averaged over the outer period) is a third Kalman measurement.
    imu: bool = True
    accel: NonNegativeFloat = 0.0      # m/s^2, noise of that averaged acceleration measurement


class KalmanSpec(StrictModel):
    """Constant-acceleration Kalman filter per axis; ``accel_var`` is the discrete white-noise
    variance of the acceleration state per outer step ((m/s^2)^2, filterpy Q_discrete_white_noise)."""

    accel_var: PositiveFloat = 0.05


class MotorHealthSpec(StrictModel):
    efficiency: list[PositiveFloat] = Field(default_factory=lambda: [1.0], min_length=1)
    weights: list[NonNegativeFloat] = Field(default_factory=lambda: [1.0], min_length=1)

    @model_validator(mode="after")
    def _same_len(self):
        if len(self.efficiency) != len(self.weights):
            raise ValueError("motor_health: 'efficiency' and 'weights' must have the same length")
        if sum(self.weights) <= 0:
            raise ValueError("motor_health: 'weights' must not all be zero")
        return self


class GustRegimesSpec(StrictModel):
    regimes: list[Any] = Field(min_length=1)   # wind specs (names or tables)
    mean_dwell: PositiveFloat = 3.0             # s


class ImpulseSpec(StrictModel):
    """Poisson force impulses: arrival ``rate`` (1/s); each holds a force f = scale * X per axis for
    ``duration`` s, X ~ Student-t(dof) or Cauchy, |f_j| clipped to ``max_force`` N."""

    rate: NonNegativeFloat = 0.0
    scale: NonNegativeFloat = 1.0
    distribution: Literal["student-t", "cauchy"] = "student-t"
    dof: PositiveFloat = 2.0
    duration: PositiveFloat = 0.05
    max_force: PositiveFloat = 10.0


def _range(lo: float, hi: float, name: str):
    def check(v: tuple[float, float]) -> tuple[float, float]:
        if not (lo <= v[0] <= v[1] <= hi):
            raise ValueError(f"{name}: expected [low, high] with {lo} <= low <= high <= {hi}, got {list(v)}")
        return v
    return check


class RotorLossSpec(StrictModel):
    """Per flight one rotor (uniform) loses a fraction ~ U[loss] of its thrust from a time ~ U[window] s on."""

    loss: tuple[float, float] = (0.2, 0.4)
    window: tuple[float, float] = (2.0, 10.0)

    @model_validator(mode="after")
    def _ranges(self):
        _range(0.0, 0.95, "rotor_loss.loss")(self.loss)
        _range(0.0, 1e6, "rotor_loss.window")(self.window)
        return self


class BatterySpec(StrictModel):
    """Battery sag: soc(t) = soc_start - drain_per_s t on the LiPo OCV curve, thrust ~ V^2 (sim.hidden)."""

    soc_start: float = Field(default=0.85, gt=0, le=1)
    drain_per_s: NonNegativeFloat = 0.02           # fraction of capacity per second


class CablePayloadSpec(StrictModel):
    """A point mass on a rigid massless cable hanging from the vehicle's CoM (a ball joint), undamped.
    Each flight starts with the cable swung by an angle ~ U[0, initial_swing_deg] at a uniform azimuth."""

    length: float = Field(default=0.75, gt=0, le=5.0)        # m
    mass: float = Field(default=0.4, gt=0, le=5.0)           # kg
    initial_swing_deg: float = Field(default=0.0, ge=0, lt=90)


class Scenario(StrictModel):
    name: str = "custom"
    description: str = ""
    noise: NoiseSpec = Field(default_factory=NoiseSpec)
    kalman: KalmanSpec = Field(default_factory=KalmanSpec)
    motor_health: MotorHealthSpec = Field(default_factory=MotorHealthSpec)
    air_density_sigma: NonNegativeFloat = 0.0
    control_delay_steps: NonNegativeInt = 0          # physics steps (dt each) between command and inner loop
    battery_sag_per_s: NonNegativeFloat = 0.0        # fraction of thrust lost per second
    battery_floor: float = Field(default=0.7, gt=0, le=1)
    wind: Any = None                                 # wind spec used when the sim is given none
    gust_regimes: GustRegimesSpec | None = None
    impulses: ImpulseSpec = Field(default_factory=ImpulseSpec)
    rotor_loss: RotorLossSpec | None = None
    battery: BatterySpec | None = None
    cable_payload: CablePayloadSpec | None = None
    #: kg: the mass every controller and the residual H = u − m̄ p̈ are told (m̄), when it is not the
    #: vehicle's own (None). Only the ``mass-mismatch`` scenario sets it: the paper's m̄ = 1 kg on the
    #: 1.545 kg Iris. The simulated vehicle and the oracle keep the true mass.
    nominal_mass: PositiveFloat | None = None


def builtin_scenarios() -> dict[str, Path]:
    """name -> file of each built-in scenario (``ddbench/scenarios/*.toml``): the built-ins of
    ``registry.scenarios``."""
    return {p.stem: p for p in sorted(SCENARIO_DIR.glob("*.toml"))}


def load_scenario(name_or_path: str | Path | Scenario = "nominal") -> Scenario:
    """A built-in scenario by name, or a scenario TOML by path (errors name the file and field)."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    path = registry.toml_path(name_or_path, registry.scenarios)
    data = read_toml(path)
    data.setdefault("name", path.stem)
    return validate(Scenario, data, str(path))


def trial_streams(seeds: Sequence[int]) -> tuple[list[np.random.Generator], ...]:
    """The six per-trial generators of a flight — (flight draws, wind, sensors, impulses, hidden-state
    events, rotor aerodynamics (BEM vortex-ring fluctuation)) — each a list with one generator per
    seed, from ``SeedSequence(seed).spawn(6)`` (child k does not depend on how many are spawned, so the
    first four are those of the earlier spawn(4)).
    The simulator draws from exactly these; anything that must know a trial's draws before it flies
    calls this too."""
    streams = [np.random.SeedSequence(int(s)).spawn(6) for s in seeds]
    return tuple([np.random.default_rng(ss[k]) for ss in streams] for k in range(6))


def draw_thrust_scales(sc: Scenario, rng_flight: Sequence[np.random.Generator]) -> tuple[np.ndarray, np.ndarray]:
    """The per-flight thrust scales (motor efficiency eta_b, air-density scale rho_b), each (B,), drawn
    first from each trial's flight generator (the simulator's one draw of them; later stages continue
    the same generators): eta_b ~ efficiency[k] with probability weights[k] / sum(weights),
    rho_b = clip(1 + air_density_sigma N(0, 1), 0.8, 1.2). The flight's thrust scale is eta_b rho_b."""
    mh = sc.motor_health
    w = np.asarray(mh.weights) / np.sum(mh.weights)
    eta = np.array([mh.efficiency[g.choice(len(w), p=w)] for g in rng_flight])
    rho = np.array([np.clip(1 + sc.air_density_sigma * g.standard_normal(), 0.8, 1.2) for g in rng_flight])
    return eta, rho
