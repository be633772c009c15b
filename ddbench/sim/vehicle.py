"""Vehicle parameters (typed, validated) and the quantities derived from them.

A vehicle is read from a TOML file (``ddbench/sim/vehicles/<name>.toml`` or a path). Everything the
simulator and controllers need — hover thrust ``m g``, maximum thrust ``n k_f w_max^2``, the
allocation matrix, the hover rotor speed — is derived here from the file, never hard-coded.

Allocation (body FLU): for rotor thrusts T_i (N) at positions r_i with spin direction d_i
(+1 ccw seen from above, -1 cw),

    [T, M_x, M_y, M_z]^T = A [T_1..T_n]^T,   A = [[1 ...], [y_i ...], [-x_i ...], [-d_i k_m/k_f ...]]

(M_x = sum y_i T_i, M_y = -sum x_i T_i, reaction yaw torque -d_i (k_m/k_f) T_i).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, PositiveFloat, model_validator

from ddbench import GRAVITY, registry
from ddbench.config import StrictModel, read_toml, validate
from ddbench.errors import ConfigError

VEHICLE_DIR = Path(__file__).parent / "vehicles"

Vec3 = tuple[float, float, float]


class Rotor(StrictModel):
    position: Vec3                       # m, body FLU, relative to the CoM
    direction: Literal["ccw", "cw"]      # seen from above

    @property
    def sign(self) -> float:
        return 1.0 if self.direction == "ccw" else -1.0


class InnerLoopGains(StrictModel):
    """PX4-style attitude P (1/s) and body-rate PID on normalised torque (per axis roll, pitch, yaw)."""

    att_p: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (6.5, 6.5, 2.8)
    rate_max_deg: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (220.0, 220.0, 200.0)
    rate_p: Vec3 = (0.15, 0.15, 0.2)
    rate_i: Vec3 = (0.2, 0.2, 0.1)
    rate_d: Vec3 = (0.003, 0.003, 0.0)
    rate_i_limit: Vec3 = (0.3, 0.3, 0.3)


class BladeGeometry(StrictModel):
    """Blade geometry and airfoil polar of the blade-element momentum rotor (:mod:`ddbench.sim.bem`).

    Chord c (m) and twist theta (deg, to the rotor plane) are given at stations r/R (increasing, from
    the hub cut-out to the tip) and interpolated linearly. Section polar (angle of attack alpha, rad):
        c_l = clip(a (alpha - alpha_0), -c_l,max, c_l,max),   c_d = c_d0 + k c_l^2.
    """

    blades: int = Field(2, ge=1, le=8)
    r_over_R: list[float] = Field(min_length=2)
    chord: list[PositiveFloat] = Field(min_length=2)          # m
    twist_deg: list[float] = Field(min_length=2)              # deg
    lift_slope: PositiveFloat = 5.7                           # 1/rad
    alpha0_deg: float = 0.0                                   # zero-lift angle, deg
    cl_max: PositiveFloat = 1.2
    cd0: float = Field(0.02, ge=0)
    cd_k: float = Field(0.02, ge=0)
    air_density: PositiveFloat = 1.225                        # kg/m^3 (scenario density draws scale the forces)
    radial_stations: int = Field(8, ge=2, le=32)              # Gauss-Legendre nodes over [r_hub, R]
    azimuth_stations: int = Field(3, ge=1, le=16)             # Gauss-Chebyshev nodes in sin(psi)
    inflow_iterations: int = Field(1, ge=1, le=50)            # Newton steps per physics step (warm-started)
    vrs_fluctuation: float = Field(0.15, ge=0, lt=1)          # peak relative thrust fluctuation in the VRS
    vrs_band_hz: tuple[PositiveFloat, PositiveFloat] = (2.0, 12.0)   # its frequency band

    @model_validator(mode="after")
    def _stations(self) -> BladeGeometry:
        k = len(self.r_over_R)
        if len(self.chord) != k or len(self.twist_deg) != k:
            raise ValueError(f"bem: r_over_R, chord and twist_deg need the same length ({k}, "
                             f"{len(self.chord)}, {len(self.twist_deg)})")
        r = np.asarray(self.r_over_R)
        if not (r[0] > 0 and r[-1] <= 1.0 and np.all(np.diff(r) > 0)):
            raise ValueError("bem: r_over_R must increase strictly within (0, 1]")
        if self.vrs_band_hz[0] >= self.vrs_band_hz[1]:
            raise ValueError("bem: vrs_band_hz must be (low, high) with low < high")
        return self


class PositionLoopSpec(StrictModel):
    """The closed-loop specification every position controller's gains derive from
    (:mod:`ddbench.control.spec`): per axis (x, y, z) the bandwidth ω (rad/s) and damping ζ of the
    error dynamics ë + 2ζω ė + ω² e = 0 per kilogram, and the PID's integral pole at r·ω."""

    #: rad/s; the vehicle files choose it by a 45° phase margin at their measured attitude-loop delay
    bandwidth: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.6, 1.6, 1.6)
    #: ζ ≥ 1: the sliding law's s = ė + Φe with m̄ṡ = −Λs has real poles only
    damping: tuple[float, float, float] = (1.0, 1.0, 1.0)
    integral_ratio: float = Field(0.25, gt=0, lt=1)         # r: PID's integral pole at r·ω

    @model_validator(mode="after")
    def _damped(self) -> "PositionLoopSpec":
        if min(self.damping) < 1.0:
            raise ValueError(f"position_loop.damping must be >= 1 on every axis (got {list(self.damping)}): the "
                             "sliding controllers' poles -Phi and -Lambda/m are real")
        return self


class Vehicle(StrictModel):
    name: str
    mass: PositiveFloat                                   # kg
    inertia: tuple[PositiveFloat, PositiveFloat, PositiveFloat]  # kg m^2 (principal, about the CoM)
    k_f: PositiveFloat                                    # N/(rad/s)^2
    km_over_kf: float = Field(ge=0)                       # m
    omega_max: PositiveFloat                              # rad/s
    tau_up: PositiveFloat                                 # s
    tau_down: PositiveFloat                               # s
    rotor_drag: float = Field(ge=0)                       # N/(rad/s * m/s)
    rolling_moment: float = Field(ge=0)                   # N m/(rad/s * m/s)
    thrust_loss_speed: PositiveFloat                      # m/s
    rotor_radius: PositiveFloat                           # m
    body_drag: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0))  # N/(m/s)^2, body axes
    #: linear body drag c_1 (N/(m/s), body axes): D = -(c_1 + c |v_b|) (.) v_b (aero.body_force)
    body_drag_linear: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0))
    #: constant body-frame force (N) present in still air (a thrust-axis misalignment or CoM offset seen by
    #: the force estimate); zero unless a vehicle's logs show one
    force_offset: Vec3 = (0.0, 0.0, 0.0)
    #: accelerometer vibration (m/s^2, std per world axis of the outer-period acceleration measurement, white;
    #: ~ the body axes at small tilt): the airframe's, added to the scenario's sensor noise, which the
    #: Kalman filter is not told about (ddbench.sim.sensors); zero unless a vehicle's logs show it
    accel_vibration: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0))
    #: the attitude setpoint's tilt limit (deg): force_to_attitude clips the angle between z_b and world z
    max_tilt_deg: float = Field(35.0, gt=0.0, lt=90.0)
    ground_effect: bool = True
    #: rotor aerodynamics: "linear" (AeroStage, PX4 laws) or "bem" (blade-element momentum, needs [bem])
    aero: Literal["linear", "bem"] = "linear"
    bem: BladeGeometry | None = None
    rotors: list[Rotor] = Field(min_length=3)
    inner_loop: InnerLoopGains = Field(default_factory=InnerLoopGains)
    position_loop: PositionLoopSpec = Field(default_factory=PositionLoopSpec)
    #: added payload (kg), included in ``mass``; informational
    payload_kg: float = Field(default=0.0, ge=0)

    @model_validator(mode="after")
    def _physical(self) -> Vehicle:
        if any(c < 0 for c in self.body_drag):
            raise ValueError("body_drag coefficients must be >= 0")
        if any(c < 0 for c in self.body_drag_linear):
            raise ValueError("body_drag_linear coefficients must be >= 0")
        if any(not c >= 0 for c in self.accel_vibration):
            raise ValueError("accel_vibration must be >= 0 m/s^2 per axis")
        ixx, iyy, izz = self.inertia
        if ixx + iyy < izz or ixx + izz < iyy or iyy + izz < ixx:
            raise ValueError(f"inertia {self.inertia} violates the triangle inequality")
        if self.aero == "bem" and self.bem is None:
            raise ValueError('aero = "bem" needs a [bem] table (blade geometry)')
        tw = self.max_thrust / (self.mass * GRAVITY)
        if tw <= 1.0:
            raise ValueError(f"thrust-to-weight {tw:.3f} must be > 1 (max thrust {self.max_thrust:.2f} N)")
        return self

    # ---- derived quantities (never hard-code these elsewhere) -------------------------------
    @property
    def n_rotors(self) -> int:
        return len(self.rotors)

    @property
    def rotor_positions(self) -> np.ndarray:
        """(n, 3) rotor hub positions in body FLU, m."""
        return np.array([r.position for r in self.rotors], dtype=float)

    @property
    def rotor_dirs(self) -> np.ndarray:
        """(n,) +1 for ccw, -1 for cw (seen from above)."""
        return np.array([r.sign for r in self.rotors])

    @property
    def k_m(self) -> float:
        """Yaw moment coefficient, N m/(rad/s)^2."""
        return self.k_f * self.km_over_kf

    @property
    def rotor_max_thrust(self) -> float:
        """k_f w_max^2, N."""
        return self.k_f * self.omega_max**2

    @property
    def max_thrust(self) -> float:
        """Total maximum thrust n k_f w_max^2, N."""
        return self.n_rotors * self.rotor_max_thrust

    @property
    def hover_thrust(self) -> float:
        """m g, N."""
        return self.mass * GRAVITY

    @property
    def thrust_to_weight(self) -> float:
        return self.max_thrust / self.hover_thrust

    @property
    def hover_omega(self) -> float:
        """sqrt(m g / (n k_f)), rad/s."""
        return float(np.sqrt(self.hover_thrust / (self.n_rotors * self.k_f)))

    @property
    def max_tilt_rad(self) -> float:
        """The attitude setpoint's tilt limit, rad."""
        return float(np.radians(self.max_tilt_deg))

    @property
    def inertia_matrix(self) -> np.ndarray:
        return np.diag(self.inertia)

    @property
    def allocation(self) -> np.ndarray:
        """(4, n) map from rotor thrusts (N) to [T (N), M_x, M_y, M_z (N m)] in body FLU."""
        r = self.rotor_positions
        return np.stack([np.ones(self.n_rotors), r[:, 1], -r[:, 0], -self.rotor_dirs * self.km_over_kf])

    @property
    def allocation_pinv(self) -> np.ndarray:
        """(n, 4) (pseudo-)inverse of :attr:`allocation`: the mixer."""
        return np.linalg.pinv(self.allocation)

    @property
    def max_moments(self) -> np.ndarray:
        """(3,) per-axis moment (N m) reached by a differential +-T_max/2 about mid thrust:
        M_max,j = 1/2 sum_i |A[j, i]| T_max,i. Scales the normalised rate-loop output."""
        return 0.5 * np.abs(self.allocation[1:]).sum(axis=1) * self.rotor_max_thrust

    def with_payload(self, kg: float, offset: Vec3 = (0.0, 0.0, 0.0)) -> Vehicle:
        """A copy carrying ``kg`` more mass: a point mass at ``offset`` (m, body) from the CoM.

        Mass m' = m + kg; inertia I' = I + kg (|r|^2 1 - r r^T) (diagonal kept; the CoM shift of an
        offset payload is neglected, the body origin stays the CoM).
        """
        if kg < 0 and -kg >= self.mass:
            raise ConfigError(f"payload {kg} kg would make the mass of '{self.name}' non-positive")
        r = np.asarray(offset, dtype=float)
        dI = kg * (r @ r * np.ones(3) - r * r)
        return self.model_copy(update={
            "mass": self.mass + kg,
            "inertia": tuple(float(x) for x in np.asarray(self.inertia) + dI),
            "payload_kg": self.payload_kg + kg,
        })


def builtin_vehicles() -> dict[str, Path]:
    """name -> file of each built-in vehicle (``sim/vehicles/*.toml``): the built-ins of ``registry.vehicles``."""
    return {p.stem: p for p in sorted(VEHICLE_DIR.glob("*.toml"))}


def load_vehicle(name_or_path: str | Path = "iris") -> Vehicle:
    """Load a built-in vehicle by name, or a vehicle TOML by path. Errors name the file and field.

    A file may start from another vehicle with ``extends = "<name or path>"``: its top-level keys
    replace the base's (a table such as ``[inner_loop]`` or ``[bem]`` is replaced whole)."""
    path = registry.toml_path(name_or_path, registry.vehicles)
    return validate(Vehicle, _vehicle_data(path, ()), str(path))


def resolve_vehicle(name: str | Path, table: dict | None = None) -> Vehicle:
    """The vehicle a flight names: its inline ``table`` when given (:func:`vehicle_from_table`), else the
    built-in ``name`` or the file at that path (:func:`load_vehicle`)."""
    return load_vehicle(name) if table is None else vehicle_from_table(table, f"vehicle {name}")


def vehicle_from_table(table: dict, source: str) -> Vehicle:
    """A vehicle from an inline table (a task's ``[define.vehicle.NAME]``); ``extends = "<name or path>"``
    starts it from another vehicle, as in a file. Errors name ``source`` and the field."""
    return validate(Vehicle, _extended(dict(table), source, ()), source)


def _vehicle_data(path: Path, seen: tuple) -> dict:
    return _extended(read_toml(path), str(path), seen, path.resolve())


def _extended(data: dict, source: str, seen: tuple, here: Path | None = None) -> dict:
    """``data`` (a vehicle file's or table's keys, ``here`` its resolved path) laid over the vehicle its
    ``extends`` names, recursively; a top-level key replaces the base's. ``seen``: the files above it."""
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{source}: extends: expected a vehicle name or path (string), got {base!r}")
    try:
        bpath = registry.toml_path(base, registry.vehicles)
    except ConfigError as err:
        raise ConfigError(f"{source}: extends: {err}") from None
    if bpath.resolve() in seen or bpath.resolve() == here:
        raise ConfigError(f"{source}: extends: '{base}' forms a cycle")
    return {**_vehicle_data(bpath, seen + ((here,) if here is not None else ())), **data}
